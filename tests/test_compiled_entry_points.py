"""Eager calls of the public entry points reuse one compiled program.

Called op by op, an entry point with a `lax.scan`/`while_loop` inside re-traced and
re-compiled it on every call (an eager ML registration took ~2 s a call). A second call with
new values of the same shapes must now trace and compile nothing.
"""

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxego
from jaxego.experiments import paper_b_motion
from jaxego.sim import simulate_stereo_pair

from ._scan_problems import prior_for, scan_pair

_EVENTS = []
_RECORDING = [False]
jax.monitoring.register_event_duration_secs_listener(
    lambda name, *args, **kwargs: _EVENTS.append(name) if _RECORDING[0] else None
)
COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
                  "/jax/core/compile/backend_compile_duration")  # fmt: skip


def _compiles(call):
    _EVENTS.clear()
    _RECORDING[0] = True
    try:
        jax.block_until_ready(call())
    finally:
        _RECORDING[0] = False
    return sum(_EVENTS.count(e) for e in COMPILE_EVENTS)


def _registration_inputs(seed):
    rotation, translation = paper_b_motion()
    p = simulate_stereo_pair(jr.PRNGKey(seed), jaxego.sensors.bumblebee(), rotation,
                             translation, 20, 0.5, max_points=24)  # fmt: skip
    return jax.block_until_ready((p.src, p.dst, p.src_cov, p.dst_cov, p.mask))


def _window_inputs(seed, t=6, k=2):
    rng = np.random.default_rng(seed)
    mm = jnp.asarray(rng.normal(size=(t, k + 1, 3)))
    mc = jnp.broadcast_to(jnp.eye(3), (t, k + 1, 3, 3)) * (1.0 + seed)
    odo = jnp.asarray(rng.normal(size=(t, 3)))
    oc = jnp.broadcast_to(jnp.eye(3), (t, 3, 3))
    return jax.block_until_ready((mm, mc, jnp.ones((t, k + 1), bool), odo, oc))


def _scan_inputs(shift):
    cur, prev, truth, sensor = scan_pair("omni")
    mean, cov = prior_for(truth)
    return jax.block_until_ready((cur, prev, mean + shift, cov)), sensor


@pytest.mark.parametrize("entry", ["register_ml", "scan_match", "window_filter"])
def test_second_eager_call_compiles_nothing(entry):
    if entry == "register_ml":
        inputs = [_registration_inputs(s) for s in (0, 1)]
        call = lambda a: jaxego.register(*a[:4], objective="ml", mask=a[4])  # noqa: E731
    elif entry == "scan_match":
        (a, sensor), (b, _) = _scan_inputs(0.0), _scan_inputs(5.0)
        inputs = [a, b]
        shape = jaxego.LatticeShape(3, 3, 5)
        call = lambda x: jaxego.scan_match(*x, sensor=sensor, lattice_shape=shape)  # noqa: E731
    else:
        inputs = [_window_inputs(s) for s in (0, 1)]
        call = lambda x: jaxego.window_filter(*x, k=2)  # noqa: E731
    assert _compiles(lambda: call(inputs[0])) > 0  # the listener sees the first compile
    assert _compiles(lambda: call(inputs[1])) == 0
