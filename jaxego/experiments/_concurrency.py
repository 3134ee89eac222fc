"""Independent compiled calls of a study, run on a few host threads at once.

A study's cells (one compiled call each, e.g. one `(σ², n)` configuration) are independent.
XLA's CPU runtime keeps one call's many small kernels on about one core, and a running call
releases Python's GIL, so a handful of threads use the other cores. Results do not depend on
the number of threads: every cell is the same call on the same inputs.

One limit: from jaxlib 0.10 a batched LAPACK call (`cholesky`, `eigh`, triangular solves,
also those inside lineax and optimistix) splits its batch over XLA's CPU thread pool and
blocks the pool thread that runs it until the pieces finish. Two such calls running at once
can hold every pool thread waiting for pieces that no free thread is left to run: the process
stops at 0 % CPU. Calls that `vmap` a solver over trials therefore run one at a time there
(`check_workers(..., batched_lapack=True)`); unbatched calls (a `lax.map` over trials) are unaffected.
`tools/lapack_thread_deadlock.py` reproduces the deadlock in a few lines.
"""

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from typing import TypeVar

Cell = TypeVar("Cell")
Result = TypeVar("Result")

#: upper bound of the default thread count (beyond a few, threads only compete for memory)
MAX_DEFAULT_WORKERS = 4


def lapack_batches_on_thread_pool() -> bool:
    """Whether the installed jaxlib splits batched LAPACK calls over XLA's CPU thread pool."""
    import jaxlib

    major, minor = (int(v) for v in jaxlib.__version__.split(".")[:2])
    return (major, minor) >= (0, 10)


def default_workers(*, batched_lapack: bool = False) -> int:
    """One thread per CPU core this process may use, at most `MAX_DEFAULT_WORKERS`.

    One when the calls hold batched LAPACK calls and the installed jaxlib runs those on its
    thread pool (see the module docstring).
    """
    if batched_lapack and lapack_batches_on_thread_pool():
        return 1
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, MAX_DEFAULT_WORKERS))


def check_workers(workers: int | None, *, batched_lapack: bool = False) -> int:
    """The thread count to use: `workers`, or `default_workers(...)` when None.

    Raises:
        ValueError: `workers < 1`, or `workers > 1` for calls with batched LAPACK calls under
            a jaxlib that would deadlock on them (module docstring).
    """
    if workers is None:
        return default_workers(batched_lapack=batched_lapack)
    workers = int(workers)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if workers > 1 and batched_lapack and lapack_batches_on_thread_pool():
        import jaxlib

        raise ValueError(
            f"workers={workers}: with jaxlib {jaxlib.__version__} two calls that vmap a solver "
            "(batched LAPACK) deadlock XLA's CPU thread pool when they run at once; use "
            "workers=1 (or None), or batch_size=1, or a mesh of devices"
        )
    return workers


def run_concurrently(
    fn: Callable[[Cell], Result],
    cells: Sequence[Cell],
    *,
    workers: int | None = None,
    progress: bool = False,
    desc: str | None = None,
    unit: str = "cell",
) -> list[Result]:
    """`[fn(c) for c in cells]`, evaluated on `workers` threads (default `default_workers()`).

    Results come back in the order of `cells`; the first exception of any cell is raised
    after the running cells finish (cells not started yet are cancelled). `workers=1` runs
    in the calling thread. `progress` shows a tqdm bar that advances as cells finish.
    """
    workers = check_workers(workers)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(cells), desc=desc, unit=unit)

    def tick(result):
        if bar is not None:
            bar.update(1)
        return result

    try:
        if workers == 1 or len(cells) <= 1:
            return [tick(fn(c)) for c in cells]
        with ThreadPoolExecutor(max_workers=min(workers, len(cells))) as pool:
            futures = [pool.submit(fn, c) for c in cells]
            try:
                for f in as_completed(futures):
                    tick(f.result())
            except BaseException:
                for f in futures:
                    f.cancel()
                raise
            return [f.result() for f in futures]
    finally:
        if bar is not None:
            bar.close()
