"""Stereo back end throughput: RANSAC on 3D correspondences and ICP, float64, CPU.

RANSAC (300 correspondences, 40 % gross outliers, 256 hypotheses): jaxego's vectorised
`ransac_rigid` (jit; also vmapped over a batch of problems) vs a NumPy transcription of the same
algorithm (minimal SVD fits, MSAC on the ML Mahalanobis distance, one Horn refit) and Open3D's
`registration_ransac_based_on_correspondence` (Euclidean inlier distance, 256 iterations).
ICP (two ~800-point clouds of three planes, small motion): jaxego's point-to-plane `icp` (jit,
30 iterations) vs Open3D's point-to-plane ICP (KD-tree, 30 iterations). Ratios are measured in
this one run; quote medians.

Usage: python benchmarks/bench_stereo.py [--batch 64]
"""

import argparse

import _timing
import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jax.random as jr
import numpy as np

import jaxego
from jaxego import stereo
from jaxego.geometry import from_euler
from jaxego.sim import simulate_stereo_pair
from jaxego.stereo._ransac import CHI2_3DOF_999


def problem(seed, n=300, outliers=0.4):
    cam = jaxego.sensors.bumblebee()
    rot = from_euler(*jnp.radians(jnp.array([1.0, -2.0, 6.0])))
    trans = jnp.array([80.0, -30.0, 120.0])
    pair = simulate_stereo_pair(jr.PRNGKey(seed), cam, rot, trans, n, 0.1, max_points=n)
    rng = np.random.default_rng(seed)
    dst = np.array(pair.dst)
    bad = rng.random(n) < outliers
    dst[bad] += rng.normal(0.0, 400.0, (bad.sum(), 3))
    return pair, jnp.asarray(dst)


def numpy_ransac(src, dst, sc, dc, mask, rng, hypotheses=256, thr=CHI2_3DOF_999):
    idx_valid = np.flatnonzero(mask)

    def fit(s, d):
        s0, d0 = s.mean(0), d.mean(0)
        u, _, vt = np.linalg.svd((s - s0).T @ (d - d0))
        r = vt.T @ np.diag([1, 1, np.sign(np.linalg.det(vt.T @ u.T))]) @ u.T
        return r, d0 - r @ s0

    def maha(r, t):
        v = dst - src @ r.T - t
        s = np.einsum("ij,njk,lk->nil", r, sc, r) + dc
        return np.einsum("ni,ni->n", v, np.linalg.solve(s, v[..., None])[..., 0])

    best, best_cost = None, np.inf
    for _ in range(hypotheses):
        k = rng.choice(idx_valid, 3, replace=False)
        r, t = fit(src[k], dst[k])
        cost = np.minimum(maha(r, t)[mask], thr).sum()
        if cost < best_cost:
            best, best_cost = (r, t), cost
    inl = mask & (maha(*best) < thr)
    return fit(src[inl], dst[inl]), inl


def planes(seed, n=270):
    rng = np.random.default_rng(seed)
    p = np.concatenate([
        np.column_stack([rng.uniform(-1e3, 1e3, n), rng.uniform(-5e2, 5e2, n), np.full(n, 3e3)]),
        np.column_stack([np.full(n, 1e3), rng.uniform(-5e2, 5e2, n), rng.uniform(2e3, 3e3, n)]),
        np.column_stack([rng.uniform(-1e3, 1e3, n), np.full(n, 5e2), rng.uniform(2e3, 3e3, n)]),
    ])  # fmt: skip
    r = np.asarray(from_euler(*jnp.radians(jnp.array([0.5, 2.0, -1.0]))))
    t = np.array([25.0, -10.0, 30.0])
    dst = rng.permutation(p @ r.T + t)
    return p + rng.normal(0, 1.0, p.shape), dst, r, t


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=64)
    args = ap.parse_args()
    print(_timing.environment())
    pair, dst = problem(0)
    key = jr.PRNGKey(1)
    ours = jax.jit(stereo.ransac_rigid)
    t_compile = _timing.compile_time(
        ours, pair.src, dst, pair.src_cov, pair.dst_cov, pair.mask, key
    )
    t_ours = _timing.median_time(lambda: jax.block_until_ready(
        ours(pair.src, dst, pair.src_cov, pair.dst_cov, pair.mask, key)))  # fmt: skip
    keys = jr.split(key, args.batch)
    batched = jax.jit(jax.vmap(stereo.ransac_rigid, in_axes=(None,) * 5 + (0,)))
    problem_args = (pair.src, dst, pair.src_cov, pair.dst_cov, pair.mask)
    t_batch = _timing.median_time(
        lambda: jax.block_until_ready(batched(*problem_args, keys)), repeats=3
    )
    np_args = [np.array(x) for x in (pair.src, dst, pair.src_cov, pair.dst_cov, pair.mask)]
    rng = np.random.default_rng(0)
    t_np = _timing.median_time(lambda: numpy_ransac(*np_args, rng), repeats=3)
    res = ours(pair.src, dst, pair.src_cov, pair.dst_cov, pair.mask, key)
    print(
        f"RANSAC, n = 300, 256 hypotheses: jaxego {1e3 * t_ours:.2f} ms (compile "
        f"{t_compile:.1f} s; {int(res.num_inliers)} inliers), batch of {args.batch} "
        f"{1e3 * t_batch / args.batch:.2f} ms/problem; NumPy {1e3 * t_np:.1f} ms → "
        f"{t_np / t_ours:.1f}× (single), {t_np * args.batch / t_batch:.1f}× (batched)"
    )
    try:
        import open3d as o3d
    except ImportError:
        o3d = None
        print("Open3D not installed: peer comparison skipped")
    if o3d is not None:
        src_pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np_args[0]))
        dst_pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np_args[1]))
        corr = o3d.utility.Vector2iVector(np.column_stack([np.arange(300)] * 2))
        reg = o3d.pipelines.registration
        criteria = reg.RANSACConvergenceCriteria(256, 1.0)

        def o3d_ransac():
            return reg.registration_ransac_based_on_correspondence(
                src_pc, dst_pc, corr, 60.0,
                reg.TransformationEstimationPointToPoint(False), 3, [], criteria)  # fmt: skip

        t_o3d = _timing.median_time(o3d_ransac)
        print(
            f"  Open3D RANSAC on correspondences (60 mm gate): {1e3 * t_o3d:.2f} ms → "
            f"ours/Open3D time ratio {t_ours / t_o3d:.2f}"
        )
    src, dst_c, r_true, t_true = planes(3)
    m = jnp.ones(len(src), bool)
    icp_jit = jax.jit(lambda a, b, ma, mb: stereo.icp(a, b, ma, mb, max_distance=200.0))
    a, b = jnp.asarray(src), jnp.asarray(dst_c)
    t_c = _timing.compile_time(icp_jit, a, b, m, m)
    t_icp = _timing.median_time(lambda: jax.block_until_ready(icp_jit(a, b, m, m)))
    out = icp_jit(a, b, m, m)
    err = float(np.linalg.norm(np.asarray(out.translation) - t_true))
    print(
        f"ICP point-to-plane, {len(src)} points, 30 iterations: jaxego {1e3 * t_icp:.1f} ms "
        f"(compile {t_c:.1f} s; translation error {err:.2f} mm)"
    )
    if o3d is not None:
        s_pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
        d_pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dst_c))
        d_pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(8))
        reg = o3d.pipelines.registration

        def o3d_icp():
            return reg.registration_icp(s_pc, d_pc, 200.0, np.eye(4),
                                        reg.TransformationEstimationPointToPlane(),
                                        reg.ICPConvergenceCriteria(1e-12, 1e-12, 30))  # fmt: skip

        t_o = _timing.median_time(o3d_icp)
        e_o = float(np.linalg.norm(o3d_icp().transformation[:3, 3] - t_true))
        print(
            f"  Open3D point-to-plane ICP: {1e3 * t_o:.1f} ms (translation error {e_o:.2f} mm)"
            f" → ours/Open3D time ratio {t_icp / t_o:.2f}"
        )


if __name__ == "__main__":
    main()
