"""Small numerical helpers: epsilons, NaN-free guards, SPD solves, matrix square roots."""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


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


def wrap_angle(theta: Float[Array, "..."]) -> Float[Array, "..."]:
    """Wrap angles to $[-\\pi, \\pi)$ (differentiable almost everywhere, slope 1)."""
    return jnp.mod(theta + jnp.pi, 2 * jnp.pi) - jnp.pi


def psd_solve(a: Float[Array, "n n"], b: Float[Array, "n ..."]) -> Float[Array, "n ..."]:
    """Solve $A x = b$ for symmetric positive-definite $A$ through a Cholesky factor.

    The matrix is symmetrised first. No explicit inverse is formed.
    """
    factor = jax.scipy.linalg.cho_factor(symmetrize(a), lower=True)
    return jax.scipy.linalg.cho_solve(factor, b)


def psd_inv(a: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """Inverse of an SPD matrix via `psd_solve` (used only where the inverse *is* the output,
    e.g. a covariance from an information matrix)."""
    return symmetrize(psd_solve(a, jnp.eye(a.shape[-1], dtype=a.dtype)))


def sqrtm_spd(a: Float[Array, "n n"], num_iterations: int = 20) -> Float[Array, "n n"]:
    """Symmetric square root of an SPD matrix by the scaled Denman–Beavers iteration.

    Unlike an `eigh`-based square root this has finite gradients when eigenvalues repeat
    (isotropic covariances are common), and converges quadratically after determinant scaling.

    Args:
        a: SPD matrix `(n, n)`.
        num_iterations: static number of iterations (20 reaches float64 precision for
            condition numbers up to ~1e12).

    Returns:
        $A^{1/2}$, symmetric, `(n, n)`.

    References:
        Higham, "Functions of Matrices", SIAM 2008, §6.3 (eq. 6.29 with determinant scaling).
    """
    n = a.shape[-1]
    eye = jnp.eye(n, dtype=a.dtype)

    def body(carry, _):
        y, z = carry
        # determinant scaling; |det| via slogdet keeps it finite
        _, logdet_y = jnp.linalg.slogdet(y)
        _, logdet_z = jnp.linalg.slogdet(z)
        mu = jnp.exp(-(logdet_y + logdet_z) / (2 * n))
        y_new = 0.5 * (mu * y + jnp.linalg.inv(z) / mu)
        z_new = 0.5 * (mu * z + jnp.linalg.inv(y) / mu)
        return (y_new, z_new), None

    (y, _), _ = jax.lax.scan(body, (symmetrize(a), eye), None, length=num_iterations)
    return symmetrize(y)


def masked_mean(x: Float[Array, "n ..."], mask) -> Float[Array, "..."]:
    """Mean of `x` over its first axis where `mask` is true (zero when nothing is valid)."""
    w = mask.astype(x.dtype).reshape(mask.shape + (1,) * (x.ndim - 1))
    count = jnp.sum(mask)
    return jnp.sum(w * x, axis=0) / jnp.maximum(count, 1).astype(x.dtype)
