r"""CARMEN laser logs: every laser message (`FLASER`, `ROBOTLASER1`, `RAWLASER1`–`4`) and
`ODOM`, plain, `.gz` or `.bz2` (line formats: `jaxego.io._carmen_lines`).

**One bearing grid.** Range profiles have a static shape, so every scan of a log is placed on
one grid: the step is the log's angular resolution and the grid starts at the smallest first
bearing. A scan whose first beam lies $k$ whole steps and a fraction $\delta < \Delta\phi$
into the grid fills bins $k \dots k + n - 1$ (beam counts may change within the log: bins a
scan does not cover are missing readings), and $\delta$ is kept as its `bearing_offsets`
entry: the scan is exact in a frame rotated by $+\delta$ from the laser's, which is how the
laser pipeline uses it. Interleaved scanners (four 0.25° phases of a 1° scan) need no
resampling this way. Scans whose angular resolution differs from the log's cannot share the
grid and are treated as corrupt.

**Missing readings.** A reading is missing when it is not finite, ≤ 0, or at or above the
maximum range ("no return"). The maximum range is, in order: the `max_range` argument; the
line's stored maximum (`ROBOTLASER1`, `RAWLASER*`); else the log's "no return" code, detected
as its largest reading if that value holds at least 0.1 % of all readings (Intel: 81.83 m).

**Time order.** Scans are returned in ipc-time order. Scans logged slightly out of order (IPC
jitter: the Intel log has 631, displaced by at most 0.9 s) are put in order and that is
reported once. A scan whose timestamp lies more than `OUT_OF_PLACE_INTERVALS` median scan
intervals from the running median of its neighbours in the file, or that repeats a kept
scan's timestamp, is an error of the log.

**Errors.** With `on_error="raise"` (default) the first corrupt line (too few fields, a
non-number, an angular resolution that is not the log's) or timestamp error raises a
`ParseError` naming the file, the line number and the reason. With `on_error="skip"` such
lines are left out and each is reported (`CarmenLog.reports`). A truncated compressed file
raises, or, with `"skip"`, keeps the lines read before the break and reports it.
"""

import dataclasses
import math
from collections import Counter
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..geometry import se2_between
from ..sensors import RangeProfile
from ._carmen_lines import (
    LASER_MESSAGES,
    LaserRecord,
    parse_laser,
    parse_odom,
)
from ._text import ParseError, open_text

#: a largest reading shared by at least this fraction of readings is a "no return" code
NO_RETURN_FRACTION = 1e-3
#: a scan this many median scan intervals away from its neighbours' running median is out of
#: place (not IPC jitter)
OUT_OF_PLACE_INTERVALS = 30.0
#: scans in the running median that places a scan among its neighbours
_NEIGHBOURS = 11
#: two angular resolutions that differ by less than this (relative) are the same
_STEP_TOLERANCE = 1e-6


@dataclasses.dataclass(frozen=True)
class LogReport:
    """One thing the reader did not take as it stood.

    Attributes:
        line: the line number (1-based; 0 for a report about the whole log).
        kind: `"corrupt"`, `"resolution"`, `"out_of_place"`, `"duplicate"`, `"truncated"`
            or `"reordered"`.
        action: `"skipped"` (the line is left out) or `"kept"`.
        message: what was wrong, in words.
    """

    line: int
    kind: str
    action: str
    message: str

    def __str__(self) -> str:
        where = f"line {self.line}: " if self.line else ""
        return f"{where}{self.message} ({self.action})"


class CarmenLog(eqx.Module):
    """Laser scans and odometry of a CARMEN log (NumPy float64, host data; metres, radians).

    Attributes:
        timestamps: `(T,)` ipc timestamps of the scans (s; the relations use these).
        logger_timestamps: `(T,)` seconds since the log started.
        ranges: `(T, M)` readings on the log's bearing grid (m), missing ones as `nan`.
        valid: `(T, M)` which readings are returns.
        bearing_offsets: `(T,)` each scan's sub-step rotation δ ∈ [0, Δφ) against the grid
            (rad; zeros unless the scans' first bearings differ by fractions of a step).
        laser_poses: `(T, 3)` the laser's odometry pose `(x, y, θ)` stored on each line
            (`nan` for `RAWLASER*` lines, which store none).
        robot_poses: `(T, 3)` the robot's odometry pose stored on each line (`nan` likewise).
        line_numbers: `(T,)` the line each scan came from.
        odometry_timestamps, odometry_poses: the `ODOM` messages in time order `(K,)`,
            `(K, 3)`.
        bearing_min, bearing_step: the grid's first bearing and step (rad), static.
        max_range: the maximum range that flagged missing readings (m), static.
        message: the laser message read (`"FLASER"`, …), static.
        beam_counts: static `((count, scans), …)`, most frequent first.
        reports: static, every line the reader skipped or changed (`LogReport`).
        params: static, the `PARAM` lines as `((name, value), …)`.
    """

    timestamps: np.ndarray
    logger_timestamps: np.ndarray
    ranges: np.ndarray
    valid: np.ndarray
    bearing_offsets: np.ndarray
    laser_poses: np.ndarray
    robot_poses: np.ndarray
    line_numbers: np.ndarray
    odometry_timestamps: np.ndarray
    odometry_poses: np.ndarray
    bearing_min: float = eqx.field(static=True)
    bearing_step: float = eqx.field(static=True)
    max_range: float = eqx.field(static=True)
    message: str = eqx.field(static=True)
    beam_counts: tuple = eqx.field(static=True, default=())
    reports: tuple = eqx.field(static=True, default=())
    params: tuple = eqx.field(static=True, default=())

    @property
    def num_scans(self) -> int:
        return int(self.timestamps.shape[0])

    @property
    def num_beams(self) -> int:
        """`M`, the bins of the bearing grid."""
        return int(self.ranges.shape[1])

    @property
    def skipped_lines(self) -> int:
        """How many lines were left out (`reports` says which and why)."""
        return sum(r.action == "skipped" for r in self.reports)

    @property
    def has_line_poses(self) -> bool:
        """Whether every scan's line stores an odometry pose (not `RAWLASER*`)."""
        return bool(np.all(np.isfinite(self.laser_poses)))

    def profiles(self, *, scale: float = 1.0, dtype=None) -> RangeProfile:
        """Stacked `RangeProfile` `(T, M)`; `scale` converts metres (1000: millimetres)."""
        dtype = dtype or jnp.asarray(0.0).dtype
        values = np.where(self.valid, self.ranges * scale, 1.0)
        return RangeProfile(jnp.asarray(values, dtype), jnp.asarray(self.valid),
                            self.bearing_min, self.bearing_step)  # fmt: skip

    def odometry(self, *, scale: float = 1.0) -> np.ndarray:
        """`(T, 3)` laser motion from scan t-1 to scan t in frame t-1 (row 0 zero), from the
        lines' own laser poses; `scale` converts metres.

        Raises:
            ValueError: the lines store no poses (`RAWLASER*`: use the `ODOM` messages).
        """
        if not self.has_line_poses:
            raise ValueError(f"{self.message} lines store no pose: use the log's ODOM messages")
        return increments(self.laser_poses, scale=scale)

    def with_beam_spacing(
        self, bearing_step: float, bearing_min: float | None = None
    ) -> "CarmenLog":
        """The same log read with another beam spacing (rad) and, optionally, first bearing
        (the old `FLASER` format stores neither, see `flaser_bearings`)."""
        if not (np.isfinite(bearing_step) and bearing_step > 0):
            raise ValueError(f"bearing_step must be positive, got {bearing_step}")
        start = self.bearing_min if bearing_min is None else float(bearing_min)
        if not np.isfinite(start):
            raise ValueError(f"bearing_min must be finite, got {bearing_min}")
        return dataclasses.replace(self, bearing_step=float(bearing_step), bearing_min=start)

    def take(self, index) -> "CarmenLog":
        """The scans at `index` (a slice or index array); odometry messages are kept."""
        fields = ("timestamps", "logger_timestamps", "ranges", "valid", "bearing_offsets",
                  "laser_poses", "robot_poses", "line_numbers")  # fmt: skip
        return dataclasses.replace(self, **{f: getattr(self, f)[index] for f in fields})


def increments(poses: np.ndarray, *, scale: float = 1.0) -> np.ndarray:
    """`(T, 3)` motions between consecutive poses `(T, 3)`, each in the earlier pose's frame
    (row 0 zero); `scale` multiplies the translations."""
    poses = np.asarray(poses, np.float64)
    inc = np.asarray(se2_between(jnp.asarray(poses[:-1]), jnp.asarray(poses[1:])), np.float64)
    inc = np.concatenate([np.zeros((1, 3)), inc])
    return inc * np.array([scale, scale, 1.0])


def _check_file(path: Path) -> None:
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a directory, not a CARMEN log")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: the file is empty")


def _read_lines(path: Path, on_error: str, reports: list) -> list[tuple[int, str]]:
    """All lines `(number, text)`; a truncated compressed file raises or is cut (`skip`)."""
    lines = []
    try:
        with open_text(path) as fh:
            for number, line in enumerate(fh, start=1):
                lines.append((number, line))
    except (EOFError, OSError) as err:
        where = len(lines)
        reason = f"the file is truncated or damaged after line {where} ({err})"
        if on_error == "raise":
            raise ParseError(path, where, lines[-1][1] if lines else "", reason) from None
        reports.append(LogReport(where, "truncated", "kept", reason + "; read up to there"))
        if lines:  # the last line read may itself be cut
            lines.pop()
    return lines


def read_carmen(
    path: str | Path,
    *,
    message: str | None = None,
    max_range: float | None = None,
    on_error: str = "raise",
) -> CarmenLog:
    """Read the laser scans and odometry of a CARMEN log (see the module docs).

    Args:
        path: `.clf`, `.log` or any text log; `.gz`/`.bz2` are decompressed.
        message: one of `LASER_MESSAGES`; default the laser message the log has most of.
        max_range: readings at or above it are missing (m); default see the module docs.
        on_error: `"raise"` (a `ParseError` naming the line) or `"skip"` (left out and
            reported in `CarmenLog.reports`).

    Raises:
        FileNotFoundError, IsADirectoryError: `path` is not a file.
        ParseError: a corrupt line, a timestamp error or a truncated file (`"raise"`).
        ValueError: an empty file, no laser scans, or an unknown `message`/`on_error`.
    """
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
    if message is not None and message not in LASER_MESSAGES:
        raise ValueError(f"message must be one of {LASER_MESSAGES}, got {message!r}")
    if max_range is not None and not (math.isfinite(max_range) and max_range > 0):
        raise ValueError(f"max_range must be positive and finite, got {max_range!r}")
    path = Path(path)
    _check_file(path)
    reports: list[LogReport] = []

    def fail(number: int, line: str, kind: str, reason: str) -> None:
        if on_error == "raise":
            raise ParseError(path, number, line, reason)
        reports.append(LogReport(number, kind, "skipped", reason))

    scans = {m: [] for m in LASER_MESSAGES}
    odom, params, text = [], [], {}
    for number, line in _read_lines(path, on_error, reports):
        f = line.split()
        if not f or f[0].startswith("#"):
            continue
        kind = f[0]
        try:
            if kind in scans:
                scans[kind].append(parse_laser(f, number))
                text[number] = line
            elif kind == "ODOM":
                odom.append(parse_odom(f))
            elif kind == "PARAM" and len(f) >= 3:
                params.append((f[1], f[2]))
        except (ValueError, IndexError) as err:
            fail(number, line, "corrupt", f"corrupt {kind} line ({err})")
    if message is None:
        message = max(LASER_MESSAGES, key=lambda m: len(scans[m]))
    records = scans[message]
    if not records:
        raise ValueError(f"{path}: no {message} scans found")
    records = _common_resolution(records, fail, text)
    records = _time_order(records, fail, text, reports)
    return _assemble(records, message, max_range, odom, params, reports)


def _common_resolution(records: list[LaserRecord], fail, text) -> list[LaserRecord]:
    steps = Counter(round(r.step, 9) for r in records)
    step = steps.most_common(1)[0][0]
    kept = []
    for r in records:
        if abs(r.step - step) > _STEP_TOLERANCE * step:
            fail(r.line, text[r.line], "resolution",
                 f"angular resolution {r.step:.6g} rad differs from the log's {step:.6g} rad")  # fmt: skip
            continue
        kept.append(r)
    return kept


def _time_order(records: list[LaserRecord], fail, text, reports) -> list[LaserRecord]:
    """Refuse (or skip) out-of-place and repeated timestamps, then sort (reported)."""
    ts = np.asarray([r.timestamp for r in records])
    if len(ts) >= 3:
        positive = np.diff(np.sort(ts))
        positive = positive[positive > 0]
        interval = float(np.median(positive)) if positive.size else 0.0
        h = _NEIGHBOURS // 2
        padded = np.pad(ts, h, mode="edge")
        windows = np.lib.stride_tricks.sliding_window_view(padded, _NEIGHBOURS)
        running = np.median(windows, axis=1)
        far = np.abs(ts - running) > OUT_OF_PLACE_INTERVALS * interval
    else:
        far = np.zeros(len(ts), bool)
    kept, seen = [], set()
    for r, out in zip(records, far):
        if out:
            fail(r.line, text[r.line], "out_of_place",
                 f"timestamp {r.timestamp:.6f} s is far from its neighbours' (more than "
                 f"{OUT_OF_PLACE_INTERVALS:g} scan intervals)")  # fmt: skip
            continue
        if r.timestamp in seen:
            fail(r.line, text[r.line], "duplicate",
                 f"timestamp {r.timestamp:.6f} s repeats an earlier scan's")  # fmt: skip
            continue
        seen.add(r.timestamp)
        kept.append(r)
    order = sorted(range(len(kept)), key=lambda i: kept[i].timestamp)
    moved = sum(i != j for i, j in enumerate(order))
    if moved:
        shift = max(abs(i - j) for i, j in enumerate(order))
        reports.append(LogReport(0, "reordered", "kept",
                                 f"{moved} scans were logged out of time order and were put in "
                                 f"time order (displaced by at most {shift} scans)"))  # fmt: skip
    return [kept[i] for i in order]


def _assemble(records, message, max_range, odom, params, reports) -> CarmenLog:
    step = records[0].step
    grid_min = min(r.start for r in records)
    whole, offsets = [], []
    for r in records:
        k = math.floor((r.start - grid_min) / step + 1e-6)
        whole.append(k)
        offsets.append(max(0.0, (r.start - grid_min) - k * step))
    m = max(k + len(r.ranges) for k, r in zip(whole, records))
    ranges = np.full((len(records), m), np.nan)
    for i, (k, r) in enumerate(zip(whole, records)):
        ranges[i, k : k + len(r.ranges)] = r.ranges
    stored = [r.max_range for r in records if r.max_range is not None]
    if max_range is None:
        max_range = min(stored) if stored else _no_return_code(ranges)
    valid = np.isfinite(ranges) & (ranges > 0) & (ranges < max_range)
    no_pose = (np.nan, np.nan, np.nan)
    odom = np.asarray(odom, np.float64).reshape(-1, 4)
    odom = odom[np.argsort(odom[:, 0], kind="stable")]
    counts = Counter(len(r.ranges) for r in records).most_common()
    return CarmenLog(
        timestamps=np.asarray([r.timestamp for r in records]),
        logger_timestamps=np.asarray([r.logger_timestamp for r in records]),
        ranges=np.where(valid, ranges, np.nan),
        valid=valid,
        bearing_offsets=np.asarray(offsets),
        laser_poses=np.asarray([r.laser_pose or no_pose for r in records], np.float64),
        robot_poses=np.asarray([r.robot_pose or no_pose for r in records], np.float64),
        line_numbers=np.asarray([r.line for r in records], np.int64),
        odometry_timestamps=odom[:, 0],
        odometry_poses=odom[:, 1:],
        bearing_min=float(grid_min),
        bearing_step=float(step),
        max_range=float(max_range),
        message=message,
        beam_counts=tuple(counts),
        reports=tuple(reports),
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



