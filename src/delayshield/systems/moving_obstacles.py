"""The paper's unicycle among discs that move: an exogenous signal in the barriers.

State ``z = [x, y, theta, p]`` with the unicycle of eq. 22 (speed ``V``, turn rate ``u``)
and the signal ``p = [c_1, v_1, ..., c_n, v_n]``: for each of the ``n`` obstacles its
centre ``c_i`` and velocity ``v_i`` in the plane, measured at every step and predicted
at constant velocity (:meth:`~delayshield.signals.ExogenousSignal.constant_velocity`)
over the delay and the barriers' horizon. One barrier per obstacle,

    h_i(x, p) = (x - c_i,x)^2 + (y - c_i,y)^2 - R^2    (relative degree 2),

enforced together by one shield. The obstacles cross the x-axis, the path of the
obstacle-unaware nominal controller ``H(y, theta) = -25 y - 10 theta`` of the paper, at
staggered times and speeds; the number of obstacles is set at construction.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..barrier import HighOrderCBF
from ..classk import ClassKFunction
from ..signals import ExogenousSignal
from ..system import DiscreteSystem
from ..validation import as_int
from ._scenario import Scenario, alpha_gain, settle_time
from .unicycle import nominal

__all__ = [
    "ALPHAS",
    "N_OBSTACLES",
    "RADIUS",
    "X0",
    "T",
    "initial_signal",
    "make_barriers",
    "make_scenario",
    "make_signal",
    "make_system",
    "nominal",
]

T = 0.05
"""Sampling period (the paper's)."""
RADIUS = 0.5
"""Radius ``R`` of every obstacle."""
N_OBSTACLES = 3
"""Default number of obstacles."""
ALPHAS = (0.5, 0.5)
"""Gains of ``alpha_j(l) = a_j l`` (the paper's)."""
X0 = np.array([-5.5, 0.3, 0.0])
"""Initial unicycle state ``(x, y, theta)``."""


def _count(n_obstacles: Any) -> int:
    """``n_obstacles`` validated: a positive integer (one obstacle at least)."""
    return as_int(n_obstacles, "n_obstacles", minimum=1, limit="state_dim")


def initial_signal(n_obstacles: int = N_OBSTACLES) -> NDArray[np.float64]:
    """``p(0)``: obstacle ``i`` at ``x = -3 + 2.5 i``, crossing the x-axis when the
    unobstructed unicycle would pass it, from alternating sides at 0.3-0.45 m/s."""
    rows = []
    for i in range(_count(n_obstacles)):
        cx = -3.0 + 2.5 * i
        speed = 0.3 + 0.05 * (i % 4)
        side = -1.0 if i % 2 == 0 else 1.0
        # arrives at y = 0 when the unicycle (speed 1, from x0) reaches cx
        cy = side * speed * (cx - X0[0])
        rows.append([cx, cy, 0.0, -side * speed])
    return np.asarray(rows, dtype=float).reshape(-1)


def make_signal(n_obstacles: int = N_OBSTACLES, T: float = T) -> ExogenousSignal:
    """``n_obstacles`` stacked constant-velocity signals ``[c_i, v_i]``."""
    return ExogenousSignal.stack(*[ExogenousSignal.constant_velocity(2, T, name=f"obstacle{i}")
                                   for i in range(_count(n_obstacles))], name="obstacles")


def make_system(n_obstacles: int = N_OBSTACLES, T: float = T, V: float = 1.0,
                max_turn_rate: float | None = None) -> DiscreteSystem:
    """The unicycle of eq. 22 with the obstacles' signal (``3 + 4 n`` states); the turn
    rate is unbounded unless ``max_turn_rate`` is given."""

    def f(s: Any, u: Any) -> Any:
        return [s[0] + T * V * np.cos(s[2]), s[1] + T * V * np.sin(s[2]), s[2] + T * u[0]]

    bounds = None if max_turn_rate is None else (-max_turn_rate, max_turn_rate)
    return DiscreteSystem.with_signal(
        f, 3, 1, make_signal(n_obstacles, T), input_bounds=bounds,
        name=f"unicycle(T={T:g}, V={V:g}) + {_count(n_obstacles)} moving obstacles")


def make_barriers(system: DiscreteSystem, alphas: Sequence[float | ClassKFunction] = ALPHAS,
                  radius: float = RADIUS) -> tuple[HighOrderCBF, ...]:
    """One barrier ``h_i(x, p)`` per obstacle of ``system`` (relative degree 2 each)."""
    n = system.n_p // 4

    def disc(i: int) -> Any:
        def h(x: Any, p: Any) -> Any:
            return (x[0] - p[4 * i]) ** 2 + (x[1] - p[4 * i + 1]) ** 2 - radius**2
        return h

    return tuple(HighOrderCBF(system, disc(i), alphas, name=f"obstacle{i}") for i in range(n))


def make_scenario(
    T: float = T,
    alphas: Sequence[float | ClassKFunction] = ALPHAS,
    mismatch: float = 1.0,
    n_obstacles: int = N_OBSTACLES,
) -> Scenario:
    """``moving_obstacles``: the unicycle past ``n_obstacles`` crossing discs (400 steps).

    ``mismatch`` scales the plant's speed (the model has ``V = 1``). Task: past the last
    obstacle's crossing and back on the x-axis at the end (``x > -3 + 2.5 (n - 1) + 1``,
    ``|y| < 0.1``). Tracking cost ``sum_t y(t)^2``.
    """
    system = make_system(n_obstacles, T=T)
    plant = None if mismatch == 1.0 else make_system(n_obstacles, T=T, V=mismatch)
    x_goal = -3.0 + 2.5 * (_count(n_obstacles) - 1) + 1.0
    steps = max(400, int(np.ceil((x_goal + 3.0 - X0[0]) / T)))
    n_x = system.n_plant
    moving = tuple((n_x + 4 * i, n_x + 4 * i + 1, RADIUS) for i in range(_count(n_obstacles)))
    return Scenario(
        name="moving_obstacles", system=system, barriers=make_barriers(system, alphas),
        nominal=nominal, x0=system.join_signal(X0, initial_signal(n_obstacles)),
        obstacles=(), moving_obstacles=moving, steps=steps, plant=plant, T=T,
        alphas=tuple(alpha_gain(a) for a in alphas),
        tracking_cost=lambda states: float(np.sum(states[:, 1] ** 2)),
        stage_cost=lambda states: states[:, 1] ** 2,
        task_met=lambda states: bool(states[-1, 0] > x_goal and abs(states[-1, 1]) < 0.1),
        converged_at=lambda states: settle_time(
            np.maximum(np.abs(states[:, 1]), np.abs(states[:, 2])), 1e-2),
        heading_index=2, activity_index=2, activity_label="heading",
    )
