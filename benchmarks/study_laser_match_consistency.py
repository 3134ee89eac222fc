r"""How good are the laser matches? Three checks on a log's own scans (no relations).

Usage: python benchmarks/study_laser_match_consistency.py [--windows 512] [--log PATH]

1. **Chains against direct matches.** For windows of L consecutive moving scans, the L
   consecutive matches composed ($p_{t-L+1,t-L} \oplus \dots \oplus p_{t,t-1}$) and the direct
   match $p_{t,t-L}$ estimate the same motion. Their difference, in the direct match's frame
   and along its direction of motion, has mean zero if the matches are unbiased. A bias per
   match that does not depend on the baseline (e.g. from the predicted view's binning)
   enters the chain L times and the direct match once, so it shows as a mean difference of
   (L − 1) b; a bias proportional to the motion cancels and is not seen. With the stated
   covariances (the chain's composed to first order, the direct one's added; treated as
   independent) the mean NEES of the difference should be 3.
2. **Prior pull.** The same consecutive pairs matched with the prior moved 20 mm forward:
   the estimate should not follow it (the response does not contain the prior).
3. **The laser's σ.** At each consecutive match, the difference of every common bearing
   between the current reading and the predicted view, normalised by its model standard
   deviation $\sigma\sqrt{1 + g_b}$ ($g_b$ the view's propagated variance for σ = 1), has
   scale σ if the model holds. Printed: the robust scale (median |z| / 0.6745, iterated to a
   fixed point, since the matches depend on σ), the scales that the 75 % and 90 % quantiles
   imply, and the fraction beyond the χ² clip.

4. With `--innovations`: the window filter's own outlying updates on the whole log (default
   window), broken down by the step's length and turn.
5. With `--symmetric`: checks 1–3 with `symmetric_scan_match` (each pair matched both ways,
   the midpoint), and the disagreement of the forward and the inverted backward match on the
   consecutive pairs.

The pipeline's priors and lattice (odometry with its calibrated noise, twice the covariance
for the window), σ = 10 mm unless `--sigma`.

Measured: see the README (Intel section, "How good are the matches?"; session 14).
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import norm

from jaxego import data, io
from jaxego.geometry import se2_between, se2_compose, se2_inverse
from jaxego.pipelines import (
    calibrate_odometry_noise,
    laser_match_parameters,
    laser_odometry,
    plan_laser_lattice,
)
from jaxego.pipelines._laser_odometry import LASER_SIGMA_MM, MM
from jaxego.scan_matching import predicted_view, scan_match, symmetric_scan_match
from jaxego.sensors import LaserSensor, RangeProfile

BATCH = 64


def make_matcher(grid, shape, params, symmetric=False):
    """A jitted, vmapped match of stacked pairs: mean, covariance, RESULTS code and the
    normalised bearing differences at the match (`z`, `common`), for a traced σ."""
    matcher = symmetric_scan_match if symmetric else scan_match

    def one(cur_v, cur_ok, prev_v, prev_ok, mu, c, sigma):
        cur, prev = RangeProfile(cur_v, cur_ok, *grid), RangeProfile(prev_v, prev_ok, *grid)
        res = matcher(cur, prev, mu, c, sensor=LaserSensor(sigma), lattice_shape=shape,
                      params=params, throw=False)  # fmt: skip
        view = predicted_view(prev, res.mean[:2], res.mean[2], sensor=LaserSensor(1.0),
                              max_gap=params.max_gap, gap_ratio=params.gap_ratio,
                              max_hole_bins=params.max_hole_bins)  # fmt: skip
        common = view.valid & cur_ok
        z = jnp.where(common, (cur_v - view.values) / jnp.sqrt(1.0 + view.variance), 0.0)
        return res.mean, res.covariance, res.result._value, z, common

    fn = jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0, 0, 0, None)))
    return fn


def match(fn, prof, cur, prev, mu, cov, sigma):
    """Match scans `cur` against `prev` (index arrays) in padded batches: NumPy outputs."""
    n = len(cur)
    pad = -n % BATCH
    ext = lambda a: np.concatenate([a, np.repeat(a[-1:], pad, axis=0)])  # noqa: E731
    cur, prev, mu, cov = ext(cur), ext(prev), ext(mu), ext(cov)
    dtype = prof.values.dtype
    outs = []
    for lo in range(0, len(cur), BATCH):
        c, p = cur[lo : lo + BATCH], prev[lo : lo + BATCH]
        mu_b, cov_b = (jnp.asarray(a[lo : lo + BATCH], dtype) for a in (mu, cov))
        outs.append(fn(prof.values[c], prof.valid[c], prof.values[p], prof.valid[p], mu_b, cov_b,
                       jnp.asarray(sigma, dtype)))  # fmt: skip
    return [np.concatenate([np.asarray(o[i]) for o in outs])[:n] for i in range(5)]


def compose_chain(means, covs):
    """Compose `(L, N, 3)` consecutive motions (oldest first) with first-order covariance."""
    jac_a = jax.vmap(jax.jacfwd(se2_compose, argnums=0))
    jac_b = jax.vmap(jax.jacfwd(se2_compose, argnums=1))
    mean, cov = jnp.asarray(means[0]), jnp.asarray(covs[0])
    for m, c in zip(means[1:], covs[1:]):
        m, c = jnp.asarray(m), jnp.asarray(c)
        ja, jb = jac_a(mean, m), jac_b(mean, m)
        cov = ja @ cov @ jnp.swapaxes(ja, -1, -2) + jb @ c @ jnp.swapaxes(jb, -1, -2)
        mean = se2_compose(mean, m)
    return np.asarray(mean), np.asarray(cov)


def innovation_breakdown(log, noise):
    """4. The window filter's outlying updates (χ² probability of the NIS > 0.99) on the whole
    log with the pipeline's default window, by the step's odometry length, turn, turn rate and
    change of turn rate (the last two test motion distortion during the sweep), and how they
    cluster in time."""
    res = laser_odometry(log, noise=noise, robust=None)  # the paper's Gaussian filter
    sol = res.solution
    nis = np.asarray(sol.innovation_nis, np.float64)
    dof = np.asarray(sol.innovation_dof)
    prob = np.asarray(jax.scipy.special.gammainc(np.maximum(dof, 1) / 2.0, nis / 2.0))
    upd = dof > 0
    out = upd & (prob > 0.99)
    inc = log.odometry(scale=MM)
    step, turn = np.hypot(inc[:, 0], inc[:, 1]), np.degrees(np.abs(inc[:, 2]))
    rate = np.degrees(inc[:, 2]) / np.r_[np.inf, np.diff(log.timestamps)]  # °/s over the step
    rate_change = np.abs(np.r_[0.0, np.diff(rate)])
    print(f"\nfilter updates beyond their χ² 99 % quantile: {out.sum()} of {upd.sum()} "
          f"({100 * out.sum() / upd.sum():.1f} %; consistent: 1 %)")  # fmt: skip
    for name, x, edges in (("step (mm)", step, (0, 5, 30, 60, 200)),
                           ("turn (°)", turn, (0, 0.5, 2, 5, 30)),
                           ("|turn rate| (°/s)", np.abs(rate), (0, 2, 10, 30, 60, 500)),
                           ("|change of turn rate| (°/s)", rate_change,
                            (0, 2, 10, 30, 60, 500))):  # fmt: skip
        cells = []
        for lo, hi in zip(edges[:-1], edges[1:]):
            b = upd & (x > lo) & (x <= hi) if lo else upd & (x <= hi)
            cells.append(f"({lo}, {hi}]: {100 * out[b].mean():.1f} % of {b.sum()}")
        print(f"  by {name}: " + "; ".join(cells))
    gaps = np.diff(np.nonzero(out)[0])
    print(f"  clustered in time: {100 * np.mean(gaps == 1):.0f} % follow another outlier, "
          f"{100 * np.mean(gaps <= 5):.0f} % within 5 scans")  # fmt: skip


def forward_backward(fn, prof, inc, cov, moving, args):
    """5. Consecutive moving pairs matched forward and backward (the swapped scans from the
    inverted prior, J Σ Jᵀ), the backward estimate inverted: their difference against the
    stated covariances."""
    rng = np.random.default_rng(5)
    cands = np.nonzero(moving)[0]
    ts = np.sort(rng.choice(cands[cands > 0], size=min(args.windows, len(cands) - 1),
                            replace=False))  # fmt: skip
    jac = np.asarray(jax.vmap(jax.jacfwd(se2_inverse))(jnp.asarray(inc[ts])))
    prior_b = np.asarray(se2_inverse(jnp.asarray(inc[ts])))
    cov_b = jac @ cov[ts] @ np.swapaxes(jac, -1, -2)
    mf, cf, kf, _, _ = match(fn, prof, ts, ts - 1, inc[ts], cov[ts], args.sigma)
    mb, cb, kb, _, _ = match(fn, prof, ts - 1, ts, prior_b, cov_b, args.sigma)
    jb = np.asarray(jax.vmap(jax.jacfwd(se2_inverse))(jnp.asarray(mb)))
    mbi, cbi = np.asarray(se2_inverse(jnp.asarray(mb))), jb @ cb @ np.swapaxes(jb, -1, -2)
    ok = (kf == 0) & (kb == 0)
    d = np.array(se2_between(jnp.asarray(mf[ok]), jnp.asarray(mbi[ok])))
    d[:, 2] = np.angle(np.exp(1j * d[:, 2]))
    nees = np.einsum("ni,nij,nj->n", d, np.linalg.inv(cf[ok] + cbi[ok]), d)
    rms = np.sqrt(np.mean(d**2, axis=0))
    print(f"\nforward vs inverted backward match on {ok.sum()} consecutive pairs: RMS "
          f"{rms[0]:.2f} / {rms[1]:.2f} mm, {np.degrees(rms[2]):.4f}° (stated median σ_θ "
          f"{np.degrees(np.sqrt(np.median(cf[ok, 2, 2]))):.4f}° each); NEES of the difference "
          f"mean {nees.mean():.2f}, median {np.median(nees):.2f} (χ²(3): 3, 2.37)")  # fmt: skip


def standard_error(x):
    return float(np.std(x, ddof=1) / np.sqrt(len(x)))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--windows", type=int, default=512)
    ap.add_argument("--lengths", default="2,3,6", help="window lengths L (scans)")
    ap.add_argument("--sigma", type=float, default=LASER_SIGMA_MM)
    ap.add_argument("--innovations", action="store_true",
                    help="also run the pipeline over the whole log and break its outlying "
                         "filter updates down by motion")  # fmt: skip
    ap.add_argument("--log", default=None, help="a CARMEN log (default: the vendored Intel log)")
    ap.add_argument("--symmetric", action="store_true", help="symmetric matches (check 5)")
    args = ap.parse_args()
    log = io.read_carmen(args.log or data.intel_log())
    params = laser_match_parameters()
    noise = calibrate_odometry_noise(log)
    inc = log.odometry(scale=MM)
    cov = 2.0 * np.asarray(noise.covariance(jnp.asarray(inc)))  # the window's prior
    shape = plan_laser_lattice(cov / 2.0, bearing_step=log.bearing_step, params=params)
    prof = log.profiles(scale=MM)
    fn = make_matcher((log.bearing_min, log.bearing_step), shape, params, args.symmetric)
    dist = np.hypot(inc[:, 0], inc[:, 1])
    moving = dist > 20.0
    rng = np.random.default_rng(2)
    print(f"{log.num_scans} scans; lattice {shape}; σ = {args.sigma} mm; windows of moving "
          f"scans (every step > 20 mm); "
          f"{'symmetric' if args.symmetric else 'forward'} matches")  # fmt: skip
    if args.symmetric:
        forward_backward(make_matcher((log.bearing_min, log.bearing_step), shape, params), prof,
                         inc, cov, moving, args)  # fmt: skip

    # 1. chains against direct matches
    print("\n| L | windows | baseline (mm) | chain − direct: forward (mm) | per extra match (mm) | "
          "lateral (mm) | heading (°) | RMS forward / lateral (mm), heading (°) | mean NEES (3) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for length in (int(v) for v in args.lengths.split(",")):
        ends = np.nonzero(np.convolve(moving, np.ones(length), "full")[: len(moving)]
                          == length)[0]  # fmt: skip
        ends = ends[ends >= length]
        ts = np.sort(rng.choice(ends, size=min(args.windows, len(ends)), replace=False))
        steps = [match(fn, prof, ts - j, ts - j - 1, inc[ts - j], cov[ts - j], args.sigma)
                 for j in range(length - 1, -1, -1)]  # oldest first  # fmt: skip
        chain, chain_cov = compose_chain([s[0] for s in steps], [s[1] for s in steps])
        odo = compose_chain([inc[ts - j] for j in range(length - 1, -1, -1)],
                            [cov[ts - j] for j in range(length - 1, -1, -1)])  # fmt: skip
        direct, direct_cov, code, _, _ = match(fn, prof, ts, ts - length, odo[0], odo[1],
                                               args.sigma)  # fmt: skip
        ok = (code == 0) & np.all([s[2] == 0 for s in steps], axis=0)
        diff = np.array(se2_between(jnp.asarray(direct[ok]), jnp.asarray(chain[ok])))
        diff[:, 2] = np.angle(np.exp(1j * diff[:, 2]))
        u = direct[ok, :2] / np.linalg.norm(direct[ok, :2], axis=1, keepdims=True)
        fwd = np.sum(diff[:, :2] * u, axis=1)
        lat = u[:, 0] * diff[:, 1] - u[:, 1] * diff[:, 0]
        # the chain's covariance is in the frame of scan t − L, like the direct match's; the
        # difference's first-order covariance is their sum (rotated into the direct frame)
        c, s = np.cos(direct[ok, 2]), np.sin(direct[ok, 2])
        rot = np.zeros((ok.sum(), 3, 3))
        rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1] = c, s, -s, c
        rot[:, 2, 2] = 1.0
        total = rot @ (chain_cov[ok] + direct_cov[ok]) @ np.swapaxes(rot, -1, -2)
        nees = np.einsum("ni,nij,nj->n", diff, np.linalg.inv(total), diff)
        deg = np.degrees
        base = np.linalg.norm(direct[ok, :2], axis=1).mean()
        se_f, se_l = standard_error(fwd), standard_error(lat)
        print(f"| {length} | {ok.sum()} | {base:.0f} | {fwd.mean():+.2f} ± {se_f:.2f} "
              f"| {fwd.mean() / (length - 1):+.2f} | {lat.mean():+.2f} ± {se_l:.2f} | "
              f"{deg(diff[:, 2].mean()):+.4f} ± {deg(standard_error(diff[:, 2])):.4f} | "
              f"{np.sqrt(np.mean(fwd**2)):.1f} / {np.sqrt(np.mean(lat**2)):.1f}, "
              f"{deg(np.sqrt(np.mean(diff[:, 2] ** 2))):.3f} | {nees.mean():.1f} |")  # fmt: skip

    # 2. prior pull, and 3. the laser's σ, on consecutive moving pairs
    cands = np.nonzero(moving)[0]
    ts = np.sort(rng.choice(cands[cands > 0], size=min(args.windows, len(cands) - 1),
                            replace=False))  # fmt: skip
    m0, _, k0, _, _ = match(fn, prof, ts, ts - 1, inc[ts], cov[ts], args.sigma)
    u0 = inc[ts, :2] / np.linalg.norm(inc[ts, :2], axis=1, keepdims=True)
    moved = inc[ts].copy()
    moved[:, :2] += 20.0 * u0
    m1, _, k1, _, _ = match(fn, prof, ts, ts - 1, moved, cov[ts], args.sigma)
    ok = (k0 == 0) & (k1 == 0)
    follow = np.sum((m1[ok, :2] - m0[ok, :2]) * u0[ok], axis=1)
    print(f"\nprior moved 20 mm forward on {ok.sum()} consecutive pairs: the estimate moves "
          f"{follow.mean():+.2f} ± {standard_error(follow):.2f} mm along it (RMS change "
          f"{np.sqrt(np.mean((m1[ok, :2] - m0[ok, :2]) ** 2) * 2):.2f} mm)")  # fmt: skip
    tau = 2.0 * float(jax.scipy.special.erfinv(jnp.asarray(float(params.chi2_level)))) ** 2
    sigma, history, beyond = args.sigma, [args.sigma], None
    for _ in range(5):
        _, _, code, z, common = match(fn, prof, ts, ts - 1, inc[ts], cov[ts], sigma)
        use = common & (code == 0)[:, None]
        a = np.abs(z[use])
        if beyond is None:  # at the pipeline's σ
            beyond = float(np.mean(a**2 > tau * args.sigma**2))
        sigma = float(np.median(a) / norm.ppf(0.75))
        history.append(sigma)
        if abs(history[-1] - history[-2]) < 0.01 * history[-2]:
            break
    q75, q90 = (float(np.quantile(a, q) / norm.ppf(0.5 + q / 2)) for q in (0.75, 0.9))
    if args.innovations:
        innovation_breakdown(log, noise)
    print(f"laser σ from {use.sum()} common bearings: robust (MAD) {sigma:.2f} mm (iterates "
          f"{', '.join(f'{h:.2f}' for h in history)}); from the 75 % / 90 % quantiles of |z| "
          f"{q75:.2f} / {q90:.2f} mm; beyond the χ² clip at σ = {args.sigma:g} mm: "
          f"{100 * beyond:.1f} % of the bearings")  # fmt: skip


if __name__ == "__main__":
    main()
