"""Scan-match step: M = 360 bearings, a 15 × 15 × 31 lattice, k + 1 = 6 previous profiles.

jaxego's `scan_match` vmapped over the 6 previous profiles (one jit call: the work of one
window-filter step) against a plain vectorised NumPy implementation of the same kernel
(predicted view by scatter-min, surface interpolation, θ shifts, clipped Diff, response,
moments), measured in this run; then the throughput of a vmapped batch of steps, the cost
as M, the lattice cells and k double (should be ~2× each), and the coarse-to-fine search
(`CoarseToFine`) against the exhaustive lattice: cells evaluated, time split, the largest
difference of the answers, and a wide search (±1 m, ±30° at 50 mm and 1° cells).

Usage: python benchmarks/bench_scan_match.py [--dtype float64|float32] [--repeats 7]
       [--section all|step|search] [--markdown docs/results/scan-match.md]
"""

import argparse
import dataclasses
import math
from pathlib import Path

import _timing
import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jax.random as jr
import numpy as np

import jaxego
from jaxego import result_index, sim


def numpy_step(cur_v, cur_ok, prev_v, prev_ok, positions, theta_c, n_theta, bf, sigma, tau,
               max_gap=200.0, gap_ratio=0.1, max_hole=8, kappa=1.0):  # fmt: skip
    """Vectorised NumPy version of one scan match (omnistereo, full circle, hard clip)."""
    m = cur_v.shape[0]
    step = 2 * np.pi / m
    phi = -np.pi + step * np.arange(m)
    cos, sin = np.cos(phi), np.sin(phi)
    r = np.where(prev_ok, bf / np.where(prev_ok, prev_v, 1.0), 1.0)
    px, py = r * cos, r * sin
    same_next = prev_ok & np.roll(prev_ok, -1)
    gap = np.hypot(np.roll(px, -1) - px, np.roll(py, -1) - py)
    same_next &= gap < max_gap + gap_ratio * np.maximum(r, np.roll(r, -1))
    same_prev = np.roll(same_next, 1)
    P = positions.shape[0]
    rx, ry = px[None] - positions[:, :1], py[None] - positions[:, 1:]
    rho = np.hypot(rx, ry)
    k = (np.mod(np.arctan2(ry, rx) - theta_c + np.pi + 0.5 * step, 2 * np.pi) - 0.5 * step) / step
    bins = np.mod(np.floor(k + 0.5).astype(np.int64), m)
    seen = prev_ok[None] & (rho > 0)
    bins = np.where(seen, bins, m)
    flat = bins + (m + 1) * np.arange(P)[:, None]
    best = np.full(P * (m + 1), np.inf)
    np.minimum.at(best, flat.ravel(), np.where(seen, rho, np.inf).ravel())
    is_w = seen & (rho <= best[flat])
    winner = np.full(P * (m + 1), -1)
    idx = np.broadcast_to(np.arange(m), (P, m))
    np.maximum.at(winner, np.where(is_w, flat, (m + 1) * np.arange(P)[:, None] + m).ravel(), idx.ravel())
    winner = winner.reshape(P, m + 1)[:, :m]
    filled = winner >= 0
    w = np.where(filled, winner, 0)
    b = np.arange(m)[None]
    off = lambda j: np.mod(np.take_along_axis(k, j, 1) - b + 0.5 * m, m) - 0.5 * m
    off_w = off(w)
    use_prev = off_w >= 0
    cand = np.mod(np.where(use_prev, w - 1, w + 1), m)
    same = np.where(use_prev, same_prev[w], same_next[w])
    straddles = same & np.take_along_axis(bins < m, cand, 1) & (off(cand) * off_w <= 0)
    below = np.full((P, m), -1)
    above = np.full((P, m), m)
    for s in range(max_hole, 0, -1):
        below = np.where(np.roll(filled, s, 1), np.mod(b - s, m), below)
        above = np.where(np.roll(filled, -s, 1), np.mod(b + s, m), above)
    has_both = (below >= 0) & (above < m)
    j_lo = np.take_along_axis(winner, np.clip(below, 0, m - 1), 1)
    j_hi = np.take_along_axis(winner, np.clip(above, 0, m - 1), 1)
    hole_ok = has_both & (j_lo != j_hi) & (np.hypot(px[j_hi] - px[j_lo], py[j_hi] - py[j_lo])
                                           < max_gap + gap_ratio * np.maximum(r[j_lo], r[j_hi]))
    p_idx = np.where(filled, w, np.where(has_both, j_lo, 0))
    q_idx = np.where(filled, cand, np.where(has_both, j_hi, 0))
    pair_ok = np.where(filled, straddles, hole_ok)
    ang = -np.pi + step * b + theta_c
    ux, uy = np.cos(ang), np.sin(ang)
    ax_, ay = px[p_idx] - positions[:, :1], py[p_idx] - positions[:, 1:]
    ex, ey = px[q_idx] - px[p_idx], py[q_idx] - py[p_idx]
    den = ux * ey - uy * ex
    ok = np.abs(den) > 1e-9
    dsafe = np.where(ok, den, 1.0)
    rs = (ax_ * ey - ay * ex) / dsafe
    ss = (ax_ * uy - ay * ux) / dsafe
    seg = pair_ok & ok & (ss >= 0) & (ss <= 1) & (rs > 0)
    rho_hat = np.where(seg, rs, np.where(filled, np.hypot(ax_, ay), 1.0))
    pred = bf / rho_hat
    valid = filled | seg
    # first-order variance: dD/dD_p for a point is (bf/ρ²)(u·(o-c)/ρ)(r²/bf) = (r/ρ)² cos
    var = np.where(valid, (r[p_idx] / rho_hat) ** 4 * sigma**2, 1.0)
    h = (n_theta - 1) // 2
    sums = np.zeros((P, n_theta))
    cnt = np.zeros((P, n_theta), int)
    ext = lambda a: np.concatenate([a[:, m - h:], a, a[:, :h]], 1)
    ev, evar, eok = ext(pred), ext(var), ext(valid)
    for t in range(n_theta):
        both = eok[:, t:t + m] & cur_ok[None]
        d = np.minimum((cur_v[None] - ev[:, t:t + m]) ** 2 / (sigma**2 + evar[:, t:t + m]), tau)
        sums[:, t] = np.where(both, d, 0.0).sum(1)
        cnt[:, t] = both.sum(1)
    diff = sums / np.maximum(cnt, 1)
    z = np.where(cnt >= 10, diff, np.inf)
    wts = np.exp(-kappa * (z - z.min()))
    wts /= wts.sum()
    return wts


def make_step(key, m, shape, k):
    sensor = jaxego.sensors.paper_a_omnistereo()
    scene = sim.cluttered_room_scene(jr.PRNGKey(7), num_bearings=m)
    keys = jr.split(key, k)
    pairs = jax.vmap(lambda kk: sim.simulate_scan_pair(kk, scene))(keys)
    return pairs, sensor


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--section", default="all", choices=["all", "step", "search"])
    ap.add_argument("--markdown", default=None, help="also write the search table here")
    args = ap.parse_args()
    dtype = jnp.dtype(args.dtype)
    print("environment:", _timing.environment(), "dtype", args.dtype)

    def compiled(m, shape, k, batch=None):
        pairs, sensor = make_step(jr.PRNGKey(0), m, shape, k)
        cast = lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x
        pairs = jax.tree_util.tree_map(cast, pairs)
        sensor = jax.tree_util.tree_map(cast, sensor)
        params = jaxego.MatchParameters().astype(dtype)
        one = lambda c, p, mu, S: jaxego.scan_match(
            c, p, mu, S, sensor=sensor, lattice_shape=shape, params=params, throw=False
        )
        # one step: the current profile against k previous ones (their own priors)
        step = jax.vmap(one, in_axes=(None, 0, 0, 0))
        cur = jax.tree_util.tree_map(lambda a: a[0], pairs.current)
        fn = jax.jit(step)
        arg = (cur, pairs.previous, pairs.prior_mean, pairs.prior_cov)
        if batch:
            fn = jax.jit(jax.vmap(step, in_axes=(None, 0, 0, 0)))
            tile = lambda a: jnp.broadcast_to(a, (batch, *a.shape))
            arg = (cur, *jax.tree_util.tree_map(tile, arg[1:]))
        c = _timing.compile_time(fn, *arg)
        t = _timing.median_time(lambda: jax.block_until_ready(fn(*arg)), repeats=args.repeats)
        return t, c, pairs

    if args.section in ("all", "search"):
        search_section(args, dtype)
    if args.section == "search":
        return
    shape = jaxego.LatticeShape(15, 15, 31)
    t, c, pairs = compiled(360, shape, 6)
    print(f"\n1. one step: M=360, lattice 15×15×31 = {shape.num_cells} cells, k+1 = 6 profiles "
          f"(compile {c:.1f} s)")  # fmt: skip
    # NumPy reference on the same inputs (same lattice positions as jaxego's scaled rule)
    cur_v = np.asarray(pairs.current.values[0], np.float64)
    cur_ok = np.asarray(pairs.current.valid[0])
    lat = jax.vmap(lambda mu, S: jaxego.scan_matching.lattice_positions(
        mu, S, shape, bearing_step=2 * math.pi / 360))(pairs.prior_mean, pairs.prior_cov)  # fmt: skip
    tau = float(jaxego.scan_matching.chi2_threshold(jnp.asarray(0.99)))

    def numpy_all():
        for i in range(6):
            numpy_step(cur_v, cur_ok, np.asarray(pairs.previous.values[i]),
                       np.asarray(pairs.previous.valid[i]),
                       np.asarray(lat.positions[i]).reshape(-1, 2),
                       float(lat.theta_centre[i]), 31, 45000.0, 1.0, tau)  # fmt: skip

    t_np = _timing.median_time(numpy_all, repeats=max(3, args.repeats // 2))
    _timing.report(
        [("jaxego scan_match (vmap over 6)", t, ""), ("vectorised NumPy, same kernel", t_np, "")],
        "jaxego scan_match (vmap over 6)",
    )
    print(f"   target < 2 ms per step: measured {t * 1e3:.1f} ms")

    tb, cb, _ = compiled(360, shape, 6, batch=args.batch)
    print(f"\n2. throughput: vmapped batch of {args.batch} steps: {tb * 1e3:.1f} ms "
          f"({tb / args.batch * 1e3:.1f} ms per step, {args.batch * 6 / tb:.0f} matches/s)")

    print("\n3. scaling (each doubled from M=180, lattice 15×15×15, k+1=3):")
    base_shape = jaxego.LatticeShape(15, 15, 15)
    t0, _, _ = compiled(180, base_shape, 3)
    rows = [("base", t0)]
    rows.append(("M ×2 (360)", compiled(360, base_shape, 3)[0]))
    rows.append(("cells ×2 (n_θ 31)", compiled(180, jaxego.LatticeShape(15, 15, 31), 3)[0]))
    rows.append(("k ×2 (6 profiles)", compiled(180, base_shape, 6)[0]))
    for name, tt in rows:
        print(f"   {name:20s} {tt * 1e3:8.2f} ms   ratio to base {tt / t0:5.2f}")


def search_section(args, dtype):
    """Coarse-to-fine against exhaustive on the paper step and on a wide search."""
    pairs, sensor = make_step(jr.PRNGKey(0), 360, None, 6)
    cast = lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x  # noqa: E731
    pairs = jax.tree_util.tree_map(cast, pairs)
    sensor = jax.tree_util.tree_map(cast, sensor)
    paper = jaxego.LatticeShape(15, 15, 31)
    # ±1 m and ±30° at the paper's cells (50 mm, one 1° bearing bin): 41 × 41 × 61
    wide = jaxego.LatticeShape(41, 41, 61, spacing=50.0, rule="fixed")
    lines = []

    def out(text=""):
        print(text)
        lines.append(text)

    out(f"environment: {_timing.environment()}, dtype {args.dtype}")
    out()
    out("| lattice | matcher | search | cells evaluated (median per match; outcomes) | time per step "
        "(6 matches) | ratio to exhaustive | max mean difference / σ (successful matches) | "
        "max covariance difference / (σᵢσⱼ) |")  # fmt: skip
    out("|---|---|---|---|---|---|---|---|")
    results = {}
    for lat_name, shape in (("paper 15×15×31", paper), ("wide 41×41×61", wide)):
        for m_name, base in (("first lattice only", jaxego.MatchParameters(
                covariance="response", refinement_passes=0)), ("default", jaxego.MatchParameters())):  # fmt: skip
            fns, res = {}, {}
            # under vmap a batched fallback would run for every match (a select), so the
            # vmapped step flags instead; the sequential step (lax.map) falls back
            for s_name, search, batched in (
                    ("exhaustive", jaxego.Exhaustive(), True),
                    ("coarse-to-fine (vmap, flag)", jaxego.CoarseToFine(fallback="flag"), True),
                    ("coarse-to-fine (lax.map, fallback)", jaxego.CoarseToFine(), False),
                    ("coarse only (+1 block)", jaxego.CoarseToFine(max_blocks=1,
                                                                   fallback="flag"), True)):  # fmt: skip
                params = dataclasses.replace(base, search=search).astype(dtype)
                one = lambda c, p, mu, S, params=params, shape=shape: jaxego.scan_match(  # noqa: E731
                    c, p, mu, S, sensor=sensor, lattice_shape=shape, params=params, throw=False)
                # six matches of six simulated pairs (each current against its previous)
                if batched:
                    fn = jax.jit(jax.vmap(one))
                else:
                    fn = jax.jit(lambda *a, one=one: jax.lax.map(lambda b: one(*b), a))
                arg = (pairs.current, pairs.previous, pairs.prior_mean, pairs.prior_cov)
                res[s_name] = jax.block_until_ready(fn(*arg))
                fns[s_name] = lambda fn=fn, arg=arg: jax.block_until_ready(fn(*arg))
            times = _timing.interleaved_medians(fns, repeats=args.repeats)
            ref = res["exhaustive"]
            sd = np.sqrt(np.diagonal(np.asarray(ref.covariance, np.float64), axis1=1, axis2=2))
            for s_name in fns:
                r = res[s_name]
                # the answers compared where both are answers (a flagged match is the prior)
                both = (np.asarray(result_index(r.result)) == 0) & (np.asarray(result_index(ref.result)) == 0)
                dm = np.max(np.abs(np.asarray(r.mean - ref.mean, np.float64)) / sd, axis=1)
                c0, c1 = np.asarray(ref.covariance, np.float64), np.asarray(r.covariance, np.float64)
                dc = np.max(np.abs(c1 - c0) / np.sqrt(np.einsum("bii,bjj->bij", c0, c0)),
                            axis=(1, 2))  # fmt: skip
                dm = float(np.max(dm[both], initial=0.0))
                dc = float(np.max(dc[both], initial=0.0))
                cells = int(np.median(np.asarray(r.cells_evaluated)))
                flagged = int(np.sum(np.asarray(result_index(r.result))
                                     == result_index(jaxego.RESULTS.search_unresolved)))
                n_ok = int(np.sum(np.asarray(result_index(r.result)) == 0))
                outcome = f"({n_ok} of 6 successful" + (f", {flagged} unresolved)"
                                                        if flagged else ")")
                same = s_name != "coarse only (+1 block)"
                out(f"| {lat_name} | {m_name} | {s_name} | {cells} of {shape.num_cells} {outcome} | "
                    f"{times[s_name] * 1e3:.1f} ms | {times['exhaustive'] / times[s_name]:.2f}× | "
                    f"{dm:.1e} | {dc:.1e} |" if same else
                    f"| {lat_name} | {m_name} | {s_name} | {cells} of {shape.num_cells} {outcome} | "
                    f"{times[s_name] * 1e3:.1f} ms | {times['exhaustive'] / times[s_name]:.2f}× | "
                    "(not an answer) | |")  # fmt: skip
            results[(lat_name, m_name)] = times
    base_step = results[("paper 15×15×31", "default")]["exhaustive"]
    wide_ctf = results[("wide 41×41×61", "default")]["coarse-to-fine (vmap, flag)"]
    out()
    out(f"wide search, coarse-to-fine, against the default matcher's paper step (exhaustive): "
        f"{wide_ctf / base_step:.2f}× its time (target ≤ 2×)")  # fmt: skip
    if args.markdown:
        Path(args.markdown).write_text(
            "# Coarse-to-fine lattice search\n\nWritten by `python benchmarks/bench_scan_match.py "
            "--section search --markdown docs/results/scan-match.md`: one step of 6 matches "
            "(M = 360, omnistereo), `jit(vmap)`, medians of interleaved runs on the machine "
            "named below; the coarse-to-fine rows are compared with the exhaustive lattice's "
            "answer in the same run.\n\n" + "\n".join(lines) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
