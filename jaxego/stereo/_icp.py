r"""ICP on two stereo point clouds (paper B §V's fallback for fewer than 10 matches).

Brute-force nearest neighbours over padded clouds: each valid source point takes its nearest
valid destination point under the current motion; pairs farther than `max_distance` are
rejected; then one of

- `"point_to_plane"` (default; Chen & Medioni 1992): a Gauss–Newton step on
  $\sum_i (n_j^T(R s_i + T - d_j))^2$ with the destination normals $n_j$ (smallest principal
  axis of each point's `num_neighbours` nearest neighbours). Dense stereo clouds are grids in
  each image, so the two clouds sample *different* scene points: point-to-point pairs pull the
  grids onto each other (a bias of several grid cells), while the plane distance lets them
  slide along the surface.
- `"point_to_point"` (Besl & McKay 1992): Horn's closed form on the accepted pairs.

A fixed number of iterations (static), so it compiles to one `fori_loop` and vmaps. The
point-to-plane result carries the Gauss–Newton covariance $\hat\sigma^2 (A^TA)^{-1}$ in the
registration convention ($R = \exp([\delta\omega]_\times)\hat R$, $T = \hat T + \delta T$,
ordered $(\delta T, \delta\omega)$).
"""

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .._compiled import compiled
from .._linalg import psd_inv, safe_sqrt
from ..geometry import hat, so3_exp
from ..registration._solution import translation_first
from ._ransac import weighted_horn


class IcpSolution(eqx.Module):
    r"""Outcome of `icp`.

    Attributes:
        rotation, translation: the final motion (`dst ≈ R src + T`).
        correspondence: `(n,)` index of each source point's nearest destination point.
        pairs: `(n,)` bool, the accepted pairs of the last iteration.
        rms: RMS residual of the accepted pairs (plane distance for point-to-plane), 0 if none.
        covariance: `(6, 6)` covariance of $(\delta T, \delta\omega)$ (point-to-plane: from the
            Gauss–Newton normal matrix and the residual variance; point-to-point: `rms²/n`
            times the identity, a scale only).
    """

    rotation: Float[Array, "3 3"]
    translation: Float[Array, "3"]
    correspondence: Int[Array, " n"]
    pairs: Bool[Array, " n"]
    rms: Float[Array, ""]
    covariance: Float[Array, "6 6"]


def _nearest(rotation, translation, src, dst, dst_mask):
    moved = src @ rotation.T + translation
    d2 = jnp.sum((moved[:, None, :] - dst[None, :, :]) ** 2, axis=-1)
    d2 = jnp.where(dst_mask[None, :], d2, jnp.inf)
    j = jnp.argmin(d2, axis=1)
    return moved, j, jnp.take_along_axis(d2, j[:, None], axis=1)[:, 0]


def _k_smallest(d2: Float[Array, "m m"], k: int) -> tuple[Int[Array, "m k"], Float[Array, "m k"]]:
    """Column indices of each row's `k` smallest entries (ascending) and those entries, by `k`
    argmin passes (an entry is `inf` once a row has fewer than `k` finite ones left).

    `jax.lax.top_k` lowers to a full sort of every row on CPU, which would dominate an ICP's
    cost; `k` argmin passes are far cheaper for the small `k` used.
    """
    cols = jnp.arange(d2.shape[1])
    idx, val = [], []
    for _ in range(k):
        j = jnp.argmin(d2, axis=1)
        idx.append(j)
        val.append(jnp.take_along_axis(d2, j[:, None], axis=1)[:, 0])
        d2 = jnp.where(cols[None, :] == j[:, None], jnp.inf, d2)
    return jnp.stack(idx, axis=1), jnp.stack(val, axis=1)


def point_normals(
    points: Float[Array, "m 3"], mask: Bool[Array, " m"], num_neighbours: int = 8
) -> Float[Array, "m 3"]:
    """Unit normals: the smallest principal axis of each point's nearest valid neighbours."""
    d2 = jnp.sum((points[:, None, :] - points[None, :, :]) ** 2, axis=-1)
    d2 = jnp.where(mask[None, :], d2, jnp.inf)
    idx, dist2 = _k_smallest(d2, num_neighbours)
    nb = points[idx]  # (m, k, 3)
    # a neighbour counts if its distance was finite when picked: with fewer valid points than
    # neighbours, the last picks of a row are repeats (every entry left is inf)
    ok = jnp.isfinite(dist2)[..., None]
    count = jnp.maximum(jnp.sum(ok, axis=1), 1).astype(points.dtype)
    mean = jnp.sum(jnp.where(ok, nb, 0.0), axis=1) / count
    c = jnp.where(ok, nb - mean[:, None, :], 0.0)
    cov = jnp.einsum("mki,mkj->mij", c, c) + 1e-9 * jnp.eye(3, dtype=points.dtype)
    _, vecs = jnp.linalg.eigh(cov)
    return vecs[..., 0]


@compiled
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
    method: Literal["point_to_plane", "point_to_point"] = "point_to_plane",
    num_neighbours: int = 8,
    trim: float = 1.0,
) -> IcpSolution:
    """Rigid motion aligning the cloud `src` to the cloud `dst` (no correspondences given).

    Args:
        src: `(n, 3)` points at $t-1$; dst: `(m, 3)` points at $t$ (padded).
        src_mask, dst_mask: valid points.
        rotation, translation: initial motion (default identity; e.g. RANSAC's or the previous
            step's).
        max_distance: largest accepted pair distance (unit of the points).
        num_iterations: iterations (static).
        method: `"point_to_plane"` or `"point_to_point"` (static; see the module docstring).
        num_neighbours: neighbours of the normal estimate (static).
        trim: share of the gated pairs kept, the closest ones (trimmed ICP, Chetverikov et al.
            2002): clouds of two views overlap only partly, and points without a counterpart
            otherwise drag the motion. 1 keeps all.

    Returns:
        `IcpSolution`. With fewer than six (three, point-to-point) accepted pairs the motion
        stays where it is.
    """
    src, dst = jax.lax.stop_gradient((src, dst))
    dtype = src.dtype
    rotation = jnp.eye(3, dtype=dtype) if rotation is None else rotation
    translation = jnp.zeros(3, dtype) if translation is None else translation
    gate = jnp.asarray(max_distance, dtype) ** 2
    normals = point_normals(dst, dst_mask, num_neighbours) if method == "point_to_plane" else None

    def normal_system(moved, j, pairs):
        n = normals[j]
        r = jnp.sum(n * (moved - dst[j]), axis=-1)
        a = jnp.concatenate([jnp.cross(moved, n), n], axis=-1)  # d r / d(ω, t)
        w = pairs.astype(dtype)[:, None]
        return (w * a).T @ a, (w * a).T @ r, jnp.where(pairs, r, 0.0)

    def accepted(d2):
        pairs = src_mask & (d2 < gate)
        if trim < 1.0:
            cut = jnp.nanquantile(jnp.where(pairs, d2, jnp.nan), trim)
            pairs &= d2 <= cut
        return pairs

    def body(_, rt):
        r, t = rt
        moved, j, d2 = _nearest(r, t, src, dst, dst_mask)
        pairs = accepted(d2)
        if method == "point_to_point":
            r_new, t_new = weighted_horn(src, dst[j], pairs)
            ok = jnp.sum(pairs) >= 3
        else:
            ata, atr, _ = normal_system(moved, j, pairs)
            ata = ata + 1e-9 * jnp.trace(ata) * jnp.eye(6, dtype=dtype)
            delta = -jnp.linalg.solve(ata, atr)
            step = so3_exp(delta[:3])
            r_new, t_new = step @ r, step @ t + delta[3:]
            ok = (jnp.sum(pairs) >= 6) & jnp.all(jnp.isfinite(delta))
        return jnp.where(ok, r_new, r), jnp.where(ok, t_new, t)

    rotation, translation = jax.lax.fori_loop(0, num_iterations, body, (rotation, translation))
    moved, j, d2 = _nearest(rotation, translation, src, dst, dst_mask)
    pairs = accepted(d2)
    count = jnp.sum(pairs)
    if method == "point_to_plane":
        ata, _, res = normal_system(moved, j, pairs)
        dof = jnp.maximum(count - 6, 1).astype(dtype)
        sigma2 = jnp.sum(res**2) / dof
        cov_inc = sigma2 * psd_inv(ata + 1e-9 * jnp.trace(ata) * jnp.eye(6, dtype=dtype))
        # increment (ω, t) acts on the moved points: δT = t − [T]× ω in the registration convention
        g = jnp.block([[jnp.eye(3, dtype=dtype), jnp.zeros((3, 3), dtype)],
                       [-hat(translation), jnp.eye(3, dtype=dtype)]])  # fmt: skip
        covariance = translation_first(g @ cov_inc @ g.T)
        rms = safe_sqrt(jnp.sum(res**2) / jnp.maximum(count, 1).astype(dtype))
    else:
        rms = safe_sqrt(jnp.sum(jnp.where(pairs, d2, 0.0)) / jnp.maximum(count, 1).astype(dtype))
        covariance = (rms**2 / jnp.maximum(count, 1).astype(dtype)) * jnp.eye(6, dtype=dtype)
    return IcpSolution(rotation, translation, j, pairs, rms, covariance)
