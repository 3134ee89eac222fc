r"""Point-to-point ICP on two stereo point clouds (paper B §V's fallback for < 10 matches).

Besl & McKay's iteration with brute-force nearest neighbours over padded clouds: each valid
source point takes its nearest valid destination point under the current motion; pairs farther
than `max_distance` are rejected; Horn's closed form on the accepted pairs gives the next
motion. A fixed number of iterations (static), so it compiles to one `fori_loop` and vmaps.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .._numerics import safe_sqrt
from ._ransac import weighted_horn


class IcpResult(eqx.Module):
    """Outcome of `icp`.

    Attributes:
        rotation, translation: the final motion (`dst ≈ R src + T`).
        correspondence: `(n,)` index of each source point's nearest destination point.
        pairs: `(n,)` bool, the accepted pairs of the last iteration.
        rms: RMS distance of the accepted pairs (0 when there are none).
    """

    rotation: Float[Array, "3 3"]
    translation: Float[Array, "3"]
    correspondence: Int[Array, " n"]
    pairs: Bool[Array, " n"]
    rms: Float[Array, ""]


def _nearest(rotation, translation, src, dst, dst_mask):
    moved = src @ rotation.T + translation
    d2 = jnp.sum((moved[:, None, :] - dst[None, :, :]) ** 2, axis=-1)
    d2 = jnp.where(dst_mask[None, :], d2, jnp.inf)
    j = jnp.argmin(d2, axis=1)
    return j, jnp.take_along_axis(d2, j[:, None], axis=1)[:, 0]


def icp(
    src: Float[Array, "n 3"],
    dst: Float[Array, "m 3"],
    src_mask: Bool[Array, " n"],
    dst_mask: Bool[Array, " m"],
    rotation: Float[Array, "3 3"] | None = None,
    translation: Float[Array, "3"] | None = None,
    *,
    max_distance: float | Float[Array, ""],
    num_iterations: int = 30,
) -> IcpResult:
    """Rigid motion aligning the cloud `src` to the cloud `dst` (no correspondences given).

    Args:
        src: `(n, 3)` points at $t-1$; dst: `(m, 3)` points at $t$ (padded).
        src_mask, dst_mask: valid points.
        rotation, translation: initial motion (default identity; e.g. the previous step's).
        max_distance: largest accepted pair distance (unit of the points).
        num_iterations: iterations (static).

    Returns:
        `IcpResult`. With fewer than three accepted pairs the motion stays at its start.
    """
    src, dst = jax.lax.stop_gradient((src, dst))
    dtype = src.dtype
    rotation = jnp.eye(3, dtype=dtype) if rotation is None else rotation
    translation = jnp.zeros(3, dtype) if translation is None else translation
    gate = jnp.asarray(max_distance, dtype) ** 2

    def body(_, rt):
        r, t = rt
        j, d2 = _nearest(r, t, src, dst, dst_mask)
        pairs = src_mask & (d2 < gate)
        r_new, t_new = weighted_horn(src, dst[j], pairs)
        ok = jnp.sum(pairs) >= 3
        return jnp.where(ok, r_new, r), jnp.where(ok, t_new, t)

    rotation, translation = jax.lax.fori_loop(0, num_iterations, body, (rotation, translation))
    j, d2 = _nearest(rotation, translation, src, dst, dst_mask)
    pairs = src_mask & (d2 < gate)
    count = jnp.maximum(jnp.sum(pairs), 1).astype(dtype)
    rms = safe_sqrt(jnp.sum(jnp.where(pairs, d2, 0.0)) / count)
    return IcpResult(rotation, translation, j, pairs, rms)
