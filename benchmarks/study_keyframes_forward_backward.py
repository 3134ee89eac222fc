r"""A relation-free choice of the keyframe thresholds on the log itself: forward–backward
consistency.

The estimator runs over the log forward and over the time-reversed log (same noise model and
lattice); an exact estimator would give both runs the same relative poses. Their disagreement
— the translation between the forward and the backward estimate of the relative pose of scans
1, 5, 15, 30 and 100 s apart (10 Hz), averaged — measures the estimation error without ground
truth (random match errors enter both runs; a pair-geometry bias enters them with opposite
signs). The candidate with the smallest disagreement is the rule's choice. The relations are
not read.

Usage: python benchmarks/study_keyframes_forward_backward.py [--k 5] [--scans N]

Measured (session 6, whole Intel log, k = 5, float32): every scan 0.049 m, 0.1 m/5° 0.048,
0.2 m/10° 0.053, 0.3 m/15° 0.058 — it picks 0.1 m/5° by a hair and does not discriminate:
both directions see the same scans, so what the relations measure (0.16–0.84 m over these
settings) is mostly common to both runs and invisible to this check.
"""

import argparse
import dataclasses
import time

import jax.numpy as jnp
import numpy as np

from jaxego import data, io
from jaxego.geometry import se2_between
from jaxego.pipelines import calibrate_odometry_noise, laser_odometry

CANDIDATES = ((0.0, 0.0), (0.1, 5.0), (0.2, 10.0), (0.3, 15.0))
SEPARATIONS = (10, 50, 150, 300, 1000)


def reversed_log(log):
    """The log played backwards (timestamps negated so that they increase)."""
    rev = lambda a: np.ascontiguousarray(a[::-1])
    return dataclasses.replace(
        log, timestamps=-rev(log.timestamps), logger_timestamps=-rev(log.logger_timestamps),
        ranges=rev(log.ranges), valid=rev(log.valid), laser_poses=rev(log.laser_poses),
        robot_poses=rev(log.robot_poses),
    )  # fmt: skip


def disagreement(forward, backward_reversed):
    """Mean translational disagreement (m) of the relative poses per separation."""
    out = []
    for s in (s for s in SEPARATIONS if s < len(forward)):
        a = np.asarray(se2_between(jnp.asarray(forward[:-s]), jnp.asarray(forward[s:])))
        b = np.asarray(se2_between(jnp.asarray(backward_reversed[:-s]),
                                   jnp.asarray(backward_reversed[s:])))  # fmt: skip
        out.append(float(np.mean(np.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1]))))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--scans", type=int, default=None)
    args = ap.parse_args()
    log = io.read_carmen(data.intel_log())
    if args.scans:
        log = log.take(slice(0, args.scans))
    back = reversed_log(log)
    noise = calibrate_odometry_noise(log)
    shape = None
    print(f"{log.num_scans} scans, k = {args.k}; forward–backward disagreement (m) at "
          f"{', '.join(str(s / 10) for s in SEPARATIONS)} s")  # fmt: skip
    print("| keyframes (m, °) | mean | per separation | seconds |")
    print("|---|---|---|---|")
    rows = []
    for dist, deg in CANDIDATES:
        t0 = time.perf_counter()
        kf = None if dist == 0 and deg == 0 else (dist, np.radians(deg))
        f = laser_odometry(log, noise=noise, k=args.k, keyframes=kf, lattice_shape=shape,
                           robust=None)  # the Gaussian filter these figures were measured with
        shape = f.lattice_shape
        b = laser_odometry(back, noise=noise, k=args.k, keyframes=kf, lattice_shape=shape,
                           robust=None)
        per = disagreement(f.poses, b.poses[::-1])
        rows.append(((dist, deg), float(np.mean(per))))
        print(f"| {dist}, {deg} | {np.mean(per):.3f} | {' / '.join(f'{v:.3f}' for v in per)} | "
              f"{time.perf_counter() - t0:.0f} |", flush=True)
    print("choice:", min(rows, key=lambda r: r[1])[0])


if __name__ == "__main__":
    main()
