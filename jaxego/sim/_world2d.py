r"""2D worlds of line segments, ray casting, and simulated range profiles (paper A §IV).

A `World2D` is a set of segments (walls and polygon obstacles) with an obstacle id per
segment. Presets: `corridor()` (paper A Fig. 10a: a corridor with door recesses, the robot
driving along +y) and `cluttered_room(key)` (its "complex environment with many
obstacles"; a random world per key). `raycast` is vectorised over bearings and segments
(O(M·S)); `simulate_range_profile` adds the sensor's noise, dropouts and outliers.
Units: millimetres, radians.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int, PRNGKeyArray

from .._linalg import safe_norm
from ..sensors import AbstractSensorModel, RangeProfile


class World2D(eqx.Module):
    """Segments `(S, 2, 2)` (start and end point) and the obstacle id of each `(S,)`."""

    segments: Float[Array, "num_segments 2 2"]
    obstacle: Int[Array, "num_segments"]

    def __check_init__(self):
        if self.segments.ndim != 3 or self.segments.shape[1:] != (2, 2):
            raise ValueError(f"segments must have shape (S, 2, 2), got {self.segments.shape}")
        if self.obstacle.shape != self.segments.shape[:1]:
            raise ValueError("obstacle must have one id per segment")


def polygon_world(polygons, *, closed: bool | list[bool] = True) -> World2D:
    """Build a world from polygons / polylines (host-side).

    Args:
        polygons: list of `(V_i, 2)` vertex arrays.
        closed: whether each is a closed polygon (one flag or one per polygon).

    Returns:
        The `World2D`; obstacle id = polygon index.
    """
    flags = [closed] * len(polygons) if isinstance(closed, bool) else list(closed)
    segs, ids = [], []
    for i, (poly, c) in enumerate(zip(polygons, flags, strict=True)):
        v = np.asarray(poly, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 2 or len(v) < 2:
            raise ValueError(f"polygon {i} must have shape (V >= 2, 2), got {v.shape}")
        ends = np.roll(v, -1, axis=0) if c else v[1:]
        starts = v if c else v[:-1]
        segs.append(np.stack([starts, ends], axis=1))
        ids.append(np.full(len(starts), i))
    return World2D(jnp.asarray(np.concatenate(segs)), jnp.asarray(np.concatenate(ids)))


def _wall_with_recesses(x: float, y0: float, y1: float, recesses, depth: float) -> np.ndarray:
    """Polyline along x = const from y0 to y1 with rectangular recesses (door niches) pushed
    outward by `depth` (sign of `depth` gives the side).
    """
    pts = [(x, y0)]
    for ys, width in recesses:
        pts += [(x, ys), (x + depth, ys), (x + depth, ys + width), (x, ys + width)]
    pts.append((x, y1))
    return np.asarray(pts)


def corridor(
    *,
    length: float = 12000.0,
    width: float = 1800.0,
    start: float = -3000.0,
    door_width: float = 900.0,
    door_depth: float = 300.0,
    door_spacing: float = 2500.0,
) -> World2D:
    """A straight corridor along +y with door recesses on both walls (paper A Fig. 10a).

    The walls run at x = ±width/2 from y = `start` to `start + length`, closed at both ends;
    doors alternate between the walls every `door_spacing`. Long featureless stretches make
    the along-corridor position (y) poorly observable, as in the paper's experiment.

    Returns:
        The `World2D` (obstacle 0 left wall, 1 right wall, 2–3 the end walls).
    """
    y0, y1 = start, start + length
    doors_l, doors_r = [], []
    y = y0 + 0.5 * door_spacing
    side = 0
    while y + door_width < y1 - 0.25 * door_spacing:
        (doors_l if side == 0 else doors_r).append((y, door_width))
        y += door_spacing
        side = 1 - side
    hw = 0.5 * width
    left = _wall_with_recesses(-hw, y0, y1, doors_l, -door_depth)
    right = _wall_with_recesses(hw, y0, y1, doors_r, door_depth)
    ends = [np.asarray([(-hw, y0), (hw, y0)]), np.asarray([(-hw, y1), (hw, y1)])]
    return polygon_world([left, right] + ends, closed=False)


def _box(centre, half, angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    corners = jnp.asarray([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=centre.dtype) * half
    rot = jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])
    return corners @ rot.T + centre


def _distance_to_polyline(p: Float[Array, "2"], path: Float[Array, "n 2"]):
    a, b = path[:-1], path[1:]
    e = b - a
    t = jnp.clip(jnp.sum((p - a) * e, -1) / jnp.maximum(jnp.sum(e * e, -1), 1e-12), 0.0, 1.0)
    closest = a + t[:, None] * e
    d = safe_norm(p - closest)
    i = jnp.argmin(d)
    return d[i], closest[i]


def cluttered_room(
    key: PRNGKeyArray,
    *,
    size: tuple[float, float] = (8000.0, 6000.0),
    num_obstacles: int = 14,
    obstacle_size: tuple[float, float] = (250.0, 700.0),
    clear_path: Float[ArrayLike, "num_waypoints 2"] | None = None,
    clearance: float = 600.0,
) -> World2D:
    """A rectangular room with random box obstacles (paper A's "complex environment").

    Works under `jit`/`vmap` over `key` (all counts static). Obstacles are rotated boxes with
    half-sides uniform in `obstacle_size`; when `clear_path` (a polyline) is given, any box
    closer than `clearance` (+ its half-diagonal) to it is pushed away, so a robot driving
    the path never collides.

    Args:
        key: PRNG key.
        size: room width (x) and height (y), centred on the origin.
        num_obstacles: static number of boxes.
        obstacle_size: range of box half-sides.
        clear_path: optional `(P, 2)` waypoints to keep free.
        clearance: free distance around the path.

    Returns:
        `World2D` with 4 + 4·num_obstacles segments (obstacle 0 the room walls).
    """
    w, h = size
    dtype = jnp.result_type(float)
    k_c, k_s, k_a = jr.split(key, 3)
    lo = jnp.asarray([-0.5 * w, -0.5 * h], dtype)
    centres = jr.uniform(k_c, (num_obstacles, 2), dtype, lo + 200.0, -lo - 200.0)
    halves = jr.uniform(k_s, (num_obstacles, 2), dtype, obstacle_size[0], obstacle_size[1])
    angles = jr.uniform(k_a, (num_obstacles,), dtype, 0.0, math.pi)
    if clear_path is not None:
        path = jnp.asarray(clear_path, dtype)

        def push(c, half):
            d, closest = _distance_to_polyline(c, path)
            need = clearance + safe_norm(half)
            away = (c - closest) / jnp.maximum(d, 1e-6)
            away = jnp.where(d > 1e-6, away, jnp.asarray([1.0, 0.0], dtype))
            return jnp.where(d < need, closest + need * away, c)

        centres = jax.vmap(push)(centres, halves)
    boxes = jax.vmap(_box)(centres, halves, angles)  # (n, 4, 2)
    box_segs = jnp.stack([boxes, jnp.roll(boxes, -1, axis=1)], axis=2).reshape(-1, 2, 2)
    room = jnp.asarray(
        [[-0.5 * w, -0.5 * h], [0.5 * w, -0.5 * h], [0.5 * w, 0.5 * h], [-0.5 * w, 0.5 * h]],
        dtype,
    )
    room_segs = jnp.stack([room, jnp.roll(room, -1, axis=0)], axis=1)
    ids = jnp.concatenate(
        [jnp.zeros(4, jnp.int32), jnp.repeat(jnp.arange(1, num_obstacles + 1), 4).astype(jnp.int32)]
    )
    return World2D(jnp.concatenate([room_segs, box_segs]), ids)


def raycast(
    world: World2D,
    pose: Float[Array, "3"],
    bearings: Float[Array, "num_bearings"],
    *,
    max_range: float = math.inf,
) -> tuple[Float[Array, "num_bearings"], Bool[Array, "num_bearings"]]:
    r"""Range to the nearest segment along each bearing from a robot pose.

    The ray of bearing $\phi$ leaves $(x, y)$ at world angle $\theta + \phi$. Vectorised over
    bearings × segments.

    Args:
        world: the world.
        pose: robot pose $(x, y, \theta)$ in the world frame.
        bearings: `(M,)` bearings in the robot frame (rad, counter-clockwise).
        max_range: no hit beyond this range.

    Returns:
        `(ranges, hit)`: ranges `(M,)` (`max_range`, or 0 when infinite, where nothing is hit)
        and the hit mask.
    """
    dtype = pose.dtype
    ang = pose[2] + bearings
    u = jnp.stack([jnp.cos(ang), jnp.sin(ang)], axis=-1)[:, None, :]  # (M, 1, 2)
    a = world.segments[None, :, 0].astype(dtype) - pose[:2]
    e = world.segments[None, :, 1].astype(dtype) - world.segments[None, :, 0].astype(dtype)

    def cross(p, q):
        return p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0]

    den = cross(u, e)
    ok = jnp.abs(den) > 1e-12 * (1.0 + safe_norm(e))
    den = jnp.where(ok, den, 1.0)
    t = cross(a, e) / den
    s = cross(a, u) / den
    hit = ok & (t > 1e-9) & (s >= 0) & (s <= 1) & (t < max_range)
    t = jnp.where(hit, t, jnp.inf)
    r = jnp.min(t, axis=1)
    any_hit = jnp.isfinite(r)
    fill = max_range if math.isfinite(max_range) else 0.0
    return jnp.where(any_hit, r, fill), any_hit


def simulate_range_profile(
    key: PRNGKeyArray,
    world: World2D,
    pose: Float[Array, "3"],
    sensor: AbstractSensorModel,
    *,
    num_bearings: int = 360,
    bearing_min: float = -math.pi,
    bearing_step: float | None = None,
    max_range: float = 8000.0,
    min_range: float = 100.0,
    dropout: float = 0.0,
    outlier_fraction: float = 0.0,
) -> RangeProfile:
    r"""Ray-cast a range profile and measure it with the sensor model.

    The measurement is $D(r) + \sigma_D\varepsilon$ (Gaussian, `sensor.measurement_variance`).
    Readings beyond `max_range` or below `min_range`, non-positive measurements and random
    dropouts (probability `dropout`) are invalid; a fraction `outlier_fraction` of readings
    are replaced by a false range uniform in [0.2 r, r] (false stereo matches, people).

    Args:
        key: PRNG key.
        world: the world.
        pose: true robot pose in the world.
        sensor: sensor model.
        num_bearings: static M (360 for paper A's 1° omnistereo profile).
        bearing_min: bearing of index 0.
        bearing_step: default a full circle, 2π/M.
        max_range: sensor range limit.
        min_range: readings nearer than this are invalid.
        dropout: probability that a reading is missing.
        outlier_fraction: probability that a reading is a false (too near) range.

    Returns:
        The `RangeProfile` of measurements.
    """
    if bearing_step is None:
        bearing_step = 2 * math.pi / num_bearings
    dtype = pose.dtype
    bearings = jnp.asarray(bearing_min + bearing_step * np.arange(num_bearings), dtype)
    ranges, hit = raycast(world, pose, bearings, max_range=max_range)
    k_n, k_d, k_o, k_u = jr.split(key, 4)
    fake = ranges * jr.uniform(k_u, ranges.shape, dtype, 0.2, 1.0)
    is_outlier = jr.bernoulli(k_o, outlier_fraction, ranges.shape)
    ranges = jnp.where(is_outlier, fake, ranges)
    ok = hit & (ranges >= min_range) & (ranges < max_range)
    safe_r = jnp.where(ok, ranges, 1.0)
    clean = sensor.range_to_measurement(safe_r)
    noisy = clean + jnp.sqrt(sensor.measurement_variance(clean)) * jr.normal(
        k_n, clean.shape, dtype
    )
    ok = ok & (noisy > 0) & ~jr.bernoulli(k_d, dropout, ranges.shape)
    return RangeProfile(
        jnp.where(ok, noisy, 1.0), ok, bearing_min=bearing_min, bearing_step=bearing_step
    )
