"""Discrete-time nonlinear systems ``x(t+1) = f(x(t), u(t))`` (paper, eq. 1)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import casadi as ca
import numpy as np

from ._fast import FastFunction
from ._tracing import FloatArray, as_nonnegative_int, as_vector, trace
from .errors import InvalidInputError

__all__ = ["DiscreteSystem"]

BoundsLike = tuple[Any, Any] | Sequence[Any]


def _parse_bounds(bounds: BoundsLike | None, n_u: int) -> tuple[FloatArray, FloatArray]:
    if bounds is None:
        return np.full(n_u, -np.inf), np.full(n_u, np.inf)
    try:
        lower, upper = bounds
    except (TypeError, ValueError):
        raise InvalidInputError(
            f"input_bounds must be a pair (lower, upper), got {bounds!r}"
        ) from None
    try:
        lb = np.broadcast_to(np.asarray(lower, dtype=float), (n_u,)).copy()
        ub = np.broadcast_to(np.asarray(upper, dtype=float), (n_u,)).copy()
    except (TypeError, ValueError):
        raise InvalidInputError(
            f"input_bounds must be (lower, upper) with scalars or arrays of shape ({n_u},), "
            f"got {bounds!r}"
        ) from None
    if np.any(np.isnan(lb)) or np.any(np.isnan(ub)):
        raise InvalidInputError("input_bounds must not contain NaN")
    if np.any(lb == np.inf) or np.any(ub == -np.inf):
        raise InvalidInputError(
            f"input_bounds: a lower bound of +inf or an upper bound of -inf leaves no input, "
            f"got lower={lb}, upper={ub}"
        )
    if np.any(lb > ub):
        raise InvalidInputError(f"input_bounds need lower <= upper, got lower={lb}, upper={ub}")
    return lb, ub


class DiscreteSystem:
    """A nonlinear discrete-time system ``x(t+1) = f(x(t), u(t))`` (paper, eq. 1).

    ``f`` is traced once with CasADi symbols; afterwards the system evaluates and
    differentiates a compiled CasADi function.

    Parameters
    ----------
    f : callable
        ``f(x, u) -> x_next`` written with arithmetic and ``numpy`` or ``casadi`` math
        (``np.cos`` and ``ca.cos`` both work). ``x`` and ``u`` are 1-D array-likes of
        length ``n_x`` and ``n_u``; return a list, tuple or array of ``n_x`` entries.
    n_x, n_u : int
        State and input dimensions (both positive).
    input_bounds : (lower, upper), optional
        Box bounds on the input, scalars or ``(n_u,)`` arrays; ``±inf`` for no bound.
    name : str, optional
        A label used in messages and figures.

    Attributes
    ----------
    function : casadi.Function
        ``x_next = function(x, u)``, inputs named ``x``, ``u``, output ``x_next``.
    lower_bounds, upper_bounds : (n_u,) ndarray
        Input bounds (``-inf``/``inf`` where unbounded).

    Raises
    ------
    InvalidInputError
        Non-positive dimensions or malformed bounds.
    TracingError
        ``f`` cannot be evaluated on symbols or returns the wrong number of entries.

    Examples
    --------
    >>> import numpy as np
    >>> from delayshield import DiscreteSystem
    >>> sys = DiscreteSystem(lambda x, u: [x[0] + 0.1 * x[1], x[1] + 0.1 * u[0]], n_x=2, n_u=1)
    >>> sys.step([1.0, 0.0], [1.0]).tolist()
    [1.0, 0.1]
    """

    def __init__(
        self,
        f: Callable[[Any, Any], Any],
        n_x: int,
        n_u: int,
        input_bounds: BoundsLike | None = None,
        name: str | None = None,
    ) -> None:
        self.n_x = as_nonnegative_int(n_x, "n_x", allow_zero=False)
        self.n_u = as_nonnegative_int(n_u, "n_u", allow_zero=False)
        self.name = name or "system"
        self.lower_bounds, self.upper_bounds = _parse_bounds(input_bounds, self.n_u)
        self.x_sym = ca.SX.sym("x", self.n_x)
        self.u_sym = ca.SX.sym("u", self.n_u)
        if isinstance(f, ca.Function):
            if f.n_in() != 2 or f.numel_in(0) != self.n_x or f.numel_in(1) != self.n_u:
                raise InvalidInputError(
                    f"f as a casadi.Function must take (x, u) of sizes ({self.n_x}, {self.n_u})"
                )
            expr = f(self.x_sym, self.u_sym)
            if expr.numel() != self.n_x:
                raise InvalidInputError(f"f must return {self.n_x} values, got {expr.numel()}")
        else:
            expr = trace(f, [self.x_sym, self.u_sym], self.n_x, "f(x, u)")
        self.next_state_expr: ca.SX = expr
        self.function = ca.Function(
            "f", [self.x_sym, self.u_sym], [expr], ["x", "u"], ["x_next"]
        )
        self._user_f = f
        self._fast = FastFunction(self.function)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_continuous(
        cls,
        fc: Callable[[Any, Any], Any],
        n_x: int,
        n_u: int,
        dt: float,
        method: str = "rk4",
        input_bounds: BoundsLike | None = None,
        name: str | None = None,
    ) -> DiscreteSystem:
        """Discretise ``dx/dt = fc(x, u)`` with the input held over each period ``dt``.

        Parameters
        ----------
        fc : callable
            Continuous-time vector field, traced like ``f`` in :class:`DiscreteSystem`.
        n_x, n_u : int
            Dimensions.
        dt : float
            Sampling period (positive).
        method : {"euler", "rk4"}
            Explicit Euler ``x + dt fc(x, u)`` or one classical Runge-Kutta 4 step.
        input_bounds, name
            As for :class:`DiscreteSystem`.
        """
        if isinstance(dt, bool) or not isinstance(dt, (int, float, np.floating)) or (
            not np.isfinite(dt) or dt <= 0
        ):
            raise InvalidInputError(f"dt must be a positive finite number, got {dt!r}")
        x = ca.SX.sym("x", as_nonnegative_int(n_x, "n_x", allow_zero=False))
        u = ca.SX.sym("u", as_nonnegative_int(n_u, "n_u", allow_zero=False))
        fcx = ca.Function("fc", [x, u], [trace(fc, [x, u], n_x, "fc(x, u)")])
        if method == "euler":
            x_next = x + dt * fcx(x, u)
        elif method == "rk4":
            k1 = fcx(x, u)
            k2 = fcx(x + dt / 2 * k1, u)
            k3 = fcx(x + dt / 2 * k2, u)
            k4 = fcx(x + dt * k3, u)
            x_next = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        else:
            raise InvalidInputError(f"method must be 'euler' or 'rk4', got {method!r}")
        fd = ca.Function("f", [x, u], [x_next])
        return cls(fd, n_x, n_u, input_bounds=input_bounds, name=name)

    # ------------------------------------------------------------------ properties
    @property
    def has_input_bounds(self) -> bool:
        """True if any input component has a finite bound."""
        bounds = np.concatenate([self.lower_bounds, self.upper_bounds])
        return bool(np.any(np.isfinite(bounds)))

    @property
    def input_bounds(self) -> tuple[FloatArray, FloatArray]:
        """``(lower, upper)`` input bounds as ``(n_u,)`` arrays."""
        return self.lower_bounds.copy(), self.upper_bounds.copy()

    # ------------------------------------------------------------------ evaluation
    def step(self, x: Any, u: Any) -> FloatArray:
        """Next state ``f(x, u)``.

        Parameters
        ----------
        x : (n_x,) array_like
            Current state (finite).
        u : (n_u,) array_like or float
            Input (finite; a float is accepted when ``n_u == 1``).

        Returns
        -------
        (n_x,) ndarray
        """
        xv = as_vector(x, self.n_x, "x")
        uv = as_vector(u, self.n_u, "u")
        return self._fast(xv, uv)[0].copy()

    def symbolic(self, x: ca.SX, u: ca.SX) -> ca.SX:
        """``f`` applied to CasADi expressions (for building derived functions)."""
        return self.function(x, u)

    def clip(self, u: Any) -> FloatArray:
        """Project ``u`` onto the input box."""
        return np.clip(as_vector(u, self.n_u, "u"), self.lower_bounds, self.upper_bounds)

    def __repr__(self) -> str:
        bounds = ""
        if self.has_input_bounds:
            bounds = f", input_bounds=({self.lower_bounds.tolist()}, {self.upper_bounds.tolist()})"
        return f"DiscreteSystem(name={self.name!r}, n_x={self.n_x}, n_u={self.n_u}{bounds})"
