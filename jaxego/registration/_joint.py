r"""Exact joint minimisation of $E(R, T)$ over SE(3)'s tangent with optimistix (beyond paper B).

The increment $y = (\delta\omega, \tau)$ parameterises $R = \exp([\delta\omega]_\times) R_0$,
$T = T_0 + \ell\tau$ around the closed-form start $(R_0, T_0)$, with $\ell$ the RMS spread of the
source points: both blocks are dimensionless, so `rtol`/`atol` mean the same in any length unit
(and stay above float32 rounding for points metres away in millimetres). Whitened residuals
$r_i = L_i(R)^{-1} v_i$ with $S_i(R) = L_i L_i^T$ make $\sum_i |r_i|^2 = E(R, T)$ exactly, also
when $S_i$ depends on $R$ (ML, Mahalanobis). Solved by `optx.least_squares` with
Gauss–Newton by default (from the closed-form start it converges in a handful of steps; in
our tests optimistix's Levenberg–Marquardt needed ~3× more steps for the same optimum) or any
optimistix least-squares solver passed as `least_squares_solver`; gradients flow by
optimistix's implicit differentiation.

Layout: the residual is computed *per component* over `(n,)` arrays (points, innovations and
the lower entries of the covariances extracted once per solve; `_components`) and returned as `(3, n)`, so
that every operation of a Gauss–Newton step — the residual, its six tangents and the normal
equations' sums — runs over contiguous arrays of points. XLA's CPU backend vectorises that,
but not the same algebra on `(n, 3)` / `(n, 3, 3)` blocks.
"""

import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jaxtyping import Array, Float

from .._fusion import fused_sums
from .._lower import symmetric_from_lower
from .._results import RESULTS
from ..geometry import so3_exp
from ._closed_form import centred
from ._components import component_weights, whiten
from ._ml_newton import solve_ml_newton
from ._problem import RegistrationProblem

#: Newton steps of `solve_joint(..., newton=True)` before its Gauss–Newton fallback
NEWTON_STEPS = 10
#: Implicit derivatives by SVD, finite also on the zero operator of a cond's branch not taken
ROBUST_ADJOINT = optx.ImplicitAdjoint(linear_solver=lx.AutoLinearSolver(well_posed=False))


class NormalCholesky(lx.AbstractLinearSolver):
    r"""Least squares $\min_x |Ax - b|$ through the normal equations $A^TA x = A^Tb$.

    For the joint solve's tall, narrow Jacobians ($3n \times 6$, full column rank for any
    solvable problem, dimensionless columns): the $6 \times 6$ Gram matrix is summed over the
    rows in one vectorised pass and factorised by Cholesky, instead of a Householder QR of the
    whole $3n \times 6$ matrix (optimistix's default). A singular Gram matrix gives
    `lx.RESULTS.singular`. The Gram matrix squares the condition number, so the joint solve
    uses it in float64 only (there the scaled tangent keeps it harmless: the same steps and
    optimum as QR to rounding), and QR in float32.
    """

    def init(self, operator, options):
        del options
        leaves = jax.tree.leaves(operator.in_structure())
        if len(leaves) != 1 or len(leaves[0].shape) != 1:
            raise ValueError("NormalCholesky solves for one flat vector of unknowns")
        a = operator.as_matrix()
        m = a.shape[1]
        gram = fused_sums([a[:, i] * a[:, j] for i in range(m) for j in range(i + 1)])
        return a, jnp.linalg.cholesky(symmetric_from_lower(gram, m))

    def compute(self, state, vector, options):
        del options
        a, chol = state
        b = jnp.concatenate([x.reshape(-1) for x in jax.tree.leaves(vector)])
        atb = jnp.stack(fused_sums([a[:, i] * b for i in range(a.shape[1])]))
        x = jax.scipy.linalg.cho_solve((chol, True), atb)
        ok = jnp.all(jnp.isfinite(x))
        x = jnp.where(ok, x, 0.0)
        return x, lx.RESULTS.where(ok, lx.RESULTS.successful, lx.RESULTS.singular), {}

    def transpose(self, state, options):
        raise NotImplementedError("NormalCholesky solves least-squares problems only")

    def conj(self, state, options):
        raise NotImplementedError("NormalCholesky solves real least-squares problems only")

    def assume_full_rank(self):
        return True


def solve_joint(
    objective,
    problem: RegistrationProblem,
    aux,
    r0,
    t0,
    *,
    max_steps: int,
    rtol: float,
    atol: float,
    least_squares_solver=None,
    newton: bool = False,
):
    """Returns `(rotation, translation, num_steps, result)`; `newton` (the ML objective only,
    checked by `register`): Newton by `_ml_newton`, Gauss–Newton as its fallback."""
    r0 = jax.lax.stop_gradient(r0)
    t0 = jax.lax.stop_gradient(t0)
    scale = jax.lax.stop_gradient(_point_scale(problem))
    src = tuple(problem.src[:, i] for i in range(3))
    dst = tuple(problem.dst[:, i] for i in range(3))
    weights = component_weights(objective, aux)

    if least_squares_solver is None:
        # float32: QR, since the Gram matrix squares the condition number (with it, float32
        # ML problems can cycle to the step cap on rounding noise)
        wide = jnp.dtype(problem.src.dtype) == jnp.float64
        least_squares_solver = optx.GaussNewton(
            rtol=rtol, atol=atol, linear_solver=NormalCholesky() if wide else lx.QR()
        )

    def least_squares_from(r_start, t_start, adjoint=optx.ImplicitAdjoint()):
        def residuals(y, args):
            src, dst, weights, mask = args
            rotation = so3_exp(y[:3]) @ r_start
            translation = t_start + scale * y[3:]
            v = [dst[i] - sum(rotation[i, j] * src[j] for j in range(3)) - translation[i]
                 for i in range(3)]  # fmt: skip
            w = whiten(objective, rotation, v, weights)
            return jnp.where(mask[None, :], jnp.stack(w), 0.0)

        sol = optx.least_squares(
            residuals,
            least_squares_solver,
            jnp.zeros(6, dtype=problem.src.dtype),
            args=(src, dst, weights, problem.mask),
            max_steps=max_steps,
            adjoint=adjoint,
            throw=False,
        )
        y = sol.value
        rotation = so3_exp(y[:3]) @ r_start
        return (rotation, t_start + scale * y[3:], sol.stats["num_steps"],
                RESULTS.promote(sol.result))  # fmt: skip

    if not newton:
        return least_squares_from(r0, t0)
    # ML: Newton on the exact gradient (`_ml_newton`); where it does not converge
    # within `NEWTON_STEPS`, Gauss–Newton from the closed form. Under `vmap` both branches
    # run; Gauss–Newton then starts from Newton's optimum where that converged, so that it
    # stops there after two steps. Both solves differentiate with `ROBUST_ADJOINT`: under
    # `vmap` of `grad` the batched cond runs both branches' backward passes, the branch not
    # taken on the zeros JAX fills in for its residuals, where an LU solve would raise through
    # `eqx.error_if` although its result is discarded.
    r_n, t_n, newton_steps, newton_result = solve_ml_newton(
        problem, weights, r0, t0, scale, max_steps=min(NEWTON_STEPS, max_steps), rtol=rtol,
        atol=atol, adjoint=ROBUST_ADJOINT,
    )  # fmt: skip
    converged = newton_result == RESULTS.successful

    def fallback():
        r_start = jax.lax.stop_gradient(jnp.where(converged, r_n, r0))
        t_start = jax.lax.stop_gradient(jnp.where(converged, t_n, t0))
        rotation, translation, steps, result = least_squares_from(
            r_start, t_start, ROBUST_ADJOINT
        )
        return rotation, translation, steps + newton_steps, result

    return jax.lax.cond(
        converged, lambda: (r_n, t_n, newton_steps, newton_result), fallback
    )


def whitened_innovations(
    objective, rotation: Float[Array, "3 3"], v: Float[Array, "n 3"], aux
) -> Float[Array, "n 3"]:
    r"""$L_i^{-1} v_i$ with $S_i(R) = L_i L_i^T$ the objective's innovation covariance, `(n, 3)`.

    The joint solve's residual (per component; see the module docstring) on `(n, 3)` input.
    """
    w = whiten(objective, rotation, [v[:, i] for i in range(3)], component_weights(objective, aux))
    return jnp.stack(w, axis=-1)


def _point_scale(problem: RegistrationProblem):
    """RMS distance of the valid source points from their centroid (> 0 for a solvable problem)."""
    _, _, src_c, _ = centred(problem)
    count = jnp.maximum(jnp.sum(problem.mask), 1).astype(src_c.dtype)
    ms = jnp.sum(src_c * src_c) / count
    return jnp.sqrt(jnp.where(ms > 0, ms, 1.0))
