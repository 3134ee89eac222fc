r"""Stereo image sequences on disk: EuRoC/ASL folders and folders of rectified pairs.

Both readers return a `StereoSequence`: the rectified `StereoCamera` (lengths in **mm**, like
paper B's presets), timestamps, the image paths, and — for EuRoC — OpenCV rectification maps
applied when a pair is loaded, plus the pose of the rectified left camera in the body (IMU)
frame, so that body-frame ground truth can be compared with the camera's trajectory.

Rectified-pair folders: `left/` and `right/` (or `image_0/` and `image_1/`, KITTI) with images
paired by sorted name, and a calibration file `calib.txt` in either Middlebury form
(`cam0=[f 0 cx; 0 f cy; 0 0 1]`, `cam1=[…]`, `doffs=`, `baseline=` in mm, `width=`, `height=`)
or KITTI form (`P0: …`, `P1: …` projection matrices, baseline $-P1_{03}/P1_{00}$ in metres).
Optional `times.txt` (one timestamp per line, seconds); otherwise frames are numbered.
"""

import dataclasses
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..sensors import StereoCamera

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".tif", ".tiff", ".bmp")
_PAIR_FOLDERS = (("left", "right"), ("image_0", "image_1"), ("cam0", "cam1"))


def _cv2():
    try:
        import cv2
    except ImportError as err:  # pragma: no cover - only without the extra
        raise ImportError(
            "reading stereo images needs OpenCV: pip install 'jaxego[opencv]'"
        ) from err
    return cv2


@dataclasses.dataclass(frozen=True)
class StereoSequence:
    """A stereo image sequence (images are read lazily, one pair at a time).

    Attributes:
        camera: the rectified `StereoCamera`, lengths in mm.
        timestamps: `(N,)` seconds, float64.
        left_paths, right_paths: the image files, in time order.
        disparity_offset: right minus left principal point of the rectified pair, px
            (Middlebury `doffs`; 0 after OpenCV rectification); see `stereo_odometry`.
        rectify_maps: `((map_x, map_y) left, (map_x, map_y) right)` for `cv2.remap`, or None
            when the images on disk are already rectified.
        body_from_camera: `(4, 4)` pose of the rectified left camera in the body frame (metres),
            or None.
    """

    camera: StereoCamera
    timestamps: np.ndarray
    left_paths: list[Path]
    right_paths: list[Path]
    disparity_offset: float = 0.0
    rectify_maps: tuple | None = None
    body_from_camera: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.left_paths)

    def pair(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """The rectified grey `(left, right)` images of frame `index` (uint8)."""
        cv2 = _cv2()
        images = []
        for side, path in enumerate((self.left_paths[index], self.right_paths[index])):
            image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if image is None:
                raise OSError(f"cannot read image {path}")
            if self.rectify_maps is not None:
                mx, my = self.rectify_maps[side]
                image = cv2.remap(image, mx, my, cv2.INTER_LINEAR)
            images.append(image)
        return images[0], images[1]

    def pairs(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """All rectified pairs, in order (a generator)."""
        for i in range(len(self)):
            yield self.pair(i)

    def take(self, index: slice) -> "StereoSequence":
        """A sub-sequence (`slice`)."""
        return dataclasses.replace(
            self,
            timestamps=self.timestamps[index],
            left_paths=self.left_paths[index],
            right_paths=self.right_paths[index],
        )


# ----------------------------------------------------------------------------- EuRoC / ASL


def _read_sensor_yaml(path: Path) -> dict:
    import yaml

    text = path.read_text()
    text = re.sub(r"^%YAML:1\.0\s*\n", "", text)  # OpenCV-style directive PyYAML rejects
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ValueError(f"{path}: not a valid sensor.yaml ({err})") from err
    for key in ("T_BS", "intrinsics", "resolution", "distortion_coefficients"):
        if key not in data:
            raise ValueError(f"{path}: missing '{key}'")
    model = data.get("distortion_model", "radial-tangential")
    if model not in ("radial-tangential", "radtan"):
        raise ValueError(f"{path}: distortion model {model!r} is not supported (radial-tangential)")
    t_bs = np.asarray(data["T_BS"]["data"], np.float64).reshape(4, 4)
    fu, fv, cu, cv = (float(x) for x in data["intrinsics"])
    k = np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])
    d = np.asarray(data["distortion_coefficients"], np.float64)
    w, h = (int(x) for x in data["resolution"])
    return {"T_BS": t_bs, "K": k, "D": d, "size": (w, h)}


def _read_euroc_csv(path: Path) -> tuple[np.ndarray, list[str]]:
    stamps, names = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        if len(parts) != 2:
            raise ValueError(f"{path}:{lineno}: expected 'timestamp_ns,filename'; got {line!r}")
        stamps.append(int(parts[0]))
        names.append(parts[1])
    return np.asarray(stamps, np.int64), names


def read_euroc_stereo(directory: str | Path) -> StereoSequence:
    r"""An EuRoC/ASL stereo folder (`mav0/` or its parent): `cam0` left, `cam1` right.

    The two cameras are rectified with OpenCV (`stereoRectify` with zero disparity offset,
    `alpha = 0`) from their `sensor.yaml` intrinsics, radial-tangential distortion and the
    camera→body transforms `T_BS`; frames are the timestamps present in both `data.csv`.

    Returns:
        `StereoSequence` with `rectify_maps` and `body_from_camera` $= T_{BS}^{cam0} R_1^T$.
    """
    cv2 = _cv2()
    root = Path(directory)
    if (root / "mav0").is_dir():
        root = root / "mav0"
    cams = [root / "cam0", root / "cam1"]
    for cam in cams:
        if not (cam / "sensor.yaml").is_file() or not (cam / "data.csv").is_file():
            raise FileNotFoundError(f"{cam} is not an EuRoC camera folder (sensor.yaml, data.csv)")
    calib = [_read_sensor_yaml(cam / "sensor.yaml") for cam in cams]
    (s0, n0), (s1, n1) = (_read_euroc_csv(cam / "data.csv") for cam in cams)
    common, i0, i1 = np.intersect1d(s0, s1, return_indices=True)
    if len(common) == 0:
        raise ValueError(f"{root}: cam0 and cam1 share no timestamps")
    left = [cams[0] / "data" / n0[i] for i in i0]
    right = [cams[1] / "data" / n1[i] for i in i1]
    keep = [i for i in range(len(common)) if left[i].is_file() and right[i].is_file()]
    if not keep:
        raise FileNotFoundError(f"{root}: none of the listed images exist")
    size = calib[0]["size"]
    c1_from_c0 = np.linalg.inv(calib[1]["T_BS"]) @ calib[0]["T_BS"]
    r1, r2, p1, p2, *_ = cv2.stereoRectify(
        calib[0]["K"],
        calib[0]["D"],
        calib[1]["K"],
        calib[1]["D"],
        size,
        np.ascontiguousarray(c1_from_c0[:3, :3]),
        c1_from_c0[:3, 3].reshape(3, 1).copy(),
        flags=cv2.CALIB_ZERO_DISPARITY,
        alpha=0,
    )
    maps = tuple(
        cv2.initUndistortRectifyMap(c["K"], c["D"], r, p, size, cv2.CV_32FC1)
        for c, r, p in ((calib[0], r1, p1), (calib[1], r2, p2))
    )
    focal = float(p1[0, 0])
    baseline_m = -float(p2[0, 3]) / float(p2[0, 0])
    camera = StereoCamera(
        focal, 1000.0 * baseline_m, float(p1[0, 2]), float(p1[1, 2]), width=size[0], height=size[1]
    )
    rect_to_cam0 = np.eye(4)
    rect_to_cam0[:3, :3] = r1.T
    return StereoSequence(
        camera=camera,
        timestamps=common[keep].astype(np.float64) * 1e-9,
        left_paths=[left[i] for i in keep],
        right_paths=[right[i] for i in keep],
        disparity_offset=0.0,
        rectify_maps=maps,
        body_from_camera=calib[0]["T_BS"] @ rect_to_cam0,
    )


# ------------------------------------------------------------------ rectified-pair folders


def _numbers(text: str) -> np.ndarray:
    return np.asarray([float(x) for x in re.split(r"[\s;,\[\]]+", text.strip()) if x], np.float64)


def read_stereo_calibration(path: str | Path) -> tuple[StereoCamera, float]:
    """A rectified pair's calibration file (Middlebury `calib.txt` or KITTI `calib.txt`).

    Returns:
        `(camera, disparity_offset)`: the `StereoCamera` in mm and the right-minus-left
        principal point offset in px.
    """
    path = Path(path)
    entries: dict[str, str] = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        m = re.match(r"^([A-Za-z_][A-Za-z0-9_]*)\s*[=:]\s*(.*)$", line)
        if m is None:
            raise ValueError(f"{path}: cannot read calibration line {line!r}")
        entries[m.group(1)] = m.group(2)
    try:
        if "cam0" in entries:  # Middlebury
            k0, k1 = _numbers(entries["cam0"]), _numbers(entries["cam1"])
            if k0.size != 9 or k1.size != 9:
                raise ValueError("cam0/cam1 must be 3×3 matrices")
            baseline = float(entries["baseline"])
            doffs = float(entries.get("doffs", k1[2] - k0[2]))
            width = int(float(entries["width"])) if "width" in entries else None
            height = int(float(entries["height"])) if "height" in entries else None
            camera = StereoCamera(k0[0], baseline, k0[2], k0[5], width=width, height=height)
            return camera, doffs
        if "P0" in entries:  # KITTI odometry
            p0, p1 = _numbers(entries["P0"]), _numbers(entries["P1"])
            if p0.size != 12 or p1.size != 12:
                raise ValueError("P0/P1 must be 3×4 matrices")
            baseline_m = -p1[3] / p1[0]
            return StereoCamera(p0[0], 1000.0 * baseline_m, p0[2], p0[6]), float(p1[2] - p0[2])
    except (KeyError, ValueError) as err:
        raise ValueError(f"{path}: bad stereo calibration ({err})") from err
    raise ValueError(f"{path}: neither Middlebury (cam0=, cam1=) nor KITTI (P0:, P1:) calibration")


def _images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def read_rectified_pairs(directory: str | Path) -> StereoSequence:
    """A folder of rectified stereo pairs with a calibration file (see the module docstring)."""
    root = Path(directory)
    for a, b in _PAIR_FOLDERS:
        if (root / a).is_dir() and (root / b).is_dir():
            left, right = _images(root / a), _images(root / b)
            break
    else:
        raise FileNotFoundError(f"{root}: no left/right (or image_0/image_1) image folders")
    if len(left) != len(right):
        raise ValueError(f"{root}: {len(left)} left but {len(right)} right images")
    if not left:
        raise ValueError(f"{root}: no images")
    calib = root / "calib.txt"
    if not calib.is_file():
        raise FileNotFoundError(f"{root}: missing calib.txt")
    camera, doffs = read_stereo_calibration(calib)
    times = root / "times.txt"
    if times.is_file():
        stamps = np.loadtxt(times, dtype=np.float64, ndmin=1)
        if stamps.shape != (len(left),):
            raise ValueError(f"{times}: {stamps.shape[0]} timestamps for {len(left)} frames")
    else:
        stamps = np.arange(len(left), dtype=np.float64)
    return StereoSequence(camera, stamps, left, right, disparity_offset=doffs)


def write_rectified_pairs(
    directory: str | Path,
    pairs,
    camera: StereoCamera,
    *,
    timestamps: np.ndarray | None = None,
    disparity_offset: float = 0.0,
) -> Path:
    """Write rectified pairs as `left/`, `right/` PNGs, a Middlebury `calib.txt`, `times.txt`."""
    cv2 = _cv2()
    root = Path(directory)
    (root / "left").mkdir(parents=True, exist_ok=True)
    (root / "right").mkdir(parents=True, exist_ok=True)
    n = 0
    shape = None
    for i, (left, right) in enumerate(pairs):
        cv2.imwrite(str(root / "left" / f"{i:06d}.png"), np.asarray(left))
        cv2.imwrite(str(root / "right" / f"{i:06d}.png"), np.asarray(right))
        shape = np.asarray(left).shape
        n += 1
    f, cx, cy = float(camera.focal_px), float(camera.cx), float(camera.cy)
    cx1 = cx + disparity_offset
    lines = [
        f"cam0=[{f!r} 0 {cx!r}; 0 {f!r} {cy!r}; 0 0 1]",
        f"cam1=[{f!r} 0 {cx1!r}; 0 {f!r} {cy!r}; 0 0 1]",
        f"doffs={disparity_offset!r}",
        f"baseline={float(camera.baseline)!r}",
    ]
    if shape is not None:
        lines += [f"width={shape[1]}", f"height={shape[0]}"]
    (root / "calib.txt").write_text("\n".join(lines) + "\n")
    stamps = np.arange(n, dtype=np.float64) if timestamps is None else np.asarray(timestamps)
    np.savetxt(root / "times.txt", stamps, fmt="%.9f")
    return root


def read_stereo_sequence(directory: str | Path) -> StereoSequence:
    """EuRoC/ASL folder (has `mav0/` or `cam0/sensor.yaml`) or rectified-pair folder."""
    root = Path(directory)
    if not root.is_dir():
        raise FileNotFoundError(f"{root} is not a folder")
    if (root / "mav0").is_dir() or (root / "cam0" / "sensor.yaml").is_file():
        return read_euroc_stereo(root)
    return read_rectified_pairs(root)
