"""scan_match under jit / vmap / grad: equality, no recompiles, gradients vs finite differences."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxego

from ._scan_problems import jitted_scan_match, omni_sensor, prior_for, scan_pair
from .helpers import count_compiles, finite_difference_grad, tree_allclose

SHAPE = jaxego.LatticeShape(5, 3, 5, spacing=50.0, n_sigma=1.5)
WIDE = jaxego.LatticeShape(5, 3, 5, spacing=50.0, n_sigma=3.0)


def _nll(res, truth):
    e = res.mean - truth
    return 0.5 * e @ jnp.linalg.solve(res.covariance, e) + 0.5 * jnp.linalg.slogdet(res.covariance)[1]


@functools.cache
def _loss_fn(matcher: str):
    """NLL of the truth as a function of (κ, χ² level, softness, σ_D, covariance scale), for
    the default matcher (refinement and split covariance) or the paper's kernel with the
    likelihood rule and cell variance."""
    cur, prev, truth, _ = scan_pair("omni")
    mean, cov = prior_for(truth)

    def loss(theta):
        kappa, level, soft, sigma, scale = theta
        kw = dict(kappa=kappa, chi2_level=level, clip_softness=soft, covariance_scale=scale,
                  min_common_bearings=8)  # fmt: skip
        if matcher == "default":
            params = jaxego.MatchParameters(**kw)
        else:
            params = jaxego.MatchParameters.paper(**kw, kappa_rule="likelihood",
                                                  cell_variance=True)  # fmt: skip
        sensor = jaxego.OmniStereoSensor(150.0, 300.0, sigma)
        res = jaxego.scan_match(
            cur, prev, mean, cov, sensor=sensor, lattice_shape=WIDE, params=params, throw=False
        )
        return _nll(res, truth), res.result

    value = jax.jit(lambda th: loss(th)[0])
    return value, jax.jit(jax.grad(lambda th: loss(th)[0])), jax.jit(lambda th: loss(th)[1])


# (the paper's κ rule is covered by test_jacfwd_equals_jacrev; FD sweeps are the slow part)
@pytest.mark.parametrize("matcher", ["default", "paper-likelihood"])
def test_gradients_match_finite_differences(matcher):
    loss, grad, result = _loss_fn(matcher)
    theta = jnp.asarray([0.3, 0.99, 0.5, 1.0, 1.3])
    assert result(theta) == jaxego.RESULTS.successful
    g = np.asarray(grad(theta))
    assert np.all(np.isfinite(g))
    fd = finite_difference_grad(loss, theta, eps=1e-6)
    # the discrete bin assignment is locally constant: the loss is smooth in every parameter,
    # except at the discrete switches of the passes (a refinement pass is skipped once its
    # response is resolved, in each of the 2K split matches too). Where one lies within eps
    # of θ the central difference jumps, and the gradient is checked on the other side.
    atol = 1e-6 * np.abs(fd).max()
    close = np.isclose(g, fd, rtol=2e-4, atol=atol)
    base = float(loss(theta))
    for i in np.flatnonzero(~close):
        step = np.zeros(theta.shape)
        step[i] = 1e-6
        sides = [(float(loss(theta + sign * step)) - base) / (sign * 1e-6) for sign in (1, -1)]
        close[i] = any(np.isclose(g[i], d, rtol=2e-4, atol=atol) for d in sides)
        print(f"parameter {i}: central {fd[i]}, one-sided {sides}, gradient {g[i]}")
    assert np.all(close), (g, fd)
    # every parameter matters
    assert np.all(np.abs(g) > 1e-6 * np.abs(g).max()), g


def test_jacfwd_equals_jacrev():
    cur, prev, truth, sensor = scan_pair("omni")
    mean, cov = prior_for(truth)

    def f(x):
        params = jaxego.MatchParameters.paper(kappa=x[0], chi2_level=x[1], clip_softness=0.5,
                                              min_common_bearings=8)  # fmt: skip
        r = jaxego.scan_match(
            cur, prev, mean, cov, sensor=sensor, lattice_shape=SHAPE, params=params, throw=False
        )
        return jnp.concatenate([r.mean, r.covariance.reshape(-1)])

    x = jnp.asarray([0.8, 0.95])
    jf = jax.jit(jax.jacfwd(f))(x)
    jr_ = jax.jit(jax.jacrev(f))(x)
    assert tree_allclose(jf, jr_, rtol=1e-7, atol=1e-10)


@pytest.mark.heavy
def test_jit_equals_eager_and_vmap_equals_loop():
    params = jaxego.MatchParameters(min_common_bearings=8)
    pairs = [scan_pair("omni", seed=s) for s in range(3)]
    means, covs = zip(*[prior_for(p[2], scale=1.0 + 0.2 * i) for i, p in enumerate(pairs)])
    sensor = omni_sensor()
    fn = jitted_scan_match(WIDE)
    with jax.disable_jit():
        eager = jaxego.scan_match(
            pairs[0][0], pairs[0][1], means[0], covs[0], sensor=sensor, lattice_shape=WIDE,
            params=params, throw=False,
        )  # fmt: skip
    jitted = fn(pairs[0][0], pairs[0][1], means[0], covs[0], sensor, params)
    assert tree_allclose(eager, jitted, rtol=1e-9, atol=1e-9)
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)
    cur = stack([p[0] for p in pairs])
    prev = stack([p[1] for p in pairs])
    batched = jax.jit(jax.vmap(fn, in_axes=(0, 0, 0, 0, None, None)))(
        cur, prev, jnp.stack(means), jnp.stack(covs), sensor, params
    )
    loop = stack([fn(p[0], p[1], m, c, sensor, params) for p, m, c in zip(pairs, means, covs)])
    assert tree_allclose(batched, loop, rtol=1e-9, atol=1e-9)
    # different priors in one batch: the lattice positions scale with each Σ
    steps = np.asarray(batched.lattice.steps)
    np.testing.assert_allclose(steps[1] / steps[0], 1.2, rtol=1e-6)


def test_no_recompile_for_new_values():
    traced, counter = count_compiles(
        lambda c, p, m, S, prm: jaxego.scan_match(
            c, p, m, S, sensor=omni_sensor(), lattice_shape=WIDE, params=prm, throw=False
        )
    )
    fn = jax.jit(traced)
    cur, prev, truth, _ = scan_pair("omni")
    mean, cov = prior_for(truth)
    params = jaxego.MatchParameters(min_common_bearings=8)
    fn(cur, prev, mean, cov, params)
    fn(cur, prev, mean + 1.0, 2.0 * cov, eqx.tree_at(lambda q: q.kappa, params, jnp.asarray(3.0)))
    assert counter["n"] == 1


def test_float32_smoke():
    cur, prev, truth, sensor = scan_pair("omni")
    mean, cov = prior_for(truth)
    f32 = lambda p: jaxego.RangeProfile(
        p.values.astype(jnp.float32), p.valid, p.bearing_min, p.bearing_step
    )
    params = jaxego.MatchParameters(min_common_bearings=8)
    r32 = jaxego.scan_match(
        f32(cur), f32(prev), mean.astype(jnp.float32), cov.astype(jnp.float32),
        sensor=sensor, lattice_shape=WIDE, params=params,
    )  # fmt: skip
    r64 = jitted_scan_match(WIDE)(cur, prev, mean, cov, sensor, params)
    assert r32.mean.dtype == jnp.float32 and r32.response.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(r32.mean), np.asarray(r64.mean), rtol=1e-3, atol=0.05)
    np.testing.assert_allclose(
        np.asarray(r32.covariance), np.asarray(r64.covariance), rtol=1e-2, atol=1e-3
    )



def test_predicted_view_with_x64_off_equals_x64_on():
    """JAX's default (x64 off) packs the winner keys into int32, dropping low range bits: the
    float32 views agree exactly here (only a tie within 2^-12 in one bin could flip one)."""
    from jaxego.scan_matching import predicted_view

    cur, prev, truth, sensor = scan_pair("omni")
    prev32 = jaxego.RangeProfile(prev.values.astype(jnp.float32), prev.valid,
                                 prev.bearing_min, prev.bearing_step)  # fmt: skip
    sensor32 = jax.tree.map(lambda x: x.astype(jnp.float32), sensor)
    rng = np.random.default_rng(5)
    for _ in range(3):
        pos = jnp.asarray(np.asarray(truth[:2]) + rng.normal(size=2) * 60.0, jnp.float32)
        th = jnp.asarray(float(truth[2]) + rng.normal() * 0.03, jnp.float32)

        def view(p, t):
            return predicted_view(prev32, p, t, sensor=sensor32, max_gap=jnp.float32(200.0),
                                  gap_ratio=0.1)  # fmt: skip

        on = jax.jit(view)(pos, th)
        with jax.enable_x64(False):
            off = jax.jit(view)(pos, th)
        assert off.values.dtype == jnp.float32
        np.testing.assert_array_equal(np.asarray(off.valid), np.asarray(on.valid))
        np.testing.assert_array_equal(np.asarray(off.values), np.asarray(on.values))
        np.testing.assert_array_equal(np.asarray(off.variance), np.asarray(on.variance))

def test_gradients_finite_at_degenerate_inputs():
    cur, prev, truth, sensor = scan_pair("omni")
    mean, cov = prior_for(truth)
    empty = jaxego.RangeProfile(
        cur.values, jnp.zeros_like(cur.valid), cur.bearing_min, cur.bearing_step
    )

    def loss(kappa, c, p, S):
        params = jaxego.MatchParameters(kappa=kappa, min_common_bearings=8, clip_softness=0.3)
        r = jaxego.scan_match(
            c, p, mean, S, sensor=sensor, lattice_shape=WIDE, params=params, throw=False
        )
        return _nll(r, truth), r.result

    g = jax.jit(jax.grad(loss, has_aux=True))
    cases = {
        "empty profile": (empty, prev, cov),
        "singular prior": (cur, prev, jnp.zeros((3, 3))),
        "isotropic prior": (cur, prev, jnp.eye(3) * 50.0**2),
        "NaN prior": (cur, prev, cov.at[0, 0].set(jnp.nan)),
    }
    for name, (c, p, S) in cases.items():
        grad, result = g(jnp.asarray(1.0), c, p, S)
        assert np.isfinite(float(grad)), name
    # a gradient step that leaves κ's domain: flagged, the prior returned, a zero gradient
    for kappa in (0.0, -1.0, np.nan, np.inf):
        grad, result = g(jnp.asarray(kappa), cur, prev, cov)
        assert result == jaxego.RESULTS.invalid_parameters and float(grad) == 0.0, kappa
