"""The docs site builds without a warning (`mkdocs build --strict`): every page in the nav
exists, every link resolves, every public name's docstring renders."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).parent.parent


def test_docs_build_strict(tmp_path):
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d",
                           str(tmp_path / "site")], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    api = (tmp_path / "site" / "api" / "scan_matching" / "index.html").read_text()
    assert "plan_lattice" in api and "MatchParameters" in api
    assert (tmp_path / "site" / "examples" / "04_intel_laser_odometry" / "index.html").is_file()
