r"""The predicted view of a previous range profile from a candidate position (paper A §III-C).

Every valid reading $j$ of the previous profile is an obstacle point
$o_j = r_j(\cos\phi_j, \sin\phi_j)$ in the previous scan's frame. Seen from a candidate
position $c = (x, y)$ with a reference orientation $\theta_c$, the point has range
$\rho_j = |o_j - c|$ and bearing $\alpha_j = \angle(o_j - c) - \theta_c$, which falls into the
bin $b = \mathrm{round}((\alpha_j - \phi_{min})/\Delta\phi)$ of the same bearing grid. Then:

1. **Occlusion.** In each bin the nearest point wins, ties to the larger index: one
   scatter-min, O(M), of integer keys that pack the range's bit pattern with the reading's
   index and its neighbour choice (below), so the winner's data need no gather.
2. **Surface interpolation.** The predicted range of a bin is where the bin-centre ray meets
   the surface: the segment from the winning point to its neighbour on the other side of the
   ray, when both belong to the same obstacle (their gap is below a threshold); otherwise the
   winning point's own range (the paper's plain binning). A bin left *empty* by the fixed
   angular resolution (paper A Fig. 9) is filled the same way from the nearest filled bins
   on both sides (within `max_hole_bins`), when their points belong to the same obstacle.
   Everything is a scatter, a gather or a static shift: O(M) per candidate.
3. **Variance.** The predicted measurement $\hat D_b = D(\hat\rho_b)$ is a function of (at
   most) the two previous measurements it was built from; its variance is
   $\sum_k (\partial\hat D_b/\partial D_k)^2 \sigma^2_{D_k}$, the derivatives in closed
   form (first-order error propagation, paper A eq. 6 and below; tested against central
   differences). Optionally the spread of the prediction over the candidate's lattice cell
   is added the same way.

The view depends on $(x, y)$ only; the scan matcher realises each θ candidate
$\theta_c + m\Delta\phi$ as a shift of the bin index by $m$.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._angles import fast_arctan2
from .._compiled import compiled
from .._fusion import materialize
from ..sensors import AbstractSensorModel, RangeProfile


class PredictedView(eqx.Module):
    r"""Predicted measurements of a previous profile on the bearing grid, from one position.

    Attributes:
        values: `(M,)` predicted measurements $\hat D$ (finite filler where invalid).
        variance: `(M,)` their first-order variances.
        valid: `(M,)` bool, `True` where a prediction exists.
        interpolated: `(M,)` bool, `True` where a surface segment (not a single point) set it.
    """

    values: Float[Array, "num_bearings"]
    variance: Float[Array, "num_bearings"]
    valid: Bool[Array, "num_bearings"]
    interpolated: Bool[Array, "num_bearings"]


_NONE_BELOW, _NONE_ABOVE = -(2**30), 2**30  # sentinels of `_nearest_filled`


def _nearest_filled(
    filled: Bool[Array, "m"],
    circular: bool,
    max_hole: int,
    payload: Int[Array, "m"] | None = None,
) -> tuple[Int[Array, "m"], ...]:
    """For each bin, the nearest filled bin at most `max_hole` bins below it and above it
    (indices, or -1 / m when there is none within reach). Circular grids look across the
    wrap. A sliding-window max / min of width `max_hole` (`lax.reduce_window`, O(M ·
    max_hole)): XLA keeps its output in memory, whereas a chain of shifted selects is fused
    into every gather that reads it and re-evaluated there element by element.

    With `payload` (`(m,)` integers in `[0, m)`, e.g. each bin's winning reading) the
    payloads of those two bins are returned too, `(below, above, payload_below,
    payload_above)` (0 where there is none): the window reduces `bin · 2^s + payload`, so no
    gather is needed afterwards.
    """
    m = filled.shape[0]
    bits = max(1, (m - 1).bit_length())  # payload bits
    if payload is not None and 2 * m * 2**bits >= 2**30:
        raise ValueError(f"{m} bearings are too many for the packed hole search")
    idx = jnp.arange(m, dtype=jnp.int32)
    h = min(max_hole, m - 1) if circular else max_hole  # a circle has m - 1 other bins
    if h < 1:  # no hole filling
        none = (jnp.full((m,), -1, jnp.int32), jnp.full((m,), m, jnp.int32))
        zeros = jnp.zeros((m,), jnp.int32)
        return none if payload is None else (*none, zeros, zeros)
    scale = 1 if payload is None else 2**bits
    extra = 0 if payload is None else payload.astype(jnp.int32)

    def packed(offset):  # bin index (continued past the ends by `offset`) and payload
        return (idx + offset) * scale + extra

    lo_key = jnp.where(filled, packed(0), _NONE_BELOW)
    hi_key = jnp.where(filled, packed(0), _NONE_ABOVE)
    if circular:  # the wrapped neighbours, with indices continued past the ends
        lo_src = jnp.concatenate([jnp.where(filled, packed(-m), _NONE_BELOW)[m - h :], lo_key])
        hi_src = jnp.concatenate([hi_key, jnp.where(filled, packed(m), _NONE_ABOVE)[:h]])
    else:
        lo_src = jnp.concatenate([jnp.full((h,), _NONE_BELOW, jnp.int32), lo_key])
        hi_src = jnp.concatenate([hi_key, jnp.full((h,), _NONE_ABOVE, jnp.int32)])
    # windows of the h bins strictly below / above each bin
    below = jax.lax.reduce_window(lo_src, jnp.int32(_NONE_BELOW), jax.lax.max, (h,), (1,), "VALID")
    above = jax.lax.reduce_window(hi_src, jnp.int32(_NONE_ABOVE), jax.lax.min, (h,), (1,), "VALID")
    below, above = below[:m], above[1:]
    if payload is not None:  # arithmetic shift: floor division, also for negative bins
        pay_lo, pay_hi = below & (scale - 1), above & (scale - 1)
        below = jnp.where(below == _NONE_BELOW, _NONE_BELOW, below >> bits)
        above = jnp.where(above == _NONE_ABOVE, _NONE_ABOVE, above >> bits)
    found_lo, found_hi = below >= idx - h, above <= idx + h
    below = jnp.where(found_lo, jnp.mod(below, m) if circular else below, -1)
    above = jnp.where(found_hi, jnp.mod(above, m) if circular else above, m)
    if payload is None:
        return below, above
    return below, above, jnp.where(found_lo, pay_lo, 0), jnp.where(found_hi, pay_hi, 0)


def _winner_keys(
    rho: Float[Array, "m"], payload: Int[Array, "m"], payload_bits: int
) -> Int[Array, "m"]:
    r"""Integer keys whose minimum is the nearest reading, ties to the smallest payload.

    The bit pattern of a positive float is monotone in its value; the payload fills the
    lowest `payload_bits` bits. With x64 on the keys are int64: a float32 range is kept
    whole, a float64 one to $2^{-52}$ × 2^`payload_bits` relative; otherwise int32, a
    float32 range to $2^{-23}$ × 2^`payload_bits` (closer readings in one bin tie). One
    scatter-min of these keys finds each bin's winner and carries its payload along.
    """
    if rho.dtype == jnp.float64:
        bits = jax.lax.bitcast_convert_type(rho, jnp.int64)
        return (bits >> payload_bits << payload_bits) | payload.astype(jnp.int64)
    bits = jax.lax.bitcast_convert_type(rho.astype(jnp.float32), jnp.int32)
    if jax.dtypes.canonicalize_dtype(jnp.int64) == jnp.dtype(jnp.int64):  # x64 on
        return (bits.astype(jnp.int64) << payload_bits) | payload.astype(jnp.int64)
    return (bits >> payload_bits << payload_bits) | payload.astype(jnp.int32)


class _Grid(eqx.Module):
    """The previous profile's bearing grid and readings, as the steps below read them."""

    m: int = eqx.field(static=True)
    circular: bool = eqx.field(static=True)
    step: float = eqx.field(static=True)
    phi_min: float = eqx.field(static=True)
    cos: Float[Array, "m"]  # directions of the grid's bins (its centre rays at θ = 0)
    sin: Float[Array, "m"]
    valid: Bool[Array, "m"]
    d_prev: Float[Array, "m"]  # measurements (finite filler where invalid)
    r: Float[Array, "m"]  # ranges
    r_ng: Float[Array, "m"]  # ranges, no gradient (the surface tests)

    def offset(self, d):
        """A signed offset in bins, wrapped to [-m/2, m/2) on a circle."""
        if self.circular:
            d = d - self.m * jnp.floor((d + 0.5 * self.m) / self.m)
        return d


def _grid(previous: RangeProfile, sensor: AbstractSensorModel) -> _Grid:
    # the grid's directions are host constants: computed in the kernel, XLA fuses the
    # cosine of an iota into every consumer and re-evaluates it there per element (XLA's
    # CPU cos and sin cost ~3.5 ns an element). They are also the bins' centre rays, which
    # each candidate rotates by its θ.
    dtype = previous.values.dtype
    phi = previous.host_bearings
    r = previous.ranges(sensor)
    return _Grid(
        m=previous.num_bearings, circular=previous.is_full_circle, step=previous.bearing_step,
        phi_min=previous.bearing_min, cos=jnp.asarray(np.cos(phi), dtype),
        sin=jnp.asarray(np.sin(phi), dtype), valid=previous.valid,
        d_prev=jnp.where(previous.valid, previous.values, 1.0), r=r,
        r_ng=jax.lax.stop_gradient(r),
    )  # fmt: skip


def _same_surface(g: _Grid, max_gap, gap_ratio):
    """Which consecutive previous points are one surface (independent of the candidate):
    `(same_prev, same_next)`, `(M,)` bool each."""
    px_ng, py_ng = g.r_ng * g.cos, g.r_ng * g.sin
    same_next = g.valid & jnp.roll(g.valid, -1)
    threshold = max_gap + gap_ratio * jnp.maximum(g.r_ng, jnp.roll(g.r_ng, -1))
    gap_next = jnp.hypot(jnp.roll(px_ng, -1) - px_ng, jnp.roll(py_ng, -1) - py_ng)
    same_next = same_next & (gap_next < threshold)
    if not g.circular:
        same_next = same_next.at[-1].set(False)
    return jnp.roll(same_next, 1), same_next


def _bearing_bins(g: _Grid, position, theta_centre):
    """Every obstacle point seen from the candidate: its fractional bin index `k`, its bin
    (`m`, a dump slot, where it falls outside the grid), whether it is on the grid, and its
    range `rho` from the candidate."""
    m = g.m
    rel_x, rel_y = g.r * g.cos - position[0], g.r * g.sin - position[1]
    rho_sq = rel_x**2 + rel_y**2
    seen = g.valid & (rho_sq > (1e-9 * (1.0 + jnp.abs(g.r))) ** 2)
    rho = jnp.sqrt(jnp.where(seen, rho_sq, 1.0))
    alpha = fast_arctan2(jnp.where(seen, rel_y, 0.0), jnp.where(seen, rel_x, 1.0))
    turn = (alpha - theta_centre - g.phi_min + 0.5 * g.step) / (2 * jnp.pi)
    k = ((turn - jnp.floor(turn)) * (2 * jnp.pi) - 0.5 * g.step) / g.step  # wrapped to one turn
    # into memory once: read below through shifted slices, each of which XLA would otherwise
    # fuse with (and recompute) the whole arctangent
    k = materialize(k, constant=True)
    bins = jnp.clip(jnp.floor(k + 0.5).astype(jnp.int32), 0, None)
    if g.circular:
        bins = jnp.mod(bins, m)
    in_grid = seen & (bins < m)
    return k, jnp.where(in_grid, bins, m), in_grid, rho


def _occlusion(g: _Grid, k, bins, in_grid, rho, same_prev, same_next):
    """Step 1: the nearest reading wins each bin, ties to the larger index. Returns whether
    a bin is filled, its winner `w`, the winner's neighbour on the other side of the bin's
    centre ray `w_cand`, and whether the two straddle the ray on one surface."""
    m = g.m
    dtype = k.dtype
    index = jnp.arange(m, dtype=jnp.int32)
    # per reading: the neighbour on the other side of its own bin's centre ray — j-1 when it
    # lies counter-clockwise of the centre, j+1 otherwise (checked, not assumed); neighbours
    # are static shifts, nothing here is gathered
    own_bin = bins.astype(dtype)
    off = g.offset(k - own_bin)
    use_prev = off >= 0
    k_cand = jnp.where(use_prev, jnp.roll(k, 1), jnp.roll(k, -1))
    grid_cand = jnp.where(use_prev, jnp.roll(in_grid, 1), jnp.roll(in_grid, -1))
    same = jnp.where(use_prev, same_prev, same_next)  # one surface (False past a FOV's ends)
    straddles = same & grid_cand & (g.offset(k_cand - own_bin) * off <= 0)
    # one scatter-min of packed keys (range bits | m-1-j | use_prev | straddles) finds the
    # winner and brings its neighbour choice along
    index_bits = max(1, (m - 1).bit_length())
    payload = (((m - 1 - index) << 2) | (use_prev.astype(jnp.int32) << 1)
               | straddles.astype(jnp.int32))  # fmt: skip
    keys = _winner_keys(jax.lax.stop_gradient(rho), payload, index_bits + 2)
    top = jnp.iinfo(keys.dtype).max
    # into memory first: fused into the scatter, the keys' arithmetic runs element by element
    keys = materialize(jnp.where(in_grid, keys, top))
    best = jnp.full(m + 1, top, dtype=keys.dtype).at[bins].min(keys)
    best = best[:m]
    filled = best < top
    low = (best & (2 ** (index_bits + 2) - 1)).astype(jnp.int32)
    w = jnp.where(filled, m - 1 - (low >> 2), 0)
    w_cand = jnp.where((low & 2) > 0, w - 1, w + 1)
    w_cand = jnp.mod(w_cand, m) if g.circular else jnp.clip(w_cand, 0, m - 1)
    return filled, w, w_cand, filled & ((low & 1) > 0)


def _sources(g: _Grid, filled, w, w_cand, w_straddles, max_gap, gap_ratio, max_hole_bins):
    """Step 2: the two source readings (P, Q) of every bin — (winner, neighbour) in a filled
    bin, the winners of the nearest filled bins on both sides in an empty one — and whether
    they are one surface. Returns `(at_p, at_q, pair_ok)`, `at_*` rows of (cos, sin, D, r)."""
    m = g.m
    below, above, j_lo, j_hi = _nearest_filled(filled, g.circular, max_hole_bins, payload=w)
    has_both = (below >= 0) & (above < m)
    p_idx = jnp.where(filled, w, jnp.where(has_both, j_lo, 0))
    q_idx = jnp.where(filled, w_cand, jnp.where(has_both, j_hi, 0))
    p_idx, q_idx = materialize((p_idx, q_idx))
    source_table = jnp.stack([g.cos, g.sin, g.d_prev, g.r_ng], axis=-1)
    at_p, at_q = source_table[p_idx], source_table[q_idx]
    cp, sp, r_p_ng = at_p[:, 0], at_p[:, 1], at_p[:, 3]
    cq, sq, r_q_ng = at_q[:, 0], at_q[:, 1], at_q[:, 3]
    # a plain root, not `hypot` (whose overflow-safe scaling costs ~4 % of a view): the
    # squared distance of two readings is far inside the float range
    gap_x, gap_y = r_q_ng * cq - r_p_ng * cp, r_q_ng * sq - r_p_ng * sp
    gap = jax.lax.stop_gradient(jnp.sqrt(gap_x * gap_x + gap_y * gap_y))
    # the relative part grows with the readings' angular separation (a surface's points are
    # that much further apart), so a subsampled previous profile keeps its surfaces
    sep = jnp.abs(j_hi - j_lo)
    if g.circular:
        sep = jnp.minimum(sep, m - sep)
    sep = jnp.maximum(sep, 1).astype(g.r.dtype)
    hole_threshold = max_gap + gap_ratio * sep * jnp.maximum(r_p_ng, r_q_ng)
    hole_ok = has_both & (j_lo != j_hi) & (gap < hole_threshold)
    return at_p, at_q, jnp.where(filled, w_straddles, hole_ok)


def _prediction(g: _Grid, sensor, position, theta_centre, filled, at_p, at_q, pair_ok,
                cell_covariance) -> PredictedView:  # fmt: skip
    r"""Step 3: where each bin's centre ray meets the segment P–Q (paired sources) or the
    point P, its measurement and first-order variance.

    The prediction's partial derivatives are in closed form (one fused pass; the same
    numbers as `jax.linearize` with five tangents, which XLA evaluated as ~400 operations
    a bin):
        segment  ρ = (p × e)/(u × e), e = q − p:  ∂ρ/∂r_p = (c_p × q + ρ u × c_p)/(u × e),
                 ∂ρ/∂r_q = (p × c_q − ρ u × c_q)/(u × e), ∂ρ/∂(x, y) = (−e_y, e_x)/(u × e),
                 ∂ρ/∂θ = ρ (u · e)/(u × e);
        point    ρ = |p|:  ∂ρ/∂r_p = (p · c_p)/ρ, ∂ρ/∂(x, y) = −p/ρ, no θ slope.
    """
    cp, sp, d_p = at_p[:, 0], at_p[:, 1], at_p[:, 2]
    cq, sq, d_q = at_q[:, 0], at_q[:, 1], at_q[:, 2]
    ones = jnp.ones_like(d_p)
    cos_th, sin_th = jnp.cos(theta_centre), jnp.sin(theta_centre)
    ux = g.cos * cos_th - g.sin * sin_th  # bin-centre rays: the grid's, rotated by θ
    uy = g.sin * cos_th + g.cos * sin_th
    r_p, dr_p = jax.jvp(sensor.measurement_to_range, (d_p,), (ones,))
    r_q, dr_q = jax.jvp(sensor.measurement_to_range, (d_q,), (ones,))
    px, py = r_p * cp - position[0], r_p * sp - position[1]
    qx, qy = r_q * cq - position[0], r_q * sq - position[1]
    ex, ey = qx - px, qy - py
    den = ux * ey - uy * ex
    den_ok = jnp.abs(den) > 1e-9 * (jnp.abs(ex) + jnp.abs(ey) + jnp.abs(px) + jnp.abs(py))
    inv_den = 1.0 / jnp.where(den_ok, den, 1.0)
    rho_seg = (px * ey - py * ex) * inv_den  # p × e = p × q, without its cancellation
    s_seg = (px * uy - py * ux) * inv_den
    tol = 1e-9
    use_seg = pair_ok & den_ok & (s_seg >= -tol) & (s_seg <= 1 + tol) & (rho_seg > 0)
    pt_sq = px**2 + py**2
    pt_ok = filled & (pt_sq > 0)
    rho_pt = jnp.sqrt(jnp.where(pt_ok, pt_sq, 1.0))
    use_pt = ~use_seg & pt_ok
    rho_hat = jnp.where(use_seg, rho_seg, jnp.where(use_pt, rho_pt, 1.0))
    values, d_meas = jax.jvp(sensor.range_to_measurement, (rho_hat,), (ones,))
    inv_pt = 1.0 / rho_pt
    seg_rp = ((cp * qy - sp * qx) + rho_seg * (ux * sp - uy * cp)) * inv_den
    seg_rq = ((px * sq - py * cq) - rho_seg * (ux * sq - uy * cq)) * inv_den
    drho_rp = jnp.where(use_seg, seg_rp, jnp.where(use_pt, (px * cp + py * sp) * inv_pt, 0.0))
    drho_rq = jnp.where(use_seg, seg_rq, 0.0)
    dv_dp = d_meas * drho_rp * dr_p
    dv_dq = d_meas * drho_rq * dr_q
    var_p = sensor.measurement_variance(d_p)
    var_q = sensor.measurement_variance(d_q)
    variance = dv_dp**2 * var_p + jnp.where(use_seg, dv_dq**2 * var_q, 0.0)
    if cell_covariance is not None:
        # spread of the prediction over the candidate's lattice cell: g^T C g with
        # g = dD/d(x, y, θ) (the raw-point bins have no θ slope)
        gx = d_meas * jnp.where(use_seg, -ey * inv_den, jnp.where(use_pt, -px * inv_pt, 0.0))
        gy = d_meas * jnp.where(use_seg, ex * inv_den, jnp.where(use_pt, -py * inv_pt, 0.0))
        gt = d_meas * jnp.where(use_seg, rho_seg * (ux * ex + uy * ey) * inv_den, 0.0)
        c = cell_covariance
        variance = variance + (gx * gx * c[0, 0] + gy * gy * c[1, 1] + gt * gt * c[2, 2]
                               + 2 * (gx * gy * c[0, 1] + gx * gt * c[0, 2] + gy * gt * c[1, 2]))
    valid = filled | use_seg
    values = jnp.where(valid, values, 1.0)
    variance = jnp.where(valid, variance, 1.0)
    return PredictedView(values=values, variance=variance, valid=valid, interpolated=use_seg)


@compiled
def predicted_view(
    previous: RangeProfile,
    position: Float[Array, "2"],
    theta_centre: Float[Array, ""],
    *,
    sensor: AbstractSensorModel,
    max_gap: Float[Array, ""],
    gap_ratio: Float[Array, ""] | float = 0.0,
    max_hole_bins: int = 8,
    cell_covariance: Float[Array, "3 3"] | None = None,
) -> PredictedView:
    r"""Predict the previous profile as seen from `position`, on the rotated bearing grid.

    Args:
        previous: the previous range profile `(M,)` (its own frame).
        position: candidate $(x, y)$ in the previous frame.
        theta_centre: reference orientation $\theta_c$; bin $b$ of the result looks along
            $\phi_{min} + b\Delta\phi + \theta_c$ in the previous frame.
        sensor: measurement model (range ↔ measurement, variance).
        max_gap: two obstacle points $o_i, o_j$, $n$ bearing steps apart, are one surface
            when $|o_i - o_j| <$ `max_gap` + `gap_ratio` $\cdot n \max(r_i, r_j)$ — the
            relative part admits the wide point spacing of far, grazing walls, and of a
            profile whose readings are sparse (length unit; default 0).
        gap_ratio: relative part of the same-surface threshold, per bearing step.
        cell_covariance: optional covariance of the candidate pose within its lattice cell
            (the quantisation floor); its first-order effect on each prediction is added to
            the predicted variance (see `MatchParameters.cell_variance`).
        max_hole_bins: static; empty bins are filled from filled bins at most this many bins
            away on each side (holes from the fixed angular resolution span a few bins;
            wider gaps stay empty).

    Returns:
        `PredictedView` with `(M,)` values, variances, validity and interpolation flags.

    References:
        Paper A, §III-C, eq. 6 and Fig. 9.
    """
    # the module docstring's steps: which neighbours are one surface, where each reading
    # falls from the candidate, 1. occlusion, 2. the bins' sources, 3. the prediction
    g = _grid(previous, sensor)
    same_prev, same_next = _same_surface(g, max_gap, gap_ratio)
    k, bins, in_grid, rho = _bearing_bins(g, position, theta_centre)
    filled, w, w_cand, w_straddles = _occlusion(g, k, bins, in_grid, rho, same_prev, same_next)
    at_p, at_q, pair_ok = _sources(g, filled, w, w_cand, w_straddles, max_gap, gap_ratio,
                                   max_hole_bins)  # fmt: skip
    return _prediction(g, sensor, position, theta_centre, filled, at_p, at_q, pair_ok,
                       cell_covariance)  # fmt: skip
