"""Small linear algebra: symmetrisation, SPD solves and inverses, matrix square roots,
closed-form 3×3 algebra, NaN-free norms and masked means."""

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float


def get_epsilon(dtype) -> float:
    """Machine epsilon of a floating dtype (float32 -> 1.2e-7, float64 -> 2.2e-16)."""
    return float(jnp.finfo(dtype).eps)


def symmetrize(a: Float[Array, "... n n"]) -> Float[Array, "... n n"]:
    """Return $(A + A^T)/2$ over the last two axes."""
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def safe_norm(x: Float[Array, "... d"], axis: int = -1) -> Float[Array, "..."]:
    """Euclidean norm whose gradient is finite (zero) at the origin (double-`where` guard)."""
    sq = jnp.sum(x * x, axis=axis)
    tiny = jnp.finfo(x.dtype).tiny
    is_zero = sq <= tiny
    return jnp.where(is_zero, 0.0, jnp.sqrt(jnp.where(is_zero, 1.0, sq)))


def safe_sqrt(x: Float[Array, "..."]) -> Float[Array, "..."]:
    """Square root that is 0 with a finite (zero) gradient at and below 0 (double `where`)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def psd_solve(a: Float[Array, "n n"], b: Float[Array, "n ..."]) -> Float[Array, "n ..."]:
    """Solve $A x = b$ for symmetric positive-definite $A$ through a Cholesky factor.

    The matrix is symmetrised first. No explicit inverse is formed.
    """
    factor = jax.scipy.linalg.cho_factor(symmetrize(a), lower=True)
    return jax.scipy.linalg.cho_solve(factor, b)


def psd_inv(a: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """Inverse of an SPD matrix via `psd_solve` (used only where the inverse *is* the output,
    e.g. a covariance from an information matrix).
    """
    return symmetrize(psd_solve(a, jnp.eye(a.shape[-1], dtype=a.dtype)))


@functools.partial(jax.jit, static_argnames="num_iterations")  # traced once per shape
def sqrtm_spd(a: Float[Array, "... 3 3"], num_iterations: int = 12) -> Float[Array, "... 3 3"]:
    """Symmetric square root of SPD 3×3 matrices by the scaled Denman–Beavers iteration.

    Unlike an `eigh`-based square root this has finite gradients when eigenvalues repeat
    (isotropic covariances are common). With determinant scaling it converges quadratically;
    12 iterations reach float64 precision up to condition numbers ~1e10 (triangulated
    stereo covariances reach ~1e4). Pure 3×3 arithmetic, vectorised over leading axes.

    Args:
        a: SPD matrices `(..., 3, 3)`.
        num_iterations: static number of iterations.

    Returns:
        $A^{1/2}$, symmetric, `(..., 3, 3)`.

    References:
        Higham, "Functions of Matrices", SIAM 2008, §6.3 (eq. 6.29 with determinant scaling).
    """
    a = symmetrize(a)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=a.dtype), a.shape)

    def body(carry, _):
        y, z = carry
        det = jnp.abs(det3(y) * det3(z))
        mu = jnp.where(det > 0, det, 1.0) ** (-1.0 / 6.0)
        mu = mu[..., None, None]
        y_new = 0.5 * (mu * y + inv3(z) / mu)
        z_new = 0.5 * (mu * z + inv3(y) / mu)
        return (y_new, z_new), None

    (y, _), _ = jax.lax.scan(body, (a, eye), None, length=num_iterations)
    return symmetrize(y)


def is_positive_definite(a: Float[Array, "... n n"]) -> Bool[Array, "..."]:
    """True where a symmetric(-ised) matrix has a finite Cholesky factor (no gradient)."""
    a = jax.lax.stop_gradient(symmetrize(jnp.where(jnp.isfinite(a), a, 0.0)))
    chol = jnp.linalg.cholesky(a)
    diag = jnp.diagonal(chol, axis1=-2, axis2=-1)
    return jnp.all(jnp.isfinite(chol), axis=(-1, -2)) & jnp.all(diag > 0, axis=-1)


def masked_mean(x: Float[Array, "n ..."], mask) -> Float[Array, "..."]:
    """Mean of `x` over its first axis where `mask` is true (zero when nothing is valid)."""
    w = mask.astype(x.dtype).reshape(mask.shape + (1,) * (x.ndim - 1))
    count = jnp.sum(mask)
    return jnp.sum(w * x, axis=0) / jnp.maximum(count, 1).astype(x.dtype)


def cholesky3(a: Float[Array, "... 3 3"]) -> Float[Array, "... 3 3"]:
    """Lower Cholesky factor of SPD 3×3 matrices in closed form (pure arithmetic).

    Vectorises over leading axes far better than batched LAPACK calls on tiny matrices. Not
    positive definite ⇒ NaN entries (check with `is_positive_definite` first).
    """
    a = symmetrize(a)
    l11 = jnp.sqrt(a[..., 0, 0])
    l21 = a[..., 1, 0] / l11
    l31 = a[..., 2, 0] / l11
    l22 = jnp.sqrt(a[..., 1, 1] - l21 * l21)
    l32 = (a[..., 2, 1] - l31 * l21) / l22
    l33 = jnp.sqrt(a[..., 2, 2] - l31 * l31 - l32 * l32)
    z = jnp.zeros_like(l11)
    return jnp.stack(
        [jnp.stack([l11, z, z], -1), jnp.stack([l21, l22, z], -1), jnp.stack([l31, l32, l33], -1)],
        -2,
    )


def is_positive_definite3(a: Float[Array, "... 3 3"]) -> Bool[Array, "..."]:
    """True where a symmetric 3×3 matrix is positive definite (leading minors; no LAPACK)."""
    a = jax.lax.stop_gradient(a)
    m1 = a[..., 0, 0]
    m2 = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    return (m1 > 0) & (m2 > 0) & (det3(a) > 0)


def forward_substitute3(
    l: Float[Array, "... 3 3"], b: Float[Array, "... 3 k"]
) -> Float[Array, "... 3 k"]:
    """Solve $L x = b$ for lower-triangular 3×3 $L$ (columns of `b` are right-hand sides)."""
    x0 = b[..., 0, :] / l[..., 0, 0, None]
    x1 = (b[..., 1, :] - l[..., 1, 0, None] * x0) / l[..., 1, 1, None]
    x2 = (b[..., 2, :] - l[..., 2, 0, None] * x0 - l[..., 2, 1, None] * x1) / l[..., 2, 2, None]
    return jnp.stack([x0, x1, x2], -2)


def whiten3(a: Float[Array, "... 3 3"], b: Float[Array, "... 3 k"]) -> Float[Array, "... 3 k"]:
    """$L^{-1} b$ with $A = L L^T$ (so that $|L^{-1}b|^2 = b^T A^{-1} b$), closed form."""
    return forward_substitute3(cholesky3(a), b)


def spd_solve3(a: Float[Array, "... 3 3"], b: Float[Array, "... 3 k"]) -> Float[Array, "... 3 k"]:
    """$A^{-1} b$ for SPD 3×3 $A$ via the closed-form Cholesky factor."""
    l = cholesky3(a)
    y = forward_substitute3(l, b)
    lt = jnp.swapaxes(l, -1, -2)
    # back substitution with the upper factor L^T
    x2 = y[..., 2, :] / lt[..., 2, 2, None]
    x1 = (y[..., 1, :] - lt[..., 1, 2, None] * x2) / lt[..., 1, 1, None]
    x0 = (y[..., 0, :] - lt[..., 0, 1, None] * x1 - lt[..., 0, 2, None] * x2) / lt[..., 0, 0, None]
    return jnp.stack([x0, x1, x2], -2)


def det3(a: Float[Array, "... 3 3"]) -> Float[Array, "..."]:
    """Determinant of 3×3 matrices (cofactor expansion)."""
    return (
        a[..., 0, 0] * (a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1])
        - a[..., 0, 1] * (a[..., 1, 0] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 0])
        + a[..., 0, 2] * (a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0])
    )


def inv3(a: Float[Array, "... 3 3"]) -> Float[Array, "... 3 3"]:
    """Inverse of invertible 3×3 matrices by the adjugate (used inside `sqrtm_spd`)."""
    c = jnp.stack(
        [
            jnp.stack(
                [
                    a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1],
                    a[..., 0, 2] * a[..., 2, 1] - a[..., 0, 1] * a[..., 2, 2],
                    a[..., 0, 1] * a[..., 1, 2] - a[..., 0, 2] * a[..., 1, 1],
                ],
                -1,
            ),
            jnp.stack(
                [
                    a[..., 1, 2] * a[..., 2, 0] - a[..., 1, 0] * a[..., 2, 2],
                    a[..., 0, 0] * a[..., 2, 2] - a[..., 0, 2] * a[..., 2, 0],
                    a[..., 0, 2] * a[..., 1, 0] - a[..., 0, 0] * a[..., 1, 2],
                ],
                -1,
            ),
            jnp.stack(
                [
                    a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0],
                    a[..., 0, 1] * a[..., 2, 0] - a[..., 0, 0] * a[..., 2, 1],
                    a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0],
                ],
                -1,
            ),
        ],
        -2,
    )
    return c / det3(a)[..., None, None]


def is_psd3(cov: Float[Array, "... 3 3"]) -> Bool[Array, "..."]:
    """True where a 3×3 matrix is symmetric (to 1e-8 relative) and positive semi-definite
    (leading minors of `cov + 1e-9 tr(cov) I` positive). Closed form: no LAPACK under `vmap`;
    no gradient."""
    cov = jax.lax.stop_gradient(cov)
    scale = jnp.max(jnp.abs(cov), axis=(-1, -2))
    sym = jnp.all(jnp.abs(cov - jnp.swapaxes(cov, -1, -2)) <= 1e-8 * scale[..., None, None],
                  axis=(-1, -2))  # fmt: skip
    tr = jnp.trace(cov, axis1=-2, axis2=-1)
    a = symmetrize(cov) + (1e-9 * tr + jnp.finfo(cov.dtype).tiny)[..., None, None] * jnp.eye(
        3, dtype=cov.dtype
    )
    return sym & is_positive_definite3(a)
