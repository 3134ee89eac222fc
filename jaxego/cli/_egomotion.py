"""`jaxego egomotion-study`: paper A's corridor experiment (Fig. 11) and Table I."""

import argparse
import json
from pathlib import Path

from ._devices import add_device_arguments, study_mesh_from


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trials", type=int, default=60, help="room runs per method (Table I)")
    p.add_argument("--steps", type=int, default=12, help="scans per room run")
    p.add_argument("--chunk", type=int, default=10, help="runs per vmapped chunk (saved)")
    p.add_argument("--calibration-trials", type=int, default=40,
                   help="room runs (own keys) that calibrate the filter's match correlation ρ")
    p.add_argument("--match-correlation", type=float, default=None,
                   help="use this ρ instead of calibrating it")  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("reproduce_out/egomotion_study"))
    add_device_arguments(p)
    p.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> dict:
    """Run both experiments, write `fig11_corridor.png`, `table1.md` and `table1.json`."""
    import jax

    mesh = study_mesh_from(args)
    jax.config.update("jax_enable_x64", True)
    import jax.random as jr
    import numpy as np

    from ..experiments import corridor_experiment, is_writer, table_one, table_one_markdown
    from ..plot import plot_corridor_experiment

    out = Path(args.out)
    if is_writer():
        out.mkdir(parents=True, exist_ok=True)
    cor = corridor_experiment(jr.PRNGKey(args.seed))
    final = {n: np.asarray(cor[n][-1]).tolist() for n in
             ("truth", "dead reckoning", "proposed", "without_uncertainty")}  # fmt: skip
    rows = table_one(jr.PRNGKey(args.seed + 1), num_trials=args.trials, chunk=args.chunk,
                     num_steps=args.steps, calibration_trials=args.calibration_trials,
                     match_correlation=args.match_correlation, out_dir=out,
                     progress=not args.no_progress and is_writer(), mesh=mesh)  # fmt: skip
    if not is_writer():  # process 0 writes the folder
        return {"table1": rows}
    fig = plot_corridor_experiment(cor, out / "fig11_corridor.png")
    md = table_one_markdown(rows)
    (out / "table1.md").write_text(md)
    summary = {"corridor_final_poses": final, "table1": rows}
    (out / "table1.json").write_text(json.dumps(summary, indent=2))
    print("corridor final poses (x forward, y left; mm, rad):")
    for n, p in final.items():
        print(f"  {n:22s} {np.round(p, 3)}")
    print(md)
    print(f"  wrote {fig}, {out / 'table1.md'}, {out / 'table1.json'}")
    return summary
