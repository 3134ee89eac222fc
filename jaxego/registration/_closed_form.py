"""Closed-form Euclidean registration (Horn's unit-quaternion method) with implicit gradients."""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._numerics import masked_mean
from ..geometry import quaternion_to_matrix
from ._problem import RegistrationProblem, refine_rotation_implicitly


def centred(problem: RegistrationProblem):
    """Masked centroids and centred point sets (paper B eqs. 10–11)."""
    src_bar = masked_mean(problem.src, problem.mask)
    dst_bar = masked_mean(problem.dst, problem.mask)
    m = problem.mask[:, None]
    return (
        src_bar,
        dst_bar,
        jnp.where(m, problem.src - src_bar, 0.0),
        jnp.where(m, problem.dst - dst_bar, 0.0),
    )


def horn_rotation(src_c: Float[Array, "n 3"], dst_c: Float[Array, "n 3"]) -> Float[Array, "3 3"]:
    r"""Rotation maximising $\sum_i d_i^T R s_i$ for centred points (Horn 1987).

    The optimal unit quaternion is the eigenvector of the largest eigenvalue of Horn's
    symmetric 4×4 matrix $N(M)$, $M = \sum_i s_i d_i^T$. Always a proper rotation (no reflection
    case, unlike a plain SVD). Not differentiated directly: see `closed_form_rotation`.

    References:
        B. K. P. Horn, "Closed-form solution of absolute orientation using unit quaternions",
        JOSA A 4(4), 1987.
    """
    m = src_c.T @ dst_c
    sxx, sxy, sxz = m[0, 0], m[0, 1], m[0, 2]
    syx, syy, syz = m[1, 0], m[1, 1], m[1, 2]
    szx, szy, szz = m[2, 0], m[2, 1], m[2, 2]
    n = jnp.array(
        [
            [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
            [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
            [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
            [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
        ],
        dtype=m.dtype,
    )
    _, vecs = jnp.linalg.eigh(jax.lax.stop_gradient(n))
    return quaternion_to_matrix(vecs[:, -1])


def closed_form_rotation(problem: RegistrationProblem) -> Float[Array, "3 3"]:
    """Horn's rotation for the centred problem, carrying implicit-function derivatives."""
    _, _, src_c, dst_c = centred(problem)
    rotation = horn_rotation(src_c, dst_c)
    cost = lambda r: jnp.sum((dst_c - src_c @ r.T) ** 2)
    return refine_rotation_implicitly(cost, rotation)


def solve_closed_form(problem: RegistrationProblem):
    r"""Euclidean optimum: Horn's rotation and $T = \bar M_t - R \bar M_{t-1}$."""
    src_bar, dst_bar, _, _ = centred(problem)
    rotation = closed_form_rotation(problem)
    return rotation, dst_bar - rotation @ src_bar, jnp.array(0)
