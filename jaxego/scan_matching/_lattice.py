r"""The candidate (x, y, θ) lattice of paper A's scan matcher (SPEC §A2.1).

The x-y part of the prior covariance $\Sigma$ is projected to its 2×2 marginal, whose
principal axes at `n_sigma` standard deviations have full lengths
$L_a = 2\,n_\sigma\sqrt{\lambda_a}$. Along each axis the number of lattice points is the
smallest odd $n_a \ge 3$ with $L_a / n_a <$ `spacing` (paper: 50 mm; axes of 200 mm and
140 mm give 5 × 3). Orientation candidates are $\mu_\theta + m\,\Delta\phi$,
$|m| \le \lceil n_\sigma\sigma_\theta/\Delta\phi\rceil$ (at least 3), so that a change of θ
is a whole-bin shift of the bearing index.

Shapes are static, positions are traced: `plan_lattice` picks the shape $(n_u, n_v, n_\theta)$
on the host; `lattice_positions` places the points for a traced $(\mu, \Sigma)$, so one
compiled kernel serves a `vmap` over trials with different priors. Two placement rules
(static `MatchParameters.lattice_rule`):

- `"scaled"` (default, the paper's): step $h_a = L_a / n_a$ — the lattice covers the
  `n_sigma` ellipse for whatever $\Sigma$ is traced; gradients flow to `n_sigma`.
- `"fixed"`: step $h_a$ = `spacing` on both axes — the lattice resolution is the traced
  parameter `spacing` (gradients flow to it), the count stays the planned one.

A step is never below $10^{-3}$ `spacing` (a degenerate prior yields a tiny but finite
lattice, not a collapsed one).
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._numerics import safe_sqrt

#: default upper bound on the number of lattice cells (n_u · n_v · n_θ) `plan_lattice` allows
MAX_LATTICE_CELLS = 2_000_000


class LatticeShape(eqx.Module):
    r"""Static shape of the candidate lattice: `(n_u, n_v, n_theta)`, all odd and ≥ 1.

    `n_u` counts points along the major principal axis of the x-y prior, `n_v` along the
    minor one, `n_theta` whole-bin orientation shifts. `theta_phases` P ≥ 1 (beyond the
    paper, default 1) splits each bearing bin into P sub-bin orientations: the predicted view
    is built at P phase offsets $(p - (P-1)/2)\,\Delta\phi/P$ and each is shifted by whole
    bins, so the θ step is $\Delta\phi/P$ over `num_thetas = n_theta · P` candidates. Laser
    scans at 1° need it: their response is far narrower than a bin.
    """

    n_u: int = eqx.field(static=True)
    n_v: int = eqx.field(static=True)
    n_theta: int = eqx.field(static=True)
    theta_phases: int = eqx.field(static=True, default=1)

    def __check_init__(self):
        for name in ("n_u", "n_v", "n_theta"):
            n = getattr(self, name)
            if not isinstance(n, int) or n < 1 or n % 2 == 0:
                raise ValueError(f"LatticeShape.{name} must be a positive odd int, got {n!r}")
        if not isinstance(self.theta_phases, int) or self.theta_phases < 1:
            raise ValueError(
                f"LatticeShape.theta_phases must be a positive int, got {self.theta_phases!r}"
            )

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
    spacing: float = 50.0,
    n_sigma: float = 1.0,
    max_cells: int = MAX_LATTICE_CELLS,
    theta_phases: int = 1,
) -> LatticeShape:
    r"""Static lattice shape from the prior covariance by paper A's rule (host-side).

    Args:
        prior_cov: concrete prior covariance(s) `(..., 3, 3)` of $(x, y, \theta)$; with a
            batch the shape is the largest over it (one shape for a whole study).
        bearing_step: the range profiles' $\Delta\phi$ (rad).
        spacing: the rule's maximum cell size (paper: 50, in the length unit of $\Sigma$).
        n_sigma: ellipse size in standard deviations (paper: 1).
        max_cells: refuse lattices with more cells than this (memory budget).
        theta_phases: sub-bin orientation phases (see `LatticeShape`).

    Returns:
        `LatticeShape(n_u, n_v, n_theta)`.

    Raises:
        ValueError: traced, non-finite or non-PSD covariance, wrong shape, non-positive
            parameters, or a lattice larger than `max_cells`.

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
    if not (bearing_step > 0 and spacing > 0 and n_sigma > 0):
        raise ValueError(
            f"bearing_step, spacing and n_sigma must be positive, got {bearing_step}, "
            f"{spacing}, {n_sigma}"
        )
    cov = cov.reshape(-1, 3, 3)
    xy = 0.5 * (cov[:, :2, :2] + np.swapaxes(cov[:, :2, :2], -1, -2))
    eig = np.clip(np.linalg.eigvalsh(xy), 0.0, None)  # ascending
    major = 2 * n_sigma * np.sqrt(eig[:, 1].max())
    minor = 2 * n_sigma * np.sqrt(eig[:, 0].max())
    sigma_theta = np.sqrt(np.clip(cov[:, 2, 2], 0.0, None).max())
    m = math.ceil(n_sigma * sigma_theta / bearing_step - 1e-9)
    shape = LatticeShape(
        n_u=_odd_count(major, spacing),
        n_v=_odd_count(minor, spacing),
        n_theta=max(3, 2 * m + 1),
        theta_phases=theta_phases,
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
    spacing: Float[Array, ""],
    n_sigma: Float[Array, ""],
    rule: str = "scaled",
    theta_scaled: bool = False,
) -> Lattice:
    r"""Place the lattice for a traced prior (see the module docstring for the rules).

    Args:
        prior_mean: $\mu = (x, y, \theta)$.
        prior_cov: $\Sigma$ (only its x-y block sets the positions).
        shape: static `LatticeShape`.
        bearing_step: static $\Delta\phi$ (the θ step).
        spacing: traced cell-size parameter.
        n_sigma: traced ellipse size.
        rule: static, `"scaled"` or `"fixed"`.
        theta_scaled: static; `False` (the paper): θ offsets are whole-bin shifts plus the
            shape's sub-bin phases. `True` (refinement passes, `n_theta` must be 1): the
            `theta_phases` orientations are spread like the x-y axes,
            $h_\theta = 2 n_\sigma \sigma_\theta / P$ (at least $10^{-3}\Delta\phi$).

    Returns:
        The `Lattice`; positions are $\mu_{xy} + i h_u \mathbf u + j h_v \mathbf v$ with
        centred integer offsets $i, j$.
    """
    if rule not in ("scaled", "fixed"):
        raise ValueError(f"lattice rule must be 'scaled' or 'fixed', got {rule!r}")
    dtype = prior_mean.dtype
    eigvals, axes = _principal_axes(prior_cov[:2, :2])
    counts = jnp.asarray([shape.n_u, shape.n_v], dtype=dtype)
    if rule == "scaled":
        raw = 2 * n_sigma * safe_sqrt(eigvals) / counts
    else:
        raw = jnp.broadcast_to(spacing, (2,)).astype(dtype)
    floor = 1e-3 * spacing
    steps = jnp.sqrt(raw**2 + floor**2)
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
