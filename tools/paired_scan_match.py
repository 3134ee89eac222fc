"""Paired timing of the scan-match step: this checkout against an older git revision.

This machine's wall times drift ±50 % between runs, which hides any change under ~1.5×.
Here both kernels run in one process, interleaved call by call, and each call's *CPU* time
is recorded (`time.process_time`, all threads): the paired median ratio resolves ~5 %.
The old revision's `jaxego/` is extracted with `git archive` into a temporary folder and
imported as `jaxego_old` (the package uses relative imports only). The step is the one of
`bench_scan_match.py`: M = 360, a 15 × 15 × 31 lattice, vmapped over k + 1 = 6 profiles.

Usage: python tools/paired_scan_match.py REV [--dtype float32|float64] [--rounds 20]
"""

import argparse
import importlib
import io
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jax.random as jr
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def import_revision(rev: str, into: Path):
    """`jaxego` as of `rev`, imported as the module `jaxego_old`."""
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "jaxego"],
                         check=True, capture_output=True).stdout  # fmt: skip
    with tarfile.open(fileobj=io.BytesIO(tar)) as t:
        t.extractall(into, filter="data")
    (into / "jaxego").rename(into / "jaxego_old")
    sys.path.insert(0, str(into))
    return importlib.import_module("jaxego_old")


def step(jx, dtype):
    """The jitted step and its arguments, built with library `jx`."""
    sensor = jx.sensors.paper_a_omnistereo()
    scene = jx.sim.cluttered_room_scene(jr.PRNGKey(7), num_bearings=360)
    pairs = jax.vmap(lambda k: jx.sim.simulate_scan_pair(k, scene))(jr.split(jr.PRNGKey(0), 6))
    cast = lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x  # noqa: E731
    pairs, sensor = jax.tree.map(cast, pairs), jax.tree.map(cast, sensor)
    params = jx.MatchParameters().astype(dtype)
    shape = jx.LatticeShape(15, 15, 31)
    current = jax.tree.map(lambda a: a[0], pairs.current)

    def one(c, p, mu, cov):
        return jx.scan_match(c, p, mu, cov, sensor=sensor, lattice_shape=shape, params=params,
                             throw=False).diff  # fmt: skip

    fn = jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0)))
    return fn, (current, pairs.previous, pairs.prior_mean, pairs.prior_cov)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("rev", help="the older revision, e.g. HEAD~3")
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--rounds", type=int, default=20)
    args = ap.parse_args()
    dtype = jnp.dtype(args.dtype)
    import jaxego

    with tempfile.TemporaryDirectory() as tmp:
        old = import_revision(args.rev, Path(tmp))
        f_old, a_old = step(old, dtype)
        f_new, a_new = step(jaxego, dtype)
        d_old, d_new = f_old(*a_old), f_new(*a_new)  # compile both
        print(f"{args.rev} vs this checkout, {args.dtype}: max |Diff difference| "
              f"{float(jnp.max(jnp.abs(d_old - d_new))):.3g}")  # fmt: skip
        t_old, t_new = [], []
        for _ in range(args.rounds):
            for f, a, acc in ((f_old, a_old, t_old), (f_new, a_new, t_new)):
                t = time.process_time()
                jax.block_until_ready(f(*a))
                acc.append(time.process_time() - t)
    t_old, t_new = 1e3 * np.asarray(t_old), 1e3 * np.asarray(t_new)
    print(f"CPU time per step: {args.rev} median {np.median(t_old):.1f} ms, this checkout "
          f"{np.median(t_new):.1f} ms; paired median ratio (old / new) "
          f"{np.median(t_old / t_new):.2f} over {args.rounds} rounds")  # fmt: skip


if __name__ == "__main__":
    main()
