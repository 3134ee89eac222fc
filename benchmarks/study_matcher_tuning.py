"""Tuning the scan matcher by BFGS on the NLL of the truth, against calibrating κ by its NEES.

In the cluttered room (360 bearings, the recommended settings on a 3σ lattice), starting from
κ = 1 and a χ² level of 0.99, `experiments.tune_matcher` tunes (κ, ℓ) on training pairs;
`calibrate_kappa` sets κ by the median-NEES rule on the same pairs. Both are then evaluated
on held-out pairs: the NLL, the RMSE, the stated standard deviations and the NEES.

Usage: python benchmarks/study_matcher_tuning.py [--train 100] [--test 200]
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)
import equinox as eqx
import jax.numpy as jnp
import jax.random as jr
import numpy as np

from jaxego import sim
from jaxego.experiments import (
    calibrate_kappa,
    match_trials,
    matcher_nll,
    plan_for_scene,
    recommended_parameters,
    summarize_trials,
    tune_matcher,
)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--train", type=int, default=100)
    ap.add_argument("--test", type=int, default=200)
    args = ap.parse_args()
    scene = sim.cluttered_room_scene(jr.PRNGKey(7))
    shape = plan_for_scene(scene, n_sigma=3.0)
    train_keys = jr.split(jr.PRNGKey(100), args.train)
    test_keys = jr.split(jr.PRNGKey(200), args.test)

    def pairs(keys):
        p = jax.vmap(lambda k: sim.simulate_scan_pair(k, scene))(keys)
        return p.current, p.previous, p.prior_mean, p.prior_cov, p.truth

    train, test = pairs(train_keys), pairs(test_keys)
    start = recommended_parameters()
    t0 = time.perf_counter()
    tuned = tune_matcher(*train, sensor=scene.sensor, lattice_shape=shape, params=start)
    seconds = time.perf_counter() - t0
    print(f"{shape}, {scene.num_bearings} bearings; tune_matcher {seconds:.1f} s with "
          f"compilation, {int(tuned.num_steps)} BFGS steps, result {tuned.result}")  # fmt: skip
    print(f"training NLL {float(tuned.initial_loss):.3f} → {float(tuned.final_loss):.3f}")
    kappa = calibrate_kappa(train_keys, scene, shape, start, statistic="median",
                            bounds=(0.05, 2.0), num_iterations=6)  # fmt: skip
    calibrated = eqx.tree_at(lambda p: p.kappa, start, jnp.asarray(kappa))
    print("| κ, ℓ | held-out NLL | RMSE x, y (mm), θ (mrad) | mean σ | mean NEES | median | 95 % |")
    print("|---|---|---|---|---|---|---|")
    for params in (start, calibrated, tuned.params):
        nll = float(matcher_nll(*test, sensor=scene.sensor, lattice_shape=shape,
                                params=params)[0])  # fmt: skip
        s = summarize_trials(match_trials(test_keys, scene, shape, params))
        rmse, std = np.asarray(s["rmse"]) * [1, 1, 1e3], np.asarray(s["mean_std"]) * [1, 1, 1e3]
        print(f"| {float(params.kappa):.3f}, {float(params.chi2_level):.4f} | {nll:.2f} | "
              + ", ".join(f"{x:.1f}" for x in rmse) + " | " + ", ".join(f"{x:.1f}" for x in std)
              + f" | {s['mean_nees']:.2f} | {s['median_nees']:.2f} | "
              f"{100 * s['coverage_95']:.0f} % |")  # fmt: skip


if __name__ == "__main__":
    main()
