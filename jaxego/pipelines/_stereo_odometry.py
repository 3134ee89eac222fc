r"""Paper B on an image sequence from disk: front end, registration, body-frame trajectory, drift.

`run_stereo_sequence` is what `jaxego stereo-odometry` runs: stereo features of every frame
(once, shared by the objectives), the keypoint noise read from the images
(`estimate_pixel_variance`, unless given), and frame-to-frame registration with the chosen
objective. When the sequence knows the camera's pose in a body frame (EuRoC's `T_BS`), the
trajectory is expressed in that body frame, $P^B_t = T_{BC}\,P^C_t\,T_{BC}^{-1}$, so that it
compares directly with body-frame ground truth.
"""

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..io import StereoSequence
from ..stereo import (
    FeatureParameters,
    StepParameters,
    StereoFeatures,
    StereoOdometrySolution,
    frame_features,
    stereo_odometry,
)
from ..stereo._features import estimate_pixel_variance
from ..trajectory import Trajectory, associate


class StereoRun(NamedTuple):
    """One objective's run over a sequence.

    Attributes:
        odometry: the `StereoOdometrySolution` (camera-frame trajectory, steps, counts).
        trajectory: the trajectory written out — in the body frame when the sequence has
            `body_from_camera`, else the camera's; first pose = identity; metres.
        pixel_variance: the keypoint noise variance used, px².
    """

    odometry: StereoOdometrySolution
    trajectory: Trajectory
    pixel_variance: float


def sequence_features(
    sequence: StereoSequence,
    *,
    feature_params: FeatureParameters = FeatureParameters(),
    capacity: int = 1024,
    progress: bool = False,
) -> list[StereoFeatures]:
    """Stereo features of every pair of `sequence` (rectified on load)."""
    return frame_features(
        sequence.pairs(),
        disparity_offset=sequence.disparity_offset,
        feature_params=feature_params,
        capacity=capacity,
        progress=progress,
    )


def to_body_frame(trajectory: Trajectory, body_from_camera: np.ndarray | None) -> Trajectory:
    r"""Camera poses relative to the first → body poses $T_{BC} P_t T_{BC}^{-1}$ (metres)."""
    if body_from_camera is None:
        return trajectory
    b = jnp.asarray(body_from_camera, trajectory.positions.dtype)
    mats = b @ trajectory.matrices() @ jnp.linalg.inv(b)
    return Trajectory.from_matrices(mats, trajectory.timestamps)


def run_stereo_sequence(
    sequence: StereoSequence,
    *,
    objective: str = "ml",
    pixel_variance: float | None = None,
    features: list[StereoFeatures] | None = None,
    feature_params: FeatureParameters = FeatureParameters(),
    step_params: StepParameters = StepParameters(),
    capacity: int = 1024,
    progress: bool = False,
) -> StereoRun:
    """Stereo odometry over a `StereoSequence` (see the module docstring).

    Args:
        sequence: from `jaxego.io.read_stereo_sequence` (EuRoC/ASL or rectified pairs).
        objective: `"ml"`, `"mahalanobis"` or `"euclidean"`.
        pixel_variance: keypoint noise variance, px²; None: read from the images' epipolar
            residuals (`calibration.estimate_pixel_variance` of all frames), which replaces `step_params.pixel_variance`.
        features: precomputed `sequence_features` (shared between objectives).
        feature_params, step_params, capacity: see `jaxego.stereo.stereo_odometry`.
        progress: progress bars.
    """
    if features is None:
        features = sequence_features(
            sequence, feature_params=feature_params, capacity=capacity, progress=progress
        )
    if len(features) != len(sequence):
        raise ValueError(f"{len(features)} feature sets for {len(sequence)} frames")
    if pixel_variance is None:
        pixel_variance = estimate_pixel_variance(features)
    if not pixel_variance > 0:
        raise ValueError(f"pixel_variance must be positive; got {pixel_variance}")
    params = dataclasses.replace(step_params, pixel_variance=float(pixel_variance))
    result = stereo_odometry(
        features,
        sequence.camera,
        objective=objective,
        timestamps=sequence.timestamps,
        feature_params=feature_params,
        step_params=params,
        capacity=capacity,
    )
    trajectory = to_body_frame(result.trajectory, sequence.body_from_camera)
    return StereoRun(result, trajectory, float(pixel_variance))


class Drift(NamedTuple):
    """End-to-end drift of an estimate against ground truth over the associated frames.

    Attributes:
        translation: $|t_{est} - t_{gt}|$ of the relative pose first → last frame, metres.
        rotation_deg: angle of $R_{gt}^T R_{est}$ of that relative pose, degrees.
        ground_truth_translation: length of the true relative translation, metres.
        num_frames: associated frames.
    """

    translation: float
    rotation_deg: float
    ground_truth_translation: float
    num_frames: int


def end_to_end_drift(
    estimate: Trajectory, ground_truth: Trajectory, *, max_difference: float = 0.02
) -> Drift:
    """Drift of `estimate` over the frames it shares (by timestamp) with `ground_truth`."""
    i_est, i_gt = associate(estimate, ground_truth, max_difference=max_difference)
    if len(i_est) < 2:
        raise ValueError("fewer than two frames associate between estimate and ground truth")
    e = np.asarray(estimate.matrices(), np.float64)[i_est]
    g = np.asarray(ground_truth.matrices(), np.float64)[i_gt]
    rel_e = np.linalg.inv(e[0]) @ e[-1]
    rel_g = np.linalg.inv(g[0]) @ g[-1]
    d_rot = rel_g[:3, :3].T @ rel_e[:3, :3]
    angle = np.degrees(np.arccos(np.clip((np.trace(d_rot) - 1.0) / 2.0, -1.0, 1.0)))
    return Drift(
        translation=float(np.linalg.norm(rel_e[:3, 3] - rel_g[:3, 3])),
        rotation_deg=float(angle),
        ground_truth_translation=float(np.linalg.norm(rel_g[:3, 3])),
        num_frames=len(i_est),
    )
