"""Ground truth for the whole pipeline: the per-step ego-motion NEES of the proposed method on
simulated room runs (paper A's complex environment, the study's settings), with the paper's
independent matches and with the calibrated equicorrelated-match model."""

import functools

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from jaxego.experiments import (
    calibrate_match_correlation,
    method_parameters,
    nees_band,
    room_trials,
    study_room,
)
from jaxego.experiments._egomotion_study import STUDY_LATTICE, STUDY_MATCH_CORRELATION

NUM_RUNS = 20  # × 11 ego-motions; the calibration and the evaluation share one compiled kernel


@functools.cache
def _trials(seed, rho):
    jax.config.update("jax_enable_x64", True)
    # the same static arguments as `calibrate_match_correlation` passes: one compiled kernel
    res = room_trials(jr.split(jr.PRNGKey(seed), NUM_RUNS), study_room(), method="proposed",
                      k=5, num_steps=12, num_bearings=360, params=method_parameters("proposed"),
                      match_correlation=jnp.asarray(rho),
                      lattice_shape=STUDY_LATTICE)  # fmt: skip
    return {n: np.asarray(v) for n, v in res.items()}


@pytest.mark.slow
def test_filter_nees_inside_its_band_with_the_calibrated_match_correlation():
    # evaluation keys (seed 0) are independent of the calibration's (seed 100)
    independent, calibrated = _trials(0, 0.0), _trials(0, STUDY_MATCH_CORRELATION)
    lo, hi = nees_band(independent["nees"].size)
    # the paper's independent-match filter is overconfident (its k + 1 matches share scans)
    assert independent["nees"].mean() > 1.5 * hi, independent["nees"].mean()
    assert np.median(independent["nees"]) > 1.5 * 2.366
    # the equicorrelated model brings the mean NEES of the per-step ego-motion into its band,
    # its median to the χ²(3) median, and the final global pose's NEES into its band
    assert lo <= calibrated["nees"].mean() <= hi, calibrated["nees"].mean()
    assert 2.0 < np.median(calibrated["nees"]) < 2.75
    plo, phi = nees_band(NUM_RUNS)
    assert plo <= calibrated["pose_nees"][:, -1].mean() <= phi
    assert independent["pose_nees"][:, -1].mean() > phi
    # no inflation of the window start-up: steps with few matches are as consistent as the rest
    per_step = calibrated["nees"].mean(0)
    assert per_step[:3].mean() > 0.6 * per_step[3:].mean()
    # the estimate itself barely moves (only the matcher's priors see ρ)
    rmse = lambda r: np.sqrt(np.mean(r["error"] ** 2, axis=(0, 1)))
    np.testing.assert_allclose(rmse(calibrated), rmse(independent), rtol=0.1)


@pytest.mark.slow
def test_calibration_bisects_on_the_median_nees():
    target = 2.3659738843753377  # χ²(3) median
    rho, history = calibrate_match_correlation(jr.split(jr.PRNGKey(100), NUM_RUNS), iterations=3)
    rhos = [h["rho"] for h in history]
    medians = [h["median_nees"] for h in history]
    # the independent-match filter (ρ = 0) is overconfident, ρ = 0.495 underconfident
    assert rhos[:2] == [0.0, 0.495]
    assert medians[0] > 1.5 * target > target > medians[1], medians
    # third run: the middle of the half the crossing lies in; the result bisects once more
    assert rhos[2] == 0.2475
    lo, hi = (0.2475, 0.495) if medians[2] > target else (0.0, 0.2475)
    assert rho == 0.5 * (lo + hi)
    # these 20 runs (half the recorded calibration's 40) put ρ in the same range
    assert 0.1 < rho < 0.45 and 0.1 < STUDY_MATCH_CORRELATION < 0.45
