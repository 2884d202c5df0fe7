"""Your own scenario for the ``delayshield`` commands: a cart in front of a wall.

A cart on a rail (a double integrator: position ``p``, velocity ``v``, acceleration input
``|a| <= 2``) is driven by a quick, under-damped PD law to a dock at ``p = 0.9``, just short
of a wall at ``p = 1``. On its own the PD law overshoots into the wall; the shield keeps
``h = 1 - p >= 0``. Every command takes it as ``FILE.py:FUNCTION`` (or ``MODULE:FUNCTION``
when the file is importable)::

    delayshield run examples/my_scenarios.py:make --tau 2 --out results/cart
    delayshield check examples/my_scenarios.py:make
    delayshield realtime examples/my_scenarios.py:make --out results/cart-rt
    delayshield sweep examples/my_sweep.toml --out results/cart-sweep

The function returns a :class:`delayshield.systems.Scenario`. The commands call it with the
keywords they vary, as they call the shipped scenarios: ``T`` (sampling period; sweeps,
``realtime --period``), ``alphas`` (the barrier's gains; sweeps) and ``mismatch`` (a factor
on a plant parameter, here the actuator gain; sweeps and studies). Leave one out if you never
vary it: the command then uses your default, and says so if you try to vary it.

Run as a script, it compares the delay-compensated shield with the uncompensated one.
"""

from __future__ import annotations

from typing import Any

import numpy as np

import delayshield as ds
from delayshield.systems import Scenario

WALL = 1.0  # the unsafe set is p > WALL
DOCK = 0.9  # where the nominal controller drives the cart
A_MAX = 2.0
X0 = np.array([-1.0, 0.0])  # (p, v)


def make_system(T: float, gain: float = 1.0) -> ds.DiscreteSystem:
    """``p+ = p + T v``, ``v+ = v + T gain a`` (explicit Euler), ``|a| <= A_MAX``."""

    def f(x: Any, u: Any) -> Any:
        return [x[0] + T * x[1], x[1] + T * gain * u[0]]

    return ds.DiscreteSystem(f, n_x=2, n_u=1, input_bounds=(-A_MAX, A_MAX), name="cart")


def nominal(x: Any) -> Any:
    """Under-damped PD law to the dock (alone it overshoots to p = 2.1), saturated.

    Written with NumPy functions so that the library can trace and compile it."""
    a = -4.0 * (x[0] - DOCK) - 1.0 * x[1]
    return np.stack([np.minimum(np.maximum(a, -A_MAX), A_MAX)])


def make(T: float = 0.1, alphas: tuple[float, ...] = (0.1, 0.3),
         mismatch: float = 1.0) -> Scenario:
    """The cart; ``mismatch`` scales the plant's actuator gain (not the model's)."""
    system = make_system(T)
    wall = ds.HighOrderCBF(system, lambda x: WALL - x[0], alphas, name="wall")  # degree 2

    def stage_cost(states: np.ndarray) -> np.ndarray:
        return (states[:, 0] - DOCK) ** 2

    return Scenario(
        name="cart",
        system=system,
        barriers=(wall,),
        nominal=nominal,
        x0=X0.copy(),
        obstacles=(),  # no discs in the (p, v) plane
        steps=150,
        plant=None if mismatch == 1.0 else make_system(T, gain=mismatch),
        T=T,
        alphas=tuple(float(a) for a in alphas),
        stage_cost=stage_cost,
        tracking_cost=lambda states: float(np.sum(stage_cost(states))),
        task_met=lambda states: bool(abs(states[-1, 0] - DOCK) < 0.05),
        activity_index=0,
        activity_label="p",
    )


if __name__ == "__main__":
    from delayshield.experiments.scenario_run import run_scenario

    result = run_scenario(make(), tau=2)
    for label, run in (("compensated", result.compensated),
                       ("uncompensated", result.uncompensated)):
        print(f"{label:>13}: safe={run.is_safe} stop={run.stop_reason} "
              f"max p={run.states[:, 0].max():.3f} (wall at {WALL}) "
              f"final p={run.states[-1, 0]:.3f}")
