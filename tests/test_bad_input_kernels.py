"""Kernels refuse values they cannot work with: a named error, never a NaN or a silent zero."""

import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxego
from jaxego import trajectory
from jaxego.registration._crlb import CRLB_ERRORS

pytestmark = pytest.mark.usefixtures("raising_errors")

POINTS = jnp.asarray(np.random.default_rng(0).normal(size=(10, 3)) * 1000.0)
COV = jnp.broadcast_to(jnp.eye(3), (10, 3, 3))


def test_registration_crlb_exists_or_says_why_not():
    good = np.asarray(jaxego.registration_crlb(POINTS, COV, COV, jnp.eye(3)))
    assert np.all(np.isfinite(good)) and np.all(np.linalg.eigvalsh(good) > 0)
    # float32 inputs of the same problem: the same bound (the test is scale-free)
    f32 = jaxego.registration_crlb(*(jnp.asarray(a, jnp.float32) for a in (POINTS, COV, COV)),
                                   jnp.eye(3, dtype=jnp.float32))  # fmt: skip
    np.testing.assert_allclose(np.diag(np.asarray(f32)), np.diag(good), rtol=1e-3)
    line = jnp.stack([jnp.arange(10.0)] * 3, axis=1)
    cases = [
        ((POINTS, COV, COV, jnp.eye(3), jnp.zeros(10, bool)), CRLB_ERRORS[0]),
        ((POINTS[:2], COV[:2], COV[:2], jnp.eye(3)), CRLB_ERRORS[0]),
        ((POINTS, COV * jnp.nan, COV, jnp.eye(3)), CRLB_ERRORS[1]),
        ((POINTS, COV * 0.0, COV, jnp.eye(3)), CRLB_ERRORS[2]),
        ((POINTS, COV.at[0, 0, 0].set(-1.0), COV, jnp.eye(3)), CRLB_ERRORS[2]),
        ((POINTS, COV, COV, jnp.zeros((3, 3))), CRLB_ERRORS[3]),
        ((line, COV, COV, jnp.eye(3)), CRLB_ERRORS[4]),
    ]
    for args, message in cases:
        with pytest.raises(Exception, match=re.escape(message)):
            jaxego.registration_crlb(*args)


def test_register_refuses_bad_solver_settings():
    for kw, message in [(dict(max_steps=-1), "max_steps must be a positive int"),
                        (dict(max_steps=0), "max_steps must be a positive int"),
                        (dict(rtol=-1.0), "rtol must be a finite non-negative"),
                        (dict(atol=float("nan")), "atol must be a finite non-negative")]:  # fmt: skip
        with pytest.raises(ValueError, match=message):
            jaxego.register(POINTS, POINTS, **kw)


def test_triangulate_refuses_a_negative_or_nan_variance():
    cam = jaxego.sensors.bumblebee()
    px = jnp.asarray([[100.0, 120.0, 90.0]])
    _, cov = cam.triangulate(px, 0.5)
    assert np.all(np.linalg.eigvalsh(np.asarray(cov[0])) > 0)
    for bad in (-1.0, float("nan")):
        with pytest.raises(Exception, match="pixel_variance must be finite and non-negative"):
            cam.triangulate(px, bad)


def test_error_statistics_refuses_a_nan_inside_the_mask():
    s = trajectory.error_statistics(jnp.asarray([1.0, 3.0, jnp.nan]), jnp.asarray([1, 1, 0], bool))
    np.testing.assert_allclose(float(s.rmse), np.sqrt(5.0))
    np.testing.assert_allclose(float(s.std), 1.0)
    with pytest.raises(Exception, match="not finite"):
        trajectory.error_statistics(jnp.asarray([1.0, jnp.nan]))


def test_register_pixels_refuses_a_camera_of_another_dtype():
    cam = jaxego.sensors.bumblebee()
    cam32 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32) if eqx.is_inexact_array(x) else x, cam)
    px = jnp.asarray([[100.0, 120.0, 90.0]] * 5) + jnp.arange(5.0)[:, None]
    with pytest.raises(ValueError, match="the camera is float32 but the pixels are float64"):
        jaxego.register_pixels(px, px, 0.5, camera=cam32)
