"""`register`: rigid registration of corresponding 3D points, paper B §III–IV and beyond."""

import math

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._compiled import compiled
from .._results import RESULTS
from ..geometry import matrix_to_quaternion
from ._closed_form import solve_closed_form
from ._moments import register_euclidean_moments
from ._objectives import (
    AbstractRegistrationObjective,
    get_objective,
)
from ._problem import (
    FALLBACK_VARIANCE,
    RegistrationProblem,
    estimate_covariance,
    make_problem,
    objective_cost,
    rms_residual,
)
from ._solution import RegistrationSolution, translation_first
from ._solvers import AbstractRegistrationSolver, ClosedForm, get_solver


def default_tolerances(dtype) -> tuple[float, float]:
    """(rtol, atol) for the iterative solvers: 1e-10 in float64, 1e-4 in float32.

    In float32 the cost of a 3D ML problem is only known to ~1e-5 relative (millimetre
    innovations of points metres away), so a 1e-5 cost tolerance can cycle on rounding noise.
    """
    return (1e-10, 1e-10) if jnp.dtype(dtype) == jnp.float64 else (1e-4, 1e-4)


@compiled
def register(
    src: Float[Array, "n 3"],
    dst: Float[Array, "n 3"],
    src_cov: Float[Array, "n 3 3"] | None = None,
    dst_cov: Float[Array, "n 3 3"] | None = None,
    *,
    objective: "str | AbstractRegistrationObjective" = "euclidean",
    solver: "str | AbstractRegistrationSolver | None" = None,
    mask: Bool[Array, "n"] | None = None,
    max_steps: int = 50,
    rtol: float | None = None,
    atol: float | None = None,
    throw: bool = True,
) -> RegistrationSolution:
    r"""Estimate $R, T$ with `dst ≈ R @ src + T` (paper B: $M_t = R M_{t-1} + T$).

    Minimises $E(R, T) = \sum_i v_i^T S_i^{-1} v_i$, $v_i = M_t^i - R M_{t-1}^i - T$, for one of
    paper B's objectives (eqs. 2, 7, 9): `"euclidean"` ($S_i = I$), `"ml"`
    ($S_i = R\Sigma_{t-1,i}R^T + \Sigma_{t,i}$) or `"mahalanobis"` (see `Mahalanobis`).

    Solvers (`solver`, static; `registration._solvers`):
        - `ClosedForm()` (`"closed_form"`): Horn's quaternion method; Euclidean only.
        - `PaperGaussNewton()` (`"paper"`): paper B's centroid + linearised-quaternion
          Gauss–Newton (Table 1), started from the closed form.
        - `Joint(least_squares_solver=None)` (`"joint"`): exact joint minimisation over
          $(R, T)$ with optimistix (Gauss–Newton by default).
        - `Newton()` (`"newton"`, ML and float64 only, beyond the paper): the same optimum by
          optimistix's Newton root find on the closed-form gradient and Hessian.
        - `None` (default): `ClosedForm()` for Euclidean, `Joint()` otherwise.

    Works under `jit` and `vmap` (one problem; batch with `vmap`); padded point sets take a
    `mask`, so one compiled kernel serves any number of valid points. Gradients with respect to
    points and covariances are implicit-function derivatives of the optimum.

    Args:
        src: `(n, 3)` points $M_{t-1}$ (n ≥ 3, static).
        dst: `(n, 3)` corresponding points $M_t$.
        src_cov, dst_cov: `(n, 3, 3)` point covariances (required for `"ml"`/`"mahalanobis"`;
            with `"euclidean"` they make the returned covariance a sandwich estimate).
        objective: name or `AbstractRegistrationObjective` instance (static).
        solver: an `AbstractRegistrationSolver`, its name, or `None` (see above; static).
        mask: `(n,)` bool, points that take part (default all).
        max_steps: iteration cap of the iterative solvers (static).
        rtol, atol: convergence tolerances (defaults from the dtype).
        throw: raise (via `eqx.error_if`) if the result is not successful; use `False` in
            batches and count `solution.result` instead.

    Returns:
        A `RegistrationSolution`. Its covariance is the first-order covariance *of the chosen
        estimator* (sandwich form; for `"paper"` that of the centroid estimator), so that it is
        consistent also for the misspecified Euclidean and Mahalanobis weights. Flagged results (too few / collinear points, NaN inputs,
        non-SPD covariances, iteration cap) carry finite fallbacks: the identity motion and a
        covariance of `FALLBACK_VARIANCE·I` when the problem could not be solved.

    Raises:
        ValueError: bad shapes/dtypes, unknown objective or solver, a covariance-weighted
            objective without covariances, a solver that does not solve the objective (the
            closed form a non-Euclidean one, Newton a non-ML one or float32 points),
            `max_steps` not a positive int, a negative or non-finite `rtol`/`atol`.

    References:
        Paper B, §III (objectives) and §IV, Table 1 (solver).
    """
    obj = get_objective(objective)
    if not (isinstance(max_steps, int) and not isinstance(max_steps, bool) and max_steps >= 1):
        raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
    for name, tol in (("rtol", rtol), ("atol", atol)):
        if tol is not None and not (isinstance(tol, (int, float)) and math.isfinite(tol)
                                    and tol >= 0):  # fmt: skip
            raise ValueError(f"{name} must be a finite non-negative number, got {tol!r}")
    method = get_solver(solver, obj)
    if obj.needs_covariances and (src_cov is None or dst_cov is None):
        raise ValueError(f"objective {obj.name!r} needs src_cov and dst_cov")
    if (src_cov is None) != (dst_cov is None):
        raise ValueError("give both src_cov and dst_cov, or neither")
    method.check(obj, jnp.asarray(src).dtype)
    if isinstance(method, ClosedForm) and src_cov is None:  # all it needs: the points' moments
        return register_euclidean_moments(src, dst, mask, throw=throw)
    problem, result = make_problem(src, dst, src_cov, dst_cov, mask)
    d_rtol, d_atol = default_tolerances(problem.src.dtype)
    rtol = d_rtol if rtol is None else rtol
    atol = d_atol if atol is None else atol
    aux = obj.precompute(problem.src_cov, problem.dst_cov)

    rotation, translation, _ = solve_closed_form(problem)
    rotation, translation, num_steps, solve_result, covariance = method.solve(
        obj, problem, aux, rotation, translation, max_steps=max_steps, rtol=rtol, atol=atol
    )
    result = RESULTS.where(result == RESULTS.successful, solve_result, result)
    return finalize(obj, problem, aux, rotation, translation, num_steps, result,
                    covariance=covariance, throw=throw)  # fmt: skip


def finalize(
    objective: AbstractRegistrationObjective,
    problem: RegistrationProblem,
    aux,
    rotation,
    translation,
    num_steps,
    result: RESULTS,
    *,
    covariance=None,
    cost=None,
    throw: bool,
) -> RegistrationSolution:
    """Assemble a solution; replace unsolvable results by finite fallbacks; maybe throw."""
    dtype = problem.src.dtype
    if covariance is None:
        covariance = estimate_covariance(objective, problem, aux, rotation, translation)
    covariance = translation_first(covariance)
    if cost is None:
        cost = objective_cost(objective, problem, aux, rotation, translation)
    residual = rms_residual(problem, rotation, translation)
    # an iteration cap (linear or nonlinear: optimistix reports the latter) keeps the last
    # iterate — a usable estimate, flagged — every other failure falls back to the identity
    capped = (result == RESULTS.max_steps_reached) | (result == RESULTS.nonlinear_max_steps_reached)
    unsolved = (result != RESULTS.successful) & ~capped
    eye3 = jnp.eye(3, dtype=dtype)
    rotation = jnp.where(unsolved, eye3, rotation)
    translation = jnp.where(unsolved, 0.0, translation)
    covariance = jnp.where(unsolved, FALLBACK_VARIANCE * jnp.eye(6, dtype=dtype), covariance)
    cost = jnp.where(unsolved, 0.0, cost)
    residual = jnp.where(unsolved, 0.0, residual)
    sol = RegistrationSolution(
        rotation=rotation,
        quaternion=matrix_to_quaternion(rotation),
        translation=translation,
        covariance=covariance,
        cost=cost,
        residual=residual,
        num_steps=jnp.asarray(num_steps, dtype=jnp.int32),
        result=result,
    )
    if throw:
        sol = result.error_if(sol, result != RESULTS.successful)
    return sol
