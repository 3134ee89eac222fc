"""Small numerical kernels against NumPy: the vectorised arctan2, the index materialiser, the
predicted view's nearest-filled-bin search, the unrolled small matrix products and Horn's
eigen-solver-free rotation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation as ScipyRotation

from jaxego._angles import fast_arctan2
from jaxego._fusion import materialize, materialize_differentiable, small_matmul, sum_outer
from jaxego.registration._closed_form import horn_rotation
from jaxego.scan_matching._predicted_view import _nearest_filled


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_fast_arctan2_matches_numpy_to_an_ulp(dtype):
    rng = np.random.default_rng(0)
    n = 20000
    x = rng.normal(size=n) * 10.0 ** rng.uniform(-4, 4, n)
    y = rng.normal(size=n) * 10.0 ** rng.uniform(-4, 4, n)
    # axes, diagonals, signed zeros, the branch cut at ±π and the reduction centres tan(iπ/16)
    t = np.tan(np.arange(1, 5) * np.pi / 16)
    t_mid = np.tan((2 * np.arange(1, 5) - 1) * np.pi / 32)
    edge_x = np.r_[0.0, 0.0, 1.0, -1.0, -1.0, 1.0, 1.0, -1.0, -1.0, 1.0, 1.0, np.ones(8)]
    edge_y = np.r_[1.0, -1.0, 0.0, 0.0, -0.0, 1.0, -1.0, 1.0, -1.0, 1e-30, -1e-30, t, t_mid]
    x, y = np.r_[x, edge_x, -edge_x].astype(dtype), np.r_[y, edge_y, edge_y].astype(dtype)
    got = np.asarray(jax.jit(fast_arctan2)(jnp.asarray(y), jnp.asarray(x)))
    want = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    assert got.dtype == dtype
    ulp = np.spacing(np.asarray(np.pi, dtype))
    assert np.max(np.abs(got - want)) <= 2 * ulp
    assert float(fast_arctan2(jnp.asarray(0.0, dtype), jnp.asarray(0.0, dtype))) == 0.0
    assert float(fast_arctan2(jnp.asarray(0.0, dtype), jnp.asarray(-1.0, dtype))) == pytest.approx(
        np.pi
    )


def test_materialize_is_the_identity_under_jit_vmap_and_grad():
    idx = jnp.asarray([[2, 0, 1], [1, 1, 0]], jnp.int32)
    mask = idx > 0
    out = jax.jit(jax.vmap(materialize))((idx, mask))
    assert np.array_equal(np.asarray(out[0]), np.asarray(idx))
    assert np.array_equal(np.asarray(out[1]), np.asarray(mask))
    # a bool first leaf too (strict dtype promotion in the tests)
    assert np.array_equal(np.asarray(jax.jit(materialize)(mask)), np.asarray(mask))

    # gathers through materialised indices differentiate like plain ones
    def f(table, i):
        return jnp.sum(table[materialize(i)] ** 2)

    table = jnp.asarray([1.0, 2.0, 3.0])
    g = jax.grad(f)(table, idx[0])
    np.testing.assert_allclose(np.asarray(g), [2.0, 4.0, 6.0])
    with pytest.raises(TypeError, match="integer or bool"):
        materialize(jnp.ones(3))
    # floats only as constants: the same values, no gradient
    x = jnp.asarray([0.5, -1.5, 2.0])
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda v: materialize(v, constant=True))(x)), x)
    assert np.all(np.asarray(jax.grad(lambda v: jnp.sum(materialize(v, constant=True) * v))(x)) == x)
    # the point of it: a fusion boundary survives XLA's simplification (an identity loop, or
    # optimization_barrier, is removed before fusion — this caught that regression)
    hlo = jax.jit(lambda i: table[materialize((i * 3 + 1) % 3)]).lower(idx[0]).compile().as_text()
    assert " while(" in hlo
    empty = jnp.zeros((0,), jnp.int32)  # nothing to probe: still the identity
    assert jax.jit(materialize)(empty).shape == (0,)


def test_materialize_differentiable_keeps_values_and_gradients():
    x = jnp.asarray([0.5, -1.5, 2.0])
    y = jnp.asarray([[1.0, 2.0], [3.0, -4.0]])

    def f(x, y):
        a, b = materialize_differentiable((jnp.sin(x), y**2))
        return jnp.sum(a * x) + jnp.sum(b * y)

    def plain(x, y):
        return jnp.sum(jnp.sin(x) * x) + jnp.sum(y**3)

    np.testing.assert_array_equal(np.asarray(jax.jit(f)(x, y)), np.asarray(plain(x, y)))
    for got, want in zip(jax.jit(jax.grad(f, (0, 1)))(x, y), jax.grad(plain, (0, 1))(x, y)):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-14)
    # batched, and forward mode
    vm = jax.jit(jax.vmap(lambda v: materialize_differentiable(v * 2.0)))(y)
    np.testing.assert_array_equal(np.asarray(vm), 2.0 * np.asarray(y))
    _, t = jax.jvp(lambda v: materialize_differentiable(v**2), (x,), (jnp.ones(3),))
    np.testing.assert_allclose(np.asarray(t), 2.0 * np.asarray(x))
    # the fusion boundary is there
    hlo = jax.jit(lambda v: materialize_differentiable(jnp.exp(v))).lower(x).compile().as_text()
    assert " while(" in hlo


def _nearest_filled_reference(filled, circular, h):
    m = len(filled)
    below, above = np.full(m, -1), np.full(m, m)
    for b in range(m):
        for s in range(h, 0, -1):  # nearer bins overwrite farther ones
            j = (b - s) % m if circular else b - s
            if 0 <= j < m and filled[j]:
                below[b] = j
            j = (b + s) % m if circular else b + s
            if 0 <= j < m and filled[j]:
                above[b] = j
    return below, above


def test_nearest_filled_matches_loop_reference():
    rng = np.random.default_rng(1)
    search = jax.jit(jax.vmap(_nearest_filled, in_axes=(0, None, None)), static_argnums=(1, 2))
    for m in (2, 5, 12, 37):
        filled = rng.uniform(size=(16, m)) < rng.uniform(0.05, 0.9, size=(16, 1))
        for circular in (True, False):
            for h in (0, 1, 3, 8):
                h_ref = min(h, m - 1) if circular else h  # a circle has m - 1 other bins
                below, above = search(jnp.asarray(filled), circular, h)
                payload = rng.integers(0, m, size=(16, m))
                packed = jax.vmap(lambda f, p: _nearest_filled(f, circular, h, payload=p))(
                    jnp.asarray(filled), jnp.asarray(payload)
                )
                rows = zip(filled, payload, np.asarray(below), np.asarray(above), *map(np.asarray, packed))
                for f, pay, lo, hi, lo2, hi2, pay_lo, pay_hi in rows:
                    want_lo, want_hi = _nearest_filled_reference(f, circular, h_ref)
                    assert np.array_equal(lo, want_lo), (m, circular, h, f)
                    assert np.array_equal(hi, want_hi), (m, circular, h, f)
                    # the packed search finds the same bins and carries their payloads
                    assert np.array_equal(lo2, want_lo) and np.array_equal(hi2, want_hi)
                    np.testing.assert_array_equal(pay_lo, np.where(want_lo >= 0, pay[want_lo.clip(0)], 0))
                    np.testing.assert_array_equal(pay_hi, np.where(want_hi < m, pay[want_hi.clip(0, m - 1)], 0))


def test_small_matmul_and_sum_outer_equal_numpy():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(7, 4, 3)), rng.normal(size=(7, 3, 5))
    np.testing.assert_allclose(small_matmul(jnp.asarray(a), jnp.asarray(b)), a @ b, atol=1e-13)
    x, y = rng.normal(size=(20, 3)), rng.normal(size=(20, 6))
    np.testing.assert_allclose(sum_outer(jnp.asarray(x), jnp.asarray(y)), x.T @ y, atol=1e-12)
    # mismatched contraction sizes: jaxtyping's check (tests) or the function's own ValueError
    with pytest.raises((TypeError, ValueError)):
        small_matmul(jnp.asarray(a), jnp.asarray(a))


def _svd_rotation(src_c, dst_c):
    """Float64 Kabsch with the reflection guard: argmax_R Σ d_i^T R s_i."""
    u, _, vt = np.linalg.svd(np.einsum("bni,bnj->bij", src_c, dst_c))
    v = np.swapaxes(vt, -1, -2)
    d = np.sign(np.linalg.det(v @ np.swapaxes(u, -1, -2)))
    signs = np.stack([np.ones_like(d), np.ones_like(d), d], -1)
    return v @ (signs[:, :, None] * np.swapaxes(u, -1, -2))


@pytest.mark.parametrize(
    "num_points, spread, noise",
    [(3, 300.0, 1.0), (3, 300.0, 1e-2), (12, 300.0, 1.0), (50, 1000.0, 1e4), (12, 1e-3, 1e-6)],
    ids=["minimal-sets", "near-exact-minimal-sets", "few-points", "pure-noise", "tiny-scale"],
)
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_horn_rotation_matches_svd_reference(num_points, spread, noise, dtype):
    # the characteristic-quartic solver + Newton polish is as accurate as an SVD / eigh,
    # including near-collinear minimal sets (close top eigenvalues) and pure noise. 4000
    # minimal sets: among them, in float32, those whose rounded quartic root fell nearer the
    # second eigenvalue would give Horn's second eigenvector, 140–170° off without the Ritz
    # step (XLA's legacy CPU emitters round differently: 4000 sets find such cases)
    rng = np.random.default_rng(0)
    batch = 4000 if num_points == 3 else 1000
    src = rng.normal(size=(batch, num_points, 3)) * spread
    truth = ScipyRotation.random(batch, random_state=1).as_matrix()
    dst = np.einsum("bij,bnj->bni", truth, src) + rng.normal(size=src.shape) * noise
    src_c = src - src.mean(1, keepdims=True)
    dst_c = dst - dst.mean(1, keepdims=True)
    got = jax.jit(jax.vmap(horn_rotation))(jnp.asarray(src_c, dtype), jnp.asarray(dst_c, dtype))
    assert got.dtype == dtype
    ref = _svd_rotation(src_c, dst_c)
    delta = np.einsum("bji,bjk->bik", ref, np.asarray(got, np.float64))
    angle_deg = np.degrees(ScipyRotation.from_matrix(delta).magnitude())
    # measured worst cases (both XLA CPU emitters): 1.2e-10° (float64, 4 × 1000 minimal
    # sets), 0.02° (float32, minimal sets; LAPACK's float32 SVD 0.012°), 1.5e-4° (float32,
    # these pure-noise sets; 1.4e-3° over 4 × 1000 of them, SVD 3e-4°), 1.3e-5° otherwise
    bound = {np.float64: 1e-8, np.float32: 0.05 if num_points == 3 else 1e-3}[dtype]
    assert np.all(np.isfinite(angle_deg)) and angle_deg.max() < bound


def test_raising_mode_keeps_its_programs_apart():
    """The suite's runtime-error modes (tests/conftest.py): one jitted kernel gives NaN in
    the suite's mode, raises inside `raising_mode`, and gives NaN again after it — neither
    mode reuses the other's compiled program."""
    import equinox as eqx

    from .conftest import raising_mode

    @jax.jit
    def checked(x):
        return eqx.error_if(x, x < 0, "negative input")

    assert np.isnan(float(checked(jnp.asarray(-1.0))))
    with raising_mode():
        assert float(checked(jnp.asarray(2.0))) == 2.0
        with pytest.raises(Exception, match="negative input"):
            checked(jnp.asarray(-1.0))
    assert np.isnan(float(checked(jnp.asarray(-1.0))))
