"""Stereo odometry end to end: calibration and folder readers, the rendered lab sequence through
the CLI against its exact ground truth, the ICP fallback, and the EuRoC V1_01 drift check."""

import dataclasses
import tarfile
from pathlib import Path

import numpy as np
import pytest

import jaxego
from jaxego import io, result_index, sim, stereo
from jaxego.cli import main
from jaxego.pipelines import end_to_end_drift, run_stereo_sequence, sequence_features

SHARED = Path(__file__).resolve().parents[2] / "shared/data"
EUROC = SHARED / "euroc_v1_01_static_stereo"
EUROC_TAR = EUROC / "V1_01_easy_first60_stereo_mav0.tar.xz"
EUROC_GT = EUROC / "gt_V1_01_easy_openvins_regenerated_20hz_tum_1403715273-1403715290.txt"


def test_calibration_files_middlebury_and_kitti(tmp_path):
    # the Middlebury 2014 layout (values of the quarter-size Motorcycle pair)
    (tmp_path / "m.txt").write_text(
        "cam0=[994.978 0 311.193; 0 994.978 254.877; 0 0 1]\n"
        "cam1=[994.978 0 342.279; 0 994.978 254.877; 0 0 1]\n"
        "doffs=31.086\nbaseline=193.001\nwidth=741\nheight=500\nndisp=70\n"
    )
    cam, doffs = io.read_stereo_calibration(tmp_path / "m.txt")
    assert float(cam.focal_px) == 994.978 and float(cam.baseline) == 193.001
    assert (float(cam.cx), float(cam.cy), cam.width, cam.height) == (311.193, 254.877, 741, 500)
    assert doffs == 31.086
    # KITTI odometry: P1 carries -f·b (b in metres)
    (tmp_path / "k.txt").write_text(
        "P0: 718.856 0 607.1928 0 0 718.856 185.2157 0 0 0 1 0\n"
        "P1: 718.856 0 607.1928 -386.1448 0 718.856 185.2157 0 0 0 1 0\n"
    )
    cam, doffs = io.read_stereo_calibration(tmp_path / "k.txt")
    assert float(cam.baseline) == pytest.approx(537.165, abs=1e-3) and doffs == 0.0
    (tmp_path / "bad.txt").write_text("cam0=[1 2 3]\ncam1=[1 2 3]\nbaseline=1\n")
    with pytest.raises(ValueError, match="bad.txt.*3×3"):
        io.read_stereo_calibration(tmp_path / "bad.txt")
    (tmp_path / "none.txt").write_text("focal=3\n")
    with pytest.raises(ValueError, match="neither Middlebury"):
        io.read_stereo_calibration(tmp_path / "none.txt")


def test_rectified_pair_folder_round_trip_and_errors(tmp_path):
    cam = jaxego.StereoCamera(300.0, 100.0, 79.5, 59.5, width=160, height=120)
    rng = np.random.default_rng(0)
    pairs = [tuple(rng.integers(0, 255, (120, 160), dtype=np.uint8) for _ in range(2))
             for _ in range(3)]  # fmt: skip
    io.write_rectified_pairs(tmp_path / "seq", pairs, cam, timestamps=np.array([0.5, 1.0, 1.5]),
                             disparity_offset=2.5)  # fmt: skip
    seq = io.read_stereo_sequence(tmp_path / "seq")
    assert len(seq) == 3 and seq.disparity_offset == 2.5 and seq.rectify_maps is None
    np.testing.assert_array_equal(seq.timestamps, [0.5, 1.0, 1.5])
    assert (float(seq.camera.focal_px), float(seq.camera.baseline)) == (300.0, 100.0)
    left, right = seq.pair(2)
    np.testing.assert_array_equal(left, pairs[2][0])
    np.testing.assert_array_equal(right, pairs[2][1])
    assert len(seq.take(slice(1, None))) == 2
    (tmp_path / "seq" / "right" / "000002.png").unlink()
    with pytest.raises(ValueError, match="3 left but 2 right"):
        io.read_rectified_pairs(tmp_path / "seq")
    with pytest.raises(FileNotFoundError, match="no left/right"):
        io.read_stereo_sequence(tmp_path)


@pytest.fixture(scope="module")
def lab_folder(tmp_path_factory):
    cam = jaxego.sensors.bumblebee()
    seq = sim.render_lab_sequence(cam, 10.0, 5)
    root = sim.write_rendered_sequence(tmp_path_factory.mktemp("lab") / "lab10", seq, cam)
    return root, seq


def _step_errors(trajectory, truth):
    est = np.asarray(trajectory.matrices(), np.float64)
    gt = np.asarray(truth.matrices(), np.float64)
    gt = np.linalg.inv(gt[0]) @ gt
    d_est = np.linalg.inv(est[:-1]) @ est[1:]
    d_gt = np.linalg.inv(gt[:-1]) @ gt[1:]
    return 1e3 * np.linalg.norm(d_est[:, :3, 3] - d_gt[:, :3, 3], axis=1)


@pytest.mark.heavy
def test_rendered_lab_sequence_through_the_cli(lab_folder, tmp_path):
    """Rendered 10° lab stops (exact ground truth) → rectified folder → `jaxego
    stereo-odometry --objective all`: TUM files, one line per frame; every objective tracks
    the circle, and ML's step errors are the smallest (paper B Table 2's finding)."""
    root, seq = lab_folder
    out = tmp_path / "out"
    argv = ["stereo-odometry", str(root), "--objective", "all", "--output",
            str(tmp_path / "traj.txt"), "--ground-truth", str(root / "groundtruth.txt"),
            "--out", str(out), "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    truth = io.read_tum(root / "groundtruth.txt")
    errors = {}
    for obj in ("ml", "mahalanobis", "euclidean"):
        rows = np.loadtxt(tmp_path / f"traj_{obj}.txt")
        assert rows.shape == (5, 8)
        np.testing.assert_array_equal(rows[:, 0], np.arange(5.0))
        errors[obj] = _step_errors(io.read_tum(tmp_path / f"traj_{obj}.txt"), truth)
    print({k: np.round(v, 2) for k, v in errors.items()})
    assert np.mean(errors["ml"]) < 6.0  # mm per ~118 mm step
    assert max(np.mean(e) for e in errors.values()) < 30.0
    assert np.mean(errors["ml"]) < min(np.mean(errors["euclidean"]), np.mean(errors["mahalanobis"]))
    assert (out / "trajectory.png").stat().st_size > 10_000


def test_icp_fallback_below_the_match_threshold(lab_folder):
    """With the match threshold above every step's inliers, each step goes to point-to-plane
    ICP on the dense stereo clouds (started from RANSAC). A fallback, and an ill-conditioned
    one here: with walls ~3 m away, sideways translation and yaw are nearly confounded, and
    the semi-global clouds' depth noise (~13 mm median) moves the plane-distance optimum below
    the truth's cost (measured 74 and 98 mm sideways errors, yaw 12.3° for 10°; see the
    README). The depth direction stays within ~1 cm and no step is lost."""
    root, _ = lab_folder
    sequence = io.read_stereo_sequence(root).take(slice(0, 3))
    features = sequence_features(sequence)
    assert all(len(f.cloud) > 300 for f in features)
    params = dataclasses.replace(stereo.StepParameters(), min_matches=100_000)
    run = run_stereo_sequence(sequence, features=features, step_params=params)
    steps = run.odometry.steps
    assert np.all(np.asarray(steps.used_icp)) and np.all(np.asarray(steps.num_inliers) > 200)
    assert np.all(np.asarray(result_index(steps.result)) == result_index(jaxego.RESULTS.successful))
    truth = np.asarray(io.read_tum(root / "groundtruth.txt").matrices(), np.float64)[:3]
    true_motion = np.linalg.inv(truth[1:]) @ truth[:-1]  # X_t = M X_{t-1}, metres
    err = np.asarray(steps.translation) - 1e3 * true_motion[:, :3, 3]
    print(err)
    assert np.all(np.abs(err[:, 2]) < 20.0)
    assert np.all(np.linalg.norm(err, axis=1) < 1e3 * np.linalg.norm(true_motion[:, :3, 3]))
    assert np.all(np.isfinite(np.asarray(steps.covariance)))


@pytest.fixture(scope="module")
def euroc(tmp_path_factory):
    if not EUROC_TAR.is_file():
        pytest.skip("EuRoC excerpt not present")
    root = tmp_path_factory.mktemp("euroc")
    with tarfile.open(EUROC_TAR) as tar:
        tar.extractall(root, filter="data")
    return io.read_stereo_sequence(root)


def test_euroc_reader_rectifies_the_pair(euroc):
    """OpenCV rectification from the two sensor.yaml: the baseline that the two T_BS imply
    (0.1101 m, SOURCE.md) and rows that agree — SIFT matches' epipolar residuals are a few
    tenths of a pixel."""
    assert len(euroc) == 60
    assert float(euroc.camera.baseline) == pytest.approx(110.1, abs=0.2)
    assert euroc.body_from_camera.shape == (4, 4)
    assert euroc.timestamps[0] == pytest.approx(1403715273.262143, abs=1e-5)
    feats = stereo.stereo_features(*euroc.pair(0))
    assert len(feats.pixels) > 200
    assert np.median(np.abs(feats.row_offsets)) < 0.25
    with pytest.raises(FileNotFoundError, match="not an EuRoC camera folder"):
        io.read_euroc_stereo(Path(euroc.left_paths[0]).parent)


def test_euroc_drift_over_the_static_excerpt(euroc):
    """The MAV stands still over these 60 frames (< 4 mm of true motion): the estimated
    end-to-end drift of ML against the ground truth (measured 0.52 mm, 0.145°; Euclidean
    17 mm and Mahalanobis 1.5 mm in the README's run of all three — one objective here keeps
    the suite short)."""
    truth = io.read_tum(EUROC_GT)
    run = run_stereo_sequence(euroc, objective="ml")
    assert not np.any(np.asarray(run.odometry.steps.used_icp))
    assert np.all(np.asarray(run.odometry.steps.num_inliers) > 100)
    drift = end_to_end_drift(run.trajectory, truth)
    print(drift)
    assert drift.num_frames == 60 and drift.ground_truth_translation < 0.004
    assert drift.translation < 0.003
    assert drift.rotation_deg < 0.3


def test_stereo_odometry_refuses_bad_input():
    cam = jaxego.sensors.bumblebee()
    img = np.zeros((240, 320), np.uint8)
    with pytest.raises(ValueError, match="objective"):
        stereo.stereo_odometry([(img, img)] * 2, cam, objective="icp")
    with pytest.raises(ValueError, match="at least two frames"):
        stereo.stereo_odometry([(img, img)], cam)
    with pytest.raises(ValueError, match="pixel_variance"):
        stereo.stereo_odometry([(img, img)] * 2, cam,
                               step_params=stereo.StepParameters(pixel_variance=-0.5))  # fmt: skip
    bad_range = stereo.StepParameters(min_depth=5e3, max_depth=1e3)
    with pytest.raises(ValueError, match="min_depth < max_depth"):
        stereo.stereo_odometry([(img, img)] * 2, cam, step_params=bad_range)
    with pytest.raises(ValueError, match="capacity"):
        stereo.stereo_odometry([(img, img)] * 2, cam, capacity=2)
