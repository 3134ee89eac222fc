"""`scan_matching.surface_information`: the scan's Fisher information against the ray caster's
finite differences, and a corridor's missing direction."""

import math

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np

from jaxego import sim
from jaxego.geometry import se2_compose
from jaxego.scan_matching import MatchParameters, surface_information
from jaxego.sensors import LaserSensor, RangeProfile

from .helpers import raises_bad_input

SIGMA = 5.0  # mm
M, STEP = 360, math.radians(0.5)
BEARING_MIN = -0.5 * (M - 1) * STEP  # a 180° laser


def _scan(world, pose, key=0, sigma=SIGMA):
    jax.config.update("jax_enable_x64", True)
    return sim.simulate_range_profile(jr.PRNGKey(key), world, jnp.asarray(pose, jnp.float64),
                                      LaserSensor(sigma), num_bearings=M,
                                      bearing_min=BEARING_MIN, bearing_step=STEP,
                                      max_range=30000.0)  # fmt: skip


def _reference_information(world, pose, profile):
    """Σ g gᵀ / σ² with g the ray caster's central differences of every valid reading's range
    under a small motion of the scan in its own frame (1 mm, 1 mrad; float64)."""
    pose = jnp.asarray(pose, jnp.float64)
    bearings = jnp.asarray(BEARING_MIN + STEP * np.arange(M))
    cols = []
    for j, h in enumerate((1.0, 1.0, 1e-3)):
        d = np.zeros(3)
        d[j] = h
        plus = np.asarray(sim.raycast(world, se2_compose(pose, jnp.asarray(d)), bearings)[0])
        minus = np.asarray(sim.raycast(world, se2_compose(pose, jnp.asarray(-d)), bearings)[0])
        cols.append((plus - minus) / (2 * h))
    g = np.stack(cols, axis=-1)
    ok = np.asarray(profile.valid) & np.all(np.isfinite(g), axis=-1)
    ok &= np.all(np.abs(g[:, :2]) < 10.0, axis=-1)  # leave out rays within ~6° of a wall
    return np.einsum("b,bi,bj->ij", ok / SIGMA**2, g, g)


def test_information_of_a_room_equals_the_ray_casters_differences():
    """In a rectangular room (with a pillar) every reading lies on a wall: the information
    from fitted normals agrees with the one from the simulator's own finite differences. In
    each principal direction it is never more (at most 5 % over, for a noisy scan: the
    normals' noise is not counted as information) and at least 70 % of it (readings next
    to a corner or an edge have too short a window and are left out)."""
    world = sim.polygon_world([
        np.array([[-4000.0, -3000.0], [4000.0, -3000.0], [4000.0, 3000.0], [-4000.0, 3000.0]]),
        np.array([[1000.0, 500.0], [1600.0, 500.0], [1600.0, 1100.0], [1000.0, 1100.0]]),
    ])  # fmt: skip
    pose = [-1500.0, -800.0, 0.4]
    want = _reference_information(world, pose, _scan(world, pose, sigma=1e-6))
    scale = np.diag(1.0 / np.sqrt(np.diag(want)))
    for key in (0, 1):
        got = np.asarray(surface_information(_scan(world, pose, key), sensor=LaserSensor(SIGMA),
                                             params=MatchParameters()))  # fmt: skip
        # compare in the reference's own principal directions
        lam, vec = np.linalg.eigh(scale @ want @ scale)
        got_lam = np.einsum("ij,ik,kj->j", vec, scale @ got @ scale, vec)
        ratio = got_lam / lam
        assert np.all((ratio > 0.7) & (ratio < 1.05)), ratio


def test_a_corridor_gives_no_information_along_itself():
    """Two long parallel walls: along them the information is below a tenth of a 1 cm
    odometry prior's (the margin by which `LocalMap` asks the scans to beat the odometry),
    across them and in heading it is large; the ray caster's differences agree that nothing
    is known along the corridor."""
    world = sim.polygon_world([np.array([[-1000.0, -30000.0], [-1000.0, 30000.0]]),
                               np.array([[1000.0, -30000.0], [1000.0, 30000.0]])],
                              closed=False)  # fmt: skip
    pose = [0.0, 0.0, math.pi / 2 + 0.05]  # looking along the corridor, slightly turned
    for key in range(3):
        prof = _scan(world, pose, key)
        info = np.asarray(surface_information(prof, sensor=LaserSensor(SIGMA),
                                              params=MatchParameters()))  # fmt: skip
        along = np.array([math.cos(-0.05), math.sin(-0.05), 0.0])  # the corridor, scan frame
        # below a tenth of a 1 cm prior's 1e-2 mm⁻² (INFORMATION_MARGIN), across: 10⁴ times more
        assert along @ info @ along < 1e-3, along @ info @ along
        assert info[1, 1] > 1e4 * (along @ info @ along) and info[2, 2] > 1e6, np.diag(info)
    ref = _reference_information(world, pose, _scan(world, pose, sigma=1e-6))
    assert along @ ref @ along < 1e-9 * np.trace(ref)


def test_information_turns_with_the_motion_and_has_no_gradient():
    """`theta` turns the x-y block like a rotation; the result is finite, symmetric PSD, and
    held fixed for differentiation (a zero gradient, not NaN)."""
    world = sim.polygon_world([
        np.array([[-4000.0, -3000.0], [4000.0, -3000.0], [4000.0, 3000.0], [-4000.0, 3000.0]]),
    ])  # fmt: skip
    prof = _scan(world, [0.0, 0.0, 0.2])
    kw = dict(sensor=LaserSensor(SIGMA), params=MatchParameters())
    f0 = np.asarray(surface_information(prof, **kw))
    f1 = np.asarray(surface_information(prof, theta=0.7, **kw))
    c, s = math.cos(0.7), math.sin(0.7)
    a = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    np.testing.assert_allclose(f1, a @ f0 @ a.T, rtol=1e-9, atol=1e-12 * np.abs(f0).max())
    assert np.all(np.linalg.eigvalsh(f0) >= -1e-9 * np.abs(f0).max())

    def loss(values):
        p = RangeProfile(values, prof.valid, prof.bearing_min, prof.bearing_step)
        return jnp.sum(surface_information(p, **kw))

    grad = jax.grad(loss)(prof.values)
    assert np.all(np.asarray(grad) == 0.0)
    stacked = RangeProfile(jnp.stack([prof.values] * 2), jnp.stack([prof.valid] * 2),
                           prof.bearing_min, prof.bearing_step)  # fmt: skip
    with raises_bad_input(r"one RangeProfile of shape \(num_bearings,\)"):
        surface_information(stacked, **kw)
    for bad in (1, 2.5, True):
        with raises_bad_input("half_window must be an int >= 2"):
            surface_information(prof, half_window=bad, **kw)


def test_the_corridor_test_finds_a_corridor_and_its_axis_and_nothing_in_a_room():
    """`filtering.corridor_axis`: in the two-wall corridor the weaker surface direction is the
    corridor's axis (within 0.1°) and the scan is a corridor against a 10 mm odometry prior;
    in the cluttered study room seen along its loop no scan is one; a larger prior (less
    odometry information than the surfaces' along the axis) is not overruled."""
    from jaxego.experiments import study_room
    from jaxego.filtering import corridor_axis

    kw = dict(sensor=LaserSensor(SIGMA), params=MatchParameters())
    prior = jnp.diag(jnp.asarray([10.0, 10.0, 0.01]) ** 2)
    world = sim.polygon_world([np.array([[-1000.0, -30000.0], [-1000.0, 30000.0]]),
                               np.array([[1000.0, -30000.0], [1000.0, 30000.0]])],
                              closed=False)  # fmt: skip
    for key in range(2):
        axis, corridor = corridor_axis(_scan(world, [0.0, 0.0, math.pi / 2 + 0.05], key),
                                       prior, **kw)  # fmt: skip
        axis = np.asarray(axis)
        assert bool(corridor) and axis[2] == 0.0
        tilt = math.degrees(math.acos(min(1.0, abs(axis[0] * math.cos(-0.05)
                                                   + axis[1] * math.sin(-0.05)))))  # fmt: skip
        assert tilt < 0.1, tilt
    room = study_room()
    for pose in sim.room_loop()[::12]:
        _, corridor = corridor_axis(_scan(room, pose), prior, **kw)
        assert not bool(corridor), pose


def test_fuse_degenerate_takes_the_prior_along_an_unconstrained_direction():
    """With `unconstrained=v` the fused estimate is the prior along v and the match across
    it (a NumPy reference in the whitened frame); the zero vector changes nothing."""
    import jaxego

    jax.config.update("jax_enable_x64", True)
    mean = jnp.asarray([40.0, -3.0, 0.01])
    cov = jnp.diag(jnp.asarray([2.0, 2.0, 1e-3]) ** 2)
    prior_mean = jnp.asarray([55.0, 1.0, 0.0])
    prior_cov = jnp.diag(jnp.asarray([12.0, 12.0, 0.02]) ** 2)
    fuse = jaxego.filtering.fuse_degenerate
    base = fuse(mean, cov, prior_mean, prior_cov)
    none = fuse(mean, cov, prior_mean, prior_cov, unconstrained=jnp.zeros(3))
    for a, b in zip(base, none):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12)
    assert int(base[2]) == 0
    v = np.array([math.cos(0.3), math.sin(0.3), 0.0])
    got, got_cov, n = fuse(mean, cov, prior_mean, prior_cov, unconstrained=jnp.asarray(v))
    assert int(n) == 1
    # reference: in the prior-whitened frame, replace the component along L⁻¹v by the prior's
    L = np.linalg.cholesky(np.asarray(prior_cov))
    u = np.linalg.solve(L, v)
    u /= np.linalg.norm(u)
    y = np.linalg.solve(L, np.asarray(mean - prior_mean))
    want = np.asarray(prior_mean) + L @ (y - u * (u @ y))
    # (the decision's eigenvectors are v's up to the match's whitened variance over 10³)
    np.testing.assert_allclose(np.asarray(got), want, atol=1e-3)
    along = np.linalg.solve(L, np.asarray(got) - np.asarray(prior_mean)) @ u
    assert abs(along) < 1e-4
    # the fused covariance is the prior's along v (whitened variance 1)
    w = np.linalg.solve(L, np.linalg.solve(L, np.asarray(got_cov)).T)
    np.testing.assert_allclose(u @ w @ u, 1.0, rtol=1e-4)
