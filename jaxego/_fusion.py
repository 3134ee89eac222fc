"""Forms that XLA's CPU backend fuses and vectorises well: materialised intermediates,
one-pass sums, small products as broadcast arithmetic."""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


def materialize(tree, *, constant: bool = False):
    """Return a PyTree of *integer or bool* arrays unchanged, computed into memory before
    any of its consumers run (`constant=True`: float arrays too, their gradient stopped).

    XLA's CPU backend fuses elementwise producers into their consumers: into a gather, which
    then evaluates them one gathered element at a time, unvectorised, and into every shifted
    slice that reads them, each recomputing the whole producer. `lax.optimization_barrier`
    and a loop with an identity body are both removed before fusion. What survives is a one-trip `fori_loop`
    whose trip count and body depend on the data: the body adds a zero that XLA cannot fold,
    one cheap pass over the arrays (the predicted view's fractional bins, read through three
    shifted slices, materialise faster this way).

    A loop with a data-dependent trip count cannot be reverse-differentiated, so float
    arrays are refused unless `constant=True`, which stops their gradient first (for
    quantities that carry none, e.g. the fractional bin of a reading). Indices and masks
    carry none either.
    """
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        return tree
    if constant:  # quantities that carry no gradient (e.g. the fractional bin of a reading)
        tree = jax.lax.stop_gradient(tree)
        leaves = jax.tree_util.tree_leaves(tree)
    for x in leaves:
        if not (constant or jnp.issubdtype(x.dtype, jnp.integer) or x.dtype == jnp.bool_):
            raise TypeError(f"materialize takes integer or bool arrays, got {x.dtype}")
    probe = jnp.ravel(leaves[0])[:1]  # the first element (none for an empty array)
    if jnp.issubdtype(probe.dtype, jnp.floating):
        probe = jax.lax.bitcast_convert_type(probe.astype(jnp.float32), jnp.int32)
    first = jnp.sum(probe.astype(jnp.int32))
    # a loop XLA can neither count nor see through: one trip (two if the first element
    # happens to equal the constant; both are right), and a body that adds a zero computed
    # from data — an identity body (or `optimization_barrier`) is removed before fusion
    trips = 1 + (first == 0x5A17C0DE).astype(jnp.int32)
    zero = jnp.minimum(first, 0) - jnp.minimum(first, 0)

    def body(_, t):
        return jax.tree_util.tree_map(lambda x: x | (zero != 0) if x.dtype == jnp.bool_
                                      else x + zero.astype(x.dtype), t)  # fmt: skip

    return jax.lax.fori_loop(0, trips, body, tree)


@jax.custom_jvp
def materialize_differentiable(tree):
    """`materialize` for float arrays that keep their gradient.

    The values pass through the one-trip loop; the tangents pass by it unchanged (the loop
    is an identity), so forward and reverse mode see the identity. Used where one producer
    feeds several consumers that would each recompute it (a view padded three times).
    """
    return materialize(tree, constant=True)


@materialize_differentiable.defjvp
def _materialize_differentiable_jvp(primals, tangents):
    return materialize_differentiable(primals[0]), tangents[0]


@jax.custom_jvp
def fused_sums(terms: list[Float[Array, "n"]]) -> list[Float[Array, ""]]:
    """Sums of several same-shape arrays in **one pass** (one variadic XLA reduction).

    `[jnp.sum(t) for t in terms]` becomes one reduction per term, each re-reading (and
    recomputing) its inputs; here XLA fuses every term's producers into a single loop over
    the elements.
    Differentiable (the tangents are plain sums).
    """
    zeros = [jnp.zeros((), t.dtype) for t in terms]
    add = lambda xs, ys: [x + y for x, y in zip(xs, ys)]
    return jax.lax.reduce(list(terms), zeros, add, tuple(range(terms[0].ndim)))


@fused_sums.defjvp
def _fused_sums_jvp(primals, tangents):
    (terms,), (dterms,) = primals, tangents
    return fused_sums(terms), [jnp.sum(t) for t in dterms]


def sum_outer(x: Float[Array, "n a"], y: Float[Array, "n b"]) -> Float[Array, "a b"]:
    r"""$\sum_i x_i y_i^T$ as a broadcast product and sum (a batched tiny `dot` is slow on CPU)."""
    return jnp.sum(x[:, :, None] * y[:, None, :], axis=0)


def small_matmul(a: Float[Array, "... m k"], b: Float[Array, "... k n"]) -> Float[Array, "... m n"]:
    """`a @ b` for a small static contraction size `k`, as a broadcast product and a sum.

    XLA's CPU backend runs batched tiny `dot`s (3×3 rotations applied to many points, under
    `vmap` and inside optimisation loops) as one small matrix product per batch element; as
    elementwise arithmetic they fuse with their neighbours and vectorise over the batch. A sum
    over the contraction axis compiles faster than `k` unrolled multiply-adds and runs as
    fast.
    """
    k = a.shape[-1]
    if b.shape[-2] != k:
        raise ValueError(f"small_matmul: contraction sizes differ, {a.shape} @ {b.shape}")
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)
