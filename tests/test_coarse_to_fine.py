"""The coarse-to-fine lattice search against the exhaustive lattice (the reference): the same
mean, covariance, best cell and result on random scenes of both sensor models, from a
fraction of the cells; a flat response falls back (or is flagged); gradients agree with
finite differences; bad settings are refused."""

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxego
from jaxego import RESULTS, CoarseToFine, LatticeShape, MatchParameters, result_index
from jaxego.geometry import se2_compose
from jaxego.sim import simulate_range_profile

from ._scan_problems import room_world, sensor_settings

SHAPE = LatticeShape(9, 9, 9, n_sigma=3.0)
#: the first lattice alone (the refinement and split lattices are exhaustive either way)
LATTICE_ONLY = MatchParameters(covariance="response", refinement_passes=0)
SEARCH = CoarseToFine()


def _scenes(kind, n, seed=0):
    """`n` random pairs (random start, random motion, a prior around it) in the room."""
    world = room_world()
    sensor, kw = sensor_settings(kind)
    rng = np.random.default_rng(seed)
    cov = jnp.diag(jnp.asarray([70.0, 50.0, 0.06]) ** 2)
    out = []
    for i in range(n):
        start = jnp.asarray([rng.uniform(-2500, -1500), rng.uniform(-1800, -1200),
                             rng.uniform(-np.pi, np.pi)])  # fmt: skip
        truth = jnp.asarray([rng.uniform(100, 200), rng.uniform(-50, 50), rng.uniform(-0.08, 0.08)])
        k1, k2 = jr.split(jr.PRNGKey(100 * seed + i))
        prev = simulate_range_profile(k1, world, start, sensor, **kw)
        cur = simulate_range_profile(k2, world, se2_compose(start, truth), sensor, **kw)
        prior = truth + jnp.asarray(rng.normal(size=3)) * jnp.sqrt(jnp.diag(cov))
        out.append((cur, prev, prior, cov))
    stack = lambda *xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    return stack(*out), sensor


@functools.cache
def _batched(kind, search, base="lattice"):
    _, sensor = _scenes(kind, 1)
    base = LATTICE_ONLY if base == "lattice" else MatchParameters.paper()
    params = dataclasses.replace(base, search=search)

    def one(cur, prev, mu, cov):
        return jaxego.scan_match(cur, prev, mu, cov, sensor=sensor, lattice_shape=SHAPE,
                                 params=params, throw=False)  # fmt: skip

    return jax.jit(jax.vmap(one))


@pytest.mark.parametrize("kind", [pytest.param("omni", marks=pytest.mark.heavy), "laser"])
def test_same_answer_as_the_exhaustive_lattice_from_fewer_cells(kind):
    (cur, prev, mu, cov), _ = _scenes(kind, 12, seed=1 if kind == "omni" else 2)
    ref = _batched(kind, jaxego.Exhaustive())(cur, prev, mu, cov)
    got = _batched(kind, SEARCH)(cur, prev, mu, cov)
    np.testing.assert_array_equal(np.asarray(result_index(got.result)), np.asarray(result_index(ref.result)))
    ok = np.asarray(result_index(ref.result)) == 0
    assert ok.sum() >= 8
    sd = np.sqrt(np.diagonal(np.asarray(ref.covariance), axis1=1, axis2=2))
    assert np.max(np.abs(np.asarray(got.mean - ref.mean)) / sd) < 0.01
    c_ref, c_got = np.asarray(ref.covariance), np.asarray(got.covariance)
    scale = np.sqrt(np.einsum("bii,bjj->bij", c_ref, c_ref))  # σ_i σ_j of the reference
    assert np.max(np.abs(c_got - c_ref) / scale) < 0.02
    np.testing.assert_allclose(np.asarray(got.best_pose), np.asarray(ref.best_pose), atol=1e-9)
    cells = np.asarray(got.cells_evaluated)
    assert np.all(np.asarray(ref.cells_evaluated) == SHAPE.num_cells)
    # the search resolved most matches on a fraction of the lattice (the rest, with a response
    # too broad for its budget on these coarse 72- and 60-bearing grids, fell back)
    pruned = cells < SHAPE.num_cells
    assert pruned.mean() >= 0.5, cells
    assert np.median(cells) < 0.5 * SHAPE.num_cells, cells


def test_a_flat_response_falls_back_or_is_flagged():
    """Paper A's response on the mean Diff (κ = 1) is nearly flat over the lattice: no region
    holds it, so the search evaluates everything (and equals the exhaustive answer) or, with
    `fallback="flag"`, says so and keeps the prior."""
    (cur, prev, mu, cov), _ = _scenes("omni", 2, seed=3)
    paper = "paper"
    ref = _batched("omni", jaxego.Exhaustive(), paper)(cur, prev, mu, cov)
    got = _batched("omni", SEARCH, paper)(cur, prev, mu, cov)
    np.testing.assert_allclose(np.asarray(got.mean), np.asarray(ref.mean), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(got.covariance), np.asarray(ref.covariance), atol=1e-9)
    assert np.all(np.asarray(got.cells_evaluated) > SHAPE.num_cells)  # coarse + fine + all
    flag = _batched("omni", CoarseToFine(fallback="flag"), paper)(cur, prev, mu, cov)
    assert np.all(np.asarray(result_index(flag.result)) == result_index(RESULTS.search_unresolved))
    np.testing.assert_allclose(np.asarray(flag.mean), np.asarray(mu))
    assert np.all(np.isfinite(np.asarray(flag.covariance)))


@pytest.mark.heavy  # compile-heavy: `pytest -m heavy`
def test_gradients_match_finite_differences():
    """d(mean, log det covariance)/d(κ, χ² level, σ) of a resolved search against central
    differences (float64)."""
    (cur, prev, mu, cov), sensor = _scenes("laser", 1, seed=4)
    one = jax.tree_util.tree_map(lambda a: a[0], (cur, prev, mu, cov))
    w = jnp.asarray([1.0, -0.5, 300.0])
    base = dataclasses.replace(LATTICE_ONLY, search=SEARCH)

    def loss(theta):
        kappa, level, sigma = theta
        params = eqx.tree_at(lambda p: (p.kappa, p.chi2_level), base, (kappa, level))
        r = jaxego.scan_match(*one, sensor=jaxego.LaserSensor(sigma), lattice_shape=SHAPE,
                              params=params, throw=False)  # fmt: skip
        return w @ r.mean + jnp.linalg.slogdet(r.covariance)[1], r

    theta = jnp.asarray([1.0, 0.99, float(sensor.sigma)])
    forward = jax.jit(loss)
    f = lambda t: forward(t)[0]  # noqa: E731
    _, r = forward(theta)
    assert int(result_index(r.result)) == 0 and int(r.cells_evaluated) < SHAPE.num_cells
    g = np.asarray(jax.jit(jax.grad(lambda t: loss(t)[0]))(theta))
    assert np.all(np.isfinite(g)) and np.all(g != 0), g
    steps = np.asarray([1e-4, 1e-6, 1e-4 * float(sensor.sigma)])
    for i, h in enumerate(steps):
        e = np.zeros(3)
        e[i] = h
        fd = (float(f(theta + e)) - float(f(theta - e))) / (2 * h)
        assert abs(fd - g[i]) <= 1e-4 * max(1.0, abs(fd)), (i, fd, g[i])


def test_bad_settings_are_refused():
    for bad in [dict(block=(2, 3, 3)), dict(block=(3, 0, 3)), dict(max_blocks=0),
                dict(tolerance=0.0), dict(tolerance=1.5), dict(fallback="ignore")]:  # fmt: skip
        with pytest.raises(ValueError, match="CoarseToFine"):
            CoarseToFine(**bad)
    with pytest.raises((ValueError, TypeError)):  # the suite's type checker, or the check
        MatchParameters(search="coarse")
    (cur, prev, mu, cov), sensor = _scenes("omni", 1)
    one = jax.tree_util.tree_map(lambda a: a[0], (cur, prev, mu, cov))
    with pytest.raises(ValueError, match="every cell"):
        jaxego.scan_matching.scan_match_diff(
            *one, sensor=sensor, lattice_shape=SHAPE,
            params=dataclasses.replace(LATTICE_ONLY, search=SEARCH))  # fmt: skip
