r"""Range-profile difference, response and its moments (paper A eqs. 7–10).

For a θ candidate that shifts the predicted view by $m$ bins, each bearing with both readings
present contributes the Mahalanobis difference
$d = (D_t(\phi) - \hat D(\phi + \theta))^2 / (\sigma^2_{D_t} + \sigma^2_{\hat D})$, clipped at
the $\chi^2(1)$ quantile $\tau = 2\,\mathrm{erf}^{-1}(\ell)^2$ of level $\ell$ (default 0.99,
$\tau = 6.63$); $\mathrm{Diff}$ is the mean of $d$ over the $N$ bearings present.

**Differentiable clip.** With `softness` $s = 0$ the clip is the paper's hard
$\min(d, \tau)$, differentiable in $\tau$ almost everywhere (slope = the clipped bearings).
With $s > 0$ it is the soft minimum $-s\log(e^{-d/s} + e^{-\tau/s})$, smooth in $d$ and
$\tau$, below the hard clip by at most $s\log 2$, and equal to it as $s \to 0$.

**Response and moments.** $r = \exp(-\kappa\,\mathrm{Diff})$ (paper: $\kappa = 1$), normalised
stably by subtracting the minimum Diff; the response-weighted mean of $(x, y, \theta)$ is the
match and the weighted second central moments (θ relative to the lattice centre, so no wrap)
plus the lattice quantisation floor ($h_u^2/12$, $h_v^2/12$ in the lattice axes,
$\Delta\phi^2/12$ for θ) its covariance.
"""

import jax
import jax.numpy as jnp
from jax.scipy.special import erfinv
from jaxtyping import Array, Bool, Float, Int, Shaped

from ._lattice import Lattice


def chi2_threshold(level: Float[Array, ""]) -> Float[Array, ""]:
    r"""$\chi^2(1)$ quantile $\tau = 2\,\mathrm{erf}^{-1}(\ell)^2$ (differentiable in $\ell$)."""
    return 2.0 * erfinv(level) ** 2


def clip_difference(
    d: Float[Array, "..."], tau: Float[Array, ""], softness: Float[Array, ""]
) -> Float[Array, "..."]:
    """Hard (`softness == 0`) or soft clip of Mahalanobis differences at `tau`."""
    hard = jnp.minimum(d, tau)
    smooth = softness > 0
    s = jnp.where(smooth, softness, 1.0)
    soft = hard - s * jnp.log1p(jnp.exp(-jnp.abs(d - tau) / s))
    return jnp.where(smooth, soft, hard)


def _extend(x: Shaped[Array, " m"], h: int, circular: bool, fill) -> Shaped[Array, " padded"]:
    """`x` padded by `h` on both sides: wrapped (full circle) or with `fill` (field of view)."""
    if h == 0:
        return x
    if circular:
        return jnp.concatenate([x[x.shape[0] - h :], x, x[:h]])
    pad = jnp.full((h,), fill, dtype=x.dtype)
    return jnp.concatenate([pad, x, pad])


def _window_sums(
    current_values, current_variance, current_valid, pv, pvar, pok, starts, tau, softness
):
    """Clipped-difference sums and common-bearing counts of a padded predicted view at the
    static offsets `starts` (`pv[s : s + m]` against the current profile)."""
    m = current_values.shape[0]

    def clipped_sums(soft_clip: bool):
        sums = []
        for s in starts:
            both = pok[s : s + m] & current_valid
            d = (current_values - pv[s : s + m]) ** 2 / (current_variance + pvar[s : s + m])
            d = clip_difference(d, tau, softness) if soft_clip else jnp.minimum(d, tau)
            sums.append(jnp.sum(jnp.where(both, d, 0.0)))
        return jnp.stack(sums)

    sums = jax.lax.cond(softness > 0, lambda: clipped_sums(True), lambda: clipped_sums(False))
    if tuple(starts) == tuple(range(pv.shape[0] - m + 1)):
        # every offset: the counts are a correlation of two 0/1 sequences, one convolution
        # (exact in float32 below 2^24 bearings) instead of separate reductions
        lhs = pok.astype(jnp.float32)[None, None, :]
        rhs = current_valid.astype(jnp.float32)[None, None, :]
        counts = jnp.round(jax.lax.conv_general_dilated(lhs, rhs, (1,), "VALID")[0, 0])
        return sums, counts.astype(jnp.int32)
    counts = [jnp.sum(pok[s : s + m] & current_valid, dtype=jnp.int32) for s in starts]
    return sums, jnp.stack(counts)


def shifted_differences(
    current_values: Float[Array, "m"],
    current_variance: Float[Array, "m"],
    current_valid: Bool[Array, "m"],
    predicted_values: Float[Array, "m"],
    predicted_variance: Float[Array, "m"],
    predicted_valid: Bool[Array, "m"],
    *,
    n_theta: int,
    circular: bool,
    tau: Float[Array, ""],
    softness: Float[Array, ""],
    first_shift: Int[Array, ""] | None = None,
    num_shifts: int | None = None,
) -> tuple[Float[Array, " num_shifts"], Int[Array, " num_shifts"]]:
    r"""Sum of clipped differences and count of common bearings for every θ shift.

    Shift $m = -h..h$ ($n_\theta = 2h + 1$) compares current bearing $i$ with predicted bin
    $i + m$ (wrapping on a full circle). O(n_θ · M). Each shift is a static slice of the
    padded predicted view reduced at once, so nothing of size n_θ × M is materialised and,
    under `vmap` over lattice positions, every shift is one vectorised pass over positions.

    With `first_shift` $j$ (traced, in $[0, n_\theta - $ `num_shifts` $]$) and `num_shifts`
    $c$ (static) only the shifts $m = j - h, \dots, j + c - 1 - h$ are evaluated (a block of
    the coarse-to-fine search).

    Returns:
        `(sums, counts)`, each `(n_theta,)` (or `(num_shifts,)`).
    """
    m = current_values.shape[0]
    h = (n_theta - 1) // 2
    pv = _extend(predicted_values, h, circular, 1.0)
    pvar = _extend(predicted_variance, h, circular, 1.0)
    pok = _extend(predicted_valid, h, circular, False)
    count = n_theta
    if first_shift is not None:
        count = n_theta if num_shifts is None else num_shifts
        size = m + count - 1
        pv, pvar, pok = (jax.lax.dynamic_slice(a, (first_shift,), (size,)) for a in (pv, pvar, pok))
    return _window_sums(current_values, current_variance, current_valid, pv, pvar, pok,
                        range(count), tau, softness)  # fmt: skip


def strided_differences(
    current_values, current_variance, current_valid, predicted_values, predicted_variance,
    predicted_valid, *, n_theta: int, shifts: tuple[int, ...], circular: bool, tau, softness,
) -> tuple[Float[Array, " num_shifts"], Int[Array, " num_shifts"]]:
    """`shifted_differences` at the listed shift indices only (static, in `[0, n_theta)`):
    the coarse lattice of the coarse-to-fine search."""
    h = (n_theta - 1) // 2
    pv = _extend(predicted_values, h, circular, 1.0)
    pvar = _extend(predicted_variance, h, circular, 1.0)
    pok = _extend(predicted_valid, h, circular, False)
    return _window_sums(current_values, current_variance, current_valid, pv, pvar, pok, shifts,
                        tau, softness)


def response_weights(
    diff: Float[Array, "..."], valid: Bool[Array, "..."], kappa: Float[Array, ""]
) -> Float[Array, "..."]:
    r"""Normalised response $w \propto \exp(-\kappa(\mathrm{Diff} - \min\mathrm{Diff}))$ over
    valid cells (zero elsewhere; uniform over nothing is avoided by the caller's flag).
    """
    big = jnp.asarray(jnp.finfo(diff.dtype).max / 4, dtype=diff.dtype)
    masked = jnp.where(valid, diff, big)
    # subtracting the minimum leaves the normalised weights (and their gradients) unchanged
    lowest = jax.lax.stop_gradient(jnp.min(masked))
    logits = jnp.where(valid, -kappa * (masked - lowest), -jnp.inf)
    logits = jnp.where(jnp.any(valid), logits, 0.0)
    return jax.nn.softmax(logits.reshape(-1)).reshape(diff.shape)


def lattice_floor(lattice: Lattice) -> Float[Array, "3 3"]:
    r"""Quantisation covariance of one lattice cell: $h^2/12$ per lattice axis, $\Delta\phi^2/12$."""
    dtype = lattice.steps.dtype
    xy = lattice.axes @ jnp.diag(lattice.steps**2 / 12.0) @ lattice.axes.T
    if lattice.theta_offsets.shape[0] > 1:
        dphi = lattice.theta_offsets[1] - lattice.theta_offsets[0]
    else:
        dphi = jnp.zeros((), dtype)
    out = jnp.zeros((3, 3), dtype).at[:2, :2].set(xy)
    return out.at[2, 2].set(dphi**2 / 12.0)


def response_moments(
    weights: Float[Array, "n_u n_v num_thetas"], lattice: Lattice
) -> tuple[Float[Array, "3"], Float[Array, "3 3"]]:
    r"""Response-weighted mean and covariance of the lattice poses (paper A eq. 10), plus the
    quantisation floor.

    Returns:
        `(mean, covariance)`; the mean's θ is $\theta_c + \sum w\,m\Delta\phi$ (not wrapped).
    """
    n_u, n_v, n_t = weights.shape
    pos = jnp.broadcast_to(lattice.positions[:, :, None, :], (n_u, n_v, n_t, 2))
    th = jnp.broadcast_to(lattice.theta_offsets, (n_u, n_v, n_t))[..., None]
    origin = lattice.positions[n_u // 2, n_v // 2]  # the lattice centre (numerical hygiene)
    z = jnp.concatenate([pos - origin, th], axis=-1).reshape(-1, 3)
    w = weights.reshape(-1)
    mean = w @ z
    centred = z - mean
    cov = (centred * w[:, None]).T @ centred
    cov = 0.5 * (cov + cov.T) + lattice_floor(lattice)
    mean = mean + jnp.concatenate([origin, lattice.theta_centre[None]])
    return mean, cov
