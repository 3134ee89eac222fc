"""Small numerical helpers: epsilons, NaN-free guards, SPD solves, matrix square roots."""

import functools
import math

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float


def get_epsilon(dtype) -> float:
    """Machine epsilon of a floating dtype (float32 -> 1.2e-7, float64 -> 2.2e-16)."""
    return float(jnp.finfo(dtype).eps)


def symmetrize(a: Float[Array, "... n n"]) -> Float[Array, "... n n"]:
    """Return $(A + A^T)/2$ over the last two axes."""
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def safe_norm(x: Float[Array, "... d"], axis: int = -1) -> Float[Array, "..."]:
    """Euclidean norm whose gradient is finite (zero) at the origin (double-`where` guard)."""
    sq = jnp.sum(x * x, axis=axis)
    tiny = jnp.finfo(x.dtype).tiny
    is_zero = sq <= tiny
    return jnp.where(is_zero, 0.0, jnp.sqrt(jnp.where(is_zero, 1.0, sq)))


def safe_sqrt(x: Float[Array, "..."]) -> Float[Array, "..."]:
    """Square root that is 0 with a finite (zero) gradient at and below 0 (double `where`)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def wrap_angle(theta: Float[Array, "..."]) -> Float[Array, "..."]:
    r"""Wrap angles to $[-\pi, \pi)$ (differentiable almost everywhere, slope 1)."""
    return jnp.mod(theta + jnp.pi, 2 * jnp.pi) - jnp.pi


_ATAN_CENTRES = 4  # reduction centres tan(iπ/16), i = 1..4 (and 0)
#: Taylor coefficients of atan(z) = z Σ_n (-1)^n z^{2n} / (2n + 1), |z| ≤ tan(π/32)
_ATAN_TAYLOR = tuple((-1) ** n / (2 * n + 1) for n in range(8))


def fast_arctan2(y: Float[Array, "..."], x: Float[Array, "..."]) -> Float[Array, "..."]:
    r"""`arctan2(y, x)` in $(-\pi, \pi]$ from vectorisable arithmetic only.

    XLA's CPU `atan2` is a scalar library call (~20 ns an element, the single most expensive
    operation of the predicted view); this is branch-free. With $l = \min(|x|, |y|)$,
    $h = \max(|x|, |y|)$ the octant angle $\arctan(l/h) \in [0, \pi/4]$ is reduced around the
    nearest $c_i = \tan(i\pi/16)$:
    $\arctan(l/h) = i\pi/16 + \arctan z$, $z = (l - c_i h)/(h + c_i l)$, $|z| \le \tan(\pi/32)$,
    where the 8-term Taylor series is exact to float64 rounding (truncation < 1e-17); the
    octant and quadrant follow from $|y| > |x|$, $x < 0$ and the sign of $y$. Error ≤ 2 ulp
    of π (float64 and float32; tested against NumPy, 1 ulp measured). $(0, 0) \mapsto 0$.
    """
    dtype = jnp.result_type(y, x)
    ax, ay = jnp.abs(x), jnp.abs(y)
    hi, lo = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    idx = jnp.zeros(jnp.shape(hi), dtype)
    centre = jnp.zeros(jnp.shape(hi), dtype)
    for i in range(1, _ATAN_CENTRES + 1):  # lo/hi above the midpoint tan((2i-1)π/32)
        above = lo > math.tan((2 * i - 1) * math.pi / 32) * hi
        idx = jnp.where(above, float(i), idx)
        centre = jnp.where(above, math.tan(i * math.pi / 16), centre)
    den = hi + centre * lo
    z = (lo - centre * hi) / jnp.where(den > 0, den, 1.0)
    z2 = z * z
    series = jnp.full(jnp.shape(z), _ATAN_TAYLOR[-1], dtype)
    for coef in _ATAN_TAYLOR[-2::-1]:
        series = series * z2 + coef
    octant = idx * (math.pi / 16) + z * series
    angle = jnp.where(ay > ax, 0.5 * math.pi - octant, octant)
    angle = jnp.where(x < 0, math.pi - angle, angle)
    return jnp.where(jnp.signbit(y), -angle, angle).astype(dtype)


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


def psd_solve(a: Float[Array, "n n"], b: Float[Array, "n ..."]) -> Float[Array, "n ..."]:
    """Solve $A x = b$ for symmetric positive-definite $A$ through a Cholesky factor.

    The matrix is symmetrised first. No explicit inverse is formed.
    """
    factor = jax.scipy.linalg.cho_factor(symmetrize(a), lower=True)
    return jax.scipy.linalg.cho_solve(factor, b)


def psd_inv(a: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """Inverse of an SPD matrix via `psd_solve` (used only where the inverse *is* the output,
    e.g. a covariance from an information matrix).
    """
    return symmetrize(psd_solve(a, jnp.eye(a.shape[-1], dtype=a.dtype)))


@functools.partial(jax.jit, static_argnames="num_iterations")  # traced once per shape
def sqrtm_spd(a: Float[Array, "... 3 3"], num_iterations: int = 12) -> Float[Array, "... 3 3"]:
    """Symmetric square root of SPD 3×3 matrices by the scaled Denman–Beavers iteration.

    Unlike an `eigh`-based square root this has finite gradients when eigenvalues repeat
    (isotropic covariances are common). With determinant scaling it converges quadratically;
    12 iterations reach float64 precision up to condition numbers ~1e10 (triangulated
    stereo covariances reach ~1e4). Pure 3×3 arithmetic, vectorised over leading axes.

    Args:
        a: SPD matrices `(..., 3, 3)`.
        num_iterations: static number of iterations.

    Returns:
        $A^{1/2}$, symmetric, `(..., 3, 3)`.

    References:
        Higham, "Functions of Matrices", SIAM 2008, §6.3 (eq. 6.29 with determinant scaling).
    """
    a = symmetrize(a)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=a.dtype), a.shape)

    def body(carry, _):
        y, z = carry
        det = jnp.abs(det3(y) * det3(z))
        mu = jnp.where(det > 0, det, 1.0) ** (-1.0 / 6.0)
        mu = mu[..., None, None]
        y_new = 0.5 * (mu * y + inv3(z) / mu)
        z_new = 0.5 * (mu * z + inv3(y) / mu)
        return (y_new, z_new), None

    (y, _), _ = jax.lax.scan(body, (a, eye), None, length=num_iterations)
    return symmetrize(y)


def is_positive_definite(a: Float[Array, "... n n"]) -> Bool[Array, "..."]:
    """True where a symmetric(-ised) matrix has a finite Cholesky factor (no gradient)."""
    a = jax.lax.stop_gradient(symmetrize(jnp.where(jnp.isfinite(a), a, 0.0)))
    chol = jnp.linalg.cholesky(a)
    diag = jnp.diagonal(chol, axis1=-2, axis2=-1)
    return jnp.all(jnp.isfinite(chol), axis=(-1, -2)) & jnp.all(diag > 0, axis=-1)


def masked_mean(x: Float[Array, "n ..."], mask) -> Float[Array, "..."]:
    """Mean of `x` over its first axis where `mask` is true (zero when nothing is valid)."""
    w = mask.astype(x.dtype).reshape(mask.shape + (1,) * (x.ndim - 1))
    count = jnp.sum(mask)
    return jnp.sum(w * x, axis=0) / jnp.maximum(count, 1).astype(x.dtype)


def cholesky3(a: Float[Array, "... 3 3"]) -> Float[Array, "... 3 3"]:
    """Lower Cholesky factor of SPD 3×3 matrices in closed form (pure arithmetic).

    Vectorises over leading axes far better than batched LAPACK calls on tiny matrices. Not
    positive definite ⇒ NaN entries (check with `is_positive_definite` first).
    """
    a = symmetrize(a)
    l11 = jnp.sqrt(a[..., 0, 0])
    l21 = a[..., 1, 0] / l11
    l31 = a[..., 2, 0] / l11
    l22 = jnp.sqrt(a[..., 1, 1] - l21 * l21)
    l32 = (a[..., 2, 1] - l31 * l21) / l22
    l33 = jnp.sqrt(a[..., 2, 2] - l31 * l31 - l32 * l32)
    z = jnp.zeros_like(l11)
    return jnp.stack(
        [jnp.stack([l11, z, z], -1), jnp.stack([l21, l22, z], -1), jnp.stack([l31, l32, l33], -1)],
        -2,
    )


def is_positive_definite3(a: Float[Array, "... 3 3"]) -> Bool[Array, "..."]:
    """True where a symmetric 3×3 matrix is positive definite (leading minors; no LAPACK)."""
    a = jax.lax.stop_gradient(a)
    m1 = a[..., 0, 0]
    m2 = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    return (m1 > 0) & (m2 > 0) & (det3(a) > 0)


def forward_substitute3(
    l: Float[Array, "... 3 3"], b: Float[Array, "... 3 k"]
) -> Float[Array, "... 3 k"]:
    """Solve $L x = b$ for lower-triangular 3×3 $L$ (columns of `b` are right-hand sides)."""
    x0 = b[..., 0, :] / l[..., 0, 0, None]
    x1 = (b[..., 1, :] - l[..., 1, 0, None] * x0) / l[..., 1, 1, None]
    x2 = (b[..., 2, :] - l[..., 2, 0, None] * x0 - l[..., 2, 1, None] * x1) / l[..., 2, 2, None]
    return jnp.stack([x0, x1, x2], -2)


def whiten3(a: Float[Array, "... 3 3"], b: Float[Array, "... 3 k"]) -> Float[Array, "... 3 k"]:
    """$L^{-1} b$ with $A = L L^T$ (so that $|L^{-1}b|^2 = b^T A^{-1} b$), closed form."""
    return forward_substitute3(cholesky3(a), b)


def spd_solve3(a: Float[Array, "... 3 3"], b: Float[Array, "... 3 k"]) -> Float[Array, "... 3 k"]:
    """$A^{-1} b$ for SPD 3×3 $A$ via the closed-form Cholesky factor."""
    l = cholesky3(a)
    y = forward_substitute3(l, b)
    lt = jnp.swapaxes(l, -1, -2)
    # back substitution with the upper factor L^T
    x2 = y[..., 2, :] / lt[..., 2, 2, None]
    x1 = (y[..., 1, :] - lt[..., 1, 2, None] * x2) / lt[..., 1, 1, None]
    x0 = (y[..., 0, :] - lt[..., 0, 1, None] * x1 - lt[..., 0, 2, None] * x2) / lt[..., 0, 0, None]
    return jnp.stack([x0, x1, x2], -2)


def det3(a: Float[Array, "... 3 3"]) -> Float[Array, "..."]:
    """Determinant of 3×3 matrices (cofactor expansion)."""
    return (
        a[..., 0, 0] * (a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1])
        - a[..., 0, 1] * (a[..., 1, 0] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 0])
        + a[..., 0, 2] * (a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0])
    )


def inv3(a: Float[Array, "... 3 3"]) -> Float[Array, "... 3 3"]:
    """Inverse of invertible 3×3 matrices by the adjugate (used inside `sqrtm_spd`)."""
    c = jnp.stack(
        [
            jnp.stack(
                [
                    a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1],
                    a[..., 0, 2] * a[..., 2, 1] - a[..., 0, 1] * a[..., 2, 2],
                    a[..., 0, 1] * a[..., 1, 2] - a[..., 0, 2] * a[..., 1, 1],
                ],
                -1,
            ),
            jnp.stack(
                [
                    a[..., 1, 2] * a[..., 2, 0] - a[..., 1, 0] * a[..., 2, 2],
                    a[..., 0, 0] * a[..., 2, 2] - a[..., 0, 2] * a[..., 2, 0],
                    a[..., 0, 2] * a[..., 1, 0] - a[..., 0, 0] * a[..., 1, 2],
                ],
                -1,
            ),
            jnp.stack(
                [
                    a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0],
                    a[..., 0, 1] * a[..., 2, 0] - a[..., 0, 0] * a[..., 2, 1],
                    a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0],
                ],
                -1,
            ),
        ],
        -2,
    )
    return c / det3(a)[..., None, None]


def is_psd3(cov: Float[Array, "... 3 3"]) -> Bool[Array, "..."]:
    """True where a 3×3 matrix is symmetric (to 1e-8 relative) and positive semi-definite
    (leading minors of `cov + 1e-9 tr(cov) I` positive). Closed form: no LAPACK under `vmap`;
    no gradient."""
    cov = jax.lax.stop_gradient(cov)
    scale = jnp.max(jnp.abs(cov), axis=(-1, -2))
    sym = jnp.all(jnp.abs(cov - jnp.swapaxes(cov, -1, -2)) <= 1e-8 * scale[..., None, None],
                  axis=(-1, -2))  # fmt: skip
    tr = jnp.trace(cov, axis1=-2, axis2=-1)
    a = symmetrize(cov) + (1e-9 * tr + jnp.finfo(cov.dtype).tiny)[..., None, None] * jnp.eye(
        3, dtype=cov.dtype
    )
    return sym & is_positive_definite3(a)


@jax.custom_jvp
def fused_sums(terms: list[Float[Array, "n"]]) -> list[Float[Array, ""]]:
    """Sums of several same-shape arrays in **one pass** (one variadic XLA reduction).

    `[jnp.sum(t) for t in terms]` becomes one reduction per term, each re-reading (and
    recomputing) its inputs; here XLA fuses every term's producers into a single loop over
    the elements (28 moments of 100 point pairs under `vmap`: ~4× faster, measured).
    Differentiable (the tangents are plain sums).
    """
    zeros = [jnp.zeros((), t.dtype) for t in terms]
    add = lambda xs, ys: [x + y for x, y in zip(xs, ys)]
    return jax.lax.reduce(list(terms), zeros, add, tuple(range(terms[0].ndim)))


@fused_sums.defjvp
def _fused_sums_jvp(primals, tangents):
    (terms,), (dterms,) = primals, tangents
    return fused_sums(terms), [jnp.sum(t) for t in dterms]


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
    registration's whitening were 1.15–1.6× faster, measured).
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


def sum_outer(x: Float[Array, "n a"], y: Float[Array, "n b"]) -> Float[Array, "a b"]:
    r"""$\sum_i x_i y_i^T$ as a broadcast product and sum (a batched tiny `dot` is slow on CPU)."""
    return jnp.sum(x[:, :, None] * y[:, None, :], axis=0)


def small_matmul(a: Float[Array, "... m k"], b: Float[Array, "... k n"]) -> Float[Array, "... m n"]:
    """`a @ b` for a small static contraction size `k`, as a broadcast product and a sum.

    XLA's CPU backend runs batched tiny `dot`s (3×3 rotations applied to many points, under
    `vmap` and inside optimisation loops) as one small matrix product per batch element; as
    elementwise arithmetic they fuse with their neighbours and vectorise over the batch (the
    joint ML solve ran 1.6× faster). A sum over the contraction axis compiles faster than `k`
    unrolled multiply-adds and runs as fast (measured).
    """
    k = a.shape[-1]
    if b.shape[-2] != k:
        raise ValueError(f"small_matmul: contraction sizes differ, {a.shape} @ {b.shape}")
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)
