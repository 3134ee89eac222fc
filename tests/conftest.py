import os
from pathlib import Path

# Runtime checks (`eqx.error_if`, `throw=True`) return NaN instead of raising in the suite: JAX
# never writes a program that carries the raising host callback to its persistent cache, so
# with "raise" each worker and each notebook kernel compiled every such kernel for itself.
# The tests that check a runtime error message take the `raising_errors` fixture below.
os.environ.setdefault("EQX_ON_ERROR", "nan")

import jax  # noqa: E402
import jax.random as jr  # noqa: E402
import pytest  # noqa: E402

# A persistent compilation cache shared by the xdist workers and the notebook kernels the suite
# starts (they inherit the environment): a program compiled once — the same kernel used by tests
# on both workers, or by a test and a notebook — is read back instead of compiled again. The
# suite is compile-bound. Results are unchanged (the cache stores the compiled executable).
_CACHE = str(Path(__file__).resolve().parent.parent / ".jax_test_cache")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _CACHE)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update(
    "jax_persistent_cache_min_compile_time_secs",
    float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
)

jax.config.update("jax_enable_x64", True)
# Rank promotion stays "allow": geometry kernels broadcast point sets `(n, 3)` against one pose
# `(3,)` by design (house style rule 3); dtype promotion is strict.
jax.config.update("jax_numpy_rank_promotion", "allow")
jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture
def getkey():
    """A fresh PRNG key per call, deterministic per test."""
    state = {"key": jr.PRNGKey(5678)}

    def _getkey():
        state["key"], sub = jr.split(state["key"])
        return sub

    return _getkey


@pytest.fixture
def raising_errors(monkeypatch):
    """`eqx.error_if` raises in this test (as it does for users). JAX's in-memory caches are
    cleared before and after, so that no kernel compiled in the suite's NaN mode is reused
    here, and none compiled here leaks into the other tests."""
    import equinox._errors

    jax.clear_caches()
    monkeypatch.setattr(equinox._errors, "EQX_ON_ERROR", "raise")
    yield
    jax.clear_caches()


def pytest_collection_modifyitems(config, items):
    """The notebooks run last: their kernels (separate processes) then read the programs they
    share with the tests (notebook 01's registrations and study, notebook 02's NEES kernels)
    from the persistent cache instead of compiling them again. Under xdist the scheduler hands
    out tests in this order."""
    items.sort(key=lambda item: item.path.name == "test_notebooks.py")
