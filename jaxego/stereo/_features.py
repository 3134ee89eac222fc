r"""Stereo features from rectified image pairs: SIFT, left–right matching, temporal matching.

Host-side (OpenCV + NumPy): keypoints come in variable numbers, so this is where the front end
picks static, padded sizes for the compiled registration step (`jaxego.stereo._step`).

A stereo feature is a pixel triple $(u_l, v, u_r)$ — the left SIFT keypoint and its match in
the right image of the rectified pair — plus the left descriptor for matching in time. Two ways
to find $u_r$ (paper B §V: "the SIFT feature gives a sub-pixel position in the image, making it
necessary to use bilinear interpolation to get the correct 3D position"):

- `"epipolar"`: SIFT in the right image too; each left keypoint takes the right keypoint of the
  nearest descriptor among those on its epipolar line ($|v_l - v_r| \le$ `epipolar_tolerance`)
  with disparity in range, kept when it passes Lowe's ratio test and the match is mutual.
- `"sgbm"`: a dense disparity map (OpenCV semi-global matching), bilinearly interpolated at the
  sub-pixel keypoint; kept when all four neighbours are valid.
"""

from typing import Literal, NamedTuple

import numpy as np

#: SIFT descriptor length.
DESCRIPTOR_SIZE = 128


def _cv2():
    try:
        import cv2
    except ImportError as err:  # pragma: no cover - exercised only without the extra
        raise ImportError(
            "the stereo front end needs OpenCV: pip install 'jaxego[opencv]'"
        ) from err
    return cv2


class FeatureParameters(NamedTuple):
    """Settings of the stereo front end (host-side, not differentiated).

    Attributes:
        max_keypoints: SIFT keypoints kept per image (strongest first; 0 = all).
        contrast_threshold: SIFT's contrast threshold (OpenCV default 0.04).
        stereo_method: `"epipolar"` or `"sgbm"` (see the module docstring).
        epipolar_tolerance: largest $|v_l - v_r|$ of a left–right match, px.
        min_disparity, max_disparity: disparity range of a valid match, px.
        stereo_ratio: Lowe ratio for the left–right match (best / second-best distance).
        temporal_ratio: Lowe ratio for the match between frames.
        mutual: keep only mutual nearest neighbours (both directions).
    """

    max_keypoints: int = 1000
    contrast_threshold: float = 0.04
    stereo_method: Literal["epipolar", "sgbm"] = "epipolar"
    epipolar_tolerance: float = 1.5
    min_disparity: float = 1.0
    max_disparity: float = 128.0
    stereo_ratio: float = 0.8
    temporal_ratio: float = 0.8
    mutual: bool = True


class StereoFeatures(NamedTuple):
    """The stereo features of one rectified pair (NumPy arrays).

    Attributes:
        pixels: `(n, 3)` float64 triples `(u_left, v, u_right)` in the rectified images.
        row_offsets: `(n,)` $v_l - v_r$ of each left–right match (0 for `"sgbm"`): the
            epipolar residual, from which `estimate_pixel_variance` reads the keypoint noise.
        descriptors: `(n, 128)` float32 SIFT descriptors of the left keypoints.
        num_keypoints: SIFT keypoints found in the left image (paper B Table 2, "Aver. SIFT No").
        cloud: `(m, 3)` pixel triples of a dense stereo cloud (grid of the semi-global
            disparity), the 3D points of the ICP fallback; `(0, 3)` when not computed.
    """

    pixels: np.ndarray
    row_offsets: np.ndarray
    descriptors: np.ndarray
    num_keypoints: int
    cloud: np.ndarray = np.zeros((0, 3))

    def take(self, index) -> "StereoFeatures":
        """The features at `index` (int array, slice or bool mask)."""
        return StereoFeatures(
            self.pixels[index],
            self.row_offsets[index],
            self.descriptors[index],
            self.num_keypoints,
            self.cloud,
        )


def _as_gray(image: np.ndarray, name: str) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] in (3, 4):
        image = _cv2().cvtColor(image[..., :3], _cv2().COLOR_RGB2GRAY)
    if image.ndim != 2 or image.size == 0:
        raise ValueError(f"{name} must be a non-empty (H, W) or (H, W, 3) image; got {image.shape}")
    if image.dtype != np.uint8:
        if not np.all(np.isfinite(image)):
            raise ValueError(f"{name} contains NaN or inf")
        hi = 1.0 if image.dtype.kind == "f" and image.max() <= 1.0 else 255.0
        image = np.clip(np.rint(image * (255.0 / hi)), 0, 255).astype(np.uint8)
    return image


def detect_sift(
    image: np.ndarray, params: FeatureParameters = FeatureParameters()
) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoints and descriptors of one image.

    Returns:
        `(keypoints (n, 2) float64 [u, v], descriptors (n, 128) float32)`; `n` may be 0.
    """
    cv2 = _cv2()
    sift = cv2.SIFT_create(
        nfeatures=params.max_keypoints, contrastThreshold=params.contrast_threshold
    )
    kps, desc = sift.detectAndCompute(_as_gray(image, "image"), None)
    if not kps:
        return np.zeros((0, 2)), np.zeros((0, DESCRIPTOR_SIZE), np.float32)
    xy = np.array([kp.pt for kp in kps], np.float64)
    return xy, np.asarray(desc, np.float32)


def _squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a.astype(np.float64)
    b = b.astype(np.float64)
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    return np.maximum(d2, 0.0)


def ratio_matches(
    dist2: np.ndarray, ratio: float, *, mutual: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    r"""Lowe's ratio test on a `(n, m)` matrix of squared descriptor distances.

    Entries set to `inf` are not candidates. Row `i` matches column `j = argmin_j d_ij` when
    $d_{ij} < \text{ratio}^2\, d_{ij'}$ for the second-best $j'$ (a lone candidate passes), and,
    with `mutual`, when `i` is also the best row of column `j`.

    Returns:
        `(rows, cols)` int arrays of the accepted matches.
    """
    n, m = dist2.shape
    if n == 0 or m == 0:
        return np.zeros(0, int), np.zeros(0, int)
    rows = np.arange(n)
    if m > 1:  # the two smallest per row: a partition, not a sort
        two = np.argpartition(dist2, 1, axis=1)[:, :2]
        d_two = np.take_along_axis(dist2, two, axis=1)
        first = np.argmin(d_two, axis=1)  # the lower index among ties, like argmin
        first = np.where(d_two[:, 0] == d_two[:, 1], np.argmin(two, axis=1), first)
        best = two[rows, first]
        d_best, d_second = d_two[rows, first], d_two[rows, 1 - first]
    else:
        best = np.zeros(n, int)
        d_best, d_second = dist2[:, 0], np.full(n, np.inf)
    ok = np.isfinite(d_best) & (d_best < ratio**2 * d_second)
    if mutual:
        ok &= np.argmin(dist2, axis=0)[best] == rows
    return rows[ok], best[ok]


def _epipolar_right(left_xy, left_desc, right_image, params):
    right_xy, right_desc = detect_sift(right_image, params)
    if len(right_xy) == 0 or len(left_xy) == 0:
        return np.zeros(0, int), np.zeros(0), np.zeros(0)
    d2 = _squared_distances(left_desc, right_desc)
    dv = np.abs(left_xy[:, 1:2] - right_xy[None, :, 1])
    disp = left_xy[:, 0:1] - right_xy[None, :, 0]
    on_line = (
        (dv <= params.epipolar_tolerance)
        & (disp >= params.min_disparity)
        & (disp <= params.max_disparity)
    )
    rows, cols = ratio_matches(
        np.where(on_line, d2, np.inf), params.stereo_ratio, mutual=params.mutual
    )
    return rows, right_xy[cols, 0], left_xy[rows, 1] - right_xy[cols, 1]


def dense_disparity(
    left: np.ndarray, right: np.ndarray, params: FeatureParameters = FeatureParameters()
) -> np.ndarray:
    """Dense disparity of a rectified pair by OpenCV semi-global matching, px (`nan`: none).

    Returns:
        `(H, W)` float64 disparity $u_l - u_r$ defined on the left image.
    """
    cv2 = _cv2()
    num_disp = int(np.ceil(params.max_disparity / 16.0) * 16)
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=num_disp,
        blockSize=5,
        P1=8 * 25,
        P2=32 * 25,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    disp = sgbm.compute(_as_gray(left, "left"), _as_gray(right, "right"))
    disp = disp.astype(np.float64) / 16.0
    disp[(disp < params.min_disparity) | (disp > params.max_disparity)] = np.nan
    return disp


def bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of `image` at sub-pixel `(u, v)`; `nan` if a neighbour is."""
    h, w = image.shape
    u0 = np.clip(np.floor(u).astype(int), 0, w - 2)
    v0 = np.clip(np.floor(v).astype(int), 0, h - 2)
    a, b = u - u0, v - v0
    return (
        (1 - a) * (1 - b) * image[v0, u0]
        + a * (1 - b) * image[v0, u0 + 1]
        + (1 - a) * b * image[v0 + 1, u0]
        + a * b * image[v0 + 1, u0 + 1]
    )


def dense_cloud_pixels(disparity: np.ndarray, max_points: int) -> np.ndarray:
    """Pixel triples `(u, v, u - d)` of a dense disparity map on a regular grid whose stride
    keeps at most `max_points` of them (the cloud of the ICP fallback)."""
    h, w = disparity.shape
    stride = max(1, int(np.ceil(np.sqrt(h * w / max_points))))
    vv, uu = np.mgrid[stride // 2 : h : stride, stride // 2 : w : stride]
    d = disparity[vv, uu]
    ok = np.isfinite(d)
    u, v = uu[ok].astype(np.float64), vv[ok].astype(np.float64)
    return np.column_stack([u, v, u - d[ok]])[:max_points]


def _sgbm_right(left_xy, disparity, params):
    d = bilinear(disparity, left_xy[:, 0], left_xy[:, 1])
    rows = np.flatnonzero(np.isfinite(d))
    return rows, left_xy[rows, 0] - d[rows], np.zeros(len(rows))


def stereo_features(
    left: np.ndarray,
    right: np.ndarray,
    params: FeatureParameters = FeatureParameters(),
    *,
    cloud_points: int = 0,
) -> StereoFeatures:
    """SIFT features of the left image with their right-image match (rectified pair).

    Args:
        left, right: `(H, W)` or `(H, W, 3)` rectified images of the same size (uint8, or
            floats in [0, 1] or [0, 255]).
        params: `FeatureParameters`.
        cloud_points: also return a dense cloud of at most this many pixel triples on a grid
            of the semi-global disparity (`cloud`; for the ICP fallback). 0: no cloud.

    Returns:
        `StereoFeatures` (possibly empty: `pixels` of shape `(0, 3)`).
    """
    left_g, right_g = _as_gray(left, "left"), _as_gray(right, "right")
    if left_g.shape != right_g.shape:
        raise ValueError(f"left and right images differ in size: {left_g.shape} vs {right_g.shape}")
    left_xy, left_desc = detect_sift(left_g, params)
    disparity = None
    if params.stereo_method == "epipolar":
        rows, u_right, dv = _epipolar_right(left_xy, left_desc, right_g, params)
    elif params.stereo_method == "sgbm":
        disparity = dense_disparity(left_g, right_g, params)
        rows, u_right, dv = _sgbm_right(left_xy, disparity, params)
    else:
        raise ValueError(
            f"stereo_method must be 'epipolar' or 'sgbm'; got {params.stereo_method!r}"
        )
    pixels = np.zeros((len(rows), 3))
    if len(rows):
        pixels = np.column_stack([left_xy[rows, 0], left_xy[rows, 1], u_right])
    cloud = np.zeros((0, 3))
    if cloud_points > 0:
        if disparity is None:
            disparity = dense_disparity(left_g, right_g, params)
        cloud = dense_cloud_pixels(disparity, cloud_points)
    return StereoFeatures(
        pixels, np.asarray(dv, np.float64), left_desc[rows], len(left_xy), cloud
    )


def estimate_pixel_variance(
    features: StereoFeatures | list[StereoFeatures], *, floor: float = 0.01
) -> float:
    r"""Keypoint noise variance (px²) from the epipolar residuals of left–right matches.

    In a rectified pair a correct match has $v_l = v_r$, so $v_l - v_r$ is the difference of two
    keypoint localisation errors: $\sigma^2 = \mathrm{Var}(v_l - v_r)/2$, taken robustly as
    $(1.4826\,\mathrm{MAD})^2/2$. This is the per-coordinate variance of paper B's error model,
    read from the images themselves (no ground truth). Needs `"epipolar"` matching.

    Args:
        features: `StereoFeatures` of one pair, or a list of them (residuals pooled).
        floor: smallest variance returned, px².
    """
    many = features if isinstance(features, list) else [features]
    dv = np.concatenate([np.asarray(f.row_offsets, np.float64) for f in many])
    if len(dv) < 10 or not np.any(dv):
        raise ValueError(
            f"need >= 10 epipolar ('epipolar' method) matches to estimate the pixel noise; got "
            f"{len(dv)}"
        )
    mad = np.median(np.abs(dv - np.median(dv)))
    return max(float((1.4826 * mad) ** 2 / 2.0), floor)


def match_features(
    previous: StereoFeatures,
    current: StereoFeatures,
    params: FeatureParameters = FeatureParameters(),
) -> tuple[np.ndarray, np.ndarray]:
    """Temporal matches between the stereo features of two frames (ratio test, mutual).

    Returns:
        `(i_prev, i_cur)` int index arrays into `previous.pixels` and `current.pixels`.
    """
    d2 = _squared_distances(previous.descriptors, current.descriptors)
    return ratio_matches(d2, params.temporal_ratio, mutual=params.mutual)
