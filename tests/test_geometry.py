import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation as ScipyRotation

from jaxego import geometry as g

from .helpers import random_rotation

SETTINGS = settings(deadline=None, max_examples=25)
floats = st.floats(-3.0, 3.0, allow_nan=False)


def _quat(seed):
    q = np.random.default_rng(seed).normal(size=4)
    return jnp.asarray(q / np.linalg.norm(q))


@SETTINGS
@given(st.integers(0, 10_000))
def test_quaternion_matrix_round_trip_and_scipy(seed):
    q = g.quaternion_normalize(_quat(seed))
    r = g.quaternion_to_matrix(q)
    ref = ScipyRotation.from_quat(np.array(q)[[1, 2, 3, 0]]).as_matrix()  # scipy is xyzw
    np.testing.assert_allclose(r, ref, atol=1e-12)
    np.testing.assert_allclose(g.matrix_to_quaternion(r), q, atol=1e-12)
    assert float(q[0]) >= 0


@SETTINGS
@given(st.integers(0, 10_000), st.integers(0, 10_000))
def test_quaternion_multiply_is_matrix_product(a, b):
    p, q = _quat(a), _quat(b)
    lhs = g.quaternion_to_matrix(g.quaternion_multiply(p, q))
    rhs = g.quaternion_to_matrix(p) @ g.quaternion_to_matrix(q)
    np.testing.assert_allclose(lhs, rhs, atol=1e-12)
    ident = g.quaternion_multiply(p, g.quaternion_conjugate(p))
    np.testing.assert_allclose(ident, [1, 0, 0, 0], atol=1e-12)


@SETTINGS
@given(floats, floats, floats)
def test_so3_exp_log_round_trip(x, y, z):
    w = jnp.array([x, y, z])
    if float(jnp.linalg.norm(w)) >= np.pi - 1e-6:
        w = w / jnp.linalg.norm(w) * 3.0
    r = g.so3_exp(w)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(g.so3_log(r), w, atol=1e-9)
    np.testing.assert_allclose(g.rotation_angle(r), jnp.linalg.norm(w), atol=1e-9)
    np.testing.assert_allclose(r, ScipyRotation.from_rotvec(np.array(w)).as_matrix(), atol=1e-12)


def test_euler_convention_matches_scipy_zyx():
    angles = np.deg2rad([1.0, 1.0, 5.0])
    r = g.from_euler(*angles)
    ref = ScipyRotation.from_euler("ZYX", angles[::-1]).as_matrix()
    np.testing.assert_allclose(r, ref, atol=1e-12)
    np.testing.assert_allclose(g.to_euler(r), angles, atol=1e-12)


def test_se3_against_jaxlie():
    rng = np.random.default_rng(0)
    a = g.se3_from_rotation_translation(
        jnp.asarray(random_rotation(rng)), jnp.asarray(rng.normal(size=3))
    )
    b = g.se3_from_rotation_translation(
        jnp.asarray(random_rotation(rng)), jnp.asarray(rng.normal(size=3))
    )
    with jax.numpy_dtype_promotion("standard"):  # jaxlie's own code mixes int and float
        ja, jb = jaxlie.SE3.from_matrix(a), jaxlie.SE3.from_matrix(b)
        ref_ab, ref_inv = (ja @ jb).as_matrix(), ja.inverse().as_matrix()
    np.testing.assert_allclose(g.se3_compose(a, b), ref_ab, atol=1e-12)
    np.testing.assert_allclose(g.se3_inverse(a), ref_inv, atol=1e-12)
    np.testing.assert_allclose(g.se3_inverse(a) @ a, np.eye(4), atol=1e-12)
    xi = jnp.array([0.1, -0.2, 0.3, 0.4, -0.5, 0.6])
    np.testing.assert_allclose(g.se3_log(g.se3_exp(xi)), xi, atol=1e-12)
    pts = jnp.asarray(rng.normal(size=(5, 3)))
    np.testing.assert_allclose(g.se3_apply(a, pts), (a[:3, :3] @ pts.T).T + a[:3, 3], atol=1e-12)


pose = st.tuples(floats, floats, st.floats(-3.1, 3.1))


@SETTINGS
@given(pose, pose, pose)
def test_se2_group_axioms(a, b, c):
    a, b, c = (jnp.array(p) for p in (a, b, c))
    np.testing.assert_allclose(g.se2_compose(g.se2_inverse(a), a), 0.0, atol=1e-12)
    lhs = g.se2_compose(g.se2_compose(a, b), c)
    rhs = g.se2_compose(a, g.se2_compose(b, c))
    np.testing.assert_allclose(lhs[:2], rhs[:2], atol=1e-9)
    np.testing.assert_allclose(jnp.cos(lhs[2] - rhs[2]), 1.0, atol=1e-12)
    m = g.se2_to_matrix(a) @ g.se2_to_matrix(b)
    ab = g.se2_compose(a, b)
    np.testing.assert_allclose(m, g.se2_to_matrix(ab), atol=1e-9)
    back = g.se2_between(a, ab)
    np.testing.assert_allclose(back[:2], b[:2], atol=1e-9)
    np.testing.assert_allclose(jnp.cos(back[2] - b[2]), 1.0, atol=1e-12)
    np.testing.assert_allclose(g.se2_apply(a, b[:2]), ab[:2], atol=1e-9)


@pytest.mark.parametrize("angle", [0.0, np.pi])
def test_gradients_nan_free_at_identity_and_pi(angle):
    w0 = jnp.array([angle, 0.0, 0.0])
    grad_exp = jax.jit(jax.grad(lambda w: jnp.sum(g.so3_exp(w) * jnp.arange(9.0).reshape(3, 3))))(
        w0
    )
    assert np.all(np.isfinite(grad_exp))
    r0 = g.so3_exp(w0)
    grad_angle = jax.jit(jax.grad(lambda r: g.rotation_angle(r)))(r0)
    assert np.all(np.isfinite(grad_angle))
    grad_q = jax.jit(jax.grad(lambda r: jnp.sum(g.matrix_to_quaternion(r))))(r0)
    assert np.all(np.isfinite(grad_q))
    grad_log = jax.jit(jax.grad(lambda w: jnp.sum(g.so3_log(g.so3_exp(w)))))(w0)
    assert np.all(np.isfinite(grad_log))
    grad_norm = jax.grad(lambda q: jnp.sum(g.quaternion_normalize(q)))(jnp.zeros(4))
    assert np.all(np.isfinite(grad_norm))


def test_exp_jacobians_agree_forward_reverse():
    w = jnp.array([0.3, -0.2, 0.1])
    np.testing.assert_allclose(jax.jacfwd(g.so3_exp)(w), jax.jacrev(g.so3_exp)(w), atol=1e-12)
