r"""Per-point registration algebra, per component: $S_i(R)$, whitening, inverses, normal matrices.

The iterative solvers evaluate $S_i(R)$, its Cholesky factor $L_i$ and $L_i^{-1}x$ for every
point at every step, and the covariances need $S_i^{-1}$, $W_i C_i W_i$ and
$\sum_i J_i^T G_i J_i$. Written over `(n,)` arrays — the lower entries `(i, j)`, $i \ge j$, of the
symmetric matrices as a dict of `(n,)` arrays, vectors as tuples of three — XLA's CPU backend
vectorises the arithmetic over the points; on `(n, 3, 3)` blocks it does not. ML and Mahalanobis are written out; any other objective's
`innovation_covariance` is evaluated blockwise and then split into components.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._fusion import fused_sums
from .._lower import (
    LOWER,
    cholesky_lower,
    forward_substitute_lower,
    lower_entries,
    rotate_lower,
    symmetric_from_lower,
)
from ._objectives import Mahalanobis, MaximumLikelihood


def component_weights(objective, aux):
    """The objective's rotation-independent per-point data as the component functions read it:
    for ML and Mahalanobis the lower entries of its two symmetric matrices (and Mahalanobis'
    floor, an `(n,)` array), otherwise the objective's own `aux`. Extract once per solve."""
    if isinstance(objective, (MaximumLikelihood, Mahalanobis)):
        src, dst = lower_entries(aux[:, 0]), lower_entries(aux[:, 1])
        if isinstance(objective, MaximumLikelihood):
            return src, dst
        # σ̄² of Mahalanobis' floor: tr(Σ_t + Σ_{t−1}) / 6 with Σ = (Σ^½)²
        sq = sum(jnp.sum(aux[:, k] ** 2, axis=(1, 2)) for k in range(2))
        return src, dst, objective.floor * sq / 6.0
    return aux


def innovation_covariance_lower(objective, rotation, weights) -> dict:
    r"""Lower entries of $S_i(R)$ for every point (`(n,)` arrays), from `component_weights`."""
    if not isinstance(objective, (MaximumLikelihood, Mahalanobis)):
        s3 = jax.vmap(objective.innovation_covariance, in_axes=(None, 0))(rotation, weights)
        return lower_entries(s3)
    rot = rotate_lower(rotation, weights[0])
    dst = weights[1]
    if isinstance(objective, MaximumLikelihood):
        return {ij: rot[ij] + dst[ij] for ij in LOWER}
    # D = Σ_t^½ − R Σ_{t−1}^½ Rᵀ is symmetric, so S = D Dᵀ + ε σ̄² I = D² + ε σ̄² I
    d = {(i, j): dst[max(i, j), min(i, j)] - rot[max(i, j), min(i, j)]
         for i in range(3) for j in range(3)}  # fmt: skip
    return {(i, j): sum(d[i, k] * d[j, k] for k in range(3)) + (weights[2] if i == j else 0.0)
            for (i, j) in LOWER}  # fmt: skip


def propagated_lower(rotation, src_cov, dst_cov) -> dict:
    r"""Lower entries of $C_i = R\Sigma_{t-1,i}R^T + \Sigma_{t,i}$, the innovation covariance
    that the points' covariances imply (`(n, 3, 3)` inputs)."""
    rot, dst = rotate_lower(rotation, lower_entries(src_cov)), lower_entries(dst_cov)
    return {ij: rot[ij] + dst[ij] for ij in LOWER}


def whiten(objective, rotation, v, weights) -> tuple:
    r"""$L_i^{-1} v_i$ with $S_i(R) = L_i L_i^T$: three `(n,)` arrays."""
    s = innovation_covariance_lower(objective, rotation, weights)
    return forward_substitute_lower(cholesky_lower(s), v)


def inverse_lower(s: dict) -> dict:
    r"""Lower entries of $S^{-1}$ for SPD $S$ given by its lower entries: $S^{-1} = M^T M$ with
    $M = L^{-1}$ the inverse of the closed-form Cholesky factor (NaN if not SPD)."""
    l = cholesky_lower(s)
    m00, m11, m22 = 1.0 / l[0, 0], 1.0 / l[1, 1], 1.0 / l[2, 2]
    m10 = -l[1, 0] * m00 * m11
    m21 = -l[2, 1] * m11 * m22
    m20 = -(l[2, 0] * m00 + l[2, 1] * m10) * m22
    m = {(0, 0): m00, (1, 0): m10, (1, 1): m11, (2, 0): m20, (2, 1): m21, (2, 2): m22}
    # (Mᵀ M)_ij = Σ_k M_ki M_kj over k ≥ max(i, j) (M is lower triangular)
    return {(i, j): sum(m[k, i] * m[k, j] for k in range(i, 3)) for (i, j) in LOWER}


def sandwich_lower(w: dict, c: dict) -> dict:
    """Lower entries of $W C W$ for symmetric $W$, $C$ given by their lower entries."""
    full = lambda a, i, j: a[max(i, j), min(i, j)]  # noqa: E731
    wc = [[sum(full(w, i, k) * full(c, k, j) for k in range(3)) for j in range(3)]
          for i in range(3)]  # fmt: skip
    return {(i, j): sum(wc[i][k] * full(w, k, j) for k in range(3)) for (i, j) in LOWER}


def normal_matrix(r: tuple, weight, g: dict | None) -> Float[Array, "6 6"]:
    r"""$\sum_i w_i J_i^T G_i J_i$ for $J_i = [\,[r_i]_\times,\ -I\,]$, per component.

    Blocks $-\sum [r]_\times G [r]_\times$, $\sum [r]_\times G$ and $\sum G$ (the sign of $J$
    does not matter); $G_i = I$ when `g` is None. `r`: three `(n,)` arrays; `weight`: `(n,)`
    (0 at padded points); `g`: lower entries. The 21 distinct entries are one variadic sum.
    """
    eye = {(i, j): 1.0 if i == j else 0.0 for i in range(3) for j in range(3)}
    gf = eye if g is None else {(i, j): g[max(i, j), min(i, j)] for i in range(3) for j in range(3)}
    h = [[None, -r[2], r[1]], [r[2], None, -r[0]], [-r[1], r[0], None]]  # [r]×, None = 0
    hg = [[sum(h[i][k] * gf[k, j] for k in range(3) if h[i][k] is not None) for j in range(3)]
          for i in range(3)]  # fmt: skip
    a11 = {(i, j): -sum(hg[i][k] * h[k][j] for k in range(3) if h[k][j] is not None)
           for i in range(3) for j in range(i + 1)}  # fmt: skip
    entries = (
        [(i, j, a11[i, j]) for i in range(3) for j in range(i + 1)]
        + [(i, 3 + j, hg[i][j]) for i in range(3) for j in range(3)]
        + [(3 + i, 3 + j, gf[i, j]) for i in range(3) for j in range(i + 1)]
    )
    dtype = r[0].dtype
    sums = fused_sums([jnp.broadcast_to(weight * e, r[0].shape).astype(dtype)
                       for _, _, e in entries])  # fmt: skip
    by_place = {(max(i, j), min(i, j)): v for (i, j, _), v in zip(entries, sums)}
    return symmetric_from_lower([by_place[i, j] for i in range(6) for j in range(i + 1)], 6)
