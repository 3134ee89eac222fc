"""Throughput floors of this CPU under XLA, next to the performance targets they bound.

Each floor is the least work the exact computation cannot skip, timed alone on random data in
the layout the library uses, with nothing else around it. When a floor alone exceeds a
target's budget, no arrangement of the rest of the kernel meets that target on this machine.

1. Scan match (target < 2 ms a step: M = 360, 15 × 15 × 31 lattice, k + 1 = 6 profiles).
   A step compares 225 positions × 6 profiles × 31 shifts × 360 bearings = 15.1 M pairs of
   (current reading, predicted reading). The least a pair needs: a difference, its square,
   the sum of the two variances, one division, the clip at τ and the sum. Timed over the
   same element count in chunks of 32 positions (the matcher's `lax.map` chunks, cache
   sized), float32; no predicted views, masks, response or moments. Then the full step
   (`scan_match` vmapped over the 6 profiles, float32) in the same run.
2. Closed form (target ≥ 3× Open3D's point-to-point estimation, n = 100, batch 500). The one
   pass over the points: the two sums and the 3 × 3 cross moment of each problem (a vmapped
   `einsum`, float64), nothing after it. Then `register` (closed form, the whole solution) and,
   when it imports, Open3D in a Python loop, interleaved in the same run.
3. Joint ML (target ≥ 100× `scipy.optimize.least_squares`). Not a floor: the cost of one
   Gauss–Newton step of `register(objective="ml")` (a batch's time over its median steps)
   against the per-step budget that 100× scipy leaves, scipy timed in the same run; and
   `solver="newton"`, interleaved with it.

Usage: python tools/floors.py [--repeats 21]
"""

import argparse
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
import _timing
import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jax.random as jr
import numpy as np

import jaxego

POSITIONS, PROFILES, SHIFTS, BEARINGS, CHUNK = 225, 6, 31, 360, 32


def scan_match_floor(repeats: int) -> tuple[float, float]:
    """Median seconds of the bare clipped-difference sums of one step, and of the step."""
    rng = np.random.default_rng(0)
    views = POSITIONS * PROFILES
    h = SHIFTS // 2
    f32 = np.float32
    cur = jnp.asarray(rng.normal(size=BEARINGS), f32)
    cur_var = jnp.asarray(rng.uniform(1, 2, BEARINGS), f32)
    pred = jnp.asarray(rng.normal(size=(views, BEARINGS + 2 * h)), f32)
    pred_var = jnp.asarray(rng.uniform(1, 2, (views, BEARINGS + 2 * h)), f32)
    tau = jnp.float32(6.63)

    def sums(view):
        values, variance = view
        out = [
            jnp.sum(jnp.minimum(
                (cur - values[s : s + BEARINGS]) ** 2 / (cur_var + variance[s : s + BEARINGS]),
                tau))
            for s in range(SHIFTS)
        ]  # fmt: skip
        return jnp.stack(out)

    floor = jax.jit(lambda v, w: jax.lax.map(sums, (v, w), batch_size=CHUNK))
    jax.block_until_ready(floor(pred, pred_var))

    # the full step, as in bench_scan_match.py
    sensor = jaxego.sensors.paper_a_omnistereo()
    scene = jaxego.sim.cluttered_room_scene(jr.PRNGKey(7), num_bearings=BEARINGS)
    pairs = jax.vmap(lambda k: jaxego.sim.simulate_scan_pair(k, scene))(
        jr.split(jr.PRNGKey(0), PROFILES)
    )
    cast = lambda x: x.astype(f32) if jnp.issubdtype(x.dtype, jnp.floating) else x
    pairs, sensor = jax.tree_util.tree_map(cast, (pairs, sensor))
    params = jaxego.MatchParameters().astype(jnp.float32)
    shape = jaxego.LatticeShape(15, 15, SHIFTS)
    current = jax.tree_util.tree_map(lambda a: a[0], pairs.current)
    step = jax.jit(
        jax.vmap(
            lambda p, mu, cov: jaxego.scan_match(
                current, p, mu, cov, sensor=sensor, lattice_shape=shape, params=params,
                throw=False,
            )
        )
    )  # fmt: skip
    args = (pairs.previous, pairs.prior_mean, pairs.prior_cov)
    med = _timing.interleaved_medians(
        {
            "floor": lambda: jax.block_until_ready(floor(pred, pred_var)),
            "step": lambda: jax.block_until_ready(step(*args)),
        },
        repeats=repeats,
    )
    return med["floor"], med["step"]


def _problems(n: int, batch: int):
    from jaxego.experiments import paper_b_motion
    from jaxego.sim import simulate_stereo_pair

    cam = jaxego.sensors.bumblebee()
    rotation, translation = paper_b_motion()
    return jax.vmap(
        lambda k: simulate_stereo_pair(k, cam, rotation, translation, n, 0.5, max_points=n)
    )(jr.split(jr.PRNGKey(0), batch))


def closed_form_floor(repeats: int, n: int = 100, batch: int = 500) -> dict:
    """Median seconds a problem: the moment pass alone, `register`, Open3D (if installed)."""
    pairs = _problems(n, batch)
    src, dst, mask = pairs.src, pairs.dst, pairs.mask
    moments = jax.jit(jax.vmap(lambda a, b: (a.sum(0), b.sum(0), jnp.einsum("ni,nj->ij", a, b))))
    closed = jax.jit(jax.vmap(lambda a, b, m: jaxego.register(a, b, mask=m, throw=False)))
    fns = {
        "moments": lambda: jax.block_until_ready(moments(src, dst)),
        "closed": lambda: jax.block_until_ready(closed(src, dst, mask)),
    }
    per = {"moments": batch, "closed": batch}
    try:
        import open3d as o3d

        loop = 100
        est = o3d.pipelines.registration.TransformationEstimationPointToPoint()
        corr = o3d.utility.Vector2iVector(np.stack([np.arange(n)] * 2, -1))
        clouds = [
            tuple(
                o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(x[i])))
                for x in (src, dst)
            )
            for i in range(loop)
        ]
        fns["open3d"] = lambda: [est.compute_transformation(s, d, corr) for s, d in clouds]
        per["open3d"] = loop
    except ImportError as e:
        print(f"   Open3D skipped: {e}")
    med = _timing.interleaved_medians(fns, repeats=repeats)
    return {k: med[k] / per[k] for k in med}


def ml_step_budget(n: int = 100, batch: int = 500) -> dict:
    """Seconds a registration and a Gauss–Newton step (joint ML), and scipy's a registration."""
    import bench_registration as br

    pairs = _problems(n, batch)
    args = (pairs.src, pairs.dst, pairs.src_cov, pairs.dst_cov, pairs.mask)
    ml, newton = br.batched_ml("joint"), br.batched_ml("newton")
    out = jax.block_until_ready(ml(*args))
    jax.block_until_ready(newton(*args))
    med = _timing.interleaved_medians(
        {"ml": lambda: jax.block_until_ready(ml(*args)),
         "newton": lambda: jax.block_until_ready(newton(*args))},
        repeats=9,
    )  # fmt: skip
    t_ml, t_newton = med["ml"] / batch, med["newton"] / batch
    host = [np.asarray(x) for x in args[:4]]
    loop = 20
    inits = [br.numpy_svd(host[0][i], host[1][i]) for i in range(loop)]
    t_scipy = (
        _timing.median_time(
            lambda: [br.scipy_ml(*(x[i] for x in host), *inits[i]) for i in range(loop)],
            repeats=3,
        )
        / loop
    )
    steps = float(np.median(np.asarray(out.num_steps)))
    return {"ml": t_ml, "newton": t_newton, "scipy": t_scipy, "steps": steps}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=21)
    args = ap.parse_args()
    print(_timing.environment())

    floor, step = scan_match_floor(args.repeats)
    pairs = POSITIONS * PROFILES * SHIFTS * BEARINGS
    print(f"\n1. scan match: {pairs / 1e6:.1f} M clipped differences a step (float32)")
    print(f"   bare differences (sub, square, add, divide, clip, sum): {floor * 1e3:.2f} ms "
          f"= {pairs / floor / 1e9:.2f} G pairs/s")  # fmt: skip
    print(f"   full scan_match step: {step * 1e3:.2f} ms (floor = {floor / step:.0%} of it)")
    print(f"   target < 2 ms: the floor alone is {floor / 2e-3:.1f}× the target")

    cf = closed_form_floor(args.repeats)
    print("\n2. closed form, n = 100, batch 500 (float64), per registration")
    print(f"   moment pass alone: {cf['moments'] * 1e6:.2f} µs; register (closed form): "
          f"{cf['closed'] * 1e6:.2f} µs")  # fmt: skip
    if "open3d" in cf:
        budget = cf["open3d"] / 3
        print(f"   Open3D: {cf['open3d'] * 1e6:.2f} µs "
              f"({cf['open3d'] / cf['closed']:.2f}× ours); "
              f"3× Open3D leaves {budget * 1e6:.2f} µs: the moment pass alone is "
              f"{cf['moments'] / budget:.2f}× that")  # fmt: skip

    ml = ml_step_budget()
    per_step = ml["ml"] / ml["steps"]
    budget = ml["scipy"] / 100 / ml["steps"]
    print("\n3. joint ML, n = 100, batch 500 (float64), per registration")
    print(f"   jaxego {ml['ml'] * 1e6:.0f} µs ({ml['steps']:.0f} median GN steps: "
          f"{per_step * 1e6:.1f} µs a step, validation and covariance included); "
          f"scipy {ml['scipy'] * 1e3:.2f} ms ({ml['scipy'] / ml['ml']:.0f}×)")  # fmt: skip
    print(
        f"   100× scipy leaves {budget * 1e6:.1f} µs a step for 100 points; ours takes "
        f"{per_step / budget:.1f}× that"
    )
    print(f"   solver='newton' (the same optimum, ~5 cheaper steps): {ml['newton'] * 1e6:.0f} µs "
          f"({ml['scipy'] / ml['newton']:.0f}× scipy)")  # fmt: skip


if __name__ == "__main__":
    main()
