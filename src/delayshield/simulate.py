"""Closed loop with a ``tau``-step input delay, ``x(t+1) = f(x(t), u(t - tau))`` (eq. 8)."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from ._tracing import as_nonnegative_int, as_vector, format_bytes
from .errors import InvalidInputError, NonFiniteError, ShieldInfeasible
from .system import DiscreteSystem

__all__ = ["Trajectory", "simulate"]

StopReason = Literal["completed", "no_permissive_input", "diverged"]


class _Controller(Protocol):
    def reset(self, x0: Any) -> Any: ...

    def step(self, x: Any) -> Any: ...


@dataclass(frozen=True, kw_only=True)
class Trajectory:
    """A closed-loop run. ``k`` is the number of completed steps (``steps`` unless stopped early).

    Attributes
    ----------
    states : (k+1, n_x) ndarray
        ``x(0), ..., x(k)``.
    inputs : (k, n_u) ndarray
        ``u(t)``, the controller's output at step ``t`` (applied at ``t + delay``).
    applied_inputs : (k, n_u) ndarray
        ``u(t - delay)``, the input the plant actually applied at step ``t``.
    nominal_inputs : (k, n_u) ndarray
        ``u_H(t)``, the nominal controller's candidate.
    predicted_states : (k, n_x) ndarray
        ``xhat(t + tau)`` the controller worked on.
    shield_active : (k,) bool ndarray
        The shield modified ``u_H(t)`` (the paper's ``SH(t) = -1``).
    certified : (k,) bool ndarray
        Each ``u(t)`` was certified permissive.
    h : (k+1,) ndarray
        ``h(x(t))``; with several barriers ``min_i h_i(x(t))`` (NaN if the controller
        offers no ``safety_value``).
    initial_inputs : (delay, n_u) ndarray
        ``u(-delay), ..., u(-1)`` loaded into the plant's buffer.
    delay : int
        The plant's delay.
    stop_reason : {"completed", "no_permissive_input", "diverged"}
        Why the run ended.
    stop_step : int or None
        The step at which it stopped early (``None`` when completed).
    """

    states: NDArray[np.float64]
    inputs: NDArray[np.float64]
    applied_inputs: NDArray[np.float64]
    nominal_inputs: NDArray[np.float64]
    predicted_states: NDArray[np.float64]
    shield_active: NDArray[np.bool_]
    certified: NDArray[np.bool_]
    h: NDArray[np.float64]
    initial_inputs: NDArray[np.float64]
    delay: int
    stop_reason: StopReason
    stop_step: int | None

    @property
    def steps(self) -> int:
        """Number of completed steps ``k``."""
        return int(self.inputs.shape[0])

    @property
    def min_h(self) -> float:
        """``min_t h(x(t))``."""
        return float(np.min(self.h))

    @property
    def first_unsafe_step(self) -> int | None:
        """First ``t`` with ``h(x(t)) < -tol`` (``tol = 1e-9``), or ``None``."""
        bad = np.flatnonzero(self.h < -1e-9)
        return int(bad[0]) if bad.size else None

    @property
    def is_safe(self) -> bool:
        """Completed without leaving the safe set (``h >= -1e-9`` throughout)."""
        return self.stop_reason == "completed" and self.first_unsafe_step is None

    def shield_windows(self) -> list[tuple[int, int]]:
        """Maximal runs ``[start, end)`` of consecutive steps where the shield was active."""
        active = np.concatenate([[False], self.shield_active, [False]]).astype(int)
        edges = np.flatnonzero(np.diff(active))
        return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary: ``steps``, ``stop_reason``, ``min_h``, ``final_state``,
        ``shield_active_steps``, ``first_unsafe_step``.

        ``steps`` is the number of completed steps, so for a run that stopped early it is
        the step ``t`` at which no permissive input was left.
        """
        return {
            "steps": self.steps,
            "stop_reason": self.stop_reason,
            "min_h": self.min_h,
            "final_state": self.states[-1].tolist(),
            "shield_active_steps": int(np.sum(self.shield_active)),
            "first_unsafe_step": self.first_unsafe_step,
        }


def _trajectory_cost(steps: int, n_x: int, n_u: int) -> str:
    """Memory of a :class:`Trajectory` of ``steps`` steps, and a rough time at 20 us/step."""
    n_bytes = 8.0 * steps * (2 * n_x + 3 * n_u + 1) + 2.0 * steps
    return (f"about {format_bytes(n_bytes)} of trajectory arrays ({steps} x (2 n_x + 3 n_u + 1)"
            f" floats) and, at a typical 20 us per step, {_duration(20e-6 * steps)}")


def _duration(seconds: float) -> str:
    if seconds >= 86400:
        return f"{seconds / 86400:.1f} days"
    if seconds >= 3600:
        return f"{seconds / 3600:.1f} h"
    if seconds >= 60:
        return f"{seconds / 60:.1f} min"
    return f"{seconds:.1f} s"


def simulate(
    system: DiscreteSystem,
    controller: _Controller,
    x0: Any,
    steps: int,
    delay: int,
    *,
    disturbance: Callable[[int, NDArray[np.float64]], Any] | None = None,
) -> Trajectory:
    """Run the closed loop ``x(t+1) = f(x(t), u(t - delay))`` for ``steps`` steps (eq. 8).

    Calls ``controller.reset(x0)`` for the initial inputs ``u(-delay..-1)`` (Step 2) and
    loads the plant's input buffer with them, then at each ``t`` asks
    ``controller.step(x(t))`` for ``u(t)`` and applies ``u(t - delay)``.

    When the plant's delay differs from the controller's (delay mismatch), the plant's
    buffer takes the controller's most recent initial inputs and, if it needs more,
    repeats the oldest one in front.

    Parameters
    ----------
    system : DiscreteSystem
        The plant (it may differ from the controller's model, e.g. for mismatch studies).
    controller : SafeController or compatible
        Object with ``reset(x0)`` returning ``(tau, n_u)`` inputs and ``step(x)`` returning
        a :class:`~delayshield.controller.ControlStep`.
    x0 : (n_x,) array_like
        Initial state.
    steps : int
        Number of steps.
    delay : int
        The plant's input delay ``tau``.
    disturbance : callable, optional
        ``w = disturbance(t, x(t))`` (``(n_x,)``) is added to the plant's next state:
        ``x(t+1) = f(x(t), u(t - delay)) + w`` (model error the controller does not know).

    Returns
    -------
    Trajectory
        Stops early with ``stop_reason="no_permissive_input"`` when the shield raises
        :class:`~delayshield.errors.ShieldInfeasible`, or ``"diverged"`` if the state, the
        prediction or the nominal input becomes non-finite
        (:class:`~delayshield.errors.NonFiniteError`).

    Raises
    ------
    InvalidInputError
        Malformed arguments.
    SizeLimitError
        ``steps`` above 1,000,000 or ``delay`` above 1000 (:data:`delayshield.limits.LIMITS`),
        refused before anything is allocated; :func:`delayshield.limits.allow_large`
        overrides.

    Examples
    --------
    >>> from delayshield import SafeController, simulate
    >>> from delayshield.systems import unicycle
    >>> system = unicycle.make_system()
    >>> ctrl = SafeController(system, unicycle.make_barrier(system), unicycle.nominal, delay=1)
    >>> traj = simulate(system, ctrl, unicycle.X0, steps=50, delay=1)
    >>> traj.states.shape, traj.stop_reason
    ((51, 3), 'completed')
    """
    if not isinstance(system, DiscreteSystem):
        raise InvalidInputError(f"system must be a DiscreteSystem, got {type(system).__name__}")
    if not (callable(getattr(controller, "reset", None))
            and callable(getattr(controller, "step", None))):
        raise InvalidInputError(
            f"controller must have reset(x0) and step(x) methods, got {type(controller).__name__}"
        )
    ctrl_system = getattr(controller, "system", None)
    if isinstance(ctrl_system, DiscreteSystem) and ctrl_system.n_u != system.n_u:
        raise InvalidInputError(
            f"the controller's model has n_u = {ctrl_system.n_u}, the plant n_u = {system.n_u}"
        )
    n_x, n_u = system.n_x, system.n_u
    # before the controller is reset and the trajectory arrays are allocated
    steps = as_nonnegative_int(steps, "steps", limit="steps",
                               estimate=lambda k: _trajectory_cost(k, n_x, n_u))
    delay = as_nonnegative_int(
        delay, "delay", limit="delay",
        estimate=lambda d: f"a plant input buffer of {d} x {n_u} inputs "
                           f"({format_bytes(8.0 * d * n_u)})")
    x = as_vector(x0, n_x, "x0")
    safety_value = getattr(controller, "safety_value", None)

    def h_of(state: NDArray[np.float64]) -> float:
        if safety_value is None or not np.all(np.isfinite(state)):
            return float("nan")
        return float(safety_value(state))

    initial = np.asarray(controller.reset(x), dtype=float).reshape(-1, n_u)
    if delay > 0 and initial.shape[0] == 0:
        raise InvalidInputError(
            f"the plant has delay {delay} but the controller returned no initial inputs to "
            "fill the plant's buffer; use a controller with delay >= 1"
        )
    if delay > initial.shape[0]:
        pad = np.repeat(initial[:1], delay - initial.shape[0], axis=0)
        initial = np.vstack([pad, initial])
    initial = initial[initial.shape[0] - delay :] if delay else initial[:0]
    buffer: deque[NDArray[np.float64]] = deque(initial.copy())

    states = np.empty((steps + 1, n_x))
    inputs = np.empty((steps, n_u))
    applied = np.empty((steps, n_u))
    nominal = np.empty((steps, n_u))
    predicted = np.empty((steps, n_x))
    active = np.zeros(steps, dtype=bool)
    certified = np.zeros(steps, dtype=bool)
    h = np.empty(steps + 1)
    states[0], h[0] = x, h_of(x)
    stop_reason: StopReason = "completed"
    stop_step: int | None = None
    k = 0
    for t in range(steps):
        try:
            decision = controller.step(x)
        except ShieldInfeasible as exc:
            # a prediction that blew up is divergence, not a lack of permissive inputs
            finite = exc.state is None or bool(np.all(np.isfinite(exc.state)))
            stop_reason, stop_step = ("no_permissive_input" if finite else "diverged"), t
            break
        except NonFiniteError:
            stop_reason, stop_step = "diverged", t
            break
        u = np.asarray(decision.u, dtype=float).reshape(n_u)
        if delay:
            buffer.append(u)
            u_applied = buffer.popleft()
        else:
            u_applied = u
        x_next = system.step(x, u_applied)
        if disturbance is not None:
            x_next = x_next + as_vector(disturbance(t, x), n_x, "disturbance(t, x)")
        x = x_next
        inputs[t], applied[t] = u, u_applied
        nominal[t] = np.asarray(decision.u_nominal, dtype=float).reshape(n_u)
        predicted[t] = np.asarray(decision.x_predicted, dtype=float).reshape(n_x)
        active[t], certified[t] = bool(decision.modified), bool(decision.certified)
        states[t + 1], h[t + 1] = x, h_of(x)
        k = t + 1
        if not np.all(np.isfinite(x)):
            stop_reason, stop_step = "diverged", t + 1
            break
    return Trajectory(
        states=states[: k + 1], inputs=inputs[:k], applied_inputs=applied[:k],
        nominal_inputs=nominal[:k], predicted_states=predicted[:k], shield_active=active[:k],
        certified=certified[:k], h=h[: k + 1], initial_inputs=initial, delay=delay,
        stop_reason=stop_reason, stop_step=stop_step,
    )
