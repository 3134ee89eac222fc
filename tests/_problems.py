"""Shared small simulated registration problems (cached so kernels compile once)."""

import functools

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np

import jaxego
from jaxego.experiments import paper_b_motion
from jaxego.sim import simulate_stereo_pair

CAMERA = jaxego.sensors.bumblebee()


@functools.cache
def stereo_pair(
    seed: int = 0, num_points: int = 20, pixel_variance: float = 0.1, max_points: int = 24
):
    jax.config.update("jax_enable_x64", True)
    rotation, translation = paper_b_motion()
    return simulate_stereo_pair(
        jr.PRNGKey(seed),
        CAMERA,
        rotation,
        translation,
        num_points,
        pixel_variance,
        max_points=max_points,
    )


@functools.cache
def jitted_register(objective: str, solver: str):
    """One compiled `register` per (objective, solver), shared by all tests."""
    return jax.jit(
        lambda src, dst, sc, dc, mask: jaxego.register(
            src, dst, sc, dc, objective=objective, solver=solver, mask=mask, throw=False
        )
    )


@functools.cache
def jitted_register_pixels():
    return jax.jit(
        lambda ps, pd, var, mask: jaxego.register_pixels(
            ps, pd, var, camera=CAMERA, mask=mask, throw=False
        )
    )


def rigid_problem(rng: np.random.Generator, n: int, noise: float = 0.0):
    from .helpers import random_rotation

    r = random_rotation(rng)
    t = rng.normal(size=3) * 100
    src = rng.normal(size=(n, 3)) * 500 + np.array([0, 0, 2000.0])
    dst = src @ r.T + t + noise * rng.normal(size=(n, 3))
    return jnp.asarray(src), jnp.asarray(dst), r, t
