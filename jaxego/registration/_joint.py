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
"""

import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Float

from .._numerics import rotated_lower, small_matmul, whiten3, whiten_lower
from .._results import RESULTS
from ..geometry import so3_exp
from ._closed_form import centred
from ._objectives import Mahalanobis, MaximumLikelihood
from ._problem import RegistrationProblem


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
):
    """Returns `(rotation, translation, num_steps, result)`."""
    r0 = jax.lax.stop_gradient(r0)
    t0 = jax.lax.stop_gradient(t0)
    scale = jax.lax.stop_gradient(_point_scale(problem))

    def residuals(y, args):
        src, dst, aux, mask = args
        rotation = small_matmul(so3_exp(y[:3]), r0)
        v = dst - small_matmul(src, rotation.T) - (t0 + scale * y[3:])
        return jnp.where(mask[:, None], whitened_innovations(objective, rotation, v, aux), 0.0)

    if least_squares_solver is None:
        least_squares_solver = optx.GaussNewton(rtol=rtol, atol=atol)
    sol = optx.least_squares(
        residuals,
        least_squares_solver,
        jnp.zeros(6, dtype=problem.src.dtype),
        args=(problem.src, problem.dst, aux, problem.mask),
        max_steps=max_steps,
        throw=False,
    )
    y = sol.value
    rotation = small_matmul(so3_exp(y[:3]), r0)
    return rotation, t0 + scale * y[3:], sol.stats["num_steps"], RESULTS.promote(sol.result)


def whitened_innovations(
    objective, rotation: Float[Array, "3 3"], v: Float[Array, "n 3"], aux
) -> Float[Array, "n 3"]:
    r"""$L_i^{-1} v_i$ with $S_i(R) = L_i L_i^T$ the objective's innovation covariance.

    For the ML and Mahalanobis objectives $S_i$ and its Cholesky factor are written per
    component, over `(n,)` arrays of covariance entries: XLA's CPU backend vectorises that
    over the points, but not the same algebra on `(n, 3, 3)` blocks — the joint ML solve ran
    ~1.6× faster (measured, same steps and optimum to 1e-12). Other objectives take the
    generic blockwise path.
    """
    if isinstance(objective, MaximumLikelihood):
        s = rotated_lower(rotation, aux[:, 0])
        dst = aux[:, 1]
        s = {(i, j): s[i, j] + 0.5 * (dst[:, i, j] + dst[:, j, i]) for (i, j) in s}
    elif isinstance(objective, Mahalanobis):
        # D = Σ_t^½ − R Σ_{t−1}^½ Rᵀ is symmetric, so S = D Dᵀ + ε σ̄² I = D² + ε σ̄² I
        rot = rotated_lower(rotation, aux[:, 0])
        dst = aux[:, 1]
        d = {(i, j): 0.5 * (dst[:, i, j] + dst[:, j, i]) - rot[max(i, j), min(i, j)]
             for i in range(3) for j in range(3)}  # fmt: skip
        floor = objective.floor * (jnp.sum(aux * aux, axis=(1, 2, 3)) / 6.0)
        s = {(i, j): d[i, 0] * d[j, 0] + d[i, 1] * d[j, 1] + d[i, 2] * d[j, 2]
             + (floor if i == j else 0.0) for i in range(3) for j in range(i + 1)}  # fmt: skip
    else:
        s3 = jax.vmap(objective.innovation_covariance, in_axes=(None, 0))(rotation, aux)
        return whiten3(s3, v[..., None])[..., 0]
    return whiten_lower(s, v)


def _point_scale(problem: RegistrationProblem):
    """RMS distance of the valid source points from their centroid (> 0 for a solvable problem)."""
    _, _, src_c, _ = centred(problem)
    count = jnp.maximum(jnp.sum(problem.mask), 1).astype(src_c.dtype)
    ms = jnp.sum(src_c * src_c) / count
    return jnp.sqrt(jnp.where(ms > 0, ms, 1.0))
