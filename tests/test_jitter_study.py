"""The jitter study: random, heavy-tailed compute times; inputs applied on arrival, at a
worst-case delay, or by the two-stage runtime (the runtime stays safe with an exact model,
applying inputs on arrival does not)."""

from __future__ import annotations

import numpy as np
import pytest

from delayshield import InvalidInputError, SafeController, simulate
from delayshield.experiments.studies import (
    JITTER_ROW_KEYS,
    compute_time_quantile,
    jitter_compute_time,
    on_arrival_rollout,
    periods,
    run_study,
    worst_case_rollout,
)
from delayshield.runtime import Fixed
from delayshield.systems import unicycle

X0 = np.array([-4.0, 0.3, 0.1])


@pytest.fixture(scope="module")
def model():
    system = unicycle.make_system()
    return system, unicycle.make_barrier(system)


def _controller(model, tau):
    system, barrier = model
    return SafeController(system, barrier, unicycle.nominal, delay=tau, backend="python")


def test_the_exact_model_runtime_is_safe_and_on_arrival_is_not(tmp_path):
    result = run_study("jitter", tmp_path, rollouts=3, probabilities=(0.5,),
                       tail_indices=(1.5,), speed_factors=(1.0,), steps=300,
                       modes=("on_arrival", "worst_case", "runtime"))
    rows = {r["mode"]: r for r in result.rows}
    assert len(result.rows) == 3 and set(rows) == {"on_arrival", "worst_case", "runtime"}
    for r in result.rows:
        assert tuple(r) == JITTER_ROW_KEYS
        assert r["params"] == {"overrun_probability": 0.5, "tail_index": 1.5,
                               "speed_factor": 1.0, "margin": 0.0}
        assert r["rollouts"] == 3
    runtime = rows["runtime"]
    assert runtime["safety_rate"] == 1.0 and runtime["uncertified_rate"] == 0.0
    assert runtime["min_h"] >= -1e-9 and runtime["completion_rate"] == 1.0
    assert runtime["deadline_miss_rate"] > 0.0  # it had late proposals, and stayed safe
    assert rows["on_arrival"]["safety_rate"] < 1.0 and rows["on_arrival"]["min_h"] < 0
    assert rows["on_arrival"]["deadline_miss_rate"] > 0.2  # about P(c > T) = 0.39
    assert rows["on_arrival"]["uncertified_rate"] == 0.0  # certified, applied elsewhen
    assert 0.0 < runtime["fallback_rate"] < 1.0 and rows["on_arrival"]["fallback_rate"] > 0.2
    assert rows["on_arrival"]["tau"] == 1 and rows["worst_case"]["tau"] > 10
    assert rows["runtime"]["tau"] == 1 + 3  # tau_s + tau_h, tau_h from the 0.9 quantile
    for name in ("study.json", "study.md", "rates_vs_overrun_probability.png"):
        assert (tmp_path / name).exists()
    assert "deadline miss" in (tmp_path / "study.md").read_text()


def test_robust_margins_under_speed_mismatch(tmp_path):
    """Plant speed -10 %: the runtime with the sound margin for its own delay tau_s = 1 is
    safe and does its task; the worst-case controller's margin over its horizon
    (tau_wc = 13) is four times larger, and with the localised tube bounds it still does
    its task (the norm-based margin of before, 0.08 at tau_s and more than ten times that
    at tau_wc, kept it from passing the obstacle)."""
    result = run_study("jitter", tmp_path, rollouts=2, probabilities=(0.05,),
                       tail_indices=(1.5,), speed_factors=(0.9,), steps=600,
                       modes=("runtime", "runtime_margin", "worst_case_margin"))
    rows = {r["mode"]: r for r in result.rows}
    assert rows["runtime"]["safety_rate"] == 0.0  # the one-step model error, no margin
    m = rows["runtime_margin"]
    assert m["params"]["margin"] == pytest.approx(0.0199, abs=1e-3)
    assert m["safety_rate"] == 1.0 and m["success_rate"] == 1.0
    wc = rows["worst_case_margin"]
    assert wc["tau"] == 13 and wc["params"]["margin"] > 4 * m["params"]["margin"]
    assert wc["safety_rate"] == 1.0 and wc["success_rate"] == 1.0


def test_on_arrival_with_one_period_compute_time_is_the_papers_loop(model):
    system, _ = model
    ctrl = _controller(model, 1)
    ref = simulate(system, ctrl, X0, 200, delay=1)
    res = on_arrival_rollout(system, ctrl, X0, 200, Fixed(0.04), np.random.default_rng(0))
    assert res.stop_reason == "completed" and not res.late.any() and res.on_time.all()
    np.testing.assert_array_equal(res.states, ref.states)
    np.testing.assert_array_equal(res.applied, ref.applied_inputs)


def test_causal_on_arrival_with_one_period_compute_time_is_the_papers_loop(model):
    system, _ = model
    ctrl = _controller(model, 1)
    ref = simulate(system, ctrl, X0, 200, delay=1)
    res = on_arrival_rollout(system, ctrl, X0, 200, Fixed(0.04), np.random.default_rng(0),
                             causal=True)
    np.testing.assert_array_equal(res.states, ref.states)


def test_the_causal_predictor_is_the_stronger_on_arrival_baseline(tmp_path):
    """Overruns with p = 0.2: predicting with the input actually applied in the next slot
    (not the controller's own last output, late or not) is safe in 5 of 8 runs against 3,
    and misses h by 0.002 instead of 0.12; the runtime stays safe in every run."""
    result = run_study("jitter", tmp_path, rollouts=8, probabilities=(0.2,),
                       tail_indices=(1.5,), speed_factors=(1.0,), steps=600,
                       modes=("on_arrival", "on_arrival_causal"))
    rows = {r["mode"]: r for r in result.rows}
    plain, causal = rows["on_arrival"], rows["on_arrival_causal"]
    assert causal["tau"] == plain["tau"] == 1
    assert causal["deadline_miss_rate"] == plain["deadline_miss_rate"]  # the same jitter
    assert causal["safety_rate"] == 0.625 and plain["safety_rate"] == 0.375
    assert plain["min_h"] < causal["min_h"] < 0


def test_on_arrival_with_two_period_compute_time_is_a_delay_mismatch(model):
    # every input arrives two periods late: the plant has delay 2, the predictor assumes 1
    system, _ = model
    ctrl = _controller(model, 1)
    ref = simulate(system, ctrl, X0, 200, delay=2)
    res = on_arrival_rollout(system, ctrl, X0, 200, Fixed(0.06), np.random.default_rng(0))
    assert res.late.all()
    np.testing.assert_array_equal(res.states, ref.states)


def test_worst_case_with_fixed_compute_time_is_simulate_at_tau_wc(model):
    system, _ = model
    ctrl = _controller(model, 3)
    ref = simulate(system, ctrl, X0, 200, delay=3)
    res = worst_case_rollout(system, ctrl, X0, 200, Fixed(0.12), np.random.default_rng(0))
    assert not res.late.any() and res.compute_periods.max() == 3
    np.testing.assert_array_equal(res.states, ref.states)


def test_worst_case_holds_the_last_value_when_every_computation_misses(model):
    system, _ = model
    ctrl = _controller(model, 3)
    res = worst_case_rollout(system, ctrl, X0, 20, Fixed(0.2), np.random.default_rng(0))
    initial = ctrl.reset(X0)
    assert res.late.all() and res.on_time[:3].all() and not res.on_time[3:].any()
    np.testing.assert_array_equal(res.applied[:3], initial)
    assert np.all(res.applied[3:] == initial[-1])


def test_periods_quantiles_and_options(tmp_path):
    assert periods(0.8 * 0.05, 0.05) == 1 and periods(0.1, 0.05) == 2
    assert periods(0.1000001, 0.05) == 3
    ct = jitter_compute_time(0.02, 3.0)
    assert compute_time_quantile(ct, 0.9) == pytest.approx(0.04)  # no overrun below 0.98
    assert compute_time_quantile(ct, 0.999) > 0.05
    with pytest.raises(InvalidInputError, match="option"):
        run_study("jitter", tmp_path, taus=(1,))
    with pytest.raises(InvalidInputError, match="unknown mode"):
        run_study("jitter", tmp_path, modes=("asap",))
