r"""The candidate (x, y, θ) lattice of paper A's scan matcher (paper A §III-B).

The x-y part of the prior covariance $\Sigma$ is projected to its 2×2 marginal, whose
principal axes at `n_sigma` standard deviations have full lengths
$L_a = 2\,n_\sigma\sqrt{\lambda_a}$. Along each axis the number of lattice points is the
smallest odd $n_a \ge 3$ with $L_a / n_a <$ `spacing` (paper: 50 mm; axes of 200 mm and
140 mm give 5 × 3). Orientation candidates are $\mu_\theta + m\,\Delta\phi$,
$|m| \le \lceil n_\sigma\sigma_\theta/\Delta\phi\rceil$ (at least 3), so that a change of θ
is a whole-bin shift of the bearing index.

Shapes are static, positions are traced: `plan_lattice` picks the shape $(n_u, n_v, n_\theta)$
and the placement rule on the host (one `LatticeShape` carries both); `lattice_positions`
places the points for a traced $(\mu, \Sigma)$, so one compiled kernel serves a `vmap` over
trials with different priors. Two placement rules (`LatticeShape.rule`):

- `"scaled"` (default, the paper's): step $h_a = L_a / n_a$ — the lattice covers the
  `n_sigma` ellipse for whatever $\Sigma$ is traced.
- `"fixed"`: step $h_a$ = `spacing` on both axes, the count the planned one.

A step is never below $10^{-3}$ `spacing` (a degenerate prior yields a tiny but finite
lattice, not a collapsed one).
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._linalg import safe_sqrt

#: default upper bound on the number of lattice cells (n_u · n_v · n_θ) `plan_lattice` allows
MAX_LATTICE_CELLS = 2_000_000
#: points along the prior's major axis when `plan_lattice` derives the spacing from the prior:
#: cells of 2/3 σ at `n_sigma` = 3, fine enough for the cell-variance response and the
#: refinement passes to find the peak, at a cost that does not depend on the length unit
PLAN_POINTS = 9


class LatticeShape(eqx.Module):
    r"""A planned candidate lattice: its static shape *and* the rule that places it.

    Shape: `n_u` points along the major principal axis of the x-y prior, `n_v` along the
    minor one, `n_theta` whole-bin orientation shifts, all odd and ≥ 1. `theta_phases`
    P ≥ 1 splits each bearing bin into P sub-bin orientations: the predicted view is built at
    P phase offsets $(p - (P-1)/2)\,\Delta\phi/P$ and each is shifted by whole bins, so the θ
    step is $\Delta\phi/P$ over `num_thetas = n_theta · P` candidates.

    Rule (how `lattice_positions` places it for a traced prior; see the module docs):
    `rule="scaled"` spreads the `n_u × n_v` points over the prior's `n_sigma` ellipse,
    `rule="fixed"` steps them by `spacing`. `spacing` is a length in the prior's unit (the
    cell size of the plan; a step never falls below $10^{-3}$ spacing, or, without a
    spacing, $10^{-3}$ of the prior's x-y standard deviation); `n_sigma` is the ellipse's
    size in standard deviations. `plan_lattice` fills all of it, so the lattice a match
    evaluates is the one that was planned.
    """

    n_u: int = eqx.field(static=True)
    n_v: int = eqx.field(static=True)
    n_theta: int = eqx.field(static=True)
    theta_phases: int = eqx.field(static=True, default=1)
    spacing: float | None = eqx.field(static=True, default=None)
    n_sigma: float = eqx.field(static=True, default=3.0)
    rule: str = eqx.field(static=True, default="scaled")

    def __check_init__(self):
        for name in ("n_u", "n_v", "n_theta"):
            n = getattr(self, name)
            if not isinstance(n, int) or n < 1 or n % 2 == 0:
                raise ValueError(f"LatticeShape.{name} must be a positive odd int, got {n!r}")
        if not isinstance(self.theta_phases, int) or self.theta_phases < 1:
            raise ValueError(
                f"LatticeShape.theta_phases must be a positive int, got {self.theta_phases!r}"
            )
        for name in ("spacing", "n_sigma"):
            v = getattr(self, name)
            if v is None and name == "spacing":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                math.isfinite(v) and v > 0
            ):
                raise ValueError(f"LatticeShape.{name} must be a positive finite number, got {v!r}")
        if self.rule not in ("scaled", "fixed"):
            raise ValueError(f"LatticeShape.rule must be 'scaled' or 'fixed', got {self.rule!r}")
        if self.rule == "fixed" and self.spacing is None:
            raise ValueError("LatticeShape(rule='fixed') needs a spacing")

    @property
    def num_thetas(self) -> int:
        """Number of orientation candidates, `n_theta · theta_phases`."""
        return self.n_theta * self.theta_phases

    def phase_offsets(self) -> np.ndarray:
        """`(theta_phases,)` sub-bin offsets in bins, centred on 0."""
        p = self.theta_phases
        return (np.arange(p) - (p - 1) / 2) / p

    @property
    def num_positions(self) -> int:
        """Number of (x, y) candidates."""
        return self.n_u * self.n_v

    @property
    def num_cells(self) -> int:
        """Number of (x, y, θ) candidates."""
        return self.n_u * self.n_v * self.num_thetas

    def __iter__(self):
        """`(n_u, n_v, num_thetas)`: the shape of the per-candidate arrays."""
        return iter((self.n_u, self.n_v, self.num_thetas))


class Lattice(eqx.Module):
    r"""Traced lattice geometry (returned by the matcher for inspection and plotting).

    Attributes:
        positions: `(n_u, n_v, 2)` candidate (x, y) in the previous scan's frame.
        theta_centre: the orientation the θ offsets are relative to (the prior's θ).
        theta_offsets: `(num_thetas,)` offsets $(m + \text{phase})\Delta\phi$ (rad), increasing.
        axes: `(2, 2)` rotation whose columns are the major and minor principal axes.
        steps: `(2,)` lattice steps $h_u, h_v$ along those axes.
    """

    positions: Float[Array, "n_u n_v 2"]
    theta_centre: Float[Array, ""]
    theta_offsets: Float[Array, " num_thetas"]
    axes: Float[Array, "2 2"]
    steps: Float[Array, "2"]


def _odd_count(length: float, spacing: float) -> int:
    """Smallest odd n ≥ 3 with length / n < spacing."""
    n = math.floor(length / spacing) + 1
    if n % 2 == 0:
        n += 1
    return max(3, n)


def _check_psd(cov: np.ndarray) -> None:
    """Raise unless every `(..., 3, 3)` matrix is symmetric (to float32 rounding, 1e-6
    relative) and positive semi-definite (eigenvalues ≥ −1e-9 of the largest)."""
    scale = np.abs(cov).max(axis=(-1, -2)) + np.finfo(np.float64).tiny
    asym = np.abs(cov - np.swapaxes(cov, -1, -2)).max(axis=(-1, -2)) > 1e-6 * scale
    eig = np.linalg.eigvalsh(0.5 * (cov + np.swapaxes(cov, -1, -2)))
    bad = asym | (eig[..., 0] < -1e-9 * np.abs(eig).max(axis=-1))
    if np.any(bad):
        where = f" (batch index {tuple(np.argwhere(bad)[0].tolist())})" if bad.ndim else ""
        raise ValueError(f"prior_cov is not symmetric positive semi-definite{where}")


def plan_lattice(
    prior_cov: Float[ArrayLike, "*batch 3 3"],
    *,
    bearing_step: float,
    spacing: float | None = None,
    n_sigma: float = 3.0,
    max_cells: int = MAX_LATTICE_CELLS,
    theta_phases: int = 1,
    rule: str = "scaled",
) -> LatticeShape:
    r"""Plan a lattice from the prior covariance by paper A's rule (host-side).

    Along each principal axis of the x-y prior's `n_sigma` ellipse (full length $L_a$) the
    lattice has the smallest odd $n_a \ge 3$ points with $L_a/n_a <$ `spacing`; θ shifts
    cover $\pm n_\sigma\sigma_\theta$ in whole bearing steps (at least 3). With the
    default `spacing=None` the spacing follows from the prior itself — the major axis gets
    `PLAN_POINTS` points — so the plan has the same shape in any length unit.

    Args:
        prior_cov: concrete prior covariance(s) `(..., 3, 3)` of $(x, y, \theta)$; with a
            batch the shape is the largest over it (one shape for a whole study).
        bearing_step: the range profiles' $\Delta\phi$ (rad).
        spacing: the rule's maximum cell size (the prior's length unit; paper: 50 mm), or
            `None` (see above).
        n_sigma: ellipse size in standard deviations (default 3; the paper's is 1, whose
            ellipse holds only 39 % of the prior).
        max_cells: refuse lattices with more cells than this (memory budget).
        theta_phases: sub-bin orientation phases (see `LatticeShape`).
        rule: how the planned points are placed for each traced prior (`LatticeShape`).

    Returns:
        The `LatticeShape`, carrying `spacing`, `n_sigma` and `rule`.

    Raises:
        ValueError: traced, non-finite or non-PSD covariance, wrong shape, non-positive
            parameters, a prior without x-y extent and no `spacing`, or a lattice larger
            than `max_cells`.

    References:
        Paper A, §III-B (the 200 mm × 140 mm → 5 × 3 example).
    """
    if isinstance(prior_cov, jax.core.Tracer):
        raise ValueError("plan_lattice runs on the host: pass a concrete covariance, not a tracer")
    cov = np.asarray(prior_cov, dtype=np.float64)
    if cov.ndim < 2 or cov.shape[-2:] != (3, 3):
        raise ValueError(f"prior_cov must have shape (..., 3, 3), got {cov.shape}")
    if not np.all(np.isfinite(cov)):
        raise ValueError("prior_cov contains NaN or inf")
    _check_psd(cov)
    for name, value in (("bearing_step", bearing_step), ("n_sigma", n_sigma)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be positive and finite, got {value!r}")
    if spacing is not None and not (math.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing must be positive and finite or None, got {spacing!r}")
    cov = cov.reshape(-1, 3, 3)
    xy = 0.5 * (cov[:, :2, :2] + np.swapaxes(cov[:, :2, :2], -1, -2))
    eig = np.clip(np.linalg.eigvalsh(xy), 0.0, None)  # ascending
    major = 2 * n_sigma * np.sqrt(eig[:, 1].max())
    minor = 2 * n_sigma * np.sqrt(eig[:, 0].max())
    if spacing is None:
        if not major > 0:
            raise ValueError("prior_cov has no x-y extent: pass spacing explicitly")
        spacing = major / (PLAN_POINTS - 0.5)
    sigma_theta = np.sqrt(np.clip(cov[:, 2, 2], 0.0, None).max())
    m = math.ceil(n_sigma * sigma_theta / bearing_step - 1e-9)
    shape = LatticeShape(
        n_u=_odd_count(major, spacing),
        n_v=_odd_count(minor, spacing),
        n_theta=max(3, 2 * m + 1),
        theta_phases=theta_phases,
        spacing=float(spacing),
        n_sigma=float(n_sigma),
        rule=rule,
    )
    if shape.num_cells > max_cells:
        raise ValueError(
            f"lattice {shape.n_u}×{shape.n_v}×{shape.n_theta} = {shape.num_cells} cells exceeds "
            f"max_cells={max_cells}; use a coarser spacing or a smaller n_sigma"
        )
    return shape


def _principal_axes(cov_xy: Float[Array, "2 2"]) -> tuple[Float[Array, "2"], Float[Array, "2 2"]]:
    """Eigenvalues (major, minor) and axes (columns) of a symmetric 2×2, closed form.

    NaN-free gradients also for an isotropic matrix, where the axes are arbitrary (taken as
    x and y).
    """
    a, b, c = cov_xy[0, 0], 0.5 * (cov_xy[0, 1] + cov_xy[1, 0]), cov_xy[1, 1]
    half_diff = 0.5 * (a - c)
    rad_sq = half_diff**2 + b**2
    tiny = jnp.finfo(cov_xy.dtype).tiny
    isotropic = rad_sq <= tiny
    rad = jnp.where(isotropic, 0.0, jnp.sqrt(jnp.where(isotropic, 1.0, rad_sq)))
    mean = 0.5 * (a + c)
    eigvals = jnp.stack([mean + rad, mean - rad])
    angle = 0.5 * jnp.arctan2(jnp.where(isotropic, 0.0, b), jnp.where(isotropic, 1.0, half_diff))
    ca, sa = jnp.cos(angle), jnp.sin(angle)
    axes = jnp.stack([jnp.stack([ca, -sa]), jnp.stack([sa, ca])])
    return eigvals, axes


def lattice_phase_offsets(lattice: Lattice, shape: LatticeShape) -> Float[Array, " theta_phases"]:
    """The sub-bin orientation offsets (rad) of one whole-bin shift: the centre row of
    `lattice.theta_offsets` viewed as `(n_theta, theta_phases)` — one predicted view each."""
    return lattice.theta_offsets.reshape(shape.n_theta, shape.theta_phases)[shape.n_theta // 2]


def lattice_positions(
    prior_mean: Float[Array, "3"],
    prior_cov: Float[Array, "3 3"],
    shape: LatticeShape,
    *,
    bearing_step: float,
    theta_scaled: bool = False,
) -> Lattice:
    r"""Place the planned lattice for a traced prior (see the module docstring for the rules).

    Args:
        prior_mean: $\mu = (x, y, \theta)$.
        prior_cov: $\Sigma$ (its x-y block sets the positions; its θ variance the θ offsets
            when `theta_scaled`).
        shape: the planned `LatticeShape` (its `rule`, `spacing` and `n_sigma` apply).
        bearing_step: static $\Delta\phi$ (the θ step).
        theta_scaled: static; `False` (the paper): θ offsets are whole-bin shifts plus the
            shape's sub-bin phases. `True` (refinement passes, `n_theta` must be 1): the
            `theta_phases` orientations are spread like the x-y axes,
            $h_\theta = 2 n_\sigma \sigma_\theta / P$ (at least $10^{-3}\Delta\phi$).

    Returns:
        The `Lattice`; positions are $\mu_{xy} + i h_u \mathbf u + j h_v \mathbf v$ with
        centred integer offsets $i, j$.
    """
    dtype = prior_mean.dtype
    n_sigma = jnp.asarray(shape.n_sigma, dtype)
    eigvals, axes = _principal_axes(prior_cov[:2, :2])
    counts = jnp.asarray([shape.n_u, shape.n_v], dtype=dtype)
    if shape.rule == "scaled":
        raw = 2 * n_sigma * safe_sqrt(eigvals) / counts
    else:
        raw = jnp.full((2,), shape.spacing, dtype)
    if shape.spacing is not None:
        floor = jnp.asarray(1e-3 * shape.spacing, dtype)
    else:
        floor = 1e-3 * safe_sqrt(0.5 * (prior_cov[0, 0] + prior_cov[1, 1]))
    steps = jnp.sqrt(raw**2 + floor**2 + jnp.finfo(dtype).tiny)
    iu = jnp.arange(shape.n_u, dtype=dtype) - (shape.n_u - 1) / 2
    iv = jnp.arange(shape.n_v, dtype=dtype) - (shape.n_v - 1) / 2
    offsets = jnp.stack(jnp.meshgrid(iu * steps[0], iv * steps[1], indexing="ij"), axis=-1)
    positions = prior_mean[:2] + offsets @ axes.T
    m = jnp.arange(shape.n_theta, dtype=dtype) - (shape.n_theta - 1) / 2
    if theta_scaled:
        if shape.n_theta != 1:
            raise ValueError(f"a θ-scaled lattice needs n_theta == 1, got {shape.n_theta}")
        p = shape.theta_phases
        raw = 2 * n_sigma * safe_sqrt(prior_cov[2, 2]) / p
        h = jnp.sqrt(raw**2 + (1e-3 * bearing_step) ** 2)
        offsets = (jnp.arange(p, dtype=dtype) - (p - 1) / 2) * h
    else:
        phases = jnp.asarray(shape.phase_offsets(), dtype)
        offsets = ((m[:, None] + phases[None, :]) * bearing_step).reshape(-1)
    return Lattice(
        positions=positions,
        theta_centre=prior_mean[2],
        theta_offsets=offsets,
        axes=axes,
        steps=steps,
    )
