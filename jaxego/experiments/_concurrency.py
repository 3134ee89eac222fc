"""Independent compiled calls of a study, run on a few host threads at once.

A study's cells (one compiled call each, e.g. one `(σ², n)` configuration) are independent.
XLA's CPU runtime keeps one call's many small kernels on about one core, and a running call
releases Python's GIL, so a handful of threads use the other cores. Results do not depend on
the number of threads: every cell is the same call on the same inputs.
"""

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from typing import TypeVar

Cell = TypeVar("Cell")
Result = TypeVar("Result")

#: upper bound of the default thread count (beyond a few, threads only compete for memory)
MAX_DEFAULT_WORKERS = 4


def default_workers() -> int:
    """One thread per CPU core this process may use, at most `MAX_DEFAULT_WORKERS`."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, MAX_DEFAULT_WORKERS))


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
    workers = default_workers() if workers is None else int(workers)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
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
