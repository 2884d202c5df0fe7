"""Discrete-time nonlinear systems ``x(t+1) = f(x(t), u(t))`` (paper, eq. 1)."""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np

from ._casadi_lock import CASADI_LOCK, casadi_guarded
from ._fast import FastFunction
from ._pickling import SymbolicState
from ._tracing import (
    FloatArray,
    as_nonnegative_int,
    as_vector,
    format_bytes,
    takes_positional,
    trace,
)
from .errors import InvalidInputError

if TYPE_CHECKING:
    from .signals import ExogenousSignal

__all__ = ["DiscreteSystem", "require_same_model"]

BoundsLike = tuple[Any, Any] | Sequence[Any]


def _state_dim_cost(n_x: int) -> str:
    return (f"a trace of f on {n_x} symbols and, for linearize() and the barriers, dense "
            f"Jacobians of {format_bytes(8.0 * n_x * n_x)} (n_x^2 floats)")


def _input_dim_cost(n_u: int) -> str:
    return (f"a shield solving eq. 21 over {n_u} inputs, with dense Hessians of "
            f"{format_bytes(8.0 * n_u * n_u)} and {n_u}-dimensional searches per step")


def validate_dimensions(n_x: Any, n_u: Any) -> tuple[int, int]:
    """``(n_x, n_u)`` validated as positive integers within the documented size limits.

    Checked before anything is traced or allocated: ``state_dim`` and ``input_dim`` of
    :data:`delayshield.limits.LIMITS` (override: :func:`delayshield.limits.allow_large`).

    Raises
    ------
    InvalidInputError
        Not positive integers.
    SizeLimitError
        ``n_x > 1000`` or ``n_u > 100`` outside :func:`~delayshield.limits.allow_large`.
    """
    n_x = as_nonnegative_int(n_x, "n_x", allow_zero=False, limit="state_dim",
                             estimate=_state_dim_cost)
    n_u = as_nonnegative_int(n_u, "n_u", allow_zero=False, limit="input_dim",
                             estimate=_input_dim_cost)
    return n_x, n_u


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


def _exact_zoh(rhs: ca.SX, x: ca.SX, u: ca.SX, dt: float) -> ca.SX:
    """``A_d x + B_d u + c_d``: exact zero-order hold of the affine field ``rhs`` over ``dt``."""
    from scipy.linalg import expm

    z = ca.vertcat(x, u)
    jac = ca.jacobian(rhs, z)
    if ca.depends_on(jac, z):
        raise InvalidInputError(
            "method 'exact_zoh_linear' needs fc(x, u) = A x + B u + c (affine); this fc is "
            "nonlinear: use method='rk4' (with substeps) or 'euler'"
        )
    n, m = x.numel(), u.numel()
    const = ca.Function("affine", [z], [jac, ca.substitute(rhs, z, ca.DM.zeros(n + m))])
    jac_v, c_v = (np.array(v, dtype=float) for v in const(np.zeros(n + m)))
    if not (np.isfinite(jac_v).all() and np.isfinite(c_v).all()):
        raise InvalidInputError("method 'exact_zoh_linear': A, B or c is not finite")
    # Piecewise-constant terms (if_else, sign, floor) have a zero Jacobian but are not
    # affine: the remainder rhs - (J z + c) must vanish identically.
    remainder = ca.simplify(rhs - ca.mtimes(ca.DM(jac_v), z) - ca.DM(c_v))
    check = ca.Function("remainder", [z], [remainder])
    rng = np.random.default_rng(0)
    samples = [rng.normal(scale=scale, size=n + m) for scale in (0.1, 1.0, 10.0, 100.0)]
    if ca.depends_on(remainder, z) and any(
        np.abs(np.array(check(p), dtype=float)).max() > 1e-9 * (1.0 + np.abs(p).max())
        for p in samples
    ):
        raise InvalidInputError(
            "method 'exact_zoh_linear' needs fc(x, u) = A x + B u + c (affine); this fc has "
            "piecewise or nonlinear terms: use method='rk4' (with substeps) or 'euler'"
        )
    big = np.zeros((n + m + 1, n + m + 1))
    big[:n, : n + m] = jac_v
    big[:n, n + m] = c_v.reshape(-1)
    phi = expm(big * dt)
    a_d, b_d, c_d = phi[:n, :n], phi[:n, n : n + m], phi[:n, n + m]
    return ca.mtimes(ca.DM(a_d), x) + ca.mtimes(ca.DM(b_d), u) + ca.DM(c_d)


class DiscreteSystem(SymbolicState):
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
    SizeLimitError
        ``n_x`` above 1000 or ``n_u`` above 100 (:data:`delayshield.limits.LIMITS`),
        refused before anything is traced; wrap the call in
        :func:`delayshield.limits.allow_large` to build it anyway.
    TracingError
        ``f`` cannot be evaluated on symbols or returns the wrong number of entries.

    Examples
    --------
    >>> import numpy as np
    >>> from delayshield import DiscreteSystem
    >>> sys = DiscreteSystem(lambda x, u: [x[0] + 0.1 * x[1], x[1] + 0.1 * u[0]],
    ...                      n_x=2, n_u=1)
    >>> sys.step([1.0, 0.0], [1.0]).tolist()
    [1.0, 0.1]

    A system pickles and deep-copies (its CasADi functions and expressions are
    serialised); the user's ``f`` is not kept: ``_user_f`` is None after unpickling.
    Unpickling runs code: only unpickle systems (controllers, shields) from a source you
    trust, as for any pickle.

    Two systems are the same model when their :attr:`fingerprint` is equal (the traced
    ``f``, the dimensions, the input bounds, the signal); everything that combines a
    system with barriers (controllers, the runtime, the Gym wrappers, the shield) refuses
    barriers built on another model (:func:`require_same_model`).
    """

    _pickle_drop = ("_user_f", "_fingerprint")

    @casadi_guarded
    def __init__(
        self,
        f: Callable[[Any, Any], Any],
        n_x: int,
        n_u: int,
        input_bounds: BoundsLike | None = None,
        name: str | None = None,
    ) -> None:
        self.n_x, self.n_u = validate_dimensions(n_x, n_u)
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
        self._fingerprint: str | None = None
        self._fast = FastFunction(self.function)
        self._jacobians: ca.Function | None = None
        self.signal: ExogenousSignal | None = None
        """The exogenous signal of a system built by :meth:`with_signal` (else None)."""
        self.n_p = 0
        """Number of signal components at the end of the state (0 without a signal)."""

    @classmethod
    @casadi_guarded
    def with_signal(
        cls,
        f: Callable[..., Any],
        n_x: int,
        n_u: int,
        signal: ExogenousSignal,
        input_bounds: BoundsLike | None = None,
        name: str | None = None,
    ) -> DiscreteSystem:
        """A plant ``x(t+1) = f(x, u, p)`` driven by an exogenous signal ``p(t)``.

        Returns the model of ``z = [x, p]``,
        ``z(t+1) = [f(x(t), u(t), p(t)), g(p(t))]`` with ``g`` the signal's declared
        predictor (:class:`~delayshield.signals.ExogenousSignal`). Everything downstream
        (barriers, relative degree, the ``psi`` recursion of eq. 3, the predictor of eq. 18,
        the compiled filter, the runtime) works on ``z``; the measured signal enters as
        ``p=`` in :meth:`step`, :meth:`~delayshield.shield.Shield.filter`,
        :meth:`~delayshield.controller.ShieldedController.step` and friends, or as the
        last ``n_p`` entries of a full state ``z``.

        Parameters
        ----------
        f : callable
            ``f(x, u, p) -> x_next`` (three positional parameters without defaults), or
            ``f(x, u)`` when only the barriers depend on the signal (moving obstacles).
        n_x, n_u : int
            Plant state and input dimensions; the returned system has
            ``n_x + signal.n_p`` states.
        signal : ExogenousSignal
        input_bounds, name
            As for :class:`DiscreteSystem`.

        Raises
        ------
        InvalidInputError, TracingError
            As for :class:`DiscreteSystem`.

        Examples
        --------
        A point on a line and an obstacle moving at constant velocity:

        >>> from delayshield import DiscreteSystem, ExogenousSignal
        >>> obstacle = ExogenousSignal.constant_velocity(1, dt=0.1)
        >>> sys = DiscreteSystem.with_signal(lambda x, u: [x[0] + 0.1 * u[0]], 1, 1, obstacle)
        >>> sys.n_x, sys.n_p, sys.n_plant
        (3, 2, 1)
        >>> sys.step([0.0], [1.0], p=[2.0, -1.0]).round(12).tolist()
        [0.1, 1.9, -1.0]
        """
        from .signals import ExogenousSignal

        if not isinstance(signal, ExogenousSignal):
            raise InvalidInputError(
                f"signal must be an ExogenousSignal, got {type(signal).__name__}")
        n_x, n_u = validate_dimensions(n_x, n_u)
        n_p = signal.n_p
        z = ca.SX.sym("z", n_x + n_p)
        u = ca.SX.sym("u", n_u)
        x, p = z[:n_x], z[n_x:]
        if isinstance(f, ca.Function):
            if f.n_in() not in (2, 3):
                raise InvalidInputError("f as a casadi.Function must take (x, u) or (x, u, p)")
            x_next = f(x, u, p) if f.n_in() == 3 else f(x, u)
        elif takes_positional(f, 3):
            x_next = trace(f, [x, u, p], n_x, "f(x, u, p)")
        else:
            x_next = trace(f, [x, u], n_x, "f(x, u)")
        fz = ca.Function("f", [z, u], [ca.vertcat(x_next, signal.predictor(p))])
        system = cls(fz, n_x + n_p, n_u, input_bounds=input_bounds,
                     name=name or f"system+{signal.name}")
        system._user_f = f
        system.signal = signal
        system.n_p = n_p
        system._fingerprint = None  # it covers n_p
        return system

    @property
    def n_plant(self) -> int:
        """Dimension of the plant state ``x`` without the signal (``n_x - n_p``)."""
        return self.n_x - self.n_p

    def join_signal(self, x: Any, p: Any) -> FloatArray:
        """``z = [x, p]`` from a plant state ``(n_plant,)`` and a measured signal ``(n_p,)``."""
        if self.n_p == 0:
            raise InvalidInputError(
                f"{self.name} has no exogenous signal: pass the state alone, without p")
        return np.concatenate([as_vector(x, self.n_plant, "x"), as_vector(p, self.n_p, "p")])

    def split_signal(self, z: Any) -> tuple[FloatArray, FloatArray]:
        """``(x, p)``: the plant state and the signal of a full state ``z``."""
        zv = as_vector(z, self.n_x, "z")
        return zv[: self.n_plant], zv[self.n_plant:]

    def state_of(self, x: Any, p: Any = None, name: str = "x") -> FloatArray:
        """The model state as a validated ``(n_x,)`` array: ``x`` itself, or ``[x, p]``.

        With a signal, ``x`` is either the full state ``z`` (``p=None``) or the plant state
        with ``p`` the measured signal.
        """
        if p is None:
            if self.n_p and np.size(x) == self.n_plant:
                raise InvalidInputError(
                    f"{name} has the plant's {self.n_plant} entries but {self.name} also "
                    f"carries an exogenous signal of {self.n_p}: pass p=... (the measured "
                    f"signal) or the full state [x, p] of {self.n_x}")
            return as_vector(x, self.n_x, name)
        return self.join_signal(x, p)

    # ------------------------------------------------------------------ constructors
    @classmethod
    @casadi_guarded
    def from_continuous(
        cls,
        fc: Callable[[Any, Any], Any],
        n_x: int,
        n_u: int,
        dt: float,
        method: str = "rk4",
        input_bounds: BoundsLike | None = None,
        name: str | None = None,
        *,
        substeps: int = 1,
        signal: ExogenousSignal | None = None,
    ) -> DiscreteSystem:
        """Discretise ``dx/dt = fc(x, u)`` with the input held over each period ``dt``.

        The input is held constant over ``[k dt, (k + 1) dt)`` (zero-order hold), which is
        how a digital controller drives the plant of eq. 1.

        Parameters
        ----------
        fc : callable
            Continuous-time vector field, traced like ``f`` in :class:`DiscreteSystem`.
        n_x, n_u : int
            Dimensions.
        dt : float
            Sampling period (positive).
        method : {"rk4", "euler", "exact_zoh_linear"}
            * ``"rk4"``: classical Runge-Kutta 4, CasADi's ``rk`` integrator expanded to
              an expression graph (so barriers can be differentiated and code generated);
            * ``"euler"``: explicit Euler ``x + dt fc(x, u)``; for the unicycle this is
              exactly the paper's eq. 22;
            * ``"exact_zoh_linear"``: the exact zero-order-hold discretisation of an affine
              ``fc(x, u) = A x + B u + c``: ``x(t+1) = A_d x + B_d u + c_d`` with
              ``[[A_d, B_d, c_d], [0, I, 0], [0, 0, 1]] = expm([[A, B, c], [0, 0, 0],
              [0, 0, 0]] dt)``. ``fc`` must be affine (checked structurally).
        input_bounds, name
            As for :class:`DiscreteSystem`.
        substeps : int
            Integration steps per period for ``"rk4"`` and ``"euler"`` (step ``dt /
            substeps``); ignored by the exact method.
        signal : ExogenousSignal, optional
            An exogenous signal (see :meth:`with_signal`): ``fc(x, u, p)`` (or ``fc(x, u)``)
            is integrated with ``p`` held over the period like the input, and the result is
            the model of ``z = [x, p]`` with the signal's own predictor.

        Raises
        ------
        InvalidInputError
            Non-positive ``dt`` or ``substeps``, an unknown method, or a non-affine ``fc``
            with ``"exact_zoh_linear"``.

        Examples
        --------
        >>> from delayshield import DiscreteSystem
        >>> sys = DiscreteSystem.from_continuous(lambda x, u: [x[1], u[0]], 2, 1, dt=0.1,
        ...                                      method="exact_zoh_linear")
        >>> sys.step([0.0, 0.0], [1.0]).round(12).tolist()
        [0.005, 0.1]
        """
        if isinstance(dt, bool) or not isinstance(dt, (int, float, np.floating)) or (
            not np.isfinite(dt) or dt <= 0
        ):
            raise InvalidInputError(f"dt must be a positive finite number, got {dt!r}")
        steps = as_nonnegative_int(substeps, "substeps", allow_zero=False)
        n_x, n_u = validate_dimensions(n_x, n_u)
        x = ca.SX.sym("x", n_x)
        u = ca.SX.sym("u", n_u)
        held = u  # what is held over the period: the input, and the signal if any
        if signal is not None:
            from .signals import ExogenousSignal

            if not isinstance(signal, ExogenousSignal):
                raise InvalidInputError(
                    f"signal must be an ExogenousSignal, got {type(signal).__name__}")
            p = ca.SX.sym("p", signal.n_p)
            held = ca.vertcat(u, p)
            if takes_positional(fc, 3):
                rhs = trace(fc, [x, u, p], n_x, "fc(x, u, p)")
            else:
                rhs = trace(fc, [x, u], n_x, "fc(x, u)")
        else:
            rhs = trace(fc, [x, u], n_x, "fc(x, u)")
        if method == "euler":
            fcx = ca.Function("fc", [x, held], [rhs])
            h = float(dt) / steps
            x_next = x
            for _ in range(steps):
                x_next = x_next + h * fcx(x_next, held)
        elif method == "rk4":
            integrator = ca.integrator(
                "rk4", "rk", {"x": x, "p": held, "ode": rhs}, 0.0, float(dt),
                {"simplify": True, "number_of_finite_elements": steps},
            ).expand()
            x_next = integrator(x0=x, p=held)["xf"]
        elif method == "exact_zoh_linear":
            x_next = _exact_zoh(rhs, x, held, float(dt))
        else:
            raise InvalidInputError(
                f"method must be 'rk4', 'euler' or 'exact_zoh_linear', got {method!r}"
            )
        if signal is not None:
            fdp = ca.Function("f", [x, u, held[n_u:]], [x_next])
            return cls.with_signal(fdp, n_x, n_u, signal, input_bounds=input_bounds, name=name)
        fd = ca.Function("f", [x, u], [x_next])
        return cls(fd, n_x, n_u, input_bounds=input_bounds, name=name)

    # ------------------------------------------------------------------ properties
    @property
    def fingerprint(self) -> str:
        """The model's SHA-256 in hex, over the serialised CasADi function of ``f``,
        ``n_x``, ``n_u``, ``n_p`` and the input bounds (not the ``name``).

        Equal for the same system, a system rebuilt from the same ``f`` and parameters, and
        a pickled and unpickled system; different when ``f`` differs anywhere (a sampling
        period of 0.1 instead of 0.05 with the same dimensions, say). Computed once, when
        first asked for.

        Examples
        --------
        >>> from delayshield.systems import unicycle
        >>> a, b = unicycle.make_system(), unicycle.make_system()
        >>> other = unicycle.make_system(T=0.1)
        >>> a.fingerprint == b.fingerprint, a.fingerprint == other.fingerprint
        (True, False)
        """
        if getattr(self, "_fingerprint", None) is None:
            digest = hashlib.sha256()
            digest.update(f"n_x={self.n_x};n_u={self.n_u};n_p={self.n_p};".encode())
            digest.update(np.ascontiguousarray(self.lower_bounds, dtype="<f8").tobytes())
            digest.update(np.ascontiguousarray(self.upper_bounds, dtype="<f8").tobytes())
            digest.update(self.function.serialize().encode())
            self._fingerprint = digest.hexdigest()
        return self._fingerprint  # type: ignore[return-value]

    def same_model(self, other: Any) -> bool:
        """``other`` is a :class:`DiscreteSystem` with the same :attr:`fingerprint`."""
        return isinstance(other, DiscreteSystem) and (
            other is self or other.fingerprint == self.fingerprint)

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
    def step(self, x: Any, u: Any, p: Any = None) -> FloatArray:
        """Next state ``f(x, u)``.

        Parameters
        ----------
        x : (n_x,) array_like
            Current state (finite).
        u : (n_u,) array_like or float
            Input (finite; a float is accepted when ``n_u == 1``).
        p : (n_p,) array_like, optional
            The measured exogenous signal (systems built by :meth:`with_signal`); ``x`` is
            then the plant state of ``n_plant`` entries.

        Returns
        -------
        (n_x,) ndarray
            With a signal, the next full state ``[x(t+1), g(p)]``.
        """
        xv = self.state_of(x, p)
        uv = as_vector(u, self.n_u, "u")
        return self._fast(xv, uv)[0].copy()

    def linearize(self, x: Any, u: Any) -> tuple[FloatArray, FloatArray]:
        """Exact Jacobians ``A = df/dx`` and ``B = df/du`` at ``(x, u)`` (CasADi AD).

        Returns
        -------
        A : (n_x, n_x) ndarray
        B : (n_x, n_u) ndarray

        Examples
        --------
        >>> from delayshield.systems import unicycle
        >>> A, B = unicycle.make_system().linearize([0.0, 0.0, 0.0], [0.0])
        >>> A.tolist(), B.ravel().tolist()
        ([[1.0, 0.0, -0.0], [0.0, 1.0, 0.05], [0.0, 0.0, 1.0]], [0.0, 0.0, 0.05])
        """
        xv = as_vector(x, self.n_x, "x")
        uv = as_vector(u, self.n_u, "u")
        if self._jacobians is None:
            with CASADI_LOCK:  # built at the first call (construction: locked)
                self._jacobians = ca.Function(
                    "f_jac", [self.x_sym, self.u_sym],
                    [ca.jacobian(self.next_state_expr, self.x_sym),
                     ca.jacobian(self.next_state_expr, self.u_sym)])
        a, b = self._jacobians(xv, uv)
        return np.array(a, dtype=float), np.array(b, dtype=float)

    @casadi_guarded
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


def require_same_model(system: DiscreteSystem, other: DiscreteSystem, what: str) -> None:
    """Refuse ``other`` (the system ``what`` was built on) unless it is ``system``'s model.

    The models are compared by :attr:`DiscreteSystem.fingerprint` (the traced functions),
    not by their dimensions: a barrier built on a unicycle with ``T = 0.1`` certifies
    inputs for that model, and with a ``T = 0.05`` system every release would be reported
    certified while the plant leaves the safe set.

    Parameters
    ----------
    system : DiscreteSystem
        The loop's model.
    other : DiscreteSystem
        The model of a barrier, a shield or a controller.
    what : str
        What was built on ``other``, for the message (``"barrier 'obstacle'"``).

    Raises
    ------
    InvalidInputError
        The models differ; the message says how (dimensions, input bounds, signal or ``f``).

    Examples
    --------
    >>> from delayshield.system import require_same_model
    >>> from delayshield.systems import unicycle
    >>> fast, slow = unicycle.make_system(T=0.05), unicycle.make_system(T=0.1)
    >>> require_same_model(fast, unicycle.make_system(T=0.05), "barrier 'b'")
    >>> require_same_model(fast, slow, "barrier 'b'")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    delayshield.errors.InvalidInputError: barrier 'b' was built on another model than ...
    """
    if system.same_model(other):
        return
    if not isinstance(other, DiscreteSystem):
        raise InvalidInputError(f"{what} is not built on a DiscreteSystem, got {other!r}")
    if (other.n_x, other.n_u, other.n_p) != (system.n_x, system.n_u, system.n_p):
        how = (f"dimensions (n_x, n_u, n_p) = {(other.n_x, other.n_u, other.n_p)} instead of "
               f"{(system.n_x, system.n_u, system.n_p)}")
    elif not (np.array_equal(other.lower_bounds, system.lower_bounds)
              and np.array_equal(other.upper_bounds, system.upper_bounds)):
        how = (f"input bounds ({other.lower_bounds.tolist()}, {other.upper_bounds.tolist()}) "
               f"instead of ({system.lower_bounds.tolist()}, {system.upper_bounds.tolist()})")
    else:
        how = ("the same dimensions and bounds but a different f(x, u) (another sampling "
               "period, parameter or discretisation; compared by the traced function)")
    raise InvalidInputError(
        f"{what} was built on another model than {system.name!r}: {other.name!r} has {how}; "
        "build it on this system (its certificates hold only for the model it was built on)")
