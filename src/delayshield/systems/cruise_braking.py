"""Adaptive cruise control behind a lead vehicle that brakes: a signal in the model.

The ego state is ``(v, D)`` (speed, gap to the lead) as in :mod:`~delayshield.systems.cruise`,
but the lead vehicle is no longer a constant: its position and speed ``p = (s_l, v_l)``
are measured at every step, and the gap follows them::

    v(t+1) = v + T g a,    D(t+1) = D + T (v_l - v),    (model state z = [v, D, s_l, v_l])

The safe set (relative degree 1) is, by default, the *braking-distance* rule
(:func:`make_barrier`, ``kind="braking"``)::

    h = D - D_0 - t_r v - v^2 / (2 B) + v_l^2 / (2 b_max) >= 0,

the gap exceeds a standstill distance ``D_0``, a reaction distance ``t_r v`` and the
difference of the two stopping distances when the ego brakes at its limit ``B = BRAKE`` and
the lead at the worst case ``b_max = LEAD_BRAKE_MAX`` (the form of the environmental-CBF
literature). It is *viable*: full braking is permissive at every state of ``C``, whatever the
lead does within ``b_max``. With ``a = -B`` the model gives exactly

``h(x+) - h(x) = t_r T B - T^2 B / 2 + T^2 b_max / 2``         (``v_l >= T b_max``),
``h(x+) - h(x) >= t_r T B - T^2 B / 2``                       (``v_l < T b_max``, the lead stops),

both ``>= 0`` for ``t_r >= T / 2``, so ``psi_1(x, -B) = h(x+) - h(x) + alpha(h(x)) >= 0`` on ``C``.
With the worst-case predictor the model's lead is slower and closer than the true one, ``h``
grows with the lead's gap and speed, and the model is monotone in them, so every prediction
``xhat(t + tau)`` has ``h >= 0`` and a permissive input exists at every step, for every delay.

The old time-headway rule ``h = D - t_h v`` (``kind="headway"``) is **not** viable for a lead
that can stop: ``delayshield check`` finds states of its ``C_hat`` without a permissive input
(a fast ego close behind a braking lead), the example the documentation uses.

The true lead drives at 14 m/s and, from ``s_l = 112`` m on (after 8 s), brakes at 4 m/s^2
down to 4 m/s. The controller does not know when or how hard; it declares a predictor for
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
    "BARRIERS",
    "BRAKE_AT",
    "LEAD_BRAKE",
    "LEAD_BRAKE_MAX",
    "P0",
    "PREDICTORS",
    "REACTION_TIME",
    "STANDSTILL",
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
BARRIERS = ("braking", "headway")
"""The barriers of :func:`make_barrier`: the viable braking-distance rule (default) and the
time-headway rule."""
STANDSTILL = 2.0
"""Standstill distance ``D_0`` of the braking-distance rule (m)."""
REACTION_TIME = 1.0
"""Reaction time ``t_r`` of the braking-distance rule (s; viable for ``t_r >= T / 2``)."""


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
                 headway: float = HEADWAY, *,
                 kind: Literal["braking", "headway"] = "braking",
                 standstill: float = STANDSTILL, reaction_time: float = REACTION_TIME,
                 brake: float = BRAKE, lead_brake: float = LEAD_BRAKE_MAX) -> HighOrderCBF:
    """The safe set (relative degree 1).

    ``kind="braking"`` (default): ``h = D - standstill - reaction_time v - v^2 / (2 brake)
    + v_l^2 / (2 lead_brake)``, viable against any lead braking at most ``lead_brake``
    when ``reaction_time >= T / 2`` (module notes). ``kind="headway"``: ``h = D - headway
    v``, not viable for a lead that can stop.

    Raises
    ------
    InvalidInputError
        An unknown ``kind``, or non-positive braking limits.
    """
    if kind == "headway":
        def headway_rule(x: Any, p: Any) -> Any:
            return x[1] - headway * x[0]

        return HighOrderCBF(system, headway_rule, alphas, name=f"headway({headway:g} s)")
    if kind != "braking":
        raise InvalidInputError(f"kind must be one of {BARRIERS}, got {kind!r}")
    if not (brake > 0 and lead_brake > 0):
        raise InvalidInputError(
            f"brake and lead_brake must be positive, got {brake!r}, {lead_brake!r}")

    def braking_rule(x: Any, p: Any) -> Any:
        return (x[1] - standstill - reaction_time * x[0] - x[0] ** 2 / (2 * brake)
                + p[1] ** 2 / (2 * lead_brake))

    return HighOrderCBF(system, braking_rule, alphas,
                        name=f"braking(D0={standstill:g}, t_r={reaction_time:g} s)")


def nominal(z: Any) -> Any:
    """``a = -GAIN (v - V_DES)``, saturated at ``[-BRAKE, ACCEL]`` (ignores the lead)."""
    a = np.minimum(np.maximum(-GAIN * (z[0] - V_DES), -BRAKE), ACCEL)
    return np.stack([a])


def make_scenario(
    T: float = T,
    alphas: Sequence[float | ClassKFunction] = ALPHAS,
    mismatch: float = 1.0,
    predictor: Literal["worst_case", "constant_velocity"] = "worst_case",
    barrier: Literal["braking", "headway"] = "braking",
) -> Scenario:
    """``cruise_braking`` (300 steps): the model with ``predictor``, the plant with the
    true braking lead; ``mismatch`` scales the plant's actuator gain; ``barrier`` picks the
    safe set (:func:`make_barrier`: the viable braking-distance rule by default).

    Task: following the braked lead at the end (``|v - V_FINAL| < 0.1``). Tracking cost
    ``sum_t (v(t) - V_DES)^2``.
    """
    if predictor not in PREDICTORS:
        raise InvalidInputError(f"predictor must be one of {PREDICTORS}, got {predictor!r}")
    if barrier not in BARRIERS:
        raise InvalidInputError(f"barrier must be one of {BARRIERS}, got {barrier!r}")
    system = make_system(predictor, T=T)
    plant = make_system("true", T=T, gain=mismatch)
    return Scenario(
        name="cruise_braking", system=system,
        barriers=(make_barrier(system, alphas, kind=barrier),),
        nominal=nominal, x0=system.join_signal(X0, P0), obstacles=(), steps=300, plant=plant,
        T=T, alphas=tuple(alpha_gain(a) for a in alphas),
        tracking_cost=lambda states: float(np.sum((states[:, 0] - V_DES) ** 2)),
        stage_cost=lambda states: (states[:, 0] - V_DES) ** 2,
        task_met=lambda states: bool(abs(states[-1, 0] - V_FINAL) < 0.1),
        converged_at=lambda states: settle_time(states[:, 0] - V_FINAL, 0.05),
    )
