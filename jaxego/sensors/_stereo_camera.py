"""Rectified stereo camera: projection, triangulation and first-order point covariances."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

#: Covariance given to a point whose disparity is not positive (an "unknown" point), in the
#: camera's length unit squared. Finite so that nothing downstream turns into NaN.
UNKNOWN_POINT_VARIANCE = 1e12


class StereoCamera(eqx.Module):
    """A rectified stereo pair; the left camera is the reference frame.

    Pixels are triples `(u_left, v, u_right)`; the right camera sits at `+baseline` along the
    left camera's x axis, so disparity $d = u_l - u_r = f b / Z > 0$ for points in front.

    Attributes:
        focal_px: focal length in pixels (traced, differentiable).
        baseline: stereo baseline, in the length unit of the points (mm in presets).
        cx, cy: principal point in pixels.
        width, height: image size in pixels (static; `None` disables the image-bounds test).
    """

    focal_px: Float[Array, ""]
    baseline: Float[Array, ""]
    cx: Float[Array, ""]
    cy: Float[Array, ""]
    width: int | None = eqx.field(static=True, default=None)
    height: int | None = eqx.field(static=True, default=None)

    def __init__(
        self,
        focal_px: float | ArrayLike,
        baseline: float | ArrayLike,
        cx: float | ArrayLike,
        cy: float | ArrayLike,
        *,
        width: int | None = None,
        height: int | None = None,
    ):
        for name, v in [("focal_px", focal_px), ("baseline", baseline), ("cx", cx), ("cy", cy)]:
            if jnp.ndim(v) != 0:
                raise ValueError(f"StereoCamera.{name} must be a scalar, got shape {jnp.shape(v)}")
            if isinstance(v, (int, float)) and name in ("focal_px", "baseline") and v <= 0:
                raise ValueError(f"StereoCamera.{name} must be positive, got {v}")
        self.focal_px = jnp.asarray(focal_px, dtype=float)
        self.baseline = jnp.asarray(baseline, dtype=float)
        self.cx = jnp.asarray(cx, dtype=float)
        self.cy = jnp.asarray(cy, dtype=float)
        self.width = width
        self.height = height

    def project(self, points: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
        r"""Pixels $(u_l, v, u_r) = (c_x + fX/Z,\ c_y + fY/Z,\ c_x + f(X-b)/Z)$.

        Points with $Z \le 0$ are projected as if at a tiny positive depth (finite values);
        use `in_view` to mask them.
        """
        points = jnp.asarray(points)
        _check_last_axis(points, "points")
        x, y, z = points[..., 0], points[..., 1], points[..., 2]
        tiny = jnp.finfo(points.dtype).tiny ** 0.5
        z = jnp.where(z > tiny, z, tiny)
        f = self.focal_px
        return jnp.stack(
            [self.cx + f * x / z, self.cy + f * y / z, self.cx + f * (x - self.baseline) / z], -1
        )

    def in_view(
        self,
        points: Float[Array, "... 3"],
        min_depth: float | ArrayLike = 0.0,
        max_depth: float | ArrayLike = jnp.inf,
    ) -> Bool[Array, "..."]:
        """True where a point has depth in `[min_depth, max_depth]` and projects inside both
        images (when `width`/`height` are set).
        """
        points = jnp.asarray(points)
        z = points[..., 2]
        ok = (z > 0) & (z >= min_depth) & (z <= max_depth)
        px = self.project(points)
        if self.width is not None:
            ok &= (px[..., 0] >= 0) & (px[..., 0] <= self.width - 1)
            ok &= (px[..., 2] >= 0) & (px[..., 2] <= self.width - 1)
        if self.height is not None:
            ok &= (px[..., 1] >= 0) & (px[..., 1] <= self.height - 1)
        return ok

    def _triangulate_one(self, pixel: Float[Array, "3"]) -> Float[Array, "3"]:
        u_l, v, u_r = pixel[0], pixel[1], pixel[2]
        d = u_l - u_r
        d_safe = jnp.where(d > 0, d, 1.0)
        z = self.focal_px * self.baseline / d_safe
        return jnp.stack(
            [(u_l - self.cx) * z / self.focal_px, (v - self.cy) * z / self.focal_px, z]
        )

    def triangulate(
        self,
        pixels: Float[Array, "... 3"],
        pixel_variance: float | ArrayLike = 0.0,
    ) -> tuple[Float[Array, "... 3"], Float[Array, "... 3 3"]]:
        r"""3D points from pixel triples and their first-order covariances.

        $Z = f b/d$, $X = (u_l - c_x) Z / f$, $Y = (v - c_y) Z / f$ with $d = u_l - u_r$, and
        $\Sigma = J\,\mathrm{diag}(\sigma^2)\,J^T$ with $J = \partial X/\partial(u_l, v, u_r)$
        from `jax.jacfwd` (paper B's error model, first-order propagation).

        Args:
            pixels: `(..., 3)` triples `(u_left, v, u_right)`.
            pixel_variance: variance of each pixel coordinate, a scalar or `(3,)`
                (px²; paper B uses 0.1 and 0.5).

        Returns:
            `(points (..., 3), covariances (..., 3, 3))`. A pixel triple with non-positive
            disparity or a non-finite coordinate yields the point `(0, 0, 0)` with covariance `UNKNOWN_POINT_VARIANCE·I`
            (finite, effectively ignored by weighted objectives); use `valid_disparity` to mask.

        Raises:
            A runtime error (`eqx.error_if`) for a negative or non-finite `pixel_variance`.
        """
        pixels = jnp.asarray(pixels)
        _check_last_axis(pixels, "pixels")
        var = jnp.broadcast_to(jnp.asarray(pixel_variance, dtype=pixels.dtype), (3,))
        var = eqx.error_if(var, ~jnp.all(jnp.isfinite(var) & (var >= 0)),
                           "triangulate: pixel_variance must be finite and non-negative")
        flat = pixels.reshape(-1, 3)
        points = jax.vmap(self._triangulate_one)(flat)
        jac = jax.vmap(jax.jacfwd(self._triangulate_one))(flat)
        cov = jnp.einsum("nij,j,nkj->nik", jac, var, jac)
        good = self.valid_disparity(flat)
        eye = jnp.eye(3, dtype=pixels.dtype)
        points = jnp.where(good[:, None], points, 0.0)
        cov = jnp.where(good[:, None, None], cov, UNKNOWN_POINT_VARIANCE * eye)
        lead = pixels.shape[:-1]
        return points.reshape(lead + (3,)), cov.reshape(lead + (3, 3))

    def valid_disparity(self, pixels: Float[Array, "... 3"]) -> Bool[Array, "..."]:
        """True where the pixels are finite and `u_left - u_right > 0` (the point triangulates
        in front of the camera)."""
        pixels = jnp.asarray(pixels)
        d = pixels[..., 0] - pixels[..., 2]
        return jnp.all(jnp.isfinite(pixels), axis=-1) & jnp.isfinite(d) & (d > 0)


def bumblebee(*, view_angle_deg: float = 45.0) -> StereoCamera:
    r"""Paper B's camera: Point Grey BumbleBee, baseline 120 mm, 320×240 px, ~45° view angle.

    The focal length in pixels follows from the horizontal view angle:
    $f = (w/2)/\tan(\alpha/2) \approx 386.3$ px. Usable range 0.6–6 m (paper B §V).

    References:
        Paper B, §V ("baseline 12 cm and focal length 6 mm … view angle 45 degree and
        resolution 320 × 240 … effective distance measurement range is from 0.6 to 6 m").
    """
    width, height = 320, 240
    focal = (width / 2) / math.tan(math.radians(view_angle_deg) / 2)
    return StereoCamera(focal, 120.0, (width - 1) / 2, (height - 1) / 2, width=width, height=height)


#: Paper B's usable depth range of the BumbleBee, mm.
BUMBLEBEE_RANGE_MM = (600.0, 6000.0)


def _check_last_axis(x, name):
    if x.ndim < 1 or x.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3), got {x.shape}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"{name} must be a floating array, got dtype {x.dtype}")
