"""Closed loop with a ``tau``-step input delay, ``x(t+1) = f(x(t), u(t - tau))`` (eq. 8)."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from ._tracing import as_nonnegative_int, as_vector, format_bytes
from .errors import (
    InvalidInputError,
    NonFiniteError,
    ShieldInfeasible,
    SizeLimitError,
    UnsafeInitialStateError,
)
from .system import DiscreteSystem

__all__ = ["Trajectory", "clipped_to_bounds", "simulate"]

StopReason = Literal["completed", "no_permissive_input", "diverged", "unsafe_initial_state",
                     "controller_error", "plant_error", "interrupted"]
UnsafeStart = Literal["raise", "stop", "recover"]
_CLIP_TOL = 1e-9


class _Controller(Protocol):
    def reset(self, x0: Any) -> Any: ...

    def step(self, x: Any) -> Any: ...


@dataclass(frozen=True, kw_only=True)
class Trajectory:
    """A closed-loop run. ``k`` is the number of completed steps (``steps`` unless stopped early).

    **Time indices.** The per-step arrays (``inputs``, ``nominal_inputs``,
    ``predicted_states``, ``shield_active``, ``clipped``, ``projected``, ``certified``) are
    indexed by *computation time*: entry ``t`` is what the controller decided at step ``t``,
    looking at ``xhat(t + tau)``; the plant applies that input at ``t + delay``.
    ``states``, ``h`` and ``applied_inputs`` are indexed by plant time. With an exact model
    the compensated controller's states do not depend on ``tau``, but its shield activity
    is shifted by ``-tau`` in computation time; :attr:`applied_shield_active` and
    ``shield_windows(time="plant")`` give it in plant (application) time ``t + delay``, where
    windows do not move with the delay.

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
        The shield modified ``u_H(t)`` (the paper's ``SH(t) = -1``): ``clipped | projected``.
    clipped : (k,) bool ndarray
        The shield only clipped ``u_H(t)`` to the input bounds: ``u_H`` was outside the
        bounds and the returned input is the clipped ``u_H`` (to ``1e-9``, relative), which
        was permissive. Not a safety intervention.
    projected : (k,) bool ndarray
        The shield replaced ``u_H(t)`` for safety (the barrier constraint, not only the
        bounds, decided the input): ``shield_active & ~clipped``. Both default, when a
        Trajectory is built by hand without them, to "no clipping information"
        (``clipped`` all False, ``projected = shield_active``).
    certified : (k,) bool ndarray
        Each ``u(t)`` was certified permissive.
    h : (k+1,) ndarray
        ``h(x(t))``; with several barriers ``min_i h_i(x(t))`` (NaN if the controller
        offers no ``safety_value``).
    initial_inputs : (delay, n_u) ndarray
        ``u(-delay), ..., u(-1)`` loaded into the plant's buffer.
    delay : int
        The plant's delay.
    stop_reason : str
        Why the run ended: ``"completed"``, ``"no_permissive_input"``, ``"diverged"``,
        ``"unsafe_initial_state"`` (``x(0)`` was not in ``C_hat``, the run never started;
        only with ``simulate(..., on_unsafe_start="stop")``); or, in the trajectory attached
        to the exception that stopped the run (``exc.trajectory``):
        ``"controller_error"`` (``controller.step`` raised, e.g. the nominal),
        ``"plant_error"`` (the plant's step, the disturbance or the signal raised) or
        ``"interrupted"`` (``KeyboardInterrupt``).
    stop_step : int or None
        The step at which it stopped early (``None`` when completed).
    recovering : (k,) bool ndarray
        The run started outside ``C_hat`` (``on_unsafe_start="recover"``) and ``x(t)`` was
        not back in it yet when ``u(t)`` was computed (all False otherwise); with a shield
        on a :class:`~delayshield.robust.RobustMargin`, outside its tightened set
        ``C_hat(c)``.
    outside_region : (k,) bool ndarray
        With a shield on a :class:`~delayshield.robust.RobustMargin`: at step ``t`` the
        measured state, a state of the prediction or an input lay outside the region the
        margin is proven for (``ControlStep.outside_region``; all False otherwise). The
        robust guarantee covers the run only up to the first such step
        (:attr:`left_region_at`), and only from a start in ``C_hat(c)`` (``recovering``
        all False).
    model_error_exceeded : (k,) bool ndarray
        With a :class:`~delayshield.robust.RobustMargin`: ``x(t)`` was further than the
        disturbance box ``W`` from the model's one-step prediction of it
        (``ControlStep.model_error_exceeded``): the disturbance ``d(t - 1)`` was outside what
        the margin assumes (all False otherwise).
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
    clipped: NDArray[np.bool_] = None  # type: ignore[assignment]
    projected: NDArray[np.bool_] = None  # type: ignore[assignment]
    recovering: NDArray[np.bool_] = None  # type: ignore[assignment]
    outside_region: NDArray[np.bool_] = None  # type: ignore[assignment]
    model_error_exceeded: NDArray[np.bool_] = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        # built without the distinction (older callers): every modification counts as a
        # projection
        if self.clipped is None:
            object.__setattr__(self, "clipped", np.zeros_like(self.shield_active))
        if self.projected is None:
            object.__setattr__(self, "projected", self.shield_active & ~self.clipped)
        if self.recovering is None:
            object.__setattr__(self, "recovering", np.zeros_like(self.shield_active))
        for name in ("outside_region", "model_error_exceeded"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.zeros_like(self.shield_active))

    @property
    def left_region_at(self) -> int | None:
        """The first step flagged ``outside_region`` (``None``: the run stayed in the robust
        margin's region, or the shield has none)."""
        out = np.flatnonzero(self.outside_region)
        return int(out[0]) if out.size else None

    @property
    def recovered_at(self) -> int | None:
        """The first ``t`` at which a recovering run was back in ``C_hat`` (0 for a run that
        started inside it; ``None`` if it never got back within the run)."""
        back = np.flatnonzero(~self.recovering)
        return int(back[0]) if back.size else None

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

    @property
    def applied_shield_active(self) -> NDArray[np.bool_]:
        """``(k,)``: the input the plant applied at ``t`` had been modified by the shield.

        ``shield_active`` in plant (application) time: entry ``t`` is
        ``shield_active[t - delay]``; the first ``delay`` entries (the initial inputs of
        Step 2) are False.

        Examples
        --------
        >>> import numpy as np
        >>> from delayshield.simulate import Trajectory
        >>> z = np.zeros(4, dtype=bool)
        >>> traj = Trajectory(states=np.zeros((5, 1)), inputs=np.zeros((4, 1)),
        ...     applied_inputs=np.zeros((4, 1)), nominal_inputs=np.zeros((4, 1)),
        ...     predicted_states=np.zeros((4, 1)), shield_active=np.array([0, 1, 0, 0], bool),
        ...     clipped=z, projected=np.array([0, 1, 0, 0], bool), certified=~z,
        ...     h=np.ones(5), initial_inputs=np.zeros((2, 1)), delay=2,
        ...     stop_reason="completed", stop_step=None)
        >>> traj.applied_shield_active.tolist()
        [False, False, False, True]
        >>> traj.shield_windows(), traj.shield_windows(time="plant")
        ([(1, 2)], [(3, 4)])
        """
        k, d = self.steps, self.delay
        out = np.zeros(k, dtype=bool)
        if k > d:
            out[d:] = self.shield_active[: k - d]
        return out

    def shield_windows(
        self, time: Literal["computation", "plant"] = "computation"
    ) -> list[tuple[int, int]]:
        """Maximal runs ``[start, end)`` of consecutive steps where the shield was active.

        Parameters
        ----------
        time : {"computation", "plant"}
            ``"computation"`` (default): the steps ``t`` at which the modified inputs were
            computed (the index of ``shield_active``). ``"plant"``: the steps ``t + delay``
            at which the plant applied them (:attr:`applied_shield_active`); a window whose
            inputs would be applied after the last step is cut there.
        """
        if time not in ("computation", "plant"):
            raise InvalidInputError(f"time must be 'computation' or 'plant', got {time!r}")
        flags = self.shield_active if time == "computation" else self.applied_shield_active
        active = np.concatenate([[False], flags, [False]]).astype(int)
        edges = np.flatnonzero(np.diff(active))
        return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary: ``steps``, ``stop_reason``, ``min_h``, ``final_state``,
        ``shield_active_steps``, ``first_unsafe_step``, ``outside_region_steps``,
        ``model_error_exceeded_steps``.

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
            "outside_region_steps": int(np.sum(self.outside_region)),
            "model_error_exceeded_steps": int(np.sum(self.model_error_exceeded)),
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
    on_unsafe_start: UnsafeStart = "raise",
    signal: Callable[[int], Any] | Any | None = None,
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
    on_unsafe_start : {"raise", "stop", "recover"}
        What to do when ``controller.reset(x0)`` raises
        :class:`~delayshield.errors.UnsafeInitialStateError` (``x(0)`` not in ``C_hat``):
        ``"raise"`` (default) lets it propagate; ``"stop"`` returns a Trajectory of 0 steps
        with ``stop_reason="unsafe_initial_state"`` (``states = [x(0)]``, no initial
        inputs), the form sweeps record as ``not_started:UnsafeInitialStateError``;
        ``"recover"`` resets the controller with ``on_unsafe_start="recover"`` (the same
        condition drives the state back; ``Trajectory.recovering`` flags the steps before
        it is in ``C_hat`` again). A failure of Step 2 itself
        (:class:`~delayshield.errors.ShieldInfeasible` while computing the initial inputs)
        always raises.
    signal : callable or (steps + 1, n_p) array_like, optional
        The true exogenous signal ``p(t)`` of a plant built by
        :meth:`~delayshield.system.DiscreteSystem.with_signal`: ``signal(t)`` or row ``t``.
        It replaces the signal part of the plant's state at every ``t`` (including ``x0``,
        which may then be the plant state alone), so the controller measures it while its
        model predicts it with the declared predictor. Without it the signal evolves by
        that predictor (an exact signal model).

    Returns
    -------
    Trajectory
        Stops early with ``stop_reason="no_permissive_input"`` when the shield raises
        :class:`~delayshield.errors.ShieldInfeasible`, or ``"diverged"`` if the state, the
        prediction or the nominal input becomes non-finite
        (:class:`~delayshield.errors.NonFiniteError`). ``clipped`` and ``projected`` are
        computed after the run from ``u``, ``u_H`` and the bounds of the controller's model
        (the plant's when the controller has none), so the loop does no extra work per step.

    Raises
    ------
    UnsafeInitialStateError
        ``x(0)`` is not in ``C_hat`` (with ``on_unsafe_start="raise"``).
    InvalidInputError
        Malformed arguments.
    Exception
        Whatever else stops the loop (the controller or its nominal raising, the plant's
        step, ``disturbance`` or ``signal`` raising, ``KeyboardInterrupt``) is re-raised
        unchanged with the run up to that step attached as its ``trajectory`` attribute
        (``stop_reason`` ``"controller_error"``, ``"plant_error"`` or ``"interrupted"``):
        nothing computed is lost.
    SizeLimitError
        ``steps`` above 1,000,000 or ``delay`` above 1000 (:data:`delayshield.limits.LIMITS`),
        refused before anything is allocated; :func:`delayshield.limits.allow_large`
        overrides.

    Examples
    --------
    >>> from delayshield import SafeController, simulate
    >>> from delayshield.systems import unicycle
    >>> system = unicycle.make_system()
    >>> barrier = unicycle.make_barrier(system)
    >>> ctrl = SafeController(system, barrier, unicycle.nominal, delay=1)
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
    if on_unsafe_start not in ("raise", "stop", "recover"):
        raise InvalidInputError(
            f"on_unsafe_start must be 'raise', 'stop' or 'recover', got {on_unsafe_start!r}")
    true_signal = _signal_source(system, signal, steps)
    if true_signal is not None:  # x0: the plant state, or a full state whose signal is replaced
        plant_x0 = x0 if np.size(x0) == system.n_plant else as_vector(x0, n_x, "x0")[
            : system.n_plant]
        x = system.join_signal(plant_x0, true_signal(0))
    else:
        x = as_vector(x0, n_x, "x0")
    safety_value = getattr(controller, "safety_value", None)

    def h_of(state: NDArray[np.float64]) -> float:
        if safety_value is None or not np.all(np.isfinite(state)):
            return float("nan")
        return float(safety_value(state))

    try:
        initial = np.asarray(controller.reset(x), dtype=float).reshape(-1, n_u)
    except UnsafeInitialStateError:
        if on_unsafe_start == "raise":
            raise
        if on_unsafe_start == "stop":
            none_b, none_u = np.zeros(0, dtype=bool), np.zeros((0, n_u))
            return Trajectory(
                states=x[None].copy(), inputs=none_u, applied_inputs=none_u.copy(),
                nominal_inputs=none_u.copy(), predicted_states=np.zeros((0, n_x)),
                shield_active=none_b, clipped=none_b.copy(), projected=none_b.copy(),
                certified=none_b.copy(), h=np.array([h_of(x)]),
                initial_inputs=none_u.copy(), delay=delay,
                stop_reason="unsafe_initial_state", stop_step=0)
        initial = np.asarray(_reset_recovering(controller, x), dtype=float).reshape(-1, n_u)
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

    try:
        states = np.empty((steps + 1, n_x))
        inputs = np.empty((steps, n_u))
        applied = np.empty((steps, n_u))
        nominal = np.empty((steps, n_u))
        predicted = np.empty((steps, n_x))
        active = np.zeros(steps, dtype=bool)
        certified = np.zeros(steps, dtype=bool)
        recovering = np.zeros(steps, dtype=bool)
        outside = np.zeros(steps, dtype=bool)
        exceeded = np.zeros(steps, dtype=bool)
        h = np.empty(steps + 1)
    except MemoryError:  # above the limit inside allow_large(): say so, not a raw error
        raise SizeLimitError(
            f"steps = {steps} needs {_trajectory_cost(steps, n_x, n_u)}: more memory than "
            "this machine can allocate; run fewer steps (or in segments)") from None
    states[0], h[0] = x, h_of(x)
    stop_reason: StopReason = "completed"
    stop_step: int | None = None
    k = 0

    def record() -> Trajectory:
        bounds_of = ctrl_system if isinstance(ctrl_system, DiscreteSystem) else system
        clipped = active[:k] & clipped_to_bounds(inputs[:k], nominal[:k], bounds_of)
        return Trajectory(
            states=states[: k + 1], inputs=inputs[:k], applied_inputs=applied[:k],
            nominal_inputs=nominal[:k], predicted_states=predicted[:k],
            shield_active=active[:k], clipped=clipped, projected=active[:k] & ~clipped,
            certified=certified[:k], h=h[: k + 1], initial_inputs=initial, delay=delay,
            stop_reason=stop_reason, stop_step=stop_step, recovering=recovering[:k],
            outside_region=outside[:k], model_error_exceeded=exceeded[:k],
        )

    part: Literal["controller", "plant"] = "controller"
    try:
        for t in range(steps):
            part = "controller"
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
            u_h = np.asarray(decision.u_nominal, dtype=float).reshape(n_u)
            x_pred = np.asarray(decision.x_predicted, dtype=float).reshape(n_x)
            part = "plant"
            if delay:
                buffer.append(u)
                u_applied = buffer.popleft()
            else:
                u_applied = u
            x_next = system.step(x, u_applied)
            if disturbance is not None:
                x_next = x_next + as_vector(disturbance(t, x), n_x, "disturbance(t, x)")
            if true_signal is not None:
                x_next[system.n_plant:] = true_signal(t + 1)
            x = x_next
            inputs[t], applied[t] = u, u_applied
            nominal[t], predicted[t] = u_h, x_pred
            active[t], certified[t] = bool(decision.modified), bool(decision.certified)
            recovering[t] = bool(getattr(controller, "recovering", False))
            outside[t] = bool(getattr(decision, "outside_region", False))
            exceeded[t] = bool(getattr(decision, "model_error_exceeded", False))
            states[t + 1], h[t + 1] = x, h_of(x)
            k = t + 1
            if not np.all(np.isfinite(x)):
                stop_reason, stop_step = "diverged", t + 1
                break
    except BaseException as exc:  # nothing computed is lost: attach the run, re-raise
        stop_reason = ("interrupted" if isinstance(exc, KeyboardInterrupt)
                       else "controller_error" if part == "controller" else "plant_error")
        stop_step = k
        try:
            exc.trajectory = record()  # type: ignore[attr-defined]
        except AttributeError:  # pragma: no cover - an exception type without a __dict__
            pass
        raise
    return record()


def _reset_recovering(controller: _Controller, x: NDArray[np.float64]) -> Any:
    """``controller.reset(x, on_unsafe_start="recover")``, or a clear error for a controller
    without it."""
    try:
        return controller.reset(x, on_unsafe_start="recover")  # type: ignore[call-arg]
    except TypeError as exc:
        if "on_unsafe_start" not in str(exc):
            raise
        raise InvalidInputError(
            f"on_unsafe_start='recover' needs a controller whose reset() takes "
            f"on_unsafe_start= (SafeController does); {type(controller).__name__} does "
            "not") from None


def _signal_source(system: DiscreteSystem, signal: Any,
                   steps: int) -> Callable[[int], NDArray[np.float64]] | None:
    """``t -> p(t)`` validated, from a callable or a ``(steps + 1, n_p)`` table."""
    if signal is None:
        return None
    if system.n_p == 0:
        raise InvalidInputError(
            f"signal= needs a plant with an exogenous signal (DiscreteSystem.with_signal); "
            f"{system.name} has none")
    n_p = system.n_p
    if callable(signal):
        return lambda t: as_vector(signal(t), n_p, f"signal({t})")
    table = np.asarray(signal, dtype=float)
    if table.ndim != 2 or table.shape[1] != n_p or table.shape[0] < steps + 1:
        raise InvalidInputError(
            f"signal must be callable or have shape ({steps + 1}, {n_p}), got {table.shape}")
    if not np.isfinite(table[: steps + 1]).all():
        raise InvalidInputError("signal must be finite")
    return lambda t: table[t].copy()


def clipped_to_bounds(
    u: NDArray[np.float64], u_nominal: NDArray[np.float64], system: DiscreteSystem
) -> NDArray[np.bool_]:
    """Which rows of ``u`` are only ``u_nominal`` clipped to the input bounds of ``system``.

    Row ``t`` is True when ``u_nominal[t]`` lies outside the bounds and ``u[t]`` equals
    ``clip(u_nominal[t], lower, upper)`` to ``1e-9`` (absolute plus relative). For a box
    the clipped candidate is the nearest input inside the bounds, so when it is permissive
    the shield returns it: such a step is shield-active only because of the bounds, not
    for safety. Vectorised; used after a run, never per step.

    Parameters
    ----------
    u, u_nominal : (k, n_u) ndarray
        The inputs returned and the nominal candidates.
    system : DiscreteSystem
        Supplies the bounds (no bounds: every row is False).

    Returns
    -------
    (k,) bool ndarray

    Examples
    --------
    >>> import numpy as np
    >>> from delayshield import DiscreteSystem
    >>> sys_ = DiscreteSystem(lambda x, u: [x[0] + u[0]], 1, 1, input_bounds=(-1.0, 1.0))
    >>> clipped_to_bounds(np.array([[1.0], [0.5], [1.0]]), np.array([[3.0], [3.0], [1.0]]),
    ...                   sys_).tolist()
    [True, False, False]
    """
    u = np.asarray(u, dtype=float).reshape(-1, system.n_u)
    uh = np.asarray(u_nominal, dtype=float).reshape(-1, system.n_u)
    if not system.has_input_bounds or u.shape[0] == 0:
        return np.zeros(u.shape[0], dtype=bool)
    lower, upper = system.lower_bounds, system.upper_bounds
    outside = np.any((uh < lower) | (uh > upper), axis=1)
    clip = np.clip(uh, lower, upper)
    close = np.all(np.abs(u - clip) <= _CLIP_TOL * (1.0 + np.abs(clip)), axis=1)
    return np.asarray(outside & close, dtype=bool)
