"""Ego-motion with default settings: the window filter against [7] and dead reckoning.

    python benchmarks/bench_egomotion_defaults.py [--runs 4] [--steps 60]
        [--markdown docs/results/egomotion-defaults.md]

Runs in the cluttered room of the studies (`experiments.study_room`) along its clear loop
path (`sim.loop_controls`: 150 mm steps, corners turned on the spot in 10° steps) from a
random place of it, odometry with the studies' slip (`DifferentialDrive(wheel_slip=0.7,
lateral_slip=2.0)`, σ ≈ 9 mm per wheel and 24 mm sideways a straight step) and, at step
`steps // 2`, an odometry error outside that model of 120 mm forward and 4° (the robot bumps
into something). Both sensor models: paper A's omnistereo and a 10 mm
laser. Every estimator runs as a new user calls it, with no settings:
`run_egomotion(profiles, odometry, odometry_cov, sensor=sensor)` (paper A's window filter,
k = 5), the same with `method=WithoutUncertainty()` ([7]: the best cell, no covariance), and
dead reckoning (the odometry alone). Each row: the mean over runs of the mean position error
along the run and of the final position and heading errors, against the simulation's truth.
"""

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("EQX_ON_ERROR", "nan")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import jax.random as jr  # noqa: E402
import numpy as np  # noqa: E402

import jaxego  # noqa: E402
from jaxego import sim  # noqa: E402
from jaxego.experiments import study_room  # noqa: E402
from jaxego.experiments._egomotion_study import STUDY_ROBOT  # noqa: E402
from jaxego.filtering import WithoutUncertainty  # noqa: E402
from jaxego.sensors import paper_a_omnistereo  # noqa: E402

#: the injected odometry error: forward (mm), sideways (mm), heading (rad)
BUMP = (120.0, 0.0, float(np.radians(4.0)))
METHODS = ("window filter (default)", "without uncertainty [7]", "dead reckoning")


def simulate(key, world, sensor, num_steps):
    """One run along the room's clear loop path from a random place of it, the bump at
    `num_steps // 2`."""
    lap = sim.loop_controls(150.0)
    k_start, k_run = jr.split(key)
    poses = sim.drive(jnp.asarray(sim.room_loop()[0]), lap)
    offset = jr.randint(k_start, (), 0, lap.shape[0])
    start = poses[offset]
    controls = jnp.roll(jnp.concatenate([lap] * (1 + num_steps // lap.shape[0])), -offset, 0)
    controls = controls[:num_steps]
    bump = jnp.zeros((num_steps, 3)).at[num_steps // 2].set(jnp.asarray(BUMP))
    robot = sim.DifferentialDrive(**STUDY_ROBOT)
    return sim.simulate_run(k_run, world, start, controls, sensor, robot, injected_errors=bump)


def errors(poses, truth):
    """Mean position error along the run (mm), final position (mm) and heading (°) errors."""
    d = np.hypot(*(np.asarray(poses[:, :2]) - np.asarray(truth[:, :2])).T)
    heading = np.angle(np.exp(1j * (np.asarray(poses[-1, 2]) - np.asarray(truth[-1, 2]))))
    return d[1:].mean(), d[-1], abs(np.degrees(heading))


def rows_for(sensor_name, sensor, world, num_runs, num_steps):
    out = {m: [] for m in METHODS}
    seconds = 0.0
    for key in jr.split(jr.PRNGKey(34), num_runs):
        run = simulate(key, world, sensor, num_steps)
        t0 = time.perf_counter()
        filt = jaxego.run_egomotion(run.profiles, run.odometry, run.odometry_cov, sensor=sensor)
        without = jaxego.run_egomotion(run.profiles, run.odometry, run.odometry_cov,
                                       sensor=sensor, method=WithoutUncertainty())  # fmt: skip
        jax.block_until_ready((filt.poses, without.poses))
        seconds += time.perf_counter() - t0
        dead = sim.dead_reckoning(jnp.zeros(3), run.odometry[1:])
        for m, poses in zip(METHODS, (filt.poses, without.poses, dead)):
            out[m].append(errors(poses, run.true_relative))
    rows = []
    for m in METHODS:
        e = np.asarray(out[m])
        rows.append({"sensor": sensor_name, "method": m, "mean position error (mm)": e[:, 0].mean(),
                     "final position error (mm)": e[:, 1].mean(),
                     "final heading error (°)": e[:, 2].mean()})  # fmt: skip
    dead = rows[-1]["mean position error (mm)"]
    for r in rows:
        r["vs dead reckoning"] = r["mean position error (mm)"] / dead
    print(f"  {sensor_name}: {num_runs} runs in {seconds:.1f} s (compiles included)", flush=True)
    return rows


COLUMNS = ("mean position error (mm)", "vs dead reckoning", "final position error (mm)",
           "final heading error (°)")  # fmt: skip


def table(rows) -> str:
    lines = ["| sensor | estimator | " + " | ".join(COLUMNS) + " |",
             "|---" * (len(COLUMNS) + 2) + "|"]  # fmt: skip
    for r in rows:
        cells = [f"{r[c]:.2f}" for c in COLUMNS]
        lines.append(f"| {r['sensor']} | {r['method']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--markdown", type=Path, default=None)
    args = ap.parse_args(argv)
    env = (f"jax {jax.__version__}, device {jax.devices()[0].platform}, {os.cpu_count()} CPUs, "
           "float64")  # fmt: skip
    print(env)
    world = study_room()
    rows = []
    for name, sensor in [("omnistereo", paper_a_omnistereo()), ("laser", jaxego.LaserSensor(10.0))]:
        rows += rows_for(name, sensor, world, args.runs, args.steps)
    print(table(rows))
    if args.markdown is not None:
        text = "\n\n".join([
            "# Ego-motion with default settings",
            "Written by `python benchmarks/bench_egomotion_defaults.py --markdown "
            f"docs/results/egomotion-defaults.md` (its docstring describes the runs): {args.runs} "
            f"runs of {args.steps} steps a sensor, an odometry error of 120 mm and 4° outside the "
            "odometry model at the middle step, every estimator with its defaults. Errors are "
            "against the simulation's truth, means over the runs.",
            f"environment: {env}",
            table(rows),
        ]) + "\n"  # fmt: skip
        args.markdown.write_text(text)
        print(f"wrote {args.markdown}")


if __name__ == "__main__":
    main()
