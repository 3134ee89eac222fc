"""The scan matcher's boundary checks (static, they raise) and input hygiene (traced, they
flag the result and substitute finite stand-ins)."""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._linalg import is_psd3
from .._results import RESULTS
from ..sensors import AbstractSensorModel, RangeProfile
from ._lattice import LatticeShape
from ._parameters import MatchParameters, sanitize_parameters


def check_profiles(current: RangeProfile, previous: RangeProfile, *, batched: bool) -> None:
    """Static checks: one current profile, previous profile(s) on the same bearing grid."""
    if not isinstance(current, RangeProfile) or not isinstance(previous, RangeProfile):
        raise ValueError("current and previous must be RangeProfile instances")
    if current.values.ndim != 1:
        raise ValueError(
            f"current profile must have shape (num_bearings,), got {current.values.shape}; "
            "batch with jax.vmap"
        )
    want = 2 if batched else 1
    if previous.values.ndim != want:
        shape = "(num_previous, num_bearings)" if batched else "(num_bearings,)"
        raise ValueError(f"previous profile must have shape {shape}, got {previous.values.shape}")
    if not current.same_grid(previous):
        raise ValueError(
            "current and previous range profiles have different bearing grids: "
            f"(M={current.num_bearings}, φ_min={current.bearing_min}, Δφ={current.bearing_step}) "
            f"vs (M={previous.num_bearings}, φ_min={previous.bearing_min}, "
            f"Δφ={previous.bearing_step})"
        )


def check_prior(prior_mean, prior_cov) -> tuple[Float[Array, "3"], Float[Array, "3 3"]]:
    """Static shape/dtype checks of the prior; returns them as float arrays."""
    prior_mean, prior_cov = jnp.asarray(prior_mean), jnp.asarray(prior_cov)
    if prior_mean.shape != (3,):
        raise ValueError(f"prior_mean must have shape (3,), got {prior_mean.shape}")
    if prior_cov.shape != (3, 3):
        raise ValueError(f"prior_cov must have shape (3, 3), got {prior_cov.shape}")
    for name, x in (("prior_mean", prior_mean), ("prior_cov", prior_cov)):
        if not jnp.issubdtype(x.dtype, jnp.floating):
            raise ValueError(f"{name} must be floating point, got {x.dtype}")
    return prior_mean, prior_cov


def check_lattice(
    shape: LatticeShape, num_bearings: int, params: MatchParameters, itemsize: int, num_scans=1
) -> int:
    """Static checks of the lattice against the grid and the memory budget; returns the
    number of positions per `lax.map` chunk.
    """
    if not isinstance(shape, LatticeShape):
        raise ValueError(f"lattice_shape must be a LatticeShape (see plan_lattice), got {shape!r}")
    if shape.n_theta > num_bearings:
        raise ValueError(
            f"n_theta={shape.n_theta} exceeds the {num_bearings} bearings of the profiles"
        )
    # outputs: diff, response (float), counts (int32), mask, per scan during the reduction
    out_bytes = shape.num_cells * (2 * itemsize + 5) * num_scans
    per_position = shape.num_thetas * num_bearings * itemsize * 8 + num_bearings * itemsize * 40
    budget = params.memory_budget_bytes
    if out_bytes + per_position > budget:
        raise ValueError(
            f"a {shape.n_u}×{shape.n_v}×{shape.n_theta} lattice over {num_bearings} bearings needs "
            f"≥ {(out_bytes + per_position) / 2**20:.1f} MiB, over memory_budget_bytes="
            f"{budget / 2**20:.1f} MiB"
        )
    if params.chunk_size is not None:
        return min(params.chunk_size, shape.num_positions)
    # within the budget, at most 32 positions per step: larger chunks leave the CPU caches
    fit = (budget - out_bytes) // (per_position * num_scans)
    return max(1, min(shape.num_positions, 32, fit))


def sanitize_profile(
    profile: RangeProfile, min_bearings: int, active: Bool[Array, "*batch"] | None = None
) -> tuple[RangeProfile, RESULTS]:
    """Mask readings that are not finite or not positive; flag them and too-sparse profiles
    (among the `active` ones of a stack).
    """
    v = profile.values
    good = jnp.isfinite(v) & (v > 0)
    bad = profile.valid & ~good
    valid = profile.valid & good
    values = jnp.where(valid, v, 1.0)
    count = jnp.sum(valid, axis=-1)
    if active is None:
        active = jnp.ones(count.shape, dtype=bool)
    result = RESULTS.where(
        jnp.any(bad & active[..., None]), RESULTS.invalid_measurement, RESULTS.successful
    )
    few = jnp.any((count < min_bearings) & active)
    result = RESULTS.where((result == RESULTS.successful) & few, RESULTS.too_few_bearings, result)
    clean = RangeProfile(values, valid, profile.bearing_min, profile.bearing_step)
    return clean, result


def sanitize_prior(
    prior_mean: Float[Array, "3"],
    prior_cov: Float[Array, "3 3"],
    *,
    spacing: float | None,
    bearing_step: float,
) -> tuple[Float[Array, "3"], Float[Array, "3 3"], RESULTS]:
    """Replace a non-finite / non-PSD prior by a harmless stand-in (the lattice's cell, or a
    unit one) and flag it."""
    finite = jnp.all(jnp.isfinite(prior_mean)) & jnp.all(jnp.isfinite(prior_cov))
    safe_cov = jnp.where(jnp.isfinite(prior_cov), prior_cov, 0.0)
    ok = finite & is_psd3(safe_cov)
    dtype = prior_cov.dtype
    cell = 1.0 if spacing is None else spacing
    stand_in = jnp.diag(jnp.asarray([cell**2, cell**2, bearing_step**2], dtype))
    mean = jnp.where(ok, prior_mean, jnp.where(jnp.isfinite(prior_mean), prior_mean, 0.0))
    cov = jnp.where(ok, 0.5 * (safe_cov + safe_cov.T), stand_in)
    return mean, cov, RESULTS.where(ok, RESULTS.successful, RESULTS.invalid_prior)


def sanitize_sensor(sensor: AbstractSensorModel) -> tuple[AbstractSensorModel, RESULTS]:
    """Inside `jit`: a sensor whose parameters (all positive quantities) are not all finite
    and > 0 is replaced by one with unit parameters and flagged `invalid_sensor`."""
    if not isinstance(sensor, AbstractSensorModel):
        raise ValueError(f"sensor must be an AbstractSensorModel, got {type(sensor).__name__}")
    leaves = jax.tree_util.tree_leaves(sensor)
    ok = jnp.ones((), bool)
    for x in leaves:
        ok = ok & jnp.all(jnp.isfinite(x) & (x > 0))
    clean = jax.tree_util.tree_map(lambda x: jnp.where(ok, x, jnp.ones_like(x)), sensor)
    return clean, RESULTS.where(ok, RESULTS.successful, RESULTS.invalid_sensor)


def first_failure(*codes: RESULTS) -> RESULTS:
    """The first code that is not `successful` (else `successful`)."""
    out = codes[0]
    for c in codes[1:]:
        out = RESULTS.where(out == RESULTS.successful, c, out)
    return out


def prepare(
    current: RangeProfile,
    previous: RangeProfile,
    prior_mean,
    prior_cov,
    lattice_shape: LatticeShape,
    params: MatchParameters | None,
    sensor: AbstractSensorModel,
    *,
    num_scans: int | None = None,
    previous_mask: Bool[Array, "num_previous"] | None = None,
):
    """Boundary checks + hygiene shared by `scan_match` (`num_scans=None`: one previous
    profile `(M,)`) and the baselines (`num_scans=K`: a stack `(K, M)`).

    Returns `(current, previous, mean, cov, params, sensor, chunk, code)`: the sanitised
    inputs, the parameters cast to the profiles' dtype, positions per chunk and the first
    input flag.
    """
    check_profiles(current, previous, batched=num_scans is not None)
    num_scans = 1 if num_scans is None else num_scans
    prior_mean, prior_cov = check_prior(prior_mean, prior_cov)
    dtype = jnp.result_type(current.values.dtype, prior_mean.dtype)
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"range profiles must be floating point, got {dtype}")
    if params is None:
        params = MatchParameters()
    elif not isinstance(params, MatchParameters):
        raise ValueError(f"params must be MatchParameters, got {type(params).__name__}")
    params = params.astype(dtype)
    params, params_ok = sanitize_parameters(params)  # traced values outside their domain
    code_params = RESULTS.where(params_ok, RESULTS.successful, RESULTS.invalid_parameters)
    chunk = check_lattice(
        lattice_shape, current.num_bearings, params, jnp.dtype(dtype).itemsize, num_scans
    )
    cast = lambda p: RangeProfile(p.values.astype(dtype), p.valid, p.bearing_min, p.bearing_step)
    current, code_c = sanitize_profile(cast(current), params.min_common_bearings)
    previous, code_p = sanitize_profile(cast(previous), params.min_common_bearings, previous_mask)
    mean, cov, code_prior = sanitize_prior(
        prior_mean.astype(dtype),
        prior_cov.astype(dtype),
        spacing=lattice_shape.spacing,
        bearing_step=current.bearing_step,
    )
    sensor, code_sensor = sanitize_sensor(sensor)
    code = first_failure(code_params, code_sensor, code_prior, code_c, code_p)
    return current, previous, mean, cov, params, sensor, chunk, code
