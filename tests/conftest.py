import os

# The suite is compile-bound (hundreds of small jit programs, each compiled once): XLA's CPU
# backend at optimisation level 0 compiles ~25 % faster, and the notebooks' kernels inherit it.
# Results agree with the optimised build to rounding (the chunked-run test allows 1e-6 mm).
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
    ).strip()

import jax
import jax.random as jr
import pytest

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
