"""`jaxego laser-odometry LOG`: laser odometry over a CARMEN log, with one default.

Writes into `--out` (default `reproduce_out/laser_odometry`, or the folder of `--output`):

- the trajectory in TUM format (`ipc_timestamp x y z qx qy qz qw`, metres; `--output`),
- `scans.csv`: per scan, what its step did (`matched`, `fused`, `rematched`, `odometry`),
  the match's result and diagnostics,
- `summary.json`: the calibration, the counts of each action and where, the reader's
  reports (with line numbers), the innovation consistency and, with `--relations`, the
  relation errors of the estimate and the odometry,
- `trajectory.png`: the estimate over the odometry (and the relation errors over time).

Every input is checked before any work starts. Each file is written whole or not at all, and
a run's files replace the previous run's together. An interrupted run keeps its progress in
`OUT/.checkpoint`: the same command continues from the last finished chunk. Without LOG it
runs on the vendored Intel Research Lab log and its relations.
"""

import argparse
import csv
import io as _io
import json
import os
from pathlib import Path

from ._errors import CommandError

METHODS = ("local_map", "proposed", "without_kalman", "without_uncertainty")
OUTPUTS = ("trajectory.txt", "scans.csv", "summary.json", "trajectory.png")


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


def lags_setting(text: str) -> tuple[int, ...] | str:
    """`--lags` text → `window_match_lags`' spec: `"ends"` and `"all"` as they are, `"1,6"` →
    `(1, 6)` (raises `argparse.ArgumentTypeError` for anything else)."""
    if text in ("ends", "all"):
        return text
    return _numbers(text, int, "'ends', 'all' or comma-separated lags (e.g. 1,6)")


def positive_int(text: str) -> int:
    """An integer ≥ 1 (argparse type)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", nargs="?", type=Path, default=None,
                   help="CARMEN log (.clf/.log, .gz/.bz2); default: the Intel log")  # fmt: skip
    p.add_argument("--relations", type=Path, default=None, help="Kümmerle relations file")
    p.add_argument("--output", type=Path, default=None,
                   help="the TUM trajectory (default OUT/trajectory.txt)")  # fmt: skip
    p.add_argument("--out", type=Path, default=None,
                   help="folder of the other outputs (default: --output's folder, else "
                        "reproduce_out/laser_odometry)")  # fmt: skip
    p.add_argument("--method", choices=METHODS, default="local_map",
                   help="local_map (default: scan-to-local-map matching with failure "
                        "handling), proposed (paper A's window filter), or the paper's "
                        "comparison methods")  # fmt: skip
    p.add_argument("--k", type=positive_int, default=5,
                   help="the window of proposed and without_kalman (default 5, the paper's)")  # fmt: skip
    p.add_argument("--lags", type=str, default=None, metavar="ends|all|L1,L2,...",
                   help="the proposed method's matches: 'ends' (default: the newest and the "
                        "oldest scan), 'all' (the paper's k + 1), or lags such as 1,2,6")  # fmt: skip
    p.add_argument("--map-scans", type=positive_int, default=None, metavar="N",
                   help="scans in the local_map method's map (default 26)")  # fmt: skip
    p.add_argument("--scans", type=int, default=None, metavar="N",
                   help="only the first N scans (N >= 2)")  # fmt: skip
    p.add_argument("--on-error", choices=("raise", "skip"), default="raise",
                   help="a corrupt line of the log: stop with its line number (default) or "
                        "leave it out and report it")  # fmt: skip
    p.add_argument("--chunk", type=positive_int, default=512, help="scans per compiled chunk")
    p.add_argument("--fresh", action="store_true",
                   help="ignore the progress of an interrupted run and start again")  # fmt: skip
    p.add_argument("--x64", action="store_true", help="float64 (default: JAX's, float32)")
    p.add_argument("--no-progress", action="store_true")


def _plan(args) -> dict:
    """Every check of the command line and its files, before any work; the paths to use."""
    from .. import data

    log_path, rel_path = args.log, args.relations
    if log_path is None:
        log_path = data.intel_log()
        rel_path = data.intel_relations() if rel_path is None else rel_path
    if args.scans is not None and args.scans < 2:
        raise CommandError(f"--scans must be at least 2, got {args.scans}")
    if args.method != "proposed" and args.lags is not None:
        raise CommandError("--lags needs --method proposed")
    if args.method != "local_map" and args.map_scans is not None:
        raise CommandError("--map-scans needs --method local_map")
    try:
        method = _method(args)
    except argparse.ArgumentTypeError as err:
        raise CommandError(f"--lags: {err}") from None
    except ValueError as err:
        raise CommandError(str(err)) from None
    if rel_path is not None and not Path(rel_path).is_file():
        raise CommandError(f"{rel_path}: no such relations file")
    if args.output is not None and not args.output.parent.is_dir():
        raise CommandError(f"--output {args.output}: the folder {args.output.parent} does not "
                           "exist")  # fmt: skip
    out = args.out or (args.output.parent if args.output is not None
                       else Path("reproduce_out/laser_odometry"))  # fmt: skip
    if out.exists() and not out.is_dir():
        raise CommandError(f"--out {out}: is a file, not a folder")
    return dict(log=Path(log_path), relations=rel_path, out=out, method=method,
                output=args.output or out / "trajectory.txt")  # fmt: skip


def _method(args):
    """The `run_egomotion` method the options name (`ValueError` for options that do not
    fit it)."""
    from ..filtering import LocalMap, WindowFilter, WithoutKalman, egomotion_method
    from ..pipelines import window_match_lags

    if args.method == "proposed":
        lags = window_match_lags(lags_setting(args.lags or "ends"), args.k)
        try:
            return WindowFilter(k=args.k, match_lags=lags)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None
    if args.method == "without_kalman":
        return WithoutKalman(k=args.k)
    if args.method == "local_map" and args.map_scans is not None:
        return LocalMap(map_scans=args.map_scans)
    return egomotion_method(args.method)


def _write_atomic(path: Path, data: bytes | str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data.encode() if isinstance(data, str) else data)
    os.replace(tmp, path)


def run(args: argparse.Namespace) -> dict:
    plan = _plan(args)
    import jax

    if args.x64:  # never switch x64 off for a caller that turned it on
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    from .. import io, trajectory
    from ..pipelines import laser_odometry, trajectory_figure

    log = io.read_carmen(plan["log"], on_error=args.on_error)
    relations = io.read_relations(plan["relations"]) if plan["relations"] else None
    for r in log.reports:
        print(f"{plan['log']}: {r}")
    if args.scans:
        log = log.take(slice(0, min(args.scans, log.num_scans)))
    if log.num_scans < 2:
        raise CommandError(f"{plan['log']}: {log.num_scans} scan(s): nothing to match")
    counts = ", ".join(f"{n} × {c} beams" for c, n in log.beam_counts)
    print(f"{plan['log']}: {log.num_scans} {log.message} scans ({counts}), max range "
          f"{log.max_range:.2f} m")  # fmt: skip
    out = plan["out"]
    out.mkdir(parents=True, exist_ok=True)
    checkpoint = out / ".checkpoint"
    if args.fresh:
        checkpoint.unlink(missing_ok=True)
    for name in OUTPUTS:  # never leave a previous run's files beside this run's
        (out / name).unlink(missing_ok=True)
    plan["output"].unlink(missing_ok=True)
    try:
        res = laser_odometry(log, method=plan["method"], chunk_size=args.chunk,
                             progress=not args.no_progress, checkpoint=checkpoint)  # fmt: skip
    except KeyboardInterrupt:
        if checkpoint.is_file():
            print(f"interrupted: progress kept in {checkpoint}; the same command continues")
        raise
    cal = res.calibration
    src = cal.source
    where = "the laser lines" if src.kind == "line" else f"ODOM at {src.latency:+.2f} s"
    print(f"calibrated on {cal.num_matched}/{cal.num_pairs} scan pairs: odometry from {where}, "
          f"laser σ {1e3 * cal.sigma:.1f} mm" + "".join(f"; {n}" for n in cal.notes))  # fmt: skip
    per_scan = 1e3 * res.seconds / log.num_scans
    print(f"{args.method}: {res.seconds:.1f} s ({per_scan:.2f} ms/scan), lattice "
          f"{res.lattice_shape.n_u}×{res.lattice_shape.n_v}×{res.lattice_shape.num_thetas}")  # fmt: skip
    health = res.health()
    acts = health["actions"]
    print("scans: " + ", ".join(f"{n} {a}" for a, n in acts.items()))
    for a, first in health["first_scans"].items():
        if first:
            print(f"  {a} at scans {', '.join(map(str, first))}{' …' if acts[a] > 10 else ''}")
    cons = health["innovation_consistency"]
    if not np.isnan(cons["ratio"]):
        print(f"innovation consistency: Σ NIS / Σ dof {cons['ratio']:.2f} (consistent: 1), "
              f"{100 * cons['fraction_beyond_99']:.1f} % beyond the 99 % level")  # fmt: skip
        if not health["consistent"]:
            print("warning: the innovations are outside their band (0.5–2): the match and "
                  "odometry covariances disagree with the data; treat the covariances with "
                  "care")  # fmt: skip
    summary = {"log": str(plan["log"]), "scans": log.num_scans, "method": args.method,
               "seconds": res.seconds,
               "reader": [dict(line=r.line, kind=r.kind, action=r.action, message=r.message)
                          for r in log.reports],
               "calibration": {"odometry": src.kind, "latency": src.latency,
                               "sigma": cal.sigma, "pairs": cal.num_pairs,
                               "matched": cal.num_matched, "notes": list(cal.notes),
                               "noise": {k: float(v) for k, v in vars(cal.noise).items()}},
               "lattice": [res.lattice_shape.n_u, res.lattice_shape.n_v,
                           res.lattice_shape.num_thetas],
               **health}  # fmt: skip
    traj = trajectory.Trajectory.from_se2(res.poses, res.timestamps)
    rel_times = rel_errors = None
    if relations is not None:
        ts = log.timestamps
        inside = ((relations.t1 >= ts[0]) & (relations.t1 <= ts[-1]) & (relations.t2 >= ts[0])
                  & (relations.t2 <= ts[-1]))  # fmt: skip
        rel = relations.take(np.nonzero(inside)[0])
        deg = 180 / np.pi
        print(f"relation errors ({len(rel)} relations; local: |t2 - t1| <= 5 s)")
        for name, poses in (("odometry", res.odometry_poses), (args.method, res.poses)):
            e = trajectory.relation_errors(trajectory.Trajectory.from_se2(poses, ts), rel)
            print(f"  {name:>20}: all {float(e.translation.mean):.3f} ± "
                  f"{float(e.translation.std):.3f} m (max {float(e.translation.max):.2f}), "
                  f"{deg * float(e.rotation.mean):.2f}°; local "
                  f"{float(e.local_translation.mean):.3f} m, "
                  f"{deg * float(e.local_rotation.mean):.2f}°")  # fmt: skip
            summary[name] = {"all": e.translation.as_dict(), "rotation": e.rotation.as_dict(),
                             "local": e.local_translation.as_dict(),
                             "local_rotation": e.local_rotation.as_dict()}  # fmt: skip
            if name == args.method:
                rel_times, rel_errors = rel.t1, np.asarray(e.translation_errors)
    # every file whole, the summary last (its presence marks a finished run)
    tmp = plan["output"].with_name(f".{plan['output'].name}.tmp")
    io.write_tum(tmp, traj)
    os.replace(tmp, plan["output"])
    report = res.scan_report()
    buf = _io.StringIO()
    w = csv.writer(buf)
    w.writerow(["scan", *report])
    for i in range(log.num_scans):
        w.writerow([i, *(report[k][i] for k in report)])
    _write_atomic(out / "scans.csv", buf.getvalue())
    png = out / ".trajectory.png"
    trajectory_figure(png, res, title=f"{plan['log'].name}: {args.method}",
                      relation_times=rel_times, relation_errors=rel_errors)  # fmt: skip
    os.replace(png, out / "trajectory.png")
    _write_atomic(out / "summary.json", json.dumps(summary, indent=1, default=float))
    print(f"wrote {plan['output']}, {out / 'scans.csv'}, {out / 'summary.json'} and "
          f"{out / 'trajectory.png'}")  # fmt: skip
    return summary
