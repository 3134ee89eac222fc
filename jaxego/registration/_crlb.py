"""Cramér–Rao lower bound for rigid registration with noisy points in both sets."""

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._compiled import compiled
from .._numerics import psd_inv, spd_solve3
from ..geometry import hat
from ._problem import check_mask, check_points


@compiled
def registration_crlb(
    src_points: Float[Array, "n 3"],
    src_cov: Float[Array, "n 3 3"],
    dst_cov: Float[Array, "n 3 3"],
    rotation: Float[Array, "3 3"],
    mask: Bool[Array, "n"] | None = None,
) -> Float[Array, "6 6"]:
    r"""CRLB of $(\delta\omega, \delta T)$ for $M_t^i = R X_i + T + f_i$, $M_{t-1}^i = X_i + e_i$.

    The true points $X_i$ are nuisance parameters. Eliminating them (Schur complement of the
    Fisher information) leaves $\mathcal I = \sum_i J_i^T (R\Sigma_{t-1,i}R^T + \Sigma_{t,i})^{-1} J_i$
    with $J_i = [-[R X_i]_\times,\ I]$, and the bound is $\mathcal I^{-1}$ in the same tangent
    convention as `RegistrationSolution.covariance`. With the covariances of the *true* points
    (pixel noise propagated at the truth) this equals the bound of the pixel-level model, since
    stereo triangulation is locally a bijection of 3 pixels onto 3 coordinates.

    Args:
        src_points: true points $X_i$ in the source frame, `(n, 3)`.
        src_cov, dst_cov: their covariances in the source and destination frames, `(n, 3, 3)`.
        rotation: true rotation $R$, `(3, 3)`.
        mask: optional `(n,)` bool of points that take part.

    Returns:
        The `(6, 6)` bound (rotation block first).
    """
    src_points = check_points("src_points", src_points)
    n = src_points.shape[0]
    for name, c in [("src_cov", src_cov), ("dst_cov", dst_cov)]:
        if jnp.shape(c) != (n, 3, 3):
            raise ValueError(f"{name} must have shape ({n}, 3, 3), got {jnp.shape(c)}")
    if jnp.shape(rotation) != (3, 3):
        raise ValueError(f"rotation must have shape (3, 3), got {jnp.shape(rotation)}")
    mask = check_mask(mask, n)
    dtype = src_points.dtype
    rotated = src_points @ rotation.T
    jac = jnp.concatenate([-hat(rotated), jnp.broadcast_to(jnp.eye(3, dtype=dtype), (n, 3, 3))], -1)
    s = rotation @ src_cov @ rotation.T + dst_cov
    jac = jnp.where(mask[:, None, None], jac, 0.0)
    s = jnp.where(mask[:, None, None], s, jnp.eye(3, dtype=dtype))
    info = jnp.einsum("nki,nkj->ij", jac, spd_solve3(s, jac))
    return psd_inv(info)
