"""The ``delayshield`` command (cli.py)."""

import json
import subprocess
import sys

import pytest

from delayshield.cli import main

RUN_KEYS = {"steps", "stop_reason", "min_h", "final_state", "shield_active_steps",
            "first_unsafe_step", "outside_region_steps", "model_error_exceeded_steps"}


def test_reproduce_writes_figures_and_summary(tmp_path, capsys):
    code = main(["reproduce", "--out", str(tmp_path / "res"), "--json"])
    assert code == 0
    out = tmp_path / "res"
    for name in ("fig2_trajectory.png", "fig3_theta_sh.png", "fig4_uncompensated.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"compensated", "uncompensated"}
    comp, unc = summary["compensated"], summary["uncompensated"]
    assert set(comp) == RUN_KEYS and set(unc) == RUN_KEYS
    assert comp["steps"] == 600 and comp["stop_reason"] == "completed"
    assert comp["first_unsafe_step"] is None and comp["min_h"] >= -1e-9
    # no RobustMargin in the paper's example: no region or disturbance hypotheses to leave
    assert comp["outside_region_steps"] == comp["model_error_exceeded_steps"] == 0
    assert len(comp["final_state"]) == 3 and abs(comp["final_state"][1]) < 1e-3
    assert 30 < comp["shield_active_steps"] < 80
    assert unc["stop_reason"] == "no_permissive_input" and unc["steps"] < 600
    assert isinstance(unc["first_unsafe_step"], int)
    # --json prints the same summary on stdout
    assert json.loads(capsys.readouterr().out) == summary


def test_reproduce_options_and_text_report(tmp_path, capsys):
    code = main(["reproduce", "--out", str(tmp_path), "--steps", "120", "--tau", "2"])
    assert code == 0
    text = capsys.readouterr().out
    assert "tau=2" in text and "compensated run safe: yes" in text
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["compensated"]["steps"] == 120


def test_reproduce_exit_code_1_when_compensated_run_fails(tmp_path, capsys):
    # With T = 0.3 the paper's H is unstable (theta(t+1) = (1 - 10 T) theta(t)) and the
    # compensated run loses its permissive inputs: the safety claim fails, exit code 1.
    code = main(["reproduce", "--out", str(tmp_path), "--T", "0.3", "--steps", "300"])
    assert code == 1
    assert "compensated run safe: NO" in capsys.readouterr().out


@pytest.mark.parametrize("args", [["reproduce", "--out", "x", "--tau", "-1"],
                                  ["reproduce", "--out", "x", "--steps", "ten"],
                                  ["reproduce", "--out", "x", "--T", "0"],
                                  ["reproduce"], ["frobnicate"], []])
def test_usage_errors_exit_2(args, capsys):
    with pytest.raises(SystemExit) as info:
        main(args)
    assert info.value.code == 2
    assert "error" in capsys.readouterr().err


def test_console_script_help():
    result = subprocess.run([sys.executable, "-m", "delayshield.cli", "reproduce", "--help"],
                            capture_output=True, text=True, check=True)
    assert "--tau" in result.stdout and "fig2_trajectory.png" in result.stdout


@pytest.mark.parametrize("scenario", ["bicycle", "double_integrator"])
def test_run_scenario_writes_figure_and_json(tmp_path, capsys, scenario):
    code = main(["run", scenario, "--tau", "2", "--out", str(tmp_path), "--json"])
    assert code == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary) == {"compensated", "uncompensated"}
    assert set(summary["compensated"]) == RUN_KEYS
    assert summary["compensated"]["stop_reason"] == "completed"
    assert summary["compensated"]["first_unsafe_step"] is None
    assert summary["compensated"]["shield_active_steps"] > 0
    assert (tmp_path / "trajectory.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "shield_activity.png").exists()
    assert json.loads(capsys.readouterr().out) == summary


def test_run_rejects_unknown_scenario_and_solver(capsys):
    for args in (["run", "tricycle", "--out", "x"], ["run", "bicycle", "--out", "x",
                                                      "--solver", "cvxpy"]):
        with pytest.raises(SystemExit) as info:
            main(args)
        assert info.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_run_refused_configuration_exits_3(tmp_path, capsys):
    # the exact scalar solver cannot serve the two-input bicycle
    code = main(["run", "bicycle", "--out", str(tmp_path), "--solver", "scalar"])
    assert code == 3
    assert "n_u == 1" in capsys.readouterr().err


def test_unwritable_output_exits_4(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    code = main(["reproduce", "--out", str(blocker / "res"), "--steps", "20"])
    assert code == 4
    assert "delayshield: error:" in capsys.readouterr().err
