"""`jaxego stereo-lab-study`: paper B's lab test (Table 2) on rendered stereo sequences."""

import argparse
import csv
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=str, default="10,5", help="degrees per stop, comma-separated")
    p.add_argument("--frames", type=int, default=None, help="stops per case (default: full circle)")
    p.add_argument("--pixel-variance", type=float, default=None,
                   help="keypoint noise, px² (default: from the epipolar residuals)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("reproduce_out/stereo_lab_study"))


def run(args: argparse.Namespace) -> list[dict]:
    import jax

    # float64: the per-frame cost is the SIFT front end, and float32 Gauss–Newton on whitened
    # millimetre residuals stalls at its tolerance (an iteration-capped, flagged result)
    jax.config.update("jax_enable_x64", True)
    from ..experiments import lab_case, lab_table_markdown, lab_table_rows
    from ..plot import plot_lab_case

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cases = []
    for step in (float(s) for s in args.steps.split(",")):
        case = lab_case(step, args.frames, pixel_variance=args.pixel_variance, seed=args.seed)
        secs = ", ".join(f"{k} {v:.1f} s" for k, v in case.seconds.items())
        print(f"{step:g}° steps: {len(case.sequence.frames)} stops rendered; registration {secs}")
        plot_lab_case(case, out)
        cases.append(case)
    rows = lab_table_rows(cases)
    with (out / "lab_table.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=sorted({k for r in rows for k in r}))
        writer.writeheader()
        writer.writerows(rows)
    md = lab_table_markdown(cases)
    (out / "lab_table.md").write_text(md)
    print(md)
    return rows
