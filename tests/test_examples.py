"""Every script in examples/ and every code snippet of the user guide runs and exits 0.

A script with a ``--clock`` option (real or virtual) runs on the virtual clock here: tests
assert no timing, and a timing-dependent feature is tested on the virtual clock.
"""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = sorted((ROOT / "examples").glob("*.py")) + sorted(
    (ROOT / "docs" / "snippets").glob("*.py"))


@pytest.mark.parametrize("script", EXAMPLES, ids=[f"{p.parent.name}/{p.name}" for p in EXAMPLES])
def test_example_runs(script, tmp_path):
    text = script.read_text()
    for module in ("gymnasium", "control", "dask", "mujoco", "stable_baselines3"):
        if re.search(rf"^\s*(import|from) {module}\b", text, flags=re.M):
            # an extra: all are in dev but mujoco (extra mujoco) and sb3 (optional, not in CI)
            pytest.importorskip(module)
    env = dict(os.environ, MPLBACKEND="Agg")
    args = ["--clock", "virtual"] if '"--clock"' in text else []
    result = subprocess.run([sys.executable, str(script), *args], cwd=tmp_path, env=env,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip()


def test_there_are_examples():
    assert len(EXAMPLES) >= 1
