"""An independent 2D simulator for scan-matcher checks: NumPy float64, no jaxego code.

A square room with randomly placed, randomly rotated rectangular boxes; ray casting against
their edges gives exact ranges, which an omnidirectional stereo sensor turns into disparities
$D = bf / r$ with Gaussian noise. Scan pairs have motions of 100–200 mm and ±5°, priors drawn
from a prior covariance around the truth. `best_cell` is a brute-force matcher written from
the definition (nearest obstacle per bearing, clipped Mahalanobis differences, exhaustive
grid) — a yardstick for what the data allow, independent of the kernel under test.
"""

import math

import numpy as np

PRIOR_SIGMA = (60.0, 60.0, math.radians(3.0))


def box_room(rng: np.random.Generator, *, size=10_000.0, num_boxes=25, box_size=(200.0, 800.0)):
    """`(K, 2, 2)` segments (mm): the room's four walls and every box's four edges."""
    corners = np.array([[0, 0], [size, 0], [size, size], [0, size]], float)
    segments = [np.stack([corners[i], corners[(i + 1) % 4]]) for i in range(4)]
    boxes = []
    for _ in range(num_boxes):
        centre = rng.uniform(0.1 * size, 0.9 * size, 2)
        w, h = rng.uniform(*box_size, 2)
        a = rng.uniform(0, np.pi)
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        box = centre + (np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) / 2) @ rot.T
        boxes.append(box)
        segments += [np.stack([box[i], box[(i + 1) % 4]]) for i in range(4)]
    return np.asarray(segments), boxes


def _inside(point, box):
    """Whether `point` lies inside the convex quadrilateral `box` (counter-clockwise)."""
    edges = np.roll(box, -1, axis=0) - box
    rel = point - box
    return bool(np.all(edges[:, 0] * rel[:, 1] - edges[:, 1] * rel[:, 0] > 0))


def _clearance(point, segments):
    p, q = segments[:, 0], segments[:, 1]
    e = q - p
    s = np.clip(np.einsum("ij,ij->i", point - p, e) / np.einsum("ij,ij->i", e, e), 0, 1)
    return float(np.min(np.linalg.norm(p + s[:, None] * e - point, axis=1)))


def raycast(segments, pose, bearings):
    """Ranges (mm) along `bearings` (rad, robot frame) from `pose = (x, y, θ)`; `inf` for none."""
    o = np.asarray(pose[:2], float)
    ang = pose[2] + np.asarray(bearings, float)
    d = np.stack([np.cos(ang), np.sin(ang)], -1)  # (M, 2)
    p, e = segments[:, 0], segments[:, 1] - segments[:, 0]  # (K, 2)
    cross = lambda a, b: a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]  # noqa: E731
    den = cross(d[:, None, :], e[None, :, :])  # (M, K)
    w = p[None, :, :] - o
    with np.errstate(divide="ignore", invalid="ignore"):
        t = cross(w, e[None]) / den
        s = cross(w, d[:, None, :]) / den
    hit = (np.abs(den) > 1e-12) & (t > 1e-6) & (s >= 0) & (s <= 1)
    return np.min(np.where(hit, t, np.inf), axis=1)


def free_pose(rng, segments, boxes, *, size=10_000.0, clearance=400.0):
    """A pose in free space at least `clearance` from every edge."""
    while True:
        xy = rng.uniform(0, size, 2)
        if any(_inside(xy, b) for b in boxes) or _clearance(xy, segments) < clearance:
            continue
        return np.array([xy[0], xy[1], rng.uniform(-np.pi, np.pi)])


def compose(a, b):
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2]])


def sample_pairs(seed: int, num_pairs: int, *, num_bearings=360, bf=1e4, sigma=1.0,
                 sensor="omnistereo"):
    """Scan pairs in one box room (seeded).

    `sensor`: `"omnistereo"` measures disparities `bf / r` + σ N(0, 1) (px); `"laser"`
    measures ranges `r` + σ N(0, 1) (mm, `bf` unused).

    Returns a dict of NumPy arrays: `previous`, `current` `(N, M)` measurements,
    `previous_valid`, `current_valid` `(N, M)`, `truth` `(N, 3)` (the current pose in the
    previous frame), `prior_mean` `(N, 3)`, `prior_cov` `(3, 3)`, and `bearings` `(M,)`.
    """
    rng = np.random.default_rng(seed)
    segments, boxes = box_room(rng)
    bearings = np.arange(num_bearings) * 2 * np.pi / num_bearings
    cov = np.diag(np.square(PRIOR_SIGMA))
    out = {k: [] for k in ("previous", "current", "previous_valid", "current_valid", "truth",
                           "prior_mean")}  # fmt: skip
    while len(out["truth"]) < num_pairs:
        a = free_pose(rng, segments, boxes)
        dist, heading = rng.uniform(100, 200), rng.uniform(-np.pi, np.pi)
        motion = np.array([dist * np.cos(heading), dist * np.sin(heading),
                           np.radians(rng.uniform(-5, 5))])  # fmt: skip
        b = compose(a, motion)
        if any(_inside(b[:2], bx) for bx in boxes) or _clearance(b[:2], segments) < 200:
            continue
        for key, pose in (("previous", a), ("current", b)):
            r = raycast(segments, pose, bearings)
            hit = np.isfinite(r)
            clean = np.where(hit, r, 1.0)
            value = (bf / clean if sensor == "omnistereo" else clean) + sigma * rng.normal(
                size=r.shape)
            ok = hit & (value > 0)  # a non-positive disparity or range is no measurement
            out[key].append(np.where(ok, value, 1.0))
            out[key + "_valid"].append(ok)
        out["truth"].append(motion)
        out["prior_mean"].append(motion + rng.multivariate_normal(np.zeros(3), cov))
    res = {k: np.asarray(v) for k, v in out.items()}
    res["prior_cov"] = cov
    res["bearings"] = bearings
    return res


def best_cell(current, current_valid, previous, previous_valid, prior_mean, *, bearings, bf=1e4,
              sigma=1.0, grid=20.0, extent=3.0, chi2_clip=6.6349):
    """Brute-force matcher: the grid cell (x, y on `grid` mm, θ in whole bearing steps within
    ±`extent` prior σ of `prior_mean`) with the smallest mean clipped Mahalanobis difference.

    The previous scan's points are projected into each candidate frame and binned by bearing
    (nearest obstacle wins; no surface interpolation), their disparities compared with the
    current ones (variance 2σ²); θ candidates are circular shifts. Returns the `(3,)` pose.
    """
    step = bearings[1] - bearings[0]
    m = len(bearings)
    r = bf / previous[previous_valid]
    pts = np.stack([r * np.cos(bearings[previous_valid]), r * np.sin(bearings[previous_valid])], 1)
    half = extent * np.array(PRIOR_SIGMA[:2])
    xs = np.arange(-half[0], half[0] + 1e-9, grid) + prior_mean[0]
    ys = np.arange(-half[1], half[1] + 1e-9, grid) + prior_mean[1]
    n_shift = int(math.ceil(extent * PRIOR_SIGMA[2] / step))
    best, best_pose = np.inf, None
    for x in xs:
        for y in ys:
            rel = pts - [x, y]
            rho = np.hypot(rel[:, 0], rel[:, 1])
            ang = np.arctan2(rel[:, 1], rel[:, 0]) - prior_mean[2]
            b = np.round(np.mod(ang, 2 * np.pi) / step).astype(int) % m
            view = np.full(m, np.inf)
            np.minimum.at(view, b, rho)
            ok = np.isfinite(view)
            disp = np.where(ok, bf / np.where(ok, view, 1.0), 0.0)
            for s in range(-n_shift, n_shift + 1):
                # current bearing i looks along bin i + s of the view (rotation by s steps)
                v, vok = np.roll(disp, -s), np.roll(ok, -s)
                both = vok & current_valid
                if both.sum() < 10:
                    continue
                d = np.minimum((current[both] - v[both]) ** 2 / (2 * sigma**2), chi2_clip)
                if d.mean() < best:
                    best, best_pose = d.mean(), np.array([x, y, prior_mean[2] + s * step])
    return best_pose
