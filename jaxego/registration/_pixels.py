r"""Image-space maximum likelihood: motion and points from pixel measurements (beyond paper B).

Unknowns: the motion $(R, T)$ and the points $X_i$ in the source frame. Measurements: the pixel
triples $p_i = \pi(X_i) + e_i$ at $t-1$ and $p'_i = \pi(R X_i + T) + f_i$ at $t$, with
independent Gaussian pixel noise. The negative log-likelihood is the reprojection error
$\sum_i |W^{1/2}(p_i - \pi(X_i))|^2 + |W^{1/2}(p'_i - \pi(RX_i + T))|^2$ — two-view bundle
adjustment with a known stereo rig. It is minimised by Levenberg–Marquardt in which the 3×3 point
blocks are eliminated (Schur complement), so each step solves a 6×6 system: $O(n)$ per step,
written per component over the points' `(n,)` arrays (analytic projection Jacobians). The
covariance is the inverse of the reduced (Schur) information, i.e. the pixel-level CRLB evaluated
at the estimate. Gradients: a last exact-Newton step (exact per-point Hessian blocks) on
`stop_gradient`-ed values attaches implicit-function derivatives.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._compiled import compiled
from .._fusion import fused_sums, small_matmul
from .._linalg import psd_inv, psd_solve, symmetrize
from .._lower import LOWER, symmetric_from_lower
from .._results import RESULTS
from ..geometry import quaternion_to_matrix, so3_exp
from ..sensors import StereoCamera
from ._closed_form import horn_quaternion, solve_closed_form
from ._components import inverse_lower
from ._joint import solve_joint
from ._objectives import MaximumLikelihood
from ._problem import RegistrationProblem, check_mask, check_points, make_problem
from ._register import default_tolerances, finalize
from ._solution import RegistrationSolution


class _LMState(eqx.Module):
    rotation: Array
    translation: Array
    points: Array
    cost: Array
    damping: Array
    step: Array
    done: Array


def _projection_jacobian(camera, p):
    r"""Rows of $\partial(u_l, v, u_r)/\partial p$ at points `p` (three `(n,)` arrays):
    $\frac{f}{Z}[1, 0, -X/Z]$, $\frac{f}{Z}[0, 1, -Y/Z]$, $\frac{f}{Z}[1, 0, -(X - b)/Z]$,
    with `project`'s depth floor; and the projected pixels themselves."""
    x, y, z = p
    tiny = jnp.finfo(z.dtype).tiny ** 0.5
    z = jnp.where(z > tiny, z, tiny)
    f = camera.focal_px
    fz = f / z
    xb = x - camera.baseline
    pixels = (camera.cx + fz * x, camera.cy + fz * y, camera.cx + fz * xb)
    zero = jnp.zeros_like(z)
    rows = ((fz, zero, -fz * x / z), (zero, fz, -fz * y / z), (fz, zero, -fz * xb / z))
    return pixels, rows


def _reprojection_cost(camera, w_sqrt, rotation, translation, pix_src, pix_dst, points, weight):
    r"""$\sum_i |W^{1/2}(p_i - \pi(X_i))|^2 + |W^{1/2}(p'_i - \pi(RX_i + T))|^2$ over the points
    with `weight` 1 (points `(3, n)`, pixels three `(n,)` arrays each)."""
    y = [sum(rotation[i, j] * points[j] for j in range(3)) + translation[i] for i in range(3)]
    pix_s, _ = _projection_jacobian(camera, points)
    pix_d, _ = _projection_jacobian(camera, y)
    sq = sum(w_sqrt[c] ** 2 * ((pix_s[c] - pix_src[c]) ** 2 + (pix_d[c] - pix_dst[c]) ** 2)
             for c in range(3))  # fmt: skip
    return jnp.sum(weight * sq)


def _lm_blocks(camera, w_sqrt, rotation, translation, pix_src, pix_dst, points, weight):
    r"""Gauss–Newton blocks of the reprojection error at $m = 0$, per component (`(n,)`
    arrays; XLA's CPU backend vectorises that, not a per-point `jacfwd` on `(n, 3)` blocks).

    Only the destination view depends on the motion: with $y_i = R X_i + T$ and
    $P = \partial\pi/\partial y$, $J_m = W^{1/2} P\,[-[RX_i]_\times,\ I]$,
    $J_x = W^{1/2} P R$ (and $W^{1/2}\,\partial\pi/\partial X$ for the source view). Returns
    `U` (6×6, summed), `W_i` as `w[a][k]` (a: motion, k: point coordinate), `V_i` lower
    entries, `g_m` (6,) and `g_x` (three arrays); `weight` (0/1) removes padded points (their
    `V_i` becomes the identity).
    """
    rx = [sum(rotation[i, j] * points[j] for j in range(3)) for i in range(3)]
    y = [rx[i] + translation[i] for i in range(3)]
    pix_s, jac_s = _projection_jacobian(camera, points)
    pix_d, jac_d = _projection_jacobian(camera, y)
    res_s = [weight * w_sqrt[c] * (pix_s[c] - pix_src[c]) for c in range(3)]
    res_d = [weight * w_sqrt[c] * (pix_d[c] - pix_dst[c]) for c in range(3)]
    ps = [[weight * w_sqrt[c] * jac_s[c][k] for k in range(3)] for c in range(3)]
    pd = [[weight * w_sqrt[c] * jac_d[c][k] for k in range(3)] for c in range(3)]
    # ∂y/∂δω = −[RX]×, ∂y/∂δT = I; ∂y/∂X = R
    minus_hat = [[None, rx[2], -rx[1]], [-rx[2], None, rx[0]], [rx[1], -rx[0], None]]
    jm = [[sum(pd[c][k] * minus_hat[k][a] for k in range(3) if minus_hat[k][a] is not None)
           for a in range(3)] + [pd[c][a] for a in range(3)] for c in range(3)]  # fmt: skip
    jx = [[sum(pd[c][k] * rotation[k, j] for k in range(3)) for j in range(3)] for c in range(3)]
    pairs = [(a, b) for a in range(6) for b in range(a + 1)]
    sums = fused_sums(
        [sum(jm[c][a] * jm[c][b] for c in range(3)) for a, b in pairs]
        + [sum(jm[c][a] * res_d[c] for c in range(3)) for a in range(6)]
    )
    u = symmetric_from_lower(sums[: len(pairs)], 6)
    gm = jnp.stack(sums[len(pairs) : len(pairs) + 6])
    w = [[sum(jm[c][a] * jx[c][k] for c in range(3)) for k in range(3)] for a in range(6)]
    v = {(i, j): sum(ps[c][i] * ps[c][j] + jx[c][i] * jx[c][j] for c in range(3))
         + (1.0 - weight) * (1.0 if i == j else 0.0) for (i, j) in LOWER}  # fmt: skip
    gx = [sum(ps[c][k] * res_s[c] + jx[c][k] * res_d[c] for c in range(3)) for k in range(3)]
    return u, w, v, gm, gx


def _lm_step(u, w, v, gm, gx, damping):
    """A damped Newton/Gauss–Newton step with the point blocks eliminated (Schur complement),
    on per-component blocks (`_lm_blocks`, `_exact_blocks`): returns `(δm, δx, reduced)`, the
    last the Schur complement (the motion's reduced information)."""
    u_d = u + damping * jnp.diag(jnp.diag(u))
    v_inv = inverse_lower({(i, j): x * (1.0 + damping) if i == j else x for (i, j), x in v.items()})
    full = lambda i, j: v_inv[max(i, j), min(i, j)]  # noqa: E731
    apply = lambda x: [sum(full(i, k) * x[k] for k in range(3)) for i in range(3)]  # noqa: E731
    v_inv_wt = [apply(w[a]) for a in range(6)]
    v_inv_gx = apply(gx)
    pairs = [(a, b) for a in range(6) for b in range(a + 1)]
    sums = fused_sums(
        [sum(w[a][k] * v_inv_wt[b][k] for k in range(3)) for a, b in pairs]
        + [sum(w[a][k] * v_inv_gx[k] for k in range(3)) for a in range(6)]
    )
    reduced = symmetric_from_lower([-x for x in sums[: len(pairs)]], 6, base=u_d)
    dm = psd_solve(reduced, -gm + jnp.stack(sums[len(pairs) :]))
    dx = [-v_inv_gx[k] - sum(v_inv_wt[a][k] * dm[a] for a in range(6)) for k in range(3)]
    return dm, dx, symmetrize(reduced)


def _exact_blocks(camera, w_sqrt, rotation, translation, pix_src, pix_dst, points, weight):
    r"""The blocks of `_lm_blocks` with the *exact* second derivatives of $\frac12|r|^2$:
    forward-over-reverse derivatives of the per-component cost along the six motion
    directions and the three point coordinates (one tangent moves every point's coordinate
    $k$ at once; the points do not interact, so it gives column $k$ of every $V_i$ and
    $W_i$)."""
    dtype = rotation.dtype
    n = points.shape[1]

    def cost(m, x):
        r, t = so3_exp(m[:3]) @ rotation, translation + m[3:]
        return 0.5 * _reprojection_cost(camera, w_sqrt, r, t, pix_src, pix_dst, x, weight)

    m0 = jnp.zeros(6, dtype)
    grad = jax.grad(cost, argnums=(0, 1))
    gm, gx = grad(m0, points)
    eye6, eye3 = jnp.eye(6, dtype=dtype), jnp.eye(3, dtype=dtype)
    dirs_m = jnp.concatenate([eye6, jnp.zeros((3, 6), dtype)])
    dirs_x = jnp.concatenate([jnp.zeros((6, 3, n), dtype),
                              jnp.broadcast_to(eye3[:, :, None], (3, 3, n))])  # fmt: skip
    hm, hx = jax.vmap(lambda dm, dx: jax.jvp(grad, (m0, points), (dm, dx))[1])(dirs_m, dirs_x)
    u = symmetrize(hm[:6])
    w = [[hx[a, k] for k in range(3)] for a in range(6)]
    v = {(i, j): 0.5 * (hx[6 + j, i] + hx[6 + i, j]) + (1.0 - weight) * (1.0 if i == j else 0.0)
         for (i, j) in LOWER}  # fmt: skip
    return u, w, v, gm, [gx[k] for k in range(3)]


def _check_initial(initial, dtype):
    """Trace-time check of `register_pixels`'s `initial=(rotation, translation)`."""
    try:
        rotation, translation = initial
    except (TypeError, ValueError):
        raise ValueError("initial must be a pair (rotation (3, 3), translation (3,))") from None
    rotation, translation = jnp.asarray(rotation), jnp.asarray(translation)
    if rotation.shape != (3, 3) or translation.shape != (3,):
        raise ValueError(
            "initial must be (rotation (3, 3), translation (3,)), got shapes "
            f"{rotation.shape} and {translation.shape}"
        )
    for name, x in (("rotation", rotation), ("translation", translation)):
        if not jnp.issubdtype(x.dtype, jnp.floating):
            raise ValueError(f"initial {name} must be floating, got dtype {x.dtype}")
    return jax.lax.stop_gradient((rotation.astype(dtype), translation.astype(dtype)))


def _valid_pixels(camera, src_pixels, dst_pixels, var, mask):
    """The pixels and variance a solve can use: a bad variance replaced by 1, pixels that
    are not finite or not a valid disparity out of the mask (replaced by a finite filler).
    Returns `(var, use, src_pixels, dst_pixels, (bad_var, nonfinite_var, nonfinite_pixels,
    invalid_pixels))`."""
    dtype = src_pixels.dtype
    nonfinite_var = ~jnp.all(jnp.isfinite(var))
    bad_var = nonfinite_var | ~jnp.all(var > 0)
    var = jnp.where(bad_var, 1.0, var)
    disparity_ok = camera.valid_disparity(src_pixels) & camera.valid_disparity(dst_pixels)
    finite = jnp.all(jnp.isfinite(src_pixels), -1) & jnp.all(jnp.isfinite(dst_pixels), -1)
    invalid_pixels = jnp.any(mask & finite & ~disparity_ok)
    use = mask & finite & disparity_ok
    filler = jnp.array([1.0, 0.0, 0.0], dtype)
    src_pixels = jnp.where(use[:, None], src_pixels, filler)
    dst_pixels = jnp.where(use[:, None], dst_pixels, filler)
    return var, use, src_pixels, dst_pixels, (bad_var, nonfinite_var, jnp.any(mask & ~finite),
                                              invalid_pixels)  # fmt: skip


def _initial_motion(objective, problem, aux, initial, dtype):
    """The LM's start: the 3D ML joint registration of the triangulated points, or the
    user's `initial` (its rotation replaced by the nearest rotation). Returns
    `(rotation, translation, bad_initial)`."""
    if initial is None:
        # 3D ML joint registration of the triangulated points (same problem, no re-validation)
        r_cf, t_cf, _ = solve_closed_form(problem)
        d_rtol, d_atol = default_tolerances(dtype)
        r_init, t_init, _, _ = solve_joint(
            objective, problem, aux, r_cf, t_cf, max_steps=50, rtol=d_rtol, atol=d_atol
        )
        return r_init, t_init, jnp.array(False)
    r_init, t_init = _check_initial(initial, dtype)
    bad_initial = ~(jnp.all(jnp.isfinite(r_init)) & jnp.all(jnp.isfinite(t_init)))
    r_init = jnp.where(bad_initial, jnp.eye(3, dtype=dtype), r_init)
    t_init = jnp.where(bad_initial, 0.0, t_init)
    # nearest rotation (polar factor): Horn's q maximising tr(R(q) r_initᵀ) = <R, r_init>
    bound = jnp.sqrt(3.0) * jnp.sqrt(jnp.sum(r_init * r_init))
    return quaternion_to_matrix(horn_quaternion(r_init.T, bound)), t_init, bad_initial


def _columns(pixels):
    return tuple(pixels[:, c] for c in range(3))


def _levenberg_marquardt(camera, w_sqrt, src_pixels, dst_pixels, weight, r0, t0, x0, *,
                         max_steps, rtol, atol) -> _LMState:  # fmt: skip
    """Levenberg–Marquardt over the motion and the points (the points' blocks eliminated),
    from `(r0, t0, x0)` with the pixels as constants (no gradient: `_implicit_step`
    attaches it). Stops once an accepted step lowers the cost by at most `rtol·cost + atol`,
    the damping exceeds 1e12, or after `max_steps`."""
    pix_src, pix_dst = jax.lax.stop_gradient((_columns(src_pixels), _columns(dst_pixels)))
    dtype = weight.dtype

    def total_cost(r, t, x):  # x: (3, n), the points per component
        return _reprojection_cost(camera, w_sqrt, r, t, pix_src, pix_dst, x, weight)

    def cond(s):
        return ~s.done & (s.step < max_steps)

    def body(s):
        u, w, v, gm, gx = _lm_blocks(camera, w_sqrt, s.rotation, s.translation, pix_src,
                                     pix_dst, s.points, weight)  # fmt: skip
        dm, dx, _ = _lm_step(u, w, v, gm, gx, s.damping)
        r_new = so3_exp(dm[:3]) @ s.rotation
        t_new = s.translation + dm[3:]
        x_new = s.points + weight * jnp.stack(dx)
        c_new = total_cost(r_new, t_new, x_new)
        accept = jnp.isfinite(c_new) & (c_new < s.cost)
        small = accept & ((s.cost - c_new) <= rtol * s.cost + atol)
        return _LMState(
            rotation=jnp.where(accept, r_new, s.rotation),
            translation=jnp.where(accept, t_new, s.translation),
            points=jnp.where(accept, x_new, s.points),
            cost=jnp.where(accept, c_new, s.cost),
            damping=jnp.where(accept, s.damping / 10, s.damping * 10),
            step=s.step + 1,
            done=small | (s.damping > 1e12) | (s.cost <= 0),
        )

    r0, t0, x0 = jax.lax.stop_gradient((r0, t0, x0.T))
    state = _LMState(r0, t0, x0, total_cost(r0, t0, x0), jnp.asarray(1e-3, dtype),
                     jnp.array(0), jnp.array(False))  # fmt: skip
    return jax.lax.while_loop(cond, body, state)


def _implicit_step(camera, w_sqrt, src_pixels, dst_pixels, weight, state: _LMState):
    """One exact-Newton step on the `stop_gradient`-ed optimum: it moves nothing at the
    optimum and attaches the implicit-function derivatives with respect to the pixels (and
    the variance). Exact curvature where it is positive definite (it is at a well-posed
    optimum), Gauss–Newton otherwise. Returns `(rotation, translation, points (3, n),
    covariance)`, the covariance the inverse of the reduced Gauss–Newton information, ordered
    rotation first."""
    r_bar, t_bar, x_bar = jax.lax.stop_gradient((state.rotation, state.translation, state.points))
    live = (_columns(src_pixels), _columns(dst_pixels))
    exact = _exact_blocks(camera, w_sqrt, r_bar, t_bar, *live, x_bar, weight)
    gn = _lm_blocks(camera, w_sqrt, r_bar, t_bar, *live, x_bar, weight)
    dm_try, _, _ = _lm_step(*jax.lax.stop_gradient(exact), 0.0)
    ok = jnp.all(jnp.isfinite(dm_try))
    u, w, v, gm, gx = jax.tree.map(lambda a, b: jnp.where(ok, a, b), exact, gn)
    dm, _, _ = _lm_step(u, w, v, gm, gx, 0.0)
    _, _, reduced_gn = _lm_step(*jax.lax.stop_gradient(gn), 0.0)
    rotation = small_matmul(so3_exp(dm[:3]), r_bar)
    return rotation, t_bar + dm[3:], x_bar, psd_inv(reduced_gn)


def register_pixels(
    src_pixels: Float[Array, "n 3"],
    dst_pixels: Float[Array, "n 3"],
    pixel_variance: float | Float[Array, ""] | Float[Array, "3"],
    *,
    camera: StereoCamera,
    mask: Bool[Array, "n"] | None = None,
    max_steps: int = 30,
    rtol: float | None = None,
    atol: float | None = None,
    initial: tuple[Float[Array, "3 3"], Float[Array, "3"]] | None = None,
    throw: bool = True,
) -> RegistrationSolution:
    r"""Image-space ML registration from stereo pixel triples `(u_left, v, u_right)`.

    Starts from the 3D ML joint registration of the triangulated points (or from `initial`),
    then minimises the reprojection error over motion and points (see module docstring). Same
    conventions as `register`: `dst ≈ R @ src + T`, covariance in $(\delta T, \delta\omega)$.

    Args:
        src_pixels, dst_pixels: `(n, 3)` pixel triples at $t-1$ and $t$ (n ≥ 3, static).
        pixel_variance: pixel noise variance, scalar or per coordinate `(3,)` (px²).
        camera: the rectified stereo camera.
        mask: `(n,)` bool of correspondences to use.
        max_steps: LM iteration cap (static).
        rtol, atol: the LM steps stop once an accepted step lowers the cost by at most
            `rtol · cost + atol` (defaults from the dtype, as `register`'s).
        initial: optional start `(rotation (3, 3), translation (3,))` of the motion, e.g. an ML
            joint `register` of the same points already at hand (skips that solve) or a motion
            prior; the rotation is replaced by the nearest rotation (its polar factor).
            Non-finite values flag `nonfinite_data`. Not differentiated (the result's
            derivatives are implicit).
        throw: raise if the result is not successful.

    Returns:
        A `RegistrationSolution`; `cost` is the whitened reprojection error, `residual` the RMS
        3D residual between the estimated points mapped by the motion and the triangulated
        destination points.
    """
    # a Python-number variance is traced, not a static setting: a new value reuses the program
    if isinstance(pixel_variance, (int, float)) and not isinstance(pixel_variance, bool):
        dtype = jnp.asarray(src_pixels).dtype
        pixel_variance = jnp.asarray(pixel_variance, dtype if jnp.issubdtype(dtype, jnp.floating)
                                     else None)  # fmt: skip
    return _register_pixels(camera, src_pixels, dst_pixels, pixel_variance, mask=mask,
                            max_steps=max_steps, rtol=rtol, atol=atol, initial=initial,
                            throw=throw)  # fmt: skip


@compiled
def _register_pixels(
    camera: StereoCamera,
    src_pixels: Float[Array, "n 3"],
    dst_pixels: Float[Array, "n 3"],
    pixel_variance: float | Float[Array, ""] | Float[Array, "3"],
    *,
    mask: Bool[Array, "n"] | None = None,
    max_steps: int = 30,
    rtol: float | None = None,
    atol: float | None = None,
    initial: tuple[Float[Array, "3 3"], Float[Array, "3"]] | None = None,
    throw: bool = True,
) -> RegistrationSolution:
    """`register_pixels` compiled (a traced variance)."""
    src_pixels = check_points("src_pixels", src_pixels)
    n = src_pixels.shape[0]
    dst_pixels = check_points("dst_pixels", dst_pixels, n)
    if src_pixels.dtype != dst_pixels.dtype:
        raise ValueError("src_pixels and dst_pixels must share a dtype")
    dtype = src_pixels.dtype
    if jnp.asarray(camera.focal_px).dtype != dtype:
        raise ValueError(f"the camera is {jnp.asarray(camera.focal_px).dtype} but the pixels are "
                         f"{dtype}: build the camera in the pixels' dtype (after "
                         "jax_enable_x64 for float64)")  # fmt: skip
    var = jnp.asarray(pixel_variance, dtype=dtype)
    if var.shape not in ((), (3,)):
        raise ValueError(f"pixel_variance must be a scalar or shape (3,), got {var.shape}")
    var = jnp.broadcast_to(var, (3,))
    mask = check_mask(mask, n)
    rtol = default_tolerances(dtype)[0] if rtol is None else rtol
    atol = default_tolerances(dtype)[1] if atol is None else atol

    var, use, src_pixels, dst_pixels, flags = _valid_pixels(camera, src_pixels, dst_pixels,
                                                            var, mask)  # fmt: skip
    bad_var, nonfinite_var, nonfinite_pixels, invalid_pixels = flags
    src_pts, src_cov = camera.triangulate(src_pixels, var)
    dst_pts, dst_cov = camera.triangulate(dst_pixels, var)
    problem, result = make_problem(src_pts, dst_pts, src_cov, dst_cov, use)
    objective = MaximumLikelihood()
    aux = objective.precompute(problem.src_cov, problem.dst_cov)
    r_init, t_init, bad_initial = _initial_motion(objective, problem, aux, initial, dtype)
    result = RESULTS.where(
        bad_var & ~nonfinite_var & (result == RESULTS.successful),
        RESULTS.invalid_covariance,
        result,
    )
    result = RESULTS.where(
        nonfinite_pixels | nonfinite_var | bad_initial, RESULTS.nonfinite_data, result
    )
    result = RESULTS.where(
        invalid_pixels & (result == RESULTS.successful), RESULTS.invalid_pixels, result
    )
    # an unsolvable problem runs on a stand-in (its own points seen exactly, from rest)
    use = problem.mask
    unsolvable = result != RESULTS.successful
    stand_px = camera.project(problem.src)
    src_pixels = jnp.where(unsolvable, stand_px, src_pixels)
    dst_pixels = jnp.where(unsolvable, stand_px, dst_pixels)
    w_sqrt = 1.0 / jnp.sqrt(var)
    weight = use.astype(dtype)
    r0 = jnp.where(unsolvable, jnp.eye(3, dtype=dtype), r_init)
    t0 = jnp.where(unsolvable, 0.0, t_init)
    x0 = jnp.where(unsolvable, problem.src, src_pts)

    state = _levenberg_marquardt(camera, jax.lax.stop_gradient(w_sqrt), src_pixels, dst_pixels,
                                 weight, r0, t0, x0, max_steps=max_steps, rtol=rtol,
                                 atol=atol)  # fmt: skip
    lm_result = RESULTS.where(state.done, RESULTS.successful, RESULTS.max_steps_reached)
    result = RESULTS.where(result == RESULTS.successful, lm_result, result)
    rotation, translation, x_bar, covariance = _implicit_step(camera, w_sqrt, src_pixels,
                                                              dst_pixels, weight, state)  # fmt: skip
    cost = jax.lax.stop_gradient(state.cost)
    return finalize(
        objective,
        RegistrationProblem(x_bar.T, problem.dst, problem.src_cov, problem.dst_cov, use, True),
        aux,
        rotation,
        translation,
        state.step,
        result,
        covariance=covariance,
        cost=cost,
        throw=throw,
    )
