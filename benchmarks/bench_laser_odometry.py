"""Paper A on the Intel Research Lab log: relation errors and throughput per method.

Runs `jaxego.pipelines.laser_odometry` over the whole log (13,631 scans) for the proposed
window filter and the two comparison methods, and prints Kümmerle et al.'s translational and
rotational relation errors (all 2,984 relations and the 1,732 local ones, |t2 − t1| ≤ 5 s)
next to the published figures, with the wall time of a second (compiled) run.

    python benchmarks/bench_laser_odometry.py [--scans N] [--methods proposed,...] [--k 1,3,5]
        [--lags ends|all|1,2,6] [--robust auto|off] [--symmetric] [--map-scans N] [--jitter N]
        [--x64]

`--methods` also takes `local_map` (beyond the paper: one match a scan against a local map
of the last `--map-scans` scans, `run_egomotion(method="local_map")`).

`--jitter N` also reruns each proposed setting N times on the log with its odometry poses
moved by 1 µm (seeded Gaussian noise; the robust fit and lattice of the first run reused) and
prints the spread of the relation errors: over 13,631 chained float32 matches, such a change
flips single lattice decisions and moves the all-relation figure by several centimetres, so
two settings are only told apart beyond that spread.

The proposed method's second (timed) run reuses the first run's robust fit, so its time
excludes the pilot run of `calibrate_robust_update`, as it excludes the odometry noise
calibration; the first run's time includes both compile and pilot.
"""

import argparse
import json
import time

import equinox as eqx
import jax
import numpy as np

PUBLISHED = {  # Kümmerle et al. 2009, Intel, absolute translational error (m)
    "sequential scan matching": (0.220, 0.296),
    "RBPF (GMapping, 50 particles)": (0.070, 0.083),
    "graph mapping": (0.031, 0.026),
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scans", type=int, default=None)
    ap.add_argument("--methods", default="proposed,without_kalman,without_uncertainty")
    ap.add_argument("--k", default="5", help="window sizes for the proposed method, e.g. 1,3,5")
    ap.add_argument("--x64", action="store_true")
    ap.add_argument("--json", default=None)
    ap.add_argument("--beam-spacing", default="pi/n", choices=["pi/n", "pi/(n-1)"],
                    help="the FLASER beam step: π/n (1° for 180 beams) or π/(n-1) (both ±90°)")
    ap.add_argument("--refinement", default=None, metavar="PASSES,PHASES",
                    help="the proposed method's refinement (default: the pipeline's)")
    ap.add_argument("--keyframes", default=None, metavar="M,DEG",
                    help="also run the proposed method with these keyframe thresholds")
    ap.add_argument("--lags", default="ends", metavar="ends|all|L1,L2,...",
                    help="the proposed method's match_lags: 'ends' = (1, k + 1) for each k (the "
                         "pipeline's default), 'all' (the paper's k + 1 matches) or lags")
    ap.add_argument("--robust", default="off", choices=["off", "auto"],
                    help="the proposed method's update: Gaussian (off, the pipeline's default) or "
                         "the Student-t update fitted to a Gaussian pilot run (auto)")
    ap.add_argument("--symmetric", action="store_true",
                    help="symmetric matches for the proposed method (both directions, midpoint)")
    ap.add_argument("--map-scans", type=int, default=None, metavar="N",
                    help="the local_map method's map size (default: the pipeline's)")
    ap.add_argument("--jitter", type=int, default=0, metavar="N",
                    help="N reruns of each proposed setting with 1 µm odometry jitter")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", args.x64)
    from jaxego import data, io, trajectory
    from jaxego.cli._laser_odometry import lags_setting, refinement_setting
    from jaxego.pipelines import (
        calibrate_odometry_noise,
        laser_match_lags,
        laser_match_parameters,
        laser_odometry,
    )

    refinement = None if args.refinement is None else refinement_setting(args.refinement)

    log = io.read_carmen(data.intel_log())
    if args.beam_spacing == "pi/(n-1)":
        log = log.with_beam_spacing(np.pi / (log.num_beams - 1))
    step, start = np.degrees(log.bearing_step), np.degrees(log.bearing_min)
    print(f"beam spacing {step:.5f}° from {start:.1f}°")
    rel = io.read_relations(data.intel_relations())
    if args.scans:
        log = log.take(slice(0, args.scans))
    t0 = time.perf_counter()
    noise = calibrate_odometry_noise(log)
    print(f"odometry noise calibrated in {time.perf_counter() - t0:.1f} s:",
          {k: round(float(v), 6) for k, v in vars(noise).items()})  # fmt: skip
    rows = {"odometry": log.laser_poses}
    times = {}
    jitter_runs = {}
    ts_all = log.timestamps
    rel_all = rel.take(np.nonzero((rel.t1 >= ts_all[0]) & (rel.t2 <= ts_all[-1])
                                  & (rel.t2 >= ts_all[0]) & (rel.t1 <= ts_all[-1]))[0])  # fmt: skip
    runs = [(m, 1) for m in args.methods.split(",") if m != "proposed"]
    if "proposed" in args.methods.split(","):
        runs = [("proposed", int(k)) for k in args.k.split(",")] + runs
    keyframes = None
    if args.keyframes:
        dist, deg = (float(v) for v in args.keyframes.split(","))
        keyframes = (dist, np.radians(deg))
        runs += [("proposed+keyframes", int(k)) for k in args.k.split(",")]
    for method, k in runs:
        name = method if k == 1 else f"{method} (k = {k})"
        kw = {}
        if refinement and method.startswith("proposed"):
            kw["params"] = laser_match_parameters(*refinement)
            name = f"{name} (refinement {args.refinement})"
        if method.startswith("proposed"):
            kw["match_lags"] = laser_match_lags(lags_setting(args.lags), k)
            if kw["match_lags"] is not None:
                name = f"{name} (lags {kw['match_lags']})"
        if method.startswith("proposed") and args.symmetric:
            kw["symmetric"] = True
            name = f"{name} (symmetric)"
        if method.startswith("proposed"):
            kw["robust"] = "auto" if args.robust == "auto" else None
            if args.robust == "auto":
                name = f"{name} (Student-t)"
        if method == "local_map" and args.map_scans is not None:
            kw["map_scans"] = args.map_scans
            name = f"{name} (map of {args.map_scans} scans)"
        if method == "proposed+keyframes":
            method, kw = "proposed", {**kw, "keyframes": keyframes}
            name = f"proposed (k = {k}, keyframes {args.keyframes})"
        first = laser_odometry(log, noise=noise, method=method, k=k, **kw)
        if first.robust is not None:
            kw["robust"] = first.robust
            print(f"{name}: robust fit ν = {first.robust.dof:.3f}, c = {first.robust.scale:.3f} "
                  f"({first.robust.num_observations} innovations)")
        second = laser_odometry(log, noise=noise, method=method, k=k,
                                lattice_shape=first.lattice_shape, **kw)  # fmt: skip
        rows[name] = second.poses
        times[name] = (first.seconds, second.seconds)
        if (method.startswith("proposed") or method == "local_map") and args.jitter:
            spread = []
            for seed in range(1, args.jitter + 1):
                rng = np.random.default_rng(seed)
                moved = log.laser_poses + np.c_[rng.normal(0.0, 1e-6, (log.num_scans, 2)),
                                                np.zeros(log.num_scans)]  # fmt: skip
                jittered = eqx.tree_at(lambda g: g.laser_poses, log, moved)
                run = laser_odometry(jittered, noise=noise, method=method, k=k,
                                     lattice_shape=first.lattice_shape, **kw)  # fmt: skip
                e = trajectory.relation_errors(
                    trajectory.Trajectory.from_se2(run.poses, ts_all), rel_all
                )  # fmt: skip
                spread.append(float(e.translation.mean))
                print(f"  jitter seed {seed}: all relations {spread[-1]:.3f} m, rotation "
                      f"{np.degrees(float(e.rotation.mean)):.2f}°, local "
                      f"{float(e.local_translation.mean):.4f} m", flush=True)
            e0 = trajectory.relation_errors(trajectory.Trajectory.from_se2(second.poses, ts_all),
                                            rel_all)  # fmt: skip
            spread.append(float(e0.translation.mean))
            print(f"{name}: all relations over {len(spread)} runs (unjittered last): mean "
                  f"{np.mean(spread):.3f} m, std {np.std(spread, ddof=1):.3f}, range "
                  f"{min(spread):.3f}–{max(spread):.3f}", flush=True)
            jitter_runs[name] = spread
        per_scan = 1e3 * second.seconds / log.num_scans
        c = second.innovation_consistency()
        nis = (f", NIS: Σ/Σ dof {c.ratio:.2f}, median χ² probability {c.median_probability:.2f}, "
               f"{100 * c.fraction_beyond_99:.1f} % beyond 0.99") if method == "proposed" else ""
        print(f"{name}: first run {first.seconds:.1f} s, compiled run {second.seconds:.1f} s "
              f"({per_scan:.2f} ms/scan), {first.lattice_shape}{nis}")
    ts = log.timestamps
    inside = (rel.t1 >= ts[0]) & (rel.t2 <= ts[-1]) & (rel.t2 >= ts[0]) & (rel.t1 <= ts[-1])
    rel = rel.take(np.nonzero(inside)[0])
    out = {}
    print(f"\n{len(rel)} relations; translation (m) mean ± std [max], rotation (deg) mean ± std")
    print("| method | all: translation | all: rotation | local: translation | local: rotation |")
    print("|---|---|---|---|---|")
    for name, poses in rows.items():
        e = trajectory.relation_errors(trajectory.Trajectory.from_se2(poses, ts), rel)
        f = lambda s, scale=1.0: f"{scale * float(s.mean):.3f} ± {scale * float(s.std):.3f}"  # noqa: E731
        deg = 180 / np.pi
        print(f"| {name} | {f(e.translation)} [{float(e.translation.max):.2f}] | "
              f"{f(e.rotation, deg)} | {f(e.local_translation)} | "
              f"{f(e.local_rotation, deg)} |")
        out[name] = {"all": e.translation.as_dict(), "all_rotation": e.rotation.as_dict(),
                     "local": e.local_translation.as_dict(),
                     "local_rotation": e.local_rotation.as_dict(),
                     "seconds": times.get(name),
                     "jitter_all_translation": jitter_runs.get(name)}  # fmt: skip
    for name, (m, s) in PUBLISHED.items():
        print(f"| {name} (published) | {m:.3f} ± {s:.3f} | – | – | – |")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
