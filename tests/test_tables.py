"""Study metrics of a rollout row: completed, task met, success, cost per step charged to
the horizon, projected vs clipped activity; and the scenarios' tasks."""

from __future__ import annotations

import json

import numpy as np
import pytest

import delayshield as ds
from delayshield.experiments.config import Configuration
from delayshield.experiments.rollouts import run_rollouts
from delayshield.experiments.tables import aggregate
from delayshield.systems import SCENARIOS, horizon_cost, unicycle


def _config(mode: str, tau: int, steps: int = 600, **kw) -> Configuration:
    return Configuration(config_id=0, scenario="unicycle", mode=mode, tau=tau,
                         alphas=(0.5, 0.5), T=0.05, mismatch=1.0, disturbance=0.0,
                         delay_mismatch=0, margin=0.0, steps=steps, **kw)


def _row(mode: str, tau: int, x0=unicycle.X0, **kw) -> dict:
    [row] = run_rollouts(_config(mode, tau, **kw), np.asarray([x0]), [0], 0)
    return row


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_every_scenario_declares_a_task_its_compensated_run_meets(name):
    sc = SCENARIOS[name]()
    assert sc.task_met is not None and sc.stage_cost is not None
    ctrl = ds.SafeController(sc.system, sc.barriers, sc.nominal, 1)
    traj = ds.simulate(sc.plant_system, ctrl, sc.x0, sc.steps, 1)  # cruise_braking: true lead
    assert traj.is_safe and sc.task_met(traj.states)
    assert not sc.task_met(traj.states[:2])  # not at the start
    assert sc.tracking_cost is not None
    assert float(np.sum(sc.stage_cost(traj.states))) == pytest.approx(
        sc.tracking_cost(traj.states), rel=1e-12)


def test_a_safe_run_that_spins_is_no_success():
    """Uncompensated at tau = 3: the paper's H turns unstable, the robot never reaches the
    obstacle; it is safe and completes the horizon, but it does not get past the obstacle."""
    row = _row("uncompensated", 3)
    assert row["safe"] and row["completed"] and row["feasible"]
    assert not row["task_met"] and not row["success"]
    comp = _row("compensated", 3)
    assert comp["success"] and comp["task_met"] and comp["completed"]
    assert comp["cost_per_step"] == pytest.approx(comp["tracking_cost"] / 601, rel=1e-12)
    assert row["cost_per_step"] > 4 * comp["cost_per_step"]  # 0.241 against 0.0549


def test_a_stopped_run_is_charged_for_the_rest_of_the_horizon():
    """Uncompensated at tau = 1 enters the disc and stops at t = 145 (README): its plain sum
    is over 146 states, its horizon cost over 601."""
    row = _row("uncompensated", 1)
    assert row["stop_reason"] == "no_permissive_input" and row["steps"] == 145
    assert not row["completed"] and not row["feasible"] and not row["safe"]
    assert not row["success"]
    sc = unicycle.make_scenario()
    ctrl = ds.SafeController(sc.system, sc.barriers, sc.nominal, 1, mode="uncompensated")
    traj = ds.simulate(sc.system, ctrl, sc.x0, 600, 1)
    stage = traj.states[:, 1] ** 2
    expected = stage.sum() + (601 - 146) * stage.max()
    assert row["tracking_cost"] == pytest.approx(stage.sum(), rel=1e-12)
    assert row["horizon_cost"] == pytest.approx(expected, rel=1e-12)
    assert row["cost_per_step"] == pytest.approx(expected / 601, rel=1e-12)
    # the plain sum made this run look cheaper than the compensated one; per step it is not
    comp = _row("compensated", 1)
    assert row["tracking_cost"] < comp["tracking_cost"]
    assert row["cost_per_step"] > comp["cost_per_step"]


def test_horizon_cost_rule():
    assert horizon_cost(np.array([1.0, 2.0, 3.0]), 2) == (6.0, 2.0)
    assert horizon_cost(np.array([1.0, 3.0, 2.0]), 5) == (15.0, 2.5)  # 6 + 3 x 3
    assert horizon_cost(np.array([1.0, np.inf]), 2) == (3.0, 1.0)
    total, per = horizon_cost(np.array([np.nan]), 3)
    assert np.isnan(total) and np.isnan(per)


@pytest.mark.parametrize("vectorise", [True, False])
def test_a_run_that_cannot_start_is_recorded_alike_on_both_paths(vectorise):
    [row] = run_rollouts(_config("compensated", 2), np.asarray([[0.0, 0.5, 0.0]]), [0], 0,
                         vectorise=vectorise)
    assert row["stop_reason"] == "not_started:UnsafeInitialStateError"
    assert row["steps"] == 0 and not row["safe"] and not row["completed"]
    assert not row["success"] and not row["task_met"] and np.isnan(row["cost_per_step"])


def test_aggregate_rates_and_cost_means():
    rows = [_row("uncompensated", 1), _row("compensated", 1)]
    for k, r in enumerate(rows):
        r["rollout"] = k
    [agg] = aggregate(rows, [_config("compensated", 1)])
    assert agg["rollouts"] == 2
    assert (agg["safety_rate"], agg["completion_rate"], agg["success_rate"]) == (0.5, 0.5, 0.5)
    assert agg["cost_per_step"] == pytest.approx(
        (rows[0]["cost_per_step"] + rows[1]["cost_per_step"]) / 2)
    assert agg["shield_active_fraction"] == pytest.approx(
        agg["projected_fraction"] + agg["clipped_fraction"])
    assert agg["clipped_fraction"] == 0.0  # the unicycle's turn rate is unbounded
    assert agg["params"]["delay_gain"] is None


def test_rows_of_the_augmented_modes():
    ident = _row("augmented_identity", 2)
    comp = _row("compensated", 2)
    assert json.dumps({k: v for k, v in ident.items() if k != "mode"}) == json.dumps(
        {k: v for k, v in comp.items() if k != "mode"})
    tuned = _row("augmented", 2, delay_gain=1.0)
    assert tuned["delay_gain"] == 1.0 and tuned["success"]
    assert tuned["cost_per_step"] == comp["cost_per_step"]
