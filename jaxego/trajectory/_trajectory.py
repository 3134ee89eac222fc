r"""Timestamped SE(3) trajectories (SE(2) runs embed in the plane $z = 0$).

A `Trajectory` stores positions and unit quaternions in **wxyz** order (jaxego's convention;
the TUM format's xyzw order is converted at the file edge, in `jaxego.io`). Association of two
trajectories by timestamp is host-side (it picks static sizes); the metrics of
`jaxego.trajectory` are pure JAX functions of the associated arrays.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ..geometry import matrix_to_quaternion, quaternion_normalize, quaternion_to_matrix


def _host_times(t):
    if isinstance(t, jax.core.Tracer):
        return t
    return np.asarray(t, np.float64)


class Trajectory(eqx.Module):
    """A sequence of timestamped 6-DoF poses (frame of the pose → world).

    Attributes:
        timestamps: `(N,)` seconds, kept as a NumPy float64 array (absolute Unix times need
            float64 whether or not JAX runs in x64; association is host-side anyway). KITTI
            files carry none: then `0, 1, 2, …`.
        positions: `(N, 3)` translations.
        quaternions: `(N, 4)` unit rotations, wxyz.
    """

    timestamps: Float[np.ndarray, " N"] = eqx.field(converter=_host_times)
    positions: Float[Array, "N 3"]
    quaternions: Float[Array, "N 4"]

    def __check_init__(self):
        n = self.timestamps.shape[0] if self.timestamps.ndim == 1 else None
        if n is None or self.positions.shape != (n, 3) or self.quaternions.shape != (n, 4):
            raise ValueError(
                "Trajectory needs timestamps (N,), positions (N, 3), quaternions (N, 4); got "
                f"{self.timestamps.shape}, {self.positions.shape}, {self.quaternions.shape}"
            )

    def __len__(self) -> int:
        return int(self.timestamps.shape[0])

    @property
    def rotations(self) -> Float[Array, "N 3 3"]:
        return quaternion_to_matrix(self.quaternions)

    def matrices(self) -> Float[Array, "N 4 4"]:
        """Homogeneous `(N, 4, 4)` pose matrices."""
        n = len(self)
        top = jnp.concatenate([self.rotations, self.positions[:, :, None]], axis=-1)
        bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], top.dtype), (n, 1, 4))
        return jnp.concatenate([top, bottom], axis=-2)

    @classmethod
    def from_matrices(
        cls, matrices: Float[ArrayLike, "N rows 4"], timestamps: Float[ArrayLike, " N"] | None = None
    ) -> "Trajectory":
        """From `(N, 4, 4)` or `(N, 3, 4)` pose matrices."""
        m = jnp.asarray(matrices)
        if m.ndim != 3 or m.shape[1:] not in ((4, 4), (3, 4)):
            raise ValueError(f"pose matrices must be (N, 4, 4) or (N, 3, 4), got {m.shape}")
        n = m.shape[0]
        ts = np.arange(n, dtype=np.float64) if timestamps is None else timestamps
        quats = jax.vmap(matrix_to_quaternion)(m[:, :3, :3])
        return cls(ts, m[:, :3, 3], quats)

    @classmethod
    def from_se2(
        cls, poses: Float[ArrayLike, "N 3"], timestamps: Float[ArrayLike, " N"]
    ) -> "Trajectory":
        """From planar poses `(x, y, θ)`: $z = 0$, rotation about $z$."""
        p = jnp.asarray(poses)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"SE(2) poses must be (N, 3), got {p.shape}")
        half = 0.5 * p[:, 2]
        zeros = jnp.zeros_like(half)
        quats = jnp.stack([jnp.cos(half), zeros, zeros, jnp.sin(half)], axis=-1)
        positions = jnp.stack([p[:, 0], p[:, 1], zeros], axis=-1)
        return cls(timestamps, positions, quats)

    def se2(self) -> Float[Array, "N 3"]:
        """Planar poses `(x, y, yaw)` (the yaw of the rotation's x axis)."""
        r = self.rotations
        yaw = jnp.arctan2(r[:, 1, 0], r[:, 0, 0])
        return jnp.concatenate([self.positions[:, :2], yaw[:, None]], axis=-1)

    def normalized(self) -> "Trajectory":
        """The same trajectory with renormalised quaternions (w ≥ 0)."""
        q = quaternion_normalize(self.quaternions)
        return Trajectory(self.timestamps, self.positions, q * jnp.where(q[:, :1] < 0, -1.0, 1.0))

    def take(self, index: ArrayLike) -> "Trajectory":
        """Poses at the given indices (host-side selection)."""
        idx = np.asarray(index)
        return Trajectory(self.timestamps[idx], self.positions[idx], self.quaternions[idx])


def associate(
    first: Trajectory, second: Trajectory, *, max_difference: float = 0.01, offset: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Pair poses of two trajectories by timestamp (host-side, like evo's `associate`).

    For each pose of `first` the nearest timestamp of `second` (+ `offset`) is found; pairs
    farther apart than `max_difference` seconds are dropped, and each pose of `second` is used
    at most once (the closer candidate wins).

    Returns:
        `(i, j)` index arrays into `first` and `second`, increasing in `i`.

    Raises:
        ValueError: if no pair is found.
    """
    ta = np.asarray(first.timestamps, np.float64)
    tb = np.asarray(second.timestamps, np.float64) + offset
    order = np.argsort(tb)
    tb_sorted = tb[order]
    pos = np.clip(np.searchsorted(tb_sorted, ta), 1, max(len(tb_sorted) - 1, 1))
    left, right = tb_sorted[pos - 1], tb_sorted[np.minimum(pos, len(tb_sorted) - 1)]
    pick = np.where(np.abs(ta - left) <= np.abs(ta - right), pos - 1, pos)
    pick = np.minimum(pick, len(tb_sorted) - 1)
    diff = np.abs(ta - tb_sorted[pick])
    i = np.nonzero(diff <= max_difference)[0]
    j = order[pick[i]]
    # one-to-one: keep the closest pair for each j
    best = {}
    for ii, jj in zip(i, j):
        if jj not in best or diff[ii] < diff[best[jj]]:
            best[jj] = ii
    keep = np.array(sorted(best.values()), dtype=np.int64)
    if keep.size == 0:
        raise ValueError(
            f"no timestamps within {max_difference} s: first spans [{ta.min():.3f}, {ta.max():.3f}],"
            f" second [{tb.min():.3f}, {tb.max():.3f}]"
        )
    j_of = {ii: jj for jj, ii in best.items()}
    return keep, np.array([j_of[ii] for ii in keep], dtype=np.int64)
