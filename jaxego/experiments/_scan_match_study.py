r"""Accuracy and consistency of the range-profile scan matcher (paper A §III).

One vmapped kernel runs many simulated scan pairs of a `ScanScene` and reports the error, the
estimated standard deviations and the NEES $e^T\Sigma_p^{-1}e$ (3 dof) of `scan_match`.

**Choosing κ.** The paper fixes $\kappa = 1$ on the *mean* Diff, which makes the response
(and so the covariance) depend on the number of bearings rather than on the data's
information. jaxego's documented rule is the `"likelihood"` scaling
$\kappa_{eff} = \kappa N / 2$ — with $\kappa = 1$ the response is the likelihood of
independent $\chi^2(1)$ differences — and κ is then *calibrated* per environment: the value
for which the median NEES over an independent calibration set equals the $\chi^2(3)$ median
2.366 (bisection on $\log\kappa$; `calibrate_kappa`; the median is robust to the few pairs
whose truth falls off the lattice, which make a mean-based κ vary between sets). κ < 1 absorbs what the independence assumption misses
(correlated bearings, prediction and quantisation errors). Studies report both the paper's
choice and the calibrated one.
"""

import functools
import math
import time
import zlib

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jax.sharding import Mesh
from jaxtyping import Array, Float, Int, PRNGKeyArray

from .._angles import wrap_angle
from .._custom_types import PRNGKeys
from .._results import result_index
from .._sharding import map_trials_sharded
from ..calibration._matcher import gaussian_nll
from ..scan_matching import (
    LatticeDiff,
    LatticeShape,
    MatchParameters,
    match_response,
    plan_lattice,
    scan_match,
    scan_match_diff,
)
from ..sim import ScanScene, simulate_scan_pair

#: χ²(3) 95 % quantile (coverage of the 3D error ellipsoid)
CHI2_3_95 = 7.814727903251178
#: χ²(3) median
CHI2_3_MEDIAN = 2.365973884375338


class MatchTrials(eqx.Module):
    """Per-trial results (leading axis: trial)."""

    error: Float[Array, "*num_trials 3"]  # estimate - truth (θ wrapped)
    std: Float[Array, "*num_trials 3"]  # sqrt(diag(covariance))
    nees: Float[Array, "*num_trials"]
    result: Int[Array, "*num_trials"]  # RESULTS code index


def _solve3(a, b):
    return jnp.linalg.solve(a, b)


def _match_pair(key, scene: ScanScene, shape: LatticeShape, params: MatchParameters):
    """Simulate one pair of `scene` and match it: `(MatchSolution, error)`, θ error wrapped."""
    pair = simulate_scan_pair(key, scene)
    r = scan_match(
        pair.current, pair.previous, pair.prior_mean, pair.prior_cov, sensor=scene.sensor,
        lattice_shape=shape, params=params, throw=False,
    )  # fmt: skip
    return r, _pose_error(r.mean, pair.truth)


def _pose_error(mean, truth):
    e = mean - truth
    return e.at[2].set(wrap_angle(e[2]))


def match_trials(
    keys: PRNGKeys, scene: ScanScene, shape: LatticeShape, params: MatchParameters,
    mesh: Mesh | None = None,
) -> MatchTrials:  # fmt: skip
    """Run `scan_match` on one simulated pair per key (vmapped, compiled calls).

    Without refinement passes the trials are two compiled calls: the κ-independent lattice
    evaluation (`trial_diffs`) and the response under `params` (`trials_from_diffs`), which
    `calibrate_kappa` reuses for every κ it tries. With them, one call of `scan_match`.

    Args:
        keys: `(N,)` PRNG keys.
        scene: the scene (traced).
        shape: static lattice shape.
        params: matcher parameters (traced fields may differ between calls without
            recompiling).
        mesh: `None`, or a `trial_mesh` to split the trials over its devices.

    Returns:
        `MatchTrials`.
    """
    if params.refinement_passes:
        return _refined_match_trials(keys, scene, shape, params, mesh)
    return trials_from_diffs(trial_diffs(keys, scene, shape, params, mesh), params.kappa)


class TrialDiffs(eqx.Module):
    """Per-trial evaluated lattices and truths (leading axis: trial), from `trial_diffs`."""

    diffs: LatticeDiff
    truth: Float[Array, "*num_trials 3"]


@functools.partial(jax.jit, static_argnames=("shape", "mesh"))
def trial_diffs(
    keys: PRNGKeys, scene: ScanScene, shape: LatticeShape, params: MatchParameters,
    mesh: Mesh | None = None,
) -> TrialDiffs:  # fmt: skip
    """Simulate one pair per key and evaluate its lattice (`scan_match_diff`; no refinement
    passes): everything of `match_trials` that does not depend on κ.

    The pairs are mapped one at a time (`lax.map`): each lattice is vectorised over its
    positions already, and on a CPU the map runs as fast as `vmap` or faster, with the same
    Diff lattices. With a `mesh` the keys are split over its devices."""

    def one(key, scene, params):
        pair = simulate_scan_pair(key, scene)
        d = scan_match_diff(
            pair.current, pair.previous, pair.prior_mean, pair.prior_cov, sensor=scene.sensor,
            lattice_shape=shape, params=params,
        )  # fmt: skip
        return TrialDiffs(d, pair.truth)

    return map_trials_sharded(one, keys, scene, params, mesh=mesh)


@jax.jit
def trials_from_diffs(evaluated: TrialDiffs, kappa: Float[Array, ""] | float) -> MatchTrials:
    """`MatchTrials` of evaluated lattices under κ = `kappa` (one vmapped call; every other
    setting is that of `trial_diffs`)."""

    def one(d, truth):
        r = match_response(d, kappa, throw=False)
        return _trial_metrics(r, _pose_error(r.mean, truth))

    return jax.vmap(one)(evaluated.diffs, evaluated.truth)


def _trial_metrics(r, e) -> MatchTrials:
    nees = e @ _solve3(r.covariance, e)
    return MatchTrials(e, jnp.sqrt(jnp.diag(r.covariance)), nees, result_index(r.result))


@functools.partial(jax.jit, static_argnames=("shape", "mesh"))
def _refined_match_trials(
    keys: PRNGKeys, scene: ScanScene, shape: LatticeShape, params: MatchParameters,
    mesh: Mesh | None = None,
) -> MatchTrials:  # fmt: skip
    if mesh is None:
        return jax.vmap(lambda key: _trial_metrics(*_match_pair(key, scene, shape, params)))(keys)
    return map_trials_sharded(lambda key, scene, params: _trial_metrics(
        *_match_pair(key, scene, shape, params)), keys, scene, params, mesh=mesh)  # fmt: skip


@functools.partial(jax.jit, static_argnames=("shape",))
def match_nll(
    keys: PRNGKeys, scene: ScanScene, shape: LatticeShape, params: MatchParameters
) -> Float[Array, ""]:
    r"""Mean negative log-likelihood of the true motions under the matcher's Gaussians,
    $\frac1N\sum \tfrac12 e^T\Sigma_p^{-1}e + \tfrac12\log\det\Sigma_p$ (differentiable
    in every traced field of `params` and `scene.sensor`: the loss for tuning κ, the χ²
    level or σ_D by gradient descent; `tune_matcher` minimises the same loss on given
    pairs). Flagged trials are left out."""

    def one(key):
        r, e = _match_pair(key, scene, shape, params)
        return gaussian_nll(r.covariance, e), result_index(r.result) == 0

    nll, ok = jax.vmap(one)(keys)
    return jnp.sum(jnp.where(ok, nll, 0.0)) / jnp.maximum(jnp.sum(ok), 1)


def plan_for_scene(scene: ScanScene, *, n_sigma: float, spacing: float = 50.0) -> LatticeShape:
    """The lattice shape of a scene's prior (host-side)."""
    return plan_lattice(
        np.asarray(scene.prior_cov),
        bearing_step=2 * math.pi / scene.num_bearings,
        spacing=spacing,
        n_sigma=n_sigma,
    )


def calibrate_kappa(
    keys: PRNGKeys,
    scene: ScanScene,
    shape: LatticeShape,
    params: MatchParameters,
    *,
    statistic: str = "mean",
    target: float | None = None,
    bounds: tuple[float, float] = (1e-3, 10.0),
    num_iterations: int = 12,
    mesh: Mesh | None = None,
) -> float:
    """κ for which the mean (or median) NEES over `keys` hits its χ²(3) value (bisection on
    log κ).

    The NEES decreases as κ decreases (a softer response, a larger covariance), so bisection
    is safe; the result is clipped to `bounds`. The trials' lattices are evaluated once
    (`trial_diffs`); each κ then costs only the response (`trials_from_diffs`).
    `statistic="mean"` (target 3) is the definition the NEES test uses, but a few trials
    whose truth falls off the lattice (prior errors beyond `n_sigma`) dominate it and make
    the calibrated κ vary between calibration sets; `"median"` (target 2.366, the χ²(3)
    median) ignores them and is the robust choice.
    """
    if statistic not in ("mean", "median"):
        raise ValueError(f"statistic must be 'mean' or 'median', got {statistic!r}")
    if target is None:
        target = 3.0 if statistic == "mean" else CHI2_3_MEDIAN
    lo, hi = math.log(bounds[0]), math.log(bounds[1])
    reduce = jnp.mean if statistic == "mean" else jnp.median

    # the lattices do not depend on κ: evaluated once, then only the response per κ
    evaluated = None if params.refinement_passes else trial_diffs(keys, scene, shape, params,
                                                                   mesh)  # fmt: skip

    def mean_nees(log_kappa):
        kappa = jnp.asarray(math.exp(log_kappa))
        if evaluated is None:
            p = eqx.tree_at(lambda q: q.kappa, params, kappa)
            return float(reduce(match_trials(keys, scene, shape, p, mesh).nees))
        return float(reduce(trials_from_diffs(evaluated, kappa).nees))

    for _ in range(num_iterations):
        mid = 0.5 * (lo + hi)
        if mean_nees(mid) > target:
            hi = mid
        else:
            lo = mid
    return math.exp(0.5 * (lo + hi))


def recommended_parameters(kappa: float = 1.0) -> MatchParameters:
    """The studies' calibrated-κ matcher: the likelihood κ rule with cell variance, one
    lattice pass and its raw moments, so that κ alone sets the covariance (`calibrate_kappa`
    chooses it); the paper's 200 mm surface gap and no edge or agreement flags."""
    return MatchParameters.paper(kappa=kappa, kappa_rule="likelihood", cell_variance=True)


def summarize_trials(trials: MatchTrials) -> dict:
    """RMSE and mean σ per axis, mean/median NEES, coverage at 95 %, failures."""
    ok = np.asarray(trials.result) == 0
    e, s, n = (np.asarray(x)[ok] for x in (trials.error, trials.std, trials.nees))
    return {
        "trials": int(ok.size),
        "failures": int((~ok).sum()),
        "rmse": np.sqrt(np.mean(e**2, axis=0)).tolist(),
        "mean_std": np.mean(s, axis=0).tolist(),
        "mean_nees": float(np.mean(n)),
        "median_nees": float(np.median(n)),
        "coverage_95": float(np.mean(n <= CHI2_3_95)),
    }


def nees_band(num_trials: int, dof: int = 3, level: float = 0.95) -> tuple[float, float]:
    """Two-sided band of the mean of `num_trials` χ²(dof) NEES values (Wilson–Hilferty)."""
    k = num_trials * dof
    z = {0.95: 1.959963984540054, 0.99: 2.5758293035489004}[level]

    def q(zz):
        return k * (1 - 2 / (9 * k) + zz * math.sqrt(2 / (9 * k))) ** 3 / num_trials

    return q(-z), q(z)


def scan_match_study(
    key: PRNGKeyArray,
    scenes: dict[str, ScanScene],
    *,
    num_trials: int = 200,
    num_calibration: int = 200,
    mesh: Mesh | None = None,
) -> list[dict]:
    """Accuracy and NEES of the matcher in each scene, for four configurations.

    Configurations: the paper's (κ = 1 on the mean Diff, 1σ lattice), the paper's κ on a
    3σ lattice, `recommended_parameters` (likelihood rule, cell variance, 3σ lattice)
    with κ = 1 and with κ calibrated on a separate set of trials, and jaxego's defaults
    (`MatchParameters()` on `plan_lattice`'s default lattice: no calibration).

    With a `mesh` (`trial_mesh`) every configuration's trials are split over its devices;
    the rows are those of the unsharded study to rounding.

    Returns:
        One row (dict) per scene × configuration, with `summarize_trials` fields, κ,
        the lattice shape and the seconds taken.
    """
    LIKELIHOOD = recommended_parameters()
    rows = []
    for name, scene in scenes.items():
        # a stable hash of the name (Python's `hash` of a str changes between processes)
        k_cal, k_test = jr.split(jr.fold_in(key, zlib.crc32(name.encode()) % 2**31))
        cal_keys = jr.split(k_cal, num_calibration)
        test_keys = jr.split(k_test, num_trials)
        default_shape = plan_lattice(np.asarray(scene.prior_cov),
                                     bearing_step=2 * math.pi / scene.num_bearings)  # fmt: skip
        configs = [
            ("paper (κ=1, 1σ lattice)", plan_for_scene(scene, n_sigma=1.0),
             MatchParameters.paper()),
            ("paper κ=1, 3σ lattice", plan_for_scene(scene, n_sigma=3.0),
             MatchParameters.paper()),
            ("likelihood κ=1, 3σ", plan_for_scene(scene, n_sigma=3.0), LIKELIHOOD),
            ("jaxego defaults", default_shape, MatchParameters()),
        ]  # fmt: skip
        for label, shape, params in configs:
            t0 = time.perf_counter()
            trials = jax.block_until_ready(match_trials(test_keys, scene, shape, params, mesh))
            rows.append(
                dict(scene=name, method=label, kappa=float(params.kappa), shape=tuple(shape),
                     seconds=time.perf_counter() - t0, **summarize_trials(trials))
            )  # fmt: skip
        shape = plan_for_scene(scene, n_sigma=3.0)
        params = LIKELIHOOD
        t0 = time.perf_counter()
        kappa = calibrate_kappa(cal_keys, scene, shape, params, statistic="median", mesh=mesh)
        params = eqx.tree_at(lambda q: q.kappa, params, jnp.asarray(kappa))
        trials = jax.block_until_ready(match_trials(test_keys, scene, shape, params, mesh))
        rows.append(
            dict(scene=name, method="likelihood, calibrated κ, 3σ", kappa=kappa,
                 shape=tuple(shape), seconds=time.perf_counter() - t0,
                 **summarize_trials(trials))
        )  # fmt: skip
    return rows


def scan_match_markdown(rows: list[dict], num_trials: int) -> str:
    """Markdown table of `scan_match_study` rows."""
    lo, hi = nees_band(num_trials)
    out = [
        f"Mean NEES 95 % band for {num_trials} trials (3 dof): [{lo:.2f}, {hi:.2f}]",
        "",
        "| scene | method | κ | lattice | RMSE x, y (mm), θ (mrad) | mean σ x, y, θ "
        "| mean NEES | median | 95 % coverage | failures |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        e, s = r["rmse"], r["mean_std"]
        out.append(
            f"| {r['scene']} | {r['method']} | {r['kappa']:.3g} | "
            f"{'×'.join(map(str, r['shape']))} | {e[0]:.1f}, {e[1]:.1f}, {1e3 * e[2]:.1f} | "
            f"{s[0]:.1f}, {s[1]:.1f}, {1e3 * s[2]:.1f} | {r['mean_nees']:.2f} | "
            f"{r['median_nees']:.2f} | {100 * r['coverage_95']:.0f} % | {r['failures']} |"
        )
    return "\n".join(out) + "\n"
