"""Scenario runs (experiments/scenario_run.py): the registry is the one source of scenario
names, the drawing hints come from the Scenario, and one function builds controllers."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from delayshield.cli import main
from delayshield.errors import InvalidInputError
from delayshield.experiments import reproduce, run_scenario, write_scenario_run
from delayshield.experiments.rollouts import MODES, build_controller
from delayshield.experiments.sweep import SweepConfig
from delayshield.systems import SCENARIOS, double_integrator, unicycle


def _short_unicycle(**kw):
    """A renamed copy of the unicycle scenario, as a plug-in would register it."""
    return dataclasses.replace(unicycle.make_scenario(**kw), name="short_unicycle", steps=30)


def test_a_registered_scenario_is_available_to_run_and_sweep(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(SCENARIOS, "short_unicycle", _short_unicycle)
    assert main(["run", "short_unicycle", "--tau", "1", "--out", str(tmp_path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["compensated"]["steps"] == 30  # the scenario's own default
    cfg = SweepConfig.from_dict({"sweep": {"scenario": "short_unicycle", "rollouts": 2}})
    assert cfg.configurations()[0].steps == 30
    with pytest.raises(SystemExit):
        main(["run", "no_such_scenario", "--out", str(tmp_path)])
    assert "short_unicycle" in capsys.readouterr().err  # listed among the choices


def test_drawing_hints_come_from_the_scenario(monkeypatch, tmp_path):
    import delayshield.plotting as plotting

    calls: dict[str, dict] = {}

    def record(name, result):
        def fake(*args, **kwargs):
            calls[name] = kwargs
            return result(*args, **kwargs)
        return fake

    monkeypatch.setattr(plotting, "animate_trajectories",
                        record("animate", lambda runs, path, **kw: path))
    monkeypatch.setattr(plotting, "plot_shield_activity",
                        record("activity", plotting.plot_shield_activity))
    sc = dataclasses.replace(double_integrator.make_scenario(), heading_index=3,
                             zoom=(-1.0, 1.0, -2.0, 2.0), activity_index=1,
                             activity_label="p_y")
    # tau = 2: the libraries of `run double_integrator --tau 2` (test_animation, test_cli),
    # so a run compiles them once; the hints do not depend on the delay
    write_scenario_run(run_scenario(sc, 2, steps=5), tmp_path, animate=True)
    assert calls["animate"]["heading_index"] == 3
    assert calls["animate"]["zoom"] == (-1.0, 1.0, -2.0, 2.0)
    assert calls["animate"]["unsafe_discs"] == sc.obstacles
    assert calls["activity"]["state_index"] == 1
    assert calls["activity"]["state_label"] == "p_y"


def test_shipped_scenarios_declare_their_hints():
    uni, bike, di = (SCENARIOS[n]() for n in ("unicycle", "bicycle", "double_integrator"))
    assert (uni.heading_index, uni.zoom, uni.activity_label) == (2, unicycle.ZOOM, "heading")
    assert (bike.heading_index, bike.zoom, bike.activity_label) == (2, None, "heading")
    assert (di.heading_index, di.zoom, di.activity_label) == (None, None, "v_x")


def test_build_controller_maps_every_mode_and_refuses_others():
    sc = unicycle.make_scenario()
    for mode in MODES:
        ctrl = build_controller(sc, mode, 2)
        assert ctrl.mode == mode and ctrl.delay == 2
    with pytest.raises(InvalidInputError, match="unknown mode 'fast'"):
        build_controller(sc, "fast", 1)


def test_reproduction_keeps_the_paper_numbers():
    """The folded reproduction: the paper's example, 200 steps, tau = 1 (docs/cli.rst)."""
    res = reproduce(steps=200)
    comp, unc = res.summary()["compensated"], res.summary()["uncompensated"]
    assert comp["stop_reason"] == "completed" and comp["shield_active_steps"] == 56
    assert comp["min_h"] == pytest.approx(4.440892098500626e-16, abs=1e-15)
    assert unc["steps"] == 145 and unc["first_unsafe_step"] == 101
    assert unc["min_h"] == pytest.approx(-0.3477975513169349, rel=1e-9)
    np.testing.assert_allclose(unc["final_state"],
                               [-0.8075888624057274, 0.0016364599867531408, 1.0263011019608885],
                               rtol=1e-9)
    assert res.scenario is not None and res.scenario.zoom == unicycle.ZOOM
