"""The local map (`scan_matching.fused_reference`): against a NumPy float64 reference, noise
averaging, the agreement gate, masks, gradients and bad input."""

import functools
import math

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxego
from jaxego import sim
from jaxego.geometry import se2_between, se2_compose
from jaxego.scan_matching import fused_reference
from jaxego.scan_matching._local_map import LOCAL_MAP_GATE

from . import _scan_reference as ref
from ._scan_problems import LASER_M, LASER_MIN, LASER_STEP, laser_sensor, room_world
from .helpers import raises_bad_input

SIGMA = 20.0  # laser_sensor()'s σ (mm)
START = jnp.asarray([-2000.0, -1500.0, 0.3])
#: the history's poses, newest first: the robot moved ~90 mm a scan, turning a little
MOTIONS = jnp.asarray([[90.0, 10.0, 0.04], [85.0, -5.0, 0.03], [95.0, 0.0, -0.02]])


@functools.cache
def _history(seed=0, dropout=0.15):
    """`(history, world poses)` of 4 simulated 60-beam laser scans, newest first."""
    jax.config.update("jax_enable_x64", True)
    world, sensor = room_world(), laser_sensor()
    poses = [START]
    for u in MOTIONS:
        poses.append(se2_compose(poses[-1], u))
    poses = jnp.stack(poses[::-1])  # newest first
    keys = jr.split(jr.PRNGKey(seed), len(poses))
    profs = [sim.simulate_range_profile(k, world, p, sensor, num_bearings=LASER_M,
                                        bearing_min=LASER_MIN, bearing_step=LASER_STEP,
                                        dropout=dropout)  # fmt: skip
             for k, p in zip(keys, poses)]
    history = jaxego.RangeProfile(jnp.stack([p.values for p in profs]),
                                  jnp.stack([p.valid for p in profs]), LASER_MIN, LASER_STEP)  # fmt: skip
    return history, poses


@functools.cache
def _fused_jit():
    return jax.jit(lambda h, p, mask, gate: fused_reference(
        h, p, sensor=laser_sensor(), params=jaxego.MatchParameters(), history_mask=mask,
        gate=gate))  # fmt: skip


def _rel(poses):
    """The pose of scan 0 in the frame of each history scan."""
    return se2_between(poses, poses[0][None])


def numpy_fused_reference(values, valid, rel, gate, mask=None):
    """Loops: each older scan's predicted view (the NumPy view reference), the anchor, the
    gate and the inverse-variance mean, bearing by bearing."""
    n, m = values.shape
    params = jaxego.MatchParameters()
    s = ref.Sensor("laser", SIGMA)
    views = []
    for j in range(1, n):
        if mask is not None and not mask[j]:
            continue
        v, var, ok = ref.predicted_view(values[j], valid[j], LASER_MIN, LASER_STEP,
                                        np.asarray(rel[j, :2]), float(rel[j, 2]), s,
                                        float(params.max_gap), float(params.gap_ratio),
                                        params.max_hole_bins)  # fmt: skip
        views.append((v, var, ok))
    out, out_ok = np.ones(m), np.zeros(m, bool)
    for b in range(m):
        cand = [(v[b], var[b]) for v, var, ok in views if ok[b]]
        if valid[0, b]:
            anchor = values[0, b]
        elif cand:  # the nearest obstacle (for the laser: the smallest measurement)
            anchor = min(c[0] for c in cand)
        else:
            continue
        num = den = 0.0
        if valid[0, b]:
            num, den = values[0, b] / SIGMA**2, 1.0 / SIGMA**2
        for v, var in cand:
            if (v - anchor) ** 2 <= gate * (SIGMA**2 + var):
                num, den = num + v / var, den + 1.0 / var
        out[b], out_ok[b] = num / den, True
    return out, out_ok


def test_fused_reference_equals_a_numpy_reference():
    history, poses = _history()
    rel = _rel(poses)
    # a passer-by in scan 2: 800 mm closer over 8 bearings, which the gate must leave out
    values = np.asarray(history.values).copy()
    values[2, 20:28] -= 800.0
    history = jaxego.RangeProfile(jnp.asarray(values), history.valid, LASER_MIN, LASER_STEP)
    got = _fused_jit()(history, rel, jnp.ones(4, bool), jnp.asarray(LOCAL_MAP_GATE))
    want, want_ok = numpy_fused_reference(values, np.asarray(history.valid), np.asarray(rel),
                                          LOCAL_MAP_GATE)  # fmt: skip
    np.testing.assert_array_equal(np.asarray(got.valid), want_ok)
    np.testing.assert_allclose(np.asarray(got.values)[want_ok], want[want_ok], rtol=1e-7)
    ok0 = np.asarray(history.valid[0])
    # the newest scan's holes are filled from the older scans' views
    assert (want_ok & ~ok0).sum() >= 3, (want_ok & ~ok0).sum()
    # where the newest reading exists, the passer-by is gated out: the bins its readings
    # reach in the newest frame fuse as if scan 2 were not there
    params, s = jaxego.MatchParameters(), ref.Sensor("laser", SIGMA)
    view2 = lambda v: ref.predicted_view(v, np.asarray(history.valid[2]), LASER_MIN, LASER_STEP,  # noqa: E731
                                         np.asarray(rel[2, :2]), float(rel[2, 2]), s,
                                         float(params.max_gap), float(params.gap_ratio))[0]  # fmt: skip
    clean = np.asarray(_history()[0].values[2])
    reached = (np.abs(view2(values[2]) - view2(clean)) > 100.0) & ok0
    assert reached.sum() >= 4, reached.sum()
    without = numpy_fused_reference(values, np.asarray(history.valid), np.asarray(rel),
                                    LOCAL_MAP_GATE, mask=[True, True, False, True])[0]  # fmt: skip
    np.testing.assert_allclose(np.asarray(got.values)[reached], without[reached], rtol=1e-7)
    # and a gate of zero width keeps only exact agreement: the newest scan where it reads
    tight = _fused_jit()(history, rel, jnp.ones(4, bool), jnp.asarray(0.0))
    np.testing.assert_allclose(np.asarray(tight.values)[ok0], values[0][ok0], rtol=1e-12)


def test_fused_reference_of_one_scan_or_a_masked_history_is_the_newest_scan():
    history, poses = _history()
    rel = _rel(poses)
    masked = _fused_jit()(history, rel, jnp.asarray([True, False, False, False]),
                          jnp.asarray(LOCAL_MAP_GATE))  # fmt: skip
    newest = jaxego.RangeProfile(history.values[:1], history.valid[:1], LASER_MIN, LASER_STEP)
    one = fused_reference(newest, rel[:1], sensor=laser_sensor())
    for f in (masked, one):
        np.testing.assert_array_equal(np.asarray(f.valid), np.asarray(history.valid[0]))
        ok = np.asarray(history.valid[0])
        np.testing.assert_allclose(np.asarray(f.values)[ok], np.asarray(history.values[0])[ok],
                                   rtol=1e-14)  # fmt: skip


def test_fused_reference_averages_the_noise_of_scans_from_one_pose():
    """Nine scans from one pose: the views are the readings themselves (variance σ²), so the
    fused profile is their mean and its error σ/3 (the single scan's: σ)."""
    jax.config.update("jax_enable_x64", True)
    world, sensor = room_world(), laser_sensor()
    n = 9
    bearings = jnp.asarray(LASER_MIN + LASER_STEP * np.arange(LASER_M))
    truth, hit = sim.raycast(world, START, bearings)
    profs = jax.vmap(lambda k: sim.simulate_range_profile(
        k, world, START, sensor, num_bearings=LASER_M, bearing_min=LASER_MIN,
        bearing_step=LASER_STEP))(jr.split(jr.PRNGKey(5), n))  # fmt: skip
    history = jaxego.RangeProfile(profs.values, profs.valid, LASER_MIN, LASER_STEP)
    fused = fused_reference(history, jnp.zeros((n, 3)), sensor=sensor)
    ok = np.asarray(hit & profs.valid[0] & fused.valid)
    single = np.sqrt(np.mean((np.asarray(profs.values[0]) - np.asarray(truth))[ok] ** 2))
    err = np.asarray(fused.values) - np.asarray(truth)
    rms = np.sqrt(np.mean(err[ok] ** 2))
    mean = np.asarray(profs.values).mean(0)
    np.testing.assert_allclose(np.asarray(fused.values)[ok], mean[ok], rtol=1e-9)
    assert ok.sum() > 40
    assert 0.7 * SIGMA < single < 1.3 * SIGMA, single
    assert 0.7 * SIGMA / 3 < rms < 1.3 * SIGMA / 3, rms


def test_fused_reference_fills_a_hole_from_the_nearest_obstacle_for_a_disparity_sensor():
    """Omnidirectional stereo (D = bf/r): where the newest scan has no reading and two older
    views disagree, the nearer obstacle (the larger disparity) anchors the fill and the
    farther one is gated out."""
    m, b = 36, 7
    omni = jaxego.OmniStereoSensor(150.0, 300.0, 1.0)
    values = jnp.full((3, m), 15.0).at[1, b].set(20.0).at[2, b].set(10.0)
    valid = jnp.ones((3, m), bool).at[0, b].set(False)
    fused = fused_reference(jaxego.RangeProfile(values, valid), jnp.zeros((3, 3)), sensor=omni)
    assert bool(fused.valid[b])
    np.testing.assert_allclose(float(fused.values[b]), 20.0, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(fused.values)[np.arange(m) != b], 15.0, rtol=1e-12)


def test_fused_reference_gradient_in_the_poses_is_finite_and_matches_differences():
    history, poses = _history()
    rel = _rel(poses)
    ok = np.asarray(history.valid[0])
    weights = jnp.asarray(np.random.default_rng(0).normal(size=LASER_M) * ok)

    def loss(r):
        f = fused_reference(history, r, sensor=laser_sensor(), history_mask=jnp.ones(4, bool))
        return jnp.sum(weights * jnp.where(f.valid, f.values, 0.0))

    g = np.asarray(jax.grad(loss)(rel))
    assert np.all(np.isfinite(g))
    assert np.abs(g[1:]).max() > 0  # the older scans' poses move the fused values
    for j, d, h in [(1, 0, 1e-3), (2, 1, 1e-3), (3, 2, 1e-7)]:
        e = jnp.zeros_like(rel).at[j, d].set(h)
        fd = (loss(rel + e) - loss(rel - e)) / (2 * h)
        np.testing.assert_allclose(g[j, d], float(fd), rtol=1e-4, atol=1e-6)
    # an all-missing history: finite values and a finite (zero) gradient
    empty = jaxego.RangeProfile(history.values, jnp.zeros_like(history.valid), LASER_MIN,
                                LASER_STEP)  # fmt: skip
    f = fused_reference(empty, rel, sensor=laser_sensor())
    assert not np.any(np.asarray(f.valid)) and np.all(np.isfinite(np.asarray(f.values)))
    ge = jax.grad(lambda r: jnp.sum(fused_reference(empty, r, sensor=laser_sensor()).values))(rel)
    np.testing.assert_array_equal(np.asarray(ge), 0.0)


def test_fused_reference_and_local_map_refuse_bad_input():
    history, poses = _history()
    with raises_bad_input(r"poses must be floating with shape \(4, 3\)"):
        fused_reference(history, _rel(poses)[:3], sensor=laser_sensor())
    with raises_bad_input(r"poses must be floating"):
        fused_reference(history, np.zeros((4, 3), int), sensor=laser_sensor())
    for mask in (np.ones(3, bool), np.ones(4)):
        with raises_bad_input(r"history_mask must be bool with shape \(4,\)"):
            fused_reference(history, _rel(poses), sensor=laser_sensor(), history_mask=mask)
    with raises_bad_input("stacked RangeProfile"):
        fused_reference(jaxego.RangeProfile(history.values[0], history.valid[0], LASER_MIN,
                                            LASER_STEP), _rel(poses)[:1], sensor=laser_sensor())  # fmt: skip
    with pytest.raises(TypeError):  # only the local map has a map
        jaxego.WindowFilter(map_scans=5)
    for bad in (0, 2.5, True):
        with raises_bad_input("map_scans must be a positive int"):
            jaxego.LocalMap(map_scans=bad)
    assert math.isclose(LOCAL_MAP_GATE, 9.0)


@pytest.mark.heavy  # compile-heavy: `pytest -m heavy`
def test_local_map_first_match_is_a_plain_scan_match():
    """Scan 1's local map holds scan 0 alone, so its ego-motion is `scan_match`'s; the later
    ones match the fused map and stay close to the truth."""
    history, poses = _history(dropout=0.0)
    profiles = jaxego.RangeProfile(history.values[::-1], history.valid[::-1], LASER_MIN,
                                   LASER_STEP)  # fmt: skip  (oldest first, as a run)
    truth = se2_between(poses[::-1][:-1], poses[::-1][1:])
    odo = jnp.concatenate([jnp.zeros((1, 3)), truth + jnp.asarray([30.0, -20.0, 0.02])])
    cov = jnp.tile(jnp.diag(jnp.asarray([60.0, 60.0, 0.04]) ** 2), (4, 1, 1))
    # the likelihood response refined below the 3° cells, without the split covariance
    params = jaxego.MatchParameters(covariance="response", refinement_passes=3)
    shape = jaxego.plan_lattice(cov[1], bearing_step=LASER_STEP, n_sigma=2.0, spacing=50.0)
    sol = jaxego.run_egomotion(profiles, odo, cov, sensor=laser_sensor(),
                               method=jaxego.LocalMap(map_scans=3), lattice_shape=shape,
                               params=params)  # fmt: skip
    one = jaxego.scan_match(
        jaxego.RangeProfile(profiles.values[1], profiles.valid[1], LASER_MIN, LASER_STEP),
        jaxego.RangeProfile(profiles.values[0], profiles.valid[0], LASER_MIN, LASER_STEP),
        odo[1], cov[1], sensor=laser_sensor(), lattice_shape=shape, params=params,
    )  # fmt: skip
    # no re-match; where the paper's wide response knows a direction no better than the
    # odometry, that direction is the odometry's (`fuse_degenerate` of the plain match)
    fused, _, n = jaxego.filtering.fuse_degenerate(one.mean, one.covariance, odo[1], cov[1])
    action = str(np.asarray(jaxego.filtering.ACTIONS)[int(sol.actions[1])])
    assert action == ("fused" if int(n) else "matched")
    np.testing.assert_allclose(np.asarray(sol.ego_motions[1]), np.asarray(fused), rtol=1e-9)
    assert np.asarray(sol.match_used)[1:, 0].all()
    err = np.asarray(sol.ego_motions[1:] - truth)
    # the prior is 36 mm and 0.02 rad off; every estimate is far closer to the truth
    assert np.all(np.hypot(err[:, 0], err[:, 1]) < 0.8 * math.hypot(30.0, 20.0)), err
    assert np.all(np.abs(err[:, 2]) < 0.6 * 0.02), err


def test_agreement_counts_the_bearings_a_pose_explains():
    """`scan_matching.agreement` (the re-match's overlap check against the odometry): at the true
    motion of a simulated pair nearly every common bearing lies within the χ² clip, at a
    heading 20° off far fewer do; its ratio is `inlier_fraction`."""
    from jaxego.scan_matching import agreement
    from jaxego.scan_matching._match import inlier_fraction

    sensor = jaxego.LaserSensor(10.0)
    scene = sim.cluttered_room_scene(jr.PRNGKey(7), sensor=sensor)
    pair = sim.simulate_scan_pair(jr.PRNGKey(3), scene)
    params = jaxego.MatchParameters()
    fit = dict(sensor=sensor, params=params)
    truth = pair.truth
    off = truth.at[2].add(math.radians(20.0))
    (k_true, n_true), (k_off, n_off) = (agreement(pair.current, pair.previous, p, **fit)
                                        for p in (truth, off))  # fmt: skip
    k_true, n_true, k_off = int(k_true), int(n_true), int(k_off)
    assert n_true > 0.5 * pair.current.num_bearings
    assert k_true > 0.9 * n_true
    assert k_off < 0.5 * k_true
    np.testing.assert_allclose(inlier_fraction(pair.current, pair.previous, truth, **fit),
                               k_true / n_true, rtol=1e-12)  # fmt: skip
