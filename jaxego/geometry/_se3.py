r"""SE(3) as 4×4 homogeneous matrices `T_a_b` ($p_a = T_{ab} p_b$).

Tangent vectors follow jaxlie: $\xi = (v, \omega)$, translation part first.
"""

import jax.numpy as jnp
import jaxlie
from jaxtyping import Array, Float


def se3_from_rotation_translation(
    rotation: Float[Array, "3 3"], translation: Float[Array, "3"]
) -> Float[Array, "4 4"]:
    r"""Homogeneous matrix $[R\ t; 0\ 1]$."""
    top = jnp.concatenate([rotation, translation[:, None]], axis=1)
    bottom = jnp.zeros((1, 4), dtype=top.dtype).at[0, 3].set(1.0)
    return jnp.concatenate([top, bottom], axis=0)


def se3_compose(t_ab: Float[Array, "4 4"], t_bc: Float[Array, "4 4"]) -> Float[Array, "4 4"]:
    """$T_{ac} = T_{ab} T_{bc}$."""
    return t_ab @ t_bc


def se3_inverse(t_ab: Float[Array, "4 4"]) -> Float[Array, "4 4"]:
    r"""$T_{ba} = T_{ab}^{-1} = [R^T\ -R^T t]$ (exact, no matrix inverse)."""
    r, t = t_ab[:3, :3], t_ab[:3, 3]
    return se3_from_rotation_translation(r.T, -r.T @ t)


def se3_exp(xi: Float[Array, "6"]) -> Float[Array, "4 4"]:
    r"""Exponential map of $\xi = (v, \omega)$ (jaxlie; NaN-free at 0)."""
    return jaxlie.SE3.exp(xi).as_matrix()


def se3_log(t_ab: Float[Array, "4 4"]) -> Float[Array, "6"]:
    r"""Logarithm $(v, \omega)$ of a homogeneous matrix (jaxlie)."""
    return jaxlie.SE3.from_matrix(t_ab).log()


def se3_apply(t_ab: Float[Array, "4 4"], points_b: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """$p_a = R p_b + t$, broadcasting over leading axes of points."""
    return points_b @ t_ab[:3, :3].T + t_ab[:3, 3]
