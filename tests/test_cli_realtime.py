"""``delayshield realtime`` (virtual clock runs, outputs, usage errors) and the timeline figure.

Everything runs on the virtual clock: no timing assertions.
"""

import json

import pytest

from delayshield.cli import main

SUMMARY_KEYS = {
    "steps", "safe", "min_h", "uncertified_steps", "deadline_misses", "fallback_steps",
    "fast_overruns", "shield_active_steps", "nominal_latency", "shield_latency", "tau_h",
    "tau_s", "scenario", "nominal", "nominal_profile", "clock",
}
FILES = ("summary.json", "telemetry.csv", "telemetry.json", "timeline.png")


@pytest.fixture(scope="module")
def overrun_run(tmp_path_factory):
    """The unicycle, paper nominal, simulated compute times that overrun (200 steps)."""
    out = tmp_path_factory.mktemp("realtime")
    code = main(["realtime", "unicycle", "--nominal", "paper", "--clock", "virtual",
                 "--compute-time", "overrun:0.04,0.2,0.06", "--nominal-delay", "2",
                 "--steps", "200", "--out", str(out)])
    return code, out


def test_virtual_overrun_run_is_safe_with_deadline_misses(overrun_run):
    code, out = overrun_run
    assert code == 0
    for name in FILES:
        assert (out / name).stat().st_size > 0, name
    assert (out / "timeline.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((out / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(summary)
    assert summary["steps"] == 200
    assert summary["safe"] is True and summary["min_h"] >= 0.0
    assert summary["uncertified_steps"] == 0
    assert summary["deadline_misses"] > 0
    assert summary["scenario"] == "unicycle" and summary["nominal"] == "paper"
    assert summary["clock"] == "virtual"
    assert summary["nominal_profile"] is None  # the delay was given
    # tau_h = 2: the 0.1 s overruns start after their instant and miss their slot
    assert summary["tau_h"] == 2 and summary["tau_s"] == 1
    for key in ("p50", "p99", "max"):
        assert summary["nominal_latency"][key] > 0
        assert summary["shield_latency"][key] > 0
    assert summary["nominal_latency"]["max"] == pytest.approx(0.1)
    telemetry = json.loads((out / "telemetry.json").read_text())
    assert telemetry["summary"]["steps"] == 200
    lines = (out / "telemetry.csv").read_text().splitlines()
    assert lines[0].startswith("k,") and len(lines) == 201


def test_json_output_parses_and_measures_the_nominal(tmp_path, capsys):
    code = main(["realtime", "unicycle", "--steps", "30", "--json", "--out", str(tmp_path)])
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads((tmp_path / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(printed)
    profile = printed["nominal_profile"]  # --nominal-delay auto measured the nominal
    assert profile["n"] == 50 and profile["p99"] > 0
    assert printed["tau_h"] >= 1


@pytest.mark.parametrize("argv, message", [
    (["--compute-time", "gamma:1"], "unknown compute-time model"),
    (["--compute-time", "overrun:0.04,0.2"], "expected overrun"),
    (["--compute-time", "fixed:0.01", "--clock", "real"], "--compute-time"),
    (["--executor", "process"], "--executor is for --clock real"),
    (["--compute-time", "never"], "give --nominal-delay K"),
    (["--nominal-delay", "soon"], "expected 'auto'"),
])
def test_usage_errors_exit_2(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["realtime", "unicycle", *argv, "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "summary.json").exists()


def test_unknown_scenario_exits_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["realtime", "no_such_scenario", "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_mpc_nominal_virtual_clock(tmp_path, capsys):
    code = main(["realtime", "unicycle", "--nominal", "mpc", "--clock", "virtual", "--steps",
                 "40", "--horizon", "10", "--out", str(tmp_path)])
    assert code == 0
    text = capsys.readouterr().out
    assert "nominal latency (mpc" in text and "tau_h = " in text
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["nominal"] == "mpc" and summary["horizon"] == 10
    assert summary["safe"] and summary["uncertified_steps"] == 0
    assert summary["nominal_profile"]["n"] == 50
    assert summary["nominal_computations"] > 0


def test_plot_timeline_writes_a_png(tmp_path):
    from delayshield.plotting import plot_timeline
    from delayshield.runtime import Fixed, Runtime, RuntimeConfig, SimulatedPlant
    from delayshield.systems import unicycle

    system = unicycle.make_system()
    config = RuntimeConfig(period=0.05, nominal_delay=1, executor="simulated",
                           nominal_compute_time=Fixed(0.07), fast_compute_time=Fixed(0.001))
    tel = Runtime(system, unicycle.make_barrier(system), unicycle.nominal, config,
                  backend="python").run(SimulatedPlant(system, unicycle.X0), steps=20)
    assert tel.deadline_misses > 0
    path = plot_timeline(tel, tmp_path / "sub" / "timeline.png", title="t")
    assert path == tmp_path / "sub" / "timeline.png"
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_unpicklable_nominal_with_the_process_executor_exits_2(tmp_path, capsys):
    # the bicycle's own nominal is a closure: it cannot be sent to a worker process
    code = main(["realtime", "bicycle", "--clock", "real", "--executor", "process",
                 "--out", str(tmp_path)])
    assert code == 2
    assert "--executor thread" in capsys.readouterr().err


def test_unwritable_output_exits_4(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    code = main(["realtime", "unicycle", "--steps", "5", "--out", str(blocker / "res")])
    assert code == 4
    assert "delayshield: error:" in capsys.readouterr().err


def test_paper_mode_falls_behind_when_the_nominal_is_slower_than_a_period(tmp_path):
    """--mode paper: the nominal runs inside the loop; at 0.09 s per call against T = 0.05
    the serial loop falls further behind every step, its commits come too late and the
    actuator holds (flagged): the run is not certified (exit 1)."""
    code = main(["realtime", "unicycle", "--mode", "paper", "--shield-delay", "2",
                 "--compute-time", "fixed:0.09", "--fast-compute-time", "fixed:0.0001",
                 "--steps", "60", "--out", str(tmp_path)])
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert code == 1
    assert summary["mode"] == "paper" and summary["tau_h"] == summary["tau_s"] == 2
    assert summary["nominal_computations"] == 0  # no slow stage
    assert summary["fast_overruns"] >= 55 and summary["uncertified_steps"] > 0
    assert summary["max_lateness"] == pytest.approx(59 * 0.0401, abs=1e-6)  # 0.09 + 1e-4 - T


def test_paper_mode_keeps_up_with_a_nominal_faster_than_a_period(tmp_path):
    code = main(["realtime", "unicycle", "--mode", "paper", "--compute-time", "fixed:0.04",
                 "--fast-compute-time", "fixed:0.0001", "--out", str(tmp_path)])
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert code == 0 and summary["fast_overruns"] == 0
    assert summary["shield_active_steps"] == 56  # the paper's run, step for step
    # a full-length run: the scenario's task is judged, and met (exit 0, verdict ok)
    assert summary["task_judged"] and summary["task_met"] and summary["verdict"] == "ok"


def test_mpc_plan_fills_the_slots_between_computations(tmp_path):
    code = main(["realtime", "unicycle", "--nominal", "mpc", "--plan", "--horizon", "10",
                 "--compute-time", "fixed:0.12", "--nominal-delay", "3", "--workers", "1",
                 "--steps", "60", "--out", str(tmp_path)])
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert code == 0 and summary["plan"] is True
    assert summary["fallback_steps"] == 3  # before the first plan arrived
    assert summary["nominal_computations"] == 20


def test_infeasible_run_writes_its_outputs_and_exits_1(tmp_path, monkeypatch):
    from delayshield.systems import SCENARIOS, unicycle

    def tight(**kw):
        system = unicycle.make_system(max_turn_rate=1.0)
        base = unicycle.make_scenario(**kw)
        return base.__class__(**{**base.__dict__, "system": system, "plant": None,
                                 "barriers": (unicycle.make_barrier(system),),
                                 "x0": unicycle.X0 * 0 + [-2.0, 0.0, 0.0], "steps": 100})

    monkeypatch.setitem(SCENARIOS, "tight_unicycle", tight)
    code = main(["realtime", "tight_unicycle", "--compute-time", "fixed:0.04",
                 "--out", str(tmp_path)])
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert code == 1
    assert summary["stop_reason"] == "infeasible" and "no permissive input" in summary[
        "infeasible"]
    assert 0 < summary["steps"] < 100 and summary["uncertified_steps"] == 0
    assert (tmp_path / "timeline.png").stat().st_size > 0


def test_summary_explains_why_the_profile_and_the_in_run_latencies_differ(tmp_path, capsys):
    """Issue 22: nominal_profile p50 against the in-run p50 without a word; the summary now
    says which calls each timed, and gives the in-run p50 of the same first calls."""
    assert main(["realtime", "unicycle", "--steps", "60", "--out", str(tmp_path),
                 "--no-progress"]) == 0
    out = capsys.readouterr().out
    summary = json.loads((tmp_path / "summary.json").read_text())
    note = summary["latency_note"]
    assert note.startswith("latency: the two figures time different calls.")
    assert f"timed {summary['nominal_profile']['n']} calls before the run" in note
    assert "its first 50 computations had p50" in note and note in out


def test_auto_nominal_delay_covers_the_0999_quantile_with_slack(tmp_path, capsys):
    """Issue 22: with the 0.99 quantile and no slack, computations of exactly 0.1 s got
    tau_h = 2 at T = 0.05 s and missed every slot (they start after the fast stage); the
    0.999 quantile plus 5 % of the period (2.5 ms) gives tau_h = 3: no misses."""
    assert main(["realtime", "unicycle", "--compute-time", "overrun:0.04,0.2,0.06",
                 "--steps", "200", "--out", str(tmp_path), "--no-progress"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["tau_h"] == 3 and summary["deadline_misses"] == 0
    assert "0.999 quantile of 5000 samples of --compute-time + 2.5 ms slack" in (
        capsys.readouterr().out)


# ------------------------------------------- issue 18: limits, errors, verdicts, nothing lost

_SCENARIOS = '''
import dataclasses
import numpy as np
from delayshield.systems import unicycle

CALLS = {"n": 0}


def never_met(T=0.05):
    return dataclasses.replace(unicycle.make_scenario(T=T), task_met=lambda states: False)


def _failing(error, at):
    def nominal(x):
        x = np.asarray(x, dtype=float)  # numbers only: not traced, called at every step
        CALLS["n"] += 1
        if CALLS["n"] == at:
            raise error
        return unicycle.nominal(x)
    return nominal


def crashing(T=0.05):
    return dataclasses.replace(unicycle.make_scenario(T=T),
                               nominal=_failing(RuntimeError("policy crashed"), 40))


def interrupted(T=0.05):
    return dataclasses.replace(unicycle.make_scenario(T=T),
                               nominal=_failing(KeyboardInterrupt(), 40))
'''


@pytest.fixture
def scenarios(tmp_path):
    path = tmp_path / "sc.py"
    path.write_text(_SCENARIOS)
    return path


@pytest.mark.parametrize(("argv", "code", "message"), [
    (["--steps", str(10**12)], 3, "exceeds the limit of 1000000 (steps)"),
    (["--workers", str(10**6), "--nominal-delay", "2"], 3, "limit of 256 (workers)"),
    (["--clock", "real", "--period", "1e10", "--steps", "3"], 3, "(real_time)"),
    (["--compute-time", "lognormal:0,1000"], 2, "LogNormal.median must be a positive"),
    (["--compute-time", "lognormal:0.01,1000"], 2, "quantile of --compute-time is infinite"),
])
def test_realtime_refuses_with_the_documented_code(tmp_path, capsys, argv, code, message):
    """Issue 18: these exited 1 ("unsafe") with a raw traceback, or hung."""
    try:
        got = main(["realtime", "unicycle", *argv, "--out", str(tmp_path)])
    except SystemExit as exc:  # argparse's usage errors
        got = exc.code
    assert got == code
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_realtime_overflowing_compute_time_runs_and_is_degraded(tmp_path, capsys):
    """A log-normal with sigma 1000 overflows a float: those computations never end (no raw
    OverflowError); the run is safe but degraded (exit 5)."""
    code = main(["realtime", "unicycle", "--compute-time", "lognormal:0.01,1000",
                 "--nominal-delay", "2", "--steps", "100", "--fast-compute-time",
                 "fixed:0.0001", "--out", str(tmp_path)])
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert code == 5 and summary["safe"] and summary["verdict"] == "degraded"
    captured = capsys.readouterr()
    assert "verdict: degraded" in captured.out and "warning:" in captured.out
    assert "verdict degraded" in captured.err and "(exit code 5)" in captured.err


def test_realtime_task_not_met_exits_6(tmp_path, scenarios):
    code = main(["realtime", f"{scenarios}:never_met", "--compute-time", "fixed:0.04",
                 "--nominal-delay", "1", "--fast-compute-time", "fixed:0.0001", "--out",
                 str(tmp_path)])
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert code == 6 and summary["task_met"] is False and summary["task_judged"] is True
    assert summary["verdict"] == "task_not_met" and not summary["degraded"]


@pytest.mark.parametrize(("function", "code", "reason"), [
    ("crashing", 7, "nominal_error"), ("interrupted", 130, "interrupted")])
def test_realtime_writes_the_record_when_the_run_is_stopped(tmp_path, scenarios, capsys,
                                                            function, code, reason):
    """Issue 18: an exception in the run lost everything; the CLI now writes what was
    recorded and exits with the documented code."""
    assert main(["realtime", f"{scenarios}:{function}", "--mode", "paper",
                 "--compute-time", "fixed:0.01", "--fast-compute-time", "fixed:0.0001",
                 "--out", str(tmp_path)]) == code
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["stop_reason"] == reason and 0 < summary["steps"] < 600
    lines = (tmp_path / "telemetry.csv").read_text().splitlines()
    assert len(lines) == summary["steps"] + 1
    assert f"stopped at step {summary['steps']} ({reason})" in capsys.readouterr().out


def test_run_writes_the_record_when_the_nominal_crashes(tmp_path, scenarios, capsys):
    assert main(["run", f"{scenarios}:crashing", "--out", str(tmp_path)]) == 7
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["aborted"]["mode"] == "compensated"
    assert summary["aborted"]["error"] == "RuntimeError: policy crashed"
    assert summary["compensated"]["stop_reason"] == "controller_error"
    assert 0 < summary["compensated"]["steps"] < 600
    assert "Traceback" not in capsys.readouterr().err


def test_check_and_sweep_refuse_with_code_3(tmp_path, capsys):
    assert main(["check", "unicycle", "--samples", str(10**9), "--input-low=-10",
                 "--input-high=10"]) == 3
    assert "limit of 10000000 (samples)" in capsys.readouterr().err
    config = tmp_path / "s.toml"
    config.write_text('[sweep]\nname = "s"\nsteps = 5\nrollouts = 1\n[grid]\ntau = [1]\n'
                      '[initial_states]\nkind = "uniform"\nlow = [-6.0, -1.0, -0.5]\n'
                      'high = [-3.0, 1.0, 0.5]\n')
    assert main(["sweep", str(config), "--scheduler", "bogus", "--out",
                 str(tmp_path / "o"), "--no-progress"]) == 3
    err = capsys.readouterr().err
    assert "scheduler must be 'local:N'" in err and "Traceback" not in err


def test_help_documents_the_exit_codes(capsys):
    with pytest.raises(SystemExit):
        main(["realtime", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for phrase in ("5 when safe and certified but degraded", "6 when safe, certified and not "
                   "degraded but the task was not met", "7 when the run was aborted by an "
                   "exception", "130 when interrupted"):
        assert phrase in text
