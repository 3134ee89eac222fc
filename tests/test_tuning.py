"""`tune_matcher`: the matcher's parameters by BFGS on the NLL of the truth (float64)."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np

import jaxego
from jaxego import sim
from jaxego.calibration import TUNABLE_FIELDS, matcher_nll, tune_matcher

from .helpers import raises_bad_input

SHAPE = jaxego.LatticeShape(5, 5, 5)
# the response's own covariance, one lattice pass: what κ and the level shape directly
# (the match's own edge and agreement flags off: every pair enters the loss)
START = dict(kappa=4.0, chi2_level=0.9, kappa_rule="likelihood", cell_variance=True,
             covariance="response", refinement_passes=0, max_edge_mass=1.0,
             min_inlier_fraction=0.0)


@functools.cache
def _pairs(seed: int, n: int = 12):
    jax.config.update("jax_enable_x64", True)
    sensor = jaxego.OmniStereoSensor(150.0, 300.0, 1.0)
    scene = sim.cluttered_room_scene(jr.PRNGKey(7), num_bearings=72, sensor=sensor)
    p = jax.vmap(lambda k: sim.simulate_scan_pair(k, scene))(jr.split(jr.PRNGKey(seed), n))
    return (p.current, p.previous, p.prior_mean, p.prior_cov, p.truth), sensor


def _loss(data, sensor, **fields):
    params = jaxego.MatchParameters(**{**START, **fields})
    return float(matcher_nll(*data, sensor=sensor, lattice_shape=SHAPE, params=params)[0])


def test_tuned_parameters_minimise_the_nll_and_generalise():
    data, sensor = _pairs(1)
    res = tune_matcher(*data, sensor=sensor, lattice_shape=SHAPE,
                       params=jaxego.MatchParameters(**START), max_steps=100)  # fmt: skip
    # a jaxego code (comparing an optimistix one with it raises)
    assert res.result == jaxego.RESULTS.successful and 1 < int(res.num_steps) < 100
    kappa, level = (float(v) for v in res.values)
    assert res.fields == ("kappa", "chi2_level") and int(res.num_matched) == 12
    assert float(res.params.kappa) == kappa and float(res.params.chi2_level) == level
    # the reported losses are the NLL at the start and at the tuned values
    np.testing.assert_allclose(float(res.initial_loss), _loss(data, sensor), rtol=1e-10)
    tuned = _loss(data, sensor, kappa=kappa, chi2_level=level)
    np.testing.assert_allclose(float(res.final_loss), tuned, rtol=1e-10)
    assert tuned < float(res.initial_loss) - 0.25  # measured: 4.36 → 3.96
    # a minimum: no better point on a grid around it nor a step away along each coordinate
    # (log κ, logit ℓ) — the reference is the loss itself, evaluated without the optimiser
    logit = np.log(level / (1 - level))
    for dk, dl in [(d, 0.0) for d in (-0.1, 0.1)] + [(0.0, d) for d in (-0.2, 0.2)]:
        moved = _loss(data, sensor, kappa=kappa * np.exp(dk),
                      chi2_level=1 / (1 + np.exp(-(logit + dl))))  # fmt: skip
        assert moved >= tuned - 1e-6, (dk, dl)
    grid = [_loss(data, sensor, kappa=k, chi2_level=lv)
            for k in (0.25, 0.5, 1.0, 2.0, 4.0) for lv in (0.9, 0.95, 0.99)]  # fmt: skip
    assert tuned <= min(grid) + 1e-9
    # held-out pairs: the tuned matcher describes their errors better than the start did
    held, _ = _pairs(2)
    # measured: 4.81 → 3.93
    assert _loss(held, sensor, kappa=kappa, chi2_level=level) < _loss(held, sensor) - 0.5


def test_tuning_the_sensor_sigma():
    """σ_D alone, from half the simulation's value: the loss falls and σ grows (the
    matcher's σ also absorbs its prediction errors, so it need not end at the truth)."""
    data, sensor = _pairs(1, n=8)
    small = jaxego.OmniStereoSensor(150.0, 300.0, 0.5)
    res = tune_matcher(*data, sensor=small, lattice_shape=SHAPE,
                       params=jaxego.MatchParameters(**START), fields=("sigma",))  # fmt: skip
    sigma = float(res.values[0])
    assert float(res.sensor.sigma) == sigma and float(res.params.kappa) == 4.0
    assert sigma > 0.75 and float(res.final_loss) < float(res.initial_loss) - 0.5
    with_tuned = jaxego.OmniStereoSensor(150.0, 300.0, sigma)
    np.testing.assert_allclose(float(res.final_loss), _loss(data, with_tuned), rtol=1e-10)


def test_bad_input():
    data, sensor = _pairs(1, n=8)
    params = jaxego.MatchParameters(**START)
    kw = dict(sensor=sensor, lattice_shape=SHAPE, params=params)
    assert set(TUNABLE_FIELDS) >= {"kappa", "chi2_level", "sigma"}
    with raises_bad_input("cannot tune 'max_hole_bins'"):
        tune_matcher(*data, fields=("max_hole_bins",), **kw)
    with raises_bad_input("distinct"):
        tune_matcher(*data, fields=("kappa", "kappa"), **kw)
    with raises_bad_input("distinct"):
        tune_matcher(*data, fields=(), **kw)
    for bad in (2, 0, 1.0):
        with raises_bad_input("grid_points must be an odd positive int"):
            tune_matcher(*data, grid_points=bad, **kw)
    with raises_bad_input("grid_spread must be positive"):
        tune_matcher(*data, grid_spread=0.0, **kw)
    with raises_bad_input("clip_softness must start positive"):
        tune_matcher(*data, fields=("clip_softness",), **kw)  # 0: the hard clip
    # MatchParameters refuses a level of 1 itself; one set by `tree_at` meets the tuner's check
    with raises_bad_input(r"MatchParameters.chi2_level must be in \(0, 1\)"):
        jaxego.MatchParameters(**{**START, "chi2_level": 1.0})
    at_one = eqx.tree_at(lambda p: p.chi2_level, params, jnp.asarray(1.0))
    with raises_bad_input(r"chi2_level must start inside \(0, 1\)"):
        tune_matcher(*data, sensor=sensor, lattice_shape=SHAPE, params=at_one)
    with raises_bad_input(r"truth must have shape \(8, 3\)"):
        tune_matcher(*data[:4], data[4][:, :2], **kw)
    with raises_bad_input(r"prior_cov must have shape \(8, 3, 3\)"):
        tune_matcher(*data[:3], data[3][:-1], data[4], **kw)
    cur, prev = data[:2]
    one = jaxego.RangeProfile(cur.values[0], cur.valid[0], cur.bearing_min, cur.bearing_step)
    with raises_bad_input("current must be a RangeProfile of shape"):
        tune_matcher(one, *data[1:], **kw)
    with raises_bad_input("truth must be finite"):
        tune_matcher(*data[:4], data[4].at[3, 0].set(jnp.nan), **kw)
    with raises_bad_input("prior_cov is not symmetric positive semi-definite"):
        tune_matcher(*data[:3], data[3].at[2, 0, 1].add(5.0), data[4], **kw)
    with raises_bad_input(r"truth must have shape \(8, 3\)"):  # the loss checks too
        matcher_nll(*data[:4], data[4][:-1], sensor=sensor, lattice_shape=SHAPE, params=params)
    # inside the loss, a pair with a non-finite truth is left out, not a NaN
    loss, ok = matcher_nll(*data[:4], data[4].at[3, 0].set(jnp.nan), sensor=sensor,
                           lattice_shape=SHAPE, params=params)  # fmt: skip
    full, ok_all = matcher_nll(*data, sensor=sensor, lattice_shape=SHAPE, params=params)
    assert np.isfinite(float(loss)) and not bool(ok[3]) and bool(ok_all[3])
    assert int(np.sum(ok)) == int(np.sum(ok_all)) - 1
    empty = jax.tree.map(lambda a: a[:0], data)
    with raises_bad_input("at least one scan pair"):
        tune_matcher(*empty, **kw)
    # a loss that cannot match anything is 0 with no pair counted, not NaN
    blind = type(prev)(prev.values, jnp.zeros_like(prev.valid), prev.bearing_min,
                       prev.bearing_step)  # fmt: skip
    loss, ok = matcher_nll(cur, blind, *data[2:], sensor=sensor, lattice_shape=SHAPE,
                           params=params)  # fmt: skip
    assert float(loss) == 0.0 and not np.any(np.asarray(ok))


def test_pairs_in_batches_give_the_loss_and_gradient_of_all_at_once():
    """`matcher_nll(batch_size=b)` maps the pairs b at a time, recomputed in the backward
    pass: the loss and its gradient in (κ, χ² level) are those of all pairs at once (7 pairs:
    batches of 3 leave a remainder)."""
    data, sensor = _pairs(1, 7)

    def loss(theta, batch_size):
        params = jaxego.MatchParameters(**{**START, "kappa": theta[0], "chi2_level": theta[1]})
        return matcher_nll(*data, sensor=sensor, lattice_shape=SHAPE, params=params,
                           batch_size=batch_size)[0]  # fmt: skip

    theta = jnp.asarray([3.0, 0.93])
    whole = jax.jit(jax.value_and_grad(loss), static_argnums=1)(theta, None)
    batched = jax.jit(jax.value_and_grad(loss), static_argnums=1)(theta, 3)
    np.testing.assert_allclose(batched[0], whole[0], rtol=1e-12)
    np.testing.assert_allclose(batched[1], whole[1], rtol=1e-9)
    assert np.all(np.abs(np.asarray(whole[1])) > 1e-6)  # a gradient that can differ
    with raises_bad_input("batch_size must be a positive int"):
        loss(theta, 0)
