"""The README's Python quick starts run as written, and say what they claim."""

import re
from pathlib import Path

import numpy as np
import pytest

from jaxego import result_index

README = Path(__file__).parent.parent / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), re.S)


def test_readme_is_short_and_has_its_two_commands():
    text = README.read_text(encoding="utf-8")
    assert len(text.encode()) <= 12_000
    commands = re.findall(r"```bash\n(.*?)```", text, re.S)[0]
    assert 'python -m pip install -q -e ".[test]" && python -m pytest -n 2 -q' in commands
    ci = (README.parent / ".ci" / "run").read_text(encoding="utf-8")
    assert "pytest -n 2 -q" in ci


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_quick_start_runs(index, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(BLOCKS[index], f"README block {index}", "exec"), namespace)
    if "res" in namespace and hasattr(namespace["res"], "health"):  # laser odometry
        res = namespace["res"]
        assert res.poses.shape == (300, 3) and np.all(np.isfinite(res.poses))
        assert sum(res.health()["actions"].values()) == 299
    elif "tuned" in namespace:  # tuning: the NLL falls
        tuned = namespace["tuned"]
        assert float(tuned.final_loss) < float(tuned.initial_loss)
    elif "sol" in namespace:  # registration: the motion is recovered
        sol = namespace["sol"]
        np.testing.assert_allclose(np.asarray(sol.translation), [100.0, 0.0, 20.0], atol=1e-6)
        np.testing.assert_allclose(np.asarray(sol.rotation), np.asarray(namespace["R"]), atol=1e-9)
    elif "res" in namespace:  # one scan match: within 4σ of the truth
        res, pair = namespace["res"], namespace["pair"]
        assert int(result_index(res.result)) == 0
        e = np.asarray(res.mean - pair.truth)
        assert float(e @ np.linalg.solve(np.asarray(res.covariance), e)) < 16.0
