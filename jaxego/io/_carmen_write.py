"""Writing a `CarmenLog` as a CARMEN log that `read_carmen` reads back."""

from pathlib import Path

import numpy as np

from ._carmen import CarmenLog
from ._carmen_lines import flaser_bearings
from ._text import open_text


def _check_shapes(log: CarmenLog) -> tuple[int, int]:
    if np.ndim(log.ranges) != 2:
        raise ValueError(f"log.ranges must be (scans, beams), got shape {np.shape(log.ranges)}")
    n_scans, n_beams = log.ranges.shape
    shapes = {"timestamps": (n_scans,), "logger_timestamps": (n_scans,),
              "valid": (n_scans, n_beams), "laser_poses": (n_scans, 3),
              "robot_poses": (n_scans, 3), "bearing_offsets": (n_scans,)}  # fmt: skip
    for name, shape in shapes.items():
        if np.shape(getattr(log, name)) != shape:
            raise ValueError(f"log.{name} has shape {np.shape(getattr(log, name))}, "
                             f"expected {shape}")  # fmt: skip
    if not np.all(np.isfinite(np.where(log.valid, log.ranges, 0.0))):
        raise ValueError("log.ranges has non-finite readings marked valid")
    if np.shape(log.odometry_poses) != (len(log.odometry_timestamps), 3):
        raise ValueError("log.odometry_poses must have one (x, y, θ) row per odometry timestamp")
    if not np.all(np.isfinite(log.laser_poses)) or not np.all(np.isfinite(log.robot_poses)):
        raise ValueError("write_carmen writes FLASER or ROBOTLASER1 lines, which need a pose "
                         "on every scan")  # fmt: skip
    return n_scans, n_beams


def write_carmen(path: str | Path, log: CarmenLog, *, host: str = "jaxego") -> None:
    """Write a `CarmenLog` as a CARMEN log that `read_carmen` reads back.

    One `ODOM` line per odometry message and one laser line per scan (`log.message`:
    `FLASER` or `ROBOTLASER1`, see `jaxego.io.read_carmen`), in ipc-time order, preceded by
    the `PARAM` lines; `.gz`/`.bz2` paths are compressed. Readings are written in metres to
    0.1 mm. A missing reading is written as `0` in `FLASER` (never a return) and as the
    stored maximum range in `ROBOTLASER1`, whose start angle carries each scan's bearing
    offset. `FLASER` stores no beam angles: they must be `flaser_bearings(num_beams)` with no
    offsets, or the log would read back with other bearings. Velocities (not kept by
    `CarmenLog`) are written as zeros.

    Raises:
        ValueError: a `FLASER` log whose bearings are not the format's, a `ROBOTLASER1` log
            without a finite maximum range, another message, inconsistent array shapes, a
            scan without a pose, or a non-finite reading marked valid.
    """
    n_scans, n_beams = _check_shapes(log)
    offsets = np.asarray(log.bearing_offsets, np.float64)
    if log.message == "FLASER":
        start, step = flaser_bearings(n_beams)
        if not (np.isclose(log.bearing_min, start) and np.isclose(log.bearing_step, step)
                and np.allclose(offsets, 0.0)):  # fmt: skip
            raise ValueError(
                f"FLASER stores no beam angles: {n_beams} beams read back at "
                f"({start:.6f}, {step:.6f}) rad, not ({log.bearing_min:.6f}, "
                f"{log.bearing_step:.6f}) with these offsets; write it as ROBOTLASER1"
            )
    elif log.message == "ROBOTLASER1":
        if not np.isfinite(log.max_range):
            raise ValueError("ROBOTLASER1 stores a finite maximum range; log.max_range is inf")
    else:
        raise ValueError(f"write_carmen writes FLASER or ROBOTLASER1 logs, got {log.message!r}")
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
            start = log.bearing_min + offsets[i]
            text = (f"ROBOTLASER1 0 {start:.12f} {fov:.12f} {log.bearing_step:.12f} "
                    f"{log.max_range:.4f} 0.01 0 {n_beams} {r} 0 {laser} {robot} 0 0 0 0 0 "
                    f"{stamp}")  # fmt: skip
        lines.append((log.timestamps[i], len(lines), text))
    lines.sort(key=lambda x: (x[0], x[1]))
    with open_text(path, "wt") as fh:
        fh.write("# CARMEN log written by jaxego.io.write_carmen\n")
        fh.writelines(text + "\n" for _, _, text in lines)
