"""Exogenous signals ``p(t)``: moving obstacles, a lead vehicle, a time-varying limit.

A barrier or a model may depend on a measured signal ``p(t)`` that the controller does not
drive: the positions and velocities of moving obstacles, the speed of a lead vehicle, a
limit that changes with time. Over the delay and over the barrier's own horizon (``r``
steps of eq. 3) the shield needs ``p`` in the future, so each signal declares a
*predictor* ``p(t+1) = g(p(t))``:

* :meth:`ExogenousSignal.constant`: ``p(t+1) = p(t)`` (a limit that holds, a parked car);
* :meth:`ExogenousSignal.constant_velocity`: ``p = [q, q_dot]``, ``q(t+1) = q(t) + T
  q_dot(t)``, ``q_dot(t+1) = q_dot(t)`` (an obstacle or a lead vehicle keeping its
  velocity);
* :meth:`ExogenousSignal.custom`: any ``g(p)`` written like a model, e.g. a worst-case
  predictor (the lead vehicle brakes as hard as it can), which makes the certificate hold
  for every behaviour the worst case bounds.

:meth:`delayshield.system.DiscreteSystem.with_signal` then builds the model of
``z = [x, p]``, ``z(t+1) = [f(x, u, p), g(p)]``: the relative degree, the ``psi``
recursion (eq. 3), the predictor over the delay (eq. 18), the compiled filter, the runtime
and the sweeps all work on ``z`` unchanged, and the measured ``p(t)`` enters every
``step``/``filter`` call (``p=``). The guarantee is the paper's for this model: it holds
when the signal follows its predictor (or, for a worst-case predictor, when the
certificate is monotone in the signal, see the docs "Exogenous signals").
"""

from __future__ import annotations

import numbers
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from ._casadi_lock import casadi_guarded
from ._tracing import FloatArray, as_nonnegative_int, as_vector, trace
from .errors import InvalidInputError

__all__ = ["ExogenousSignal"]


def _dim(n: Any, name: str) -> int:
    return as_nonnegative_int(n, name, allow_zero=False, limit="state_dim")


def _period(dt: Any) -> float:
    if isinstance(dt, bool) or not isinstance(dt, numbers.Real) or not (
        np.isfinite(float(dt)) and float(dt) > 0
    ):
        raise InvalidInputError(f"dt must be a positive finite number, got {dt!r}")
    return float(dt)


@dataclass(frozen=True, eq=False)
class ExogenousSignal:
    """A measured signal ``p(t)`` of ``n_p`` numbers and its predictor ``p(t+1) = g(p(t))``.

    Build one with :meth:`constant`, :meth:`constant_velocity`, :meth:`custom` or
    :meth:`stack`; pass it to :meth:`delayshield.system.DiscreteSystem.with_signal`.

    Attributes
    ----------
    n_p : int
        Number of signal components.
    predictor : casadi.Function
        ``p_next = predictor(p)``, the declared one-step model of the signal.
    kind : str
        ``"constant"``, ``"constant_velocity"``, ``"custom"`` or ``"stack"``.
    labels : tuple of str
        A name per component (for messages, telemetry and figures).
    name : str

    Examples
    --------
    >>> from delayshield import ExogenousSignal
    >>> obstacle = ExogenousSignal.constant_velocity(2, dt=0.1, name="obstacle")
    >>> obstacle.n_p, obstacle.labels
    (4, ('obstacle.q0', 'obstacle.q1', 'obstacle.v0', 'obstacle.v1'))
    >>> obstacle.predict([0.0, 1.0, 2.0, -1.0], steps=3).round(12).tolist()
    [0.6, 0.7, 2.0, -1.0]
    """

    n_p: int
    predictor: ca.Function = field(repr=False)
    kind: str = "custom"
    labels: tuple[str, ...] = ()
    name: str = "p"

    def __post_init__(self) -> None:
        if len(self.labels) != self.n_p:
            raise InvalidInputError(
                f"labels must name the {self.n_p} components, got {len(self.labels)}")

    # ------------------------------------------------------------------ constructors
    @classmethod
    @casadi_guarded
    def constant(cls, n_p: int, *, name: str = "p",
                 labels: Sequence[str] | None = None) -> ExogenousSignal:
        """``p(t+1) = p(t)``: the signal is predicted to hold its last measured value.

        Parameters
        ----------
        n_p : int
            Number of components (positive).
        name : str
        labels : sequence of str, optional
            Component names (default ``name[i]``).
        """
        n = _dim(n_p, "n_p")
        p = ca.SX.sym("p", n)
        fn = ca.Function("g", [p], [p], ["p"], ["p_next"])
        return cls(n, fn, "constant", _labels(labels, n, [f"{name}[{i}]" for i in range(n)]),
                   name)

    @classmethod
    @casadi_guarded
    def constant_velocity(cls, n_q: int, dt: float, *, name: str = "p") -> ExogenousSignal:
        """``p = [q, q_dot]`` with ``q(t+1) = q(t) + dt q_dot(t)`` and ``q_dot(t+1) = q_dot(t)``.

        Parameters
        ----------
        n_q : int
            Number of position components; the signal has ``2 n_q`` (positions, then
            velocities).
        dt : float
            The sampling period.
        name : str
        """
        n = _dim(n_q, "n_q")
        step = _period(dt)
        p = ca.SX.sym("p", 2 * n)
        nxt = ca.vertcat(p[:n] + step * p[n:], p[n:])
        fn = ca.Function("g", [p], [nxt], ["p"], ["p_next"])
        labels = tuple([f"{name}.q{i}" for i in range(n)] + [f"{name}.v{i}" for i in range(n)])
        return cls(2 * n, fn, "constant_velocity", labels, name)

    @classmethod
    @casadi_guarded
    def custom(cls, g: Callable[[Any], Any], n_p: int, *, name: str = "p",
               labels: Sequence[str] | None = None) -> ExogenousSignal:
        """A user predictor ``p(t+1) = g(p(t))``, traced once like a model.

        Parameters
        ----------
        g : callable or casadi.Function
            ``g(p) -> p_next`` written with arithmetic and ``numpy`` or ``casadi`` math.
        n_p : int
        name : str
        labels : sequence of str, optional

        Raises
        ------
        TracingError
            ``g`` cannot be traced or returns the wrong number of entries.

        Examples
        --------
        A lead vehicle's speed, predicted to brake at 4 m/s^2 down to standstill:

        >>> import numpy as np
        >>> from delayshield import ExogenousSignal
        >>> lead = ExogenousSignal.custom(lambda p: [np.maximum(p[0] - 0.1 * 4.0, 0.0)], 1)
        >>> lead.predict([1.0], steps=3).round(12).tolist()
        [0.0]
        """
        n = _dim(n_p, "n_p")
        p = ca.SX.sym("p", n)
        if isinstance(g, ca.Function):
            if g.n_in() != 1 or g.numel_in(0) != n or g.numel_out(0) != n:
                raise InvalidInputError(
                    f"g as a casadi.Function must map ({n},) to ({n},)")
            expr = g(p)
        else:
            expr = trace(g, [p], n, "g(p)")
        fn = ca.Function("g", [p], [expr], ["p"], ["p_next"])
        return cls(n, fn, "custom", _labels(labels, n, [f"{name}[{i}]" for i in range(n)]),
                   name)

    @classmethod
    @casadi_guarded
    def stack(cls, *signals: ExogenousSignal, name: str = "p") -> ExogenousSignal:
        """Several signals side by side, ``p = [p_1, p_2, ...]``, each with its predictor.

        Examples
        --------
        >>> from delayshield import ExogenousSignal
        >>> two = ExogenousSignal.stack(*[ExogenousSignal.constant_velocity(2, 0.1, name=f"o{i}")
        ...                               for i in range(2)])
        >>> two.n_p, two.labels[4]
        (8, 'o1.q0')
        """
        if not signals or not all(isinstance(s, ExogenousSignal) for s in signals):
            raise InvalidInputError("stack needs one or more ExogenousSignal objects")
        n = sum(s.n_p for s in signals)
        p = ca.SX.sym("p", n)
        parts, start = [], 0
        for s in signals:
            parts.append(s.predictor(p[start:start + s.n_p]))
            start += s.n_p
        fn = ca.Function("g", [p], [ca.vertcat(*parts)], ["p"], ["p_next"])
        return cls(n, fn, "stack", tuple(lab for s in signals for lab in s.labels), name)

    # ------------------------------------------------------------------ evaluation
    def predict(self, p: Any, steps: int = 1) -> FloatArray:
        """``g`` applied ``steps`` times to ``p``: the predicted signal ``steps`` ahead."""
        value = as_vector(p, self.n_p, "p")
        count = as_nonnegative_int(
            steps, "steps", limit="steps",
            estimate=lambda k: f"{k} evaluations of the predictor (~1 us each)")
        for _ in range(count):
            value = np.asarray(self.predictor(value), dtype=float).reshape(-1)
        return value


def _labels(given: Sequence[str] | None, n: int, default: list[str]) -> tuple[str, ...]:
    if given is None:
        return tuple(default)
    labels = tuple(str(s) for s in given)
    if len(labels) != n:
        raise InvalidInputError(f"labels must name the {n} components, got {len(labels)}")
    return labels
