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

from .._numerics import small_matmul, whiten3
from .._results import RESULTS
from ..geometry import so3_exp
from ._closed_form import centred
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
        s = jax.vmap(objective.innovation_covariance, in_axes=(None, 0))(rotation, aux)
        r = whiten3(s, v[..., None])[..., 0]
        return jnp.where(mask[:, None], r, 0.0)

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


def _point_scale(problem: RegistrationProblem):
    """RMS distance of the valid source points from their centroid (> 0 for a solvable problem)."""
    _, _, src_c, _ = centred(problem)
    count = jnp.maximum(jnp.sum(problem.mask), 1).astype(src_c.dtype)
    ms = jnp.sum(src_c * src_c) / count
    return jnp.sqrt(jnp.where(ms > 0, ms, 1.0))
