"""Does the installed jaxlib deadlock when two threads run batched LAPACK calls at once?

From jaxlib 0.10 a batched LAPACK call on the CPU (here `eigh`, LAPACK `syevd`) splits its
batch over XLA's intra-op thread pool (`jax::ParallelBatchMap`) and blocks the pool thread
that runs it until the pieces are done. A program with independent LAPACK calls runs them on
pool threads; two such programs at once can leave every pool thread blocked, waiting for
pieces no free thread is left to run. The process then sits at 0 % CPU: `gdb -p PID -batch
-ex "thread apply all bt"` shows the pool threads in `BlockingCounter::Wait` under
`ParallelBatchMap` and `lapack_dsyevd_ffi`. With one thread, or a batch of one, it finishes.

jaxego never runs two such calls at once (`jaxego.experiments._concurrency`); this script is
for checking a new jaxlib. Exit status: 0 finished, 1 deadlocked (no result within the
timeout).

Usage: python tools/lapack_thread_deadlock.py [--batch 100000] [--threads 2] [--calls 10]
       [--rounds 5] [--timeout 120] [--op eigh|cholesky]
"""

import argparse
import os
import threading
import time

import jax
import jaxlib

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=100_000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--calls", type=int, default=10)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--timeout", type=float, default=120.0)
    ap.add_argument("--op", choices=("eigh", "cholesky"), default="eigh")
    args = ap.parse_args()
    op = {"eigh": lambda a: jnp.linalg.eigh(a)[0], "cholesky": jnp.linalg.cholesky}[args.op]

    @jax.jit
    def program(a):  # three independent batched LAPACK calls: the executor runs them on the pool
        return op(jnp.sin(a)) + op(jnp.cos(a) + 3.0 * jnp.eye(3)) + op(2.0 * a)

    m = np.random.default_rng(0).normal(size=(args.batch, 3, 3))
    a = jnp.asarray(m @ m.transpose(0, 2, 1) + 3.0 * np.eye(3))
    jax.block_until_ready(program(a))  # compile

    def work(k):
        for j in range(args.calls):
            jax.block_until_ready(program(a + 1e-3 * (k + j)))

    t = time.perf_counter()
    stuck = False
    for _ in range(args.rounds):  # a round deadlocks about half the time on two cores
        threads = [threading.Thread(target=work, args=(k,), daemon=True)
                   for k in range(args.threads)]  # fmt: skip
        for th in threads:
            th.start()
        for th in threads:
            th.join(max(0.0, args.timeout - (time.perf_counter() - t)))
        stuck = any(th.is_alive() for th in threads)
        if stuck:
            break
    what = (f"{args.op} batch {args.batch}, {args.threads} threads × {args.calls} calls × "
            f"{args.rounds} rounds")  # fmt: skip
    print(f"jaxlib {jaxlib.__version__}: {what}: "
          + (f"deadlocked (no result in {args.timeout:.0f} s)" if stuck
             else f"finished in {time.perf_counter() - t:.1f} s"), flush=True)  # fmt: skip
    os._exit(1 if stuck else 0)  # a deadlocked thread cannot be joined


if __name__ == "__main__":
    main()
