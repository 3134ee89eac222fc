"""TUM (`t tx ty tz qx qy qz qw`) and KITTI (row-major 3×4 `[R|t]`) trajectory files.

TUM quaternions are **xyzw** on disk and wxyz in `jaxego.trajectory.Trajectory`; the
conversion happens here and nowhere else. EuRoC `state_groundtruth_estimate0` csv files
(`t_ns, p xyz, q wxyz, …`) are read by `read_euroc_groundtruth`.
"""

from pathlib import Path

import jax.numpy as jnp
import numpy as np

from ..trajectory import Trajectory
from ._text import ParseError, open_text


def _numeric_rows(path, width: int, *, delimiter=None, skip_invalid: bool = False):
    rows, skipped = [], 0
    with open_text(path) as f:
        for number, line in enumerate(f, start=1):
            text = line.strip()
            if not text or text.startswith("#") or text.startswith("%"):
                continue
            parts = text.split(delimiter) if delimiter else text.split()
            try:
                values = [float(v) for v in parts]
                if len(values) < width:
                    raise ValueError(f"expected {width} numbers, found {len(values)}")
                if not np.all(np.isfinite(values[:width])):
                    raise ValueError("non-finite value")
            except ValueError as err:
                if skip_invalid:
                    skipped += 1
                    continue
                raise ParseError(path, number, line, str(err)) from None
            rows.append(values[:width])
    if not rows:
        raise ValueError(f"{path}: no poses found")
    return np.asarray(rows, np.float64), skipped


def read_tum(path: str | Path, *, dtype=None) -> Trajectory:
    """Read a TUM trajectory (`timestamp tx ty tz qx qy qz qw` per line; `#` comments).

    Raises:
        ParseError: a line with fewer than 8 numbers or a non-finite value (named by number).
    """
    rows, _ = _numeric_rows(path, 8)
    quats = rows[:, [7, 4, 5, 6]]  # xyzw -> wxyz
    norms = np.linalg.norm(quats, axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-2):
        bad = int(np.argmax(np.abs(norms - 1.0)))
        raise ValueError(f"{path}: quaternion of pose {bad} has norm {norms[bad]:.4f}, not 1")
    dtype = dtype or jnp.asarray(0.0).dtype
    return Trajectory(
        rows[:, 0], jnp.asarray(rows[:, 1:4], dtype),
        jnp.asarray(quats / norms[:, None], dtype),
    ).normalized()  # fmt: skip


def write_tum(path: str | Path, trajectory: Trajectory) -> None:
    """Write a TUM trajectory (xyzw on disk); timestamps with 6 decimals, poses with 9."""
    ts = np.asarray(trajectory.timestamps, np.float64)
    p = np.asarray(trajectory.positions, np.float64)
    q = np.asarray(trajectory.quaternions, np.float64)
    with open_text(path, "wt") as f:
        for t, pi, qi in zip(ts, p, q):
            f.write(
                f"{t:.6f} {pi[0]:.9f} {pi[1]:.9f} {pi[2]:.9f} "
                f"{qi[1]:.9f} {qi[2]:.9f} {qi[3]:.9f} {qi[0]:.9f}\n"
            )


def read_kitti(
    path: str | Path, *, timestamps: str | Path | np.ndarray | None = None, dtype=None
) -> Trajectory:
    """Read a KITTI pose file (12 numbers per line, row-major 3×4 `[R|t]`).

    Args:
        timestamps: optional times file (one per line, KITTI `times.txt`) or array;
            otherwise the pose index is the timestamp.
    """
    rows, _ = _numeric_rows(path, 12)
    mats = rows.reshape(-1, 3, 4)
    ts = None
    if timestamps is not None:
        ts = (np.loadtxt(timestamps, ndmin=1) if isinstance(timestamps, (str, Path))
              else np.asarray(timestamps, np.float64))  # fmt: skip
        if ts.shape != (len(mats),):
            raise ValueError(f"{len(mats)} poses but {ts.shape[0]} timestamps")
    dtype = dtype or jnp.asarray(0.0).dtype
    return Trajectory.from_matrices(jnp.asarray(mats, dtype), ts)


def write_kitti(path: str | Path, trajectory: Trajectory) -> None:
    """Write a KITTI pose file (row-major 3×4 `[R|t]`, 12 numbers per line)."""
    mats = np.asarray(trajectory.matrices(), np.float64)[:, :3, :]
    with open_text(path, "wt") as f:
        for m in mats:
            f.write(" ".join(f"{v:.9e}" for v in m.reshape(-1)) + "\n")


def read_euroc_groundtruth(path: str | Path, *, dtype=None) -> Trajectory:
    """Read EuRoC's `state_groundtruth_estimate0/data.csv` (ns timestamps, p xyz, q wxyz)."""
    rows, _ = _numeric_rows(path, 8, delimiter=",")
    dtype = dtype or jnp.asarray(0.0).dtype
    q = rows[:, 4:8] / np.linalg.norm(rows[:, 4:8], axis=1, keepdims=True)
    return Trajectory(rows[:, 0] * 1e-9, jnp.asarray(rows[:, 1:4], dtype),
                      jnp.asarray(q, dtype)).normalized()  # fmt: skip
