"""The paper's Section 5 example: a constant-speed unicycle avoiding the unit disc.

Model (eq. 22), state ``(x, y, theta)``, input ``u`` (turn rate)::

    x(t+1)     = x(t) + T V cos(theta(t))
    y(t+1)     = y(t) + T V sin(theta(t))
    theta(t+1) = theta(t) + T u(t)

Safe set ``h = x^2 + y^2 - 1 >= 0`` (relative degree 2), nominal controller
``H(y, theta) = -25 y - 10 theta``, initial state ``(-5.5, 0.5, 0)``, ``T = 0.05``,
``alpha_j(l) = 0.5 l``, delay ``tau = 1``.

The paper calls ``u`` the "forward acceleration"; in eq. 22 it is the rate of change of
the heading, so we call it the turn rate.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..barrier import HighOrderCBF
from ..classk import ClassKFunction
from ..system import DiscreteSystem
from ._scenario import Scenario, alpha_gain, settle_time

__all__ = [
    "ALPHAS",
    "DELAY",
    "X0",
    "ZOOM",
    "T",
    "h",
    "make_barrier",
    "make_mpc",
    "make_scenario",
    "make_system",
    "nominal",
    "paper_psi1",
    "paper_psi2",
    "paper_psi2_terms",
]

T = 0.05
"""Sampling period of the paper's example."""

X0 = np.array([-5.5, 0.5, 0.0])
"""The paper's initial state ``(x, y, theta)``."""

ALPHAS = (0.5, 0.5)
"""The paper's gains ``a_1 = a_2 = 0.5`` of ``alpha_j(l) = a_j l``."""

DELAY = 1
"""The paper's computation delay ``tau``."""

ZOOM = (-2.0, 2.0, -1.6, 1.6)
"""A window around the unit disc (the path runs far past it; figures magnify it)."""


def make_system(
    T: float = T, V: float = 1.0, max_turn_rate: float | None = None
) -> DiscreteSystem:
    """The unicycle of eq. 22 with sampling period ``T`` and speed ``V``.

    The turn rate is unbounded (as in the paper) unless ``max_turn_rate`` is given; a bound
    of ``pi / T`` or more still lets one step turn the heading by any angle, so the
    permissive set is not restricted by it.
    """

    def f(s: Any, u: Any) -> Any:
        return [s[0] + T * V * np.cos(s[2]), s[1] + T * V * np.sin(s[2]), s[2] + T * u[0]]

    bounds = None if max_turn_rate is None else (-max_turn_rate, max_turn_rate)
    return DiscreteSystem(f, n_x=3, n_u=1, input_bounds=bounds,
                          name=f"unicycle(T={T:g}, V={V:g})")


def h(s: Any) -> Any:
    """``h(x, y, theta) = x^2 + y^2 - 1``: outside the unit disc."""
    return s[0] ** 2 + s[1] ** 2 - 1.0


def nominal(s: NDArray[np.float64]) -> NDArray[np.float64]:
    """The paper's controller ``H(y, theta) = -25 y - 10 theta``."""
    return np.array([-25.0 * s[1] - 10.0 * s[2]])


def make_barrier(
    system: DiscreteSystem, alphas: Sequence[float | ClassKFunction] = ALPHAS
) -> HighOrderCBF:
    """``HighOrderCBF(system, h, alphas)`` with the paper's ``a_1 = a_2 = 0.5`` by default."""
    return HighOrderCBF(system, h, alphas, name="unit disc")


# --------------------------------------------------------------------------- closed forms
def paper_psi1(s: Any, a1: float = 0.5, T: float = T) -> float:
    """Eq. (23), ``V = 1``: ``psi_1 = a1 w + 2T (x cos(theta) + y sin(theta)) + T^2``."""
    x, y, th = s
    w = x**2 + y**2 - 1.0
    return float(a1 * w + 2 * T * (x * np.cos(th) + y * np.sin(th)) + T**2)


def paper_psi2_terms(
    s: Any, a1: float = 0.5, a2: float = 0.5, T: float = T
) -> tuple[float, float, float]:
    """``(c, A, phi)`` with ``psi_2 = c + A sin(T u + theta + phi)`` (eq. 24, ``V = 1``).

    ``c = (a1 + a2 - 1) w' + (a1 - 1)(a2 - 1) w + T^2`` and ``A = 2 T sqrt(w' + 1)``.
    ``phi`` is the paper's ``arcsin((x + T cos(theta)) / sqrt(w' + 1))``; it is the correct
    phase only when ``y + T sin(theta) >= 0`` (the erratum: otherwise the phase is
    ``pi - phi``).
    """
    x, y, th = s
    w = x**2 + y**2 - 1.0
    xp, yp = x + T * np.cos(th), y + T * np.sin(th)
    wp = xp**2 + yp**2 - 1.0
    c = (a1 + a2 - 1.0) * wp + (a1 - 1.0) * (a2 - 1.0) * w + T**2
    amplitude = 2 * T * np.sqrt(wp + 1.0)
    phi = np.arcsin(xp / np.sqrt(wp + 1.0))
    return float(c), float(amplitude), float(phi)


def paper_psi2(s: Any, u: float, a1: float = 0.5, a2: float = 0.5, T: float = T) -> float:
    """Eq. (24) as printed (``V = 1``); valid only where ``y + T sin(theta) >= 0``."""
    c, amplitude, phi = paper_psi2_terms(s, a1, a2, T)
    return float(c + amplitude * np.sin(T * u + s[2] + phi))


def make_mpc(horizon: int = 30, T: float = T) -> Any:
    """An obstacle-unaware MPC nominal: :class:`~delayshield.systems.mpc.UnicycleMPC`
    (track the x-axis, IPOPT) with ``horizon`` steps at period ``T``."""
    from .mpc import UnicycleMPC

    return UnicycleMPC(horizon, T=T)


def make_scenario(
    T: float = T,
    alphas: Sequence[float | ClassKFunction] = ALPHAS,
    mismatch: float = 1.0,
) -> Scenario:
    """The paper's example as a scenario (600 steps).

    ``mismatch`` scales the plant's speed: the controller's model has ``V = 1``, the
    simulated plant ``V = mismatch``. Tracking cost: ``sum_t y(t)^2`` (stage cost
    ``y(t)^2``); converged when ``|y|, |theta| <= 1e-2`` from then on. Task: past the
    obstacle and back on the x-axis at the end, ``x > 1`` (beyond the unit disc) and
    ``|y| < 0.1`` at the last state.
    """
    system = make_system(T=T)
    plant = None if mismatch == 1.0 else make_system(T=T, V=mismatch)
    return Scenario(
        name="unicycle", system=system, barriers=(make_barrier(system, alphas),),
        nominal=nominal, x0=X0.copy(), obstacles=((0.0, 0.0, 1.0),), steps=600, plant=plant,
        T=T, alphas=tuple(alpha_gain(a) for a in alphas),
        tracking_cost=lambda states: float(np.sum(states[:, 1] ** 2)),
        stage_cost=lambda states: states[:, 1] ** 2,
        task_met=lambda states: bool(states[-1, 0] > 1.0 and abs(states[-1, 1]) < 0.1),
        converged_at=lambda states: settle_time(
            np.maximum(np.abs(states[:, 1]), np.abs(states[:, 2])), 1e-2),
        heading_index=2, zoom=ZOOM, activity_index=2, activity_label="heading",
        make_mpc=partial(make_mpc, T=T),
    )
