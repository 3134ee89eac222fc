"""Closed-form Euclidean registration (Horn's unit-quaternion method, its eigenvector from the
characteristic quartic) with implicit gradients.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._fusion import small_matmul, sum_outer
from .._linalg import det3, is_positive_definite3, masked_mean, spd_solve3
from ..geometry import quaternion_to_matrix, so3_exp
from ._problem import RegistrationProblem, refine_rotation_implicitly


def centred(problem: RegistrationProblem):
    """Masked centroids and centred point sets (paper B eqs. 10–11)."""
    src_bar = masked_mean(problem.src, problem.mask)
    dst_bar = masked_mean(problem.dst, problem.mask)
    m = problem.mask[:, None]
    return (
        src_bar,
        dst_bar,
        jnp.where(m, problem.src - src_bar, 0.0),
        jnp.where(m, problem.dst - dst_bar, 0.0),
    )


#: Newton steps on the characteristic quartic (from above, monotone; see `horn_quaternion`).
HORN_NEWTON_STEPS = 30


def horn_matrix(m: Float[Array, "... 3 3"]) -> Float[Array, "... 4 4"]:
    r"""Horn's symmetric, traceless 4×4 matrix $N(M)$: $q^T N q = \mathrm{tr}(R(q) M)$."""
    sxx, sxy, sxz = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    syx, syy, syz = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    szx, szy, szz = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    rows = [
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ]
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


def _adjugate_det4(
    a: Float[Array, "... 4 4"],
) -> tuple[Float[Array, "... 4 4"], Float[Array, "..."]]:
    r"""Adjugate (so $A\,\mathrm{adj}(A) = \det A\, I$) and determinant of 4×4 matrices.

    Laplace expansion in complementary 2×2 minors of the top and bottom row pairs
    ($s_k$, $c_k$): elementwise products of the 16 entries only — no gathers, few traced ops.
    """
    e = [[a[..., i, j] for j in range(4)] for i in range(4)]
    (a00, a01, a02, a03), (a10, a11, a12, a13), (a20, a21, a22, a23), (a30, a31, a32, a33) = e
    s0, s1, s2 = a00 * a11 - a10 * a01, a00 * a12 - a10 * a02, a00 * a13 - a10 * a03
    s3, s4, s5 = a01 * a12 - a11 * a02, a01 * a13 - a11 * a03, a02 * a13 - a12 * a03
    c5, c4, c3 = a22 * a33 - a32 * a23, a21 * a33 - a31 * a23, a21 * a32 - a31 * a22
    c2, c1, c0 = a20 * a33 - a30 * a23, a20 * a32 - a30 * a22, a20 * a31 - a30 * a21
    rows = [
        [a11 * c5 - a12 * c4 + a13 * c3, -a01 * c5 + a02 * c4 - a03 * c3,
         a31 * s5 - a32 * s4 + a33 * s3, -a21 * s5 + a22 * s4 - a23 * s3],
        [-a10 * c5 + a12 * c2 - a13 * c1, a00 * c5 - a02 * c2 + a03 * c1,
         -a30 * s5 + a32 * s2 - a33 * s1, a20 * s5 - a22 * s2 + a23 * s1],
        [a10 * c4 - a11 * c2 + a13 * c0, -a00 * c4 + a01 * c2 - a03 * c0,
         a30 * s4 - a31 * s2 + a33 * s0, -a20 * s4 + a21 * s2 - a23 * s0],
        [-a10 * c3 + a11 * c1 - a12 * c0, a00 * c3 - a01 * c1 + a02 * c0,
         -a30 * s3 + a31 * s1 - a32 * s0, a20 * s3 - a21 * s1 + a22 * s0],
    ]  # fmt: skip
    det = s0 * c5 - s1 * c4 + s2 * c3 + s3 * c2 - s4 * c1 + s5 * c0
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2), det


def horn_quaternion(
    m: Float[Array, "... 3 3"], upper_bound: Float[Array, "..."]
) -> Float[Array, "... 4"]:
    r"""Unit quaternion (wxyz) maximising $\mathrm{tr}(R(q) M)$: Horn's top eigenvector of $N(M)$.

    Without an eigen-solver (batched `eigh` on CPU is one LAPACK call per 4×4 matrix, ~5× the
    cost of this): the largest root $\lambda_1$ of the characteristic quartic
    $\lambda^4 + c_2\lambda^2 + c_1\lambda + c_0$, $c_2 = -2\|M\|_F^2$, $c_1 = -8\det M$,
    $c_0 = \det N$ (Horn 1987, eqs. 38–41), is found by Newton's method started *above* it —
    all roots are real, so the iterates decrease monotonically to $\lambda_1$ (the "QCP" scheme
    of Theobald 2005) — and the eigenvector is the largest column of the adjugate of
    $N - \lambda_1 I$, which has rank one. Bounds: $\lambda_1 \le \sigma_1 + \sigma_2 + \sigma_3
    \le \min(\sqrt3\|M\|_F,\ \tfrac12\sum_i(|s_i|^2 + |d_i|^2))$, the second given as
    `upper_bound` (exact for noise-free data). 30 steps converge (to 1e-15 relative, tested)
    even for pure-noise point sets; callers polish the rotation with a Newton step on SO(3).
    Values only (no gradient).

    References:
        B. K. P. Horn, JOSA A 4(4), 1987; D. L. Theobald, Acta Cryst. A 61, 2005.
    """
    m = jax.lax.stop_gradient(m)
    # scaled to unit Frobenius norm: the quartic's coefficients are O(1) (no float32 overflow)
    scale = jnp.sqrt(jnp.sum(m * m, axis=(-1, -2)))
    safe_scale = jnp.where(scale > 0, scale, 1.0)
    m = m / safe_scale[..., None, None]
    n = horn_matrix(m)
    c2 = -2 * jnp.sum(m * m, axis=(-1, -2))
    c1 = -8 * det3(m)
    _, c0 = _adjugate_det4(n)
    lam = jnp.minimum(jax.lax.stop_gradient(upper_bound) / safe_scale, jnp.sqrt(-1.5 * c2))

    def quartic(lam):
        return ((lam * lam + c2) * lam + c1) * lam + c0

    def newton(carry, _):
        # a step is taken only if it stays where the quartic is positive — above λ₁ in exact
        # arithmetic, where Newton never oversteps; rounding can overstep (by more than the
        # eigen-gap when the top two roots are close) and the iterate then stalls below λ₂.
        # The quartic's value at the iterate is carried: one evaluation a step.
        lam, p = carry
        dp = (4 * lam * lam + 2 * c2) * lam + c1
        ok = dp > 0
        new = lam - jnp.where(ok, p / jnp.where(ok, dp, 1.0), 0.0)
        p_new = quartic(new)
        take = ok & (p_new > 0)
        return (jnp.where(take, new, lam), jnp.where(take, p_new, p)), None

    (lam, _), _ = jax.lax.scan(newton, (lam, quartic(lam)), None, length=HORN_NEWTON_STEPS,
                               unroll=5)  # fmt: skip
    # The eigenvector: rounding leaves the root uncertain by ~sqrt(eps) where the top two
    # eigenvalues are close (near-collinear points), enough to land nearer λ₂ than λ₁ (the
    # adjugate is then Horn's *second* eigenvector, a 180° error no polish on SO(3) undoes).
    # So the adjugate is taken at σ = λ + 4√eps, safely above λ₁: it is det·(N − σI)⁻¹,
    # whose two dominant directions span the top two eigenvectors; the top Ritz vector of N
    # in that plane is the eigenvector, to within eps over the eigen-gap (backward stable).
    shift = 4.0 * jnp.sqrt(jnp.finfo(m.dtype).eps)
    adj, _ = _adjugate_det4(n - (lam + shift)[..., None, None] * jnp.eye(4, dtype=m.dtype))
    u = _largest_row(adj)
    v = _largest_row(adj - jnp.sum(adj * u[..., None, :], -1)[..., :, None] * u[..., None, :])
    q = _top_ritz_vector(n, u, v)
    size = jnp.sqrt(jnp.sum(q * q, -1, keepdims=True))
    identity = jnp.zeros_like(q).at[..., 0].set(1.0)
    return jnp.where(size > 0, q / jnp.where(size > 0, size, 1.0), identity)


def _largest_row(a: Float[Array, "... 4 4"]) -> Float[Array, "... 4"]:
    """The row of largest norm, normalised (zero if all rows are)."""
    norms = jnp.sum(a * a, axis=-1)
    row = jnp.take_along_axis(a, jnp.argmax(norms, -1)[..., None, None], axis=-2)[..., 0, :]
    size = jnp.sqrt(jnp.max(norms, -1))[..., None]
    return jnp.where(size > 0, row / jnp.where(size > 0, size, 1.0), 0.0)


def _top_ritz_vector(
    n: Float[Array, "... 4 4"], u: Float[Array, "... 4"], v: Float[Array, "... 4"]
) -> Float[Array, "... 4"]:
    r"""Top eigenvector of $N$ restricted to the plane of the orthonormal $u$, $v$ (a zero `v`:
    `u`). The 2×2 eigenvector $(d + r, b)$ or $(b, r - d)$, $d = (a - c)/2$, $r = |(d, b)|$,
    whichever has no cancellation."""
    nu = jnp.sum(n * u[..., None, :], -1)
    a = jnp.sum(u * nu, -1)
    b = jnp.sum(v * nu, -1)
    c = jnp.sum(v * jnp.sum(n * v[..., None, :], -1), -1)
    d = 0.5 * (a - c)
    r = jnp.sqrt(d * d + b * b)
    x = jnp.where(d >= 0, d + r, b)
    y = jnp.where(d >= 0, b, r - d)
    plane = jnp.any(v != 0, -1) & (r > 0)
    x, y = jnp.where(plane, x, 1.0), jnp.where(plane, y, 0.0)
    return x[..., None] * u + y[..., None] * v


def horn_rotation(src_c: Float[Array, "n 3"], dst_c: Float[Array, "n 3"]) -> Float[Array, "3 3"]:
    r"""Rotation maximising $\sum_i d_i^T R s_i$ for centred points (Horn 1987).

    Always a proper rotation (no reflection case, unlike a plain SVD). Not differentiated
    directly: see `closed_form_rotation`.

    References:
        B. K. P. Horn, "Closed-form solution of absolute orientation using unit quaternions",
        JOSA A 4(4), 1987.
    """
    m = jax.lax.stop_gradient(sum_outer(src_c, dst_c))
    bound = 0.5 * (jnp.sum(src_c * src_c) + jnp.sum(dst_c * dst_c))
    rotation = quaternion_to_matrix(horn_quaternion(m, bound))
    for _ in range(POLISH_STEPS):
        rotation = newton_step_trace(m, rotation)
    return rotation


#: Newton steps on SO(3) after the quartic (they restore backward-stable accuracy when the
#: top eigenvalues of N are close — near-collinear minimal sets — where the quartic's root is
#: ill-conditioned); `tests/test_numerics.py` checks the result against an SVD on near-collinear
#: and pure-noise minimal sets in float32 and float64.
POLISH_STEPS = 2


def trace_newton_increment(
    m: Float[Array, "3 3"], rotation: Float[Array, "3 3"]
) -> Float[Array, "3"]:
    r"""Newton increment $\omega$ of $\max_R \mathrm{tr}(R M)$, $R \leftarrow \exp([\omega]_\times) R$.

    With $K = R M$: gradient $a = (K_{23} - K_{32}, K_{31} - K_{13}, K_{12} - K_{21})$,
    Hessian $\tfrac12(K + K^T) - \mathrm{tr}(K) I$ (negative definite near the maximum);
    zero where it is not (far from the maximum). Differentiable in `m`: at the maximum
    ($a = 0$) its derivative is the implicit-function derivative of the optimum.
    """
    k = small_matmul(rotation, m)
    a = jnp.stack([k[1, 2] - k[2, 1], k[2, 0] - k[0, 2], k[0, 1] - k[1, 0]])
    neg_hess = jnp.trace(k) * jnp.eye(3, dtype=k.dtype) - 0.5 * (k + k.T)
    ok = is_positive_definite3(neg_hess)
    omega = spd_solve3(jnp.where(ok, neg_hess, jnp.eye(3, dtype=k.dtype)), a[:, None])[:, 0]
    return jnp.where(ok, omega, 0.0)


def newton_step_trace(m: Float[Array, "3 3"], rotation: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    r"""One Newton step of $\max_R \mathrm{tr}(R M)$ (`trace_newton_increment`). Values only."""
    m, rotation = jax.lax.stop_gradient((m, rotation))
    return small_matmul(so3_exp(trace_newton_increment(m, rotation)), rotation)


@jax.jit  # traced once per shape: registration calls it several times per problem
def closed_form_rotation(problem: RegistrationProblem) -> Float[Array, "3 3"]:
    """Horn's rotation for the centred problem, carrying implicit-function derivatives."""
    _, _, src_c, dst_c = centred(problem)
    m = sum_outer(src_c, dst_c)
    rotation = horn_rotation(src_c, dst_c)
    # Σ|d_i − R s_i|² = Σ|d_i|² + Σ|s_i|² − 2 tr(R M) for a rotation R: the same gradient and
    # Hessian on SO(3) as the per-point sum, from 3×3 algebra only
    cost = lambda r: -2.0 * jnp.sum(r * m.T)
    return refine_rotation_implicitly(cost, rotation)


def solve_closed_form(problem: RegistrationProblem):
    r"""Euclidean optimum: Horn's rotation and $T = \bar M_t - R \bar M_{t-1}$."""
    src_bar, dst_bar, _, _ = centred(problem)
    rotation = closed_form_rotation(problem)
    return rotation, dst_bar - small_matmul(rotation, src_bar[:, None])[:, 0], jnp.array(0)
