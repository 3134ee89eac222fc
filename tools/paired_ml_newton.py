"""The joint ML solve's two optimistix paths side by side: `solver="joint"` (Gauss–Newton on
the whitened residuals) and `solver="newton"` (Newton on the closed-form gradient and Hessian,
Gauss–Newton fallback), on the same batch in one process, interleaved rounds.

Prints the first calls' times (compile and run), result codes, step histograms, the largest
differences of the optima, and the medians a registration with their paired ratio (vmapped
batch, float64, CPU).

Usage: python tools/paired_ml_newton.py PIXEL_VARIANCE NUM_POINTS [BATCH]
       e.g. 0.5 100 500
"""

import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
import jax
from bench_registration import batched_ml

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jax.random as jr
import numpy as np

import jaxego
from jaxego import result_index
from jaxego.experiments import paper_b_motion
from jaxego.sim import simulate_stereo_pair


def main():
    variance, n = float(sys.argv[1]), int(sys.argv[2])
    batch = int(sys.argv[3]) if len(sys.argv) > 3 else 500
    cam = jaxego.sensors.bumblebee()
    rotation, translation = paper_b_motion()
    pairs = jax.vmap(
        lambda k: simulate_stereo_pair(
            k, cam, rotation, translation, n, variance, max_points=max(n, 10)
        )
    )(jr.split(jr.PRNGKey(0), batch))
    args = (pairs.src, pairs.dst, pairs.src_cov, pairs.dst_cov, pairs.mask)
    joint, newton = batched_ml("joint"), batched_ml("newton")
    t0 = time.perf_counter()
    old = jax.block_until_ready(joint(*args))
    t1 = time.perf_counter()
    new = jax.block_until_ready(newton(*args))
    t2 = time.perf_counter()
    print(f"first calls (compile + run): joint {t1 - t0:.1f} s, newton {t2 - t1:.1f} s")
    codes = lambda s: np.bincount(np.asarray(result_index(s.result))).tolist()  # noqa: E731
    steps = lambda s: np.bincount(np.asarray(s.num_steps)).tolist()  # noqa: E731
    print("result codes: joint", codes(old), "newton", codes(new))
    print("steps (histogram): joint", steps(old), "newton", steps(new))
    scale = jnp.abs(old.covariance).max()
    covariance_change = jnp.abs(old.covariance - new.covariance).max() / scale
    print(
        f"max |ΔT| {float(jnp.abs(old.translation - new.translation).max()):.2e} mm, "
        f"max |ΔR| {float(jnp.abs(old.rotation - new.rotation).max()):.2e}, "
        f"max relative Δcost {float((jnp.abs(old.cost - new.cost) / old.cost).max()):.2e}, "
        f"max relative Δcovariance {float(covariance_change):.2e}"
    )
    fns = {"joint": lambda: jax.block_until_ready(joint(*args)),
           "newton": lambda: jax.block_until_ready(newton(*args))}  # fmt: skip
    times = {k: [] for k in fns}
    for _ in range(9):
        for k, f in fns.items():
            f()
            t = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t)
    for k, t in times.items():
        print(f"{k}: {np.median(t) / batch * 1e6:.1f} µs a registration")
    ratio = np.median(np.array(times["joint"]) / np.array(times["newton"]))
    print(f"paired ratio joint / newton: {ratio:.2f}×")


if __name__ == "__main__":
    main()
