r"""A heavy-tailed model of the window filter's observations, fitted to its own innovations.

Real scan matches have heavier tails than their stated Gaussian covariances: on real logs
many more of the window filter's updates than 1 % lie beyond their $\chi^2$ 99 % quantile,
while the median update is at or below its expected size (`innovation_consistency`). A Student-t model
describes this with two numbers. With the stated covariances, each fused observation $i$ (a
3-vector) has the normalised innovation squared $d_i = \nu_i^T S_{ii}^{-1} \nu_i$
(`WindowStep.observation_nis`), $\chi^2(3)$ when the covariances are right. If instead the
innovation is multivariate t with $\nu$ degrees of freedom and scale matrix $c\,S_{ii}$, then
$d_i / (3c) \sim F(3, \nu)$; `fit_innovation_t` finds $(\nu, c)$ by maximum likelihood
(`optimistix.BFGS` on their logarithms). No ground truth is used: the fit needs only the
filter's innovations on the data, e.g. a pilot run over part of a log.

The window filter uses the fit with `FilterSettings(robust_dof=ν, robust_scale=c)`
(`window_step`): each
observation's covariance is divided by its t weight $w_i = (\nu + 3) / (\nu + d_i / c)$,
the model's expected precision factor given $d_i$ (the E-step of the t model's EM), from the
same statistic the fit used; `robust_iterations > 1` recomputes $d_i$ from the reweighted
update (iteratively reweighted least squares). An innovation far in the tail is
down-weighted, so one bad match moves the window less; $\nu \to \infty$ gives $w_i = 1$,
the paper's Gaussian filter. Which of two disagreeing matches is wrong is not decided: the
weight falls on the observation, never on the match that made the prediction.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import ArrayLike, Bool, Float

#: the fitted degrees of freedom are kept in this range (beyond its top the model is Gaussian)
DOF_RANGE = (0.2, 1e4)


class StudentTFit(NamedTuple):
    """Maximum-likelihood Student-t model of 3-dof normalised innovations.

    Attributes:
        dof: ν (large: Gaussian tails).
        scale: c, the factor on the stated innovation covariance (1 for a right core).
        num_observations: the innovations fitted.
        log_likelihood: mean log-density at the fit, per observation.
        gaussian_log_likelihood: the same for χ²(3) (ν = ∞, c = 1), for comparison.
    """

    dof: float
    scale: float
    num_observations: int
    log_likelihood: float
    gaussian_log_likelihood: float


def _positive(d):
    """`d` clamped to the dtype's smallest normal number (its log stays finite)."""
    d = jnp.asarray(d)
    return jnp.maximum(d, jnp.finfo(jnp.result_type(d, float)).tiny)


def t_log_density(d: Float[ArrayLike, "..."], dof, scale) -> Float[ArrayLike, "..."]:
    """Log-density of a 3-dof normalised innovation squared `d` when `d / (3 c)` is
    F(3, ν): the multivariate t innovation with scale matrix c S."""
    d = _positive(d)
    y = d / (3.0 * scale)
    log_f = (jax.scipy.special.gammaln((3.0 + dof) / 2) - jax.scipy.special.gammaln(1.5)
             - jax.scipy.special.gammaln(dof / 2) + 1.5 * jnp.log(3.0 / dof)
             + 0.5 * jnp.log(y) - 0.5 * (3.0 + dof) * jnp.log1p(3.0 * y / dof))  # fmt: skip
    return log_f - jnp.log(3.0 * scale)


def chi2_3_log_density(d: Float[ArrayLike, "..."]) -> Float[ArrayLike, "..."]:
    """Log-density of χ²(3) (the Gaussian limit of `t_log_density` with c = 1)."""
    d = _positive(d)
    return 0.5 * jnp.log(d) - 0.5 * d - 1.5 * jnp.log(2.0) - jax.scipy.special.gammaln(1.5)


def fit_innovation_t(
    observation_nis: Float[ArrayLike, "..."],
    used: Bool[ArrayLike, "..."] | None = None,
) -> StudentTFit:
    """Fit (ν, c) by maximum likelihood to 3-dof normalised innovations (host-side entry
    point; see the module docstring).

    Args:
        observation_nis: e.g. `WindowFilterSolution.observation_nis` or
            `EgoMotionSolution.observation_nis` of a run with the stated covariances.
        used: which entries are observations (default: all positive entries).

    Raises:
        ValueError: fewer than 30 observations, or non-finite or negative values among them.
    """
    d = np.asarray(observation_nis, np.float64)
    used = d > 0 if used is None else np.asarray(used, bool)
    if used.shape != d.shape:
        raise ValueError(f"used must have the shape of observation_nis, got {used.shape} and "
                         f"{d.shape}")  # fmt: skip
    d = d[used]
    if d.size < 30:
        raise ValueError(f"need at least 30 observations to fit a Student-t model, got {d.size}")
    if not np.all(np.isfinite(d) & (d >= 0)):
        raise ValueError("observation_nis must be finite and non-negative where used")
    d = jnp.asarray(np.maximum(d, 1e-12))
    lo, hi = np.log(DOF_RANGE[0]), np.log(DOF_RANGE[1])

    def unpack(x):
        # ν through a smooth squashing into DOF_RANGE: the optimum may lie at ν = ∞
        return lo + (hi - lo) * jax.nn.sigmoid(x[0]), x[1]

    def loss(x, _):
        log_dof, log_scale = unpack(x)
        return -jnp.mean(t_log_density(d, jnp.exp(log_dof), jnp.exp(log_scale)))

    x0 = jnp.asarray([0.0, jnp.log(jnp.median(d) / 2.366)])  # 2.366: median of χ²(3)
    sol = optx.minimise(loss, optx.BFGS(rtol=1e-8, atol=1e-10), x0, max_steps=256, throw=False)
    log_dof, log_scale = unpack(sol.value)
    return StudentTFit(
        dof=float(jnp.exp(log_dof)),
        scale=float(jnp.exp(log_scale)),
        num_observations=int(d.size),
        log_likelihood=float(-loss(sol.value, None)),
        gaussian_log_likelihood=float(jnp.mean(chi2_3_log_density(d))),
    )
