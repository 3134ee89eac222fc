r"""Symmetric scan matching: both scans take the role of the current one (beyond paper A).

`scan_match(current, previous, μ, Σ)` is not symmetric in its two profiles: it compares the
*current* readings with a *predicted view* of the previous ones, and the predicted view
interpolates the previous scan between its readings (hole filling, surface interpolation
across bins). The interpolation's error is a property of the previous scan at the candidate
poses, so matching the other way round — the previous profile against a view of the current
one, from the inverted prior $\ominus\mu$ with covariance $J\Sigma J^T$ — gives a second
estimate whose view error comes from the other scan. `symmetric_scan_match` returns the
midpoint of the forward estimate $p_f$ and the inverted backward one $\ominus p_b$:

$$ \delta = p_f^{-1} \oplus (\ominus p_b), \qquad p = p_f \oplus \tfrac12\delta $$

(the half step taken in $p_f$'s frame, θ not wrapped, like `scan_match`'s mean), so that
swapping the two scans and inverting the prior inverts the estimate (to second order in δ,
tested). The two directions read the same readings, so their sensor-noise errors are
strongly correlated: the covariance is the average $\tfrac12(\Sigma_f + J_b\Sigma_b J_b^T)$,
which claims no information from the second match (fused as independent, the covariance
would halve). Where one direction is flagged the other is used alone; where both are, the
forward result (the prior, flagged) is returned.

The symmetric match's stated covariance fits the spread of chained matches better than the
forward match's; on the Intel relations it does not make the laser pipeline more accurate.
It costs two matches;
the two directions run as one `vmap`ped batch.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._angles import wrap_angle
from .._compiled import compiled
from .._results import RESULTS, result_index
from ..geometry import se2_between
from ..sensors import AbstractSensorModel, RangeProfile
from ._checks import check_prior, check_profiles
from ._lattice import LatticeShape
from ._match import MatchSolution, _inverted, scan_match
from ._parameters import MatchParameters


@compiled
def symmetric_scan_match(
    current: RangeProfile,
    previous: RangeProfile,
    prior_mean: Float[Array, "3"],
    prior_cov: Float[Array, "3 3"],
    *,
    sensor: AbstractSensorModel,
    lattice_shape: LatticeShape,
    params: MatchParameters | None = None,
    throw: bool = True,
) -> MatchSolution:
    r"""`scan_match` in both directions, averaged (see the module docstring).

    Args:
        current: profile $D_t$ `(M,)`, as for `scan_match`.
        previous: profile $D_{t-i}$ `(M,)` on the same bearing grid.
        prior_mean: `(3,)` prior of the current frame in the previous one.
        prior_cov: `(3, 3)` its covariance; the backward match starts from
            $\ominus\mu$ with $J\Sigma J^T$.
        sensor: the sensor model.
        lattice_shape: static lattice shape, used in both directions.
        params: `MatchParameters`.
        throw: raise where both directions are flagged.

    Returns:
        A `MatchSolution` whose `mean`, `covariance` and `result` are the symmetric ones; its
        lattice fields (`diff`, `response`, `best_pose`, `likelihood_covariance`, …) are the
        forward match's.
    """
    check_profiles(current, previous, batched=False)
    prior_mean, prior_cov = check_prior(prior_mean, prior_cov)  # before inverting the prior
    back_mean, back_cov = _inverted(prior_mean, prior_cov)
    stack = lambda a, b: jax.tree.map(lambda x, y: jnp.stack([x, y]), a, b)  # noqa: E731
    both = jax.vmap(
        lambda c, p, mu, cv: scan_match(c, p, mu, cv, sensor=sensor, lattice_shape=lattice_shape,
                                        params=params, throw=False)  # fmt: skip
    )(stack(current, previous), stack(previous, current), jnp.stack([prior_mean, back_mean]),
      jnp.stack([prior_cov, back_cov]))  # fmt: skip
    forward = jax.tree.map(lambda x: x[0], both)
    f_mean, f_cov = both.mean[0], both.covariance[0]
    b_mean, b_cov = _inverted(both.mean[1], both.covariance[1])
    # b_mean is wrapped; put its θ next to the forward one's (unwrapped) θ
    b_mean = b_mean.at[2].set(f_mean[2] + wrap_angle(b_mean[2] - f_mean[2]))
    delta = se2_between(f_mean, b_mean)
    c, s = jnp.cos(f_mean[2]), jnp.sin(f_mean[2])
    half = 0.5 * delta
    mid = jnp.stack([f_mean[0] + c * half[0] - s * half[1],
                     f_mean[1] + s * half[0] + c * half[1],
                     f_mean[2] + half[2]])  # fmt: skip
    f_ok = result_index(both.result)[0] == result_index(RESULTS.successful)
    b_ok = result_index(both.result)[1] == result_index(RESULTS.successful)
    mean = jnp.where(f_ok & b_ok, mid, jnp.where(b_ok, b_mean, f_mean))
    cov = jnp.where(f_ok & b_ok, 0.5 * (f_cov + b_cov), jnp.where(b_ok, b_cov, f_cov))
    code = RESULTS.where(f_ok | ~b_ok, forward.result, RESULTS.successful)
    out = eqx.tree_at(lambda r: (r.mean, r.covariance, r.result), forward, (mean, cov, code))
    if throw:
        out = out.result.error_if(out, out.result != RESULTS.successful)
    return out
