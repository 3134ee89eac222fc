r"""Paper B's iterative solver: centroids + linearised-quaternion Gauss–Newton (eqs. 10–15).

Each step linearises $R(q) M'_{t-1}$ to first order in the quaternion around the current $q^0$,
$J_i = \partial (R(q) M'^i_{t-1})/\partial q$ (3×4), $G_i = M'^i_t - R_0 M'^i_{t-1} + J_i q^0$,
solves the 4×4 normal equations $q = (\sum J_i^T S_i^{-1} J_i)^{-1} \sum J_i^T S_i^{-1} G_i$
(eq. 14) with $S_i$ re-evaluated at $R_0$, and normalises $q$. The iteration is run as
`optimistix.fixed_point` (so it stops on tolerance or `max_steps`, reports a result code, and
is differentiated implicitly), started from Horn's closed form. Afterwards
$T = \bar M_t - R \bar M_{t-1}$ (eq. 15).

Two properties of the paper's scheme worth knowing (both documented, both kept for fidelity):
the centroid subtraction is exact only for the Euclidean cost, and because $q$ is solved
unconstrained and only then normalised, the fixed point is the rotation of the best
*similarity* fit in the $S_i$ metric (the scale is free in eq. 14). `solver="joint"` solves the
exact ML over $(R, T)$.
"""

import jax
import jax.numpy as jnp
import optimistix as optx

from .._numerics import psd_solve, spd_solve3
from .._results import RESULTS
from ..geometry import matrix_to_quaternion, quaternion_normalize, quaternion_to_matrix
from ._closed_form import centred, closed_form_rotation
from ._problem import RegistrationProblem


def solve_paper(
    objective, problem: RegistrationProblem, aux, *, max_steps: int, rtol: float, atol: float
):
    """Run eqs. 12–15; returns `(rotation, translation, num_steps, result)`."""
    src_bar, dst_bar, src_c, dst_c = centred(problem)
    q_init = matrix_to_quaternion(closed_form_rotation(problem))
    rotate = lambda q, p: quaternion_to_matrix(q) @ p

    def step(q0, args):
        src_c, dst_c, aux, mask = args
        r0 = quaternion_to_matrix(q0)
        s = jax.vmap(objective.innovation_covariance, in_axes=(None, 0))(r0, aux)
        jac = jax.vmap(jax.jacfwd(rotate), in_axes=(None, 0))(q0, src_c)  # (n, 3, 4)
        g = dst_c - src_c @ r0.T + jnp.einsum("nij,j->ni", jac, q0)
        jac = jnp.where(mask[:, None, None], jac, 0.0)
        w_jac = spd_solve3(s, jac)
        normal = jnp.einsum("nki,nkj->ij", w_jac, jac)
        rhs = jnp.einsum("nki,nk->i", w_jac, g)
        q = psd_solve(normal, rhs)
        # sign-align with q0 so that the fixed point is unique (q and -q are one rotation)
        q = jnp.where(jnp.dot(q, q0) < 0, -q, q)
        q = quaternion_normalize(q)
        return jnp.where(jnp.dot(q, q0) < 0, -q, q)

    sol = optx.fixed_point(
        step,
        optx.FixedPointIteration(rtol=rtol, atol=atol),
        q_init,
        args=(src_c, dst_c, aux, problem.mask),
        max_steps=max_steps,
        throw=False,
    )
    rotation = quaternion_to_matrix(quaternion_normalize(sol.value))
    translation = dst_bar - rotation @ src_bar
    return rotation, translation, sol.stats["num_steps"], RESULTS.promote(sol.result)
