r"""Stereo visual odometry by frame-to-frame registration (paper B §V, end to end).

Per frame: stereo features of the rectified pair (`stereo_features`), temporal matches with the
previous frame (`match_features`), then one compiled step (`stereo_step`): triangulate both
frames with the stereo error model (first-order covariances), RANSAC on the 3D
correspondences, and registration of the inliers with the chosen objective — or, when fewer
than `min_matches` inliers remain, point-to-plane ICP on the two frames' dense stereo clouds,
started from RANSAC's hypothesis or the previous step's motion (paper B: "if the number of
matched SIFT features is less than 10, we should use the Iterative Closest Point algorithm
directly on the 3D points"); its motion and covariance are the step's (the objective plays no
part there: nearest neighbours are not corresponding points).

The registration gives $M_t = R M_{t-1} + T$ (points of frame $t-1$ into frame $t$), so the
camera pose composes on SE(3) as $P_t = P_{t-1}\,[R\,|\,T]^{-1}$ (paper B's eq. 16 written
properly). Features are padded to a static `capacity` so that one compiled step serves the whole
sequence.
"""

from collections.abc import Iterable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from .._results import RESULTS
from ..registration import AbstractRegistrationSolver, register
from ..sensors import StereoCamera
from ..trajectory import Trajectory
from ._features import FeatureParameters, StereoFeatures, match_features, stereo_features
from ._icp import icp
from ._ransac import CHI2_3DOF_999, ransac_rigid


class StepParameters(eqx.Module):
    r"""Settings of the compiled registration step (unit: that of the camera baseline).

    Attributes:
        pixel_variance: variance of each pixel coordinate of a stereo feature, px².
        min_depth, max_depth: depth range of usable points (paper B's lab test: ≤ 4 m).
        ransac_threshold: inlier gate on $v^T S^{-1} v$ (χ², 3 dof).
        icp_max_distance: largest ICP pair distance.
        num_hypotheses, ransac_refits, icp_iterations: static sizes.
        min_matches: fewer RANSAC inliers than this ⇒ ICP (paper B: 10).
    """

    pixel_variance: float | Float[Array, ""] = 0.5
    min_depth: float | Float[Array, ""] = 300.0
    max_depth: float | Float[Array, ""] = 6000.0
    ransac_threshold: float | Float[Array, ""] = CHI2_3DOF_999
    icp_max_distance: float | Float[Array, ""] = 150.0
    num_hypotheses: int = eqx.field(static=True, default=256)
    ransac_refits: int = eqx.field(static=True, default=2)
    icp_iterations: int = eqx.field(static=True, default=30)
    min_matches: int | Int[Array, ""] = 10


class StereoStep(eqx.Module):
    r"""One frame-to-frame motion estimate (fields gain a leading axis when stacked).

    Attributes:
        rotation, translation: $M_t = R M_{t-1} + T$.
        covariance: `(6, 6)` covariance of the registration, $(\delta T, \delta\omega)$.
        num_matches: valid temporal matches entering RANSAC.
        num_inliers: RANSAC inliers (or accepted ICP pairs when `used_icp`).
        used_icp: the ICP fallback ran.
        residual: RMS registration residual (ICP: RMS point-to-plane distance).
        result: the registration's `RESULTS` code (ICP: `too_few_points` below six pairs).
    """

    rotation: Float[Array, "3 3"]
    translation: Float[Array, "3"]
    covariance: Float[Array, "6 6"]
    num_matches: Int[Array, ""]
    num_inliers: Int[Array, ""]
    used_icp: Bool[Array, ""]
    residual: Float[Array, ""]
    result: RESULTS


def _usable(camera, pixels, mask, params):
    points, cov = camera.triangulate(pixels, params.pixel_variance)
    ok = mask & camera.valid_disparity(pixels)
    ok &= (points[:, 2] >= params.min_depth) & (points[:, 2] <= params.max_depth)
    return points, cov, ok


def stereo_step(
    camera: StereoCamera,
    matched_previous: Float[Array, "n 3"],
    matched_current: Float[Array, "n 3"],
    match_mask: Bool[Array, " n"],
    cloud_previous: Float[Array, "n 3"],
    cloud_previous_mask: Bool[Array, " n"],
    cloud_current: Float[Array, "n 3"],
    cloud_current_mask: Bool[Array, " n"],
    key: PRNGKeyArray,
    params: StepParameters = StepParameters(),
    prior_rotation: Float[Array, "3 3"] | None = None,
    prior_translation: Float[Array, "3"] | None = None,
    *,
    objective: str = "ml",
    solver: "str | AbstractRegistrationSolver | None" = None,
) -> StereoStep:
    r"""Motion between two stereo frames from matched pixel triples (pure; jit/vmap).

    Args:
        camera: the rectified `StereoCamera`.
        matched_previous, matched_current: `(n, 3)` matched pixel triples $(u_l, v, u_r)$ at
            $t-1$ and $t$ (padded to `n`, static).
        match_mask: `(n,)` valid matches.
        cloud_previous, cloud_current: `(n, 3)` pixel triples of each frame's stereo cloud
            (dense, `StereoFeatures.cloud`, or the features themselves) for ICP.
        cloud_previous_mask, cloud_current_mask: their valid entries.
        key: PRNG key of RANSAC.
        params: `StepParameters`.
        prior_rotation, prior_translation: start of ICP when RANSAC has fewer than three
            inliers (default identity; the host loop passes the previous step's motion — a
            constant-velocity prior).
        objective: `"ml"`, `"mahalanobis"` or `"euclidean"` (static).
        solver: registration solver (static; see `jaxego.register`).

    Returns:
        `StereoStep` (finite values and a non-successful `result` when nothing can be estimated).
    """
    src, src_cov, ok_src = _usable(camera, matched_previous, match_mask, params)
    dst, dst_cov, ok_dst = _usable(camera, matched_current, match_mask, params)
    matched = ok_src & ok_dst
    ransac = ransac_rigid(
        src,
        dst,
        src_cov,
        dst_cov,
        matched,
        key,
        num_hypotheses=params.num_hypotheses,
        threshold=params.ransac_threshold,
        refits=params.ransac_refits,
    )
    use_icp = ransac.num_inliers < params.min_matches

    eye = jnp.eye(3, dtype=src.dtype)
    r_prior = eye if prior_rotation is None else prior_rotation
    t_prior = jnp.zeros(3, src.dtype) if prior_translation is None else prior_translation

    def from_ransac():
        sol = register(
            src,
            dst,
            src_cov,
            dst_cov,
            objective=objective,
            solver=solver,
            mask=ransac.inliers,
            throw=False,
        )
        return (sol.rotation, sol.translation, sol.covariance, sol.residual, sol.result,
                ransac.num_inliers)  # fmt: skip

    def from_icp():  # paper B: too few matches ⇒ ICP on the two stereo clouds
        cloud_p, _, ok_p = _usable(camera, cloud_previous, cloud_previous_mask, params)
        cloud_c, _, ok_c = _usable(camera, cloud_current, cloud_current_mask, params)
        start_ok = ransac.num_inliers >= 3
        fallback = icp(
            cloud_p,
            cloud_c,
            ok_p,
            ok_c,
            jnp.where(start_ok, ransac.rotation, r_prior),
            jnp.where(start_ok, ransac.translation, t_prior),
            max_distance=params.icp_max_distance,
            num_iterations=params.icp_iterations,
        )
        count = jnp.sum(fallback.pairs)
        result = RESULTS.where(count >= 6, RESULTS.successful, RESULTS.too_few_points)
        return (fallback.rotation, fallback.translation, fallback.covariance, fallback.rms,
                result, count)  # fmt: skip

    rotation, translation, covariance, residual, result, count = jax.lax.cond(
        use_icp, from_icp, from_ransac
    )
    return StereoStep(
        rotation=rotation,
        translation=translation,
        covariance=covariance,
        num_matches=jnp.sum(matched),
        num_inliers=count,
        used_icp=use_icp,
        residual=residual,
        result=result,
    )


_stereo_step_jit = eqx.filter_jit(stereo_step)


class StereoOdometrySolution(NamedTuple):
    """A stereo odometry run.

    Attributes:
        trajectory: poses of the (rectified) left camera, first frame = identity, in metres
            (`Trajectory`; the camera's length unit times `metres_per_unit`).
        steps: stacked `StereoStep` of the `N - 1` frame pairs (camera's length unit).
        num_keypoints: `(N,)` SIFT keypoints in each left image.
        num_stereo: `(N,)` stereo features (left keypoints with a right match).
        num_temporal: `(N - 1,)` temporal matches before depth gating and RANSAC.
    """

    trajectory: Trajectory
    steps: StereoStep
    num_keypoints: np.ndarray
    num_stereo: np.ndarray
    num_temporal: np.ndarray


def _pad(pixels: np.ndarray, capacity: int) -> tuple[np.ndarray, np.ndarray]:
    out = np.zeros((capacity, 3))
    # padding: a harmless triple with positive disparity (masked out anyway)
    out[:, 0], out[:, 2] = 1.0, 0.0
    k = min(len(pixels), capacity)
    out[:k] = pixels[:k]
    mask = np.zeros(capacity, bool)
    mask[:k] = True
    return out, mask


def _check_step_parameters(params: StepParameters) -> None:
    """Boundary checks of the traced settings (inside `jit` they would only flag every step)."""
    var = np.asarray(params.pixel_variance)
    if not (np.all(np.isfinite(var)) and np.all(var > 0)):
        raise ValueError(f"pixel_variance must be positive and finite; got {var}")
    lo, hi = float(params.min_depth), float(params.max_depth)
    if not 0 <= lo < hi:
        raise ValueError(f"need 0 <= min_depth < max_depth; got {lo}, {hi}")
    if not float(params.ransac_threshold) > 0 or not float(params.icp_max_distance) > 0:
        raise ValueError("ransac_threshold and icp_max_distance must be positive")


def _cloud_of(features: StereoFeatures) -> np.ndarray:
    """The ICP cloud of a frame: its dense cloud, or its stereo features when it has none."""
    return features.cloud if len(features.cloud) else features.pixels


def _motion_matrix(rotation, translation) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = np.asarray(rotation, np.float64)
    m[:3, 3] = np.asarray(translation, np.float64)
    return m


def frame_features(
    frames: Iterable[tuple[np.ndarray, np.ndarray]],
    *,
    disparity_offset: float = 0.0,
    feature_params: FeatureParameters = FeatureParameters(),
    capacity: int = 1024,
    progress: bool = False,
) -> list[StereoFeatures]:
    """Stereo features of every frame (host-side), $u_r$ corrected by `disparity_offset`.

    At most `capacity` features per frame are kept (the static padding of `stereo_step`), and
    a dense stereo cloud of at most `capacity` points (semi-global matching on a grid) is made
    for the ICP fallback.
    """
    iterator = iter(frames)
    if progress:
        from tqdm.auto import tqdm

        iterator = iter(tqdm(iterator, desc="stereo features", unit="frame"))
    out = []
    for left, right in iterator:
        feats = stereo_features(left, right, feature_params, cloud_points=capacity)
        pixels, cloud = feats.pixels.copy(), feats.cloud.copy()
        pixels[:, 2] -= disparity_offset
        cloud[:, 2] -= disparity_offset
        out.append(feats._replace(pixels=pixels, cloud=cloud).take(slice(0, capacity)))
    return out


def stereo_odometry(
    frames: Iterable[tuple[np.ndarray, np.ndarray]] | list[StereoFeatures],
    camera: StereoCamera,
    *,
    objective: str = "ml",
    solver: "str | AbstractRegistrationSolver | None" = None,
    timestamps: np.ndarray | None = None,
    disparity_offset: float = 0.0,
    feature_params: FeatureParameters = FeatureParameters(),
    step_params: StepParameters = StepParameters(),
    capacity: int = 1024,
    metres_per_unit: float = 1e-3,
    key: PRNGKeyArray | None = None,
    progress: bool = False,
) -> StereoOdometrySolution:
    """Run the stereo front end and frame-to-frame registration over a sequence.

    Args:
        frames: iterable of rectified `(left, right)` image pairs, or the list of
            `StereoFeatures` that `frame_features` made of them (to share the front end
            between objectives).
        camera: the rectified `StereoCamera` (length unit of its baseline, mm in presets).
        objective: `"ml"`, `"mahalanobis"` or `"euclidean"`.
        solver: registration solver (see `jaxego.register`).
        timestamps: `(N,)` seconds (default `0, 1, …`).
        disparity_offset: right minus left principal point, px (Middlebury's `doffs`; 0 for
            OpenCV-rectified pairs); subtracted from $u_r$ before triangulation.
        feature_params, step_params: front end and step settings.
        capacity: static padding of features per frame (extra features are dropped).
        metres_per_unit: scale from the camera's unit to the trajectory's metres.
        key: PRNG key for RANSAC (default `PRNGKey(0)`).
        progress: show a tqdm progress bar.

    Returns:
        `StereoOdometrySolution`.
    """
    if objective not in ("ml", "mahalanobis", "euclidean"):
        raise ValueError(f"objective must be 'ml', 'mahalanobis' or 'euclidean'; got {objective!r}")
    _check_step_parameters(step_params)
    if capacity < 3:
        raise ValueError(f"capacity must be at least 3 (registration needs 3 points); got {capacity}")
    if isinstance(frames, list) and frames and isinstance(frames[0], StereoFeatures):
        features = frames
    else:
        features = frame_features(
            frames,
            disparity_offset=disparity_offset,
            feature_params=feature_params,
            capacity=capacity,
            progress=progress,
        )
    n = len(features)
    if n < 2:
        raise ValueError(f"stereo odometry needs at least two frames; got {n}")
    if max(len(f.pixels) for f in features) > capacity:
        raise ValueError(f"a frame has more than capacity={capacity} features")
    key = jax.random.PRNGKey(0) if key is None else key
    dtype = jnp.asarray(camera.focal_px).dtype
    # the settings enter the compiled step as arrays: one program for every threshold, depth
    # range and `min_matches` (Python numbers would be static in `filter_jit`, one program
    # each); the static sizes stay static
    step_params = jax.tree.map(jnp.asarray, step_params)

    def as_j(a):
        return jnp.asarray(a, dtype)

    poses = [np.eye(4)]
    steps, temporal = [], []
    prior = (jnp.eye(3, dtype=dtype), jnp.zeros(3, dtype))
    for previous, feats in zip(features[:-1], features[1:]):
        i_prev, i_cur = match_features(previous, feats, feature_params)
        temporal.append(len(i_prev))
        mp, mm = _pad(previous.pixels[i_prev], capacity)
        mc, _ = _pad(feats.pixels[i_cur], capacity)
        cp, cpm = _pad(_cloud_of(previous), capacity)
        cc, ccm = _pad(_cloud_of(feats), capacity)
        key, sub = jax.random.split(key)
        step = _stereo_step_jit(
            camera,
            as_j(mp),
            as_j(mc),
            jnp.asarray(mm),
            as_j(cp),
            jnp.asarray(cpm),
            as_j(cc),
            jnp.asarray(ccm),
            sub,
            step_params,
            prior[0],
            prior[1],
            objective=objective,
            solver=solver,
        )
        steps.append(step)
        prior = (step.rotation, step.translation)
        motion = _motion_matrix(step.rotation, step.translation)
        poses.append(poses[-1] @ np.linalg.inv(motion))
    mats = np.stack(poses)
    mats[:, :3, 3] *= metres_per_unit
    stamps = np.arange(n, dtype=np.float64) if timestamps is None else np.asarray(timestamps)
    if stamps.shape != (n,):
        raise ValueError(f"timestamps must have shape ({n},); got {stamps.shape}")
    trajectory = Trajectory.from_matrices(jnp.asarray(mats, dtype), stamps)
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *steps)
    return StereoOdometrySolution(
        trajectory,
        stacked,
        np.array([f.num_keypoints for f in features]),
        np.array([len(f.pixels) for f in features]),
        np.array(temporal),
    )
