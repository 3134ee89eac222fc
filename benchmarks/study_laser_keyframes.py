r"""Choosing the laser pipeline's keyframe thresholds in simulation (no real-data relations).

Usage: python benchmarks/study_laser_keyframes.py [--runs 16] [--k 5]

With keyframes (`run_egomotion(keyframes=...)`) a scan enters the window only once it moved
far enough from the last one: fewer window steps accumulate fewer match errors, but matches
across a longer baseline see more changed views and a wider odometry prior. The trade-off is
measured here on simulated laser runs resembling the Intel log (a 180-beam, 180° laser with
σ = 10 mm at 10 Hz; 55 mm steps on the straights, corners turned in 10° steps), in the
cluttered room of the studies: per candidate, the relation-style error — the translational
error of the estimated relative pose between scans 1, 5, 15 and 30 s apart, averaged — over
vmapped runs, and the candidate with the smallest error is the rule's choice. The real log's
relations are not consulted.

Measured (session 6, float32, 16 runs of 329 scans, k = 5): every scan as keyframe is best
(9.8 mm; 0.1 m/5°: 10.5, 0.2 m/10°: 11.1, 0.3 m/15°: 18.4, 0.5 m/20°: 27.5 mm), so the rule
keeps the paper's every-scan window — the simulated matches are unbiased, and fewer window
steps only lengthen the baselines. (On the Intel log with session 6's single refinement pass,
0.2 m/10° was far better, 0.163 vs 0.838 m; with session 13's converged refinement it is
worse, 0.357 vs 0.232 m, as this study predicts: see the README.)
"""

import argparse
import math

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np

from jaxego.experiments import study_room
from jaxego.experiments._egomotion_study import STUDY_ROBOT
from jaxego.filtering import run_egomotion
from jaxego.geometry import se2_between
from jaxego.pipelines import laser_match_parameters, plan_laser_lattice
from jaxego.sensors import LaserSensor, RangeProfile
from jaxego.sim import DifferentialDrive, drive, simulate_odometry, simulate_range_profile

#: the candidates (metres, degrees); (0, 0) is every scan
KEYFRAME_CANDIDATES = ((0.0, 0.0), (0.1, 5.0), (0.2, 10.0), (0.3, 15.0), (0.5, 20.0))
#: scan separations of the relation-style error (scans at 10 Hz: 1, 5, 15, 30 s)
SEPARATIONS = (10, 50, 150, 300)


def loop_controls(step: float = 55.0, turn_step: float = math.radians(10.0)):
    """Controls `(T-1, 2)` (distance, turn) of one lap of the room's 5 × 3 m loop path."""
    out = []
    for side in (5000.0, 3000.0, 5000.0, 3000.0):
        out += [(step, 0.0)] * int(round(side / step))
        out += [(20.0, turn_step)] * int(round(math.pi / 2 / turn_step))
    return jnp.asarray(out)


def _laser_run(key, world, controls, sensor, robot):
    k_odo, k_scan = jr.split(key)
    start = jnp.asarray([-2500.0, -1500.0, 0.0])
    poses = drive(start, controls)
    odo = simulate_odometry(k_odo, controls, robot)
    profiles = jax.vmap(
        lambda kk, p: simulate_range_profile(
            kk, world, p, sensor, num_bearings=180, bearing_min=-math.pi / 2,
            bearing_step=math.pi / 180, dropout=0.03, outlier_fraction=0.02,
        )
    )(jr.split(k_scan, poses.shape[0]), poses)  # fmt: skip
    zero = jnp.zeros((1, 3), poses.dtype)
    odometry = jnp.concatenate([zero, odo.increments])
    cov = jnp.concatenate([jnp.zeros((1, 3, 3), poses.dtype), odo.covariances])
    return profiles, odometry, cov, poses


def laser_keyframe_study(
    key, *, num_runs: int = 16, k: int = 5, candidates=KEYFRAME_CANDIDATES,
) -> list[dict]:  # fmt: skip
    """Relation-style errors of simulated laser runs per keyframe candidate (see the module
    docstring). Returns one row per candidate: `keyframes` (m, deg), `mean_error` (mm, over
    all separations), `per_separation` (mm) and the mean number of keyframes per run."""
    world = study_room()
    sensor = LaserSensor(10.0)
    controls = loop_controls()
    robot = DifferentialDrive(**STUDY_ROBOT)
    keys = jr.split(key, num_runs)
    runs = jax.jit(jax.vmap(lambda kk: _laser_run(kk, world, controls, sensor, robot)))(keys)
    profiles, odometry, cov, truth = runs
    params = laser_match_parameters()
    shape = plan_laser_lattice(np.asarray(cov[0]), bearing_step=math.pi / 180, params=params)

    @jax.jit
    def estimate(distance, angle):
        def one(values, valid, odo, c):
            prof = RangeProfile(values, valid, -math.pi / 2, math.pi / 180)
            sol = run_egomotion(prof, odo, c, sensor=sensor, k=k, params=params,
                                lattice_shape=shape, keyframes=(distance, angle))  # fmt: skip
            return sol.poses, jnp.sum(sol.keyframes)

        return jax.vmap(one)(profiles.values, profiles.valid, odometry, cov)

    rows = []
    for dist_m, deg in candidates:
        poses, num_key = estimate(jnp.asarray(dist_m * 1000.0), jnp.asarray(math.radians(deg)))
        per = []
        for sep in SEPARATIONS:
            est = se2_between(poses[:, :-sep], poses[:, sep:])
            ref = se2_between(truth[:, :-sep], truth[:, sep:])
            per.append(float(jnp.mean(jnp.hypot(est[..., 0] - ref[..., 0],
                                                est[..., 1] - ref[..., 1]))))  # fmt: skip
        rows.append({"keyframes": (dist_m, deg), "mean_error": float(np.mean(per)),
                     "per_separation": per, "keyframes_per_run": float(jnp.mean(num_key)),
                     "scans_per_run": int(poses.shape[1])})  # fmt: skip
    return rows


def choose_laser_keyframes(rows: list[dict]) -> tuple[float, float]:
    """The candidate with the smallest mean relation-style error (m, deg)."""
    return min(rows, key=lambda r: r["mean_error"])["keyframes"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=16)
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rows = laser_keyframe_study(jr.PRNGKey(args.seed), num_runs=args.runs, k=args.k)
    print(f"{args.runs} simulated laser runs, k = {args.k}; relation-style translation error "
          f"(mm) at {', '.join(str(s // 10) for s in SEPARATIONS)} s")  # fmt: skip
    print("| keyframes (m, °) | mean | per separation | keyframes per run |")
    print("|---|---|---|---|")
    for r in rows:
        per = " / ".join(f"{v:.1f}" for v in r["per_separation"])
        print(f"| {r['keyframes']} | {r['mean_error']:.1f} | {per} | "
              f"{r['keyframes_per_run']:.0f} of {r['scans_per_run']} |")
    print("choice:", choose_laser_keyframes(rows))


if __name__ == "__main__":
    main()
