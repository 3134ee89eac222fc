"""Property-based checks of the public entry points on generated bad input (hypothesis).

Each kernel is compiled once for fixed shapes (the values are traced), so the examples are
cheap. The property everywhere: a clear error, or a flagged result with finite values —
never a non-finite estimate marked successful, never a crash. The readers are fuzzed with
truncated, garbled and reordered files: a `ValueError` (naming the line) or a log whose
scans are finite and in time order.
"""

import bz2

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import jaxego
from jaxego import io, result_index
from jaxego.io import ParseError

SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow,
                HealthCheck.function_scoped_fixture], derandomize=True)  # fmt: skip
SUCCESS = result_index(jaxego.RESULTS.successful)

#: special values a corrupt input holds
SPECIAL = st.sampled_from([np.nan, np.inf, -np.inf, -1.0, 0.0, 1e30, -1e-30])


def _corrupt(data, array, max_hits=3):
    """`array` with up to `max_hits` entries replaced by special values."""
    a = np.array(array, dtype=np.float64)
    hits = data.draw(st.integers(0, max_hits))
    for _ in range(hits):
        i = data.draw(st.integers(0, a.size - 1))
        a.flat[i] = data.draw(SPECIAL)
    return a


def _finite(tree):
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(tree)
               if eqx.is_inexact_array(x))  # fmt: skip


# ------------------------------------------------------------------------------ registration

N = 8
RNG = np.random.default_rng(0)
SRC = RNG.normal(size=(N, 3)) * 1000.0
DST = SRC + np.array([10.0, -5.0, 2.0])
COV = np.broadcast_to(np.eye(3) * 4.0, (N, 3, 3))


@jax.jit
def _register_all(src, dst, src_cov, dst_cov, mask):
    kw = dict(mask=mask, throw=False)
    return (jaxego.register(src, dst, **kw),
            jaxego.register(src, dst, src_cov, dst_cov, objective="ml", solver="joint", **kw),
            jaxego.register(src, dst, src_cov, dst_cov, objective="mahalanobis", solver="paper",
                            **kw))  # fmt: skip


@settings(max_examples=250, **SETTINGS)
@given(data=st.data())
def test_register_flags_bad_points_and_covariances(data):
    src, dst = _corrupt(data, SRC), _corrupt(data, DST)
    src_cov, dst_cov = _corrupt(data, COV), _corrupt(data, COV)
    mask = np.array(data.draw(st.lists(st.booleans(), min_size=N, max_size=N)))
    for sol in _register_all(src, dst, src_cov, dst_cov, mask):
        assert _finite(sol)
        if int(result_index(sol.result)) == SUCCESS:
            used = mask[:, None]
            assert np.all(np.isfinite(np.where(used, src, 0))) and mask.sum() >= 3


# ------------------------------------------------------------------------------ scan matching

M = 36
STEP = 2 * np.pi / M
ANGLES = np.arange(M) * STEP
RANGES = 2000.0 + 500.0 * np.cos(3 * ANGLES)
SHAPE = jaxego.LatticeShape(3, 3, 3)
SENSOR = jaxego.LaserSensor(10.0)
PRIOR = np.diag([30.0, 30.0, 0.03]) ** 2


@jax.jit
def _match(cur, prev, valid, mean, cov, sigma):
    a = jaxego.RangeProfile(cur, valid, 0.0, STEP)
    b = jaxego.RangeProfile(prev, valid, 0.0, STEP)
    return jaxego.scan_match(a, b, mean, cov, sensor=jaxego.LaserSensor(sigma),
                             lattice_shape=SHAPE, params=jaxego.MatchParameters.paper(),
                             throw=False)  # fmt: skip


@settings(max_examples=250, **SETTINGS)
@given(data=st.data())
def test_scan_match_flags_bad_profiles_priors_and_sensors(data):
    cur, prev = _corrupt(data, RANGES), _corrupt(data, np.roll(RANGES, 1))
    valid = np.array(data.draw(st.lists(st.booleans(), min_size=M, max_size=M)))
    mean = _corrupt(data, [5.0, -3.0, 0.01], 1)
    cov = _corrupt(data, PRIOR, 2)
    sigma = data.draw(st.sampled_from([10.0, 0.0, -1.0, np.nan, np.inf]))
    res = _match(cur, prev, valid, mean, cov, sigma)
    assert _finite(res)
    if int(result_index(res.result)) == SUCCESS:
        assert np.isfinite(sigma) and sigma > 0
        assert np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))


# --------------------------------------------------------------------------------- filtering

T = 6


@jax.jit
def _filter(means, covs, valid, odo, odo_cov):
    return jaxego.window_filter(means, covs, valid, odo, odo_cov, k=2, throw=False)


@settings(max_examples=150, **SETTINGS)
@given(data=st.data())
def test_window_filter_flags_bad_matches_and_odometry(data):
    base = np.tile([100.0, 0.0, 0.01], (T, 1))
    means = np.stack([base, base * 2, base * 3], 1)
    covs = np.broadcast_to(np.diag([25.0, 25.0, 1e-4]), (T, 3, 3, 3))
    valid = np.array(data.draw(st.lists(st.booleans(), min_size=3 * T, max_size=3 * T))).reshape(T, 3)
    odo = _corrupt(data, base, 2)
    odo_cov = np.broadcast_to(np.diag([100.0, 100.0, 4e-4]), (T, 3, 3))
    means = _corrupt(data, means)
    sol = _filter(means, covs, valid, odo, odo_cov)
    assert _finite(sol.poses) and _finite(sol.covariances)
    if int(result_index(sol.result)) == SUCCESS:
        assert np.all(np.isfinite(odo[1:])) and np.all(np.isfinite(means[valid]))


# ------------------------------------------------------------------------ stereo, bounds, IO

CAM = jaxego.sensors.bumblebee()


@settings(max_examples=150, **SETTINGS)
@given(data=st.data())
def test_triangulate_is_finite_or_refused(data):
    px = _corrupt(data, np.array([[160.0, 120.0, 150.0], [100.0, 80.0, 96.0]]))
    pts, cov = CAM.triangulate(jnp.asarray(px), 0.5)
    assert _finite(pts) and _finite(cov)
    ok = np.asarray(CAM.valid_disparity(jnp.asarray(px)))
    assert np.all(np.asarray(pts)[~ok] == 0.0)


@pytest.mark.usefixtures("raising_errors")
@settings(max_examples=100, **SETTINGS)
@given(data=st.data())
def test_registration_crlb_is_a_bound_or_an_error(data):
    src, cov = _corrupt(data, SRC), _corrupt(data, COV)
    try:
        bound = np.asarray(jaxego.registration_crlb(src, cov, COV, jnp.eye(3)))
    except eqx.EquinoxRuntimeError as e:
        assert "registration_crlb:" in str(e)
        return
    assert np.all(np.isfinite(bound))
    # positive definite, tested scale-free: a corrupted point set can spread the bound's
    # entries over many orders of magnitude, beyond what eigvalsh resolves in float64
    d = np.sqrt(np.diag(bound))
    assert np.all(d > 0) and np.all(np.linalg.eigvalsh(bound / np.outer(d, d)) > 0)


def _carmen_lines():
    with bz2.open(jaxego.data.intel_log(), "rt") as fh:
        out = []
        for ln in fh:
            out.append(ln)
            if len(out) >= 60:
                return out


LINES = _carmen_lines()


@settings(max_examples=100, **SETTINGS)
@given(data=st.data())
def test_carmen_reader_on_corrupt_files(data, tmp_path):
    lines = list(LINES)
    for _ in range(data.draw(st.integers(0, 4))):
        i = data.draw(st.integers(0, len(lines) - 1))
        kind = data.draw(st.sampled_from(["truncate", "garbage", "swap", "duplicate", "drop"]))
        if kind == "truncate":
            lines[i] = lines[i][: data.draw(st.integers(0, len(lines[i])))] + "\n"
        elif kind == "garbage":
            lines[i] = data.draw(st.text(min_size=1, max_size=40)).replace("\n", " ") + "\n"
        elif kind == "swap" and i + 1 < len(lines):
            lines[i], lines[i + 1] = lines[i + 1], lines[i]
        elif kind == "duplicate":
            lines.insert(i, lines[i])
        else:
            del lines[i]
    path = tmp_path / "fuzz.clf"
    path.write_text("".join(lines), encoding="utf-8")
    on_error = data.draw(st.sampled_from(["raise", "skip"]))
    try:
        log = io.read_carmen(path, on_error=on_error)
    except (ValueError, ParseError) as e:
        assert "fuzz.clf" in str(e) or "line" in str(e), str(e)
        return
    assert np.all(np.diff(log.timestamps) > 0)
    assert np.all(np.isfinite(log.ranges[log.valid]))
    assert log.num_scans >= 1


TUM = "".join(f"{t:.3f} {t:.1f} 0 0 0 0 0 1\n" for t in np.arange(10.0))


@settings(max_examples=100, **SETTINGS)
@given(data=st.data())
def test_tum_reader_on_corrupt_files(data, tmp_path):
    lines = TUM.splitlines(keepends=True)
    i = data.draw(st.integers(0, len(lines) - 1))
    kind = data.draw(st.sampled_from(["truncate", "garbage", "nan", "swap", "duplicate"]))
    if kind == "truncate":
        lines[i] = lines[i][: data.draw(st.integers(0, len(lines[i]) - 1))] + "\n"
    elif kind == "garbage":
        lines[i] = data.draw(st.text(min_size=1, max_size=30)).replace("\n", " ") + "\n"
    elif kind == "nan":
        lines[i] = lines[i].replace(" 0 0 0 ", " nan 0 0 ", 1)
    elif kind == "swap" and i + 1 < len(lines):
        lines[i], lines[i + 1] = lines[i + 1], lines[i]
    else:
        lines.insert(i, lines[i])
    path = tmp_path / "fuzz.tum"
    path.write_text("".join(lines), encoding="utf-8")
    try:
        traj = io.read_tum(path)
    except (ValueError, ParseError) as e:
        assert str(e)
        return
    assert np.all(np.isfinite(np.asarray(traj.positions)))


@jax.jit
def _match_default(cur, prev, valid, mean, cov, sigma):
    a = jaxego.RangeProfile(cur, valid, 0.0, STEP)
    b = jaxego.RangeProfile(prev, valid, 0.0, STEP)
    return jaxego.scan_match(a, b, mean, cov, sensor=jaxego.LaserSensor(sigma),
                             lattice_shape=SHAPE, throw=False)  # fmt: skip


def test_scan_match_is_unit_free():
    """The default matcher on the same scans in millimetres and in metres: the same match,
    scaled (the lattice, the gap rule and the likelihood carry no length unit)."""
    rng = np.random.default_rng(3)
    cur = RANGES + rng.normal(0, 10.0, M)
    prev = np.roll(RANGES, 1) + rng.normal(0, 10.0, M)
    valid = np.ones(M, bool)
    mean = np.array([20.0, -10.0, STEP])
    mm = _match_default(cur, prev, valid, mean, PRIOR, 10.0)
    s = np.array([1e-3, 1e-3, 1.0])
    m = _match_default(cur * 1e-3, prev * 1e-3, valid, mean * s, PRIOR * s[:, None] * s[None, :],
                       10.0e-3)  # fmt: skip
    assert int(result_index(mm.result)) == int(result_index(m.result)) == SUCCESS
    np.testing.assert_allclose(np.asarray(m.mean), np.asarray(mm.mean) * s, rtol=1e-7,
                               atol=1e-10)  # fmt: skip
    np.testing.assert_allclose(np.asarray(m.covariance),
                               np.asarray(mm.covariance) * s[:, None] * s[None, :], rtol=1e-6,
                               atol=1e-14)  # fmt: skip
