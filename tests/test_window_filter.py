"""The masked window filter equals a growing-dimension reference; linear-Gaussian batch LS."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import chi2

import jaxego
from jaxego import sim
from jaxego.calibration import fit_innovation_t, fit_match_covariance_scales
from jaxego.filtering import FilterSettings, innovation_consistency, window_filter
from jaxego.geometry import se2_between

from . import _window_reference as ref
from .helpers import raises_bad_input

SIGMA = np.array([12.0, 9.0, 0.006])  # the matches' σ (mm, mm, rad) before growing with lag


def _drive(T, k):
    """A simulated drive's poses `(T, 3)` and empty match arrays for window size k."""
    controls = jnp.stack([jnp.full(T - 1, 200.0), 0.08 * jnp.sin(jnp.arange(T - 1.0))], -1)
    poses = np.asarray(sim.drive(jnp.asarray([0.0, 0.0, 0.0]), controls))
    mm = np.zeros((T, k + 1, 3))
    mc = np.tile(np.eye(3), (T, k + 1, 1, 1))
    return poses, mm, mc, np.zeros((T, k + 1), bool)


def _synthetic(T=11, k=3, seed=0, drop=()):
    poses, mm, mc, mv = _drive(T, k)
    rng = np.random.default_rng(seed)
    sig = SIGMA
    for t in range(1, T):
        for j in range(k + 1):
            s = t - 1 - j
            if s < 0:
                continue
            scale = 1.0 + 0.3 * j
            mm[t, j] = ref.between(poses[s], poses[t]) + rng.normal(size=3) * sig * scale
            a = rng.normal(size=(3, 3)) * 0.2
            d = np.diag(sig * scale)
            mc[t, j] = d @ (np.eye(3) + a @ a.T) @ d  # SPD, correlated
            mv[t, j] = (t, j) not in drop
    odo = np.zeros((T, 3))
    odo[1:] = np.asarray(se2_between(jnp.asarray(poses[:-1]), jnp.asarray(poses[1:])))
    odo[1:] += rng.normal(size=(T - 1, 3)) * np.array([20.0, 20.0, 0.01])
    oc = np.tile(np.diag([20.0**2, 20.0**2, 0.01**2]), (T, 1, 1))
    return poses, mm, mc, mv, odo, oc


@functools.cache
def _filter(k, fuse=False, model="se2"):
    return jax.jit(
        lambda *a: window_filter(*a, k=k, settings=FilterSettings(observation_model=model,
                                                               fuse_odometry=fuse))
    )


@pytest.mark.parametrize("k,fuse", [(1, False), (3, False), (3, True), (5, False)])
def test_masked_filter_equals_growing_dimension_reference(k, fuse):
    # includes failed matches: one that initialises a slot (odometry takes over) and others
    drop = {(2, 0), (5, k), (6, 1), (7, 0)}
    poses, mm, mc, mv, odo, oc = _synthetic(T=10, k=k, drop=drop)
    sol = _filter(k, fuse)(*map(jnp.asarray, (mm, mc, mv, odo, oc)))
    r_poses, r_covs, r_egos, r_slots, r_P, r_nis, r_ll = ref.run(mm, mc, mv, odo, oc, k, fuse,
                                                                 return_nis=True)  # fmt: skip
    # the reference's Jacobians are finite differences (~1e-9 relative)
    np.testing.assert_allclose(np.asarray(sol.poses), r_poses, rtol=1e-6, atol=1e-6)
    # finite-difference Jacobians in the reference: absolute agreement relative to the scale
    np.testing.assert_allclose(np.asarray(sol.covariances), r_covs, rtol=1e-5,
                               atol=1e-8 * np.abs(r_covs).max())  # fmt: skip
    np.testing.assert_allclose(np.asarray(sol.ego_motions), r_egos, rtol=1e-6, atol=1e-6)
    m = r_slots.size
    np.testing.assert_allclose(np.asarray(sol.final_state.poses).reshape(-1)[:m], r_slots,
                               rtol=1e-6, atol=1e-6)  # fmt: skip
    np.testing.assert_allclose(np.asarray(sol.final_state.covariance)[:m, :m], r_P,
                               rtol=1e-5, atol=1e-8 * np.abs(r_P).max())  # fmt: skip
    # the failed initialising matches are reported: at t = 2 (window not full) the basis
    # match is j = 1 for k ≥ 2; for k = 1 it is j = 1 = k as well (transition match)
    init_dropped = [t for t in range(1, 10) if (t, min(t - 1, k)) in drop]
    np.testing.assert_array_equal(
        np.flatnonzero(np.asarray(sol.initialised_from_odometry)), init_dropped
    )
    assert np.all(np.isfinite(np.asarray(sol.covariances)))
    # the normalised innovation squared of every update, and its degrees of freedom
    np.testing.assert_allclose(np.asarray(sol.innovation_nis), r_nis, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(np.asarray(sol.innovation_log_likelihood), r_ll, rtol=1e-6,
                               atol=1e-6)  # fmt: skip
    dof = 3 * (np.asarray(sol.used).sum(1) - 1)  # all used observations but the initialising one
    dof[np.asarray(sol.initialised_from_odometry)] += 3
    np.testing.assert_array_equal(np.asarray(sol.innovation_dof)[1:], dof[1:])


def _drawn_matches(T, k, *, seed, growth, true_scales=None):
    """Every match of a simulated drive drawn from its covariance (stated: SPD, correlated,
    its σ growing by `growth` per lag) times `true_scales[j]` (default ones); no odometry."""
    poses, mm, mc, mv = _drive(T, k)
    true_scales = np.ones(k + 1) if true_scales is None else np.asarray(true_scales)
    rng = np.random.default_rng(seed)
    for t in range(1, T):
        for j in range(min(k + 1, t)):
            a = rng.normal(size=(3, 3)) * 0.2
            d = np.diag(SIGMA * (1.0 + growth * j))
            mc[t, j] = d @ (np.eye(3) + a @ a.T) @ d
            noise = np.linalg.cholesky(true_scales[j] * mc[t, j]) @ rng.normal(size=3)
            mm[t, j] = ref.between(poses[t - 1 - j], poses[t]) + noise
            mv[t, j] = True
    return mm, mc, mv, np.zeros((T, 3)), np.tile(np.eye(3), (T, 1, 1))


def test_innovations_of_consistent_matches_are_chi_square():
    """Matches drawn from their stated covariances: over a run, the sum of the normalised
    innovations squared is χ²(sum of their degrees of freedom); matches whose covariance
    understates their noise by 2× in variance are detected by it."""
    T, k = 120, 3
    mm, mc, mv, odo, oc = _drawn_matches(T, k, seed=7, growth=0.3)
    ratios = []
    for scale in (1.0, 0.5):  # 0.5: the filter is told half the noise variance
        sol = _filter(k)(*map(jnp.asarray, (mm, mc * scale, mv, odo, oc)))
        nis, dof = np.asarray(sol.innovation_nis), np.asarray(sol.innovation_dof)
        assert dof.sum() == 3 * (k * (T - 1) - k * (k + 1) // 2)  # all but the initialising
        ratios.append(nis.sum() / dof.sum())
        summary = innovation_consistency(nis, dof)
        assert summary.num_updates == T - 2 and summary.ratio == pytest.approx(ratios[-1])
        if scale == 1.0:  # uniform χ² probabilities
            assert 0.42 < summary.median_probability < 0.58, summary  # measured 0.556
            assert summary.fraction_beyond_99 < 0.05, summary  # measured 0
        else:
            assert summary.median_probability > 0.7, summary  # measured 0.963
    lo, hi = (chi2.ppf(q, dof.sum()) / dof.sum() for q in (0.005, 0.995))
    assert lo < ratios[0] < hi, (ratios, lo, hi)  # measured 1.00 (band 0.89–1.12)
    assert ratios[1] > 1.5 * hi, ratios  # measured 2.00 (without odometry: exactly 2×)
    with pytest.raises(ValueError, match="one shape"):
        innovation_consistency(nis, dof[:-1])
    assert innovation_consistency(np.zeros(3), np.zeros(3, int)).num_updates == 0


def test_linear_gaussian_window_equals_batch_least_squares():
    # translation-only motion (θ = 0 and fixed): SE(2) composition is vector addition, the
    # model is linear-Gaussian, so the filter's window must equal the batch least-squares
    # solution over all the observations it used (marginalised to the window).
    T, k = 9, 3
    rng = np.random.default_rng(3)
    x_true = np.cumsum(np.c_[rng.uniform(150, 250, T), rng.uniform(-30, 30, T), np.zeros(T)], 0)
    x_true -= x_true[0]
    mm = np.zeros((T, k + 1, 3))
    mc = np.tile(np.eye(3), (T, k + 1, 1, 1))
    mv = np.zeros((T, k + 1), bool)
    sig = np.array([10.0, 7.0, 1e-6])  # θ pinned: its coupling through lever arms is ~1e-9
    for t in range(1, T):
        for j in range(k + 1):
            s = t - 1 - j
            if s >= 0:
                mm[t, j] = x_true[t] - x_true[s] + rng.normal(size=3) * sig * (1 + 0.5 * j)
                mm[t, j, 2] = 0.0  # θ observed exactly zero: the model stays translational
                mc[t, j] = np.diag((sig * (1 + 0.5 * j)) ** 2)
                mv[t, j] = True
    odo = np.zeros((T, 3))
    oc = np.tile(np.eye(3) * 1e6, (T, 1, 1))
    sol = _filter(k)(*map(jnp.asarray, (mm, mc, mv, odo, oc)))
    # batch least squares over absolute positions x_1..x_{T-1} (x_0 = 0), θ dropped
    rows, rhs, w = [], [], []
    for t in range(1, T):
        for j in range(k + 1):
            s = t - 1 - j
            if s < 0:
                continue
            for d in range(2):
                a = np.zeros(2 * (T - 1))
                a[2 * (t - 1) + d] = 1.0
                if s > 0:
                    a[2 * (s - 1) + d] = -1.0
                rows.append(a)
                rhs.append(mm[t, j, d])
                w.append(1.0 / mc[t, j, d, d])
    A, b, W = np.array(rows), np.array(rhs), np.diag(w)
    info = A.T @ W @ A
    x = np.linalg.solve(info, A.T @ W @ b).reshape(T - 1, 2)
    cov = np.linalg.inv(info)
    # window of the last scan: slot i = x_{T-1-i} - x_{basis}, basis = T-1-k
    basis = T - 1 - k
    D = np.zeros((2 * k, 2 * (T - 1)))
    for i in range(k):
        for d in range(2):
            D[2 * i + d, 2 * (T - 2 - i) + d] = 1.0
            if basis > 0:
                D[2 * i + d, 2 * (basis - 1) + d] = -1.0
    want = D @ x.reshape(-1)
    want_cov = D @ cov @ D.T
    got = np.asarray(sol.final_state.poses)[:, :2].reshape(-1)
    P = np.asarray(sol.final_state.covariance)
    idx = np.array([3 * i + d for i in range(k) for d in range(2)])
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-8)
    np.testing.assert_allclose(P[np.ix_(idx, idx)], want_cov, rtol=1e-8, atol=1e-8)
    # (global poses are *not* the batch solution: a basis's global pose is frozen when it
    # leaves the window, whereas the batch solution refines it with later matches)
    assert not np.allclose(np.asarray(sol.poses)[1:, :2], x, rtol=1e-6)


@pytest.mark.usefixtures("raising_errors")
def test_invalid_match_covariance_is_refused_at_the_boundary():
    poses, mm, mc, mv, odo, oc = _synthetic(T=6, k=2)
    bad = mc.copy()
    bad[3, 1] = -bad[3, 1]
    with pytest.raises(Exception, match="symmetric and PSD"):
        _filter(2)(*map(jnp.asarray, (mm, bad, mv, odo, oc)))
    # the same covariance on a match flagged invalid is never read
    mv2 = mv.copy()
    mv2[3, 1] = False
    sol = _filter(2)(*map(jnp.asarray, (mm, bad, mv2, odo, oc)))
    assert np.all(np.isfinite(np.asarray(sol.poses)))


def test_window_filter_refuses_bad_shapes_and_dtypes():
    poses, mm, mc, mv, odo, oc = _synthetic(T=5, k=2)
    args = lambda **kw: {**dict(match_means=mm, match_covariances=mc, match_valid=mv,
                                odometry=odo, odometry_covariances=oc), **kw}  # fmt: skip
    with raises_bad_input("window size k must be a positive int"):
        window_filter(**args(), k=0)
    with raises_bad_input(r"match_means must have shape \(5, 4, 3\)"):
        window_filter(**args(), k=3)
    with raises_bad_input("match_valid must be bool"):
        window_filter(**args(match_valid=mv.astype(np.float64)), k=2)
    with raises_bad_input("odometry must be floating point"):
        window_filter(**args(odometry=odo.astype(np.int64)), k=2)
    with raises_bad_input("at least one scan"):
        window_filter(**{n: a[:0] for n, a in args().items()}, k=2)
    one = window_filter(**{n: a[:1] for n, a in args().items()}, k=2)  # the first scan alone
    np.testing.assert_array_equal(np.asarray(one.poses), np.zeros((1, 3)))


def _inflated(mc, mv, k, rho):
    """The reference's input for the equicorrelated-match model: each of the m matches a
    step fuses (j ≤ number of slots before the step, existing and valid) has its covariance
    multiplied by 1 + (m − 1)ρ."""
    out = mc.copy()
    for t in range(1, mc.shape[0]):
        n = min(t - 1, k)
        m = sum(bool(mv[t, j]) and t - 1 - j >= 0 for j in range(n + 1))
        out[t] *= 1.0 + rho * max(m - 1, 0)
    return out


@functools.cache
def _filter_rho(k):
    return jax.jit(lambda rho, *a: window_filter(
        *a, k=k, settings=FilterSettings(match_correlation=rho)))


def test_match_correlation_equals_reference_with_inflated_match_covariances():
    k, rho = 3, 0.3
    drop = {(2, 0), (5, k), (6, 1)}
    poses, mm, mc, mv, odo, oc = _synthetic(T=9, k=k, drop=drop)
    sol = _filter_rho(k)(jnp.asarray(rho), *map(jnp.asarray, (mm, mc, mv, odo, oc)))
    r_poses, r_covs, r_egos, _, _ = ref.run(mm, _inflated(mc, mv, k, rho), mv, odo, oc, k)
    np.testing.assert_allclose(np.asarray(sol.poses), r_poses, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(sol.covariances), r_covs, rtol=1e-5,
                               atol=1e-8 * np.abs(r_covs).max())  # fmt: skip
    np.testing.assert_allclose(np.asarray(sol.ego_motions), r_egos, rtol=1e-6, atol=1e-6)
    # ρ = 0 is the independent-match filter, and a larger ρ gives larger covariances
    base = _filter(k)(*map(jnp.asarray, (mm, mc, mv, odo, oc)))
    zero = _filter_rho(k)(jnp.asarray(0.0), *map(jnp.asarray, (mm, mc, mv, odo, oc)))
    np.testing.assert_allclose(np.asarray(zero.covariances), np.asarray(base.covariances),
                               rtol=1e-12, atol=0)  # fmt: skip
    tr = lambda s: np.trace(np.asarray(s.ego_covariances[-1]))
    assert tr(sol) > 1.3 * tr(base)


@pytest.mark.usefixtures("raising_errors")
def test_match_correlation_outside_its_range_is_refused():
    """A `ValueError` for a number, the runtime error when traced (one test: the fixture
    clears the compile caches, so one compiled filter serves every value)."""
    poses, mm, mc, mv, odo, oc = _synthetic(T=5, k=2)
    for rho in (-0.1, 1.0, float("nan")):
        with pytest.raises(ValueError, match=r"match_correlation must lie in \[0, 1\)"):
            window_filter(*map(jnp.asarray, (mm, mc, mv, odo, oc)), k=2,
                          settings=FilterSettings(match_correlation=rho))
        with pytest.raises(Exception, match=r"match_correlation must lie in \[0, 1\)"):
            _filter_rho(2)(jnp.asarray(rho), *map(jnp.asarray, (mm, mc, mv, odo, oc)))


@functools.cache
def _filter_scales(k):
    return jax.jit(lambda s, *a: window_filter(
        *a, k=k, settings=FilterSettings(match_covariance_scales=s)))


def test_match_covariance_scales_equal_reference_with_scaled_covariances():
    """Per-lag factors on the match covariances: the same filter as the reference run on the
    scaled covariances (lag by lag), and the run's innovation log-likelihood has the gradient
    in the log-factors that central differences give."""
    k = 3
    drop = {(2, 0), (5, k), (6, 1)}
    poses, mm, mc, mv, odo, oc = _synthetic(T=9, k=k, drop=drop)
    scales = np.array([0.7, 1.9, 1.0, 3.1])
    sol = _filter_scales(k)(jnp.asarray(scales), *map(jnp.asarray, (mm, mc, mv, odo, oc)))
    r_poses, r_covs, _, _, _, _, r_ll = ref.run(mm, mc * scales[None, :, None, None], mv, odo,
                                                oc, k, return_nis=True)  # fmt: skip
    np.testing.assert_allclose(np.asarray(sol.poses), r_poses, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(sol.covariances), r_covs, rtol=1e-5,
                               atol=1e-8 * np.abs(r_covs).max())  # fmt: skip
    np.testing.assert_allclose(np.asarray(sol.innovation_log_likelihood), r_ll, rtol=1e-6,
                               atol=1e-6)  # fmt: skip
    # the estimate moved: unequal factors re-weight the matches
    base = _filter(k)(*map(jnp.asarray, (mm, mc, mv, odo, oc)))
    assert np.abs(np.asarray(sol.poses) - np.asarray(base.poses))[-1, :2].max() > 0.1

    def total(log_scales):
        args = map(jnp.asarray, (mm, mc, mv, odo, oc))
        return _filter_scales(k)(jnp.exp(log_scales), *args).innovation_log_likelihood.sum()

    x = jnp.log(jnp.asarray(scales))
    grad = np.asarray(jax.grad(total)(x))
    eps = 1e-5
    fd = [(total(x.at[i].add(eps)) - total(x.at[i].add(-eps))) / (2 * eps) for i in range(k + 1)]
    np.testing.assert_allclose(grad, np.asarray(fd), rtol=1e-5, atol=1e-7)
    assert np.all(np.abs(grad) > 1e-3)  # every lag is fused and moves the likelihood


@pytest.mark.usefixtures("raising_errors")
def test_bad_match_covariance_scales_are_refused():
    """Zero, negative, NaN factors and the wrong length (one test: the fixture clears the
    compile caches, so one compiled filter serves all cases)."""
    poses, mm, mc, mv, odo, oc = _synthetic(T=5, k=2)
    # the wrong shape is caught by the jaxtyping check (which names the parameter) when the
    # suite's type checking is on, else by the shape check
    match = "match_covariance_scales must (be positive and finite|have shape)|parameter "\
        "'match_covariance_scales'"
    for scales in ([1.0, 1.0, 0.0], [1.0, -2.0, 1.0], [1.0, float("nan"), 1.0], [1.0, 1.0]):
        with pytest.raises(Exception, match=match):
            window_filter(*map(jnp.asarray, (mm, mc, mv, odo, oc)), k=2,
                          settings=FilterSettings(match_covariance_scales=jnp.asarray(scales)))


def _outlier_run(T=80, k=3, fraction=0.08, seed=3):
    """Consistent matches of a simulated drive, a `fraction` of them (never the one that
    initialises a slot) displaced by ~25 σ; returns truth, inputs and the outlier mask."""
    poses, mm, mc, mv, odo, oc = _synthetic(T=T, k=k, seed=seed)
    rng = np.random.default_rng(seed + 1)
    bad = (rng.random((T, k + 1)) < fraction) & mv
    bad[:, k] = False  # the initialising match is the prediction, not an observation
    for t, j in zip(*np.nonzero(bad)):
        mm[t, j] += 25.0 * np.sqrt(np.diag(mc[t, j])) * rng.choice([-1.0, 1.0], size=3)
    return poses, mm, mc, mv, odo, oc, bad


@functools.cache
def _filter_robust(k):
    return jax.jit(lambda nu, c, *a: window_filter(
        *a, k=k, settings=FilterSettings(robust_dof=nu, robust_scale=c)))


def test_robust_update_down_weights_outlying_matches():
    """8 % of the matches 25 σ off: the Gaussian filter follows them, the Student-t update
    with ν and c fitted to the Gaussian run's own innovations (no ground truth) does not; ν = ∞
    is the Gaussian filter exactly."""
    k = 3
    poses, mm, mc, mv, odo, oc, bad = _outlier_run(k=k)
    args = tuple(map(jnp.asarray, (mm, mc, mv, odo, oc)))
    plain = _filter(k)(*args)
    obs = np.asarray(plain.observation_nis)
    fit = fit_innovation_t(obs)
    assert fit.dof < 10 and fit.log_likelihood > fit.gaussian_log_likelihood + 1.0  # heavy
    robust = _filter_robust(k)(jnp.asarray(fit.dof), jnp.asarray(fit.scale), *args)
    err = lambda s: np.sqrt(np.mean(np.sum((np.asarray(s.poses)[:, :2] - poses[:, :2]) ** 2, 1)))
    assert err(robust) < 0.5 * err(plain), (err(robust), err(plain))
    w = np.asarray(robust.observation_weights)[:, :k]
    used = np.asarray(plain.observation_nis)[:, :k] > 0
    outlier = bad[:, :k] & used
    assert np.median(w[outlier]) < 0.1, np.median(w[outlier])
    assert 0.7 < np.median(w[used & ~outlier]) < 2.5, np.median(w[used & ~outlier])
    # ν = ∞: weights of exactly one, the Gaussian filter; the per-observation NIS of the
    # stated covariances is the same with and without reweighting
    gauss = _filter_robust(k)(jnp.asarray(np.inf), jnp.asarray(1.0), *args)
    np.testing.assert_array_equal(np.asarray(gauss.observation_weights)[1:], 1.0)  # row 0: scan 0
    np.testing.assert_allclose(np.asarray(gauss.poses), np.asarray(plain.poses), rtol=0, atol=1e-9)


def test_robust_update_gradients_match_finite_differences():
    """The final pose is differentiable in ν and c (no NaN through the weights)."""
    k = 3
    poses, mm, mc, mv, odo, oc, bad = _outlier_run(T=30, k=k)
    args = tuple(map(jnp.asarray, (mm, mc, mv, odo, oc)))

    def final_x(x):
        return _filter_robust(k)(jnp.exp(x[0]), jnp.exp(x[1]), *args).poses[-1, 0]

    x = jnp.log(jnp.asarray([3.0, 0.8]))
    grad = np.asarray(jax.grad(final_x)(x))
    eps = 1e-5
    fd = [(final_x(x.at[i].add(eps)) - final_x(x.at[i].add(-eps))) / (2 * eps) for i in range(2)]
    assert np.all(np.isfinite(grad)) and np.all(np.abs(grad) > 1e-6)
    np.testing.assert_allclose(grad, np.asarray(fd), rtol=1e-4, atol=1e-8)


@pytest.mark.usefixtures("raising_errors")
def test_bad_robust_parameters_are_refused():
    """ν ≤ 0 or NaN, c ≤ 0 or infinite: a `ValueError` for numbers, the runtime error when
    traced (one test: one compiled filter serves all cases)."""
    poses, mm, mc, mv, odo, oc = _synthetic(T=5, k=2)
    match = r"robust_dof must lie in \(0, inf\] and robust_scale in \(0, inf\)"
    for dof, c in [(0.0, 1.0), (-1.0, 1.0), (float("nan"), 1.0), (3.0, 0.0), (3.0, np.inf)]:
        with pytest.raises(ValueError, match=match):
            window_filter(*map(jnp.asarray, (mm, mc, mv, odo, oc)), k=2,
                          settings=FilterSettings(robust_dof=dof, robust_scale=c))
        with pytest.raises(Exception, match=match):
            _filter_robust(2)(jnp.asarray(dof), jnp.asarray(c),
                              *map(jnp.asarray, (mm, mc, mv, odo, oc)))  # fmt: skip


def test_observation_nis_of_one_observation_is_the_step_nis():
    """k = 1: each update fuses one match, so its per-observation NIS is the step's NIS."""
    poses, mm, mc, mv, odo, oc = _synthetic(T=12, k=1)
    sol = _filter(1)(*map(jnp.asarray, (mm, mc, mv, odo, oc)))
    np.testing.assert_allclose(np.asarray(sol.observation_nis).sum(1),
                               np.asarray(sol.innovation_nis), rtol=1e-10, atol=1e-12)  # fmt: skip
    assert np.all(np.asarray(sol.observation_nis)[2:, 0] > 0)


@pytest.mark.parametrize("dof,scale", [(4.0, 1.5), (1.5, 0.7)])
def test_student_t_fit_recovers_its_parameters(dof, scale):
    """d / (3c) ~ F(3, ν) samples (NumPy's generator, independent of the fit's density)."""
    rng = np.random.default_rng(0)
    d = 3.0 * scale * rng.f(3, dof, size=4000)
    fit = fit_innovation_t(d)
    assert fit.num_observations == 4000
    np.testing.assert_allclose([fit.dof, fit.scale], [dof, scale], rtol=0.15)
    assert fit.log_likelihood > fit.gaussian_log_likelihood


def test_student_t_fit_of_gaussian_innovations_is_gaussian():
    d = np.random.default_rng(1).chisquare(3, size=4000)
    fit = fit_innovation_t(d)
    assert fit.dof > 30 and abs(fit.scale - 1.0) < 0.05, fit
    assert abs(fit.log_likelihood - fit.gaussian_log_likelihood) < 1e-2


def test_student_t_fit_refuses_bad_input():
    with pytest.raises(ValueError, match="at least 30"):
        fit_innovation_t(np.ones(10))
    with pytest.raises(ValueError, match="finite and non-negative"):
        fit_innovation_t(np.r_[np.ones(40), np.inf], used=np.ones(41, bool))
    with pytest.raises(ValueError, match="shape"):
        fit_innovation_t(np.ones(40), used=np.ones(39, bool))


def test_match_covariance_scales_fitted_by_likelihood_recover_the_true_noise():
    """Matches whose true noise is 1, 2.5 and 4 times their stated covariance (by lag): the
    maximum of the innovations' marginal likelihood, found by BFGS with gradients through
    the filter, gives those factors back (no ground truth used by the fit)."""
    T, k = 200, 2
    true = np.array([1.0, 2.5, 4.0])
    mm, mc, mv, odo, oc = _drawn_matches(T, k, seed=5, growth=0.0, true_scales=true)
    fit = fit_match_covariance_scales(*map(jnp.asarray, (mm, mc, mv, odo, oc)), k=k)
    np.testing.assert_allclose(fit.scales, true, rtol=0.2)  # measured 0.92, 2.38, 4.34
    assert fit.log_likelihood > fit.initial_log_likelihood + 100.0  # measured −2492 vs −2891
    with pytest.raises(ValueError, match="no lag has a valid match"):
        fit_match_covariance_scales(*map(jnp.asarray, (mm, mc, mv & False, odo, oc)), k=k)


def test_float32_filter_agrees_with_float64():
    """The filter in float32 (as on an accelerator) against float64 on a 5 m drive: poses
    within 0.01 mm, standard deviations within 1e-5 relative (measured: 2e-3 mm, 1e-7)."""
    poses, mm, mc, mv, odo, oc = _synthetic(T=20, k=3)
    a64 = [jnp.asarray(x) for x in (mm, mc, mv, odo, oc)]
    a32 = [x.astype(jnp.float32) if x.dtype == jnp.float64 else x for x in a64]
    f = jax.jit(lambda *a: window_filter(*a, k=3))
    r64, r32 = f(*a64), f(*a32)
    assert r32.poses.dtype == jnp.float32 and r32.result == jaxego.RESULTS.successful
    np.testing.assert_allclose(np.asarray(r32.poses), np.asarray(r64.poses), rtol=0, atol=1e-2)
    sd = lambda r: np.sqrt(np.diagonal(np.asarray(r.covariances), axis1=1, axis2=2)[1:])  # noqa: E731
    np.testing.assert_allclose(sd(r32), sd(r64), rtol=1e-5)
