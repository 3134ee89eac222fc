"""Studies and the tuning loss sharded over devices and hosts: the same numbers as on one
device. Subprocesses with `XLA_FLAGS=--xla_force_host_platform_device_count` (4 devices in
one process; two processes of 2 devices joined on 127.0.0.1 by `jax.distributed`)."""

import functools
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxego.experiments import initialize_distributed, trial_mesh

from ._sharded_cases import TABLE_ONE, loss_and_gradient, scan_trials, small_study, small_table_one
from .helpers import raises_bad_input

ROOT = Path(__file__).parent.parent


@functools.cache
def _reference():
    jax.config.update("jax_enable_x64", True)
    return {"study": small_study(None), "loss": loss_and_gradient(None),
            "scan": scan_trials(None)}


def _launch(*argv, runner="tests._sharded_run"):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("XLA_FLAGS", None)
    return subprocess.Popen([sys.executable, "-m", runner, *map(str, argv)],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip


def _result(proc, timeout=600):
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err[-3000:]
    return json.loads(out.strip().splitlines()[-1])


def _assert_same(got):
    ref = _reference()
    for name, table in ref["study"].items():
        # each trial is the same computation: equal to rounding (module docs)
        np.testing.assert_allclose(got["study"][name], table, rtol=1e-9, atol=0, err_msg=name)
    loss, grad = ref["loss"]
    np.testing.assert_allclose(got["loss"], loss, rtol=1e-12)
    np.testing.assert_allclose(got["gradient"], grad, rtol=1e-9)
    for name, values in ref["scan"].items():
        np.testing.assert_allclose(got["scan"][name], values, rtol=1e-9, atol=1e-12, err_msg=name)


@pytest.mark.heavy  # subprocesses compiling on their own: `pytest -m heavy`
def test_four_devices_give_the_tables_of_one():
    """7 trials a cell over 4 devices (the last share padded and dropped): the registration
    study's tables, the tuning loss with its gradient and the scan-match trials are those of
    one device."""
    got = _result(_launch(4))
    assert got["devices"] == 4 and got["processes"] == 1
    _assert_same(got)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.heavy
def test_two_hosts_of_two_devices_give_the_tables_of_one():
    """Two processes of 2 devices each, joined by `jax.distributed` on 127.0.0.1: both
    return the whole study (gathered), process 0 is the one that writes."""
    port = _free_port()
    procs = [_launch(2, f"127.0.0.1:{port}", 2, i) for i in range(2)]
    got = [_result(p) for p in procs]
    assert [g["writer"] for g in got] == [True, False]
    for g in got:
        assert g["devices"] == 4 and g["processes"] == 2
        _assert_same(g)


TABLE_VARIANTS = ("proposed", "proposed_calibrated", "without_kalman", "without_uncertainty")
SAVED_RHO = 0.25


def _save_calibration(folder: Path):
    """The saved ρ calibration `table_one` reads on a restart (`partial/rho_….json`)."""
    part = folder / "partial"
    part.mkdir(parents=True, exist_ok=True)
    stem = f"rho_{TABLE_ONE['calibration_trials']}_{TABLE_ONE['num_steps']}_5.json"
    (part / stem).write_text(json.dumps([SAVED_RHO, [{"rho": SAVED_RHO, "mean_nees": 3.1,
                                                      "median_nees": 2.4}]]))  # fmt: skip


def _chunk_file(folder: Path, name: str, c: int) -> Path:
    corr = SAVED_RHO if name == "proposed_calibrated" else 0.0
    t = TABLE_ONE
    return folder / "partial" / f"{name}_{c:04d}_{t['chunk']}_{t['num_steps']}_5_{corr:.6g}.npz"


def _resume_on_two_hosts(saved: Path, elsewhere: Path) -> list[dict]:
    """Table I resumed by two processes of one device each: process 0 sees `saved`,
    process 1 is given `elsewhere` (a folder that does not exist, as on another host)."""
    port = _free_port()
    procs = [_launch(1, folder, f"127.0.0.1:{port}", 2, i, runner="tests._sharded_resume")
             for i, folder in enumerate((saved, elsewhere))]  # fmt: skip
    got = [_result(p) for p in procs]
    assert [g["writer"] for g in got] == [True, False]
    assert all(g["processes"] == 2 for g in got)
    assert not elsewhere.exists()  # only process 0 writes
    return [g["rows"] for g in got]


def test_two_hosts_resume_table_one_from_the_writers_files(tmp_path):
    """Every chunk and ρ saved (as an interrupted study leaves them) where only process 0
    can see them: both processes of a two-host restart read process 0's chunks and give the
    table of a one-process restart, and nothing is written or recomputed."""
    saved = tmp_path / "saved"
    _save_calibration(saved)
    rng = np.random.default_rng(0)
    steps = TABLE_ONE["num_steps"]
    for name in TABLE_VARIANTS:
        for c in range(TABLE_ONE["num_trials"] // TABLE_ONE["chunk"]):
            np.savez(_chunk_file(saved, name, c), error=rng.normal(size=(1, steps, 3)),
                     nees=rng.chisquare(3, size=(1, steps)),
                     pose_nees=rng.chisquare(3, size=(1, steps)),
                     used=rng.integers(0, 7, size=(1, steps)))  # fmt: skip
    before = {f.name: f.stat().st_mtime_ns for f in (saved / "partial").iterdir()}
    reference = json.loads(json.dumps(small_table_one(saved, None)))
    assert reference[1]["match_correlation"] == SAVED_RHO
    for rows in _resume_on_two_hosts(saved, tmp_path / "elsewhere"):
        assert rows == reference
    assert {f.name: f.stat().st_mtime_ns for f in (saved / "partial").iterdir()} == before


@pytest.mark.heavy  # compiles Table I's three methods in the test and in each process
def test_two_hosts_resume_a_half_finished_table_one(tmp_path):
    """Table I run to the end on one process, then half its chunks removed: a two-host
    restart (only process 0 sees the folder) computes the missing chunks sharded over both
    processes' devices, process 0 saves them, and the table is the uninterrupted one."""
    full, saved = tmp_path / "full", tmp_path / "saved"
    _save_calibration(full)
    _save_calibration(saved)
    reference = json.loads(json.dumps(small_table_one(full, None)))
    for name in TABLE_VARIANTS:
        (saved / "partial" / _chunk_file(full, name, 0).name).write_bytes(
            _chunk_file(full, name, 0).read_bytes())
    for rows in _resume_on_two_hosts(saved, tmp_path / "elsewhere"):
        for got, want in zip(rows, reference, strict=True):
            assert got["method"] == want["method"]
            for field in ("std", "rmse", "mean_nees", "median_nees", "final_pose_mean_nees"):
                np.testing.assert_allclose(got[field], want[field], rtol=1e-9, err_msg=field)
            assert got["coverage_95"] == want["coverage_95"]
    for name in TABLE_VARIANTS:
        assert _chunk_file(saved, name, 1).exists()


def test_bad_mesh_and_host_options_are_refused():
    with raises_bad_input("devices must be in 1.."):
        trial_mesh(0)
    with raises_bad_input("devices must be in 1.."):
        trial_mesh(jax.local_device_count() + 1)
    for args, message in [(("localhost", 2, 0), "HOST:PORT"), (("h:1", 0, 0), "num_processes"),
                          (("h:1", 2, 2), "process_id")]:  # fmt: skip
        with raises_bad_input(message):
            initialize_distributed(*args)


@pytest.mark.parametrize("argv, message", [
    (["--coordinator", "127.0.0.1:1"], "go together"),
    (["--devices", "0"], "--devices must be at least 1"),
    (["--devices", "99"], "--devices"),
])  # fmt: skip
def test_study_commands_refuse_bad_host_options_before_any_work(argv, message, tmp_path, capsys):
    from jaxego.cli import main

    code = main(["registration-study", "--trials", "2", "--out", str(tmp_path / "o"), *argv])
    err = capsys.readouterr().err
    assert code == 2, err
    assert message in err and not (tmp_path / "o").exists()
