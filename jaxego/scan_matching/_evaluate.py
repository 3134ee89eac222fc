r"""One lattice pass of the scan matcher: the clipped-difference sums of every candidate
(paper A eqs. 7–8) and the response energy they give (eq. 9).

For each (x, y) candidate the predicted view of the previous profile is built once (O(M))
and compared with the current profile under every θ shift (O(n_θ M)); positions are processed
in chunks with `lax.map` so that memory stays bounded. `evaluate_lattice` evaluates every
cell; `evaluate_coarse_to_fine` only the region that holds the response (`_search.py`).
"""


import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .._fusion import materialize, materialize_differentiable
from .._results import RESULTS
from ..sensors import AbstractSensorModel, RangeProfile
from ._lattice import Lattice, LatticeShape, lattice_phase_offsets, lattice_positions
from ._parameters import MatchParameters
from ._predicted_view import predicted_view
from ._response import (
    chi2_threshold,
    lattice_floor,
    response_weights,
    shifted_differences,
    strided_differences,
)
from ._search import CoarseToFine, block_grid, region_border, select_blocks, unresolved_code


class LatticeDiff(eqx.Module):
    r"""Everything of one lattice pass that does not depend on κ (`scan_match_diff`).

    The response $\exp(-\kappa_{eff}\mathrm{Diff})$ is the only place κ enters one lattice
    pass, so the lattice is evaluated once and `match_response` turns it into a `MatchSolution`
    for any κ (a calibration sweep over κ costs one lattice evaluation).
    Every other setting (the χ² level that clipped the sums, the minimum bearings, the κ rule)
    is the evaluation's, kept in `params`.

    Attributes:
        diff: `(n_u, n_v, num_thetas)` mean clipped difference per candidate.
        sums: `(n_u, n_v, num_thetas)` clipped-difference sums.
        counts: `(n_u, n_v, num_thetas)` common bearings.
        valid: `(n_u, n_v, num_thetas)` evaluated, with enough common bearings.
        evaluated: `(n_u, n_v, num_thetas)` the cells evaluated (all, but for the
            coarse-to-fine search).
        cells_evaluated: cell evaluations done, coarse and fallback ones included.
        num_reference: valid bearings of the current profile.
        lattice: the traced `Lattice`.
        prior_mean, prior_cov: the sanitised prior (the fallback of a flagged match).
        code: the input checks' result code.
        params: the `MatchParameters` of the evaluation (cast to its dtype).
        n_theta: static, the lattice's whole-bin θ shifts.
    """

    diff: Float[Array, "n_u n_v num_thetas"]
    sums: Float[Array, "n_u n_v num_thetas"]
    counts: Int[Array, "n_u n_v num_thetas"]
    valid: Bool[Array, "n_u n_v num_thetas"]
    evaluated: Bool[Array, "n_u n_v num_thetas"]
    cells_evaluated: Int[Array, ""]
    num_reference: Int[Array, ""]
    lattice: Lattice
    prior_mean: Float[Array, "3"]
    prior_cov: Float[Array, "3 3"]
    code: RESULTS
    params: MatchParameters
    n_theta: int = eqx.field(static=True, default=1)


def diff_sums(
    current: RangeProfile,
    previous: RangeProfile,
    positions: Float[Array, "num_positions 2"],
    theta_centre: Float[Array, ""],
    *,
    n_theta: int,
    sensor: AbstractSensorModel,
    params: MatchParameters,
    chunk_size: int,
    cell_covariance: Float[Array, "3 3"] | None = None,
    phase_offsets: Float[Array, " phases"] | None = None,
    shifts: tuple[int, ...] | None = None,
    first_shift: Int[Array, " num_positions"] | None = None,
    num_shifts: int | None = None,
) -> tuple[Float[Array, "num_positions num_thetas"], Int[Array, "num_positions num_thetas"]]:
    """Clipped-difference sums and common-bearing counts over a lattice (one previous RP).

    `positions`, `theta_centre` and `cell_covariance` are in the previous profile's frame.
    `phase_offsets` (rad, default one phase at 0): one predicted view per phase, each
    shifted by `n_theta` whole bins; the outputs interleave them as `(shift, phase)`.
    Only some shifts (indices in `[0, n_theta)`): the static `shifts` for every position,
    or `num_shifts` consecutive ones from each position's traced `first_shift`.
    """
    if phase_offsets is None:
        phase_offsets = jnp.zeros((1,), theta_centre.dtype)
    tau = chi2_threshold(params.chi2_level)
    cur_var = sensor.measurement_variance(current.values)

    def one_view(pos, theta, first):
        view = predicted_view(
            previous,
            pos,
            theta,
            sensor=sensor,
            max_gap=params.max_gap,
            gap_ratio=params.gap_ratio,
            cell_covariance=cell_covariance,
            max_hole_bins=params.max_hole_bins,
        )
        values, variance, valid = view.values, view.variance, view.valid
        if n_theta > 1:
            values, variance = materialize_differentiable((values, variance))
            valid = materialize(valid)
        args = (current.values, cur_var, current.valid, values, variance, valid)
        kw = dict(n_theta=n_theta, circular=current.is_full_circle, tau=tau,
                  softness=params.clip_softness)  # fmt: skip
        if shifts is not None:
            return strided_differences(*args, shifts=shifts, **kw)
        return shifted_differences(*args, first_shift=first, num_shifts=num_shifts, **kw)

    def one_position(item):
        pos, first = item
        # the phases' views as one batch (vmap), not one set of kernels each (a Python loop
        # over the phases)
        sums, counts = jax.vmap(lambda ph: one_view(pos, theta_centre + ph, first))(phase_offsets)
        return sums.T.reshape(-1), counts.T.reshape(-1)

    firsts = first_shift
    if firsts is None:
        firsts = jnp.zeros(positions.shape[:1], jnp.int32)
    fn = one_position
    if first_shift is None:
        fn = lambda item: one_position((item[0], None))  # noqa: E731
    return jax.lax.map(fn, (positions, firsts), batch_size=chunk_size)


def clipped_chi2_mean(tau: Float[Array, ""]) -> Float[Array, ""]:
    r"""$\bar e = E[\min(\chi^2_1, \tau)] = F_3(\tau) + \tau(1 - F_1(\tau))$ (uses
    $x f_1(x) = f_3(x)$), the expected clipped difference of a correctly predicted bearing.
    """
    half = 0.5 * tau
    f1 = jax.scipy.special.erf(jnp.sqrt(half))
    f3 = f1 - jnp.sqrt(2.0 * tau / jnp.pi) * jnp.exp(-half)
    return f3 + tau * (1.0 - f1)


def response_energy(
    diff: Float[Array, "..."],
    sums: Float[Array, "..."],
    counts: Int[Array, "..."],
    num_reference: Int[Array, ""],
    params: MatchParameters,
    kappa: Float[Array, ""] | None = None,
) -> Float[Array, "..."]:
    r"""$-\log r$ of every cell.

    - `"paper"`: $\kappa\,\mathrm{Diff}$ (eq. 9).
    - `"likelihood"`: $\frac\kappa2\left[\sum_\phi \min(d, \tau) + (N_{ref} - N)\bar e\right]$,
      the negative log-likelihood of independent clipped $\chi^2(1)$ differences, where a
      bearing the candidate cannot compare ($N_{ref}$ = valid current bearings, $N$ those
      compared) costs the expected clipped difference $\bar e$ — so a candidate is not
      rewarded for losing bearings (with the mean Diff it is).

    `kappa` (default `params.kappa`) is the κ used, e.g. a tempered one.
    """
    kappa = params.kappa if kappa is None else kappa
    if params.kappa_rule == "likelihood":
        tau = chi2_threshold(params.chi2_level)
        missing = (num_reference - counts).astype(sums.dtype)
        return 0.5 * kappa * (sums + missing * clipped_chi2_mean(tau))
    return kappa * diff


def evaluate_lattice(
    current: RangeProfile,
    previous: RangeProfile,
    mean: Float[Array, "3"],
    cov: Float[Array, "3 3"],
    code: RESULTS,
    lattice_shape: LatticeShape,
    *,
    theta_scaled: bool,
    sensor: AbstractSensorModel,
    params: MatchParameters,
    chunk: int,
) -> LatticeDiff:
    """The lattice of `lattice_shape` placed around `(mean, cov)`, and the Diff of every cell
    (sanitised inputs, see `_checks.prepare`)."""
    lattice = lattice_positions(
        mean, cov, lattice_shape, bearing_step=current.bearing_step, theta_scaled=theta_scaled
    )
    sums, counts = diff_sums(
        current,
        previous,
        lattice.positions.reshape(-1, 2),
        lattice.theta_centre,
        n_theta=lattice_shape.n_theta,
        sensor=sensor,
        params=params,
        chunk_size=chunk,
        cell_covariance=lattice_floor(lattice) if params.cell_variance else None,
        phase_offsets=lattice_phase_offsets(lattice, lattice_shape),
    )
    shape = tuple(lattice_shape)
    diff = (sums / jnp.maximum(counts, 1).astype(sums.dtype)).reshape(shape)
    sums, counts = sums.reshape(shape), counts.reshape(shape)
    valid = counts >= params.min_common_bearings
    num_reference = jnp.sum(current.valid, dtype=jnp.int32)
    evaluated = jnp.ones(shape, bool)
    cells = jnp.asarray(lattice_shape.num_cells, jnp.int32)
    return LatticeDiff(diff, sums, counts, valid, evaluated, cells, num_reference, lattice, mean,
                       cov, code, params, lattice_shape.n_theta)  # fmt: skip


def evaluate_coarse_to_fine(
    current: RangeProfile,
    previous: RangeProfile,
    mean: Float[Array, "3"],
    cov: Float[Array, "3 3"],
    code: RESULTS,
    lattice_shape: LatticeShape,
    *,
    sensor: AbstractSensorModel,
    params: MatchParameters,
    chunk: int,
    search: CoarseToFine,
) -> LatticeDiff:
    """`evaluate_lattice`'s answer from the region of the lattice that holds the response
    (`_search.py`): the coarse blocks, the fine cells of the best `search.max_blocks`, the
    verification and its fallback. Cells left out are not `evaluated` (nor `valid`)."""
    lattice = lattice_positions(mean, cov, lattice_shape, bearing_step=current.bearing_step)
    n_u, n_v, n_theta, phases = (lattice_shape.n_u, lattice_shape.n_v, lattice_shape.n_theta,
                                 lattice_shape.theta_phases)  # fmt: skip
    grid = block_grid(n_u, n_v, n_theta, search.block)
    bu, bv, bs = grid.sizes
    dtype = mean.dtype
    num_reference = jnp.sum(current.valid, dtype=jnp.int32)
    common = dict(n_theta=n_theta, sensor=sensor, params=params, chunk_size=chunk)

    # 1. coarse: each block's centre cell, the block's extent as cell variance
    positions = lattice.positions[grid.centres(0)][:, grid.centres(1)].reshape(-1, 2)
    extent = lattice.steps * jnp.asarray([bu, bv], dtype)
    block_cov = jnp.zeros((3, 3), dtype).at[:2, :2].set(
        lattice.axes @ jnp.diag(extent**2 / 12.0) @ lattice.axes.T
    )
    block_cov = block_cov.at[2, 2].set((bs * current.bearing_step) ** 2 / 12.0)
    sums, counts = diff_sums(current, previous, positions, lattice.theta_centre,
                             cell_covariance=block_cov, phase_offsets=jnp.zeros((1,), dtype),
                             shifts=tuple(int(c) for c in grid.centres(2)), **common)  # fmt: skip
    diff = sums / jnp.maximum(counts, 1).astype(sums.dtype)
    energy = response_energy(diff, sums, counts, num_reference, params)
    scores = jnp.where(counts >= params.min_common_bearings, energy, jnp.inf).reshape(grid.counts)

    # 2. fine: every cell of the best blocks (a block past the lattice's end is moved inside)
    index, enough = select_blocks(scores, search.max_blocks, search.tolerance)
    k = index.shape[0]
    ib = jnp.unravel_index(index, grid.counts)
    u0, v0, s0 = (jnp.minimum(i * b, n - b).astype(jnp.int32)
                  for i, b, n in zip(ib, grid.sizes, grid.lattice))  # fmt: skip
    uu = u0[:, None, None] + jnp.arange(bu, dtype=jnp.int32)[None, :, None]
    vv = v0[:, None, None] + jnp.arange(bv, dtype=jnp.int32)[None, None, :]
    uu, vv = jnp.broadcast_to(uu, (k, bu, bv)), jnp.broadcast_to(vv, (k, bu, bv))
    fine_pos = lattice.positions[uu, vv].reshape(-1, 2)
    first = jnp.repeat(s0, bu * bv)
    sums, counts = diff_sums(current, previous, fine_pos, lattice.theta_centre,
                             cell_covariance=lattice_floor(lattice) if params.cell_variance
                             else None, phase_offsets=lattice_phase_offsets(lattice, lattice_shape),
                             first_shift=first, num_shifts=bs, **common)  # fmt: skip
    ss = s0[:, None] + jnp.arange(bs, dtype=jnp.int32)[None, :]
    at = (uu[:, :, :, None, None], vv[:, :, :, None, None], ss[:, None, None, :, None],
          jnp.arange(phases, dtype=jnp.int32)[None, None, None, None, :])  # fmt: skip
    cells = (n_u, n_v, n_theta, phases)
    block = (k, bu, bv, bs, phases)
    full_sums = jnp.zeros(cells, sums.dtype).at[at].set(sums.reshape(block))
    full_counts = jnp.zeros(cells, counts.dtype).at[at].set(counts.reshape(block))
    evaluated = jnp.zeros(cells, bool).at[at].set(True)
    shape = tuple(lattice_shape)
    full_sums, full_counts, evaluated = (a.reshape(shape) for a in (full_sums, full_counts,
                                                                    evaluated))  # fmt: skip
    diff = (full_sums / jnp.maximum(full_counts, 1).astype(full_sums.dtype))
    valid = evaluated & (full_counts >= params.min_common_bearings)
    done = jnp.asarray(grid.num_blocks + k * bu * bv * bs * phases, jnp.int32)
    fine = LatticeDiff(diff, full_sums, full_counts, valid, evaluated, done, num_reference,
                       lattice, mean, cov, code, params, n_theta)  # fmt: skip

    # 3. verification: no other block close to the best, little mass on the region's border
    energy = response_energy(diff, full_sums, full_counts, num_reference, params)
    weights = response_weights(jax.lax.stop_gradient(energy), valid, jnp.ones((), dtype))
    border = jnp.sum(jnp.where(region_border(evaluated), weights, 0.0))
    resolved = enough & (border <= search.tolerance)
    if search.fallback == "flag":
        return eqx.tree_at(lambda e: e.code, fine,
                           RESULTS.where(code == RESULTS.successful, unresolved_code(resolved),
                                         code))  # fmt: skip

    def exhaustive():
        e = evaluate_lattice(current, previous, mean, cov, code, lattice_shape,
                             theta_scaled=False, sensor=sensor, params=params, chunk=chunk)  # fmt: skip
        return eqx.tree_at(lambda e: e.cells_evaluated, e, done + lattice_shape.num_cells)

    return jax.lax.cond(resolved, lambda: fine, exhaustive)
