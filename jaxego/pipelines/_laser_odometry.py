r"""Laser odometry over a whole CARMEN log, with one default that holds on any log.

`laser_odometry(log)` runs in the log's own unit and takes every setting from rules that do
not look at ground truth:

1. **Calibration on the log itself** (`calibrate_log`): the odometry source (line poses or
   `ODOM` at an estimated latency), the laser's σ and the odometry noise model.
2. **Method** (default `LocalMap()`): each scan is matched against a local map of the last
   `map_scans` scans, with the odometry as the prior; a response on the lattice's rim is
   re-matched on wider lattices, a match that does not agree is skipped for the odometry, and
   in a match's unconstrained directions (a corridor) the odometry is used
   (`filtering._local_map_odometry`). The matcher is `scan_match`'s default: the likelihood
   of the calibrated σ, refined below the cells, with a split-sample covariance. Paper A's
   window filter (`WindowFilter`) and its comparison methods stay available.
3. **Lattice** (`plan_laser_lattice`): `plan_lattice`'s unit-free rule on the 90th
   percentile of the log's odometry covariances, two θ phases a bearing step.
4. **Run** in compiled chunks (`checkpoint` makes it resumable), then the estimated poses are
   turned back from the scans' grid frames (`CarmenLog.bearing_offsets`) to the laser's.

What each scan did is in `LaserOdometrySolution.scan_report()`; `health()` summarises it.
"""

import hashlib
import os
import pickle
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._results import result_name
from ..calibration._laser_log import LogCalibration, calibrate_log, scan_poses
from ..filtering import (
    ACTIONS,
    AbstractEgoMotionMethod,
    EgoMotionSolution,
    InnovationConsistency,
    LocalMap,
    egomotion_method,
    innovation_consistency,
    run_egomotion,
)
from ..geometry import se2_compose
from ..io import CarmenLog, increments
from ..scan_matching import LatticeShape, MatchParameters, plan_lattice
from ..sensors import LaserSensor

#: the consistency band of the innovations: Σ NIS / Σ dof outside it is reported
CONSISTENCY_BAND = (0.5, 2.0)


def plan_laser_lattice(
    odometry_cov: np.ndarray, *, bearing_step: float, theta_phases: int = 2
) -> LatticeShape:
    """`plan_lattice` on the 90th percentile of a log's odometry covariances `(T, 3, 3)`:
    larger priors stretch it (the `"scaled"` rule), a truth outside it is re-matched."""
    cov = np.asarray(odometry_cov, np.float64)[1:]
    return plan_lattice(np.percentile(cov, 90, axis=0), bearing_step=bearing_step,
                        theta_phases=theta_phases)  # fmt: skip


class Checkpoint:
    """A run's progress in one file: after each chunk, the next scan, the scan carry and the
    outputs so far, with a fingerprint of the inputs; `load` returns them only for the same
    inputs. Written atomically (a temporary file, then a rename)."""

    def __init__(self, path: str | Path, fingerprint: str):
        self.path, self.fingerprint = Path(path), fingerprint

    def load(self):
        if not self.path.is_file():
            return None
        try:
            with open(self.path, "rb") as fh:
                saved = pickle.load(fh)
        except (OSError, pickle.UnpicklingError, EOFError):
            return None
        if saved.get("fingerprint") != self.fingerprint:
            return None
        to_jax = lambda t: jax.tree_util.tree_map(jnp.asarray, t)  # noqa: E731
        return saved["next"], to_jax(saved["carry"]), to_jax(saved["outputs"])

    def save(self, next_scan: int, carry, outputs) -> None:
        to_np = lambda t: jax.tree_util.tree_map(np.asarray, t)  # noqa: E731
        state = {"fingerprint": self.fingerprint, "next": int(next_scan),
                 "carry": to_np(carry), "outputs": to_np(outputs)}  # fmt: skip
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "wb") as fh:
            pickle.dump(state, fh)
        os.replace(tmp, self.path)

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


def _fingerprint(log: CarmenLog, settings: dict) -> str:
    h = hashlib.sha256()
    for a in (log.timestamps, log.ranges, log.laser_poses, log.odometry_poses):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(repr(sorted(settings.items())).encode())
    return h.hexdigest()


class LaserOdometrySolution(eqx.Module):
    """The estimate of `laser_odometry` (NumPy; the log's unit and frame).

    Attributes:
        timestamps: `(T,)` ipc timestamps.
        poses: `(T, 3)` estimated laser poses, anchored at the first odometry pose.
        odometry_poses: `(T, 3)` the odometry's laser poses (the calibrated source).
        solution: the `EgoMotionSolution` (the first scan's grid frame).
        calibration: the `LogCalibration` used.
        lattice_shape: the lattice used.
        method: the `AbstractEgoMotionMethod` that ran.
        seconds: wall time (calibration and compilation included), static.
    """

    timestamps: np.ndarray
    poses: np.ndarray
    odometry_poses: np.ndarray
    solution: EgoMotionSolution
    calibration: LogCalibration
    lattice_shape: LatticeShape = eqx.field(static=True)
    method: AbstractEgoMotionMethod
    seconds: float = eqx.field(static=True)

    def innovation_consistency(self) -> InnovationConsistency:
        """The run's normalised innovations summarised (`nan` where the method has none)."""
        return innovation_consistency(self.solution.innovation_nis, self.solution.innovation_dof)

    def scan_report(self) -> dict[str, np.ndarray]:
        """Per scan: timestamp, action (`ACTIONS` name), the newest match's result code name,
        edge mass, inlier fraction, covariance inflation and innovation NIS."""
        s = self.solution
        codes = np.asarray(s.match_results[:, 0])
        return {
            "timestamp": self.timestamps,
            "action": np.asarray(ACTIONS)[np.asarray(s.actions)],
            "match_result": np.asarray([result_name(c) for c in codes]),
            "edge_mass": np.asarray(s.edge_mass),
            "inlier_fraction": np.asarray(s.inlier_fraction),
            "covariance_inflation": np.asarray(s.covariance_inflation),
            "innovation_nis": np.asarray(s.innovation_nis),
        }

    def health(self) -> dict:
        """Counts of the scans' actions and match results, where each action happened (the
        first scans of each), and the innovation consistency against its band."""
        rep = self.scan_report()
        action = rep["action"][1:]
        out = {"scans": int(len(self.timestamps)),
               "actions": {a: int(np.sum(action == a)) for a in ACTIONS}}  # fmt: skip
        out["first_scans"] = {a: (np.nonzero(action == a)[0][:10] + 1).tolist() for a in ACTIONS
                              if a != "matched"}  # fmt: skip
        results, counts = np.unique(rep["match_result"][1:], return_counts=True)
        out["match_results"] = dict(zip(results.tolist(), counts.tolist()))
        c = self.innovation_consistency()
        ratio = float(c.ratio)
        out["innovation_consistency"] = {k: float(v) for k, v in c._asdict().items()}
        out["consistent"] = bool(np.isnan(ratio) or CONSISTENCY_BAND[0] <= ratio
                                 <= CONSISTENCY_BAND[1])  # fmt: skip
        return out


def laser_odometry(
    log: CarmenLog,
    *,
    method: AbstractEgoMotionMethod | str = LocalMap(),
    calibration: LogCalibration | None = None,
    params: MatchParameters | None = None,
    lattice_shape: LatticeShape | None = None,
    chunk_size: int = 512,
    progress: bool = False,
    checkpoint: str | Path | None = None,
) -> LaserOdometrySolution:
    """Laser odometry over a whole log (see the module docs).

    Args:
        log: from `jaxego.io.read_carmen` (any laser message; metres).
        method: the estimator (`run_egomotion`'s): `LocalMap()` (default), or e.g.
            `WindowFilter(k=5, match_lags=(1, 6))` (paper A's window filter with two matches
            a scan, see `window_match_lags`), or a method's name.
        calibration: default `calibrate_log(log)`.
        params: the matcher (default `MatchParameters()`).
        lattice_shape: default `plan_laser_lattice`.
        chunk_size: scans per compiled chunk.
        progress: a tqdm bar of the scans.
        checkpoint: a file for the run's progress: a run interrupted after some chunks
            continues from there when called again with the same inputs; removed at the end.

    Raises:
        ValueError: fewer than 2 scans, or an unknown method.
    """
    if log.num_scans < 2:
        raise ValueError(f"need at least 2 scans, got {log.num_scans}")
    method = egomotion_method(method)
    if not (isinstance(chunk_size, int) and chunk_size >= 1):
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
    start = time.perf_counter()
    calibration = calibrate_log(log) if calibration is None else calibration
    poses = scan_poses(log, calibration.source, calibration.mount)
    inc = increments(poses)
    cov = np.asarray(calibration.noise.covariance(jnp.asarray(inc)))
    if lattice_shape is None:
        lattice_shape = plan_laser_lattice(cov, bearing_step=log.bearing_step)
    sensor = LaserSensor(calibration.sigma)
    prof = log.profiles()
    dtype = prof.values.dtype
    saver = None
    if checkpoint is not None:
        settings = dict(method=repr(method), chunk=chunk_size, calibration=repr(calibration), params=repr(params),
                        lattice=repr(lattice_shape))  # fmt: skip
        saver = Checkpoint(checkpoint, _fingerprint(log, settings))
    sol = run_egomotion(prof, jnp.asarray(inc, dtype), jnp.asarray(cov, dtype), sensor=sensor,
                        method=method, params=params, lattice_shape=lattice_shape,
                        timestamps=log.timestamps, chunk_size=min(chunk_size, log.num_scans - 1),
                        progress=progress, checkpoint=saver)  # fmt: skip
    est = np.asarray(sol.poses, np.float64)
    origin = poses[0]
    est = np.asarray(se2_compose(jnp.asarray(origin)[None], jnp.asarray(est)), np.float64)
    back = np.zeros_like(est)
    back[:, 2] = -log.bearing_offsets
    est = np.asarray(se2_compose(jnp.asarray(est), jnp.asarray(back)), np.float64)
    odo = np.asarray(se2_compose(jnp.asarray(poses), jnp.asarray(back)), np.float64)
    if saver is not None:
        saver.remove()
    return LaserOdometrySolution(log.timestamps, est, odo, sol, calibration, lattice_shape, method,
                               time.perf_counter() - start)  # fmt: skip


def window_match_lags(spec: tuple[int, ...] | str | None, k: int) -> tuple[int, ...] | None:
    """`WindowFilter.match_lags` from a short spec: `"ends"` → `(1, k + 1)`, the newest scan
    and the scan leaving the window, two matches a scan whatever k (for k = 1 that is all of
    them: `None`); `"all"` or `None` → `None`, all k + 1 matches (the paper); a tuple of
    lags as it is (checked by `WindowFilter`).

    Raises:
        ValueError: an unknown word.
    """
    if isinstance(spec, str):
        if spec not in ("ends", "all"):
            raise ValueError(f"match lags must be 'ends', 'all', None or lags, got {spec!r}")
        return None if spec == "all" or k == 1 else (1, k + 1)
    return None if spec is None else tuple(spec)


def trajectory_figure(path: str | Path, result: LaserOdometrySolution, *, title: str = "",
                      relation_times=None, relation_errors=None) -> Path:  # fmt: skip
    """Save a PNG: the estimate over the odometry; with relations, their translation error
    over time (at the relations' first timestamps) below it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = 2 if relation_errors is not None else 1
    fig, axes = plt.subplots(rows, 1, figsize=(6.5, 6.5 if rows == 1 else 9),
                             gridspec_kw={"height_ratios": [3, 1][:rows]}, squeeze=False)  # fmt: skip
    ax = axes[0, 0]
    ax.plot(result.odometry_poses[:, 0], result.odometry_poses[:, 1], lw=0.6, color="0.6",
            label="odometry")  # fmt: skip
    ax.plot(result.poses[:, 0], result.poses[:, 1], lw=0.8, color="C0",
            label=f"jaxego ({type(result.method).__name__})")  # fmt: skip
    skipped = np.asarray(result.solution.actions) == ACTIONS.index("odometry")
    if skipped.any():
        ax.plot(result.poses[skipped, 0], result.poses[skipped, 1], "x", ms=3, color="C3",
                label="match skipped")  # fmt: skip
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    if relation_errors is not None:
        ax2 = axes[1, 0]
        t = np.asarray(relation_times) - result.timestamps[0]
        ax2.plot(t, relation_errors, ".", ms=2)
        ax2.set_xlabel("time (s)")
        ax2.set_ylabel("relation error (m)")
        ax2.set_yscale("log")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


