r"""Re-matching on wider lattices when the truth lies outside the planned one.

`scan_match` flags `lattice_edge` when the truth lies beyond the lattice: the odometry prior
is wrong by more than the lattice covers (a slip, a bump, a heading error, a logging gap).
`rematch` then matches again on a lattice re-centred on the response's best cell, with the
prior covariance `growth` times larger and the θ shifts widened alike ($\sqrt{growth}$ a
level), up to `levels` times, while the flag persists. The last level searches at least
±`WIDE_THETA` in θ and (`reach_step`), in x-y, at least the step's own length $|u_{xy}|$
at the lattice's `n_sigma` (a wheel that slips or a robot that bumps loses at most about
the motion it was commanded; a robot standing still needs no x-y widening).

A wide search can also find an alias where the scans barely overlap, so a re-match is
*kept* only where the reference's view from its estimate shares at least half as many
bearings with the current scan as the view from the prior's pose
(`scan_matching.agreement`).
"""

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .._results import RESULTS, result_index
from ..scan_matching import MatchSolution, agreement, scan_match

#: the last re-match searches at least this far in θ either side (rad)
WIDE_THETA = math.pi / 4
#: default number of re-match levels and the prior covariance's factor per level
REMATCH_LEVELS = 2
REMATCH_GROWTH = 4.0


def rematch_lattices(shape, growth: float, bearing_step: float, levels: int) -> list:
    r"""The lattices of the re-matches: the planned shape with its θ shifts widened by
    $\sqrt{growth}$ a level, as the prior's standard deviation grows; the last level covers
    at least ±`WIDE_THETA`."""
    half = (shape.n_theta - 1) // 2
    out = []
    for level in range(1, levels + 1):
        wider = max(half + 1, math.ceil(half * math.sqrt(growth) ** level))
        if level == levels:
            wider = max(wider, math.ceil(WIDE_THETA / bearing_step))
        out.append(dataclasses.replace(shape, n_theta=2 * wider + 1))
    return out


def rematch_covariance(prior_mean, prior_cov, growth: float, level: int, levels: int,
                       n_sigma: float):  # fmt: skip
    r"""The prior covariance of re-match `level` (1-based): `growth**level` times the prior's;
    the last level's x-y part at least $(|u_{xy}| / n_\sigma)^2$ on every axis (module
    docs)."""
    dtype = prior_cov.dtype
    cov = prior_cov * jnp.asarray(growth, dtype) ** level
    if level == levels:
        reach = jnp.sum(prior_mean[:2] ** 2) / jnp.asarray(n_sigma, dtype) ** 2
        cov = cov + jnp.diag(jnp.stack([reach, reach, jnp.zeros((), dtype)]))
    return cov


def _with_estimate(res: MatchSolution, again: MatchSolution) -> MatchSolution:
    """`res` with `again`'s estimate and summary (the planned lattice's per-cell arrays
    stay)."""
    return eqx.tree_at(
        lambda r: (r.mean, r.covariance, r.likelihood_covariance, r.best_pose,
                   r.num_valid_bearings, r.edge_mass, r.inlier_fraction,
                   r.covariance_inflation, r.result),
        res,
        (again.mean, again.covariance, again.likelihood_covariance, again.best_pose,
         again.num_valid_bearings, again.edge_mass, again.inlier_fraction,
         again.covariance_inflation, again.result),
    )  # fmt: skip


def rematch(
    current,
    reference,
    first: MatchSolution,
    prior_mean: Float[Array, "3"],
    prior_cov: Float[Array, "3 3"],
    *,
    sensor,
    lattice_shape,
    params,
    levels: int = REMATCH_LEVELS,
    growth: float = REMATCH_GROWTH,
    on_poor_agreement: bool = False,
    on_rim_mass: bool = False,
    reach_step: bool = True,
) -> tuple[MatchSolution, Int[Array, ""], Bool[Array, ""]]:
    """Re-match `current` against `reference` while `first` (the match on the planned
    lattice, prior `(prior_mean, prior_cov)`) and its successors are flagged `lattice_edge`
    (module docs).

    Args:
        levels: static, the most wider lattices tried (0: none).
        growth: static, the prior covariance's factor per level.
        on_poor_agreement: static, also re-match a match flagged `poor_agreement` (a truth
            far outside the lattice need not pile the response up on its rim; the profiles
            then disagree at the estimate).
        on_rim_mass: static, also re-match any match with more than `max_edge_mass` of its
            response on the rim, flagged or not (the rim rule alone: the local map's).
        reach_step: static, the last level searches at least the step's own length in x-y
            (module docs).

    Returns:
        `(match, rematches, kept)`: the last match, how many re-matches ran, and whether the
        result may replace the prior (true when none ran; else the overlap check).
    """
    kw = dict(sensor=sensor, params=params, throw=False)
    flags = [result_index(RESULTS.lattice_edge)]
    if on_poor_agreement:
        flags.append(result_index(RESULTS.poor_agreement))
    wides = rematch_lattices(lattice_shape, growth, current.bearing_step, levels)

    def wider(i, res):
        last = levels if reach_step else levels + 1  # the step's reach: only on the last
        cov = rematch_covariance(prior_mean, prior_cov, growth, i + 1, last,
                                 lattice_shape.n_sigma)  # fmt: skip
        again = scan_match(current, reference, res.best_pose, cov, lattice_shape=wides[i], **kw)
        return _with_estimate(res, again)

    res, rematches = first, jnp.zeros((), jnp.int32)
    for i in range(levels):  # a branch per level (gradients need fixed steps)
        needed = jnp.isin(result_index(res.result), jnp.asarray(flags))
        if on_rim_mass:
            needed = needed | (res.edge_mass > params.max_edge_mass)
        res = jax.lax.cond(needed, lambda r, i=i: wider(i, r), lambda r: r, res)
        rematches = rematches + needed.astype(jnp.int32)
    # two more predicted views, computed only for a re-matched scan
    fit = dict(sensor=sensor, params=params)
    kept = jax.lax.cond(
        rematches > 0,
        lambda: (2 * agreement(current, reference, res.mean, **fit)[1]
                 >= agreement(current, reference, prior_mean, **fit)[1]),
        lambda: jnp.ones((), bool),
    )  # fmt: skip
    return res, rematches, kept
