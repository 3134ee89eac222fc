"""A straightforward NumPy float64 reference of paper A's scan match (loops allowed).

Written from SPEC §A2 independently of the JAX kernel: plain Python loops over bins,
candidates and bearings; the predicted variance by central finite differences of the
reference's own prediction (the kernel uses `jax.linearize`).
"""

import math

import numpy as np


class Sensor:
    """Plain-Python sensor: kind 'omni' (D = b f / r) or 'laser' (D = r)."""

    def __init__(self, kind, sigma, baseline=1.0, focal=1.0):
        self.kind, self.sigma, self.bf = kind, float(sigma), float(baseline) * float(focal)

    def to_meas(self, r):
        return self.bf / r if self.kind == "omni" else r

    def to_range(self, d):
        return self.bf / d if self.kind == "omni" else d


def _wrap_offset(d, m, circular):
    if circular:
        d = (d + 0.5 * m) % m - 0.5 * m
    return d


def predicted_view(values, valid, phi_min, step, pos, theta_c, sensor, max_gap, gap_ratio=0.0,
                   max_hole=8, cell_cov=None):
    """Returns (values, variance, valid) of the predicted view (see the kernel's docstring)."""
    m = len(values)
    circular = abs(m * step - 2 * math.pi) < 1e-9

    def predict(vals, pos=pos, theta_c=theta_c):
        pts = [None] * m
        for j in range(m):
            if valid[j]:
                r = sensor.to_range(vals[j])
                pts[j] = np.array([r * math.cos(phi_min + j * step), r * math.sin(phi_min + j * step)])
        kk = [None] * m
        rho = [None] * m
        bins = [None] * m
        for j in range(m):
            if pts[j] is None:
                continue
            rel = pts[j] - pos
            rho[j] = math.hypot(rel[0], rel[1])
            a = math.atan2(rel[1], rel[0])
            k = ((a - theta_c - phi_min + 0.5 * step) % (2 * math.pi) - 0.5 * step) / step
            b = max(0, math.floor(k + 0.5))
            if circular:
                b %= m
            kk[j] = k
            if b < m:
                bins[j] = b
        winner = [-1] * m
        for j in range(m):
            b = bins[j]
            if b is None:
                continue
            w = winner[b]
            if w < 0 or rho[j] < rho[w] or (rho[j] == rho[w] and j > w):
                winner[b] = j

        def same(i, j):
            if pts[i] is None or pts[j] is None:
                return False
            r_max = max(np.linalg.norm(pts[i]), np.linalg.norm(pts[j]))
            sep = abs(i - j)
            if circular:
                sep = min(sep, m - sep)
            return np.linalg.norm(pts[i] - pts[j]) < max_gap + gap_ratio * max(sep, 1) * r_max

        def neighbour(j, d):
            n = j + d
            if circular:
                return n % m
            return n if 0 <= n < m else None

        def hit(b, i, j):
            u = np.array([math.cos(phi_min + b * step + theta_c), math.sin(phi_min + b * step + theta_c)])
            p, q = pts[i] - pos, pts[j] - pos
            e = q - p
            den = u[0] * e[1] - u[1] * e[0]
            if abs(den) <= 1e-9 * (abs(e).sum() + abs(p).sum()):
                return None
            r = (p[0] * e[1] - p[1] * e[0]) / den
            s = (p[0] * u[1] - p[1] * u[0]) / den
            if -1e-9 <= s <= 1 + 1e-9 and r > 0:
                return r
            return None

        out = np.ones(m)
        ok = np.zeros(m, bool)
        for b in range(m):
            w = winner[b]
            if w >= 0:
                off = _wrap_offset(kk[w] - b, m, circular)
                n = neighbour(w, -1 if off >= 0 else 1)
                r = None
                if n is not None and bins[n] is not None and same(w, n):
                    if _wrap_offset(kk[n] - b, m, circular) * off <= 0:
                        r = hit(b, w, n)
                if r is None:
                    r = rho[w]
                out[b], ok[b] = sensor.to_meas(r), True
                continue
            lo = hi = None
            for s in range(1, max_hole + 1):
                c = b - s
                if circular:
                    c %= m
                if 0 <= c < m and winner[c] >= 0:
                    lo = winner[c]
                    break
            for s in range(1, max_hole + 1):
                c = b + s
                if circular:
                    c %= m
                if 0 <= c < m and winner[c] >= 0:
                    hi = winner[c]
                    break
            if lo is None or hi is None or lo == hi or not same(lo, hi):
                continue
            r = hit(b, lo, hi)
            if r is not None:
                out[b], ok[b] = sensor.to_meas(r), True
        return out, ok

    base, ok = predict(np.asarray(values, float))
    var = np.zeros(m)
    for j in range(m):  # finite-difference error propagation, one source reading at a time
        if not valid[j]:
            continue
        h = 1e-6 * max(1.0, abs(values[j]))
        vp, vm = np.array(values, float), np.array(values, float)
        vp[j] += h
        vm[j] -= h
        (fp, okp), (fm, okm) = predict(vp), predict(vm)
        g = np.where(ok & okp & okm, (fp - fm) / (2 * h), 0.0)
        var += g**2 * sensor.sigma**2
    if cell_cov is not None:  # spread over the lattice cell, by finite differences too
        grads = []
        for d in range(3):
            h = 1e-6 if d < 2 else 1e-7
            dp = np.zeros(3)
            dp[d] = h
            fp, _ = predict(np.asarray(values, float), pos + dp[:2], theta_c + dp[2])
            fm, _ = predict(np.asarray(values, float), pos - dp[:2], theta_c - dp[2])
            grads.append((fp - fm) / (2 * h))
        g = np.stack(grads, -1)
        var += np.einsum("bi,ij,bj->b", g, cell_cov, g)
    return base, np.where(ok, var, 1.0), ok


def diff_lattice(cur_values, cur_valid, prev_values, prev_valid, phi_min, step, positions,
                 theta_c, n_theta, sensor, tau, max_gap, min_common, gap_ratio=0.0,
                 cell_cov=None):
    """Diff (P, n_theta) and counts by loops (hard clip)."""
    m = len(cur_values)
    circular = abs(m * step - 2 * math.pi) < 1e-9
    h = (n_theta - 1) // 2
    P = len(positions)
    diff = np.zeros((P, n_theta))
    count = np.zeros((P, n_theta), int)
    for p in range(P):
        pv, pvar, pok = predicted_view(prev_values, prev_valid, phi_min, step, positions[p],
                                       theta_c, sensor, max_gap, gap_ratio, cell_cov=cell_cov)
        for t in range(n_theta):
            s, n = 0.0, 0
            for i in range(m):
                j = i + t - h
                if circular:
                    j %= m
                if not (0 <= j < m) or not (cur_valid[i] and pok[j]):
                    continue
                d = (cur_values[i] - pv[j]) ** 2 / (sensor.sigma**2 + pvar[j])
                s += min(d, tau)
                n += 1
            count[p, t] = n
            diff[p, t] = s / n if n >= min_common else np.nan
    return diff, count


def lattice(prior_mean, prior_cov, n_u, n_v, n_theta, step, n_sigma, spacing):
    """Scaled-rule lattice: positions (n_u*n_v, 2), theta offsets, axes, steps."""
    xy = 0.5 * (prior_cov[:2, :2] + prior_cov[:2, :2].T)
    w, v = np.linalg.eigh(xy)  # ascending
    axes = v[:, ::-1]
    lam = w[::-1]
    steps = np.sqrt((2 * n_sigma * np.sqrt(np.clip(lam, 0, None)) / np.array([n_u, n_v])) ** 2
                    + (1e-3 * spacing) ** 2)
    pos = []
    for i in range(n_u):
        for j in range(n_v):
            off = np.array([(i - (n_u - 1) / 2) * steps[0], (j - (n_v - 1) / 2) * steps[1]])
            pos.append(prior_mean[:2] + axes @ off)
    thetas = (np.arange(n_theta) - (n_theta - 1) / 2) * step
    return np.array(pos), thetas, axes, steps


def moments(diff, positions, thetas, theta_c, axes, steps, kappa, step):
    """Response-weighted mean and covariance (+ floor) of a (P, T) Diff with NaN = invalid."""
    ok = ~np.isnan(diff)
    z = np.where(ok, diff, np.inf)
    w = np.where(ok, np.exp(-kappa * (z - z[ok].min())), 0.0)
    w /= w.sum()
    poses = np.array([[x, y, t] for (x, y) in positions for t in thetas]).reshape(-1, 3)
    ww = w.reshape(-1)
    mean = ww @ poses
    c = poses - mean
    cov = (c * ww[:, None]).T @ c
    floor = np.zeros((3, 3))
    floor[:2, :2] = axes @ np.diag(steps**2 / 12) @ axes.T
    floor[2, 2] = step**2 / 12
    mean[2] += theta_c
    return mean, cov + floor, w
