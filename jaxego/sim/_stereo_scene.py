"""Simulated stereo frame pairs for paper B's Monte Carlo study (§V.A)."""

import equinox as eqx
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from ..sensors import StereoCamera


class StereoPairSample(eqx.Module):
    """One simulated frame pair: truth, noisy pixels and triangulated points (padded + mask).

    Attributes:
        points_src, points_dst: true points in the frames at $t-1$ and $t$, `(N, 3)`.
        pixels_src, pixels_dst: noisy pixel triples, `(N, 3)`.
        src, dst: triangulated noisy points, `(N, 3)`.
        src_cov, dst_cov: their first-order covariances from the *noisy* pixels, `(N, 3, 3)`.
        true_src_cov, true_dst_cov: covariances propagated at the *true* pixels (for the CRLB).
        mask: `(N,)` the first `num_points` visible points.
        rotation, translation: the true motion, `dst = R src + T`.
    """

    points_src: Float[Array, "N 3"]
    points_dst: Float[Array, "N 3"]
    pixels_src: Float[Array, "N 3"]
    pixels_dst: Float[Array, "N 3"]
    src: Float[Array, "N 3"]
    dst: Float[Array, "N 3"]
    src_cov: Float[Array, "N 3 3"]
    dst_cov: Float[Array, "N 3 3"]
    true_src_cov: Float[Array, "N 3 3"]
    true_dst_cov: Float[Array, "N 3 3"]
    mask: Bool[Array, "N"]
    rotation: Float[Array, "3 3"]
    translation: Float[Array, "3"]


def sample_points_in_view(
    key: PRNGKeyArray,
    camera: StereoCamera,
    num_candidates: int,
    depth_range: tuple[float, float],
    dtype=float,
) -> Float[Array, "num_candidates 3"]:
    """Points uniform in the left image and uniform in depth within `depth_range`."""
    if camera.width is None or camera.height is None:
        raise ValueError("the camera needs width and height to sample points in its view")
    k_u, k_v, k_z = jr.split(key, 3)
    u = jr.uniform(k_u, (num_candidates,), dtype, 0.0, camera.width - 1.0)
    v = jr.uniform(k_v, (num_candidates,), dtype, 0.0, camera.height - 1.0)
    z = jr.uniform(k_z, (num_candidates,), dtype, depth_range[0], depth_range[1])
    f = camera.focal_px.astype(dtype)
    return jnp.stack([(u - camera.cx) * z / f, (v - camera.cy) * z / f, z], -1)


def simulate_stereo_pair(
    key: PRNGKeyArray,
    camera: StereoCamera,
    rotation: Float[Array, "3 3"],
    translation: Float[Array, "3"],
    num_points: Int[Array, ""] | int,
    pixel_variance: Float[Array, ""] | float,
    *,
    max_points: int,
    depth_range: tuple[float, float] = (600.0, 6000.0),
) -> StereoPairSample:
    """Paper B's simulation: points in view at both times, pixel noise, triangulation.

    Points are drawn uniformly in the left image at $t-1$ with depth uniform in `depth_range`
    (paper B: "all points have depth in the BumbleBee's effective measurement range",
    0.6–6 m), moved by `dst = R src + T`, and kept if they project into both images at both
    times within the range. Independent Gaussian noise of variance `pixel_variance` is added to
    each of $(u_l, v, u_r)$ at both times; points and covariances are triangulated from the
    noisy pixels. `num_points` is traced (one kernel for all counts); `max_points` is static.
    """
    dtype = jnp.asarray(translation).dtype
    k_pts, k_src, k_dst = jr.split(key, 3)
    num_candidates = 3 * max_points
    cand = sample_points_in_view(k_pts, camera, num_candidates, depth_range, dtype)
    moved = cand @ rotation.T + translation
    visible = camera.in_view(cand, *depth_range) & camera.in_view(moved, *depth_range)
    order = jnp.argsort(~visible, stable=True)[:max_points]
    pts_src, pts_dst = cand[order], moved[order]
    mask = visible[order] & (jnp.arange(max_points) < num_points)
    sigma = jnp.sqrt(jnp.asarray(pixel_variance, dtype))
    px_src_true, px_dst_true = camera.project(pts_src), camera.project(pts_dst)
    px_src = px_src_true + sigma * jr.normal(k_src, px_src_true.shape, dtype)
    px_dst = px_dst_true + sigma * jr.normal(k_dst, px_dst_true.shape, dtype)
    src, src_cov = camera.triangulate(px_src, pixel_variance)
    dst, dst_cov = camera.triangulate(px_dst, pixel_variance)
    _, true_src_cov = camera.triangulate(px_src_true, pixel_variance)
    _, true_dst_cov = camera.triangulate(px_dst_true, pixel_variance)
    mask = mask & camera.valid_disparity(px_src) & camera.valid_disparity(px_dst)
    return StereoPairSample(
        points_src=pts_src,
        points_dst=pts_dst,
        pixels_src=px_src,
        pixels_dst=px_dst,
        src=src,
        dst=dst,
        src_cov=src_cov,
        dst_cov=dst_cov,
        true_src_cov=true_src_cov,
        true_dst_cov=true_dst_cov,
        mask=mask,
        rotation=jnp.asarray(rotation, dtype),
        translation=jnp.asarray(translation, dtype),
    )
