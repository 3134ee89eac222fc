import os
from pathlib import Path

import jax
import jax.random as jr
import pytest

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
