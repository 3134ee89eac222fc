"""Bad input: boundary errors with clear messages; flagged, finite results inside jit."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxego
from jaxego import RESULTS, result_index

from ._scan_problems import OMNI_M, jitted_scan_match, omni_sensor, prior_for, scan_pair
from .helpers import raises_bad_input

SHAPE = jaxego.LatticeShape(5, 3, 5, spacing=50.0, n_sigma=1.5)
PARAMS = dict(min_common_bearings=8)


def _with(profile, values=None, valid=None):
    return jaxego.RangeProfile(
        profile.values if values is None else values,
        profile.valid if valid is None else valid,
        profile.bearing_min,
        profile.bearing_step,
    )


def _cases():
    cur, prev, truth, _ = scan_pair("omni")
    mean, cov = prior_for(truth)
    none = jnp.zeros_like(cur.valid)
    sector = jnp.arange(OMNI_M) < 10  # previous sees only a 50° sector the current lacks
    return {
        "successful": (cur, prev, mean, cov, RESULTS.successful),
        "empty current": (_with(cur, valid=none), prev, mean, cov, RESULTS.too_few_bearings),
        "all-missing previous": (cur, _with(prev, valid=none), mean, cov, RESULTS.too_few_bearings),
        "no common bearings": (
            _with(cur, valid=cur.valid & ~jnp.roll(sector, 0) & (jnp.arange(OMNI_M) < 40)),
            _with(prev, valid=prev.valid & (jnp.arange(OMNI_M) >= 45)),
            mean, cov, RESULTS.no_valid_candidate,
        ),
        "NaN prior": (cur, prev, mean, cov.at[1, 1].set(jnp.nan), RESULTS.invalid_prior),
        "non-PSD prior": (cur, prev, mean, cov.at[0, 0].set(-1.0), RESULTS.invalid_prior),
        "asymmetric prior": (cur, prev, mean, cov.at[0, 1].add(100.0), RESULTS.invalid_prior),
        "NaN prior mean": (cur, prev, mean.at[0].set(jnp.nan), cov, RESULTS.invalid_prior),
        "NaN reading": (_with(cur, values=cur.values.at[3].set(jnp.nan), valid=cur.valid.at[3].set(True)),
                        prev, mean, cov, RESULTS.invalid_measurement),
        "negative reading": (cur, _with(prev, values=prev.values.at[5].set(-2.0), valid=prev.valid.at[5].set(True)),
                             mean, cov, RESULTS.invalid_measurement),
    }  # fmt: skip


@pytest.mark.parametrize("name", list(_cases()))
def test_result_codes_and_finite_fallbacks(name):
    cur, prev, mean, cov, want = _cases()[name]
    res = jitted_scan_match(SHAPE)(
        cur, prev, mean, cov, omni_sensor(), jaxego.MatchParameters(**PARAMS)
    )
    assert res.result == want, (name, res.result)
    for leaf in jax.tree_util.tree_leaves(res):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert np.all(np.isfinite(np.asarray(leaf))), name
    if want != RESULTS.successful:
        finite_mean = jnp.where(jnp.isfinite(mean), mean, 0.0)
        np.testing.assert_allclose(np.asarray(res.mean), np.asarray(finite_mean))
        assert int(res.num_valid_bearings) == 0


#: a value outside each traced parameter's domain (`scan_matching.TRACED_DOMAINS`)
OUT_OF_DOMAIN = {
    "kappa": (0.0, -1.0, np.nan, np.inf),
    "chi2_level": (0.0, 1.0, 1.5, np.nan),
    "clip_softness": (-0.1, np.inf),
    "covariance_scale": (0.0, -1.0, np.nan, np.inf),
    "max_gap": (-1.0, np.nan),
    "gap_ratio": (-0.1, np.nan),
}


def test_parameters_outside_their_domain():
    """Concrete: a clear error when the parameters are built. Traced (a value reached inside
    jit, e.g. by a gradient step): the match is flagged `invalid_parameters` and returns the
    prior, finite everywhere — before, κ = NaN or inf and χ² levels ≥ 1 gave NaN means
    flagged `successful`. The suite's compiled kernel: every parameter is traced there."""
    assert set(OUT_OF_DOMAIN) == set(jaxego.scan_matching.TRACED_DOMAINS)
    cur, prev, mean, cov, _ = _cases()["successful"]
    good = jaxego.MatchParameters(**PARAMS)
    for name, values in OUT_OF_DOMAIN.items():
        for bad in values:
            with raises_bad_input(f"MatchParameters.{name} must be"):
                jaxego.MatchParameters(**{**PARAMS, name: bad})
            params = eqx.tree_at(lambda p: getattr(p, name), good,
                                 jnp.full_like(getattr(good, name), bad))  # fmt: skip
            res = jitted_scan_match(SHAPE)(cur, prev, mean, cov, omni_sensor(), params)
            assert res.result == RESULTS.invalid_parameters, (name, bad)
            for leaf in jax.tree_util.tree_leaves(res):
                if jnp.issubdtype(leaf.dtype, jnp.floating):
                    assert np.all(np.isfinite(np.asarray(leaf))), (name, bad)
            np.testing.assert_allclose(np.asarray(res.mean), np.asarray(mean))
    # the domains' edges inside are accepted (a χ² level of 1e-6 clips every bearing: the
    # response is flat, which the match's own checks would flag)
    for name, value in [("clip_softness", 0.0), ("max_gap", 0.0), ("gap_ratio", 0.0),
                        ("chi2_level", 1e-6), ("kappa", 1e-6)]:  # fmt: skip
        params = jaxego.MatchParameters(**{**PARAMS, name: value}, max_edge_mass=1.0,
                                        min_inlier_fraction=0.0)  # fmt: skip
        res = jitted_scan_match(SHAPE)(cur, prev, mean, cov, omni_sensor(), params)
        assert res.result == RESULTS.successful, name


def test_traced_sensor_outside_its_domain_is_flagged():
    """A sensor built inside jit from a NaN, zero or negative σ or baseline: the match is
    flagged `invalid_sensor` with the prior and finite values (it was NaN `successful`)."""
    cur, prev, mean, cov, _ = _cases()["successful"]
    fn = jax.jit(lambda s, b: jitted_scan_match(SHAPE)(
        cur, prev, mean, cov, jaxego.OmniStereoSensor(b, 150.0, s),
        jaxego.MatchParameters(**PARAMS)))  # fmt: skip
    good = fn(jnp.asarray(1.0), jnp.asarray(300.0))
    assert good.result == RESULTS.successful
    for s, b in [(np.nan, 300.0), (0.0, 300.0), (1.0, -300.0), (np.inf, 300.0)]:
        res = fn(jnp.asarray(s), jnp.asarray(b))
        assert res.result == RESULTS.invalid_sensor, (s, b)
        for leaf in jax.tree_util.tree_leaves(res):
            if jnp.issubdtype(leaf.dtype, jnp.floating):
                assert np.all(np.isfinite(np.asarray(leaf))), (s, b)
        np.testing.assert_allclose(np.asarray(res.mean), np.asarray(mean))


def test_the_match_flags_a_truth_outside_its_lattice_and_disagreeing_profiles():
    """The match's own checks: a prior so far off that the response piles up on the lattice's
    rim is `lattice_edge` (its best cell is kept, for a re-match); a current profile from
    elsewhere is `poor_agreement`. Both return the prior, finite."""
    cur, prev, truth, sensor = scan_pair("omni")
    mean, cov = prior_for(truth)
    params = jaxego.MatchParameters(**PARAMS)
    shape = jaxego.LatticeShape(7, 5, 5, n_sigma=3.0)  # θ: ±2 bins of 5°, ±0.17 rad
    ok = jitted_scan_match(shape)(cur, prev, mean, cov, sensor, params)
    assert ok.result == RESULTS.successful and float(ok.edge_mass) < 0.5
    assert float(ok.inlier_fraction) > 0.5 and float(ok.covariance_inflation) >= 1.0
    far = mean + jnp.asarray([0.0, 0.0, 0.3])  # the truth 0.27 rad below the θ centre
    edge = jitted_scan_match(shape)(cur, prev, far, cov, sensor, params)
    assert edge.result == RESULTS.lattice_edge and float(edge.edge_mass) > 0.5
    np.testing.assert_allclose(np.asarray(edge.mean), np.asarray(far))
    assert float(edge.best_pose[2]) < float(far[2])  # the rim cell nearer the truth
    rng = np.random.default_rng(0)
    noise = jaxego.RangeProfile(jnp.asarray(rng.uniform(1.0, 30.0, cur.values.shape)), cur.valid,
                                cur.bearing_min, cur.bearing_step)  # fmt: skip
    bad = jitted_scan_match(shape)(noise, prev, mean, cov, sensor, params)
    assert bad.result in (RESULTS.poor_agreement, RESULTS.lattice_edge), bad.result
    paper = jitted_scan_match(shape)(noise, prev, mean, cov, sensor,
                                     jaxego.MatchParameters.paper(**PARAMS))  # fmt: skip
    assert paper.result == RESULTS.successful  # the paper's matcher has no such checks


def test_lattice_edge_means_a_truth_beyond_the_lattice_not_a_heavy_rim():
    """On a 3-point axis two thirds of the cells are rim: a truth 1.5σ off the prior along
    it puts most of a sharp response there, yet the refined estimate is inside the lattice,
    agrees with the profiles and is right — successful. A truth 8σ off along that axis is
    `lattice_edge`, with the prior returned."""
    cur, prev, truth, sensor = scan_pair("laser")
    cov = jnp.diag(jnp.asarray([60.0, 15.0, 0.02]) ** 2)  # minor axis: y
    shape = jaxego.LatticeShape(9, 3, 5, n_sigma=3.0)
    match = jitted_scan_match(shape)
    params = jaxego.MatchParameters(**PARAMS)
    inside = match(cur, prev, truth - jnp.asarray([0.0, 1.5 * 15.0, 0.0]), cov, sensor, params)
    assert float(inside.edge_mass) > 0.5  # the response does lean on the rim
    assert inside.result == RESULTS.successful
    np.testing.assert_allclose(np.asarray(inside.mean[:2]), np.asarray(truth[:2]), atol=10.0)
    far = truth - jnp.asarray([0.0, 8 * 15.0, 0.0])
    out = match(cur, prev, far, cov, sensor, params)
    assert out.result == RESULTS.lattice_edge
    np.testing.assert_allclose(np.asarray(out.mean), np.asarray(far))


def test_one_bad_trial_does_not_break_a_batch():
    cases = _cases()
    names = ["successful", "NaN prior", "empty current", "NaN reading"]
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)
    cur = stack([cases[n][0] for n in names])
    prev = stack([cases[n][1] for n in names])
    mean = jnp.stack([cases[n][2] for n in names])
    cov = jnp.stack([cases[n][3] for n in names])
    fn = jax.jit(jax.vmap(jitted_scan_match(SHAPE), in_axes=(0, 0, 0, 0, None, None)))
    res = fn(cur, prev, mean, cov, omni_sensor(), jaxego.MatchParameters(**PARAMS))
    codes = [result_index(cases[n][4]) for n in names]
    np.testing.assert_array_equal(np.asarray(result_index(res.result)), codes)
    single = jitted_scan_match(SHAPE)(*cases["successful"][:4], omni_sensor(),
                                      jaxego.MatchParameters(**PARAMS))  # fmt: skip
    np.testing.assert_allclose(np.asarray(res.mean[0]), np.asarray(single.mean), rtol=1e-12)


@pytest.mark.usefixtures("raising_errors")
def test_throw_raises_on_flagged_result():
    cur, prev, mean, cov, _ = _cases()["empty current"]
    with pytest.raises(Exception, match="fewer valid bearings"):
        jaxego.scan_match(cur, prev, mean, cov, sensor=omni_sensor(), lattice_shape=SHAPE,
                          params=jaxego.MatchParameters(**PARAMS))  # fmt: skip


def test_boundary_errors():
    cur, prev, truth, _ = scan_pair("omni")
    mean, cov = prior_for(truth)
    kw = dict(sensor=omni_sensor(), lattice_shape=SHAPE)
    other = jaxego.RangeProfile(prev.values, prev.valid, bearing_min=0.0)
    with raises_bad_input("different bearing grids"):
        jaxego.scan_match(cur, other, mean, cov, **kw)
    with raises_bad_input(r"prior_mean must have shape \(3,\)"):
        jaxego.scan_match(cur, prev, mean[:2], cov, **kw)
    with raises_bad_input(r"prior_cov must have shape \(3, 3\)"):
        jaxego.scan_match(cur, prev, mean, cov[:2, :2], **kw)
    with raises_bad_input("exceeds the 72 bearings"):
        jaxego.scan_match(cur, prev, mean, cov, sensor=omni_sensor(),
                          lattice_shape=jaxego.LatticeShape(3, 3, 73))  # fmt: skip
    with raises_bad_input("memory_budget_bytes"):
        jaxego.scan_match(cur, prev, mean, cov, sensor=omni_sensor(),
                          lattice_shape=jaxego.LatticeShape(301, 301, 71),
                          params=jaxego.MatchParameters(memory_budget_bytes=2**20))  # fmt: skip
    stacked = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), cur)
    with raises_bad_input("current profile must have shape"):
        jaxego.scan_match(stacked, prev, mean, cov, **kw)
    with raises_bad_input(r"previous profile must have shape \(num_bearings,\)"):
        jaxego.scan_match(cur, jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), prev),
                          mean, cov, **kw)  # fmt: skip
    with raises_bad_input("stack of profiles"):
        jaxego.match_without_uncertainty(cur, prev, jnp.zeros((1, 3)), mean, cov, **kw)
    with raises_bad_input("LatticeShape"):
        jaxego.scan_match(cur, prev, mean, cov, sensor=omni_sensor(), lattice_shape=(5, 3, 5))


def test_plan_lattice_and_parameter_errors():
    with raises_bad_input("exceeds max_cells"):
        jaxego.plan_lattice(np.diag([1e8, 1e8, 1.0]), bearing_step=0.01, spacing=50.0)
    with raises_bad_input("NaN or inf"):
        jaxego.plan_lattice(np.diag([1.0, np.nan, 1.0]), bearing_step=0.01)
    with raises_bad_input(r"shape \(\.\.\., 3, 3\)"):
        jaxego.plan_lattice(np.eye(2), bearing_step=0.01)
    with raises_bad_input("concrete covariance"):
        jax.jit(lambda c: jaxego.plan_lattice(c, bearing_step=0.01))(jnp.eye(3))
    with raises_bad_input("not symmetric positive semi-definite$"):
        jaxego.plan_lattice(np.diag([1.0, -1.0, 1.0]), bearing_step=0.01)
    with raises_bad_input("not symmetric positive semi-definite$"):  # PD diagonal, indefinite
        jaxego.plan_lattice(np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
                            bearing_step=0.01)  # fmt: skip
    with raises_bad_input("not symmetric"):
        jaxego.plan_lattice(np.array([[1.0, 1e-3, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
                            bearing_step=0.01)  # fmt: skip
    with raises_bad_input(r"batch index \(1,\)"):
        jaxego.plan_lattice(np.stack([np.eye(3), -np.eye(3)]), bearing_step=0.01)
    rounded = np.diag([4.0, 1.0, 2e-4]) @ (np.eye(3) + 1e-8)  # float32-level asymmetry passes
    assert jaxego.plan_lattice(rounded, bearing_step=0.01, spacing=1.0) == jaxego.plan_lattice(
        np.diag([4.0, 1.0, 2e-4]), bearing_step=0.01, spacing=1.0)
    assert jaxego.plan_lattice(np.zeros((3, 3)), bearing_step=0.01,
                               spacing=50.0).num_cells == 27  # fmt: skip
    for bad in (0.0, -1.0, np.nan, np.inf):
        with raises_bad_input("LaserSensor.sigma must be finite and positive"):
            jaxego.LaserSensor(bad)
        with raises_bad_input("OmniStereoSensor.focal must be finite and positive"):
            jaxego.OmniStereoSensor(150.0, bad, 1.0)
    with raises_bad_input("OmniStereoSensor.baseline must be a scalar"):
        jaxego.OmniStereoSensor(jnp.ones(2), 300.0)
    # built from traced parameters (a gradient in σ) the check is left to the caller
    grad = jax.grad(lambda s: jaxego.LaserSensor(s).measurement_variance(jnp.ones(2)).sum())
    assert float(grad(2.0)) == pytest.approx(8.0)
    with raises_bad_input("positive odd int"):
        jaxego.LatticeShape(4, 3, 5)
    with raises_bad_input("kappa_rule"):
        jaxego.MatchParameters(kappa_rule="bayes")
    with raises_bad_input("covariance must be one of"):
        jaxego.MatchParameters(covariance="bootstrap")
    with raises_bad_input("split_classes must be an int >= 2"):
        jaxego.MatchParameters(split_classes=1)
    with raises_bad_input(r"max_edge_mass must be a number in \[0, 1\]"):
        jaxego.MatchParameters(max_edge_mass=1.5)
    with raises_bad_input("rule must be 'scaled' or 'fixed'"):
        jaxego.LatticeShape(3, 3, 3, rule="grid")
    with raises_bad_input("needs a spacing"):
        jaxego.LatticeShape(3, 3, 3, rule="fixed")
    with raises_bad_input("params must be MatchParameters"):
        cur, prev, truth, _ = scan_pair("omni")
        jaxego.scan_match(cur, prev, *prior_for(truth), sensor=omni_sensor(), lattice_shape=SHAPE,
                          params={"kappa": 1.0})  # fmt: skip
    with raises_bad_input("valid has shape"):
        jaxego.RangeProfile(jnp.ones(8), jnp.ones(7, dtype=bool))
    with raises_bad_input("span"):
        jaxego.RangeProfile(jnp.ones(8), bearing_step=1.0)
    with raises_bad_input("must be bool"):
        jaxego.RangeProfile(jnp.ones(8), jnp.ones(8))
    assert jaxego.RangeProfile(jnp.ones(360)).is_full_circle
    assert not jaxego.RangeProfile(jnp.ones(180), bearing_step=math.pi / 180).is_full_circle
