r"""SO(3): exp/log, hat, Euler angles, rotation distance (wrapping jaxlie where it fits).

Tangent vectors are axis-angle $\omega \in R^3$ with $R = \exp([\omega]_\times)$.
"""

import jax.numpy as jnp
import jaxlie
from jaxtyping import Array, Float

from .._linalg import safe_norm


def hat(omega: Float[Array, "... 3"]) -> Float[Array, "... 3 3"]:
    r"""Skew-symmetric matrix $[\omega]_\times$ with $[\omega]_\times v = \omega \times v$."""
    x, y, z = jnp.moveaxis(omega, -1, 0)
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def so3_exp(omega: Float[Array, "3"]) -> Float[Array, "3 3"]:
    r"""Rotation matrix $\exp([\omega]_\times)$ (jaxlie; NaN-free gradient at 0)."""
    return jaxlie.SO3.exp(omega).as_matrix()


def so3_left_jacobian(omega: Float[Array, "3"]) -> Float[Array, "3 3"]:
    r"""Left Jacobian $J_l(\omega)$ of SO(3): $\exp([\omega + \delta]_\times) \approx
    \exp([J_l(\omega)\delta]_\times)\exp([\omega]_\times)$ to first order in $\delta$.

    $J_l = I + \frac{1 - \cos\theta}{\theta^2}[\omega]_\times
    + \frac{\theta - \sin\theta}{\theta^3}[\omega]_\times^2$, $\theta = |\omega|$, with
    Taylor series below $\theta^2 = 10^{-4}$ (values and gradients finite at 0).
    """
    t2 = jnp.sum(omega * omega)
    small = t2 < 1e-4
    t2_safe = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(t2_safe)
    a = jnp.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - jnp.cos(t)) / t2_safe)
    b = jnp.where(small, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0, (t - jnp.sin(t)) / (t2_safe * t))
    w = hat(omega)
    return jnp.eye(3, dtype=omega.dtype) + a * w + b * (w @ w)


def so3_log(rotation: Float[Array, "3 3"]) -> Float[Array, "3"]:
    r"""Axis-angle vector of a rotation matrix, angle in $[0, \pi]$ (jaxlie)."""
    return jaxlie.SO3.from_matrix(rotation).log()


def rotation_angle(rotation: Float[Array, "... 3 3"]) -> Float[Array, "..."]:
    r"""Geodesic angle (radians) of a rotation, robust near 0 and π.

    Computed as $2\,\mathrm{atan2}(|\mathrm{vee}(R - R^T)|/2\ldots)$ via the quaternion, which
    keeps full precision for tiny angles (unlike $\arccos((\mathrm{tr} R - 1)/2)$).
    """
    r = rotation
    s = jnp.stack(
        [r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1
    )
    sin_theta = 0.5 * safe_norm(s)
    cos_theta = 0.5 * (jnp.trace(r, axis1=-2, axis2=-1) - 1.0)
    return jnp.arctan2(sin_theta, cos_theta)


def _axis_rotation(angle, axis: int):
    c, s = jnp.cos(angle), jnp.sin(angle)
    o, l = jnp.zeros_like(c), jnp.ones_like(c)
    if axis == 0:
        rows = [[l, o, o], [o, c, -s], [o, s, c]]
    elif axis == 1:
        rows = [[c, o, s], [o, l, o], [-s, o, c]]
    else:
        rows = [[c, -s, o], [s, c, o], [o, o, l]]
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


def from_euler(
    roll: Float[Array, ""] | float, pitch: Float[Array, ""] | float, yaw: Float[Array, ""] | float
) -> Float[Array, "3 3"]:
    r"""Rotation $R_z(\mathrm{yaw})\,R_y(\mathrm{pitch})\,R_x(\mathrm{roll})$ from radians.

    This is the convention used for paper B's "(1, 1, 5) degree in Euler angle" (and jaxlie's
    `from_rpy_radians`).
    """
    roll, pitch, yaw = jnp.asarray(roll, float), jnp.asarray(pitch, float), jnp.asarray(yaw, float)
    return _axis_rotation(yaw, 2) @ _axis_rotation(pitch, 1) @ _axis_rotation(roll, 0)


def to_euler(rotation: Float[Array, "3 3"]) -> Float[Array, "3"]:
    """(roll, pitch, yaw) radians with $R = R_z R_y R_x$ (inverse of `from_euler`, |pitch| < π/2)."""
    r = rotation
    pitch = jnp.arcsin(jnp.clip(-r[2, 0], -1.0, 1.0))
    roll = jnp.arctan2(r[2, 1], r[2, 2])
    yaw = jnp.arctan2(r[1, 0], r[0, 0])
    return jnp.stack([roll, pitch, yaw])
