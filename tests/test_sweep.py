"""Sweeps (experiments/sweep.py) and studies (experiments/studies.py)."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from delayshield import InvalidInputError
from delayshield.cli import main
from delayshield.experiments.studies import ROW_KEYS, run_study
from delayshield.experiments.sweep import (
    ROW_FIELDS,
    SweepConfig,
    SweepConfigError,
    run_rollouts,
    run_sweep,
)

SMALL = """
[sweep]
name = "small"
scenario = "unicycle"
steps = 250
rollouts = 6
seed = 3

[initial_states]
kind = "uniform"
low = [-5.0, -0.6, -0.3]
high = [-3.0, 0.6, 0.3]

[grid]
mode = ["compensated", "uncompensated", "no_shield"]
tau = [1, 2]
disturbance = [0.0, 0.001]
"""


@pytest.fixture()
def small_config(tmp_path):
    path = tmp_path / "small.toml"
    path.write_text(SMALL)
    return path


def _comparable(rows):
    keep = [f for f in ROW_FIELDS]
    return sorted(([r[k] for k in keep] for r in rows), key=lambda r: (r[0], r[1]))


def test_config_expands_the_grid_and_states(small_config):
    cfg = SweepConfig.from_toml(small_config)
    configs = cfg.configurations()
    assert len(configs) == 3 * 2 * 2
    assert [c.config_id for c in configs] == list(range(12))
    assert {(c.mode, c.tau, c.disturbance) for c in configs} == {
        (m, t, d) for m in ("compensated", "uncompensated", "no_shield") for t in (1, 2)
        for d in (0.0, 0.001)}
    x0 = cfg.initial_states()
    assert x0.shape == (6, 3)
    assert np.all(x0 >= [-5.0, -0.6, -0.3]) and np.all(x0 <= [-3.0, 0.6, 0.3])
    np.testing.assert_array_equal(x0, SweepConfig.from_toml(small_config).initial_states())


def test_grid_initial_states():
    cfg = SweepConfig.from_dict({
        "sweep": {"scenario": "unicycle", "steps": 10},
        "initial_states": {"kind": "grid", "base": [-5.0, 0.0, 0.0],
                           "axes": [[1, -0.5, 0.5, 3], [2, -0.2, 0.2, 2]]},
    })
    x0 = cfg.initial_states()
    assert x0.shape == (6, 3)
    np.testing.assert_array_equal(np.unique(x0[:, 1]), [-0.5, 0.0, 0.5])
    np.testing.assert_array_equal(np.unique(x0[:, 2]), [-0.2, 0.2])
    assert np.all(x0[:, 0] == -5.0)


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"grid": {"taus": [1]}}, "grid.taus"),
        ({"sweep": {"scenario": "plane"}}, "sweep.scenario"),
        ({"grid": {"mode": ["fast"]}}, "grid.mode"),
        ({"grid": {"alphas": [[0.5, 1.5]]}}, "grid.alphas"),
        ({"grid": {"tau": [1.5]}}, "grid.tau"),
        ({"grid": {"T": [-0.1]}}, "grid.T"),
        ({"sweep": {"steps": "many"}}, "sweep.steps"),
        ({"initial_states": {"kind": "random"}}, "initial_states.kind"),
        ({"initial_states": {"axes": [[1, 0.0]]}}, "initial_states.axes"),
        ({"extra": {}}, "extra"),
    ],
)
def test_config_errors_name_the_bad_key(data, key):
    with pytest.raises(SweepConfigError, match=key.replace(".", r"\.")):
        SweepConfig.from_dict(data)


def test_config_file_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[sweep\nname = 1")
    with pytest.raises(SweepConfigError, match="not valid TOML"):
        SweepConfig.from_toml(bad)
    # an unreadable file is an I/O error (the command line's exit code 4), not a bad config
    with pytest.raises(FileNotFoundError, match=r"missing\.toml"):
        SweepConfig.from_toml(tmp_path / "missing.toml")
    assert issubclass(SweepConfigError, InvalidInputError)


def test_sweep_writes_rows_and_aggregates(small_config, tmp_path):
    cfg = SweepConfig.from_toml(small_config)
    res = run_sweep(cfg, tmp_path / "out", workers=0)
    assert len(res.rows) == 12 * 6
    lines = (tmp_path / "out" / "rollouts.csv").read_text().splitlines()
    assert lines[0].split(",") == list(ROW_FIELDS) and len(lines) == 73
    agg = {a["config_id"]: a for a in res.aggregates}
    for c in res.configurations:
        group = [r for r in res.rows if r["config_id"] == c.config_id]
        assert agg[c.config_id]["rollouts"] == 6
        assert agg[c.config_id]["safety_rate"] == pytest.approx(np.mean([r["safe"] for r in group]))
        assert agg[c.config_id]["min_h"] == pytest.approx(min(r["min_h"] for r in group))
    # the paper's finding, at sweep scale: compensated is always safe, no_shield never
    for a in res.aggregates:
        if a["mode"] == "compensated" and a["params"]["disturbance"] == 0.0:
            assert a["safety_rate"] == 1.0 and a["feasibility_rate"] == 1.0
        if a["mode"] == "no_shield":
            assert a["safety_rate"] < 0.5
    saved = json.loads((tmp_path / "out" / "aggregates.json").read_text())
    assert saved == json.loads(json.dumps(res.aggregates))
    assert (tmp_path / "out" / "aggregates.md").read_text().startswith("| mode | tau |")
    with pytest.raises(InvalidInputError, match="resume"):
        run_sweep(cfg, tmp_path / "out", workers=0)


def test_resume_refuses_another_configuration(small_config, tmp_path):
    cfg = SweepConfig.from_toml(small_config)
    run_sweep(cfg, tmp_path / "out", workers=0, max_rollouts=5)
    other = SweepConfig.from_dict({"sweep": {"scenario": "unicycle", "steps": 30}})
    with pytest.raises(InvalidInputError, match="another configuration"):
        run_sweep(other, tmp_path / "out", workers=0, resume=True)


def test_partial_run_then_resume_gives_the_full_sweep(small_config, tmp_path):
    cfg = SweepConfig.from_toml(small_config)
    full = run_sweep(cfg, tmp_path / "full", workers=0)
    part = run_sweep(cfg, tmp_path / "part", workers=0, max_rollouts=17)
    assert len(part.rows) == 17
    resumed = run_sweep(cfg, tmp_path / "part", workers=0, resume=True)
    assert resumed.skipped == 17
    assert _comparable(resumed.rows) == _comparable(full.rows)
    assert resumed.aggregates == full.aggregates


def test_killed_sweep_resumes_with_identical_totals(small_config, tmp_path):
    """A sweep process killed midway loses nothing: --resume completes it exactly."""
    out = tmp_path / "killed"
    env = dict(os.environ, MPLBACKEND="Agg")
    cmd = [sys.executable, "-m", "delayshield", "sweep", str(small_config), "--out", str(out),
           "--workers", "0", "--no-progress"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    csv_path = out / "rollouts.csv"
    deadline = time.time() + 120
    while time.time() < deadline:
        if csv_path.exists() and csv_path.read_text().count("\n") >= 8:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    written = csv_path.read_text().count("\n") - 1
    assert 0 < written < 72, "the sweep was not interrupted midway"
    assert main(["sweep", str(small_config), "--out", str(out), "--resume", "--workers", "0",
                 "--no-progress"]) == 0
    resumed = json.loads((out / "aggregates.json").read_text())
    reference = run_sweep(SweepConfig.from_toml(small_config), tmp_path / "ref", workers=0)
    assert resumed == json.loads(json.dumps(reference.aggregates))
    rows = csv_path.read_text().splitlines()[1:]
    keys = [tuple(r.split(",")[:2]) for r in rows]
    assert len(keys) == 72 and len(set(keys)) == 72


def test_local_processes_give_the_same_rows(small_config, tmp_path):
    cfg = SweepConfig.from_toml(small_config)
    a = run_sweep(cfg, tmp_path / "serial", workers=0)
    b = run_sweep(cfg, tmp_path / "procs", workers=2, chunk_size=4)
    assert _comparable(a.rows) == _comparable(b.rows)


def test_dask_local_cluster_gives_the_same_rows(small_config, tmp_path):
    pytest.importorskip("dask.distributed")
    cfg = SweepConfig.from_toml(small_config)
    a = run_sweep(cfg, tmp_path / "serial", workers=0)
    b = run_sweep(cfg, tmp_path / "dask", scheduler="local:2", chunk_size=8)
    assert _comparable(a.rows) == _comparable(b.rows)
    assert a.aggregates == b.aggregates


def test_disturbance_is_seeded_per_rollout(small_config):
    cfg = SweepConfig.from_toml(small_config)
    c = next(c for c in cfg.configurations() if c.disturbance > 0 and c.mode == "compensated")
    x0 = cfg.initial_states()
    first = run_rollouts(c, x0[[4, 5]], [4, 5], cfg.seed)
    again = run_rollouts(c, x0[[5]], [5], cfg.seed)
    assert first[1] == again[0]


def test_robustness_study_rows_and_files(tmp_path):
    res = run_study("robustness", tmp_path, rollouts=2, workers=0)
    study = json.loads((tmp_path / "study.json").read_text())
    assert study["study"] == "robustness" and len(study["rows"]) == 10 + 8 + 4
    for row in study["rows"]:
        assert set(row) == set(ROW_KEYS)
        assert row["rollouts"] == 2 and row["mode"] == "compensated" and row["tau"] == 1
        assert 0.0 <= row["safety_rate"] <= 1.0
    nominal = [r for r in study["rows"] if r["params"]["factor"] == "mismatch"
               and r["params"]["mismatch"] == 1.0]
    assert all(r["safety_rate"] == 1.0 for r in nominal)
    for name in ("success_vs_mismatch.png", "success_vs_disturbance.png",
                 "success_vs_delay_mismatch.png", "study.md"):
        assert (tmp_path / name).exists()
    assert res.rows == study["rows"]


def test_delay_and_alphas_studies_small(tmp_path):
    res = run_study("delay", tmp_path / "delay", rollouts=2, workers=0, taus=(0, 2))
    assert {(r["mode"], r["tau"]) for r in res.rows} == {
        (m, t) for m in ("compensated", "uncompensated", "augmented", "augmented_identity",
                         "no_shield")
        for t in (0, 2)}
    comp = [r for r in res.rows if r["mode"] == "compensated"]
    assert all(r["safety_rate"] == 1.0 and r["success_rate"] == 1.0 for r in comp)
    # the identity variant of the augmented method is the proposed controller
    ident = {r["tau"]: r for r in res.rows if r["mode"] == "augmented_identity"}
    for r in comp:
        for key in ("success_rate", "cost_per_step", "projected_fraction", "min_h"):
            assert ident[r["tau"]][key] == r[key], key
    for name in ("success_heatmap.png", "success_vs_tau.png", "completion_vs_tau.png"):
        assert (tmp_path / "delay" / name).exists()
    res = run_study("alphas", tmp_path / "alphas", rollouts=1, workers=0, gains=(0.5,),
                    delay_gains=(0.5, 1.0), region_samples=30)
    by_mode = {r["mode"]: r for r in res.rows}
    assert set(by_mode) == {"compensated", "augmented", "augmented_identity",
                            "augmented_tuned"}
    assert by_mode["compensated"]["params"]["n_alphas"] == 2
    assert by_mode["augmented"]["params"]["n_alphas"] == 4
    tuned = by_mode["augmented_tuned"]["params"]
    assert set(tuned["tuning"]) == {"0.5", "1.0"} and tuned["delay_gain"] in (0.5, 1.0)
    for r in res.rows:
        assert 0.0 <= r["params"]["feasible_region_fraction"] <= 1.0
    with pytest.raises(InvalidInputError, match="unknown study"):
        run_study("speed", tmp_path)


def test_cli_sweep_and_study_json(small_config, tmp_path, capsys):
    assert main(["sweep", str(small_config), "--out", str(tmp_path / "s"), "--workers", "0",
                 "--no-progress", "--json"]) == 0
    aggregates = json.loads(capsys.readouterr().out)
    assert len(aggregates) == 12
    bad = tmp_path / "bad.toml"
    bad.write_text('[grid]\nmode = ["warp"]\n')
    assert main(["sweep", str(bad), "--out", str(tmp_path / "b"), "--no-progress"]) == 3
    assert "grid.mode" in capsys.readouterr().err


@pytest.mark.parametrize("mode", ["compensated", "uncompensated"])
def test_vectorised_rollouts_equal_the_per_rollout_loop(mode):
    """Batch rollouts (one native call per step for all) give exactly simulate()'s rows,
    with disturbance and delay mismatch too."""
    from delayshield import native

    if native.find_compiler() is None:
        pytest.skip("no C compiler")
    cfg = SweepConfig.from_dict({
        "sweep": {"scenario": "unicycle", "steps": 400, "rollouts": 12, "seed": 5},
        "initial_states": {"low": [-6.0, -1.0, -0.5], "high": [-3.0, 1.0, 0.5]},
        "grid": {"mode": [mode], "tau": [1, 3], "disturbance": [0.0, 0.002],
                 "delay_mismatch": [0, 1]},
    })
    x0 = cfg.initial_states()
    stops = set()
    for conf in cfg.configurations():
        batch = run_rollouts(conf, x0, list(range(12)), cfg.seed, vectorise=True)
        loop = run_rollouts(conf, x0, list(range(12)), cfg.seed, vectorise=False)
        assert json.dumps(batch, default=str) == json.dumps(loop, default=str)
        stops |= {r["stop_reason"] for r in batch}
    assert "completed" in stops


def test_vectorised_bicycle_with_python_fallback_equals_loop():
    """Two inputs: active steps leave the batch for the Python NLP and come back."""
    from delayshield import native

    if native.find_compiler() is None:
        pytest.skip("no C compiler")
    cfg = SweepConfig.from_dict({
        "sweep": {"scenario": "bicycle", "steps": 150, "rollouts": 4, "seed": 1},
        "initial_states": {"low": [-6.5, -0.8, -0.2, 0.8], "high": [-5.5, 0.8, 0.2, 1.4]},
        "grid": {"tau": [2]},
    })
    conf = cfg.configurations()[0]
    x0 = cfg.initial_states()
    batch = run_rollouts(conf, x0, list(range(4)), 1, vectorise=True)
    loop = run_rollouts(conf, x0, list(range(4)), 1, vectorise=False)
    assert any(r["shield_active_fraction"] > 0 for r in batch)
    assert json.dumps(batch) == json.dumps(loop)
    # a rollout's result does not depend on the other rollouts of its chunk or their order
    alone = [run_rollouts(conf, x0[[k]], [k], 1, vectorise=True)[0] for k in range(4)]
    backwards = run_rollouts(conf, x0[::-1], [3, 2, 1, 0], 1, vectorise=True)[::-1]
    assert json.dumps(alone) == json.dumps(batch) == json.dumps(backwards)


def test_example_sweep_file_is_valid():
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "examples" / "sweep.toml"
    cfg = SweepConfig.from_toml(path)
    assert len(cfg.configurations()) == 3 * 2 * 2
    assert cfg.initial_states().shape == (20, 3)



def test_sweep_defaults_come_from_the_scenario():
    bike = SweepConfig.from_dict({"sweep": {"scenario": "bicycle"}}).configurations()[0]
    assert bike.alphas == (0.1, 0.1) and bike.T == 0.05 and bike.steps == 300
    di = SweepConfig.from_dict({"sweep": {"scenario": "double_integrator"}}).configurations()[0]
    assert di.T == 0.1 and di.steps == 200
    uni = SweepConfig.from_dict({"sweep": {"scenario": "unicycle"}}).configurations()[0]
    assert uni.alphas == (0.5, 0.5) and uni.steps == 600


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"initial_states": {"axes": [[0, "a", 1.0, 2]]}}, "initial_states.axes"),
        ({"sweep": 3}, "sweep"),
        ({"sweep": {"seed": -1}}, "sweep.seed"),
        ({"grid": {"alphas": [[0.5, 0.5, 0.5]]}}, "grid.alphas"),
        ({"grid": {"tau": []}}, "grid.tau"),
        ({"grid": {"mode": []}}, "grid.mode"),
        ({"initial_states": {"low": [0.0, 1.0], "high": [1.0, 2.0]}}, "initial_states.low"),
        ({"initial_states": {"axes": [[7, 0.0, 1.0, 2]]}}, "initial_states.axes"),
        ({"grid": {"tau": [0], "delay_mismatch": [1]}}, "grid.delay_mismatch"),
        ({"grid": {"margin": [-0.1]}}, "grid.margin"),
    ],
)
def test_more_config_errors_name_the_bad_key(data, key):
    with pytest.raises(SweepConfigError, match=key.replace(".", r"\.")):
        SweepConfig.from_dict(data)


def test_rollout_from_inside_the_obstacle_is_not_counted_safe():
    cfg = SweepConfig.from_dict({
        "sweep": {"scenario": "unicycle", "steps": 20, "rollouts": 1},
        "initial_states": {"low": [0.2, 0.0, 0.0], "high": [0.2, 0.0, 0.0]},
        "grid": {"mode": ["compensated", "augmented", "no_shield"]},
    })
    for conf in cfg.configurations():
        row = run_rollouts(conf, cfg.initial_states(), [0], 0)[0]
        assert row["safe"] is False and row["min_h"] < 0
    assert cfg.configurations()[0].mode == "compensated"


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_diverging_runs_are_reported_as_diverged_in_both_paths():
    """A disturbance that overflows the state: 'diverged' (never 'not_started'), the same
    rows in the batch and the loop."""
    cfg = SweepConfig.from_dict({
        "sweep": {"scenario": "unicycle", "steps": 30, "rollouts": 3},
        "initial_states": {"low": [-5.0, 0.0, 0.0], "high": [-4.0, 0.1, 0.1]},
        "grid": {"mode": ["compensated", "uncompensated", "no_shield"],
                 "disturbance": [8e307]},
    })
    reasons = set()
    for conf in cfg.configurations():
        batch = run_rollouts(conf, cfg.initial_states(), [0, 1, 2], 0, vectorise=True)
        loop = run_rollouts(conf, cfg.initial_states(), [0, 1, 2], 0, vectorise=False)
        assert json.dumps(batch) == json.dumps(loop)
        assert all(r["steps"] >= 1 and not r["stop_reason"].startswith("not_started")
                   for r in batch)
        reasons |= {r["stop_reason"] for r in batch}
    assert "diverged" in reasons


def test_aggregates_are_strict_json_and_resume_needs_the_fingerprint(small_config, tmp_path):
    cfg = SweepConfig.from_dict({
        "sweep": {"scenario": "unicycle", "steps": 30, "rollouts": 2},
        "grid": {"disturbance": [8e307]},
    })
    with np.errstate(all="ignore"):
        run_sweep(cfg, tmp_path / "o", workers=0)

    def refuse(name):
        raise ValueError(name)

    json.loads((tmp_path / "o" / "aggregates.json").read_text(), parse_constant=refuse)
    (tmp_path / "o" / "sweep.json").unlink()
    with pytest.raises(InvalidInputError, match=r"sweep\.json"):
        run_sweep(cfg, tmp_path / "o", workers=0, resume=True)
    # a bad scheduler address is refused (without the dist extra: the hint to install it)
    with pytest.raises(InvalidInputError, match=r"local:N|needs Dask distributed"):
        run_sweep(SweepConfig.from_toml(small_config), tmp_path / "d", scheduler="local:0")


def test_the_config_schema_does_not_import_the_rollouts():
    """Issue 18: experiments.config and experiments.rollouts imported each other (the
    schema needed MODES). MODES now lives with the schema; the import goes one way."""
    import ast
    from pathlib import Path

    import delayshield.experiments.config as config
    import delayshield.experiments.rollouts as rollouts

    tree = ast.parse(Path(config.__file__).read_text())
    imported = {node.module for node in ast.walk(tree)
                if isinstance(node, ast.ImportFrom) and node.module}
    assert "rollouts" not in imported and not any("rollouts" in m for m in imported)
    assert rollouts.MODES is config.MODES
