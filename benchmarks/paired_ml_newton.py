"""The joint ML solve's two optimistix paths side by side: `solver="joint"` (Gauss–Newton on
the whitened residuals) and `solver="newton"` (Newton on the closed-form gradient and Hessian,
Gauss–Newton fallback), on the same batch in one process, interleaved rounds.

Prints result codes, step histograms, the largest differences of the optima, and the medians
a registration with their paired ratio (vmapped batch, float64, CPU).

Usage: python benchmarks/paired_ml_newton.py PIXEL_VARIANCE NUM_POINTS [BATCH]
       e.g. 0.5 100 500
"""

import sys
import time

import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp, jax.random as jr, numpy as np, optimistix as optx
import jaxego
from jaxego.registration._joint import NormalCholesky
from jaxego.experiments import paper_b_motion
from jaxego.sim import simulate_stereo_pair
var = float(sys.argv[1]); n = int(sys.argv[2]); b = int(sys.argv[3]) if len(sys.argv) > 3 else 500
cam = jaxego.sensors.bumblebee(); rotation, translation = paper_b_motion()
pairs = jax.vmap(lambda k: simulate_stereo_pair(k, cam, rotation, translation, n, var, max_points=max(n, 10)))(jr.split(jr.PRNGKey(0), b))
args = (pairs.src, pairs.dst, pairs.src_cov, pairs.dst_cov, pairs.mask)
gn = optx.GaussNewton(1e-10, 1e-10, linear_solver=NormalCholesky())
old = jax.jit(jax.vmap(lambda a, c, s_, d_, m: jaxego.register(a, c, s_, d_, objective="ml", mask=m, throw=False, least_squares_solver=gn)))
new = jax.jit(jax.vmap(lambda a, c, s_, d_, m: jaxego.register(
    a, c, s_, d_, objective="ml", solver="newton", mask=m, throw=False)))
t0 = time.perf_counter(); o = jax.block_until_ready(old(*args)); t1 = time.perf_counter(); nw = jax.block_until_ready(new(*args)); t2 = time.perf_counter()
print(f"first calls (compile+run): old {t1-t0:.1f} s, new {t2-t1:.1f} s")
print("results old", np.bincount(np.asarray(o.result._value)), "new", np.bincount(np.asarray(nw.result._value)))
print("steps old", np.bincount(np.asarray(o.num_steps)), "new", np.bincount(np.asarray(nw.num_steps)))
print("max |ΔT| mm", float(jnp.abs(o.translation - nw.translation).max()), "max |ΔR|", float(jnp.abs(o.rotation - nw.rotation).max()),
      "max cost rel", float((jnp.abs(o.cost - nw.cost) / o.cost).max()), "cost new<=old+1e-9:", bool(jnp.all(nw.cost <= o.cost * (1 + 1e-9))),
      "cov rel", float((jnp.abs(o.covariance - nw.covariance)).max() / jnp.abs(o.covariance).max()))
fns = {"old": lambda: jax.block_until_ready(old(*args)), "new": lambda: jax.block_until_ready(new(*args))}
ts = {k: [] for k in fns}
for _ in range(9):
    for k, f in fns.items():
        f(); t = time.perf_counter(); f(); ts[k].append(time.perf_counter() - t)
for k in ts: print(k, f"{np.median(ts[k]) / b * 1e6:.1f} µs/registration")
print("paired ratio old/new", np.median(np.array(ts["old"]) / np.array(ts["new"])))
