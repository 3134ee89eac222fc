import contextlib
import os
from pathlib import Path

# Runtime checks (`eqx.error_if`, `throw=True`) return NaN instead of raising in the suite: JAX
# never writes a program that carries the raising host callback to its persistent cache, so
# with "raise" each worker and each notebook kernel compiled every such kernel for itself.
# The tests that check a runtime error message take the `raising_errors` fixture below.
os.environ.setdefault("EQX_ON_ERROR", "nan")


def _legacy_cpu_emitters() -> str:
    """`XLA_FLAGS` for XLA's legacy CPU fusion emitters where this jaxlib accepts the flag
    (probed in a subprocess: XLA aborts on an unknown flag), else ''.

    The suite is compile-bound, and these emitters compile its programs about a quarter
    faster (all tests pass with both); the compiled kernels run alike. Set `XLA_FLAGS`
    yourself (`XLA_FLAGS= pytest` for XLA's defaults) and the suite keeps yours."""
    import subprocess
    import sys

    flag = "--xla_cpu_use_fusion_emitters=false"
    probe = [sys.executable, "-c", "import jax; jax.numpy.zeros(1).block_until_ready()"]
    env = {**os.environ, "XLA_FLAGS": flag, "JAX_PLATFORMS": "cpu"}
    ok = subprocess.run(probe, env=env, capture_output=True).returncode == 0
    return flag if ok else ""


if "XLA_FLAGS" not in os.environ:  # before JAX starts its CPU backend (workers inherit it)
    os.environ["XLA_FLAGS"] = _legacy_cpu_emitters()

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


@contextlib.contextmanager
def raising_mode():
    """`eqx.error_if` raises inside (as it does for users). Equinox reads the mode when it
    traces, so JAX's in-memory caches are cleared on entry and exit: no kernel compiled in the
    suite's NaN mode is reused inside, and none compiled inside leaks out (the persistent cache
    holds neither: the raising kernels carry a host callback, which JAX does not cache). Keying
    the caches by the mode instead (`jax.make_user_context`) and not clearing is slower."""
    import equinox._errors

    before = equinox._errors.EQX_ON_ERROR
    jax.clear_caches()
    equinox._errors.EQX_ON_ERROR = "raise"
    try:
        yield
    finally:
        equinox._errors.EQX_ON_ERROR = before
        jax.clear_caches()


@pytest.fixture
def raising_errors():
    """`eqx.error_if` raises in this test (`raising_mode`)."""
    with raising_mode():
        yield


def pytest_collection_modifyitems(config, items):
    """The notebooks run last: their kernels (separate processes) then read the programs they
    share with the tests (notebook 01's registrations and study, notebook 02's NEES kernels)
    from the persistent cache instead of compiling them again. Under xdist the scheduler hands
    out tests in this order."""
    items.sort(key=lambda item: item.path.name == "test_notebooks.py")
