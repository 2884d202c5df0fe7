"""The README's first screen and its Python example stay true."""

import re
from pathlib import Path

import pytest

README = (Path(__file__).resolve().parent.parent / "README.md").read_text()
CI = (Path(__file__).resolve().parent.parent / ".ci" / "run").read_text()


def _bash_blocks() -> list[str]:
    return [b.strip() for b in re.findall(r"```bash\n(.*?)```", README, flags=re.S)]


def test_first_screen_has_install_demo_and_test_commands():
    first_two = _bash_blocks()[:2]
    assert "pip install -e" in first_two[0]
    assert "delayshield reproduce --out results/" in first_two[0]
    assert "python -m pytest" in first_two[1]
    # within the first screen (about 25 lines)
    assert README.index(first_two[1]) < len("\n".join(README.splitlines()[:25]))


def test_ci_runs_exactly_the_readme_test_command():
    test_command = _bash_blocks()[1]
    assert test_command in CI.splitlines()


def test_python_example_runs_and_prints_what_it_claims(capsys):
    code = re.findall(r"```python\n(.*?)```", README, flags=re.S)[0]
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    traj = namespace["traj"]
    assert traj.is_safe
    assert abs(traj.states[:, 0].max() - 2.0) < 1e-9
    assert capsys.readouterr().out.startswith("True 2.0")


def test_runtime_example_runs_and_prints_what_it_claims(capsys):
    block = next(b for b in re.findall(r"```python\n(.*?)```", README, flags=re.S)
             if "delayshield.runtime" in b)
    namespace: dict = {}
    exec(compile(block, "README.md", "exec"), namespace)
    assert capsys.readouterr().out.startswith("True 0 True")
    # on the virtual clock throughout (simulated compute times for both stages): the run
    # is the same on any machine, so these are facts of the run, not timing claims
    s = namespace["s"]
    assert s["clock"] == "virtual" and s["fast_overruns"] == 0 and s["held_releases"] == 0
    assert s["uncertified_steps"] == 0 and s["deadline_misses"] > 0


def test_gymnasium_example_runs():
    pytest.importorskip("gymnasium")
    code = next(b for b in re.findall(r"```python\n(.*?)```", README, flags=re.S)
                if "ShieldWrapper" in b)
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    info = namespace["info"]
    assert info["certified"] and info["psi"] >= 0
    assert namespace["obs"].shape == (3,)
    assert set(info) >= {"u_H", "u", "shield_active", "psi", "psi_values", "h", "cost"}


def test_signals_example_runs_and_prints_what_it_claims(capsys):
    block = next(b for b in re.findall(r"```python\n(.*?)```", README, flags=re.S)
                 if "with_signal" in b)
    namespace: dict = {}
    exec(compile(block, "README.md", "exec"), namespace)
    assert capsys.readouterr().out.startswith("True True")
    assert namespace["system"].n_x == 11 and namespace["system"].n_p == 8
