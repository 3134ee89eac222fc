"""`jaxego laser-odometry LOG`: paper A's estimator over a CARMEN laser log.

Writes the trajectory in TUM format (`ipc_timestamp x y z qx qy qz qw`, metres, one line per
scan), a PNG of odometry vs estimate, and — with `--relations` — prints the Kümmerle et al.
relation errors. Without LOG it runs on the vendored Intel Research Lab log and its relations.
"""

import argparse
import json
from pathlib import Path

METHODS = ("proposed", "local_map", "without_kalman", "without_uncertainty")


def _numbers(text: str, kind, expected: str, count: int | None = None) -> tuple:
    """Comma-separated numbers of `kind` (exactly `count` of them when given), or an
    `argparse.ArgumentTypeError` that says what was `expected`."""
    try:
        values = tuple(kind(v) for v in text.split(","))
    except ValueError:
        values = None
    if values is None or (count is not None and len(values) != count):
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
    return values


def refinement_setting(text: str) -> tuple[int, int]:
    """`"PASSES,PHASES"` → `(passes, phases)` for `laser_match_parameters` (argparse type)."""
    passes, phases = _numbers(text, int, "PASSES,PHASES (two integers, e.g. 4,5)", 2)
    if passes < 0 or phases < 1:
        raise argparse.ArgumentTypeError(f"need PASSES >= 0 and PHASES >= 1, got {text!r}")
    return passes, phases


def lags_setting(text: str) -> tuple[int, ...] | str:
    """`--lags` text → `laser_match_lags`' spec: `"ends"` and `"all"` as they are, `"1,6"` →
    `(1, 6)` (raises `argparse.ArgumentTypeError` for anything else)."""
    if text in ("ends", "all"):
        return text
    return _numbers(text, int, "'ends', 'all' or comma-separated lags (e.g. 1,6)")


def robust_setting(text: str) -> str | tuple[float, float] | None:
    """`--robust` text → `laser_odometry(robust=...)`: `"auto"`, `"off"` → `None`, or
    `"NU,C"` → `(ν, c)` with ν > 0 and c > 0 (raises `argparse.ArgumentTypeError`)."""
    if text in ("auto", "off"):
        return None if text == "off" else text
    dof, scale = _numbers(text, float, "'auto', 'off' or NU,C (e.g. 2.5,0.5)", 2)
    if not (dof > 0 and 0 < scale < float("inf")):
        raise argparse.ArgumentTypeError(f"need NU > 0 and a finite C > 0, got {text!r}")
    return dof, scale


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", nargs="?", type=Path, default=None,
                   help="CARMEN log (.clf/.log, .gz/.bz2); default: the Intel log")  # fmt: skip
    p.add_argument("--output", type=Path, default=None, help="TUM trajectory (default OUT/…)")
    p.add_argument("--relations", type=Path, default=None, help="Kümmerle relations file")
    p.add_argument("--k", type=int, default=5, help="window size (default 5, the paper's)")
    p.add_argument("--lags", type=str, default="ends", metavar="ends|all|L1,L2,...",
                   help="which of the window's k + 1 matches to compute: 'ends' (default: the "
                        "newest and the oldest scan, 2 matches a scan), 'all' (the paper's "
                        "k + 1), or lags such as 1,2,6")  # fmt: skip
    p.add_argument("--robust", type=robust_setting, default=None, metavar="off|auto|NU,C",
                   help="the window filter's update: 'off' (default: the paper's Gaussian "
                        "filter), 'auto' (a Student-t model fitted to a Gaussian pilot run "
                        "over the first 3000 scans) or a given Student-t NU,C")  # fmt: skip
    p.add_argument("--method", choices=METHODS, default="proposed",
                   help="proposed (paper A's window filter, default), local_map (beyond the "
                        "paper: one match a scan against the last --map-scans scans fused; "
                        "the most accurate on Intel), or the paper's comparison methods")  # fmt: skip
    p.add_argument("--map-scans", type=int, default=None, metavar="N",
                   help="scans in the local_map method's map (default 26, chosen in "
                        "simulation)")  # fmt: skip
    p.add_argument("--symmetric", action="store_true",
                   help="symmetric matches (each pair matched both ways, the midpoint; ~1.7x "
                        "the run time; proposed method)")  # fmt: skip
    p.add_argument("--keyframes", type=str, default=None, metavar="METRES,DEGREES",
                   help="a scan enters the window only after moving this far from the last "
                        "keyframe (e.g. 0.2,10); default every scan")  # fmt: skip
    p.add_argument("--refinement", type=refinement_setting, default=None, metavar="PASSES,PHASES",
                   help="refinement passes of a 3 x 3 x PHASES lattice per match (default 4,5, "
                        "chosen by numerical convergence; 1,2 is ~3x faster, coarser)")  # fmt: skip
    p.add_argument("--scans", type=int, default=None, help="only the first N scans")
    p.add_argument("--chunk", type=int, default=1024, help="scans per compiled chunk")
    p.add_argument("--x64", action="store_true", help="float64 (default: JAX's, float32)")
    p.add_argument("--out", type=Path, default=Path("reproduce_out/laser_odometry"))
    p.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> dict:
    import jax

    if args.x64:  # never switch x64 off for a caller that turned it on
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    from .. import data, io, trajectory
    from ..pipelines import (
        laser_match_lags,
        laser_match_parameters,
        laser_odometry,
        write_trajectory_png,
    )

    log_path, rel_path = args.log, args.relations
    if log_path is None:
        log_path = data.intel_log()
        rel_path = data.intel_relations() if rel_path is None else rel_path
    log = io.read_carmen(log_path, on_error="skip")
    if log.skipped_lines:
        print(f"skipped {log.skipped_lines} corrupt or inconsistent lines")
    if args.scans:
        log = log.take(slice(0, args.scans))
    print(f"{log_path}: {log.num_scans} {log.message} scans of {log.num_beams} beams, "
          f"max range {log.max_range:.2f} m")  # fmt: skip
    keyframes = None
    if args.keyframes:
        dist, deg = (float(v) for v in args.keyframes.split(","))
        keyframes = (dist, np.radians(deg))
    params = laser_match_parameters(*(args.refinement or ()))
    try:
        lags = laser_match_lags(lags_setting(args.lags), args.k, args.method)
    except (argparse.ArgumentTypeError, ValueError) as e:
        raise SystemExit(f"jaxego laser-odometry: error: --lags: {e}") from None
    if args.symmetric and args.method != "proposed":
        raise SystemExit("jaxego laser-odometry: error: --symmetric needs --method proposed")
    if args.map_scans is not None and (args.method != "local_map" or args.map_scans < 1):
        raise SystemExit("jaxego laser-odometry: error: --map-scans needs --method local_map "
                         "and N >= 1")  # fmt: skip
    res = laser_odometry(log, method=args.method, k=args.k, chunk_size=args.chunk, params=params,
                         keyframes=keyframes, match_lags=lags, robust=args.robust,
                         symmetric=args.symmetric, map_scans=args.map_scans,
                         progress=not args.no_progress)  # fmt: skip
    per_scan = 1e3 * res.seconds / log.num_scans
    print(f"{args.method}: {res.seconds:.1f} s with compilation ({per_scan:.2f} ms/scan), "
          f"lattice {res.lattice_shape}")  # fmt: skip
    consistency = res.innovation_consistency()
    if res.robust is not None:
        print(f"robust update: Student-t nu = {res.robust.dof:.3f}, c = {res.robust.scale:.3f}"
              + (f" (fitted to {res.robust.num_observations} innovations)"
                 if res.robust.num_observations else ""))  # fmt: skip
    if args.method == "proposed":
        print(f"filter consistency ({consistency.num_updates} updates; consistent: 1, 0.5, 1 %): "
              f"sum NIS / sum dof {consistency.ratio:.2f}, median chi2 probability "
              f"{consistency.median_probability:.2f}, beyond the 99 % quantile "
              f"{100 * consistency.fraction_beyond_99:.1f} %")  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    traj = trajectory.Trajectory.from_se2(res.poses, res.timestamps)
    output = args.output or out / "trajectory.txt"
    io.write_tum(output, traj)
    png = out / "trajectory.png"
    write_trajectory_png(png, res, title=f"{Path(log_path).name}: {args.method}")
    print(f"wrote {output} and {out / 'trajectory.png'}")
    refine = params.refinement_shape
    summary = {"log": str(log_path), "scans": log.num_scans, "method": args.method,
               "seconds": res.seconds, "k": args.k,
               "innovation_consistency": consistency._asdict(),
               "match_lags": list(lags) if lags else None, "symmetric": args.symmetric,
               "map_scans": args.map_scans,
               "robust": None if res.robust is None else res.robust._asdict(),
               "refinement": [params.refinement_passes, refine.theta_phases if refine else 0],
               "noise": {k: float(v) for k, v in vars(res.noise).items()}}  # fmt: skip
    if rel_path is not None:
        rel = io.read_relations(rel_path)
        ts = log.timestamps
        inside = (rel.t1 >= ts[0]) & (rel.t1 <= ts[-1]) & (rel.t2 >= ts[0]) & (rel.t2 <= ts[-1])
        rel = rel.take(np.nonzero(inside)[0])
        deg = 180 / np.pi
        print(f"relation errors ({len(rel)} relations; local: |t2 - t1| <= 5 s)")
        for name, poses in (("odometry", log.laser_poses), (args.method, res.poses)):
            e = trajectory.relation_errors(trajectory.Trajectory.from_se2(poses, ts), rel)
            print(f"  {name:>20}: all {float(e.translation.mean):.3f} ± "
                  f"{float(e.translation.std):.3f} m (max {float(e.translation.max):.2f}), "
                  f"{deg * float(e.rotation.mean):.2f} ± {deg * float(e.rotation.std):.2f}°; "
                  f"local {float(e.local_translation.mean):.3f} ± "
                  f"{float(e.local_translation.std):.3f} m, "
                  f"{deg * float(e.local_rotation.mean):.2f}°")  # fmt: skip
            summary[name] = {"all": e.translation.as_dict(), "rotation": e.rotation.as_dict(),
                             "local": e.local_translation.as_dict(),
                             "local_rotation": e.local_rotation.as_dict()}  # fmt: skip
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary
