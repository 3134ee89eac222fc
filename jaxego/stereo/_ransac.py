r"""RANSAC on 3D correspondences: every hypothesis in one vectorised, jit-compiled pass.

A hypothesis is Horn's closed form on three correspondences drawn without replacement from the
valid ones. It is scored by MSAC (Torr & Zisserman 2000) on the squared Mahalanobis distance of
each innovation $v_i = M_t^i - R M_{t-1}^i - T$ under the ML covariance
$S_i = R\Sigma_{t-1,i}R^T + \Sigma_{t,i}$ (paper B eq. 7): a point is an inlier when
$v_i^T S_i^{-1} v_i < \tau$ (default $\chi^2_3(0.999)$), so the test follows the stereo error
model — far points, whose depth is uncertain, are not rejected for their depth error. The best
hypothesis is refitted on its inliers `refits` times (local optimisation, LO-RANSAC) by the
joint ML registration: a Euclidean fit, minimal or not, is dominated by the depth noise of far
points, and under the exact Mahalanobis gate its inlier set is far too small.

The sampling and the inlier set are discrete: nothing here is differentiated (the registration
that follows on the inliers is).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from .._compiled import compiled
from .._fusion import small_matmul
from .._linalg import masked_mean
from .._lower import rotated_lower, whiten_lower
from .._results import RESULTS
from ..registration import register
from ..registration._closed_form import horn_rotation

#: $\chi^2_3$ quantile at 0.999 — the default inlier gate on $v^T S^{-1} v$.
CHI2_3DOF_999 = 16.266


class RansacSolution(eqx.Module):
    """Outcome of `ransac_rigid`.

    Attributes:
        rotation, translation: the refitted best hypothesis (`dst ≈ R src + T`).
        inliers: `(n,)` bool inlier mask (a subset of the input mask).
        num_inliers: number of inliers.
        result: `RESULTS.too_few_points` when fewer than three correspondences are valid
            (then the motion is the identity and no point is an inlier).
    """

    rotation: Float[Array, "3 3"]
    translation: Float[Array, "3"]
    inliers: Bool[Array, " n"]
    num_inliers: Int[Array, ""]
    result: RESULTS


def weighted_horn(
    src: Float[Array, "n 3"], dst: Float[Array, "n 3"], mask: Bool[Array, " n"]
) -> tuple[Float[Array, "3 3"], Float[Array, "3"]]:
    """Horn's closed form over the masked correspondences (identity-free; no gradients)."""
    src_bar = masked_mean(src, mask)
    dst_bar = masked_mean(dst, mask)
    m = mask[:, None]
    rotation = horn_rotation(jnp.where(m, src - src_bar, 0.0), jnp.where(m, dst - dst_bar, 0.0))
    return rotation, dst_bar - rotation @ src_bar


def mahalanobis_distances(
    rotation: Float[Array, "3 3"],
    translation: Float[Array, "3"],
    src: Float[Array, "n 3"],
    dst: Float[Array, "n 3"],
    src_cov: Float[Array, "n 3 3"],
    dst_cov: Float[Array, "n 3 3"],
) -> Float[Array, " n"]:
    r"""$v_i^T S_i^{-1} v_i$ with $S_i = R\Sigma_{t-1,i}R^T + \Sigma_{t,i}$ (closed-form 3×3
    Cholesky; a non-SPD $S_i$ gives NaN, which the callers treat as an outlier).

    Written per component, over `(n,)` arrays of coordinates and covariance entries: XLA's CPU
    backend vectorises that over the points (and over hypotheses under `vmap`), but not the
    same algebra on `(n, 3, 3)` blocks (MSAC scoring of 256 hypotheses: see bench_stereo).
    """
    v = dst - small_matmul(src, rotation.T) - translation
    s = rotated_lower(rotation, src_cov)
    s = {(i, j): s[i, j] + 0.5 * (dst_cov[:, i, j] + dst_cov[:, j, i]) for (i, j) in s}
    w = whiten_lower(s, v)
    return jnp.sum(w * w, axis=-1)


def sample_without_replacement(
    key: PRNGKeyArray, pool: Bool[Array, " n"], size: int
) -> Int[Array, " size"]:
    r"""`size` distinct indices drawn uniformly from the `True` entries of `pool`.

    `size` is static and at most the number of those entries. Ranks
    $r_j \sim U\{0, \dots, c - 1 - j\}$ ($c$ = pool size), each moved past the ranks already
    taken (in increasing order), are a uniform draw of distinct ranks; the $r$-th entry
    of the pool is where its running count first exceeds $r$. $O(\text{size} \cdot n)$
    comparisons, no sort: `jax.random.choice(..., replace=False, p=...)` sorts $n$ Gumbel
    keys per draw, which would dominate a RANSAC's cost.
    """
    count = jnp.sum(pool.astype(jnp.int32))
    running = jnp.cumsum(pool.astype(jnp.int32))
    taken = []
    for j, k in enumerate(jax.random.split(key, size)):
        rank = jax.random.randint(k, (), 0, count - j, dtype=jnp.int32)
        for prev in _sorted_ranks(taken):
            rank = rank + (rank >= prev).astype(rank.dtype)
        taken.append(rank)
    return jnp.stack([jnp.sum(running <= r) for r in taken])


def _sorted_ranks(ranks: list) -> list:
    """The (traced) ranks of a short static list in increasing order."""
    if len(ranks) < 2:
        return ranks
    return list(jnp.sort(jnp.stack(ranks)))


@compiled
def ransac_rigid(
    src: Float[Array, "n 3"],
    dst: Float[Array, "n 3"],
    src_cov: Float[Array, "n 3 3"],
    dst_cov: Float[Array, "n 3 3"],
    mask: Bool[Array, " n"],
    key: PRNGKeyArray,
    *,
    num_hypotheses: int = 256,
    threshold: float | Float[Array, ""] = CHI2_3DOF_999,
    refits: int = 2,
) -> RansacSolution:
    r"""Robust rigid motion between padded 3D correspondences (jit/vmap friendly).

    Args:
        src, dst: `(n, 3)` corresponding points $M_{t-1}$, $M_t$ (padded; `n` static).
        src_cov, dst_cov: `(n, 3, 3)` their covariances (stereo error model).
        mask: `(n,)` valid correspondences.
        key: PRNG key of the sampling.
        num_hypotheses: minimal samples drawn (static). With inlier ratio $w$ the chance of
            no all-inlier sample is $(1 - w^3)^H$: $< 10^{-5}$ for $w = 0.4$, $H = 256$.
        threshold: inlier gate on $v^T S^{-1} v$ (χ² with 3 degrees of freedom).
        refits: local-optimisation refits of the best hypothesis on its inliers (static).

    Returns:
        `RansacSolution`.
    """
    src, dst, src_cov, dst_cov = jax.lax.stop_gradient((src, dst, src_cov, dst_cov))
    count = jnp.sum(mask)
    enough = count >= 3
    pool = jnp.where(enough, mask, True)  # too few: any three (the result is flagged)
    samples = jax.vmap(lambda k: sample_without_replacement(k, pool, 3))(
        jax.random.split(key, num_hypotheses)
    )
    sample_mask = jnp.ones(3, bool)

    def fit(idx):
        return weighted_horn(src[idx], dst[idx], sample_mask)

    rotations, translations = jax.vmap(fit)(samples)
    thr = jnp.asarray(threshold, src.dtype)

    def msac_cost(r, t):
        d = mahalanobis_distances(r, t, src, dst, src_cov, dst_cov)
        d = jnp.where(jnp.isfinite(d), d, thr)
        return jnp.sum(jnp.where(mask, jnp.minimum(d, thr), 0.0))

    costs = jax.vmap(msac_cost)(rotations, translations)
    best = jnp.argmin(costs)
    rotation, translation = rotations[best], translations[best]

    def inliers_of(r, t):
        d = mahalanobis_distances(r, t, src, dst, src_cov, dst_cov)
        return mask & (d < thr)  # NaN compares False: an outlier

    inliers = inliers_of(rotation, translation)
    for _ in range(refits):
        sol = register(
            src, dst, src_cov, dst_cov, objective="ml", mask=inliers, max_steps=8, throw=False
        )
        capped = sol.result == RESULTS.nonlinear_max_steps_reached
        ok = (sol.result == RESULTS.successful) | capped
        better = ok & (msac_cost(sol.rotation, sol.translation) <= msac_cost(rotation, translation))
        rotation = jnp.where(better, sol.rotation, rotation)
        translation = jnp.where(better, sol.translation, translation)
        inliers = inliers_of(rotation, translation)
    eye = jnp.eye(3, dtype=src.dtype)
    rotation = jnp.where(enough, rotation, eye)
    translation = jnp.where(enough, translation, 0.0)
    inliers = inliers & enough
    result = RESULTS.where(enough, RESULTS.successful, RESULTS.too_few_points)
    return RansacSolution(rotation, translation, inliers, jnp.sum(inliers), result)
