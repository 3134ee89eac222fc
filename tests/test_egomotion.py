"""run_egomotion: the whole pipeline (matching + filtering) as one lax.scan."""

import functools
import math

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxego
from jaxego import result_index, sim
from jaxego.experiments import recommended_parameters, study_room
from jaxego.filtering import plan_egomotion_lattice

from .helpers import finite_difference_grad, raises_bad_input

M = 120  # 3° bins keep the tests small
ROBOT = sim.DifferentialDrive(wheel_slip=2.0, lateral_slip=2.0)


@functools.cache
def _run(seed=0, T=9, bump=True):
    jax.config.update("jax_enable_x64", True)
    controls = sim.straight_controls(T - 1, 150.0)
    inj = sim.cord_bump(T - 1, 3, (0.0, 80.0, 0.05)) if bump else None
    return sim.simulate_run(
        jr.PRNGKey(seed), sim.corridor(), jnp.asarray([0.0, -500.0, math.pi / 2]), controls,
        jaxego.sensors.paper_a_omnistereo(), ROBOT, injected_errors=inj, num_bearings=M,
    )  # fmt: skip


SHAPE = jaxego.LatticeShape(7, 7, 9)


def _method(name, k=3, match_lags=None, symmetric=False, map_scans=None):
    if name == "proposed":  # the paper's filter (the re-match has its own test below)
        return jaxego.WindowFilter(k=k, match_lags=match_lags, symmetric_matches=symmetric,
                                   max_rematches=0)  # fmt: skip
    if name == "without_kalman":
        return jaxego.WithoutKalman(k=k)
    if name == "local_map":
        return jaxego.LocalMap() if map_scans is None else jaxego.LocalMap(map_scans=map_scans)
    return jaxego.WithoutUncertainty()


@functools.cache
def _jitted(name, k=3, match_lags=None, symmetric=False, map_scans=None):
    # notebook 03 builds the "proposed" and "without_uncertainty" runs of `_run()` exactly so
    # (the sensor made inside the lambda, the same argument names): the suite compiles each
    # program once for both. Keep the two alike.
    params = recommended_parameters(0.4) if name != "without_uncertainty" else (
        jaxego.MatchParameters.paper()
    )
    method = _method(name, k, match_lags, symmetric, map_scans)
    return jax.jit(
        lambda profiles, odo, cov: jaxego.run_egomotion(
            profiles, odo, cov, sensor=jaxego.sensors.paper_a_omnistereo(), method=method,
            params=params, lattice_shape=SHAPE,
        )
    )  # fmt: skip


@pytest.mark.parametrize("method", ["proposed", "without_uncertainty", "without_kalman",
                                    "local_map"])  # fmt: skip
def test_corridor_run_recovers_the_trajectory_despite_the_odometry_error(method):
    run = _run()
    # a map of 4 scans: the 9-scan run also exercises the history once it is full
    kw = dict(map_scans=4) if method == "local_map" else {}
    sol = _jitted(method, **kw)(run.profiles, run.odometry, run.odometry_cov)
    err = np.array(sol.poses - run.true_relative)
    err[:, 2] = (err[:, 2] + np.pi) % (2 * np.pi) - np.pi
    dead = np.asarray(sim.dead_reckoning(jnp.zeros(3), run.odometry[1:]) - run.true_relative)
    assert np.all(np.isfinite(np.asarray(sol.covariances)))
    # the injected error (80 mm sideways, 0.05 rad) is in dead reckoning, not in the estimate
    assert np.linalg.norm(dead[-1, :2]) > 100.0
    assert np.linalg.norm(err[-1, :2]) < 0.5 * np.linalg.norm(dead[-1, :2]), err[-1]
    np.testing.assert_array_equal(np.asarray(sol.poses[0]), 0.0)
    if method == "proposed":
        # k + 1 = 4 matches per scan once the window is full; 1, 2, 3 during start-up
        np.testing.assert_array_equal(np.asarray(sol.match_used).sum(1), [0, 1, 2, 3, 4, 4, 4, 4, 4])
    if method != "without_uncertainty":  # [7] has no covariance of its own
        # the final pose lies inside its estimated uncertainty (χ²(3) 99 % quantile)
        nees = err[-1] @ np.linalg.solve(np.asarray(sol.covariances[-1]), err[-1])
        assert nees < 11.34, nees
    if method == "proposed":
        # the filter revises earlier ego-motions: the window entries differ from the
        # estimates made at their own time
        revised = np.asarray(sol.window_ego_motions[-1, 1])
        assert not np.allclose(revised, np.asarray(sol.ego_motions[-2]))
    if method == "local_map":  # one match a scan, against the map
        np.testing.assert_array_equal(np.asarray(sol.match_used).sum(1), [0] + [1] * 8)


def test_an_odometry_error_beyond_the_lattice_is_rematched_and_confirmed():
    """A bump of 120 mm forward and 4° at one step, far outside the odometry's 3σ lattice
    (its forward σ is 6 mm): the default window filter re-matches that step on wider
    lattices, the older scans confirm it, and the step's ego-motion is the truth's to a few
    mm where the odometry is off by the bump; `max_rematches=0` (the paper) keeps the
    odometry there."""
    jax.config.update("jax_enable_x64", True)
    steps, at = 7, 4
    bump = jnp.zeros((steps, 3)).at[at - 1].set(jnp.asarray([120.0, 0.0, math.radians(4.0)]))
    sensor = jaxego.sensors.paper_a_omnistereo()
    run = sim.simulate_run(
        jr.PRNGKey(3), study_room(), jnp.asarray(sim.room_loop()[0]),
        sim.straight_controls(steps, 150.0), sensor,
        sim.DifferentialDrive(wheel_slip=0.7, lateral_slip=2.0), injected_errors=bump,
        num_bearings=M,
    )  # fmt: skip
    truth = np.asarray(jaxego.geometry.se2_between(run.true_poses[:-1], run.true_poses[1:]))
    assert np.hypot(*(np.asarray(run.odometry[at, :2]) - truth[at - 1, :2])) > 110.0
    args = (run.profiles, run.odometry, run.odometry_cov)
    sol = jaxego.run_egomotion(*args, sensor=sensor, method=jaxego.WindowFilter(k=3))
    actions = [jaxego.filtering.ACTIONS[a] for a in np.asarray(sol.actions)]
    assert actions[at] == "rematched", actions
    err = np.asarray(sol.ego_motions[1:]) - truth
    # every step's ego-motion, the bump's included, to the matcher's accuracy on 3° bins
    # (measured at most 23 mm and 0.84°)
    assert np.hypot(err[:, 0], err[:, 1]).max() < 30.0, err
    assert np.abs(err[:, 2]).max() < math.radians(1.5), err
    assert np.all(np.asarray(sol.match_used[at]))  # every match, with the re-match's priors
    paper = jaxego.run_egomotion(*args, sensor=sensor,
                                 method=jaxego.WindowFilter(k=3, max_rematches=0))  # fmt: skip
    assert jaxego.filtering.ACTIONS[int(paper.actions[at])] == "odometry"
    np.testing.assert_allclose(np.asarray(paper.ego_motions[at]), np.asarray(run.odometry[at]))
    final = lambda s: np.hypot(*(np.asarray(s.poses[-1, :2] - run.true_relative[-1, :2])))  # noqa: E731
    # final position error: measured 31 mm with the re-match, 124 mm without
    assert final(sol) < 45.0 < 100.0 < final(paper), (final(sol), final(paper))
    # and well below [7]'s (measured 121 mm) and dead reckoning's (168 mm)
    ref7 = jaxego.run_egomotion(*args, sensor=sensor, method=jaxego.WithoutUncertainty())
    dead = np.asarray(sim.dead_reckoning(jnp.zeros(3), run.odometry[1:]))
    assert final(sol) < 0.5 * final(ref7), (final(sol), final(ref7))
    assert final(sol) < 0.5 * np.hypot(*(dead[-1, :2] - np.asarray(run.true_relative[-1, :2])))


@pytest.mark.heavy  # compile-heavy: `pytest -m heavy`
def test_match_lags_all_equal_the_paper_and_two_lags_leave_the_rest_out():
    run = _run()
    args = (run.profiles, run.odometry, run.odometry_cov)
    base = _jitted("proposed")(*args)
    every = _jitted("proposed", match_lags=(1, 2, 3, 4))(*args)
    for name in ("poses", "covariances", "ego_motions", "window_ego_motions", "match_used",
                 "innovation_nis", "innovation_dof"):  # fmt: skip
        np.testing.assert_allclose(np.asarray(getattr(every, name)),
                                   np.asarray(getattr(base, name)), rtol=0, atol=1e-12,
                                   err_msg=name)  # fmt: skip
    # the codes agree once the window is full; before, the lags beyond it are the basis match
    # (the paper's path matches the empty history slots there: too_few_bearings)
    np.testing.assert_array_equal(np.asarray(every.match_results[4:]),
                                  np.asarray(base.match_results[4:]))  # fmt: skip
    # k = 3 with the newest and the oldest match only: while the window fills the oldest
    # lag is the basis (the same match as lag 1 at t = 1), then positions 0 and 3
    ends = _jitted("proposed", match_lags=(1, 4))(*args)
    used = np.asarray(ends.match_used).astype(int)
    np.testing.assert_array_equal(used, [[0, 0, 0, 0], [1, 0, 0, 0], [1, 1, 0, 0], [1, 0, 1, 0]]
                                  + [[1, 0, 0, 1]] * 5)  # fmt: skip
    # the newest match is the only innovation once the window is full (the oldest is the
    # prediction): 3 degrees of freedom a step
    np.testing.assert_array_equal(np.asarray(ends.innovation_dof), [0, 0, 3, 3] + [3] * 5)
    assert np.all(np.asarray(ends.innovation_nis)[2:] > 0)
    codes = np.asarray(ends.match_results)
    np.testing.assert_array_equal(codes[4:, 1:3], result_index(jaxego.RESULTS.not_matched))
    np.testing.assert_array_equal(codes[4:, [0, 3]], result_index(jaxego.RESULTS.successful))
    # it still removes the injected odometry error, and the final pose is inside its covariance
    err = np.array(ends.poses[-1] - run.true_relative[-1])
    dead = np.asarray(sim.dead_reckoning(jnp.zeros(3), run.odometry[1:]) - run.true_relative)
    assert np.linalg.norm(err[:2]) < 0.6 * np.linalg.norm(dead[-1, :2]), err  # measured 52.9 mm
    nees = err @ np.linalg.solve(np.asarray(ends.covariances[-1]), err)
    assert nees < 11.34, nees


def test_symmetric_matches_in_the_whole_run():
    """`WindowFilter(symmetric_matches=True)` routes every match through `symmetric_scan_match`: the first
    ego-motion (one match, from the odometry prior) is that match's mean, not the forward
    match's; the run still removes the injected odometry error."""
    run = _run()
    args = (run.profiles, run.odometry, run.odometry_cov)
    sym = _jitted("proposed", match_lags=(1, 4), symmetric=True)(*args)
    fwd = _jitted("proposed", match_lags=(1, 4))(*args)
    profile = lambda t: jaxego.RangeProfile(run.profiles.values[t], run.profiles.valid[t],  # noqa: E731
                                            run.profiles.bearing_min, run.profiles.bearing_step)  # fmt: skip
    one = jaxego.scan_matching.symmetric_scan_match(
        profile(1), profile(0), run.odometry[1], run.odometry_cov[1],
        sensor=jaxego.sensors.paper_a_omnistereo(), lattice_shape=SHAPE,
        params=recommended_parameters(0.4), throw=False,
    )  # fmt: skip
    np.testing.assert_allclose(np.asarray(sym.ego_motions[1]), np.asarray(one.mean), atol=1e-9)
    assert np.abs(np.asarray(fwd.ego_motions[1] - one.mean)).max() > 1e-4
    err = np.array(sym.poses[-1] - run.true_relative[-1])
    dead = np.asarray(sim.dead_reckoning(jnp.zeros(3), run.odometry[1:]) - run.true_relative)
    assert np.linalg.norm(err[:2]) < 0.6 * np.linalg.norm(dead[-1, :2]), err
    assert np.all(np.isfinite(np.asarray(sym.covariances)))


@functools.cache
def _jitted_robust(k=3, match_lags=(1, 4)):
    params = recommended_parameters(0.4)
    return jax.jit(
        lambda nu, c, profiles, odo, cov: jaxego.run_egomotion(
            profiles, odo, cov, sensor=jaxego.sensors.paper_a_omnistereo(),
            method=jaxego.WindowFilter(k=k, match_lags=match_lags, settings=jaxego.FilterSettings(
                robust_dof=nu, robust_scale=c), max_rematches=0),
            params=params, lattice_shape=SHAPE,
        )
    )  # fmt: skip


def test_robust_update_in_the_whole_run():
    """`FilterSettings.robust_dof` reaches the window filter: ν = ∞ is the Gaussian run (one
    compiled program for both), a finite ν reweights the newest match (weights in
    (0, (ν + 3)/ν]) and still removes the injected odometry error; a bad ν is refused."""
    run = _run()
    args = (run.profiles, run.odometry, run.odometry_cov)
    gauss = _jitted("proposed", match_lags=(1, 4))(*args)
    same = _jitted_robust()(jnp.asarray(np.inf), jnp.asarray(1.0), *args)
    for name in ("poses", "covariances", "innovation_nis", "observation_nis"):
        np.testing.assert_allclose(np.asarray(getattr(same, name)),
                                   np.asarray(getattr(gauss, name)), rtol=0, atol=1e-12,
                                   err_msg=name)  # fmt: skip
    nu, c = 2.0, 0.5
    t = _jitted_robust()(jnp.asarray(nu), jnp.asarray(c), *args)
    w = np.asarray(t.observation_weights)[2:, 0]  # the newest match, fused from scan 2 on
    assert np.all((w > 0) & (w <= (nu + 3) / nu)) and not np.allclose(w, 1.0)
    obs = np.asarray(t.observation_nis)[2:, 0]
    np.testing.assert_allclose(w, (nu + 3) / (nu + obs / c), rtol=1e-10)  # one pass
    err = np.array(t.poses[-1] - run.true_relative[-1])
    dead = np.asarray(sim.dead_reckoning(jnp.zeros(3), run.odometry[1:]) - run.true_relative)
    assert np.linalg.norm(err[:2]) < 0.6 * np.linalg.norm(dead[-1, :2]), err
    with raises_bad_input("robust_dof must lie in"):
        jaxego.run_egomotion(*args, sensor=jaxego.sensors.paper_a_omnistereo(),
                             method=jaxego.WindowFilter(settings=jaxego.FilterSettings(
                                 robust_dof=-1.0)), lattice_shape=SHAPE)  # fmt: skip


def test_missing_scan_is_skipped_and_reported():
    run = _run()
    valid = run.profiles.valid.at[4].set(False)  # scan 4 has no readings at all
    profiles = jaxego.RangeProfile(run.profiles.values, valid, run.profiles.bearing_min,
                                   run.profiles.bearing_step)  # fmt: skip
    sol = _jitted("proposed")(profiles, run.odometry, run.odometry_cov)
    assert np.all(np.isfinite(np.asarray(sol.poses)))
    assert bool(sol.initialised_from_odometry[4])
    assert int(sol.match_used[4].sum()) == 0
    assert np.all(np.asarray(sol.match_results[4]) == result_index(jaxego.RESULTS.too_few_bearings))
    # later scans do not match against the empty one (j = 0 at t = 5)
    assert not bool(sol.match_used[5, 0])
    err = np.linalg.norm(np.asarray(sol.poses[-1, :2] - run.true_relative[-1, :2]))
    assert err < 60.0


def test_vmap_over_runs_equals_loop():
    runs = [_run(seed=s, T=6, bump=False) for s in (1, 2)]
    fn = _jitted("proposed", k=2)
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)
    batched = jax.jit(jax.vmap(fn))(*(stack([getattr(r, n) for r in runs])
                                      for n in ("profiles", "odometry", "odometry_cov")))  # fmt: skip
    for i, r in enumerate(runs):
        one = fn(r.profiles, r.odometry, r.odometry_cov)
        np.testing.assert_allclose(np.asarray(batched.poses[i]), np.asarray(one.poses), rtol=1e-9,
                                   atol=1e-9)  # fmt: skip
        np.testing.assert_allclose(np.asarray(batched.covariances[i]), np.asarray(one.covariances),
                                   rtol=1e-8, atol=1e-9)  # fmt: skip


def test_a_bad_run_in_a_batch_is_flagged_not_raised():
    """`throw=False`: a run whose odometry has a NaN step is flagged `invalid_prior` with
    finite values; the other runs of the `vmap`ped batch are untouched."""
    runs = [_run(seed=s, T=6, bump=False) for s in (1, 2)]
    odo = jnp.stack([runs[0].odometry, runs[1].odometry.at[3, 0].set(jnp.nan)])
    cov = jnp.stack([r.odometry_cov for r in runs])
    prof = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *(r.profiles for r in runs))
    fn = jax.jit(jax.vmap(lambda p, o, c: jaxego.run_egomotion(
        p, o, c, sensor=jaxego.sensors.paper_a_omnistereo(), method=jaxego.WindowFilter(k=2),
        params=recommended_parameters(0.4), lattice_shape=SHAPE, throw=False)))  # fmt: skip
    sol = fn(prof, odo, cov)
    codes = np.asarray(result_index(sol.result))
    assert codes[0] == result_index(jaxego.RESULTS.successful)
    assert codes[1] == result_index(jaxego.RESULTS.invalid_prior)
    assert np.all(np.isfinite(np.asarray(sol.poses))) and np.all(np.isfinite(np.asarray(sol.covariances)))
    one = _jitted("proposed", k=2)(runs[0].profiles, runs[0].odometry, runs[0].odometry_cov)
    np.testing.assert_allclose(np.asarray(sol.poses[0]), np.asarray(one.poses), rtol=1e-9,
                               atol=1e-9)  # fmt: skip


def _check_trajectory_gradient(theta, sensor_of, method_of):
    """d loss / d θ = (κ, χ² level, a third parameter) of a trajectory loss through the whole
    run — matcher, local map or filter — against central differences. `sensor_of(θ)` builds
    the sensor; `method_of(θ)` the estimator."""
    run = _run(seed=3, T=5, bump=False)

    def loss(theta):
        # one lattice pass and the response's covariance: the run's own derivatives, not the
        # refinement's and split covariance's (`test_scan_match_transforms.py` checks those)
        params = jaxego.MatchParameters(kappa=theta[0], chi2_level=theta[1], clip_softness=0.5,
                                        kappa_rule="likelihood", cell_variance=True,
                                        covariance="response", refinement_passes=0)
        sol = jaxego.run_egomotion(run.profiles, run.odometry, run.odometry_cov,
                                   sensor=sensor_of(theta), method=method_of(theta),
                                   params=params, lattice_shape=jaxego.LatticeShape(5, 5, 5))  # fmt: skip
        e = sol.poses[1:] - run.true_relative[1:]
        return jnp.sum(e[:, :2] ** 2) + 1e4 * jnp.sum(e[:, 2] ** 2)  # fmt: skip

    # one compiled function for the gradient and the finite differences (compile-bound test)
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    g = np.asarray(value_and_grad(theta)[1])
    fd = finite_difference_grad(lambda x: value_and_grad(x)[0], theta, eps=1e-6)
    assert np.all(np.isfinite(g)) and np.all(np.abs(g) > 0)
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-6 * np.abs(fd).max())


def test_gradient_of_trajectory_loss_through_matcher_and_filter():
    # d loss / d (κ, χ² level, the filter's match correlation ρ) against finite differences,
    # through the paper's filter, `max_rematches=0` (with the default re-match branch the
    # gradient differs from the differences by 0.3 % in κ and the χ² level: not explained)
    _check_trajectory_gradient(
        jnp.asarray([0.4, 0.99, 0.2]), lambda theta: jaxego.sensors.paper_a_omnistereo(),
        lambda theta: jaxego.WindowFilter(k=2, settings=jaxego.FilterSettings(
            match_correlation=theta[2]), max_rematches=0),
    )  # fmt: skip


@pytest.mark.heavy
def test_gradient_through_the_local_map_run():
    """d loss / d (κ, χ² level, σ_D) through `LocalMap` — the fused map's views, its gate
    and the matches — against finite differences."""
    _check_trajectory_gradient(jnp.asarray([0.4, 0.99, 1.0]),
                               lambda theta: jaxego.OmniStereoSensor(150.0, 300.0, theta[2]),
                               lambda theta: jaxego.LocalMap(map_scans=3))  # fmt: skip


@pytest.mark.usefixtures("raising_errors")
def test_bad_input():
    run = _run()
    sensor = jaxego.sensors.paper_a_omnistereo()
    kw = dict(sensor=sensor, lattice_shape=SHAPE)
    with raises_bad_input("strictly increasing"):
        jaxego.run_egomotion(run.profiles, run.odometry, run.odometry_cov,
                             timestamps=np.array([0, 1, 2, 2, 3, 4, 5, 6, 7.0]), **kw)  # fmt: skip
    with raises_bad_input("method must be an AbstractEgoMotionMethod or one of"):
        jaxego.run_egomotion(run.profiles, run.odometry, run.odometry_cov, method="icp", **kw)
    for make in (jaxego.WindowFilter, jaxego.WithoutKalman):
        with raises_bad_input("window size k"):
            make(k=0)
    for bad in (-1, 1.5, True):
        with raises_bad_input("max_rematches must be an int >= 0"):
            jaxego.WindowFilter(max_rematches=bad)
    for lags in ((1, 3), (0, 4), (4, 4), (1.0, 4), (1, 5), ()):
        with raises_bad_input("match_lags must be"):
            jaxego.WindowFilter(k=3, match_lags=lags)
    assert jaxego.WindowFilter(k=3, match_lags=(4, 1)).match_lags == (1, 4)  # sorted
    with pytest.raises(TypeError):  # a baseline holds no window-filter settings
        jaxego.WithoutKalman(k=3, match_lags=(1, 4))
    for bad in (dict(observation_model="icp"), dict(fuse_odometry=1),
                dict(robust_iterations=0)):  # fmt: skip
        with raises_bad_input("observation_model|fuse_odometry|robust_iterations"):
            jaxego.FilterSettings(**bad)
    with raises_bad_input("match_correlation must lie in"):
        jaxego.run_egomotion(run.profiles, run.odometry, run.odometry_cov,
                             method=jaxego.WindowFilter(settings=jaxego.FilterSettings(
                                 match_correlation=1.0)), **kw)  # fmt: skip
    with raises_bad_input("odometry must be"):
        jaxego.run_egomotion(run.profiles, run.odometry[:-1], run.odometry_cov, **kw)
    with pytest.raises(Exception, match="not symmetric PSD"):
        jaxego.run_egomotion(run.profiles, run.odometry, run.odometry_cov.at[3, 0, 0].set(-1.0),
                             **kw)  # fmt: skip
    with pytest.raises(Exception, match="not finite"):
        jaxego.run_egomotion(run.profiles, run.odometry.at[2, 1].set(jnp.nan), run.odometry_cov,
                             **kw)  # fmt: skip
    shape = plan_egomotion_lattice(run.odometry_cov, bearing_step=2 * math.pi / M)
    assert shape.n_u >= 3 and shape.n_theta >= 3


@functools.cache
def _jitted_keyframes(k=3):
    params = recommended_parameters(0.4)
    return jax.jit(
        lambda profiles, odo, cov, distance, angle: jaxego.run_egomotion(
            profiles, odo, cov, sensor=jaxego.sensors.paper_a_omnistereo(),
            method=jaxego.WindowFilter(k=k, keyframes=(distance, angle), max_rematches=0),
            params=params,
            lattice_shape=SHAPE,
        )
    )  # fmt: skip


def test_keyframes_with_zero_thresholds_equal_the_every_scan_run():
    run = _run()
    base = _jitted("proposed")(run.profiles, run.odometry, run.odometry_cov)
    kf = _jitted_keyframes()(run.profiles, run.odometry, run.odometry_cov, 0.0, 0.0)
    assert np.all(np.asarray(kf.keyframes)) and np.all(np.asarray(base.keyframes))
    for name in ("poses", "covariances", "ego_motions", "ego_covariances", "window_ego_motions"):
        np.testing.assert_allclose(np.asarray(getattr(kf, name)), np.asarray(getattr(base, name)),
                                   rtol=1e-12, atol=1e-9, err_msg=name)  # fmt: skip


@pytest.mark.usefixtures("raising_errors")
def test_keyframes_hold_the_window_while_the_robot_stands_still():
    # 3 steps of 150 mm, 4 scans standing still, 2 more steps: the standing scans are matched
    # against the keyframe but never enter the window
    jax.config.update("jax_enable_x64", True)
    steps = jnp.asarray([150.0] * 3 + [0.0] * 4 + [150.0] * 2)
    controls = jnp.stack([steps, jnp.zeros_like(steps)], -1)
    start = jnp.asarray(sim.room_loop(num=200))[0]  # the cluttered room: well conditioned
    run = sim.simulate_run(
        jr.PRNGKey(4), study_room(), start, controls, jaxego.sensors.paper_a_omnistereo(), ROBOT,
        num_bearings=M,
    )  # fmt: skip
    cov = run.odometry_cov + jnp.eye(3) * jnp.asarray([4.0, 4.0, 1e-6])  # standing: tiny prior
    sol = _jitted_keyframes()(run.profiles, run.odometry, cov, 50.0, 0.05)
    key = np.asarray(sol.keyframes)
    np.testing.assert_array_equal(key, [True] * 4 + [False] * 4 + [True] * 2)
    poses = np.asarray(sol.poses)
    # the standing scans sit on the keyframe's pose (each is the keyframe ⊕ one match), within
    # 3σ of their covariance relative to it
    rel = np.asarray(jaxego.geometry.se2_between(jnp.asarray(poses[3]), jnp.asarray(poses[4:8])))
    sig = np.sqrt(np.diagonal(np.asarray(sol.ego_covariances[4:8]), axis1=-2, axis2=-1))
    assert np.all(np.abs(rel) < 3.0 * sig), (rel, sig)
    # their ego-motions are the differences of the estimated poses, the first is the filter's
    ego = np.asarray(sol.ego_motions)
    np.testing.assert_allclose(ego[5:8], np.asarray(jaxego.geometry.se2_between(
        jnp.asarray(poses[4:7]), jnp.asarray(poses[5:8]))), atol=1e-9)  # fmt: skip
    err = np.linalg.norm(poses[-1, :2] - np.asarray(run.true_relative[-1, :2]))
    assert err < 15.0, err  # measured 4.3 mm (every scan in the window: 12.6 mm)
    assert np.all(np.isfinite(np.asarray(sol.covariances)))
    with pytest.raises(Exception, match="keyframe thresholds must be finite"):  # traced
        _jitted_keyframes()(run.profiles, run.odometry, cov, -1.0, 0.05)
    with raises_bad_input("keyframe thresholds must be finite"):
        jaxego.WindowFilter(keyframes=(-1.0, 0.1))
    with raises_bad_input("keyframes must be"):
        jaxego.WindowFilter(keyframes=(1.0, 0.1, 2.0))
