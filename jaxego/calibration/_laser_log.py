r"""What a laser log says about itself: odometry source, laser noise and odometry noise.

Every setting the laser pipeline needs beyond its fixed, unit-free rules is estimated on the
log it runs on, from matches of consecutive scans (a random subset of `CALIBRATION_PAIRS`,
with a broad prior) — never from ground truth. The subset is large enough that the estimates
do not depend on which pairs it holds: a smaller one lets a weakly identified quantity (a
mount component near its significance threshold) be kept on one sample and dropped on
another, and the whole run follows it.

- **Odometry source.** A scan's odometry pose is either the one stored on its laser line
  (`FLASER`, `ROBOTLASER1`), or the log's `ODOM` messages interpolated at the scan's
  timestamp plus a latency δ. The lines' poses can lag the odometry (at a logging gap the
  pose on the next line is seconds old), but where the `ODOM` timestamps arrive in bursts
  (stamped by the receiving process) interpolating them is wrong. Each candidate's turn
  between consecutive scans is compared with the matched turn; the candidate with the
  smallest median disagreement wins; it replaces the line poses only when its median is 5 %
  lower and it is closer on significantly more than half of the pairs (a sign test, 3 σ).
- **Laser σ.** The range differences between each matched scan and the predicted view of
  its predecessor: $\hat\sigma = 1.4826\,\mathrm{MAD}/\sqrt2$ pooled over the pairs (the
  difference holds the noise of both readings). The datasheet value of a scanner is a
  floor that real logs (mixed pixels, quantisation, glass) exceed.
- **Laser mount.** Logs often give the robot's pose as the laser's, but a laser ahead of the
  wheel axis moves sideways as the robot turns on the spot. For a mount $M = (a, b)$ the
  laser's motion is $M^{-1} \oplus u \oplus M$, whose translation is
  $u_t + (R(u_\theta) - I)(a, b)^T$: $(a, b)$ by robust least squares on the matched
  translations (`fit_mount`), each component kept only when beyond 3 standard errors, and
  the odometry is composed with it.
- **Odometry noise.** `OdometryNoise`'s five coefficients by Gaussian maximum likelihood on
  the residuals of the odometry increments against the matches (`_irls`).

Everything is in the log's own length unit (CARMEN: metres).
"""

import dataclasses
import math
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._results import RESULTS
from ..geometry import se2_between, se2_compose
from ..io import CarmenLog, increments
from ..scan_matching import MatchParameters, plan_lattice, scan_match
from ..scan_matching._predicted_view import predicted_view
from ..sensors import LaserSensor, RangeProfile
from ..sensors._models import _as_float

#: candidate latencies of the `ODOM` interpolation (s)
ODOM_LATENCIES = tuple(np.round(np.arange(-0.3, 0.301, 0.05), 3))
#: consecutive pairs matched for the calibration (all moving pairs of a shorter log)
CALIBRATION_PAIRS = 1000
#: a source must beat the line poses by this much (relative) to replace them
SOURCE_MARGIN = 0.05
#: ... and do so on significantly more pairs than half (sign test, standard deviations)
SOURCE_SIGNIFICANCE = 3.0
#: a mount component is used when beyond this many of its standard errors
MOUNT_SIGNIFICANCE = 3.0


class OdometryNoise(eqx.Module):
    r"""Wheel-odometry noise per scan step of length $d$ and turn $|\Delta\theta|$:

    $\sigma_x^2 = \sigma_y^2 = (a\,d)^2 + b^2$,
    $\sigma_\theta^2 = (c\,|\Delta\theta|)^2 + (e\,d)^2 + f^2$, independent components
    (`b` a length, `e` per length: the log's unit).
    """

    translation_ratio: Float[Array, ""] = eqx.field(converter=_as_float, default=0.1)
    translation_floor: Float[Array, ""] = eqx.field(converter=_as_float, default=0.01)
    rotation_ratio: Float[Array, ""] = eqx.field(converter=_as_float, default=0.1)
    rotation_per_length: Float[Array, ""] = eqx.field(converter=_as_float, default=0.2)
    rotation_floor: Float[Array, ""] = eqx.field(converter=_as_float, default=0.009)

    def covariance(self, increments: Float[Array, "T 3"]) -> Float[Array, "T 3 3"]:
        """`(T, 3, 3)` diagonal covariances of odometry increments `(T, 3)`."""
        inc = jnp.asarray(increments)
        d = jnp.hypot(inc[:, 0], inc[:, 1])
        v_xy = (self.translation_ratio * d) ** 2 + self.translation_floor**2
        v_t = ((self.rotation_ratio * inc[:, 2]) ** 2 + (self.rotation_per_length * d) ** 2
               + self.rotation_floor**2)  # fmt: skip
        return jax.vmap(jnp.diag)(jnp.stack([v_xy, v_xy, v_t], axis=-1)).astype(inc.dtype)

    def scaled(self, length: float) -> "OdometryNoise":
        """The same model for lengths multiplied by `length` (e.g. 1000: metres → mm)."""
        return OdometryNoise(self.translation_ratio, self.translation_floor * length,
                             self.rotation_ratio, self.rotation_per_length / length,
                             self.rotation_floor)  # fmt: skip


class OdometrySource(eqx.Module):
    """Where the scans' odometry poses come from (see the module docs).

    Attributes:
        kind: `"line"` (the poses stored on the laser lines) or `"odom"` (the `ODOM`
            messages interpolated at the scan time + `latency`).
        latency: δ (s) for `"odom"`.
        disagreement: the median |turn disagreement| with the calibration matches (rad).
    """

    kind: str = eqx.field(static=True, default="line")
    latency: float = eqx.field(static=True, default=0.0)
    disagreement: float = eqx.field(static=True, default=float("nan"))

    def __check_init__(self):
        if self.kind not in ("line", "odom"):
            raise ValueError(f"OdometrySource.kind must be 'line' or 'odom', got {self.kind!r}")


class LogCalibration(eqx.Module):
    """The result of `calibrate_log`.

    Attributes:
        source: the `OdometrySource`.
        mount: static `(a, b)`, the laser's position in the frame of the poses the source
            gives (the log's unit; zero when they are the laser's already).
        sigma: the laser's range σ (the log's length unit).
        noise: the `OdometryNoise` of the chosen source.
        num_pairs: consecutive pairs matched; `num_matched` of them succeeded.
        notes: static, what could not be estimated and was defaulted, in words.
    """

    source: OdometrySource
    sigma: float = eqx.field(static=True)
    noise: OdometryNoise
    num_pairs: int = eqx.field(static=True)
    num_matched: int = eqx.field(static=True)
    notes: tuple = eqx.field(static=True, default=())
    mount: tuple = eqx.field(static=True, default=(0.0, 0.0))


def mount_offset(log: CarmenLog) -> np.ndarray:
    """`(3,)` the laser's pose in the robot frame: the median of the lines' robot⁻¹ ⊕ laser
    poses (zero where the lines store none)."""
    ok = np.all(np.isfinite(log.laser_poses), axis=1) & np.all(np.isfinite(log.robot_poses), 1)
    if not ok.any():
        return np.zeros(3)
    rel = np.asarray(se2_between(jnp.asarray(log.robot_poses[ok]), jnp.asarray(log.laser_poses[ok])))
    return np.median(rel, axis=0)


def odom_covers(log: CarmenLog) -> bool:
    """Whether the `ODOM` messages span the scans (interpolation is possible)."""
    t = log.odometry_timestamps
    return bool(t.size >= 2 and t[0] <= log.timestamps[0] + 1.0
                and t[-1] >= log.timestamps[-1] - 1.0)  # fmt: skip


def scan_poses(log: CarmenLog, source: OdometrySource, mount=(0.0, 0.0)) -> np.ndarray:
    """`(T, 3)` laser poses (log frame) at the scans from `source`, composed with the laser's
    `mount` `(a, b)` in that source's frame; each scan's frame turned by its
    `bearing_offsets` entry, the frame its readings are exact in on the log's grid."""
    if source.kind == "line":
        if not log.has_line_poses:
            raise ValueError(f"{log.message} lines store no pose: use the ODOM messages")
        poses = np.asarray(log.laser_poses, np.float64)
    else:
        if not odom_covers(log):
            raise ValueError("the log's ODOM messages do not span its scans")
        t, p = log.odometry_timestamps, log.odometry_poses
        th = np.unwrap(p[:, 2])
        q = log.timestamps + source.latency
        robot = np.stack([np.interp(q, t, p[:, 0]), np.interp(q, t, p[:, 1]),
                          np.interp(q, t, th)], axis=1)  # fmt: skip
        stored = jnp.broadcast_to(jnp.asarray(mount_offset(log)), robot.shape)
        poses = np.asarray(se2_compose(jnp.asarray(robot), stored), np.float64)
    turn = np.zeros_like(poses)
    turn[:, :2] = np.asarray(mount, np.float64)
    turn[:, 2] = log.bearing_offsets
    return np.asarray(se2_compose(jnp.asarray(poses), jnp.asarray(turn)), np.float64)


def fit_mount(inc: np.ndarray, matched: np.ndarray, *, iterations: int = 10) -> np.ndarray:
    r"""`(2,)` the mount `(a, b)` for which $M^{-1} \oplus u \oplus M$ best explains the matched
    translations `(N, 3)` of the odometry increments `(N, 3)` (module docs): least squares
    of $t_m - t_u = (R(\theta_u) - I)(a, b)^T$, iteratively reweighted (Huber, 1.345 robust
    σ) against failed matches. A component is kept only where it is significant — beyond
    `MOUNT_SIGNIFICANCE` of its standard error — and is 0 otherwise: a log that barely turns
    (a corridor) does not identify the lever arm."""
    c, s = np.cos(inc[:, 2]), np.sin(inc[:, 2])
    a = np.stack([np.stack([c - 1, -s], -1), np.stack([s, c - 1], -1)], 1)  # (N, 2, 2)
    r = matched[:, :2] - inc[:, :2]
    a, r = a.reshape(-1, 2), r.reshape(-1)
    w = np.ones_like(r)
    x = np.zeros(2)
    for _ in range(iterations):
        x, *_ = np.linalg.lstsq(a * w[:, None], r * w, rcond=None)
        e = r - a @ x
        scale = 1.4826 * np.median(np.abs(e)) + 1e-12
        w = np.sqrt(np.minimum(1.0, 1.345 * scale / np.maximum(np.abs(e), 1e-12)))
    aw = a * w[:, None]
    info = aw.T @ aw
    if np.linalg.cond(info) > 1e12:
        return np.zeros(2)
    se = scale * np.sqrt(np.diag(np.linalg.inv(info)))
    return np.where(np.abs(x) > MOUNT_SIGNIFICANCE * se, x, 0.0)


def candidate_sources(log: CarmenLog) -> list[OdometrySource]:
    """The odometry sources a log offers."""
    out = [OdometrySource("line")] if log.has_line_poses else []
    if odom_covers(log):
        out += [OdometrySource("odom", float(d)) for d in ODOM_LATENCIES]
    if not out:
        raise ValueError(f"{log.message} lines store no pose and the log has no ODOM messages "
                         "spanning its scans: there is no odometry")  # fmt: skip
    return out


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


def fit_odometry_noise(inc: np.ndarray, matched: np.ndarray, sigma: float) -> OdometryNoise:
    """`OdometryNoise` by ML on the odometry increments `(N, 3)` against the matched motions
    `(N, 3)`; floors: 0.1 σ in translation, 0.05° in rotation (matches resolve no better)."""
    res = np.array(se2_between(jnp.asarray(matched), jnp.asarray(inc)))
    res[:, 2] = np.mod(res[:, 2] + np.pi, 2 * np.pi) - np.pi
    f_xy, f_th = _features(inc)
    r2_xy = np.concatenate([res[:, 0] ** 2, res[:, 1] ** 2])
    c_xy, _ = _irls(np.concatenate([f_xy, f_xy]), r2_xy, np.array([0.0, (0.1 * sigma) ** 2]))
    c_th, _ = _irls(f_th, res[:, 2] ** 2, np.array([0.0, 0.0, math.radians(0.05) ** 2]))
    s = np.sqrt(np.r_[c_xy, c_th])
    return OdometryNoise(s[0], s[1], s[2], s[3], s[4])


def _calibration_parameters() -> MatchParameters:
    """The calibration matches' settings: the default matcher without the split covariance
    (only the estimates are used) and without the match's own flags (the fits are robust)."""
    return MatchParameters(covariance="response", max_edge_mass=1.0, min_inlier_fraction=0.0)


@eqx.filter_jit
def _pair_matches(cur: RangeProfile, prev: RangeProfile, mu, cov, sensor, shape, params):
    """`(N,)` batch of consecutive-pair matches and the range differences at each estimate.
    Compiled once per lattice shape and bearing count: σ (`sensor`) is traced."""

    def one(cur, prev, mu, c):
        r = scan_match(cur, prev, mu, c, sensor=sensor, lattice_shape=shape, params=params,
                       throw=False)  # fmt: skip
        view = predicted_view(prev, r.mean[:2], r.mean[2], sensor=sensor, max_gap=params.max_gap,
                              gap_ratio=params.gap_ratio, max_hole_bins=params.max_hole_bins)  # fmt: skip
        both = cur.valid & view.valid
        return r.mean, r.result == RESULTS.successful, cur.values - view.values, both

    return jax.vmap(one)(cur, prev, mu, cov)


def _match_pairs(log, pairs, poses, sigma, *, batch=64):
    """Match each `pairs[i]` scan against its predecessor with a broad prior around the
    odometry; returns `(motions (N, 3), ok (N,), range differences at the estimates)`."""
    inc = increments(poses)[pairs]
    d = np.hypot(inc[:, 0], inc[:, 1])
    # broad: 20 % of the step plus ten σ, and 20 % of the turn plus 3°
    sd = np.stack([0.2 * d + 10 * sigma, 0.2 * d + 10 * sigma,
                   0.2 * np.abs(inc[:, 2]) + math.radians(3.0)], axis=1)  # fmt: skip
    cov = np.asarray(jax.vmap(jnp.diag)(jnp.asarray(sd**2)))
    shape = plan_lattice(np.percentile(cov, 90, axis=0), bearing_step=log.bearing_step)
    shape = dataclasses.replace(shape, n_u=min(shape.n_u, 9), n_v=min(shape.n_v, 9))
    prof = log.profiles()
    dtype = prof.values.dtype
    sensor = LaserSensor(jnp.asarray(sigma, dtype))
    params = _calibration_parameters()
    grid = (prof.bearing_min, prof.bearing_step)
    pad = -len(pairs) % batch
    j = np.r_[pairs, np.full(pad, pairs[-1])]
    mu = np.r_[inc, np.repeat(inc[-1:], pad, 0)]
    c = np.concatenate([cov, np.repeat(cov[-1:], pad, 0)])
    out = [[], [], []]
    for lo in range(0, len(j), batch):
        s = j[lo : lo + batch]
        cur = RangeProfile(prof.values[s], prof.valid[s], *grid)
        prev = RangeProfile(prof.values[s - 1], prof.valid[s - 1], *grid)
        m, ok, diff, both = _pair_matches(cur, prev, jnp.asarray(mu[lo : lo + batch], dtype),
                                          jnp.asarray(c[lo : lo + batch], dtype), sensor, shape,
                                          params)  # fmt: skip
        ok = np.asarray(ok)
        out[0].append(np.asarray(m, np.float64))
        out[1].append(ok)
        out[2].append(np.asarray(diff)[np.asarray(both) & ok[:, None]])
    n = len(pairs)
    return np.concatenate(out[0])[:n], np.concatenate(out[1])[:n], np.concatenate(out[2])


def robust_sigma(differences: np.ndarray) -> float:
    """$1.4826\\,\\mathrm{MAD}/\\sqrt2$ of range differences between two noisy readings."""
    x = np.asarray(differences, np.float64)
    return float(1.4826 * np.median(np.abs(x - np.median(x))) / math.sqrt(2.0))


def calibrate_log(
    log: CarmenLog, *, num_pairs: int = CALIBRATION_PAIRS, seed: int = 0, min_pairs: int = 30
) -> LogCalibration:
    """Estimate the log's odometry source, laser σ and odometry noise (module docs).

    A log with fewer than `min_pairs` moving scan pairs (a short excerpt, a robot standing
    still) or successful matches keeps the defaults it cannot estimate — the line poses, a
    σ of 0.3 % of the median range, `OdometryNoise()` in metres — and says so in `notes`
    (and a warning).

    Raises:
        ValueError: bad counts, or a log without any odometry.
    """
    if not (isinstance(min_pairs, int) and min_pairs >= 2):
        raise ValueError(f"min_pairs must be an int >= 2, got {min_pairs!r}")
    if not (isinstance(num_pairs, int) and num_pairs >= min_pairs):
        raise ValueError(f"num_pairs must be an int >= min_pairs={min_pairs}, got {num_pairs!r}")
    sources = candidate_sources(log)
    first = sources[0]
    poses = scan_poses(log, first)
    inc = increments(poses)
    d = np.hypot(inc[:, 0], inc[:, 1])
    median_range = float(np.nanmedian(np.where(log.valid, log.ranges, np.nan)))
    sigma = 3e-3 * median_range
    moving = np.nonzero((np.arange(len(d)) > 0) & ((d > 1e-3 * median_range)
                                                  | (np.abs(inc[:, 2]) > 1e-3)))[0]  # fmt: skip
    notes = []

    def defaulted(reason):
        notes.append(reason)
        warnings.warn(f"laser log not calibrated ({reason}); using defaults", stacklevel=3)
        return LogCalibration(first, sigma, OdometryNoise(), len(moving), 0, tuple(notes))

    if len(moving) < min_pairs:
        return defaulted(f"only {len(moving)} of {log.num_scans} scans moved")
    rng = np.random.default_rng(seed)
    pairs = np.sort(rng.choice(moving, size=min(num_pairs, len(moving)), replace=False))
    for _ in range(2):  # σ from the residuals, then the matches again with that σ
        motions, ok, diffs = _match_pairs(log, pairs, poses, sigma)
        if ok.sum() < min_pairs or diffs.size == 0:
            return defaulted(f"only {int(ok.sum())} of {len(pairs)} calibration matches "
                             "succeeded")  # fmt: skip
        sigma = max(robust_sigma(diffs), 1e-4 * median_range)
    scores, turns = {}, {}
    for src in sources:
        src_inc = increments(scan_poses(log, src))[pairs[ok]]
        turns[src] = np.abs(np.angle(np.exp(1j * (src_inc[:, 2] - motions[ok, 2]))))
        scores[src] = float(np.median(turns[src]))
    best = min(scores, key=scores.get)
    line = OdometrySource("line")
    if best.kind != "line" and line in scores:
        # replace the line poses only on clear evidence: a lower median by the margin, and
        # better on significantly more than half of the pairs (a sign test)
        n = len(turns[best])
        wins = np.sum(turns[best] < turns[line])
        z = (wins - n / 2) / math.sqrt(n / 4)
        if scores[best] > (1 - SOURCE_MARGIN) * scores[line] or z < SOURCE_SIGNIFICANCE:
            best = line
    best = OdometrySource(best.kind, best.latency, scores[best])
    src_inc = increments(scan_poses(log, best))[pairs[ok]]
    mount = fit_mount(src_inc, motions[ok])
    src_inc = increments(scan_poses(log, best, mount))[pairs[ok]]
    noise = fit_odometry_noise(src_inc, motions[ok], sigma)
    return LogCalibration(best, sigma, noise, len(pairs), int(ok.sum()), tuple(notes),
                          tuple(float(v) for v in mount))  # fmt: skip
