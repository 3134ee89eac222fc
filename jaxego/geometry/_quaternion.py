"""Quaternions in **wxyz** order (Hamilton convention, active rotations).

Conversions to other orders (TUM's xyzw) happen only at the I/O edge.
"""

import jax.numpy as jnp
from jaxtyping import Array, Float

from .._linalg import safe_norm


def quaternion_multiply(
    p: Float[Array, "... 4"], q: Float[Array, "... 4"]
) -> Float[Array, "... 4"]:
    r"""Hamilton product $p \otimes q$ (wxyz)."""
    pw, px, py, pz = jnp.moveaxis(p, -1, 0)
    qw, qx, qy, qz = jnp.moveaxis(q, -1, 0)
    return jnp.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def quaternion_conjugate(q: Float[Array, "... 4"]) -> Float[Array, "... 4"]:
    """Conjugate $(w, -x, -y, -z)$, the inverse of a unit quaternion."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quaternion_normalize(q: Float[Array, "... 4"]) -> Float[Array, "... 4"]:
    """Unit quaternion with non-negative w (canonical sign); the zero vector maps to identity."""
    n = safe_norm(q)[..., None]
    ident = jnp.zeros_like(q).at[..., 0].set(1.0)
    unit = jnp.where(n > 0, q / jnp.where(n > 0, n, 1.0), ident)
    return jnp.where(unit[..., :1] < 0, -unit, unit)


def quaternion_to_matrix(q: Float[Array, "... 4"]) -> Float[Array, "... 3 3"]:
    r"""Rotation matrix of a quaternion (wxyz).

    Uses the homogeneous quadratic form $R(q)$ of paper B §IV (exact rotation for unit $q$,
    $|q|^2 R$ otherwise), so that $\partial (R(q) M)/\partial q$ is the paper's Jacobian.
    """
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    rows = [
        [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_to_quaternion(rotation: Float[Array, "3 3"]) -> Float[Array, "4"]:
    """Unit quaternion (wxyz, w ≥ 0) of a rotation matrix (Shepperd's method, branch-free)."""
    r = rotation
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    # four candidate (unnormalised) quaternions; pick the numerically largest
    cands = jnp.stack(
        [
            jnp.stack([1 + trace, r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]),
            jnp.stack(
                [r[2, 1] - r[1, 2], 1 + 2 * r[0, 0] - trace, r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]]
            ),
            jnp.stack(
                [r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], 1 + 2 * r[1, 1] - trace, r[1, 2] + r[2, 1]]
            ),
            jnp.stack(
                [r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], 1 + 2 * r[2, 2] - trace]
            ),
        ]
    )
    diag = jnp.stack([trace, r[0, 0], r[1, 1], r[2, 2]])
    best = jnp.argmax(diag)
    return quaternion_normalize(cands[best])


def quaternion_rotate(q: Float[Array, "4"], points: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    r"""Rotate points by a unit quaternion: $R(q)\,p$."""
    return points @ quaternion_to_matrix(q).T
