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
    traj = tr.Trajectory.from_se2(
        jnp.array([[1.0, 2.0, yaw], [0.5, -1.0, -0.3]]), np.array([10.0, 11.5])
    )
    io.write_tum(tmp_path / "a.txt", traj)
    row = np.loadtxt(tmp_path / "a.txt")[0]
    np.testing.assert_allclose(
        row, [10.0, 1.0, 2.0, 0.0, 0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)]
    )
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


def test_error_statistics_of_no_errors_are_zero():
    """An empty error set (a log excerpt with no relation inside) gives zeros and count 0,
    as documented — it used to raise an IndexError from the median."""
    for e, mask in ((jnp.zeros((0,)), None), (jnp.asarray([1.0, 2.0]), jnp.zeros(2, bool))):
        s = tr.error_statistics(e, mask)
        assert int(s.count) == 0
        for name in ("rmse", "mean", "median", "std", "min", "max", "sse"):
            assert float(getattr(s, name)) == 0.0, name
    s = tr.error_statistics(jnp.asarray([3.0, 1.0, 2.0, 10.0]), jnp.asarray([1, 1, 1, 0], bool))
    assert int(s.count) == 3 and float(s.median) == 2.0 and float(s.max) == 3.0


def test_error_statistics_gradient_is_finite_at_zero_error():
    g = jax.grad(lambda e: tr.error_statistics(e).rmse + tr.error_statistics(e).std)(jnp.zeros(5))
    assert np.all(np.isfinite(g))


def _nearest_path_pairs(positions, length, tol):
    """Brute-force reference of the sub-sequence rule: for each i, the earliest j whose
    path from i is closest to `length`, kept when within `tol`."""
    steps = np.r_[0.0, np.linalg.norm(np.diff(positions, axis=0), axis=1)]
    out = []
    for i in range(len(positions)):
        path = np.cumsum(steps[i + 1 :])  # path from i to i + 1, i + 2, ...
        if len(path) == 0:
            continue
        k = int(np.argmin(np.abs(path - length)))  # argmin returns the earliest tie
        if abs(path[k] - length) <= tol:
            out.append((i, i + 1 + k))
    return np.array(out, dtype=np.int64).reshape(-1, 2)


def test_subsequence_pairs_match_brute_force():
    rng = np.random.default_rng(3)
    steps = rng.uniform(0.0, 1.0, (80, 3)) * (rng.uniform(size=(80, 1)) > 0.25)  # standstills
    positions = np.cumsum(steps, axis=0)
    for length in (2.0, 5.0, 11.0):
        got = tr.subsequence_pairs(positions, length, 0.1 * length)
        np.testing.assert_array_equal(got, _nearest_path_pairs(positions, length, 0.1 * length))
        assert len(got) > 10
    with pytest.raises(ValueError, match="length"):
        tr.subsequence_pairs(positions, 1.0, 2.0)


@needs_evo
def test_rpe_for_each_on_kitti(kitti):
    """evo's sub-sequence RPE on KITTI 00 / ORB-SLAM. evo's *stored* rpe-for-each results
    were made from `ROS_example.bag` (its demo script), which is not shipped, so the
    reference here is a loop over the brute-force pairs, and the figures that evo's own
    bounded binary search gives on these files (checked once, outside the suite)."""
    gt, est = kitti
    res = tr.rpe_for_each(est["ORB"], gt, lengths=(10.0, 50.0))
    q, p = np.asarray(gt.matrices()), np.asarray(est["ORB"].matrices())
    for k, length in enumerate((10.0, 50.0)):
        pairs = _nearest_path_pairs(np.asarray(gt.positions), length, 0.1 * length)
        errs = [np.linalg.norm((np.linalg.inv(np.linalg.inv(q[i]) @ q[j])
                                @ np.linalg.inv(p[i]) @ p[j])[:3, 3]) for i, j in pairs]  # fmt: skip
        assert int(res.counts[k]) == len(pairs)
        mean = float(res.mean_translation[k])
        assert abs(mean - np.mean(errs)) < 1e-9
    assert abs(float(res.mean_translation[0]) - 0.17163707343) < 1e-6
    assert abs(float(res.mean_translation[1]) - 0.58970052585) < 1e-6
    assert int(res.counts[0]) == 4533
    with pytest.raises(ValueError, match="at least one"):
        tr.rpe_for_each(est["ORB"], gt, lengths=())
    with pytest.raises(ValueError, match="no 1000000.0 m path"):
        tr.rpe_for_each(est["ORB"], gt, lengths=(1e6,))
