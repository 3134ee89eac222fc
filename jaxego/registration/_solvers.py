r"""The registration solvers: how `register` finds the optimum of an objective.

Each solver is a Module holding only its own settings; `register(..., solver=…)` takes an
instance (or its name, a convenience that maps one-to-one onto the defaults below).

| solver | name | objectives | what it is |
|---|---|---|---|
| `ClosedForm()` | `"closed_form"` | Euclidean | Horn's quaternion method |
| `PaperGaussNewton()` | `"paper"` | all | paper B's centroids + linearised-quaternion Gauss–Newton (Table 1), from the closed form |
| `Joint(least_squares_solver)` | `"joint"` | all | the exact joint optimum over $(R, T)$ by an optimistix least-squares solve, from the closed form |
| `Newton()` | `"newton"` | ML, float64 | the same optimum by optimistix's Newton root find on the closed-form gradient and Hessian |

`solver=None` (the default) is `ClosedForm()` for the Euclidean objective and `Joint()`
otherwise.
"""

import equinox as eqx
import jax.numpy as jnp
import optimistix as optx

from .._results import RESULTS
from ._joint import solve_joint
from ._objectives import AbstractRegistrationObjective, Euclidean, MaximumLikelihood
from ._paper_gn import solve_paper
from ._problem import RegistrationProblem, centred_estimate_covariance


class AbstractRegistrationSolver(eqx.Module):
    """A way of solving `register`'s problem.

    `solve(objective, problem, aux, rotation, translation, *, max_steps, rtol, atol)` starts
    from Horn's closed-form `(rotation, translation)` and returns `(rotation, translation,
    num_steps, result, covariance)`; `covariance` is `None` where the covariance is that of
    the optimum (`registration._problem.estimate_covariance`), or the estimator's own.
    """

    name: eqx.AbstractClassVar[str]

    def check(self, objective: AbstractRegistrationObjective, dtype) -> None:
        """Raise `ValueError` where this solver cannot solve `objective` in `dtype`."""

    def solve(self, objective, problem: RegistrationProblem, aux, rotation, translation, *,
              max_steps: int, rtol: float, atol: float):  # fmt: skip
        raise NotImplementedError


class ClosedForm(AbstractRegistrationSolver):
    """Horn's quaternion method: the Euclidean objective's optimum in closed form (paper B
    eq. 3)."""

    name = "closed_form"

    def check(self, objective, dtype) -> None:
        if not isinstance(objective, Euclidean):
            raise ValueError(
                f"solver='closed_form' solves only the euclidean objective, got "
                f"{objective.name!r}; use solver='paper' or 'joint'"
            )

    def solve(self, objective, problem, aux, rotation, translation, *, max_steps, rtol, atol):
        # the start is the closed form already
        return rotation, translation, jnp.array(0), RESULTS.successful, None


class PaperGaussNewton(AbstractRegistrationSolver):
    """Paper B's solver (Table 1): centroid subtraction, then Gauss–Newton on the linearised
    quaternion (eqs. 10–15), started from the closed form. Its covariance is that of the
    centroid estimator (`registration._problem.centred_estimate_covariance`)."""

    name = "paper"

    def solve(self, objective, problem, aux, rotation, translation, *, max_steps, rtol, atol):
        rotation, translation, num_steps, result = solve_paper(
            objective, problem, aux, max_steps=max_steps, rtol=rtol, atol=atol
        )
        covariance = centred_estimate_covariance(objective, problem, aux, rotation)
        return rotation, translation, num_steps, result, covariance


class Joint(AbstractRegistrationSolver):
    """The exact joint optimum over $(R, T)$: an optimistix least-squares solve of the
    whitened residuals in the rotation's tangent and a scaled translation, started from the
    closed form (`registration._joint`).

    Attributes:
        least_squares_solver: the optimistix solver (default `optx.GaussNewton(rtol, atol)`
            with `register`'s tolerances, its step through the 6×6 normal equations in float64
            and QR in float32; pass `optx.LevenbergMarquardt(...)` for far starts).
    """

    name = "joint"
    least_squares_solver: optx.AbstractLeastSquaresSolver | None = None

    def __check_init__(self):
        if self.least_squares_solver is not None and not isinstance(
            self.least_squares_solver, optx.AbstractLeastSquaresSolver
        ):
            raise ValueError(f"least_squares_solver must be an optimistix least-squares solver, "
                             f"got {self.least_squares_solver!r}")  # fmt: skip

    def solve(self, objective, problem, aux, rotation, translation, *, max_steps, rtol, atol):
        rotation, translation, num_steps, result = solve_joint(
            objective, problem, aux, rotation, translation, max_steps=max_steps, rtol=rtol,
            atol=atol, least_squares_solver=self.least_squares_solver,
        )  # fmt: skip
        return rotation, translation, num_steps, result, None


class Newton(AbstractRegistrationSolver):
    """The ML objective's joint optimum by optimistix's Newton root find on its closed-form
    gradient and Hessian (`registration._ml_newton`), with Gauss–Newton from the closed form
    where Newton does not converge within `NEWTON_STEPS`. float64 only (in float32 its
    step-size test can stop a slow approach away from the optimum). Where the ML cost is not
    convex (few points, high noise) a local solver's path decides its minimum: Newton's may
    then differ from Gauss–Newton's."""

    name = "newton"

    def check(self, objective, dtype) -> None:
        if not isinstance(objective, MaximumLikelihood):
            raise ValueError(f"solver='newton' solves only the ml objective, got "
                             f"{objective.name!r}")  # fmt: skip
        if jnp.dtype(dtype) != jnp.float64:
            raise ValueError(
                "solver='newton' needs float64 points (in float32 its step-size test can stop a "
                "slow approach away from the optimum); use solver='joint'"
            )

    def solve(self, objective, problem, aux, rotation, translation, *, max_steps, rtol, atol):
        rotation, translation, num_steps, result = solve_joint(
            objective, problem, aux, rotation, translation, max_steps=max_steps, rtol=rtol,
            atol=atol, newton=True,
        )  # fmt: skip
        return rotation, translation, num_steps, result, None


_SOLVERS = {s.name: s for s in (ClosedForm, PaperGaussNewton, Joint, Newton)}


def get_solver(
    solver: "str | AbstractRegistrationSolver | None", objective: AbstractRegistrationObjective
) -> AbstractRegistrationSolver:
    """The solver instance: `None` for `ClosedForm()` (Euclidean) or `Joint()` (otherwise),
    a name (`"closed_form"`, `"paper"`, `"joint"`, `"newton"`) for that solver's defaults, or
    an instance as it is."""
    if solver is None:
        return ClosedForm() if isinstance(objective, Euclidean) else Joint()
    if isinstance(solver, AbstractRegistrationSolver):
        return solver
    try:
        return _SOLVERS[solver]()
    except (KeyError, TypeError):
        raise ValueError(
            f"solver must be None, one of {sorted(_SOLVERS)} or an AbstractRegistrationSolver, "
            f"got {solver!r}"
        ) from None
