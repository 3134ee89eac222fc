"""`jaxego stereo-odometry DIR`: paper B's stereo odometry over an image folder.

DIR is an EuRoC/ASL folder (`mav0/cam0`, `mav0/cam1` with `sensor.yaml`; rectified with OpenCV
on load) or a folder of rectified pairs (`left/`, `right/`, `calib.txt`, optional `times.txt`).
Writes the trajectory in TUM format (`timestamp x y z qx qy qz qw`, metres; the body frame when
the folder gives the camera's pose in it, as EuRoC's `T_BS` does; first pose = identity) and a
PNG; with `--ground-truth` (TUM) it prints the end-to-end drift and the frame-to-frame RPE.
"""

import argparse
from pathlib import Path

OBJECTIVES = ("ml", "mahalanobis", "euclidean")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("directory", type=Path, help="EuRoC/ASL folder or rectified-pair folder")
    p.add_argument("--output", type=Path, default=None, help="TUM trajectory (default OUT/…)")
    p.add_argument("--objective", choices=OBJECTIVES + ("all",), default="ml")
    p.add_argument("--frames", type=int, default=None, help="only the first N frames")
    p.add_argument("--pixel-variance", type=float, default=None,
                   help="keypoint noise, px² (default: from the epipolar residuals)")  # fmt: skip
    p.add_argument("--max-depth", type=float, default=6000.0, help="farthest point used, mm")
    p.add_argument("--ground-truth", type=Path, default=None, help="TUM ground truth")
    p.add_argument("--out", type=Path, default=Path("reproduce_out/stereo_odometry"))
    p.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> dict:
    import dataclasses

    import jax

    # float64: the per-frame cost is the SIFT front end, and float32 Gauss–Newton on whitened
    # millimetre residuals stalls at its tolerance (an iteration-capped, flagged result)
    jax.config.update("jax_enable_x64", True)

    import numpy as np

    from .. import io, trajectory
    from ..experiments._concurrency import run_concurrently
    from ..pipelines import end_to_end_drift, run_stereo_sequence, sequence_features
    from ..plot import plot_stereo_trajectories
    from ..stereo import StepParameters

    sequence = io.read_stereo_sequence(args.directory)
    if args.frames:
        sequence = sequence.take(slice(0, args.frames))
    cam = sequence.camera
    print(f"{args.directory}: {len(sequence)} stereo pairs, f = {float(cam.focal_px):.1f} px, "
          f"b = {float(cam.baseline):.1f} mm")  # fmt: skip
    features = sequence_features(sequence, progress=not args.no_progress)
    params = dataclasses.replace(StepParameters(), max_depth=args.max_depth)
    objectives = OBJECTIVES if args.objective == "all" else (args.objective,)
    truth = io.read_tum(args.ground_truth) if args.ground_truth else None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary, written = {}, {}

    def run_objective(obj):
        return run_stereo_sequence(
            sequence,
            objective=obj,
            pixel_variance=args.pixel_variance,
            features=features,
            step_params=params,
        )

    # the objectives on host threads at once: each compiles its own step kernel (the
    # objective is static), and XLA's compiles and runs release the GIL
    runs = run_concurrently(run_objective, objectives)
    for obj, run_ in zip(objectives, runs):
        steps = run_.odometry.steps
        inl = np.asarray(steps.num_inliers)
        info = {
            "frames": len(sequence),
            "pixel_variance": run_.pixel_variance,
            "mean_keypoints": float(np.mean(run_.odometry.num_keypoints)),
            "mean_stereo_features": float(np.mean(run_.odometry.num_stereo)),
            "mean_inliers": float(np.mean(inl)),
            "worst_inliers": int(np.min(inl)),
            "icp_steps": int(np.sum(np.asarray(steps.used_icp))),
        }
        print(f"{obj}: σ² = {info['pixel_variance']:.3g} px², {info['mean_keypoints']:.0f} SIFT / "
              f"{info['mean_stereo_features']:.0f} stereo features per frame, "
              f"{info['mean_inliers']:.0f} inliers per step (worst {info['worst_inliers']}), "
              f"{info['icp_steps']} ICP fallbacks")  # fmt: skip
        if truth is not None:
            drift = end_to_end_drift(run_.trajectory, truth)
            i, j = trajectory.associate(run_.trajectory, truth, max_difference=0.02)
            rpe = trajectory.rpe(run_.trajectory.take(i), truth.take(j), delta=1)
            info["drift_m"] = drift.translation
            info["drift_deg"] = drift.rotation_deg
            info["ground_truth_motion_m"] = drift.ground_truth_translation
            info["rpe_rmse_m"] = float(rpe.translation.rmse)
            true_mm = 1e3 * drift.ground_truth_translation
            rpe_mm = 1e3 * info["rpe_rmse_m"]
            print(f"  drift over {drift.num_frames} frames: {1e3 * drift.translation:.2f} mm, "
                  f"{drift.rotation_deg:.3f}° (true motion {true_mm:.2f} mm); "
                  f"frame-to-frame RPE RMSE {rpe_mm:.2f} mm")  # fmt: skip
        if args.output is None:
            path = out / f"trajectory_{obj}.txt"
        elif len(objectives) == 1:
            path = args.output
        else:
            path = args.output.with_name(f"{args.output.stem}_{obj}{args.output.suffix}")
        io.write_tum(path, run_.trajectory)
        written[obj] = run_.trajectory
        summary[obj] = info
        print(f"  wrote {path}")
    span = (float(sequence.timestamps[0]), float(sequence.timestamps[-1]))
    png = plot_stereo_trajectories(written, out / "trajectory.png",
                                   ground_truth=_relative(truth, span),
                                   title=str(args.directory))  # fmt: skip
    print(f"wrote {png}")
    return summary


def _relative(truth, span):
    """Ground truth over the sequence's time `span`, re-based on its first pose there (the
    estimates start at the identity)."""
    if truth is None:
        return None
    import numpy as np

    from ..trajectory import Trajectory

    t = truth.timestamps
    inside = np.nonzero((t >= span[0] - 0.02) & (t <= span[1] + 0.02))[0]
    if len(inside) < 2:
        return None
    truth = truth.take(inside)
    m = np.asarray(truth.matrices(), np.float64)
    return Trajectory.from_matrices(np.linalg.inv(m[0]) @ m, truth.timestamps)
