r"""Exact joint minimisation of $E(R, T)$ over SE(3)'s tangent with optimistix (beyond paper B).

The increment $y = (\delta\omega, \delta T)$ parameterises $R = \exp([\delta\omega]_\times) R_0$,
$T = T_0 + \delta T$ around the closed-form start $(R_0, T_0)$. Whitened residuals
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

from .._numerics import whiten3
from .._results import RESULTS
from ..geometry import so3_exp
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

    def residuals(y, args):
        src, dst, aux, mask = args
        rotation = so3_exp(y[:3]) @ r0
        v = dst - src @ rotation.T - (t0 + y[3:])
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
    return so3_exp(y[:3]) @ r0, t0 + y[3:], sol.stats["num_steps"], RESULTS.promote(sol.result)
