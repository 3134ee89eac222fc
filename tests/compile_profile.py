"""Where the suite's time goes: a pytest plugin that logs every JAX compile per test.

The suite is compile-bound, so trimming it starts from which programs compile, in which test,
for how long. Run the suite (or part of it) with this plugin, then summarise:

    JAXEGO_COMPILE_LOG=/tmp/compile_log python -m pytest -n 2 -p tests.compile_profile
    python -m tests.compile_profile /tmp/compile_log

Each worker appends tab-separated lines (time, test id, JAX's log message) to
`worker_<id>.txt`: the DEBUG messages of JAX's tracing, MLIR lowering and XLA compilation
that took at least 0.2 s, and every persistent-cache miss (tiny programs included). The
notebooks' kernels are separate processes and are not logged. The summary prints the total
time per stage, the tests with the most XLA compile time, the largest single compiles, and
the number of cache misses by program name.
"""

import collections
import logging
import os
import re
import sys
import time
from pathlib import Path

_LOGGERS = (
    "jax._src.dispatch",
    "jax._src.interpreters.pxla",
    "jax._src.compiler",
    "jax._src.compilation_cache",
)
_current_test = ["-"]


class _CompileLog(logging.Handler):
    def __init__(self, path: Path):
        super().__init__(logging.DEBUG)
        self._file = open(path, "a", encoding="utf-8")  # kept open for the run

    def emit(self, record):
        msg = record.getMessage()
        timed = re.search(r"^Finished .* in ([\d.]+) sec", msg)
        if timed and float(timed.group(1)) < 0.2:
            return
        if timed or "CACHE MISS" in msg or "cache hit" in msg.lower():
            self._file.write(f"{time.time():.2f}\t{_current_test[0]}\t{msg[:300]}\n")
            self._file.flush()


def pytest_configure(config):
    folder = os.environ.get("JAXEGO_COMPILE_LOG")
    if not folder:
        raise RuntimeError("set JAXEGO_COMPILE_LOG to a folder for the compile log")
    Path(folder).mkdir(parents=True, exist_ok=True)
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    handler = _CompileLog(Path(folder) / f"worker_{worker}.txt")
    for name in _LOGGERS:
        logger = logging.getLogger(name)
        logger.setLevel(logging.DEBUG)
        logger.addHandler(handler)


def pytest_runtest_setup(item):
    _current_test[0] = item.nodeid


def summarize(folder: str, top: int = 25) -> None:
    """Print the totals per stage, the tests and programs with the most compile time."""
    stage = collections.Counter()
    per_test = collections.defaultdict(collections.Counter)
    compiles, misses, hits = [], collections.Counter(), 0
    for path in sorted(Path(folder).glob("worker_*.txt")):
        for line in path.read_text(encoding="utf-8").splitlines():
            _, test, msg = line.split("\t", 2)
            if "cache hit" in msg.lower():
                hits += 1
                continue
            if m := re.search(r"CACHE MISS for '([^']+)'", msg):
                misses[re.sub(r"-[0-9a-f]{20,}$", "", m.group(1))] += 1
                continue
            for name, pattern in (
                ("trace", r"Finished tracing \+ transforming (\S+) .* in ([\d.]+) sec"),
                ("lower", r"Finished jaxpr to MLIR module conversion (\S+) in ([\d.]+) sec"),
                ("xla", r"Finished XLA compilation of (\S+) in ([\d.]+) sec"),
            ):
                if m := re.search(pattern, msg):
                    seconds = float(m.group(2))
                    stage[name] += seconds
                    per_test[test][name] += seconds
                    if name == "xla":
                        compiles.append((seconds, m.group(1), test))
    print("seconds per stage (all workers):", {k: round(v, 1) for k, v in stage.items()})
    print("\ntests with the most XLA compile time (xla / trace / lower, s):")
    for test, c in sorted(per_test.items(), key=lambda kv: -kv[1]["xla"])[:top]:
        print(f"  {c['xla']:6.1f} {c['trace']:6.1f} {c['lower']:5.1f}  {test}")
    print("\nlargest single XLA compiles (s):")
    for seconds, name, test in sorted(compiles, reverse=True)[:top]:
        print(f"  {seconds:6.1f}  {name:24s} {test}")
    print(f"\npersistent-cache hits: {hits}, misses: {sum(misses.values())}; most frequent:")
    print("  " + ", ".join(f"{n} {c}" for n, c in misses.most_common(12)))


if __name__ == "__main__":
    summarize(sys.argv[1])
