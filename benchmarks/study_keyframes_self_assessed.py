r"""A third relation-free look at the keyframe thresholds: the filter's own predicted drift.

For each candidate the whole Intel log is run (k = 5, the calibrated odometry noise, one
lattice for all) and the estimator's *own* uncertainty is summarised — the final and
path-averaged global position standard deviation, and the summed per-keyframe ego-motion
variance per metre travelled (translation, heading). If the returned covariances were
calibrated alike for every setting, the smallest predicted drift would be the best choice.
The relations are not read.

Usage: python benchmarks/study_keyframes_self_assessed.py [--k 5] [--scans N]

Measured (session 7, whole log, float32; the relation errors of the first four settings,
measured in session 6, are 0.838 / 0.528 / 0.163 / 0.300 m):

| keyframes (m, °) | final pos. sd (m) | mean pos. sd (m) | xy var / m (m²/m) | θ var / m (rad²/m) |
|---|---|---|---|---|
| every scan | 1.712 | 1.159 | 7.29e-5 | 2.91e-5 |
| 0.1, 5 | 1.188 | 0.790 | 6.28e-5 | 1.41e-5 |
| 0.2, 10 | 0.824 | 0.564 | 5.98e-5 | 7.47e-6 |
| 0.3, 15 | 0.681 | 0.471 | 6.09e-5 | 5.24e-6 |
| 0.5, 25 | 0.590 | 0.401 | 6.99e-5 | 3.77e-6 |

Not a usable rule: the position and heading figures fall monotonically with sparser keyframes
(each match's covariance hardly grows with the baseline, so fewer matches predict less drift —
the filter does not see how much worse long-baseline matches on real scans are), and the
translational rate, which has its minimum at 0.2 m / 10°, separates it from 0.3 m / 15° by 2 %
only. It was the third rule tried after the relations had been seen, so picking it now would be
selection on the evaluation; it is reported, not used.
"""

import argparse
import time

import numpy as np

from jaxego import data, io
from jaxego.pipelines import calibrate_odometry_noise, laser_odometry

CANDIDATES = ((0.0, 0.0), (0.1, 5.0), (0.2, 10.0), (0.3, 15.0), (0.5, 25.0))


def self_assessed_drift(result, path_length_m):
    """(final sd, mean sd) of the global position (m) and the summed keyframe ego-motion
    variance per metre: translation (m²/m) and heading (rad²/m)."""
    cov = np.asarray(result.solution.covariances)  # mm²
    pos_sd = np.sqrt(cov[:, 0, 0] + cov[:, 1, 1]) / 1e3
    ego = np.asarray(result.solution.ego_covariances)[np.asarray(result.solution.keyframes)]
    xy_rate = np.sum(ego[:, 0, 0] + ego[:, 1, 1]) / 1e6 / path_length_m
    theta_rate = np.sum(ego[:, 2, 2]) / path_length_m
    return pos_sd[-1], pos_sd.mean(), xy_rate, theta_rate


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--scans", type=int, default=None)
    args = ap.parse_args()
    log = io.read_carmen(data.intel_log())
    if args.scans:
        log = log.take(slice(0, args.scans))
    noise = calibrate_odometry_noise(log)
    path = float(np.sum(np.hypot(*np.diff(log.laser_poses[:, :2], axis=0).T)))
    print(f"{log.num_scans} scans, {path:.0f} m of odometry path, k = {args.k}")
    print("| keyframes (m, °) | final pos. sd (m) | mean pos. sd (m) | xy var / m | θ var / m | s |")
    print("|---|---|---|---|---|---|")
    shape = None
    for dist, deg in CANDIDATES:
        t0 = time.perf_counter()
        kf = None if dist == 0 and deg == 0 else (dist, np.radians(deg))
        res = laser_odometry(log, noise=noise, k=args.k, keyframes=kf, lattice_shape=shape,
                             robust=None)  # the Gaussian filter these figures were measured with
        shape = res.lattice_shape
        final, mean, xy, th = self_assessed_drift(res, path)
        print(f"| {dist}, {deg} | {final:.3f} | {mean:.3f} | {xy:.2e} | {th:.2e} | "
              f"{time.perf_counter() - t0:.0f} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
