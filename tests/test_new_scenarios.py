"""The cruise and pendulum scenarios: the compensated loop is safe, the nominal alone is not."""

from __future__ import annotations

import numpy as np
import pytest

import delayshield as ds
from delayshield.baselines import UnshieldedController
from delayshield.systems import cruise, pendulum
from delayshield.systems._scenario import Scenario

MODULES = {"cruise": cruise, "pendulum": pendulum}


@pytest.fixture(scope="module", params=sorted(MODULES))
def scenario(request):
    return MODULES[request.param].make_scenario()


def test_scenario_fields(scenario):
    assert isinstance(scenario, Scenario)
    assert scenario.plant is None and scenario.plant_system is scenario.system
    assert scenario.barriers[0].relative_degree == {"cruise": 1, "pendulum": 2}[scenario.name]
    assert len(scenario.alphas) == scenario.barriers[0].relative_degree
    assert scenario.barriers[0].in_safe_set(scenario.x0)


@pytest.mark.parametrize("tau", [0, 2])
def test_compensated_loop_is_safe_with_an_exact_model(scenario, tau):
    ctrl = ds.SafeController(scenario.system, list(scenario.barriers), scenario.nominal,
                             delay=tau)
    traj = ds.simulate(scenario.system, ctrl, scenario.x0, steps=scenario.steps, delay=tau)
    assert traj.stop_reason == "completed"
    assert traj.is_safe and traj.min_h >= -1e-9
    assert traj.shield_active.any()
    assert scenario.converged_at(traj.states) is not None


@pytest.mark.parametrize("tau", [0, 2])
def test_nominal_alone_violates_the_barrier(scenario, tau):
    ctrl = UnshieldedController(scenario.system, list(scenario.barriers), scenario.nominal,
                                delay=tau)
    traj = ds.simulate(scenario.system, ctrl, scenario.x0, steps=scenario.steps, delay=tau)
    assert not traj.is_safe
    assert traj.min_h < {"cruise": -100.0, "pendulum": -0.2}[scenario.name]


def test_cruise_follows_at_the_lead_speed_with_the_headway():
    """Steady state on the boundary: v = v_lead, D = t_h v_lead (h = 0)."""
    scenario = cruise.make_scenario()
    ctrl = ds.SafeController(scenario.system, list(scenario.barriers), scenario.nominal, 2)
    traj = ds.simulate(scenario.system, ctrl, scenario.x0, steps=scenario.steps, delay=2)
    v, gap = traj.states[-1]
    assert v == pytest.approx(cruise.V_LEAD, abs=1e-3)
    assert gap == pytest.approx(cruise.HEADWAY * cruise.V_LEAD, abs=1e-2)


def test_pendulum_settles_at_the_angle_limit():
    """The nominal aims at 0.6 rad; the shielded pendulum rests at theta_max = 0.4."""
    scenario = pendulum.make_scenario()
    ctrl = ds.SafeController(scenario.system, list(scenario.barriers), scenario.nominal, 2)
    traj = ds.simulate(scenario.system, ctrl, scenario.x0, steps=scenario.steps, delay=2)
    assert traj.states[-1, 0] == pytest.approx(pendulum.THETA_MAX, abs=1e-6)
    assert np.abs(traj.states[:, 0]).max() <= pendulum.THETA_MAX + 1e-12


@pytest.mark.parametrize("module", [cruise, pendulum])
def test_mismatch_builds_a_plant_with_a_scaled_gain(module):
    scenario = module.make_scenario(mismatch=0.8)
    assert scenario.plant is not None
    x, u = scenario.x0, np.array([1.0])
    model_step = scenario.system.step(x, u) - scenario.system.step(x, [0.0])
    plant_step = scenario.plant.step(x, u) - scenario.plant.step(x, [0.0])
    assert plant_step == pytest.approx(0.8 * model_step, rel=1e-12)


@pytest.mark.parametrize("module", [cruise, pendulum])
def test_alphas_and_T_are_passed_through(module):
    scenario = module.make_scenario(T=0.02, alphas=tuple(0.3 for _ in module.ALPHAS))
    assert scenario.T == 0.02 and scenario.alphas == tuple(0.3 for _ in module.ALPHAS)
    assert scenario.barriers[0].alphas[0] == ds.Linear(0.3)
