r"""The joint ML solve by Newton's method on the exact gradient (optimistix root find).

The ML cost $E(R, T) = \sum_i v_i^T S_i^{-1} v_i$, $v_i = d_i - R s_i - T$,
$S_i = R\Sigma_{s,i}R^T + \Sigma_{d,i}$, has its gradient and Hessian in closed form. With the
left perturbation $R \to \exp([\omega]_\times)R$, $T \to T + \tau$, and per point
$M = R\Sigma_s R^T$, $w = S^{-1}v$, $a = Rs + Mw$, $K = [a]_\times - M[w]_\times$:

- gradient: $\partial_\omega E = 2\sum w \times a$, $\partial_\tau E = -2\sum w$;
- Hessian: $2\sum J_u^T S^{-1} J_u + C$ with $J_u = [K, -I]$ (the derivative of
  $v - \delta S\,w$) and the curvature of the rotation block
  $C = \sum -(wa^T + aw^T) + 2(w\cdot a)I + 2[w]_\times M[w]_\times$
  (from $d^2v$ and $d^2S$; checked against `jax.hessian` in `tests/test_registration.py`).

A step costs ~300 flops a point, against ~500 for a Gauss–Newton step on the whitened
residuals $L_i(R)^{-1}v_i$ (whose Jacobian differentiates the Cholesky factor), and Newton
converges quadratically from the closed-form start, where Gauss–Newton converges linearly (the
whitened residuals of ML are not small).

**How it enters optimistix.** `optx.root_find` with `optx.Newton` solves $F(y) = 0$ for the
tangent $y = (\omega, \tau/\ell)$ around the start (as the least-squares solve, `_joint`);
$F$ is the gradient in $y$, divided by a fixed positive scale so that optimistix's
$|F| <$ `atol` test means a converged step. $F$ carries a `custom_jvp`: along $y$ its
derivative is the closed-form Hessian (in $y$, through SO(3)'s left Jacobian); along the data
(points, covariances) it is differentiated by JAX. The Hessian omits one term proportional to
the gradient (the change of the left-trivialised frame), so it is exact at the optimum: the
root is the exact ML optimum, Newton stays quadratic, and optimistix's implicit derivatives
(which read the derivative at the root) are exact. Newton's own Hessian is taken where it is
positive definite and its decrement $g^TH^{-1}g$ is below `NEWTON_DECREMENT`; farther from the
optimum the fixed-weight Hessian $2\sum J_v^T S^{-1} J_v$, $J_v = [[Rs]_\times, -I]$
(positive definite; a robust, linearly converging step). From a poor start (few points, high
noise) this can still stall; `_joint.solve_joint` then falls back to Gauss–Newton.
"""

import jax
import jax.numpy as jnp
import optimistix as optx
from jax.custom_derivatives import SymbolicZero

from .._fusion import fused_sums
from .._lower import LOWER, rotate_lower, symmetric_from_lower
from .._results import RESULTS
from ..geometry import so3_exp, so3_left_jacobian
from ._components import inverse_lower

#: Newton's own Hessian is used once its decrement $g^TH^{-1}g$ (twice the predicted decrease
#: of the cost, in the cost's χ² units) is below this; the fixed-weight Hessian before that.
NEWTON_DECREMENT = 1.0


def _sym(c: dict, i: int, j: int):
    return c[max(i, j), min(i, j)]


def _cross(x, y):
    return (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0])


def _hat(x):  # [x]× as nested lists, None for the zero diagonal
    return [[None, -x[2], x[1]], [x[2], None, -x[0]], [-x[1], x[0], None]]


def _terms(y, data, fixed, *, hessian: bool):
    """Gradient of the ML cost in `y` (6,) and, with `hessian`, the Hessian the step takes
    (6, 6) and whether that is Newton's own (positive definite, decrement below
    `NEWTON_DECREMENT`)."""
    src, dst, src_cov, dst_cov = data
    mask, r0, t0, scale = fixed
    rotation = so3_exp(y[:3]) @ r0
    translation = t0 + scale * y[3:]
    wt = mask.astype(src[0].dtype)
    p = [sum(rotation[i, j] * src[j] for j in range(3)) for i in range(3)]
    v = [jnp.where(mask, dst[i] - p[i] - translation[i], 0.0) for i in range(3)]
    m = rotate_lower(rotation, src_cov)
    g = inverse_lower({ij: m[ij] + dst_cov[ij] for ij in LOWER})
    w = [sum(_sym(g, i, k) * v[k] for k in range(3)) for i in range(3)]
    a = [p[i] + sum(_sym(m, i, k) * w[k] for k in range(3)) for i in range(3)]
    wa = _cross(w, a)
    n_grad = 6
    terms = [wt * x for x in wa] + [-wt * x for x in w]
    if hessian:
        hw = _hat(w)
        # K = [a]× − M [w]×, full 3×3 per point
        m_hw = [[sum(_sym(m, i, k) * hw[k][j] for k in range(3) if hw[k][j] is not None)
                 for j in range(3)] for i in range(3)]  # fmt: skip
        ha = _hat(a)
        k_ = [[(0.0 if ha[i][j] is None else ha[i][j]) - m_hw[i][j] for j in range(3)]
              for i in range(3)]  # fmt: skip
        ktg = [[sum(k_[k][i] * _sym(g, k, j) for k in range(3)) for j in range(3)]
               for i in range(3)]  # (Kᵀ G)_ij  # fmt: skip
        w_dot_a = sum(w[k] * a[k] for k in range(3))
        # the rotation block: 2 KᵀGK + C, C = −(waᵀ + awᵀ) + 2(w·a)I + 2[w]× M[w]×
        rot_block = []
        gram_block = []
        for i in range(3):
            for j in range(i + 1):
                kgk = sum(ktg[i][k] * k_[k][j] for k in range(3))
                hmh = sum(hw[i][k] * m_hw[k][j] for k in range(3) if hw[i][k] is not None)
                c = -(w[i] * a[j] + a[i] * w[j]) + 2.0 * hmh + (2.0 * w_dot_a if i == j else 0.0)
                gram_block.append(wt * 2.0 * kgk)
                rot_block.append(wt * c)
        cross_block = [wt * -2.0 * ktg[i][j] for i in range(3) for j in range(3)]
        trans_block = [wt * 2.0 * _sym(g, i, j) for i in range(3) for j in range(i + 1)]
        # the fixed-weight Hessian's own blocks, 2 Σ J_vᵀ G J_v with J_v = [[p]×, −I]
        hp = _hat(p)
        ptg = [[sum(hp[k][i] * _sym(g, k, j) for k in range(3) if hp[k][i] is not None)
                for j in range(3)] for i in range(3)]  # ([p]×ᵀ G)_ij  # fmt: skip
        fixed_rot = [wt * 2.0 * sum(ptg[i][k] * hp[k][j] for k in range(3) if hp[k][j] is not None)
                     for i in range(3) for j in range(i + 1)]  # fmt: skip
        fixed_cross = [wt * -2.0 * ptg[i][j] for i in range(3) for j in range(3)]
        terms += gram_block + rot_block + cross_block + trans_block + fixed_rot + fixed_cross
    sums = fused_sums(terms)
    g_local = 2.0 * jnp.concatenate([jnp.stack(sums[:3]), jnp.stack(sums[3:6])])
    jl = so3_left_jacobian(y[:3])
    grad = jnp.concatenate([jl.T @ g_local[:3], scale * g_local[3:]])
    if not hessian:
        return grad, None, None
    s = sums[n_grad:]
    trans = symmetric_from_lower(s[21:27], 3)
    exact = symmetric_from_lower(s[:6], 3) + symmetric_from_lower(s[6:12], 3)
    cross = jnp.stack(s[12:21]).reshape(3, 3)
    newton = jnp.block([[exact, cross], [cross.T, trans]])
    # Newton's Hessian where it is positive definite and its decrement gᵀH⁻¹g below
    # `NEWTON_DECREMENT` (near the optimum: quadratic convergence); farther away the
    # fixed-weight Hessian (positive definite; linear, robust convergence)
    chol = jnp.linalg.cholesky(newton)
    half = jax.scipy.linalg.solve_triangular(chol, g_local, lower=True)
    decrement = jnp.sum(half * half)
    near = jnp.all(jnp.isfinite(chol)) & (decrement < NEWTON_DECREMENT)
    fixed_cross = jnp.stack(s[33:42]).reshape(3, 3)
    fixed_weight = jnp.block(
        [[symmetric_from_lower(s[27:33], 3), fixed_cross], [fixed_cross.T, trans]]
    )
    local = jnp.where(near, newton, fixed_weight)
    b = jax.scipy.linalg.block_diag(jl, scale * jnp.eye(3, dtype=jl.dtype))
    return grad, b.T @ local @ b, near


@jax.custom_jvp
def _scaled_gradient(y, data, fixed, norm):
    return _terms(y, data, fixed, hessian=False)[0] / norm


def _instantiate(t, like):
    return jnp.zeros_like(like) if isinstance(t, SymbolicZero) else t


def _scaled_gradient_jvp(primals, tangents):
    y, data, fixed, norm = primals
    y_dot, data_dot = tangents[0], tangents[1]
    grad, hess, _ = _terms(y, data, fixed, hessian=True)
    out = grad / norm
    out_dot = jnp.zeros_like(out)
    if not isinstance(y_dot, SymbolicZero):
        out_dot = out_dot + hess @ y_dot / norm
    leaves = jax.tree.leaves(data_dot, is_leaf=lambda t: isinstance(t, SymbolicZero))
    if not all(isinstance(t, SymbolicZero) for t in leaves):
        data_dot = jax.tree.map(
            _instantiate, data_dot, data, is_leaf=lambda t: isinstance(t, SymbolicZero)
        )
        _, d = jax.jvp(lambda dd: _terms(y, dd, fixed, hessian=False)[0], (data,), (data_dot,))
        out_dot = out_dot + d / norm
    return out, out_dot


_scaled_gradient.defjvp(_scaled_gradient_jvp, symbolic_zeros=True)


def solve_ml_newton(
    problem, weights, r0, t0, scale, *, max_steps: int, rtol: float, atol: float,
    adjoint=optx.ImplicitAdjoint(),
):  # fmt: skip
    """Returns `(rotation, translation, num_steps, result)` of the exact ML optimum.

    `weights`: the lower entries of the source and destination covariances (`(n,)` arrays,
    `component_weights`); `scale`: the translation's length unit $\\ell$ (see `_joint`).
    """
    src = tuple(problem.src[:, i] for i in range(3))
    dst = tuple(problem.dst[:, i] for i in range(3))
    data = (src, dst, weights[0], weights[1])
    fixed = (problem.mask, r0, t0, scale)
    # the gradient's scale: the trace of the translation block of the Hessian at the start,
    # per coordinate (positive for any solvable problem; a fixed number, so Newton's
    # iterates are those of the unscaled gradient)
    m = rotate_lower(r0, weights[0])
    g = inverse_lower({ij: m[ij] + weights[1][ij] for ij in LOWER})
    wt = problem.mask.astype(problem.src.dtype)
    norm = jax.lax.stop_gradient(
        2.0 * scale**2 * jnp.sum(wt * (g[0, 0] + g[1, 1] + g[2, 2])) / 3.0
    )
    norm = jnp.where(jnp.isfinite(norm) & (norm > 0), norm, 1.0)
    sol = optx.root_find(
        lambda y, args: _scaled_gradient(y, *args),
        optx.Newton(rtol=rtol, atol=atol),
        jnp.zeros(6, dtype=problem.src.dtype),
        args=(data, fixed, norm),
        max_steps=max_steps,
        adjoint=adjoint,
        throw=False,
    )
    y = sol.value
    rotation = so3_exp(y[:3]) @ r0
    # accepted only in Newton's regime: a slow fixed-weight iteration (a poor start, few
    # points) can meet the step-size test away from the optimum, above all in float32
    _, _, near = _terms(jax.lax.stop_gradient(y), data, fixed, hessian=True)
    result = RESULTS.where(
        (sol.result == optx.RESULTS.successful) & ~near,
        RESULTS.nonlinear_divergence,
        RESULTS.promote(sol.result),
    )
    return rotation, t0 + scale * y[3:], sol.stats["num_steps"], result
