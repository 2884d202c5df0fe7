"""Sweep safety (issue #9): the output lock, workers that die with their parent, resume
validation, validated TOML values, size limits and small CLI fixes."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from delayshield.cli import main
from delayshield.errors import InvalidInputError, SweepConfigError, SweepLockedError
from delayshield.experiments.sweep import ROW_FIELDS, SweepConfig, run_sweep

# Augmented rollouts run in Python: slow enough (tens of seconds in all) that a test can
# act while the sweep is running; the test kills the sweep long before it finishes.
SLOW = """
[sweep]
name = "slow"
scenario = "unicycle"
steps = 600
rollouts = 400
seed = 0

[initial_states]
low = [-6.0, -1.0, -0.5]
high = [-3.0, 1.0, 0.5]

[grid]
mode = ["augmented"]
tau = [2]
"""


def _start_sweep(config: Path, out: Path, *extra: str) -> subprocess.Popen[bytes]:
    env = dict(os.environ, MPLBACKEND="Agg")
    cmd = [sys.executable, "-m", "delayshield", "sweep", str(config), "--out", str(out),
           "--no-progress", *extra]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _wait_for(cond, proc: subprocess.Popen[bytes], what: str, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        if proc.poll() is not None:
            err = proc.stderr.read().decode() if proc.stderr else ""
            pytest.fail(f"the sweep ended (exit {proc.returncode}) before {what}: {err}")
        time.sleep(0.05)
    proc.kill()
    pytest.fail(f"timed out waiting for {what}")


def _children() -> dict[int, list[int]]:
    """``ppid -> [pid, ...]`` of the live (not zombie) processes, from /proc."""
    tree: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        # the command name (field 2) is in parentheses and may contain spaces
        state, ppid = stat[stat.rindex(")") + 2 :].split()[:2]
        if state not in ("Z", "X"):
            tree.setdefault(int(ppid), []).append(int(entry))
    return tree


def _descendants(pid: int) -> set[int]:
    tree, out, todo = _children(), set(), [pid]
    while todo:
        for child in tree.get(todo.pop(), []):
            if child not in out:
                out.add(child)
                todo.append(child)
    return out


def _alive(pids: set[int]) -> set[int]:
    live = set()
    for pid in pids:
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            continue
        if stat[stat.rindex(")") + 2] not in ("Z", "X"):
            live.add(pid)
    return live


@pytest.fixture()
def slow_config(tmp_path: Path) -> Path:
    path = tmp_path / "slow.toml"
    path.write_text(SLOW)
    return path


# ------------------------------------------------------------------------------ A1: lock
def test_second_sweep_on_the_same_folder_is_refused_naming_the_holder(slow_config, tmp_path,
                                                                       capsys):
    out = tmp_path / "out"
    lock = out / ".delayshield.lock"
    proc = _start_sweep(slow_config, out, "--workers", "0")
    try:
        _wait_for(lambda: lock.exists() and lock.read_text().strip() == str(proc.pid), proc,
                  "the first sweep holds the lock")
        # the CLI: exit 3, the holder's pid in the message (with or without --resume)
        for extra in ([], ["--resume"]):
            code = main(["sweep", str(slow_config), "--out", str(out), "--workers", "0",
                         "--no-progress", *extra])
            err = capsys.readouterr().err
            assert code == 3
            assert f"pid {proc.pid}" in err and "locked" in err
        # the library: SweepLockedError
        with pytest.raises(SweepLockedError, match=f"pid {proc.pid}"):
            run_sweep(SweepConfig.from_toml(slow_config), out, resume=True, workers=0)
        assert proc.poll() is None, "the refused sweeps must not disturb the running one"
    finally:
        proc.kill()
        proc.wait()
    # flock is released by the kernel when the holder dies, even by SIGKILL
    res = run_sweep(SweepConfig.from_toml(slow_config), out, resume=True, workers=0,
                    max_rollouts=1)
    assert res.skipped + 1 == len(res.rows)


def test_study_locks_its_folder(tmp_path):
    from delayshield.experiments.executors import output_lock
    from delayshield.experiments.studies import run_study

    with output_lock(tmp_path), pytest.raises(SweepLockedError, match=f"pid {os.getpid()}"):
        # flock locks belong to the open file: a second lock in this process conflicts too
        run_study("robustness", tmp_path, rollouts=1, workers=0)
    assert not (tmp_path / "study.json").exists()


# ----------------------------------------------------------- A2: workers die with the parent
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_exit_when_the_sweep_process_is_killed(slow_config, tmp_path):
    proc = _start_sweep(slow_config, tmp_path / "out", "--workers", "2")
    workers: set[int] = set()

    def two_workers() -> bool:
        workers.clear()
        workers.update(_descendants(proc.pid))
        return len(workers) >= 2

    try:
        _wait_for(two_workers, proc, "two worker processes exist")
        time.sleep(1.0)  # let them pick up tasks
        workers.update(_descendants(proc.pid))
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    # they die at once (PR_SET_PDEATHSIG); the generous bound only ends a failing test on a
    # loaded machine, it is not a timing claim
    deadline = time.monotonic() + 60.0
    while _alive(workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    survivors = _alive(workers)
    for pid in survivors:  # do not leave them running if the test fails
        os.kill(pid, signal.SIGKILL)
    assert not survivors, f"workers {sorted(survivors)} outlived the killed sweep"


# --------------------------------------------------------------- A3: resume validates rows
TINY = {
    "sweep": {"name": "tiny", "scenario": "unicycle", "steps": 20, "rollouts": 3, "seed": 1},
    "initial_states": {"low": [-5.0, -0.5, -0.2], "high": [-4.0, 0.5, 0.2]},
    "grid": {"mode": ["compensated", "no_shield"]},
}


@pytest.fixture()
def tiny_sweep(tmp_path: Path) -> tuple[SweepConfig, Path, list[str]]:
    """A finished 2 x 3 sweep: the config, its folder and the lines of rollouts.csv."""
    cfg = SweepConfig.from_dict(TINY)
    out = tmp_path / "tiny"
    run_sweep(cfg, out, workers=0)
    lines = (out / "rollouts.csv").read_text().splitlines(keepends=True)
    assert len(lines) == 7
    return cfg, out, lines


def _resume_error(cfg: SweepConfig, out: Path, lines: list[str], capsys) -> str:
    (out / "rollouts.csv").write_text("".join(lines))
    with pytest.raises(InvalidInputError) as info:
        run_sweep(cfg, out, workers=0, resume=True)
    toml = out.parent / "tiny.toml"
    toml.write_text(_to_toml(TINY))
    code = main(["sweep", str(toml), "--out", str(out), "--resume", "--workers", "0",
                 "--no-progress"])
    err = capsys.readouterr().err
    assert code == 3, err
    assert str(info.value) in err
    return str(info.value)


def _to_toml(data: dict) -> str:
    def value(v):
        if isinstance(v, str):
            return f'"{v}"'
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    return "".join(f"[{section}]\n" + "".join(f"{k} = {value(v)}\n" for k, v in table.items())
                   for section, table in data.items())


@pytest.mark.parametrize(
    ("line", "edit", "message"),
    [
        (3, lambda f: f.__setitem__(ROW_FIELDS.index("min_h"), "low"),
         r"line 3: min_h: expected a number, got 'low'"),
        (2, lambda f: f.pop(), rf"line 2: expected {len(ROW_FIELDS)} fields, got "
                               rf"{len(ROW_FIELDS) - 1}"),
        (3, lambda f: f.__setitem__(ROW_FIELDS.index("cost_per_step"), "cheap"),
         r"line 3: cost_per_step: expected a number, got 'cheap'"),
        (3, lambda f: f.__setitem__(ROW_FIELDS.index("completed"), "maybe"),
         r"line 3: completed: expected True or False"),
        (4, lambda f: f.__setitem__(ROW_FIELDS.index("success"), "True"),
         r"line 4: success = True is not safe and completed and task_met"),
        (4, lambda f: f.__setitem__(ROW_FIELDS.index("delay_gain"), "0.5"),
         r"line 4: delay_gain = 0.5 does not match configuration"),
        (4, lambda f: f.__setitem__(2, "warp"), r"line 4: mode: unknown mode 'warp'"),
        (5, lambda f: f.__setitem__(0, "9"), r"line 5: config_id 9 is not a configuration"),
        (5, lambda f: f.__setitem__(0, "x"), r"line 5: config_id: expected an integer"),
        (3, lambda f: f.__setitem__(2, "no_shield"),
         r"line 3: mode = 'no_shield' does not match configuration 0"),
        (6, lambda f: f.__setitem__(1, "7"), r"line 6: rollout 7 is not an initial state"),
        (2, lambda f: f.__setitem__(ROW_FIELDS.index("safe"), "maybe"),
         r"line 2: safe: expected True or False"),
    ],
)
def test_resume_refuses_a_garbage_row_naming_file_and_line(tiny_sweep, capsys, line, edit,
                                                           message):
    import csv
    import io

    cfg, out, lines = tiny_sweep
    fields = next(csv.reader([lines[line - 1]]))
    edit(fields)
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(fields)
    lines[line - 1] = buf.getvalue()
    text = _resume_error(cfg, out, lines, capsys)
    assert str(out / "rollouts.csv") in text
    assert re.search(message, text), text


def test_resume_reports_duplicate_rollouts_with_both_lines(tiny_sweep, capsys):
    cfg, out, lines = tiny_sweep
    text = _resume_error(cfg, out, [*lines[:5], lines[2], *lines[5:]], capsys)
    assert re.search(r"rollouts\.csv lines 3 and 6 both hold rollout 1 of configuration 0",
                     text), text


def test_resume_drops_a_torn_last_line(tiny_sweep):
    cfg, out, lines = tiny_sweep
    (out / "rollouts.csv").write_text("".join(lines[:5]) + lines[5][:17])
    res = run_sweep(cfg, out, workers=0, resume=True)
    assert res.skipped == 4 and len(res.rows) == 6
    text = (out / "rollouts.csv").read_text()
    assert text.startswith("".join(lines[:5]))  # the complete rows are kept as they were
    assert sorted(text.splitlines(keepends=True)[5:]) == sorted(lines[5:])  # rerun exactly


def test_a_header_only_csv_does_not_block_a_new_run(tmp_path):
    cfg = SweepConfig.from_dict(TINY)
    out = tmp_path / "o"
    out.mkdir()
    (out / "rollouts.csv").write_text(",".join(ROW_FIELDS) + "\n")
    assert len(run_sweep(cfg, out, workers=0).rows) == 6


# ------------------------------------------------- A4: every TOML number finite, key named
@pytest.mark.parametrize(
    ("toml", "key"),
    [
        ('[initial_states]\nkind = "grid"\naxes = [[1, nan, 0.5, 3]]\n',
         r"initial_states\.axes\[0\] low: expected a finite number, got nan"),
        ('[initial_states]\nkind = "grid"\naxes = [[1, -0.5, inf, 3]]\n',
         r"initial_states\.axes\[0\] high: expected a finite number, got inf"),
        ("[initial_states]\nlow = [-5.0, -inf, 0.0]\n", r"initial_states\.low: .*finite"),
        ("[initial_states]\nbase = [nan, 0.0, 0.0]\n", r"initial_states\.base: .*finite"),
        ("[grid]\nT = [inf]\n", r"grid\.T: expected a finite number, got inf"),
        ("[grid]\ndisturbance = [nan]\n", r"grid\.disturbance: expected a finite number"),
        ("[grid]\nmargin = -inf\n", r"grid\.margin: expected a finite number"),
        ("[grid]\nmismatch = [0.0]\n", r"grid\.mismatch: expected a value in \(0, inf\)"),
        ("[grid]\nalphas = [[0.5, nan]]\n", r"grid\.alphas: expected a finite number"),
        ("[grid]\ntau = [true]\n", r"grid\.tau: expected an integer, got True"),
        ("[sweep]\nseed = 1.5\n", r"sweep\.seed: expected an integer, got 1\.5"),
        ('[initial_states]\nkind = "grid"\naxes = [[1, 0.0, 1.0, 3.0]]\n',
         r"initial_states\.axes\[0\] count: expected an integer, got the float 3\.0"),
    ],
)
def test_non_finite_or_out_of_range_values_are_refused_before_any_file(tmp_path, capsys,
                                                                       toml, key):
    path = tmp_path / "bad.toml"
    path.write_text("[sweep]\nsteps = 10\n" + toml if not toml.startswith("[sweep]") else toml)
    with pytest.raises(SweepConfigError, match=key):
        SweepConfig.from_toml(path)
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--workers", "0", "--no-progress"]) == 3
    assert re.search(key, capsys.readouterr().err)
    assert not out.exists(), "nothing may be written for a refused configuration"


def test_keyword_construction_is_validated_the_same_way():
    with pytest.raises(SweepConfigError, match=r"initial_states\.high: expected a finite"):
        SweepConfig(low=(-5.0, 0.0, 0.0), high=(-4.0, float("nan"), 0.0))
    with pytest.raises(SweepConfigError, match=r"grid\.T: expected a finite number"):
        SweepConfig(T=(float("inf"),))
    with pytest.raises(SweepConfigError, match=r"initial_states\.axes\[0\] low"):
        SweepConfig(state_kind="grid", axes=((1, float("nan"), 1.0, 3),))


# ---------------------------------------------------------------------- A5: size limits
@pytest.mark.parametrize(
    ("toml", "message"),
    [
        ("[sweep]\nrollouts = 1e9\n",
         r"sweep\.rollouts: expected an integer, got the float 1000000000\.0 \(write "
         r"1000000000"),
        ("[sweep]\nsteps = 1e12\n", r"sweep\.steps: expected an integer, got the float"),
        ("[sweep]\nrollouts = 1000000000\n",
         r"sweep: grid x rollouts \(1 configuration x 1000000000 initial states\) = "
         r"1000000000 exceeds the limit of 1000000 \(rollouts\); it would take about "
         r"\d+ days at ~1e\+06 steps/s and 1\.0 TB of result rows"),
        ('[sweep]\nrollouts = 2000\n[grid]\nmode = ["compensated", "no_shield"]\n'
         "tau = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]\nmargin = [0.0, 0.001, 0.002, 0.003, 0.004, "
         "0.005, 0.006, 0.007, 0.008, 0.009]\ndisturbance = [0.0, 0.1, 0.2, 0.3, 0.4]\n",
         r"sweep: grid x rollouts \(1000 configurations x 2000 initial states\) = 2000000 "
         r"exceeds the limit"),
        ('[initial_states]\nkind = "grid"\naxes = [[0, -6.0, -3.0, 10000], '
         "[1, -1.0, 1.0, 1000]]\n",
         r"initial_states\.axes \(points of the state grid\) = 10000000 exceeds the limit of "
         r"100000 \(grid_points\)"),
        ("[sweep]\nsteps = 10000000\n",
         r"sweep\.steps = 10000000 exceeds the limit of 1000000 \(steps\); it would take 10 s "
         r"and [\d.]+ GB per rollout"),
        ("[grid]\ntau = [1, 5000]\n", r"grid\.tau = 5000 exceeds the limit of 1000 \(delay\)"),
        ("[grid]\ntau = [600]\ndelay_mismatch = [600]\n",
         r"grid\.tau \+ grid\.delay_mismatch \(the plant's delay\) = 1200 exceeds"),
    ],
)
def test_sizes_above_the_limits_are_refused_with_an_estimate(tmp_path, capsys, toml, message):
    path = tmp_path / "big.toml"
    path.write_text(toml)
    with pytest.raises(InvalidInputError, match=message):
        SweepConfig.from_toml(path)
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--no-progress"]) == 3
    err = capsys.readouterr().err
    assert re.search(message, err) and ("--force" in err or "integer" in err)
    assert not out.exists()


def test_allow_large_lifts_the_sweep_limits():
    from delayshield.errors import SizeLimitError
    from delayshield.limits import allow_large

    data = {"sweep": {"rollouts": 2_000_000, "steps": 10}}
    with pytest.raises(SizeLimitError, match="allow_large"):
        SweepConfig.from_dict(data)
    with allow_large():
        cfg = SweepConfig.from_dict(data)
    assert cfg.n_configurations * cfg.n_initial_states == 2_000_000


@pytest.fixture()
def small_limits(monkeypatch):
    """Limits small enough that a request above them is cheap to run with --force."""
    from delayshield import limits

    monkeypatch.setitem(limits.LIMITS, "rollouts", 3)
    monkeypatch.setitem(limits.LIMITS, "steps", 20)


def test_force_runs_a_sweep_above_the_limits(tmp_path, capsys, small_limits):
    toml = tmp_path / "tiny.toml"
    toml.write_text(_to_toml(TINY))  # 2 configurations x 3 states = 6 > 3
    args = ["sweep", str(toml), "--out", str(tmp_path / "o"), "--workers", "0",
            "--no-progress", "--json"]
    assert main(args) == 3
    assert "(rollouts)" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    assert main([*args, "--force"]) == 0
    assert sum(a["rollouts"] for a in json.loads(capsys.readouterr().out)) == 6


def test_force_on_run_and_reproduce(tmp_path, capsys, small_limits):
    # tau = 2: the libraries of the other double-integrator runs (compiled once a run)
    args = ["run", "double_integrator", "--steps", "21", "--tau", "2", "--json"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 3
    assert "steps = 21 exceeds the limit of 20 (steps)" in capsys.readouterr().err
    assert main([*args, "--out", str(tmp_path / "b"), "--force"]) == 0
    assert json.loads(capsys.readouterr().out)["compensated"]["steps"] == 21
    rep = ["reproduce", "--steps", "21", "--json"]
    assert main([*rep, "--out", str(tmp_path / "c")]) == 3
    capsys.readouterr()
    assert main([*rep, "--out", str(tmp_path / "d"), "--force"]) == 0


@pytest.mark.parametrize("command", [["run", "unicycle"], ["reproduce"]])
def test_cli_steps_and_tau_limits(tmp_path, capsys, command):
    out = ["--out", str(tmp_path / "o")]
    for bad in (["--steps", "1e12"], ["--steps", "10**12"], ["--steps", "2.5"]):
        with pytest.raises(SystemExit) as info:
            main([*command, *out, *bad])
        assert info.value.code == 2
        assert "expected a non-negative integer" in capsys.readouterr().err
    assert main([*command, *out, "--steps", str(10**12)]) == 3
    assert ("steps = 1000000000000 exceeds the limit of 1000000 (steps)"
            in capsys.readouterr().err)
    assert main([*command, *out, "--tau", "10000"]) == 3
    err = capsys.readouterr().err
    assert "tau = 10000 exceeds the limit of 1000 (delay)" in err and "--force" in err
    assert not (tmp_path / "o").exists()


# --------------------------------------------------------------------- A6: small CLI items
@pytest.mark.parametrize("command", [["reproduce"], ["run", "unicycle"],
                                     ["sweep", "examples/sweep.toml"], ["study", "delay"]])
def test_empty_out_is_a_usage_error(command, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as info:
        main([*command, "--out", ""])
    assert info.value.code == 2
    assert "--out: expected a directory, got an empty string" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_binary_sweep_file_is_a_refused_configuration(tmp_path, capsys):
    path = tmp_path / "binary.toml"
    path.write_bytes(b"\xff\xfe\x00garbage")
    assert main(["sweep", str(path), "--out", str(tmp_path / "o")]) == 3
    assert "is not UTF-8 text" in capsys.readouterr().err


def test_missing_sweep_file_exits_4_as_the_help_says(tmp_path, capsys):
    code = main(["sweep", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o")])
    assert code == 4
    assert "nope.toml" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    help_text = subprocess.run([sys.executable, "-m", "delayshield", "sweep", "--help"],
                               capture_output=True, text=True, check=True).stdout
    assert "4 when CONFIG.toml or its scenario file cannot be read" in " ".join(
        help_text.split())


def test_run_study_refuses_unknown_options(tmp_path):
    from delayshield.experiments.studies import run_study

    with pytest.raises(InvalidInputError, match=r"does not know the option\(s\) tau_list"):
        run_study("delay", tmp_path, rollouts=1, workers=0, tau_list=(1,))
    with pytest.raises(InvalidInputError, match=r"gains.*\(its options: high, low, scenario\)"):
        run_study("robustness", tmp_path, gains=(0.5,))
    assert not (tmp_path / "study.json").exists()


def test_resume_after_a_torn_header_starts_the_file_afresh(tiny_sweep):
    cfg, out, lines = tiny_sweep
    (out / "rollouts.csv").write_text(lines[0][:20])
    res = run_sweep(cfg, out, workers=0, resume=True)
    assert res.skipped == 0 and len(res.rows) == 6
    text = (out / "rollouts.csv").read_text().splitlines(keepends=True)
    assert text[0] == lines[0] and sorted(text[1:]) == sorted(lines[1:])


def test_a_study_above_the_limits_is_refused(tmp_path):
    from delayshield.errors import SizeLimitError
    from delayshield.experiments.studies import run_study

    with pytest.raises(SizeLimitError, match=r"10 configurations x 10000000 initial states"):
        run_study("robustness", tmp_path, rollouts=10_000_000, workers=0)
    assert not (tmp_path / "sweeps").exists()


def test_resume_refuses_a_csv_of_an_older_version_by_name(tiny_sweep, capsys):
    """A rollouts.csv written before the completion/success/cost-per-step columns existed
    is refused with a message that names the missing columns (it cannot be validated)."""
    import csv
    import io

    cfg, out, lines = tiny_sweep
    old = [f for f in ROW_FIELDS if f not in (
        "delay_gain", "completed", "task_met", "success", "projected_fraction",
        "clipped_fraction", "horizon_cost", "cost_per_step")]
    assert len(old) == 19  # the previous format
    rows = list(csv.DictReader(lines))
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=old, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    text = _resume_error(cfg, out, buf.getvalue().splitlines(keepends=True), capsys)
    assert "older delayshield" in text and "completed, task_met, success" in text, text
    assert "new folder" in text
