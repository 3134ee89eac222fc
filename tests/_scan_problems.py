"""Shared small range-profile problems (cached so kernels compile once per configuration)."""

import functools
import math

import jax
import jax.numpy as jnp
import jax.random as jr

import jaxego
from jaxego import sim

#: small full-circle omnistereo grid (5° bins) and a 180° laser field of view (3° bins)
OMNI_M = 72
LASER_M = 60
LASER_STEP = math.pi / LASER_M
LASER_MIN = -math.pi / 2


def omni_sensor():
    return jaxego.OmniStereoSensor(150.0, 300.0, 1.0)


def laser_sensor():
    return jaxego.LaserSensor(20.0)


@functools.cache
def room_world(seed: int = 3):
    jax.config.update("jax_enable_x64", True)
    loop = sim.room_loop()
    path = jnp.concatenate([jnp.asarray(loop[:, :2]), jnp.asarray(loop[:1, :2])])
    return sim.cluttered_room(jr.PRNGKey(seed), clear_path=path)


def sensor_settings(kind: str):
    """`(sensor, simulate_range_profile keywords)` of the suite's `"omni"` or `"laser"` scans."""
    if kind == "omni":
        return omni_sensor(), dict(num_bearings=OMNI_M, dropout=0.05, outlier_fraction=0.03)
    return laser_sensor(), dict(num_bearings=LASER_M, bearing_min=LASER_MIN,
                                bearing_step=LASER_STEP, dropout=0.05)  # fmt: skip


@functools.cache
def scan_pair(kind: str = "omni", seed: int = 0, motion=(180.0, 40.0, 0.06)):
    """A simulated pair `(current, previous, truth, sensor)` in the cluttered room."""
    jax.config.update("jax_enable_x64", True)
    world = room_world()
    k1, k2 = jr.split(jr.PRNGKey(seed))
    start = jnp.asarray([-2000.0, -1500.0, 0.3])
    truth = jnp.asarray(motion)
    sensor, kw = sensor_settings(kind)
    prev = sim.simulate_range_profile(k1, world, start, sensor, **kw)
    cur = sim.simulate_range_profile(
        k2, world, jaxego.geometry.se2_compose(start, truth), sensor, **kw
    )
    return cur, prev, truth, sensor


def prior_for(truth, scale=1.0):
    cov = jnp.diag(jnp.asarray([70.0, 50.0, 0.06]) ** 2) * scale**2
    mean = truth + jnp.asarray([40.0, -30.0, 0.03])
    return mean, cov


@functools.cache
def jitted_scan_match(shape: jaxego.LatticeShape):
    """One compiled `scan_match` per lattice shape (static params retrace by themselves)."""

    def f(cur, prev, mean, cov, sensor, params):
        return jaxego.scan_match(
            cur, prev, mean, cov, sensor=sensor, lattice_shape=shape, params=params, throw=False
        )

    return jax.jit(f)
