r"""Euclidean registration without point covariances from the point sets' moments.

Horn's closed form and everything `register` returns with it — the rotation, the translation,
the cost, the RMS residual and the 6×6 covariance $\hat\sigma^2 (J^TJ)^{-1}$ — depend on the
points only through 28 sums: the valid count, the two centroids and the three 3×3 scatter
matrices $C_{ss}, C_{dd}, C_{sd}$. They are taken in **one fused pass** over the points (one
variadic XLA reduction), after which only 3×3 and 4×4 algebra on a few numbers remains. The
general path (`solve_closed_form` + `finalize`) walks the points about ten times: it validates
them, centres them twice, checks both sets for collinearity, and re-evaluates the innovations
for the cost, the residual and the covariance.

Accuracy. The points are shifted by the first valid correspondence before they are summed, so
the scatters lose only $\log_{10}(|\bar s - s_0|^2/\mathrm{spread}^2)$ digits (not the distance
of the cloud from the origin). The sum of squared residuals is
$\mathrm{tr}\,C_{ss} + \mathrm{tr}\,C_{dd} - 2\,\mathrm{tr}(R\,C_{sd})$, whose absolute rounding
error is ~ε(tr C_ss + tr C_dd): in float64 ~1e-16 of the scatter (for 100 points spread over
a metre, an RMS residual of ~1e-5 mm where the exact one is 0); in float32 that would be ~1e-7
of the scatter, too coarse for millimetre residuals of metre-scale clouds, so float32 problems
take a second, exact pass over the innovations for the cost.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._fusion import fused_sums, small_matmul
from .._linalg import inv3, safe_sqrt, symmetrize
from .._results import RESULTS
from ..geometry import hat, quaternion_multiply, quaternion_to_matrix
from ._closed_form import POLISH_STEPS, horn_quaternion, trace_newton_increment
from ._problem import FALLBACK_VARIANCE, check_point_pair, scatter_is_degenerate
from ._solution import RegistrationSolution, translation_first

#: The points are shifted by the mean of the valid ones among the first this many.
REFERENCE_POINTS = 4
_SYMMETRIC = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def _symmetric3(v: list[Array]) -> Float[Array, "3 3"]:
    a, b, c, d, e, f = v
    return jnp.stack([jnp.stack([a, b, c]), jnp.stack([b, d, e]), jnp.stack([c, e, f])])


def point_moments(src: Float[Array, "n 3"], dst: Float[Array, "n 3"], mask: Bool[Array, "n"]):
    r"""Valid count, centroids and centred scatters of the valid, finite correspondences.

    Returns `(count, num_nonfinite, src_bar, dst_bar, c_ss, c_dd, c_sd)` with
    $C_{sd} = \sum_i (s_i - \bar s)(d_i - \bar d)^T$ (the matrix Horn's method maximises
    $\mathrm{tr}(R\,C_{sd})$ for). Non-finite points are left out (and counted); one pass.
    """
    dtype = src.dtype
    # the shift: the mean of the valid, finite ones among the first few correspondences (the
    # origin if none is) — static slices, no search for a valid point and no gather
    head = min(REFERENCE_POINTS, src.shape[0])
    ok_head = mask[:head] & jnp.all(jnp.isfinite(src[:head]) & jnp.isfinite(dst[:head]), -1)
    w_head = ok_head.astype(dtype)[:, None] / jnp.maximum(jnp.sum(ok_head), 1).astype(dtype)
    ref_s, ref_d = jax.lax.stop_gradient(
        (
            jnp.sum(jnp.where(ok_head[:, None], src[:head], 0.0) * w_head, 0),
            jnp.sum(jnp.where(ok_head[:, None], dst[:head], 0.0) * w_head, 0),
        )
    )
    finite = jnp.isfinite(src[:, 0] + src[:, 1] + src[:, 2] + dst[:, 0] + dst[:, 1] + dst[:, 2])
    valid = mask & finite
    x = jnp.where(valid[:, None], src - ref_s, 0.0)
    y = jnp.where(valid[:, None], dst - ref_d, 0.0)
    xs, ys = [x[:, k] for k in range(3)], [y[:, k] for k in range(3)]
    terms = (
        [valid.astype(dtype), (mask & ~finite).astype(dtype)]
        + xs
        + ys
        + [xs[i] * xs[j] for i, j in _SYMMETRIC]
        + [ys[i] * ys[j] for i, j in _SYMMETRIC]
        + [xs[i] * ys[j] for i in range(3) for j in range(3)]
    )
    sums = fused_sums(terms)
    count, num_nonfinite = sums[0], sums[1]
    safe_count = jnp.maximum(count, 1.0)
    x_bar, y_bar = jnp.stack(sums[2:5]) / safe_count, jnp.stack(sums[5:8]) / safe_count
    c_ss = _symmetric3(sums[8:14]) - count * jnp.outer(x_bar, x_bar)
    c_dd = _symmetric3(sums[14:20]) - count * jnp.outer(y_bar, y_bar)
    c_sd = jnp.stack(sums[20:29]).reshape(3, 3) - count * jnp.outer(x_bar, y_bar)
    return count, num_nonfinite, ref_s + x_bar, ref_d + y_bar, c_ss, c_dd, c_sd


def _apply(rotation: Float[Array, "3 3"], x: Float[Array, "3"]) -> Float[Array, "3"]:
    return jnp.sum(rotation * x, axis=1)  # R x without a (batched, tiny) dot


def _newton_quaternion(m: Float[Array, "3 3"], q: Float[Array, "4"]) -> Float[Array, "4"]:
    r"""One Newton step of $\max \mathrm{tr}(R(q) M)$ on the quaternion.

    Applied as $q \leftarrow \mathrm{normalise}((1, \omega/2) \otimes q)$, which agrees with
    $\exp$ to first order (all a Newton step and its implicit derivative need).
    """
    omega = trace_newton_increment(m, quaternion_to_matrix(q))
    step = jnp.concatenate([jnp.ones((1,), q.dtype), 0.5 * omega])
    q = quaternion_multiply(step, q)
    return q / jnp.sqrt(jnp.sum(q * q))


def register_euclidean_moments(
    src: Float[Array, "n 3"],
    dst: Float[Array, "n 3"],
    mask: Bool[Array, "n"] | None = None,
    *,
    throw: bool = True,
) -> RegistrationSolution:
    r"""`register(src, dst, mask=mask)` (Euclidean, closed form, no covariances) from moments.

    The same estimate, result codes and fallbacks as the general path (they agree to ~1e-11
    relative in float64; tested at 1e-9); the covariance is $\hat\sigma^2 A^{-1}$,
    $A = \sum_i J_i^TJ_i$ with
    $J_i = [[R s_i]_\times, -I]$, inverted blockwise through its 3×3 Schur complement
    $R(\mathrm{tr}\,C_{ss} I - C_{ss})R^T$. Gradients: implicit-function derivatives through a
    last Newton step whose matrix carries them (no eigen-solver is differentiated).
    """
    src, dst, mask = check_point_pair(src, dst, mask)
    dtype = src.dtype
    eye = jnp.eye(3, dtype=dtype)

    count, num_nonfinite, src_bar, dst_bar, c_ss, c_dd, c_sd = point_moments(src, dst, mask)
    too_few = count < 3
    degenerate = ~too_few & (scatter_is_degenerate(c_ss) | scatter_is_degenerate(c_dd))
    result = RESULTS.where(num_nonfinite > 0, RESULTS.nonfinite_data, RESULTS.successful)
    result = RESULTS.where(too_few & (result == RESULTS.successful), RESULTS.too_few_points, result)
    result = RESULTS.where(
        degenerate & (result == RESULTS.successful), RESULTS.degenerate_points, result
    )
    # an unsolvable problem is swapped for a well-posed stand-in (finite values and gradients)
    unsolved = result != RESULTS.successful
    count = jnp.where(unsolved, 3.0, count)
    c_ss, c_dd, c_sd = (jnp.where(unsolved, eye, c) for c in (c_ss, c_dd, c_sd))
    src_bar, dst_bar = (jnp.where(unsolved, 0.0, c) for c in (src_bar, dst_bar))

    # Horn's quaternion, Newton polish on SO(3) (values only), then one Newton step whose
    # matrix carries derivatives: its value is the optimum, its derivative the implicit one
    m = jax.lax.stop_gradient(c_sd)
    q = horn_quaternion(m, 0.5 * (jnp.trace(c_ss) + jnp.trace(c_dd)))
    for _ in range(POLISH_STEPS):
        q = _newton_quaternion(m, q)
    q = _newton_quaternion(c_sd, jax.lax.stop_gradient(q))
    q = jnp.where(q[0] < 0, -q, q)
    rotation = quaternion_to_matrix(q)
    translation = dst_bar - _apply(rotation, src_bar)

    tr_ss = jnp.trace(c_ss)
    if jnp.dtype(dtype) == jnp.float64:
        sse = jnp.maximum(tr_ss + jnp.trace(c_dd) - 2.0 * jnp.sum(rotation * c_sd.T), 0.0)
    else:  # float32: an exact pass (see the module docstring)
        ok = (mask & jnp.all(jnp.isfinite(src) & jnp.isfinite(dst), -1))[:, None]
        # sanitised before use: a NaN left in a masked point would poison the gradient of R
        v = jnp.where(ok, dst, 0.0) - small_matmul(jnp.where(ok, src, 0.0), rotation.T)
        sse = jnp.sum(jnp.where(ok, v - translation, 0.0) ** 2)
        sse = jnp.where(unsolved, 0.0, sse)
    sigma2 = sse / jnp.maximum(3.0 * count - 6.0, 1.0)
    # A⁻¹ blockwise: Schur complement S = R (tr C_ss I − C_ss) Rᵀ, c = R s̄, A₁₂ = n [c]×
    s_inv = small_matmul(small_matmul(rotation, inv3(tr_ss * eye - c_ss)), rotation.T)
    c_hat = hat(_apply(rotation, src_bar))
    s_inv_c = small_matmul(s_inv, c_hat)
    a_inv = jnp.concatenate(
        [
            jnp.concatenate([s_inv, -s_inv_c], 1),
            jnp.concatenate([-s_inv_c.T, eye / count - small_matmul(c_hat, s_inv_c)], 1),
        ],
        0,
    )
    covariance = translation_first(symmetrize(sigma2 * a_inv))

    covariance = jnp.where(unsolved, FALLBACK_VARIANCE * jnp.eye(6, dtype=dtype), covariance)
    sol = RegistrationSolution(
        rotation=jnp.where(unsolved, eye, rotation),
        quaternion=jnp.where(unsolved, jnp.eye(4, dtype=dtype)[0], q),
        translation=jnp.where(unsolved, 0.0, translation),
        covariance=covariance,
        cost=jnp.where(unsolved, 0.0, sse),
        residual=jnp.where(unsolved, 0.0, safe_sqrt(sse / count)),
        num_steps=jnp.asarray(0, dtype=jnp.int32),
        result=result,
    )
    if throw:
        sol = result.error_if(sol, result != RESULTS.successful)
    return sol
