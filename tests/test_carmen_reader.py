"""The CARMEN reader: every laser line, one bearing grid for changing beam counts and phases,
line-numbered errors, time order, truncated and missing files; `write_carmen` round trips."""

import bz2
import gzip
import itertools
import math

import equinox as eqx
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from jaxego import data, io, sim
from jaxego.experiments import study_room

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
    ts = np.array([float(f[188]) for f in flaser])
    order = np.argsort(ts, kind="stable")
    assert log.message == "FLASER" and log.num_scans == len(flaser) and log.skipped_lines == 0
    np.testing.assert_array_equal(log.timestamps, ts[order])
    assert log.num_beams == 180 and log.beam_counts == ((180, len(flaser)),)
    np.testing.assert_allclose((log.bearing_min, log.bearing_step), (-math.pi / 2, math.pi / 180))
    ranges = np.array([[float(v) for v in f[2:182]] for f in flaser])[order]
    np.testing.assert_array_equal(log.valid, ranges < 81.83 - 1e-6)  # the "no return" code
    np.testing.assert_allclose(log.ranges[log.valid], ranges[log.valid])
    np.testing.assert_allclose(log.laser_poses, [[float(v) for v in f[182:185]]
                                                 for f in np.array(flaser, object)[order]])  # fmt: skip
    np.testing.assert_array_equal(log.bearing_offsets, 0.0)
    # the lines that were out of time order were put in order, and that is said
    moved = int(np.sum(order != np.arange(len(order))))
    if moved:
        assert [r.kind for r in log.reports] == ["reordered"]
        assert f"{moved} scans were logged out of time order" in str(log.reports[0])
    line_of = [i + 1 for i, ln in enumerate(lines) if ln.startswith("FLASER")]
    np.testing.assert_array_equal(log.line_numbers, np.asarray(line_of)[order])


def _robotlaser(t, start, n, ranges=None, pose=(0.1, 0.2, 0.3), max_range=50.0):
    ranges = [1.0 + 0.01 * i for i in range(n)] if ranges is None else ranges
    return (f"ROBOTLASER1 0 {start} 3.14159 0.0174533 {max_range} 0.01 0 {n} "
            + " ".join(map(str, ranges)) + f" 0 {pose[0]} {pose[1]} {pose[2]} 0.0 0.0 {pose[2]} "
            f"0 0 0 0 0 {t} host {t}\n")  # fmt: skip


def test_robotlaser1_lines_with_changing_beam_counts_and_phases(tmp_path):
    """Scans of 181 and 180 beams, some starting a quarter degree later (an interleaved
    scanner): one grid from the smallest first bearing, each scan's whole-bin offset placed in
    its bins, its fraction of a bin kept as the scan's `bearing_offsets` — nothing resampled,
    nothing refused. The stored maximum range is 'no return'."""
    d = math.radians(1.0)
    lines = [_robotlaser(1.0, -math.pi / 2, 181),
             _robotlaser(2.0, -math.pi / 2 + 0.25 * d, 180),
             _robotlaser(3.0, -math.pi / 2 + 1.75 * d, 180, ranges=[50.0] + [2.0] * 179)]  # fmt: skip
    log = io.read_carmen(_write(tmp_path / "r.log", lines))
    assert log.message == "ROBOTLASER1" and log.num_beams == 181
    assert dict(log.beam_counts) == {181: 1, 180: 2}
    np.testing.assert_allclose(log.bearing_min, -math.pi / 2)
    np.testing.assert_allclose(log.bearing_offsets, [0.0, 0.25 * d, 0.75 * d], atol=1e-7)  # 7 digits on the line
    assert log.valid[1, :180].all() and not log.valid[1, 180]  # 180 beams: the last bin empty
    assert not log.valid[2, 0] and not log.valid[2, 1]  # bin 0 uncovered, 50 m = no return
    assert log.valid[2, 2:].all()
    np.testing.assert_allclose(log.ranges[0, :3], [1.0, 1.01, 1.02])
    np.testing.assert_allclose(log.laser_poses[0], [0.1, 0.2, 0.3])
    assert log.max_range == 50.0 and log.skipped_lines == 0
    # another angular resolution cannot share the grid: an error naming the line, or skipped
    other = _robotlaser(4.0, -math.pi / 2, 91).replace("0.0174533", "0.0349066")
    with pytest.raises(io.ParseError, match=r"r2.log:4: angular resolution"):
        io.read_carmen(_write(tmp_path / "r2.log", lines + [other]))
    skipped = io.read_carmen(tmp_path / "r2.log", on_error="skip")
    assert skipped.num_scans == 3 and [r.line for r in skipped.reports] == [4]


def test_rawlaser_lines_take_their_odometry_from_odom(tmp_path):
    """`RAWLASER1` stores angles and the maximum range but no pose: the scans have no line
    poses, and the log's `ODOM` messages (put in time order) are there for the pipeline."""
    ranges = " ".join(["1.5"] * 5)
    lines = [f"ODOM 0.{i} 0 0 0 0 0 {10 + i}.5 host {i}\n" for i in (2, 0, 1)]
    lines += [f"RAWLASER1 0 -1.57 3.14 0.0174533 8.0 0.01 0 5 {ranges} 0 {10 + i}.6 host {i}\n"
              for i in range(3)]  # fmt: skip
    log = io.read_carmen(_write(tmp_path / "raw.log", lines))
    assert log.message == "RAWLASER1" and log.num_scans == 3 and log.num_beams == 5
    assert not log.has_line_poses and np.all(np.isnan(log.laser_poses))
    np.testing.assert_allclose(log.odometry_timestamps, [10.5, 11.5, 12.5])
    np.testing.assert_allclose(log.odometry_poses[:, 0], [0.0, 0.1, 0.2])
    with pytest.raises(ValueError, match="store no pose"):
        log.odometry()
    for message in ("RAWLASER2", "RAWLASER3", "RAWLASER4"):
        other = [ln.replace("RAWLASER1", message) for ln in lines]
        assert io.read_carmen(_write(tmp_path / f"{message}.log", other)).message == message


def test_corrupt_lines_are_named_by_number_and_reason(tmp_path, intel_lines):
    lines = list(intel_lines[:200])
    n_scans = sum(ln.startswith("FLASER") for ln in lines)
    i = next(j for j, ln in enumerate(lines) if ln.startswith("FLASER"))
    lines[i] = lines[i][:200] + "\n"  # truncated scan
    j = next(j for j, ln in enumerate(lines) if ln.startswith("FLASER") and j > i)
    parts = lines[j].split()
    parts[5] = "1.2.3"
    lines[j] = " ".join(parts) + "\n"
    with pytest.raises(io.ParseError, match=rf"x.clf:{i + 1}: corrupt FLASER line \(FLASER with"):
        io.read_carmen(_write(tmp_path / "x.clf", lines))
    log = io.read_carmen(tmp_path / "x.clf", on_error="skip")
    assert log.skipped_lines == 2 and log.num_scans == n_scans - 2
    corrupt = [r for r in log.reports if r.kind == "corrupt"]
    assert [r.line for r in corrupt] == [i + 1, j + 1]
    assert "range '1.2.3' is not a number" in corrupt[1].message
    assert str(corrupt[1]).startswith(f"line {j + 1}: corrupt FLASER line")
    with pytest.raises(ValueError, match="no FLASER scans"):
        io.read_carmen(_write(tmp_path / "z.clf", ["ODOM 0 0 0 0 0 0 1.0 host 0\n"]))


def test_timestamps_far_from_their_neighbours_and_repeated_ones(tmp_path, intel_lines):
    """A scan 100 s early is not silently moved to the front: with `raise` it is an error
    naming its line, with `skip` it is left out and reported. A repeated timestamp likewise.
    Small IPC disorder is put in order and reported once."""
    lines = list(intel_lines[:400])
    idx = [k for k, ln in enumerate(lines) if ln.startswith("FLASER")]
    early = lines[idx[20]].split()
    early[188] = f"{float(early[188]) - 100.0:.6f}"
    lines[idx[20]] = " ".join(early) + "\n"
    with pytest.raises(io.ParseError, match=rf"e.clf:{idx[20] + 1}: timestamp .* is far from"):
        io.read_carmen(_write(tmp_path / "e.clf", lines))
    log = io.read_carmen(tmp_path / "e.clf", on_error="skip")
    assert log.num_scans == len(idx) - 1
    assert [(r.line, r.kind) for r in log.reports if r.kind != "reordered"] == [
        (idx[20] + 1, "out_of_place")]
    assert np.all(np.diff(log.timestamps) > 0) and log.timestamps[0] > 9e8
    dup = list(intel_lines[:400])
    a, b = dup[idx[30]].split(), dup[idx[31]].split()
    b[188] = a[188]
    dup[idx[31]] = " ".join(b) + "\n"
    with pytest.raises(io.ParseError, match=rf"d.clf:{idx[31] + 1}: timestamp .* repeats"):
        io.read_carmen(_write(tmp_path / "d.clf", dup))
    log = io.read_carmen(tmp_path / "d.clf", on_error="skip")
    assert [r.kind for r in log.reports if r.kind != "reordered"] == ["duplicate"]


def test_missing_empty_and_truncated_files(tmp_path, intel_lines):
    with pytest.raises(FileNotFoundError, match="no such file"):
        io.read_carmen(tmp_path / "nothing.clf")
    with pytest.raises(IsADirectoryError, match="is a directory"):
        io.read_carmen(tmp_path)
    (tmp_path / "empty.clf").write_text("")
    with pytest.raises(ValueError, match="the file is empty"):
        io.read_carmen(tmp_path / "empty.clf")
    full = _write(tmp_path / "full.clf.bz2", intel_lines).read_bytes()  # bzip2 blocks of 900 kB
    cut = tmp_path / "cut.clf.bz2"
    cut.write_bytes(full[: int(0.95 * len(full))])  # the second block cut
    with pytest.raises(io.ParseError, match=r"cut.clf.bz2:\d+: the file is truncated"):
        io.read_carmen(cut)
    log = io.read_carmen(cut, on_error="skip")  # what was read before the break is kept
    assert 0 < log.num_scans < sum(ln.startswith("FLASER") for ln in intel_lines)
    assert any(r.kind == "truncated" for r in log.reports)
    for bad in (dict(on_error="ignore"), dict(message="LASER"), dict(max_range=-1.0)):
        with pytest.raises(ValueError):
            io.read_carmen(_write(tmp_path / "y.clf", intel_lines[:50]), **bad)


def test_with_beam_spacing_rereads_the_bearings(tmp_path, intel_lines):
    log = io.read_carmen(_write(tmp_path / "x.clf", intel_lines[:200]))
    other = log.with_beam_spacing(np.pi / 179)
    assert other.bearing_step == pytest.approx(np.pi / 179)
    assert other.bearing_min == log.bearing_min
    np.testing.assert_array_equal(other.ranges, log.ranges)
    assert log.with_beam_spacing(0.01, bearing_min=-1.0).bearing_min == -1.0
    with pytest.raises(ValueError, match="bearing_step"):
        log.with_beam_spacing(0.0)
    with pytest.raises(ValueError, match="bearing_min"):
        log.with_beam_spacing(0.01, bearing_min=np.nan)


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
