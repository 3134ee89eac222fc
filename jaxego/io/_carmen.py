r"""CARMEN laser logs (`FLASER`, `ROBOTLASER1`, `ODOM`, `PARAM`; plain, `.gz` or `.bz2`).

Scans become range profiles over the laser's field of view:

- `FLASER n r_1 … r_n x y θ odom_x odom_y odom_θ ipc_timestamp host logger_timestamp`
  (the old format stores no beam angles: the beams span 180° from −90°, i.e. a step of
  π/n for even n — 180 beams at 1°, 360 at 0.5° — and π/(n − 1) for odd n — 181, 361);
  `x y θ` is the laser pose from odometry.
- `ROBOTLASER1 type start_angle fov resolution max_range accuracy remission_mode n r_1 … r_n
  n_rem rem_1 … laser_x laser_y laser_θ robot_x robot_y robot_θ tv rv fwd side turn
  ipc_timestamp host logger_timestamp` (angles and maximum range are stored).

**Missing readings.** A reading is missing when it is not finite, ≤ 0, or at or above the
maximum range. The maximum range is, in order: the `max_range` argument; `ROBOTLASER1`'s
field; else the log's "no return" code, detected as its largest reading if that value holds
at least 0.1 % of all readings (the Intel log: 81.83 m, 2.8 %).

**Corrupt lines.** A line of a known message type that cannot be parsed (too few fields, a
non-number, a beam count that disagrees with the log's) raises `ParseError` naming the file
and line — or, with `on_error="skip"`, is skipped and counted in `CarmenLog.skipped_lines`.
"""

import dataclasses
from collections import Counter
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..geometry import se2_between
from ..sensors import RangeProfile
from ._text import ParseError, open_text

LASER_MESSAGES = ("FLASER", "ROBOTLASER1")
#: a largest reading shared by at least this fraction of readings is a "no return" code
NO_RETURN_FRACTION = 1e-3


class CarmenLog(eqx.Module):
    """Laser scans and odometry of a CARMEN log (NumPy float64, host data).

    Attributes:
        timestamps: `(T,)` ipc timestamps of the scans (s; the relations use these).
        logger_timestamps: `(T,)` seconds since the log started.
        ranges: `(T, n)` readings (m), missing ones as `nan`.
        valid: `(T, n)` which readings are returns.
        laser_poses: `(T, 3)` the laser's odometry pose `(x, y, θ)` at each scan.
        robot_poses: `(T, 3)` the robot's odometry pose at each scan.
        odometry_timestamps, odometry_poses: the `ODOM` messages `(K,)`, `(K, 3)`.
        bearing_min, bearing_step: the beams' angles (rad), static.
        max_range: the maximum range used to flag missing readings (m), static.
        message: `"FLASER"` or `"ROBOTLASER1"`, static.
        skipped_lines: static, corrupt lines skipped (`on_error="skip"`) plus scans dropped
            for repeating an earlier scan's timestamp (scans are put in ipc-time order).
        params: static, the `PARAM` lines as `((name, value), …)`.
    """

    timestamps: np.ndarray
    logger_timestamps: np.ndarray
    ranges: np.ndarray
    valid: np.ndarray
    laser_poses: np.ndarray
    robot_poses: np.ndarray
    odometry_timestamps: np.ndarray
    odometry_poses: np.ndarray
    bearing_min: float = eqx.field(static=True)
    bearing_step: float = eqx.field(static=True)
    max_range: float = eqx.field(static=True)
    message: str = eqx.field(static=True)
    skipped_lines: int = eqx.field(static=True, default=0)
    params: tuple = eqx.field(static=True, default=())

    @property
    def num_scans(self) -> int:
        return int(self.timestamps.shape[0])

    @property
    def num_beams(self) -> int:
        return int(self.ranges.shape[1])

    def profiles(self, *, scale: float = 1.0, dtype=None) -> RangeProfile:
        """Stacked `RangeProfile` `(T, n)`; `scale` converts metres (1000: millimetres)."""
        dtype = dtype or jnp.asarray(0.0).dtype
        values = np.where(self.valid, self.ranges * scale, 1.0)
        return RangeProfile(jnp.asarray(values, dtype), jnp.asarray(self.valid),
                            self.bearing_min, self.bearing_step)  # fmt: skip

    def odometry(self, *, scale: float = 1.0) -> np.ndarray:
        """`(T, 3)` laser motion from scan t-1 to scan t in frame t-1 (row 0 zero)."""
        inc = np.asarray(se2_between(jnp.asarray(self.laser_poses[:-1]),
                                     jnp.asarray(self.laser_poses[1:])))  # fmt: skip
        inc = np.concatenate([np.zeros((1, 3)), inc])
        return inc * np.array([scale, scale, 1.0])

    def with_beam_spacing(
        self, bearing_step: float, bearing_min: float | None = None
    ) -> "CarmenLog":
        """The same log read with another beam spacing (rad) and, optionally, first bearing.

        The old `FLASER` format stores neither (see `flaser_bearings`).
        """
        if not (np.isfinite(bearing_step) and bearing_step > 0):
            raise ValueError(f"bearing_step must be positive, got {bearing_step}")
        start = self.bearing_min if bearing_min is None else float(bearing_min)
        if not np.isfinite(start):
            raise ValueError(f"bearing_min must be finite, got {bearing_min}")
        return dataclasses.replace(self, bearing_step=float(bearing_step), bearing_min=start)

    def take(self, index) -> "CarmenLog":
        """The scans at `index` (a slice or index array); odometry messages are kept."""
        pick = lambda a: a[index]
        return CarmenLog(pick(self.timestamps), pick(self.logger_timestamps),
                         pick(self.ranges), pick(self.valid), pick(self.laser_poses),
                         pick(self.robot_poses), self.odometry_timestamps,
                         self.odometry_poses, self.bearing_min, self.bearing_step,
                         self.max_range, self.message, self.skipped_lines,
                         self.params)  # fmt: skip


def flaser_bearings(num_beams: int) -> tuple[float, float]:
    """`(bearing_min, bearing_step)` of an old-format `FLASER` scan of `num_beams` beams."""
    step = np.pi / (num_beams - 1) if num_beams % 2 else np.pi / num_beams
    return -0.5 * np.pi, float(step)


def _parse_flaser(f):
    n = int(f[1])
    if n < 1:
        raise ValueError("beam count must be positive")
    need = 2 + n + 9
    if len(f) < need:
        raise ValueError(f"FLASER with {n} beams needs {need} fields, found {len(f)}")
    ranges = [float(v) for v in f[2 : 2 + n]]
    rest = f[2 + n :]
    laser = [float(v) for v in rest[0:3]]
    robot = [float(v) for v in rest[3:6]]
    return n, ranges, laser, robot, float(rest[6]), float(rest[8]), None


def _parse_robotlaser(f):
    start, fov, res, max_range = (float(v) for v in f[2:6])
    n = int(f[8])
    ranges = [float(v) for v in f[9 : 9 + n]]
    if len(ranges) != n:
        raise ValueError(f"ROBOTLASER1 with {n} beams is truncated")
    k = 9 + n
    n_rem = int(f[k])
    k += 1 + n_rem
    need = k + 14
    if len(f) < need:
        raise ValueError(f"ROBOTLASER1 needs {need} fields, found {len(f)}")
    laser = [float(v) for v in f[k : k + 3]]
    robot = [float(v) for v in f[k + 3 : k + 6]]
    return n, ranges, laser, robot, float(f[k + 11]), float(f[k + 13]), (start, res, max_range)


def read_carmen(
    path: str | Path,
    *,
    message: str | None = None,
    max_range: float | None = None,
    on_error: str = "raise",
) -> CarmenLog:
    """Read the laser scans and odometry of a CARMEN log.

    Args:
        path: `.clf`, `.log` or any text log; `.gz`/`.bz2` are decompressed.
        message: `"FLASER"` or `"ROBOTLASER1"`; default the laser message the log has most of.
        max_range: readings at or above it are missing (m); default see the module docs.
        on_error: `"raise"` (a `ParseError` naming the line) or `"skip"` (counted).

    Raises:
        ParseError: a corrupt line (with `on_error="raise"`).
        ValueError: no laser scans, or an unknown `message`/`on_error`.
    """
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
    if message is not None and message not in LASER_MESSAGES:
        raise ValueError(f"message must be one of {LASER_MESSAGES}, got {message!r}")
    scans = {m: [] for m in LASER_MESSAGES}
    odom, params, skipped = [], [], 0
    with open_text(path) as fh:
        for number, line in enumerate(fh, start=1):
            f = line.split()
            if not f or f[0].startswith("#"):
                continue
            kind = f[0]
            try:
                if kind == "FLASER":
                    scans[kind].append((number, line, _parse_flaser(f)))
                elif kind == "ROBOTLASER1":
                    scans[kind].append((number, line, _parse_robotlaser(f)))
                elif kind == "ODOM":
                    if len(f) < 8:
                        raise ValueError(f"ODOM needs at least 8 fields, found {len(f)}")
                    odom.append([float(f[7]), float(f[1]), float(f[2]), float(f[3])])
                elif kind == "PARAM" and len(f) >= 3:
                    params.append((f[1], f[2]))
            except (ValueError, IndexError) as err:
                if on_error == "skip":
                    skipped += 1
                    continue
                raise ParseError(path, number, line, f"corrupt {kind} line ({err})") from None
    if message is None:
        message = max(LASER_MESSAGES, key=lambda m: len(scans[m]))
    chosen = scans[message]
    if not chosen:
        raise ValueError(f"{path}: no {message} scans found")
    counts = Counter(rec[2][0] for rec in chosen)
    n_beams = counts.most_common(1)[0][0]
    rows = []
    for number, line, rec in chosen:
        if rec[0] != n_beams:
            if on_error == "skip":
                skipped += 1
                continue
            raise ParseError(path, number, line,
                             f"{rec[0]} beams where the log's scans have {n_beams}")  # fmt: skip
        rows.append(rec)
    ranges = np.asarray([r[1] for r in rows], np.float64)
    geometry = rows[0][6]
    if geometry is not None:
        bearing_min, bearing_step, stored_max = geometry
    else:
        (bearing_min, bearing_step), stored_max = flaser_bearings(n_beams), None
    if max_range is None:
        max_range = stored_max if stored_max else _no_return_code(ranges)
    valid = np.isfinite(ranges) & (ranges > 0) & (ranges < max_range)
    ts = np.asarray([r[4] for r in rows], np.float64)
    order = np.argsort(ts, kind="stable")
    keep = order[np.r_[True, np.diff(ts[order]) > 0]]  # duplicated timestamps: first wins
    odom = np.asarray(odom, np.float64).reshape(-1, 4)
    return CarmenLog(
        timestamps=ts[keep],
        logger_timestamps=np.asarray([r[5] for r in rows], np.float64)[keep],
        ranges=np.where(valid, ranges, np.nan)[keep],
        valid=valid[keep],
        laser_poses=np.asarray([r[2] for r in rows], np.float64)[keep],
        robot_poses=np.asarray([r[3] for r in rows], np.float64)[keep],
        odometry_timestamps=odom[:, 0],
        odometry_poses=odom[:, 1:],
        bearing_min=float(bearing_min),
        bearing_step=float(bearing_step),
        max_range=float(max_range),
        message=message,
        skipped_lines=skipped + int(len(rows) - len(keep)),
        params=tuple(params),
    )


def _no_return_code(ranges: np.ndarray) -> float:
    finite = ranges[np.isfinite(ranges)]
    if finite.size == 0:
        return np.inf
    top = finite.max()
    if np.mean(finite >= top - 1e-6) >= NO_RETURN_FRACTION:
        return float(top - 1e-6)
    return np.inf


def write_carmen(path: str | Path, log: CarmenLog, *, host: str = "jaxego") -> None:
    """Write a `CarmenLog` as a CARMEN log that `read_carmen` reads back.

    One `ODOM` line per odometry message and one laser line per scan (`log.message`:
    `FLASER` or `ROBOTLASER1`, see the module docs), in ipc-time order, preceded by the
    `PARAM` lines; `.gz`/`.bz2` paths are compressed. Readings are written in metres to
    0.1 mm. A missing reading is written as `0` in `FLASER` (never a return) and as the
    stored maximum range in `ROBOTLASER1`. `FLASER` stores no beam angles: they must be
    `flaser_bearings(num_beams)`, or the log would read back with other bearings.
    Velocities (not kept by `CarmenLog`) are written as zeros.

    Raises:
        ValueError: a `FLASER` log whose bearings are not the format's, a `ROBOTLASER1` log
            without a finite maximum range, inconsistent array shapes, or a non-finite
            reading marked valid.
    """
    if np.ndim(log.ranges) != 2:
        raise ValueError(f"log.ranges must be (scans, beams), got shape {np.shape(log.ranges)}")
    n_scans, n_beams = log.ranges.shape
    shapes = {"timestamps": (n_scans,), "logger_timestamps": (n_scans,),
              "valid": (n_scans, n_beams), "laser_poses": (n_scans, 3),
              "robot_poses": (n_scans, 3)}  # fmt: skip
    for name, shape in shapes.items():
        if np.shape(getattr(log, name)) != shape:
            raise ValueError(f"log.{name} has shape {np.shape(getattr(log, name))}, "
                             f"expected {shape}")  # fmt: skip
    if not np.all(np.isfinite(np.where(log.valid, log.ranges, 0.0))):
        raise ValueError("log.ranges has non-finite readings marked valid")
    if np.shape(log.odometry_poses) != (len(log.odometry_timestamps), 3):
        raise ValueError("log.odometry_poses must have one (x, y, θ) row per odometry timestamp")
    if log.message == "FLASER":
        start, step = flaser_bearings(n_beams)
        if not (np.isclose(log.bearing_min, start) and np.isclose(log.bearing_step, step)):
            raise ValueError(
                f"FLASER stores no beam angles: {n_beams} beams read back at "
                f"({start:.6f}, {step:.6f}) rad, not ({log.bearing_min:.6f}, "
                f"{log.bearing_step:.6f}); write it as ROBOTLASER1"
            )
    elif log.message == "ROBOTLASER1":
        if not np.isfinite(log.max_range):
            raise ValueError("ROBOTLASER1 stores a finite maximum range; log.max_range is inf")
    else:
        raise ValueError(f"log.message must be one of {LASER_MESSAGES}, got {log.message!r}")
    missing = 0.0 if log.message == "FLASER" else log.max_range
    ranges = np.where(log.valid, log.ranges, missing)
    lines = []  # (ipc timestamp, order, text)
    for name, value in log.params:
        lines.append((-np.inf, len(lines), f"PARAM {name} {value}"))
    log_start = log.timestamps[0] - log.logger_timestamps[0] if n_scans else 0.0
    for t, pose in zip(log.odometry_timestamps, log.odometry_poses):
        x, y, th = (f"{v:.6f}" for v in pose)
        lines.append((t, len(lines), f"ODOM {x} {y} {th} 0 0 0 {t:.6f} {host} {t - log_start:.6f}"))
    fov = log.bearing_step * (n_beams - 1)
    for i in range(n_scans):
        r = " ".join(f"{v:.4f}" for v in ranges[i])
        laser = " ".join(f"{v:.6f}" for v in log.laser_poses[i])
        robot = " ".join(f"{v:.6f}" for v in log.robot_poses[i])
        stamp = f"{log.timestamps[i]:.6f} {host} {log.logger_timestamps[i]:.6f}"
        if log.message == "FLASER":
            text = f"FLASER {n_beams} {r} {laser} {robot} {stamp}"
        else:
            text = (f"ROBOTLASER1 0 {log.bearing_min:.12f} {fov:.12f} {log.bearing_step:.12f} "
                    f"{log.max_range:.4f} 0.01 0 {n_beams} {r} 0 {laser} {robot} 0 0 0 0 0 "
                    f"{stamp}")  # fmt: skip
        lines.append((log.timestamps[i], len(lines), text))
    lines.sort(key=lambda x: (x[0], x[1]))
    with open_text(path, "wt") as fh:
        fh.write("# CARMEN log written by jaxego.io.write_carmen\n")
        fh.writelines(text + "\n" for _, _, text in lines)
