"""Symmetric 3×3 matrices by their lower entries, one `(n,)` array per entry: the
per-component layout XLA's CPU backend vectorises over `n` (rotation, Cholesky factor,
whitening)."""

import jax.numpy as jnp
from jaxtyping import Array, Float

#: lower-triangle index pairs `(i, j)`, $i \ge j$, of a symmetric 3×3 matrix
LOWER = ((0, 0), (1, 0), (1, 1), (2, 0), (2, 1), (2, 2))


def lower_entries(c: Float[Array, "n 3 3"]) -> dict:
    r"""Entries `(i, j)`, $i \ge j$, of the symmetrised matrices $\frac12(C_k + C_k^T)$, each
    an `(n,)` array: the per-component layout of `rotate_lower`, `cholesky_lower` & co."""
    return {(i, j): 0.5 * (c[:, i, j] + c[:, j, i]) for (i, j) in LOWER}


def rotate_lower(rotation: Float[Array, "3 3"], c: dict) -> dict:
    r"""Lower entries of $R C_k R^T$ from the lower entries of symmetric $C_k$ (`(n,)` arrays)."""
    r = [[rotation[i, j] for j in range(3)] for i in range(3)]
    cs = lambda i, j: c[max(i, j), min(i, j)]  # noqa: E731
    rc = [[sum(r[i][k] * cs(k, j) for k in range(3)) for j in range(3)] for i in range(3)]
    return {(i, j): sum(rc[i][k] * r[j][k] for k in range(3)) for (i, j) in LOWER}


def rotated_lower(rotation: Float[Array, "3 3"], c: Float[Array, "n 3 3"]) -> dict:
    r"""Entries `(i, j)`, $i \ge j$, of $R C_k R^T$ (with $C_k$ symmetrised), each an `(n,)` array.

    Per component over the points, not on `(n, 3, 3)` blocks: XLA's CPU backend vectorises
    this form over `n` but not the blockwise one (RANSAC's MSAC scoring and the joint
    registration's whitening use it).
    """
    return rotate_lower(rotation, lower_entries(c))


def symmetric_from_lower(values, size: int, base=None) -> Float[Array, "size size"]:
    """A `(size, size)` symmetric matrix from its lower-triangle `values` in row order
    (`(0, 0), (1, 0), (1, 1), (2, 0), …`), added to `base` when given."""
    pairs = [(i, j) for i in range(size) for j in range(i + 1)]
    if len(values) != len(pairs):
        raise ValueError(f"{size}×{size} needs {len(pairs)} lower entries, got {len(values)}")
    rows, cols = zip(*pairs)
    v = jnp.stack(values)
    out = jnp.zeros((size, size), v.dtype) if base is None else base
    out = out.at[rows, cols].add(v)
    off = [k for k, (i, j) in enumerate(pairs) if i != j]
    return out.at[[cols[k] for k in off], [rows[k] for k in off]].add(v[jnp.asarray(off)])


def whiten_lower(s: dict, v: Float[Array, "n 3"]) -> Float[Array, "n 3"]:
    r"""$L_k^{-1} v_k$ with $S_k = L_k L_k^T$, $S_k$ given by its lower entries `s[i, j]` as
    `(n,)` arrays (`rotated_lower`); the closed-form Cholesky factor, per component. A
    non-SPD $S_k$ gives NaN (like `cholesky3`)."""
    w = forward_substitute_lower(cholesky_lower(s), (v[:, 0], v[:, 1], v[:, 2]))
    return jnp.stack(w, axis=-1)


def cholesky_lower(s: dict) -> dict:
    r"""Closed-form lower Cholesky factor of SPD 3×3 matrices given by their lower entries
    `s[i, j]`, $i \ge j$ (arrays of any one shape); the same layout out. NaN if not SPD."""
    l00 = jnp.sqrt(s[0, 0])
    l10, l20 = s[1, 0] / l00, s[2, 0] / l00
    l11 = jnp.sqrt(s[1, 1] - l10 * l10)
    l21 = (s[2, 1] - l20 * l10) / l11
    l22 = jnp.sqrt(s[2, 2] - l20 * l20 - l21 * l21)
    return {(0, 0): l00, (1, 0): l10, (1, 1): l11, (2, 0): l20, (2, 1): l21, (2, 2): l22}


def forward_substitute_lower(l: dict, v: "tuple | list") -> tuple:
    """$L^{-1} v$ for a factor from `cholesky_lower` and a vector of three component arrays."""
    w0 = v[0] / l[0, 0]
    w1 = (v[1] - l[1, 0] * w0) / l[1, 1]
    w2 = (v[2] - l[2, 0] * w0 - l[2, 1] * w1) / l[2, 2]
    return w0, w1, w2
