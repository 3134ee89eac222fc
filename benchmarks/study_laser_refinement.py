r"""Choosing the laser pipeline's refinement lattice by numerical convergence (no relations).

Usage: python benchmarks/study_laser_refinement.py [--pairs 512] [--log PATH]

The matcher's estimate is a response-weighted mean over a lattice: a quadrature of the
continuous response. A refinement pass (`MatchParameters.refinement_passes`) re-centres a
3 × 3 × P lattice on the previous pass's mean, with its P orientations spread over ±n_σ σ_θ
of the previous pass's covariance, so the θ step is h = 2 n_σ σ_θ / P. When h is wider than
the response, the weighted mean snaps to the nearest candidate: a quantisation error that is
not in the data but in the arithmetic, and that a chain of 13,631 matches accumulates as a
heading random walk.

The rule: on scan pairs of the log itself (consecutive moving scans, the pipeline's prior:
odometry with its calibrated noise, the pipeline's lattice), compare each candidate setting
(passes, P) with a converged reference (8 passes, P = 7) and take the cheapest candidate whose
RMS deviation from it is at most `--tolerance` (1.0) of the reference's own median standard
deviation, in θ and in x-y: the discretisation error is then no larger than the precision the
matcher itself states. (A tighter tolerance cannot be met: the reference and a finer one,
10 passes with P = 9, differ by ~0.6 σ_θ — below about one σ the response is not smooth
enough for the lattice quadrature to converge further.) Only the log's scans and odometry are
used — never the evaluation relations.

Measured (session 14, Intel log, 512 pairs, float32, the session-13 kernel; reference median
σ_θ 0.0179°, σ_xy 1.41 mm; finer vs reference 0.686 σ_θ, 0.348 σ_xy; ms/pair of a vmapped
batch of 64). Until session 14 the ms/pair column was wrong: the script compiled a batch of 2
and then timed the batches of 64, so the column included their compilation (session 12:
8.5–27 ms/pair). The rule does not use it; candidates are ordered by passes × P.

| passes | θ phases | RMS Δθ / σ_θ | RMS Δxy / σ_xy | ms/pair |
|---|---|---|---|---|
| 0 | – | 8.917 | 3.824 | 0.37 |
| 1 | 2 (session 5–11 default) | 7.679 | 2.957 | 0.41 |
| 1 | 3 | 5.894 | 2.701 | 0.43 |
| 1 | 5 | 4.152 | 2.548 | 0.54 |
| 2 | 3 | 3.542 | 1.840 | 0.51 |
| 3 | 3 | 2.351 | 1.358 | 0.57 |
| 2 | 5 | 2.040 | 1.636 | 0.64 |
| 3 | 5 | 1.277 | 1.028 | 0.82 |
| **4** | **5** | **0.881** | **0.621** | **0.92** |
| 5 | 5 | 0.795 | 0.441 | 1.00 |
| 4 | 7 | 1.045 | 0.569 | 1.27 |

With `--sigma 6.41` (the laser σ that `study_laser_match_consistency.py` estimated first, by
MAD), 4 × 5 deviates 1.454 σ_θ / 1.173 σ_xy and 6 × 5 is the cheapest within tolerance
(0.967 / 0.530); the finer setting then differs from the reference by 1.087 σ_θ.

The rule's choice, 4 passes of 3 × 3 × 5, is the pipeline's default since session 12.
Re-run in session 13 on the faster kernel (float32 rounding differs; reference median σ_θ
0.0179°, finer vs reference 0.686 / 0.348): 4 × 5 0.881 / 0.621 (its ms/pair then, 9.28, and
session 12's 22.56 included compilation, see above), 5 × 5 0.795 / 0.441, 3 × 5 1.277 /
1.028, 4 × 7 1.045 / 0.569 — the same choice.
One θ phase in the first pass instead of two (8–13 % cheaper a laser step), against the usual
two-phase-seeded reference (`--main-phases 1 --reference-main-phases 2`): 3 × 5 1.328 / 0.788,
4 × 5 1.104 / 0.571, 5 × 5 0.906 / 0.458 — it needs a fifth pass, which costs more than the
phase saves, so the first pass keeps two phases. Also
compared (`--no-finer --candidates …`, same reference): 2 × 3 × 3 × 7 2.016 / 1.553, 2 × 9 phases
2.014 / 1.640, 3 × 7 phases 1.402 / 0.901, 4 × 3 phases 1.618 / 0.861, 5 × 3 phases 1.106 /
0.658, 6 × 3 phases 0.865 / 0.572 (within tolerance, more views than 4 × 5 and slower in a
single-call timing: 3.6 vs 3.2 ms a match), 4 × 4 phases 1.261 / 0.639; a narrower refinement
extent (n_σ 1.5 or 2 instead of 3, tried in a scratch build) converged *worse* (1.7–3.0 σ_θ
with 2–3 passes): it cuts the response off. The main pass with one θ phase instead of two
and 4 × 5 refinement: 0.840 / 0.566, no faster in single-call timing. Re-running the 4 × 5 row
gave 0.884 / 0.572 (float32 batch results vary in the last bits between compilations).
"""

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxego import data, io
from jaxego.pipelines import calibrate_odometry_noise, laser_match_parameters, plan_laser_lattice
from jaxego.pipelines._laser_odometry import LASER_SIGMA_MM, MM
from jaxego.scan_matching import LatticeShape, scan_match
from jaxego.sensors import LaserSensor, RangeProfile

#: (refinement passes, θ phases of the refinement lattice), cheapest first (cost ∝ passes · P)
CANDIDATES = ((0, 0), (1, 2), (1, 3), (1, 5), (2, 3), (3, 3), (2, 5), (3, 5), (4, 5), (5, 5),
              (4, 7))
REFERENCE = (8, 7)
FINER = (10, 9)


def match_pairs(pairs, grid, shape, passes, phases, sigma=LASER_SIGMA_MM):
    """Means `(N, 3)`, covariances `(N, 3, 3)`, codes and seconds per pair of the stacked
    `pairs = (current values, valid, previous values, valid, prior means, prior covariances)`,
    matched with `LaserSensor(sigma)`."""
    sensor = LaserSensor(sigma)
    params = laser_match_parameters()
    refine = LatticeShape(3, 3, 1, phases) if passes else None
    params = dataclasses.replace(params, refinement_passes=passes, refinement_shape=refine)

    @jax.jit
    @jax.vmap
    def one(cur_v, cur_ok, prev_v, prev_ok, mu, c):
        res = scan_match(RangeProfile(cur_v, cur_ok, *grid), RangeProfile(prev_v, prev_ok, *grid),
                         mu, c, sensor=sensor, lattice_shape=shape, params=params,
                         throw=False)  # fmt: skip
        return res.mean, res.covariance, res.result._value

    def batch(lo, hi):
        return one(*(a[lo:hi] for a in pairs))

    jax.block_until_ready(batch(0, 64))  # compile the timed batch shape first
    t0 = time.perf_counter()
    num = len(pairs[0])
    out = [batch(lo, lo + 64) for lo in range(0, num, 64)]
    out = [np.concatenate([np.asarray(o[i]) for o in out]) for i in range(3)]
    return (*out, (time.perf_counter() - t0) / num)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=512)
    ap.add_argument("--tolerance", type=float, default=1.0)
    ap.add_argument("--candidates", default=None, metavar="N,P;N,P",
                    help="settings (passes, θ phases) to compare, e.g. '2,7;6,3' "
                         "(default: CANDIDATES)")  # fmt: skip
    ap.add_argument("--main-phases", type=int, default=2,
                    help="sub-bin θ phases of the first (paper) lattice pass (pipeline: 2)")
    ap.add_argument("--reference-main-phases", type=int, default=None,
                    help="θ phases of the reference's first pass (default: --main-phases), to "
                         "compare candidates seeded differently with one reference")  # fmt: skip
    ap.add_argument("--no-finer", action="store_true", help="skip the finer-vs-reference check")
    ap.add_argument("--log", default=None, help="a CARMEN log (default: the vendored Intel log)")
    ap.add_argument("--sigma", type=float, default=LASER_SIGMA_MM, help="the laser's σ (mm)")
    args = ap.parse_args()
    log = io.read_carmen(args.log or data.intel_log())
    noise = calibrate_odometry_noise(log)
    inc = log.odometry(scale=MM)
    cov_all = np.asarray(noise.covariance(jnp.asarray(inc)))
    shape = plan_laser_lattice(cov_all, bearing_step=log.bearing_step,
                               params=laser_match_parameters(),
                               theta_phases=args.main_phases)  # fmt: skip
    d = np.hypot(inc[:, 0], inc[:, 1])
    moving = np.nonzero((np.arange(len(d)) > 0) & ((d > 1.0) | (np.abs(inc[:, 2]) > 1e-3)))[0]
    rng = np.random.default_rng(1)  # not the noise calibration's pairs (seed 0)
    idx = np.sort(rng.choice(moving, size=min(args.pairs, len(moving)), replace=False))
    pad = -len(idx) % 64
    idx = np.r_[idx, np.full(pad, idx[-1])]
    prof = log.profiles(scale=MM)
    dtype = prof.values.dtype
    pairs = (prof.values[idx], prof.valid[idx], prof.values[idx - 1], prof.valid[idx - 1],
             jnp.asarray(inc[idx], dtype),
             jnp.asarray(2.0 * cov_all[idx], dtype))  # the window's prior  # fmt: skip
    grid = (log.bearing_min, log.bearing_step)
    n = len(idx) - pad
    print(f"{n} pairs, lattice {shape}, tolerance {args.tolerance} σ, laser σ {args.sigma} mm")

    ref_shape = dataclasses.replace(shape, theta_phases=args.reference_main_phases
                                    or args.main_phases)  # fmt: skip

    def run(setting, lattice=shape):
        mean, c, code, sec = match_pairs(pairs, grid, lattice, *setting, sigma=args.sigma)
        return mean[:n], c[:n], code[:n], sec

    ref_mean, ref_cov, ref_code, ref_sec = run(REFERENCE, ref_shape)
    sig_t = np.median(np.sqrt(ref_cov[:, 2, 2]))
    sig_xy = np.median(np.sqrt(0.5 * (ref_cov[:, 0, 0] + ref_cov[:, 1, 1])))
    print(f"reference {REFERENCE}: median σ_θ {np.degrees(sig_t):.4f}°, σ_xy {sig_xy:.2f} mm, "
          f"{1e3 * ref_sec:.2f} ms/pair")  # fmt: skip

    def deviation(mean, code):
        ok = (code == 0) & (ref_code == 0)
        dt = np.angle(np.exp(1j * (mean[ok, 2] - ref_mean[ok, 2])))
        dxy = mean[ok, :2] - ref_mean[ok, :2]
        rms_t = np.sqrt(np.mean(dt**2)) / sig_t
        rms_xy = np.sqrt(np.mean(np.sum(dxy**2, -1) / 2)) / sig_xy
        return rms_t, rms_xy

    if not args.no_finer:
        f_mean, _, f_code, _ = run(FINER, ref_shape)
        rt, rxy = deviation(f_mean, f_code)
        print(f"finer {FINER} vs reference: RMS Δθ {rt:.3f} σ_θ, Δxy {rxy:.3f} σ_xy")
    candidates = CANDIDATES
    if args.candidates:
        candidates = [tuple(int(v) for v in c.split(",")) for c in args.candidates.split(";")]
    print("| passes | θ phases | RMS Δθ / σ_θ | RMS Δxy / σ_xy | ms/pair | within tolerance |")
    print("|---|---|---|---|---|---|")
    chosen = None
    for setting in candidates:
        mean, _, code, sec = run(setting)
        rt, rxy = deviation(mean, code)
        ok = rt <= args.tolerance and rxy <= args.tolerance
        if ok and chosen is None:
            chosen = setting
        print(f"| {setting[0]} | {setting[1] or '–'} | {rt:.3f} | {rxy:.3f} | {1e3 * sec:.2f} | "
              f"{'yes' if ok else 'no'} |")  # fmt: skip
    print(f"rule's choice (cheapest within tolerance, in the order above): {chosen}")


if __name__ == "__main__":
    main()
