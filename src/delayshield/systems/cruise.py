"""Adaptive cruise control: keep a time headway behind a lead vehicle at constant speed.

State ``(v, D)``: the ego vehicle's speed and the gap to the lead vehicle, which drives at
the constant speed ``v_lead``. Input: the ego's acceleration ``a`` with
``-brake <= a <= accel``. Euler discretisation with period ``T``::

    v(t+1) = v + T g a,      D(t+1) = D + T (v_lead - v)

(``g`` is the actuator gain, 1 for the model). The safe set is the constant-time-headway
rule ``h = D - t_h v >= 0``; it has relative degree 1 (``h(t+1)`` depends on ``a`` through
``v(t+1)``). The nominal controller tracks a desired speed ``v_des > v_lead``, so without
the shield the gap closes and the headway rule is violated.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial
from typing import Any

import numpy as np

from ..barrier import HighOrderCBF
from ..classk import ClassKFunction
from ..system import DiscreteSystem
from ._scenario import Scenario, alpha_gain, settle_time

__all__ = [
    "ACCEL",
    "ALPHAS",
    "BRAKE",
    "HEADWAY",
    "V_DES",
    "V_LEAD",
    "X0",
    "T",
    "make_barrier",
    "make_barriers",
    "make_mpc",
    "make_scenario",
    "make_system",
    "nominal",
]

T = 0.1
"""Sampling period (s)."""
V_LEAD = 14.0
"""Speed of the lead vehicle (m/s)."""
V_DES = 20.0
"""Desired speed of the nominal controller (m/s)."""
HEADWAY = 1.8
"""Time headway ``t_h`` of the barrier (s)."""
BRAKE = 6.0
"""Largest deceleration (m/s^2)."""
ACCEL = 2.0
"""Largest acceleration (m/s^2)."""
X0 = np.array([20.0, 50.0])
"""Initial state ``(v, D)``: at the desired speed, 50 m behind the lead (``h = 14``)."""
ALPHAS = (0.2,)
"""Gain of ``alpha(l) = a l`` (relative degree 1)."""
GAIN = 0.5
"""Proportional gain of the nominal speed controller (1/s)."""


def make_system(T: float = T, v_lead: float = V_LEAD, brake: float = BRAKE,
                accel: float = ACCEL, gain: float = 1.0) -> DiscreteSystem:
    """The ACC model with input bounds ``[-brake, accel]`` and actuator ``gain``."""

    def f(s: Any, u: Any) -> Any:
        return [s[0] + T * gain * u[0], s[1] + T * (v_lead - s[0])]

    return DiscreteSystem(f, n_x=2, n_u=1, input_bounds=(-brake, accel),
                          name=f"cruise(T={T:g}, v_lead={v_lead:g})")


def make_barrier(system: DiscreteSystem, alphas: Sequence[float | ClassKFunction] = ALPHAS,
                 headway: float = HEADWAY) -> HighOrderCBF:
    """``h = D - headway * v`` (relative degree 1)."""

    def h(s: Any) -> Any:
        return s[1] - headway * s[0]

    return HighOrderCBF(system, h, alphas, name=f"headway({headway:g} s)")


def make_barriers(system: DiscreteSystem, alphas: Sequence[float | ClassKFunction] = ALPHAS,
                  headway: float = HEADWAY) -> tuple[HighOrderCBF, ...]:
    """``(make_barrier(system, alphas, headway),)``, for the scenario interface."""
    return (make_barrier(system, alphas, headway),)


def nominal(s: Any) -> Any:
    """``a = -GAIN (v - V_DES)``, saturated at ``[-BRAKE, ACCEL]``."""
    a = np.minimum(np.maximum(-GAIN * (s[0] - V_DES), -BRAKE), ACCEL)
    return np.stack([a])


def make_mpc(horizon: int = 30, T: float = T) -> Any:
    """An MPC nominal that ignores the headway rule and tracks ``V_DES``:
    :class:`~delayshield.systems.mpc.TrackingMPC` with ``x_ref = (V_DES, free)``,
    ``Q = diag(1, 0)``, ``R = 0.1``, the model's bounds."""
    from .mpc import TrackingMPC

    return TrackingMPC(make_system(T=T), [V_DES, 0.0], Q=[1.0, 0.0], R=0.1, horizon=horizon)


def make_scenario(
    T: float = T,
    alphas: Sequence[float | ClassKFunction] = ALPHAS,
    mismatch: float = 1.0,
) -> Scenario:
    """The ``cruise`` scenario (300 steps); ``mismatch`` scales the plant's actuator gain.

    Task: at the lead's speed (within 0.1 m/s) at the end. Tracking cost:
    ``sum_t (v(t) - V_DES)^2``; converged when the ego follows at the lead's
    speed, ``|v - V_LEAD| <= 0.05`` from then on.
    """
    system = make_system(T=T)
    plant = None if mismatch == 1.0 else make_system(T=T, gain=mismatch)
    gains = tuple(alpha_gain(a) for a in alphas)
    return Scenario(
        name="cruise", system=system, barriers=make_barriers(system, alphas),
        nominal=nominal, x0=X0.copy(), obstacles=(), steps=300, plant=plant, T=T,
        alphas=gains,
        tracking_cost=lambda states: float(np.sum((states[:, 0] - V_DES) ** 2)),
        stage_cost=lambda states: (states[:, 0] - V_DES) ** 2,
        # following: at the lead's speed at the end (the headway rule keeps the gap)
        task_met=lambda states: bool(abs(states[-1, 0] - V_LEAD) < 0.1),
        converged_at=lambda states: settle_time(states[:, 0] - V_LEAD, 0.05),
        make_mpc=partial(make_mpc, T=T),
    )
