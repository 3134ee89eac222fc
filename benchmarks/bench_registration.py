"""Registration throughput: n = 100 points, a batch of 500 problems, float64, CPU.

Closed form (jaxego, one vmapped jit call) vs Open3D's point-to-point estimation and a NumPy SVD,
each in a Python loop over the batch; joint ML (jaxego) vs `scipy.optimize.least_squares` in a
loop on the same whitened residuals; small_gicp's GICP on the same clouds for scale (it solves a
different problem: it searches correspondences itself). Ratios are measured in this one run.

Usage: python benchmarks/bench_registration.py [--batch 500] [--points 100] [--study]
"""

import argparse
import time

import _timing
import jax

jax.config.update("jax_enable_x64", True)
import jax.random as jr
import numpy as np
import scipy.optimize
from scipy.spatial.transform import Rotation

import jaxego
from jaxego.experiments import paper_b_motion
from jaxego.sim import simulate_stereo_pair


def numpy_svd(src, dst):
    sc, dc = src.mean(0), dst.mean(0)
    u, _, vt = np.linalg.svd((src - sc).T @ (dst - dc))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1, 1, d]) @ u.T
    return r, dc - r @ sc


def scipy_ml(src, dst, sc, dc, r0, t0):
    def residual(p):
        r = Rotation.from_rotvec(p[:3]).as_matrix() @ r0
        v = dst - src @ r.T - (t0 + p[3:])
        s = np.einsum("ij,njk,lk->nil", r, sc, r) + dc
        l = np.linalg.cholesky(s)
        return np.linalg.solve(l, v[..., None])[..., 0].ravel()

    return scipy.optimize.least_squares(residual, np.zeros(6), method="lm", xtol=1e-10, ftol=1e-10)


def batched_ml(solver: str):
    """The ML registration of a batch `(src, dst, src_cov, dst_cov, mask)`: one vmapped jit."""
    return jax.jit(
        jax.vmap(
            lambda a, c, s_, d_, m: jaxego.register(
                a, c, s_, d_, objective="ml", solver=solver, mask=m, throw=False
            )
        )
    )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=500)
    ap.add_argument("--points", type=int, default=100)
    ap.add_argument("--loop", type=int, default=100, help="problems timed in the Python-loop peers")
    ap.add_argument("--repeats", type=int, default=21, help="interleaved rounds (closed form)")
    ap.add_argument("--study", action="store_true", help="also time the whole registration-study")
    args = ap.parse_args()
    print(_timing.environment())
    cam = jaxego.sensors.bumblebee()
    rotation, translation = paper_b_motion()
    n, b = args.points, args.batch
    pairs = jax.vmap(
        lambda k: simulate_stereo_pair(k, cam, rotation, translation, n, 0.5, max_points=n)
    )(jr.split(jr.PRNGKey(0), b))
    src, dst, sc, dc, mask = pairs.src, pairs.dst, pairs.src_cov, pairs.dst_cov, pairs.mask
    np_src, np_dst, np_sc, np_dc = (np.array(x) for x in (src, dst, sc, dc))

    # ---- closed form -------------------------------------------------------------------
    closed = jax.jit(jax.vmap(lambda a, c, m: jaxego.register(a, c, mask=m, throw=False)))
    c_closed = _timing.compile_time(closed, src, dst, mask)
    loop = min(args.loop, b)
    fns = {
        "ours": lambda: jax.block_until_ready(closed(src, dst, mask)),
        "numpy": lambda: [numpy_svd(np_src[i], np_dst[i]) for i in range(loop)],
    }
    try:
        import open3d as o3d

        est = o3d.pipelines.registration.TransformationEstimationPointToPoint()
        corr = o3d.utility.Vector2iVector(np.stack([np.arange(n)] * 2, -1))
        clouds = [
            (
                o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np_src[i])),
                o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np_dst[i])),
            )
            for i in range(loop)
        ]
        fns["open3d"] = lambda: [est.compute_transformation(s, d, corr) for s, d in clouds]
        check = np.asarray(est.compute_transformation(*clouds[0], corr))
        r_ref, _ = numpy_svd(np_src[0], np_dst[0])
        assert np.allclose(check[:3, :3], r_ref, atol=1e-8), "Open3D and SVD disagree"
    except ImportError as e:  # libusb-1.0-0 missing, or open3d not installed
        print(f"Open3D skipped: {e}")
    # interleaved rounds (the machine's speed drifts): warm (each call after an untimed one
    # of its own, data in cache) and cold (each after the others, its data evicted)
    rows = []
    for warm in (True, False):
        med = _timing.interleaved_medians(fns, repeats=args.repeats, warm=warm)
        tag = "warm" if warm else "cold cache"
        rows += [
            (f"jaxego closed form (vmap), {tag}", med["ours"] / b, f"compile {c_closed:.2f} s"),
            (f"NumPy SVD loop, {tag}", med["numpy"] / loop, ""),
        ]
        if "open3d" in med:
            rows.append(
                (f"Open3D {o3d.__version__} point-to-point loop, {tag}", med["open3d"] / loop, "")
            )
    print(f"\nclosed form, n = {n}, per registration")
    _timing.report(rows[: len(rows) // 2], baseline=rows[0][0])
    _timing.report(rows[len(rows) // 2 :], baseline=rows[len(rows) // 2][0])

    # ---- joint ML ----------------------------------------------------------------------
    ml, newton = batched_ml("joint"), batched_ml("newton")
    c_ml = _timing.compile_time(ml, src, dst, sc, dc, mask)
    c_newton = _timing.compile_time(newton, src, dst, sc, dc, mask)
    out = ml(src, dst, sc, dc, mask)
    out_newton = newton(src, dst, sc, dc, mask)
    med = _timing.interleaved_medians(
        {
            "joint": lambda: jax.block_until_ready(ml(src, dst, sc, dc, mask)),
            "newton": lambda: jax.block_until_ready(newton(src, dst, sc, dc, mask)),
        },
        repeats=9,
    )
    t_ml, t_newton = med["joint"] / b, med["newton"] / b
    loop_ml = min(20, b)
    inits = [numpy_svd(np_src[i], np_dst[i]) for i in range(loop_ml)]
    t_scipy = (
        _timing.median_time(
            lambda: [
                scipy_ml(np_src[i], np_dst[i], np_sc[i], np_dc[i], *inits[i])
                for i in range(loop_ml)
            ],
            repeats=3,
        )
        / loop_ml
    )
    ref = scipy_ml(np_src[0], np_dst[0], np_sc[0], np_dc[0], *inits[0])
    t_ref = inits[0][1] + ref.x[3:]
    agree = np.abs(t_ref - np.asarray(out.translation[0])).max()
    rows = [
        (
            "jaxego joint ML (vmap)",
            t_ml,
            f"compile {c_ml:.2f} s, median {np.median(out.num_steps):.0f} GN steps",
        ),
        (
            "jaxego ML, solver='newton' (vmap)",
            t_newton,
            f"compile {c_newton:.2f} s, median {np.median(out_newton.num_steps):.0f} Newton steps, "
            f"max {np.max(out_newton.num_steps)}; same optimum to "
            f"{np.abs(np.asarray(out_newton.translation - out.translation)).max():.1e} mm",
        ),
        ("scipy least_squares loop", t_scipy, f"same optimum to {agree:.1e} mm"),
    ]
    try:
        import small_gicp

        t_gicp = (
            _timing.median_time(
                lambda: [
                    small_gicp.align(
                        np_dst[i] / 1e3,
                        np_src[i] / 1e3,
                        registration_type="GICP",
                        downsampling_resolution=1e-3,
                        max_correspondence_distance=0.5,
                    )
                    for i in range(loop)
                ],
                repeats=3,
            )
            / loop
        )
        rows.append(
            ("small_gicp GICP loop (own correspondences)", t_gicp, "different problem, for scale")
        )
    except ImportError as e:
        print(f"small_gicp skipped: {e}")
    print(f"\nmaximum likelihood, n = {n}, per registration")
    _timing.report(rows, baseline=rows[0][0])

    if args.study:
        from jaxego.experiments import registration_study

        t0 = time.perf_counter()
        st = registration_study(jr.PRNGKey(0), progress=False)
        wall = time.perf_counter() - t0
        print(
            f"\nregistration-study (500 trials × {len(st.point_counts)} counts × 2 noise levels × "
            f"{len(st.methods)} methods): wall {wall:.1f} s (compile {st.compile_seconds:.1f} s, "
            f"run {st.run_seconds:.1f} s)"
        )


if __name__ == "__main__":
    main()
