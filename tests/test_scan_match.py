"""scan_match against an independent NumPy float64 reference, lattice rule, unit cases."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxego
from jaxego import sim
from jaxego.scan_matching import chi2_threshold, lattice_positions, predicted_view

from . import _scan_reference as ref
from ._scan_problems import jitted_scan_match, prior_for, scan_pair

# ----------------------------------------------------------------------------- lattice rule


def test_plan_lattice_reproduces_paper_example():
    # principal axes of 200 mm and 140 mm (full lengths of the 1σ ellipse), rotated by 30°
    c, s = math.cos(0.5), math.sin(0.5)
    rot = np.array([[c, -s], [s, c]])
    cov = np.zeros((3, 3))
    cov[:2, :2] = rot @ np.diag([100.0**2, 70.0**2]) @ rot.T
    cov[2, 2] = 0.05**2
    shape = jaxego.plan_lattice(cov, bearing_step=math.radians(1.0), spacing=50.0, n_sigma=1.0)
    assert (shape.n_u, shape.n_v) == (5, 3)
    assert (shape.spacing, shape.n_sigma, shape.rule) == (50.0, 1.0, "scaled")
    assert shape.n_theta == 2 * math.ceil(0.05 / math.radians(1.0)) + 1 == 7
    # the rule itself: smallest odd n >= 3 with L / n < spacing
    for length, n in [(149.0, 3), (150.0, 5), (200.0, 5), (249.0, 5), (250.0, 7), (10.0, 3)]:
        cov = np.diag([(length / 2) ** 2, 1.0, 1e-6])
        assert jaxego.plan_lattice(cov, bearing_step=0.01, spacing=50.0, n_sigma=1.0).n_u == n
    # a batch of priors gets the shape covering all of them
    batch = np.stack([np.diag([50.0**2, 40.0**2, 1e-4]), np.diag([20.0**2, 90.0**2, 4e-4])])
    shape = jaxego.plan_lattice(batch, bearing_step=0.01, n_sigma=2.0, spacing=50.0)
    assert shape == jaxego.plan_lattice(
        np.diag([90.0**2, 50.0**2, 4e-4]), bearing_step=0.01, n_sigma=2.0, spacing=50.0
    )


def test_default_plan_is_unit_free():
    # the default spacing comes from the prior: PLAN_POINTS along the major axis, and the same
    # lattice (cells scaled) for the prior in metres or in millimetres
    cov = np.diag([60.0**2, 30.0**2, 0.03**2])
    mm = jaxego.plan_lattice(cov, bearing_step=math.radians(1.0))
    m = jaxego.plan_lattice(cov * np.array([1e-6, 1e-6, 1.0])[:, None] ** 0.5
                            * np.array([1e-3, 1e-3, 1.0]), bearing_step=math.radians(1.0))  # fmt: skip
    assert mm.n_u == jaxego.scan_matching._lattice.PLAN_POINTS and mm.n_sigma == 3.0
    assert (m.n_u, m.n_v, m.n_theta) == (mm.n_u, mm.n_v, mm.n_theta)
    assert m.spacing == pytest.approx(1e-3 * mm.spacing, rel=1e-12)
    with pytest.raises(ValueError, match="no x-y extent"):
        jaxego.plan_lattice(np.diag([0.0, 0.0, 0.01]), bearing_step=0.01)


def test_lattice_positions_match_numpy_reference():
    mean = jnp.asarray([100.0, -50.0, 0.2])
    a = np.array([[90.0**2, 1500.0], [1500.0, 40.0**2]])
    cov = jnp.zeros((3, 3)).at[:2, :2].set(a).at[2, 2].set(0.03**2)
    shape = jaxego.LatticeShape(5, 3, 7, spacing=50.0, n_sigma=1.5)
    step = math.radians(1.0)
    lat = lattice_positions(mean, cov, shape, bearing_step=step)
    pos, thetas, axes, steps = ref.lattice(np.asarray(mean), np.asarray(cov), 5, 3, 7, step, 1.5, 50.0)
    got = np.asarray(lat.positions).reshape(-1, 2)
    # eigenvector signs are arbitrary: compare the point sets
    dist = np.linalg.norm(got[:, None] - pos[None], axis=-1)
    assert np.all(dist.min(axis=1) < 1e-9)
    np.testing.assert_allclose(np.asarray(lat.steps), steps, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(lat.theta_offsets), thetas, atol=1e-15)
    np.testing.assert_allclose(np.abs(np.asarray(lat.axes).T @ axes), np.eye(2), atol=1e-12)


# ----------------------------------------------------------------- predicted view vs reference


def _np_profile(p):
    return np.asarray(p.values), np.asarray(p.valid), p.bearing_min, p.bearing_step


def _ref_sensor(sensor):
    if isinstance(sensor, jaxego.OmniStereoSensor):
        return ref.Sensor("omni", sensor.sigma, sensor.baseline, sensor.focal)
    return ref.Sensor("laser", sensor.sigma)


@pytest.mark.parametrize("kind", ["omni", "laser"])
@pytest.mark.parametrize("cell", [False, True])
def test_predicted_view_matches_reference(kind, cell):
    cur, prev, truth, sensor = scan_pair(kind)
    values, valid, phi_min, step = _np_profile(prev)
    cell_cov = np.diag([12.0**2, 9.0**2, (step**2) / 12]) if cell else None
    fn = jax.jit(
        lambda pos, th: predicted_view(
            prev, pos, th, sensor=sensor, max_gap=jnp.asarray(200.0), gap_ratio=0.1,
            cell_covariance=None if cell_cov is None else jnp.asarray(cell_cov),
        )
    )  # fmt: skip
    rng = np.random.default_rng(1)
    for _ in range(3):
        pos = np.asarray(truth[:2]) + rng.normal(size=2) * 60.0
        th = float(truth[2]) + rng.normal() * 0.03
        got = fn(jnp.asarray(pos), jnp.asarray(th))
        want_v, want_var, want_ok = ref.predicted_view(
            values, valid, phi_min, step, pos, th, _ref_sensor(sensor), 200.0, 0.1,
            cell_cov=cell_cov,
        )  # fmt: skip
        np.testing.assert_array_equal(np.asarray(got.valid), want_ok)
        np.testing.assert_allclose(np.asarray(got.values)[want_ok], want_v[want_ok], rtol=1e-10)
        # the reference propagates by finite differences: agreement to ~1e-6
        np.testing.assert_allclose(
            np.asarray(got.variance)[want_ok], want_var[want_ok], rtol=1e-5, atol=1e-9
        )
        assert np.asarray(got.interpolated).sum() > 0.3 * want_ok.sum()


# -------------------------------------------------------------- the whole kernel vs reference


@pytest.mark.parametrize("kind", ["omni", "laser"])
def test_scan_match_matches_reference_cell_by_cell(kind):
    cur, prev, truth, sensor = scan_pair(kind)
    mean, cov = prior_for(truth)
    shape = jaxego.LatticeShape(5, 3, 5, spacing=50.0, n_sigma=1.5)
    params = jaxego.MatchParameters.paper(min_common_bearings=8)
    res = jitted_scan_match(shape)(cur, prev, mean, cov, sensor, params)
    assert res.result == jaxego.RESULTS.successful
    pos = np.asarray(res.lattice.positions).reshape(-1, 2)
    cv, cok, phi_min, step = _np_profile(cur)
    pv, pok, _, _ = _np_profile(prev)
    tau = float(chi2_threshold(jnp.asarray(0.99)))
    want, count = ref.diff_lattice(
        cv, cok, pv, pok, phi_min, step, pos, float(res.lattice.theta_centre), 5,
        _ref_sensor(sensor), tau, 200.0, 8, gap_ratio=0.1,
    )  # fmt: skip
    got = np.asarray(res.diff).reshape(want.shape)
    np.testing.assert_array_equal(np.asarray(res.num_common_bearings).reshape(count.shape), count)
    ok = ~np.isnan(want)
    np.testing.assert_array_equal(np.asarray(res.candidate_valid).reshape(ok.shape), ok)
    np.testing.assert_allclose(got[ok], want[ok], rtol=1e-6)
    assert np.all(got[~ok] == pytest.approx(tau))
    thetas = np.asarray(res.lattice.theta_offsets)
    want_mean, want_cov, want_w = ref.moments(
        want, pos, thetas, float(res.lattice.theta_centre), np.asarray(res.lattice.axes),
        np.asarray(res.lattice.steps), 1.0, step,
    )  # fmt: skip
    np.testing.assert_allclose(np.asarray(res.response).reshape(-1), want_w.reshape(-1), rtol=1e-5, atol=1e-12)
    np.testing.assert_allclose(np.asarray(res.mean), want_mean, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(res.covariance), want_cov, rtol=1e-5, atol=1e-8)
    # the best pose is the minimum-Diff cell
    i, t = np.unravel_index(np.nanargmin(want), want.shape)
    np.testing.assert_allclose(
        np.asarray(res.best_pose), [*pos[i], float(res.lattice.theta_centre) + thetas[t]]
    )


def test_likelihood_rule_energy_matches_reference():
    cur, prev, truth, sensor = scan_pair("omni")
    mean, cov = prior_for(truth)
    shape = jaxego.LatticeShape(5, 3, 5, spacing=50.0, n_sigma=1.5)
    params = jaxego.MatchParameters.paper(min_common_bearings=8, kappa=0.3,
                                          kappa_rule="likelihood")  # fmt: skip
    res = jitted_scan_match(shape)(cur, prev, mean, cov, sensor, params)
    diff = np.asarray(res.diff).reshape(-1)
    n = np.asarray(res.num_common_bearings).reshape(-1)
    ok = np.asarray(res.candidate_valid).reshape(-1)
    tau = float(chi2_threshold(jnp.asarray(0.99)))
    # E[min(χ²₁, τ)] by numerical integration (independent of the closed form)
    x = np.linspace(1e-12, 60.0, 2_000_001)
    pdf = np.exp(-x / 2) / np.sqrt(2 * np.pi * x)
    ebar = np.trapezoid(np.minimum(x, tau) * pdf, x)
    n_ref = int(np.asarray(cur.valid).sum())
    energy = 0.5 * 0.3 * (diff * n + (n_ref - n) * ebar)
    w = np.where(ok, np.exp(-(energy - energy[ok].min())), 0.0)
    np.testing.assert_allclose(np.asarray(res.response).reshape(-1), w / w.sum(), rtol=2e-4)


# ------------------------------------------------------------------- predicted-view unit cases


def _laser_profile(world, pose, m=180, step=None, bmin=-math.pi):
    step = step or 2 * math.pi / m
    bearings = jnp.asarray(bmin + step * np.arange(m))
    r, hit = sim.raycast(world, jnp.asarray(pose), bearings, max_range=20000.0)
    return jaxego.RangeProfile.from_ranges(
        r, jaxego.LaserSensor(1.0), bearing_min=bmin, bearing_step=step, valid=hit
    )


def test_predicted_view_equals_ray_cast_ground_truth():
    # noise-free laser in the corridor: the view predicted from the true relative pose is the
    # view the robot actually has, except at depth discontinuities (occlusion edges)
    world = sim.corridor()
    laser = jaxego.LaserSensor(1.0)
    p0 = np.array([0.0, 2000.0, math.pi / 2])
    motion = np.array([250.0, 60.0, 0.0])
    prev = _laser_profile(world, p0, m=360)
    cur = _laser_profile(
        world, np.asarray(jaxego.geometry.se2_compose(jnp.asarray(p0), jnp.asarray(motion))), m=360
    )
    view = predicted_view(
        prev, jnp.asarray(motion[:2]), jnp.asarray(motion[2]), sensor=laser,
        max_gap=jnp.asarray(200.0), gap_ratio=0.1,
    )  # fmt: skip
    ok = np.asarray(view.valid & cur.valid)
    err = np.abs(np.asarray(view.values - cur.values))[ok]
    assert ok.sum() > 340
    assert np.mean(err < 1.0) > 0.95  # exact surface interpolation (mm)
    # plain binning (no interpolation) is much worse: that is what the interpolation buys
    raw = predicted_view(
        prev, jnp.asarray(motion[:2]), jnp.asarray(motion[2]), sensor=laser,
        max_gap=jnp.asarray(0.0),
    )  # fmt: skip
    ok_raw = np.asarray(raw.valid & cur.valid)
    err_raw = np.abs(np.asarray(raw.values - cur.values))[ok_raw]
    assert np.mean(err_raw < 1.0) < 0.5
    assert ok_raw.sum() < ok.sum()  # holes are left where nothing is interpolated


def test_occlusion_nearest_obstacle_wins():
    # a pillar in front of a wall; seen from the side the pillar hides part of the wall that
    # the previous scan saw
    pillar = np.array([[900.0, -100.0], [1100.0, -100.0], [1100.0, 100.0], [900.0, 100.0]])
    wall = np.array([[3000.0, -3000.0], [3000.0, 3000.0]])
    world = sim.polygon_world([pillar, wall], closed=[True, False])
    m = 360
    laser = jaxego.LaserSensor(1.0)
    prev = _laser_profile(world, [0.0, 0.0, 0.0], m=m)
    cand = np.array([0.0, 600.0])
    view = predicted_view(
        prev, jnp.asarray(cand), jnp.asarray(0.0), sensor=laser, max_gap=jnp.asarray(150.0),
        gap_ratio=0.05,
    )  # fmt: skip
    truth = _laser_profile(world, [cand[0], cand[1], 0.0], m=m)
    ok = np.asarray(view.valid & truth.valid)
    # predicted bins agree with the truth within 2 % except at the pillar's silhouette and on
    # faces the previous pose could not see (5 of 76 bins here)
    err = np.abs(np.asarray(view.values - truth.values)) / np.asarray(truth.values)
    assert np.mean(err[ok] < 0.02) > 0.9
    # the bins towards the pillar see the pillar (near), not the wall behind it
    pillar_dir = math.degrees(math.atan2(0.0 - cand[1], 1000.0 - cand[0]))
    b = int(round(pillar_dir + 180.0)) % m
    assert float(view.values[b]) < 1500.0
    assert bool(view.valid[b])


def test_hole_filling_only_within_one_obstacle():
    # two wall pieces at different depths with a gap in between: moving towards the near
    # piece opens holes that are filled on each piece, but never across the gap
    near = np.array([[1000.0, -400.0], [1000.0, 0.0]])
    far = np.array([[2500.0, 0.0], [2500.0, 2000.0]])
    world = sim.polygon_world([near, far], closed=False)
    m = 360
    laser = jaxego.LaserSensor(1.0)
    prev = _laser_profile(world, [0.0, 0.0, 0.0], m=m)
    cand = np.array([500.0, 0.0])
    view = predicted_view(
        prev, jnp.asarray(cand), jnp.asarray(0.0), sensor=laser, max_gap=jnp.asarray(100.0),
        gap_ratio=0.05,
    )  # fmt: skip
    truth = _laser_profile(world, [cand[0], cand[1], 0.0], m=m)
    interp = np.asarray(view.interpolated)
    ok = np.asarray(view.valid & truth.valid)
    assert interp.sum() > 10
    err = np.abs(np.asarray(view.values - truth.values))
    assert np.all(err[ok & interp] < 1.0)
    # directions between the two pieces (between atan2(0,500) and atan2(0, 2000)) see the
    # far wall only from above y = 0: no bin predicts a range between the two depths
    vals = np.asarray(view.values)[np.asarray(view.valid)]
    assert not np.any((vals > 700.0) & (vals < 1900.0))
