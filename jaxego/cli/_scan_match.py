"""`jaxego scan-match-study`: accuracy and NEES of paper A's scan matcher in both worlds."""

import argparse
import csv
import json
from pathlib import Path

from ._devices import add_device_arguments


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trials", type=int, default=300, help="test trials per scene")
    p.add_argument("--calibration", type=int, default=200, help="κ calibration trials")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("reproduce_out/scan_match_study"))
    add_device_arguments(p)


def run(args: argparse.Namespace) -> list[dict]:
    """Run the study, write the table, a figure of one match and the NEES chart."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.random as jr
    import numpy as np

    from .. import sim
    from ..experiments import scan_match_markdown, scan_match_study
    from ..plot import plot_nees_study, plot_scan_match
    from ..scan_matching import plan_lattice, scan_match

    out = Path(args.out)
    scenes = {
        "corridor": sim.corridor_scene(),
        "cluttered room": sim.cluttered_room_scene(jr.PRNGKey(7)),
    }
    rows = scan_match_study(jr.PRNGKey(args.seed), scenes, num_trials=args.trials,
                            num_calibration=args.calibration, mesh=mesh)  # fmt: skip
    if not is_writer():  # process 0 writes the folder
        return rows
    out.mkdir(parents=True, exist_ok=True)
    md = scan_match_markdown(rows, args.trials)
    (out / "scan_match_nees.md").write_text(md)
    with open(out / "scan_match_nees.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    (out / "scan_match_nees.json").write_text(json.dumps(rows, indent=2))
    files = [out / "scan_match_nees.md", out / "scan_match_nees.csv"]
    files.append(plot_nees_study(rows, args.trials, out / "fig_nees.png"))
    for name, scene in scenes.items():
        pair = sim.simulate_scan_pair(jr.PRNGKey(args.seed + 1), scene)
        shape = plan_lattice(np.asarray(scene.prior_cov),
                             bearing_step=float(pair.current.bearing_step))  # fmt: skip
        res = scan_match(pair.current, pair.previous, pair.prior_mean, pair.prior_cov,
                         sensor=scene.sensor, lattice_shape=shape, throw=False)  # fmt: skip
        p = out / f"fig_match_{name.replace(' ', '_')}.png"
        plot_scan_match(pair.current, pair.previous, res, sensor=scene.sensor, truth=pair.truth,
                        path=p)  # fmt: skip
        files.append(p)
    print(md)
    for f in files:
        print(f"  wrote {f}")
    return rows
