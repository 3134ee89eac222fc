r"""`scan_match`: one range-profile scan match with uncertainty (paper A §III).

Convention: `prior_mean` and the result are the pose $X_t^{(t-i)} = (x, y, \theta)$ of the
*current* scan's frame in the *previous* scan's frame; bearings are in the robot frame,
counter-clockwise.

A match runs in three steps (all in one compiled program):

1. **Lattice.** The planned lattice (`plan_lattice`) is placed around the prior and every
   cell's clipped-difference sum is evaluated (`_evaluate.py`); the response
   $\exp(-E)$ with the energy of `MatchParameters.kappa_rule` gives weights whose moments
   are the paper's estimate and covariance (eqs. 9–10) plus the cell floor.
2. **Refinement** (`refinement_passes`, beyond the paper): a small lattice is re-centred on
   the response's mean and covariance and matched again, so a precise sensor's estimate is
   not quantised to the first lattice's cells.
3. **Split-sample covariance** (`covariance="split"`, beyond the paper). The likelihood of
   independent bearings is far sharper than the real error of a match: neighbouring
   predictions share the previous scan's readings, whose noise makes its surfaces jagged, and
   the current scan's errors are correlated along surfaces. None of that shows in the
   residuals at the optimum. The data themselves measure it. The current scan's bearings are
   split into $K$ interleaved classes, and each class is matched against the whole previous
   scan: the spread of these $K$ estimates, over $K$, is the covariance $\hat V_c$ that the
   current scan's noise gives the estimate from all its bearings. The previous scan's classes
   matched against the whole current scan give $\hat V_p$ the same way, and the two scans'
   noise is independent: $\hat V = \hat V_c + \hat V_p$, with $2(K - 1)$ degrees of freedom.
   (Each class is matched against a whole scan, so the sparse class's interpolation error
   does not enter the spread.) Whitened by the likelihood's covariance $\Sigma_p$,
   $W = \Sigma_p^{-1}\hat V$ is shrunk toward its mean eigenvalue
   $\bar s = \mathrm{tr}(W)/3$ by the oracle approximating shrinkage of Chen et al. (2010),
   whose weight $\rho$ follows from $W$ and the degrees of freedom alone:
   $\Sigma = \rho\,\max(\bar s, 1)\,\Sigma_p + (1-\rho)\,\hat V$. A few estimates give a
   noisy $\hat V$, so $\rho$ leans on the likelihood's shape; many give it the measured
   one. The estimate stays the likelihood's (its accuracy); its covariance is $\Sigma$ times
   `covariance_scale`.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .._angles import wrap_angle
from .._compiled import compiled
from .._results import RESULTS
from ..geometry import se2_inverse
from ..sensors import AbstractSensorModel, RangeProfile
from ._checks import check_lattice, first_failure, prepare
from ._evaluate import LatticeDiff, evaluate_coarse_to_fine, evaluate_lattice, response_energy
from ._lattice import Lattice, LatticeShape
from ._parameters import TRACED_DOMAINS, MatchParameters, sanitize_parameters
from ._predicted_view import predicted_view
from ._response import chi2_threshold, lattice_floor, response_moments, response_weights
from ._search import CoarseToFine

#: the first lattice of each split-sample match: 5 × 5 positions and 5 orientations spread over
#: the prior's 3σ ellipse, centred on the full match (then refined like it)
SPLIT_LATTICE = LatticeShape(5, 5, 1, 5, n_sigma=3.0)


class MatchSolution(eqx.Module):
    r"""Result of a scan match.

    Attributes:
        mean: `(3,)` pose $p_{t,t-i}$ of the current frame in the previous frame (θ not
            wrapped: the prior's θ plus an offset).
        covariance: `(3, 3)` its covariance (the split-sample calibration of the
            likelihood's, times `covariance_scale`).
        likelihood_covariance: `(3, 3)` $\Sigma_p$, the covariance of the (refined) likelihood
            response before that calibration: its shape says which directions the data
            constrain.
        best_pose: `(3,)` the lattice pose with the smallest energy (also when the match's
            own checks flag it; the prior when the input is bad).
        diff: `(n_u, n_v, num_thetas)` Diff per candidate of the planned lattice (τ, the
            largest possible value, where a candidate is invalid).
        response: `(n_u, n_v, num_thetas)` normalised response weights (sum 1) on it.
        num_common_bearings: `(n_u, n_v, num_thetas)` bearings compared per candidate.
        candidate_valid: `(n_u, n_v, num_thetas)` bool, evaluated with enough common
            bearings (the coarse-to-fine search leaves most cells out).
        num_valid_bearings: common bearings at the best candidate.
        lattice: the traced `Lattice` of the planned lattice.
        edge_mass: the response mass in the lattice's outermost cells (x-y rim, first and
            last θ shift): large, with the response's peak there, when the truth may lie
            outside the lattice.
        inlier_fraction: the fraction of common bearings within the χ² clip at `mean` (0
            for the baselines, which do not compute it).
        covariance_inflation: $\mathrm{tr}(\Sigma_p^{-1}\Sigma)/3$ of the split-sample
            covariance $\Sigma$: how much wider it is than the likelihood's, on average over
            directions (1 with `covariance="response"`).
        cells_evaluated: the first lattice's cell evaluations (all its cells, or the
            coarse-to-fine search's coarse, fine and fallback ones).
        result: `RESULTS.successful`, or why the match fell back to the prior.
    """

    mean: Float[Array, "3"]
    covariance: Float[Array, "3 3"]
    likelihood_covariance: Float[Array, "3 3"]
    best_pose: Float[Array, "3"]
    diff: Float[Array, "n_u n_v num_thetas"]
    response: Float[Array, "n_u n_v num_thetas"]
    num_common_bearings: Int[Array, "n_u n_v num_thetas"]
    candidate_valid: Bool[Array, "n_u n_v num_thetas"]
    num_valid_bearings: Int[Array, ""]
    lattice: Lattice
    edge_mass: Float[Array, ""]
    inlier_fraction: Float[Array, ""]
    covariance_inflation: Float[Array, ""]
    cells_evaluated: Int[Array, ""]
    result: RESULTS


def lattice_rim(shape: tuple[int, int, int], n_theta: int):
    """`(n_u, n_v, num_thetas)` bool: the outermost cells — the x-y rim (axes with more than
    one point) and the first and last whole-bin θ shift (with more than two shifts)."""
    n_u, n_v, n_t = shape
    rim = jnp.zeros(shape, bool)
    if n_u > 1:
        rim = rim.at[0].set(True).at[-1].set(True)
    if n_v > 1:
        rim = rim.at[:, 0].set(True).at[:, -1].set(True)
    if n_theta > 2:
        phases = n_t // n_theta
        rim = rim.at[:, :, :phases].set(True).at[:, :, n_t - phases :].set(True)
    return rim


def edge_mass(weights: Float[Array, "n_u n_v num_thetas"], n_theta: int) -> Float[Array, ""]:
    """Response mass in the lattice's outermost cells (`lattice_rim`)."""
    return jnp.sum(jnp.where(lattice_rim(weights.shape, n_theta), weights, 0.0))


def outside_lattice(lattice: Lattice, shape: LatticeShape, pose: Float[Array, "3"]) -> Bool[Array, ""]:
    """Whether `pose` lies beyond the region the lattice's cells cover: more than half a step
    beyond its outermost points along either principal axis, or — with more than two θ
    shifts — more than half a θ step beyond its outermost orientations."""
    centre = lattice.positions[(shape.n_u - 1) // 2, (shape.n_v - 1) // 2]
    cells = ((pose[:2] - centre) @ lattice.axes) / lattice.steps
    half = jnp.asarray([shape.n_u, shape.n_v], pose.dtype) / 2
    outside = jnp.any(jnp.abs(cells) > half)
    if shape.n_theta > 2:
        offsets = lattice.theta_offsets
        half_step = 0.5 * (offsets[-1] - offsets[0]) / (offsets.shape[0] - 1)
        d_theta = wrap_angle(pose[2] - lattice.theta_centre)
        outside = outside | (d_theta < offsets[0] - half_step) | (d_theta > offsets[-1] + half_step)
    return outside


def agreement(
    current: RangeProfile,
    previous: RangeProfile,
    pose: Float[Array, "3"],
    *,
    sensor: AbstractSensorModel,
    params: MatchParameters,
) -> tuple[Int[Array, ""], Int[Array, ""]]:
    """`(inliers, common)`: of the `common` bearings valid in `current` and in the view of
    `previous` from `pose`, how many have a normalised squared difference within the χ²
    clip τ."""
    view = predicted_view(previous, pose[:2], pose[2], sensor=sensor, max_gap=params.max_gap,
                          gap_ratio=params.gap_ratio, max_hole_bins=params.max_hole_bins)  # fmt: skip
    both = current.valid & view.valid
    var = sensor.measurement_variance(current.values) + view.variance
    d = (current.values - view.values) ** 2 / var
    inside = both & (d < chi2_threshold(params.chi2_level))
    return jnp.sum(inside), jnp.sum(both)


def inlier_fraction(
    current: RangeProfile,
    previous: RangeProfile,
    pose: Float[Array, "3"],
    *,
    sensor: AbstractSensorModel,
    params: MatchParameters,
) -> Float[Array, ""]:
    """Fraction of the bearings common to `current` and the view of `previous` from `pose`
    whose normalised squared difference is within the χ² clip τ (`agreement`)."""
    inside, both = agreement(current, previous, pose, sensor=sensor, params=params)
    dtype = current.values.dtype
    return inside.astype(dtype) / jnp.maximum(both, 1).astype(dtype)


def finish_match(
    diff: Float[Array, "n_u n_v num_thetas"],
    sums: Float[Array, "n_u n_v num_thetas"],
    counts: Int[Array, "n_u n_v num_thetas"],
    valid: Bool[Array, "n_u n_v num_thetas"],
    num_reference: Int[Array, ""],
    lattice: Lattice,
    prior_mean: Float[Array, "3"],
    prior_cov: Float[Array, "3 3"],
    code: RESULTS,
    params: MatchParameters,
    *,
    n_theta: int,
    moments: bool = True,
    throw: bool,
    cells_evaluated: Int[Array, ""] | None = None,
) -> MatchSolution:
    """Response, moments, best cell, flags and fallbacks of one lattice (the baselines and
    `match_response`; `scan_match` adds refinement and the split covariance)."""
    tau = chi2_threshold(params.chi2_level)
    code = first_failure(
        code, RESULTS.where(jnp.any(valid), RESULTS.successful, RESULTS.no_valid_candidate)
    )
    ok = code == RESULTS.successful
    energy = response_energy(diff, sums, counts, num_reference, params)
    flat_best = jnp.argmin(jnp.where(valid, energy, jnp.inf).reshape(-1))
    diff = jnp.where(valid, diff, jnp.maximum(tau, jnp.max(jnp.where(valid, diff, 0.0))))
    iu, iv, it = jnp.unravel_index(flat_best, diff.shape)
    best_pose = jnp.concatenate(
        [lattice.positions[iu, iv], (lattice.theta_centre + lattice.theta_offsets[it])[None]]
    )
    num_best = counts.reshape(-1)[flat_best]
    weights = response_weights(energy, valid & ok, jnp.ones((), energy.dtype))
    mean, cov = response_moments(weights, lattice)
    if not moments:  # "without uncertainty": the minimum, no covariance of its own
        mean, cov = best_pose, prior_cov + lattice_floor(lattice)
    fallback_cov = prior_cov + lattice_floor(lattice)
    one = jnp.ones((), mean.dtype)
    sol = MatchSolution(
        mean=jnp.where(ok, mean, prior_mean),
        covariance=jnp.where(ok, cov * params.covariance_scale, fallback_cov),
        likelihood_covariance=jnp.where(ok, cov, fallback_cov),
        best_pose=jnp.where(ok, best_pose, prior_mean),
        diff=diff,
        response=weights,
        num_common_bearings=counts,
        candidate_valid=valid,
        num_valid_bearings=jnp.where(ok, num_best, 0),
        lattice=lattice,
        edge_mass=jnp.where(ok, edge_mass(weights, n_theta), 0.0),
        inlier_fraction=0.0 * one,
        covariance_inflation=one,
        cells_evaluated=jnp.asarray(diff.size if cells_evaluated is None else cells_evaluated,
                                    jnp.int32),
        result=code,
    )
    if throw:
        sol = code.error_if(sol, code != RESULTS.successful)
    return sol


def _moments(e: LatticeDiff, params, kappa, ok):
    """Response weights, mean and covariance of an evaluated lattice under `kappa`."""
    energy = response_energy(e.diff, e.sums, e.counts, e.num_reference, params, kappa)
    weights = response_weights(energy, e.valid & ok, jnp.ones((), energy.dtype))
    mean, cov = response_moments(weights, e.lattice)
    return weights, mean, cov


#: a refinement pass whose response puts more than this on one cell has not resolved the
#: peak: another, finer pass follows (up to `refinement_passes`)
RESOLVED_PEAK = 0.5


def _refine(current, previous, mean, cov, *, kappa, sensor, params, chunk):
    """`params.refinement_passes` re-centred lattices of `params.refinement_shape`; once the
    response is resolved (no cell holds more than `RESOLVED_PEAK` of it) the remaining passes
    are skipped, and a pass without a valid candidate keeps the previous estimate. Each pass spans 3σ of the
    previous one's covariance, so a collapsed response shrinks the cells to 0.58 of the
    last. Returns the refined `(mean, covariance)`."""
    if not params.refinement_passes:
        return mean, cov
    shape = params.refinement_shape

    def one_pass(state, _):
        m, c, resolved = state

        def refine(m, c):
            e = evaluate_lattice(current, previous, m, c, RESULTS.successful, shape,
                                 theta_scaled=True, sensor=sensor, params=params, chunk=chunk)  # fmt: skip
            good = jnp.any(e.valid)
            weights, m2, c2 = _moments(e, params, kappa, good)
            done = ~good | (jnp.max(weights) <= RESOLVED_PEAK)
            return jnp.where(good, m2, m), jnp.where(good, c2, c), done

        # a resolved response skips the remaining passes (a branch, not a loop bound:
        # reverse-mode gradients need a fixed number of steps)
        m, c, resolved = jax.lax.cond(resolved, lambda m, c: (m, c, resolved), refine, m, c)
        return (m, c, resolved), None

    (mean, cov, _), _ = jax.lax.scan(one_pass, (mean, cov, jnp.zeros((), bool)), None,
                                     length=params.refinement_passes)  # fmt: skip
    return mean, cov


def _inverted(mean: Float[Array, "3"], cov: Float[Array, "3 3"]):
    r"""$\ominus p$ and its first-order covariance."""
    jac = jax.jacfwd(se2_inverse)(mean)
    c = jac @ cov @ jac.T
    return se2_inverse(mean), 0.5 * (c + c.T)


def _class_estimates(first, second, mean, prior_cov, *, kappa, sensor, params):
    """`(K, 3)` estimates of the pose of `first`'s frame in `second`'s, each from one of the
    `split_classes` interleaved classes of `first`'s bearings against all of `second`, and
    `(K,)` whether each had a valid candidate."""
    k = params.split_classes
    classes = jnp.arange(first.num_bearings) % k
    chunk = min(32, SPLIT_LATTICE.num_positions)

    def one(c):
        mine = RangeProfile(first.values, first.valid & (classes == c), first.bearing_min,
                            first.bearing_step)  # fmt: skip
        e = evaluate_lattice(mine, second, mean, prior_cov, RESULTS.successful, SPLIT_LATTICE,
                             theta_scaled=True, sensor=sensor, params=params, chunk=chunk)  # fmt: skip
        good = jnp.any(e.valid)
        _, m, c2 = _moments(e, params, kappa, good)
        m, _ = _refine(mine, second, m, c2, kappa=kappa, sensor=sensor, params=params,
                       chunk=chunk)  # fmt: skip
        return m, good

    return jax.vmap(one)(jnp.arange(k))


def _spread_of_mean(estimates, good):
    """`(3, 3)` covariance of the mean of the good estimates (θ differences wrapped), and their
    degrees of freedom `n - 1`."""
    w = good.astype(estimates.dtype)
    n = jnp.sum(w)
    centre = jnp.sum(w[:, None] * estimates, axis=0) / jnp.maximum(n, 1.0)
    d = estimates - centre
    d = d.at[:, 2].set(wrap_angle(d[:, 2])) * w[:, None]
    return d.T @ d / jnp.maximum(n * (n - 1), 1.0), n - 1


def split_covariance(current, previous, mean, cov, prior_cov, *, kappa, sensor, params):
    r"""The split-sample covariance of the estimate `(mean, cov)` (module docs, step 3).

    Returns `(covariance, inflation)`: $\rho\,\max(\bar s, 1)\,\Sigma_p + (1-\rho)\,\hat V$
    and $\mathrm{tr}(\Sigma_p^{-1}\,\cdot)/3$ of it; $\Sigma_p$ = `cov` where fewer than 3
    classes of either scan had a valid candidate."""
    forward, good_f = _class_estimates(current, previous, mean, prior_cov, kappa=kappa,
                                       sensor=sensor, params=params)  # fmt: skip
    # the previous scan's classes against the whole current scan: estimates of the inverse
    inverse, good_b = _class_estimates(previous, current, *_inverted(mean, prior_cov),
                                       kappa=kappa, sensor=sensor, params=params)  # fmt: skip
    backward = jax.vmap(se2_inverse)(inverse)
    backward = backward.at[:, 2].set(mean[2] + wrap_angle(backward[:, 2] - mean[2]))
    v_f, dof_f = _spread_of_mean(forward, good_f)
    v_b, dof_b = _spread_of_mean(backward, good_b)
    v = v_f + v_b  # the two scans' noise is independent
    dof = dof_f + dof_b
    # shrink the measured covariance, whitened by the likelihood's, toward its mean eigenvalue
    # (oracle approximating shrinkage, Chen et al. 2010; p = 3)
    m = jnp.linalg.solve(cov, v)
    tr = jnp.trace(m)
    tr2 = jnp.trace(m @ m)
    s_bar = tr / 3.0
    num = tr2 / 3.0 + tr**2
    den = (dof + 1.0 / 3.0) * (tr2 - tr**2 / 3.0)
    safe = den > 1e-12 * num  # den = 0: W is a multiple of the identity (or 0), ρ = 1
    rho = jnp.where(safe, jnp.clip(num / jnp.where(safe, den, 1.0), 0.0, 1.0), 1.0)
    out = rho * jnp.maximum(s_bar, 1.0) * cov + (1.0 - rho) * v
    usable = (dof_f >= 2) & (dof_b >= 2)
    inflation = rho * jnp.maximum(s_bar, 1.0) + (1.0 - rho) * s_bar
    return jnp.where(usable, out, cov), jnp.where(usable, inflation, 1.0)


@compiled
def scan_match(
    current: RangeProfile,
    previous: RangeProfile,
    prior_mean: Float[Array, "3"],
    prior_cov: Float[Array, "3 3"],
    *,
    sensor: AbstractSensorModel,
    lattice_shape: LatticeShape,
    params: MatchParameters | None = None,
    throw: bool = True,
) -> MatchSolution:
    r"""Match the current range profile against a previous one, with uncertainty.

    Places the planned lattice around the prior $(\mu, \Sigma)$, evaluates
    $\mathrm{Diff}(x, y, \theta) = \frac1N\sum_\phi \min(d, \tau)$ on every cell
    (paper A eqs. 7–8), turns it into the response (eq. 9) and returns its weighted mean
    and covariance (eq. 10), refined and calibrated as the module docs describe.

    Args:
        current: profile $D_t$ `(M,)`.
        previous: profile $D_{t-i}$ `(M,)`, same bearing grid.
        prior_mean: $\mu = X_t^{(t-i)}$ from odometry or a filter `(3,)`.
        prior_cov: its covariance $\Sigma$ `(3, 3)`, symmetric PSD.
        sensor: the sensor model (measurement ↔ range, variance); traced.
        lattice_shape: the planned lattice (`plan_lattice`): shape and placement rule.
        params: `MatchParameters` (default: the calibrated likelihood matcher;
            `MatchParameters.paper()` for paper A's literal one).
        throw: raise on a flagged result (use `False` under `vmap` studies and count
            `result`).

    Returns:
        `MatchSolution`. Flagged results carry the prior (sanitised) as mean and prior + floor
        as covariance — finite values and gradients: bad input (`invalid_prior`,
        `invalid_measurement`, `invalid_parameters`, `invalid_sensor`), too little data
        (`too_few_bearings`, `no_valid_candidate`), and the match's own checks
        (`lattice_edge`: the truth lies beyond the lattice — the response leans on its rim
        and the refined estimate lies beyond its outermost cells or the profiles disagree
        there; `poor_agreement`: the profiles do not agree at the estimate). `edge_mass`, `inlier_fraction` and
        `covariance_inflation` are reported for every match.

    Raises:
        ValueError: wrong shapes or dtypes, different bearing grids, `n_theta > M`, or a
            lattice over the memory budget.

    References:
        Paper A, §III-B–D, eqs. 6–10.
    """
    current, previous, mean, cov, params, sensor, chunk, code = prepare(
        current, previous, prior_mean, prior_cov, lattice_shape, params, sensor
    )
    if params.refinement_passes:
        check_lattice(params.refinement_shape, current.num_bearings, params,
                      jnp.dtype(mean.dtype).itemsize)  # fmt: skip
    if isinstance(params.search, CoarseToFine):
        e = evaluate_coarse_to_fine(current, previous, mean, cov, code, lattice_shape,
                                    sensor=sensor, params=params, chunk=chunk,
                                    search=params.search)  # fmt: skip
        code = e.code
    else:
        e = evaluate_lattice(current, previous, mean, cov, code, lattice_shape,
                             theta_scaled=False, sensor=sensor, params=params, chunk=chunk)  # fmt: skip
    code = first_failure(
        code, RESULTS.where(jnp.any(e.valid), RESULTS.successful, RESULTS.no_valid_candidate)
    )
    ok = code == RESULTS.successful
    fit = dict(sensor=sensor, params=params, chunk=chunk)
    weights, m, c = _moments(e, params, params.kappa, ok)
    m, c = _refine(current, previous, m, c, kappa=params.kappa, **fit)
    inflation = jnp.ones((), m.dtype)
    likelihood_cov = c
    if params.covariance == "split":
        c, inflation = split_covariance(current, previous, m, c, cov, kappa=params.kappa,
                                        sensor=sensor, params=params)  # fmt: skip
        inflation = jnp.where(ok, inflation, 1.0)
    base = finish_match(e.diff, e.sums, e.counts, e.valid, e.num_reference, e.lattice, mean,
                        cov, code, params, n_theta=lattice_shape.n_theta, throw=False,
                        cells_evaluated=e.cells_evaluated)  # fmt: skip
    inliers = jnp.where(ok, inlier_fraction(current, previous, m, sensor=sensor, params=params),
                        0.0)  # fmt: skip
    rim = jnp.where(ok, edge_mass(weights, lattice_shape.n_theta), 0.0)
    peak_on_rim = lattice_rim(weights.shape, lattice_shape.n_theta).reshape(-1)[
        jnp.argmax(weights.reshape(-1))]
    # the match's own checks: the response does not lean on the lattice's rim toward a truth
    # beyond it (with refinement: the refined estimate left the lattice, or the profiles
    # disagree there), the profiles agree
    on_rim = peak_on_rim & (rim > params.max_edge_mass)
    if params.refinement_passes:
        on_rim = on_rim & (outside_lattice(e.lattice, lattice_shape, m)
                           | (inliers < params.min_inlier_fraction))  # fmt: skip
    code = first_failure(
        code,
        RESULTS.where(on_rim, RESULTS.lattice_edge, RESULTS.successful),
        RESULTS.where(inliers < params.min_inlier_fraction, RESULTS.poor_agreement,
                      RESULTS.successful),
    )  # fmt: skip
    good = code == RESULTS.successful
    sol = eqx.tree_at(
        lambda r: (r.mean, r.covariance, r.likelihood_covariance, r.best_pose, r.response,
                   r.edge_mass, r.inlier_fraction, r.covariance_inflation, r.result),
        base,
        (jnp.where(good, m, mean),
         jnp.where(good, c * params.covariance_scale, cov + lattice_floor(e.lattice)),
         jnp.where(good, likelihood_cov, cov + lattice_floor(e.lattice)),
         base.best_pose, weights, rim, inliers, inflation, code),
    )  # fmt: skip
    if throw:
        sol = sol.result.error_if(sol, sol.result != RESULTS.successful)
    return sol


def match_response(
    evaluated: LatticeDiff, kappa: Float[Array, ""] | float | None = None, *, throw: bool = True
) -> MatchSolution:
    """The response of an evaluated lattice under κ = `kappa` (default: the evaluation's):
    one lattice pass, its raw moments (no refinement, no split covariance); every other
    setting is the evaluation's. `scan_match` with `covariance="response"` and no
    refinement passes equals `match_response(scan_match_diff(...))`.

    Raises:
        ValueError: `evaluated` is not a `LatticeDiff`, or `kappa` is not a real scalar
            (a float or an int, as `MatchParameters.kappa`) or, when concrete, not finite
            and > 0 (a traced one outside that domain flags the result
            `invalid_parameters`).
    """
    if not isinstance(evaluated, LatticeDiff):
        raise ValueError(f"match_response needs a LatticeDiff (scan_match_diff), got {evaluated!r}")
    if kappa is not None:
        dtype = jnp.result_type(kappa)
        real = any(jnp.issubdtype(dtype, t) for t in (jnp.floating, jnp.integer))
        if jnp.ndim(kappa) != 0 or not real:
            raise ValueError(f"kappa must be a real scalar, got shape {jnp.shape(kappa)} {dtype}")
        domain, inside, _ = TRACED_DOMAINS["kappa"]  # the same domain as MatchParameters'
        if not isinstance(kappa, jax.core.Tracer) and not bool(inside(jnp.asarray(kappa))):
            raise ValueError(f"kappa must be {domain}, got {kappa}")
        kappa = jnp.asarray(kappa)  # traced in the program: one compile serves every κ
    return _match_response(evaluated, kappa, throw=throw)


@compiled
def _match_response(evaluated: LatticeDiff, kappa, *, throw: bool) -> MatchSolution:
    params = evaluated.params
    if kappa is not None:
        kappa = jnp.asarray(kappa, params.kappa.dtype)
        params, ok = sanitize_parameters(eqx.tree_at(lambda p: p.kappa, params, kappa))
        code = RESULTS.where(ok, RESULTS.successful, RESULTS.invalid_parameters)
        evaluated = eqx.tree_at(lambda e: e.code, evaluated, first_failure(evaluated.code, code))
    e = evaluated
    return finish_match(e.diff, e.sums, e.counts, e.valid, e.num_reference, e.lattice,
                        e.prior_mean, e.prior_cov, e.code, params, n_theta=e.n_theta,
                        throw=throw, cells_evaluated=e.cells_evaluated)  # fmt: skip


@compiled
def scan_match_diff(
    current: RangeProfile,
    previous: RangeProfile,
    prior_mean: Float[Array, "3"],
    prior_cov: Float[Array, "3 3"],
    *,
    sensor: AbstractSensorModel,
    lattice_shape: LatticeShape,
    params: MatchParameters | None = None,
) -> LatticeDiff:
    """The κ-independent part of `scan_match`'s first lattice pass (same arguments): the Diff
    of every cell of the planned lattice, for `match_response`.

    Raises:
        ValueError: as `scan_match`; and `params` with refinement passes or the split
            covariance, whose lattices depend on κ (`match_response` of this Diff would not be
            `scan_match`'s result).
    """
    if params is not None and isinstance(params.search, CoarseToFine):
        raise ValueError("scan_match_diff evaluates every cell, for any κ: use search=Exhaustive() "
                         "(the coarse-to-fine region depends on κ)")  # fmt: skip
    if params is not None and (params.refinement_passes or params.covariance == "split"):
        raise ValueError("scan_match_diff evaluates one κ-free lattice, but the refinement "
                         "passes depend on κ (and so does the split covariance): use "
                         "refinement_passes=0 and covariance='response'")  # fmt: skip
    current, previous, mean, cov, params, sensor, chunk, code = prepare(
        current, previous, prior_mean, prior_cov, lattice_shape, params, sensor
    )
    return evaluate_lattice(current, previous, mean, cov, code, lattice_shape,
                            theta_scaled=False, sensor=sensor, params=params, chunk=chunk)  # fmt: skip
