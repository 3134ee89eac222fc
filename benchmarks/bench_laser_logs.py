"""`jaxego.pipelines.laser_odometry` with default settings on every CARMEN log in a folder.

For each log (every `*.clf*` / `*.log*` under `--data`, default the project's
`../shared/data`): the calibration the pipeline chose, what the scans' steps did, the run
time, the relation errors (all, local ≤ 5 s, rotation) of the estimate and of the raw
odometry where a relations file sits beside the log, the published sequential scan-matching
figure of Kümmerle et al. 2009 where there is one, and the 5 s heading consistency against
the odometry the run used (the calibrated source: `ODOM` interpolated at the scans' times,
or the laser lines' own poses; the largest |Δθ_estimate − Δθ_odometry| over every 5 s span,
and how many spans exceed 20°) — the check for logs without relations. Where the run used
`ODOM` and the laser lines carry poses too, the same check against those poses is printed
beside it: a line pose is the last odometry the logger had, so across a logging gap it is
stale, and the check then measures the line poses, not the estimate.

    python benchmarks/bench_laser_logs.py [--data DIR] [--markdown docs/results/laser-logs.md]
"""

import argparse
import time
from pathlib import Path

import numpy as np

#: Kümmerle et al. 2009, sequential scan matching, absolute translational error (m)
PUBLISHED = {"intel": (0.220, 0.296), "aces": (0.173, 0.614), "fr079": (0.258, 0.427),
             "mit-csail": None, "fr-clinic": None}  # fmt: skip


def heading_consistency(ts, poses, odometry, span=5.0):
    """`(max |Δθ_est − Δθ_odo| over every span (deg), spans beyond 20°)`."""
    th, to = np.unwrap(poses[:, 2]), np.unwrap(odometry[:, 2])
    j = np.clip(np.searchsorted(ts, ts + span), 0, len(ts) - 1)
    d = np.degrees(np.abs((th[j] - th) - (to[j] - to)))
    return float(d.max()), int(np.sum(d > 20.0))


def published(name: str):
    for key, value in PUBLISHED.items():
        if name.startswith(key):
            return value
    return None


def run_log(path: Path, figure: Path | None = None) -> dict:
    from jaxego import io, trajectory
    from jaxego.pipelines import laser_odometry, trajectory_figure

    log = io.read_carmen(path)
    start = time.perf_counter()
    res = laser_odometry(log)
    seconds = time.perf_counter() - start
    raw = log.laser_poses if log.has_line_poses else res.odometry_poses
    worst, jumps = heading_consistency(log.timestamps, res.poses, res.odometry_poses)
    line = None
    if log.has_line_poses and res.calibration.source.kind != "line":
        line = heading_consistency(log.timestamps, res.poses, log.laser_poses)
    health = res.health()
    row = dict(log=path.name, scans=log.num_scans, seconds=seconds,
               ms_per_scan=1e3 * seconds / log.num_scans, heading_max=worst, heading_jumps=jumps,
               heading_line=line,
               source=res.calibration.source.kind, latency=res.calibration.source.latency,
               sigma_mm=1e3 * res.calibration.sigma, mount=res.calibration.mount,
               actions=health["actions"],
               consistency=health["innovation_consistency"]["ratio"])  # fmt: skip
    rel_path = next((p for p in path.parent.glob("*.relations")), None)
    e = None
    if rel_path is not None:
        rel = io.read_relations(rel_path)
        ts = log.timestamps
        inside = (rel.t1 >= ts[0]) & (rel.t1 <= ts[-1]) & (rel.t2 >= ts[0]) & (rel.t2 <= ts[-1])
        rel = rel.take(np.nonzero(inside)[0])
        for name, poses in (("estimate", res.poses), ("odometry", raw)):
            e = trajectory.relation_errors(trajectory.Trajectory.from_se2(poses, ts), rel)
            row[name] = dict(all=float(e.translation.mean), std=float(e.translation.std),
                             local=float(e.local_translation.mean),
                             rotation=float(np.degrees(e.rotation.mean)),
                             local_rotation=float(np.degrees(e.local_rotation.mean)))  # fmt: skip
        e = trajectory.relation_errors(trajectory.Trajectory.from_se2(res.poses, ts), rel)
    if figure is not None:
        kw = {} if e is None else dict(relation_times=np.asarray(rel.t1),
                                       relation_errors=np.asarray(e.translation_errors))  # fmt: skip
        trajectory_figure(figure, res, title=f"{path.name}: laser odometry, defaults", **kw)
        row["figure"] = figure.name
    return row


def markdown(rows: list[dict]) -> str:
    out = ["| log | scans | estimate: all / local (m), rotation (°) | raw odometry: all / local "
           "(m), rotation (°) | published SSM (m) | 5 s heading vs the run's odometry: max (°), "
           "spans > 20° "
           "| run time (ms/scan) |",
           "|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        est = (f"{r['estimate']['all']:.3f} ± {r['estimate']['std']:.3f} / "
               f"{r['estimate']['local']:.4f}, {r['estimate']['rotation']:.2f}"
               if "estimate" in r else "—")  # fmt: skip
        odo = (f"{r['odometry']['all']:.3f} / {r['odometry']['local']:.4f}, "
               f"{r['odometry']['rotation']:.2f}" if "odometry" in r else "—")  # fmt: skip
        pub = published(r["log"])
        pub = f"{pub[0]:.3f} ± {pub[1]:.3f}" if pub else "—"
        line = r.get("heading_line")
        line = f" (line poses: {line[0]:.1f}, {line[1]})" if line else ""
        out.append(f"| {r['log']} | {r['scans']} | {est} | {odo} | {pub} | "
                   f"{r['heading_max']:.1f}, {r['heading_jumps']}{line} | "
                   f"{r['ms_per_scan']:.1f} |")  # fmt: skip
    out += ["", "| log | odometry source | laser σ (mm) | mount (m) | scans matched / fused / "
            "re-matched / odometry | innovation Σ NIS / Σ dof |", "|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        src = "line poses" if r["source"] == "line" else f"ODOM {r['latency']:+.2f} s"
        a = r["actions"]
        out.append(f"| {r['log']} | {src} | {r['sigma_mm']:.1f} | "
                   f"({r['mount'][0]:.3f}, {r['mount'][1]:.3f}) | {a['matched']} / {a['fused']} / "
                   f"{a['rematched']} / {a['odometry']} | {r['consistency']:.2f} |")  # fmt: skip
    return "\n".join(out) + "\n"


def main():
    import jax

    here = Path(__file__).resolve().parents[1]
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=here.parent / "shared" / "data")
    ap.add_argument("--markdown", type=Path, default=None, help="write the tables there too")
    args = ap.parse_args()
    logs = sorted(p for p in args.data.rglob("*") if p.is_file() and ".clf" in p.name
                  and "gfs" not in p.name)  # fmt: skip
    if not logs:
        raise SystemExit(f"no CARMEN logs under {args.data}")
    print(f"jax {jax.__version__}, {jax.devices()[0].device_kind}; {len(logs)} logs")
    rows = []
    for path in logs:
        print(f"== {path}", flush=True)
        fig = None
        if args.markdown:
            stem = path.name.split(".")[0]
            fig = args.markdown.parent / f"laser-logs-{stem}.png"
            fig.parent.mkdir(parents=True, exist_ok=True)
        rows.append(run_log(path, fig))
        print(markdown(rows[-1:]), flush=True)
    table = markdown(rows)
    print(table)
    if args.markdown:
        head = ("# Laser odometry on real logs\n\nWritten by `benchmarks/bench_laser_logs.py` "
                "(default settings on every log; relations where the data has them).\n\n")  # fmt: skip
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        figures = "".join(f"\n![{r['log']}]({r['figure']})\n" for r in rows if "figure" in r)
        args.markdown.write_text(head + table + figures)


if __name__ == "__main__":
    main()
