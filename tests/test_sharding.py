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

from ._sharded_cases import loss_and_gradient, scan_trials, small_study
from .helpers import raises_bad_input

ROOT = Path(__file__).parent.parent


@functools.cache
def _reference():
    jax.config.update("jax_enable_x64", True)
    return {"study": small_study(None), "loss": loss_and_gradient(None),
            "scan": scan_trials(None)}


def _launch(*argv):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("XLA_FLAGS", None)
    return subprocess.Popen([sys.executable, "-m", "tests._sharded_run", *map(str, argv)],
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


@pytest.mark.heavy
def test_two_hosts_of_two_devices_give_the_tables_of_one():
    """Two processes of 2 devices each, joined by `jax.distributed` on 127.0.0.1: both
    return the whole study (gathered), process 0 is the one that writes."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs = [_launch(2, f"127.0.0.1:{port}", 2, i) for i in range(2)]
    got = [_result(p) for p in procs]
    assert [g["writer"] for g in got] == [True, False]
    for g in got:
        assert g["devices"] == 4 and g["processes"] == 2
        _assert_same(g)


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
