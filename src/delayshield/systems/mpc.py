"""A model-predictive nominal controller for the paper's unicycle (CasADi ``Opti`` + IPOPT).

:class:`UnicycleMPC` is a realistic *slow* nominal controller ``H(x)`` for the unicycle of
:mod:`delayshield.systems.unicycle` (eq. 22): at each call it solves, with IPOPT, ::

    min   sum_{k<N} (q_y y_k^2 + q_theta theta_k^2 + r u_k^2)
          + q_yN y_N^2 + q_thetaN theta_N^2
    s.t.  s_0 = x,  s_{k+1} = f(s_k, u_k)  (eq. 22, period T, speed V),  |u_k| <= u_max

over ``N = horizon`` steps and returns ``u_0``: it tracks the x-axis ``y = 0`` heading
``theta = 0``. It knows nothing of the obstacle: safety is the shield's job. Unlike the
paper's linear law, its computation takes milliseconds (more with a long horizon), which
is what :mod:`delayshield.runtime` and :func:`delayshield.runtime.latency.suggest_delay`
are for.

``theta`` is penalised as is (not wrapped to ``(-pi, pi]``): a heading of ``2 pi`` is
steered back to ``0``, which is right for the paper's scenario.

The object is picklable (it pickles its parameters only and rebuilds the ``Opti`` problem),
so it can run in a process pool; :meth:`UnicycleMPC.as_function` gives the same cold-start
solve as a ``casadi.Function`` (it contains IPOPT: it cannot be code-generated, and a
:class:`~delayshield.SafeController` given it calls it from Python).

:class:`TrackingMPC` is the same kind of nominal for any
:class:`~delayshield.system.DiscreteSystem`: it drives the model to a reference state with
quadratic weights. Every ready-made scenario gives one as ``make_mpc`` of its
:class:`~delayshield.systems.Scenario` (``delayshield realtime NAME --nominal mpc``).
"""

from __future__ import annotations

import contextlib
import functools
import math
import numbers
import threading
from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from .._casadi_lock import CASADI_LOCK, casadi_guarded
from .._tracing import as_vector
from ..errors import InvalidInputError, NonFiniteError
from ..system import DiscreteSystem

__all__ = ["DEFAULT_U_MAX", "TrackingMPC", "UnicycleMPC", "make_mpc"]

FloatArray = NDArray[np.float64]

DEFAULT_U_MAX = 20.0
"""Default turn-rate bound in rad/s. At ``T = 0.05`` one step turns the heading by up to
1 rad, far more than the tracking needs (the paper's law starts at ``-12.5``), so the bound
shapes only violent manoeuvres; it keeps IPOPT's problem bounded."""

_PARAMETERS = ("horizon", "T", "V", "q_y", "q_theta", "r", "q_y_terminal", "q_theta_terminal",
               "u_max", "max_iter", "tol")


def _one_call_at_a_time(method: Callable[..., Any]) -> Callable[..., Any]:
    """Serialize the calls of one MPC object (the runtime's thread executor calls one nominal
    from several workers): a CasADi solver called from two threads at once crashes (its
    ordinary calls share one memory), and the warm start is the object's state. Calls of
    different objects still run in parallel (IPOPT releases the interpreter lock)."""

    @functools.wraps(method)
    def serialized(self: Any, *args: Any, **kwargs: Any) -> Any:
        with self._call_lock:
            return method(self, *args, **kwargs)

    return serialized


class UnicycleMPC:
    """Obstacle-unaware MPC tracking ``y = 0`` for the unicycle of eq. 22 (IPOPT).

    Parameters
    ----------
    horizon : int
        Prediction steps ``N`` (positive).
    T : float
        Sampling period of the model (seconds, positive); the paper's ``0.05``.
    V : float
        Constant speed of the model (positive); the paper's ``1``.
    q_y, q_theta, r : float
        Stage weights of ``y^2``, ``theta^2`` and ``u^2`` (non-negative; ``r > 0``).
    q_y_terminal, q_theta_terminal : float
        Terminal weights of ``y_N^2`` and ``theta_N^2`` (non-negative).
    u_max : float
        Turn-rate bound ``|u| <= u_max`` (positive; ``inf`` for none); default
        :data:`DEFAULT_U_MAX`.
    max_iter : int
        IPOPT iteration limit per solve (positive).
    tol : float
        IPOPT's convergence tolerance (positive).

    Attributes
    ----------
    last_stats : dict or None
        Of the last call: ``success`` (bool), ``return_status`` (IPOPT's),
        ``iter_count`` and ``warm`` (the warm start was used); None before the first call.

    Notes
    -----
    A call after a successful one warm-starts IPOPT (``warm_start_init_point``, a small
    initial barrier parameter) from the previous solution: its inputs shifted by one step
    (the last one repeated), the states rolled out from the new ``x`` under them, and its
    multipliers as they were. If that solve fails, the call solves again cold. A cold start
    (the first call, the first after :meth:`reset` or after a failure) begins at ``u = 0``
    rolled out from ``x``: it is deterministic. When the cold solve fails too (iteration
    limit, restoration failure), the call returns the first input of IPOPT's last iterate
    if that is finite, with ``last_stats["success"] = False``.

    Both IPOPT instances (cold, warm) are built by the constructor, so no call pays for
    building them; their set-up makes the first call of each a little slower (warm up
    twice before timing).

    Examples
    --------
    >>> from delayshield.systems import unicycle
    >>> from delayshield.systems.mpc import UnicycleMPC
    >>> mpc = UnicycleMPC(horizon=10)
    >>> u = mpc(unicycle.X0)
    >>> u.shape, bool(u[0] < 0), mpc.last_stats["success"]
    ((1,), True, True)
    """

    def __init__(
        self,
        horizon: int = 30,
        *,
        T: float = 0.05,
        V: float = 1.0,
        q_y: float = 1.0,
        q_theta: float = 0.1,
        r: float = 0.01,
        q_y_terminal: float = 10.0,
        q_theta_terminal: float = 1.0,
        u_max: float = DEFAULT_U_MAX,
        max_iter: int = 100,
        tol: float = 1e-8,
    ) -> None:
        self.horizon = _positive_int(horizon, "horizon")
        self.T = _positive(T, "T")
        self.V = _positive(V, "V")
        self.q_y = _positive(q_y, "q_y", allow_zero=True)
        self.q_theta = _positive(q_theta, "q_theta", allow_zero=True)
        self.r = _positive(r, "r")
        self.q_y_terminal = _positive(q_y_terminal, "q_y_terminal", allow_zero=True)
        self.q_theta_terminal = _positive(q_theta_terminal, "q_theta_terminal", allow_zero=True)
        self.u_max = _positive(u_max, "u_max", allow_inf=True)
        self.max_iter = _positive_int(max_iter, "max_iter")
        self.tol = _positive(tol, "tol")
        self.last_stats: dict[str, Any] | None = None
        self._plan: FloatArray | None = None
        self._duals: tuple[Any, Any] | None = None
        self._call_lock = threading.RLock()
        self._build()

    # ------------------------------------------------------------------ problem
    def _model(self, s: Any, u: Any) -> Any:
        """One step of eq. 22 (works on CasADi symbols and numpy arrays)."""
        step = self.T * self.V
        if isinstance(s, np.ndarray):
            return np.array([s[0] + step * np.cos(s[2]), s[1] + step * np.sin(s[2]),
                             s[2] + self.T * u])
        return ca.vertcat(s[0] + step * ca.cos(s[2]), s[1] + step * ca.sin(s[2]),
                          s[2] + self.T * u)

    @casadi_guarded
    def _build(self) -> None:
        n = self.horizon
        opti = ca.Opti()
        X = opti.variable(3, n + 1)
        U = opti.variable(1, n)
        p = opti.parameter(3)
        opti.subject_to(X[:, 0] == p)
        cost: Any = 0
        for k in range(n):
            opti.subject_to(X[:, k + 1] == self._model(X[:, k], U[0, k]))
            cost += (self.q_y * X[1, k] ** 2 + self.q_theta * X[2, k] ** 2
                     + self.r * U[0, k] ** 2)
        cost += self.q_y_terminal * X[1, n] ** 2 + self.q_theta_terminal * X[2, n] ** 2
        opti.minimize(cost)
        if math.isfinite(self.u_max):
            opti.subject_to(opti.bounded(-self.u_max, U, self.u_max))
        options: dict[str, Any] = {
            "expand": True, "print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
            "ipopt.max_iter": self.max_iter, "ipopt.tol": self.tol}
        opti.solver("ipopt", options)  # for as_function
        self._opti, self._X, self._U, self._p = opti, X, U, p
        # the calls use the NLP of the same Opti problem through two IPOPT instances, built
        # now (not at the first solve): a cold one, and one that starts from the previous
        # primal-dual solution (IPOPT's warm_start_init_point)
        nlp = {"x": opti.x, "p": opti.p, "f": opti.f, "g": opti.g}
        options["error_on_fail"] = False
        self._cold_solver = ca.nlpsol("unicycle_mpc_cold", "ipopt", nlp, options)
        self._warm_solver = ca.nlpsol("unicycle_mpc_warm", "ipopt", nlp, {
            **options, "ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-5,
            "ipopt.warm_start_bound_push": 1e-6, "ipopt.warm_start_mult_bound_push": 1e-6})
        self._bounds = ca.Function("bounds", [opti.p], [opti.lbg, opti.ubg])
        self._pack = ca.Function("pack", [X, U], [opti.x])
        self._n_states = 3 * (n + 1)  # opti.x = [vec(X); vec(U)]

    def _rollout(self, x: FloatArray, inputs: FloatArray) -> FloatArray:
        states = np.empty((3, inputs.size + 1))
        states[:, 0] = x
        for k, u in enumerate(inputs):
            states[:, k + 1] = self._model(states[:, k], u)
        return states

    def _solve(self, solver: Any, xv: FloatArray, guess: FloatArray,
               duals: tuple[Any, Any] | None) -> tuple[FloatArray, dict[str, Any], Any]:
        """One IPOPT solve: the plan (NaN if IPOPT raised), its stats, the raw result."""
        lbg, ubg = self._bounds(xv)
        args: dict[str, Any] = {"x0": self._pack(self._rollout(xv, guess), guess.reshape(1, -1)),
                                "p": xv, "lbg": lbg, "ubg": ubg}
        if duals is not None:
            args["lam_g0"], args["lam_x0"] = duals
        try:
            result = solver(**args)
            plan = np.array(result["x"], dtype=float).reshape(-1)[self._n_states:]
            stats = solver.stats()
        except RuntimeError as exc:
            result, plan = None, np.full(self.horizon, np.nan)
            stats = {"success": False, "return_status": f"error: {exc}", "iter_count": -1}
        return plan, {"success": bool(stats.get("success", False)),
                      "return_status": str(stats.get("return_status", "unknown")),
                      "iter_count": int(stats.get("iter_count", -1))}, result

    # ------------------------------------------------------------------ calls
    @_one_call_at_a_time
    def __call__(self, x: Any) -> FloatArray:
        """The first input ``u_0`` of the optimal plan from state ``x``.

        Parameters
        ----------
        x : (3,) array_like
            The state ``(x, y, theta)`` (finite).

        Returns
        -------
        (1,) ndarray
            The turn rate, within ``[-u_max, u_max]``.

        Raises
        ------
        InvalidInputError
            ``x`` not a finite vector of length 3.
        NonFiniteError
            IPOPT failed and its last iterate is not finite (the warm start is dropped);
            :func:`~delayshield.simulate.simulate` ends such a run as ``"diverged"``.
        """
        xv = as_vector(x, 3, "x")
        used_warm = False
        if self._plan is not None and self._duals is not None:
            guess = np.concatenate([self._plan[1:], self._plan[-1:]])
            plan, stats, result = self._solve(self._warm_solver, xv, guess, self._duals)
            used_warm = stats["success"]
        if not used_warm:  # a cold start, or the warm start failed
            plan, stats, result = self._solve(self._cold_solver, xv, np.zeros(self.horizon),
                                              None)
        stats["warm"] = used_warm
        self.last_stats = stats
        if not np.isfinite(plan).all():
            self._plan = self._duals = None
            raise NonFiniteError(
                f"UnicycleMPC: IPOPT failed ({stats['return_status']}) at x = "
                f"{xv.tolist()} and its last iterate is not finite")
        self._plan = plan
        self._duals = ((result["lam_g"], result["lam_x"])
                       if stats["success"] and result is not None else None)
        return plan[:1].copy()

    @_one_call_at_a_time
    def plan(self, x: Any) -> FloatArray:
        """The whole optimal plan ``u_0, ..., u_{N-1}`` from ``x``, shape ``(N, 1)``.

        Given to :class:`~delayshield.runtime.Runtime` as the nominal (``mpc.plan``), it
        proposes inputs for the ``N`` slots from the one the computation is for: the slots
        no fresher computation reaches filter the plan's later entries.
        """
        self(x)
        assert self._plan is not None
        return self._plan.reshape(-1, 1).copy()

    @_one_call_at_a_time
    def reset(self) -> None:
        """Forget the previous plan: the next call starts cold (deterministically)."""
        self._plan = self._duals = None

    @casadi_guarded
    def as_function(self, name: str = "unicycle_mpc") -> ca.Function:
        """The cold-start solve as a ``casadi.Function`` ``x -> u`` (``opti.to_function``).

        It starts IPOPT from ``u = 0`` rolled out from ``x`` at every call (no warm start),
        so it returns what the first call of a fresh :class:`UnicycleMPC` returns. It
        contains IPOPT: it cannot be code-generated, and on failure it returns the last
        iterate without raising.

        Parameters
        ----------
        name : str
            Name of the function.

        Returns
        -------
        casadi.Function
            ``(x[3]) -> (u[1])``.
        """
        plan = self._opti.to_function(f"{name}_plan", [self._p, self._X, self._U],
                                      [self._U[0, 0]], ["x", "X0", "U0"], ["u"])
        x = ca.MX.sym("x", 3)
        states = [x]
        for _ in range(self.horizon):
            states.append(self._model(states[-1], 0.0))
        u = plan(x, ca.horzcat(*states), ca.DM.zeros(1, self.horizon))
        return ca.Function(name, [x], [u], ["x"], ["u"])

    # ------------------------------------------------------------------ pickling
    def parameters(self) -> dict[str, Any]:
        """The constructor's arguments (``UnicycleMPC(**mpc.parameters())`` rebuilds it)."""
        return {name: getattr(self, name) for name in _PARAMETERS}

    def __getstate__(self) -> dict[str, Any]:
        return self.parameters()

    @casadi_guarded
    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(**state)  # type: ignore[misc]

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.parameters().items())
        return f"UnicycleMPC({args})"


def make_mpc(horizon: int = 30, **kw: Any) -> UnicycleMPC:
    """``UnicycleMPC(horizon, **kw)``: the unicycle MPC nominal (see :class:`UnicycleMPC`)."""
    return UnicycleMPC(horizon, **kw)


def _positive(value: Any, name: str, *, allow_zero: bool = False,
              allow_inf: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InvalidInputError(f"{name} must be a real number, got {value!r}")
    v = float(value)
    ok = (v >= 0 if allow_zero else v > 0) and (math.isfinite(v) or (allow_inf and v > 0))
    if not ok:
        what = "non-negative" if allow_zero else "positive"
        raise InvalidInputError(f"{name} must be {what} and finite, got {value!r}")
    return v


def _positive_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise InvalidInputError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


# --------------------------------------------------------------------------- TrackingMPC
_TRACKING_PARAMETERS = ("x_ref", "Q", "R", "horizon", "u_bounds", "terminal_weight",
                        "max_iter", "tol")


def _weight_matrix(value: Any, n: int, name: str, *, positive: bool = False) -> FloatArray:
    """A symmetric weight matrix from a scalar, a diagonal ``(n,)`` or an ``(n, n)`` matrix."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be numbers: {exc}") from exc
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.ndim == 1:
        if arr.shape != (n,):
            raise InvalidInputError(f"{name} as a diagonal must have length {n}, got "
                                    f"{arr.shape[0]}")
        arr = np.diag(arr)
    if arr.shape != (n, n) or not np.isfinite(arr).all():
        raise InvalidInputError(f"{name} must be a finite ({n}, {n}) matrix, a diagonal of "
                                f"length {n} or a scalar, got shape {arr.shape}")
    if not np.allclose(arr, arr.T):
        raise InvalidInputError(f"{name} must be symmetric")
    eig = np.linalg.eigvalsh(arr)
    if eig.min() < -1e-12 or (positive and eig.min() <= 0.0):
        what = "positive definite" if positive else "positive semidefinite"
        raise InvalidInputError(f"{name} must be {what}, smallest eigenvalue {eig.min():g}")
    return arr


class TrackingMPC:
    """Obstacle-unaware MPC driving any :class:`~delayshield.system.DiscreteSystem` to a
    reference state (CasADi ``Opti`` + IPOPT).

    At each call it solves, over ``N = horizon`` steps of the model ``f``, ::

        min   sum_{k<N} (s_k - x_ref)' Q (s_k - x_ref) + u_k' R u_k
              + terminal_weight (s_N - x_ref)' Q (s_N - x_ref)
        s.t.  s_0 = x,  s_{k+1} = f(s_k, u_k),  lower <= u_k <= upper

    and returns ``u_0``. Like :class:`UnicycleMPC` it knows nothing of the barriers (safety
    is the shield's job), warm-starts from the previous plan shifted by one step, and is
    picklable: it pickles the model's ``casadi.Function`` and its parameters and rebuilds
    the ``Opti`` problem, so it can run in a process pool.

    Parameters
    ----------
    system : DiscreteSystem or casadi.Function
        The model; a ``casadi.Function`` ``(x[n_x], u[n_u]) -> x_next[n_x]`` is taken as
        is (that is what is pickled).
    x_ref : (n_x,) array_like
        The reference state (finite).
    Q : float, (n_x,) or (n_x, n_x) array_like
        State weight (positive semidefinite; a vector is a diagonal). A zero weight leaves
        a component free (e.g. the heading on the way to a goal).
    R : float, (n_u,) or (n_u, n_u) array_like
        Input weight (positive definite).
    horizon : int
        Prediction steps ``N`` (positive).
    u_bounds : (lower, upper), optional
        Input bounds, scalars or ``(n_u,)`` arrays (``±inf`` for none). Default: the
        system's input bounds (none for a ``casadi.Function``).
    terminal_weight : float
        Factor of ``Q`` on the last predicted state (non-negative).
    max_iter : int
        IPOPT iteration limit per solve (positive).
    tol : float
        IPOPT's convergence tolerance (positive).

    Attributes
    ----------
    n_x, n_u : int
    last_stats : dict or None
        Of the last call: ``success``, ``return_status`` and ``iter_count``.

    Notes
    -----
    When IPOPT fails, the call returns the first input of its last iterate if that is
    finite (``last_stats["success"] = False``), else raises
    :class:`~delayshield.errors.NonFiniteError`.

    Examples
    --------
    >>> import pickle
    >>> from delayshield.systems import double_integrator as di
    >>> from delayshield.systems.mpc import TrackingMPC
    >>> mpc = TrackingMPC(di.make_system(), [4.0, 0.0, 0.0, 0.0], Q=[1, 1, 0.1, 0.1],
    ...                   R=0.1, horizon=10)
    >>> u = mpc(di.X0)
    >>> u.shape, bool(u[0] > 0), mpc.last_stats["success"]
    ((2,), True, True)
    >>> bool(np.allclose(pickle.loads(pickle.dumps(mpc))(di.X0), TrackingMPC(
    ...     di.make_system(), [4, 0, 0, 0], [1, 1, 0.1, 0.1], 0.1, 10)(di.X0)))
    True
    """

    @casadi_guarded
    def __init__(
        self,
        system: Any,
        x_ref: Any,
        Q: Any,
        R: Any,
        horizon: int = 30,
        u_bounds: tuple[Any, Any] | None = None,
        *,
        terminal_weight: float = 10.0,
        max_iter: int = 100,
        tol: float = 1e-8,
    ) -> None:
        if isinstance(system, DiscreteSystem):
            f = system.function
            if u_bounds is None:
                u_bounds = (system.lower_bounds, system.upper_bounds)
        elif isinstance(system, ca.Function):
            f = system
        else:
            raise InvalidInputError(f"system must be a DiscreteSystem or a casadi.Function, "
                                    f"got {type(system).__name__}")
        if f.n_in() != 2 or f.n_out() < 1 or f.numel_out(0) != f.numel_in(0):
            raise InvalidInputError("the model must be a function (x, u) -> x_next")
        self.f: ca.Function = f
        self.n_x, self.n_u = int(f.numel_in(0)), int(f.numel_in(1))
        self.x_ref = as_vector(x_ref, self.n_x, "x_ref")
        self.Q = _weight_matrix(Q, self.n_x, "Q")
        self.R = _weight_matrix(R, self.n_u, "R", positive=True)
        self.horizon = _positive_int(horizon, "horizon")
        lower, upper = (-np.inf, np.inf) if u_bounds is None else u_bounds
        lo = np.broadcast_to(np.asarray(lower, dtype=np.float64), (self.n_u,)).copy()
        hi = np.broadcast_to(np.asarray(upper, dtype=np.float64), (self.n_u,)).copy()
        if np.isnan(lo).any() or np.isnan(hi).any() or (lo > hi).any():
            raise InvalidInputError(f"u_bounds must have lower <= upper, got {lo}, {hi}")
        self.u_bounds = (lo, hi)
        self.terminal_weight = _positive(terminal_weight, "terminal_weight", allow_zero=True)
        self.max_iter = _positive_int(max_iter, "max_iter")
        self.tol = _positive(tol, "tol")
        self.last_stats: dict[str, Any] | None = None
        self._plan: FloatArray | None = None
        self._call_lock = threading.RLock()
        self._solved = False  # the first opti.solve() constructs IPOPT: under CASADI_LOCK
        self._build()

    @casadi_guarded
    def _build(self) -> None:
        n, n_x, n_u = self.horizon, self.n_x, self.n_u
        opti = ca.Opti()
        X = opti.variable(n_x, n + 1)
        U = opti.variable(n_u, n)
        p = opti.parameter(n_x)
        opti.subject_to(X[:, 0] == p)
        Q, R, ref = ca.DM(self.Q), ca.DM(self.R), ca.DM(self.x_ref)
        cost: Any = 0
        for k in range(n):
            opti.subject_to(X[:, k + 1] == self.f(X[:, k], U[:, k]))
            e = X[:, k] - ref
            cost += ca.bilin(Q, e, e) + ca.bilin(R, U[:, k], U[:, k])
        e = X[:, n] - ref
        cost += self.terminal_weight * ca.bilin(Q, e, e)
        opti.minimize(cost)
        lo, hi = self.u_bounds
        for i in range(n_u):
            if np.isfinite(lo[i]):
                opti.subject_to(U[i, :] >= lo[i])
            if np.isfinite(hi[i]):
                opti.subject_to(U[i, :] <= hi[i])
        opti.solver("ipopt", {
            "print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
            "ipopt.max_iter": self.max_iter, "ipopt.tol": self.tol})
        self._opti, self._X, self._U, self._p = opti, X, U, p

    def _rollout(self, x: FloatArray, inputs: FloatArray) -> FloatArray:
        states = np.empty((self.n_x, inputs.shape[1] + 1))
        states[:, 0] = x
        for k in range(inputs.shape[1]):
            states[:, k + 1] = np.asarray(self.f(states[:, k], inputs[:, k])).reshape(-1)
        return states

    @_one_call_at_a_time
    def __call__(self, x: Any) -> FloatArray:
        """The first input ``u_0`` of the optimal plan from state ``x``.

        Parameters
        ----------
        x : (n_x,) array_like
            The state (finite).

        Returns
        -------
        (n_u,) ndarray
            Within ``u_bounds``.

        Raises
        ------
        InvalidInputError
            ``x`` not a finite vector of length ``n_x``.
        NonFiniteError
            IPOPT failed and its last iterate is not finite.
        """
        xv = as_vector(x, self.n_x, "x")
        n = self.horizon
        lo, hi = self.u_bounds
        if self._plan is None:
            guess = np.tile(np.clip(0.0, lo, hi)[:, None], (1, n))
        else:
            guess = np.concatenate([self._plan[:, 1:], self._plan[:, -1:]], axis=1)
        opti = self._opti
        opti.set_value(self._p, xv)
        opti.set_initial(self._U, guess)
        states = self._rollout(xv, guess)
        if np.isfinite(states).all():
            opti.set_initial(self._X, states)
        try:
            with contextlib.nullcontext() if self._solved else CASADI_LOCK:
                self._solved = True
                sol = opti.solve()
            plan = np.asarray(sol.value(self._U), dtype=float).reshape(self.n_u, n)
        except RuntimeError:
            plan = np.asarray(opti.debug.value(self._U), dtype=float).reshape(self.n_u, n)
        stats = opti.stats()
        self.last_stats = {"success": bool(stats.get("success", False)),
                           "return_status": str(stats.get("return_status", "unknown")),
                           "iter_count": int(stats.get("iter_count", -1))}
        if not np.isfinite(plan).all():
            self._plan = None
            raise NonFiniteError(
                f"TrackingMPC: IPOPT failed ({self.last_stats['return_status']}) at x = "
                f"{xv.tolist()} and its last iterate is not finite")
        self._plan = plan
        return np.clip(plan[:, 0], lo, hi)

    @_one_call_at_a_time
    def plan(self, x: Any) -> FloatArray:
        """The whole optimal plan from ``x``, shape ``(N, n_u)``, within ``u_bounds`` (see
        :meth:`UnicycleMPC.plan`)."""
        self(x)
        assert self._plan is not None
        lo, hi = self.u_bounds
        return np.clip(self._plan.T, lo, hi)

    @_one_call_at_a_time
    def reset(self) -> None:
        """Forget the previous plan: the next call starts cold (deterministically)."""
        self._plan = None

    def parameters(self) -> dict[str, Any]:
        """The constructor's arguments but the model (``TrackingMPC(mpc.f, **mpc.parameters())``
        rebuilds it)."""
        return {name: getattr(self, name) for name in _TRACKING_PARAMETERS}

    def __getstate__(self) -> dict[str, Any]:
        return {"f": self.f, **self.parameters()}

    @casadi_guarded
    def __setstate__(self, state: dict[str, Any]) -> None:
        params = dict(state)
        self.__init__(params.pop("f"), **params)  # type: ignore[misc]

    def __repr__(self) -> str:
        return (f"TrackingMPC(n_x={self.n_x}, n_u={self.n_u}, x_ref={self.x_ref.tolist()}, "
                f"horizon={self.horizon})")
