"""Ready-made models and scenarios. ``unicycle`` is the paper's Section 5 example."""

from __future__ import annotations

from collections.abc import Callable

from . import (
    bicycle,
    cruise,
    cruise_braking,
    double_integrator,
    moving_obstacles,
    pendulum,
    unicycle,
)
from ._resolve import (
    ScenarioFactory,
    ScenarioFileNotFoundError,
    ScenarioSpecError,
    normalize_scenario_spec,
    resolve_scenario,
)
from ._scenario import Scenario, disc_barrier, horizon_cost

__all__ = ["SCENARIOS", "Scenario", "ScenarioFactory", "ScenarioFileNotFoundError",
           "ScenarioSpecError", "bicycle", "cruise", "cruise_braking", "disc_barrier",
           "double_integrator", "horizon_cost", "moving_obstacles", "normalize_scenario_spec",
           "pendulum", "resolve_scenario", "unicycle"]

SCENARIOS: dict[str, Callable[..., Scenario]] = {
    "unicycle": unicycle.make_scenario,
    "bicycle": bicycle.make_scenario,
    "double_integrator": double_integrator.make_scenario,
    "cruise": cruise.make_scenario,
    "pendulum": pendulum.make_scenario,
    "moving_obstacles": moving_obstacles.make_scenario,
    "cruise_braking": cruise_braking.make_scenario,
}
"""Scenario factories by name (``delayshield run NAME``, sweeps); each takes
``T``, ``alphas`` and ``mismatch`` (a plant-parameter factor) as keywords. Commands also
take your own ``MODULE:FUNCTION`` or ``FILE.py:FUNCTION`` (:func:`resolve_scenario`)."""
