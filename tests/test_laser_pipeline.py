"""The laser pipeline: the log's self-calibration, failure handling on simulated logs with the
truth (a corridor, a heading error beyond the lattice), resuming, and the command line."""

import json
import math
import warnings

import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from jaxego import LatticeShape, io, sim
from jaxego.calibration import (
    OdometryNoise,
    OdometrySource,
    calibrate_log,
    fit_odometry_noise,
)
from jaxego.calibration._laser_log import _features, _irls, fit_mount
from jaxego.cli import main
from jaxego.experiments import study_room
from jaxego.filtering import ACTIONS
from jaxego.geometry import se2_between, se2_compose
from jaxego.pipelines import Checkpoint, laser_odometry, scan_poses

#: one compiled pipeline for every simulated run here (180 beams, chunks of 64)
SHAPE = LatticeShape(9, 9, 5, 2, n_sigma=3.0)
CHUNK = 64


def _relative(poses, lag):
    a, b = jnp.asarray(poses[:-lag]), jnp.asarray(poses[lag:])
    return np.asarray(se2_between(a, b))


# ------------------------------------------------------------------------ self-calibration


def test_noise_fit_recovers_simulated_parameters():
    rng = np.random.default_rng(0)
    inc = np.c_[rng.uniform(0, 0.3, 4000), rng.normal(0, 0.005, 4000), rng.normal(0, 0.2, 4000)]
    truth = OdometryNoise(0.05, 0.004, 0.2, 0.02, 0.01)
    sd = np.sqrt(np.diagonal(np.asarray(truth.covariance(jnp.asarray(inc))), axis1=1, axis2=2))
    res = rng.normal(size=inc.shape) * sd
    res[:40] += 0.5  # failed matches are trimmed, not fitted
    f_xy, f_th = _features(inc)
    c_xy, _ = _irls(np.concatenate([f_xy, f_xy]), np.r_[res[:, 0] ** 2, res[:, 1] ** 2],
                    np.array([0.0, 1e-6]))  # fmt: skip
    c_th, _ = _irls(f_th, res[:, 2] ** 2, np.array([0.0, 0.0, 1e-8]))
    np.testing.assert_allclose(np.sqrt(c_xy), [0.05, 0.004], rtol=0.1)
    np.testing.assert_allclose(np.sqrt(c_th)[[0, 2]], [0.2, 0.01], rtol=0.1)
    # the whole fit: matched motions = odometry ⊖ its noise
    matched = np.asarray(se2_compose(jnp.asarray(inc), jnp.asarray(-res)))
    noise = fit_odometry_noise(inc, matched, sigma=0.01)
    assert float(noise.translation_ratio) == pytest.approx(0.05, rel=0.15)
    assert float(noise.rotation_ratio) == pytest.approx(0.2, rel=0.15)


def test_mount_fit_recovers_a_lever_arm():
    """A laser 0.12 m ahead and 0.03 m left of the wheel axis: turning on the spot moves it
    sideways; `fit_mount` finds the arm from odometry increments and the laser's motions,
    despite failed matches."""
    rng = np.random.default_rng(1)
    inc = np.c_[rng.uniform(0, 0.1, 300), np.zeros(300), rng.normal(0, 0.15, 300)]
    mount = jnp.broadcast_to(jnp.asarray([0.12, 0.03, 0.0]), (300, 3))
    inv = jnp.broadcast_to(jnp.asarray([-0.12, -0.03, 0.0]), (300, 3))
    laser = np.array(se2_compose(se2_compose(inv, jnp.asarray(inc)), mount))
    laser[:, :2] += rng.normal(0, 0.002, (300, 2))
    laser[:10, :2] += 0.5  # failed matches
    np.testing.assert_allclose(fit_mount(inc, laser), [0.12, 0.03], atol=0.005)
    # driving straight (turns of 0.1°) does not identify the arm: no mount, not a wild one
    inc[:, 2] = rng.normal(0, 0.002, 300)
    laser = np.array(se2_compose(se2_compose(inv, jnp.asarray(inc)), mount))
    laser[:, :2] += rng.normal(0, 0.002, (300, 2))
    np.testing.assert_array_equal(fit_mount(inc, laser), [0.0, 0.0])


def test_scan_poses_from_odom_with_latency_mount_and_bearing_offsets():
    """The `"odom"` source interpolates the ODOM messages at scan time + latency, composes the
    mount stored on the lines, and turns each scan's frame by its bearing offset."""
    t = np.arange(0.0, 10.0, 0.5)
    odom = np.c_[0.1 * t, np.zeros_like(t), 0.05 * t]
    scans = np.arange(1.0, 9.0, 1.0)
    n = len(scans)
    robot = np.c_[0.1 * scans, np.zeros(n), 0.05 * scans]
    laser = np.asarray(se2_compose(jnp.asarray(robot), jnp.asarray([[0.2, 0.0, 0.0]] * n)))
    log = io.CarmenLog(scans, scans, np.ones((n, 4)), np.ones((n, 4), bool),
                       np.full(n, 0.01), laser, robot, np.arange(n), t, odom, -1.0, 0.5, 5.0,
                       "ROBOTLASER1")  # fmt: skip
    got = scan_poses(log, OdometrySource("odom", 0.25))
    want_robot = np.c_[0.1 * (scans + 0.25), np.zeros(n), 0.05 * (scans + 0.25)]
    want = np.asarray(se2_compose(jnp.asarray(want_robot), jnp.asarray([[0.2, 0.0, 0.01]] * n)))
    np.testing.assert_allclose(got, want, atol=1e-12)
    line = scan_poses(log, OdometrySource("line"), mount=(0.05, 0.0))
    np.testing.assert_allclose(line[:, 2], laser[:, 2] + 0.01)
    with pytest.raises(ValueError, match="kind must be"):
        OdometrySource("gps")


# ---------------------------------------------------------------- the pipeline, simulated


def _straight_corridor():
    """Two featureless walls 2 m apart, 60 m long: every match is blind along them."""
    return sim.polygon_world([np.array([[-1000.0, -30000.0], [-1000.0, 30000.0]]),
                              np.array([[1000.0, -30000.0], [1000.0, 30000.0]])],
                             closed=False)  # fmt: skip


def _run(log, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # short logs: defaulted calibration
        return laser_odometry(log, lattice_shape=SHAPE, chunk_size=CHUNK, **kw)


def test_corridor_heading_and_walls_from_the_scans():
    """In a featureless corridor, with default settings, the matches fix the heading and the
    distance to the walls: across the corridor and in heading the estimate beats the
    odometry by far, and the final pose's heading and lateral position are right. Along the
    corridor the scans know nothing (their Fisher information there is nil: the local map's
    corridor test), so the odometry is used: the estimate is no worse than the odometry
    there (a response sharpened by noise would otherwise put a random or zero motion in). The self-calibration finds
    nothing to change on a log that barely turns: the line poses and no lever arm."""
    steps = 60
    controls = jnp.asarray([(60.0, 0.0)] * steps)
    robot = sim.DifferentialDrive(wheel_slip=0.8, lateral_slip=1.5)
    log, truth = sim.simulate_laser_log(jr.PRNGKey(11), _straight_corridor(),
                                        jnp.asarray([0.0, -2000.0, math.pi / 2]), controls,
                                        robot=robot)  # fmt: skip
    res = _run(log)
    assert res.calibration.source.kind == "line" and res.calibration.mount == (0.0, 0.0)
    rel_est, rel_odo, rel_true = (_relative(p, 10) for p in (res.poses, log.laser_poses, truth))
    across = lambda r: np.abs(r[:, 1] - rel_true[:, 1]).mean()  # noqa: E731
    turn = lambda r: np.abs(r[:, 2] - rel_true[:, 2]).mean()  # noqa: E731
    assert across(rel_est) < 0.2 * across(rel_odo), (across(rel_est), across(rel_odo))
    assert turn(rel_est) < 0.1 * turn(rel_odo), (turn(rel_est), turn(rel_odo))
    final = np.asarray(se2_between(jnp.asarray(truth[-1]), jnp.asarray(res.poses[-1])))
    assert abs(final[2]) < math.radians(0.5) and abs(final[1]) < 0.02, final
    # along the corridor (the robot's x): the odometry's error, not more (10 % and 5 mm of
    # slack for the directions' small tilt from the corridor)
    along = lambda r: np.abs(r[:, 0] - rel_true[:, 0]).mean()  # noqa: E731
    assert along(rel_est) < 1.1 * along(rel_odo) + 0.005, (along(rel_est), along(rel_odo))
    final_odo = np.asarray(se2_between(jnp.asarray(truth[-1]), jnp.asarray(log.laser_poses[-1])))
    assert abs(final[0]) < abs(final_odo[0]) + 0.02, (final, final_odo)
    assert res.health()["actions"]["fused"] >= steps // 2  # the corridor's steps say so


def _room_log(key=3, heading_error=0.0, at=40):
    """The study room's clear loop: straight, a 90° turn, straight; odometry with slip and,
    from scan `at` on, a heading error (the odometry's pose turned on the spot)."""
    controls = [(55.0, 0.0)] * 40 + [(20.0, math.radians(10.0))] * 9 + [(55.0, 0.0)] * 30
    log, truth = sim.simulate_laser_log(
        jr.PRNGKey(key), study_room(), jnp.asarray([-2500.0, -1500.0, 0.0]),
        jnp.asarray(controls), robot=sim.DifferentialDrive(wheel_slip=0.7, lateral_slip=2.0),
    )  # fmt: skip
    if heading_error:
        poses = np.array(log.laser_poses)
        turn = np.zeros_like(poses[at:])
        turn[:, 2] = heading_error
        origin = poses[at].copy()
        local = np.asarray(se2_between(jnp.asarray(origin)[None], jnp.asarray(poses[at:])))
        spun = np.asarray(se2_compose(se2_compose(jnp.asarray(origin)[None], jnp.asarray(turn)),
                                      jnp.asarray(local)))  # fmt: skip
        poses[at:] = spun
        import dataclasses

        log = dataclasses.replace(log, laser_poses=poses, robot_poses=poses.copy())
    return log, truth


def test_a_heading_error_beyond_the_lattice_is_rematched_not_clipped():
    """The odometry turns 15° on the spot at scan 40 — far beyond the planned lattice's
    θ range (±2.5°). The match there is flagged at the lattice's edge and re-matched on wider
    lattices; the estimate follows the truth, the heading error does not enter it."""
    log, truth = _room_log(heading_error=math.radians(15.0), at=40)
    cal = calibrate_log(log, num_pairs=60)
    res = laser_odometry(log, calibration=cal, lattice_shape=SHAPE, chunk_size=CHUNK)
    actions = np.asarray(ACTIONS)[np.asarray(res.solution.actions)]
    assert actions[40] == "rematched", actions[35:45]
    rel_est, rel_true = _relative(res.poses, 10), _relative(truth, 10)
    err = np.abs(np.angle(np.exp(1j * (rel_est[:, 2] - rel_true[:, 2]))))
    assert err.max() < math.radians(2.0), np.degrees(err.max())  # against the error's 15°
    # against the truth over the whole run: the final heading is right to within 2° (the
    # odometry's is 15° off)
    d = np.angle(np.exp(1j * (res.poses[-1, 2] - truth[-1, 2] - (res.poses[0, 2] - truth[0, 2]))))
    assert abs(d) < math.radians(2.0), np.degrees(d)
    health = res.health()
    first = health["first_scans"]["rematched"]  # the first (up to 10) re-matched scans
    assert health["actions"]["rematched"] == int(np.sum(actions[1:] == "rematched")) >= 1
    assert first == sorted(first) and all(actions[i] == "rematched" for i in first)


def test_a_resumed_run_equals_an_uninterrupted_one(tmp_path):
    """Stopped after its first chunk (the checkpoint saved), the same call continues from
    there and gives the uninterrupted run's estimate; a changed input starts afresh."""
    log, _ = _room_log(key=5)
    cal = calibrate_log(log, num_pairs=60)
    kw = dict(calibration=cal, lattice_shape=SHAPE, chunk_size=CHUNK)
    whole = laser_odometry(log, **kw)

    class Stop(Exception):
        pass

    saves = []
    original = Checkpoint.save

    def stop_after_one(self, *args):
        original(self, *args)
        saves.append(args[0])
        raise Stop

    path = tmp_path / "progress"
    Checkpoint.save = stop_after_one
    try:
        with pytest.raises(Stop):
            laser_odometry(log, checkpoint=path, **kw)
    finally:
        Checkpoint.save = original
    assert saves == [CHUNK] and path.is_file()
    again = laser_odometry(log, checkpoint=path, **kw)
    np.testing.assert_allclose(again.poses, whole.poses, atol=1e-9)
    assert not path.is_file()  # removed once finished
    # a checkpoint of other inputs is not read
    Checkpoint(path, "another run").save(CHUNK, None, None)
    assert Checkpoint(path, "this run").load() is None


# -------------------------------------------------------------------------- command line


def test_cli_refuses_bad_input_before_any_work(tmp_path, capsys):
    """One line on stderr naming what is wrong (and the line of a corrupt log), exit 2."""
    good = tmp_path / "log.clf"
    log, _ = _room_log()
    io.write_carmen(good, log.take(slice(0, 20)))
    lines = good.read_text().splitlines(keepends=True)
    k = next(i for i, ln in enumerate(lines) if ln.startswith("FLASER"))
    bad = tmp_path / "bad.clf"
    bad.write_text("".join(lines[:k] + [lines[k][:80] + "\n"] + lines[k + 1 :]))
    (tmp_path / "empty.clf").write_text("")
    cases = [
        ([str(tmp_path / "missing.clf")], "no such file"),
        ([str(tmp_path)], "is a directory"),
        ([str(tmp_path / "empty.clf")], "the file is empty"),
        ([str(bad)], f"bad.clf:{k + 1}: corrupt FLASER line"),
        ([str(good), "--relations", str(tmp_path / "none.rel")], "no such relations file"),
        ([str(good), "--output", str(tmp_path / "no" / "t.txt")], "does not exist"),
        ([str(good), "--scans", "0"], "--scans must be at least 2"),
        ([str(good), "--scans", "-5"], "--scans must be at least 2"),
        ([str(good), "--map-scans", "5", "--method", "proposed"], "--map-scans needs"),
        ([str(good), "--lags", "1,6"], "--lags needs --method proposed"),
        ([str(good), "--method", "proposed", "--k", "2", "--lags", "1,9"], "--lags"),
    ]
    for argv, message in cases:
        code = main(["laser-odometry", *argv, "--out", str(tmp_path / "o"), "--no-progress"])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2, argv
        assert len(err) == 1 and message in err[0] and err[0].startswith("jaxego laser-odometry:")
    # --k 0 is an argparse error (exit 2, its own message)
    with pytest.raises(SystemExit) as e:
        main(["laser-odometry", str(good), "--k", "0"])
    assert e.value.code == 2
    # --on-error skip reads past the corrupt line, reports it and runs
    assert not (tmp_path / "o" / "summary.json").exists()


def test_cli_run_writes_its_files_and_reports_what_each_scan_did(tmp_path, capsys, monkeypatch):
    # the lattice of the other runs here (one compiled pipeline); the CLI plans it otherwise
    import jaxego.pipelines._laser_odometry as pipeline

    monkeypatch.setattr(pipeline, "plan_laser_lattice", lambda *a, **k: SHAPE)
    log, truth = _room_log(key=7)
    src = tmp_path / "room.clf"
    io.write_carmen(src, log)
    lines = src.read_text().splitlines(keepends=True)
    k = [i for i, ln in enumerate(lines) if ln.startswith("FLASER")][10]
    lines[k] = lines[k][:60] + "\n"
    src.write_text("".join(lines))
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text("{}")  # a previous run's file: replaced, never mixed
    (out / "scans.csv").write_text("stale")
    argv = ["laser-odometry", str(src), "--out", str(out), "--on-error", "skip",
            "--chunk", str(CHUNK), "--no-progress"]  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        assert main(argv) == 0
    text = capsys.readouterr().out
    assert f"line {k + 1}: corrupt FLASER line" in text and "scans:" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["reader"][0]["line"] == k + 1 and summary["reader"][0]["action"] == "skipped"
    assert summary["scans"] == log.num_scans - 1
    assert sum(summary["actions"].values()) == log.num_scans - 2
    rows = np.loadtxt(out / "trajectory.txt")
    assert rows.shape == (log.num_scans - 1, 8)
    scans = (out / "scans.csv").read_text().splitlines()
    assert scans[0].startswith("scan,timestamp,action,match_result") and len(scans) == log.num_scans
    assert (out / "trajectory.png").stat().st_size > 10_000
    assert not (out / ".checkpoint").exists()
