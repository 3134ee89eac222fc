"""One short check of an accelerator against this host's CPU, side by side in one run.

For the device JAX finds first (a GPU or TPU when there is one) and for the CPU, prints:

- registrations per second, closed form and joint ML, n = 100 points, batches of 10⁴–10⁶
  (one vmapped call per batch; the CPU runs the smallest batch, or `--cpu-batch`);
- scan-match steps per second: paper A's step (M = 360 bearings, a 15 × 15 × 31 lattice),
  a vmapped batch of pairs;
- the wall time of a small registration study (compile and run).

Each figure is a median over repeats after a warm-up call, with the accelerator/CPU ratio.
Without an accelerator it prints the CPU alone. float64 throughout (the ML solvers' accuracy
needs it; `--float32` runs the closed form and the matcher in float32 instead).

Usage: python benchmarks/accelerator_check.py [--quick] [--float32] [--cpu-batch N]
"""

import argparse
import time

import _timing
import jax

import jaxego
from jaxego import sim
from jaxego.experiments import paper_b_motion, registration_study


def _stereo_batch(batch: int, n: int, dtype):
    """`batch` simulated stereo pairs of `n` points (paper B's motion): points, covariances,
    masks."""
    import jax.random as jr

    camera = jaxego.sensors.bumblebee()
    rot, trans = paper_b_motion()
    one = lambda k: sim.simulate_stereo_pair(k, camera, rot, trans, n, 0.5, max_points=n)  # noqa: E731
    p = jax.jit(jax.vmap(one))(jr.split(jr.PRNGKey(0), batch))
    cast = lambda x: x.astype(dtype)  # noqa: E731
    return cast(p.src), cast(p.dst), cast(p.src_cov), cast(p.dst_cov), p.mask


def registrations_per_second(device, batches, n, ml_dtype, cf_dtype, repeats):
    out = {}
    with jax.default_device(device):
        closed = jax.jit(jax.vmap(lambda a, b, m: jaxego.register(a, b, mask=m, throw=False)))
        ml = jax.jit(jax.vmap(lambda a, b, sa, sb, m: jaxego.register(
            a, b, sa, sb, objective="ml", solver="joint", mask=m, throw=False)))  # fmt: skip
        for batch in batches:
            src, dst, sc, dc, mask = _stereo_batch(batch, n, ml_dtype)
            cf_args = (src.astype(cf_dtype), dst.astype(cf_dtype), mask)
            t_cf = _timing.median_time(lambda: jax.block_until_ready(closed(*cf_args)),
                                       repeats=repeats)  # fmt: skip
            t_ml = _timing.median_time(lambda: jax.block_until_ready(ml(src, dst, sc, dc, mask)),
                                       repeats=repeats)  # fmt: skip
            out[batch] = (batch / t_cf, batch / t_ml)
    return out


def scan_steps_per_second(device, batch, dtype, repeats):
    import jax.numpy as jnp
    import jax.random as jr

    with jax.default_device(device):
        scene = sim.cluttered_room_scene(jr.PRNGKey(7), num_bearings=360)
        pairs = jax.jit(jax.vmap(lambda k: sim.simulate_scan_pair(k, scene)))(
            jr.split(jr.PRNGKey(1), batch))  # fmt: skip
        cast = lambda p: jaxego.RangeProfile(p.values.astype(dtype), p.valid, p.bearing_min,  # noqa: E731
                                             p.bearing_step)  # fmt: skip
        shape = jaxego.LatticeShape(15, 15, 31)
        params = jaxego.MatchParameters.paper()
        sensor = jax.tree.map(lambda x: jnp.asarray(x, dtype), scene.sensor)
        step = jax.jit(jax.vmap(lambda c, p, m, s: jaxego.scan_match(
            c, p, m, s, sensor=sensor, lattice_shape=shape, params=params, throw=False).mean))  # fmt: skip
        args = (cast(pairs.current), cast(pairs.previous), pairs.prior_mean.astype(dtype),
                pairs.prior_cov.astype(dtype))  # fmt: skip
        t = _timing.median_time(lambda: jax.block_until_ready(step(*args)), repeats=repeats)
    return batch / t


def study_seconds(device, trials):
    import jax.random as jr

    with jax.default_device(device):
        t0 = time.perf_counter()
        s = registration_study(jr.PRNGKey(0), num_trials=trials, point_counts=(10, 100),
                               pixel_variances=(0.5,), workers=1, progress=False)  # fmt: skip
        return time.perf_counter() - t0, s.compile_seconds, s.run_seconds


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small batches (a smoke run)")
    ap.add_argument("--float32", action="store_true",
                    help="closed form and matcher in float32 (ML stays float64)")  # fmt: skip
    ap.add_argument("--cpu-batch", type=int, default=None,
                    help="the CPU's registration batch (default: the smallest one)")  # fmt: skip
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    print(_timing.environment())
    accel = jax.devices()[0]
    cpu = jax.devices("cpu")[0]
    has_accel = accel.platform != "cpu"
    batches = [1000, 10_000] if args.quick else [10_000, 100_000, 1_000_000]
    cpu_batch = args.cpu_batch or batches[0]
    fast = jnp.float32 if args.float32 else jnp.float64
    scan_batch = 16 if args.quick else 256
    trials = 20 if args.quick else 200
    rows = []
    cpu_reg = registrations_per_second(cpu, [cpu_batch], 100, jnp.float64, fast, args.repeats)
    cpu_scan = scan_steps_per_second(cpu, scan_batch, fast, args.repeats)
    cpu_study = study_seconds(cpu, trials)
    if has_accel:
        acc_reg = registrations_per_second(accel, batches, 100, jnp.float64, fast, args.repeats)
        acc_scan = scan_steps_per_second(accel, scan_batch, fast, args.repeats)
        acc_study = study_seconds(accel, trials)
    name = f"{accel.platform}:{accel.device_kind}" if has_accel else "(no accelerator)"
    print(f"\naccelerator: {name}; CPU: {cpu.device_kind}\n")
    print("| figure | accelerator | CPU | accelerator / CPU |\n|---|---|---|---|")
    c_cf, c_ml = cpu_reg[cpu_batch]
    for batch in batches if has_accel else []:
        a_cf, a_ml = acc_reg[batch]
        rows.append((f"closed form, registrations/s (batch {batch:,}; CPU {cpu_batch:,})", a_cf,
                     c_cf))  # fmt: skip
        rows.append((f"joint ML, registrations/s (batch {batch:,}; CPU {cpu_batch:,})", a_ml,
                     c_ml))  # fmt: skip
    if not has_accel:
        rows.append((f"closed form, registrations/s (batch {cpu_batch:,})", None, c_cf))
        rows.append((f"joint ML, registrations/s (batch {cpu_batch:,})", None, c_ml))
    rows.append((f"scan-match steps/s (M 360, 15×15×31, batch {scan_batch})",
                 acc_scan if has_accel else None, cpu_scan))  # fmt: skip
    rows.append((f"registration study, {trials} trials × 2 cells: wall s, compile + run (lower is faster)",
                 acc_study[0] if has_accel else None, cpu_study[0]))  # fmt: skip
    for label, a, c in rows:
        a_txt = "—" if a is None else f"{a:,.1f}"
        ratio = "—" if a is None else f"{a / c:.2f}×"
        print(f"| {label} | {a_txt} | {c:,.1f} | {ratio} |")
    print(f"\nstudy compile / run: CPU {cpu_study[1]:.1f} / {cpu_study[2]:.2f} s" + (
        f"; accelerator {acc_study[1]:.1f} / {acc_study[2]:.2f} s" if has_accel else ""))  # fmt: skip


if __name__ == "__main__":
    main()
