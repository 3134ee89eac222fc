"""jit == eager, vmap == loop, gradients vs float64 finite differences, no recompilation."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxego

from ._problems import CAMERA, jitted_register, stereo_pair
from .helpers import count_compiles, finite_difference_grad


def test_jit_equals_eager_and_vmap_equals_loop():
    pairs = [stereo_pair(seed, 10, 0.5, 12) for seed in (10, 11, 12)]
    f = jitted_register("ml", "joint")
    batch = jax.tree.map(
        lambda *x: jnp.stack(x), *[(p.src, p.dst, p.src_cov, p.dst_cov, p.mask) for p in pairs]
    )
    batched = jax.vmap(f)(*batch)
    for i, p in enumerate(pairs):
        eager = jaxego.register(
            p.src,
            p.dst,
            p.src_cov,
            p.dst_cov,
            objective="ml",
            solver="joint",
            mask=p.mask,
            throw=False,
        )
        jitted = f(p.src, p.dst, p.src_cov, p.dst_cov, p.mask)
        for a, b in [(eager, jitted), (jitted, jax.tree.map(lambda x: x[i], batched))]:
            np.testing.assert_allclose(a.rotation, b.rotation, atol=1e-10)
            np.testing.assert_allclose(a.translation, b.translation, atol=1e-7)
            np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-6, atol=1e-14)


def test_no_recompilation_on_second_call():
    fn, counter = count_compiles(
        lambda src, dst, sc, dc, m: jaxego.register(
            src, dst, sc, dc, objective="euclidean", mask=m, throw=False
        )
    )
    jf = jax.jit(fn)
    p, q = stereo_pair(13, 10, 0.5, 12), stereo_pair(14, 8, 0.1, 12)
    jf(p.src, p.dst, p.src_cov, p.dst_cov, p.mask)
    jf(q.src, q.dst, q.src_cov, q.dst_cov, q.mask)  # other values, other valid count
    assert counter["n"] == 1


@functools.cache
def _loss(objective, solver):
    p = stereo_pair(15, 10, 0.5, 12)

    def loss(dst_flat):
        dst = dst_flat.reshape(p.dst.shape)
        sol = jaxego.register(
            p.src,
            dst,
            p.src_cov,
            p.dst_cov,
            objective=objective,
            solver=solver,
            mask=p.mask,
            throw=False,
        )
        # a scalar that depends on rotation and translation
        return jnp.sum(sol.translation * jnp.array([1.0, -2.0, 0.5])) + 1e3 * jnp.sum(
            sol.rotation * jnp.arange(9.0).reshape(3, 3)
        )

    # one compiled program gives the gradient and, for the finite differences, the value
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    value = lambda x: value_and_grad(x)[0]
    grad = lambda x: value_and_grad(x)[1]
    return value, grad, np.asarray(p.dst).ravel(), np.asarray(p.mask)


@pytest.mark.parametrize(
    "objective, solver",
    [("euclidean", "closed_form"), ("ml", "paper"), ("ml", "joint"), ("mahalanobis", "joint")],
)
def test_gradient_matches_finite_differences(objective, solver):
    loss, grad, x0, mask = _loss(objective, solver)
    g = np.asarray(grad(jnp.asarray(x0)))
    assert np.all(np.isfinite(g))
    # check the coordinates of three valid points (FD on every coordinate is slow)
    idx = np.concatenate([np.arange(3 * i, 3 * i + 3) for i in np.flatnonzero(mask)[:3]])
    sub = lambda x: loss(jnp.asarray(x0).at[idx].set(x))
    fd = finite_difference_grad(sub, x0[idx], eps=1e-4)
    # paper GN stops at rtol 1e-10 ⇒ FD of its output carries ~1e-6 relative noise
    np.testing.assert_allclose(g[idx], fd, rtol=2e-4, atol=1e-6 * np.abs(fd).max())
    # masked (padding) points get zero gradient
    pad = np.flatnonzero(~mask)
    assert np.all(g.reshape(-1, 3)[pad] == 0)


def test_register_pixels_gradient_matches_finite_differences():
    p = stereo_pair(16, 6, 0.5, 8)

    def loss(px_dst_flat):
        sol = jaxego.register_pixels(
            p.pixels_src, px_dst_flat.reshape(-1, 3), 0.5, camera=CAMERA, mask=p.mask, throw=False
        )
        return jnp.sum(sol.translation * jnp.array([1.0, -2.0, 0.5])) + 1e3 * sol.rotation[0, 1]

    value_and_grad = jax.jit(jax.value_and_grad(loss))  # one compile for both
    loss = lambda x: value_and_grad(x)[0]
    x0 = np.asarray(p.pixels_dst).ravel()
    g = np.asarray(value_and_grad(jnp.asarray(x0))[1])
    idx = np.arange(6)
    fd = finite_difference_grad(lambda x: loss(jnp.asarray(x0).at[idx].set(x)), x0[idx], eps=1e-4)
    np.testing.assert_allclose(g[idx], fd, rtol=1e-3, atol=1e-5 * np.abs(fd).max())


def test_jacfwd_equals_jacrev_closed_form():
    p = stereo_pair(17, 10, 0.5, 12)
    f = lambda src: jaxego.register(src, p.dst, mask=p.mask, throw=False).translation
    # jitted: eager op-by-op dispatch of the two Jacobians took ~100 s on 2 CPU cores
    fwd, rev = jax.jit(jax.jacfwd(f))(p.src), jax.jit(jax.jacrev(f))(p.src)
    np.testing.assert_allclose(fwd, rev, atol=1e-10)


def test_float32_smoke():
    p = stereo_pair(18, 10, 0.1, 12)
    cast = lambda x: jnp.asarray(x, jnp.float32)
    sol = jitted_register("ml", "joint")(
        cast(p.src), cast(p.dst), cast(p.src_cov), cast(p.dst_cov), p.mask
    )
    ref = jitted_register("ml", "joint")(p.src, p.dst, p.src_cov, p.dst_cov, p.mask)
    assert sol.translation.dtype == jnp.float32
    assert sol.result == jaxego.RESULTS.successful
    np.testing.assert_allclose(sol.translation, ref.translation, atol=0.05)  # mm; float32 precision
