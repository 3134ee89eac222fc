r"""Range profiles (paper A §A1): one measurement per bearing, with a validity mask.

A range profile holds measurements $D[j]$ at bearings $\phi_j = \phi_{min} + j\,\Delta\phi$
(robot frame, counter-clockwise, radians), $j = 0..M-1$, over a full circle
($M\Delta\phi = 2\pi$; the omnidirectional stereo of paper A) or a field of view (a laser
scan of 180 beams over 180°). The measurement is whatever the sensor model measures
(disparity for `OmniStereoSensor`, range for `LaserSensor`). Missing readings are `False` in
`valid`; their values are never read (any finite filler is harmless).

The bearing grid ($\phi_{min}$, $\Delta\phi$, $M$) is static: it is a property of the sensor,
it fixes shapes, and a θ candidate of the scan matcher is a whole-bin shift of it.
"""

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from ._models import AbstractSensorModel

#: relative tolerance for two bearing grids to count as equal / a grid as a full circle
_GRID_RTOL = 1e-9


class RangeProfile(eqx.Module):
    r"""A range profile: measurements per bearing plus a validity mask.

    Attributes:
        values: measurements `(..., M)` (disparity or range, per the sensor model).
        valid: `(..., M)` bool, `True` where a reading exists.
        bearing_min: $\phi_{min}$, bearing of index 0 (rad, static).
        bearing_step: $\Delta\phi > 0$ (rad, static).

    Leading axes are allowed (a stack of profiles for `vmap`); the grid is shared.
    """

    values: Float[Array, "*batch num_bearings"]
    valid: Bool[Array, "*batch num_bearings"]
    bearing_min: float = eqx.field(static=True)
    bearing_step: float = eqx.field(static=True)

    def __init__(
        self,
        values: Float[ArrayLike, "*batch num_bearings"],
        valid: Bool[ArrayLike, "*batch num_bearings"] | None = None,
        bearing_min: float = -math.pi,
        bearing_step: float | None = None,
    ):
        values = jnp.asarray(values)
        if not jnp.issubdtype(values.dtype, jnp.floating):
            values = values.astype(jnp.result_type(float))
        if valid is None:
            valid = jnp.isfinite(values) & (values > 0)
        self.values = values
        self.valid = jnp.asarray(valid)
        self.bearing_min = float(bearing_min)
        if bearing_step is None:  # default: a full circle
            bearing_step = 2 * math.pi / values.shape[-1] if values.ndim else 1.0
        self.bearing_step = float(bearing_step)

    def __check_init__(self):
        if self.values.ndim < 1:
            raise ValueError("RangeProfile.values must have shape (..., num_bearings)")
        if self.values.shape[-1] < 2:
            raise ValueError(f"a range profile needs >= 2 bearings, got {self.values.shape[-1]}")
        if self.valid.shape != self.values.shape:
            raise ValueError(
                f"RangeProfile.valid has shape {self.valid.shape}, expected {self.values.shape}"
            )
        if self.valid.dtype != jnp.bool_:
            raise ValueError(f"RangeProfile.valid must be bool, got {self.valid.dtype}")
        if not (self.bearing_step > 0 and math.isfinite(self.bearing_step)):
            raise ValueError(f"bearing_step must be positive, got {self.bearing_step}")
        span = self.num_bearings * self.bearing_step
        if span > 2 * math.pi * (1 + _GRID_RTOL):
            raise ValueError(
                f"{self.num_bearings} bearings of {self.bearing_step} rad span {span:.6f} rad > 2π"
            )

    @property
    def num_bearings(self) -> int:
        """$M$ (static)."""
        return self.values.shape[-1]

    @property
    def is_full_circle(self) -> bool:
        r"""Whether the bearings wrap around ($M\Delta\phi = 2\pi$, static)."""
        span = self.num_bearings * self.bearing_step
        return abs(span - 2 * math.pi) <= 2 * math.pi * _GRID_RTOL

    @property
    def host_bearings(self) -> np.ndarray:
        r"""$\phi_j = \phi_{min} + j\Delta\phi$ (rad) as a NumPy float64 array.

        A host constant, e.g. for directions computed once at trace time.
        """
        return self.bearing_min + np.arange(self.num_bearings) * self.bearing_step

    @property
    def bearings(self) -> Float[Array, "num_bearings"]:
        r"""$\phi_j = \phi_{min} + j\Delta\phi$ (rad)."""
        return jnp.asarray(self.host_bearings, dtype=self.values.dtype)

    def same_grid(self, other: "RangeProfile") -> bool:
        """Whether `other` has the same bearing grid (static comparison)."""
        scale = max(abs(self.bearing_step), 1e-300)
        return (
            self.num_bearings == other.num_bearings
            and abs(self.bearing_step - other.bearing_step) <= _GRID_RTOL * scale
            and abs(self.bearing_min - other.bearing_min) <= 1e-9
        )

    def ranges(self, sensor: AbstractSensorModel) -> Float[Array, "*batch num_bearings"]:
        """Ranges of the readings (invalid bearings give a harmless finite 1)."""
        safe = jnp.where(self.valid, self.values, 1.0)
        return jnp.where(self.valid, sensor.measurement_to_range(safe), 1.0)

    @classmethod
    def from_ranges(
        cls,
        ranges: Float[ArrayLike, "*batch num_bearings"],
        sensor: AbstractSensorModel,
        *,
        bearing_min: float = -math.pi,
        bearing_step: float | None = None,
        valid: Bool[ArrayLike, "*batch num_bearings"] | None = None,
        max_range: float = math.inf,
    ) -> "RangeProfile":
        """Build a profile from ranges; readings that are non-finite, ≤ 0 or beyond
        `max_range` (laser "no return" codes) are marked invalid.

        Args:
            ranges: `(..., M)` ranges in the sensor's length unit.
            sensor: converts ranges to measurements.
            bearing_min: bearing of index 0 (rad).
            bearing_step: bearing spacing (rad); default a full circle.
            valid: optional extra mask (AND-ed with the range checks).
            max_range: readings at or beyond this range are invalid.

        Returns:
            The range profile of measurements `sensor.range_to_measurement(ranges)`.
        """
        ranges = jnp.asarray(ranges)
        if not jnp.issubdtype(ranges.dtype, jnp.floating):
            ranges = ranges.astype(jnp.result_type(float))
        ok = jnp.isfinite(ranges) & (ranges > 0) & (ranges < max_range)
        if valid is not None:
            ok = ok & jnp.asarray(valid)
        values = jnp.where(ok, sensor.range_to_measurement(jnp.where(ok, ranges, 1.0)), 1.0)
        return cls(values, ok, bearing_min=bearing_min, bearing_step=bearing_step)
