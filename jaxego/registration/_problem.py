"""A registration problem: boundary checks, sanitising, the cost and the estimate covariance.

Checks come in the three tiers of the house style: shapes and dtypes raise `ValueError` at
trace time; invalid values (NaN, non-SPD covariances) and degenerate geometry (fewer than three
points, collinear points) become a `RESULTS` code. A flagged problem is swapped for a small
well-posed *stand-in* problem before solving, so every solver runs on finite, well-conditioned
data and the final `jnp.where` fallback has finite values and gradients on both branches.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._fusion import small_matmul, sum_outer
from .._linalg import (
    get_epsilon,
    is_positive_definite,
    masked_mean,
    psd_inv,
    psd_solve,
    spd_solve3,
    symmetrize,
)
from .._lower import LOWER, cholesky_lower, lower_entries
from .._results import RESULTS
from ..geometry import hat, so3_exp
from ._components import (
    component_weights,
    innovation_covariance_lower,
    inverse_lower,
    normal_matrix,
    propagated_lower,
    sandwich_lower,
    whiten,
)
from ._objectives import AbstractRegistrationObjective, Euclidean

#: Relative eigenvalue threshold under which the centred point scatter counts as collinear.
DEGENERACY_RTOL = 1e-8
#: Fallback covariance (per tangent coordinate) of a flagged solve: finite but uninformative.
FALLBACK_VARIANCE = 1e12


class RegistrationProblem(eqx.Module):
    """Sanitised, masked correspondences `src[i] ↔ dst[i]` with per-point covariances."""

    src: Float[Array, "n 3"]
    dst: Float[Array, "n 3"]
    src_cov: Float[Array, "n 3 3"]
    dst_cov: Float[Array, "n 3 3"]
    mask: Bool[Array, "n"]
    has_covariances: bool = eqx.field(static=True)


def check_points(name: str, x, n: int | None = None) -> Array:
    """Trace-time shape/dtype check of an `(n, 3)` point array."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"{name} must be a floating array, got dtype {x.dtype}")
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"{name} must have shape (num_points, 3), got {x.shape}")
    if n is not None and x.shape[0] != n:
        raise ValueError(f"{name} must have {n} points like src, got {x.shape[0]}")
    return x


def check_mask(mask, n: int) -> Array:
    """Trace-time check of a boolean `(n,)` mask (`None` means all valid)."""
    if mask is None:
        return jnp.ones((n,), dtype=bool)
    mask = jnp.asarray(mask)
    if mask.dtype != jnp.bool_ or mask.shape != (n,):
        raise ValueError(f"mask must be a bool array of shape ({n},), got {mask.dtype}{mask.shape}")
    return mask


def check_point_pair(src, dst, mask) -> tuple[Array, Array, Array]:
    """Trace-time checks of corresponding `(n, 3)` point sets (same n ≥ 3, same floating
    dtype) and their `(n,)` bool mask; returns them as arrays (mask `None` → all valid)."""
    src = check_points("src", src)
    n = src.shape[0]
    dst = check_points("dst", dst, n)
    if src.dtype != dst.dtype:
        raise ValueError(f"src and dst must share a dtype, got {src.dtype} and {dst.dtype}")
    if n < 3:
        raise ValueError(f"registration needs at least 3 points, got {n}")
    return src, dst, check_mask(mask, n)


def make_problem(src, dst, src_cov, dst_cov, mask) -> tuple[RegistrationProblem, RESULTS]:
    """Validate inputs and return a sanitised problem plus the result code of the inputs.

    Raises:
        ValueError: wrong rank/shape/dtype, fewer than 3 points (static), only one of the two
            covariances given.
    """
    src, dst, mask = check_point_pair(src, dst, mask)
    n = src.shape[0]
    if (src_cov is None) != (dst_cov is None):
        raise ValueError("give both src_cov and dst_cov, or neither")
    has_cov = src_cov is not None
    eye = jnp.broadcast_to(jnp.eye(3, dtype=src.dtype), (n, 3, 3))
    if has_cov:
        covs = []
        for name, c in [("src_cov", src_cov), ("dst_cov", dst_cov)]:
            c = jnp.asarray(c)
            if c.shape != (n, 3, 3):
                raise ValueError(f"{name} must have shape ({n}, 3, 3), got {c.shape}")
            if c.dtype != src.dtype:
                raise ValueError(f"{name} must have dtype {src.dtype}, got {c.dtype}")
            covs.append(c)
        src_cov, dst_cov = covs
    else:
        src_cov, dst_cov = eye, eye

    # --- value checks (traced) -----------------------------------------------------------
    finite = jnp.all(jnp.isfinite(src), -1) & jnp.all(jnp.isfinite(dst), -1)
    finite &= jnp.all(jnp.isfinite(src_cov), (-1, -2)) & jnp.all(jnp.isfinite(dst_cov), (-1, -2))
    nonfinite = jnp.any(mask & ~finite)
    spd = _is_spd(src_cov) & _is_spd(dst_cov) if has_cov else jnp.ones((n,), bool)
    bad_cov = jnp.any(mask & finite & ~spd)
    valid = mask & finite & spd
    src = jnp.where(valid[:, None], src, 0.0)
    dst = jnp.where(valid[:, None], dst, 0.0)
    src_cov = jnp.where(valid[:, None, None], symmetrize(src_cov), eye)
    dst_cov = jnp.where(valid[:, None, None], symmetrize(dst_cov), eye)
    count = jnp.sum(valid)
    too_few = count < 3
    degenerate = ~too_few & (_is_degenerate(src, valid) | _is_degenerate(dst, valid))

    result = RESULTS.where(nonfinite, RESULTS.nonfinite_data, RESULTS.successful)
    result = RESULTS.where(
        bad_cov & (result == RESULTS.successful), RESULTS.invalid_covariance, result
    )
    result = RESULTS.where(too_few & (result == RESULTS.successful), RESULTS.too_few_points, result)
    result = RESULTS.where(
        degenerate & (result == RESULTS.successful), RESULTS.degenerate_points, result
    )

    # A problem we cannot solve (too few / degenerate points) is replaced by a stand-in.
    unsolvable = too_few | degenerate
    stand_src, stand_mask = _stand_in(n, src.dtype)
    src = jnp.where(unsolvable, stand_src, src)
    dst = jnp.where(unsolvable, stand_src, dst)
    src_cov = jnp.where(unsolvable, eye, src_cov)
    dst_cov = jnp.where(unsolvable, eye, dst_cov)
    valid = jnp.where(unsolvable, stand_mask, valid)
    return RegistrationProblem(src, dst, src_cov, dst_cov, valid, has_cov), result


def _is_spd(cov: Float[Array, "n 3 3"]) -> Bool[Array, "n"]:
    r"""Symmetric (to $\sqrt{\epsilon}$ relative), Cholesky succeeds, and the conditioning is not
    hopeless (min/max diagonal of $L^2$ > 100 eps). The closed-form factor per component
    (`cholesky_lower`), not one LAPACK call per 3×3 matrix."""
    cov = jax.lax.stop_gradient(jnp.where(jnp.isfinite(cov), cov, 0.0))
    # the largest entry and asymmetry as element-wise maxima of `(n,)` components, not
    # reductions over each point's 3×3 block, which XLA's CPU backend runs element by element
    # (paired, n = 100, batch 500: joint ML 1.02×, Mahalanobis 1.03×, results identical)
    c = {(i, j): cov[..., i, j] for i in range(3) for j in range(3)}
    scale = functools.reduce(jnp.maximum, [jnp.abs(x) for x in c.values()])
    asym = functools.reduce(
        jnp.maximum, [jnp.abs(c[i, j] - c[j, i]) for i, j in ((0, 1), (0, 2), (1, 2))]
    )
    symmetric = asym <= jnp.sqrt(get_epsilon(cov.dtype)) * scale
    chol = cholesky_lower(lower_entries(cov))
    d = jnp.stack([chol[i, i] for i in range(3)], axis=-1)
    ok = jnp.all(jnp.isfinite(jnp.stack(list(chol.values()), axis=-1)), axis=-1)
    ok &= jnp.all(d > 0, axis=-1)
    d2 = jnp.where(ok[:, None], d * d, 0.0)
    return symmetric & ok & (jnp.min(d2, -1) > 100 * get_epsilon(cov.dtype) * jnp.max(d2, -1))


def _is_degenerate(points: Float[Array, "n 3"], mask: Bool[Array, "n"]) -> Bool[Array, ""]:
    """Coincident or collinear valid points (`scatter_is_degenerate` of their scatter)."""
    p = jax.lax.stop_gradient(points)
    centred = jnp.where(mask[:, None], p - masked_mean(p, mask), 0.0)
    return scatter_is_degenerate(sum_outer(centred, centred))


def scatter_is_degenerate(c: Float[Array, "3 3"]) -> Bool[Array, ""]:
    r"""True where a centred point scatter $C$ is that of coincident or collinear points:
    its second eigenvalue is ~0 relative to the first.

    Uses the invariants of the PSD scatter (no `eigvalsh`): with eigenvalues
    $\lambda_1 \ge \lambda_2 \ge \lambda_3 \ge 0$, the sum of principal 2×2 minors
    $m_2 = \lambda_1\lambda_2 + \lambda_1\lambda_3 + \lambda_2\lambda_3$ lies in
    $[\lambda_1\lambda_2, 3\lambda_1\lambda_2]$, so $m_2/\mathrm{tr}(C)^2$ measures
    $\lambda_2/\lambda_1$.
    """
    c = jax.lax.stop_gradient(c)
    tr = jnp.trace(c)
    m2 = (
        c[0, 0] * c[1, 1]
        - c[0, 1] ** 2
        + c[0, 0] * c[2, 2]
        - c[0, 2] ** 2
        + c[1, 1] * c[2, 2]
        - c[1, 2] ** 2
    )
    rtol = jnp.maximum(DEGENERACY_RTOL, 100 * get_epsilon(c.dtype))
    return m2 <= rtol * jnp.maximum(tr * tr, jnp.finfo(c.dtype).tiny)


def _stand_in(n: int, dtype) -> tuple[Float[Array, "n 3"], Bool[Array, "n"]]:
    """A well-conditioned identity-motion problem (a right triangle) in the first 3 slots."""
    pts = jnp.zeros((n, 3), dtype).at[1, 0].set(1.0).at[2, 1].set(1.0).at[0, 2].set(1.0)
    return pts, jnp.arange(n) < 3


# --- cost and uncertainty ----------------------------------------------------------------


def innovations(problem: RegistrationProblem, rotation, translation) -> Float[Array, "n 3"]:
    """$v_i = M_t^i - R M_{t-1}^i - T$ (paper B eq. 4), zero at masked points."""
    v = problem.dst - small_matmul(problem.src, rotation.T) - translation
    return jnp.where(problem.mask[:, None], v, 0.0)


def objective_cost(
    objective: AbstractRegistrationObjective,
    problem: RegistrationProblem,
    aux,
    rotation,
    translation,
) -> Float[Array, ""]:
    r"""$E(R, T) = \sum_i v_i^T S_i(R)^{-1} v_i$ over valid points (paper B eqs. 1, 7)."""
    v = innovations(problem, rotation, translation)
    if isinstance(objective, Euclidean):
        return jnp.sum(v * v)
    w = whiten(objective, rotation, [v[:, i] for i in range(3)], component_weights(objective, aux))
    return jnp.sum(jnp.where(problem.mask, w[0] ** 2 + w[1] ** 2 + w[2] ** 2, 0.0))


def rms_residual(problem: RegistrationProblem, rotation, translation) -> Float[Array, ""]:
    """RMS of $|v_i|$ over valid points."""
    v = innovations(problem, rotation, translation)
    count = jnp.maximum(jnp.sum(problem.mask), 1).astype(v.dtype)
    return jnp.sqrt(jnp.sum(v * v) / count)


def estimate_covariance(
    objective: AbstractRegistrationObjective,
    problem: RegistrationProblem,
    aux,
    rotation,
    translation,
) -> Float[Array, "6 6"]:
    r"""Sandwich covariance of an M-estimate, ordered $(\delta\omega, \delta T)$ as the
    Jacobians are written (`register` returns it translation first).

    With weights $W_i = S_i^{-1}$ of the objective and the true innovation covariance
    $C_i = R\Sigma_{t-1,i}R^T + \Sigma_{t,i}$, $A = \sum J_i^T W_i J_i$,
    $B = \sum J_i^T W_i C_i W_i J_i$ and $\mathrm{Cov} = A^{-1} B A^{-1}$, where
    $J_i = \partial v_i/\partial(\delta\omega, \delta T) = [\,[R M_{t-1}^i]_\times,\ -I\,]$.
    For the ML objective this is $A^{-1}$ (the inverse Gauss–Newton Hessian). Without point
    covariances, $C_i = \hat\sigma^2 I$ with $\hat\sigma^2 = \sum|v_i|^2 / (3n - 6)$, and for the
    Euclidean weights ($W_i = I$) then $\mathrm{Cov} = \hat\sigma^2 A^{-1}$.
    Computed per component over the points (`_components`; XLA's CPU backend vectorises that).
    """
    dtype = problem.src.dtype
    w = problem.mask.astype(dtype)
    src = [problem.src[:, i] for i in range(3)]
    rotated = tuple(sum(rotation[i, j] * src[j] for j in range(3)) for i in range(3))
    identity_weights = isinstance(objective, Euclidean)
    if identity_weights:
        weights = None
    else:
        s = innovation_covariance_lower(objective, rotation, component_weights(objective, aux))
        weights = inverse_lower(s)
    info = normal_matrix(rotated, w, weights)
    if problem.has_covariances:
        c = propagated_lower(rotation, problem.src_cov, problem.dst_cov)
        meat = normal_matrix(rotated, w, c if identity_weights else sandwich_lower(weights, c))
        a_inv_b = psd_solve(info, meat)
        return symmetrize(psd_solve(info, a_inv_b.T))
    v = innovations(problem, rotation, translation)
    dof = jnp.maximum(3 * jnp.sum(problem.mask) - 6, 1).astype(dtype)
    sigma2 = jnp.sum(v * v) / dof
    if identity_weights:
        return sigma2 * psd_inv(info)
    eye = {(i, j): 1.0 if i == j else 0.0 for (i, j) in LOWER}
    meat = normal_matrix(rotated, w, sandwich_lower(weights, eye))
    return symmetrize(psd_solve(info, psd_solve(info, sigma2 * meat).T))


def refine_rotation_implicitly(cost_fn, rotation: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    r"""Attach implicit-function derivatives to a rotation that minimises `cost_fn`.

    Returns $\exp(-H^{-1} g)\,\bar R$ with $\bar R$ = `stop_gradient(rotation)` and $g, H$ the
    gradient and Hessian of $\omega \mapsto$ `cost_fn(exp(ω) R̄)` at 0. At a minimum $g = 0$, so
    the value is unchanged (up to one Newton step of refinement) while its derivative is
    exactly the implicit-function-theorem derivative $-H^{-1}\partial g/\partial\theta$. This
    avoids differentiating `eigh`/SVD (NaN for repeated eigenvalues) or an unrolled loop.
    """
    r_bar = jax.lax.stop_gradient(rotation)

    # exp to second order is exact for g and H at 0 and much cheaper to differentiate twice
    def f(omega):
        w = hat(omega)
        return cost_fn((jnp.eye(3, dtype=w.dtype) + w + 0.5 * w @ w) @ r_bar)

    zero = jnp.zeros(3, dtype=rotation.dtype)
    g = jax.grad(f)(zero)
    h = symmetrize(jax.hessian(f)(zero))
    ok = is_positive_definite(h)
    h = jnp.where(ok, h, jnp.eye(3, dtype=h.dtype))
    g = jnp.where(ok, g, 0.0)
    return so3_exp(-psd_solve(h, g)) @ r_bar


def centred_estimate_covariance(
    objective: AbstractRegistrationObjective, problem: RegistrationProblem, aux, rotation
) -> Float[Array, "6 6"]:
    r"""First-order covariance of paper B's *centroid* estimator (solver `"paper"`).

    That estimator is not the joint optimum, so the joint sandwich does not describe it. With
    $e_i$ the innovation noise ($\mathrm{Cov}\,e_i = C_i = R\Sigma_{t-1,i}R^T + \Sigma_{t,i}$),
    the centred rotation step gives $\delta\omega = -A^{-1}\sum_i J_i^T W_i (e_i - \bar e)$ with
    $J_i = [R M'^i_{t-1}]_\times$ (centred points), $A = \sum J_i^T W_i J_i$, and eq. 15 gives
    $\delta T = \bar e + [R\bar M_{t-1}]_\times\,\delta\omega$. Both are linear in the $e_i$:
    $\delta\theta = \sum_i K_i e_i$ and $\mathrm{Cov} = \sum_i K_i C_i K_i^T$.
    """
    dtype = problem.src.dtype
    mask = problem.mask
    count = jnp.maximum(jnp.sum(mask), 1).astype(dtype)
    src_bar = masked_mean(problem.src, mask)
    src_c = jnp.where(mask[:, None], problem.src - src_bar, 0.0)
    jac = jnp.where(mask[:, None, None], hat(src_c @ rotation.T), 0.0)  # (n, 3, 3)
    s = jax.vmap(objective.innovation_covariance, in_axes=(None, 0))(rotation, aux)
    w_jac = spd_solve3(s, jac)  # W_i J_i
    info = jnp.einsum("nki,nkj->ij", jac, w_jac)
    gain = jnp.swapaxes(w_jac, -1, -2)  # J_i^T W_i, (n, 3, 3)
    gain = gain - jnp.sum(gain, 0) / count  # centring: e_i - ē
    k_rot = -jnp.einsum("ij,njk->nik", psd_solve(info, jnp.eye(3, dtype=dtype)), gain)
    eye = jnp.eye(3, dtype=dtype)
    k_trans = eye / count + jnp.einsum("ij,njk->nik", hat(rotation @ src_bar), k_rot)
    k = jnp.concatenate([k_rot, k_trans], axis=1)  # (n, 6, 3)
    k = jnp.where(mask[:, None, None], k, 0.0)
    if problem.has_covariances:
        c = rotation @ problem.src_cov @ rotation.T + problem.dst_cov
    else:
        v = innovations(problem, rotation, dst_bar_minus(problem, rotation))
        dof = jnp.maximum(3 * jnp.sum(mask) - 6, 1).astype(dtype)
        c = jnp.sum(v * v) / dof * jnp.broadcast_to(eye, s.shape)
    return symmetrize(jnp.einsum("nij,njk,nlk->il", k, c, k))


def dst_bar_minus(problem: RegistrationProblem, rotation) -> Float[Array, "3"]:
    r"""$T = \bar M_t - R \bar M_{t-1}$ (paper B eq. 15)."""
    return masked_mean(problem.dst, problem.mask) - rotation @ masked_mean(
        problem.src, problem.mask
    )
