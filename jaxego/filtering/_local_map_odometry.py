r"""One step of sequential scan-to-local-map odometry with failure handling (beyond paper A).

The current scan is matched once, against a local map — the last scans fused into one range
profile at their estimated poses (`scan_matching.fused_reference`) — with the odometry as the
prior. What the match says about itself decides what the step does (`ACTIONS`):

- **Truth outside the lattice.** A match whose response sits on the lattice's rim (more
  than `max_edge_mass` of it there, flagged `lattice_edge` or not) is repeated on wider
  lattices (`_rematch.rematch`: re-centred on the response's best cell, the prior
  covariance `growth` times larger a level, up to `max_rematches` levels, the last
  searching at least ±45°; `"rematched"`). A heading error in the odometry, a logging gap
  or a slip is recovered this way, not clipped. A re-match is kept only where its view overlaps the
  scan (see `rematch`); otherwise the step takes the odometry (`"odometry"`).
- **No agreement, too little data.** A match flagged for any other reason (the profiles
  disagree at the estimate, too few bearings, no candidate) is skipped: the odometry is the
  step's motion (`"odometry"`).
- **Degenerate directions.** In a corridor the match constrains the motion across the walls
  and the heading but not along the corridor, where its response is as wide as the lattice.
  Whitened by the odometry's covariance Σ, the likelihood's covariance (the match's before
  its split-sample calibration) has eigenvalues $\lambda_i$; where $\lambda_i \ge 1$ the
  match knows that direction no better than the odometry, and the odometry's value and
  variance are used there (`"fused"`). Elsewhere the match is used alone: odometry errors
  are correlated over time (slip, a miscalibrated wheel), so fusing them where the scans
  constrain the motion would accumulate their bias. After a re-match the odometry has
  been shown wrong, and none of it is fused.
- **A featureless corridor.** The response need not show the missing direction: its
  clipped energy is noisy along a flat valley, so it can have a sharp, random peak there,
  and a corridor's steps would come out with a random or zero motion along it. So the
  scan's own surfaces are asked too (`scan_matching.surface_information`, the Fisher
  information $F$ of its fitted normals): where the weaker principal direction $v$ of $F$'s
  position block holds less than `CORRIDOR_ANISOTROPY` of the stronger one's information
  and less than `INFORMATION_MARGIN` times the odometry's along $v$
  ($v^T F v < m\, v^T \Sigma^{-1} v$), the scan is a corridor: $v$ is declared
  unconstrained (`fuse_degenerate(unconstrained=v)`) and takes the odometry, after a
  re-match too (the re-match of a corridor is set off by the flat valley's rim mass, and
  its peak along the valley is as random). On a cluttered scene the ratio stays far above
  the threshold, so nothing changes there.

The estimated motion is composed onto the newest map scan's pose; the map is then renewed
with the current scan.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .._angles import wrap_angle
from .._results import RESULTS
from ..scan_matching import MatchSolution, scan_match, surface_information
from ._rematch import REMATCH_GROWTH, REMATCH_LEVELS, rematch

#: what a step did with its match, by code (`EgoMotionSolution.actions`)
ACTIONS = ("matched", "fused", "rematched", "odometry")
#: the corridor test's margin: the scans constrain a direction only where their Fisher
#: information there is at least this many times the odometry's (the information
#: counts every reading as independent and comes from fitted normals, whose errors shared
#: by neighbouring readings it cannot average out: a simulated corridor's spurious
#: information along it reaches a few times the prior's)
INFORMATION_MARGIN = 10.0
#: a scan is a corridor where its surfaces' weaker position direction holds less than this
#: share of the stronger one's information (in simulation every scan of a two-wall corridor
#: is below 1e-3, 87 % below 1e-4, and every scan of the cluttered study room's loop above
#: 0.08; the threshold is the corridor's end of that gap, so it fires as rarely as it can)
CORRIDOR_ANISOTROPY = 1e-3
MATCHED, FUSED, REMATCHED, ODOMETRY = range(4)


class LocalMapStep(eqx.Module):
    """The outcome of one step: the motion estimate and what happened.

    Attributes:
        motion: `(3,)` the scan's motion from the newest map scan (its frame).
        covariance: `(3, 3)` its covariance.
        match: the final `MatchSolution`.
        action: `ACTIONS` code.
        rematches: how many wider lattices were matched.
        degenerate_directions: directions taken from the odometry (0–3).
        innovation_nis: $(m - \\mu)^T (C + \\Sigma)^{-1} (m - \\mu)$ of the match against the
            odometry prior (0 when the match was skipped).
    """

    motion: Float[Array, "3"]
    covariance: Float[Array, "3 3"]
    match: MatchSolution
    action: Int[Array, ""]
    rematches: Int[Array, ""]
    degenerate_directions: Int[Array, ""]
    innovation_nis: Float[Array, ""]


def fuse_degenerate(
    mean: Float[Array, "3"],
    cov: Float[Array, "3 3"],
    prior_mean: Float[Array, "3"],
    prior_cov: Float[Array, "3 3"],
    *,
    decision_cov: Float[Array, "3 3"] | None = None,
    unconstrained: Float[Array, "3"] | None = None,
) -> tuple[Float[Array, "3"], Float[Array, "3 3"], Int[Array, ""]]:
    r"""The match `(mean, cov)` with the prior's value and variance in the directions where
    the match is no more certain than the prior (module docs).

    The directions are the eigenvectors of `decision_cov` (default `cov`) whitened by the
    prior's covariance $LL^T$; those with eigenvalue $\ge 1$ take the prior. With
    `unconstrained`, a direction $v$ `(3,)` known to be unconstrained (a corridor's axis,
    `corridor_axis`; the zero vector for none), $v$ whitened ($L^{-1}v$) is given a whitened
    variance of $10^3$ in the decision, so it takes the prior whatever the match says. The
    covariance is
    `cov` (whitened) projected onto the kept directions plus the prior's (identity, whitened)
    on the others. Returns `(mean, cov, number of directions replaced)`. The eigenvectors are
    held fixed for differentiation (`stop_gradient`), so gradients stay finite at repeated
    eigenvalues.
    """
    dtype = mean.dtype
    eps = jnp.finfo(dtype).eps
    scale = jnp.trace(prior_cov) / 3 + jnp.finfo(dtype).tiny
    chol = jnp.linalg.cholesky(prior_cov + eps * scale * jnp.eye(3, dtype=dtype))
    solve = lambda b: jax.scipy.linalg.solve_triangular(chol, b, lower=True)  # noqa: E731
    white = lambda c: 0.5 * (solve(solve(c).T) + solve(solve(c).T).T)  # noqa: E731
    decide = white(cov if decision_cov is None else decision_cov)
    if unconstrained is not None:
        u = solve(jnp.asarray(unconstrained, dtype)[:, None])[:, 0]
        n2 = u @ u
        u = u / jnp.sqrt(jnp.where(n2 > 0, n2, 1.0))  # zero: no direction
        decide = decide + 1e3 * jnp.outer(u, u)
    _, vec = jnp.linalg.eigh(jax.lax.stop_gradient(decide))
    lam = jnp.einsum("ij,ik,kj->j", vec, decide, vec)
    keep = lam < 1.0
    d = mean - prior_mean
    d = d.at[2].set(wrap_angle(d[2]))
    y = vec.T @ solve(d[:, None])[:, 0]
    y = jnp.where(keep, y, 0.0)
    kept = (vec * keep.astype(dtype)) @ vec.T
    out = kept @ white(cov) @ kept + (jnp.eye(3, dtype=dtype) - kept)
    fused_mean = prior_mean + chol @ (vec @ y)
    fused_cov = chol @ out @ chol.T
    return fused_mean, 0.5 * (fused_cov + fused_cov.T), jnp.sum(~keep).astype(jnp.int32)


def corridor_axis(
    current, prior_cov: Float[Array, "3 3"], *, sensor, params, theta=0.0
) -> tuple[Float[Array, "3"], Bool[Array, ""]]:
    r"""The corridor test of a scan (module docs): `(v, is_corridor)`, $v$ `(3,)` the weaker
    principal position direction of the scan's surface information (`surface_information`
    at heading `theta`, held fixed for differentiation), with a zero θ entry, and whether it
    holds less than `CORRIDOR_ANISOTROPY` of the stronger one's information and less than
    `INFORMATION_MARGIN` times the prior's ($v^T \Sigma^{-1} v$, `prior_cov` $\Sigma$)."""
    info = jax.lax.stop_gradient(surface_information(current, sensor=sensor, params=params,
                                                     theta=theta))  # fmt: skip
    w, vec = jnp.linalg.eigh(info[:2, :2])
    axis = jnp.concatenate([vec[:, 0], jnp.zeros((1,), vec.dtype)])
    prior_info = axis @ jnp.linalg.solve(jax.lax.stop_gradient(prior_cov), axis)
    corridor = (w[0] < CORRIDOR_ANISOTROPY * w[1]) & (w[0] < INFORMATION_MARGIN * prior_info)
    return axis, corridor


def local_map_step(
    current,
    reference,
    prior_mean: Float[Array, "3"],
    prior_cov: Float[Array, "3 3"],
    *,
    sensor,
    lattice_shape,
    params,
    max_rematches: int = REMATCH_LEVELS,
    growth: float = REMATCH_GROWTH,
) -> LocalMapStep:
    """Match `current` against the map `reference` and decide (module docs).

    Args:
        current, reference: `RangeProfile`s `(M,)` on one grid (the map in the newest map
            scan's frame).
        prior_mean, prior_cov: the odometry's motion from the newest map scan and its
            covariance.
        sensor, lattice_shape, params: as `scan_match`.
        max_rematches: static, wider lattices tried after a `lattice_edge` flag.
        growth: the prior covariance's factor per re-match.
    """
    first = scan_match(current, reference, prior_mean, prior_cov, lattice_shape=lattice_shape,
                       sensor=sensor, params=params, throw=False)  # fmt: skip
    res, rematches, kept = rematch(current, reference, first, prior_mean, prior_cov,
                                   sensor=sensor, lattice_shape=lattice_shape, params=params,
                                   levels=max_rematches, growth=growth, on_rim_mass=True,
                                   reach_step=False)  # fmt: skip
    ok = (res.result == RESULTS.successful) & ((rematches == 0) | kept)
    # whether the data constrain a direction is the likelihood's shape, before the split
    # calibration, and the surfaces' corridor test; after a re-match the odometry was wrong,
    # and none of it is fused, but along a corridor
    axis, corridor = corridor_axis(current, prior_cov, sensor=sensor, params=params,
                                   theta=res.mean[2])  # fmt: skip
    fused, fused_cov, n_degenerate = fuse_degenerate(
        res.mean, res.covariance, prior_mean, prior_cov, decision_cov=res.likelihood_covariance,
        unconstrained=jnp.where(corridor, axis, 0.0))  # fmt: skip
    plain = (rematches > 0) & ~corridor
    fused = jnp.where(plain, res.mean, fused)
    fused_cov = jnp.where(plain, res.covariance, fused_cov)
    n_degenerate = jnp.where(plain, 0, n_degenerate)
    d = res.mean - prior_mean
    d = d.at[2].set(wrap_angle(d[2]))
    nis = d @ jnp.linalg.solve(res.covariance + prior_cov, d)
    action = jnp.where(
        ~ok, ODOMETRY, jnp.where(rematches > 0, REMATCHED, jnp.where(n_degenerate > 0, FUSED,
                                                                     MATCHED))
    )  # fmt: skip
    return LocalMapStep(
        motion=jnp.where(ok, fused, prior_mean),
        covariance=jnp.where(ok, fused_cov, prior_cov),
        match=res,
        action=action.astype(jnp.int32),
        rematches=rematches,
        degenerate_directions=jnp.where(ok, n_degenerate, 0),
        innovation_nis=jnp.where(ok, nis, 0.0),
    )
