"""SO(3): exp/log, hat, Euler angles, rotation distance (wrapping jaxlie where it fits).

Tangent vectors are axis-angle $\\omega \\in R^3$ with $R = \\exp([\\omega]_\\times)$.
"""

import jax.numpy as jnp
import jaxlie
from jaxtyping import Array, Float

from .._numerics import safe_norm


def hat(omega: Float[Array, "... 3"]) -> Float[Array, "... 3 3"]:
    """Skew-symmetric matrix $[\\omega]_\\times$ with $[\\omega]_\\times v = \\omega \\times v$."""
    x, y, z = jnp.moveaxis(omega, -1, 0)
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def so3_exp(omega: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """Rotation matrix $\\exp([\\omega]_\\times)$ (jaxlie; NaN-free gradient at 0)."""
    return jaxlie.SO3.exp(omega).as_matrix()


def so3_log(rotation: Float[Array, "3 3"]) -> Float[Array, "3"]:
    """Axis-angle vector of a rotation matrix, angle in $[0, \\pi]$ (jaxlie)."""
    return jaxlie.SO3.from_matrix(rotation).log()


def rotation_angle(rotation: Float[Array, "... 3 3"]) -> Float[Array, "..."]:
    """Geodesic angle (radians) of a rotation, robust near 0 and π.

    Computed as $2\\,\\mathrm{atan2}(|\\mathrm{vee}(R - R^T)|/2\\ldots)$ via the quaternion, which
    keeps full precision for tiny angles (unlike $\\arccos((\\mathrm{tr} R - 1)/2)$).
    """
    r = rotation
    s = jnp.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    sin_theta = 0.5 * safe_norm(s)
    cos_theta = 0.5 * (jnp.trace(r, axis1=-2, axis2=-1) - 1.0)
    return jnp.arctan2(sin_theta, cos_theta)


def from_euler(
    roll: Float[Array, ""] | float, pitch: Float[Array, ""] | float, yaw: Float[Array, ""] | float
) -> Float[Array, "3 3"]:
    """Rotation $R_z(\\mathrm{yaw})\\,R_y(\\mathrm{pitch})\\,R_x(\\mathrm{roll})$ from radians.

    This is the convention used for paper B's "(1, 1, 5) degree in Euler angle".
    """
    return jaxlie.SO3.from_rpy_radians(
        jnp.asarray(roll), jnp.asarray(pitch), jnp.asarray(yaw)
    ).as_matrix()


def to_euler(rotation: Float[Array, "3 3"]) -> Float[Array, "3"]:
    """(roll, pitch, yaw) radians with $R = R_z R_y R_x$ (inverse of `from_euler`)."""
    so3 = jaxlie.SO3.from_matrix(rotation)
    return jnp.stack([so3.compute_roll_radians(), so3.compute_pitch_radians(), so3.compute_yaw_radians()])
