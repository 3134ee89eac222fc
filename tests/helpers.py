import functools

import equinox as eqx
import jax.numpy as jnp
import numpy as np


def tree_allclose(x, y, *, rtol=1e-5, atol=1e-8):
    return eqx.tree_equal(x, y, typematch=True, rtol=rtol, atol=atol)


def finite_difference_grad(f, x, eps=1e-6):
    """Central finite-difference gradient of a scalar function of a float64 array."""
    x = np.asarray(x, dtype=np.float64)
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[idx] = eps
        g[idx] = (float(f(jnp.asarray(x + e))) - float(f(jnp.asarray(x - e)))) / (2 * eps)
    return g


def count_compiles(fn):
    """Wrap a function so that the number of times it is traced is recorded."""
    counter = {"n": 0}

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        counter["n"] += 1
        return fn(*args, **kwargs)

    return wrapped, counter


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def raises_bad_input(match: str):
    """`pytest.raises` for boundary errors: our `ValueError` (with `match`), or — when the test
    run enables jaxtyping's runtime checks (pyproject addopts) — the equivalent
    `jaxtyping.TypeCheckError` raised first by the annotated signature."""
    import contextlib

    import jaxtyping
    import pytest

    @contextlib.contextmanager
    def ctx():
        with pytest.raises((ValueError, jaxtyping.TypeCheckError)) as info:
            yield info
        if isinstance(info.value, ValueError) and not isinstance(
            info.value, jaxtyping.TypeCheckError
        ):
            import re

            assert re.search(match, str(info.value)), f"{match!r} not in {info.value}"

    return ctx()
