r"""Parameters of the range-profile scan matcher (traced where differentiable, static where
they fix shapes or branches).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ..sensors._models import _as_float
from ._lattice import LatticeShape


#: the domain of every traced field: (description, test on an array, value that replaces an
#: out-of-domain one inside `jit`, the field's default)
TRACED_DOMAINS: dict[str, tuple[str, object, float]] = {
    "kappa": ("finite and > 0", lambda x: jnp.isfinite(x) & (x > 0), 1.0),
    "chi2_level": ("in (0, 1)", lambda x: (x > 0) & (x < 1), 0.99),
    "clip_softness": ("finite and >= 0", lambda x: jnp.isfinite(x) & (x >= 0), 0.0),
    "spacing": ("finite and > 0", lambda x: jnp.isfinite(x) & (x > 0), 50.0),
    "n_sigma": ("finite and > 0", lambda x: jnp.isfinite(x) & (x > 0), 1.0),
    "max_gap": (">= 0", lambda x: x >= 0, 200.0),
    "gap_ratio": (">= 0", lambda x: x >= 0, 0.1),
}


class MatchParameters(eqx.Module):
    r"""Parameters of `scan_match` and its baselines.

    Traced (differentiable) fields (domains in `TRACED_DOMAINS`; a concrete value outside its
    domain is refused here, a traced one is flagged `invalid_parameters` by the matcher):
        kappa: response sharpness $\kappa$ in $r = \exp(-\kappa_{eff}\,\mathrm{Diff})$
            (paper: 1).
        chi2_level: level $\ell$ of the $\chi^2(1)$ clip $\tau$ (default 0.99 → 6.63).
        clip_softness: $s$ of the soft clip (0: the paper's hard clip).
        spacing: lattice cell size (length unit; paper 50 mm). With the `"scaled"` rule it
            only caps the floor below which a step may not shrink; with `"fixed"` it *is* the
            step.
        n_sigma: lattice half-extent in prior standard deviations (paper: 1).
        max_gap: two obstacle points closer than `max_gap` + `gap_ratio` × range are one
            surface, whose holes the predicted view interpolates (length unit; default 200).
        gap_ratio: relative part of that threshold (default 0.1: far, grazing walls have
            widely spaced points).

    Static fields:
        kappa_rule: `"paper"` uses $\kappa_{eff} = \kappa$ on the *mean* difference, as in
            the paper. `"likelihood"` uses $\kappa_{eff} = \kappa N/2$ with $N$ the common
            bearings of the best cell: with $\kappa = 1$ the response is then the likelihood
            $\exp(-\tfrac12\sum_i d_i)$ of independent $\chi^2(1)$ differences — the rule
            jaxego recommends for a calibrated covariance (see the README's NEES table);
            $\kappa < 1$ tempers it for correlated errors.
        lattice_rule: `"scaled"` (paper) or `"fixed"`, see `jaxego.scan_matching` lattice docs.
        min_common_bearings: a candidate needs at least this many common bearings (≥ 1).
        max_hole_bins: widest hole (in bins) the predicted view fills by interpolation.
        cell_variance: add to each predicted variance the first-order effect of the pose
            spread *within* a lattice cell ($g^T Q g$, $g = \partial\hat D/\partial(x, y,
            \theta)$, $Q$ the quantisation floor), so that a cell's response stands for the
            whole cell. Off in the paper; without it, close-range readings (large
            disparities) make the Diff of the cell nearest the truth saturate at τ and the
            response collapses onto wrong cells (see the README's NEES table).
        refinement_passes: beyond the paper (default 0): after the paper's lattice pass,
            re-centre a lattice of `refinement_shape` on the response's mean and covariance and
            match again, this many times. Each pass shrinks the cell by about
            $n/(2 n_\sigma \cdot 0.29)$ per axis, so a precise sensor (a laser, σ of a few mm)
            is not quantised to the first lattice's 20–50 mm cells. The per-candidate arrays
            of the result are the last pass's.
        refinement_shape: `LatticeShape` of the refinement passes, with `n_theta == 1`: its
            `theta_phases` orientations are spread over the previous pass's θ uncertainty.
        chunk_size: lattice positions evaluated per `lax.map` step (`None`: from the memory
            budget).
        memory_budget_bytes: bound on the kernel's working memory; lattices whose outputs
            alone exceed it are refused at the boundary.
    """

    kappa: Float[Array, ""] = eqx.field(converter=_as_float, default=1.0)
    chi2_level: Float[Array, ""] = eqx.field(converter=_as_float, default=0.99)
    clip_softness: Float[Array, ""] = eqx.field(converter=_as_float, default=0.0)
    spacing: Float[Array, ""] = eqx.field(converter=_as_float, default=50.0)
    n_sigma: Float[Array, ""] = eqx.field(converter=_as_float, default=1.0)
    max_gap: Float[Array, ""] = eqx.field(converter=_as_float, default=200.0)
    gap_ratio: Float[Array, ""] = eqx.field(converter=_as_float, default=0.1)
    kappa_rule: str = eqx.field(static=True, default="paper")
    lattice_rule: str = eqx.field(static=True, default="scaled")
    min_common_bearings: int = eqx.field(static=True, default=10)
    max_hole_bins: int = eqx.field(static=True, default=8)
    cell_variance: bool = eqx.field(static=True, default=False)
    refinement_passes: int = eqx.field(static=True, default=0)
    refinement_shape: LatticeShape | None = eqx.field(static=True, default=None)
    chunk_size: int | None = eqx.field(static=True, default=None)
    memory_budget_bytes: int = eqx.field(static=True, default=256 * 2**20)

    def __check_init__(self):
        if self.kappa_rule not in ("paper", "likelihood"):
            raise ValueError(f"kappa_rule must be 'paper' or 'likelihood', got {self.kappa_rule!r}")
        if self.lattice_rule not in ("scaled", "fixed"):
            raise ValueError(f"lattice_rule must be 'scaled' or 'fixed', got {self.lattice_rule!r}")
        if not isinstance(self.min_common_bearings, int) or self.min_common_bearings < 1:
            raise ValueError(
                f"min_common_bearings must be a positive int, got {self.min_common_bearings!r}"
            )
        if not isinstance(self.max_hole_bins, int) or self.max_hole_bins < 0:
            raise ValueError(
                f"max_hole_bins must be a non-negative int, got {self.max_hole_bins!r}"
            )
        if not isinstance(self.refinement_passes, int) or self.refinement_passes < 0:
            raise ValueError(
                f"refinement_passes must be a non-negative int, got {self.refinement_passes!r}"
            )
        if self.refinement_passes and (
            self.refinement_shape is None or self.refinement_shape.n_theta != 1
        ):
            raise ValueError("refinement passes need a refinement_shape with n_theta == 1")
        if self.chunk_size is not None and (
            not isinstance(self.chunk_size, int) or self.chunk_size < 1
        ):
            raise ValueError(f"chunk_size must be a positive int or None, got {self.chunk_size!r}")
        for name in (
            "kappa",
            "chi2_level",
            "clip_softness",
            "spacing",
            "n_sigma",
            "max_gap",
            "gap_ratio",
        ):
            if jnp.ndim(getattr(self, name)) != 0:
                raise ValueError(f"MatchParameters.{name} must be a scalar")
        for name, (domain, inside, _) in TRACED_DOMAINS.items():
            value = getattr(self, name)
            if not isinstance(value, jax.core.Tracer) and not bool(inside(value)):
                raise ValueError(f"MatchParameters.{name} must be {domain}, got {float(value)}")

    def astype(self, dtype) -> "MatchParameters":
        """The same parameters with every traced field cast to `dtype`."""
        import jax.tree_util as jtu

        return jtu.tree_map(lambda x: jnp.asarray(x, dtype=dtype), self)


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
