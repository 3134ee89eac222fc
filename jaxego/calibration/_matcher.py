r"""Tuning the scan matcher's parameters by gradient-based minimisation of a real loss.

The loss is the negative log-likelihood of the true motions under the matcher's own Gaussian
(mean and covariance), over scan pairs whose relative pose is known — simulated pairs, or a
user's pairs with ground truth:

$$\mathcal L = \frac1N \sum_i \tfrac12 e_i^T \Sigma_{p,i}^{-1} e_i + \tfrac12 \log\det\Sigma_{p,i},
\qquad e_i = p_i - x_i \ (\theta \text{ wrapped}).$$

It rewards accurate matches *and* covariances that describe their errors: too confident a
response is punished by the first term, too timid by the second. Every traced parameter of
the matcher enters it differentiably (κ, the χ² level, the clip softness, the covariance
scale, and the sensor's σ), so `tune_matcher` minimises it with optimistix's BFGS over
unconstrained coordinates: log for the positive parameters, logit for the χ² level.
Flagged matches (`result != successful`) are left out of the mean.

This generalises `calibrate_kappa` (one parameter, bisection on the NEES) to several
parameters at once. κ and σ are nearly redundant on the χ²-clipped Diff (σ rescales the
differences that κ weighs; only the clip tells them apart), so tune one of them unless the
data decide both.
"""

import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.sharding import Mesh
from jaxtyping import Array, Bool, Float, Int

from .._angles import wrap_angle
from .._compiled import compiled
from .._results import RESULTS
from .._sharding import map_trials_sharded, pad_trials
from ..scan_matching import LatticeShape, MatchParameters, scan_match
from ..scan_matching._lattice import _check_psd
from ..sensors import AbstractSensorModel, RangeProfile

#: tunable names → their constraint ("positive" or "unit" interval); "sigma" is the sensor's
TUNABLE_FIELDS = {
    "kappa": "positive",
    "chi2_level": "unit",
    "clip_softness": "positive",
    "covariance_scale": "positive",
    "sigma": "positive",
}


class MatcherTuning(eqx.Module):
    """Result of `tune_matcher`.

    Attributes:
        params: the tuned `MatchParameters` (untuned fields as given).
        sensor: the sensor model, with the tuned σ if `"sigma"` was tuned.
        values: `(F,)` tuned values of `fields`, in their order.
        initial_loss, final_loss: the mean NLL at the start and at the tuned parameters.
        num_matched: pairs whose match succeeded at the tuned parameters (the loss's N).
        num_steps: BFGS steps taken.
        result: the `RESULTS` code of the BFGS solve (`successful`, or e.g.
            `max_steps_reached`).
    """

    params: MatchParameters
    sensor: AbstractSensorModel
    values: Float[Array, " F"]
    initial_loss: Float[Array, ""]
    final_loss: Float[Array, ""]
    num_matched: Int[Array, ""]
    num_steps: Int[Array, ""]
    result: RESULTS
    fields: tuple[str, ...] = eqx.field(static=True)


def gaussian_nll(covariance: Float[Array, "3 3"], error: Float[Array, "3"]) -> Float[Array, ""]:
    r"""$\tfrac12 e^T\Sigma^{-1}e + \tfrac12\log\det\Sigma$ (no $2\pi$ constant)."""
    return (
        0.5 * error @ jnp.linalg.solve(covariance, error) + 0.5 * jnp.linalg.slogdet(covariance)[1]
    )


#: pairs a loss evaluation matches at once (`matcher_nll`'s `batch_size`)
PAIRS_PER_BATCH = 4


@compiled
def matcher_nll(
    current: RangeProfile,
    previous: RangeProfile,
    prior_mean: Float[Array, "N 3"],
    prior_cov: Float[Array, "N 3 3"],
    truth: Float[Array, "N 3"],
    *,
    sensor: AbstractSensorModel,
    lattice_shape: LatticeShape,
    params: MatchParameters,
    mesh: Mesh | None = None,
    batch_size: int | None = PAIRS_PER_BATCH,
) -> tuple[Float[Array, ""], Bool[Array, " N"]]:
    """Mean NLL of `truth` under `scan_match`'s Gaussians over N pairs, and which matched.

    Args:
        current, previous: `RangeProfile`s with values `(N, M)` on one bearing grid.
        prior_mean, prior_cov: `(N, 3)`, `(N, 3, 3)` priors (pose of the current frame in the
            previous one, as for `scan_match`).
        truth: `(N, 3)` true relative poses.
        sensor, lattice_shape, params: as for `scan_match` (traced fields differentiable).
        mesh: `None`, or a `trial_mesh` to split the pairs over its devices.
        batch_size: pairs matched at once (static). Each batch is recomputed in the
            backward pass (`jax.checkpoint`), so a gradient holds the intermediates of one
            batch, not of every pair; `None` matches all pairs at once (memory grows with N).

    Returns:
        `(loss, matched)`: the mean over successful matches with a finite truth (0 if none)
        and `(N,)` bool.

    Raises:
        ValueError: shapes that do not match, or no pairs.
    """

    _check_pairs(current, previous, prior_mean, prior_cov, truth)

    def one(pair, sensor, params):
        cur, prev, mean, cov, x = pair
        r = scan_match(cur, prev, mean, cov, sensor=sensor, lattice_shape=lattice_shape,
                       params=params, throw=False)  # fmt: skip
        finite = jnp.all(jnp.isfinite(x))
        e = r.mean - jnp.where(finite, x, r.mean)
        ok = (r.result == RESULTS.successful) & finite
        # a flagged match carries the prior (finite): its NLL is computed and masked
        return gaussian_nll(r.covariance, e.at[2].set(wrap_angle(e[2]))), ok

    if batch_size is not None and not (isinstance(batch_size, int) and batch_size >= 1):
        raise ValueError(f"batch_size must be a positive int or None, got {batch_size!r}")
    pairs = (current, previous, prior_mean, prior_cov, truth)
    if batch_size is None:
        nll, ok = map_trials_sharded(one, pairs, sensor, params, mesh=mesh, vectorize=True)
    else:
        # whole batches only (the last pair repeated, its copies dropped): `lax.map`'s
        # remainder path, a second vmapped copy of the match, is avoided
        n = current.values.shape[0]
        whole = batch_size * (1 if mesh is None else mesh.devices.size)
        padded = pad_trials(pairs, n, -(-n // whole) * whole)
        nll, ok = map_trials_sharded(jax.checkpoint(one), padded, sensor, params, mesh=mesh,
                                     batch_size=batch_size)  # fmt: skip
        nll, ok = nll[:n], ok[:n]
    count = jnp.sum(ok)
    return jnp.sum(jnp.where(ok, nll, 0.0)) / jnp.maximum(count, 1).astype(nll.dtype), ok


def _check_pairs(current, previous, prior_mean, prior_cov, truth) -> int:
    """Static checks: N pairs of `(N, M)` profiles, `(N, 3)` priors and truths; returns N."""
    for name, p in (("current", current), ("previous", previous)):
        if not isinstance(p, RangeProfile) or p.values.ndim != 2:
            raise ValueError(f"{name} must be a RangeProfile of shape (num_pairs, num_bearings)")
    n = current.values.shape[0]
    if n == 0:
        raise ValueError("matcher tuning needs at least one scan pair, got 0")
    given = {"previous": previous.values.shape[:1], "prior_mean": np.shape(prior_mean),
             "prior_cov": np.shape(prior_cov), "truth": np.shape(truth)}  # fmt: skip
    wanted = {"previous": (n,), "prior_mean": (n, 3), "prior_cov": (n, 3, 3), "truth": (n, 3)}
    for name, shape in wanted.items():
        if tuple(given[name]) != shape:
            raise ValueError(f"{name} must have shape {shape} for {n} pairs, got {given[name]}")
    return n


def _check_pair_values(prior_mean, prior_cov, truth) -> None:
    """Value checks of concrete inputs (the host boundary of `tune_matcher`)."""
    arrays = {"prior_mean": prior_mean, "prior_cov": prior_cov, "truth": truth}
    if any(isinstance(x, jax.core.Tracer) for x in arrays.values()):
        return  # traced: flagged inside (a match with a bad prior or truth is left out)
    for name, x in arrays.items():
        if not np.all(np.isfinite(np.asarray(x))):
            raise ValueError(f"{name} must be finite")
    _check_psd(np.asarray(prior_cov, np.float64))


def _initial_values(fields, params, sensor) -> list[float]:
    values = []
    for name in fields:
        if name not in TUNABLE_FIELDS:
            raise ValueError(f"cannot tune {name!r}: tunable fields are {sorted(TUNABLE_FIELDS)}")
        if name == "sigma" and not hasattr(sensor, "sigma"):
            raise ValueError(f"{type(sensor).__name__} has no sigma to tune")
        raw = getattr(sensor if name == "sigma" else params, name)
        if isinstance(raw, jax.core.Tracer):
            raise ValueError(f"{name} must be concrete to start the tuning (it is traced)")
        v = float(np.asarray(raw))
        if TUNABLE_FIELDS[name] == "positive" and not (v > 0 and math.isfinite(v)):
            raise ValueError(f"{name} must start positive and finite to be tuned, got {v}")
        if TUNABLE_FIELDS[name] == "unit" and not 0 < v < 1:
            raise ValueError(f"{name} must start inside (0, 1) to be tuned, got {v}")
        values.append(v)
    return values


def _to_unconstrained(name, v):
    return math.log(v) if TUNABLE_FIELDS[name] == "positive" else math.log(v / (1.0 - v))


def _from_unconstrained(names, z):
    return [jnp.exp(z[i]) if TUNABLE_FIELDS[n] == "positive" else jax.nn.sigmoid(z[i])
            for i, n in enumerate(names)]  # fmt: skip


def _with_values(names, values, params, sensor):
    for name, v in zip(names, values):
        if name == "sigma":
            sensor = eqx.tree_at(lambda s: s.sigma, sensor, v)
        else:
            params = eqx.tree_at(lambda p, n=name: getattr(p, n), params, v)
    return params, sensor


def tune_matcher(
    current: RangeProfile,
    previous: RangeProfile,
    prior_mean: Float[Array, "N 3"],
    prior_cov: Float[Array, "N 3 3"],
    truth: Float[Array, "N 3"],
    *,
    sensor: AbstractSensorModel,
    lattice_shape: LatticeShape,
    params: MatchParameters | None = None,
    fields: Sequence[str] = ("kappa", "chi2_level"),
    grid_points: int = 3,
    grid_spread: float = 1.5,
    max_steps: int = 40,
    rtol: float = 1e-5,
    atol: float = 1e-5,
    mesh: Mesh | None = None,
    batch_size: int | None = PAIRS_PER_BATCH,
) -> MatcherTuning:
    """Tune `fields` of the matcher by minimising `matcher_nll` over N pairs with the truth.

    One compiled program. The loss is not convex: the lattice quantises the response, and κ
    trades off against the clip, so a local search from a poor start can stop in a poor
    basin. So the loss is first evaluated on a grid of `grid_points` per field around the
    start (± `grid_spread` in the unconstrained coordinates: κ × or ÷ e^1.5 ≈ 4.5, the logit
    of ℓ ± 1.5), and optimistix BFGS (`rtol`, `atol` on those coordinates) runs from the
    best grid point, with gradients through `scan_match` — the predicted views, the clipped
    Diff, the response and its moments. Start from `params` (default `MatchParameters()`)
    and `sensor`.

    Args:
        current, previous, prior_mean, prior_cov, truth: the pairs, as for `matcher_nll`.
        sensor, lattice_shape: as for `scan_match` (the lattice shape stays fixed).
        params: the starting parameters; static fields (rules, refinement) are kept.
        fields: names from `TUNABLE_FIELDS` (`"sigma"` is the sensor's σ).
        grid_points: odd number of grid points per field (1: BFGS from the start itself);
            the grid has `grid_points ** len(fields)` points.
        grid_spread: half-width of the grid in the unconstrained coordinates.
        max_steps: BFGS step cap (the last iterate is returned, flagged in `result`).
        rtol, atol: BFGS tolerances on the unconstrained coordinates.
        mesh: `None`, or a `trial_mesh`: every loss evaluation splits the pairs over its
            devices (the same tuning to rounding).
        batch_size: pairs matched at once in each loss evaluation (`matcher_nll`): the
            memory of a gradient is that of one batch.

    Returns:
        `MatcherTuning`.

    Raises:
        ValueError: unknown or repeated fields, a starting value outside its domain, no
            pairs, shapes that do not match, non-finite priors or truths, or a prior
            covariance that is not symmetric PSD.
    """
    params = MatchParameters() if params is None else params
    fields = tuple(fields)
    if not fields or len(set(fields)) != len(fields):
        raise ValueError(f"fields must name distinct tunable parameters, got {fields}")
    if not isinstance(grid_points, int) or grid_points < 1 or grid_points % 2 == 0:
        raise ValueError(f"grid_points must be an odd positive int, got {grid_points!r}")
    if not grid_spread > 0:
        raise ValueError(f"grid_spread must be positive, got {grid_spread}")
    _check_pairs(current, previous, prior_mean, prior_cov, truth)
    _check_pair_values(prior_mean, prior_cov, truth)
    start = _initial_values(fields, params, sensor)
    dtype = jnp.result_type(current.values.dtype, jnp.asarray(prior_mean).dtype)
    z0 = np.asarray([_to_unconstrained(n, v) for n, v in zip(fields, start)])
    axis = np.linspace(-grid_spread, grid_spread, grid_points) if grid_points > 1 else [0.0]
    corners = np.meshgrid(*[axis] * len(fields), indexing="ij")
    offsets = np.stack(corners, axis=-1).reshape(-1, len(fields))
    # the grid's centre (flat index (G - 1) / 2 of an odd, symmetric grid) is the start itself
    grid = jnp.asarray(z0 + offsets, dtype)
    data = (current, previous, jnp.asarray(prior_mean), jnp.asarray(prior_cov),
            jnp.asarray(truth))  # fmt: skip
    settings = dict(max_steps=max_steps, rtol=rtol, atol=atol, mesh=mesh, batch_size=batch_size)
    return _tune(grid, data, params, sensor, fields=fields, lattice_shape=lattice_shape,
                 **settings)  # fmt: skip


@compiled
def _tune(grid, data, params, sensor, *, fields, lattice_shape, max_steps, rtol, atol, mesh,
          batch_size):  # fmt: skip
    def loss(z, data):
        p, s = _with_values(fields, _from_unconstrained(fields, z), params, sensor)
        return matcher_nll(*data, sensor=s, lattice_shape=lattice_shape, params=p, mesh=mesh,
                           batch_size=batch_size)[0]  # fmt: skip

    grid_loss = jax.lax.map(lambda z: loss(z, data), grid)
    seed = grid[jnp.argmin(grid_loss)]
    sol = optx.minimise(loss, optx.BFGS(rtol=rtol, atol=atol), seed, args=data,
                        max_steps=max_steps, throw=False)  # fmt: skip
    values = _from_unconstrained(fields, sol.value)
    p, s = _with_values(fields, values, params, sensor)
    final, matched = matcher_nll(*data, sensor=s, lattice_shape=lattice_shape, params=p,
                                 mesh=mesh, batch_size=batch_size)  # fmt: skip
    return MatcherTuning(
        params=p,
        sensor=s,
        values=jnp.stack(values),
        initial_loss=grid_loss[(grid.shape[0] - 1) // 2],
        final_loss=final,
        num_matched=jnp.sum(matched),
        num_steps=sol.stats["num_steps"],
        result=RESULTS.promote(sol.result),
        fields=fields,
    )
