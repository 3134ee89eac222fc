r"""Rendered stereo sequences of textured planar scenes with exact ground truth (paper B §V.B).

Real photographs are mapped onto planes in 3D; each view is rendered plane by plane with the
exact homography from texture to image (`cv2.warpPerspective`, bilinear, at `supersample`× the
resolution and area-averaged down), composited by per-pixel depth, and given Gaussian sensor
noise. The rectified right camera sits `baseline` along the left camera's x axis.

`lab_circle_poses` is paper B's lab trajectory: the camera rides a circle of radius 0.678 m
about a vertical axis, stopping every 10° (test case 1) or 5° (test case 2). Decision (the paper
does not say which way the camera faces): it looks **towards the axis**, across the circle at
the walls of a room around it — the arrangement whose image overlap is closest to the paper's
(86.8 % / 91.3 %; facing outwards, 10° steps would leave < 78 % overlap at a 45° view). The step
motion in the frame of the earlier camera is then $(r\sin\theta, 0, r(1-\cos\theta))$, i.e. the
paper's (117.72, 10.30, 0) mm and (58.86, 5.15, 0) mm, and a rotation of θ about the vertical.

Camera frames are x right, y down, z forward; lengths in mm (the camera's unit).
"""

from typing import NamedTuple

import numpy as np

from ..sensors import StereoCamera

#: paper B's lab circle radius, mm.
LAB_RADIUS_MM = 678.0


def _cv2():
    import cv2

    return cv2


class TexturedPlane(NamedTuple):
    r"""A photograph on a planar rectangle: $X(s, t) = o + s\,a_u + t\,a_v$ for texel $(s, t)$.

    Attributes:
        texture: `(H, W)` uint8 grey image.
        origin: `(3,)` world position of texel (0, 0), mm.
        axis_u, axis_v: `(3,)` world displacement of one texel along the texture's columns
            and rows, mm.
    """

    texture: np.ndarray
    origin: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.axis_u, self.axis_v)
        return n / np.linalg.norm(n)


class RenderedFrame(NamedTuple):
    """One rendered stereo pair.

    Attributes:
        left, right: `(h, w)` uint8 images.
        depth: `(h, w)` depth of the left view along the optical axis, mm (`inf`: no surface).
    """

    left: np.ndarray
    right: np.ndarray
    depth: np.ndarray


def rotation_y(angle: float) -> np.ndarray:
    """Rotation about the (downward) y axis, right-handed, radians."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def lab_circle_poses(step_deg: float, num_frames: int, radius: float = LAB_RADIUS_MM) -> np.ndarray:
    """Camera→world poses `(num_frames, 4, 4)` along paper B's lab circle (camera faces the axis).

    Frame `k` is at angle `k·step_deg` about the world y axis; the circle's centre is the
    world origin and frame 0 sits at `(0, 0, -radius)` looking along +z.
    """
    poses = np.tile(np.eye(4), (num_frames, 1, 1))
    for k in range(num_frames):
        rot = rotation_y(np.radians(k * step_deg))
        poses[k, :3, :3] = rot
        poses[k, :3, 3] = rot @ np.array([0.0, 0.0, -radius])
    return poses


def _plane_view(plane, camera_to_world, f, cx, cy, w, h):
    rot_cw = camera_to_world[:3, :3].T
    t_cw = -rot_cw @ camera_to_world[:3, 3]
    k = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    homography = k @ np.column_stack(
        [rot_cw @ plane.axis_u, rot_cw @ plane.axis_v, rot_cw @ plane.origin + t_cw]
    )
    cv2 = _cv2()
    image = cv2.warpPerspective(
        plane.texture, homography, (w, h), flags=cv2.INTER_LINEAR, borderValue=0
    ).astype(np.float64)
    inside = cv2.warpPerspective(
        np.ones(plane.texture.shape, np.uint8), homography, (w, h), flags=cv2.INTER_NEAREST
    ).astype(bool)
    # depth along the optical axis of the ray through each pixel centre
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(uu - cx) / f, (vv - cy) / f, np.ones_like(uu)], axis=-1)
    n_c = rot_cw @ plane.normal
    offset = n_c @ (rot_cw @ plane.origin + t_cw)
    denom = rays @ n_c
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = offset / denom
    depth = np.where(inside & (depth > 0) & np.isfinite(depth), depth, np.inf)
    return image, depth


def render_view(
    planes: list[TexturedPlane],
    camera_to_world: np.ndarray,
    camera: StereoCamera,
    *,
    supersample: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Render one (left-camera-model) view: float grey image and depth map, both `(h, w)`."""
    w, h = int(camera.width), int(camera.height)
    s = supersample
    f = float(camera.focal_px) * s
    cx = (float(camera.cx) + 0.5) * s - 0.5
    cy = (float(camera.cy) + 0.5) * s - 0.5
    image = np.zeros((h * s, w * s))
    depth = np.full((h * s, w * s), np.inf)
    for plane in planes:
        img, dep = _plane_view(plane, camera_to_world, f, cx, cy, w * s, h * s)
        closer = dep < depth
        image = np.where(closer, img, image)
        depth = np.where(closer, dep, depth)
    cv2 = _cv2()
    image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
    depth = depth[s // 2 :: s, s // 2 :: s]
    return image, depth


def render_stereo_pair(
    planes: list[TexturedPlane],
    camera_to_world: np.ndarray,
    camera: StereoCamera,
    *,
    noise_std: float = 1.0,
    rng: np.random.Generator | None = None,
    supersample: int = 2,
) -> RenderedFrame:
    """Render the rectified pair of the left camera at `camera_to_world` (4×4, mm)."""
    rng = np.random.default_rng(0) if rng is None else rng
    right_pose = camera_to_world.copy()
    right_pose[:3, 3] = camera_to_world[:3, 3] + camera_to_world[:3, :3] @ np.array(
        [float(camera.baseline), 0.0, 0.0]
    )
    left, depth = render_view(planes, camera_to_world, camera, supersample=supersample)
    right, _ = render_view(planes, right_pose, camera, supersample=supersample)

    def finish(img):
        img = img + rng.normal(0.0, noise_std, img.shape)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    return RenderedFrame(finish(left), finish(right), depth)


def image_overlap(
    depth: np.ndarray, camera_to_world_a: np.ndarray, camera_to_world_b: np.ndarray, camera
) -> float:
    """Fraction of the pixels of view `a` (with a surface) whose point falls inside view `b`."""
    h, w = depth.shape
    f, cx, cy = float(camera.focal_px), float(camera.cx), float(camera.cy)
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    ok = np.isfinite(depth)
    z = depth[ok]
    pts_a = np.stack([(uu[ok] - cx) * z / f, (vv[ok] - cy) * z / f, z], axis=-1)
    a_to_b = np.linalg.inv(camera_to_world_b) @ camera_to_world_a
    pts_b = pts_a @ a_to_b[:3, :3].T + a_to_b[:3, 3]
    zb = pts_b[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ub = f * pts_b[:, 0] / zb + cx
        vb = f * pts_b[:, 1] / zb + cy
    inside = (zb > 0) & (ub >= 0) & (ub <= w - 1) & (vb >= 0) & (vb <= h - 1)
    return float(np.mean(inside)) if len(z) else 0.0


def _load_grey(path) -> np.ndarray:
    cv2 = _cv2()
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return image


def default_textures() -> list[np.ndarray]:
    """Six real photographs for the room's walls, available offline.

    Two photographs — the Middlebury 2014 "Motorcycle" left image (vendored in `jaxego.data`)
    and matplotlib's sample photograph of Grace Hopper — as they are, mirrored (SIFT descriptors
    are not mirror-invariant, so the mirrored copies are new texture), and turned by 180° on the
    walls opposite the originals (never in one view with them).
    """
    import matplotlib.cbook

    from ..data import motorcycle_texture

    hopper = _load_grey(matplotlib.cbook.get_sample_data("grace_hopper.jpg", asfileobj=False))
    moto = _load_grey(motorcycle_texture())
    c = np.ascontiguousarray
    return [
        moto,
        c(hopper[:, ::-1]),
        c(moto[:, ::-1]),
        c(moto[::-1, ::-1]),
        hopper,
        c(moto[::-1, :]),
    ]


#: Default room outline (x, z) in mm: an irregular hexagon around the lab circle, so that every
#: view sees oblique walls (a fronto-parallel plane at one depth leaves yaw and sideways
#: translation nearly confounded).
LAB_ROOM_OUTLINE_MM = np.array(
    [
        [2600.0 * np.cos(np.radians(a)), 2600.0 * np.sin(np.radians(a))]
        for a in (15.0, 70.0, 140.0, 195.0, 250.0, 320.0)
    ]
) * np.array([[1.0, 1.0], [0.85, 0.85], [1.15, 1.15], [0.9, 0.9], [1.1, 1.1], [0.95, 0.95]])


def lab_room(
    textures: list[np.ndarray] | None = None,
    *,
    outline: np.ndarray | None = None,
    height: float = 2500.0,
    camera_height: float = 500.0,
    floor_texture: np.ndarray | None = None,
) -> list[TexturedPlane]:
    """Textured vertical walls along a closed polygon around the lab circle's axis, and a
    textured floor (mm).

    The floor matters beyond realism: with vertical walls alone the vertical translation is
    unobservable for the ICP fallback's plane distances.

    Args:
        textures: one grey image per wall (default `default_textures()`), each stretched over
            its wall's full width and height.
        outline: `(n, 2)` wall corners `(x, z)` in order (default `LAB_ROOM_OUTLINE_MM`); wall
            `i` runs from corner `i` to corner `i + 1`.
        height: wall height, from the floor up.
        camera_height: height of the camera above the floor (the floor is the plane
            `y = camera_height`; y points down).
        floor_texture: grey image stretched over the outline's bounding square (default: the
            first wall texture turned by 90°; a repeat of a wall's content, which the ratio
            tests reject where both are in view).
    """
    outline = LAB_ROOM_OUTLINE_MM if outline is None else np.asarray(outline, np.float64)
    textures = default_textures() if textures is None else textures
    if outline.ndim != 2 or outline.shape[1] != 2 or len(outline) < 3:
        raise ValueError(f"outline must be (n >= 3, 2) corners (x, z); got {outline.shape}")
    if len(textures) != len(outline):
        raise ValueError(
            f"lab_room needs one texture per wall ({len(outline)}); got {len(textures)}"
        )
    planes = []
    top = camera_height - height
    for i, tex in enumerate(textures):
        tex = np.asarray(tex, np.uint8)
        th, tw = tex.shape
        a, b = outline[i], outline[(i + 1) % len(outline)]
        start = np.array([a[0], top, a[1]])
        along = np.array([b[0] - a[0], 0.0, b[1] - a[1]])
        planes.append(TexturedPlane(tex, start, along / tw, np.array([0.0, height / th, 0.0])))
    floor = np.ascontiguousarray(np.rot90(textures[0])) if floor_texture is None else floor_texture
    floor = np.asarray(floor, np.uint8)
    fh, fw = floor.shape
    lo, hi = outline.min(axis=0), outline.max(axis=0)
    planes.append(
        TexturedPlane(
            floor,
            np.array([lo[0], camera_height, lo[1]]),
            np.array([(hi[0] - lo[0]) / fw, 0.0, 0.0]),
            np.array([0.0, 0.0, (hi[1] - lo[1]) / fh]),
        )
    )
    return planes


class RenderedSequence(NamedTuple):
    """A rendered stereo sequence with its ground truth.

    Attributes:
        frames: the `RenderedFrame`s.
        poses: `(N, 4, 4)` true camera→world poses of the left camera, mm.
        overlaps: `(N - 1,)` image overlap of consecutive left views.
    """

    frames: list[RenderedFrame]
    poses: np.ndarray
    overlaps: np.ndarray


def render_lab_sequence(
    camera: StereoCamera,
    step_deg: float,
    num_frames: int,
    *,
    planes: list[TexturedPlane] | None = None,
    radius: float = LAB_RADIUS_MM,
    noise_std: float = 1.0,
    seed: int = 0,
) -> RenderedSequence:
    """Paper B's lab test in rendering: the camera on the circle, one stereo pair per stop."""
    if camera.width is None or camera.height is None:
        raise ValueError("the camera needs width and height to render")
    planes = lab_room() if planes is None else planes
    poses = lab_circle_poses(step_deg, num_frames, radius)
    rng = np.random.default_rng(seed)
    frames = [render_stereo_pair(planes, p, camera, noise_std=noise_std, rng=rng) for p in poses]
    overlaps = np.array(
        [
            image_overlap(frames[k].depth, poses[k], poses[k + 1], camera)
            for k in range(num_frames - 1)
        ]
    )
    return RenderedSequence(frames, poses, overlaps)


def write_rendered_sequence(directory, sequence: RenderedSequence, camera: StereoCamera):
    """Write a rendered sequence as a rectified-pair folder (`jaxego.io.read_rectified_pairs`)
    plus `groundtruth.txt`: the left camera's true poses, TUM format, metres, timestamps
    `0, 1, …` as in `times.txt`. Returns the folder's `Path`.
    """
    import jax.numpy as jnp

    from ..io import write_rectified_pairs, write_tum
    from ..trajectory import Trajectory

    root = write_rectified_pairs(directory, [(f.left, f.right) for f in sequence.frames], camera)
    poses = sequence.poses.copy()
    poses[:, :3, 3] *= 1e-3
    stamps = np.arange(len(poses), dtype=np.float64)
    write_tum(root / "groundtruth.txt", Trajectory.from_matrices(jnp.asarray(poses), stamps))
    return root
