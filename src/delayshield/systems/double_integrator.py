"""Planar double integrator with bounded acceleration inputs and circular obstacles.

State ``(p_x, p_y, v_x, v_y)``, inputs ``(a_x, a_y)`` with ``|a_i| <= A_MAX``, Euler
discretisation with period ``T``::

    p(t+1) = p + T v,    v(t+1) = v + T a

Disc barriers on the position have relative degree 2. The nominal controller is a PD law
towards a goal.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import numpy as np

from ..barrier import HighOrderCBF
from ..system import DiscreteSystem
from ._scenario import Scenario, disc_barriers, settle_time

__all__ = ["A_MAX", "GOAL", "OBSTACLES", "X0", "make_barriers", "make_mpc", "make_scenario",
           "make_system", "nominal"]

T = 0.1
A_MAX = 2.0
X0 = np.array([-4.0, 0.2, 0.0, 0.0])
GOAL = np.array([4.0, 0.0])
OBSTACLES: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 1.0),)
ALPHAS = (0.1, 0.1)


def make_system(T: float = T, a_max: float = A_MAX, gain: float = 1.0) -> DiscreteSystem:
    """The double integrator with ``|a_x|, |a_y| <= a_max`` (actuator ``gain`` on the input)."""

    def f(s: Any, u: Any) -> Any:
        return [s[0] + T * s[2], s[1] + T * s[3], s[2] + T * gain * u[0],
                s[3] + T * gain * u[1]]

    return DiscreteSystem(f, n_x=4, n_u=2, input_bounds=(-a_max, a_max),
                          name="double integrator")


def make_barriers(
    system: DiscreteSystem,
    obstacles: tuple[tuple[float, float, float], ...] = OBSTACLES,
    alphas: tuple[float, ...] = ALPHAS,
) -> tuple[HighOrderCBF, ...]:
    """One disc barrier per obstacle."""
    return disc_barriers(system, obstacles, alphas)


def nominal(s: Any) -> Any:
    """PD law towards ``GOAL``, saturated at the bounds."""
    ax = np.minimum(np.maximum(-1.0 * (s[0] - GOAL[0]) - 1.8 * s[2], -A_MAX), A_MAX)
    ay = np.minimum(np.maximum(-1.0 * (s[1] - GOAL[1]) - 1.8 * s[3], -A_MAX), A_MAX)
    return np.stack([ax, ay])


def make_mpc(horizon: int = 30, T: float = T) -> Any:
    """An obstacle-unaware MPC nominal to ``GOAL`` at rest:
    :class:`~delayshield.systems.mpc.TrackingMPC` with ``x_ref = (4, 0, 0, 0)``,
    ``Q = diag(1, 1, 0.2, 0.2)``, ``R = diag(0.1, 0.1)``, the model's bounds."""
    from .mpc import TrackingMPC

    return TrackingMPC(make_system(T=T), [GOAL[0], GOAL[1], 0.0, 0.0], Q=[1.0, 1.0, 0.2, 0.2],
                       R=[0.1, 0.1], horizon=horizon)


def make_scenario(
    T: float = T,
    alphas: tuple[float, ...] = ALPHAS,
    mismatch: float = 1.0,
) -> Scenario:
    """The ``double_integrator`` scenario; ``mismatch`` scales the plant's actuator gain.

    Tracking cost: ``sum_t |p(t) - goal|^2``; converged within 0.05 of the goal. Task:
    within 0.2 of the goal at the end.
    """
    system = make_system(T=T)
    plant = None if mismatch == 1.0 else make_system(T=T, gain=mismatch)
    return Scenario(
        name="double_integrator", system=system, barriers=make_barriers(system, alphas=alphas),
        nominal=nominal, x0=X0.copy(), obstacles=OBSTACLES, steps=200, plant=plant,
        T=T, alphas=tuple(float(a) for a in alphas),
        tracking_cost=lambda states: float(np.sum((states[:, :2] - GOAL) ** 2)),
        stage_cost=lambda states: np.sum((states[:, :2] - GOAL) ** 2, axis=1),
        task_met=lambda states: bool(np.linalg.norm(states[-1, :2] - GOAL) < 0.2),
        converged_at=lambda states: settle_time(
            np.linalg.norm(states[:, :2] - GOAL, axis=1), 0.05),
        activity_index=2, activity_label="v_x",
        make_mpc=partial(make_mpc, T=T),
    )
