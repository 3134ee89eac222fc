r"""`run_egomotion`: a whole run — scan matching and filtering — as one `lax.scan` (paper A).

Per scan $t$ the current range profile is matched against the previous ones kept in a
history buffer, with priors from the estimator (and odometry), then the estimator is
updated. Which estimator is a Module (`_methods`): `WindowFilter` (paper A's proposed
method), its baselines `WithoutUncertainty` (ref. [7]) and `WithoutKalman` (ref. [8]), or
`LocalMap` (beyond the paper).

- `WindowFilter`: $k + 1$ matches per scan against scans $t-1 \dots t-k-1$, each with its
  prior $\ominus X_{t-1-j} \oplus (X_{t-1} \oplus u_t)$ and covariance from the filter state
  and the odometry covariance, fused by `window_step`. With keyframes, a scan enters the
  window and the history only once its estimated motion from the last keyframe reaches a
  threshold; with `match_lags` only some of the window's matches are computed (the others
  are masked observations). When the match against scan t-1 leaves its lattice or
  disagrees at its estimate (`lattice_edge`, `poor_agreement`: the odometry may be wrong by
  more than the lattice covers), it is repeated on wider lattices (`_rematch.rematch`); all
  k + 1 matches run again with priors from a successful re-match, which replaces the odometry
  for the step where most of them succeed (`WindowFilter.max_rematches`).
- `WithoutUncertainty`: the lattice pose minimising the summed Diff against the last 5
  profiles, at their poses from the method's own accumulated estimates, the lattice around
  dead reckoning; poses are accumulated (covariance: the odometry's, propagated).
- `WithoutKalman`: the response-weighted pose and covariance of the summed Diff against
  the last k profiles; accumulated with covariance propagation.
- `LocalMap`: one match a scan, against a local map — the last `map_scans` profiles fused
  into one reference on scan t-1's grid at their estimated poses
  (`scan_matching.fused_reference`) — with the odometry prior; accumulated with covariance
  propagation (a sequential scan-to-map matcher).

Conventions: `odometry[t]` is the motion from scan t-1 to scan t in frame t-1 (row 0 unused);
poses are relative to the first scan's frame (pose 0 is the identity, with zero covariance).
"""



import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .._results import RESULTS, result_index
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
from ._local_map_odometry import (
    ACTIONS as ACTIONS,
    MATCHED,
    ODOMETRY,
    REMATCHED,
    local_map_step,
)
from ._methods import (
    WITHOUT_UNCERTAINTY_SCANS,
    AbstractEgoMotionMethod,
    LocalMap,
    WindowFilter,
    WithoutUncertainty,
    egomotion_method,
)
from ._rematch import rematch
from ._window_filter import check_motion_inputs, flag_motion_inputs, init_window, window_step


class EgoMotionSolution(eqx.Module):
    """Per-scan results of `run_egomotion` (leading axis: scan, `T`).

    Attributes:
        ego_motions: `(T, 3)` $X_t^{(t-1)}$ as estimated at time t (row 0 zero).
        ego_covariances: `(T, 3, 3)`.
        window_ego_motions: `(T, k, 3)` for `WindowFilter`, entry i = the *revised*
            $X_{t-i}^{(t-i-1)}$ at time t (zero where not in the window; zeros for the other
            methods). `k` is the method's (`AbstractEgoMotionMethod.k`).
        poses: `(T, 3)` global poses in the first scan's frame.
        covariances: `(T, 3, 3)`.
        match_results: `(T, k + 1)` RESULTS code of each match (against scan t-1-j).
        match_used: `(T, k + 1)` which matches entered the estimate.
        initialised_from_odometry: `(T,)` the filter's new slot came from odometry (its
            initialising match failed) — or, for the baselines, the match failed.
        keyframes: `(T,)` the scan entered the window and the match history (always, unless
            the `WindowFilter` has keyframes; scan 0 is one).
        innovation_nis: `(T,)` the estimator's normalised innovation squared of each step
            (`WindowFilter`; `LocalMap`: the match against the odometry prior; 0 for the
            baselines and for scans that are not keyframes).
        innovation_dof: `(T,)` its degrees of freedom; `sum(nis) / sum(dof)` ≈ 1 for
            consistent match covariances (see `window_step`).
        observation_nis: `(T, k + 1)` per fused observation (entry j < k: the match against
            scan t-1-j; entry k: the odometry), its normalised innovation squared under the
            stated covariances (0 where not fused; the input of `fit_innovation_t`).
        observation_weights: `(T, k + 1)` the robust update's weights (ones without
            `FilterSettings.robust_dof`).
        actions: `(T,)` what each scan's step did with its match, an index into `ACTIONS`
            (`"matched"`, `"fused"`: odometry in the match's unconstrained directions,
            `"rematched"`: on a wider lattice, `"odometry"`: the match was skipped).
        result: the run's `RESULTS` code: `invalid_prior` when (with `throw=False`) a step's
            odometry or its covariance was not finite or not PSD — that step ran on a zero
            motion with the median odometry covariance, and the run is not to be trusted.
        edge_mass, inlier_fraction, covariance_inflation: `(T,)` the diagnostics of each
            scan's (newest) match (see `MatchSolution`).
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


def _compose_cov(a, ca, b, cb):
    j1 = jax.jacfwd(se2_compose, argnums=0)(a, b)
    j2 = jax.jacfwd(se2_compose, argnums=1)(a, b)
    c = j1 @ ca @ j1.T + j2 @ cb @ j2.T
    return se2_compose(a, b), 0.5 * (c + c.T)


def initial_carry(first_values, first_valid, method: AbstractEgoMotionMethod):
    """The scan carry before scan 1: an empty window (or zero poses) and a history holding
    scan 0 (private tuple; see `egomotion_steps`); with keyframes, also the odometry since
    the last keyframe (zero), the previous scan's global pose (the identity) and whether it
    was a keyframe (scan 0 is).
    """
    dtype = first_values.dtype
    k = method.k
    map_scans = method.map_scans if isinstance(method, LocalMap) else 1
    depth = max(k + 1, WITHOUT_UNCERTAINTY_SCANS, map_scans)
    m = first_values.shape[0]
    hist = (jnp.ones((depth, m), dtype).at[0].set(first_values),
            jnp.zeros((depth, m), bool).at[0].set(first_valid),
            jnp.zeros((depth,), bool).at[0].set(True))  # fmt: skip
    if isinstance(method, WindowFilter):
        if method.keyframes is not None:
            zero3, zero33 = jnp.zeros((3,), dtype), jnp.zeros((3, 3), dtype)
            return (init_window(k, dtype), hist, zero3, zero33, zero3, jnp.asarray(True))
        return (init_window(k, dtype), hist)
    return (jnp.zeros((depth, 3), dtype), jnp.zeros((3, 3), dtype), hist)


def egomotion_steps(carry, xs, *, grid, sensor, method: AbstractEgoMotionMethod, params,
                    lattice_shape):  # fmt: skip
    """`lax.scan` of `run_egomotion`'s per-scan body over `xs = (values, valid, odometry,
    odometry_cov)` from `carry` (`initial_carry` or a previous chunk's): `(carry, ys)`.
    `method` as checked by `run_egomotion` (traced settings as arrays).
    """
    k = method.k
    dtype = xs[0].dtype
    match_kw = dict(sensor=sensor, lattice_shape=lattice_shape, params=params, throw=False)
    window = isinstance(method, WindowFilter)
    match = symmetric_scan_match if window and method.symmetric_matches else scan_match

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

    if window:
        match_lags = method.match_lags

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
            ok = hex_[pos] & (res.result == RESULTS.successful)
            eye = jnp.broadcast_to(jnp.eye(3, dtype=dtype), (k + 1, 3, 3))
            return (jnp.zeros((k + 1, 3), dtype).at[pos].set(res.mean),
                    eye.at[pos].set(res.covariance),
                    jnp.zeros((k + 1,), bool).at[pos].set(ok),
                    jnp.full((k + 1,), result_index(RESULTS.not_matched), jnp.int32)
                    .at[pos].set(result_index(res.result)),
                    jax.tree_util.tree_map(lambda a: a[0], res))  # fmt: skip

        def all_matches(state, hist, cur, u, uc):
            """The step's matches with the priors from odometry `(u, uc)`: `(means, covs,
            ok, codes, newest)`."""
            mean, cov = priors(state, u, uc)
            hv, hok, hex_ = hist
            if match_lags is not None:
                return sparse_matches(state, hist, mean, cov, cur)
            # the paper: all k + 1 matches
            prev = RangeProfile(hv[: k + 1], hok[: k + 1], *grid)
            res = jax.vmap(lambda p, mu, c: match(cur, p, mu, c, **match_kw))(prev, mean, cov)
            ok = hex_[: k + 1] & (res.result == RESULTS.successful)
            return (res.mean, res.covariance, ok, result_index(res.result),
                    jax.tree_util.tree_map(lambda a: a[0], res))  # fmt: skip

        def available(state, hist):
            """`(k + 1,)` which positions hold a computed match against a real scan."""
            hex_ = hist[2]
            if match_lags is None:
                return hex_[: k + 1]
            pos = jnp.minimum(jnp.asarray(match_lags) - 1, jnp.sum(state.active))
            return jnp.zeros((k + 1,), bool).at[pos].set(hex_[pos])

        # the re-match needs the match against scan t-1 (lag 1)
        rematches = method.max_rematches if match_lags is None or 1 in match_lags else 0

        def body(carry, x):
            state, hist = carry
            cur_v, cur_ok, u, uc = x
            cur = RangeProfile(cur_v, cur_ok, *grid)
            found = all_matches(state, hist, cur, u, uc)
            redone = jnp.zeros((), bool)
            if rematches:  # the odometry is wrong beyond the lattice: search wider (docs)
                newest = found[-1]
                previous = RangeProfile(hist[0][0], hist[1][0], *grid)

                def recover(found):
                    res, _, kept = rematch(cur, previous, newest, u, uc, sensor=sensor,
                                           lattice_shape=lattice_shape, params=params,
                                           levels=rematches, on_poor_agreement=True)  # fmt: skip
                    good = (res.result == RESULTS.successful) & kept

                    def confirmed():
                        # kept only when most of the step's matches, redone with priors
                        # from it, succeed: the older scans confirm it (an alias of scan
                        # t-1 alone, or a scan that matches nothing, is not taken)
                        again = all_matches(state, hist, cur, res.mean, res.covariance)
                        yes = 2 * jnp.sum(again[2]) > jnp.sum(available(state, hist))
                        return jax.tree_util.tree_map(
                            lambda a, b: jnp.where(yes, a, b), again, found), yes

                    again, yes = jax.lax.cond(good, confirmed,
                                              lambda: (found, jnp.zeros((), bool)))  # fmt: skip
                    return (again, jnp.where(yes, res.mean, u),
                            jnp.where(yes, res.covariance, uc), yes)  # fmt: skip

                code = result_index(newest.result)
                wrong = ((code == result_index(RESULTS.lattice_edge))
                         | (code == result_index(RESULTS.poor_agreement)))  # fmt: skip
                found, u, uc, redone = jax.lax.cond(
                    wrong, recover, lambda found: (found, u, uc, redone), found
                )  # fmt: skip
            means, covs, ok, codes, newest = found
            new, out = window_step(state, means, covs, ok, u, uc, method.settings)
            action = jnp.where(out.initialised_from_odometry, ODOMETRY,
                               jnp.where(redone, REMATCHED, MATCHED))  # fmt: skip
            y = ScanStep(out.ego_motion, out.ego_covariance, out.window_ego_motions, out.pose,
                         out.pose_covariance, codes, out.used[: k + 1],
                         out.initialised_from_odometry, jnp.asarray(True), out.innovation_nis,
                         out.innovation_dof, out.observation_nis, out.observation_weights,
                         action.astype(jnp.int32), newest.edge_mass, newest.inlier_fraction,
                         newest.covariance_inflation)  # fmt: skip
            return (new, push(hist, cur_v, cur_ok)), y

        if method.keyframes is not None:
            every_scan = body
            min_distance, min_angle = (jnp.asarray(v, dtype) for v in method.keyframes)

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

    elif isinstance(method, LocalMap):

        def body(carry, x):
            gposes, gcov, hist = carry  # global poses of scans t-1, t-2, ... (depth,)
            cur_v, cur_ok, u, uc = x
            cur = RangeProfile(cur_v, cur_ok, *grid)
            hv, hok, hex_ = hist
            n = method.map_scans
            # the pose of scan t-1 in the frame of each scan of the map
            rel = se2_between(gposes[:n], gposes[0][None])
            ref = fused_reference(RangeProfile(hv[:n], hok[:n], *grid), rel, sensor=sensor,
                                  params=params, history_mask=hex_[:n])  # fmt: skip
            step = local_map_step(cur, ref, u, uc, sensor=sensor, lattice_shape=lattice_shape,
                                  params=params)  # fmt: skip
            res = step.match
            ok = step.action != ODOMETRY
            codes = jnp.full((k + 1,), result_index(RESULTS.not_matched), jnp.int32)
            used = jnp.zeros((k + 1,), bool).at[0].set(ok)
            return accumulate(carry, x, step.motion, step.covariance, res, ok,
                              codes.at[0].set(result_index(res.result)), used, step.action,
                              nis=step.innovation_nis)  # fmt: skip

    else:
        unc = isinstance(method, WithoutUncertainty)
        num_prev = WITHOUT_UNCERTAINTY_SCANS if unc else k
        fn = match_without_uncertainty if unc else match_without_kalman_filter

        def body(carry, x):
            gposes, gcov, hist = carry  # global poses of scans t-1, t-2, ... (depth,)
            cur_v, cur_ok, u, uc = x
            cur = RangeProfile(cur_v, cur_ok, *grid)
            hv, hok, hex_ = hist
            prev = RangeProfile(hv[:num_prev], hok[:num_prev], *grid)
            rel = se2_between(gposes[0][None], gposes[:num_prev])
            res = fn(cur, prev, rel, u, uc, previous_mask=hex_[:num_prev], **match_kw)
            ok = res.result == RESULTS.successful
            codes = jnp.zeros((k + 1,), jnp.int32).at[0].set(result_index(res.result))
            used = jnp.zeros((k + 1,), bool).at[: min(num_prev, k + 1)].set(
                hex_[: min(num_prev, k + 1)] & ok
            )
            return accumulate(carry, x, res.mean, jnp.where(ok, res.covariance, uc), res, ok,
                              codes, used, jnp.where(ok, MATCHED, ODOMETRY))  # fmt: skip

    return jax.lax.scan(body, carry, xs)


_steps_jit = eqx.filter_jit(
    lambda carry, xs, config: egomotion_steps(carry, xs, **config)
)  # `config`: arrays traced, the rest (the method's static settings, shapes) static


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
    method: "AbstractEgoMotionMethod | str" = WindowFilter(),
    params: MatchParameters | None = None,
    lattice_shape: LatticeShape | None = None,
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
        method: the estimator, with its settings: `WindowFilter(k=5)` (default, paper A's
            proposed method), `WithoutUncertainty()`, `WithoutKalman(k)` or
            `LocalMap(map_scans)`; or one of their names `"proposed"`,
            `"without_uncertainty"`, `"without_kalman"`, `"local_map"` (default settings).
        params: matcher parameters (see `MatchParameters`).
        lattice_shape: static lattice; default `plan_egomotion_lattice(odometry_cov)`
            (needs a concrete `odometry_cov`; pass it explicitly under `jit`/`vmap`).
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
        ValueError: shapes, an unknown method name, fewer than 2 scans, non-increasing
            timestamps, a chunk_size that is not a positive int, the `WindowFilter`'s
            settings out of range (`FilterSettings.checked`; its own checks run when it
            is made).
        EquinoxRuntimeError: non-finite odometry, or an odometry covariance that is not
            symmetric PSD (value checks, `eqx.error_if`).
    """
    method = egomotion_method(method)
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
    if isinstance(method, WindowFilter):  # traced settings as arrays: one program serves all
        method = WindowFilter(method.k, method.settings.checked(method.k, dtype),
                              method.checked_keyframes(dtype), method.match_lags,
                              method.symmetric_matches, method.max_rematches)  # fmt: skip
    grid = (profiles.bearing_min, profiles.bearing_step)
    config = dict(grid=grid, sensor=sensor, method=method, params=params,
                  lattice_shape=lattice_shape)  # fmt: skip
    carry0 = initial_carry(profiles.values[0], profiles.valid[0], method)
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


