r"""Image-space maximum likelihood: motion and points from pixel measurements (beyond paper B).

Unknowns: the motion $(R, T)$ and the points $X_i$ in the source frame. Measurements: the pixel
triples $p_i = \pi(X_i) + e_i$ at $t-1$ and $p'_i = \pi(R X_i + T) + f_i$ at $t$, with
independent Gaussian pixel noise. The negative log-likelihood is the reprojection error
$\sum_i |W^{1/2}(p_i - \pi(X_i))|^2 + |W^{1/2}(p'_i - \pi(RX_i + T))|^2$ — two-view bundle
adjustment with a known stereo rig. It is minimised by Levenberg–Marquardt in which the 3×3 point
blocks are eliminated (Schur complement), so each step solves a 6×6 system: $O(n)$ per step. The
covariance is the inverse of the reduced (Schur) information, i.e. the pixel-level CRLB evaluated
at the estimate. Gradients: a last exact-Newton step (exact per-point Hessian blocks) on
`stop_gradient`-ed values attaches implicit-function derivatives.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._compiled import compiled
from .._numerics import psd_inv, psd_solve, small_matmul, spd_solve3, symmetrize
from .._results import RESULTS
from ..geometry import quaternion_to_matrix, so3_exp
from ..sensors import StereoCamera
from ._closed_form import horn_quaternion, solve_closed_form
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


def _point_residual(camera, weights_sqrt, rotation, translation, pix_src, pix_dst, m, x):
    """Whitened 6-vector of one point; `m = (δω, δT)` perturbs the motion."""
    r = small_matmul(so3_exp(m[:3]), rotation)
    t = translation + m[3:]
    r_src = (camera.project(x) - pix_src) * weights_sqrt
    r_dst = (camera.project(small_matmul(r, x[:, None])[:, 0] + t) - pix_dst) * weights_sqrt
    return jnp.concatenate([r_src, r_dst])


@functools.partial(jax.jit, static_argnames="exact")  # traced once per `exact` per shape
def _blocks(camera, w_sqrt, rotation, translation, pix_src, pix_dst, points, mask, *, exact: bool):
    """Per-point normal-equation blocks at m = 0: U_i (6×6), W_i (6×3), V_i (3×3), g_m, g_x."""
    dtype = points.dtype
    zero = jnp.zeros(6, dtype=dtype)

    def one(ps, pd, x):
        f = lambda m, x: _point_residual(camera, w_sqrt, rotation, translation, ps, pd, m, x)
        res = f(zero, x)
        if exact:
            c = lambda z: 0.5 * jnp.sum(f(z[:6], z[6:]) ** 2)
            z = jnp.concatenate([zero, x])
            h = jax.hessian(c)(z)
            g = jax.grad(c)(z)
            return h[:6, :6], h[:6, 6:], h[6:, 6:], g[:6], g[6:], res
        jm, jx = jax.jacfwd(f, argnums=(0, 1))(zero, x)
        jmt, jxt = jm.T, jx.T
        return (
            small_matmul(jmt, jm),
            small_matmul(jmt, jx),
            small_matmul(jxt, jx),
            small_matmul(jmt, res[:, None])[:, 0],
            small_matmul(jxt, res[:, None])[:, 0],
            res,
        )

    u, w, v, gm, gx, res = jax.vmap(one)(pix_src, pix_dst, points)
    m3 = mask[:, None, None]
    eye3 = jnp.eye(3, dtype=dtype)
    u = jnp.where(m3, u, 0.0)
    w = jnp.where(m3, w, 0.0)
    v = jnp.where(m3, v, eye3)
    gm = jnp.where(mask[:, None], gm, 0.0)
    gx = jnp.where(mask[:, None], gx, 0.0)
    res = jnp.where(mask[:, None], res, 0.0)
    return u.sum(0), w, v, gm.sum(0), gx, res


def _schur_step(u, w, v, gm, gx, damping):
    """Damped Newton/GN step with the point blocks eliminated; returns (δm, δx, reduced info)."""
    eye3 = jnp.eye(3, dtype=u.dtype)
    u_d = u + damping * jnp.diag(jnp.diag(u))
    v_d = v + damping * (jnp.diagonal(v, axis1=-2, axis2=-1)[..., None] * eye3)
    v_inv_wt = spd_solve3(v_d, jnp.swapaxes(w, -1, -2))  # (n, 3, 6)
    v_inv_gx = spd_solve3(v_d, gx[..., None])[..., 0]
    reduced = symmetrize(u_d - jnp.sum(small_matmul(w, v_inv_wt), axis=0))
    rhs = -gm + jnp.sum(small_matmul(w, v_inv_gx[..., None])[..., 0], axis=0)
    dm = psd_solve(reduced, rhs)
    dx = -v_inv_gx - jnp.sum(v_inv_wt * dm, axis=-1)
    return dm, dx, reduced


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


@compiled
def register_pixels(
    camera: StereoCamera,
    src_pixels: Float[Array, "n 3"],
    dst_pixels: Float[Array, "n 3"],
    pixel_variance: float | Float[Array, ""] | Float[Array, "3"],
    *,
    mask: Bool[Array, "n"] | None = None,
    max_steps: int = 30,
    rtol: float | None = None,
    initial: tuple[Float[Array, "3 3"], Float[Array, "3"]] | None = None,
    throw: bool = True,
) -> RegistrationSolution:
    r"""Image-space ML registration from stereo pixel triples `(u_left, v, u_right)`.

    Starts from the 3D ML joint registration of the triangulated points (or from `initial`),
    then minimises the reprojection error over motion and points (see module docstring). Same
    conventions as `register`: `dst ≈ R @ src + T`, covariance in $(\delta\omega, \delta T)$.

    Args:
        camera: the rectified stereo camera.
        src_pixels, dst_pixels: `(n, 3)` pixel triples at $t-1$ and $t$ (n ≥ 3, static).
        pixel_variance: pixel noise variance, scalar or per coordinate `(3,)` (px²).
        mask: `(n,)` bool of correspondences to use.
        max_steps: LM iteration cap (static).
        rtol: relative cost-decrease tolerance (default from dtype).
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
    src_pixels = check_points("src_pixels", src_pixels)
    n = src_pixels.shape[0]
    dst_pixels = check_points("dst_pixels", dst_pixels, n)
    if src_pixels.dtype != dst_pixels.dtype:
        raise ValueError("src_pixels and dst_pixels must share a dtype")
    dtype = src_pixels.dtype
    var = jnp.asarray(pixel_variance, dtype=dtype)
    if var.shape not in ((), (3,)):
        raise ValueError(f"pixel_variance must be a scalar or shape (3,), got {var.shape}")
    var = jnp.broadcast_to(var, (3,))
    mask = check_mask(mask, n)
    rtol = default_tolerances(dtype)[0] if rtol is None else rtol

    nonfinite_var = ~jnp.all(jnp.isfinite(var))
    bad_var = nonfinite_var | ~jnp.all(var > 0)
    var = jnp.where(bad_var, 1.0, var)
    disparity_ok = camera.valid_disparity(src_pixels) & camera.valid_disparity(dst_pixels)
    finite = jnp.all(jnp.isfinite(src_pixels), -1) & jnp.all(jnp.isfinite(dst_pixels), -1)
    invalid_pixels = jnp.any(mask & finite & ~disparity_ok)
    use = mask & finite & disparity_ok
    src_pixels = jnp.where(use[:, None], src_pixels, jnp.array([1.0, 0.0, 0.0], dtype))
    dst_pixels = jnp.where(use[:, None], dst_pixels, jnp.array([1.0, 0.0, 0.0], dtype))

    src_pts, src_cov = camera.triangulate(src_pixels, var)
    dst_pts, dst_cov = camera.triangulate(dst_pixels, var)
    problem, result = make_problem(src_pts, dst_pts, src_cov, dst_cov, use)
    objective = MaximumLikelihood()
    aux = objective.precompute(problem.src_cov, problem.dst_cov)
    if initial is None:
        # 3D ML joint registration of the triangulated points (same problem, no re-validation)
        r_cf, t_cf, _ = solve_closed_form(problem)
        d_rtol, d_atol = default_tolerances(dtype)
        r_init, t_init, _, _ = solve_joint(
            objective, problem, aux, r_cf, t_cf, max_steps=50, rtol=d_rtol, atol=d_atol
        )
        bad_initial = jnp.array(False)
    else:
        r_init, t_init = _check_initial(initial, dtype)
        bad_initial = ~(jnp.all(jnp.isfinite(r_init)) & jnp.all(jnp.isfinite(t_init)))
        r_init = jnp.where(bad_initial, jnp.eye(3, dtype=dtype), r_init)
        t_init = jnp.where(bad_initial, 0.0, t_init)
        # nearest rotation (polar factor): Horn's q maximising tr(R(q) r_initᵀ) = <R, r_init>
        bound = jnp.sqrt(3.0) * jnp.sqrt(jnp.sum(r_init * r_init))
        r_init = quaternion_to_matrix(horn_quaternion(r_init.T, bound))
    result = RESULTS.where(
        bad_var & ~nonfinite_var & (result == RESULTS.successful),
        RESULTS.invalid_covariance,
        result,
    )
    result = RESULTS.where(
        jnp.any(mask & ~finite) | nonfinite_var | bad_initial, RESULTS.nonfinite_data, result
    )
    result = RESULTS.where(
        invalid_pixels & (result == RESULTS.successful), RESULTS.invalid_pixels, result
    )
    use = problem.mask  # stand-in mask when unsolvable
    unsolvable = result != RESULTS.successful
    stand_px = camera.project(problem.src)
    src_pixels = jnp.where(unsolvable, stand_px, src_pixels)
    dst_pixels = jnp.where(unsolvable, stand_px, dst_pixels)
    w_sqrt = 1.0 / jnp.sqrt(var)

    r0 = jnp.where(unsolvable, jnp.eye(3, dtype=dtype), r_init)
    t0 = jnp.where(unsolvable, 0.0, t_init)
    x0 = jnp.where(unsolvable, problem.src, src_pts)
    consts = jax.lax.stop_gradient((src_pixels, dst_pixels, w_sqrt))

    def total_cost(r, t, x):
        res = jax.vmap(
            lambda ps, pd, xi: _point_residual(
                camera, consts[2], r, t, ps, pd, jnp.zeros(6, dtype), xi
            )
        )(consts[0], consts[1], x)
        return jnp.sum(jnp.where(use[:, None], res, 0.0) ** 2)

    def cond(s):
        return ~s.done & (s.step < max_steps)

    def body(s):
        u, w, v, gm, gx, _ = _blocks(
            camera,
            consts[2],
            s.rotation,
            s.translation,
            consts[0],
            consts[1],
            s.points,
            use,
            exact=False,
        )
        dm, dx, _ = _schur_step(u, w, v, gm, gx, s.damping)
        r_new = small_matmul(so3_exp(dm[:3]), s.rotation)
        t_new = s.translation + dm[3:]
        x_new = s.points + jnp.where(use[:, None], dx, 0.0)
        c_new = total_cost(r_new, t_new, x_new)
        accept = jnp.isfinite(c_new) & (c_new < s.cost)
        small = accept & ((s.cost - c_new) <= rtol * s.cost)
        return _LMState(
            rotation=jnp.where(accept, r_new, s.rotation),
            translation=jnp.where(accept, t_new, s.translation),
            points=jnp.where(accept, x_new, s.points),
            cost=jnp.where(accept, c_new, s.cost),
            damping=jnp.where(accept, s.damping / 10, s.damping * 10),
            step=s.step + 1,
            done=small | (s.damping > 1e12) | (s.cost <= 0),
        )

    r0s, t0s, x0s = jax.lax.stop_gradient((r0, t0, x0))
    state = _LMState(
        r0s,
        t0s,
        x0s,
        total_cost(r0s, t0s, x0s),
        jnp.asarray(1e-3, dtype),
        jnp.array(0),
        jnp.array(False),
    )
    state = jax.lax.while_loop(cond, body, state)
    lm_result = RESULTS.where(state.done, RESULTS.successful, RESULTS.max_steps_reached)
    result = RESULTS.where(result == RESULTS.successful, lm_result, result)

    # Exact-Newton step on stop_gradient-ed optimum: implicit derivatives w.r.t. the pixels.
    r_bar, t_bar, x_bar = jax.lax.stop_gradient((state.rotation, state.translation, state.points))
    pix_src_live = jnp.where(unsolvable, stand_px, src_pixels)
    pix_dst_live = jnp.where(unsolvable, stand_px, dst_pixels)
    exact = _blocks(
        camera, w_sqrt, r_bar, t_bar, pix_src_live, pix_dst_live, x_bar, use, exact=True
    )
    gn = _blocks(camera, w_sqrt, r_bar, t_bar, pix_src_live, pix_dst_live, x_bar, use, exact=False)
    # exact curvature where it is positive definite (it is at a well-posed optimum), else GN
    dm_try, _, _ = _schur_step(*jax.lax.stop_gradient(exact[:5]), 0.0)
    ok = jnp.all(jnp.isfinite(dm_try))
    u, w, v, gm, gx = jax.tree.map(lambda a, b: jnp.where(ok, a, b), exact[:5], gn[:5])
    dm, _, _ = _schur_step(u, w, v, gm, gx, 0.0)
    _, _, reduced_gn = _schur_step(*jax.lax.stop_gradient(gn[:5]), 0.0)
    rotation = small_matmul(so3_exp(dm[:3]), r_bar)
    translation = t_bar + dm[3:]
    covariance = psd_inv(reduced_gn)
    cost = jax.lax.stop_gradient(state.cost)
    return finalize(
        objective,
        RegistrationProblem(x_bar, problem.dst, problem.src_cov, problem.dst_cov, use, True),
        aux,
        rotation,
        translation,
        state.step,
        result,
        covariance=covariance,
        cost=cost,
        throw=throw,
    )
