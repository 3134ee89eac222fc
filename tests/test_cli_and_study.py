"""The study kernel's aggregates and the CLI end to end (tiny sizes)."""

import functools
import json

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from jaxego.cli import main
from jaxego.experiments import _concurrency, check_paper_claims, registration_study
from jaxego.experiments._concurrency import check_workers, run_concurrently
from jaxego.experiments._registration_study import map_trials, paper_b_motion, registration_trial
from jaxego.sensors import bumblebee


def test_registration_study_aggregates_and_claims():
    # the kernel of notebook 01's study and of the CLI test below (30 trials padded to 300
    # points, every method): compiled once for all three through the suite's persistent cache
    st = registration_study(
        jr.PRNGKey(1),
        num_trials=30,
        point_counts=(10, 300),
        pixel_variances=(0.5,),
        progress=False,
    )
    eu, ml_paper, ml_joint = (st.methods.index(m) for m in
                              ("euclidean", "ml (paper GN)", "ml (joint)"))  # fmt: skip
    assert st.mean_translation_error.shape == (1, 2, 6)
    assert np.all(st.failure_rate[..., [eu, ml_paper, ml_joint]] == 0)
    # more points → smaller errors, for every method
    assert np.all(st.mean_translation_error[0, 1] < st.mean_translation_error[0, 0])
    # ML beats Euclidean (paper B), joint ML beats the paper's centroid GN
    assert np.all(st.mean_translation_error[0, :, ml_paper] < st.mean_translation_error[0, :, eu])
    assert np.all(
        st.mean_translation_error[0, :, ml_joint] < st.mean_translation_error[0, :, ml_paper]
    )
    # CRLB is a lower bound for the (near-)efficient joint ML up to sampling noise of 30 trials
    assert np.all(st.mse_over_crlb_translation[0, :, ml_joint] > 0.6)
    claims = check_paper_claims(st)
    assert any("beats Euclidean in translation in 100 %" in c for c in claims)


def test_trials_in_chunks_equal_one_vmap():
    """The study's trials run as `lax.map` over vmapped chunks (and a vmapped remainder):
    the same numbers as one vmap over the whole cell, also for trials whose loops run
    a key-dependent number of steps (a vmapped loop runs until its slowest lane is done)."""

    def trial(key, scale):
        x = jr.normal(key, (3,), jnp.float64) * scale
        steps = jr.randint(key, (), 1, 7, dtype=jnp.int32)
        return {"x": jax.lax.fori_loop(0, steps, lambda i, v: 0.5 * v + jnp.sin(v), x),
                "steps": steps}  # fmt: skip

    keys = jr.split(jr.PRNGKey(2), 5)
    scale = jnp.asarray(2.0)
    whole = jax.vmap(trial, in_axes=(0, None))(keys, scale)
    for batch_size in (1, 2, 5):
        chunked = jax.jit(functools.partial(map_trials, trial, batch_size=batch_size))(keys, scale)
        np.testing.assert_allclose(chunked["x"], whole["x"], rtol=1e-12)
        np.testing.assert_array_equal(chunked["steps"], whole["steps"])
    assert len(set(np.asarray(whole["steps"]).tolist())) > 1  # the lanes do differ
    with pytest.raises(ValueError, match="batch_size"):
        registration_study(jr.PRNGKey(2), num_trials=5, batch_size=0, progress=False)
    with pytest.raises(ValueError, match="workers"):
        registration_study(jr.PRNGKey(2), num_trials=5, workers=0, progress=False)


def test_cells_on_threads_equal_serial_cells():
    """`run_concurrently` (the studies' cells on host threads): results in the order of the
    cells, bit-identical to a serial run of the same compiled call; a failing cell raises."""

    @jax.jit
    def cell(key):
        x = jr.normal(key, (200, 3), jnp.float64)
        return jax.lax.fori_loop(0, 50, lambda i, v: v - 0.1 * jnp.tanh(v @ v.T) @ v, x)

    keys = list(jr.split(jr.PRNGKey(3), 6))
    serial = run_concurrently(cell, keys, workers=1)
    threaded = run_concurrently(cell, keys, workers=3)
    assert len(threaded) == 6
    for a, b in zip(serial, threaded):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(serial[0], serial[1])  # the cells do differ

    def fails_on_two(i):
        if i == 2:
            raise RuntimeError("cell 2 failed")
        return i

    assert run_concurrently(fails_on_two, [0, 1, 3], workers=2) == [0, 1, 3]
    with pytest.raises(RuntimeError, match="cell 2 failed"):
        run_concurrently(fails_on_two, [0, 1, 2, 3], workers=2)
    with pytest.raises(ValueError, match="workers"):
        run_concurrently(fails_on_two, [0], workers=0)


def _lapack_batches(batch_size):
    """{LAPACK custom call: batch sizes} in the lowered program of a registration-study cell."""
    import re

    rotation, translation = paper_b_motion()
    trial = functools.partial(registration_trial, camera=bumblebee(), rotation=rotation,
                              translation=translation, max_points=12)  # fmt: skip
    kernel = jax.jit(functools.partial(map_trials, trial, batch_size=batch_size))
    text = kernel.lower(jr.split(jr.PRNGKey(0), 8), jnp.asarray(12), jnp.asarray(0.5)).as_text()
    batches = {}
    for target, shape in re.findall(r"custom_call @(lapack_\w+)\(.*?\(tensor<([0-9x]+)x?f", text):
        dims = [int(d) for d in shape.strip("x").split("x")]
        batches.setdefault(target, set()).add(int(np.prod(dims[:-2], dtype=int)))
    return batches


def test_study_cells_on_threads_hold_no_batched_lapack_call():
    """Threads may run the registration study's cells at once only when no cell holds a
    batched LAPACK call (jaxlib >= 0.10 deadlocks on two at once, `_concurrency`): true of the
    default `batch_size=1` (`lax.map`, every LAPACK call on one matrix), false of vmapped
    chunks, which the study therefore runs one at a time there."""
    unbatched = _lapack_batches(1)
    assert {"lapack_dpotrf_ffi", "lapack_dtrsm_ffi"} <= set(unbatched)  # lineax's solves
    assert set().union(*unbatched.values()) == {1}
    chunked = _lapack_batches(4)
    assert 4 in set().union(*chunked.values())


def test_workers_refused_where_batched_lapack_calls_would_deadlock(monkeypatch):
    monkeypatch.setattr(_concurrency, "lapack_batches_on_thread_pool", lambda: True)
    assert check_workers(3) == 3 and check_workers(3, batched_lapack=False) == 3
    assert check_workers(None, batched_lapack=True) == 1
    assert check_workers(1, batched_lapack=True) == 1
    with pytest.raises(ValueError, match="deadlock"):
        check_workers(2, batched_lapack=True)
    with pytest.raises(ValueError, match="deadlock"):  # before the compile
        registration_study(jr.PRNGKey(2), num_trials=5, batch_size=2, workers=2, progress=False)
    with pytest.raises(ValueError, match="workers"):
        check_workers(0)
    monkeypatch.setattr(_concurrency, "lapack_batches_on_thread_pool", lambda: False)
    assert check_workers(2, batched_lapack=True) == 2
    assert check_workers(None, batched_lapack=True) == _concurrency.default_workers()


def test_cli_registration_study_writes_figures_and_tables(tmp_path):
    out = tmp_path / "study"
    rc = main(
        [
            "registration-study",
            # the kernel of notebook 01's study (30 trials, padded to 300 points, every
            # method): compiled once for both through the suite's persistent cache
            "--trials",
            "30",
            "--points",
            "10,300",
            "--variances",
            "0.5",
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    assert rc == 0
    for name in [
        "registration_study.csv",
        "registration_study.md",
        "fig1_residual.png",
        "fig2_translation_error.png",
        "fig3_rotation_error.png",
        "fig4_mse_over_crlb.png",
    ]:
        assert (out / name).stat().st_size > 0, name
    rows = (out / "registration_study.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 6  # header + (counts × methods)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["compile_seconds"] > 0
    assert "Paper B's findings, checked" in (out / "registration_study.md").read_text()


def test_cli_compile_cache_location():
    """The CLI's persistent compilation cache: a directory already configured for JAX wins,
    then JAXEGO_CACHE_DIR ("off" disables it), then ~/.cache/jaxego/jax."""
    from pathlib import Path

    from jaxego.cli import compile_cache_dir

    assert compile_cache_dir({}, configured="/x/jax") == "/x/jax"
    assert compile_cache_dir({"JAXEGO_CACHE_DIR": "/y"}, configured="/x/jax") == "/x/jax"
    assert compile_cache_dir({"JAXEGO_CACHE_DIR": "/y"}) == "/y"
    assert compile_cache_dir({"JAXEGO_CACHE_DIR": "off"}) is None
    assert compile_cache_dir({"JAXEGO_CACHE_DIR": " OFF "}) is None
    assert compile_cache_dir({}) == str(Path.home() / ".cache" / "jaxego" / "jax")


def test_cli_reproduce_runs_each_reproduction_and_writes_an_index(tmp_path, monkeypatch, capsys):
    """`jaxego reproduce` routes each reproduction's quick arguments and its own output folder
    to the sub-command, in order, and writes INDEX.md with each command, time and file; an
    unknown name is refused before anything runs (stand-in sub-commands, no compiles)."""
    import types
    from pathlib import Path

    import jaxego
    from jaxego import cli

    calls = []

    def fake(name, files):
        def add_arguments(p):
            p.add_argument("--out", type=Path)
            p.add_argument("--trials", type=int, default=500)

        def run(args):
            calls.append((name, args.trials, args.out))
            for f in files:
                (args.out / f).parent.mkdir(parents=True, exist_ok=True)
                (args.out / f).write_text(name)

        return types.SimpleNamespace(add_arguments=add_arguments, run=run)

    monkeypatch.setattr(cli, "COMMANDS", {
        "first-study": (fake("first-study", ["table.md", "figs/a.png"]), "first"),
        "second-study": (fake("second-study", []), "second"),
    })  # fmt: skip
    monkeypatch.setattr(cli, "REPRODUCTIONS", {"first-study": ["--trials", "7"],
                                               "second-study": [],
                                               "first-again": ["--trials", "3"]})  # fmt: skip
    # a reproduction that runs a sub-command with fixed arguments (as laser-window does)
    again_command = {"first-again": ("first-study", ["--trials", "9"])}
    monkeypatch.setattr(cli, "REPRODUCTION_COMMANDS", again_command)
    monkeypatch.setattr(cli, "_enable_compile_cache", lambda: None)
    assert cli.main(["reproduce", "--out", str(tmp_path), "--quick"]) == 0
    assert calls == [("first-study", 7, tmp_path / "first_study"),
                     ("second-study", 500, tmp_path / "second_study"),
                     ("first-study", 3, tmp_path / "first_again")]  # fmt: skip
    index = (tmp_path / "INDEX.md").read_text()
    assert index.index("## first-study") < index.index("## second-study")
    assert f"`jaxego first-study --trials 7 --out {tmp_path / 'first_study'}`" in index
    again = f"`jaxego first-study --trials 9 --trials 3 --out {tmp_path / 'first_again'}`"
    assert "## first-again" in index and again in index
    assert "- `figs/a.png`\n- `table.md`" in index
    assert "0 files in `second_study/`" in index and "- (no files)" in index
    assert f"jaxego {jaxego.__version__}" in index

    calls.clear()
    assert cli.main(["reproduce", "--out", str(tmp_path), "--only", "second-study"]) == 0
    assert calls == [("second-study", 500, tmp_path / "second_study")]
    with pytest.raises(SystemExit):
        cli.main(["reproduce", "--out", str(tmp_path), "--only", "second-study,nope"])
    assert len(calls) == 1  # refused before running anything
    capsys.readouterr()
    with pytest.raises(SystemExit):
        cli.main(["--version"])
    assert capsys.readouterr().out.strip() == f"jaxego {jaxego.__version__}"


def test_registration_study_refuses_bad_options_before_any_work(tmp_path, capsys):
    for argv, message in [(["--variances", "-1"], "--variances must be finite and positive"),
                          (["--variances", "nan"], "--variances must be finite and positive"),
                          (["--variances", "a"], "--variances must be comma-separated"),
                          (["--trials", "0"], "--trials must be at least 2"),
                          (["--points", "2,10"], "--points must all be at least 3")]:  # fmt: skip
        code = main(["registration-study", *argv, "--out", str(tmp_path / "o"), "--no-progress"])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and message in err[0], (argv, err)
    assert not (tmp_path / "o").exists()
