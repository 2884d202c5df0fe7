"""Inverted pendulum with a torque limit, kept inside an angle range.

State ``(theta, omega)``: the angle from the upright position and the angular velocity.
Input: the torque ``u`` with ``|u| <= U_MAX``. Euler discretisation with period ``T``::

    theta(t+1) = theta + T omega
    omega(t+1) = omega + T (g / l sin(theta) - b omega + k u / (m l^2))

(``k`` is the torque gain, 1 for the model). The safe set is ``|theta| <= THETA_MAX``,
``h = THETA_MAX^2 - theta^2 >= 0``, of relative degree 2. The nominal controller is a PD law
with gravity compensation towards ``THETA_REF = 0.6 > THETA_MAX = 0.4``: it would leave the
safe set. With the torque limit, the barrier has states of ``C_hat`` without a permissive
input (high speed towards the boundary), which :func:`delayshield.validity.check_barrier`
finds.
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
    "ALPHAS",
    "DAMPING",
    "GRAVITY",
    "LENGTH",
    "MASS",
    "THETA_MAX",
    "THETA_REF",
    "U_MAX",
    "X0",
    "T",
    "make_barrier",
    "make_barriers",
    "make_mpc",
    "make_scenario",
    "make_system",
    "nominal",
]

T = 0.05
"""Sampling period (s)."""
GRAVITY = 9.81
LENGTH = 1.0
MASS = 1.0
DAMPING = 0.1
"""Viscous damping ``b`` (1/s)."""
U_MAX = 15.0
"""Torque limit (N m)."""
THETA_MAX = 0.4
"""Half-width of the safe angle range (rad)."""
THETA_REF = 0.6
"""Target of the nominal controller, outside the safe range (rad)."""
X0 = np.array([0.0, 0.0])
"""Upright at rest."""
ALPHAS = (0.2, 0.2)
"""Gains of ``alpha_j(l) = a_j l`` (relative degree 2)."""
KP, KD = 20.0, 6.0
"""PD gains of the nominal controller."""


def make_system(T: float = T, u_max: float = U_MAX, gain: float = 1.0) -> DiscreteSystem:
    """The pendulum with ``|u| <= u_max`` and torque ``gain``."""
    inertia = MASS * LENGTH**2

    def f(s: Any, u: Any) -> Any:
        accel = GRAVITY / LENGTH * np.sin(s[0]) - DAMPING * s[1] + gain * u[0] / inertia
        return [s[0] + T * s[1], s[1] + T * accel]

    return DiscreteSystem(f, n_x=2, n_u=1, input_bounds=(-u_max, u_max),
                          name=f"pendulum(T={T:g}, u_max={u_max:g})")


def make_barrier(system: DiscreteSystem, alphas: Sequence[float | ClassKFunction] = ALPHAS,
                 theta_max: float = THETA_MAX) -> HighOrderCBF:
    """``h = theta_max^2 - theta^2`` (relative degree 2)."""

    def h(s: Any) -> Any:
        return theta_max**2 - s[0] ** 2

    return HighOrderCBF(system, h, alphas, name=f"|theta| <= {theta_max:g}")


def make_barriers(system: DiscreteSystem, alphas: Sequence[float | ClassKFunction] = ALPHAS,
                  theta_max: float = THETA_MAX) -> tuple[HighOrderCBF, ...]:
    """``(make_barrier(system, alphas, theta_max),)``, for the scenario interface."""
    return (make_barrier(system, alphas, theta_max),)


def nominal(s: Any) -> Any:
    """PD towards ``THETA_REF`` with gravity compensation, saturated at ``U_MAX``."""
    inertia = MASS * LENGTH**2
    u = inertia * (-GRAVITY / LENGTH * np.sin(s[0]) - KP * (s[0] - THETA_REF) - KD * s[1])
    return np.stack([np.minimum(np.maximum(u, -U_MAX), U_MAX)])


def make_mpc(horizon: int = 30, T: float = T) -> Any:
    """An MPC nominal that ignores the angle limit and tracks ``THETA_REF`` at rest:
    :class:`~delayshield.systems.mpc.TrackingMPC` with ``x_ref = (THETA_REF, 0)``,
    ``Q = diag(1, 0.01)``, ``R = 0.01``, the model's bounds."""
    from .mpc import TrackingMPC

    return TrackingMPC(make_system(T=T), [THETA_REF, 0.0], Q=[1.0, 0.01], R=0.01,
                       horizon=horizon)


def make_scenario(
    T: float = T,
    alphas: Sequence[float | ClassKFunction] = ALPHAS,
    mismatch: float = 1.0,
) -> Scenario:
    """The ``pendulum`` scenario (200 steps); ``mismatch`` scales the plant's torque gain.

    Task: within 0.02 rad of ``THETA_MAX``, the closest safe angle to the target, at the end.
    Tracking cost: ``sum_t (theta(t) - THETA_REF)^2``; converged when
    ``|theta - THETA_MAX| <= 1e-2`` from then on (the closest safe angle to the target).
    """
    system = make_system(T=T)
    plant = None if mismatch == 1.0 else make_system(T=T, gain=mismatch)
    gains = tuple(alpha_gain(a) for a in alphas)
    return Scenario(
        name="pendulum", system=system, barriers=make_barriers(system, alphas),
        nominal=nominal, x0=X0.copy(), obstacles=(), steps=200, plant=plant, T=T,
        alphas=gains,
        tracking_cost=lambda states: float(np.sum((states[:, 0] - THETA_REF) ** 2)),
        stage_cost=lambda states: (states[:, 0] - THETA_REF) ** 2,
        # as close to the target as the barrier allows, at the end
        task_met=lambda states: bool(abs(states[-1, 0] - THETA_MAX) <= 0.02),
        converged_at=lambda states: settle_time(states[:, 0] - THETA_MAX, 1e-2),
        make_mpc=partial(make_mpc, T=T),
    )
