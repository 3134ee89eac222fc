r"""One CARMEN laser or odometry line → a record (host-side parsing, no arrays).

Laser messages and their fields (whitespace-separated, metres, radians, seconds):

- `FLASER n r_1 … r_n x y θ odom_x odom_y odom_θ ipc_timestamp host logger_timestamp` —
  the old front-laser format: no beam angles are stored; the beams span 180° from −90°
  (`flaser_bearings`); `x y θ` is the laser pose, `odom_*` the robot pose, from odometry.
- `ROBOTLASER1 type start fov resolution max_range accuracy remission_mode n r_1 … r_n
  n_rem rem_1 … laser_x laser_y laser_θ robot_x robot_y robot_θ tv rv fwd side turn
  ipc_timestamp host logger_timestamp` — angles, maximum range and both poses stored.
- `RAWLASER1` … `RAWLASER4 type start fov resolution max_range accuracy remission_mode n
  r_1 … r_n n_rem rem_1 … ipc_timestamp host logger_timestamp` — angles and maximum range,
  no pose: the odometry comes from the log's `ODOM` messages.
- `ODOM x y θ tv rv accel ipc_timestamp host logger_timestamp`.
"""

import dataclasses
import math

import numpy as np

LASER_MESSAGES = ("FLASER", "ROBOTLASER1", "RAWLASER1", "RAWLASER2", "RAWLASER3", "RAWLASER4")


@dataclasses.dataclass(frozen=True)
class LaserRecord:
    """One parsed laser line.

    Attributes:
        line: its line number in the file (1-based).
        message: the message name (`"FLASER"`, …).
        start: the first beam's bearing (rad, laser frame).
        step: the angular step between beams (rad).
        max_range: the stored maximum range (m), or `None` (`FLASER` stores none).
        ranges: the `n` readings (m).
        laser_pose, robot_pose: `(x, y, θ)` from odometry, or `None` (`RAWLASER*`).
        timestamp: the ipc timestamp (s).
        logger_timestamp: seconds since the log started.
    """

    line: int
    message: str
    start: float
    step: float
    max_range: float | None
    ranges: np.ndarray
    laser_pose: tuple[float, float, float] | None
    robot_pose: tuple[float, float, float] | None
    timestamp: float
    logger_timestamp: float


def flaser_bearings(num_beams: int) -> tuple[float, float]:
    """`(bearing_min, bearing_step)` of an old-format `FLASER` scan of `num_beams` beams: 180°
    from −90°, a step of π/n for even n (180 beams at 1°, 360 at 0.5°) and π/(n − 1) for odd
    n (181, 361)."""
    if num_beams < 2:
        raise ValueError(f"a FLASER scan needs at least 2 beams, got {num_beams}")
    step = np.pi / (num_beams - 1) if num_beams % 2 else np.pi / num_beams
    return -0.5 * np.pi, float(step)


def _floats(fields, what: str) -> list[float]:
    try:
        values = [float(v) for v in fields]
    except ValueError:
        bad = next(v for v in fields if not _is_number(v))
        raise ValueError(f"{what} {bad!r} is not a number") from None
    return values


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _count(text: str, what: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise ValueError(f"{what} {text!r} is not an integer") from None
    if n < 0:
        raise ValueError(f"{what} {n} is negative")
    return n


def _finite(values, what: str) -> None:
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{what} is not finite")


def parse_flaser(f: list[str], line: int) -> LaserRecord:
    """A `FLASER` line's fields (see the module docs)."""
    n = _count(f[1], "beam count")
    if n < 2:
        raise ValueError(f"beam count {n} is below 2")
    need = 2 + n + 9
    if len(f) < need:
        raise ValueError(f"FLASER with {n} beams needs {need} fields, found {len(f)}")
    ranges = np.asarray(_floats(f[2 : 2 + n], "range"), np.float64)
    rest = f[2 + n :]
    laser = _floats(rest[0:3], "laser pose")
    robot = _floats(rest[3:6], "odometry pose")
    stamps = _floats([rest[6], rest[8]], "timestamp")
    _finite(laser + robot, "the pose")
    _finite(stamps, "the timestamp")
    start, step = flaser_bearings(n)
    return LaserRecord(line, "FLASER", start, step, None, ranges, tuple(laser), tuple(robot),
                       stamps[0], stamps[1])  # fmt: skip


def _parse_angles(f: list[str]) -> tuple[float, float, float, int]:
    start, fov, resolution, max_range = _floats(f[2:6], "angle or range field")
    _finite((start, fov, resolution, max_range), "an angle or the maximum range")
    if not resolution > 0:
        raise ValueError(f"angular resolution {resolution} is not positive")
    if not max_range > 0:
        raise ValueError(f"maximum range {max_range} is not positive")
    return start, resolution, max_range, _count(f[8], "beam count")


def parse_robotlaser(f: list[str], line: int) -> LaserRecord:
    """A `ROBOTLASER1` line's fields (see the module docs)."""
    if len(f) < 9:
        raise ValueError(f"ROBOTLASER1 needs at least 9 fields, found {len(f)}")
    start, step, max_range, n = _parse_angles(f)
    if len(f) < 10 + n:
        raise ValueError(f"ROBOTLASER1 with {n} beams is truncated ({len(f)} fields)")
    ranges = np.asarray(_floats(f[9 : 9 + n], "range"), np.float64)
    k = 9 + n
    n_rem = _count(f[k], "remission count")
    k += 1 + n_rem
    need = k + 14
    if len(f) < need:
        raise ValueError(f"ROBOTLASER1 needs {need} fields, found {len(f)}")
    laser = _floats(f[k : k + 3], "laser pose")
    robot = _floats(f[k + 3 : k + 6], "robot pose")
    stamps = _floats([f[k + 11], f[k + 13]], "timestamp")
    _finite(laser + robot, "the pose")
    _finite(stamps, "the timestamp")
    return LaserRecord(line, "ROBOTLASER1", start, step, max_range, ranges, tuple(laser),
                       tuple(robot), stamps[0], stamps[1])  # fmt: skip


def parse_rawlaser(f: list[str], line: int) -> LaserRecord:
    """A `RAWLASER1`…`RAWLASER4` line's fields (see the module docs)."""
    if len(f) < 9:
        raise ValueError(f"{f[0]} needs at least 9 fields, found {len(f)}")
    start, step, max_range, n = _parse_angles(f)
    if len(f) < 10 + n:
        raise ValueError(f"{f[0]} with {n} beams is truncated ({len(f)} fields)")
    ranges = np.asarray(_floats(f[9 : 9 + n], "range"), np.float64)
    k = 9 + n
    n_rem = _count(f[k], "remission count")
    k += 1 + n_rem
    if len(f) < k + 3:
        raise ValueError(f"{f[0]} needs {k + 3} fields, found {len(f)}")
    stamps = _floats([f[k], f[k + 2]], "timestamp")
    _finite(stamps, "the timestamp")
    return LaserRecord(line, f[0], start, step, max_range, ranges, None, None, stamps[0],
                       stamps[1])  # fmt: skip


def parse_odom(f: list[str]) -> tuple[float, float, float, float]:
    """An `ODOM` line → `(ipc_timestamp, x, y, θ)`."""
    if len(f) < 8:
        raise ValueError(f"ODOM needs at least 8 fields, found {len(f)}")
    x, y, theta, t = _floats([f[1], f[2], f[3], f[7]], "ODOM field")
    _finite((x, y, theta, t), "the ODOM pose or timestamp")
    return t, x, y, theta


def parse_laser(f: list[str], line: int) -> LaserRecord:
    """Any laser line (dispatch on its message name)."""
    if f[0] == "FLASER":
        return parse_flaser(f, line)
    if f[0] == "ROBOTLASER1":
        return parse_robotlaser(f, line)
    return parse_rawlaser(f, line)
