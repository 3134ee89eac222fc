"""Paired timing of the 3D joint registrations: this checkout against an older git revision.

Both libraries run in one process, interleaved call by call, on the same problems (n = 100,
a batch of 500, float64, paper B's motion and σ² = 0.5 px²); printed are each side's median
wall time a registration, the paired median ratio (old / new) with its range over the rounds,
the largest translation difference and whether the Gauss–Newton step counts agree. Wall time,
not CPU time: XLA's CPU runtime keeps idle pool threads spinning, so `process_time` counts
~4× the wall time here. The old revision is imported as `jaxego_old` (`paired_scan_match.py`).

Usage: python tools/paired_registration.py REV [--rounds 9] [--objectives ml,mahalanobis]
"""

import argparse
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from paired_scan_match import import_revision


def problems(jx, n: int = 100, batch: int = 500):
    import jaxego.experiments

    rotation, translation = jaxego.experiments.paper_b_motion()
    cam = jx.sensors.bumblebee()
    simulate = lambda k: jx.sim.simulate_stereo_pair(k, cam, rotation, translation, n, 0.5,  # noqa: E731
                                                     max_points=n)  # fmt: skip
    s = jax.vmap(simulate)(jr.split(jr.PRNGKey(0), batch))
    return s.src, s.dst, s.src_cov, s.dst_cov, s.mask


def registration(jx, objective: str):
    def one(src, dst, src_cov, dst_cov, mask):
        return jx.register(src, dst, src_cov, dst_cov, objective=objective, mask=mask,
                           throw=False)  # fmt: skip

    return jax.jit(jax.vmap(one))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("rev", help="the older revision, e.g. HEAD~3")
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--objectives", default="ml,mahalanobis")
    args = ap.parse_args()
    import jaxego

    with tempfile.TemporaryDirectory() as tmp:
        old = import_revision(args.rev, Path(tmp))
        data = problems(jaxego)
        batch = data[0].shape[0]
        for objective in args.objectives.split(","):
            f_old, f_new = registration(old, objective), registration(jaxego, objective)
            o_old, o_new = f_old(*data), f_new(*data)  # compile both
            times = {"old": [], "new": []}
            for _ in range(args.rounds):
                for tag, f in (("old", f_old), ("new", f_new)):
                    t = time.perf_counter()
                    jax.block_until_ready(f(*data))
                    times[tag].append((time.perf_counter() - t) / batch * 1e6)
            t_old, t_new = np.asarray(times["old"]), np.asarray(times["new"])
            ratio = t_old / t_new
            gap = float(jnp.max(jnp.abs(o_old.translation - o_new.translation)))
            same = bool(jnp.all(o_old.num_steps == o_new.num_steps))
            print(f"{objective}: {args.rev} {np.median(t_old):.0f} µs, this checkout "
                  f"{np.median(t_new):.0f} µs a registration; paired ratio {np.median(ratio):.2f}× "
                  f"(range {ratio.min():.2f}–{ratio.max():.2f}, {args.rounds} rounds); max |ΔT| "
                  f"{gap:.1e} mm; same step counts: {same}")  # fmt: skip


if __name__ == "__main__":
    main()
