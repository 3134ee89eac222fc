"""Registration against independent references (SVD, scipy, brute force, pixel-level FIM)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
import scipy.stats
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation as ScipyRotation

import jaxego
from jaxego.registration import Joint

from ._problems import CAMERA, jitted_register, jitted_register_pixels, rigid_problem, stereo_pair
from .helpers import raises_bad_input, random_rotation


def kabsch_numpy(src, dst):
    """Independent float64 SVD reference with the reflection guard (Umeyama 1991)."""
    src, dst = np.asarray(src), np.asarray(dst)
    sc, dc = src.mean(0), dst.mean(0)
    h = (src - sc).T @ (dst - dc)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1, 1, d]) @ u.T
    return r, dc - r @ sc


def ml_cost_numpy(params, src, dst, sc, dc):
    r = ScipyRotation.from_rotvec(params[:3]).as_matrix()
    v = dst - src @ r.T - params[3:]
    s = np.einsum("ij,njk,lk->nil", r, sc, r) + dc
    return float(np.einsum("ni,ni->", v, np.linalg.solve(s, v[..., None])[..., 0]))


def test_closed_form_matches_svd_and_scipy():
    rng = np.random.default_rng(1)
    src, dst, _, _ = rigid_problem(rng, 15, noise=5.0)
    sol = jaxego.register(src, dst)
    r_ref, t_ref = kabsch_numpy(src, dst)
    np.testing.assert_allclose(sol.rotation, r_ref, atol=1e-10)
    np.testing.assert_allclose(sol.translation, t_ref, atol=1e-7)
    # scipy's align_vectors on centred points gives the same rotation
    sc, dc = np.asarray(src) - np.asarray(src).mean(0), np.asarray(dst) - np.asarray(dst).mean(0)
    rot, _ = ScipyRotation.align_vectors(dc, sc)
    np.testing.assert_allclose(sol.rotation, rot.as_matrix(), atol=1e-9)
    assert sol.result == jaxego.RESULTS.successful
    np.testing.assert_allclose(
        sol.quaternion, jaxego.geometry.matrix_to_quaternion(jnp.asarray(r_ref)), atol=1e-10
    )


def test_noise_free_recovery_every_solver():
    rng = np.random.default_rng(2)
    src, dst, r, t = rigid_problem(rng, 12)
    # padded to 48 points, the shape of notebook 01's registrations: one compile for both
    src, dst = (jnp.concatenate([x, jnp.zeros((36, 3))]) for x in (src, dst))
    cov = jnp.broadcast_to(jnp.diag(jnp.array([1.0, 2.0, 30.0])), (48, 3, 3))
    mask = jnp.arange(48) < 12
    for objective, solver in [
        ("euclidean", "closed_form"),
        ("ml", "paper"),
        ("ml", "joint"),
        ("mahalanobis", "joint"),
    ]:
        sol = jaxego.register(src, dst, cov, cov, objective=objective, solver=solver, mask=mask)
        np.testing.assert_allclose(sol.rotation, r, atol=1e-8, err_msg=f"{objective}/{solver}")
        np.testing.assert_allclose(sol.translation, t, atol=1e-5, err_msg=f"{objective}/{solver}")
        assert float(sol.residual) < 1e-5


@pytest.mark.parametrize("objective", ["ml", "mahalanobis"])
def test_joint_matches_brute_force_minimum(objective):
    s = stereo_pair(0, 12, 0.5, 16)
    mask = np.asarray(s.mask)
    src, dst = np.asarray(s.src)[mask], np.asarray(s.dst)[mask]
    sc, dc = np.asarray(s.src_cov)[mask], np.asarray(s.dst_cov)[mask]
    sol = jitted_register(objective, "joint")(s.src, s.dst, s.src_cov, s.dst_cov, s.mask)
    assert sol.result == jaxego.RESULTS.successful
    obj = (
        jaxego.registration.Mahalanobis()
        if objective == "mahalanobis"
        else jaxego.registration.MaximumLikelihood()
    )
    aux = obj.precompute(jnp.asarray(sc), jnp.asarray(dc))

    @jax.jit
    def compiled_cost(r, t):  # one program for Nelder-Mead's thousands of evaluations
        v = jnp.asarray(dst) - jnp.asarray(src) @ r.T - t
        ss = jax.vmap(obj.innovation_covariance, in_axes=(None, 0))(r, aux)
        return jnp.sum(v * jnp.linalg.solve(ss, v[..., None])[..., 0])

    def cost(p):
        r = ScipyRotation.from_rotvec(p[:3]).as_matrix()
        return float(compiled_cost(jnp.asarray(r), jnp.asarray(p[3:])))

    start = np.concatenate(
        [
            ScipyRotation.from_matrix(np.asarray(sol.rotation)).as_rotvec(),
            np.asarray(sol.translation),
        ]
    )
    start = start + np.array([0.01, -0.01, 0.01, 5.0, -5.0, 20.0])
    ref = scipy.optimize.minimize(
        cost,
        start,
        method="Nelder-Mead",
        options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 40000, "maxfev": 40000},
    )
    # the brute-force optimum can only be as good as ours: our cost is (numerically) minimal
    assert float(sol.cost) <= ref.fun + 1e-6 * abs(ref.fun)
    np.testing.assert_allclose(
        float(sol.cost),
        cost(
            np.concatenate(
                [
                    ScipyRotation.from_matrix(np.asarray(sol.rotation)).as_rotvec(),
                    np.asarray(sol.translation),
                ]
            )
        ),
        rtol=1e-9,
    )
    np.testing.assert_allclose(ref.x[3:], sol.translation, atol=0.05)  # mm, Nelder-Mead precision
    if objective == "ml":
        np.testing.assert_allclose(cost(ref.x), ml_cost_numpy(ref.x, src, dst, sc, dc), rtol=1e-10)


def _paper_gn_numpy(src, dst, sc, dc, q0, iters=60):
    """Paper B Table 1 written out in NumPy: centroids, linearised quaternion, eq. 14."""

    def quat_mat(q):
        w, x, y, z = q
        return np.array(
            [
                [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
            ]
        )

    def quat_jac(q, p):  # ∂(R(q) p)/∂q by central differences of the quadratic (exact)
        e = np.eye(4)
        return np.stack(
            [
                (quat_mat(q + 1e-3 * e[k]) @ p - quat_mat(q - 1e-3 * e[k]) @ p) / 2e-3
                for k in range(4)
            ],
            -1,
        )

    ms, md = src.mean(0), dst.mean(0)
    s_c, d_c = src - ms, dst - md
    q = q0
    for _ in range(iters):
        r0 = quat_mat(q)
        a, b = np.zeros((4, 4)), np.zeros(4)
        for p, d, c1, c2 in zip(s_c, d_c, sc, dc):
            j = quat_jac(q, p)
            w = np.linalg.inv(r0 @ c1 @ r0.T + c2)
            g = d - r0 @ p + j @ q
            a += j.T @ w @ j
            b += j.T @ w @ g
        q_new = np.linalg.solve(a, b)
        q_new /= np.linalg.norm(q_new)
        q_new *= np.sign(q_new @ q)
        if np.linalg.norm(q_new - q) < 1e-13:
            q = q_new
            break
        q = q_new
    r = quat_mat(q)
    return r, md - r @ ms


def test_normal_equations_step_equals_qr():
    """The joint solve's float64 Gauss–Newton step solves the 6×6 normal equations
    (`NormalCholesky`); optimistix's QR of the whole Jacobian gives the same iterates, and the
    solver flags a rank-deficient Jacobian instead of returning NaN."""
    import lineax as lx
    import optimistix as optx

    from jaxego.registration._joint import NormalCholesky

    s = stereo_pair(3, 40, 0.5, 48)
    args = (s.src, s.dst, s.src_cov, s.dst_cov)
    for objective in ("mahalanobis",):  # its ~20 steps from the closed form test the iterates
        fast = jaxego.register(*args, objective=objective, mask=s.mask)
        qr = jaxego.register(*args, objective=objective, mask=s.mask, solver=Joint(
            optx.GaussNewton(1e-10, 1e-10, linear_solver=lx.QR())))  # fmt: skip
        assert int(fast.num_steps) == int(qr.num_steps)
        np.testing.assert_allclose(fast.translation, qr.translation, atol=1e-9)
        np.testing.assert_allclose(fast.rotation, qr.rotation, atol=1e-13)
    a = jnp.asarray(np.random.default_rng(0).normal(size=(12, 3)))
    b = jnp.arange(12.0)
    x = lx.linear_solve(lx.MatrixLinearOperator(a), b, NormalCholesky()).value
    np.testing.assert_allclose(x, np.linalg.lstsq(np.asarray(a), np.asarray(b), rcond=None)[0], atol=1e-12)
    singular = lx.MatrixLinearOperator(a.at[:, 2].set(a[:, 0]))
    out = lx.linear_solve(singular, b, NormalCholesky(), throw=False)
    assert out.result == lx.RESULTS.singular and np.all(np.isfinite(np.asarray(out.value)))


def test_paper_solver_matches_numpy_table1():
    s = stereo_pair(1, 12, 0.5, 16)
    mask = np.asarray(s.mask)
    src, dst = np.asarray(s.src)[mask], np.asarray(s.dst)[mask]
    sc, dc = np.asarray(s.src_cov)[mask], np.asarray(s.dst_cov)[mask]
    sol = jitted_register("ml", "paper")(s.src, s.dst, s.src_cov, s.dst_cov, s.mask)
    r_eu, _ = kabsch_numpy(src, dst)
    q0 = np.asarray(jaxego.geometry.matrix_to_quaternion(jnp.asarray(r_eu)))
    r_ref, t_ref = _paper_gn_numpy(src, dst, sc, dc, q0)
    np.testing.assert_allclose(sol.rotation, r_ref, atol=1e-9)
    np.testing.assert_allclose(sol.translation, t_ref, atol=1e-6)
    assert 1 <= int(sol.num_steps) <= 20


def test_padding_and_mask_equal_the_unpadded_problem():
    s = stereo_pair(2, 10, 0.1, 16)
    mask = np.asarray(s.mask)
    assert mask.sum() == 10
    idx = np.flatnonzero(mask)
    padded = jitted_register("ml", "joint")(s.src, s.dst, s.src_cov, s.dst_cov, s.mask)
    # garbage in the padded slots must not matter
    junk = jnp.where(s.mask[:, None], s.src, 1e6)
    padded_junk = jitted_register("ml", "joint")(junk, s.dst, s.src_cov, s.dst_cov, s.mask)
    plain = jaxego.register(
        s.src[idx], s.dst[idx], s.src_cov[idx], s.dst_cov[idx], objective="ml", solver="joint"
    )
    for a in (padded, padded_junk):
        np.testing.assert_allclose(a.rotation, plain.rotation, atol=1e-10)
        np.testing.assert_allclose(a.translation, plain.translation, atol=1e-7)
        np.testing.assert_allclose(a.covariance, plain.covariance, rtol=1e-7, atol=1e-14)


@settings(deadline=None, max_examples=8)
@given(st.integers(0, 1000))
def test_invariance_to_rigid_change_of_both_frames(seed):
    """Registering A·src+a → B·dst+b (covariances rotated) gives R' = B R Aᵀ, T' = B T + b - R' a."""
    s = stereo_pair(3, 12, 0.5, 16)
    rng = np.random.default_rng(seed)
    a_rot, b_rot = jnp.asarray(random_rotation(rng)), jnp.asarray(random_rotation(rng))
    a_t, b_t = jnp.asarray(rng.normal(size=3) * 300), jnp.asarray(rng.normal(size=3) * 300)
    src2 = s.src @ a_rot.T + a_t
    dst2 = s.dst @ b_rot.T + b_t
    sc2 = a_rot @ s.src_cov @ a_rot.T
    dc2 = b_rot @ s.dst_cov @ b_rot.T
    f = jitted_register("ml", "joint")
    base = f(s.src, s.dst, s.src_cov, s.dst_cov, s.mask)
    moved = f(src2, dst2, sc2, dc2, s.mask)
    r_exp = b_rot @ base.rotation @ a_rot.T
    np.testing.assert_allclose(moved.rotation, r_exp, atol=1e-8)
    np.testing.assert_allclose(
        moved.translation, b_rot @ base.translation + b_t - r_exp @ a_t, atol=1e-5
    )
    np.testing.assert_allclose(moved.cost, base.cost, rtol=1e-7)


def test_crlb_equals_pixel_level_fisher_information():
    """Independent reference: FIM of the pixel model by finite differences, points eliminated."""
    s = stereo_pair(4, 6, 0.5, 8)
    idx = np.flatnonzero(np.asarray(s.mask))
    x = np.asarray(s.points_src)[idx]
    r, t = np.asarray(s.rotation), np.asarray(s.translation)
    var = 0.5

    def predict(theta):  # theta = (δT, δω, X flat): jaxego's tangent order
        rr = ScipyRotation.from_rotvec(theta[3:6]).as_matrix() @ r
        pts = theta[6:].reshape(-1, 3)
        a = np.asarray(CAMERA.project(jnp.asarray(pts)))
        b = np.asarray(CAMERA.project(jnp.asarray(pts @ rr.T + t + theta[:3])))
        return np.concatenate([a.ravel(), b.ravel()])

    theta0 = np.concatenate([np.zeros(6), x.ravel()])
    eps = 1e-4
    jac = np.stack(
        [
            (predict(theta0 + eps * e) - predict(theta0 - eps * e)) / (2 * eps)
            for e in np.eye(theta0.size)
        ],
        -1,
    )
    fim = jac.T @ jac / var
    a, b, c = fim[:6, :6], fim[:6, 6:], fim[6:, 6:]
    reduced = a - b @ np.linalg.solve(c, b.T)
    bound = jaxego.registration_crlb(
        s.points_src[idx], s.true_src_cov[idx], s.true_dst_cov[idx], s.rotation
    )
    np.testing.assert_allclose(bound, np.linalg.inv(reduced), rtol=1e-5, atol=1e-12)


def test_register_pixels_matches_scipy_bundle_adjustment():
    s = stereo_pair(5, 8, 0.5, 8)
    var = 0.5
    sol = jitted_register_pixels()(s.pixels_src, s.pixels_dst, jnp.asarray(var), s.mask)
    assert sol.result == jaxego.RESULTS.successful
    r0 = np.asarray(s.rotation)
    ps, pd = np.asarray(s.pixels_src), np.asarray(s.pixels_dst)

    f, cx, cy, b = (float(v) for v in (CAMERA.focal_px, CAMERA.cx, CAMERA.cy, CAMERA.baseline))

    def project(p):  # the stereo pinhole (u_l, v, u_r), in NumPy
        x, y, z = p.T
        return np.stack([cx + f * x / z, cy + f * y / z, cx + f * (x - b) / z], -1)

    def residual(theta):
        rr = ScipyRotation.from_rotvec(theta[:3]).as_matrix() @ r0
        pts = theta[6:].reshape(-1, 3)
        in_src, in_dst = project(pts) - ps, project(pts @ rr.T + theta[3:6]) - pd
        return np.concatenate([in_src.ravel(), in_dst.ravel()]) / np.sqrt(var)

    x0 = np.concatenate([np.zeros(3), np.asarray(s.translation), np.asarray(s.points_src).ravel()])
    ref = scipy.optimize.least_squares(residual, x0, xtol=1e-15, ftol=1e-15, gtol=1e-15)
    r_ref = ScipyRotation.from_rotvec(ref.x[:3]).as_matrix() @ r0
    np.testing.assert_allclose(sol.rotation, r_ref, atol=1e-9)
    np.testing.assert_allclose(sol.translation, ref.x[3:6], atol=1e-6)
    np.testing.assert_allclose(sol.cost, 2 * ref.cost, rtol=1e-8)


def test_register_pixels_from_an_initial_motion():
    """`initial` replaces the internal 3D ML start: from a perturbed, slightly non-orthogonal
    guess the LM reaches the same optimum as from the default start; non-finite guesses are
    flagged; malformed ones raise."""
    s = stereo_pair(5, 8, 0.5, 8)
    default = jitted_register_pixels()(s.pixels_src, s.pixels_dst, jnp.asarray(0.5), s.mask)
    f = jax.jit(
        lambda r, t: jaxego.register_pixels(
            s.pixels_src, s.pixels_dst, 0.5, camera=CAMERA, mask=s.mask, initial=(r, t),
            throw=False,
        )
    )
    guess_r = 1.001 * np.asarray(jaxego.geometry.so3_exp(jnp.radians(jnp.array([2.0, -1.0, 1.5]))))
    guess_r = guess_r @ np.asarray(s.rotation) + 0.01 * np.array(
        [[0.3, -0.8, 0.1], [0.5, 0.2, -0.4], [-0.6, 0.7, 0.9]]
    )  # not a rotation: replaced by its polar factor
    sol = f(jnp.asarray(guess_r), s.translation + jnp.array([20.0, -15.0, 30.0]))
    assert sol.result == jaxego.RESULTS.successful
    np.testing.assert_allclose(sol.rotation, default.rotation, atol=1e-9)
    np.testing.assert_allclose(sol.translation, default.translation, atol=1e-6)
    np.testing.assert_allclose(sol.cost, default.cost, rtol=1e-9)
    bad = f(jnp.full((3, 3), jnp.nan), s.translation)
    assert bad.result == jaxego.RESULTS.nonfinite_data
    assert np.all(np.isfinite(bad.rotation)) and np.all(np.isfinite(bad.covariance))
    with raises_bad_input("initial must be a pair"):
        jaxego.register_pixels(s.pixels_src, s.pixels_dst, 0.5, camera=CAMERA, initial=(jnp.eye(3),))
    with raises_bad_input("initial must be"):
        jaxego.register_pixels(
            s.pixels_src, s.pixels_dst, 0.5, camera=CAMERA, initial=(jnp.eye(4), jnp.zeros(3))
        )


@functools.cache
def _monte_carlo_trials():
    """One compiled study trial mapped over the keys, for both Monte Carlo tests below (the
    point count and the pixel variance are traced): Euclidean, paper GN ML, joint ML,
    image-space ML, at depths where linearisation holds. A plain `lax.map`, as the study
    does: this kernel took 22 s to trace and compile against 34 s vmapped (vmap == loop is
    tested in `test_registration_transforms`)."""
    from jaxego.experiments import paper_b_motion, registration_trial

    rotation, translation = paper_b_motion()
    methods = (
        ("e", "euclidean", "closed_form"),
        ("p", "ml", "paper"),
        ("j", "ml", "joint"),
        ("i", "ml", "pixels"),
    )
    one = lambda k, n, var: registration_trial(
        k,
        n,
        var,
        camera=CAMERA,
        rotation=rotation,
        translation=translation,
        max_points=24,
        depth_range=(600.0, 2500.0),
        methods=methods,
    )
    return jax.jit(lambda keys, n, var: jax.lax.map(lambda k: one(k, n, var), keys))


def test_covariances_are_consistent_monte_carlo():
    """NEES of the image-space ML covariance over 200 fixed-key trials is in its 95 % band, and
    the 3D ML sandwich covariance is consistent where linearisation holds (near points)."""
    import jax.random as jr

    m = _monte_carlo_trials()(jr.split(jr.PRNGKey(42), 200), 15, 0.1)
    assert np.all(np.asarray(m.result) == 0)
    mean_nees = np.asarray(m.nees).mean(0)
    lo, hi = (
        scipy.stats.chi2.ppf(0.025, 6 * 200) / 200,
        scipy.stats.chi2.ppf(0.975, 6 * 200) / 200,
    )
    assert lo < mean_nees[3] < hi, mean_nees  # image-space ML
    assert lo < mean_nees[2] < hi, mean_nees  # joint 3D ML
    # MSE of the image-space ML within 15 % of the CRLB (efficiency), 3σ sampling margin included
    mse = np.asarray(m.squared_error)[:, 3, :3].sum(-1).mean()  # translation: (δT, δω)
    bound = np.asarray(m.crlb_diagonal)[:, :3].sum(-1).mean()
    assert 0.8 < mse / bound < 1.2


def test_ml_beats_euclidean_and_paper_gn_rotation_error_is_unbiased_in_sign():
    import jax.random as jr

    m = _monte_carlo_trials()(jr.split(jr.PRNGKey(7), 200), 20, 0.5)  # 200: one shape
    t_err = np.asarray(m.translation_error).mean(0)
    r_err = np.asarray(m.rotation_error).mean(0)
    assert t_err[2] < t_err[1] < t_err[0], t_err  # joint ML < paper ML < Euclidean
    assert r_err[2] < r_err[1] < r_err[0], r_err


@pytest.mark.heavy
def test_newton_solver_reaches_the_joint_optimum_with_exact_derivatives():
    """`solver="newton"` (ML): the closed-form gradient and Hessian of `_ml_newton` equal
    JAX's derivatives of the cost; the solve reaches the Gauss–Newton optimum (padded and
    unpadded problems), its implicit derivative matches central differences, and where
    Newton cannot converge (a cap below its steps) the Gauss–Newton fallback runs."""
    from jaxego.registration import _ml_newton
    from jaxego.registration._components import component_weights
    from jaxego.registration._objectives import MaximumLikelihood
    from jaxego.registration._problem import make_problem

    s = stereo_pair(4, 16, 0.5, 20)
    args = (s.src, s.dst, s.src_cov, s.dst_cov)
    # closed-form derivatives against jax.grad / jax.hessian of the cost in the tangent y
    problem, _ = make_problem(*args, s.mask)
    weights = component_weights(MaximumLikelihood(), MaximumLikelihood().precompute(
        problem.src_cov, problem.dst_cov))  # fmt: skip
    start = jaxego.register(s.src, s.dst, mask=s.mask)
    r0, t0, scale = start.rotation, start.translation, jnp.asarray(700.0)
    data = (tuple(problem.src[:, i] for i in range(3)), tuple(problem.dst[:, i] for i in range(3)),
            weights[0], weights[1])  # fmt: skip
    fixed = (problem.mask, r0, t0, scale)
    m = np.asarray(s.mask)

    def cost(y):
        rot = jaxego.geometry.so3_exp(y[:3]) @ r0
        v = (s.dst - s.src @ rot.T - (t0 + scale * y[3:]))[m]
        cov = jnp.einsum("ij,njk,lk->nil", rot, s.src_cov[m], rot) + s.dst_cov[m]
        return jnp.sum(v * jnp.linalg.solve(cov, v[..., None])[..., 0])

    # at the optimum (there Newton's own Hessian is taken, and exact); far from it the
    # fixed-weight one
    opt = jitted_register("ml", "joint")(*args, s.mask)
    y_opt = jnp.concatenate([jaxego.geometry.so3_log(opt.rotation @ r0.T),
                             (opt.translation - t0) / scale])  # fmt: skip
    grad, hess, near = _ml_newton._terms(y_opt, data, fixed, hessian=True)
    assert bool(near)
    np.testing.assert_allclose(grad, jax.grad(cost)(y_opt), atol=1e-5)
    h_ref = jax.hessian(cost)(y_opt)
    np.testing.assert_allclose(hess, h_ref, rtol=1e-7, atol=1e-7 * float(jnp.abs(h_ref).max()))
    zero = jnp.zeros(6)
    grad, hess, _ = _ml_newton._terms(zero, data, fixed, hessian=True)
    np.testing.assert_allclose(grad, jax.grad(cost)(zero), rtol=1e-10, atol=1e-6)
    assert np.all(np.linalg.eigvalsh(np.asarray(hess)) > 0)  # positive definite either way
    y = jnp.asarray([0.01, -0.02, 0.015, 0.003, -0.002, 0.004])
    np.testing.assert_allclose(_ml_newton._terms(y, data, fixed, hessian=False)[0],
                               jax.grad(cost)(y), rtol=1e-10, atol=1e-6)  # fmt: skip

    newton = jitted_register("ml", "newton")
    joint = jitted_register("ml", "joint")
    for pair in (s, stereo_pair(5, 20, 0.1, 20)):  # padded (16 of 20) and full
        a = (pair.src, pair.dst, pair.src_cov, pair.dst_cov, pair.mask)
        got, ref = newton(*a), joint(*a)
        assert got.result == jaxego.RESULTS.successful and ref.result == jaxego.RESULTS.successful
        np.testing.assert_allclose(got.translation, ref.translation, atol=1e-8)
        np.testing.assert_allclose(got.rotation, ref.rotation, atol=1e-12)
        np.testing.assert_allclose(got.covariance, ref.covariance, rtol=1e-8, atol=1e-14)
        assert int(got.num_steps) < int(ref.num_steps)

    # implicit derivative (optimistix through the custom JVP) against central differences
    def tx(dst):
        return newton(s.src, dst, s.src_cov, s.dst_cov, s.mask).translation[0]

    g = jax.grad(tx)(s.dst)
    h = 1e-3
    for i, k in [(0, 0), (3, 2), (7, 1)]:
        e = jnp.zeros_like(s.dst).at[i, k].set(h)
        fd = (tx(s.dst + e) - tx(s.dst - e)) / (2 * h)
        np.testing.assert_allclose(g[i, k], fd, rtol=1e-5, atol=1e-9)
    assert float(jnp.abs(g[~s.mask]).max()) == 0.0

    # Newton capped below its steps: the fallback is Gauss–Newton from the closed form
    capped = jaxego.register(*args, objective="ml", solver="newton", mask=s.mask, max_steps=2,
                             throw=False)  # fmt: skip
    gn = jaxego.register(*args, objective="ml", mask=s.mask, max_steps=2, throw=False)
    assert capped.result == gn.result == jaxego.RESULTS.nonlinear_max_steps_reached
    np.testing.assert_allclose(capped.translation, gn.translation, atol=1e-12)
    assert int(capped.num_steps) == 4
    with raises_bad_input("solver='newton' solves only the ml objective"):
        jaxego.register(*args, objective="mahalanobis", solver="newton")
    with raises_bad_input("solver='newton' needs float64"):
        jaxego.register(*(x.astype(jnp.float32) for x in args), objective="ml", solver="newton")


@pytest.mark.heavy
@pytest.mark.usefixtures("raising_errors")
def test_newton_solver_gradients_of_a_batch_raise_nothing():
    """`vmap` of `grad` through `solver="newton"` with `eqx.error_if` raising. Under `vmap`
    the cond between Newton and its fallback runs both branches' backward passes, the branch
    not taken on zero residuals; with LU implicit adjoints that raised. Reference: moving
    every destination point by δ moves the translation by δ, so Σ_i ∂T_x/∂d_i = (1, 0, 0)."""
    s = stereo_pair(4, 16, 0.5, 20)
    batch = jnp.stack([s.dst, s.dst + 0.1])

    def tx(dst):
        return jaxego.register(s.src, dst, s.src_cov, s.dst_cov, objective="ml", solver="newton",
                               mask=s.mask, throw=False).translation[0]  # fmt: skip

    g = jax.jit(jax.vmap(jax.grad(tx)))(batch)
    np.testing.assert_allclose(g.sum(axis=1), [[1.0, 0.0, 0.0]] * 2, atol=1e-9)
    assert float(jnp.abs(g[:, ~s.mask]).max()) == 0.0


def test_solvers_are_modules_and_their_names_are_their_defaults():
    """`solver=` takes an `AbstractRegistrationSolver`; a name is that solver's defaults and
    gives the same optimum; `None` picks the closed form (Euclidean) or the joint solve."""
    from jaxego.registration import ClosedForm, Newton, PaperGaussNewton
    from jaxego.registration._objectives import get_objective
    from jaxego.registration._solvers import get_solver

    for name, module in [("closed_form", ClosedForm()), ("paper", PaperGaussNewton()),
                         ("joint", Joint()), ("newton", Newton())]:  # fmt: skip
        assert get_solver(name, get_objective("ml")) == module and module.name == name
    assert get_solver(None, get_objective("euclidean")) == ClosedForm()
    assert get_solver(None, get_objective("mahalanobis")) == Joint()
    src, dst, r, t = rigid_problem(np.random.default_rng(5), 8, noise=1.0)
    cov = jnp.broadcast_to(4.0 * jnp.eye(3), (8, 3, 3))
    by_name = jaxego.register(src, dst, cov, cov, objective="mahalanobis", solver="paper")
    by_module = jaxego.register(src, dst, cov, cov, objective="mahalanobis",
                                solver=PaperGaussNewton())  # fmt: skip
    np.testing.assert_array_equal(by_module.rotation, by_name.rotation)
    np.testing.assert_allclose(by_module.rotation, r, atol=5e-3)
    with raises_bad_input("least_squares_solver must be an optimistix"):
        Joint(least_squares_solver="gauss-newton")
    with raises_bad_input("solver must be None, one of"):
        jaxego.register(src, dst, solver=Joint)
    with raises_bad_input("solves only the euclidean objective"):
        jaxego.register(src, dst, cov, cov, objective="ml", solver=ClosedForm())
