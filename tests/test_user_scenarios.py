"""Your own scenarios everywhere: ``MODULE:FUNCTION`` and ``FILE.py:FUNCTION`` specs."""

import json
import multiprocessing
import pickle
import shutil
import sys
from pathlib import Path

import pytest

import delayshield as ds
from delayshield.cli import main
from delayshield.errors import SweepConfigError
from delayshield.experiments import executors
from delayshield.experiments.config import SweepConfig
from delayshield.experiments.scenario_run import run_scenario
from delayshield.experiments.studies import run_study
from delayshield.experiments.sweep import run_sweep
from delayshield.systems import (
    ScenarioFileNotFoundError,
    ScenarioSpecError,
    normalize_scenario_spec,
    resolve_scenario,
)
from delayshield.systems._resolve import MODULE_PREFIX

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "my_scenarios.py"

BROKEN = '''
from delayshield.systems import Scenario

def returns_int(T=0.1):
    return 42

def raises(T=0.1):
    return helper(T)

def helper(T):
    raise ValueError(f"no cart at T={T}")

def no_keywords():
    import my_scenarios
    return my_scenarios.make()

NOT_A_FUNCTION = 3
'''


@pytest.fixture
def user_dir(tmp_path, monkeypatch):
    """A folder with the example scenario file (and a broken one) as the current directory."""
    shutil.copy(EXAMPLE, tmp_path / "my_scenarios.py")
    (tmp_path / "broken.py").write_text(BROKEN)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))  # for the module:function form and broken.py
    return tmp_path


def _summary(folder):
    return json.loads((Path(folder) / "summary.json").read_text())


# ------------------------------------------------------------------------------ resolving
def test_run_file_scenario_matches_the_scenario_object(user_dir, capsys):
    assert main(["run", "my_scenarios.py:make", "--tau", "2", "--out", "cli"]) == 0
    out = capsys.readouterr().out
    assert "delayshield run my_scenarios.py:make: tau=2" in out
    import my_scenarios

    direct = run_scenario(my_scenarios.make(), 2).summary()
    assert _summary("cli") == json.loads(json.dumps(direct))
    assert direct["compensated"]["stop_reason"] == "completed"
    assert direct["uncompensated"]["stop_reason"] == "no_permissive_input"


def test_module_function_and_dotted_relative_path_forms(user_dir, capsys):
    sub = user_dir / "dir"
    sub.mkdir()
    shutil.copy(EXAMPLE, sub / "cart.py")
    assert main(["run", "my_scenarios:make", "--tau", "2", "--steps", "30", "--out", "a",
                 "--json"]) == 0
    assert main(["run", "./dir/cart.py:make", "--tau", "2", "--steps", "30", "--out", "b",
                 "--json"]) == 0
    assert _summary("a") == _summary("b")
    capsys.readouterr()


def test_file_is_loaded_once_under_a_path_encoded_name(user_dir):
    a = resolve_scenario("my_scenarios.py:make")
    b = resolve_scenario(str(user_dir / "my_scenarios.py") + ":make")
    assert a.function is b.function
    module = sys.modules[a.function.__module__]
    assert module.__name__.startswith(MODULE_PREFIX)
    assert module.__file__ == str(user_dir / "my_scenarios.py")
    assert a.spec == f"{user_dir / 'my_scenarios.py'}:make"
    assert pickle.loads(pickle.dumps(a)).spec == a.spec
    # a function of the file pickles by reference to that module name
    assert pickle.loads(pickle.dumps(a.function)) is a.function


def test_normalize_and_registry_names(tmp_path):
    assert normalize_scenario_spec("unicycle") == "unicycle"
    assert normalize_scenario_spec("pkg.mod:make") == "pkg.mod:make"
    assert normalize_scenario_spec("s.py:make", tmp_path) == f"{tmp_path / 's.py'}:make"
    assert resolve_scenario("cruise")(T=0.2).T == 0.2


# ------------------------------------------------------------------------------ errors
@pytest.mark.parametrize(("spec", "code", "needles"), [
    ("missing.py:make", 4, ["missing.py does not exist", "relative to"]),
    ("no_such_module_xyz:make", 3, ["cannot import module 'no_such_module_xyz'",
                                   "ModuleNotFoundError"]),
    ("my_scenarios.py:mak", 3, ["has no function 'mak'", "its functions: make"]),
    ("broken.py:NOT_A_FUNCTION", 3, ["is a int, not a function"]),
    ("broken.py:returns_int", 3, ["returns_int() returned int (42), not a "
                                  "delayshield.systems.Scenario"]),
    ("broken.py:raises", 3, ["raises() raised ValueError: no cart at T=0.1",
                             "traceback (most recent call last)", "broken.py",
                             "in helper"]),
    ("tricycle", 2, ["invalid choice", "unknown scenario 'tricycle'", "MODULE:FUNCTION"]),
    ("my_scenarios.py:", 2, ["expected a function name"]),
    ("not a module:make", 2, ["neither a module name"]),
])
def test_run_errors_exit_codes_and_messages(user_dir, capsys, spec, code, needles):
    try:
        got = main(["run", spec, "--out", "out"])
    except SystemExit as exc:  # argparse: usage errors
        got = exc.code
    err = capsys.readouterr().err
    assert got == code, err
    for needle in needles:
        assert needle in err, err
    assert not (user_dir / "out").exists() or code == 1


def test_file_raising_at_import_shows_its_traceback(user_dir, capsys):
    (user_dir / "bad_import.py").write_text("import numpy\n\n1 / 0\n\ndef make():\n    pass\n")
    assert main(["run", "bad_import.py:make", "--out", "out"]) == 3
    err = capsys.readouterr().err
    assert "loading" in err and "ZeroDivisionError: division by zero" in err
    assert "bad_import.py\", line 3" in err
    with pytest.raises(ScenarioSpecError, match="ZeroDivisionError"):
        resolve_scenario("bad_import.py:make")  # not cached as loaded after a failure


def test_refused_keyword_names_the_keyword_and_function(user_dir, capsys):
    factory = resolve_scenario("broken.py:no_keywords")
    assert factory().name == "cart"  # run calls FUNCTION(): fine
    with pytest.raises(ScenarioSpecError, match=r"no_keywords\(\) does not accept the "
                                                 r"keyword 'T'"):
        factory(T=0.05)
    code = main(["realtime", "broken.py:no_keywords", "--period", "0.05", "--steps", "5",
                 "--out", "rt"])
    assert code == 3
    assert "does not accept the keyword 'T'" in capsys.readouterr().err
    with pytest.raises(ScenarioFileNotFoundError):
        resolve_scenario("nowhere.py:make")


# ------------------------------------------------------------------------------ sweeps
TOML = """
[sweep]
name = "cart"
scenario = "{scenario}"
rollouts = 3
steps = 40

[initial_states]
low = [-1.2, 0.0]
high = [-0.8, 0.2]

[grid]
mode = ["compensated", "uncompensated"]
tau = [2]
{extra}
"""


def _toml(folder, scenario, extra=""):
    path = folder / "sweep.toml"
    path.write_text(TOML.format(scenario=scenario, extra=extra))
    return path


def test_toml_sweep_resolves_a_file_relative_to_the_toml(tmp_path, monkeypatch, capsys):
    conf = tmp_path / "conf"
    conf.mkdir()
    shutil.copy(EXAMPLE, conf / "my_scenarios.py")
    path = _toml(conf, "my_scenarios.py:make", "mismatch = [1.0, 0.9]\nT = [0.1]")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # not the TOML's folder
    config = SweepConfig.from_toml(path)
    assert config.scenario == f"{conf / 'my_scenarios.py'}:make"
    assert main(["sweep", str(path), "--out", "sweep", "--workers", "0", "--no-progress"]) == 0
    aggregates = json.loads((elsewhere / "sweep" / "aggregates.json").read_text())
    assert len(aggregates) == 4 and all(a["rollouts"] == 3 for a in aggregates)
    assert "cart: 12 rollouts" in capsys.readouterr().out


def test_toml_scenario_errors_name_the_key_before_any_file(tmp_path, capsys):
    shutil.copy(EXAMPLE, tmp_path / "my_scenarios.py")
    (tmp_path / "broken.py").write_text(BROKEN)
    out = tmp_path / "out"
    missing = f"sweep.scenario: scenario '{tmp_path / 'missing.py'}:make'"
    cases = [("missing.py:make", "", 4, missing),
             ("broken.py:returns_int", "", 3, "sweep.scenario"),
             ("broken.py:no_keywords", "T = [0.05]", 3,
              "grid.T: the scenario function"),
             ("my_scenarios.py:make", "alphas = [[0.1]]", 3,
              "grid.alphas: scenario")]
    for scenario, extra, code, needle in cases:
        assert main(["sweep", str(_toml(tmp_path, scenario, extra)), "--out", str(out)]) == code
        err = capsys.readouterr().err
        assert needle in err, err
        assert not out.exists()
    with pytest.raises(SweepConfigError, match=r"grid\.mismatch"):
        SweepConfig.from_dict({"sweep": {"scenario": "broken.py:no_keywords"},
                               "grid": {"mismatch": [0.9]}}, base_dir=tmp_path)


def test_unvaried_keywords_are_left_out(tmp_path, monkeypatch):
    (tmp_path / "broken.py").write_text(BROKEN)
    shutil.copy(EXAMPLE, tmp_path / "my_scenarios.py")
    monkeypatch.syspath_prepend(str(tmp_path))
    config = SweepConfig.from_dict({"sweep": {"scenario": "broken.py:no_keywords",
                                              "rollouts": 2, "steps": 20}},
                                   base_dir=tmp_path)
    result = run_sweep(config, tmp_path / "out", workers=0)
    assert len(result.rows) == 2 and all(r["steps"] == 20 for r in result.rows)


def test_sweep_in_spawned_worker_processes_re_resolves_the_file(tmp_path, monkeypatch):
    shutil.copy(EXAMPLE, tmp_path / "my_scenarios.py")
    config = SweepConfig.from_toml(_toml(tmp_path, "my_scenarios.py:make"))
    spawn = multiprocessing.get_context("spawn")
    monkeypatch.setattr(executors.multiprocessing, "get_context", lambda *a: spawn)
    parallel = run_sweep(config, tmp_path / "par", workers=2, chunk_size=1)
    serial = run_sweep(config, tmp_path / "ser", workers=0)
    assert parallel.rows == serial.rows and len(serial.rows) == 6


# -------------------------------------------------------------------- check, realtime, study
def test_check_a_user_scenario(user_dir, capsys):
    assert main(["check", "my_scenarios.py:make", "--samples", "300", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] and report["empty"] == 0 and report["in_c_hat"] > 0
    assert report["barriers"] == [{"name": "wall", "relative_degree": 2}]
    # aggressive gains leave states of C_hat without a permissive input: exit 1
    (user_dir / "aggressive.py").write_text(
        "from my_scenarios import make as _make\n\n"
        "def make():\n    return _make(alphas=(0.2, 0.2))\n")
    assert main(["check", "aggressive.py:make", "--low=-1.2,-0.3", "--high", "1.2,2",
                 "--samples", "500"]) == 1
    out = capsys.readouterr().out
    assert "problem:" in out and "scenario check passed: NO" in out
    assert main(["check", "my_scenarios.py:make", "--low", "0,0", "--high", "1"]) == 3
    assert "--high: expected 2 numbers" in capsys.readouterr().err


def test_realtime_a_user_scenario(user_dir, capsys):
    code = main(["realtime", "my_scenarios.py:make", "--steps", "30", "--period", "0.1",
                 "--compute-time", "fixed:0.15", "--out", "rt"])
    out = capsys.readouterr().out
    assert code == 0, out
    summary = _summary("rt")
    assert summary["scenario"] == "my_scenarios.py:make" and summary["steps"] == 30
    assert summary["safe"] and summary["uncertified_steps"] == 0
    assert main(["realtime", "my_scenarios.py:make", "--nominal", "mpc", "--steps", "5",
                 "--out", "rt2"]) == 2
    assert "has no MPC" in capsys.readouterr().err


def test_studies_on_a_user_scenario(user_dir, capsys):
    assert main(["study", "robustness", "--scenario", "my_scenarios.py:make", "--rollouts",
                 "2", "--low=-1.2,0", "--high=-0.8,0.2", "--workers", "0", "--no-progress",
                 "--out", "study"]) == 0
    study = json.loads((user_dir / "study" / "study.json").read_text())
    assert {r["params"]["factor"] for r in study["rows"]} == {"mismatch", "disturbance",
                                                             "delay_mismatch"}
    assert "delayshield study robustness:" in capsys.readouterr().out
    res = run_study("delay", user_dir / "delay", rollouts=2, workers=0, taus=(0, 2),
                    scenario="my_scenarios.py:make", low=(-1.2, 0.0), high=(-0.8, 0.2))
    assert {r["tau"] for r in res.rows} == {0, 2}
    assert res.files["heatmap"].exists()  # over the two components that vary
    with pytest.raises(SystemExit) as info:
        main(["study", "jitter", "--scenario", "my_scenarios.py:make", "--out", "j"])
    assert info.value.code == 2
    with pytest.raises(SystemExit):
        main(["study", "delay", "--low=0,0", "--out", "j"])
    err = capsys.readouterr().err
    assert "study 'jitter' does not run on another scenario: its design needs the" in err
    assert "--scenario is for the studies delay, alphas, robustness" in err
    assert "--low and --high are for --scenario" in err
    with pytest.raises(ds.InvalidInputError, match="study 'mismatch' does not run on another"):
        run_study("mismatch", user_dir / "m", scenario="my_scenarios.py:make")


def test_alphas_study_on_a_user_scenario(user_dir):
    """Issue 22: the alphas study takes a scenario: its barrier's relative degree sets how
    many alphas each method has, and the region fraction samples the box given."""
    res = run_study("alphas", user_dir / "alphas", rollouts=2, workers=0, gains=(0.5,),
                    delay_gains=(0.5,), region_samples=20, scenario="my_scenarios.py:make",
                    low=(-1.2, 0.0), high=(-0.8, 0.2))
    r = ds.systems.resolve_scenario("my_scenarios.py:make")().barriers[0].relative_degree
    by_mode = {row["mode"]: row for row in res.rows}
    assert set(by_mode) == {"compensated", "augmented", "augmented_identity",
                            "augmented_tuned"}
    assert by_mode["compensated"]["params"]["n_alphas"] == r
    assert by_mode["augmented"]["params"]["n_alphas"] == r + 2
    for row in res.rows:
        assert 0.0 <= row["params"]["feasible_region_fraction"] <= 1.0
        assert row["params"]["alphas"] == [0.5] * r
    assert res.files["success"].exists() and res.files["region"].exists()


def test_robustness_study_needs_mismatch_keyword(user_dir):
    with pytest.raises(SweepConfigError, match=r"grid\.mismatch"):
        run_study("robustness", user_dir / "r", rollouts=1, workers=0,
                  scenario=str(user_dir / "broken.py") + ":no_keywords")
