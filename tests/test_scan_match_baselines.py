"""Paper A's comparison methods: "without uncertainty" [7] and "without Kalman filter" [8]."""

import functools

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np

import jaxego
from jaxego import sim
from jaxego.geometry import se2_between, se2_compose

from ._scan_problems import OMNI_M, omni_sensor, prior_for, room_world, scan_pair

SHAPE = jaxego.LatticeShape(5, 3, 5, spacing=50.0, n_sigma=1.5)
WIDE = jaxego.LatticeShape(5, 3, 5, spacing=50.0, n_sigma=2.0)


def _stack(xs):
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)


@functools.cache
def _baseline(name, shape=SHAPE):
    fn = {"u": jaxego.match_without_uncertainty, "k": jaxego.match_without_kalman_filter}[name]
    return jax.jit(
        lambda c, p, poses, m, S, prm, mask: fn(
            c, p, poses, m, S, sensor=omni_sensor(), lattice_shape=shape, params=prm,
            previous_mask=mask, throw=False,
        )
    )  # fmt: skip


def test_single_previous_scan_reduces_to_scan_match():
    cur, prev, truth, sensor = scan_pair("omni")
    mean, cov = prior_for(truth)
    params = jaxego.MatchParameters.paper(min_common_bearings=8)
    direct = jaxego.scan_match(cur, prev, mean, cov, sensor=sensor, lattice_shape=SHAPE,
                               params=params)  # fmt: skip
    one = _stack([prev])
    eye = jnp.zeros((1, 3))
    mask = jnp.ones((1,), bool)
    kf = _baseline("k")(cur, one, eye, mean, cov, params, mask)
    np.testing.assert_allclose(np.asarray(kf.mean), np.asarray(direct.mean), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(kf.covariance), np.asarray(direct.covariance), rtol=1e-9)
    nu = _baseline("u")(cur, one, eye, mean, cov, params, mask)
    np.testing.assert_allclose(np.asarray(nu.mean), np.asarray(direct.best_pose), rtol=1e-12)


def _trajectory_problem(seed=0):
    """Four poses along a path; current = the last, previous = the three before (latest
    first)."""
    world = room_world()
    sensor = omni_sensor()
    start = jnp.asarray([-2000.0, -1500.0, 0.1])
    steps = jnp.asarray([[190.0, 15.0, 0.04], [210.0, -10.0, -0.03], [200.0, 20.0, 0.05]])
    poses = [start]
    for s in steps:
        poses.append(se2_compose(poses[-1], s))
    keys = jr.split(jr.PRNGKey(seed), 4)
    prof = [
        sim.simulate_range_profile(k, world, p, sensor, num_bearings=OMNI_M, dropout=0.05)
        for k, p in zip(keys, poses)
    ]
    latest = poses[2]
    previous = _stack([prof[2], prof[1], prof[0]])
    previous_poses = jnp.stack([se2_between(latest, poses[k]) for k in (2, 1, 0)])
    truth = se2_between(latest, poses[3])
    return prof[3], previous, previous_poses, truth


def test_multi_scan_baselines_are_accurate_and_mask_inactive_slots():
    cur, previous, previous_poses, truth = _trajectory_problem()
    mean, cov = prior_for(truth)
    params = jaxego.MatchParameters.paper(min_common_bearings=8)
    mask = jnp.ones((3,), bool)
    for name in ("u", "k"):
        r = _baseline(name, WIDE)(cur, previous, previous_poses, mean, cov, params, mask)
        assert r.result == jaxego.RESULTS.successful
        err = np.asarray(r.mean - truth)
        # 5×3 lattice on a 2σ prior: a cell is ~55 × 40 mm
        assert np.all(np.abs(err[:2]) < 60.0) and abs(err[2]) < 0.06, (name, err)
    # an inactive slot is ignored: mask the oldest scan == call with the two latest only;
    # padding it with garbage does not matter
    garbage = jaxego.RangeProfile(
        previous.values.at[2].set(7.0), previous.valid, previous.bearing_min, previous.bearing_step
    )
    masked = _baseline("k", WIDE)(cur, garbage, previous_poses, mean, cov, params,
                            jnp.asarray([True, True, False]))  # fmt: skip
    two = jax.tree_util.tree_map(lambda a: a[:2], previous)
    fn2 = jax.jit(
        lambda c, p, poses, m, S, prm: jaxego.match_without_kalman_filter(
            c, p, poses, m, S, sensor=omni_sensor(), lattice_shape=WIDE, params=prm,
            throw=False,
        )
    )  # fmt: skip
    direct = fn2(cur, two, previous_poses[:2], mean, cov, params)
    np.testing.assert_allclose(np.asarray(masked.mean), np.asarray(direct.mean), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(masked.diff), np.asarray(direct.diff), rtol=1e-10)
    # summed Diff over scans = sum of the single-scan Diffs
    singles = []
    for k in range(2):
        p_k = jax.tree_util.tree_map(lambda a: a[k : k + 1], previous)
        singles.append(fn2(cur, p_k, previous_poses[k : k + 1], mean, cov, params).diff)
    ok = np.asarray(direct.candidate_valid)
    np.testing.assert_allclose(np.asarray(direct.diff)[ok], np.asarray(sum(singles))[ok], rtol=1e-10)
