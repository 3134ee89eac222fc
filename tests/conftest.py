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
