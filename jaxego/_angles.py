"""Angles: wrapping to [-π, π) and a vectorisable `arctan2`."""

import math

import jax.numpy as jnp
from jaxtyping import Array, Float


def wrap_angle(theta: Float[Array, "..."]) -> Float[Array, "..."]:
    r"""Wrap angles to $[-\pi, \pi)$ (differentiable almost everywhere, slope 1)."""
    return jnp.mod(theta + jnp.pi, 2 * jnp.pi) - jnp.pi


_ATAN_CENTRES = 4  # reduction centres tan(iπ/16), i = 1..4 (and 0)


#: Taylor coefficients of atan(z) = z Σ_n (-1)^n z^{2n} / (2n + 1), |z| ≤ tan(π/32)
_ATAN_TAYLOR = tuple((-1) ** n / (2 * n + 1) for n in range(8))


def fast_arctan2(y: Float[Array, "..."], x: Float[Array, "..."]) -> Float[Array, "..."]:
    r"""`arctan2(y, x)` in $(-\pi, \pi]$ from vectorisable arithmetic only.

    XLA's CPU `atan2` is a scalar library call (~20 ns an element, the single most expensive
    operation of the predicted view); this is branch-free. With $l = \min(|x|, |y|)$,
    $h = \max(|x|, |y|)$ the octant angle $\arctan(l/h) \in [0, \pi/4]$ is reduced around the
    nearest $c_i = \tan(i\pi/16)$:
    $\arctan(l/h) = i\pi/16 + \arctan z$, $z = (l - c_i h)/(h + c_i l)$, $|z| \le \tan(\pi/32)$,
    where the 8-term Taylor series is exact to float64 rounding (truncation < 1e-17); the
    octant and quadrant follow from $|y| > |x|$, $x < 0$ and the sign of $y$. Error ≤ 2 ulp
    of π (float64 and float32; tested against NumPy, 1 ulp measured). $(0, 0) \mapsto 0$.
    """
    dtype = jnp.result_type(y, x)
    ax, ay = jnp.abs(x), jnp.abs(y)
    hi, lo = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    idx = jnp.zeros(jnp.shape(hi), dtype)
    centre = jnp.zeros(jnp.shape(hi), dtype)
    for i in range(1, _ATAN_CENTRES + 1):  # lo/hi above the midpoint tan((2i-1)π/32)
        above = lo > math.tan((2 * i - 1) * math.pi / 32) * hi
        idx = jnp.where(above, float(i), idx)
        centre = jnp.where(above, math.tan(i * math.pi / 16), centre)
    den = hi + centre * lo
    z = (lo - centre * hi) / jnp.where(den > 0, den, 1.0)
    z2 = z * z
    series = jnp.full(jnp.shape(z), _ATAN_TAYLOR[-1], dtype)
    for coef in _ATAN_TAYLOR[-2::-1]:
        series = series * z2 + coef
    octant = idx * (math.pi / 16) + z * series
    angle = jnp.where(ay > ax, 0.5 * math.pi - octant, octant)
    angle = jnp.where(x < 0, math.pi - angle, angle)
    return jnp.where(jnp.signbit(y), -angle, angle).astype(dtype)
