"""`jaxego registration-study`: paper B's Monte Carlo study to figures and tables."""

import argparse
import json
import math
from pathlib import Path

from ._devices import add_device_arguments, study_mesh_from
from ._errors import CommandError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trials", type=int, default=500, help="trials per cell (paper: 500)")
    p.add_argument(
        "--points",
        type=str,
        default="10,20,30,50,100,150,200,300",
        help="comma-separated point counts",
    )
    p.add_argument("--variances", type=str, default="0.1,0.5", help="pixel noise variances (px²)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("reproduce_out/registration_study"))
    p.add_argument("--workers", type=int, default=None,
                   help="cells run at once on host threads (default: CPU cores, at most 4; "
                        "one when the trials are split over several devices)")  # fmt: skip
    add_device_arguments(p)
    p.add_argument("--no-progress", action="store_true")


def _checked(args) -> tuple[tuple[int, ...], tuple[float, ...]]:
    """The point counts and variances, or a `CommandError` naming the bad option."""
    if args.trials < 2:
        raise CommandError(f"--trials must be at least 2, got {args.trials}")
    if args.workers is not None and args.workers < 1:
        raise CommandError(f"--workers must be at least 1, got {args.workers}")
    try:
        points = tuple(int(x) for x in args.points.split(","))
    except ValueError:
        raise CommandError(f"--points must be comma-separated ints, got {args.points!r}") from None
    if any(n < 3 for n in points):
        raise CommandError(f"--points must all be at least 3, got {args.points!r}")
    try:
        variances = tuple(float(x) for x in args.variances.split(","))
    except ValueError:
        raise CommandError(f"--variances must be comma-separated numbers, got "
                           f"{args.variances!r}") from None  # fmt: skip
    if not all(math.isfinite(v) and v > 0 for v in variances):
        raise CommandError(f"--variances must be finite and positive, got {args.variances!r}")
    return points, variances


def run(args: argparse.Namespace) -> dict:
    """Run the study, write figures/tables into `args.out`, return a summary dict."""
    import jax

    points, variances = _checked(args)
    mesh = study_mesh_from(args)
    jax.config.update("jax_enable_x64", True)
    import jax.random as jr

    from ..experiments import is_writer, registration_study, write_registration_tables
    from ..plot import plot_registration_study

    study = registration_study(
        jr.PRNGKey(args.seed),
        num_trials=args.trials,
        point_counts=points,
        pixel_variances=variances,
        workers=args.workers,
        mesh=mesh,
        progress=not args.no_progress and is_writer(),
    )
    devices = 1 if mesh is None else int(mesh.devices.size)
    if not is_writer():  # process 0 writes the folder
        return {"devices": devices}
    files = write_registration_tables(study, args.out) + plot_registration_study(study, args.out)
    summary = {
        "compile_seconds": study.compile_seconds,
        "run_seconds": study.run_seconds,
        "devices": devices,
        "files": [str(f) for f in files],
    }
    (Path(args.out) / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"registration study: compile {study.compile_seconds:.1f} s, run "
          f"{study.run_seconds:.1f} s on {devices} device(s)")  # fmt: skip
    for f in files:
        print(f"  wrote {f}")
    return summary
