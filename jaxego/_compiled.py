"""`compiled`: a public entry point called eagerly runs as one compiled program.

Called op by op, JAX re-traces and re-compiles every `lax.scan`/`while_loop`/`lax.map` body on
each call (their closures are new objects each time), which costs seconds a call.
`compiled` routes such calls through `equinox.filter_jit`: arrays are traced,
every other argument (objective names, lattice shapes, solver settings, Python numbers) is
static, and the compiled program is reused for the next call with the same shapes and static
settings (~1 ms). Under the caller's own `jit`/`vmap`/`grad` the inner `jit` is inlined, so
nothing changes there. Shape and dtype errors are raised while tracing; value checks are
in-graph (`eqx.error_if`, result codes).
"""

import functools

import equinox as eqx


def compiled(fn):
    """Decorator: `fn(*args, **kwargs)` through `eqx.filter_jit(fn)` (same signature, docs)."""
    jitted = eqx.filter_jit(fn)

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        return jitted(*args, **kwargs)

    return wrapper
