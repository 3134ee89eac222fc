r"""Tune the window filter's match covariances by the marginal likelihood of its matches.

For a Kalman filter the innovations $\nu_t$ with their covariances $S_t$ factorise the
likelihood of all observations: $\log p(z_{1:T}) = \sum_t \log \mathcal N(\nu_t; 0, S_t)$
(`WindowFilterSolution.innovation_log_likelihood`). It needs no ground truth, and through the
filter it is differentiable in any covariance parameter. `fit_match_covariance_scales`
maximises it over one factor per lag of the window
(`FilterSettings(match_covariance_scales=s)`): a matcher whose stated covariances are too small for its
long-baseline matches, say, gets the factors that make its innovations consistent.

Only the factors' ratios move the estimate when odometry is not fused (a common factor
scales every covariance of the filter alike); their overall level is what makes the
reported covariances consistent.
"""

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float

from ..filtering._settings import FilterSettings
from ..filtering._window_filter import window_filter


class MatchScaleFit(NamedTuple):
    """Result of `fit_match_covariance_scales`.

    Attributes:
        scales: `(k + 1,)` factors on the covariances of the matches against scans t-1-j
            (1 for lags without a fused match).
        log_likelihood: Σ log N(ν; 0, S) of the run at the fit.
        initial_log_likelihood: the same with the stated covariances (all factors 1).
        num_steps: optimiser steps.
    """

    scales: np.ndarray
    log_likelihood: float
    initial_log_likelihood: float
    num_steps: int


def fit_match_covariance_scales(
    match_means: Float[Array, "T k1 3"],
    match_covariances: Float[Array, "T k1 3 3"],
    match_valid: Bool[Array, "T k1"],
    odometry: Float[Array, "T 3"],
    odometry_covariances: Float[Array, "T 3 3"],
    *,
    k: int,
    settings: FilterSettings = FilterSettings(),
    max_steps: int = 100,
) -> MatchScaleFit:
    """Maximum-likelihood per-lag factors on the match covariances (host-side entry point).

    Minimises −Σ_t log N(ν_t; 0, S_t) of `window_filter` over the factors' logarithms with
    `optimistix.BFGS`, gradients through the filter's `lax.scan`. The inputs are those of
    `window_filter`, e.g. the matches recorded from a run. Every lag with a valid match is
    fitted: the matches against t-1 … t-k through their innovations, the one that
    initialises the new slot through the prediction's covariance in S. Lags without a match
    keep the factor 1. The other `settings` of the filter are held fixed (their
    `match_covariance_scales` is replaced).

    Raises:
        ValueError: the shapes of `window_filter`, or no lag with a fused match.
    """
    valid = np.asarray(match_valid, bool)
    if valid.ndim != 2 or valid.shape[1] != k + 1:
        raise ValueError(f"match_valid must be (T, {k + 1}), got {valid.shape}")
    free = np.flatnonzero(valid[1:].any(0))
    if free.size == 0:
        raise ValueError("no lag has a valid match: nothing to fit")
    args = (match_means, match_covariances, jnp.asarray(valid), odometry, odometry_covariances)

    def total(log_free):
        scales = jnp.ones((k + 1,), log_free.dtype).at[free].set(jnp.exp(log_free))
        with_scales = dataclasses.replace(settings, match_covariance_scales=scales)
        sol = window_filter(*args, k=k, settings=with_scales)
        return jnp.sum(sol.innovation_log_likelihood)

    dtype = jnp.result_type(match_means)
    x0 = jnp.zeros((free.size,), dtype)
    # the loss per innovation keeps BFGS's tolerances independent of the run's length
    num = max(int(valid[1:].sum()), 1)
    solver = optx.BFGS(rtol=1e-6, atol=1e-8)
    sol = optx.minimise(lambda x, _: -total(x) / num, solver, x0, max_steps=max_steps,
                        throw=False)  # fmt: skip
    scales = np.ones(k + 1)
    scales[free] = np.exp(np.asarray(sol.value, np.float64))
    return MatchScaleFit(scales, float(total(sol.value)), float(total(x0)),
                         int(sol.stats["num_steps"]))  # fmt: skip
