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

from .._fusion import fused_sums
from .._linalg import psd_solve
from .._lower import cholesky_lower, forward_substitute_lower, symmetric_from_lower
from .._results import RESULTS
from ..geometry import matrix_to_quaternion, quaternion_normalize, quaternion_to_matrix
from ._closed_form import centred, closed_form_rotation
from ._components import component_weights, innovation_covariance_lower
from ._problem import RegistrationProblem


def solve_paper(
    objective, problem: RegistrationProblem, aux, *, max_steps: int, rtol: float, atol: float
):
    r"""Run eqs. 12–15; returns `(rotation, translation, num_steps, result)`.

    Each step is written per component over the points' `(n,)` arrays (`_components`): the
    3×4 Jacobians and $G_i$ are whitened by the Cholesky factor of $S_i$, so that the 4×4
    normal equations $\sum J_i^T S_i^{-1} J_i$ are ten sums of products.
    """
    src_bar, dst_bar, src_c, dst_c = centred(problem)
    q_init = matrix_to_quaternion(closed_form_rotation(problem))
    weights = component_weights(objective, aux)
    src = tuple(src_c[:, i] for i in range(3))
    dst = tuple(dst_c[:, i] for i in range(3))

    def rotate(q, p):  # R(q) p, three (n,) arrays
        r = quaternion_to_matrix(q)
        return jnp.stack([sum(r[i, j] * p[j] for j in range(3)) for i in range(3)])

    def step(q0, args):
        src, dst, weights, mask = args
        r0 = quaternion_to_matrix(q0)
        chol = cholesky_lower(innovation_covariance_lower(objective, r0, weights))
        rotated = rotate(q0, src)
        jac = jax.vmap(lambda dq: jax.jvp(lambda q: rotate(q, src), (q0,), (dq,))[1])(
            jnp.eye(4, dtype=q0.dtype)
        )  # (4, 3, n): column a of every J_i
        w = mask.astype(q0.dtype)
        jq0 = sum(jac[a] * q0[a] for a in range(4))  # J_i q0 (= 2 R0 p_i: R(q) is quadratic)
        g = forward_substitute_lower(chol, [w * (dst[i] - rotated[i] + jq0[i]) for i in range(3)])
        jw = [forward_substitute_lower(chol, [w * jac[a, i] for i in range(3)]) for a in range(4)]
        pairs = [(a, b) for a in range(4) for b in range(a + 1)]
        sums = fused_sums([sum(jw[a][k] * jw[b][k] for k in range(3)) for a, b in pairs]
                          + [sum(jw[a][k] * g[k] for k in range(3)) for a in range(4)])  # fmt: skip
        normal = symmetric_from_lower(sums[: len(pairs)], 4)
        q = psd_solve(normal, jnp.stack(sums[len(pairs) :]))
        # sign-align with q0 so that the fixed point is unique (q and -q are one rotation)
        q = jnp.where(jnp.dot(q, q0) < 0, -q, q)
        q = quaternion_normalize(q)
        return jnp.where(jnp.dot(q, q0) < 0, -q, q)

    sol = optx.fixed_point(
        step,
        optx.FixedPointIteration(rtol=rtol, atol=atol),
        q_init,
        args=(src, dst, weights, problem.mask),
        max_steps=max_steps,
        throw=False,
    )
    rotation = quaternion_to_matrix(quaternion_normalize(sol.value))
    translation = dst_bar - rotation @ src_bar
    return rotation, translation, sol.stats["num_steps"], RESULTS.promote(sol.result)
