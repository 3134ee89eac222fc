import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxego

from .helpers import raises_bad_input

CAM = jaxego.sensors.bumblebee()


def test_bumblebee_preset_matches_paper():
    # 45° horizontal view on 320 px → f = 160 / tan(22.5°)
    np.testing.assert_allclose(CAM.focal_px, 160 / np.tan(np.deg2rad(22.5)), rtol=1e-12)
    assert float(CAM.baseline) == 120.0
    assert (CAM.width, CAM.height) == (320, 240)


def test_project_triangulate_round_trip():
    pts = jnp.array([[100.0, -50.0, 1000.0], [-300.0, 200.0, 4000.0], [0.0, 0.0, 600.0]])
    px = CAM.project(pts)
    # disparity f b / Z
    np.testing.assert_allclose(px[:, 0] - px[:, 2], CAM.focal_px * 120.0 / pts[:, 2], rtol=1e-12)
    back, _ = CAM.triangulate(px, 0.1)
    np.testing.assert_allclose(back, pts, rtol=1e-12)


def test_triangulation_covariance_matches_monte_carlo():
    """First-order covariance vs sampled covariance at a near point (nonlinearity small)."""
    pt = jnp.array([[150.0, -80.0, 900.0]])
    px = CAM.project(pt)
    var = 0.5
    _, cov = CAM.triangulate(px, var)
    rng = np.random.default_rng(0)
    noisy = np.asarray(px) + np.sqrt(var) * rng.normal(size=(20000, 3))
    samples, _ = CAM.triangulate(jnp.asarray(noisy), var)
    emp = np.cov(np.asarray(samples).T)
    # relative agreement 5 %: sampling error of 20000 draws ≈ 1 %, second-order bias ≈ 1 %
    np.testing.assert_allclose(np.diag(cov[0]), np.diag(emp), rtol=0.05)


def test_covariance_against_hand_derivation():
    """Independent closed form: Z = fb/d, ∂Z/∂d = -Z/d etc."""
    u_l, v, u_r = 200.0, 100.0, 150.0
    f, b, cx, cy = [float(x) for x in (CAM.focal_px, CAM.baseline, CAM.cx, CAM.cy)]
    d = u_l - u_r
    z = f * b / d
    jac = np.array(
        [
            [z / f - (u_l - cx) * z / (f * d), 0.0, (u_l - cx) * z / (f * d)],
            [-(v - cy) * z / (f * d), z / f, (v - cy) * z / (f * d)],
            [-z / d, 0.0, z / d],
        ]
    )
    var = np.array([0.1, 0.2, 0.3])
    _, cov = CAM.triangulate(jnp.array([[u_l, v, u_r]]), jnp.asarray(var))
    np.testing.assert_allclose(cov[0], jac @ np.diag(var) @ jac.T, rtol=1e-10)


def test_invalid_disparity_is_finite_and_flagged():
    px = jnp.array([[100.0, 50.0, 120.0], [100.0, 50.0, 100.0]])
    pts, cov = CAM.triangulate(px, 0.1)
    assert np.all(np.isfinite(pts)) and np.all(np.isfinite(cov))
    assert not np.any(CAM.valid_disparity(px))
    assert float(cov[0, 0, 0]) >= 1e12


def test_in_view_and_bad_shapes():
    pts = jnp.array([[0.0, 0.0, 1000.0], [0.0, 0.0, -1000.0], [5000.0, 0.0, 1000.0]])
    np.testing.assert_array_equal(CAM.in_view(pts, 600.0, 6000.0), [True, False, False])
    with raises_bad_input(r"shape \(\.\.\., 3\)"):
        CAM.project(jnp.zeros((4, 2)))
    with raises_bad_input("floating"):
        CAM.triangulate(jnp.zeros((4, 3), dtype=jnp.int32))
    with pytest.raises(ValueError, match="positive"):
        jaxego.StereoCamera(-1.0, 120.0, 0.0, 0.0)


def test_triangulate_grad_is_finite():
    g = jax.grad(lambda p: jnp.sum(CAM.triangulate(p, 0.1)[1]))(jnp.array([[200.0, 100.0, 150.0]]))
    assert np.all(np.isfinite(g))
