"""Small numerical kernels against NumPy: the vectorised arctan2, the index materialiser and
the predicted view's nearest-filled-bin search."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxego._numerics import fast_arctan2, materialize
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
                for f, lo, hi in zip(filled, np.asarray(below), np.asarray(above)):
                    want_lo, want_hi = _nearest_filled_reference(f, circular, h_ref)
                    assert np.array_equal(lo, want_lo), (m, circular, h, f)
                    assert np.array_equal(hi, want_hi), (m, circular, h, f)
