r"""What the surfaces a scan sees can tell about its pose: the scan's Fisher information.

A scan match constrains the motion only where the surfaces it sees change their range when
the pose changes. In a corridor every wall runs along the motion: moving along the corridor
changes no reading, and the match knows nothing in that direction — however sharp its
response looks. A response built from clipped differences can have a sharp, random peak
there (the energy's noise along a flat valley), and split samples that share one reference
can agree on it, so neither the response's shape nor its spread over samples is a safe
test of degeneracy. The geometry is.

Each valid reading $i$ (range $r_i$ along the unit ray $u_i$) gets its surface's normal
$n_i$: the least-squares line through it and up to `half_window` readings on either side
that belong to the same surface (`MatchParameters.max_gap` / `gap_ratio`, the predicted
view's rule, chained reading to reading); more than `half_window` readings (a short fit's
normal is too noisy, and its readings would count its error many times), and a ray not grazing the
surface ($|n_i \cdot u_i| \ge$ `MIN_INCIDENCE`). A surface through $r_i u_i$ with normal
$n_i$ gives the reading's sensitivity to the scan's own pose $(x, y, \theta)$:

$$\frac{\partial r_i}{\partial (x, y)} = -\frac{n_i}{n_i \cdot u_i}, \qquad
  \frac{\partial r_i}{\partial \theta} = -r_i\,\frac{n_i \cdot u_i^\perp}{n_i \cdot u_i},$$

and with $g_i = \frac{dD}{dr}\,\partial r_i / \partial(x, y, \theta)$ and the sensor's
variance $\sigma^2_{D_i}$,

$$F = \sum_i \frac{g_i g_i^T}{\sigma^2_{D_i}},$$

the Gaussian Fisher information of the pose (its inverse is the Cramér–Rao bound of any
estimate from these readings). The normals come from several readings, so the readings'
noise barely tilts them: two neighbouring readings alone would give a wall seen head-on a
random slope, and a corridor a spurious constraint along it. A direction with little
information cannot be known from the scan, whatever the matcher reports.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..sensors import AbstractSensorModel, RangeProfile
from ._parameters import MatchParameters

#: readings on either side of a reading that fit its surface's normal
NORMAL_HALF_WINDOW = 8
#: rays closer to a surface's direction than this (|n·u|, about 6°) are left out: their
#: range is too sensitive to the normal's error to count
MIN_INCIDENCE = 0.1


def _fit(x, y, members, keep=None):
    """Per reading, the count, centroid and scatter `(n, mx, my, cxx, cxy, cyy)` of its
    window's members (`(shift, inside)` pairs: the reading `i - shift` is in reading `i`'s
    window where `inside`), each also kept only where `keep(x, y)` holds, if given."""
    dtype = x.dtype
    n = sx = sy = sxx = sxy = syy = jnp.zeros_like(x)
    for shift, inside in members:
        xs, ys = jnp.roll(x, shift), jnp.roll(y, shift)
        ok = inside if keep is None else inside & keep(xs, ys)
        w = ok.astype(dtype)
        n, sx, sy = n + w, sx + w * xs, sy + w * ys
        sxx, sxy, syy = sxx + w * xs * xs, sxy + w * xs * ys, syy + w * ys * ys
    safe = jnp.maximum(n, 1.0)
    mx, my = sx / safe, sy / safe
    return n, mx, my, sxx / safe - mx * mx, sxy / safe - mx * my, syy / safe - my * my


def surface_information(
    profile: RangeProfile,
    *,
    sensor: AbstractSensorModel,
    params: MatchParameters,
    theta: Float[Array, ""] | float = 0.0,
    half_window: int = NORMAL_HALF_WINDOW,
) -> Float[Array, "3 3"]:
    r"""`(3, 3)` Fisher information $F$ of a scan's pose from the surfaces it sees (module
    docs), in a frame turned by `theta` from the scan's own (the frame of a motion whose
    heading is `theta`: $A F A^T$, $A = \mathrm{diag}(R(\theta), 1)$). Held fixed for
    differentiation (`stop_gradient`): it decides, it is not an estimate.

    Args:
        profile: the scan `(M,)`.
        sensor: its measurement model.
        params: the same-surface rule (`max_gap`, `gap_ratio`).
        theta: the turn of the output frame.
        half_window: static, readings on either side in a normal's fit (≥ 2).

    Raises:
        ValueError: not one `RangeProfile` `(M,)`, or a bad `half_window`.
    """
    if not isinstance(profile, RangeProfile) or profile.values.ndim != 1:
        shape = getattr(getattr(profile, "values", None), "shape", None)
        raise ValueError(f"profile must be one RangeProfile of shape (num_bearings,), got {shape}; "
                         "batch with jax.vmap")  # fmt: skip
    if not (isinstance(half_window, int) and not isinstance(half_window, bool) and half_window >= 2):
        raise ValueError(f"half_window must be an int >= 2, got {half_window!r}")
    profile = jax.lax.stop_gradient(profile)
    dtype = profile.values.dtype
    phi = jnp.asarray(profile.host_bearings, dtype)
    cos, sin = jnp.cos(phi), jnp.sin(phi)
    valid = profile.valid
    r = jnp.where(valid, profile.ranges(sensor), 1.0)
    x, y = r * cos, r * sin
    gap = jnp.hypot(jnp.roll(x, -1) - x, jnp.roll(y, -1) - y)
    link = valid & jnp.roll(valid, -1)
    link = link & (gap < params.max_gap + params.gap_ratio * jnp.maximum(r, jnp.roll(r, -1)))
    if not profile.is_full_circle:
        link = link.at[-1].set(False)  # no surface across the field of view's ends
    # the readings chained to each reading by unbroken links, up to half_window each side
    members, up, down = [(0, valid)], valid, valid
    for k in range(1, half_window + 1):
        up = up & jnp.roll(link, -(k - 1))  # reading i + k: links i … i + k - 1
        down = down & jnp.roll(link, k)  # reading i - k: links i - k … i - 1
        members += [(-k, up), (k, down)]
    d_dr = jax.jvp(sensor.range_to_measurement, (r,), (jnp.ones_like(r),))[1]
    var = sensor.measurement_variance(jnp.where(valid, profile.values, 1.0))
    sd_r = jnp.sqrt(var) / jnp.maximum(jnp.abs(d_dr), jnp.finfo(dtype).tiny)
    # a first fit, then again without the members more than 3 σ off its line (a stray
    # reading would tilt the normal of every window it is in)
    n, mx, my, cxx, cxy, cyy = _fit(x, y, members)
    along = 0.5 * jnp.arctan2(2 * cxy, cxx - cyy)
    off = lambda xs, ys: jnp.abs(-(xs - mx) * jnp.sin(along) + (ys - my) * jnp.cos(along))  # noqa: E731
    n, mx, my, cxx, cxy, cyy = _fit(x, y, members, keep=lambda xs, ys: off(xs, ys) <= 3 * sd_r)
    along = 0.5 * jnp.arctan2(2 * cxy, cxx - cyy)  # the fitted line's direction
    tx, ty = jnp.cos(along), jnp.sin(along)
    nx, ny = -ty, tx
    nu = nx * cos + ny * sin  # n · u
    nu_perp = -nx * sin + ny * cos  # n · u⊥
    tu, tu_perp = tx * cos + ty * sin, -tx * sin + ty * cos
    use = valid & (n > half_window) & (jnp.abs(nu) >= MIN_INCIDENCE)
    inv_nu = 1.0 / jnp.where(use, nu, 1.0)
    g = jnp.stack([-nx * inv_nu, -ny * inv_nu, -r * nu_perp * inv_nu], axis=-1)
    # the slope of g in the line's direction α, and α's variance from the fit: σ⊥² / S_tt
    dg = jnp.stack([tx * inv_nu - nx * tu * inv_nu**2, ty * inv_nu - ny * tu * inv_nu**2,
                    r * tu_perp * inv_nu - r * nu_perp * tu * inv_nu**2], axis=-1)  # fmt: skip
    # the fit's own scatter: λ_max along the line, λ_min across it (the points' noise
    # across the surface, whatever the sensor model says)
    half = jnp.sqrt(0.25 * (cxx - cyy) ** 2 + cxy**2)
    lam_max, lam_min = 0.5 * (cxx + cyy) + half, jnp.maximum(0.5 * (cxx + cyy) - half, 0.0)
    var_alpha = lam_min / jnp.maximum(n - 2, 1.0) / jnp.maximum(lam_max, jnp.finfo(dtype).tiny)
    w = jnp.where(use, d_dr**2 / jnp.where(use, var, 1.0), 0.0)
    # E[ĝ ĝᵀ] = g gᵀ + var(α) g' g'ᵀ: the normal's error would claim information of its own
    info = jnp.einsum("b,bi,bj->ij", w, g, g) - jnp.einsum("b,bi,bj->ij", w * var_alpha, dg, dg)
    lam, vec = jnp.linalg.eigh(0.5 * (info + info.T))
    info = (vec * jnp.maximum(lam, 0.0)) @ vec.T
    c, s = jnp.cos(theta), jnp.sin(theta)
    zero, one = jnp.zeros((), dtype), jnp.ones((), dtype)
    a = jnp.stack([jnp.stack([c, -s, zero]), jnp.stack([s, c, zero]),
                   jnp.stack([zero, zero, one])]).astype(dtype)  # fmt: skip
    info = a @ info @ a.T
    return jax.lax.stop_gradient(0.5 * (info + info.T))
