"""Ground truth: accuracy and NEES of scan_match over ≥ 200 simulated pairs in both preset
worlds, with κ chosen by the documented rule (and the paper's κ = 1 reported alongside)."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import jaxtyping
import numpy as np
import pytest

import jaxego
from jaxego import sim
from jaxego.experiments import (
    calibrate_kappa,
    match_trials,
    nees_band,
    plan_for_scene,
    recommended_parameters,
    summarize_trials,
)

from . import box_room

NUM_TRIALS = 200
#: pairs of the independent simulator in the default covariance's check
PAIRS = 40
CHI2_3_95 = 7.814727903251178  # the 95 % level of χ²(3)


@pytest.mark.slow
@pytest.mark.parametrize("world", ["corridor", "cluttered room"])
def test_nees_inside_its_band_after_calibrating_kappa(world):
    scene = (
        sim.corridor_scene() if world == "corridor" else sim.cluttered_room_scene(jr.PRNGKey(7))
    )
    shape = plan_for_scene(scene, n_sigma=3.0)
    params = recommended_parameters()
    k_cal, k_test = jr.split(jr.PRNGKey(11))
    # as many calibration pairs as test pairs: one compiled kernel serves both (and notebook 02)
    kappa = calibrate_kappa(
        jr.split(k_cal, NUM_TRIALS), scene, shape, params, statistic="median",
        bounds=(0.01, 3.0), num_iterations=7,
    )  # fmt: skip
    tuned = eqx.tree_at(lambda p: p.kappa, params, jnp.asarray(kappa))
    test_keys = jr.split(k_test, NUM_TRIALS)  # independent of the calibration keys
    summary = summarize_trials(match_trials(test_keys, scene, shape, tuned))
    lo, hi = nees_band(NUM_TRIALS)
    assert summary["failures"] == 0
    # κ is calibrated on the median NEES: it sits at the χ²(3) median (2.37)
    assert 2.0 <= summary["median_nees"] <= 2.75, (world, kappa, summary)
    if world == "cluttered room":
        assert lo <= summary["mean_nees"] <= hi, (world, kappa, summary)
    else:  # the corridor's along-track direction gives the mean a heavy tail
        assert lo <= summary["mean_nees"] <= 1.1 * hi, (world, kappa, summary)
    # the error is small: far below the prior's 60 mm / 30 mrad
    rmse = summary["rmse"]
    assert rmse[0] < 45.0 and rmse[1] < 25.0 and rmse[2] < 0.012, summary
    # the paper's choice (κ = 1 on the mean Diff, 1σ lattice) is reported for comparison: its
    # lattice misses the truth most of the time and it is overconfident
    paper = summarize_trials(
        match_trials(test_keys, scene, plan_for_scene(scene, n_sigma=1.0),
                     jaxego.MatchParameters.paper())
    )  # fmt: skip
    print(f"{world}: calibrated κ={kappa:.3g} {summary}; paper κ=1: {paper}")
    assert paper["mean_nees"] > hi
    assert paper["rmse"][0] > rmse[0] and paper["rmse"][1] > rmse[1]
    assert math.isfinite(paper["mean_nees"])


def test_trials_from_evaluated_lattices_equal_full_matches_for_every_kappa():
    """`match_trials` (and `calibrate_kappa`) evaluate each trial's lattice once
    (`trial_diffs`) and take only the response per κ (`trials_from_diffs`): the same as one
    `scan_match` of the simulated pair at that κ. The calibration set of the corridor NEES
    test above, so that both compiled calls are that test's."""
    from jaxego.experiments import trial_diffs, trials_from_diffs

    scene = sim.corridor_scene()
    shape = plan_for_scene(scene, n_sigma=3.0)
    params = recommended_parameters()
    keys = jr.split(jr.split(jr.PRNGKey(11))[0], NUM_TRIALS)
    evaluated = trial_diffs(keys, scene, shape, params)
    for kappa in (0.2, 1.5):
        p = eqx.tree_at(lambda q: q.kappa, params, jnp.asarray(kappa))
        fast = trials_from_diffs(evaluated, jnp.asarray(kappa))
        for i in range(3):
            pair = sim.simulate_scan_pair(keys[i], scene)
            r = jaxego.scan_match(pair.current, pair.previous, pair.prior_mean, pair.prior_cov,
                                  sensor=scene.sensor, lattice_shape=shape, params=p)  # fmt: skip
            e = np.array(r.mean - pair.truth)
            e[2] = (e[2] + np.pi) % (2 * np.pi) - np.pi
            np.testing.assert_allclose(np.asarray(fast.error[i]), e, rtol=0, atol=1e-9)
            np.testing.assert_allclose(np.asarray(fast.std[i]) ** 2,
                                       np.diag(np.asarray(r.covariance)), rtol=1e-9)  # fmt: skip
            assert int(fast.result[i]) == 0
    # the refinement passes re-centre on a κ-dependent estimate: no κ-free lattice there
    refined = jaxego.MatchParameters(refinement_passes=1,
                                     refinement_shape=jaxego.LatticeShape(3, 3, 1))
    pair = sim.simulate_scan_pair(keys[0], scene)
    # κ must be a scalar (a ValueError for users; the suite's jaxtyping hook catches it first)
    one_lattice = jax.tree.map(lambda x: x[0], evaluated.diffs)
    with pytest.raises((ValueError, jaxtyping.TypeCheckError), match="kappa"):
        jaxego.scan_matching.match_response(one_lattice, jnp.ones(2))
    with pytest.raises(ValueError, match="the refinement passes depend on κ"):
        jaxego.scan_matching.scan_match_diff(pair.current, pair.previous, pair.prior_mean,
                                             pair.prior_cov, sensor=scene.sensor,
                                             lattice_shape=shape, params=refined)  # fmt: skip


@pytest.mark.parametrize("sensor_name", ["omnistereo", "laser"])
def test_the_default_covariance_is_consistent_on_an_independent_simulator(sensor_name):
    """The default matcher's covariance (the split-sample calibration, no tuning) against the
    truth of the independent simulator (`tests/box_room.py`, no jaxego code): `PAIRS` pairs in
    a box room, omnistereo (σ_D = 1 px) or laser (σ = 10 mm). The NEES of a consistent
    covariance is χ²(3): its median 2.37, 95 % of it below 7.81. Over 40 pairs the sample
    median lies within [1.2, 3.6] (± 3 of its standard errors, 0.4); the errors' tail is heavier
    than a Gaussian's (a few matches on ambiguous geometry), so 85 % within the 95 % level
    is asked. The likelihood's own covariance is too narrow (its median NEES is above 3), so
    the calibration is what the test checks; matching each class against the other scan's
    opposite class (sparse, interpolated over 8 bearings) gave the laser a median of 0.8."""
    p = box_room.sample_pairs(2, PAIRS, sensor=sensor_name,
                              sigma=1.0 if sensor_name == "omnistereo" else 10.0)  # fmt: skip
    step = float(p["bearings"][1] - p["bearings"][0])
    sensor = (jaxego.OmniStereoSensor(100.0, 100.0, 1.0) if sensor_name == "omnistereo"
              else jaxego.LaserSensor(10.0))  # fmt: skip
    shape = jaxego.plan_lattice(p["prior_cov"], bearing_step=step)
    prior_cov = jnp.asarray(p["prior_cov"])

    def profile(values, valid):
        return jaxego.RangeProfile(jnp.asarray(values), jnp.asarray(valid), bearing_min=0.0,
                                   bearing_step=step)  # fmt: skip

    match = jax.jit(jax.vmap(lambda c, q, m: jaxego.scan_match(
        c, q, m, prior_cov, sensor=sensor, lattice_shape=shape, throw=False)))
    r = match(profile(p["current"], p["current_valid"]),
              profile(p["previous"], p["previous_valid"]), jnp.asarray(p["prior_mean"]))
    ok = np.asarray(jaxego.result_index(r.result)) == 0
    assert ok.sum() >= 0.85 * PAIRS, np.asarray(jaxego.result_index(r.result))
    e = np.asarray(r.mean)[ok] - p["truth"][ok]
    e[:, 2] = (e[:, 2] + np.pi) % (2 * np.pi) - np.pi

    def nees(cov):
        return np.einsum("ni,nij,nj->n", e, np.linalg.inv(np.asarray(cov)[ok]), e)

    calibrated, likelihood = nees(r.covariance), nees(r.likelihood_covariance)
    print(sensor_name, np.median(calibrated), np.mean(calibrated <= CHI2_3_95),
          np.median(likelihood))  # fmt: skip
    assert 1.2 <= np.median(calibrated) <= 3.6, np.median(calibrated)
    assert np.mean(calibrated <= CHI2_3_95) >= 0.85, np.sort(calibrated)
    # the calibration widens the likelihood's covariance where the likelihood is too narrow
    assert np.median(likelihood) > max(np.median(calibrated), 3.0), np.median(likelihood)
