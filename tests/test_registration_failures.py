"""Bad input: boundary errors, flagged finite results inside jit/vmap, NaN-free gradients."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxego
from jaxego import RESULTS, result_index

from ._problems import CAMERA, jitted_register, jitted_register_pixels, rigid_problem, stereo_pair
from .helpers import raises_bad_input

N = 8


def _problem():
    rng = np.random.default_rng(0)
    src, dst, _, _ = rigid_problem(rng, N, noise=1.0)
    cov = jnp.broadcast_to(jnp.diag(jnp.array([1.0, 2.0, 30.0])), (N, 3, 3))
    return src, dst, cov


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(src=jnp.zeros((N, 2))), r"src must have shape \(num_points, 3\)"),
        (dict(dst=jnp.zeros((N + 1, 3))), "dst must have 8 points"),
        (dict(src=jnp.zeros((2, 3)), dst=jnp.zeros((2, 3)), mask=None), "at least 3 points"),
        (dict(src=jnp.zeros((N, 3), jnp.int32)), "floating"),
        (dict(dst=jnp.zeros((N, 3), jnp.float32)), "share a dtype"),
        (dict(mask=jnp.ones((N,), jnp.int32)), "bool array"),
        (dict(src_cov=jnp.zeros((N, 3))), r"src_cov must have shape"),
        (dict(dst_cov=None), "give both src_cov and dst_cov"),
        (dict(objective="huber"), "objective must be one of"),
        (dict(solver="icp"), "solver must be"),
        (dict(objective="ml", solver="closed_form"), "closed_form. solves only the euclidean"),
    ],
)
def test_boundary_errors(kwargs, match):
    src, dst, cov = _problem()
    args = dict(src=src, dst=dst, src_cov=cov, dst_cov=cov, mask=None)
    args.update(kwargs)
    extra = {k: args.pop(k) for k in ("objective", "solver") if k in args}
    with raises_bad_input(match):
        jaxego.register(
            args["src"], args["dst"], args["src_cov"], args["dst_cov"], mask=args["mask"], **extra
        )


def test_ml_without_covariances_is_an_error():
    src, dst, _ = _problem()
    with pytest.raises(ValueError, match="needs src_cov and dst_cov"):
        jaxego.register(src, dst, objective="ml")


def _cases():
    src, dst, cov = _problem()
    mask = jnp.ones((N,), bool)
    line = jnp.stack([jnp.arange(N, dtype=float)] * 3, -1) * 10.0
    bad_cov = cov.at[2].set(-jnp.eye(3))
    return [
        ("successful", (src, dst, cov, cov, mask)),
        ("too_few_points", (src, dst, cov, cov, mask.at[2:].set(False))),
        ("degenerate_points", (line, line + 1.0, cov, cov, mask)),
        ("nonfinite_data", (src.at[3, 1].set(jnp.nan), dst, cov, cov, mask)),
        ("invalid_covariance", (src, dst, bad_cov, cov, mask)),
        ("invalid_covariance", (src, dst, cov, cov.at[4, 0, 2].add(5.0), mask)),  # asymmetric
    ]


def _case(name):
    return next(args for n, args in _cases() if n == name)


@pytest.mark.parametrize(
    "solver", [("euclidean", "closed_form"), ("ml", "paper"), ("ml", "joint"), ("ml", "newton")]
)
def test_result_codes_are_finite_and_one_bad_trial_never_breaks_a_batch(solver):
    cases = _cases()
    batch = jax.tree.map(lambda *x: jnp.stack(x), *[args for _, args in cases])
    sols = jax.vmap(jitted_register(*solver))(*batch)
    for i, (name, _) in enumerate(cases):
        assert result_index(sols.result)[i] == result_index(getattr(RESULTS, name)), (
            solver,
            name,
            result_index(sols.result)[i],
        )
    for leaf in jax.tree.leaves(sols):
        assert np.all(np.isfinite(np.asarray(leaf))), solver
    # the good trial is unaffected by its neighbours
    alone = jitted_register(*solver)(*_case("successful"))
    np.testing.assert_allclose(sols.translation[0], alone.translation, atol=1e-9)
    # flagged unsolvable trials return the identity fallback
    np.testing.assert_allclose(sols.rotation[1], np.eye(3))


@pytest.mark.usefixtures("raising_errors")
def test_throw_true_raises_with_the_message():
    src, dst, cov, _, mask = _case("too_few_points")
    with pytest.raises(Exception, match="Fewer than three valid"):
        jax.block_until_ready(jaxego.register(src, dst, cov, cov, objective="ml", mask=mask))
    with pytest.raises(Exception, match="not symmetric positive definite"):
        args = _case("invalid_covariance")
        jax.block_until_ready(jaxego.register(*args[:4], objective="ml", mask=args[4]))


def test_nonfinite_point_that_is_masked_is_ignored():
    src, dst, cov = _problem()
    mask = jnp.ones((N,), bool).at[3].set(False)
    sol = jitted_register("ml", "joint")(src.at[3].set(jnp.inf), dst, cov, cov, mask)
    assert sol.result == RESULTS.successful
    ref = jitted_register("ml", "joint")(src, dst, cov, cov, mask)
    np.testing.assert_allclose(sol.translation, ref.translation, atol=1e-9)


@functools.cache
def _nan_free_grad():
    """One compiled gradient for every degenerate case (the case's arrays are arguments, not
    constants of the program)."""

    def loss(dst, src, cov, mask):
        out = 0.0
        for solver in ("joint", "newton"):  # one program for both ML solvers
            sol = jaxego.register(src, dst, cov, cov, objective="ml", solver=solver, mask=mask,
                                  throw=False)  # fmt: skip
            out = out + jnp.sum(sol.translation) + jnp.sum(sol.rotation)
            out = out + jnp.trace(sol.covariance)
        return out

    return jax.jit(jax.grad(loss))


@pytest.mark.heavy
@pytest.mark.parametrize("code", ["degenerate_points", "too_few_points", "nonfinite_data"])
def test_gradients_are_nan_free_on_degenerate_input(code):
    src, dst, cov, _, mask = _case(code)
    g = _nan_free_grad()(dst, src, cov, mask)
    assert np.all(np.isfinite(np.asarray(g)))


def test_register_pixels_flags_bad_pixels_and_variance():
    s = stereo_pair(5, 8, 0.5, 8)
    f = jitted_register_pixels()
    bad_disp = s.pixels_src.at[0, 2].set(s.pixels_src[0, 0] + 5.0)  # u_r > u_l
    sol = f(bad_disp, s.pixels_dst, jnp.asarray(0.5), s.mask)
    assert sol.result == RESULTS.invalid_pixels
    sol = f(s.pixels_src, s.pixels_dst, jnp.asarray(-1.0), s.mask)
    assert sol.result == RESULTS.invalid_covariance
    sol = f(s.pixels_src, s.pixels_dst, jnp.asarray(jnp.nan), s.mask)
    assert sol.result == RESULTS.nonfinite_data
    sol = f(s.pixels_src.at[1, 0].set(jnp.nan), s.pixels_dst, jnp.asarray(0.5), s.mask)
    assert sol.result == RESULTS.nonfinite_data
    for leaf in jax.tree.leaves(sol):
        assert np.all(np.isfinite(np.asarray(leaf)))
    with raises_bad_input(r"pixel_variance must be a scalar or shape \(3,\)"):
        jaxego.register_pixels(s.pixels_src, s.pixels_dst, jnp.ones(4), camera=CAMERA)


def test_iteration_cap_keeps_the_last_iterate():
    """optimistix reports its cap as `nonlinear_max_steps_reached`: the result is flagged but
    keeps the last Gauss–Newton iterate (it once fell back to the identity, which the stereo
    front end exposed in float32). A few steps from the closed form land near the converged
    ML optimum."""
    pair = stereo_pair()
    args = (pair.src, pair.dst, pair.src_cov, pair.dst_cov)
    capped = jaxego.register(*args, objective="ml", mask=pair.mask, max_steps=3, throw=False)
    assert capped.result == RESULTS.nonlinear_max_steps_reached
    full = jitted_register("ml", "joint")(*args, pair.mask)
    assert full.result == RESULTS.successful
    gap = float(jnp.linalg.norm(capped.translation - full.translation))
    print(gap, capped.num_steps)
    assert gap < 0.02 * float(jnp.linalg.norm(full.translation))
    assert int(capped.num_steps) == 3
