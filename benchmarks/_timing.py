"""Shared timing helpers: warm-up, medians, ratios, environment record."""

import os
import platform
import statistics
import time

os.environ.setdefault("EQX_ON_ERROR", "nan")


def median_time(fn, *, repeats: int = 7, warmup: int = 1) -> float:
    """Median wall time (s) of `fn()` over `repeats`, after `warmup` calls.

    `fn` must block until its result is ready (call `jax.block_until_ready` inside).
    """
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def interleaved_medians(fns: dict, *, repeats: int = 21, warm: bool = True) -> dict:
    """Median wall time (s) of each `fns[name]()`, the calls interleaved round by round.

    On a shared machine whose speed drifts within seconds, interleaving makes the ratios of
    the medians fairer than timing one function after the other. With `warm`, each timed call
    follows an untimed one of the same function, so that every contender finds its data in
    cache (as it would timed back to back); without it, each one runs after the others have
    evicted its data.
    """
    for fn in fns.values():
        fn()
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            if warm:
                fn()
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(t) for name, t in times.items()}


def compile_time(jitted, *args) -> float:
    """Seconds to lower and compile a jitted function for `args`."""
    t0 = time.perf_counter()
    jitted.lower(*args).compile()
    return time.perf_counter() - t0


def environment() -> str:
    import jax

    dev = jax.devices()[0]
    return (
        f"jax {jax.__version__}, device {dev.platform}:{dev.device_kind}, "
        f"{os.cpu_count()} CPUs, {platform.processor() or platform.machine()}, "
        f"EQX_ON_ERROR={os.environ.get('EQX_ON_ERROR')}"
    )


def report(rows: list[tuple[str, float, str]], baseline: str) -> None:
    """Print `(name, seconds, note)` rows with the ratio `row / baseline`: how many times
    faster the baseline (jaxego) is than each row."""
    base = dict((n, t) for n, t, _ in rows)[baseline]
    width = max(len(n) for n, _, _ in rows)
    print(f"{'':{width}s}  {'median':>12s}  {'ratio (row / jaxego)':>20s}")
    for name, t, note in rows:
        print(f"{name:{width}s}  {t * 1e3:10.4f} ms  {t / base:18.1f}×  {note}")
