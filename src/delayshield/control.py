"""python-control integration (extra ``control``): systems in, linearisations out.

* :func:`from_control` builds a :class:`~delayshield.DiscreteSystem` from a discrete-time
  ``control.NonlinearIOSystem`` (its update function ``updfcn(t, x, u, params)`` is traced
  once with CasADi, like any model) or a discrete-time ``control.StateSpace``
  (``x(t+1) = A x(t) + B u(t)``).
* :func:`to_statespace` returns the exact linearisation of a ``DiscreteSystem`` at an
  operating point as a ``control.StateSpace`` (CasADi's automatic differentiation, not
  finite differences), e.g. to design a nominal controller with ``control.dlqr``.

Only the state update matters to a shield: the output map of a python-control system is
ignored, and the shield works on the state.
"""

from __future__ import annotations

import numbers
from typing import Any

import casadi as ca
import numpy as np

from ._casadi_lock import casadi_guarded
from .errors import InvalidInputError
from .system import BoundsLike, DiscreteSystem

try:
    import control as ct
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        "delayshield.control needs python-control: pip install -e '.[control]' (from the "
        "repository)"
    ) from exc

__all__ = ["from_control", "to_statespace"]


def _is_discrete_period(dt: Any) -> bool:
    """python-control's discrete-time timebases: ``True`` (unspecified) or a period > 0."""
    if dt is True:
        return True
    return isinstance(dt, numbers.Real) and not isinstance(dt, bool) and bool(
        np.isfinite(float(dt)) and float(dt) > 0)


@casadi_guarded
def from_control(
    sys: Any,
    *,
    params: dict[str, Any] | None = None,
    input_bounds: BoundsLike | None = None,
    name: str | None = None,
) -> DiscreteSystem:
    """A :class:`~delayshield.DiscreteSystem` from a discrete-time python-control system.

    Parameters
    ----------
    sys : control.NonlinearIOSystem or control.StateSpace
        Discrete-time (``dt > 0`` or ``dt=True``). A ``NonlinearIOSystem``'s
        ``updfcn(t, x, u, params)`` must be written with arithmetic and ``numpy`` (or
        ``casadi``) functions so that it can be traced; it is evaluated at ``t = 0``, so it
        must not depend on time.
    params : dict, optional
        Parameter values, merged over ``sys.params``.
    input_bounds : (lower, upper), optional
        Box bounds on the input (python-control systems carry none).
    name : str, optional
        Defaults to ``sys.name``.

    Returns
    -------
    DiscreteSystem
        ``x(t+1) = f(x(t), u(t))`` (paper, eq. 1) with ``sys.nstates`` states and
        ``sys.ninputs`` inputs.

    Raises
    ------
    InvalidInputError
        Continuous-time systems, systems without states or inputs, other types.
    TracingError
        An update function that cannot be traced with CasADi symbols.

    Examples
    --------
    >>> import control as ct
    >>> from delayshield.control import from_control
    >>> plant = ct.ss([[1.0, 0.1], [0.0, 1.0]], [[0.005], [0.1]], [[1.0, 0.0]], 0, dt=0.1)
    >>> from_control(plant).step([0.0, 1.0], [2.0]).tolist()
    [0.11, 1.2]
    """
    if not isinstance(sys, ct.NonlinearIOSystem):
        raise InvalidInputError(
            f"sys must be a control.NonlinearIOSystem or control.StateSpace, got "
            f"{type(sys).__name__}"
        )
    if not _is_discrete_period(sys.dt):
        raise InvalidInputError(
            f"the python-control system must be discrete-time (dt > 0), got dt = {sys.dt!r}; "
            "discretise it first (control.sample_system) or use "
            "DiscreteSystem.from_continuous"
        )
    n_x, n_u = int(sys.nstates), int(sys.ninputs)
    if n_x < 1 or n_u < 1:
        raise InvalidInputError(
            f"the system needs at least one state and one input, got {n_x} and {n_u}")
    label = name or sys.name
    if isinstance(sys, ct.StateSpace):
        a, b = ca.DM(np.asarray(sys.A, dtype=float)), ca.DM(np.asarray(sys.B, dtype=float))
        x, u = ca.SX.sym("x", n_x), ca.SX.sym("u", n_u)
        linear = ca.Function("f", [x, u], [ca.mtimes(a, x) + ca.mtimes(b, u)])
        return DiscreteSystem(linear, n_x, n_u, input_bounds=input_bounds, name=label)
    if isinstance(sys, ct.InterconnectedSystem):
        raise InvalidInputError(
            "interconnected python-control systems (series, feedback, interconnect) are "
            "evaluated numerically by python-control and cannot be traced: write the combined "
            "update x(t+1) = f(x(t), u(t)) as one control.nlsys (or a DiscreteSystem)")
    if sys.updfcn is None:
        raise InvalidInputError("the NonlinearIOSystem has no update function (updfcn)")
    values = {**(sys.params or {}), **(params or {})}
    update = sys.updfcn

    def f(x: Any, u: Any) -> Any:
        return update(0.0, x, u, values)

    return DiscreteSystem(f, n_x, n_u, input_bounds=input_bounds, name=label)


def to_statespace(system: DiscreteSystem, x: Any, u: Any, dt: float | bool = True) -> Any:
    """The exact linearisation ``dx(t+1) = A dx + B du`` of ``system`` at ``(x, u)``.

    Parameters
    ----------
    system : DiscreteSystem
    x, u : array_like
        The operating point (an equilibrium ``f(x, u) = x`` when used for LQR design).
    dt : float or True
        Sampling period recorded in the result.

    Returns
    -------
    control.StateSpace
        ``A = df/dx``, ``B = df/du`` from CasADi's automatic differentiation; ``C = I``,
        ``D = 0`` (the state is the output).
    """
    if not isinstance(system, DiscreteSystem):
        raise InvalidInputError(f"system must be a DiscreteSystem, got {type(system).__name__}")
    if not _is_discrete_period(dt):
        raise InvalidInputError(
            f"dt must be the (positive) sampling period or True, got {dt!r}: the "
            "linearisation of a discrete-time system is discrete-time")
    a, b = system.linearize(x, u)
    return ct.ss(a, b, np.eye(system.n_x), np.zeros((system.n_x, system.n_u)), dt=dt)
