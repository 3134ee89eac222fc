"""The study kernel's aggregates and the CLI end to end (tiny sizes)."""

import json

import jax.random as jr
import numpy as np
import pytest

from jaxego.cli import main
from jaxego.experiments import check_paper_claims, registration_study


def test_registration_study_aggregates_and_claims():
    methods = (
        ("euclidean", "euclidean", "closed_form"),
        ("ml (paper GN)", "ml", "paper"),
        ("ml (joint)", "ml", "joint"),
    )
    st = registration_study(
        jr.PRNGKey(1),
        num_trials=40,
        point_counts=(10, 40),
        pixel_variances=(0.5,),
        methods=methods,
        progress=False,
    )
    assert st.mean_translation_error.shape == (1, 2, 3)
    assert np.all(st.failure_rate == 0)
    # more points → smaller errors, for every method
    assert np.all(st.mean_translation_error[0, 1] < st.mean_translation_error[0, 0])
    # ML beats Euclidean (paper B), joint ML beats the paper's centroid GN
    assert np.all(st.mean_translation_error[0, :, 1] < st.mean_translation_error[0, :, 0])
    assert np.all(st.mean_translation_error[0, :, 2] < st.mean_translation_error[0, :, 1])
    # CRLB is a lower bound for the (near-)efficient joint ML up to sampling noise of 40 trials
    assert np.all(st.mse_over_crlb_translation[0, :, 2] > 0.6)
    claims = check_paper_claims(st)
    assert any("beats Euclidean in translation in 100 %" in c for c in claims)


def test_registration_study_chunks_equal_one_vmap():
    """Trials run as `lax.map` over vmapped chunks (with a remainder chunk) give the same
    numbers as one vmap over the whole cell (to rounding: the batch shape changes XLA's
    vectorised evaluation order)."""
    kwargs = dict(
        num_trials=5,
        point_counts=(8, 12),
        pixel_variances=(0.5,),
        methods=(("euclidean", "euclidean", "closed_form"),),
        progress=False,
    )
    chunked = registration_study(jr.PRNGKey(2), batch_size=2, **kwargs)
    whole = registration_study(jr.PRNGKey(2), batch_size=5, **kwargs)
    for name in ("mean_translation_error", "mean_rotation_error", "mean_nees", "crlb_translation"):
        np.testing.assert_allclose(getattr(chunked, name), getattr(whole, name), rtol=1e-9)
    assert np.all(chunked.mean_translation_error > 0)
    with pytest.raises(ValueError, match="batch_size"):
        registration_study(jr.PRNGKey(2), batch_size=0, **kwargs)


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
