r"""Paper B's lab test (§V.B, Table 2) on rendered stereo sequences with exact ground truth.

Each test case renders the camera's stops along the lab circle (`jaxego.sim.render_lab_sequence`,
radius 0.678 m, 10° or 5° steps), runs the whole front end once (SIFT, left–right and temporal
matching) and registers every consecutive pair with each objective (RANSAC, then ML /
Mahalanobis / Euclidean; ICP below 10 matches).

Error statistics (decision: Table 2 does not define its scalar "translation error"): per step,
the estimated camera translation in the earlier frame, $\hat t = -\hat R^T \hat T$, is compared
with the true one. We report the signed error of the step length $|\hat t| - |t|$ (mean, mm;
variance, mm²) — the scalar whose sign the paper's negative means require — together with the
mean error norm $|\hat t - t|$, and the signed error of the rotation angle about the vertical
axis (mean, variance; degrees). "Aver. SIFT No" is the mean number of SIFT keypoints per left
image, "Match SIFT No" the mean number of RANSAC inliers per step, "Worst Match No" its minimum,
"Image Overlap" the mean share of a view's pixels that the next view sees.
"""

import dataclasses
import time
from typing import NamedTuple

import numpy as np

from ..sensors import StereoCamera, bumblebee
from ..sim import RenderedSequence, render_lab_sequence
from ..sim._planar_stereo import LAB_RADIUS_MM
from ..stereo import FeatureParameters, StepParameters, frame_features, stereo_odometry

#: Paper B, Table 2 (mm and degrees): {case: {objective: (trans mean, trans var, rot mean,
#: rot var)}}, with the case's SIFT counts and overlap.
PAPER_B_TABLE_2 = {
    10.0: {
        "euclidean": (9.2, 93.1, -0.03, 0.01),
        "ml": (-3.4, 28.0, 0.01, 0.01),
        "mahalanobis": (4.7, 95.4, -0.01, 0.04),
        "sift": 789,
        "matches": 126,
        "worst": 16,
        "overlap": 0.868,
    },
    5.0: {
        "euclidean": (-7.0, 16.4, -0.03, 0.02),
        "ml": (-3.0, 15.2, -0.02, 0.02),
        "mahalanobis": (-5.2, 27.7, -0.0, 0.01),
        "sift": 786,
        "matches": 191,
        "worst": 42,
        "overlap": 0.913,
    },
}
OBJECTIVES = ("euclidean", "ml", "mahalanobis")


class LabCase(NamedTuple):
    r"""One test case of the rendered lab study.

    Attributes:
        step_deg: rotation per stop, degrees.
        sequence: the `RenderedSequence` (images, true poses, overlaps).
        pixel_variance: keypoint noise variance used, px².
        step_length_error: `{objective: (S,)}` signed step-length errors, mm.
        step_error_norm: `{objective: (S,)}` $|\hat t - t|$, mm.
        yaw_error: `{objective: (S,)}` signed vertical-axis rotation errors, degrees.
        final_position_error: `{objective: float}` position error of the last stop, mm.
        estimated_positions: `{objective: (N, 3)}` estimated camera positions (first frame), mm.
        num_keypoints: `(N,)`; num_inliers: `{objective: (S,)}`; used_icp: `{objective: (S,)}`.
        seconds: `{objective: float}` wall time of each objective's registration pass.
    """

    step_deg: float
    sequence: RenderedSequence
    pixel_variance: float
    step_length_error: dict
    step_error_norm: dict
    yaw_error: dict
    final_position_error: dict
    estimated_positions: dict
    num_keypoints: np.ndarray
    num_inliers: dict
    used_icp: dict
    seconds: dict


def _camera_steps(rotations: np.ndarray, translations: np.ndarray) -> np.ndarray:
    """Camera translation in the earlier frame, $-R^T T$, for $M_t = R M_{t-1} + T$."""
    return -np.einsum("sji,sj->si", rotations, translations)


def _yaw(rotations: np.ndarray) -> np.ndarray:
    """Signed rotation about the camera's y (vertical) axis, degrees."""
    return np.degrees(np.arctan2(rotations[:, 0, 2], rotations[:, 2, 2]))


def lab_case(
    step_deg: float,
    num_frames: int | None = None,
    *,
    camera: StereoCamera | None = None,
    objectives: tuple[str, ...] = OBJECTIVES,
    pixel_variance: float | None = None,
    noise_std: float = 1.0,
    seed: int = 0,
    feature_params: FeatureParameters = FeatureParameters(),
    step_params: StepParameters = StepParameters(),
) -> LabCase:
    """Render one lab test case and register it with every objective.

    Args:
        step_deg: degrees per stop (paper: 10 or 5).
        num_frames: stops (default a full circle, `360 / step_deg + 1`).
        camera: default `bumblebee()` (paper B's camera, 320×240, b = 120 mm).
        objectives: objectives to run.
        pixel_variance: keypoint noise, px² (default: read from the images' epipolar
            residuals, `jaxego.calibration.estimate_pixel_variance`).
        noise_std: grey-level noise of the rendered images.
        seed: image noise seed (RANSAC uses `PRNGKey(seed)`).
        feature_params, step_params: front end and registration settings.
    """
    import jax

    from ..calibration import estimate_pixel_variance

    camera = bumblebee() if camera is None else camera
    num_frames = int(round(360.0 / step_deg)) + 1 if num_frames is None else num_frames
    sequence = render_lab_sequence(camera, step_deg, num_frames, noise_std=noise_std, seed=seed)
    features = frame_features(
        [(f.left, f.right) for f in sequence.frames], feature_params=feature_params
    )
    var = estimate_pixel_variance(features) if pixel_variance is None else float(pixel_variance)
    params = dataclasses.replace(step_params, pixel_variance=var)
    true_motion = np.linalg.inv(sequence.poses[1:]) @ sequence.poses[:-1]  # X_t = M X_{t-1}
    true_steps = _camera_steps(true_motion[:, :3, :3], true_motion[:, :3, 3])
    true_yaw = _yaw(true_motion[:, :3, :3])
    true_positions = (np.linalg.inv(sequence.poses[0]) @ sequence.poses)[:, :3, 3]
    out = {k: {} for k in ("len", "norm", "yaw", "final", "pos", "inl", "icp", "sec")}
    for objective in objectives:
        t0 = time.perf_counter()
        res = stereo_odometry(
            features,
            camera,
            objective=objective,
            feature_params=feature_params,
            step_params=params,
            key=jax.random.PRNGKey(seed),
        )
        rot = np.asarray(res.steps.rotation, np.float64)
        steps = _camera_steps(rot, np.asarray(res.steps.translation, np.float64))
        positions = 1e3 * np.asarray(res.trajectory.positions, np.float64)
        out["sec"][objective] = time.perf_counter() - t0
        out["len"][objective] = np.linalg.norm(steps, axis=1) - np.linalg.norm(true_steps, axis=1)
        out["norm"][objective] = np.linalg.norm(steps - true_steps, axis=1)
        out["yaw"][objective] = _yaw(rot) - true_yaw
        out["final"][objective] = float(np.linalg.norm(positions[-1] - true_positions[-1]))
        out["pos"][objective] = positions
        out["inl"][objective] = np.asarray(res.steps.num_inliers)
        out["icp"][objective] = np.asarray(res.steps.used_icp)
    return LabCase(
        step_deg=float(step_deg),
        sequence=sequence,
        pixel_variance=var,
        step_length_error=out["len"],
        step_error_norm=out["norm"],
        yaw_error=out["yaw"],
        final_position_error=out["final"],
        estimated_positions=out["pos"],
        num_keypoints=np.array([f.num_keypoints for f in features]),
        num_inliers=out["inl"],
        used_icp=out["icp"],
        seconds=out["sec"],
    )


def lab_table_rows(cases: list[LabCase]) -> list[dict]:
    """One row per (case, objective): ours next to paper B's Table 2."""
    rows = []
    for case in cases:
        paper = PAPER_B_TABLE_2.get(case.step_deg)
        for obj in case.step_length_error:
            e, y = case.step_length_error[obj], case.yaw_error[obj]
            row = {
                "step_deg": case.step_deg,
                "objective": obj,
                "steps": len(e),
                "trans_err_mean_mm": float(np.mean(e)),
                "trans_err_var_mm2": float(np.var(e)),
                "trans_err_norm_mean_mm": float(np.mean(case.step_error_norm[obj])),
                "rot_err_mean_deg": float(np.mean(y)),
                "rot_err_var_deg2": float(np.var(y)),
                "final_position_error_mm": case.final_position_error[obj],
                "mean_sift": float(np.mean(case.num_keypoints)),
                "mean_matches": float(np.mean(case.num_inliers[obj])),
                "worst_matches": int(np.min(case.num_inliers[obj])),
                "icp_steps": int(np.sum(case.used_icp[obj])),
                "overlap": float(np.mean(case.sequence.overlaps)),
                "pixel_variance": case.pixel_variance,
            }
            if paper is not None and obj in paper:
                p = paper[obj]
                row.update(paper_trans_mean_mm=p[0], paper_trans_var_mm2=p[1],
                           paper_rot_mean_deg=p[2], paper_rot_var_deg2=p[3])  # fmt: skip
            rows.append(row)
    return rows


def lab_table_markdown(cases: list[LabCase]) -> str:
    """Table 2 as Markdown: ours (rendered) and the paper's (real lab), side by side."""
    lines = [
        "# Paper B Table 2 on rendered lab sequences",
        "",
        f"Camera on a circle of radius {LAB_RADIUS_MM / 1000:.3f} m facing its axis, textured "
        "walls (real photographs), BumbleBee camera (320×240, b = 120 mm). Translation error: "
        "signed step-length error (mm, variance mm²); rotation: signed yaw error (°).",
        "",
    ]
    for case in cases:
        paper = PAPER_B_TABLE_2.get(case.step_deg, {})
        lines += [
            f"## Test case: {case.step_deg:g}° steps ({len(case.sequence.frames)} stops)",
            "",
            "| | ours | paper |",
            "|---|---|---|",
            f"| Aver. SIFT No | {np.mean(case.num_keypoints):.0f} | {paper.get('sift', '–')} |",
        ]
        first = next(iter(case.num_inliers))
        lines += [
            f"| Match SIFT No ({first}) | {np.mean(case.num_inliers[first]):.0f} | "
            f"{paper.get('matches', '–')} |",
            f"| Worst Match No | {np.min(case.num_inliers[first])} | {paper.get('worst', '–')} |",
            f"| Image overlap | {100 * np.mean(case.sequence.overlaps):.1f} % | "
            f"{100 * paper.get('overlap', np.nan):.1f} % |",
            f"| pixel variance (from epipolar residuals) | {case.pixel_variance:.3g} px² | – |",
            "",
            "| objective | trans. mean (mm) | trans. var (mm²) | mean |error| (mm) | rot. mean (°) "
            "| rot. var (°²) | final pos. error (mm) | ICP steps | paper trans. mean / var "
            "| paper rot. mean / var |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for obj in case.step_length_error:
            e, y = case.step_length_error[obj], case.yaw_error[obj]
            p = paper.get(obj)
            ptxt = f"{p[0]:g} / {p[1]:g} | {p[2]:g} / {p[3]:g}" if p else "– | –"
            lines.append(
                f"| {obj} | {np.mean(e):.2f} | {np.var(e):.2f} | "
                f"{np.mean(case.step_error_norm[obj]):.2f} | {np.mean(y):.3f} | {np.var(y):.4f} | "
                f"{case.final_position_error[obj]:.1f} | {int(np.sum(case.used_icp[obj]))} | "
                f"{ptxt} |"
            )
        lines.append("")
    return "\n".join(lines)
