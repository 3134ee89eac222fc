r"""`FilterSettings`: how paper A's window filter fuses one step's observations.

One Module carries every setting of the update, so that `window_step`, `window_filter` and
`run_egomotion`'s `WindowFilter` method see the same ones (see `_window_filter` for the
filter itself):

- `observation_model` (static): `"se2"`, the exact EKF, or `"linear"`, the paper's $I/0$
  observation matrix after composing every match into an observation of the current slot.
- `fuse_odometry` (static): the odometry is one more observation of the newest motion.
- `match_correlation` ρ ∈ [0, 1): each of the m matches fused in a step has its covariance
  inflated by $1 + (m - 1)\rho$ (0: the paper's independent matches).
- `match_covariance_scales`: `(k + 1,)` positive factors on the covariances of the matches
  against scans $t - 1 - j$ (`None`: ones).
- `robust_dof` ν ∈ (0, ∞] and `robust_scale` c > 0: a Student-t update instead of the
  Gaussian one (`None`: the paper's Gaussian update); `robust_iterations` (static)
  reweighting passes.

The numbers are traced leaves (one compiled program serves every value, and gradients reach
them); `checked` validates them: a `ValueError` for concrete values, `eqx.error_if` when
traced.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from .._custom_types import ScalarLike

#: reweighting passes of the robust update (see `window_step`)
ROBUST_ITERATIONS = 1
OBSERVATION_MODELS = ("se2", "linear")


class FilterSettings(eqx.Module):
    """The window filter's update settings (module docs).

    Attributes:
        observation_model: static, `"se2"` (default) or `"linear"`.
        fuse_odometry: static, also fuse the odometry as an observation.
        match_correlation: ρ ∈ [0, 1) of the equicorrelated-match inflation.
        match_covariance_scales: `None`, or `(k + 1,)` positive factors on the match
            covariances (entry j: the match against scan t-1-j), e.g. from
            `fit_match_covariance_scales`.
        robust_dof: `None` (the Gaussian update), or ν ∈ (0, ∞] of the Student-t update
            (ν = ∞ is the Gaussian update in the same compiled program); fitted by
            `fit_innovation_t`.
        robust_scale: c > 0 of that update (the t scale matrix is c S).
        robust_iterations: static reweighting passes of the robust update (1: the weights
            of the stated innovations).

    Raises:
        ValueError: at construction, an unknown observation model, a non-bool
            `fuse_odometry` or a `robust_iterations` that is not a positive int.
    """

    observation_model: str = eqx.field(static=True, default="se2")
    fuse_odometry: bool = eqx.field(static=True, default=False)
    match_correlation: ScalarLike = 0.0
    match_covariance_scales: Float[ArrayLike, " k1"] | None = None
    robust_dof: ScalarLike | None = None
    robust_scale: ScalarLike = 1.0
    robust_iterations: int = eqx.field(static=True, default=ROBUST_ITERATIONS)

    def __check_init__(self):
        if self.observation_model not in OBSERVATION_MODELS:
            raise ValueError(f"observation_model must be one of {OBSERVATION_MODELS}, got "
                             f"{self.observation_model!r}")  # fmt: skip
        if not isinstance(self.fuse_odometry, bool):
            raise ValueError(f"fuse_odometry must be a bool, got {self.fuse_odometry!r}")
        it = self.robust_iterations
        if not isinstance(it, int) or isinstance(it, bool) or it < 1:
            raise ValueError(f"robust_iterations must be a positive int, got {it!r}")

    def checked(self, k: int, dtype=None) -> "FilterSettings":
        """These settings with their numbers validated for a window of `k` (see the module
        docs), as arrays of `dtype` where traced or given as arrays."""
        rho = check_match_correlation(self.match_correlation)
        scales = check_match_covariance_scales(self.match_covariance_scales, k)
        dof, scale = check_robust(self.robust_dof, self.robust_scale)
        if dof is not None and dtype is not None:  # arrays: one program serves every (ν, c)
            dof, scale = jnp.asarray(dof, dtype), jnp.asarray(scale, dtype)
        return FilterSettings(self.observation_model, self.fuse_odometry, rho, scales, dof,
                              scale, self.robust_iterations)  # fmt: skip


def check_match_correlation(rho):
    """ρ must lie in [0, 1): a `ValueError` for a concrete value, `eqx.error_if` when traced."""
    if isinstance(rho, jax.core.Tracer):
        bad = ~((rho >= 0) & (rho < 1))
        return eqx.error_if(rho, bad, "match_correlation must lie in [0, 1)")
    value = float(np.asarray(rho))
    if not 0.0 <= value < 1.0:
        raise ValueError(f"match_correlation must lie in [0, 1), got {value}")
    return rho


def check_match_covariance_scales(scales, k: int):
    """`(k + 1,)` positive finite factors (`None` stays `None`): a `ValueError` for the shape
    or for concrete bad values, `eqx.error_if` when traced."""
    if scales is None:
        return None
    scales = jnp.asarray(scales)
    if scales.shape != (k + 1,):
        raise ValueError(f"match_covariance_scales must have shape ({k + 1},), got {scales.shape}")
    bad = ~jnp.all(jnp.isfinite(scales) & (scales > 0))
    message = "match_covariance_scales must be positive and finite"
    if isinstance(scales, jax.core.Tracer):
        return eqx.error_if(scales, bad, message)
    if bool(bad):
        raise ValueError(f"{message}, got {np.asarray(scales)}")
    return scales


def check_robust(dof, scale):
    """ν ∈ (0, ∞] and c ∈ (0, ∞) of the Student-t update (`dof=None`: Gaussian, unchecked):
    a `ValueError` for concrete values, `eqx.error_if` when traced."""
    if dof is None:
        return None, scale
    message = "robust_dof must lie in (0, inf] and robust_scale in (0, inf)"
    if isinstance(dof, jax.core.Tracer) or isinstance(scale, jax.core.Tracer):
        d, c = jnp.asarray(dof), jnp.asarray(scale)
        bad = ~((d > 0) & ~jnp.isnan(d) & (c > 0) & jnp.isfinite(c))
        return eqx.error_if(d, bad, message), c
    d, c = float(np.asarray(dof)), float(np.asarray(scale))
    if not (d > 0 and c > 0 and np.isfinite(c)):
        raise ValueError(f"{message}, got {d} and {c}")
    return dof, scale
