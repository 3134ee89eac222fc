"""The scan matcher out of the box, on an independent simulator and on jaxego's own worlds.

    python benchmarks/bench_matcher_defaults.py [--pairs 200] [--tune-pairs 60]
        [--markdown docs/results/matcher-defaults.md]

- **Independent simulator** (`tests/box_room.py`: NumPy ray casting, no jaxego code): a 10 m
  square room with 25 random boxes, omnistereo disparity `D = b f / r` with `b f = 1e4` mm·px,
  σ_D = 1 px, 360 bearings, true motions of 100–200 mm and ±5°, priors drawn from
  diag(60 mm, 60 mm, 3°)². The yardstick of what the data allow is a brute-force best cell on
  a 20 mm grid (`box_room.best_cell`). Rows: the prior alone, `scan_match` with
  `MatchParameters()` on `plan_lattice(prior_cov)` (defaults, no tuning), paper A's literal
  matcher (`MatchParameters.paper()`), and `calibration.tune_matcher` fitted on other pairs of
  the same simulator (κ, χ² level and covariance scale) and scored on the held-out pairs.
- **jaxego's worlds**: the corridor and the cluttered room, with the omnistereo and the laser
  sensor, the default matcher on their planned lattices (`experiments.match_trials`).

Each row: median translation error, mean and median NEES (3 dof; 3 is consistent), the
share of NEES within the 95 % χ²(3) level, and how many matches were flagged.
"""

import argparse
import math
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
from jaxego.calibration import tune_matcher  # noqa: E402
from jaxego.experiments import match_trials  # noqa: E402
from tests import box_room  # noqa: E402

CHI2_3_95 = 7.814727903251178
BF = 1e4


def _profiles(values, valid, step):
    return jaxego.RangeProfile(jnp.asarray(values), jnp.asarray(valid), bearing_min=0.0,
                               bearing_step=step)  # fmt: skip


def _pairs(seed, n):
    p = box_room.sample_pairs(seed, n, bf=BF)
    step = float(p["bearings"][1] - p["bearings"][0])
    return p, step


def _errors(mean, truth):
    e = np.asarray(mean) - np.asarray(truth)
    e[:, 2] = (e[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return e


def _row(name, mean, cov, truth, flagged=None):
    e = _errors(mean, truth)
    trans = np.hypot(e[:, 0], e[:, 1])
    out = {"row": name, "median translation error (mm)": float(np.median(trans)),
           "median rotation error (°)": float(np.degrees(np.median(np.abs(e[:, 2]))))}  # fmt: skip
    if cov is not None:
        nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(np.asarray(cov)), e)
        out |= {"mean NEES": float(nees.mean()), "median NEES": float(np.median(nees)),
                "within χ² 95 %": float(np.mean(nees <= CHI2_3_95))}  # fmt: skip
    if flagged is not None:
        out["flagged"] = int(flagged)
    return out


def box_room_rows(num_pairs: int, tune_pairs: int) -> list[dict]:
    p, step = _pairs(1, num_pairs)
    sensor = jaxego.OmniStereoSensor(100.0, BF / 100.0, 1.0)
    shape = jaxego.plan_lattice(p["prior_cov"], bearing_step=step)
    cur = _profiles(p["current"], p["current_valid"], step)
    prev = _profiles(p["previous"], p["previous_valid"], step)
    prior_cov = jnp.broadcast_to(jnp.asarray(p["prior_cov"]), (num_pairs, 3, 3))
    rows = [_row("prior alone", p["prior_mean"], p["prior_cov"][None].repeat(num_pairs, 0),
                 p["truth"])]  # fmt: skip
    t0 = time.perf_counter()
    best = np.stack([box_room.best_cell(p["current"][i], p["current_valid"][i], p["previous"][i],
                                        p["previous_valid"][i], p["prior_mean"][i],
                                        bearings=p["bearings"], bf=BF)
                     for i in range(num_pairs)])  # fmt: skip
    rows.append(_row("brute-force best cell, 20 mm grid (NumPy)", best, None, p["truth"]))
    print(f"  best cell: {time.perf_counter() - t0:.1f} s", flush=True)

    def match(params):
        f = jax.jit(jax.vmap(lambda c, q, m, s: jaxego.scan_match(
            c, q, m, s, sensor=sensor, lattice_shape=shape, params=params, throw=False)))
        return f(cur, prev, jnp.asarray(p["prior_mean"]), prior_cov)

    matchers = [("`MatchParameters()` (default)", jaxego.MatchParameters()),
                ("`MatchParameters.paper()`", jaxego.MatchParameters.paper())]
    for name, params in matchers:
        t0 = time.perf_counter()
        r = match(params)
        flagged = int(np.sum(np.asarray(jaxego.result_index(r.result)) != 0))
        rows.append(_row(name, r.mean, r.covariance, p["truth"], flagged))
        print(f"  {name}: {time.perf_counter() - t0:.1f} s", flush=True)

    # tuned on other pairs of the same simulator (another room), scored on the held-out ones
    q, _ = _pairs(2, tune_pairs)
    t0 = time.perf_counter()
    tuning = tune_matcher(
        _profiles(q["current"], q["current_valid"], step),
        _profiles(q["previous"], q["previous_valid"], step), jnp.asarray(q["prior_mean"]),
        jnp.broadcast_to(jnp.asarray(q["prior_cov"]), (tune_pairs, 3, 3)),
        jnp.asarray(q["truth"]), sensor=sensor, lattice_shape=shape,
        fields=("kappa", "chi2_level", "covariance_scale"),
    )  # fmt: skip
    r = match(tuning.params)
    flagged = int(np.sum(np.asarray(jaxego.result_index(r.result)) != 0))
    rows.append(_row(f"`tune_matcher` on {tune_pairs} other pairs, held-out", r.mean,
                     r.covariance, p["truth"], flagged))  # fmt: skip
    print(f"  tuning and held-out match: {time.perf_counter() - t0:.1f} s", flush=True)
    return rows


def own_world_rows(num_pairs: int) -> list[dict]:
    rows = []
    for sensor_name, sensor in [("omnistereo", jaxego.OmniStereoSensor(150.0, 300.0, 1.0)),
                                ("laser", jaxego.LaserSensor(10.0))]:  # fmt: skip
        for world in ("corridor", "cluttered room"):
            scene = (sim.corridor_scene(sensor=sensor) if world == "corridor"
                     else sim.cluttered_room_scene(jr.PRNGKey(7), sensor=sensor))  # fmt: skip
            shape = jaxego.plan_lattice(np.asarray(scene.prior_cov),
                                        bearing_step=2 * math.pi / scene.num_bearings)
            t = match_trials(jr.split(jr.PRNGKey(21), num_pairs), scene, shape,
                             jaxego.MatchParameters(), None)  # fmt: skip
            e = np.asarray(t.error)
            nees = np.asarray(t.nees)
            ok = np.asarray(t.result) == 0
            trans = np.hypot(e[:, 0], e[:, 1])
            rows.append({"row": f"{world}, {sensor_name}",
                         "median translation error (mm)": float(np.median(trans)),
                         "median rotation error (°)": float(np.degrees(np.median(np.abs(e[:, 2])))),
                         "mean NEES": float(nees.mean()), "median NEES": float(np.median(nees)),
                         "within χ² 95 %": float(np.mean(nees <= CHI2_3_95)),
                         "flagged": int(np.sum(~ok))})  # fmt: skip
    return rows


COLUMNS = ("median translation error (mm)", "median rotation error (°)", "mean NEES",
           "median NEES", "within χ² 95 %", "flagged")  # fmt: skip


def table(rows) -> str:
    lines = ["| matcher | " + " | ".join(COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
    for r in rows:
        cells = []
        for c in COLUMNS:
            v = r.get(c)
            cells.append("" if v is None else (f"{v:.2f}" if isinstance(v, float) else str(v)))
        lines.append(f"| {r['row']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=200)
    ap.add_argument("--tune-pairs", type=int, default=60)
    ap.add_argument("--markdown", type=Path, default=None)
    args = ap.parse_args(argv)
    env = (f"jax {jax.__version__}, device {jax.devices()[0].platform}, {os.cpu_count()} CPUs, "
           "float64")  # fmt: skip
    print(env)
    print(f"independent box-room simulator, {args.pairs} pairs:")
    box = box_room_rows(args.pairs, args.tune_pairs)
    print(table(box))
    print(f"jaxego's worlds, {args.pairs} pairs each:")
    own = own_world_rows(args.pairs)
    print(table(own))
    if args.markdown is not None:
        best = next(r for r in box if r["row"].startswith("brute-force"))
        default = next(r for r in box if "default" in r["row"])
        ratio = default["median translation error (mm)"] / best["median translation error (mm)"]
        text = "\n\n".join([
            "# The scan matcher out of the box",
            f"Written by `python benchmarks/bench_matcher_defaults.py --pairs {args.pairs} "
            f"--tune-pairs {args.tune_pairs} --markdown docs/results/matcher-defaults.md` (its "
            "docstring describes the simulators): "
            f"{args.pairs} pairs a row. NEES is of the 3-dof pose error under the returned "
            "covariance (3 is consistent; the 95 % level of χ²(3) is 7.81).",
            f"environment: {env}",
            "## Independent simulator (box room, omnistereo, b f = 1e4 mm·px, σ_D = 1 px)",
            table(box),
            f"The default match's median translation error is {ratio:.2f}× the brute-force best "
            "cell's.",
            "## jaxego's own worlds (default matcher, planned lattice)",
            table(own),
        ]) + "\n"  # fmt: skip
        args.markdown.write_text(text)
        print(f"wrote {args.markdown}")


if __name__ == "__main__":
    main()
