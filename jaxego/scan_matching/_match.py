r"""`scan_match`: one range-profile scan match with uncertainty (paper A §III, SPEC §A2).

Convention: `prior_mean` and the result are the pose $X_t^{(t-i)} = (x, y, \theta)$ of the
*current* scan's frame in the *previous* scan's frame; bearings are in the robot frame,
counter-clockwise. The whole lattice is evaluated in one jit-compiled pass: for each (x, y)
candidate the predicted view of the previous profile is built once (O(M)) and compared with
the current profile under every θ shift (O(n_θ M)); positions are processed in chunks with
`lax.map` so that memory stays bounded.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .._compiled import compiled
from .._numerics import is_psd3, materialize, materialize_differentiable
from .._results import RESULTS
from ..sensors import AbstractSensorModel, RangeProfile
from ._lattice import Lattice, LatticeShape, lattice_phase_offsets, lattice_positions
from ._parameters import TRACED_DOMAINS, MatchParameters, sanitize_parameters
from ._predicted_view import predicted_view
from ._response import (
    chi2_threshold,
    lattice_floor,
    response_moments,
    response_weights,
    shifted_differences,
)


class MatchResult(eqx.Module):
    r"""Result of a scan match.

    Attributes:
        mean: `(3,)` response-weighted pose $p_{t,t-i}$ of the current frame in the previous
            frame (θ not wrapped: it is the prior's θ plus a lattice offset).
        covariance: `(3, 3)` its covariance $\Sigma_p$ (moments + quantisation floor).
        best_pose: `(3,)` the lattice pose with the smallest Diff.
        diff: `(n_u, n_v, n_theta)` Diff per candidate (τ, the largest possible value, where a
            candidate is invalid).
        response: `(n_u, n_v, n_theta)` normalised response weights (sum 1).
        num_common_bearings: `(n_u, n_v, n_theta)` bearings compared per candidate.
        candidate_valid: `(n_u, n_v, n_theta)` bool, enough common bearings.
        num_valid_bearings: common bearings at the best candidate.
        lattice: the traced `Lattice` (positions, θ offsets, axes, steps).
        result: `RESULTS.successful`, or why the match fell back to the prior.
    """

    mean: Float[Array, "3"]
    covariance: Float[Array, "3 3"]
    best_pose: Float[Array, "3"]
    diff: Float[Array, "n_u n_v num_thetas"]
    response: Float[Array, "n_u n_v num_thetas"]
    num_common_bearings: Int[Array, "n_u n_v num_thetas"]
    candidate_valid: Bool[Array, "n_u n_v num_thetas"]
    num_valid_bearings: Int[Array, ""]
    lattice: Lattice
    result: RESULTS


class LatticeDiff(eqx.Module):
    r"""Everything of one lattice pass that does not depend on κ (`scan_match_diff`).

    The response $\exp(-\kappa_{eff}\mathrm{Diff})$ is the only place κ enters a match
    without refinement passes, so the lattice is evaluated once and `match_response` turns it
    into a `MatchResult` for any κ (a calibration sweep over κ costs one lattice evaluation).
    Every other setting (the χ² level that clipped the sums, the minimum bearings, the κ rule)
    is the evaluation's, kept in `params`.

    Attributes:
        diff: `(n_u, n_v, num_thetas)` mean clipped difference per candidate.
        sums: `(n_u, n_v, num_thetas)` clipped-difference sums.
        counts: `(n_u, n_v, num_thetas)` common bearings.
        valid: `(n_u, n_v, num_thetas)` enough common bearings.
        num_reference: valid bearings of the current profile.
        lattice: the traced `Lattice`.
        prior_mean, prior_cov: the sanitised prior (the fallback of a flagged match).
        code: the input checks' result code.
        params: the `MatchParameters` of the evaluation (cast to its dtype).
    """

    diff: Float[Array, "n_u n_v num_thetas"]
    sums: Float[Array, "n_u n_v num_thetas"]
    counts: Int[Array, "n_u n_v num_thetas"]
    valid: Bool[Array, "n_u n_v num_thetas"]
    num_reference: Int[Array, ""]
    lattice: Lattice
    prior_mean: Float[Array, "3"]
    prior_cov: Float[Array, "3 3"]
    code: RESULTS
    params: MatchParameters


# ---------------------------------------------------------------------------------------------
# boundary checks (static) and input hygiene (traced, flagged)


def check_profiles(current: RangeProfile, previous: RangeProfile, *, batched: bool) -> None:
    """Static checks: one current profile, previous profile(s) on the same bearing grid."""
    if not isinstance(current, RangeProfile) or not isinstance(previous, RangeProfile):
        raise ValueError("current and previous must be RangeProfile instances")
    if current.values.ndim != 1:
        raise ValueError(
            f"current profile must have shape (num_bearings,), got {current.values.shape}; "
            "batch with jax.vmap"
        )
    want = 2 if batched else 1
    if previous.values.ndim != want:
        shape = "(num_previous, num_bearings)" if batched else "(num_bearings,)"
        raise ValueError(f"previous profile must have shape {shape}, got {previous.values.shape}")
    if not current.same_grid(previous):
        raise ValueError(
            "current and previous range profiles have different bearing grids: "
            f"(M={current.num_bearings}, φ_min={current.bearing_min}, Δφ={current.bearing_step}) "
            f"vs (M={previous.num_bearings}, φ_min={previous.bearing_min}, "
            f"Δφ={previous.bearing_step})"
        )


def check_prior(prior_mean, prior_cov) -> tuple[Float[Array, "3"], Float[Array, "3 3"]]:
    """Static shape/dtype checks of the prior; returns them as float arrays."""
    prior_mean, prior_cov = jnp.asarray(prior_mean), jnp.asarray(prior_cov)
    if prior_mean.shape != (3,):
        raise ValueError(f"prior_mean must have shape (3,), got {prior_mean.shape}")
    if prior_cov.shape != (3, 3):
        raise ValueError(f"prior_cov must have shape (3, 3), got {prior_cov.shape}")
    for name, x in (("prior_mean", prior_mean), ("prior_cov", prior_cov)):
        if not jnp.issubdtype(x.dtype, jnp.floating):
            raise ValueError(f"{name} must be floating point, got {x.dtype}")
    return prior_mean, prior_cov


def check_lattice(
    shape: LatticeShape, num_bearings: int, params: MatchParameters, itemsize: int, num_scans=1
) -> int:
    """Static checks of the lattice against the grid and the memory budget; returns the
    number of positions per `lax.map` chunk.
    """
    if not isinstance(shape, LatticeShape):
        raise ValueError(f"lattice_shape must be a LatticeShape (see plan_lattice), got {shape!r}")
    if shape.n_theta > num_bearings:
        raise ValueError(
            f"n_theta={shape.n_theta} exceeds the {num_bearings} bearings of the profiles"
        )
    # outputs: diff, response (float), counts (int32), mask, per scan during the reduction
    out_bytes = shape.num_cells * (2 * itemsize + 5) * num_scans
    per_position = shape.num_thetas * num_bearings * itemsize * 8 + num_bearings * itemsize * 40
    budget = params.memory_budget_bytes
    if out_bytes + per_position > budget:
        raise ValueError(
            f"a {shape.n_u}×{shape.n_v}×{shape.n_theta} lattice over {num_bearings} bearings needs "
            f"≥ {(out_bytes + per_position) / 2**20:.1f} MiB, over memory_budget_bytes="
            f"{budget / 2**20:.1f} MiB"
        )
    if params.chunk_size is not None:
        return min(params.chunk_size, shape.num_positions)
    # within the budget, at most 32 positions per step: larger chunks leave the CPU caches
    # (measured, paired runs, M = 360, 15 × 15 × 31: one match the same at 32 and 64, 1.3×
    # slower at 128; vmapped over 6 previous scans 1.08× faster at 32 than 64, 1.75× than 128)
    fit = (budget - out_bytes) // (per_position * num_scans)
    return max(1, min(shape.num_positions, 32, fit))


def sanitize_profile(
    profile: RangeProfile, min_bearings: int, active: Bool[Array, "*batch"] | None = None
) -> tuple[RangeProfile, RESULTS]:
    """Mask readings that are not finite or not positive; flag them and too-sparse profiles
    (among the `active` ones of a stack).
    """
    v = profile.values
    good = jnp.isfinite(v) & (v > 0)
    bad = profile.valid & ~good
    valid = profile.valid & good
    values = jnp.where(valid, v, 1.0)
    count = jnp.sum(valid, axis=-1)
    if active is None:
        active = jnp.ones(count.shape, dtype=bool)
    result = RESULTS.where(
        jnp.any(bad & active[..., None]), RESULTS.invalid_measurement, RESULTS.successful
    )
    few = jnp.any((count < min_bearings) & active)
    result = RESULTS.where((result == RESULTS.successful) & few, RESULTS.too_few_bearings, result)
    clean = RangeProfile(values, valid, profile.bearing_min, profile.bearing_step)
    return clean, result


def sanitize_prior(
    prior_mean: Float[Array, "3"],
    prior_cov: Float[Array, "3 3"],
    *,
    spacing: Float[Array, ""],
    bearing_step: float,
) -> tuple[Float[Array, "3"], Float[Array, "3 3"], RESULTS]:
    """Replace a non-finite / non-PSD prior by a harmless stand-in and flag it."""
    finite = jnp.all(jnp.isfinite(prior_mean)) & jnp.all(jnp.isfinite(prior_cov))
    safe_cov = jnp.where(jnp.isfinite(prior_cov), prior_cov, 0.0)
    ok = finite & is_psd3(safe_cov)
    dtype = prior_cov.dtype
    stand_in = jnp.diag(jnp.stack([spacing**2, spacing**2, jnp.asarray(bearing_step**2, dtype)]))
    mean = jnp.where(ok, prior_mean, jnp.where(jnp.isfinite(prior_mean), prior_mean, 0.0))
    cov = jnp.where(ok, 0.5 * (safe_cov + safe_cov.T), stand_in)
    return mean, cov, RESULTS.where(ok, RESULTS.successful, RESULTS.invalid_prior)


def _first_failure(*codes: RESULTS) -> RESULTS:
    out = codes[0]
    for c in codes[1:]:
        out = RESULTS.where(out == RESULTS.successful, c, out)
    return out


# ---------------------------------------------------------------------------------------------
# the kernel


def diff_sums(
    current: RangeProfile,
    previous: RangeProfile,
    positions: Float[Array, "num_positions 2"],
    theta_centre: Float[Array, ""],
    *,
    n_theta: int,
    sensor: AbstractSensorModel,
    params: MatchParameters,
    chunk_size: int,
    cell_covariance: Float[Array, "3 3"] | None = None,
    phase_offsets: Float[Array, " phases"] | None = None,
) -> tuple[Float[Array, "num_positions num_thetas"], Int[Array, "num_positions num_thetas"]]:
    """Clipped-difference sums and common-bearing counts over a lattice (one previous RP).

    `positions`, `theta_centre` and `cell_covariance` are in the previous profile's frame.
    `phase_offsets` (rad, default one phase at 0): one predicted view per phase, each
    shifted by `n_theta` whole bins; the outputs interleave them as `(shift, phase)`.
    """
    if phase_offsets is None:
        phase_offsets = jnp.zeros((1,), theta_centre.dtype)
    tau = chi2_threshold(params.chi2_level)
    cur_var = sensor.measurement_variance(current.values)

    def one_view(pos, theta):
        view = predicted_view(
            previous,
            pos,
            theta,
            sensor=sensor,
            max_gap=params.max_gap,
            gap_ratio=params.gap_ratio,
            cell_covariance=cell_covariance,
            max_hole_bins=params.max_hole_bins,
        )
        values, variance, valid = view.values, view.variance, view.valid
        if n_theta > 1:
            values, variance = materialize_differentiable((values, variance))
            valid = materialize(valid)
        return shifted_differences(
            current.values,
            cur_var,
            current.valid,
            values,
            variance,
            valid,
            n_theta=n_theta,
            circular=current.is_full_circle,
            tau=tau,
            softness=params.clip_softness,
        )

    def one_position(pos):
        # the phases' views as one batch (vmap), not one set of kernels each: a refinement
        # pass (1 shift, 5 phases) ran ~1.4× slower per match as a Python loop
        sums, counts = jax.vmap(lambda ph: one_view(pos, theta_centre + ph))(phase_offsets)
        return sums.T.reshape(-1), counts.T.reshape(-1)

    return jax.lax.map(one_position, positions, batch_size=chunk_size)


def clipped_chi2_mean(tau: Float[Array, ""]) -> Float[Array, ""]:
    r"""$\bar e = E[\min(\chi^2_1, \tau)] = F_3(\tau) + \tau(1 - F_1(\tau))$ (uses
    $x f_1(x) = f_3(x)$), the expected clipped difference of a correctly predicted bearing.
    """
    half = 0.5 * tau
    f1 = jax.scipy.special.erf(jnp.sqrt(half))
    f3 = f1 - jnp.sqrt(2.0 * tau / jnp.pi) * jnp.exp(-half)
    return f3 + tau * (1.0 - f1)


def response_energy(
    diff: Float[Array, "..."],
    sums: Float[Array, "..."],
    counts: Int[Array, "..."],
    num_reference: Int[Array, ""],
    params: MatchParameters,
) -> Float[Array, "..."]:
    r"""$-\log r$ of every cell.

    - `"paper"`: $\kappa\,\mathrm{Diff}$ (eq. 9).
    - `"likelihood"`: $\frac\kappa2\left[\sum_\phi \min(d, \tau) + (N_{ref} - N)\bar e\right]$,
      the negative log-likelihood of independent clipped $\chi^2(1)$ differences, where a
      bearing the candidate cannot compare ($N_{ref}$ = valid current bearings, $N$ those
      compared) costs the expected clipped difference $\bar e$ — so a candidate is not
      rewarded for losing bearings (with the mean Diff it is).
    """
    if params.kappa_rule == "likelihood":
        tau = chi2_threshold(params.chi2_level)
        missing = (num_reference - counts).astype(sums.dtype)
        return 0.5 * params.kappa * (sums + missing * clipped_chi2_mean(tau))
    return params.kappa * diff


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
    moments: bool = True,
    throw: bool,
) -> MatchResult:
    """Response, moments, best cell, flags and fallbacks (shared with the baselines)."""
    tau = chi2_threshold(params.chi2_level)
    any_valid = jnp.any(valid)
    code = _first_failure(
        code, RESULTS.where(any_valid, RESULTS.successful, RESULTS.no_valid_candidate)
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
    sol = MatchResult(
        mean=jnp.where(ok, mean, prior_mean),
        covariance=jnp.where(ok, cov, fallback_cov),
        best_pose=jnp.where(ok, best_pose, prior_mean),
        diff=diff,
        response=weights,
        num_common_bearings=counts,
        candidate_valid=valid,
        num_valid_bearings=jnp.where(ok, num_best, 0),
        lattice=lattice,
        result=code,
    )
    if throw:
        sol = code.error_if(sol, code != RESULTS.successful)
    return sol


def prepare(
    current: RangeProfile,
    previous: RangeProfile,
    prior_mean,
    prior_cov,
    lattice_shape: LatticeShape,
    params: MatchParameters | None,
    *,
    num_scans: int | None = None,
    previous_mask: Bool[Array, "num_previous"] | None = None,
):
    """Boundary checks + hygiene shared by `scan_match` (`num_scans=None`: one previous
    profile `(M,)`) and the baselines (`num_scans=K`: a stack `(K, M)`).
    """
    check_profiles(current, previous, batched=num_scans is not None)
    num_scans = 1 if num_scans is None else num_scans
    prior_mean, prior_cov = check_prior(prior_mean, prior_cov)
    dtype = jnp.result_type(current.values.dtype, prior_mean.dtype)
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"range profiles must be floating point, got {dtype}")
    params = (MatchParameters() if params is None else params).astype(dtype)
    params, params_ok = sanitize_parameters(params)  # traced values outside their domain
    code_params = RESULTS.where(params_ok, RESULTS.successful, RESULTS.invalid_parameters)
    chunk = check_lattice(
        lattice_shape, current.num_bearings, params, jnp.dtype(dtype).itemsize, num_scans
    )
    cast = lambda p: RangeProfile(p.values.astype(dtype), p.valid, p.bearing_min, p.bearing_step)
    current, code_c = sanitize_profile(cast(current), params.min_common_bearings)
    previous, code_p = sanitize_profile(cast(previous), params.min_common_bearings, previous_mask)
    mean, cov, code_prior = sanitize_prior(
        prior_mean.astype(dtype),
        prior_cov.astype(dtype),
        spacing=params.spacing,
        bearing_step=current.bearing_step,
    )
    code = _first_failure(code_params, code_prior, code_c, code_p)
    return current, previous, mean, cov, params, chunk, code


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
) -> MatchResult:
    r"""Match the current range profile against a previous one, with uncertainty.

    Builds the candidate lattice around the prior $(\mu, \Sigma)$ (`lattice_shape` static,
    from `plan_lattice`; positions traced), evaluates
    $\mathrm{Diff}(x, y, \theta) = \frac1N\sum_\phi \min(d, \tau)$ on every cell
    (paper A eqs. 7–8), turns it into the response $\exp(-\kappa_{eff}\mathrm{Diff})$ (eq. 9)
    and returns its weighted mean and covariance (eq. 10) plus the quantisation floor.

    Args:
        current: profile $D_t$ `(M,)`.
        previous: profile $D_{t-i}$ `(M,)`, same bearing grid.
        prior_mean: $\mu = X_t^{(t-i)}$ from odometry or a filter `(3,)`.
        prior_cov: its covariance $\Sigma$ `(3, 3)`, symmetric PSD.
        sensor: the sensor model (measurement ↔ range, variance); traced.
        lattice_shape: static lattice shape.
        params: `MatchParameters` (κ, χ² level, clip softness, spacing, n_sigma, max_gap
            traced; rules, minimum bearings and chunking static).
        throw: raise on a flagged result (use `False` under `vmap` studies and count
            `result`).

    Returns:
        `MatchResult`. Flagged results (`too_few_bearings`, `no_valid_candidate`,
        `invalid_prior`, `invalid_measurement`, `invalid_parameters`) carry the prior
        (sanitised) as mean and prior + floor as covariance: finite values and gradients.

    Raises:
        ValueError: wrong shapes or dtypes, different bearing grids, `n_theta > M`, or a
            lattice over the memory budget.

    References:
        Paper A, §III-B–D, eqs. 6–10.
    """
    current, previous, mean, cov, params, chunk, code = prepare(
        current, previous, prior_mean, prior_cov, lattice_shape, params
    )
    one = dict(sensor=sensor, params=params, chunk=chunk, throw=False)
    sol = _one_pass(current, previous, mean, cov, code, lattice_shape, theta_scaled=False, **one)
    if params.refinement_passes:
        first_code = sol.result
        refine = params.refinement_shape
        check_lattice(refine, current.num_bearings, params, jnp.dtype(mean.dtype).itemsize, 1)

        def refine_pass(sol):
            ok = sol.result == RESULTS.successful
            nxt = _one_pass(current, previous, sol.mean, sol.covariance, sol.result, refine,
                            theta_scaled=True, **one)  # fmt: skip
            good = ok & (nxt.result == RESULTS.successful)
            pick = lambda a, b: jnp.where(good, a, b)  # noqa: E731
            return eqx.tree_at(
                lambda r: (r.mean, r.covariance, r.best_pose, r.num_valid_bearings),
                nxt,
                (pick(nxt.mean, sol.mean), pick(nxt.covariance, sol.covariance),
                 pick(nxt.best_pose, sol.best_pose),
                 pick(nxt.num_valid_bearings, sol.num_valid_bearings)),
            )  # fmt: skip

        # all passes are one traced loop body, so more passes cost run time but no compile
        # time; the carry has the refinement lattice's shape from the start (its per-cell
        # arrays are placeholders until the first pass). One pass less to compile than a
        # separate first pass, and 1.02–1.04× faster a laser step (paired runs)
        shapes = jax.eval_shape(refine_pass, sol)
        carry = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
        carry = eqx.tree_at(
            lambda r: (r.mean, r.covariance, r.best_pose, r.num_valid_bearings, r.result),
            carry,
            (sol.mean, sol.covariance, sol.best_pose, sol.num_valid_bearings, sol.result),
        )
        sol = jax.lax.fori_loop(0, params.refinement_passes, lambda _, r: refine_pass(r), carry)
        # a failed refinement keeps the previous pass's estimate; the code is the paper pass's
        sol = eqx.tree_at(lambda r: r.result, sol, first_code)
    if throw:
        sol = sol.result.error_if(sol, sol.result != RESULTS.successful)
    return sol


def match_response(
    evaluated: LatticeDiff, kappa: Float[Array, ""] | float | None = None, *, throw: bool = True
) -> MatchResult:
    """The match of an evaluated lattice under κ = `kappa` (default: the evaluation's); every
    other setting is the evaluation's. `scan_match` without refinement passes equals
    `match_response(scan_match_diff(...))`.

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
def _match_response(evaluated: LatticeDiff, kappa, *, throw: bool) -> MatchResult:
    params = evaluated.params
    if kappa is not None:
        kappa = jnp.asarray(kappa, params.kappa.dtype)
        params, ok = sanitize_parameters(eqx.tree_at(lambda p: p.kappa, params, kappa))
        code = RESULTS.where(ok, RESULTS.successful, RESULTS.invalid_parameters)
        evaluated = eqx.tree_at(lambda e: e.code, evaluated, _first_failure(evaluated.code, code))
    return _finish(evaluated, params, throw=throw)


def _finish(e: LatticeDiff, params: MatchParameters, *, throw: bool) -> MatchResult:
    return finish_match(e.diff, e.sums, e.counts, e.valid, e.num_reference, e.lattice,
                        e.prior_mean, e.prior_cov, e.code, params, throw=throw)  # fmt: skip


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
    """The κ-independent part of `scan_match` (same arguments): the Diff lattice, for
    `match_response`. The matcher's refinement passes re-centre the lattice on a
    κ-dependent estimate, so `params.refinement_passes` must be 0.

    Raises:
        ValueError: as `scan_match`, or `params.refinement_passes > 0`.
    """
    current, previous, mean, cov, params, chunk, code = prepare(
        current, previous, prior_mean, prior_cov, lattice_shape, params
    )
    if params.refinement_passes:
        raise ValueError(
            "scan_match_diff: refinement passes depend on κ; use scan_match "
            f"(params.refinement_passes={params.refinement_passes})"
        )
    return _evaluate(current, previous, mean, cov, code, lattice_shape, theta_scaled=False,
                     sensor=sensor, params=params, chunk=chunk)  # fmt: skip


def _evaluate(current, previous, mean, cov, code, lattice_shape, *, theta_scaled, sensor,
              params, chunk) -> LatticeDiff:  # fmt: skip
    lattice = lattice_positions(
        mean,
        cov,
        lattice_shape,
        bearing_step=current.bearing_step,
        spacing=params.spacing,
        n_sigma=params.n_sigma,
        rule=params.lattice_rule,
        theta_scaled=theta_scaled,
    )
    sums, counts = diff_sums(
        current,
        previous,
        lattice.positions.reshape(-1, 2),
        lattice.theta_centre,
        n_theta=lattice_shape.n_theta,
        sensor=sensor,
        params=params,
        chunk_size=chunk,
        cell_covariance=lattice_floor(lattice) if params.cell_variance else None,
        phase_offsets=lattice_phase_offsets(lattice, lattice_shape),
    )
    shape = tuple(lattice_shape)
    diff = (sums / jnp.maximum(counts, 1).astype(sums.dtype)).reshape(shape)
    sums, counts = sums.reshape(shape), counts.reshape(shape)
    valid = counts >= params.min_common_bearings
    num_reference = jnp.sum(current.valid, dtype=jnp.int32)
    return LatticeDiff(diff, sums, counts, valid, num_reference, lattice, mean, cov, code,
                       params)


def _one_pass(current, previous, mean, cov, code, lattice_shape, *, theta_scaled, sensor,
              params, chunk, throw) -> MatchResult:  # fmt: skip
    e = _evaluate(current, previous, mean, cov, code, lattice_shape, theta_scaled=theta_scaled,
                  sensor=sensor, params=params, chunk=chunk)  # fmt: skip
    return _finish(e, params, throw=throw)
