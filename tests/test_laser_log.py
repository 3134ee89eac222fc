"""CARMEN reader on Intel excerpts (plain/gz/bz2, corrupt lines), the odometry-noise fit,
sub-bin θ / refinement in the matcher, chunked runs, and the laser-odometry CLI on real data."""

import bz2
import gzip
import itertools
import json
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from jaxego import (
    LaserSensor,
    LatticeShape,
    MatchParameters,
    data,
    io,
    run_egomotion,
    scan_match,
    sim,
    trajectory,
)
from jaxego.cli import main
from jaxego.cli._laser_odometry import robust_setting
from jaxego.experiments import study_room
from jaxego.geometry import se2_between
from jaxego.pipelines import (
    OdometryNoise,
    calibrate_odometry_noise,
    laser_match_lags,
    laser_odometry,
)
from jaxego.pipelines._laser_odometry import _features, _irls

from .helpers import raises_bad_input


@pytest.fixture(scope="module")
def intel_lines():
    with bz2.open(data.intel_log(), "rt") as fh:
        return list(itertools.islice(fh, 3000))


def _write(path, lines):
    opener = {".gz": gzip.open, ".bz2": bz2.open}.get(path.suffix, open)
    with opener(path, "wt") as fh:
        fh.writelines(lines)
    return path


@pytest.mark.parametrize("suffix", [".clf", ".gz", ".bz2"])
def test_reader_on_an_intel_excerpt(tmp_path, intel_lines, suffix):
    lines = intel_lines[:400]
    log = io.read_carmen(_write(tmp_path / f"x{suffix}", lines))
    flaser = [ln.split() for ln in lines if ln.startswith("FLASER")]
    # the reader puts scans in ipc-time order (the log has a few out of order), first of a
    # duplicated timestamp wins
    ts = np.array([float(f[188]) for f in flaser])
    order = np.argsort(ts, kind="stable")
    order = order[np.r_[True, np.diff(ts[order]) > 0]]
    flaser = [flaser[i] for i in order]
    assert log.num_scans == len(flaser) and log.num_beams == 180
    assert log.message == "FLASER" and log.skipped_lines == len(ts) - len(order)
    np.testing.assert_allclose(log.bearing_min, -np.pi / 2)
    np.testing.assert_allclose(log.bearing_step, np.pi / 180)
    raw = np.array([[float(v) for v in f[2:182]] for f in flaser])
    np.testing.assert_array_equal(log.valid, raw < 81.0)  # 81.83 m codes "no return"
    np.testing.assert_allclose(log.ranges[log.valid], raw[raw < 81.0])
    np.testing.assert_allclose(log.timestamps, [float(f[188]) for f in flaser])
    np.testing.assert_allclose(log.laser_poses, [[float(v) for v in f[182:185]] for f in flaser])
    odom = [ln for ln in lines if ln.startswith("ODOM")]
    assert log.odometry_poses.shape == (len(odom), 3)
    inc = log.odometry()
    assert inc.shape == (log.num_scans, 3) and np.all(inc[0] == 0)


def test_with_beam_spacing_rereads_the_bearings(tmp_path, intel_lines):
    log = io.read_carmen(_write(tmp_path / "x.clf", intel_lines[:200]))
    other = log.with_beam_spacing(np.pi / 179)
    prof = other.profiles()
    assert prof.bearing_step == pytest.approx(np.pi / 179) and prof.bearing_min == log.bearing_min
    np.testing.assert_allclose(np.asarray(prof.bearings)[[0, -1]], [-np.pi / 2, np.pi / 2])
    np.testing.assert_array_equal(other.ranges, log.ranges)  # only the geometry changes
    assert log.with_beam_spacing(0.01, bearing_min=-1.0).bearing_min == -1.0
    with pytest.raises(ValueError, match="positive"):
        log.with_beam_spacing(0.0)
    with pytest.raises(ValueError, match="finite"):
        log.with_beam_spacing(0.01, bearing_min=np.nan)


def test_reader_names_or_counts_corrupt_lines(tmp_path, intel_lines):
    lines = list(intel_lines[:200])
    n_scans = sum(ln.startswith("FLASER") for ln in lines)
    i = next(j for j, ln in enumerate(lines) if ln.startswith("FLASER"))
    lines[i] = lines[i][:200] + "\n"  # truncated scan
    with pytest.raises(io.ParseError, match=rf"x.clf:{i + 1}: corrupt FLASER line"):
        io.read_carmen(_write(tmp_path / "x.clf", lines))
    log = io.read_carmen(tmp_path / "x.clf", on_error="skip")
    assert log.skipped_lines == 1 and log.num_scans == n_scans - 1
    bad = list(intel_lines[:200])
    j = next(j for j, ln in enumerate(bad) if ln.startswith("FLASER") and j > i)
    parts = bad[j].split()
    bad[j] = " ".join(["FLASER", "179", *parts[3:]]) + "\n"  # one beam short, consistent line
    with pytest.raises(io.ParseError, match="179 beams where the log's scans have 180"):
        io.read_carmen(_write(tmp_path / "y.clf", bad))
    with pytest.raises(ValueError, match="no FLASER scans"):
        io.read_carmen(_write(tmp_path / "z.clf", ["ODOM 0 0 0 0 0 0 1.0 host 0\n"]))


def test_robotlaser1_lines(tmp_path):
    ranges = [1.0, 2.0, 50.0, 3.0]  # 50 m = the stored maximum range: no return
    line = ("ROBOTLASER1 0 -1.5 3.0 1.0 50.0 0.01 0 4 " + " ".join(map(str, ranges))
            + " 0 0.1 0.2 0.3 0.0 0.0 0.3 0 0 0 0 0 {t} host {t}\n")  # fmt: skip
    log = io.read_carmen(_write(tmp_path / "r.log", [line.format(t=1.0), line.format(t=2.0)]))
    assert log.message == "ROBOTLASER1" and log.num_beams == 4 and log.max_range == 50.0
    np.testing.assert_array_equal(log.valid[0], [True, True, False, True])
    np.testing.assert_allclose((log.bearing_min, log.bearing_step), (-1.5, 1.0))
    np.testing.assert_allclose(log.laser_poses[0], [0.1, 0.2, 0.3])


def test_noise_fit_recovers_simulated_parameters():
    rng = np.random.default_rng(0)
    inc = np.c_[rng.uniform(0, 300, 4000), rng.normal(0, 5, 4000), rng.normal(0, 0.2, 4000)]
    truth = OdometryNoise(0.05, 4.0, 0.2, 2e-5, 0.01)
    sd = np.sqrt(np.diagonal(np.asarray(truth.covariance(jnp.asarray(inc))), axis1=1, axis2=2))
    res = rng.normal(size=inc.shape) * sd
    res[:40] += 500.0  # failed matches are trimmed, not fitted
    f_xy, f_th = _features(inc)
    c_xy, _ = _irls(np.concatenate([f_xy, f_xy]), np.r_[res[:, 0] ** 2, res[:, 1] ** 2],
                    np.array([0.0, 1.0]))  # fmt: skip
    c_th, _ = _irls(f_th, res[:, 2] ** 2, np.array([0.0, 0.0, 1e-8]))
    np.testing.assert_allclose(np.sqrt(c_xy), [0.05, 4.0], rtol=0.1)
    np.testing.assert_allclose(np.sqrt(c_th)[[0, 2]], [0.2, 0.01], rtol=0.1)


def test_refinement_resolves_below_the_lattice_cell(intel_lines, tmp_path):
    """Real consecutive Intel scans: the paper pass snaps to a cell; refinement moves off it
    toward the matcher's own fine solution, and sub-bin phases give θ off the 1° grid."""
    log = io.read_carmen(_write(tmp_path / "x.clf", intel_lines[:600]))
    prof, inc = log.profiles(scale=1000.0), log.odometry(scale=1000.0)
    t = int(np.argmax(np.abs(inc[:, 2]) > 0.05))  # a turning step
    cur = type(prof)(prof.values[t], prof.valid[t], prof.bearing_min, prof.bearing_step)
    prev = type(prof)(prof.values[t - 1], prof.valid[t - 1], prof.bearing_min, prof.bearing_step)

    cov = jnp.diag(jnp.array([30.0**2, 30.0**2, np.radians(3.0) ** 2]))
    base = dict(kappa_rule="likelihood", cell_variance=True, n_sigma=3.0)
    kw = dict(sensor=LaserSensor(10.0), lattice_shape=LatticeShape(7, 7, 11, 2))
    mu = jnp.asarray(inc[t])
    plain = scan_match(cur, prev, mu, cov, params=MatchParameters(**base), **kw)

    # passes after the first are one traced loop: the refined θ is differentiable in κ through
    # it (checked below against central differences); one compiled program gives the refined
    # match, its θ's derivative and, for the differences, its θ
    def refined_theta(kappa):
        params = MatchParameters(**{**base, "kappa": kappa}, refinement_passes=3,
                                 refinement_shape=LatticeShape(3, 3, 1, 3))  # fmt: skip
        res = scan_match(cur, prev, mu, cov, params=params, **kw)
        return res.mean[2], res

    refined = jax.jit(jax.value_and_grad(refined_theta, has_aux=True))
    k0, h = 1.0, 1e-5
    (_, fine), grad = refined(jnp.asarray(k0))  # κ = 1, the default
    assert plain.result._value == 0 and fine.result._value == 0
    assert fine.diff.shape == (3, 3, 3)
    # the refined covariance is far tighter than the first lattice's cell floor
    assert float(fine.covariance[0, 0]) < 0.25 * float(plain.covariance[0, 0])
    # and its estimate is consistent with the coarse one within the coarse uncertainty
    d = np.asarray(fine.mean - plain.mean)
    assert np.all(np.abs(d) <= 3 * np.sqrt(np.diag(np.asarray(plain.covariance))))
    # θ is no longer on the prior's whole-bin grid
    m = (float(fine.mean[2]) - float(mu[2])) / prev.bearing_step
    assert abs(m - round(m)) > 1e-3

    grad = float(grad)
    shifted = [float(refined(jnp.asarray(k0 + dk))[0][0]) for dk in (h, -h)]
    fd = (shifted[0] - shifted[1]) / (2 * h)
    assert np.isfinite(grad) and abs(fd) > 1e-9
    np.testing.assert_allclose(grad, fd, rtol=1e-4)


def test_chunked_run_equals_one_scan(intel_lines, tmp_path):
    log = io.read_carmen(_write(tmp_path / "x.clf", intel_lines[:300]))
    n = 40
    prof = log.profiles(scale=1000.0)
    prof = type(prof)(prof.values[:n], prof.valid[:n], prof.bearing_min, prof.bearing_step)
    inc = jnp.asarray(log.odometry(scale=1000.0)[:n])
    cov = OdometryNoise().covariance(inc)
    kw = dict(sensor=LaserSensor(10.0), k=2, lattice_shape=LatticeShape(3, 3, 9, 2),
              params=MatchParameters(kappa_rule="likelihood", cell_variance=True, n_sigma=3.0))  # fmt: skip
    whole = run_egomotion(prof, inc, cov, **kw)
    chunks = run_egomotion(prof, inc, cov, chunk_size=16, **kw)  # 39 steps: 16 + 16 + 7 (padded)
    np.testing.assert_allclose(chunks.poses, whole.poses, atol=1e-9)
    np.testing.assert_array_equal(chunks.match_results, whole.match_results)


def test_laser_odometry_cli_refinement_option(tmp_path, intel_lines):
    """`--refinement PASSES,PHASES` sets the matcher's refinement (the summary records it) and
    a malformed value is an argparse error. A log too short or too still to calibrate the
    odometry noise runs with the default noise model."""
    src = _write(tmp_path / "x.clf", intel_lines[:400])
    out = tmp_path / "out"
    args = ["laser-odometry", str(src), "--scans", "30", "--out", str(out), "--no-progress"]
    # the excerpt's first 30 scans stand still: no noise calibration, a warning, defaults
    # — and, with --robust auto, too few innovations (28 < 30) to fit the Student-t update:
    # the Gaussian filter (ν = ∞ in the robust update's compiled program)
    with pytest.warns(UserWarning, match="odometry noise not calibrated"), \
            pytest.warns(UserWarning, match="robust update not calibrated"):
        assert main(args + ["--refinement", "1,2", "--robust", "auto"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["refinement"] == [1, 2] and summary["scans"] == 30
    assert summary["robust"] is None
    # a given Student-t model (the same compiled program: ν and c are traced)
    with pytest.warns(UserWarning, match="odometry noise not calibrated"):
        assert main(args + ["--refinement", "1,2", "--robust", "2.5,0.5"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["robust"]["dof"] == 2.5 and summary["robust"]["scale"] == 0.5
    assert robust_setting("off") is None and robust_setting("auto") == "auto"
    for bad in ("sometimes", "12", (2.5,), "2.5,0.5"):  # refused before any matching
        with pytest.raises(ValueError, match="robust must be None, 'auto'"):
            laser_odometry(io.read_carmen(src).take(slice(0, 30)), noise=OdometryNoise(),
                           robust=bad)  # fmt: skip
    for bad in ("2.5", "x,1", "0,1", "2,0", "2,inf"):
        with pytest.raises(SystemExit):
            main(args + ["--robust", bad])
    assert np.loadtxt(out / "trajectory.txt").shape == (30, 8)
    for bad in ("4", "4,x", "-1,5"):
        with pytest.raises(SystemExit):
            main(args + ["--refinement", bad])
    # the pipeline's lag words: "ends" is the newest and the oldest match ("all" for k = 1)
    assert laser_match_lags("ends", 5) == (1, 6) and laser_match_lags("ends", 1) is None
    assert laser_match_lags("all", 5) is None and laser_match_lags((6, 1), 5) == (1, 6)
    assert laser_match_lags("ends", 5, "without_kalman") is None
    with pytest.raises(ValueError, match="'ends', 'all'"):
        laser_match_lags("both", 5)
    # --lags: a word other than ends/all, a non-integer, or lags without k + 1 = 6
    for bad in ("some", "1,x", "1,3"):
        with pytest.raises(SystemExit, match="--lags"):
            main(args + ["--lags", bad])
    # --symmetric and --method local_map --map-scans N reach the pipeline and are recorded;
    # the runs below reuse the compiled program of the runs above (a spy passes the options
    # on as the Student-t run), and the pipeline's own forwarding of them to `run_egomotion`
    # is checked after — a symmetric and a local-map run are each their own program, and
    # both are run end to end in tests/test_egomotion.py
    import jaxego.pipelines

    real = jaxego.pipelines.laser_odometry
    seen = {}

    def spy(log, **kw):
        seen.update(kw)
        kw.update(method="proposed", symmetric=False, map_scans=None, robust=(2.5, 0.5))
        return real(log, **kw)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(jaxego.pipelines, "laser_odometry", spy)
        with pytest.warns(UserWarning, match="odometry noise not calibrated"):
            assert main(args + ["--refinement", "1,2", "--symmetric"]) == 0
        assert seen["symmetric"] is True and seen["method"] == "proposed"
        assert json.loads((out / "summary.json").read_text())["symmetric"] is True
        seen.clear()
        with pytest.warns(UserWarning, match="odometry noise not calibrated"):
            assert main(args + ["--refinement", "1,2", "--method", "local_map",
                                "--map-scans", "4"]) == 0  # fmt: skip
        assert seen["method"] == "local_map" and seen["map_scans"] == 4
        assert seen["symmetric"] is False
    summary = json.loads((out / "summary.json").read_text())
    assert summary["method"] == "local_map" and summary["map_scans"] == 4
    assert np.all(np.isfinite(np.loadtxt(out / "trajectory.txt")))

    class Forwarded(Exception):
        pass

    def stop_at_the_run(*a, **kw):
        seen.update(kw)
        raise Forwarded

    log30 = io.read_carmen(src).take(slice(0, 30))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(jaxego.pipelines._laser_odometry, "run_egomotion", stop_at_the_run)
        seen.clear()
        with pytest.raises(Forwarded):
            laser_odometry(log30, noise=OdometryNoise(), symmetric=True)
        assert seen["symmetric_matches"] is True and seen["method"] == "proposed"
        seen.clear()
        with pytest.raises(Forwarded):
            laser_odometry(log30, noise=OdometryNoise(), method="local_map", map_scans=4)
        assert seen["method"] == "local_map" and seen["map_scans"] == 4
        assert seen["symmetric_matches"] is False
    with pytest.raises(SystemExit, match="--symmetric"):
        main(args + ["--symmetric", "--method", "without_kalman"])
    with pytest.raises(ValueError, match="symmetric matches are only supported"):
        laser_odometry(log30, noise=OdometryNoise(), method="without_kalman", symmetric=True)
    for bad in (["--map-scans", "4"], ["--method", "local_map", "--map-scans", "0"]):
        with pytest.raises(SystemExit, match="--map-scans"):
            main(args + bad)
    with pytest.raises(ValueError, match="map_scans is only supported"):
        laser_odometry(log30, noise=OdometryNoise(), map_scans=4)


def test_noise_calibration_falls_back_when_the_matches_fail(tmp_path, intel_lines):
    """A log that moves but whose scans have no returns: every calibration match fails
    (too few bearings), so the fit has nothing to fit — the default noise and a warning that
    says why, not a crash."""
    log = io.read_carmen(_write(tmp_path / "x.clf", intel_lines))
    inc = log.odometry(scale=1000.0)
    moving = int(np.sum(np.hypot(inc[1:, 0], inc[1:, 1]) > 1.0))
    assert moving >= 30  # the excerpt drives: the first fallback (too still) does not apply
    blind = eqx.tree_at(lambda g: (g.ranges, g.valid), log,
                        (np.full_like(log.ranges, np.nan), np.zeros_like(log.valid)))  # fmt: skip
    with pytest.warns(UserWarning, match=r"only 0 of 40 calibration matches succeeded"):
        noise = calibrate_odometry_noise(blind, num_pairs=40)
    want = OdometryNoise()
    for name in ("translation_ratio", "translation_floor", "rotation_ratio", "rotation_floor"):
        assert float(getattr(noise, name)) == float(getattr(want, name))
    for bad in (dict(min_pairs=0), dict(num_pairs=10, min_pairs=30)):
        with pytest.raises(ValueError, match="pairs"):
            calibrate_odometry_noise(blind, **bad)


@pytest.mark.slow
def test_laser_odometry_cli_beats_odometry_on_intel_relations(tmp_path, intel_lines):
    """The CLI end to end on the first ~6 minutes of the Intel log (TUM out, one line per
    scan); the ~200 relations inside the excerpt: the estimate's rotational error is a fraction
    of odometry's, and on the relations longer than 5 s — where odometry drift shows — so is
    its translational error. Over all of them it stays within 10 % of odometry (measured in
    session 14 with the default k = 5, lags (1, 6): 14.5 vs 15.3 mm; session 12, k = 1: 14.8;
    16.1 with session 11's single refinement pass): on the short relations it is worse
    (session 14: 14.2 vs 12.8 mm; session 12: 14.4; see the README)."""
    lines = [ln for ln in _lines_until(data.intel_log(), 1700)]
    src = _write(tmp_path / "intel_head.clf", lines)
    out = tmp_path / "out"
    # chunks of 400 scans: the compiled chunk of notebook 04 (its 800 scans plan the same
    # lattice), so that the notebook reads it from the suite's persistent cache
    summary_args = ["laser-odometry", str(src), "--output", str(tmp_path / "traj.txt"),
                    "--relations", str(data.intel_relations()), "--out", str(out),
                    "--chunk", "400", "--no-progress"]  # fmt: skip
    assert main(summary_args) == 0
    log = io.read_carmen(src)
    # the default window (k = 5, lags 1 and 6) and its filter's innovation summary: one
    # update a scan from the third on (the newest match against the prediction)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["k"] == 5 and summary["match_lags"] == [1, 6]
    assert summary["robust"] is None  # the paper's Gaussian filter by default
    nis = summary["innovation_consistency"]
    assert nis["num_updates"] == log.num_scans - 2
    assert 0.05 < nis["median_probability"] < 0.95 and np.isfinite(nis["ratio"])
    assert 0.0 <= nis["fraction_beyond_99"] < 0.5
    rows = np.loadtxt(tmp_path / "traj.txt")
    assert rows.shape == (log.num_scans, 8)
    np.testing.assert_allclose(rows[:, 0], log.timestamps, atol=1e-6, rtol=0)
    assert (out / "trajectory.png").stat().st_size > 10_000
    est = io.read_tum(tmp_path / "traj.txt")
    rel = io.read_relations(data.intel_relations())
    ts = log.timestamps
    rel = rel.take(np.nonzero((rel.t1 >= ts[0]) & (rel.t2 <= ts[-1]) & (rel.t1 <= ts[-1])
                              & (rel.t2 >= ts[0]))[0])  # fmt: skip
    assert len(rel) >= 20
    e_est = trajectory.relation_errors(est, rel)
    e_odo = trajectory.relation_errors(trajectory.Trajectory.from_se2(log.laser_poses, ts), rel)
    assert float(e_est.rotation.mean) < 0.5 * float(e_odo.rotation.mean)
    # over all ~200 (mostly short) relations: not a win, a bound on a known deficit — on the
    # relations of ≤ 5 s the estimate is worse than odometry (session 14: 14.2 vs 12.8 mm)
    assert float(e_est.translation.mean) < 1.1 * float(e_odo.translation.mean)
    longer = np.asarray(e_est.matched & ~e_est.local)
    assert longer.sum() >= 5
    t_est, t_odo = np.asarray(e_est.translation_errors), np.asarray(e_odo.translation_errors)
    assert t_est[longer].mean() < 0.5 * t_odo[longer].mean()  # session 12: 26 vs 96 mm


def _lines_until(path, num_scans):
    with bz2.open(path, "rt") as fh:
        n = 0
        for ln in fh:
            n += ln.startswith("FLASER")
            if n > num_scans:
                return
            yield ln


@pytest.mark.parametrize(
    "message,num_beams", [("FLASER", 180), ("FLASER", 361), ("ROBOTLASER1", 361)]
)
def test_write_carmen_round_trips(tmp_path, message, num_beams):
    """`write_carmen` writes what `read_carmen` reads back: the simulator's log (missing
    readings, odometry, timestamps, the old FLASER beam convention or ROBOTLASER1's stored
    angles and maximum range), plain and compressed."""
    controls = jnp.asarray([(55.0, 0.0)] * 6 + [(20.0, 0.17)] * 3)
    start = jnp.asarray([-2500.0, -1500.0, 0.0])
    log, truth = sim.simulate_laser_log(jr.PRNGKey(0), study_room(), start, controls,
                                        num_beams=num_beams, message=message)  # fmt: skip
    assert truth.shape == (10, 3) and log.num_scans == 10 and log.num_beams == num_beams
    assert 0 < (~log.valid).sum() < log.valid.size  # dropouts and no-return bearings
    for name in ("x.clf", "x.clf.gz"):
        io.write_carmen(tmp_path / name, log)
        back = io.read_carmen(tmp_path / name)
        assert back.message == message and back.skipped_lines == 0
        np.testing.assert_array_equal(back.valid, log.valid)
        ok = back.valid
        np.testing.assert_allclose(back.ranges[ok], log.ranges[ok], atol=5e-5, rtol=0)
        for field in ("timestamps", "logger_timestamps", "laser_poses", "robot_poses",
                      "odometry_timestamps", "odometry_poses"):
            np.testing.assert_allclose(getattr(back, field), getattr(log, field),
                                       atol=5e-7, rtol=0)  # fmt: skip
        assert back.bearing_min == pytest.approx(log.bearing_min, abs=1e-11)
        assert back.bearing_step == pytest.approx(log.bearing_step, abs=1e-11)
    # FLASER stores no angles: a log with other bearings must be written as ROBOTLASER1
    if message == "FLASER":
        with pytest.raises(ValueError, match="write it as ROBOTLASER1"):
            io.write_carmen(tmp_path / "y.clf", log.with_beam_spacing(np.pi / 179))
    with pytest.raises(ValueError, match="non-finite readings marked valid"):
        io.write_carmen(tmp_path / "z.clf", eqx.tree_at(lambda g: g.ranges, log,
                                                        np.full_like(log.ranges, np.nan)))  # fmt: skip
    with pytest.raises(ValueError, match="message must be"):
        sim.simulate_laser_log(jr.PRNGKey(0), study_room(), jnp.zeros(3), jnp.ones((2, 2)),
                               message="LASER")  # fmt: skip
    with raises_bad_input(r"start_pose must have shape \(3,\)"):
        sim.simulate_laser_log(jr.PRNGKey(0), study_room(), jnp.zeros(2), jnp.ones((2, 2)))
    with raises_bad_input("controls must be floating point"):
        sim.simulate_laser_log(jr.PRNGKey(0), study_room(), jnp.zeros(3), jnp.ones((2, 2), int))
    for name in ("dropout", "outlier_fraction"):
        with pytest.raises(ValueError, match=f"{name} must be a probability"):
            sim.simulate_laser_log(jr.PRNGKey(0), study_room(), jnp.zeros(3), jnp.ones((2, 2)),
                                   **{name: 1.5})  # fmt: skip


def test_laser_odometry_cli_on_a_half_degree_log(tmp_path):
    """A 361-beam, 0.5° `FLASER` log (the classic logs other than Intel, e.g. Freiburg 079)
    through `jaxego laser-odometry LOG --output` without flags: it finishes, writes one TUM
    line per scan, calibrates the odometry noise from the log, and its one-second relative
    poses beat odometry against the simulated truth (measured: 2.4 vs 40.2 mm, 0.08° vs
    1.81°). The robot drives the study room's clear loop path: a 5 m side, a 90° turn."""
    controls = [(55.0, 0.0)] * 91 + [(20.0, np.radians(10.0))] * 9 + [(55.0, 0.0)] * 10
    log, truth = sim.simulate_laser_log(
        jr.PRNGKey(3), study_room(), jnp.asarray([-2500.0, -1500.0, 0.0]),
        jnp.asarray(controls), num_beams=361,
        robot=sim.DifferentialDrive(wheel_slip=0.7, lateral_slip=2.0),
    )  # fmt: skip
    src = tmp_path / "half_degree.clf.gz"
    io.write_carmen(src, log)
    out = tmp_path / "out"
    args = ["laser-odometry", str(src), "--output", str(tmp_path / "traj.txt"), "--out", str(out)]
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # the noise calibration runs (109 pairs)
        assert main(args + ["--no-progress"]) == 0
    rows = np.loadtxt(tmp_path / "traj.txt")
    assert rows.shape == (log.num_scans, 8)
    np.testing.assert_allclose(rows[:, 0], log.timestamps, atol=1e-6, rtol=0)
    est = np.asarray(io.read_tum(tmp_path / "traj.txt").se2())

    def one_second_errors(poses):
        poses, ref = jnp.asarray(poses), jnp.asarray(truth)
        a, b = se2_between(poses[:-10], poses[10:]), se2_between(ref[:-10], ref[10:])
        turn = np.angle(np.exp(1j * np.asarray(a[:, 2] - b[:, 2])))
        return float(np.mean(np.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1]))), np.abs(turn).mean()

    (t_est, r_est), (t_odo, r_odo) = one_second_errors(est), one_second_errors(log.laser_poses)
    assert t_est < 0.2 * t_odo and r_est < 0.2 * r_odo, (t_est, t_odo, r_est, r_odo)
