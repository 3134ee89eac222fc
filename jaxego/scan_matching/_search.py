r"""How the first lattice of a match is searched: every cell (`Exhaustive`), or coarse to fine
(`CoarseToFine`) with the exhaustive answer to a stated tolerance.

Almost every cell of a lattice planned from the prior carries no response mass: the
likelihood of a few hundred bearings is far sharper than the prior. The coarse-to-fine
search (after Olson's multi-resolution correlative matcher) does not evaluate them:

1. **Coarse.** The lattice is cut into blocks of `block` = $(b_u, b_v, b_\theta)$ cells
   (positions along the two lattice axes, whole-bin θ shifts; every sub-bin phase of a
   shift belongs to its block). Each block is evaluated once, at its centre cell, with the
   block's own extent as cell variance (`predicted_view`'s `cell_covariance`: the
   prediction's spread over the block is added to its variance), so that the coarse
   response stands for the whole block and a peak between block centres is not missed.
2. **Fine.** The `max_blocks` blocks with the lowest coarse energy are evaluated at full
   resolution (a fixed budget: static shapes, one compiled program); every other cell is
   left out (its response weight is zero).
3. **Verification.** The region is resolved when (a) no block outside it has a coarse
   energy within $\log(1/\varepsilon)$ of the best block's, and (b) the response on the
   region's border — the evaluated cells next to a cell left out — carries less than
   $\varepsilon$ = `tolerance` of the mass. Otherwise the search falls back
   (`fallback="exhaustive"`: the whole lattice is evaluated, the exhaustive answer;
   `"flag"`: the match is flagged `search_unresolved` and carries the prior).

The response, its moments, best cell and result codes are then computed exactly as for the
exhaustive lattice, over the evaluated cells. With the default tolerance the mean agrees
with the exhaustive lattice's to well within 1 % of its standard deviation and the
covariance to within 2 % (`tests/test_coarse_to_fine.py` measures it on random scenes of
both sensor models).

**Cost.** $N_{blocks}$ coarse cells and predicted views, plus `max_blocks` blocks of
$b_u b_v b_\theta P$ fine cells ($b_u b_v P$ predicted views each), against $n_u n_v n_\theta P$
cells and $n_u n_v P$ views for the exhaustive lattice. The fallback runs only when it is
needed in a plain `jit` (a `lax.cond`); under `vmap` a batched condition evaluates both
branches, so `vmap`ped studies should use `fallback="flag"` and count the flags.

**Gradients.** The choice of blocks is discrete (no gradient flows through it); within the
evaluated region the response and its moments are differentiable exactly as the exhaustive
lattice's, in κ, the χ² level, the clip softness and the sensor's parameters.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._results import RESULTS


class Exhaustive(eqx.Module):
    """Evaluate every cell of the planned lattice (paper A; the reference)."""


class CoarseToFine(eqx.Module):
    r"""Coarse-to-fine search of the first lattice: the exhaustive answer to a tolerance from
    a fraction of the cells.

    The lattice is cut into blocks of `block` cells; each block is evaluated once at its
    centre, with the block's extent as cell variance (so the coarse response stands for the
    whole block); the `max_blocks` blocks of lowest coarse energy are evaluated at full
    resolution, every other cell is left out. The region is accepted when no block outside
    it has a coarse energy within $\log(1/\varepsilon)$ of the best block's and the evaluated
    cells next to a cell left out carry less than $\varepsilon$ of the response; otherwise
    the whole lattice is evaluated (`fallback="exhaustive"`, a `lax.cond`) or the match is
    flagged `search_unresolved` (`fallback="flag"`). Under `vmap` a batched `lax.cond`
    evaluates both branches: use `fallback="flag"` there and count the flags. The choice of
    blocks carries no gradient; within the region the response is differentiable as the
    exhaustive lattice's.

    Attributes:
        block: `(b_u, b_v, b_θ)` fine cells per block along the lattice's major and minor
            axes and whole-bin θ shifts (odd numbers ≥ 1; default `(3, 3, 3)`).
        max_blocks: blocks evaluated at full resolution (the fine budget; default 12).
        tolerance: ε, the response mass allowed on the border of the evaluated region, and
            $\log(1/\varepsilon)$ the coarse energy margin (default $10^{-4}$).
        fallback: `"exhaustive"` (default) evaluates the whole lattice when the region is not
            resolved; `"flag"` flags the match `search_unresolved` instead.
    """

    block: tuple[int, int, int] = eqx.field(static=True, default=(3, 3, 3))
    max_blocks: int = eqx.field(static=True, default=12)
    tolerance: float = eqx.field(static=True, default=1e-4)
    fallback: str = eqx.field(static=True, default="exhaustive")

    def __check_init__(self):
        if (
            not isinstance(self.block, tuple)
            or len(self.block) != 3
            or not all(isinstance(b, int) and b >= 1 and b % 2 == 1 for b in self.block)
        ):
            raise ValueError(f"CoarseToFine.block must be three odd ints >= 1, got {self.block!r}")
        if isinstance(self.max_blocks, bool) or not isinstance(self.max_blocks, int) or (
            self.max_blocks < 1
        ):
            raise ValueError(f"CoarseToFine.max_blocks must be an int >= 1, got {self.max_blocks!r}")
        t = self.tolerance
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not (0 < t < 1):
            raise ValueError(f"CoarseToFine.tolerance must be in (0, 1), got {t!r}")
        if self.fallback not in ("exhaustive", "flag"):
            raise ValueError(
                f"CoarseToFine.fallback must be 'exhaustive' or 'flag', got {self.fallback!r}"
            )


class BlockGrid(eqx.Module):
    """The static block layout of one lattice shape (host side, NumPy)."""

    counts: tuple[int, int, int] = eqx.field(static=True)  # blocks along u, v, shifts
    sizes: tuple[int, int, int] = eqx.field(static=True)  # cells per block along u, v, shifts
    lattice: tuple[int, int, int] = eqx.field(static=True)  # n_u, n_v, n_theta (whole shifts)

    @property
    def num_blocks(self) -> int:
        return math.prod(self.counts)

    def centres(self, axis: int) -> np.ndarray:
        """The fine index of each block's centre cell along `axis` (clipped into the lattice)."""
        b, n = self.sizes[axis], self.lattice[axis]
        return np.minimum(np.arange(self.counts[axis]) * b + b // 2, n - 1)


def block_grid(n_u: int, n_v: int, n_theta: int, block: tuple[int, int, int]) -> BlockGrid:
    """Blocks of at most `block` cells tiling an `(n_u, n_v, n_theta)` lattice."""
    sizes = tuple(min(b, n) for b, n in zip(block, (n_u, n_v, n_theta)))
    counts = tuple(-(-n // b) for b, n in zip(sizes, (n_u, n_v, n_theta)))
    return BlockGrid(counts, sizes, (n_u, n_v, n_theta))


def select_blocks(
    scores: Float[Array, "bu bv bs"], max_blocks: int, tolerance: float
) -> tuple[Int[Array, " k"], Bool[Array, ""]]:
    """The `max_blocks` blocks of lowest coarse energy (flat indices), and whether every block
    within $\\log(1/\\varepsilon)$ of the best one is among them."""
    flat = jax.lax.stop_gradient(scores.reshape(-1))
    k = min(max_blocks, flat.shape[0])
    neg, index = jax.lax.top_k(-flat, k)
    best = -neg[0]
    margin = math.log(1.0 / tolerance)
    within = jnp.sum(flat <= best + margin)
    return index, within <= k


def region_border(evaluated: Bool[Array, "n_u n_v n_t"]) -> Bool[Array, "n_u n_v n_t"]:
    """Evaluated cells with a face neighbour inside the lattice that was not evaluated."""
    out = jnp.zeros(evaluated.shape, bool)
    for axis in range(3):
        if evaluated.shape[axis] == 1:
            continue
        ahead = jnp.concatenate(
            [jax.lax.slice_in_dim(evaluated, 1, None, axis=axis),
             jnp.ones_like(jax.lax.slice_in_dim(evaluated, 0, 1, axis=axis))], axis=axis
        )  # fmt: skip
        behind = jnp.concatenate(
            [jnp.ones_like(jax.lax.slice_in_dim(evaluated, 0, 1, axis=axis)),
             jax.lax.slice_in_dim(evaluated, 0, -1, axis=axis)], axis=axis
        )  # fmt: skip
        out = out | ~ahead | ~behind
    return evaluated & out


def unresolved_code(resolved: Bool[Array, ""]) -> RESULTS:
    """`search_unresolved` where the region was not resolved."""
    return RESULTS.where(resolved, RESULTS.successful, RESULTS.search_unresolved)
