"""Symmetric scan matching: both directions, the midpoint, inversion symmetry (float64)."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxego
from jaxego.geometry import se2_inverse
from jaxego.scan_matching import symmetric_scan_match

from ._scan_problems import LASER_STEP, jitted_scan_match, prior_for, scan_pair
from .helpers import raises_bad_input


def _inverse_prior(mean, cov):
    """⊖μ and J Σ Jᵀ in NumPy (the SE(2) inverse's Jacobian written out)."""
    x, y, th = (float(v) for v in mean)
    c, s = np.cos(th), np.sin(th)
    jac = np.array([[-c, -s, s * x - c * y], [s, -c, c * x + s * y], [0.0, 0.0, -1.0]])
    inv = np.array([-c * x - s * y, s * x - c * y, -th])
    return inv, jac @ np.asarray(cov) @ jac.T


@functools.cache
def _problem():
    cur, prev, truth, sensor = scan_pair("laser")
    mean, cov = prior_for(truth)
    params = jaxego.MatchParameters()
    shape = jaxego.plan_lattice(cov, bearing_step=LASER_STEP)
    sym = jax.jit(
        lambda c, p, mu, cv, params: symmetric_scan_match(
            c, p, mu, cv, sensor=sensor, lattice_shape=shape, params=params, throw=False
        )
    )
    return cur, prev, truth, sensor, mean, cov, params, shape, sym


@pytest.mark.heavy  # compile-heavy: `pytest -m heavy`
def test_symmetric_match_is_the_midpoint_of_both_directions_and_inversion_symmetric():
    """The symmetric estimate is the midpoint (in the forward estimate's frame) of the forward
    match and the inverted match of the swapped scans from the inverted prior, its covariance
    the two directions' average; swapping the scans (and inverting the prior) inverts it to
    second order in their disagreement; it is close to the truth."""
    cur, prev, truth, sensor, mean, cov, params, shape, sym = _problem()
    res = sym(cur, prev, mean, cov, params)
    assert res.result == jaxego.RESULTS.successful
    one = jitted_scan_match(shape)
    fwd = one(cur, prev, mean, cov, sensor, params)
    b_mean, b_cov = _inverse_prior(mean, cov)
    back = one(prev, cur, jnp.asarray(b_mean), jnp.asarray(b_cov), sensor, params)
    # independent reference: NumPy homogeneous matrices
    hom = lambda p: np.array([[np.cos(p[2]), -np.sin(p[2]), p[0]],  # noqa: E731
                              [np.sin(p[2]), np.cos(p[2]), p[1]], [0, 0, 1.0]])  # fmt: skip
    f = np.asarray(fwd.mean, np.float64)
    b_inv = np.linalg.inv(hom(np.asarray(back.mean)))
    delta = np.linalg.inv(hom(f)) @ b_inv
    d = np.array([delta[0, 2], delta[1, 2], np.arctan2(delta[1, 0], delta[0, 0])])
    r = hom(f)[:2, :2]
    expected = np.r_[f[:2] + r @ (d[:2] / 2), f[2] + d[2] / 2]
    np.testing.assert_allclose(np.asarray(res.mean), expected, rtol=0, atol=1e-9)
    _, cov_b = _inverse_prior(np.asarray(back.mean), back.covariance)
    average = 0.5 * (np.asarray(fwd.covariance) + cov_b)
    np.testing.assert_allclose(np.asarray(res.covariance), average, rtol=1e-9, atol=1e-12)
    # the two directions disagree by more than rounding: the midpoint is not the forward match
    assert np.hypot(d[0], d[1]) > 1e-3
    assert np.hypot(*(np.asarray(res.mean[:2]) - f[:2])) > 5e-4
    # swapping the scans inverts the estimate (the midpoint is symmetric to second order)
    swapped = sym(prev, cur, jnp.asarray(b_mean), jnp.asarray(b_cov), params)
    again = np.asarray(se2_inverse(swapped.mean))
    tol = 2.0 * np.hypot(d[0], d[1]) * abs(d[2]) + 0.1 * np.hypot(d[0], d[1]) ** 2 / 1e3 + 1e-6
    np.testing.assert_allclose(again[:2], np.asarray(res.mean[:2]), rtol=0, atol=tol)
    np.testing.assert_allclose(again[2], float(res.mean[2]), rtol=0, atol=1e-9)
    err = np.asarray(res.mean) - np.asarray(truth)
    assert np.hypot(err[0], err[1]) < 15.0 and abs(err[2]) < 0.01, err


@functools.cache
def _kappa_jacobian():
    """Reverse-mode derivative of the symmetric mean and covariance in κ, one compiled
    program for the two tests below (the profiles are arguments)."""
    *_, mean, cov, params, _, sym = _problem()

    def f(kappa, current, previous):
        r = sym(current, previous, mean, cov, eqx_replace(params, kappa))
        return r.mean, r.covariance

    return f, jax.jit(jax.jacrev(f))


@pytest.mark.heavy
def test_symmetric_match_derivative_in_kappa_matches_finite_differences():
    """Reverse-mode derivative of the symmetric mean and covariance in κ (through both
    directions' lattice passes and the midpoint) against central differences."""
    cur, prev, *_ = _problem()
    f, jac = _kappa_jacobian()
    kappa, h = 1.0, 1e-5
    dm, dc = jac(jnp.asarray(kappa), cur, prev)
    (mp, cp), (mm, cm) = f(kappa + h, cur, prev), f(kappa - h, cur, prev)
    fd_m = (np.asarray(mp) - np.asarray(mm)) / (2 * h)
    fd_c = (np.asarray(cp) - np.asarray(cm)) / (2 * h)
    assert np.abs(np.asarray(dm)).max() > 1e-3  # κ moves the estimate: the check is not vacuous
    np.testing.assert_allclose(np.asarray(dm), fd_m, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(np.asarray(dc), fd_c, rtol=1e-4, atol=1e-6 * np.abs(fd_c).max())


def test_symmetric_match_flags_a_pair_no_direction_can_match_and_rejects_bad_grids():
    """An all-missing current profile fails both directions: the flagged forward result (the
    prior), finite values and a finite gradient in κ; mismatched grids and a prior of the wrong
    shape or dtype raise at the boundary."""
    cur, prev, _, sensor, mean, cov, params, shape, sym = _problem()
    empty = jaxego.RangeProfile(cur.values, jnp.zeros_like(cur.valid), cur.bearing_min,
                                cur.bearing_step)  # fmt: skip
    res = sym(empty, prev, mean, cov, params)
    assert res.result == jaxego.RESULTS.too_few_bearings
    np.testing.assert_allclose(np.asarray(res.mean), np.asarray(mean), atol=1e-9)
    assert np.all(np.isfinite(np.asarray(res.covariance)))
    dm, dc = _kappa_jacobian()[1](jnp.asarray(1.0), empty, prev)  # reverse mode, as above
    assert np.all(np.isfinite(np.asarray(dm))) and np.all(np.isfinite(np.asarray(dc)))
    other = jaxego.RangeProfile(prev.values, prev.valid, prev.bearing_min, prev.bearing_step * 2)
    kw = dict(sensor=sensor, lattice_shape=shape, params=params)
    with raises_bad_input("bearing grid"):
        symmetric_scan_match(cur, other, mean, cov, **kw)
    with raises_bad_input("prior_mean must have shape"):
        symmetric_scan_match(cur, prev, mean[:2], cov, **kw)
    with raises_bad_input("prior_cov must be floating"):
        symmetric_scan_match(cur, prev, mean, jnp.eye(3, dtype=jnp.int32), **kw)


def eqx_replace(params, kappa):
    return eqx.tree_at(lambda p: p.kappa, params, jnp.asarray(kappa, jnp.float64))


def test_symmetric_matches_only_for_the_window_filter():
    with pytest.raises(TypeError):  # the baselines hold no such setting
        jaxego.WithoutUncertainty(symmetric_matches=True)
    with raises_bad_input("symmetric_matches must be a bool"):
        jaxego.WindowFilter(symmetric_matches=1)
    assert jaxego.WindowFilter(symmetric_matches=True).symmetric_matches
