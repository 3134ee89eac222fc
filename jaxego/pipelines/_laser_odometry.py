r"""Paper A on a real robot: laser-log odometry with the window filter (SPEC §A3–A4).

A CARMEN log (`jaxego.io.read_carmen`) becomes range profiles in millimetres with the laser
sensor model ($D = r$), the log's wheel odometry becomes the matcher's prior, and
`run_egomotion` runs over the whole log in compiled chunks.

**How the parameters are chosen** (no look at the evaluation relations):

- *Laser σ* — 10 mm: the SICK LMS-200 datasheet's 5 mm statistical error, the log's 1 cm
  range quantisation (2.9 mm) and the predicted view's surface interpolation error, rounded up.
- *Odometry noise* — `calibrate_odometry_noise` fits the model of `OdometryNoise` to the
  differences between odometry increments and scan matches made with a deliberately broad
  prior on a random subset of consecutive scan pairs of the same log (maximum likelihood by
  iteratively reweighted least squares; residuals beyond 5 robust σ are dropped).
- *κ, χ² level, lattice* — jaxego's calibrated matcher rule (`kappa_rule="likelihood"`,
  κ = 1, cell variance, χ²(0.99) clip, `n_sigma` = 3, from the simulation study), two sub-bin
  θ phases (the laser's 1° bins are coarser than its orientation accuracy); four refinement
  passes of 3 × 3 × 5 cells (`MatchParameters.refinement_passes`), without which the estimate
  is quantised to the lattice cells. Their number and θ resolution are set by numerical convergence
  (`benchmarks/study_laser_refinement.py`, on the log's own scan pairs): the cheapest setting
  whose estimates agree with a much finer refinement to within the matcher's own standard
  deviation. (Until session 11, one pass of 3 × 3 × 2: its θ quantisation, ~7.6 σ_θ RMS,
  accumulated along the log as a heading random walk.)
- *Window* — the paper's k = 5, but of its six matches a scan only two are computed, against
  the newest scan and the scan leaving the window (`match_lags="ends"`), for throughput: the
  cost of k = 1 with the six-scan baseline of k = 5. `benchmarks/study_laser_window.py`
  checks the choice on simulated laser runs: at two matches a scan, k = 1 and 3 are clearly
  worse than k = 5, and k = 5, 8 and 10 are within one standard error of each other.
- *Heavy tails* (beyond the paper; session 15; off by default) — the window filter's
  Student-t update (`robust="auto"`): a pilot run of the Gaussian filter over the log's first
  `ROBUST_PILOT_SCANS` scans gives the normalised innovations of its matches, to which
  `filtering.fit_innovation_t` fits ν and c by maximum likelihood
  (`calibrate_robust_update`); the run then down-weights the matches in the tail. The t
  model describes the innovations far better than the Gaussian, but on the Intel log the
  reweighted estimate is no more accurate (README), so the paper's filter stays the default.
- *Local map* (beyond the paper; session 19; `method="local_map"`) — one match a scan
  against the last `map_scans` scans fused into one reference (`scan_matching.
  fused_reference`); N = 26 by the window study's one-standard-error rule in simulation
  (`study_laser_window.py --local-map`). On the Intel log it is the most accurate setting
  here and the fastest (README).
"""

import dataclasses
import time
import warnings
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..filtering import (
    EgoMotionSolution,
    InnovationConsistency,
    StudentTFit,
    fit_innovation_t,
    innovation_consistency,
    run_egomotion,
)
from ..filtering._egomotion import check_match_lags
from ..geometry import se2_between, se2_compose
from ..io import CarmenLog
from ..scan_matching import LatticeShape, MatchParameters, plan_lattice, scan_match
from ..sensors import LaserSensor, RangeProfile
from ..sensors._models import _as_float

#: metres → the matcher's millimetres
MM = 1000.0
LASER_SIGMA_MM = 10.0
#: refinement of each match: passes of a 3 × 3 × P lattice, chosen by numerical convergence
#: on the log's own scan pairs (`benchmarks/study_laser_refinement.py`)
REFINEMENT_PASSES = 4
REFINEMENT_THETA_PHASES = 5
#: the paper's window; with `match_lags="ends"` it costs two matches a scan, like k = 1
#: (`benchmarks/study_laser_window.py`)
WINDOW_K = 5
#: scans of the Gaussian pilot run that `calibrate_robust_update` fits the t model to
ROBUST_PILOT_SCANS = 3000


class OdometryNoise(eqx.Module):
    r"""Wheel-odometry noise per scan step of length $d$ (mm) and turn $|\Delta\theta|$:

    $\sigma_x^2 = \sigma_y^2 = (a\,d)^2 + b^2$,
    $\sigma_\theta^2 = (c\,|\Delta\theta|)^2 + (e\,d)^2 + f^2$, independent components.
    """

    translation_ratio: Float[Array, ""] = eqx.field(converter=_as_float, default=0.1)
    translation_floor: Float[Array, ""] = eqx.field(converter=_as_float, default=10.0)
    rotation_ratio: Float[Array, ""] = eqx.field(converter=_as_float, default=0.1)
    rotation_per_length: Float[Array, ""] = eqx.field(converter=_as_float, default=2e-4)
    rotation_floor: Float[Array, ""] = eqx.field(converter=_as_float, default=0.009)

    def covariance(self, increments: Float[Array, "T 3"]) -> Float[Array, "T 3 3"]:
        """`(T, 3, 3)` diagonal covariances of odometry increments `(T, 3)` (mm, rad)."""
        inc = jnp.asarray(increments)
        d = jnp.hypot(inc[:, 0], inc[:, 1])
        v_xy = (self.translation_ratio * d) ** 2 + self.translation_floor**2
        v_t = ((self.rotation_ratio * inc[:, 2]) ** 2 + (self.rotation_per_length * d) ** 2
               + self.rotation_floor**2)  # fmt: skip
        return jax.vmap(jnp.diag)(jnp.stack([v_xy, v_xy, v_t], axis=-1)).astype(inc.dtype)


def laser_match_parameters(
    refinement_passes: int = REFINEMENT_PASSES,
    refinement_theta_phases: int = REFINEMENT_THETA_PHASES,
) -> MatchParameters:
    """The matcher parameters of the laser pipeline (see the module docstring).

    `refinement_passes` passes of a 3 × 3 × `refinement_theta_phases` lattice (0: none); fewer
    passes are faster (1 pass of 3 × 3 × 2, the setting until session 11, runs the Intel log
    ~3× faster) but quantise each match's estimate.
    """
    refine = LatticeShape(3, 3, 1, refinement_theta_phases) if refinement_passes else None
    return MatchParameters(kappa=1.0, kappa_rule="likelihood", cell_variance=True,
                           n_sigma=3.0, spacing=20.0, refinement_passes=refinement_passes,
                           refinement_shape=refine)  # fmt: skip


def _features(inc):
    d = np.hypot(inc[:, 0], inc[:, 1])
    xy = np.stack([d**2, np.ones_like(d)], axis=1)
    th = np.stack([inc[:, 2] ** 2, d**2, np.ones_like(d)], axis=1)
    return xy, th


def _irls(features, r2, minimum, iters=30):
    """Gaussian ML of a variance linear in non-negative coefficients (IRLS, robust trim).

    Each step solves the weighted least squares of $r^2$ on the features with weights
    $1/v^2$ (the Gaussian Fisher weights of a variance), clipping coefficients at `minimum`;
    residuals beyond 5 σ of the current model are left out (failed matches).
    """
    coef = np.asarray(minimum, np.float64).copy()
    coef[-1] = max(np.median(r2), minimum[-1])
    for _ in range(iters):
        v = features @ coef
        keep = r2 <= 25.0 * v
        w = 1.0 / v[keep]
        a = features[keep] * w[:, None]
        coef, *_ = np.linalg.lstsq(a, r2[keep] * w, rcond=None)
        coef = np.maximum(coef, minimum)
    return coef, keep


def _default_noise(reason: str) -> OdometryNoise:
    warnings.warn(f"odometry noise not calibrated ({reason}); using OdometryNoise() defaults",
                  stacklevel=3)  # fmt: skip
    return OdometryNoise()


def calibrate_odometry_noise(
    log: CarmenLog,
    *,
    sensor: LaserSensor | None = None,
    params: MatchParameters | None = None,
    num_pairs: int = 300,
    seed: int = 0,
    min_pairs: int = 30,
) -> OdometryNoise:
    """Fit `OdometryNoise` to matches of consecutive scan pairs of the log itself.

    A random subset of `num_pairs` consecutive pairs (that moved or turned) is matched with a
    broad prior ($\\sigma_{xy} = 0.2 d + 30$ mm, $\\sigma_\\theta = 0.2|\\Delta\\theta| +
    2°$); the fit is by `_irls` on the squared residuals of odometry against the matches. A log
    with fewer than `min_pairs` moving pairs (or successful matches) — a short excerpt, a
    robot standing still — cannot be fitted: it gets the default `OdometryNoise()`, with a
    warning.
    """
    if not (isinstance(min_pairs, int) and min_pairs >= 1):
        raise ValueError(f"min_pairs must be a positive int, got {min_pairs!r}")
    if not (isinstance(num_pairs, int) and num_pairs >= min_pairs):
        raise ValueError(f"num_pairs must be an int >= min_pairs={min_pairs}, got {num_pairs!r}")
    sensor = LaserSensor(LASER_SIGMA_MM) if sensor is None else sensor
    params = laser_match_parameters() if params is None else params
    # the broad calibration lattice needs more refinement to resolve millimetres
    params = dataclasses.replace(params, refinement_passes=3,
                                 refinement_shape=LatticeShape(3, 3, 1, 3))  # fmt: skip
    inc = log.odometry(scale=MM)
    d = np.hypot(inc[:, 0], inc[:, 1])
    moving = np.nonzero((np.arange(len(d)) > 0) & ((d > 1.0) | (np.abs(inc[:, 2]) > 1e-3)))[0]
    if len(moving) < min_pairs:
        return _default_noise(f"only {len(moving)} of {log.num_scans} scans moved")
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(moving, size=min(num_pairs, len(moving)), replace=False))
    broad = OdometryNoise(0.2, 30.0, 0.2, 0.0, np.radians(2.0))
    cov = np.asarray(broad.covariance(jnp.asarray(inc[idx])))
    shape = plan_lattice(np.percentile(cov, 90, axis=0), bearing_step=log.bearing_step,
                         spacing=40.0, n_sigma=3.0, theta_phases=2)  # fmt: skip
    shape = LatticeShape(min(shape.n_u, 9), min(shape.n_v, 9), shape.n_theta, 2)
    prof = log.profiles(scale=MM)
    dtype = prof.values.dtype

    @jax.jit
    def match(cur_v, cur_ok, prev_v, prev_ok, mu, c):
        grid = (log.bearing_min, log.bearing_step)
        res = scan_match(RangeProfile(cur_v, cur_ok, *grid), RangeProfile(prev_v, prev_ok, *grid),
                         mu, c, sensor=sensor, lattice_shape=shape, params=params,
                         throw=False)  # fmt: skip
        return res.mean, res.result._value

    batch, size = jax.vmap(match), 64
    # pad to whole batches (repeating the last pair) so that one compiled batch serves all
    pad = -len(idx) % size
    j_all = np.r_[idx, np.full(pad, idx[-1])]
    c_all = np.concatenate([cov, np.repeat(cov[-1:], pad, axis=0)])
    means, codes = [], []
    for lo in range(0, len(j_all), size):
        j = j_all[lo : lo + size]
        m, code = batch(prof.values[j], prof.valid[j], prof.values[j - 1], prof.valid[j - 1],
                        jnp.asarray(inc[j], dtype), jnp.asarray(c_all[lo : lo + size], dtype))  # fmt: skip
        means.append(np.asarray(m))
        codes.append(np.asarray(code))
    means = np.concatenate(means)[: len(idx)]
    codes = np.concatenate(codes)[: len(idx)]
    ok = codes == 0
    if ok.sum() < min_pairs:
        return _default_noise(f"only {int(ok.sum())} of {len(idx)} calibration matches succeeded")
    res = np.array(se2_between(jnp.asarray(means[ok]), jnp.asarray(inc[idx][ok])))
    res[:, 2] = np.mod(res[:, 2] + np.pi, 2 * np.pi) - np.pi
    f_xy, f_th = _features(inc[idx][ok])
    r2_xy = np.concatenate([res[:, 0] ** 2, res[:, 1] ** 2])
    # floors: 1 mm and 0.05° (matches resolve no better), ratios ≥ 0
    c_xy, _ = _irls(np.concatenate([f_xy, f_xy]), r2_xy, np.array([0.0, 1.0]))
    c_th, _ = _irls(f_th, res[:, 2] ** 2, np.array([0.0, 0.0, np.radians(0.05) ** 2]))
    s = np.sqrt(np.r_[c_xy, c_th])
    return OdometryNoise(s[0], s[1], s[2], s[3], s[4])


def plan_laser_lattice(
    odometry_cov: np.ndarray, *, bearing_step: float, params: MatchParameters, theta_phases: int = 2
) -> LatticeShape:
    """Lattice for a log: the paper's x-y rule on the median prior (the `"scaled"` rule then
    stretches it for larger priors), θ shifts covering the 99.5th-percentile prior."""
    cov = np.asarray(odometry_cov, np.float64)[1:] * 2.0  # the window adds its own uncertainty
    xy = plan_lattice(np.median(cov, axis=0), bearing_step=bearing_step,
                      spacing=float(params.spacing), n_sigma=float(params.n_sigma))  # fmt: skip
    th = plan_lattice(np.percentile(cov, 99.5, axis=0), bearing_step=bearing_step,
                      spacing=float(params.spacing), n_sigma=float(params.n_sigma))  # fmt: skip
    return LatticeShape(min(xy.n_u, 7), min(xy.n_v, 7), th.n_theta, theta_phases)


class LaserOdometryResult(eqx.Module):
    """The estimate of `laser_odometry` (NumPy, metres and radians, the log's frame).

    Attributes:
        timestamps: `(T,)` ipc timestamps.
        poses: `(T, 3)` estimated laser poses, anchored at the first odometry pose.
        odometry_poses: `(T, 3)` the log's odometry laser poses.
        solution: the `EgoMotionSolution` (millimetres, the first scan's frame).
        noise: the odometry noise model used.
        robust: the Student-t model of the window filter's update (`None`: Gaussian).
        lattice_shape: the lattice used.
        seconds: wall time of `laser_odometry` (compilation, and the noise calibration when
            it ran, included), static.
    """

    timestamps: np.ndarray
    poses: np.ndarray
    odometry_poses: np.ndarray
    solution: EgoMotionSolution
    noise: OdometryNoise
    robust: StudentTFit | None = eqx.field(static=True)
    lattice_shape: LatticeShape = eqx.field(static=True)
    seconds: float = eqx.field(static=True)

    def innovation_consistency(self) -> InnovationConsistency:
        """The window filter's normalised innovations over the log, summarised (a
        ground-truth-free check of the match covariances; `nan` for the baselines)."""
        return innovation_consistency(self.solution.innovation_nis, self.solution.innovation_dof)


def laser_match_lags(
    match_lags: tuple[int, ...] | str | None, k: int, method: str = "proposed"
) -> tuple[int, ...] | None:
    """`run_egomotion`'s `match_lags` for `laser_odometry`, validated.

    `"ends"` → `(1, k + 1)`: the newest scan and the scan leaving the window, two matches a
    scan whatever k (for k = 1 that is all of them: `None`). `"all"` or `None` → `None`, all
    k + 1 matches (the paper; k = 5 then costs ~2.5× as much). A tuple of lags is checked as
    `run_egomotion` checks it. The baselines take none: `None` for them.

    Raises:
        ValueError: an unknown word, or lags that `run_egomotion` would refuse.
    """
    if method != "proposed":
        return None
    if isinstance(match_lags, str):
        if match_lags not in ("ends", "all"):
            raise ValueError(f"match_lags must be 'ends', 'all', None or lags, got {match_lags!r}")
        if match_lags == "all" or k == 1:
            return None
        match_lags = (1, k + 1)
    return check_match_lags(match_lags, k, method)


def _robust_setting(robust):
    """`laser_odometry`'s `robust` checked before any work: `None`, `"auto"`, a
    `StudentTFit`, or `(ν, c)` (returned as a `StudentTFit` without fit statistics); the
    values themselves are checked by `run_egomotion`."""
    if robust is None or robust == "auto" or isinstance(robust, StudentTFit):
        return robust
    try:
        if isinstance(robust, str):  # any word but "auto"
            raise ValueError
        dof, scale = (float(v) for v in robust)
    except (TypeError, ValueError):
        raise ValueError(f"robust must be None, 'auto', a StudentTFit or (dof, scale), got "
                         f"{robust!r}") from None  # fmt: skip
    return StudentTFit(dof, scale, 0, float("nan"), float("nan"))


def calibrate_robust_update(
    log: CarmenLog,
    *,
    k: int = WINDOW_K,
    match_lags: tuple[int, ...] | str | None = "ends",
    sensor: LaserSensor | None = None,
    params: MatchParameters | None = None,
    noise: OdometryNoise | None = None,
    lattice_shape: LatticeShape | None = None,
    num_scans: int = ROBUST_PILOT_SCANS,
    chunk_size: int = 1024,
    symmetric: bool = False,
) -> StudentTFit | None:
    """Fit the window filter's Student-t update to the log's own matches (no ground truth).

    Runs the Gaussian filter (ν = ∞, the same compiled chunk as the robust run) over the
    first `num_scans` scans with the pipeline's settings and fits ν and c to the normalised
    innovations of its fused matches (`filtering.fit_innovation_t`). Returns `None`, with a
    warning, when the pilot has fewer than 30 fused matches.
    """
    pilot = log.take(slice(0, min(num_scans, log.num_scans)))
    run = laser_odometry(pilot, k=k, match_lags=match_lags, sensor=sensor, params=params,
                         noise=noise, lattice_shape=lattice_shape, robust=(np.inf, 1.0),
                         chunk_size=chunk_size, symmetric=symmetric)  # fmt: skip
    try:
        return fit_innovation_t(np.asarray(run.solution.observation_nis))
    except ValueError as err:
        warnings.warn(f"robust update not calibrated ({err}); running the Gaussian filter",
                      stacklevel=2)  # fmt: skip
        return None


def laser_odometry(
    log: CarmenLog,
    *,
    method: str = "proposed",
    k: int = WINDOW_K,
    sensor: LaserSensor | None = None,
    params: MatchParameters | None = None,
    noise: OdometryNoise | None = None,
    lattice_shape: LatticeShape | None = None,
    keyframes: tuple[float, float] | None = None,
    match_lags: tuple[int, ...] | str | None = "ends",
    robust: str | StudentTFit | tuple | None = None,
    symmetric: bool = False,
    map_scans: int | None = None,
    chunk_size: int = 1024,
    progress: bool = False,
) -> LaserOdometryResult:
    """Run paper A's estimator (or a baseline, `method`) over a whole CARMEN log.

    Args:
        log: from `jaxego.io.read_carmen`.
        method: `"proposed"`, `"local_map"` (beyond the paper: one match a scan against a
            local map of the last `map_scans` scans, see `run_egomotion`),
            `"without_uncertainty"` or `"without_kalman"`.
        k: window size (default 5, the paper's).
        sensor: default `LaserSensor(10 mm)`.
        params: default `laser_match_parameters()`.
        noise: default `calibrate_odometry_noise(log)`.
        lattice_shape: default `plan_laser_lattice`.
        keyframes: `(min_distance_m, min_angle_rad)`: only scans that moved this far from the
            last keyframe enter the window (see `run_egomotion`); default every scan.
        match_lags: which of the window's k + 1 matches the proposed method computes (see
            `laser_match_lags`): `"ends"` (default), `"all"`/`None`, or explicit lags.
        robust: the window filter's update (proposed method): `None` (default) is the
            paper's Gaussian filter; `"auto"` fits a Student-t model to a Gaussian pilot run
            (`calibrate_robust_update`, included in `seconds`); a `StudentTFit` or `(ν, c)`
            uses that model (one compiled program for every model). Not the default: on the
            Intel log it did not lower the relation errors (README, session 15).
        symmetric: symmetric matches (proposed method; `scan_matching.symmetric_scan_match`:
            each pair matched both ways, the midpoint), twice the matching cost.
        map_scans: scans in the `"local_map"` method's map (default
            `filtering.LOCAL_MAP_SCANS`).
        chunk_size: scans per compiled chunk.
        progress: tqdm bar.
    """
    if log.num_scans < 2:
        raise ValueError(f"need at least 2 scans, got {log.num_scans}")
    if symmetric and method != "proposed":  # before the noise calibration's matches
        raise ValueError("symmetric matches are only supported for method='proposed'")
    if map_scans is not None and method != "local_map":
        raise ValueError("map_scans is only supported for method='local_map'")
    start = time.perf_counter()
    match_lags = laser_match_lags(match_lags, k, method)
    robust = _robust_setting(robust)
    sensor = LaserSensor(LASER_SIGMA_MM) if sensor is None else sensor
    params = laser_match_parameters() if params is None else params
    noise = calibrate_odometry_noise(log, sensor=sensor, params=params) if noise is None else noise
    inc = log.odometry(scale=MM)
    cov = np.asarray(noise.covariance(jnp.asarray(inc)))
    if lattice_shape is None:
        lattice_shape = plan_laser_lattice(cov, bearing_step=log.bearing_step, params=params)
    if method != "proposed" or robust is None:
        fit, robust_kw = None, {}
    else:
        if robust == "auto":
            robust = calibrate_robust_update(
                log, k=k, match_lags=match_lags, sensor=sensor, params=params, noise=noise,
                lattice_shape=lattice_shape, chunk_size=chunk_size, symmetric=symmetric,
            )  # fmt: skip
        fit = robust
        dof, scale = (np.inf, 1.0) if robust is None else (robust.dof, robust.scale)
        robust_kw = dict(robust_dof=float(dof), robust_scale=float(scale))
    prof = log.profiles(scale=MM)
    dtype = prof.values.dtype
    sol = run_egomotion(prof, jnp.asarray(inc, dtype), jnp.asarray(cov, dtype), sensor=sensor,
                        k=k, params=params, method=method, lattice_shape=lattice_shape,
                        timestamps=log.timestamps, chunk_size=min(chunk_size, log.num_scans - 1),
                        keyframes=None if keyframes is None else (keyframes[0] * MM, keyframes[1]),
                        match_lags=match_lags, progress=progress,
                        symmetric_matches=symmetric, map_scans=map_scans,
                        **robust_kw)  # fmt: skip
    poses_m = np.asarray(sol.poses, np.float64) * np.array([1 / MM, 1 / MM, 1.0])
    origin = jnp.asarray(log.laser_poses[0])
    poses = np.asarray(se2_compose(origin[None], jnp.asarray(poses_m)), np.float64)
    return LaserOdometryResult(log.timestamps, poses, log.laser_poses, sol, noise, fit,
                               lattice_shape, time.perf_counter() - start)  # fmt: skip


def write_trajectory_png(path: str | Path, result: LaserOdometryResult, *, title: str = "") -> None:
    """Save a PNG of the odometry and the estimated trajectory."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(result.odometry_poses[:, 0], result.odometry_poses[:, 1], lw=0.6, color="0.6",
            label="odometry")  # fmt: skip
    ax.plot(result.poses[:, 0], result.poses[:, 1], lw=0.8, color="C0", label="jaxego (paper A)")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
