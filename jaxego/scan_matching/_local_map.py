r"""A local map as a range profile: the newest scan fused with the predicted views of older ones.

Beyond paper A. Paper A matches the current scan against each previous range profile in
turn and fuses the matches in its window filter; a sequential scan matcher that keeps a
*local map* matches the current scan once, against a reference built from several previous
scans. Here the map is itself a range profile on the newest previous scan's bearing grid,
so the scan matcher (`scan_match`) uses it unchanged.

Given the history $h_0, \dots, h_{N-1}$ (newest first) and the pose $p_j$ of scan $h_0$
expressed in the frame of each $h_j$:

1. **Views.** The predicted view $V_j$ of each older scan $h_j$ from $p_j$
   (`predicted_view`: occlusion, surface interpolation, first-order variance $v_j$), on
   $h_0$'s bearing grid.
2. **Anchor.** At each bearing the anchor is $h_0$'s own reading $D_0$ where it has one;
   where it has none, the valid view of the nearest obstacle (occlusion: the nearest wins;
   compared by range, so that a disparity sensor's largest measurement wins).
3. **Gate.** A view takes part where $(V_j - a)^2 \le g\,(\sigma_D^2 + v_j)$ — it agrees
   with the anchor $a$ (default $g = 9$, three standard deviations). A view from another
   position that sees another surface (a moved door, a passer-by, an occlusion edge) is
   left out.
4. **Fusion.** The inverse-variance mean of $D_0$ (weight $1/\sigma_D^2$) and the agreeing
   views (weights $1/v_j$). A bearing is valid where $h_0$ or any view is.

What it is not: the reference keeps the sensor's variance $\sigma_D^2$ in the matcher (its
fused readings are more precise, but they share readings with the previous references, so
no information is claimed from them), and the older scans' poses are taken as exact — they
are the estimates of the run so far, which is what makes this a scan-to-map matcher: the
current scan is registered to the map's frame, and drift accumulates only as the map is
renewed. `run_egomotion(method=LocalMap(map_scans=N))` runs it over a sequence.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ..sensors import AbstractSensorModel, RangeProfile
from ._parameters import MatchParameters
from ._predicted_view import predicted_view

#: default gate: a view takes part within three standard deviations of the anchor
LOCAL_MAP_GATE = 9.0


def fused_reference(
    history: RangeProfile,
    poses: Float[Array, "N 3"],
    *,
    sensor: AbstractSensorModel,
    params: MatchParameters | None = None,
    history_mask: Bool[Array, " N"] | None = None,
    gate: float | Float[Array, ""] = LOCAL_MAP_GATE,
) -> RangeProfile:
    r"""Fuse a history of range profiles into one reference profile in the newest one's frame.

    Args:
        history: stacked `RangeProfile` `(N, M)`, newest first, all on one bearing grid.
        poses: `(N, 3)`; row j is the pose of scan 0 (the newest) in the frame of scan j
            (row 0, the identity, is not read).
        sensor: the measurement model (views and their variances).
        params: the predicted views' same-surface threshold and hole width
            (`max_gap`, `gap_ratio`, `max_hole_bins`); default `MatchParameters()`.
        history_mask: `(N,)` bool, `False` for slots that hold no scan (the start of a run);
            default all `True`. Scan 0 is always read.
        gate: $g$ of the agreement gate (traced).

    Returns:
        `RangeProfile` `(M,)` on the newest scan's grid: fused measurements and validity.
        With N = 1 (or every older slot masked) it is the newest scan itself.

    Works under `jit`, `vmap` and `grad` (NaN-free: every masked value is replaced, not
    divided).
    """
    params = MatchParameters() if params is None else params
    values, valid = history.values, history.valid
    if values.ndim != 2:
        raise ValueError(f"history must be a stacked RangeProfile (N, M), got {values.shape}")
    n = values.shape[0]
    poses = jnp.asarray(poses)
    if poses.shape != (n, 3) or not jnp.issubdtype(poses.dtype, jnp.floating):
        raise ValueError(f"poses must be floating with shape ({n}, 3), got {poses.dtype} "
                         f"{poses.shape}")  # fmt: skip
    if history_mask is not None:
        history_mask = jnp.asarray(history_mask)
        if history_mask.shape != (n,) or history_mask.dtype != jnp.bool_:
            raise ValueError(f"history_mask must be bool with shape ({n},), got "
                             f"{history_mask.dtype} {history_mask.shape}")  # fmt: skip
    d0, ok0 = values[0], valid[0]
    if n == 1:
        return RangeProfile(d0, ok0, history.bearing_min, history.bearing_step)
    older = valid[1:]
    if history_mask is not None:
        older = older & history_mask[1:, None]

    def view(v, ok, pose):
        prof = RangeProfile(v, ok, history.bearing_min, history.bearing_step)
        pv = predicted_view(prof, pose[:2], pose[2], sensor=sensor, max_gap=params.max_gap,
                            gap_ratio=params.gap_ratio, max_hole_bins=params.max_hole_bins)  # fmt: skip
        return pv.values, pv.variance, pv.valid

    v, var, ok = jax.vmap(view)(values[1:], older, poses[1:])  # a masked scan has no view
    dtype = values.dtype
    s2 = jnp.asarray(sensor.measurement_variance(d0), dtype)
    # the nearest view by range (the measurement may fall with range, as a disparity does)
    big = jnp.asarray(jnp.finfo(dtype).max, dtype)
    view_range = jnp.where(ok, sensor.measurement_to_range(jnp.where(ok, v, 1.0)), big)
    nearest = jnp.argmin(view_range, axis=0)
    nearest_view = jnp.take_along_axis(v, nearest[None], axis=0)[0]
    fused_ok = ok0 | jnp.any(ok, axis=0)
    anchor = jnp.where(ok0, d0, jnp.where(fused_ok, nearest_view, 1.0))
    var = jnp.where(ok, var, 1.0)
    agree = ok & ((v - anchor) ** 2 <= gate * (s2 + var))
    w0 = jnp.where(ok0, 1.0 / jnp.where(ok0, s2, 1.0), 0.0)
    w = jnp.where(agree, 1.0 / var, 0.0)
    total = w0 + jnp.sum(w, axis=0)
    fused = (w0 * jnp.where(ok0, d0, 0.0) + jnp.sum(w * jnp.where(agree, v, 0.0), axis=0)) / (
        jnp.where(total > 0, total, 1.0)
    )
    fused = jnp.where(total > 0, fused, anchor)
    return RangeProfile(fused, fused_ok, history.bearing_min, history.bearing_step)
