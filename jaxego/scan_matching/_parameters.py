r"""Parameters of the range-profile scan matcher (traced where differentiable, static where
they fix shapes or branches).

The defaults need no tuning and no length unit: the response is the likelihood of the
sensor's own noise model ($\kappa = 1$ on the summed clipped differences), refined below the
lattice cells, and its covariance is calibrated on the match itself by split-sample
self-consistency (`covariance="split"`, see `scan_match`). `MatchParameters.paper()` gives
paper A's literal settings (κ = 1 on the *mean* difference, the raw response moments, a
200 mm surface gap), which the paper reproductions use.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ..sensors._models import _as_float
from ._lattice import LatticeShape
from ._search import CoarseToFine, Exhaustive

#: the domain of every traced field: (description, test on an array, value that replaces an
#: out-of-domain one inside `jit`)
TRACED_DOMAINS: dict[str, tuple[str, object, float]] = {
    "kappa": ("finite and > 0", lambda x: jnp.isfinite(x) & (x > 0), 1.0),
    "chi2_level": ("in (0, 1)", lambda x: (x > 0) & (x < 1), 0.99),
    "clip_softness": ("finite and >= 0", lambda x: jnp.isfinite(x) & (x >= 0), 0.0),
    "max_gap": ("finite and >= 0", lambda x: jnp.isfinite(x) & (x >= 0), 0.0),
    "gap_ratio": ("finite and >= 0", lambda x: jnp.isfinite(x) & (x >= 0), 0.1),
    "covariance_scale": ("finite and > 0", lambda x: jnp.isfinite(x) & (x > 0), 1.0),
}

#: the refinement lattice of the defaults: 3 × 3 positions and 5 orientations per pass
DEFAULT_REFINEMENT = LatticeShape(3, 3, 1, 5)
COVARIANCE_MODES = ("split", "response")


class MatchParameters(eqx.Module):
    r"""Parameters of `scan_match` and its baselines.

    Traced (differentiable) fields (domains in `TRACED_DOMAINS`; a concrete value outside its
    domain is refused here, a traced one is flagged `invalid_parameters` by the matcher):
        kappa: response sharpness $\kappa$ (default 1: the likelihood itself).
        chi2_level: level $\ell$ of the $\chi^2(1)$ clip $\tau$ (default 0.99 → 6.63).
        clip_softness: $s$ of the soft clip (0: the paper's hard clip).
        max_gap, gap_ratio: two obstacle points closer than `max_gap` + `gap_ratio` × range
            are one surface, whose holes the predicted view interpolates. `max_gap` is a
            length (default 0: the rule is relative and holds in any unit); `gap_ratio`
            is dimensionless (default 0.1).
        covariance_scale: multiplies the match covariance (default 1; `calibration.
            tune_matcher` fits it on a user's pairs).

    Static fields:
        kappa_rule: `"likelihood"` (default) uses $\exp(-\tfrac\kappa2[\sum_\phi \min(d,
            \tau) + \text{missing}])$, the likelihood of independent clipped $\chi^2(1)$
            differences. `"paper"` uses $\exp(-\kappa\,\mathrm{Diff})$ on the *mean*
            difference (paper A eq. 9).
        covariance: `"split"` (default) calibrates the covariance on the match itself: each
            of `split_classes` interleaved classes of one scan's bearings is matched against
            the whole other scan, in both directions, and the spread of these estimates is
            the covariance, shrunk toward the likelihood's shape (see `scan_match`).
            `"response"` returns the response's moments as they are (paper).
        split_classes: K ≥ 2 interleaved bearing classes of each scan in the split (default
            8; 2K small matches).
        max_edge_mass: a match whose response peaks on the lattice's rim with more than this
            of its mass there, and (with refinement passes) whose refined estimate lies
            beyond the lattice's outermost cells or disagrees with the profiles
            (`min_inlier_fraction`), is flagged `lattice_edge` (default 0.5; 1 never flags).
        min_inlier_fraction: a match where fewer than this fraction of the common bearings
            lie within the χ² clip at the estimate is flagged `poor_agreement` (default
            0.5: a random profile can reach a third at its best pose; 0 never flags).
        min_common_bearings: a candidate needs at least this many common bearings (≥ 1).
        max_hole_bins: widest hole (in bins) the predicted view fills by interpolation.
        cell_variance: add to each predicted variance the first-order effect of the pose
            spread *within* a lattice cell, so that a cell's response stands for the whole
            cell and a coarse lattice still finds a sharp peak (default on; off in the paper).
        refinement_passes: after the first lattice, re-centre a lattice of
            `refinement_shape` on the response's mean and covariance and match again, until
            the response spreads over its cells (no cell holds more than half of it) or this
            many passes are done (default 6), so that the estimate is not quantised to the
            cells: each pass of a collapsed response shrinks the cells to 0.58 of the last.
        refinement_shape: `LatticeShape` of the refinement passes, `n_theta == 1`: its
            `theta_phases` orientations spread over the previous pass's θ uncertainty.
        search: how the first lattice is searched: `Exhaustive()` (default, every cell) or
            `CoarseToFine(...)` (the exhaustive answer to a tolerance from a fraction of the
            cells; see `scan_matching.CoarseToFine`). Refinement and split-sample lattices
            are small and always exhaustive.
        chunk_size: lattice positions evaluated per `lax.map` step (`None`: from the memory
            budget).
        memory_budget_bytes: bound on the kernel's working memory; lattices whose outputs
            alone exceed it are refused at the boundary.
    """

    kappa: Float[Array, ""] = eqx.field(converter=_as_float, default=1.0)
    chi2_level: Float[Array, ""] = eqx.field(converter=_as_float, default=0.99)
    clip_softness: Float[Array, ""] = eqx.field(converter=_as_float, default=0.0)
    max_gap: Float[Array, ""] = eqx.field(converter=_as_float, default=0.0)
    gap_ratio: Float[Array, ""] = eqx.field(converter=_as_float, default=0.1)
    covariance_scale: Float[Array, ""] = eqx.field(converter=_as_float, default=1.0)
    kappa_rule: str = eqx.field(static=True, default="likelihood")
    covariance: str = eqx.field(static=True, default="split")
    split_classes: int = eqx.field(static=True, default=8)
    max_edge_mass: float = eqx.field(static=True, default=0.5)
    min_inlier_fraction: float = eqx.field(static=True, default=0.5)
    min_common_bearings: int = eqx.field(static=True, default=10)
    max_hole_bins: int = eqx.field(static=True, default=8)
    cell_variance: bool = eqx.field(static=True, default=True)
    refinement_passes: int = eqx.field(static=True, default=6)
    refinement_shape: LatticeShape | None = eqx.field(static=True, default=DEFAULT_REFINEMENT)
    search: Exhaustive | CoarseToFine = eqx.field(static=True, default=Exhaustive())
    chunk_size: int | None = eqx.field(static=True, default=None)
    memory_budget_bytes: int = eqx.field(static=True, default=256 * 2**20)

    @classmethod
    def paper(cls, **changes) -> "MatchParameters":
        """Paper A's literal matcher: κ = 1 on the mean difference (eq. 9), the raw response
        moments (eq. 10), no cell variance, no refinement, a 200 mm + 10 % surface gap (the
        paper's millimetres), no edge or agreement flags. `changes` override single
        fields."""
        base = dict(kappa_rule="paper", covariance="response", cell_variance=False,
                    refinement_passes=0, refinement_shape=None, max_gap=200.0,
                    max_edge_mass=1.0, min_inlier_fraction=0.0)  # fmt: skip
        return cls(**{**base, **changes})

    def __check_init__(self):
        if self.kappa_rule not in ("paper", "likelihood"):
            raise ValueError(f"kappa_rule must be 'paper' or 'likelihood', got {self.kappa_rule!r}")
        if self.covariance not in COVARIANCE_MODES:
            raise ValueError(f"covariance must be one of {COVARIANCE_MODES}, got "
                             f"{self.covariance!r}")  # fmt: skip
        for name, low in (("split_classes", 2), ("min_common_bearings", 1),
                          ("max_hole_bins", 0), ("refinement_passes", 0)):  # fmt: skip
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"{name} must be an int >= {low}, got {v!r}")
        for name in ("max_edge_mass", "min_inlier_fraction"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 1:
                raise ValueError(f"{name} must be a number in [0, 1], got {v!r}")
        if not isinstance(self.cell_variance, bool):
            raise ValueError(f"cell_variance must be a bool, got {self.cell_variance!r}")
        if self.refinement_passes and (
            self.refinement_shape is None or self.refinement_shape.n_theta != 1
        ):
            raise ValueError("refinement passes need a refinement_shape with n_theta == 1")
        if not isinstance(self.search, (Exhaustive, CoarseToFine)):
            raise ValueError(f"search must be Exhaustive() or CoarseToFine(...), got "
                             f"{self.search!r}")  # fmt: skip
        if self.chunk_size is not None and (
            not isinstance(self.chunk_size, int) or self.chunk_size < 1
        ):
            raise ValueError(f"chunk_size must be a positive int or None, got {self.chunk_size!r}")
        for name, (domain, inside, _) in TRACED_DOMAINS.items():
            value = getattr(self, name)
            if jnp.ndim(value) != 0:
                raise ValueError(f"MatchParameters.{name} must be a scalar")
            if not isinstance(value, jax.core.Tracer) and not bool(inside(value)):
                raise ValueError(f"MatchParameters.{name} must be {domain}, got {float(value)}")

    def astype(self, dtype) -> "MatchParameters":
        """The same parameters with every traced field cast to `dtype`."""
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=dtype), self)


def sanitize_parameters(params: MatchParameters) -> tuple[MatchParameters, Bool[Array, ""]]:
    """Inside `jit`: every traced field outside its domain (`TRACED_DOMAINS`) replaced by its
    default, and whether all were inside. The caller flags the match `invalid_parameters`
    (its result is then the prior): values and gradients stay finite, the gradient of a
    replaced field is zero.
    """
    ok = jnp.ones((), bool)
    fields, values = [], []
    for name, (_, inside, default) in TRACED_DOMAINS.items():
        value = getattr(params, name)
        good = inside(value)
        ok = ok & good
        fields.append(name)
        values.append(jnp.where(good, value, jnp.asarray(default, value.dtype)))
    clean = eqx.tree_at(lambda p: tuple(getattr(p, n) for n in fields), params, tuple(values))
    return clean, ok
