r"""Range-profile sensor models: how a range $r$ becomes a measurement $D$, and its noise.

Paper A (§A1) measures a range profile with an omnidirectional stereo rig, whose measurement
is the disparity $D = b f / r$ with a constant disparity noise $\sigma_D$ (1 px, quantisation);
a laser scanner is the same object with the identity measurement $D = r$ and its own
$\sigma_r$. Both are final `AbstractSensorModel`s; every field is a traced array, so a loss
can be differentiated with respect to $\sigma_D$ (or $b$, $f$).

Units follow the user's: with the presets (millimetres) ranges are in mm and disparities in
pixels.
"""

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float


def _as_float(x) -> Float[Array, ""]:
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def _check_parameter(owner: str, name: str, value) -> None:
    """A sensor parameter is a scalar, and (when concrete) finite and positive."""
    if jnp.ndim(value) != 0:
        raise ValueError(f"{owner}.{name} must be a scalar, got shape {jnp.shape(value)}")
    if isinstance(value, jax.core.Tracer):  # built inside jit/grad: checked by the caller
        return
    v = float(np.asarray(value))
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"{owner}.{name} must be finite and positive, got {v}")


class AbstractSensorModel(eqx.Module):
    """Measurement model of a range-profile sensor.

    Subclasses define `range_to_measurement`, `measurement_to_range` (its inverse) and
    `measurement_variance`. All three act elementwise and broadcast.
    """

    @abc.abstractmethod
    def range_to_measurement(self, ranges: Float[Array, "..."]) -> Float[Array, "..."]:
        """Measurement $D(r)$ of an obstacle at range $r$ (> 0)."""

    @abc.abstractmethod
    def measurement_to_range(self, measurements: Float[Array, "..."]) -> Float[Array, "..."]:
        """Range $r(D)$ of a measurement (> 0), the inverse of `range_to_measurement`."""

    @abc.abstractmethod
    def measurement_variance(self, measurements: Float[Array, "..."]) -> Float[Array, "..."]:
        r"""Variance $\sigma_D^2$ of a measurement (same shape as `measurements`)."""


class OmniStereoSensor(AbstractSensorModel):
    r"""Omnidirectional stereo: disparity $D = b f / r$, constant disparity noise $\sigma_D$.

    Attributes:
        baseline: stereo baseline $b$ (length unit, e.g. mm).
        focal: panoramic focal length $f$ (pixels).
        sigma: disparity standard deviation $\sigma_D$ (pixels; paper A: 1).

    References:
        Paper A, §III-A and §III-C ("$\sigma_{D}^2 = 1$ as the quantization error").
    """

    baseline: Float[Array, ""]
    focal: Float[Array, ""]
    sigma: Float[Array, ""]

    def __init__(
        self,
        baseline: float | Float[ArrayLike, ""],
        focal: float | Float[ArrayLike, ""],
        sigma: float | Float[ArrayLike, ""] = 1.0,
    ):
        self.baseline = _as_float(baseline)
        self.focal = _as_float(focal)
        self.sigma = _as_float(sigma)

    def __check_init__(self):
        for name in ("baseline", "focal", "sigma"):
            _check_parameter("OmniStereoSensor", name, getattr(self, name))

    def range_to_measurement(self, ranges: Float[Array, "..."]) -> Float[Array, "..."]:
        """$D = b f / r$."""
        return self.baseline * self.focal / ranges

    def measurement_to_range(self, measurements: Float[Array, "..."]) -> Float[Array, "..."]:
        """$r = b f / D$."""
        return self.baseline * self.focal / measurements

    def measurement_variance(self, measurements: Float[Array, "..."]) -> Float[Array, "..."]:
        r"""$\sigma_D^2$, independent of the disparity."""
        return jnp.broadcast_to(self.sigma**2, jnp.shape(measurements)).astype(
            jnp.result_type(measurements)
        )


class LaserSensor(AbstractSensorModel):
    r"""Laser range finder: identity measurement $D = r$, constant range noise $\sigma_r$.

    Attributes:
        sigma: range standard deviation (length unit; e.g. 10 mm for a SICK LMS).
    """

    sigma: Float[Array, ""]

    def __init__(self, sigma: float | Float[ArrayLike, ""]):
        self.sigma = _as_float(sigma)

    def __check_init__(self):
        _check_parameter("LaserSensor", "sigma", self.sigma)

    def range_to_measurement(self, ranges: Float[Array, "..."]) -> Float[Array, "..."]:
        """$D = r$."""
        return ranges

    def measurement_to_range(self, measurements: Float[Array, "..."]) -> Float[Array, "..."]:
        """$r = D$."""
        return measurements

    def measurement_variance(self, measurements: Float[Array, "..."]) -> Float[Array, "..."]:
        r"""$\sigma_r^2$, independent of the range."""
        return jnp.broadcast_to(self.sigma**2, jnp.shape(measurements)).astype(
            jnp.result_type(measurements)
        )


def paper_a_omnistereo() -> OmniStereoSensor:
    r"""The omnidirectional stereo preset used by jaxego's paper A simulations (mm, px).

    Paper A does not print its rig's baseline or panoramic focal length; we take
    $b = 150$ mm and $f = 300$ px, which give a disparity of 22.5 px at 2 m and a range
    standard deviation $r^2\sigma_D/(bf)$ of 89 mm at 2 m and 356 mm at 4 m with
    $\sigma_D = 1$ px: the order of the paper's reported errors (Table I, 100–300 mm).
    """
    return OmniStereoSensor(baseline=150.0, focal=300.0, sigma=1.0)
