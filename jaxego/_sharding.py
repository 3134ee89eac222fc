r"""Studies sharded over devices and hosts: `jax.sharding` meshes and `jax.shard_map`.

A study's trials (or a tuning loss's pairs) are independent, so they split over devices with
no communication until the end. `trial_mesh` makes a one-axis `Mesh` (axis `"trials"`) over
the devices — every process's, after `jax.distributed.initialize` — and

- `map_trials_sharded(f, xs, *consts, mesh=…)` is `lax.map(f, xs)` with the leading axis of
  `xs` split over the mesh: padded to a multiple of the device count by repeating the last
  trial (the padded trials' outputs are dropped, never counted), each device maps its share,
  the outputs come back in the trials' order, replicated on every device;
- with `vectorize=True` each device `vmap`s its share instead (a tuning loss's pairs);
  gradients flow through either.

Each trial runs the same computation as without a mesh, so a sharded study's tables equal the
unsharded ones to rounding: the per-device program is compiled on its own (its own fusions
and summation order), which moves float64 results by about 1e-13 relative; a sum over pairs
also changes its order of addition.

`initialize_distributed` joins a multi-host run (`jax.distributed.initialize`; on CPUs with
gloo collectives) and `gather` brings a result to every process's host memory
(`multihost_utils.process_allgather` when there are several).
"""

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

#: the mesh axis trials and pairs are split over
TRIALS = "trials"


def trial_mesh(devices: "int | Sequence[jax.Device] | None" = None) -> Mesh:
    """A one-axis `Mesh` (`"trials"`) over `devices`: `None` for all devices (of every
    process), an int N for the first N local devices of every process, or the devices
    themselves.

    Raises:
        ValueError: a count below 1 or above the number of local devices.
    """
    if devices is None:
        chosen = jax.devices()
    elif isinstance(devices, (int, np.integer)) and not isinstance(devices, bool):
        local = jax.local_device_count()
        if not 1 <= devices <= local:
            raise ValueError(f"devices must be in 1..{local} (this process's devices), got "
                             f"{devices}")  # fmt: skip
        chosen = [d for p in range(jax.process_count())
                  for d in [d for d in jax.devices() if d.process_index == p][: int(devices)]]  # fmt: skip
    else:
        chosen = list(devices)
        if not chosen:
            raise ValueError("devices must not be empty")
    return Mesh(np.asarray(chosen), (TRIALS,))


def study_mesh(devices: int | None = None) -> Mesh | None:
    """The mesh a study command runs on: `trial_mesh(devices)` (default: every local device
    of every process), or `None` when that is a single device (the unsharded study)."""
    mesh = trial_mesh(devices if devices is not None else jax.local_device_count())
    return None if mesh.devices.size == 1 else mesh


def is_writer() -> bool:
    """Whether this process writes a study's files (process 0 of a multi-host run)."""
    return jax.process_index() == 0


def agree(value):
    """`value` as process 0 has it, on every process (e.g. which resume files exist, where
    only process 0 can see them); unchanged in a single-process run."""
    if jax.process_count() == 1:
        return value
    from jax.experimental import multihost_utils

    return jax.tree.map(lambda a: a.item() if np.ndim(a) == 0 else a,
                        multihost_utils.broadcast_one_to_all(value))  # fmt: skip


def pad_trials(xs, n: int, total: int):
    """`xs` (leading axis n) padded to `total` by repeating its last entry."""
    if total == n:
        return xs
    return jax.tree.map(
        lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], total - n, axis=0)]), xs
    )


def _check_mesh(mesh):
    if not isinstance(mesh, Mesh) or mesh.axis_names != (TRIALS,):
        raise ValueError(f"mesh must be a one-axis Mesh named {TRIALS!r} (`trial_mesh`), got "
                         f"{mesh!r}")  # fmt: skip


def map_trials_sharded(f: Callable, xs, *consts, mesh: Mesh | None,
                       batch_size: int | None = None, vectorize: bool = False):  # fmt: skip
    """`lax.map(lambda x: f(x, *consts), xs, batch_size=…)` (or, `vectorize`, `vmap`) over
    the leading axis of the pytree `xs`, split over `mesh`'s devices (module docs);
    `mesh=None` (or one device) is the plain map. Traceable (use inside `jit`); `consts`
    are replicated."""

    def mapped(xs_, consts_):
        if vectorize:
            return jax.vmap(lambda x: f(x, *consts_))(xs_)
        return jax.lax.map(lambda x: f(x, *consts_), xs_, batch_size=batch_size)

    if mesh is None or mesh.devices.size == 1:
        return mapped(xs, consts)
    _check_mesh(mesh)
    n = jax.tree.leaves(xs)[0].shape[0]
    d = mesh.devices.size
    total = -(-n // d) * d
    spec = PartitionSpec(TRIALS)

    # check_vma=False: the solvers' loops start from replicated constants and carry
    # per-device values (the kernels are not written for shard_map's type checks)
    out = jax.shard_map(mapped, mesh=mesh, in_specs=(spec, PartitionSpec()), out_specs=spec,
                        check_vma=False)(pad_trials(xs, n, total), consts)  # fmt: skip
    # gathered onto every device, then trimmed: the result is an ordinary replicated array
    everywhere = NamedSharding(mesh, PartitionSpec())
    return jax.tree.map(lambda a: jax.lax.with_sharding_constraint(a, everywhere)[:n], out)


def replicated(tree, mesh: Mesh | None):
    """`tree`'s arrays on every device of `mesh` (`None`: unchanged): the inputs of a sharded
    call, identical on every process of a multi-host run."""
    if mesh is None:
        return tree
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


def gather(tree):
    """`tree`'s arrays as NumPy arrays on this host — gathered from every process when there
    are several (`multihost_utils.process_allgather`)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return jax.tree.map(
            lambda a: np.asarray(multihost_utils.process_allgather(a, tiled=True)), tree
        )
    return jax.tree.map(np.asarray, tree)


def agree_text(text: str) -> str:
    """`text` as process 0 has it, on every process (unchanged in a single-process run)."""
    if jax.process_count() == 1:
        return text
    raw = np.frombuffer(text.encode(), np.uint8)
    size = int(agree(np.asarray(raw.size, np.int64)))
    buf = np.zeros(size, np.uint8)
    buf[: min(size, raw.size)] = raw[:size]
    return bytes(np.asarray(agree(buf), np.uint8)).decode()


def initialize_distributed(coordinator: str, num_processes: int, process_id: int) -> None:
    """Join a multi-host run: `jax.distributed.initialize(coordinator, num_processes,
    process_id)`, with gloo collectives between CPU processes. Call before any other JAX
    work.

    Raises:
        ValueError: a coordinator that is not `HOST:PORT`, a process count below 1, or a
            process id outside `0..num_processes - 1`.
    """
    host, _, port = str(coordinator).rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"coordinator must be HOST:PORT, got {coordinator!r}")
    if not (isinstance(num_processes, int) and num_processes >= 1):
        raise ValueError(f"num_processes must be an int >= 1, got {num_processes!r}")
    if not (isinstance(process_id, int) and 0 <= process_id < num_processes):
        raise ValueError(f"process_id must be in 0..{num_processes - 1}, got {process_id!r}")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator, num_processes=num_processes, process_id=process_id)
