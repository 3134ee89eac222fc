"""Stereo front end: ratio test, SIFT left–right matching on Middlebury ground truth, RANSAC and
ICP on 3D correspondences against simulation truth, rendering geometry, the lab circle."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

import jaxego
from jaxego import sim, stereo
from jaxego.calibration import estimate_pixel_variance
from jaxego.geometry import from_euler, rotation_angle

MIDDLEBURY = Path(__file__).resolve().parents[2] / "shared/data/middlebury_motorcycle_skimage"
needs_middlebury = pytest.mark.skipif(not MIDDLEBURY.is_dir(), reason="shared data not present")


def test_ratio_matches_hand_case():
    inf = np.inf
    d2 = np.array(
        [
            [1.0, 9.0, 9.0],  # clear best (col 0): 1 < 0.64 * 9
            [4.0, 5.0, 9.0],  # ambiguous: 4 > 0.64 * 5
            [inf, 0.5, inf],  # lone candidate passes
            [0.9, 9.0, 9.0],  # col 0 again, closer than row 0: row 0 loses the mutual check
        ]
    )
    rows, cols = stereo.ratio_matches(d2, 0.8, mutual=False)
    assert rows.tolist() == [0, 2, 3] and cols.tolist() == [0, 1, 0]
    rows, cols = stereo.ratio_matches(d2, 0.8, mutual=True)
    assert rows.tolist() == [2, 3] and cols.tolist() == [1, 0]
    rows, cols = stereo.ratio_matches(np.zeros((0, 4)), 0.8)
    assert rows.size == 0


def test_ratio_matches_equal_a_sorting_reference_with_ties_and_gaps():
    """The two-smallest partition agrees with a stable full sort (ties resolved to the lowest
    column, like `argmin`), also with `inf` (non-candidate) entries and single columns."""

    def by_sorting(d2, ratio):
        order = np.argsort(d2, axis=1, kind="stable")
        rows, best = np.arange(len(d2)), order[:, 0]
        second = d2[rows, order[:, 1]] if d2.shape[1] > 1 else np.inf
        ok = np.isfinite(d2[rows, best]) & (d2[rows, best] < ratio**2 * second)
        ok &= np.argmin(d2, axis=0)[best] == rows
        return rows[ok], best[ok]

    rng = np.random.default_rng(12)
    for _ in range(100):
        d2 = np.round(rng.random(rng.integers(1, 25, 2)), 1)  # many ties
        d2[rng.random(d2.shape) < 0.2] = np.inf
        for got, want in zip(stereo.ratio_matches(d2, 0.8), by_sorting(d2, 0.8)):
            np.testing.assert_array_equal(got, want)


@pytest.fixture(scope="module")
def middlebury():
    import cv2

    left = cv2.imread(str(MIDDLEBURY / "motorcycle_left.png"), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(MIDDLEBURY / "motorcycle_right.png"), cv2.IMREAD_GRAYSCALE)
    disparity = np.load(MIDDLEBURY / "motorcycle_disp.npz")["arr_0"]
    return left, right, disparity


@needs_middlebury
@pytest.mark.parametrize("method", ["epipolar", "sgbm"])
def test_stereo_features_match_middlebury_ground_truth_disparity(middlebury, method):
    """Left–right matches against the dataset's dense ground-truth disparity (bilinear at the
    sub-pixel keypoint); the Middlebury convention `left[r, c] ↔ right[r, c − d]`."""
    left, right, disparity = middlebury
    params = stereo.FeatureParameters(stereo_method=method, max_disparity=64.0)
    feats = stereo.stereo_features(left, right, params)
    assert feats.num_keypoints == 1000 and len(feats.pixels) > 300
    u, v, u_r = feats.pixels.T
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    a, b = u - u0, v - v0
    gt = ((1 - a) * (1 - b) * disparity[v0, u0] + a * (1 - b) * disparity[v0, u0 + 1]
          + (1 - a) * b * disparity[v0 + 1, u0] + a * b * disparity[v0 + 1, u0 + 1])  # fmt: skip
    ok = np.isfinite(gt)
    err = np.abs((u - u_r) - gt)[ok]
    assert np.median(err) < 0.4
    assert np.mean(err < 1.0) > 0.75
    if method == "epipolar":
        assert np.all(np.abs(feats.row_offsets) <= params.epipolar_tolerance)
        var = estimate_pixel_variance(feats, floor=0.0)
        assert 1e-4 < var < 0.2


def test_bad_images_are_refused():
    with pytest.raises(ValueError, match="differ in size"):
        stereo.stereo_features(np.zeros((20, 30), np.uint8), np.zeros((20, 31), np.uint8))
    with pytest.raises(ValueError, match="non-empty"):
        stereo.stereo_features(np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.uint8))
    with pytest.raises(ValueError, match="NaN"):
        stereo.stereo_features(np.full((8, 8), np.nan), np.zeros((8, 8)))
    empty = stereo.stereo_features(np.zeros((40, 40), np.uint8), np.zeros((40, 40), np.uint8))
    assert empty.pixels.shape == (0, 3) and empty.num_keypoints == 0
    with pytest.raises(ValueError, match=">= 10"):
        estimate_pixel_variance(empty)


def _correspondences(seed, n=120, outlier_fraction=0.4):
    """Triangulated stereo points (noisy pixels) under a known motion, with gross outliers."""
    key = jax.random.PRNGKey(seed)
    cam = jaxego.sensors.bumblebee()
    rotation = from_euler(*jnp.radians(jnp.array([1.0, -2.0, 6.0])))
    translation = jnp.array([80.0, -30.0, 120.0])
    pair = sim.simulate_stereo_pair(key, cam, rotation, translation, n, 0.1, max_points=n)
    rng = np.random.default_rng(seed)
    dst = np.array(pair.dst)
    bad = rng.random(n) < outlier_fraction
    dst[bad] += rng.normal(0.0, 400.0, (bad.sum(), 3))
    return pair, jnp.asarray(dst), jnp.asarray(~bad), rotation, translation


# one compiled kernel for the RANSAC tests: a batch of runs (vmap over keys) on one problem
_ransac_batch = jax.jit(jax.vmap(stereo.ransac_rigid, in_axes=(None, None, None, None, None, 0)))


def _ransac(src, dst, src_cov, dst_cov, mask, key):
    batch = _ransac_batch(src, dst, src_cov, dst_cov, mask, jax.random.split(key, 3))
    return batch, jax.tree.map(lambda x: x[0], batch)


def test_ransac_finds_the_inliers_and_the_motion():
    pair, dst, truly_in, rotation, translation = _correspondences(0)
    key = jax.random.PRNGKey(1)
    batch, res = _ransac(pair.src, dst, pair.src_cov, pair.dst_cov, pair.mask, key)
    assert res.result == jaxego.RESULTS.successful
    inl, truth = np.asarray(res.inliers), np.asarray(truly_in)
    assert np.mean(inl[truth]) > 0.95  # recall
    assert np.mean(truth[inl]) > 0.97  # precision
    # the refitted motion is as good as Horn's on the true inliers
    ref_r, ref_t = stereo.weighted_horn(pair.src, dst, truly_in)
    assert float(jnp.linalg.norm(res.translation - translation)) < 1.5 * float(
        jnp.linalg.norm(ref_t - translation)
    ) + 2.0
    assert float(rotation_angle(res.rotation.T @ rotation)) < np.radians(0.3)
    # every run of the vmapped batch (other keys) finds the inliers too
    assert np.all(np.asarray(batch.num_inliers) > 0.9 * truth.sum())


def test_minimal_samples_are_distinct_uniform_draws_from_the_pool():
    pool = jnp.array([True, False, True, True, False, True, True, False, False, True])
    draw = jax.jit(jax.vmap(lambda k: stereo.sample_without_replacement(k, pool, 3)))
    s = np.asarray(draw(jax.random.split(jax.random.PRNGKey(0), 20000)))
    assert np.all(np.asarray(pool)[s])
    assert np.all((s[:, 0] != s[:, 1]) & (s[:, 0] != s[:, 2]) & (s[:, 1] != s[:, 2]))
    # every one of the C(6, 3) = 20 triples equally likely: χ² test on the counts
    triples, counts = np.unique(np.sort(s, 1), axis=0, return_counts=True)
    assert len(triples) == 20
    assert scipy.stats.chisquare(counts).pvalue > 1e-3


def test_ransac_flags_too_few_points_with_finite_output():
    pair, dst, _, _, _ = _correspondences(3, n=120)
    mask = jnp.zeros(120, bool).at[:2].set(True)
    _, res = _ransac(pair.src, dst, pair.src_cov, pair.dst_cov, mask, jax.random.PRNGKey(0))
    assert res.result == jaxego.RESULTS.too_few_points
    assert int(res.num_inliers) == 0
    np.testing.assert_array_equal(np.asarray(res.rotation), np.eye(3))


def test_mahalanobis_distance_equals_numpy_reference():
    rng = np.random.default_rng(4)
    a = rng.normal(size=(5, 3, 3))
    src_cov = a @ a.transpose(0, 2, 1) + 0.1 * np.eye(3)
    b = rng.normal(size=(5, 3, 3))
    dst_cov = b @ b.transpose(0, 2, 1) + 0.1 * np.eye(3)
    src, dst = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    r = np.asarray(from_euler(0.1, -0.2, 0.3))
    t = np.array([0.5, 0.0, -0.2])
    args = (r, t, src, dst, src_cov, dst_cov)
    got = stereo.mahalanobis_distances(*(jnp.asarray(x) for x in args))
    v = dst - src @ r.T - t
    s = r @ src_cov @ r.T + dst_cov
    want = np.einsum("ni,ni->n", v, np.linalg.solve(s, v[..., None])[..., 0])
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-10)


def test_point_normals_and_their_neighbour_search():
    from jaxego.stereo._icp import _k_smallest, point_normals

    rng = np.random.default_rng(8)
    d2 = rng.random((40, 40))
    got, dist = jax.jit(lambda x: _k_smallest(x, 8))(jnp.asarray(d2))
    np.testing.assert_array_equal(np.asarray(got), np.argsort(d2, axis=1)[:, :8])
    np.testing.assert_array_equal(np.asarray(dist), np.sort(d2, axis=1)[:, :8])
    # points on the plane n·x = 500 (plus a masked outlier): every normal is ±n
    n = np.array([1.0, 2.0, 2.0]) / 3.0
    u, v = np.linalg.svd(n[None])[2][1:]
    pts = 500 * n + rng.uniform(-300, 300, (60, 1)) * u + rng.uniform(-300, 300, (60, 1)) * v
    pts[7] += 200 * n
    mask = np.ones(60, bool)
    mask[7] = False
    normals = np.asarray(jax.jit(point_normals)(jnp.asarray(pts), jnp.asarray(mask)))
    np.testing.assert_allclose(np.abs(normals[mask] @ n), 1.0, atol=1e-9)
    # fewer valid points than neighbours: each normal is that of the valid points alone
    # (a NumPy reference over those five), none of them counted twice
    few = np.zeros(60, bool)
    few[[0, 3, 11, 20, 42]] = True
    off = pts.copy()
    off[[3, 11]] += rng.normal(0, 40, (2, 3))  # off the plane, so repeats would tilt it
    got = np.asarray(jax.jit(point_normals)(jnp.asarray(off), jnp.asarray(few)))
    c = off[few] - off[few].mean(0)
    ref = np.linalg.eigh(c.T @ c)[1][:, 0]
    np.testing.assert_allclose(np.abs(got[few] @ ref), 1.0, atol=1e-9)


def test_icp_recovers_a_small_motion_without_correspondences():
    rng = np.random.default_rng(5)
    # a structured cloud (three planes, like walls and a floor), shuffled at t
    pts = np.concatenate(
        [
            np.column_stack([rng.uniform(-1e3, 1e3, 150), rng.uniform(-5e2, 5e2, 150),
                             np.full(150, 3e3)]),
            np.column_stack([np.full(150, 1e3), rng.uniform(-5e2, 5e2, 150),
                             rng.uniform(2e3, 3e3, 150)]),
            np.column_stack([rng.uniform(-1e3, 1e3, 150), np.full(150, 5e2),
                             rng.uniform(2e3, 3e3, 150)]),
        ]
    )  # fmt: skip
    rotation = np.asarray(from_euler(*jnp.radians(jnp.array([0.5, 2.0, -1.0]))))
    translation = np.array([25.0, -10.0, 30.0])
    dst = pts @ rotation.T + translation
    perm = rng.permutation(len(pts))
    src = pts + rng.normal(0, 1.0, pts.shape)
    mask = np.ones(len(pts), bool)
    res = jax.jit(stereo.icp, static_argnames="num_iterations")(
        jnp.asarray(src), jnp.asarray(dst[perm]), jnp.asarray(mask), jnp.asarray(mask),
        max_distance=200.0, num_iterations=40,
    )  # fmt: skip
    assert float(jnp.linalg.norm(res.translation - translation)) < 3.0
    assert float(rotation_angle(res.rotation.T @ jnp.asarray(rotation))) < np.radians(0.1)
    assert float(res.rms) < 3.0 and int(res.pairs.sum()) > 0.9 * len(pts)
    np.testing.assert_array_equal(np.asarray(res.correspondence)[:20], np.argsort(perm)[:20])
    # jaxego's tangent order: translation (mm², ~σ²/n) first, rotation (rad², ~σ²/(n r²) at
    # 2–3 m) last
    var = np.diag(np.asarray(res.covariance))
    assert np.all(var[:3] > 1e4 * var[3:].max()), var


def test_lab_circle_steps_are_the_papers_table_2_motions():
    """Paper B, Table 2: a 10° stop on the r = 0.678 m circle moves (117.72, 10.30, 0) mm
    (r sin θ, r(1 − cos θ); 677.9 mm reproduces the rounding). For 5° the paper lists exactly
    half of that, (58.86, 5.15, 0), which is not the 5° chord on the circle: (59.09, 2.58)."""
    poses = sim.lab_circle_poses(10.0, 3)
    rel = np.linalg.inv(poses[0]) @ poses[1]
    np.testing.assert_allclose(np.abs(rel[:3, 3]), [117.72, 0.0, 10.30], atol=0.015)
    assert np.degrees(np.arctan2(rel[0, 2], rel[2, 2])) == pytest.approx(10.0, abs=1e-9)
    poses = sim.lab_circle_poses(5.0, 3)
    rel = np.linalg.inv(poses[1]) @ poses[2]
    np.testing.assert_allclose(np.abs(rel[:3, 3]), [59.09, 0.0, 2.58], atol=0.01)
    assert np.degrees(np.arctan2(rel[0, 2], rel[2, 2])) == pytest.approx(5.0, abs=1e-9)


def test_rendered_depth_and_overlap_follow_the_geometry():
    cam = jaxego.StereoCamera(200.0, 120.0, 79.5, 59.5, width=160, height=120)
    tex = (np.random.default_rng(0).random((100, 200)) * 255).astype(np.uint8)
    # a fronto-parallel wall at z = 2000 mm, 4 m × 2 m: depth is 2000 everywhere it is seen
    wall = sim.TexturedPlane(tex, np.array([-2000.0, -1000.0, 2000.0]),
                             np.array([20.0, 0.0, 0.0]), np.array([0.0, 20.0, 0.0]))  # fmt: skip
    frame = sim.render_stereo_pair([wall], np.eye(4), cam, noise_std=0.0)
    assert np.all(np.abs(frame.depth - 2000.0) < 1e-6)
    # the right view is the left one shifted by the disparity f b / Z = 12 px
    diff = np.abs(frame.left[:, 40:120].astype(float) - frame.right[:, 28:108].astype(float))
    assert np.mean(diff) < 0.1 * np.mean(np.abs(np.diff(frame.left.astype(float), axis=1)))
    assert sim.image_overlap(frame.depth, np.eye(4), np.eye(4), cam) == 1.0
    # a sideways move by a quarter of the view width at that depth leaves 3/4 of it in view
    shift = np.eye(4)
    shift[0, 3] = 0.25 * 160 * 2000.0 / 200.0
    assert sim.image_overlap(frame.depth, np.eye(4), shift, cam) == pytest.approx(0.75, abs=0.01)
