r"""The laser pipeline on 1° and 0.5° logs: cost a scan and accuracy against the truth.

Usage: python benchmarks/bench_laser_beams.py [--laps 3] [--beams 180,361]

The classic CARMEN logs other than Intel record 360 or 361 beams at 0.5° over 180°. There is no
such log in `../shared/data`, so this simulates them: `jaxego.sim.simulate_laser_log` drives
the study room's clear loop path (5 × 3 m, 55 mm steps at 10 Hz, the Intel log's median, with
the studies' odometry slip) for `--laps` laps and logs the same run at each beam count. Each
log then goes through `jaxego.pipelines.laser_odometry` with its defaults, as
`jaxego laser-odometry LOG` runs it: the noise calibration, the lattice plan and the
`LocalMap` method. Both logs see the same world, trajectory and odometry.

Printed per beam count: the lattice, the first run (with compilation) and the median of two
compiled runs, in ms a scan; and the mean translational and rotational error of the relative
poses 1, 5 and 15 s apart against the truth, next to odometry's. The ratio of the compiled
costs is measured in this one run. (The 180-beam and 361-beam runs each compile their own
kernels: the bearing count is a static shape.)
"""

import argparse
import math
import statistics
import time

import _timing
import jax.numpy as jnp
import jax.random as jr
import numpy as np

from jaxego import sim
from jaxego.experiments import study_room
from jaxego.experiments._egomotion_study import STUDY_ROBOT
from jaxego.geometry import se2_between
from jaxego.pipelines import laser_odometry

SEPARATIONS_S = (1, 5, 15)


def relative_errors(poses, truth, rate_hz=10.0) -> list[tuple[float, float]]:
    """Mean (translation mm, rotation °) of the relative poses `SEPARATIONS_S` apart."""
    poses, truth = jnp.asarray(poses), jnp.asarray(truth)
    out = []
    for sec in SEPARATIONS_S:
        k = int(round(sec * rate_hz))
        a, b = se2_between(poses[:-k], poses[k:]), se2_between(truth[:-k], truth[k:])
        t = np.hypot(np.asarray(a[:, 0] - b[:, 0]), np.asarray(a[:, 1] - b[:, 1])) * 1000.0
        r = np.abs(np.angle(np.exp(1j * np.asarray(a[:, 2] - b[:, 2]))))
        out.append((float(t.mean()), float(np.degrees(r.mean()))))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--laps", type=int, default=3)
    ap.add_argument("--beams", type=str, default="180,361")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print(_timing.environment())
    controls = jnp.concatenate([sim.loop_controls(55.0)] * args.laps)  # laps of the clear path
    robot = sim.DifferentialDrive(**STUDY_ROBOT)
    start = jnp.asarray(sim.room_loop()[0])
    rows = {}
    for beams in (int(b) for b in args.beams.split(",")):
        log, truth = sim.simulate_laser_log(jr.PRNGKey(args.seed), study_room(), start, controls,
                                            robot=robot, num_beams=beams)  # fmt: skip
        t0 = time.perf_counter()
        res = laser_odometry(log)
        first = time.perf_counter() - t0
        compiled = []
        for _ in range(2):
            t0 = time.perf_counter()
            laser_odometry(log, calibration=res.calibration)
            compiled.append(time.perf_counter() - t0)
        per_scan = statistics.median(compiled) / log.num_scans * 1e3
        rows[beams] = per_scan
        est, odo = relative_errors(res.poses, truth), relative_errors(log.laser_poses, truth)
        print(f"\n{beams} beams at {math.degrees(log.bearing_step):.3f}°, {log.num_scans} scans, "
              f"lattice {res.lattice_shape}")  # fmt: skip
        print(f"  first run {first:.1f} s ({first / log.num_scans * 1e3:.1f} ms/scan with "
              f"compilation and noise calibration); compiled {per_scan:.2f} ms/scan "
              f"(median of 2, fixed noise)")  # fmt: skip
        for sec, (te, re_), (to, ro) in zip(SEPARATIONS_S, est, odo):
            print(f"  {sec:>2d} s apart: estimate {te:6.2f} mm {re_:5.2f}°   odometry "
                  f"{to:7.2f} mm {ro:5.2f}°")  # fmt: skip
    if len(rows) > 1:
        base = min(rows)
        for beams, cost in rows.items():
            print(f"cost a scan, {beams} / {base} beams: {cost / rows[base]:.2f}×")


if __name__ == "__main__":
    main()
