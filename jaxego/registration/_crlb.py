"""Cramér–Rao lower bound for rigid registration with noisy points in both sets."""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._compiled import compiled
from .._linalg import is_positive_definite3, psd_inv, symmetrize
from ._components import inverse_lower, normal_matrix, propagated_lower
from ._problem import check_mask, check_points
from ._solution import translation_first


@compiled
def registration_crlb(
    src_points: Float[Array, "n 3"],
    src_cov: Float[Array, "n 3 3"],
    dst_cov: Float[Array, "n 3 3"],
    rotation: Float[Array, "3 3"],
    mask: Bool[Array, "n"] | None = None,
) -> Float[Array, "6 6"]:
    r"""CRLB of $(\delta T, \delta\omega)$ for $M_t^i = R X_i + T + f_i$, $M_{t-1}^i = X_i + e_i$.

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
        The `(6, 6)` bound (translation block first).

    Raises:
        ValueError: bad shapes. A runtime error (`eqx.error_if`, `EQX_ON_ERROR` decides how
        it surfaces under `jit`/`vmap`) when the bound does not exist: fewer than 3 points in
        the mask, non-finite points or covariances, covariances that are not positive
        definite, a rotation that is not one, or points too close to collinear for the
        information to be invertible.
    """
    src_points = check_points("src_points", src_points)
    n = src_points.shape[0]
    for name, c in [("src_cov", src_cov), ("dst_cov", dst_cov)]:
        if jnp.shape(c) != (n, 3, 3):
            raise ValueError(f"{name} must have shape ({n}, 3, 3), got {jnp.shape(c)}")
    if jnp.shape(rotation) != (3, 3):
        raise ValueError(f"rotation must have shape (3, 3), got {jnp.shape(rotation)}")
    mask = check_mask(mask, n)
    # per component over the points (`_components`): J_i = −[[R X_i]×, −I] gives the same JᵀGJ
    x = [src_points[:, i] for i in range(3)]
    rotated = tuple(sum(rotation[i, j] * x[j] for j in range(3)) for i in range(3))
    s = propagated_lower(rotation, jnp.asarray(src_cov), jnp.asarray(dst_cov))
    valid = mask.astype(src_points.dtype)
    s = {(i, j): jnp.where(mask, v, 1.0 if i == j else 0.0) for (i, j), v in s.items()}
    info = normal_matrix(rotated, valid, inverse_lower(s))
    dtype = src_points.dtype
    eps = jnp.finfo(dtype).eps
    covs = jnp.concatenate([jnp.asarray(src_cov), jnp.asarray(dst_cov)])
    both = jnp.concatenate([mask, mask])
    # leading minors, not a batched `eigvalsh` (one LAPACK call per 3×3 covariance)
    spd = is_positive_definite3(jnp.where(both[:, None, None], symmetrize(covs),
                                          jnp.eye(3, dtype=dtype)))  # fmt: skip
    rot = jnp.asarray(rotation, dtype)
    ortho = jnp.max(jnp.abs(rot.T @ rot - jnp.eye(3, dtype=dtype))) < 1e3 * eps
    ortho = ortho & (jnp.linalg.det(rot) > 0)
    # the test is on the information with unit diagonal: rotation (rad) and translation
    # (length) blocks differ in scale by the points' squared distances
    d = jnp.sqrt(jnp.clip(jnp.diag(info), jnp.finfo(dtype).tiny))
    ev = jnp.linalg.eigvalsh(0.5 * (info + info.T) / (d[:, None] * d[None, :]))
    finite_in = jnp.all(jnp.where(mask[:, None], jnp.isfinite(src_points), True)) & jnp.all(
        jnp.where(both[:, None, None], jnp.isfinite(covs), True))
    index = jnp.select(
        [jnp.sum(mask) < 3, ~finite_in, ~jnp.all(spd), ~ortho,
         ~(jnp.all(jnp.isfinite(ev)) & (ev[0] > 1e3 * eps * ev[-1]))],
        [1, 2, 3, 4, 5], 0)  # fmt: skip
    info = eqx.branched_error_if(info, index > 0, index - 1, CRLB_ERRORS)
    return translation_first(psd_inv(info))


#: why `registration_crlb` has no bound (the runtime error's message)
CRLB_ERRORS = (
    "registration_crlb: fewer than 3 points in the mask",
    "registration_crlb: non-finite points or covariances",
    "registration_crlb: a covariance is not positive definite",
    "registration_crlb: rotation is not a rotation matrix",
    "registration_crlb: the information is singular (collinear or coincident points)",
)
