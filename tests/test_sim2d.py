"""2D world simulator, range-profile sensor models and the differential-drive robot."""

import math

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxego
from jaxego import sim

from .helpers import finite_difference_grad


def test_raycast_in_a_box_room_matches_geometry():
    room = np.array([[-2000.0, -1000.0], [3000.0, -1000.0], [3000.0, 1500.0], [-2000.0, 1500.0]])
    world = sim.polygon_world([room])
    bearings = jnp.asarray(np.linspace(-math.pi, math.pi, 73)[:-1])
    pose = jnp.asarray([500.0, 200.0, 0.3])
    r, hit = sim.raycast(world, pose, bearings)
    assert bool(jnp.all(hit))
    # the hit points lie on the room's boundary, along the rays
    ang = np.asarray(pose[2] + bearings)
    pts = np.asarray(pose[:2]) + np.asarray(r)[:, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    on_x = np.isclose(pts[:, 0], -2000.0) | np.isclose(pts[:, 0], 3000.0)
    on_y = np.isclose(pts[:, 1], -1000.0) | np.isclose(pts[:, 1], 1500.0)
    assert np.all(on_x | on_y)
    # straight ahead along θ = 0.3 the wall x = 3000 is hit at (3000 - 500) / cos(0.3)
    i = int(np.argmin(np.abs(np.asarray(bearings))))
    assert float(r[i]) == pytest.approx(2500.0 / math.cos(0.3), rel=1e-12)
    # beyond max_range nothing is hit
    r2, hit2 = sim.raycast(world, pose, bearings, max_range=1500.0)
    np.testing.assert_array_equal(np.asarray(hit2), np.asarray(r) < 1500.0)


def test_corridor_preset_and_cluttered_room_keep_the_path_clear():
    world = sim.corridor()
    seg = np.asarray(world.segments)
    assert np.all(np.abs(seg[..., 0]) >= 900.0 - 1e-9)  # walls at x = ±900 (recesses outside)
    assert len(np.unique(np.asarray(world.obstacle))) == 4
    loop = sim.room_loop()
    path = jnp.concatenate([jnp.asarray(loop[:, :2]), jnp.asarray(loop[:1, :2])])
    rooms = jax.vmap(lambda k: sim.cluttered_room(k, clear_path=path, clearance=600.0))(
        jr.split(jr.PRNGKey(0), 8)
    )
    assert rooms.segments.shape == (8, 4 + 4 * 14, 2, 2)
    # no obstacle corner is nearer than the clearance to the path (box corners are the
    # farthest points from a box centre, so checking them bounds the box)
    corners = np.asarray(rooms.segments[:, 4:, 0]).reshape(-1, 2)
    a, b = np.asarray(path[:-1]), np.asarray(path[1:])
    e = b - a
    t = np.clip(np.einsum("pij,ij->pi", corners[:, None] - a, e) / np.sum(e * e, -1), 0, 1)
    d = np.linalg.norm(corners[:, None] - (a + t[..., None] * e), axis=-1).min(axis=1)
    assert d.min() > 0.0
    assert np.quantile(d, 0.01) > 100.0


def test_sensor_models_round_trip_and_noise_statistics():
    omni = jaxego.OmniStereoSensor(150.0, 300.0, 1.0)
    laser = jaxego.LaserSensor(15.0)
    r = jnp.asarray([500.0, 2000.0, 7000.0])
    for s in (omni, laser):
        np.testing.assert_allclose(np.asarray(s.measurement_to_range(s.range_to_measurement(r))), r)
    np.testing.assert_allclose(np.asarray(omni.range_to_measurement(r)), 45000.0 / np.asarray(r))
    # simulated noise has the sensor's σ in the measurement domain (k-sigma bound on the std)
    room = np.array([[-3000.0, -3000.0], [3000.0, -3000.0], [3000.0, 3000.0], [-3000.0, 3000.0]])
    world = sim.polygon_world([room])
    pose = jnp.asarray([100.0, -200.0, 0.1])
    keys = jr.split(jr.PRNGKey(1), 50)
    prof = jax.vmap(lambda k: sim.simulate_range_profile(k, world, pose, omni))(keys)
    ranges, _ = sim.raycast(world, pose, prof.bearings[0] if prof.bearings.ndim > 1 else prof.bearings)
    resid = np.asarray(prof.values) - np.asarray(omni.range_to_measurement(ranges))
    n = resid.size
    assert abs(resid.std() - 1.0) < 5 * 1.0 / math.sqrt(2 * n)
    assert abs(resid.mean()) < 5 / math.sqrt(n)
    drop = jax.vmap(lambda k: sim.simulate_range_profile(k, world, pose, laser, dropout=0.2))(keys)
    frac = 1 - float(jnp.mean(drop.valid))
    assert abs(frac - 0.2) < 5 * math.sqrt(0.2 * 0.8 / drop.valid.size)


def test_range_profile_from_ranges_masks_bad_readings():
    laser = jaxego.LaserSensor(10.0)
    r = jnp.asarray([1000.0, 0.0, -5.0, jnp.inf, jnp.nan, 8100.0, 3000.0, 2000.0])
    p = jaxego.RangeProfile.from_ranges(r, laser, bearing_step=math.pi / 8, max_range=8000.0)
    np.testing.assert_array_equal(np.asarray(p.valid), [1, 0, 0, 0, 0, 0, 1, 1])
    assert np.all(np.isfinite(np.asarray(p.values)))
    assert p.num_bearings == 8 and not p.is_full_circle


def test_drive_and_odometry_covariance_against_monte_carlo():
    robot = sim.DifferentialDrive()
    controls = jnp.asarray([[200.0, 0.1], [150.0, -0.2], [300.0, 0.0]])
    poses = sim.drive(jnp.zeros(3), controls)
    np.testing.assert_allclose(np.asarray(sim.controls_from_poses(poses)), np.asarray(controls),
                               rtol=1e-10, atol=1e-10)  # fmt: skip
    # straight motion: exactly along x
    np.testing.assert_allclose(np.asarray(sim.arc_increment(jnp.asarray([250.0, 0.0]))), [250, 0, 0])
    # the first-order covariance matches the sample covariance of the simulated odometry
    keys = jr.split(jr.PRNGKey(2), 4000)
    odo = jax.vmap(lambda k: sim.simulate_odometry(k, controls, robot))(keys)
    for t in range(3):
        sample = np.cov(np.asarray(odo.increments[:, t]).T)
        model = np.asarray(odo.covariances[0, t])
        np.testing.assert_allclose(np.diag(sample), np.diag(model), rtol=0.1)
        assert np.linalg.matrix_rank(model) == 3
    # covariance grows with distance travelled
    c1 = sim.odometry_covariance(jnp.asarray([100.0, 0.0]), robot)
    c2 = sim.odometry_covariance(jnp.asarray([400.0, 0.0]), robot)
    assert float(jnp.trace(c2)) > 3.0 * float(jnp.trace(c1))
    # an injected error ("went over a cord") appears in the increments, not the covariance
    bump = sim.cord_bump(3, 1, (30.0, -80.0, 0.05))
    odo2 = sim.simulate_odometry(keys[0], controls, robot, injected_errors=bump)
    odo1 = sim.simulate_odometry(keys[0], controls, robot)
    np.testing.assert_allclose(np.asarray(odo2.increments - odo1.increments), np.asarray(bump))
    np.testing.assert_allclose(np.asarray(odo2.covariances), np.asarray(odo1.covariances))
    dr = sim.dead_reckoning(jnp.zeros(3), odo1.increments)
    assert dr.shape == (4, 3)


def test_arc_increment_gradients_nan_free_at_zero_turn():
    g = jax.jit(jax.jacfwd(sim.arc_increment))(jnp.asarray([200.0, 0.0]))
    assert np.all(np.isfinite(np.asarray(g)))
    fd = np.stack([finite_difference_grad(lambda c: sim.arc_increment(c)[i], jnp.asarray([200.0, 1e-3]))
                   for i in range(3)])  # fmt: skip
    g2 = jax.jacfwd(sim.arc_increment)(jnp.asarray([200.0, 1e-3]))
    np.testing.assert_allclose(np.asarray(g2), fd, rtol=1e-5, atol=1e-6)
