"""The moment (one-pass) Euclidean closed form against NumPy references and the general path."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxego
from jaxego import RESULTS, result_index
from jaxego.registration._closed_form import solve_closed_form
from jaxego.registration._objectives import Euclidean, get_objective
from jaxego.registration._problem import make_problem
from jaxego.registration._register import finalize

from ._problems import rigid_problem
from .helpers import finite_difference_grad, raises_bad_input, random_rotation
from .test_registration import kabsch_numpy

N = 16


@functools.cache
def _moments():
    """`register(src, dst, mask=…)`: the default call, which takes the moment path."""
    return jax.jit(jax.vmap(lambda s, d, m: jaxego.register(s, d, mask=m, throw=False)))


@functools.cache
def _general():
    """The same estimate through the general path (validate, centre, solve, finalise)."""

    def f(s, d, m):
        problem, result = make_problem(s, d, None, None, m)
        r, t, k = solve_closed_form(problem)
        return finalize(Euclidean(), problem, None, r, t, k, result, throw=False)

    return jax.jit(jax.vmap(f))


def _hat(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def covariance_numpy(src, dst, r, t):
    """σ̂² (Σ J_iᵀ J_i)⁻¹ with J_i = [−I, [R s_i]×] (the tangent (δT, δω)) and
    σ̂² = Σ|v_i|² / (3n − 6), explicitly."""
    jac = np.concatenate(
        [-np.broadcast_to(np.eye(3), (len(src), 3, 3)), np.stack([_hat(r @ s) for s in src])], 2
    )
    v = dst - src @ r.T - t
    return (v * v).sum() / (3 * len(src) - 6) * np.linalg.inv(np.einsum("nki,nkj->ij", jac, jac))


def _batch(offset=0.0):
    rng = np.random.default_rng(7)
    probs = [rigid_problem(rng, N, noise=3.0) for _ in range(4)]
    src = np.stack([np.asarray(p[0]) for p in probs]) + offset
    dst = np.stack([np.asarray(p[1]) for p in probs]) + offset
    mask = np.ones((4, N), bool)
    mask[1, 11:] = False  # padded problem
    mask[2, ::3] = False
    return src, dst, mask


@pytest.mark.parametrize("offset", [0.0, 1e6])
def test_moments_match_numpy_references(offset):
    """Rotation/translation vs SVD, cost, residual and covariance vs explicit NumPy — also for
    a cloud a kilometre from the origin (the reference-point shift keeps the digits)."""
    src, dst, mask = _batch(offset)
    sol = _moments()(jnp.asarray(src), jnp.asarray(dst), jnp.asarray(mask))
    for i in range(len(src)):
        s, d = src[i][mask[i]], dst[i][mask[i]]
        r, t = kabsch_numpy(s, d)
        v = d - s @ r.T - t
        assert result_index(sol.result)[i] == result_index(RESULTS.successful)
        np.testing.assert_allclose(sol.rotation[i], r, atol=1e-11 if offset == 0 else 1e-9)
        np.testing.assert_allclose(sol.translation[i], t, atol=1e-7 if offset == 0 else 1e-2)
        np.testing.assert_allclose(sol.cost[i], (v * v).sum(), rtol=1e-9 if offset == 0 else 1e-5)
        np.testing.assert_allclose(
            sol.residual[i], np.sqrt((v * v).sum(1).mean()), rtol=1e-9 if offset == 0 else 1e-5
        )
        ref_cov = covariance_numpy(s, d, r, t)
        np.testing.assert_allclose(sol.covariance[i], ref_cov, rtol=1e-8 if offset == 0 else 1e-4,
                                   atol=1e-12 * np.abs(ref_cov).max())  # fmt: skip
        np.testing.assert_allclose(
            sol.quaternion[i], jaxego.geometry.matrix_to_quaternion(jnp.asarray(r)), atol=1e-10
        )


def test_moments_equal_the_general_path_including_failures():
    src, dst, mask = _batch()
    line = np.stack([np.arange(N, dtype=float)] * 3, -1) * 10.0
    src = np.concatenate([src, line[None], src[:1], src[:1], src[:1]])
    dst = np.concatenate([dst, line[None] + 1.0, dst[:1], dst[:1], dst[:1]])
    src[5, 3, 1] = np.nan  # a valid non-finite point
    src[6, 4] = np.inf  # a masked one: ignored
    mask = np.concatenate([mask, np.ones((4, N), bool)])
    mask[6, 4] = False
    mask[7, 2:] = False  # two points
    args = jnp.asarray(src), jnp.asarray(dst), jnp.asarray(mask)
    fast, slow = _moments()(*args), _general()(*args)
    codes = [int(c) for c in result_index(fast.result)]
    assert codes == [int(c) for c in result_index(slow.result)]
    assert codes[4:] == [result_index(RESULTS.degenerate_points), result_index(RESULTS.nonfinite_data),
                         result_index(RESULTS.successful), result_index(RESULTS.too_few_points)]  # fmt: skip
    for name in ["rotation", "quaternion", "translation", "cost", "residual", "num_steps"]:
        a, b = np.asarray(getattr(fast, name)), np.asarray(getattr(slow, name))
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9, err_msg=name)
    np.testing.assert_allclose(fast.covariance, slow.covariance, rtol=1e-9, atol=1e-12)
    for leaf in jax.tree.leaves(fast):
        assert np.all(np.isfinite(np.asarray(leaf)))


def test_moments_path_keeps_the_boundary_checks():
    src, dst, _ = _batch()
    s, d = jnp.asarray(src[0]), jnp.asarray(dst[0])
    cov = jnp.broadcast_to(jnp.eye(3), s.shape + (3,))
    with raises_bad_input("both src_cov and dst_cov"):
        jaxego.register(s, d, dst_cov=cov)  # one covariance alone is not silently dropped
    with raises_bad_input("share a dtype"):
        jaxego.register(s, d.astype(jnp.float32))
    with raises_bad_input("at least 3 points"):
        jaxego.register(s[:2], d[:2])
    with raises_bad_input("mask"):
        jaxego.register(s, d, mask=jnp.ones(3, bool))


def test_moments_gradients_match_finite_differences_and_are_nan_free():
    src, dst, mask = _batch()
    s, m = jnp.asarray(src[1]), jnp.asarray(mask[1])
    w = jnp.asarray(np.random.default_rng(3).normal(size=(3, 3)))

    def loss(d_flat, s=s, m=m):
        sol = jaxego.register(s, d_flat.reshape(-1, 3), mask=m, throw=False)
        return (
            jnp.sum(sol.translation * jnp.array([1.0, -2.0, 0.5]))
            + 1e3 * jnp.sum(sol.rotation * w)
            + 0.1 * sol.residual
            + 1e2 * jnp.trace(sol.covariance)
        )

    loss = jax.jit(loss)
    grad = jax.jit(jax.grad(loss))
    x0 = np.asarray(dst[1]).ravel()
    g = np.asarray(grad(jnp.asarray(x0)))
    idx = np.arange(9)
    fd = finite_difference_grad(lambda x: loss(jnp.asarray(x0).at[idx].set(x)), x0[idx], eps=1e-4)
    # central differences at eps = 1e-4 on a loss of ~1e6 carry ~1e-4 absolute error here
    np.testing.assert_allclose(g[idx], fd, rtol=1e-4, atol=1e-5 * np.abs(fd).max())
    assert np.all(g.reshape(-1, 3)[~mask[1]] == 0)  # padding carries no gradient
    # degenerate inputs: flagged, and the gradient is finite (zero through the fallback)
    line = jnp.stack([jnp.arange(N, dtype=float)] * 3, -1) * 10.0
    full = jnp.ones((N,), bool)
    for src_, dst_, m_ in [
        (line, line + 1.0, full),
        (s, jnp.asarray(dst[1]).at[0, 0].set(jnp.nan), m),
    ]:
        sol = _moments()(src_[None], dst_[None], m_[None])
        assert result_index(sol.result)[0] != result_index(RESULTS.successful)
        g = grad(dst_.ravel(), src_, m_)  # through the fallback: finite (zero), never NaN
        assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize("objective", ["ml", "mahalanobis"])
def test_componentwise_whitening_equals_the_blockwise_one(objective):
    """The joint solve's per-component innovation covariances and Cholesky factors (the fast
    path) equal the objective's `(n, 3, 3)` blocks whitened by `whiten3`."""
    from jaxego._linalg import whiten3
    from jaxego.registration._joint import whitened_innovations

    rng = np.random.default_rng(5)
    a, b = rng.normal(size=(2, 7, 3, 3))
    src_cov = a @ a.transpose(0, 2, 1) + 0.1 * np.eye(3)
    dst_cov = b @ b.transpose(0, 2, 1) + 0.1 * np.eye(3)
    obj = get_objective(objective)
    aux = obj.precompute(jnp.asarray(src_cov), jnp.asarray(dst_cov))
    rotation = jnp.asarray(random_rotation(rng))
    v = jnp.asarray(rng.normal(size=(7, 3)))
    s = jax.vmap(obj.innovation_covariance, in_axes=(None, 0))(rotation, aux)
    np.testing.assert_allclose(
        whitened_innovations(obj, rotation, v, aux), whiten3(s, v[..., None])[..., 0], atol=1e-12
    )


def test_moments_float32_cost_is_exact_pass():
    """float32 takes an exact pass for the cost: millimetre residuals of a metre-scale cloud
    survive (the moment formula would keep only ~1e-7 of the scatter)."""
    rng = np.random.default_rng(11)
    r = random_rotation(rng)
    src = rng.normal(size=(50, 3)) * 1000 + np.array([0, 0, 3000.0])
    dst = src @ r.T + np.array([10.0, -20.0, 30.0]) + 0.01 * rng.normal(size=(50, 3))
    sol = jax.jit(jaxego.register)(jnp.asarray(src, jnp.float32), jnp.asarray(dst, jnp.float32))
    r_ref, t_ref = kabsch_numpy(src, dst)
    v = dst - src @ r_ref.T - t_ref
    np.testing.assert_allclose(sol.rotation, r_ref, atol=2e-5)
    # the float32 rotation's own error (~1e-7 rad × 3 m) dominates the float32 residual
    assert 0.5 * np.sqrt((v * v).sum(1).mean()) < float(sol.residual) < 0.1
    assert sol.cost.dtype == jnp.float32 and sol.covariance.dtype == jnp.float32
    # a masked NaN point leaves the float32 gradient finite
    src32 = jnp.asarray(src, jnp.float32).at[5].set(jnp.nan)
    mask = jnp.ones(50, bool).at[5].set(False)
    loss = lambda d: jaxego.register(src32, d, mask=mask, throw=False).residual
    g = jax.jit(jax.grad(loss))(jnp.asarray(dst, jnp.float32))
    assert np.all(np.isfinite(np.asarray(g))) and np.any(np.asarray(g) != 0)


def test_per_component_algebra_equals_numpy():
    """`_components`' per-point algebra over `(n,)` arrays (what every solver's step and
    covariance now runs on) against NumPy's blockwise matrices: the inverse of SPD 3×3
    matrices, W C W, and Σ Jᵢᵀ Gᵢ Jᵢ for Jᵢ = [[rᵢ]×, −I] with padded points weighted out."""
    from jaxego.registration._components import (
        LOWER,
        inverse_lower,
        normal_matrix,
        sandwich_lower,
    )

    rng = np.random.default_rng(8)
    a, b = rng.normal(size=(2, 9, 3, 3))
    s = a @ a.transpose(0, 2, 1) + 0.2 * np.eye(3)
    c = b @ b.transpose(0, 2, 1) + 0.2 * np.eye(3)
    lower = lambda m: {(i, j): jnp.asarray(m[:, i, j]) for (i, j) in LOWER}  # noqa: E731
    full = lambda d: np.stack([np.stack([np.asarray(d[max(i, j), min(i, j)]) for j in range(3)],  # noqa: E731
                                        -1) for i in range(3)], -2)  # fmt: skip
    inv = np.linalg.inv(s)
    np.testing.assert_allclose(full(inverse_lower(lower(s))), inv, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(full(sandwich_lower(lower(inv), lower(c))), inv @ c @ inv,
                               rtol=1e-10, atol=1e-12)  # fmt: skip
    r = rng.normal(size=(9, 3)) * 100.0
    weight = (np.arange(9) < 7).astype(float)  # two padded points
    hat = np.zeros((9, 3, 3))
    hat[:, 0, 1], hat[:, 0, 2], hat[:, 1, 2] = -r[:, 2], r[:, 1], -r[:, 0]
    hat -= hat.transpose(0, 2, 1)
    jac = np.concatenate([hat, -np.broadcast_to(np.eye(3), (9, 3, 3))], axis=-1)
    for g, g_np in ((lower(inv), inv), (None, np.broadcast_to(np.eye(3), (9, 3, 3)))):
        ref = np.einsum("n,nki,nkl,nlj->ij", weight, jac, g_np, jac)
        out = normal_matrix(tuple(jnp.asarray(r[:, k]) for k in range(3)), jnp.asarray(weight), g)
        np.testing.assert_allclose(out, ref, rtol=1e-10, atol=1e-8)
