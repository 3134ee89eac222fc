r"""The comparison methods of paper A, on the same kernel.

Both match the current profile against the last $K$ profiles at once, on one lattice placed
around the prior pose of the current scan in the frame of the *latest* previous scan
(index 0 of the stack). Previous scan $k$ sits at `previous_poses[k]` in that frame, so a
candidate $X$ is compared with it from $\ominus X_k \oplus X$ — positions rotate and shift,
θ offsets stay whole-bin shifts. The per-scan Diff are summed over the active scans; a
candidate is valid when it is valid against every active scan.

- `match_without_uncertainty` (paper A ref. [7]): the lattice pose minimising the summed Diff
  over the last 5 RPs. It estimates no covariance; the result carries the prior's (+ floor).
- `match_without_kalman_filter` (ref. [8]): pose and covariance from the response of the
  *summed* differences, $\exp(-\kappa_{eff}\sum_k\mathrm{Diff}_k)$, every match weighted alike.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._compiled import compiled
from ..sensors import AbstractSensorModel, RangeProfile
from ._checks import prepare
from ._evaluate import diff_sums
from ._lattice import LatticeShape, lattice_phase_offsets, lattice_positions
from ._match import MatchSolution, finish_match
from ._parameters import MatchParameters
from ._response import lattice_floor


def _summed_diff(
    current: RangeProfile,
    previous: RangeProfile,
    previous_poses: Float[Array, "num_previous 3"],
    previous_mask: Bool[Array, "num_previous"] | None,
    prior_mean,
    prior_cov,
    *,
    sensor: AbstractSensorModel,
    lattice_shape: LatticeShape,
    params: MatchParameters | None,
):
    previous_poses = jnp.asarray(previous_poses)
    if not isinstance(previous, RangeProfile) or previous.values.ndim != 2:
        raise ValueError(
            "previous must be a stack of profiles with values (num_previous, num_bearings)"
        )
    k = previous.values.shape[0]
    if previous_poses.shape != (k, 3):
        raise ValueError(
            f"previous_poses must have shape ({k}, 3) (one pose per previous profile), got "
            f"{previous_poses.shape}"
        )
    if previous_mask is None:
        previous_mask = jnp.ones((k,), dtype=bool)
    previous_mask = jnp.asarray(previous_mask)
    if previous_mask.shape != (k,) or previous_mask.dtype != jnp.bool_:
        raise ValueError(f"previous_mask must be bool of shape ({k},), got {previous_mask.shape}")
    params = MatchParameters.paper() if params is None else params
    current, previous, mean, cov, params, sensor, chunk, code = prepare(
        current,
        previous,
        prior_mean,
        prior_cov,
        lattice_shape,
        params,
        sensor,
        num_scans=k,
        previous_mask=previous_mask,
    )
    dtype = mean.dtype
    previous_poses = jnp.where(jnp.isfinite(previous_poses), previous_poses, 0.0).astype(dtype)
    lattice = lattice_positions(mean, cov, lattice_shape, bearing_step=current.bearing_step)
    positions = lattice.positions.reshape(-1, 2)
    floor = lattice_floor(lattice)

    def cell_cov(pose):  # the floor rotated into previous scan k's frame
        c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
        rot = (
            jnp.eye(3, dtype=dtype)
            .at[:2, :2]
            .set(jnp.stack([jnp.stack([c, s]), jnp.stack([-s, c])]))
        )
        return rot @ floor @ rot.T

    def per_scan(values, valid, pose):
        prev = RangeProfile(values, valid, previous.bearing_min, previous.bearing_step)
        c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
        rot = jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])
        local = (positions - pose[:2]) @ rot  # R(θ_k)^T (p - t_k), row vectors
        return diff_sums(
            current,
            prev,
            local,
            lattice.theta_centre - pose[2],
            n_theta=lattice_shape.n_theta,
            sensor=sensor,
            params=params,
            chunk_size=chunk,
            cell_covariance=cell_cov(pose) if params.cell_variance else None,
            phase_offsets=lattice_phase_offsets(lattice, lattice_shape),
        )

    sums, counts = jax.vmap(per_scan)(previous.values, previous.valid, previous_poses)
    shape = tuple(lattice_shape)
    valid_k = counts >= params.min_common_bearings
    diff_k = sums / jnp.maximum(counts, 1).astype(sums.dtype)
    active = previous_mask[:, None, None]
    valid = jnp.all(valid_k | ~active, axis=0) & jnp.any(previous_mask)
    diff = jnp.sum(jnp.where(active & valid_k, diff_k, 0.0), axis=0).reshape(shape)
    total_sums = jnp.sum(jnp.where(active, sums, 0.0), axis=0).reshape(shape)
    total = jnp.sum(jnp.where(active, counts, 0), axis=0, dtype=jnp.int32).reshape(shape)
    num_reference = jnp.sum(current.valid, dtype=jnp.int32) * jnp.sum(
        previous_mask, dtype=jnp.int32
    )
    return (
        diff,
        total_sums,
        total,
        valid.reshape(shape),
        num_reference,
        lattice,
        mean,
        cov,
        code,
        params,
    )


def _baseline(
    current, previous, previous_poses, prior_mean, prior_cov, *, sensor, lattice_shape, params,
    previous_mask, throw, moments,
) -> MatchSolution:  # fmt: skip
    diff, sums, counts, valid, n_ref, lattice, mean, cov, code, params = _summed_diff(
        current, previous, previous_poses, previous_mask, prior_mean, prior_cov, sensor=sensor,
        lattice_shape=lattice_shape, params=params,
    )  # fmt: skip
    return finish_match(
        diff, sums, counts, valid, n_ref, lattice, mean, cov, code, params,
        n_theta=lattice_shape.n_theta, moments=moments, throw=throw,
    )  # fmt: skip


@compiled
def match_without_uncertainty(
    current: RangeProfile,
    previous: RangeProfile,
    previous_poses: Float[Array, "num_previous 3"],
    prior_mean: Float[Array, "3"],
    prior_cov: Float[Array, "3 3"],
    *,
    sensor: AbstractSensorModel,
    lattice_shape: LatticeShape,
    params: MatchParameters | None = None,
    previous_mask: Bool[Array, "num_previous"] | None = None,
    throw: bool = True,
) -> MatchSolution:
    """Paper A's ref. [7]: the lattice pose minimising the sum of Diff over the last RPs.

    Args:
        current: profile $D_t$ `(M,)`.
        previous: stacked previous profiles `(K, M)`, index 0 the latest (paper: K = 5).
        previous_poses: `(K, 3)` pose of each previous scan in the latest one's frame
            (row 0 is the identity).
        prior_mean: dead-reckoning pose of the current scan in the latest previous frame.
        prior_cov: its covariance (sets the lattice).
        sensor: sensor model.
        lattice_shape: static lattice shape.
        params: matcher parameters (κ unused here; default `MatchParameters.paper()`, the
            method as the paper describes it; refinement and the split covariance do not
            apply).
        previous_mask: `(K,)` bool, inactive slots (a window not yet full) are skipped.
        throw: raise on a flagged result.

    Returns:
        `MatchSolution` whose `mean` is the minimising lattice pose, `diff` the summed Diff and
        `covariance` the prior's plus the lattice floor (the method has none of its own).
    """
    return _baseline(
        current, previous, previous_poses, prior_mean, prior_cov, sensor=sensor,
        lattice_shape=lattice_shape, params=params, previous_mask=previous_mask, throw=throw,
        moments=False,
    )  # fmt: skip


@compiled
def match_without_kalman_filter(
    current: RangeProfile,
    previous: RangeProfile,
    previous_poses: Float[Array, "num_previous 3"],
    prior_mean: Float[Array, "3"],
    prior_cov: Float[Array, "3 3"],
    *,
    sensor: AbstractSensorModel,
    lattice_shape: LatticeShape,
    params: MatchParameters | None = None,
    previous_mask: Bool[Array, "num_previous"] | None = None,
    throw: bool = True,
) -> MatchSolution:
    r"""Paper A's ref. [8]: pose and covariance from the response of the summed Diff.

    Arguments as `match_without_uncertainty`. With the `"likelihood"` κ rule, $N$ is the total
    number of bearings compared over all scans at the best cell.

    Returns:
        `MatchSolution` with the response-weighted mean and covariance of
        $\exp(-\kappa_{eff}\sum_k \mathrm{Diff}_k)$.
    """
    return _baseline(
        current, previous, previous_poses, prior_mean, prior_cov, sensor=sensor,
        lattice_shape=lattice_shape, params=params, previous_mask=previous_mask, throw=throw,
        moments=True,
    )  # fmt: skip
