"""Adaptive cruise control behind a lead vehicle that brakes: a signal in the model.

The ego state is ``(v, D)`` (speed, gap to the lead) as in :mod:`~delayshield.systems.cruise`,
but the lead vehicle is no longer a constant: its position and speed ``p = (s_l, v_l)``
are measured at every step, and the gap follows them::

    v(t+1) = v + T g a,    D(t+1) = D + T (v_l - v),    (model state z = [v, D, s_l, v_l])

The safe set is the time-headway rule ``h = D - t_h v >= 0`` (relative degree 1). The true
lead drives at 14 m/s and, from ``s_l = 112`` m on (after 8 s), brakes at 4 m/s^2 down
to 4 m/s. The controller does not know when or how hard; it declares a predictor for
the signal over the delay:

* ``"worst_case"`` (default): the lead may brake at up to ``LEAD_BRAKE_MAX = 6`` m/s^2 at
  any time, ``v_l(t+1) = max(v_l - T b_max, 0)``. The predicted gap and lead speed are
  lower bounds of the true ones, and ``psi_1`` increases with both, so the certificate
  holds for every lead behaviour with braking up to ``b_max``;
* ``"constant_velocity"``: the lead keeps its speed. Exact until it brakes; then the
  prediction over ``tau`` steps overestimates the gap by up to ``b T^2 tau^2 / 2``, which
  a long delay turns into violations (the comparison the docs make).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

from ..barrier import HighOrderCBF
from ..classk import ClassKFunction
from ..errors import InvalidInputError
from ..signals import ExogenousSignal
from ..system import DiscreteSystem
from ._scenario import Scenario, alpha_gain, settle_time
from .cruise import ACCEL, ALPHAS, BRAKE, GAIN, HEADWAY, V_DES

__all__ = [
    "BRAKE_AT",
    "LEAD_BRAKE",
    "LEAD_BRAKE_MAX",
    "P0",
    "PREDICTORS",
    "V_FINAL",
    "V_LEAD",
    "X0",
    "T",
    "lead_signal",
    "make_barrier",
    "make_scenario",
    "make_system",
    "nominal",
]

T = 0.1
"""Sampling period (s)."""
V_LEAD = 14.0
"""The lead's speed before it brakes (m/s)."""
V_FINAL = 4.0
"""The lead's speed after braking (m/s)."""
LEAD_BRAKE = 4.0
"""The lead's true deceleration (m/s^2)."""
LEAD_BRAKE_MAX = 6.0
"""The worst-case predictor's deceleration bound (m/s^2)."""
BRAKE_AT = 112.0
"""Lead position at which it starts braking (m; 8 s at 14 m/s)."""
X0 = np.array([20.0, 50.0])
"""Initial ego state ``(v, D)``."""
P0 = np.array([0.0, V_LEAD])
"""Initial signal ``(s_l, v_l)``."""
PREDICTORS = ("worst_case", "constant_velocity")
"""The declared predictors of the lead's signal."""


def lead_signal(predictor: Literal["worst_case", "constant_velocity", "true"] = "worst_case",
                T: float = T) -> ExogenousSignal:
    """The lead's ``(s_l, v_l)`` with a declared predictor (``"true"``: the plant's lead)."""
    if predictor == "constant_velocity":
        return ExogenousSignal.constant_velocity(1, T, name="lead")
    if predictor == "worst_case":
        def worst(p: Any) -> Any:
            return [p[0] + T * p[1], np.maximum(p[1] - T * LEAD_BRAKE_MAX, 0.0)]
        return ExogenousSignal.custom(worst, 2, name="lead", labels=("lead.s", "lead.v"))
    if predictor == "true":
        def true(p: Any) -> Any:
            braking = np.maximum(p[1] - T * LEAD_BRAKE, V_FINAL)
            return [p[0] + T * p[1], np.where(p[0] >= BRAKE_AT, braking, p[1])]
        return ExogenousSignal.custom(true, 2, name="lead", labels=("lead.s", "lead.v"))
    raise InvalidInputError(
        f"predictor must be one of {PREDICTORS} (or 'true' for the plant), got {predictor!r}")


def make_system(predictor: Literal["worst_case", "constant_velocity", "true"] = "worst_case",
                T: float = T, gain: float = 1.0) -> DiscreteSystem:
    """The ACC model of ``z = [v, D, s_l, v_l]``, input bounds ``[-BRAKE, ACCEL]``."""

    def f(x: Any, u: Any, p: Any) -> Any:
        return [x[0] + T * gain * u[0], x[1] + T * (p[1] - x[0])]

    return DiscreteSystem.with_signal(
        f, 2, 1, lead_signal(predictor, T), input_bounds=(-BRAKE, ACCEL),
        name=f"cruise(T={T:g}, lead: {predictor})")


def make_barrier(system: DiscreteSystem, alphas: Sequence[float | ClassKFunction] = ALPHAS,
                 headway: float = HEADWAY) -> HighOrderCBF:
    """``h = D - headway * v`` (relative degree 1)."""

    def h(x: Any, p: Any) -> Any:
        return x[1] - headway * x[0]

    return HighOrderCBF(system, h, alphas, name=f"headway({headway:g} s)")


def nominal(z: Any) -> Any:
    """``a = -GAIN (v - V_DES)``, saturated at ``[-BRAKE, ACCEL]`` (ignores the lead)."""
    a = np.minimum(np.maximum(-GAIN * (z[0] - V_DES), -BRAKE), ACCEL)
    return np.stack([a])


def make_scenario(
    T: float = T,
    alphas: Sequence[float | ClassKFunction] = ALPHAS,
    mismatch: float = 1.0,
    predictor: Literal["worst_case", "constant_velocity"] = "worst_case",
) -> Scenario:
    """``cruise_braking`` (300 steps): the model with ``predictor``, the plant with the
    true braking lead; ``mismatch`` scales the plant's actuator gain.

    Task: following the braked lead at the end (``|v - V_FINAL| < 0.1``). Tracking cost
    ``sum_t (v(t) - V_DES)^2``.
    """
    if predictor not in PREDICTORS:
        raise InvalidInputError(f"predictor must be one of {PREDICTORS}, got {predictor!r}")
    system = make_system(predictor, T=T)
    plant = make_system("true", T=T, gain=mismatch)
    return Scenario(
        name="cruise_braking", system=system, barriers=(make_barrier(system, alphas),),
        nominal=nominal, x0=system.join_signal(X0, P0), obstacles=(), steps=300, plant=plant,
        T=T, alphas=tuple(alpha_gain(a) for a in alphas),
        tracking_cost=lambda states: float(np.sum((states[:, 0] - V_DES) ** 2)),
        stage_cost=lambda states: (states[:, 0] - V_DES) ** 2,
        task_met=lambda states: bool(abs(states[-1, 0] - V_FINAL) < 0.1),
        converged_at=lambda states: settle_time(states[:, 0] - V_FINAL, 0.05),
    )
