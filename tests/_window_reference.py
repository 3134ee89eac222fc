"""A growing-dimension NumPy reference of the window filter (state size grows 3, 6, …, 3k
during start-up), with finite-difference Jacobians — independent of the masked JAX filter."""

import numpy as np


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def compose(a, b):
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap(a[2] + b[2])])


def inverse(a):
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], wrap(-a[2])])


def between(a, b):
    return compose(inverse(a), b)


def jac(f, x, eps=1e-6):
    x = np.asarray(x, float)
    f0 = f(x)
    out = np.zeros((f0.size, x.size))
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = eps
        diff = f(x + d) - f(x - d)
        out[:, i] = diff / (2 * eps)
    return out


def run(mm, mc, mv, odo, oc, k, fuse_odometry=False, return_nis=False):
    """Returns per-step global poses, their covariances, and the final (slots, P); with
    `return_nis`, also each step's normalised innovation squared and its Gaussian
    log-likelihood log N(ν; 0, S)."""
    T = mm.shape[0]
    slots = np.zeros((0,))
    P = np.zeros((0, 0))
    G, Gc = np.zeros(3), np.zeros((3, 3))
    poses, covs, egos = [np.zeros(3)], [np.zeros((3, 3))], [np.zeros(3)]
    nis = [0.0]  # per step: the normalised innovation squared of the update
    loglik = [0.0]  # and log N(ν; 0, S)
    for t in range(1, T):
        n = slots.size // 3
        full = n == k
        ok = [mv[t, j] and t - 1 - j >= 0 for j in range(k + 1)]
        jb = n
        ok_b = ok[jb]

        def f(x, z, u, n=n, full=full, ok_b=ok_b):
            s = x.reshape(n, 3)
            base = s[k - 1] if full else np.zeros(3)
            prev = s[0] if n > 0 else np.zeros(3)
            init = z if ok_b else compose(prev, u)
            out = [between(base, init)] + [between(base, s[i]) for i in range(min(n, k - 1))]
            return np.concatenate(out)

        z_b, u = mm[t, jb], odo[t]
        pred = f(slots, z_b, u)
        Js = jac(lambda x: f(x, z_b, u), slots) if n else np.zeros((pred.size, 0))
        Q = (jac(lambda z: f(slots, z, u), z_b) @ mc[t, jb] @ jac(lambda z: f(slots, z, u), z_b).T
             if ok_b else
             jac(lambda v: f(slots, z_b, v), u) @ oc[t] @ jac(lambda v: f(slots, z_b, v), u).T)
        Pp = Js @ P @ Js.T + Q
        m = pred.size // 3
        # observations
        hs, zs, rs = [], [], []
        for i in range(1, m):
            if ok[i - 1]:
                hs.append(lambda x, i=i: between(x.reshape(m, 3)[i], x.reshape(m, 3)[0]))
                zs.append(mm[t, i - 1])
                rs.append(mc[t, i - 1])
        if full and ok[k - 1]:
            hs.append(lambda x: x.reshape(m, 3)[0])
            zs.append(mm[t, k - 1])
            rs.append(mc[t, k - 1])
        if fuse_odometry:
            if m > 1:
                hs.append(lambda x: between(x.reshape(m, 3)[1], x.reshape(m, 3)[0]))
            else:
                hs.append(lambda x: x.reshape(m, 3)[0])
            zs.append(odo[t])
            rs.append(oc[t])
        if hs:
            H = np.concatenate([jac(h, pred) for h in hs])
            nu = np.concatenate([z - h(pred) for h, z in zip(hs, zs)])
            nu[2::3] = wrap(nu[2::3])
            R = np.zeros((H.shape[0], H.shape[0]))
            for i, r in enumerate(rs):
                R[3 * i:3 * i + 3, 3 * i:3 * i + 3] = r
            S = H @ Pp @ H.T + R
            nis.append(float(nu @ np.linalg.solve(S, nu)))
            loglik.append(-0.5 * (nis[-1] + np.linalg.slogdet(S)[1] + nu.size * np.log(2 * np.pi)))
            K = Pp @ H.T @ np.linalg.inv(S)
            x = pred + K @ nu
            x[2::3] = wrap(x[2::3])
            Pn = (np.eye(x.size) - K @ H) @ Pp
            Pn = 0.5 * (Pn + Pn.T)
        else:
            x, Pn = pred, Pp
            nis.append(0.0)
            loglik.append(0.0)
        if full:
            leave = slots.reshape(n, 3)[k - 1]
            J1 = jac(lambda g: compose(g, leave), G)
            J2 = jac(lambda l: compose(G, l), leave)
            Gc = J1 @ Gc @ J1.T + J2 @ P[3 * (k - 1):, 3 * (k - 1):] @ J2.T
            G = compose(G, leave)
        slots, P = x, Pn
        s0 = slots[:3]
        J1 = jac(lambda g: compose(g, s0), G)
        J2 = jac(lambda l: compose(G, l), s0)
        poses.append(compose(G, s0))
        covs.append(J1 @ Gc @ J1.T + J2 @ P[:3, :3] @ J2.T)
        egos.append(between(slots[3:6], s0) if slots.size > 3 else s0)
    out = (np.array(poses), np.array(covs), np.array(egos), slots, P)
    return (*out, np.array(nis), np.array(loglik)) if return_nis else out
