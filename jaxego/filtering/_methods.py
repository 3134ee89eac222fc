r"""The ego-motion estimators `run_egomotion` runs, as Modules holding their own settings.

- `WindowFilter` — paper A's proposed method: $k + 1$ matches a scan against scans
  $t - 1 \dots t - k - 1$, fused by the window filter (`FilterSettings`), which revises the
  previous $k - 1$ ego-motions.
- `WithoutUncertainty` — paper A's ref. [7]: the lattice pose minimising the summed Diff
  against the last 5 profiles; poses accumulated.
- `WithoutKalman` — paper A's ref. [8]: the response-weighted pose and covariance of the
  summed Diff against the last k profiles; accumulated with covariance propagation.
- `LocalMap` — beyond the paper: one match a scan against a local map, the last
  `map_scans` profiles fused into one reference (`scan_matching.fused_reference`), with the
  odometry prior and the per-scan checks of `local_map_step`; accumulated.

Every method has a window `k` that sets the width of `EgoMotionSolution`'s per-match outputs,
`(T, k + 1)`: the window filter's matches, the baselines' previous scans, and for
`LocalMap` its one match (k = 1). The strings `"proposed"`, `"without_uncertainty"`,
`"without_kalman"` and `"local_map"` name the four with their default settings
(`egomotion_method`).
"""

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._settings import FilterSettings

#: number of previous profiles of paper A's ref. [7]
WITHOUT_UNCERTAINTY_SCANS = 5
#: default number of scans in the `LocalMap` method's map, chosen in simulation (simulated
#: laser runs, the smallest map within one standard error of the best)
LOCAL_MAP_SCANS = 26


def _positive_int(name, value):
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")


def _sorted_lags(lags):
    if lags is None:
        return None
    lags = tuple(lags)
    if all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in lags):
        return tuple(sorted(int(v) for v in lags))
    return lags


class AbstractEgoMotionMethod(eqx.Module):
    """An estimator for `run_egomotion` (see the module docs); `k` sets the output width."""

    k: eqx.AbstractVar[int]


class WindowFilter(AbstractEgoMotionMethod):
    r"""Paper A's proposed method: the Kalman filter over a window of the last `k` scans.

    Attributes:
        k: static window size (paper: 5).
        settings: the filter update's `FilterSettings` (observation model, odometry fusion,
            match correlation, covariance scales, Student-t update).
        keyframes: `None` (every scan enters the window: the paper), or `(min_distance,
            min_angle)` (the profiles' length unit, radians; traced): a scan enters the
            window and the match history only once its estimated motion from the last
            keyframe reaches either; the scans in between are matched against the keyframes
            (prior: the odometry composed since the last keyframe) and get a pose, but do
            not move the window — so standing still or creeping adds no drift. With
            keyframes, `ego_motions[t]` is the filter's motion from scan t-1 when that is a
            keyframe, else the motion between the estimated poses of scans t-1 and t;
            `ego_covariances[t]` is the covariance of scan t's motion from its keyframe, and
            `window_ego_motions` are between keyframes. Thresholds (0, 0) make every scan a
            keyframe (the same results as `None`).
        match_lags: static; `None` (the paper): all k + 1 matches a scan. Or distinct lags
            ℓ ∈ 1..k + 1 including k + 1 (sorted here): only the matches against scans
            t − ℓ are computed, the others are masked observations (`match_results` says
            `not_matched`). The match against the scan leaving the window (ℓ = k + 1)
            initialises the new slot, hence required. Cost is per match, so
            `WindowFilter(k=5, match_lags=(1, 6))` costs about what `k=1` does.
        symmetric_matches: static; each match is `scan_matching.symmetric_scan_match` —
            both scans in turn as the current one, the midpoint of the two estimates — at
            twice the matching cost (beyond the paper).
        max_rematches: static, ≥ 0 (default 2; 0: the paper). When the match against
            scan t-1 is flagged `lattice_edge` or `poor_agreement` — the odometry may be
            wrong by more than the lattice covers (a slip, a bump) — it is repeated on up to
            this many wider lattices (`_rematch.rematch`). The step's matches are redone with
            priors from a successful re-match, and if most of them succeed (the older scans
            confirm it) the re-match takes the odometry's place for the step (those priors
            and the prediction): the step's action is `"rematched"`.
            Costs nothing on steps without the flags in a run; under `vmap` both branches
            run.

    Raises:
        ValueError: at construction, k < 1, match lags that are not distinct ints in
            1..k + 1 including k + 1, keyframes that are not two finite non-negative numbers,
            a non-bool `symmetric_matches`, a negative `max_rematches` (traced keyframe
            thresholds are checked in the run, `eqx.error_if`).
    """

    k: int = eqx.field(static=True, default=5)
    settings: FilterSettings = FilterSettings()
    keyframes: tuple | None = None
    match_lags: tuple[int, ...] | None = eqx.field(static=True, default=None,
                                                   converter=lambda v: _sorted_lags(v))
    symmetric_matches: bool = eqx.field(static=True, default=False)
    max_rematches: int = eqx.field(static=True, default=2)

    def __check_init__(self):
        _positive_int("window size k", self.k)
        m = self.max_rematches
        if not isinstance(m, (int, np.integer)) or isinstance(m, bool) or m < 0:
            raise ValueError(f"max_rematches must be an int >= 0, got {m!r}")
        if not isinstance(self.settings, FilterSettings):
            raise ValueError(f"settings must be a FilterSettings, got {self.settings!r}")
        if not isinstance(self.symmetric_matches, bool):
            raise ValueError(f"symmetric_matches must be a bool, got {self.symmetric_matches!r}")
        if self.match_lags is not None:
            lags, k = self.match_lags, self.k
            ints = all(isinstance(v, int) and not isinstance(v, bool) for v in lags)
            if (not ints or not lags or len(set(lags)) != len(lags) or lags[0] < 1
                    or lags[-1] != k + 1):  # fmt: skip
                raise ValueError(
                    f"match_lags must be distinct lags in 1..k+1 = 1..{k + 1} including {k + 1} "
                    f"(the match that initialises the new slot), got {lags!r}"
                )
        if self.keyframes is not None:
            if len(self.keyframes) != 2:
                raise ValueError(f"keyframes must be (min_distance, min_angle), got "
                                 f"{self.keyframes!r}")  # fmt: skip
            if not any(isinstance(v, jax.core.Tracer) for v in self.keyframes):
                kf = np.asarray(self.keyframes, np.float64)
                if not np.all(np.isfinite(kf) & (kf >= 0)):
                    raise ValueError(f"{KEYFRAME_MESSAGE}, got {self.keyframes!r}")

    def checked_keyframes(self, dtype):
        """`None`, or the thresholds as `dtype` scalars, checked in-graph when traced."""
        if self.keyframes is None:
            return None
        kf = tuple(jnp.asarray(v, dtype) for v in self.keyframes)
        if any(isinstance(v, jax.core.Tracer) for v in kf):
            both = jnp.stack(kf)
            bad = ~jnp.all(jnp.isfinite(both) & (both >= 0))
            kf = (eqx.error_if(kf[0], bad, KEYFRAME_MESSAGE), kf[1])
        return kf


KEYFRAME_MESSAGE = "keyframe thresholds must be finite and ≥ 0"


class WithoutUncertainty(AbstractEgoMotionMethod):
    """Paper A's ref. [7]: the best lattice pose against the last 5 profiles, accumulated;
    its covariance is the odometry's, propagated (the method has none of its own). Paper A
    runs it with `MatchParameters.paper()`."""

    k: ClassVar[int] = WITHOUT_UNCERTAINTY_SCANS


class WithoutKalman(AbstractEgoMotionMethod):
    """Paper A's ref. [8]: the response-weighted pose and covariance of the summed Diff
    against the last `k` profiles (static, ≥ 1), accumulated with covariance propagation."""

    k: int = eqx.field(static=True, default=5)

    def __check_init__(self):
        _positive_int("window size k", self.k)


class LocalMap(AbstractEgoMotionMethod):
    """One match a scan against a local map of the newest previous scan and
    `map_scans − 1` older ones (static, ≥ 1), fused on scan t-1's grid at their estimated
    poses, with the odometry prior and `local_map_step`'s per-scan checks and actions;
    accumulated with covariance propagation (a sequential scan-to-map matcher)."""

    map_scans: int = eqx.field(static=True, default=LOCAL_MAP_SCANS)
    k: ClassVar[int] = 1

    def __check_init__(self):
        _positive_int("map_scans", self.map_scans)


#: the methods by name, with their default settings
METHODS = {
    "proposed": WindowFilter,
    "without_uncertainty": WithoutUncertainty,
    "without_kalman": WithoutKalman,
    "local_map": LocalMap,
}


def egomotion_method(method: "str | AbstractEgoMotionMethod") -> AbstractEgoMotionMethod:
    """`method` itself, or the method a name stands for with its default settings.

    Raises:
        ValueError: an unknown name, or neither a name nor a method.
    """
    if isinstance(method, AbstractEgoMotionMethod):
        return method
    if isinstance(method, str) and method in METHODS:
        return METHODS[method]()
    raise ValueError(f"method must be an AbstractEgoMotionMethod or one of {tuple(METHODS)}, "
                     f"got {method!r}")  # fmt: skip
