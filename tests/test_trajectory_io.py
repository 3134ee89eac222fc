"""Trajectory files and metrics: evo's stored results, hand-computed relations, round trips."""

import io as pyio
import json
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxego import io, trajectory as tr
from jaxego.geometry import from_euler

from .helpers import finite_difference_grad

EVO = Path(__file__).resolve().parents[2] / "shared" / "data" / "evo_trajectories"
needs_evo = pytest.mark.skipif(not EVO.is_dir(), reason=f"evo test data not found at {EVO}")


def _evo_stats(name):
    with zipfile.ZipFile(EVO / "res_files" / name) as z:
        return json.loads(z.read("stats.json")), np.load(pyio.BytesIO(z.read("error_array.npz")))


@pytest.fixture(scope="module")
def kitti():
    gt = io.read_kitti(EVO / "KITTI_00_gt.txt", timestamps=EVO / "KITTI_00_gt_times.txt")
    return gt, {n: io.read_kitti(EVO / f"KITTI_00_{n}.txt", timestamps=EVO / "KITTI_00_gt_times.txt")
                for n in ("ORB", "SPTAM")}  # fmt: skip


@needs_evo
@pytest.mark.parametrize("name", ["ORB", "SPTAM"])
def test_ate_reproduces_evo(kitti, name):
    gt, est = kitti
    stats, errors = _evo_stats(f"{name.lower()}_ape.zip")
    res = tr.ate(est[name], gt, alignment="se3")
    got = res.statistics.as_dict()
    for key in ("rmse", "mean", "median", "std", "min", "max"):
        assert abs(got[key] - stats[key]) < 1e-6, key
    arr = errors[errors.files[0]] if hasattr(errors, "files") else errors
    np.testing.assert_allclose(np.asarray(res.errors), arr, atol=1e-6)


@needs_evo
@pytest.mark.parametrize("name", ["ORB", "SPTAM"])
def test_rpe_reproduces_evo(kitti, name):
    gt, est = kitti
    stats, _ = _evo_stats(f"{name.lower()}_rpe.zip")
    res = tr.rpe(est[name], gt, delta=10.0, unit="meters")
    got = res.translation.as_dict()
    for key in ("rmse", "mean", "median", "std", "min", "max"):
        assert abs(got[key] - stats[key]) < 1e-6, key


@needs_evo
def test_tum_read_is_xyzw_on_disk_and_roundtrips(tmp_path):
    traj = io.read_tum(EVO / "freiburg1_xyz-groundtruth.txt")
    lines = (EVO / "freiburg1_xyz-groundtruth.txt").read_text().splitlines()
    first = np.array([float(v) for v in next(x for x in lines if x and x[0] != "#").split()])
    np.testing.assert_allclose(traj.timestamps[0], first[0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(traj.positions[0], first[1:4])
    q = first[[7, 4, 5, 6]] / np.linalg.norm(first[4:8])
    q = q if q[0] >= 0 else -q
    np.testing.assert_allclose(traj.quaternions[0], q, atol=1e-12)
    io.write_tum(tmp_path / "t.txt", traj)
    back = io.read_tum(tmp_path / "t.txt")
    np.testing.assert_allclose(back.timestamps, traj.timestamps, atol=1e-6, rtol=0)
    np.testing.assert_allclose(back.matrices(), traj.matrices(), atol=1e-8)


def test_tum_writer_columns_and_kitti_roundtrip(tmp_path):
    yaw = np.pi / 2
    traj = tr.Trajectory.from_se2(jnp.array([[1.0, 2.0, yaw], [0.5, -1.0, -0.3]]), np.array([10.0, 11.5]))
    io.write_tum(tmp_path / "a.txt", traj)
    row = np.loadtxt(tmp_path / "a.txt")[0]
    np.testing.assert_allclose(row, [10.0, 1.0, 2.0, 0.0, 0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])
    io.write_kitti(tmp_path / "a.kitti", traj)
    back = io.read_kitti(tmp_path / "a.kitti", timestamps=traj.timestamps)
    np.testing.assert_allclose(back.matrices(), traj.matrices(), atol=1e-8)
    np.testing.assert_allclose(back.se2(), traj.se2(), atol=1e-8)


def test_readers_name_the_bad_line(tmp_path):
    p = tmp_path / "bad.txt"
    p.write_text("# header\n1 0 0 0 0 0 0 1\n2 0 0 0 0 0 zero 1\n")
    with pytest.raises(io.ParseError, match=r"bad.txt:3"):
        io.read_tum(p)
    (tmp_path / "bad.kitti").write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(io.ParseError, match="expected 12 numbers"):
        io.read_kitti(tmp_path / "bad.kitti")
    (tmp_path / "r.rel").write_text("1 2 0.1 0 0 0 0 0.1\n1 2 0.1 0 0\n")
    with pytest.raises(io.ParseError, match=r"r.rel:2: expected 8 numbers"):
        io.read_relations(tmp_path / "r.rel")


def test_umeyama_recovers_a_known_similarity(getkey):
    src = jax.random.normal(getkey(), (50, 3))
    rot = from_euler(0.3, -0.2, 1.1)
    t, s = jnp.array([1.0, -2.0, 0.5]), 2.5
    dst = s * src @ rot.T + t
    r_hat, t_hat, s_hat = tr.umeyama_alignment(src, dst, with_scale=True)
    np.testing.assert_allclose(r_hat, rot, atol=1e-10)
    np.testing.assert_allclose(t_hat, t, atol=1e-10)
    np.testing.assert_allclose(s_hat, s, rtol=1e-10)
    r_hat, _, s1 = tr.umeyama_alignment(src, src @ rot.T + t)
    np.testing.assert_allclose(r_hat, rot, atol=1e-10)
    assert float(s1) == 1.0


def test_ate_gradient_matches_finite_differences(getkey):
    ref = jax.random.normal(getkey(), (12, 3))
    est = ref + 0.05 * jax.random.normal(getkey(), (12, 3))

    def loss(p):
        e, *_ = tr.absolute_errors(p, ref, alignment="se3")
        return tr.error_statistics(e).rmse

    g = jax.grad(loss)(est)
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g, finite_difference_grad(loss, est), atol=1e-6)


def test_relation_errors_hand_computed():
    # poses (x, y, θ) at t = 0, 1, 2; relations measured with a known error
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, np.pi / 2], [1.0, 1.0, np.pi / 2]])
    traj = tr.Trajectory.from_se2(poses, np.array([0.0, 1.0, 2.0]))
    # true relation 0→1 is (1, 0, π/2); the "ground truth" says (1.1, 0, π/2 + 0.02)
    # relation 1→2 in frame 1: (1, 0, 0); ground truth (1, 0.2, 0)
    rel = io.Relations(np.array([0.0, 1.0, 0.0]), np.array([1.0, 2.0, 7.0]),
                       np.array([[1.1, 0, 0], [1.0, 0.2, 0], [0, 0, 0]]),
                       np.array([[0, 0, np.pi / 2 + 0.02], [0, 0, 0], [0, 0, 0]]))  # fmt: skip
    e = tr.relation_errors(traj, rel)
    np.testing.assert_allclose(e.translation_errors[:2], [0.1, 0.2], atol=1e-12)
    np.testing.assert_allclose(e.rotation_errors[:2], [0.02, 0.0], atol=1e-12)
    assert list(np.asarray(e.matched)) == [True, True, False]  # t = 7 is not in the trajectory
    assert int(e.translation.count) == 2
    np.testing.assert_allclose(e.translation.mean, 0.15, atol=1e-12)
    np.testing.assert_allclose(e.translation.std, 0.05, atol=1e-12)
    np.testing.assert_allclose(e.translation.max, 0.2, atol=1e-12)


def test_rpe_frames_and_association():
    ts = np.arange(6.0)
    ref = tr.Trajectory.from_se2(np.c_[ts, np.zeros(6), np.zeros(6)], ts)
    est = tr.Trajectory.from_se2(np.c_[1.1 * ts, np.zeros(6), np.zeros(6)], ts + 0.004)
    r = tr.rpe(est, ref, delta=1, unit="frames", all_pairs=True)
    np.testing.assert_allclose(r.translation_errors, 0.1, atol=1e-12)
    assert r.pairs.shape == (5, 2)
    i, j = tr.associate(est, ref.take(np.arange(0, 6, 2)), max_difference=0.01)
    assert list(i) == [0, 2, 4] and list(j) == [0, 1, 2]
    with pytest.raises(ValueError, match="no timestamps"):
        tr.associate(est, tr.Trajectory.from_se2(np.zeros((2, 3)), np.array([100.0, 101.0])))


@needs_evo
def test_euroc_groundtruth_reader():
    traj = io.read_euroc_groundtruth(EVO / "V102_groundtruth.csv")
    lines = (EVO / "V102_groundtruth.csv").read_text().splitlines()
    first = np.array([float(v) for v in lines[1].split(",")])
    assert len(traj) == len(lines) - 1
    np.testing.assert_allclose(traj.timestamps[0], first[0] * 1e-9, rtol=0, atol=1e-6)
    np.testing.assert_allclose(traj.positions[0], first[1:4])
    np.testing.assert_allclose(traj.quaternions[0], first[4:8] / np.linalg.norm(first[4:8]),
                               atol=1e-12)  # wxyz on disk, as inside  # fmt: skip


def test_metrics_refuse_bad_input():
    ok = tr.Trajectory.from_se2(np.zeros((4, 3)), np.arange(4.0))
    bad = tr.Trajectory.from_se2(np.array([[0, 0, 0], [np.nan, 0, 0], [0, 0, 0], [0, 0, 0.0]]),
                                 np.arange(4.0))  # fmt: skip
    with pytest.raises(ValueError, match=r"estimate.positions contains NaN or inf \(pose 1\)"):
        tr.ate(bad, ok)
    with pytest.raises(ValueError, match="relations must be"):
        tr.relation_errors(ok, object())
    with pytest.raises(ValueError, match="at least 2 poses"):
        tr.relation_errors(ok.take(np.array([0])), io.Relations(np.zeros(1), np.ones(1), np.zeros((1, 3)),
                                                      np.zeros((1, 3))))  # fmt: skip


def test_error_statistics_gradient_is_finite_at_zero_error():
    g = jax.grad(lambda e: tr.error_statistics(e).rmse + tr.error_statistics(e).std)(jnp.zeros(5))
    assert np.all(np.isfinite(g))
