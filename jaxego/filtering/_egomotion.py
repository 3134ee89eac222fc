r"""`run_egomotion`: a whole run — scan matching and filtering — as one `lax.scan` (paper A).

Per scan $t$ the current range profile is matched against the previous ones kept in a
history buffer, with priors from the filter (and odometry), then the window filter is updated.
Three methods (static `method`):

- `"proposed"` (paper A): $k + 1$ matches per scan against scans $t-1 \dots t-k-1$, each with
  its prior $\ominus X_{t-1-j} \oplus (X_{t-1} \oplus u_t)$ and covariance from the filter
  state and the odometry covariance, fused by `window_step`.
- `"without_uncertainty"` (ref. [7]): the lattice pose minimising the summed Diff against the
  last 5 profiles, at their poses from the method's own accumulated estimates, the lattice
  around dead reckoning; poses are accumulated (covariance: the odometry's, propagated).
- `"without_kalman"` (ref. [8]): the response-weighted pose and covariance of the summed Diff
  against the last k profiles; accumulated with covariance propagation.
- `"local_map"` (beyond the paper): one match a scan, against a local map — the last
  `map_scans` profiles fused into one reference on scan t-1's grid at their estimated poses
  (`scan_matching.fused_reference`) — with the odometry prior; accumulated with covariance
  propagation (a sequential scan-to-map matcher).

Beyond the paper, the proposed method can keep *keyframes* (`keyframes=(distance, angle)`): a
scan enters the window and the history only once its estimated motion from the last keyframe
reaches either threshold; the others are matched against the keyframes and get a pose.

The proposed method can also compute only some of the window's matches (`match_lags`, beyond
the paper): e.g. `k = 5` with lags `(1, 6)` keeps the paper's window, and with it the baseline
of six scans that the match against the scan leaving the window bridges, at the cost of two
matches a scan instead of six; the left-out positions are masked observations.

Conventions: `odometry[t]` is the motion from scan t-1 to scan t in frame t-1 (row 0 unused);
poses are relative to the first scan's frame (pose 0 is the identity, with zero covariance).
"""


import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .._custom_types import ScalarLike
from .._results import RESULTS
from ..geometry import se2_between, se2_compose
from ..scan_matching import (
    LatticeShape,
    MatchParameters,
    fused_reference,
    match_without_kalman_filter,
    match_without_uncertainty,
    plan_lattice,
    scan_match,
    symmetric_scan_match,
)
from ..sensors import AbstractSensorModel, RangeProfile
from ._local_map_odometry import ACTIONS as ACTIONS, MATCHED, ODOMETRY, local_map_step
from ._window_filter import (
    check_match_correlation,
    check_motion_inputs,
    flag_motion_inputs,
    check_robust,
    init_window,
    window_step,
)

METHODS = ("proposed", "without_uncertainty", "without_kalman", "local_map")
#: number of previous profiles of paper A's ref. [7]
WITHOUT_UNCERTAINTY_SCANS = 5
#: default number of scans in the `"local_map"` method's map: chosen in simulation by the
#: one-standard-error rule (`benchmarks/study_laser_window.py --local-map`; README)
LOCAL_MAP_SCANS = 26


class EgoMotionSolution(eqx.Module):
    """Per-scan results of `run_egomotion` (leading axis: scan, `T`).

    Attributes:
        ego_motions: `(T, 3)` $X_t^{(t-1)}$ as estimated at time t (row 0 zero).
        ego_covariances: `(T, 3, 3)`.
        window_ego_motions: `(T, k, 3)` for the proposed method, entry i = the *revised*
            $X_{t-i}^{(t-i-1)}$ at time t (zero where not in the window; zeros for baselines).
        poses: `(T, 3)` global poses in the first scan's frame.
        covariances: `(T, 3, 3)`.
        match_results: `(T, k + 1)` RESULTS code of each match (against scan t-1-j).
        match_used: `(T, k + 1)` which matches entered the estimate.
        initialised_from_odometry: `(T,)` the filter's new slot came from odometry (its
            initialising match failed) — or, for the baselines, the match failed.
        keyframes: `(T,)` the scan entered the window and the match history (always, unless
            `run_egomotion(keyframes=...)` is given; scan 0 is one).
        innovation_nis: `(T,)` the window filter's normalised innovation squared of each
            step (proposed method; 0 for the baselines and for scans that are not keyframes).
        innovation_dof: `(T,)` its degrees of freedom; `sum(nis) / sum(dof)` ≈ 1 for
            consistent match covariances (see `window_step`).
        observation_nis: `(T, k + 1)` per fused observation (entry j < k: the match against
            scan t-1-j; entry k: the odometry), its normalised innovation squared under the
            stated covariances (0 where not fused; the input of `fit_innovation_t`).
        observation_weights: `(T, k + 1)` the robust update's weights (ones without
            `robust_dof`).
        actions: `(T,)` what each scan's step did with its match, an index into `ACTIONS`
            (`"matched"`, `"fused"`: odometry in the match's unconstrained directions,
            `"rematched"`: on a wider lattice, `"odometry"`: the match was skipped).
        result: the run's `RESULTS` code: `invalid_prior` when (with `throw=False`) a step's
            odometry or its covariance was not finite or not PSD — that step ran on a zero
            motion with the median odometry covariance, and the run is not to be trusted.
        edge_mass, inlier_fraction, covariance_inflation: `(T,)` the diagnostics of each
            scan's (newest) match (see `MatchResult`).
    """

    ego_motions: Float[Array, "T 3"]
    ego_covariances: Float[Array, "T 3 3"]
    window_ego_motions: Float[Array, "T k 3"]
    poses: Float[Array, "T 3"]
    covariances: Float[Array, "T 3 3"]
    match_results: Int[Array, "T k1"]
    match_used: Bool[Array, "T k1"]
    initialised_from_odometry: Bool[Array, " T"]
    keyframes: Bool[Array, " T"]
    innovation_nis: Float[Array, " T"]
    innovation_dof: Int[Array, " T"]
    observation_nis: Float[Array, "T k1"]
    observation_weights: Float[Array, "T k1"]
    actions: Int[Array, " T"]
    edge_mass: Float[Array, " T"]
    inlier_fraction: Float[Array, " T"]
    covariance_inflation: Float[Array, " T"]
    result: RESULTS


class ScanStep(eqx.Module):
    """One scan's outputs inside `egomotion_steps` (stacked over scans by `lax.scan`; the
    fields of `EgoMotionSolution` without the leading axis)."""

    ego_motion: Float[Array, "3"]
    ego_covariance: Float[Array, "3 3"]
    window_ego_motions: Float[Array, "k 3"]
    pose: Float[Array, "3"]
    pose_covariance: Float[Array, "3 3"]
    match_results: Int[Array, " k1"]
    match_used: Bool[Array, " k1"]
    initialised_from_odometry: Bool[Array, ""]
    keyframe: Bool[Array, ""]
    innovation_nis: Float[Array, ""]
    innovation_dof: Int[Array, ""]
    observation_nis: Float[Array, " k1"]
    observation_weights: Float[Array, " k1"]
    action: Int[Array, ""]
    edge_mass: Float[Array, ""]
    inlier_fraction: Float[Array, ""]
    covariance_inflation: Float[Array, ""]


def check_match_lags(match_lags, k: int, method: str) -> tuple[int, ...] | None:
    """`match_lags` validated and sorted (see `run_egomotion`); `None` stays `None`."""
    if match_lags is None:
        return None
    if method != "proposed":
        raise ValueError("match_lags are only supported for method='proposed'")
    lags = tuple(match_lags)
    if not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in lags):
        raise ValueError(f"match_lags must be ints, got {match_lags!r}")
    lags = tuple(sorted(int(v) for v in lags))
    if not lags or len(set(lags)) != len(lags) or lags[0] < 1 or lags[-1] != k + 1:
        raise ValueError(
            f"match_lags must be distinct lags in 1..k+1 = 1..{k + 1} including {k + 1} (the "
            f"match that initialises the new slot), got {match_lags!r}"
        )
    return lags


def _compose_cov(a, ca, b, cb):
    j1 = jax.jacfwd(se2_compose, argnums=0)(a, b)
    j2 = jax.jacfwd(se2_compose, argnums=1)(a, b)
    c = j1 @ ca @ j1.T + j2 @ cb @ j2.T
    return se2_compose(a, b), 0.5 * (c + c.T)


def initial_carry(first_values, first_valid, *, k: int, method: str, keyframes=None,
                  map_scans: int = LOCAL_MAP_SCANS):
    """The scan carry before scan 1: an empty window (or zero poses) and a history holding
    scan 0 (private tuple; see `egomotion_steps`); with `keyframes`, also the odometry since
    the last keyframe (zero), the previous scan's global pose (the identity) and whether it
    was a keyframe (scan 0 is).
    """
    dtype = first_values.dtype
    depth = max(k + 1, WITHOUT_UNCERTAINTY_SCANS, map_scans if method == "local_map" else 1)
    m = first_values.shape[0]
    hist = (jnp.ones((depth, m), dtype).at[0].set(first_values),
            jnp.zeros((depth, m), bool).at[0].set(first_valid),
            jnp.zeros((depth,), bool).at[0].set(True))  # fmt: skip
    if method == "proposed":
        if keyframes is not None:
            zero3, zero33 = jnp.zeros((3,), dtype), jnp.zeros((3, 3), dtype)
            return (init_window(k, dtype), hist, zero3, zero33, zero3, jnp.asarray(True))
        return (init_window(k, dtype), hist)
    return (jnp.zeros((depth, 3), dtype), jnp.zeros((3, 3), dtype), hist)


def egomotion_steps(carry, xs, *, grid, sensor, k, params, method, lattice_shape,
                    observation_model="se2", fuse_odometry=False,
                    match_correlation=0.0, keyframes=None, match_lags=None,
                    robust_dof=None, robust_scale=1.0, symmetric=False,
                    map_scans=LOCAL_MAP_SCANS):  # fmt: skip
    """`lax.scan` of `run_egomotion`'s per-scan body over `xs = (values, valid, odometry,
    odometry_cov)` from `carry` (`initial_carry` or a previous chunk's): `(carry, ys)`.
    """
    dtype = xs[0].dtype
    match_kw = dict(sensor=sensor, lattice_shape=lattice_shape, params=params, throw=False)
    match = symmetric_scan_match if symmetric else scan_match

    def push(hist, cur_v, cur_ok):
        hv, hok, hex_ = hist
        return (jnp.concatenate([cur_v[None], hv[:-1]]),
                jnp.concatenate([cur_ok[None], hok[:-1]]),
                jnp.concatenate([jnp.ones((1,), bool), hex_[:-1]]))  # fmt: skip

    def accumulate(carry, x, ego, ego_cov, res, ok, codes, used, action,
                   nis=None):  # fmt: skip
        """The sequential methods' step: compose the ego-motion onto the previous pose; no
        window."""
        gposes, gcov, hist = carry
        cur_v, cur_ok, _, uc = x
        g, gc = _compose_cov(gposes[0], gcov, ego, ego_cov)
        zero = jnp.zeros((), dtype)
        y = ScanStep(ego, ego_cov, jnp.zeros((k, 3), dtype), g, gc, codes, used, ~ok,
                     jnp.asarray(True), zero if nis is None else nis,
                     jnp.where(ok, 3, 0).astype(jnp.int32) if nis is not None
                     else jnp.zeros((), jnp.int32), jnp.zeros((k + 1,), dtype),
                     jnp.ones((k + 1,), dtype), jnp.asarray(action, jnp.int32), res.edge_mass,
                     res.inlier_fraction, res.covariance_inflation)  # fmt: skip
        return (jnp.concatenate([g[None], gposes[:-1]]), gc, push(hist, cur_v, cur_ok)), y

    if method == "proposed":

        def priors(state, u, uc):
            def f(flat, u):
                s = flat.reshape(k, 3)
                prev = jnp.where(state.active[0], s[0], jnp.zeros(3, dtype))
                pred = se2_compose(prev, u)
                # against scan t-1-j: slot j while active, then the basis, then nothing
                slots = jnp.concatenate([s, jnp.zeros((1, 3), dtype)])
                n = jnp.sum(state.active)
                j = jnp.arange(k + 1)
                base = jnp.where((j < n)[:, None], slots[jnp.minimum(j, k)], 0.0)
                return se2_between(base, pred[None])

            flat = state.poses.reshape(-1)
            mean = f(flat, u)
            js = jax.jacfwd(f, argnums=0)(flat, u)  # (k+1, 3, 3k)
            ju = jax.jacfwd(f, argnums=1)(flat, u)  # (k+1, 3, 3)
            am = jnp.repeat(state.active, 3).astype(dtype)
            p = state.covariance * am[:, None] * am[None, :]
            cov = jnp.einsum("jap,pq,jbq->jab", js, p, js) + jnp.einsum(
                "jab,bc,jdc->jad", ju, uc, ju
            )
            return mean, 0.5 * (cov + jnp.swapaxes(cov, -1, -2))

        def sparse_matches(state, hist, mean, cov, cur):
            """Only the matches of `match_lags`, scattered into the k + 1 window positions.

            Lag ℓ is the match against scan t − ℓ at position ℓ − 1; while the window fills,
            a lag beyond it goes to the basis (position n, the match that initialises the new
            slot), so the longest lag always initialises it. Two lags on one position there
            are the same match; positions left out are `not_matched` and unused.
            """
            hv, hok, hex_ = hist
            pos = jnp.minimum(jnp.asarray(match_lags) - 1, jnp.sum(state.active))
            prev = RangeProfile(hv[pos], hok[pos], *grid)
            res = jax.vmap(lambda p, mu, c: match(cur, p, mu, c, **match_kw))(
                prev, mean[pos], cov[pos]
            )
            ok = hex_[pos] & (res.result._value == RESULTS.successful._value)
            eye = jnp.broadcast_to(jnp.eye(3, dtype=dtype), (k + 1, 3, 3))
            return (jnp.zeros((k + 1, 3), dtype).at[pos].set(res.mean),
                    eye.at[pos].set(res.covariance),
                    jnp.zeros((k + 1,), bool).at[pos].set(ok),
                    jnp.full((k + 1,), RESULTS.not_matched._value, jnp.int32)
                    .at[pos].set(res.result._value),
                    jax.tree_util.tree_map(lambda a: a[0], res))  # fmt: skip

        def body(carry, x):
            state, hist = carry
            cur_v, cur_ok, u, uc = x
            cur = RangeProfile(cur_v, cur_ok, *grid)
            mean, cov = priors(state, u, uc)
            hv, hok, hex_ = hist
            if match_lags is None:  # the paper: all k + 1 matches
                prev = RangeProfile(hv[: k + 1], hok[: k + 1], *grid)
                res = jax.vmap(lambda p, mu, c: match(cur, p, mu, c, **match_kw))(
                    prev, mean, cov
                )
                ok = hex_[: k + 1] & (res.result._value == RESULTS.successful._value)
                means, covs, codes = res.mean, res.covariance, res.result._value
                newest = jax.tree_util.tree_map(lambda a: a[0], res)
            else:
                means, covs, ok, codes, newest = sparse_matches(state, hist, mean, cov, cur)
            new, out = window_step(
                state, means, covs, ok, u, uc,
                observation_model=observation_model, fuse_odometry=fuse_odometry,
                match_correlation=match_correlation, robust_dof=robust_dof,
                robust_scale=robust_scale,
            )  # fmt: skip
            action = jnp.where(out.initialised_from_odometry, ODOMETRY, MATCHED)
            y = ScanStep(out.ego_motion, out.ego_covariance, out.window_ego_motions, out.pose,
                         out.pose_covariance, codes, out.used[: k + 1],
                         out.initialised_from_odometry, jnp.asarray(True), out.innovation_nis,
                         out.innovation_dof, out.observation_nis, out.observation_weights,
                         action.astype(jnp.int32), newest.edge_mass, newest.inlier_fraction,
                         newest.covariance_inflation)  # fmt: skip
            return (new, push(hist, cur_v, cur_ok)), y

        if keyframes is not None:
            every_scan = body
            min_distance, min_angle = (jnp.asarray(v, dtype) for v in keyframes)

            def body(carry, x):  # noqa: F811 — the keyframe variant wraps the per-scan body
                state, hist, u_acc, uc_acc, prev_pose, prev_was_key = carry
                cur_v, cur_ok, u, uc = x
                # odometry from the last keyframe (the window's newest slot) to this scan;
                # u_acc is zero right after a keyframe, so the composition is exact there
                u_key, uc_key = _compose_cov(u_acc, uc_acc, u, uc)
                (new, new_hist), y = every_scan((state, hist), (cur_v, cur_ok, u_key, uc_key))
                from_key = y.ego_motion  # estimated motion from the last keyframe
                is_key = (jnp.hypot(from_key[0], from_key[1]) >= min_distance) | (
                    jnp.abs(from_key[2]) >= min_angle
                )
                pick = lambda a, b: jnp.where(is_key, a, b)
                state = jax.tree_util.tree_map(pick, new, state)
                hist = jax.tree_util.tree_map(pick, new_hist, hist)
                ego = jnp.where(prev_was_key, from_key, se2_between(prev_pose, y.pose))
                u_acc = jnp.where(is_key, 0.0, u_key)
                uc_acc = jnp.where(is_key, 0.0, uc_key)
                y = eqx.tree_at(
                    lambda s: (s.ego_motion, s.keyframe, s.innovation_nis, s.innovation_dof,
                               s.observation_nis, s.observation_weights),
                    y,
                    (ego, is_key, jnp.where(is_key, y.innovation_nis, 0.0),
                     jnp.where(is_key, y.innovation_dof, 0),
                     jnp.where(is_key, y.observation_nis, 0.0),
                     jnp.where(is_key, y.observation_weights, 1.0)),
                )  # fmt: skip
                return (state, hist, u_acc, uc_acc, y.pose, is_key), y

    elif method == "local_map":

        def body(carry, x):
            gposes, gcov, hist = carry  # global poses of scans t-1, t-2, ... (depth,)
            cur_v, cur_ok, u, uc = x
            cur = RangeProfile(cur_v, cur_ok, *grid)
            hv, hok, hex_ = hist
            n = map_scans
            # the pose of scan t-1 in the frame of each scan of the map
            rel = se2_between(gposes[:n], gposes[0][None])
            ref = fused_reference(RangeProfile(hv[:n], hok[:n], *grid), rel, sensor=sensor,
                                  params=params, history_mask=hex_[:n])  # fmt: skip
            step = local_map_step(cur, ref, u, uc, sensor=sensor, lattice_shape=lattice_shape,
                                  params=params)  # fmt: skip
            res = step.match
            ok = step.action != ODOMETRY
            codes = jnp.full((k + 1,), RESULTS.not_matched._value, jnp.int32)
            used = jnp.zeros((k + 1,), bool).at[0].set(ok)
            return accumulate(carry, x, step.motion, step.covariance, res, ok,
                              codes.at[0].set(res.result._value), used, step.action,
                              nis=step.innovation_nis)  # fmt: skip

    else:
        num_prev = WITHOUT_UNCERTAINTY_SCANS if method == "without_uncertainty" else k
        fn = match_without_uncertainty if method == "without_uncertainty" else (
            match_without_kalman_filter
        )

        def body(carry, x):
            gposes, gcov, hist = carry  # global poses of scans t-1, t-2, ... (depth,)
            cur_v, cur_ok, u, uc = x
            cur = RangeProfile(cur_v, cur_ok, *grid)
            hv, hok, hex_ = hist
            prev = RangeProfile(hv[:num_prev], hok[:num_prev], *grid)
            rel = se2_between(gposes[0][None], gposes[:num_prev])
            res = fn(cur, prev, rel, u, uc, previous_mask=hex_[:num_prev], **match_kw)
            ok = res.result == RESULTS.successful
            codes = jnp.zeros((k + 1,), jnp.int32).at[0].set(res.result._value)
            used = jnp.zeros((k + 1,), bool).at[: min(num_prev, k + 1)].set(
                hex_[: min(num_prev, k + 1)] & ok
            )
            return accumulate(carry, x, res.mean, jnp.where(ok, res.covariance, uc), res, ok,
                              codes, used, jnp.where(ok, MATCHED, ODOMETRY))  # fmt: skip

    return jax.lax.scan(body, carry, xs)


_steps_jit = eqx.filter_jit(
    lambda carry, xs, config: egomotion_steps(carry, xs, **config)
)


def _run_chunked(carry, xs, config, chunk_size, progress, checkpoint=None):
    """Host loop over fixed-size chunks (one compiled chunk; the last is padded with empty
    scans, whose outputs are dropped). With a `checkpoint` (`load()` → `(next scan, carry,
    outputs)` or `None`; `save(next scan, carry, outputs)`), a run continues where a saved
    one stopped, and each finished chunk is saved.
    """
    n = xs[0].shape[0]
    outs, start = [], 0
    if checkpoint is not None:
        saved = checkpoint.load()
        if saved is not None:
            start, carry, done = saved
            outs = [done]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n, initial=start, unit="scan", desc="egomotion")
        bar.set_postfix_str("compiling")
    for lo in range(start, n, chunk_size):
        part = [a[lo : lo + chunk_size] for a in xs]
        got = part[0].shape[0]
        if got < chunk_size:
            pad = chunk_size - got
            part = [
                jnp.concatenate([part[0], jnp.ones((pad, *part[0].shape[1:]), part[0].dtype)]),
                jnp.concatenate([part[1], jnp.zeros((pad, *part[1].shape[1:]), bool)]),
                jnp.concatenate([part[2], jnp.zeros((pad, 3), part[2].dtype)]),
                jnp.concatenate([part[3], jnp.broadcast_to(jnp.eye(3, dtype=part[3].dtype),
                                                           (pad, 3, 3))]),
            ]  # fmt: skip
        carry, ys = _steps_jit(carry, tuple(part), config)
        outs.append(jax.tree_util.tree_map(lambda a: a[:got], ys))
        if checkpoint is not None:
            done = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *outs)
            outs = [done]
            checkpoint.save(lo + got, carry, done)
        if bar is not None:
            bar.set_postfix_str("")
            bar.update(got)
    if bar is not None:
        bar.close()
    return jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *outs)


def plan_egomotion_lattice(
    odometry_cov: Float[ArrayLike, "T 3 3"],
    *,
    bearing_step: float,
    n_sigma: float = 3.0,
    spacing: float | None = None,
    inflation: float = 2.0,
) -> LatticeShape:
    """Host-side lattice for a run: `plan_lattice` on the largest odometry covariance,
    inflated (the filter adds its own window uncertainty to each prior).
    """
    cov = np.asarray(odometry_cov, np.float64)[1:] * inflation
    return plan_lattice(cov, bearing_step=bearing_step, spacing=spacing, n_sigma=n_sigma)


def run_egomotion(
    profiles: RangeProfile,
    odometry: Float[Array, "T 3"],
    odometry_cov: Float[Array, "T 3 3"],
    *,
    sensor: AbstractSensorModel,
    k: int = 5,
    params: MatchParameters | None = None,
    method: str = "proposed",
    lattice_shape: LatticeShape | None = None,
    observation_model: str = "se2",
    fuse_odometry: bool = False,
    match_correlation: ScalarLike = 0.0,
    keyframes: tuple[ScalarLike, ScalarLike] | None = None,
    match_lags: tuple[int, ...] | None = None,
    robust_dof: ScalarLike | None = None,
    robust_scale: ScalarLike = 1.0,
    symmetric_matches: bool = False,
    map_scans: int | None = None,
    timestamps: Float[ArrayLike, " T"] | None = None,
    chunk_size: int | None = None,
    progress: bool = False,
    checkpoint=None,
    throw: bool = True,
) -> EgoMotionSolution:
    """Estimate the ego-motion of a sequence of range profiles (one `lax.scan`).

    Args:
        profiles: stacked `RangeProfile` of T scans (values and valid `(T, M)`).
        odometry: `(T, 3)` motion from scan t-1 to scan t in frame t-1 (row 0 zero).
        odometry_cov: `(T, 3, 3)` its covariance (sets the matcher's priors).
        sensor: the range-profile sensor model.
        k: static window size (paper: 5).
        params: matcher parameters (see `MatchParameters`).
        method: static, `"proposed"`, `"without_uncertainty"`, `"without_kalman"` or
            `"local_map"` (beyond the paper: one match a scan against the last `map_scans`
            profiles fused into a local map, see the module docs).
        lattice_shape: static lattice; default `plan_egomotion_lattice(odometry_cov)`
            (needs a concrete `odometry_cov`; pass it explicitly under `jit`/`vmap`).
        observation_model: `"se2"` or `"linear"` (proposed method).
        fuse_odometry: also fuse odometry in the filter (proposed method).
        match_correlation: traced ρ ∈ [0, 1) of the filter's equicorrelated-match model
            (proposed method; 0 = the paper's independent matches): the m matches fused in a
            step have their covariances inflated by 1 + (m − 1)ρ.
            `experiments.calibrate_match_correlation` chooses ρ from simulated runs.
        keyframes: `None` (every scan enters the window: the paper), or `(min_distance,
            min_angle)` (the profiles' length unit, radians; proposed method): a scan enters
            the window and the match history only once its estimated motion from the last
            keyframe reaches either; the scans in between are matched against the keyframes
            (prior: the odometry composed since the last keyframe) and get a pose, but do not
            move the window — so standing still or creeping adds no drift. With keyframes,
            `ego_motions[t]` is the filter's motion from scan t-1 when that is a keyframe,
            else the motion between the estimated poses of scans t-1 and t;
            `ego_covariances[t]` is the covariance of scan t's motion from its keyframe, and
            `window_ego_motions` are between keyframes. Thresholds (0, 0) make every scan a
            keyframe (the same results as `None`).
        match_lags: static; `None` (the paper): all k + 1 matches a scan. Or a tuple of
            distinct lags ℓ ∈ 1..k + 1 that includes k + 1 (proposed method): only the
            matches against scans t − ℓ are computed, the others are masked observations
            (`match_results` says `not_matched`). The match against the scan leaving the
            window (ℓ = k + 1) initialises the new slot, hence required. Cost is per match,
            so `k=5, match_lags=(1, 6)` costs about what `k=1` does.
        robust_dof: `None` (static; the paper's Gaussian filter), or the traced ν ∈ (0, ∞]
            of the window filter's Student-t update (proposed method; see `window_step` and
            `fit_innovation_t`; ν = ∞ runs the Gaussian update in the same compiled program).
        robust_scale: the traced c > 0 of that update.
        symmetric_matches: static (proposed method): each match is
            `scan_matching.symmetric_scan_match` — both scans in turn as the current one,
            the midpoint of the two estimates — at twice the matching cost (beyond the paper).
        map_scans: static, the `"local_map"` method's number of scans in the map (the
            newest previous scan and `map_scans − 1` older ones; default `LOCAL_MAP_SCANS`).
        timestamps: optional `(T,)` scan times, checked to increase strictly.
        chunk_size: `None` (default): one `lax.scan`, pure (works under `jit`/`vmap`/`grad`).
            An int: a host loop over compiled chunks of that many scans, carrying the filter
            state across — for long real logs (not traceable; `progress` shows a bar).
        progress: a tqdm progress bar of the scans (it says when the chunk compiles).
        checkpoint: with `chunk_size`, an object with `load()` and `save(next_scan, carry,
            outputs)` (`pipelines.Checkpoint`): the run resumes from the last saved chunk
            and saves each finished one.
        throw: `False` under `vmap`ped studies: a run with a non-finite or non-PSD odometry
            step is flagged in `result` (finite values) instead of raising.

    Returns:
        `EgoMotionSolution`. Failed matches are skipped (`match_used`), never NaN.

    Raises:
        ValueError: shapes, unknown method, k < 1, fewer than 2 scans, non-increasing
            timestamps, match_lags that are not distinct ints in 1..k + 1 including
            k + 1 (or given with a baseline method), a chunk_size that is not a positive int,
            a match_correlation
            outside [0, 1), keyframe thresholds that are not two non-negative numbers (or
            keyframes with a baseline method), a map_scans that is not a positive int (or
            given with another method than `"local_map"`).
        EquinoxRuntimeError: non-finite odometry, or an odometry covariance that is not
            symmetric PSD (value checks, `eqx.error_if`).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if not isinstance(k, int) or k < 1:
        raise ValueError(f"window size k must be a positive int, got {k!r}")
    if not isinstance(profiles, RangeProfile) or profiles.values.ndim != 2:
        raise ValueError("profiles must be a stacked RangeProfile with values (T, num_bearings)")
    t_scans = profiles.values.shape[0]
    if t_scans < 2:
        raise ValueError(f"need at least 2 scans, got {t_scans}")
    odometry, odometry_cov = jnp.asarray(odometry), jnp.asarray(odometry_cov)
    if odometry.shape != (t_scans, 3) or odometry_cov.shape != (t_scans, 3, 3):
        raise ValueError(
            f"odometry must be ({t_scans}, 3) and odometry_cov ({t_scans}, 3, 3), got "
            f"{odometry.shape} and {odometry_cov.shape}"
        )
    if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f"chunk_size must be a positive int or None, got {chunk_size!r}")
    match_lags = check_match_lags(match_lags, k, method)
    if not isinstance(symmetric_matches, bool):
        raise ValueError(f"symmetric_matches must be a bool, got {symmetric_matches!r}")
    if symmetric_matches and method != "proposed":
        raise ValueError("symmetric_matches are only supported for method='proposed'")
    if map_scans is not None and method != "local_map":
        raise ValueError("map_scans is only supported for method='local_map'")
    map_scans = LOCAL_MAP_SCANS if map_scans is None else map_scans
    if not isinstance(map_scans, int) or isinstance(map_scans, bool) or map_scans < 1:
        raise ValueError(f"map_scans must be a positive int, got {map_scans!r}")
    if timestamps is not None:
        ts = np.asarray(timestamps, np.float64)
        if ts.shape != (t_scans,) or not np.all(np.diff(ts) > 0):
            raise ValueError("timestamps must be (T,) and strictly increasing")
    params = MatchParameters() if params is None else params
    if lattice_shape is None:
        if isinstance(odometry_cov, jax.core.Tracer):
            raise ValueError("pass lattice_shape explicitly when odometry_cov is traced")
        lattice_shape = plan_egomotion_lattice(odometry_cov, bearing_step=profiles.bearing_step)
    dtype = profiles.values.dtype
    odometry, odometry_cov = odometry.astype(dtype), odometry_cov.astype(dtype)
    none = jnp.zeros((t_scans, 1), bool)
    if throw:
        _, odometry = check_motion_inputs(
            jnp.zeros((t_scans, 1, 3), dtype), jnp.zeros((t_scans, 1, 3, 3), dtype), none,
            odometry, odometry_cov,
        )  # fmt: skip
        result = RESULTS.successful
    else:  # a flagged run with finite values: bad steps get a zero motion, a typical covariance
        *_, odometry, odometry_cov, result = flag_motion_inputs(
            jnp.zeros((t_scans, 1, 3), dtype), jnp.broadcast_to(jnp.eye(3, dtype=dtype),
                                                                (t_scans, 1, 3, 3)),
            none, odometry, odometry_cov)  # fmt: skip
    match_correlation = check_match_correlation(match_correlation)
    if robust_dof is not None and method != "proposed":
        raise ValueError("robust_dof is only supported for method='proposed'")
    robust_dof, robust_scale = check_robust(robust_dof, robust_scale)
    if robust_dof is not None:  # arrays: traced, one compiled chunk serves every (ν, c)
        robust_dof = jnp.asarray(robust_dof, profiles.values.dtype)
        robust_scale = jnp.asarray(robust_scale, profiles.values.dtype)
    if keyframes is not None:
        if method != "proposed":
            raise ValueError("keyframes are only supported for method='proposed'")
        if len(keyframes) != 2:
            raise ValueError(f"keyframes must be (min_distance, min_angle), got {keyframes!r}")
        message = "keyframe thresholds must be finite and ≥ 0"
        if not any(isinstance(v, jax.core.Tracer) for v in keyframes):
            kf = np.asarray(keyframes, np.float64)
            if not np.all(np.isfinite(kf) & (kf >= 0)):
                raise ValueError(f"{message}, got {keyframes!r}")
        # traced thresholds: one compiled chunk serves every setting
        keyframes = tuple(jnp.asarray(v, profiles.values.dtype) for v in keyframes)
        if any(isinstance(v, jax.core.Tracer) for v in keyframes):
            kf = jnp.stack(keyframes)
            bad = ~jnp.all(jnp.isfinite(kf) & (kf >= 0))
            keyframes = (eqx.error_if(keyframes[0], bad, message), keyframes[1])
    grid = (profiles.bearing_min, profiles.bearing_step)
    config = dict(grid=grid, sensor=sensor, k=k, params=params, method=method,
                  lattice_shape=lattice_shape, observation_model=observation_model,
                  fuse_odometry=fuse_odometry,
                  match_correlation=match_correlation, keyframes=keyframes,
                  match_lags=match_lags, robust_dof=robust_dof,
                  robust_scale=robust_scale, symmetric=symmetric_matches,
                  map_scans=map_scans)  # fmt: skip
    carry0 = initial_carry(profiles.values[0], profiles.valid[0], k=k, method=method,
                           keyframes=keyframes, map_scans=map_scans)  # fmt: skip
    xs = (profiles.values[1:], profiles.valid[1:], odometry[1:], odometry_cov[1:])
    if chunk_size is None:  # compiled once (an eager scan would re-trace on every call)
        _, ys = _steps_jit(carry0, xs, config)
    else:
        ys = _run_chunked(carry0, xs, config, chunk_size, progress, checkpoint)
    first = jax.tree_util.tree_map(lambda a: jnp.zeros((1, *a.shape[1:]), a.dtype), ys)
    ys = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), first, ys)
    return EgoMotionSolution(
        ego_motions=ys.ego_motion,
        ego_covariances=ys.ego_covariance,
        window_ego_motions=ys.window_ego_motions,
        poses=ys.pose,
        covariances=ys.pose_covariance,
        match_results=ys.match_results,
        match_used=ys.match_used,
        initialised_from_odometry=ys.initialised_from_odometry,
        keyframes=ys.keyframe.at[0].set(True),
        innovation_nis=ys.innovation_nis,
        innovation_dof=ys.innovation_dof,
        observation_nis=ys.observation_nis,
        observation_weights=ys.observation_weights,
        actions=ys.action,
        edge_mass=ys.edge_mass,
        inlier_fraction=ys.inlier_fraction,
        covariance_inflation=ys.covariance_inflation,
        result=result,
    )


