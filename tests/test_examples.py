"""Every script in examples/ and every code snippet of the user guide runs and exits 0.

A script with a ``--clock`` option (real or virtual) runs on the virtual clock here: tests
assert no timing, and a timing-dependent feature is tested on the virtual clock. Scripts
with size options run small (:data:`SMALL`): the test checks that they run headless and
what they conclude, not the numbers of a full-length run.
"""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = sorted((ROOT / "examples").glob("*.py")) + sorted(
    (ROOT / "docs" / "snippets").glob("*.py"))


SMALL = {
    # 3 evaluation episodes, 2 cross-entropy iterations of 6 policies per case (default 10,
    # 6, 12): the unshielded search still learns to cross the disc, the shield still keeps
    # every episode out of it (checked below, from the JSON)
    "examples/gym_shielded_agents.py": ["--episodes", "3", "--iterations", "2",
                                        "--population", "6", "--json"],
    # a real-clock smoke run of 20 periods (1 s) instead of 100 (5 s): it asserts no timing
    "examples/realtime_mpc.py": ["--steps", "20"],
}
"""Size options of the scripts that have them (by ``folder/file``, as the test ids)."""


def _check_gym_shielded_agents(stdout):
    rows = json.loads(stdout)
    assert len(rows) == 8  # tau 0 and 2, shield off and on, random and cross-entropy
    assert all(r["violations"] == 0 for r in rows if r["shielded"])
    assert all(r["violations"] > 0 for r in rows
               if not r["shielded"] and r["agent"] == "cross-entropy")


CHECKS = {"examples/gym_shielded_agents.py": _check_gym_shielded_agents}
"""What a script's output must say, beyond exit code 0 (by ``folder/file``)."""


def _name(path):
    return f"{path.parent.name}/{path.name}"


@pytest.mark.parametrize("script", EXAMPLES, ids=[_name(p) for p in EXAMPLES])
def test_example_runs(script, tmp_path):
    text = script.read_text()
    for module in ("gymnasium", "control", "dask", "mujoco", "stable_baselines3"):
        if re.search(rf"^\s*(import|from) {module}\b", text, flags=re.M):
            # an extra: all are in dev but mujoco (extra mujoco) and sb3 (optional, not in CI)
            pytest.importorskip(module)
    env = dict(os.environ, MPLBACKEND="Agg")
    args = ["--clock", "virtual"] if '"--clock"' in text else []
    args += SMALL.get(_name(script), [])
    result = subprocess.run([sys.executable, str(script), *args], cwd=tmp_path, env=env,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip()
    if _name(script) in CHECKS:
        CHECKS[_name(script)](result.stdout)


def test_small_options_are_options_of_their_scripts():
    scripts = {_name(p): p for p in EXAMPLES}
    assert set(CHECKS) <= set(scripts)
    for name, args in SMALL.items():
        text = scripts[name].read_text()
        for option in (a for a in args if a.startswith("--")):
            assert f'"{option}"' in text, (name, option)


def test_there_are_examples():
    assert len(EXAMPLES) >= 1
