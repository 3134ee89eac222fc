"""Window Kalman filter: a 1000-step run with k = 5, 100 runs vmapped (given matches).

jaxego's `window_filter` (one `lax.scan`, vmapped over runs) against a NumPy loop of the same
filter equations (analytic SE(2) Jacobians, dense 3k state, Joseph update) measured in this
run; then the cost as k and the number of steps grow. GTSAM's fixed-lag smoother is not
compared: GTSAM does not install from the package index here.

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


def synthetic(rng, steps, k):
    """Matches of a random smooth trajectory: (T, k+1, 3), covariances, validity, odometry."""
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


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=5)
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
