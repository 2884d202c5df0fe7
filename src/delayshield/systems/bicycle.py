"""Kinematic bicycle with acceleration and steering-angle inputs, box bounds, circular obstacles.

State ``(x, y, psi, v)`` (position, heading, speed), inputs ``(a, delta)`` (acceleration,
steering angle), Euler discretisation with period ``T`` and wheelbase ``L``::

    x(t+1)   = x + T v cos(psi)
    y(t+1)   = y + T v sin(psi)
    psi(t+1) = psi + T v tan(delta) / L
    v(t+1)   = v + T a

Every disc barrier ``(x - cx)^2 + (y - cy)^2 - r^2`` has relative degree 2 (both inputs
act through ``v`` and ``psi`` one step later). The nominal controller steers towards a goal
point at a reference speed, ignoring the obstacles.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np

from ..barrier import HighOrderCBF
from ..system import DiscreteSystem
from ._scenario import Scenario, disc_barriers, settle_time

__all__ = [
    "ACCEL_LIMIT",
    "GOAL",
    "OBSTACLES",
    "STEER_LIMIT",
    "X0",
    "make_barriers",
    "make_mpc",
    "make_nominal",
    "make_scenario",
    "make_system",
    "nominal",
]

T = 0.05
WHEELBASE = 1.0
ACCEL_LIMIT = 3.0
STEER_LIMIT = 0.6
X0 = np.array([-6.0, 0.3, 0.0, 1.5])
GOAL = np.array([8.0, 0.0])
OBSTACLES: tuple[tuple[float, float, float], ...] = (
    (-2.5, 0.0, 1.0),
    (1.0, 1.3, 0.8),
    (3.5, -0.9, 0.9),
)
ALPHAS = (0.1, 0.1)


def make_system(T: float = T, L: float = WHEELBASE) -> DiscreteSystem:
    """The bicycle with bounds ``|a| <= 3``, ``|delta| <= 0.6``."""

    def f(s: Any, u: Any) -> Any:
        return [
            s[0] + T * s[3] * np.cos(s[2]),
            s[1] + T * s[3] * np.sin(s[2]),
            s[2] + T * s[3] * np.tan(u[1]) / L,
            s[3] + T * u[0],
        ]

    return DiscreteSystem(
        f, n_x=4, n_u=2,
        input_bounds=([-ACCEL_LIMIT, -STEER_LIMIT], [ACCEL_LIMIT, STEER_LIMIT]),
        name="bicycle",
    )


def make_barriers(
    system: DiscreteSystem,
    obstacles: tuple[tuple[float, float, float], ...] = OBSTACLES,
    alphas: tuple[float, ...] = ALPHAS,
) -> tuple[HighOrderCBF, ...]:
    """One disc barrier per obstacle."""
    return disc_barriers(system, obstacles, alphas)


def make_nominal(
    goal: Any = GOAL, v_ref: float = 1.5, k_v: float = 2.0, k_h: float = 2.0
) -> Callable[[Any], Any]:
    """``H(x)``: track the speed ``min(v_ref, 0.8 * distance to goal)``, steer towards ``goal``."""
    gx, gy = float(goal[0]), float(goal[1])

    def h_nominal(s: Any) -> Any:
        heading = np.arctan2(gy - s[1], gx - s[0])
        err = np.arctan2(np.sin(heading - s[2]), np.cos(heading - s[2]))
        dist = np.sqrt((gx - s[0]) ** 2 + (gy - s[1]) ** 2)
        v_des = np.minimum(v_ref, 0.8 * dist)
        accel = np.minimum(np.maximum(k_v * (v_des - s[3]), -ACCEL_LIMIT), ACCEL_LIMIT)
        steer = np.minimum(np.maximum(k_h * err, -STEER_LIMIT), STEER_LIMIT)
        return np.stack([accel, steer])

    return h_nominal


nominal = make_nominal()
"""The default nominal controller (goal ``(8, 0)``, ``v_ref = 1.5``)."""


def make_mpc(horizon: int = 30, T: float = T) -> Any:
    """An obstacle-unaware MPC nominal to ``GOAL`` at rest:
    :class:`~delayshield.systems.mpc.TrackingMPC` with ``x_ref = (8, 0, free, 0)``,
    ``Q = diag(1, 1, 0, 0.5)``, ``R = diag(0.1, 0.1)``, the model's bounds."""
    from .mpc import TrackingMPC

    return TrackingMPC(make_system(T=T), [GOAL[0], GOAL[1], 0.0, 0.0], Q=[1.0, 1.0, 0.0, 0.5],
                       R=[0.1, 0.1], horizon=horizon)


def make_scenario(
    T: float = T,
    alphas: tuple[float, ...] = ALPHAS,
    mismatch: float = 1.0,
) -> Scenario:
    """The ``bicycle`` scenario: three obstacles between start and goal.

    ``mismatch`` scales the plant's wheelbase. Tracking cost: ``sum_t |p(t) - goal|^2``;
    converged when within 0.5 of the goal from then on. Task: within 1 of the goal (the
    goal region) at the end.
    """
    system = make_system(T=T)
    plant = None if mismatch == 1.0 else make_system(T=T, L=WHEELBASE * mismatch)
    return Scenario(
        name="bicycle", system=system, barriers=make_barriers(system, alphas=alphas),
        nominal=nominal, x0=X0.copy(), obstacles=OBSTACLES, steps=300, plant=plant,
        T=T, alphas=tuple(float(a) for a in alphas),
        tracking_cost=lambda states: float(np.sum((states[:, :2] - GOAL) ** 2)),
        stage_cost=lambda states: np.sum((states[:, :2] - GOAL) ** 2, axis=1),
        task_met=lambda states: bool(np.linalg.norm(states[-1, :2] - GOAL) < 1.0),
        converged_at=lambda states: settle_time(
            np.linalg.norm(states[:, :2] - GOAL, axis=1), 0.5),
        heading_index=2, activity_index=2, activity_label="heading",
        make_mpc=partial(make_mpc, T=T),
    )
