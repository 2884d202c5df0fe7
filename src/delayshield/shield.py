"""The shield (Step 5, eqs. 20-21): keep ``u_H`` if permissive, else the nearest permissive one."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ._fast import FastFunction
from ._tracing import as_vector
from .barrier import HighOrderCBF
from .delay import CERTIFICATION_TOL
from .errors import InvalidInputError, ShieldInfeasible
from .native import (
    STATUS_BAD_NOMINAL,
    STATUS_BAD_STATE,
    STATUS_INFEASIBLE,
    STATUS_MODIFIED,
    FilterCall,
    FilterSpec,
)
from .solvers.base import Projection, ProjectionSolver
from .solvers.finite import FiniteInputSolver, as_action_table
from .solvers.nlp import MultiStartSolver, NLPSolver
from .solvers.scalar import ScalarExactSolver

__all__ = ["MAX_TOL", "SOLVER_NAMES", "CompiledFilter", "Shield", "ShieldResult"]

InfeasiblePolicy = Literal["raise", "best_effort"]
_POLICIES = ("raise", "best_effort")
MAX_TOL = 1e-6
"""Largest certification tolerance :class:`Shield` accepts."""
SOLVER_NAMES = (
    "auto", "scalar", "sqpmethod", "ipopt", "multistart", "multistart-ipopt", "finite")
"""Back-end names accepted by :class:`Shield` (``solver=``)."""


class ShieldResult:
    """The shield's answer at one state (read-only; ``__slots__``, cheap to create).

    Attributes
    ----------
    u : (n_u,) ndarray
        The input to apply.
    u_nominal : (n_u,) ndarray
        The candidate ``u_H`` that was filtered.
    modified : bool
        True when ``u`` differs from ``u_H`` (the paper's ``SH = -1``).
    certified : bool
        True when ``psi_r^i(x, u) >= margin - tol`` was re-checked for every barrier on the
        returned ``u`` and ``u`` lies inside the input bounds. Only a ``best_effort``
        answer can be False.
    feasible : bool
        False when no permissive input was found (then ``certified`` is False as well).
    psi : float
        ``min_i psi_r^i(x, u)`` of the returned input (``psi_r(x, u)`` for one barrier).
    psi_values : (m,) ndarray
        ``psi_r^i(x, u)`` for each of the ``m`` barriers.
    action_index : int or None
        For a shield over a finite action set: the index of ``u`` in ``Shield.actions``;
        None otherwise.
    """

    __slots__ = ("_action_index", "_certified", "_feasible", "_modified", "_psi",
                 "_psi_values", "_u", "_u_nominal")

    def __init__(self, *, u: NDArray[np.float64], u_nominal: NDArray[np.float64],
                 modified: bool, certified: bool, feasible: bool, psi: float,
                 psi_values: NDArray[np.float64], action_index: int | None = None) -> None:
        self._u = u
        self._u_nominal = u_nominal
        self._modified = modified
        self._certified = certified
        self._feasible = feasible
        self._psi = psi
        self._psi_values = psi_values
        self._action_index = action_index

    u = property(lambda self: self._u, doc="The input to apply.")
    u_nominal = property(lambda self: self._u_nominal, doc="The candidate u_H.")
    modified = property(lambda self: self._modified, doc="u differs from u_H.")
    certified = property(lambda self: self._certified, doc="psi_r >= margin - tol verified.")
    feasible = property(lambda self: self._feasible, doc="A permissive input was found.")
    psi = property(lambda self: self._psi, doc="min_i psi_r^i(x, u).")
    psi_values = property(lambda self: self._psi_values, doc="psi_r^i(x, u) per barrier.")
    action_index = property(lambda self: self._action_index, doc="Index in a finite set.")

    def __repr__(self) -> str:
        return (f"ShieldResult(u={self._u.tolist()}, u_nominal={self._u_nominal.tolist()}, "
                f"modified={self._modified}, certified={self._certified}, "
                f"feasible={self._feasible}, psi={self._psi!r}, "
                f"psi_values={self._psi_values.tolist()}, action_index={self._action_index})")


class Shield:
    """Runtime safety filter for :class:`~delayshield.barrier.HighOrderCBF` barriers (eqs. 20-21).

    ``filter(x, u_H)`` returns ``u_H`` when ``psi_r^i(x, u_H) >= margin`` for every barrier
    ``i`` and ``u_H`` is inside the input bounds; otherwise the permissive input nearest to
    ``u_H``: ``min ||u - u_H||`` s.t. ``psi_r^i(x, u) >= margin`` for all ``i`` and
    ``lb <= u <= ub`` (eq. 21). Every answer is re-evaluated before it is returned.

    Parameters
    ----------
    barriers : HighOrderCBF or sequence of HighOrderCBF
        Barriers of the plant, all on the same system; each has its own ``h``, relative
        degree and alphas (e.g. several obstacles plus a workspace boundary).
    solver : str or ProjectionSolver
        Back-end for eq. 21, one of :data:`SOLVER_NAMES`:

        * ``"scalar"``: exact global search for one input (bracket every sign change of
          ``min_i psi_r^i`` on a grid, refine roots to machine precision);
        * ``"sqpmethod"`` / ``"ipopt"``: one local CasADi NLP solve, warm-started;
        * ``"multistart"`` / ``"multistart-ipopt"``: the local solve from several starts
          (``u_H``, the last answer, box corners, the box centre, samples), nearest kept;
        * ``"finite"``: exact search over the candidate inputs ``actions`` (all evaluated
          in one vectorised call);
        * ``"auto"`` (default): ``"finite"`` when ``actions`` is given, else ``"scalar"``
          for ``n_u == 1`` and ``"multistart"`` for several inputs.

        Any object with ``solve(x, u_H) -> Projection`` is accepted too.
    on_infeasible : {"raise", "best_effort"}
        ``"raise"`` raises :class:`~delayshield.errors.ShieldInfeasible` carrying the
        state, the best input found and its ``psi`` values; ``"best_effort"`` returns the
        input maximising ``min_i psi_r^i`` that the solver found, flagged
        ``certified=False, feasible=False``.
    margin : float
        Robust margin ``delta >= 0``: inputs must satisfy ``psi_r^i >= delta``. A positive
        margin absorbs model error: with ``|psi_r(x_true, u) - psi_r(x_model, u)| <= delta``
        the true ``psi_r`` stays non-negative.
    tol : float
        Certification tolerance, ``0 <= tol <= MAX_TOL`` (``1e-6``): a refined root is
        certified when ``psi_r^i >= margin - tol``; the pass-through test and finite action
        sets use ``psi_r^i >= margin`` exactly. The bound keeps the certificate meaningful:
        roots are already nudged to ``psi_r >= margin`` exactly where the function allows,
        so ``tol`` only absorbs round-off (about ``1e-15`` relative), and a larger value
        would certify inputs that leave the permissive set (see the docs, "Certification").
    search_radius : float
        Unbounded inputs are searched over ``u_H ± search_radius``; no permissive input in
        that range counts as infeasible.
    grid_points : int
        Grid size of the scalar solver.
    solver_options : dict, optional
        Options for the NLP plugin (merged over quiet defaults).
    actions : (N, n_u) array_like, optional
        A finite action set: the plant accepts only these inputs (e.g. a Gymnasium
        ``Discrete`` space mapped to input vectors). The shield then keeps ``u_H`` if it is
        one of the candidates and permissive, else returns the permissive candidate
        nearest to ``u_H`` (ties: smallest index); :meth:`filter_action` works with
        indices. Candidates must lie inside the input bounds.

    Examples
    --------
    >>> from delayshield import Shield
    >>> from delayshield.systems import unicycle
    >>> system = unicycle.make_system()
    >>> shield = Shield(unicycle.make_barrier(system))
    >>> result = shield.filter([-1.2, 0.0, 0.0], [0.0])
    >>> result.modified, result.certified
    (True, True)

    A finite action set (five turn rates):

    >>> discrete = Shield(unicycle.make_barrier(system), actions=[-40, -20, 0, 20, 40])
    >>> r = discrete.filter_action([-1.2, 0.0, 0.0], 2)
    >>> r.action_index, r.u.tolist(), r.certified
    (1, [-20.0], True)
    """

    def __init__(
        self,
        barriers: HighOrderCBF | Sequence[HighOrderCBF],
        *,
        solver: str | ProjectionSolver = "auto",
        on_infeasible: InfeasiblePolicy = "raise",
        margin: float = 0.0,
        tol: float = CERTIFICATION_TOL,
        search_radius: float = 100.0,
        grid_points: int = 1001,
        solver_options: dict[str, Any] | None = None,
        actions: Any = None,
    ) -> None:
        items = [barriers] if isinstance(barriers, HighOrderCBF) else list(barriers)
        if not items or not all(isinstance(b, HighOrderCBF) for b in items):
            raise InvalidInputError(
                "barriers must be a HighOrderCBF or a non-empty sequence of them, got "
                f"{barriers!r}"
            )
        system = items[0].system
        if any(b.system is not system for b in items[1:]):
            raise InvalidInputError("all barriers of a shield must be built on the same system")
        if on_infeasible not in _POLICIES:
            raise InvalidInputError(
                f"on_infeasible must be one of {_POLICIES}, got {on_infeasible!r}"
            )
        if isinstance(margin, bool) or not (
            isinstance(margin, (int, float)) and math.isfinite(margin) and margin >= 0
        ):
            raise InvalidInputError(f"margin must be a finite number >= 0, got {margin!r}")
        if isinstance(tol, bool) or not (
            isinstance(tol, (int, float)) and math.isfinite(tol) and 0 <= tol <= MAX_TOL
        ):
            raise InvalidInputError(
                f"tol must be a number in [0, {MAX_TOL}] (a certification tolerance, not a "
                f"search setting; use margin for robustness), got {tol!r}")
        if isinstance(search_radius, bool) or not (
            isinstance(search_radius, (int, float)) and math.isfinite(search_radius)
            and search_radius > 0
        ):
            raise InvalidInputError(
                f"search_radius must be a finite number > 0, got {search_radius!r}"
            )
        if isinstance(grid_points, bool) or not isinstance(grid_points, (int, np.integer)) or (
            grid_points < 4
        ):
            raise InvalidInputError(f"grid_points must be an integer >= 4, got {grid_points!r}")
        self.barriers: tuple[HighOrderCBF, ...] = tuple(items)
        self.actions: NDArray[np.float64] | None = None
        """The finite action set as an ``(N, n_u)`` array, or None for continuous inputs."""
        if actions is not None:
            self.actions = as_action_table(actions, system.n_u, system.lower_bounds,
                                           system.upper_bounds)
            if solver not in ("auto", "finite"):
                raise InvalidInputError(
                    f"a shield with a finite action set uses solver 'finite', got {solver!r}")
        elif solver == "finite":
            raise InvalidInputError("solver 'finite' needs the candidate inputs: actions=...")
        self.settings: dict[str, Any] = {
            "solver": solver if isinstance(solver, str) else "auto",
            "on_infeasible": on_infeasible, "margin": float(margin), "tol": float(tol),
            "search_radius": float(search_radius), "grid_points": int(grid_points),
            "solver_options": solver_options, "actions": self.actions,
        }
        """The constructor settings (a custom solver object is recorded as ``"auto"``), so
        that a shield with the same configuration can be built on other barriers."""
        self.barrier = items[0]
        self.system = system
        self.on_infeasible: InfeasiblePolicy = on_infeasible
        self.margin = float(margin)
        self.tol = float(tol)
        # Certification threshold of refined roots. Candidates of a finite action set are
        # exact values: _filter_finite requires psi_r >= margin itself, with no tolerance.
        self._accept = self.margin - self.tol
        x, u = system.x_sym, system.u_sym
        values = ca.vertcat(*[b.psi_r_function(x, u) for b in items])
        self.constraints = ca.Function("psi_r_all", [x, u], [values], ["x", "u"], ["psi"])
        # min_i psi_r^i, with NaN in any barrier meaning "not permissive" (-inf): CasADi's
        # min, like C's fmin, would silently skip a NaN entry. (``v >= -inf`` is false only
        # for NaN; CasADi would simplify the usual ``v != v`` away.)
        all_numbers = values[0] >= -ca.inf
        for i in range(1, values.numel()):
            all_numbers = ca.logic_and(all_numbers, values[i] >= -ca.inf)
        self.min_constraint = ca.Function(
            "psi_r_min", [x, u], [ca.if_else(all_numbers, ca.mmin(values), -ca.inf)],
            ["x", "u"], ["psi"])
        self._fast_constraints = FastFunction(self.constraints)
        self._lower, self._upper = system.lower_bounds, system.upper_bounds
        self._bounded = system.has_input_bounds
        self.solver = self._make_solver(solver, search_radius, grid_points, solver_options)
        self._compiled: CompiledFilter | None = None

    def _make_solver(
        self,
        solver: str | ProjectionSolver,
        search_radius: float,
        grid_points: int,
        options: dict[str, Any] | None,
    ) -> ProjectionSolver:
        if not isinstance(solver, str):
            if not callable(getattr(solver, "solve", None)):
                raise InvalidInputError("solver must be a name or an object with a solve() method")
            configure = getattr(solver, "configure", None)
            if callable(configure):
                configure(margin=self.margin)
            return solver
        if solver not in SOLVER_NAMES:
            raise InvalidInputError(f"solver must be one of {SOLVER_NAMES}, got {solver!r}")
        n_u = self.system.n_u
        lb, ub = self.system.lower_bounds, self.system.upper_bounds
        if self.actions is not None:
            return FiniteInputSolver(self.min_constraint, self.actions, margin=self.margin)
        if solver == "auto":
            solver = "scalar" if n_u == 1 else "multistart"
        if solver == "scalar":
            if n_u != 1:
                raise InvalidInputError(
                    f"solver 'scalar' needs n_u == 1, the system has n_u = {n_u}; use "
                    "'multistart', 'sqpmethod' or 'ipopt'"
                )
            return ScalarExactSolver(self.min_constraint, float(lb[0]), float(ub[0]),
                                     margin=self.margin, search_radius=search_radius,
                                     grid_points=int(grid_points))
        plugin = "ipopt" if solver.endswith("ipopt") else "sqpmethod"
        multistart = solver.startswith("multistart")
        # Multi-start seeds the previous answer as a start of its own; multipliers carried
        # over from another state would mislead the other starts.
        try:
            local = NLPSolver(self.constraints, lb, ub, margin=self.margin, plugin=plugin,
                              options=options, warm_start=not multistart)
        except RuntimeError as exc:  # CasADi refuses unknown or ill-typed options
            raise InvalidInputError(f"solver_options refused by CasADi's {plugin}: {exc}") from None
        if multistart:
            return MultiStartSolver(local, search_radius=search_radius)
        return local

    def reset(self) -> None:
        """Forget the back-end's memory of earlier solves (warm starts, multi-start seed).

        :meth:`~delayshield.controller.SafeController.reset` calls it, so that a run's
        answers do not depend on the runs before it.
        """
        fn = getattr(self.solver, "reset", None)
        if callable(fn):
            fn()

    def solver_state(self) -> Any:
        """The back-end's memory (for running several closed loops in lockstep)."""
        fn = getattr(self.solver, "get_state", None)
        return fn() if callable(fn) else None

    def set_solver_state(self, state: Any) -> None:
        """Restore a memory returned by :meth:`solver_state`."""
        fn = getattr(self.solver, "set_state", None)
        if callable(fn):
            fn(state)

    # ------------------------------------------------------------------ compiled filter
    def filter_spec(self) -> FilterSpec:
        """The plain specification of this shield for the native code generator.

        Raises
        ------
        InvalidInputError
            For a finite action set (it has no compiled filter).
        """
        if self.actions is not None:
            raise InvalidInputError("a shield over a finite action set has no compiled filter")
        search = getattr(self.solver, "native_search", None)
        functions = getattr(self.solver, "native_functions", None)
        return FilterSpec(
            n_s=self.system.n_x, n_u=self.system.n_u, m=len(self.barriers),
            psi=self.constraints, psi_min=self.min_constraint,
            lower=tuple(float(v) for v in self._lower),
            upper=tuple(float(v) for v in self._upper),
            margin=self.margin, tol=self.tol,
            scalar=search() if callable(search) else None,
            extra=tuple(functions()) if callable(functions) else ())

    def compile(self, compiler: str | None = None) -> CompiledFilter:
        """This shield as one native call: :class:`CompiledFilter` (built once, then reused).

        The C code is generated from :meth:`filter_spec`, compiled with the system C
        compiler into the verified build cache (:mod:`delayshield.native.cache`) and loaded
        after its provenance and signature are checked.

        Raises
        ------
        CompilerNotFoundError
            If no C compiler is available.
        NativeLibraryError
            If the build cache is unusable or the library fails its checks.
        InvalidInputError
            For a finite action set.
        """
        if self._compiled is None:
            self._compiled = self.compiled_from(FilterCall(self.filter_spec(), compiler))
        return self._compiled

    def compiled_from(self, call: FilterCall) -> CompiledFilter:
        """A :class:`CompiledFilter` on a library already built from :meth:`filter_spec`
        (for instance a controller's step library, which contains the same ``ds_filter``)."""
        if (call.n_s, call.n_u, call.m) != (self.system.n_x, self.system.n_u,
                                            len(self.barriers)):
            raise InvalidInputError("the compiled library was not built for this shield")
        attach = getattr(self.solver, "attach_native", None)
        if callable(attach):
            attach(call)
        return CompiledFilter(self, call)

    def warm_up(self) -> None:
        """Build everything the first shield-active step would otherwise build (no-op if done)."""
        warm = getattr(self.solver, "warm_up", None)
        if callable(warm):
            warm()

    # ------------------------------------------------------------------ evaluation
    def psi_values(self, x: Any, u: Any, p: Any = None) -> NDArray[np.float64]:
        """``[psi_r^1(x, u), ..., psi_r^m(x, u)]`` (validated inputs; ``p``: the signal)."""
        xv = self.system.state_of(x, p)
        uv = as_vector(u, self.system.n_u, "u")
        return self._fast_constraints(xv, uv)[0].copy()

    def psi(self, x: Any, u: Any, p: Any = None) -> float:
        """``min_i psi_r^i(x, u)`` (``psi_r(x, u)`` for a single barrier)."""
        return float(np.min(self.psi_values(x, u, p)))

    def within_bounds(self, u: NDArray[np.float64]) -> bool:
        """``lower <= u <= upper`` (a validated ``(n_u,)`` array)."""
        return self._within_bounds(u)

    def _within_bounds(self, u: NDArray[np.float64]) -> bool:
        if not self._bounded:
            return True
        return bool((u >= self._lower).all() and (u <= self._upper).all())

    def _best_effort(self, xv: NDArray[np.float64], uh: NDArray[np.float64],
                     projection: Projection) -> NDArray[np.float64]:
        maximize = getattr(self.solver, "maximize_margin", None)
        if maximize is None:
            return np.asarray(projection.u, dtype=float).reshape(self.system.n_u)
        start = np.asarray(projection.u, dtype=float).reshape(-1)
        best = maximize(xv, start if np.all(np.isfinite(start)) else uh)
        candidates = [start, np.asarray(best.u, dtype=float).reshape(-1)]
        scores = [float(np.min(self._fast_constraints(xv, c)[0])) if np.all(np.isfinite(c))
                  else -math.inf for c in candidates]
        scores = [-math.inf if math.isnan(v) else v for v in scores]
        return candidates[int(np.argmax(scores))]

    def filter(self, x: Any, u_nominal: Any, p: Any = None) -> ShieldResult:
        """Filter a candidate input ``u_H`` at state ``x`` (eq. 20).

        Parameters
        ----------
        x : (n_x,) array_like
            The state the permissive set is evaluated at (the predicted state
            ``xhat(t + tau)`` in the delay-compensated controller).
        u_nominal : (n_u,) array_like or float
            The candidate ``u_H``.
        p : (n_p,) array_like, optional
            The exogenous signal at that state, for a system built by
            :meth:`~delayshield.system.DiscreteSystem.with_signal`; ``x`` is then the
            plant state (without ``p``, ``x`` is the full state ``[x, p]``).

        Returns
        -------
        ShieldResult

        Raises
        ------
        ShieldInfeasible
            With ``on_infeasible="raise"``, when no permissive input was found.
        InvalidInputError
            On wrong shapes or non-finite values.
        """
        xv = self.system.state_of(x, p)
        uh = as_vector(u_nominal, self.system.n_u, "u_nominal")
        return self.filter_validated(xv, uh)

    def filter_validated(
        self, xv: NDArray[np.float64], uh: NDArray[np.float64]
    ) -> ShieldResult:
        """:meth:`filter` for arguments already validated as finite float vectors (no copies)."""
        if self.actions is not None:
            return self._filter_finite(xv, uh)
        values = self._fast_constraints(xv, uh)[0]
        if values.min() >= self.margin and self._within_bounds(uh):
            return ShieldResult(u=uh, u_nominal=uh.copy(), modified=False, certified=True,
                                feasible=True, psi=float(values.min()), psi_values=values.copy())
        return self._project(xv, uh)

    def _filter_finite(self, xv: NDArray[np.float64], uh: NDArray[np.float64]) -> ShieldResult:
        """Eq. 21 over the finite action set: one vectorised evaluation of all candidates."""
        assert self.actions is not None and isinstance(self.solver, FiniteInputSolver)
        k, scores = self.solver.select(xv, uh)
        u = self.actions[k].copy()
        values = self._fast_constraints(xv, u)[0].copy()  # re-certify the chosen candidate
        psi = float(values.min())
        modified = not np.array_equal(u, uh)
        if scores[k] >= self.margin and psi >= self.margin:
            return ShieldResult(u=u, u_nominal=uh, modified=modified, certified=True,
                                feasible=True, psi=psi, psi_values=values, action_index=k)
        if self.on_infeasible == "raise":
            raise ShieldInfeasible(
                f"no permissive action (psi_r >= {self.margin} for all {len(self.barriers)} "
                f"barrier(s)) among the {self.actions.shape[0]} candidates at state "
                f"{xv.tolist()}; the best, {u.tolist()}, has psi_r = {values.tolist()}",
                state=xv, best_input=u, psi=psi, psi_values=values,
            )
        return ShieldResult(u=u, u_nominal=uh, modified=modified, certified=False,
                            feasible=False, psi=psi, psi_values=values, action_index=k)

    def filter_action(self, x: Any, action: int, p: Any = None) -> ShieldResult:
        """Filter the candidate with index ``action`` of a finite action set.

        Returns the :class:`ShieldResult` of :meth:`filter` for ``u_H = actions[action]``;
        its ``action_index`` is the index to send to the plant.

        Raises
        ------
        InvalidInputError
            If the shield has no finite action set or ``action`` is not a valid index.
        ShieldInfeasible
            With ``on_infeasible="raise"``, when no candidate is permissive.
        """
        if self.actions is None:
            raise InvalidInputError("filter_action needs a shield built with actions=...")
        if isinstance(action, bool) or not isinstance(action, (int, np.integer)) or not (
            0 <= action < self.actions.shape[0]
        ):
            raise InvalidInputError(
                f"action must be an integer index in [0, {self.actions.shape[0]}), got "
                f"{action!r}"
            )
        xv = self.system.state_of(x, p)
        return self.filter_validated(xv, self.actions[int(action)].copy())

    def _project(self, xv: NDArray[np.float64], uh: NDArray[np.float64]) -> ShieldResult:
        projection = self.solver.solve(xv, uh)
        u = np.asarray(projection.u, dtype=float).reshape(self.system.n_u)
        finite = bool(np.all(np.isfinite(u)))
        values = self._fast_constraints(xv, u)[0].copy() if finite else np.full(
            len(self.barriers), -math.inf)
        psi = float(values.min())
        certified = bool(projection.found and finite and psi >= self._accept
                         and self._within_bounds(u))
        if certified:
            return ShieldResult(u=u, u_nominal=uh, modified=True, certified=True,
                                feasible=True, psi=psi, psi_values=values)
        u = self._best_effort(xv, uh, projection)
        values = self._fast_constraints(xv, u)[0].copy() if np.all(np.isfinite(u)) else values
        psi = float(values.min())
        if psi >= self._accept and self._within_bounds(u):
            # the best-effort search found a permissive input the projection missed
            return ShieldResult(u=u, u_nominal=uh, modified=True, certified=True,
                                feasible=True, psi=psi, psi_values=values)
        if self.on_infeasible == "raise":
            raise ShieldInfeasible(
                f"no permissive input (psi_r >= {self.margin} for all {len(self.barriers)} "
                f"barrier(s)) found at state {xv.tolist()} for u_H = {uh.tolist()}; best "
                f"input {u.tolist()} has psi_r = {values.tolist()}",
                state=xv, best_input=u, psi=psi, psi_values=values,
            )
        return ShieldResult(u=u, u_nominal=uh, modified=True, certified=False, feasible=False,
                            psi=psi, psi_values=values)

    # ------------------------------------------------------------------ pickling
    def __getstate__(self) -> dict[str, Any]:
        """The barriers, the settings and the solver's memory: a shield is rebuilt, never
        copied attribute by attribute (its solvers may hold native functions)."""
        builtin = isinstance(self.solver, (ScalarExactSolver, NLPSolver, MultiStartSolver,
                                           FiniteInputSolver))
        return {"barriers": self.barriers, "settings": dict(self.settings),
                "solver": None if builtin else self.solver,
                "solver_state": self.solver_state(), "compiled": self._compiled is not None}

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Rebuild; a compiled shield is compiled again through the verified cache."""
        settings = dict(state["settings"])
        if state["solver"] is not None:
            settings["solver"] = state["solver"]
        Shield.__init__(self, state["barriers"], **settings)
        self.set_solver_state(state["solver_state"])
        if state["compiled"]:
            self.compile()


_F64 = np.dtype(np.float64)


class CompiledFilter:
    """A :class:`Shield`'s filter (eqs. 20-21) as one native call, same answers and policy.

    Built by :meth:`Shield.compile`. The pass-through test, the exact scalar search
    (``n_u == 1``) and the certification run in C, compiled from the shield's own
    settings (margin, tolerance, bounds, solver). Where the C code has no solver (several
    inputs, or a custom solver), the call falls back to the Python shield, which applies
    its solver and the infeasibility policy; so does nothing else.

    Each compiled filter owns its native work memory (a capsule), so compiled filters of
    the same library are independent and need no lock; one compiled filter's buffers are
    its own: do not call the same object from two threads at once.

    Examples
    --------
    >>> from delayshield import Shield
    >>> from delayshield.systems import unicycle
    >>> system = unicycle.make_system()
    >>> fast = Shield(unicycle.make_barrier(system)).compile()  # doctest: +SKIP
    >>> fast.filter([-1.2, 0.0, 0.0], [0.0]).certified  # doctest: +SKIP
    True
    """

    def __init__(self, shield: Shield, call: FilterCall) -> None:
        self.shield = shield
        self.call = call
        """The thin native caller (buffers, library, lock)."""
        self.library_path = call.library.path
        self._n_s, self._n_u = call.n_s, call.n_u
        self._shape_s, self._shape_u = (call.n_s,), (call.n_u,)
        lay = call.layout
        self._su, self._spsi = lay["u"], lay["psi"]
        self._ipsi = lay["psi_min"].start

    def __reduce__(self) -> tuple[Any, ...]:
        """Pickle the shield only: unpickling loads the library again through
        :meth:`Shield.compile` (the verified cache), never a pointer."""
        return (_recompiled, (self.shield,))

    def filter(self, x: Any, u_nominal: Any, p: Any = None) -> ShieldResult:
        """:meth:`Shield.filter` through the native code (``p``: the measured signal).

        Raises
        ------
        ShieldInfeasible
            With ``on_infeasible="raise"``, when no permissive input was found.
        InvalidInputError
            On wrong shapes or non-finite values.
        """
        if p is not None:
            x = self.shield.system.join_signal(x, p)
        xv = x if (x.__class__ is np.ndarray and x.dtype is _F64 and x.shape == self._shape_s
                   ) else as_vector(x, self._n_s, "x")
        uh = u_nominal if (u_nominal.__class__ is np.ndarray and u_nominal.dtype is _F64
                           and u_nominal.shape == self._shape_u
                           ) else as_vector(u_nominal, self._n_u, "u_nominal")
        call = self.call
        call.s[:] = xv
        call.uh[:] = uh
        status = call.cfunc(call.capsule, call.ptr_s, call.ptr_uh, call.ptr_out)
        if status <= STATUS_MODIFIED:
            out = call.out.copy()
            return ShieldResult(u=out[self._su], u_nominal=call.uh.copy(),
                                modified=status == STATUS_MODIFIED, certified=True,
                                feasible=True, psi=float(out[self._ipsi]),
                                psi_values=out[self._spsi])
        return self._other(status, xv, uh)

    def _other(self, status: int, xv: NDArray[np.float64],
               uh: NDArray[np.float64]) -> ShieldResult:
        if status == STATUS_BAD_STATE:
            as_vector(xv, self._n_s, "x")  # raises, naming the problem
        if status == STATUS_BAD_NOMINAL:
            as_vector(uh, self._n_u, "u_nominal")
        shield = self.shield
        if status != STATUS_INFEASIBLE:
            # no native solver for this problem: the Python shield solves and decides
            return shield.filter_validated(xv.copy(), uh.copy())
        out = self.call.out.copy()
        u, values = out[self._su], out[self._spsi]
        psi = float(out[self._ipsi])
        if shield.on_infeasible == "raise":
            raise ShieldInfeasible(
                f"no permissive input (psi_r >= {shield.margin} for all "
                f"{len(shield.barriers)} barrier(s)) found at state {xv.tolist()} for u_H = "
                f"{uh.tolist()}; best input {u.tolist()} has psi_r = {values.tolist()}",
                state=xv, best_input=u, psi=psi, psi_values=values)
        return ShieldResult(u=u, u_nominal=uh.copy(), modified=True, certified=False,
                            feasible=False, psi=psi, psi_values=values)


def _recompiled(shield: Shield) -> CompiledFilter:
    """``shield.compile()``: how an unpickled :class:`CompiledFilter` comes back."""
    return shield.compile()
