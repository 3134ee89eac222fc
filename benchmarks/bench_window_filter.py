"""Window Kalman filter: a 1000-step run with k = 5, 100 runs vmapped (given matches).

jaxego's `window_filter` (one `lax.scan`, vmapped over runs) against a NumPy loop of the same
filter equations (analytic SE(2) Jacobians, dense 3k state, Joseph update) measured in this
run; GTSAM's fixed-lag smoothers (batch Levenberg–Marquardt and iSAM2, a Python loop over
steps, the same matches as `BetweenFactorPose2`s; skipped, saying so, when `gtsam` is not
installed) on the same inputs for speed and accuracy against the simulated truth; then the cost
as k and the number of steps grow.

Usage: python benchmarks/bench_window_filter.py [--runs 100] [--steps 1000] [--k 5]
"""

import argparse
import time

import _timing
import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np

from jaxego.filtering import window_filter


def synthetic(rng, steps, k, with_truth=False):
    """Matches of a random smooth trajectory: (T, k+1, 3), covariances, validity, odometry
    (and the true poses `(T, 3)` with `with_truth`)."""
    th = np.cumsum(rng.normal(0, 0.03, steps))
    xy = np.cumsum(np.c_[150 * np.cos(th), 150 * np.sin(th)], 0)
    poses = np.c_[xy, th]

    def between(a, b):
        c, s = np.cos(a[2]), np.sin(a[2])
        d = b[:2] - a[:2]
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], b[2] - a[2]])

    mm = np.zeros((steps, k + 1, 3))
    mv = np.zeros((steps, k + 1), bool)
    sig = np.array([15.0, 12.0, 0.01])
    for t in range(1, steps):
        for j in range(k + 1):
            s = t - 1 - j
            if s >= 0:
                mm[t, j] = between(poses[s], poses[t]) + rng.normal(size=3) * sig
                mv[t, j] = True
    mc = np.broadcast_to(np.diag(sig**2), (steps, k + 1, 3, 3)).copy()
    odo = np.zeros((steps, 3))
    odo[1:] = [between(poses[t - 1], poses[t]) for t in range(1, steps)]
    oc = np.broadcast_to(np.diag([30.0**2, 30.0**2, 0.03**2]), (steps, 3, 3)).copy()
    if with_truth:
        return (mm, mc, mv, odo, oc), poses
    return mm, mc, mv, odo, oc


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _compose(a, b):
    c, s = np.cos(a[2]), np.sin(a[2])
    out = np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], _wrap(a[2] + b[2])])
    ja = np.array([[1, 0, -s * b[0] - c * b[1]], [0, 1, c * b[0] - s * b[1]], [0, 0, 1.0]])
    jb = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return out, ja, jb


def _inverse(a):
    c, s = np.cos(a[2]), np.sin(a[2])
    out = np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], _wrap(-a[2])])
    j = np.array([[-c, -s, s * a[0] - c * a[1]], [s, -c, c * a[0] + s * a[1]], [0, 0, -1.0]])
    return out, j


def _between(a, b):
    ia, ji = _inverse(a)
    out, ja, jb = _compose(ia, b)
    return out, ja @ ji, jb


def numpy_filter(mm, mc, mv, odo, oc, k):
    """The same filter as `jaxego.window_filter` (SE(2) model, no odometry fusion)."""
    steps = mm.shape[0]
    x = np.zeros(0)
    P = np.zeros((0, 0))
    out = np.zeros((steps, 3))
    for t in range(1, steps):
        n = x.size // 3
        s = x.reshape(n, 3)
        full = n == k
        ok = [mv[t, j] and t - 1 - j >= 0 for j in range(k + 1)]
        jb = n
        base = s[k - 1] if full else np.zeros(3)
        m = min(n + 1, k)
        xn = np.zeros(3 * m)
        J = np.zeros((3 * m, 3 * n))
        prev = s[0] if n else np.zeros(3)
        if ok[jb]:
            init, Jz = mm[t, jb], np.eye(3)
            Jp, Q0 = np.zeros((3, 3)), mc[t, jb]
        else:
            init, ja, jbb = _compose(prev, odo[t])
            Jz, Jp, Q0 = jbb, ja, oc[t]
        v, jba, jbb = _between(base, init)
        xn[:3] = v
        Q = np.zeros((3 * m, 3 * m))
        Q[:3, :3] = jbb @ Jz @ Q0 @ Jz.T @ jbb.T if ok[jb] else (jbb @ Jz) @ Q0 @ (jbb @ Jz).T
        if n:
            J[:3, :3] += jbb @ Jp
            if full:
                J[:3, 3 * (k - 1):] += jba
        for i in range(min(n, k - 1)):
            v, ja_, jb_ = _between(base, s[i])
            xn[3 * (i + 1):3 * (i + 2)] = v
            J[3 * (i + 1):3 * (i + 2), 3 * i:3 * i + 3] += jb_
            if full:
                J[3 * (i + 1):3 * (i + 2), 3 * (k - 1):] += ja_
        Pp = J @ P @ J.T + Q
        rows, innov, R = [], [], []
        for i in range(1, m):
            if ok[i - 1]:
                h, ja_, jb_ = _between(xn[3 * i:3 * i + 3], xn[:3])
                H = np.zeros((3, 3 * m))
                H[:, 3 * i:3 * i + 3], H[:, :3] = ja_, jb_
                rows.append(H)
                innov.append(mm[t, i - 1] - h)
                R.append(mc[t, i - 1])
        if full and ok[k - 1]:
            H = np.zeros((3, 3 * m))
            H[:, :3] = np.eye(3)
            rows.append(H)
            innov.append(mm[t, k - 1] - xn[:3])
            R.append(mc[t, k - 1])
        if rows:
            H = np.concatenate(rows)
            nu = np.concatenate(innov)
            nu[2::3] = _wrap(nu[2::3])
            Rb = np.zeros((H.shape[0],) * 2)
            for i, r in enumerate(R):
                Rb[3 * i:3 * i + 3, 3 * i:3 * i + 3] = r
            S = H @ Pp @ H.T + Rb
            K = np.linalg.solve(S, H @ Pp).T
            xn = xn + K @ nu
            IKH = np.eye(3 * m) - K @ H
            Pp = IKH @ Pp @ IKH.T + K @ Rb @ K.T
        x, P = xn, Pp
        out[t] = x[:3]
    return out, x, P


def gtsam_fixed_lag(mm, mc, mv, odo, oc, k, *, incremental):
    """GTSAM's fixed-lag smoother over the same matches: scan t gets a `BetweenFactorPose2` to
    each earlier scan it was matched with (lag k + 1 scans, so every match joins live
    variables), initialised from the match against scan t-1 (or the odometry); returns the
    online estimate of each scan's pose `(T, 3)` in scan 0's frame, made at its own step.

    GTSAM's Pose2 error lives in the tangent space at the measured relative pose; the matches'
    covariances are of (x, y, θ) in the earlier scan's frame — the same to first order for
    the small relative rotations here.
    """
    import gtsam

    key = lambda i: gtsam.symbol("x", i)
    lag = float(k + 1)
    smoother = (gtsam.IncrementalFixedLagSmoother(lag) if incremental
                else gtsam.BatchFixedLagSmoother(lag))  # fmt: skip
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    stamps = gtsam.FixedLagSmootherKeyTimestampMap()
    graph.add(gtsam.PriorFactorPose2(key(0), gtsam.Pose2(0.0, 0.0, 0.0),
                                     gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))  # fmt: skip
    values.insert(key(0), gtsam.Pose2(0.0, 0.0, 0.0))
    stamps.insert((key(0), 0.0))
    smoother.update(graph, values, stamps)
    steps = mm.shape[0]
    out = np.zeros((steps, 3))
    prev = gtsam.Pose2(0.0, 0.0, 0.0)
    for t in range(1, steps):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        used = 0
        for j in range(k + 1):
            s = t - 1 - j
            if s >= 0 and mv[t, j]:
                noise = gtsam.noiseModel.Gaussian.Covariance(mc[t, j])
                graph.add(gtsam.BetweenFactorPose2(key(s), key(t), gtsam.Pose2(*mm[t, j]), noise))
                used += 1
        first = mm[t, 0] if mv[t, 0] else odo[t]
        if used == 0:
            graph.add(gtsam.BetweenFactorPose2(key(t - 1), key(t), gtsam.Pose2(*odo[t]),
                                               gtsam.noiseModel.Gaussian.Covariance(oc[t])))
        values.insert(key(t), prev.compose(gtsam.Pose2(*first)))
        stamps.insert((key(t), float(t)))
        smoother.update(graph, values, stamps)
        prev = smoother.calculateEstimatePose2(key(t))
        out[t] = [prev.x(), prev.y(), prev.theta()]
    return out


def _errors(est, truth):
    """RMS of the online global position error (mm) and of the per-step ego-motion error
    (mm, rad) of `est (T, 3)` against `truth (T, 3)`."""
    d = np.linalg.norm(est[:, :2] - truth[:, :2], axis=1)
    ego_e = np.array([_between(est[t - 1], est[t])[0] for t in range(1, len(est))])
    ego_t = np.array([_between(truth[t - 1], truth[t])[0] for t in range(1, len(truth))])
    de = ego_e - ego_t
    de[:, 2] = _wrap(de[:, 2])
    return np.sqrt(np.mean(d**2)), np.sqrt(np.mean(de[:, :2] ** 2)), np.sqrt(np.mean(de[:, 2] ** 2))


def compare_gtsam(rng, args, fn_poses):
    """Speed and accuracy of GTSAM's fixed-lag smoothers against the window filter on the
    same matches (a few runs timed one by one, scaled to the batch)."""
    try:
        import gtsam  # noqa: F401
    except ImportError:
        print("\nGTSAM: not installed (pip install gtsam) — comparison skipped")
        return
    n = args.gtsam_runs
    sets = [synthetic(rng, args.steps, args.k, with_truth=True) for _ in range(n)]
    stacked = [jnp.asarray(np.stack([d[0][i] for d in sets])) for i in range(5)]
    est_jax = np.asarray(fn_poses(*stacked))
    t_jax = _timing.median_time(lambda: jax.block_until_ready(fn_poses(*stacked)), repeats=3)
    t_jax = t_jax / n * args.runs
    rows = [("jaxego window_filter (vmap)", t_jax, f"{n} runs vmapped, scaled to {args.runs}")]
    acc = {"jaxego window_filter": [_errors(est_jax[i], sets[i][1]) for i in range(n)]}
    for name, inc in (("GTSAM IncrementalFixedLagSmoother (iSAM2)", True),
                      ("GTSAM BatchFixedLagSmoother (LM)", False)):  # fmt: skip
        t0 = time.perf_counter()
        ests = [gtsam_fixed_lag(*d[0], args.k, incremental=inc) for d in sets]
        rows.append((name, (time.perf_counter() - t0) / n * args.runs,
                     f"{n} runs timed, scaled to {args.runs}"))  # fmt: skip
        acc[name] = [_errors(e, d[1]) for e, d in zip(ests, sets)]
    from importlib.metadata import version

    print(f"\nGTSAM {version('gtsam')}: "
          f"{args.runs} runs × {args.steps} steps, k = {args.k}, same matches")  # fmt: skip
    _timing.report(rows, "jaxego window_filter (vmap)")
    print("accuracy against the truth (RMS over the runs' steps; online estimates):")
    print(f"   {'':42s} {'global position':>16s} {'ego-motion x,y':>15s} {'ego θ':>10s}")
    for name, e in acc.items():
        e = np.sqrt(np.mean(np.square(e), axis=0))
        print(f"   {name:42s} {e[0]:13.1f} mm {e[1]:12.2f} mm {e[2] * 1e3:7.2f} mrad")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--gtsam-runs", type=int, default=3, help="runs timed for GTSAM (scaled)")
    args = ap.parse_args()
    print("environment:", _timing.environment())
    rng = np.random.default_rng(0)
    data = [synthetic(rng, args.steps, args.k) for _ in range(args.runs)]
    stacked = [jnp.asarray(np.stack([d[i] for d in data])) for i in range(5)]
    fn = jax.jit(jax.vmap(lambda *a: window_filter(*a, k=args.k).final_state.poses))
    c = _timing.compile_time(fn, *stacked)
    t_jax = _timing.median_time(lambda: jax.block_until_ready(fn(*stacked)), repeats=args.repeats)
    # the NumPy loop on 3 runs (per-run time scaled to the batch)
    t0 = time.perf_counter()
    for d in data[:3]:
        _, x_np, _ = numpy_filter(*d, args.k)
    t_np = (time.perf_counter() - t0) / 3 * args.runs
    x_jax = np.asarray(fn(*stacked))[2].reshape(-1)
    agree = np.max(np.abs(x_jax[: x_np.size] - x_np))
    print(f"\n{args.runs} runs × {args.steps} steps, k = {args.k} (compile {c:.1f} s); "
          f"final window agrees to {agree:.1e}")  # fmt: skip
    _timing.report(
        [("jaxego window_filter (vmap)", t_jax, ""), ("NumPy loop, same filter", t_np,
         "3 runs timed, scaled to the batch")],
        "jaxego window_filter (vmap)",
    )  # fmt: skip
    poses_fn = jax.jit(jax.vmap(lambda *a: window_filter(*a, k=args.k).poses))
    compare_gtsam(rng, args, poses_fn)
    print("\nscaling (one run vmapped ×100, median):")
    for k, steps in [(3, 250), (5, 250), (10, 250), (5, 500), (5, 1000)]:
        d = [synthetic(rng, steps, k) for _ in range(args.runs)]
        st = [jnp.asarray(np.stack([x[i] for x in d])) for i in range(5)]
        f = jax.jit(jax.vmap(lambda *a, k=k: window_filter(*a, k=k).final_state.poses))
        f(*st)
        tt = _timing.median_time(lambda: jax.block_until_ready(f(*st)), repeats=3)
        print(f"   k = {k:2d}, steps = {steps:4d}: {tt * 1e3:8.1f} ms ({tt / steps / args.runs * 1e6:.2f} µs per step and run)")


if __name__ == "__main__":
    main()
