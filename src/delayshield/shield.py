"""The shield (Step 5, eqs. 20-21): keep ``u_H`` if permissive, else the nearest permissive one."""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ._casadi_lock import CASADI_LOCK
from ._fast import FastFunction
from ._tracing import as_vector
from .barrier import HighOrderCBF
from .delay import CERTIFICATION_TOL
from .errors import InvalidInputError, NativeLibraryError, ShieldInfeasible
from .limits import COMPILE_SECONDS_PER_BARRIER, check_size
from .native import (
    STATUS_BAD_NOMINAL,
    STATUS_BAD_STATE,
    STATUS_FALLBACK,
    STATUS_INFEASIBLE,
    STATUS_MODIFIED,
    FilterCall,
    FilterSpec,
)
from .native.status import describe
from .robust import RobustMargin
from .solvers.base import Projection, ProjectionSolver
from .solvers.exact import (
    AffineProjectionSolver,
    ClosedFormScalarSolver,
    SequentialProjectionSolver,
)
from .solvers.finite import FiniteInputSolver, as_action_table
from .solvers.nlp import MultiStartSolver, NLPSolver
from .solvers.priority import LexicographicBestEffort, lexicographic_key
from .solvers.scalar import ScalarExactSolver
from .solvers.structure import ShieldStructure, analyse_barriers, combine_structures
from .validation import as_int

__all__ = ["MAX_TOL", "SOLVER_NAMES", "Certificate", "CompiledFilter", "PassThroughWarning",
           "Shield", "ShieldBatchResult", "ShieldResult"]

InfeasiblePolicy = Literal["raise", "best_effort"]
_POLICIES = ("raise", "best_effort")
OutsideRegionPolicy = Literal["warn", "flag", "raise"]
_OUTSIDE_POLICIES = ("warn", "flag", "raise")
MAX_TOL = 1e-6
"""Largest certification tolerance :class:`Shield` accepts."""
SOLVER_NAMES = (
    "auto", "closed-form", "scalar", "qp", "projection", "sqpmethod", "ipopt", "multistart",
    "multistart-ipopt", "finite")
"""Back-end names accepted by :class:`Shield` (``solver=``)."""


@dataclass(frozen=True, slots=True)
class Certificate:
    """The shield's verdict on one input at one state: :meth:`Shield.certify`.

    Attributes
    ----------
    certified : bool
        ``u`` is finite, inside the input bounds, and ``psi_r^i(x, u) >= threshold`` for
        every barrier (a NaN ``psi_r^i`` never certifies).
    psi : float
        ``min_i psi_r^i(x, u)`` (``-inf`` for a non-finite ``u`` or a NaN value).
    psi_values : (m,) ndarray
        ``psi_r^i(x, u)`` per barrier.
    within_bounds : bool
        ``lower <= u <= upper``.
    threshold : float
        ``margin`` (a pass-through or finite-set candidate) or ``margin - tol`` (a refined
        answer).
    """

    certified: bool
    psi: float
    psi_values: NDArray[np.float64]
    within_bounds: bool
    threshold: float


class PassThroughWarning(UserWarning):
    """A :class:`Shield` without barriers: it passes every input through."""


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


@dataclass(frozen=True, kw_only=True)
class ShieldBatchResult:
    """The shield's answers for ``N`` states at once (:meth:`Shield.filter_batch`,
    :meth:`CompiledFilter.filter_batch`); row ``k`` is what :meth:`Shield.filter` answers for
    state ``k`` and candidate ``k``, bit for bit. The arrays are read-only.

    Attributes
    ----------
    u : (N, n_u) ndarray
        The inputs to apply.
    u_nominal : (N, n_u) ndarray
        The candidates ``u_H`` that were filtered.
    modified : (N,) bool ndarray
        ``u`` differs from ``u_H`` (the paper's ``SH = -1``).
    certified : (N,) bool ndarray
        ``psi_r^i(x, u) >= margin - tol`` re-checked for every barrier, ``u`` inside the
        bounds. Only ``best_effort`` rows can be False.
    feasible : (N,) bool ndarray
        A permissive input was found.
    psi : (N,) ndarray
        ``min_i psi_r^i(x, u)`` of each returned input.
    psi_values : (N, m) ndarray
        ``psi_r^i(x, u)`` per row and barrier.
    action_index : (N,) int ndarray or None
        For a shield over a finite action set: the index of each ``u`` in
        ``Shield.actions``; None otherwise.
    """

    u: NDArray[np.float64]
    u_nominal: NDArray[np.float64]
    modified: NDArray[np.bool_]
    certified: NDArray[np.bool_]
    feasible: NDArray[np.bool_]
    psi: NDArray[np.float64]
    psi_values: NDArray[np.float64]
    action_index: NDArray[np.int64] | None = None

    def __post_init__(self) -> None:
        for name in ("u", "u_nominal", "modified", "certified", "feasible", "psi",
                     "psi_values", "action_index"):
            value = getattr(self, name)
            if value is not None:
                value.setflags(write=False)

    def __len__(self) -> int:
        return int(self.psi.shape[0])

    def row(self, k: int) -> ShieldResult:
        """Row ``k`` as a :class:`ShieldResult` (copies)."""
        index = None if self.action_index is None else int(self.action_index[k])
        return ShieldResult(u=self.u[k].copy(), u_nominal=self.u_nominal[k].copy(),
                            modified=bool(self.modified[k]), certified=bool(self.certified[k]),
                            feasible=bool(self.feasible[k]), psi=float(self.psi[k]),
                            psi_values=self.psi_values[k].copy(), action_index=index)


def _robust_bounds(robust: RobustMargin, barriers: Sequence[HighOrderCBF],
                   system: Any) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The input bounds of a shield with a :class:`~delayshield.robust.RobustMargin`: the
    system's intersected with the margin's input box, after checking the margin is for
    these barriers."""
    if not robust.barriers or {id(b) for b in robust.barriers} != {id(b) for b in barriers}:
        mine = [b.name for b in barriers]
        theirs = [b.name for b in robust.barriers]
        raise InvalidInputError(
            f"the RobustMargin was computed for the barriers {theirs}, the shield has "
            f"{mine}: its thresholds belong to the barrier objects it was computed for "
            "(pass the same objects, or a float margin=m.delta without its checks)")
    if robust.region is None or robust.input_region is None:
        raise InvalidInputError("the RobustMargin does not record its region and input box")
    lower = np.maximum(system.lower_bounds, robust.input_region[0])
    upper = np.minimum(system.upper_bounds, robust.input_region[1])
    if np.any(lower > upper):
        raise InvalidInputError(
            f"the RobustMargin's input box {robust.input_region[0].tolist()} .. "
            f"{robust.input_region[1].tolist()} does not meet the input bounds of "
            f"{system.name}")
    return lower, upper


def _batch_arrays(shield: Shield, states: Any, inputs: Any, signals: Any
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``states`` (with ``signals`` joined) and ``inputs`` as validated C-contiguous
    ``(N, n_x)`` / ``(N, n_u)`` float arrays; errors name the first bad row."""
    system = shield.system

    def matrix(value: Any, width: int, name: str) -> NDArray[np.float64]:
        if type(value) is np.ndarray and value.dtype == np.float64 and value.ndim == 2 and (
                value.shape[1] == width and value.flags.c_contiguous):
            arr = value  # the hot path: already rows of float64
        else:
            try:
                arr = np.array(value, dtype=float, order="C", ndmin=1)
            except (TypeError, ValueError) as exc:
                raise InvalidInputError(
                    f"{name} must be a real (N, {width}) array: {exc}") from None
            if arr.ndim == 1 and width == 1:
                arr = arr.reshape(-1, 1)
            if arr.ndim != 2 or arr.shape[1] != width:
                raise InvalidInputError(f"{name} must have shape (N, {width}), got shape "
                                        f"{np.shape(value)}")
        if not np.isfinite(arr).all():
            k = int(np.argmax(~np.isfinite(arr).all(axis=1)))
            raise InvalidInputError(f"{name}[{k}] must be finite, got {arr[k].tolist()}")
        return arr

    if signals is None:
        if system.n_p and np.ndim(states) == 2 and np.shape(states)[1] == system.n_plant:
            raise InvalidInputError(
                f"states have the plant's {system.n_plant} columns but {system.name} also "
                f"carries an exogenous signal of {system.n_p}: pass signals=... or the full "
                f"states of {system.n_x}")
        xs = matrix(states, system.n_x, "states")
    else:
        if system.n_p == 0:
            raise InvalidInputError(
                f"{system.name} has no exogenous signal: pass the states alone, no signals")
        plant = matrix(states, system.n_plant, "states")
        sig = matrix(signals, system.n_p, "signals")
        if sig.shape[0] != plant.shape[0]:
            raise InvalidInputError(f"states and signals must have the same number of rows, "
                                    f"got {plant.shape[0]} and {sig.shape[0]}")
        xs = np.ascontiguousarray(np.hstack([plant, sig]))
    us = matrix(inputs, system.n_u, "inputs")
    if us.shape[0] != xs.shape[0]:
        raise InvalidInputError(f"states and inputs must have the same number of rows, got "
                                f"{xs.shape[0]} and {us.shape[0]}")
    return xs, us


def _row_infeasible(exc: ShieldInfeasible, k: int, n: int) -> ShieldInfeasible:
    """``exc`` (of row ``k`` of ``n``) with the row named first in its message."""
    return ShieldInfeasible(f"row {k} of {n}: {exc}", state=exc.state,
                            best_input=exc.best_input, psi=exc.psi, psi_values=exc.psi_values)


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
    margin : float or RobustMargin
        Robust margin ``delta >= 0``: inputs must satisfy ``psi_r^i >= delta``. A positive
        margin absorbs model error: with ``|psi_r(x_true, u) - psi_r(x_model, u)| <= delta``
        the true ``psi_r`` stays non-negative. A
        :class:`~delayshield.robust.RobustMargin` (from
        :func:`~delayshield.robust.robust_margin`, for these barriers) is kept with what its
        theorem assumes (:attr:`robust_margin`): the float margin becomes
        ``margin.margin_for(tol)``, so every certified input has ``psi_r >=
        required_psi``; the input bounds become the system's intersected with the margin's
        input box (the constants were proven there); and the controllers built on this
        shield check the start against the tightened set ``C_hat(c)`` and every measured
        and predicted state against the margin's region (see ``on_outside_region``).
    on_outside_region : {"warn", "flag", "raise"}
        With a :class:`~delayshield.robust.RobustMargin`: what a controller does when a
        measured or predicted state (or an input) leaves the region the margin is proven
        for. Every such step is flagged (``ControlStep.outside_region``,
        ``Trajectory.outside_region``, the runtime's telemetry and verdict); ``"warn"``
        (default) also issues one :class:`~delayshield.errors.OutsideRegionWarning` per
        run, ``"raise"`` raises :class:`~delayshield.errors.OutsideRegionError`.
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
    priorities : sequence of int, optional
        One priority per barrier (larger is more important), overriding each barrier's
        own ``HighOrderCBF.priority`` (default 0). They matter only when no input is
        permissive: the ``best_effort`` answer is then lexicographic, the barriers of the
        highest priority first (see :class:`~delayshield.solvers.priority.LexicographicBestEffort`).
    system : DiscreteSystem, optional
        Only for a shield without barriers (``Shield([], system=...)``): the system whose
        dimensions and input bounds it checks. ``Shield([])`` is a certified pass-through
        (there is no constraint to violate; CBFKit does the same with no barrier in
        range) and warns (:class:`PassThroughWarning`): every ``u_H`` is returned as it
        is, certified, or with ``system`` its projection onto the input box (the exact
        nearest input) when it lies outside. It cannot be compiled.

    Attributes
    ----------
    structure : ShieldStructure
        How every ``psi_r^i`` depends on ``u`` (affine, quadratic, trig-affine or general),
        found symbolically at construction, and what the default solver guarantees
        (:mod:`delayshield.solvers.structure`).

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
        priorities: Sequence[int] | None = None,
        system: Any = None,
        on_outside_region: OutsideRegionPolicy = "warn",
    ) -> None:
        with CASADI_LOCK:
            items = [barriers] if isinstance(barriers, HighOrderCBF) else list(barriers)
            if not items and not isinstance(barriers, (str, bytes)):
                if isinstance(margin, RobustMargin):
                    raise InvalidInputError("a shield without barriers takes no RobustMargin")
                self._init_pass_through(system, on_infeasible, margin, tol, actions)
                return
            if system is not None:
                raise InvalidInputError(
                    "system= is only for a shield without barriers (the barriers know theirs)")
            if not items or not all(isinstance(b, HighOrderCBF) for b in items):
                raise InvalidInputError(
                    "barriers must be a HighOrderCBF or a non-empty sequence of them, got "
                    f"{barriers!r}"
                )
            system = items[0].system
            if any(not system.same_model(b.system) for b in items[1:]):
                raise InvalidInputError("all barriers of a shield must be built on the same system "
                                        "(the same model: DiscreteSystem.fingerprint)")
            if on_infeasible not in _POLICIES:
                raise InvalidInputError(
                    f"on_infeasible must be one of {_POLICIES}, got {on_infeasible!r}"
                )
            robust = margin if isinstance(margin, RobustMargin) else None
            if robust is None and (isinstance(margin, bool) or not (
                isinstance(margin, (int, float)) and math.isfinite(margin) and margin >= 0
            )):
                raise InvalidInputError(f"margin must be a finite number >= 0 or a RobustMargin, "
                                        f"got {margin!r}")
            if isinstance(tol, bool) or not (
                isinstance(tol, (int, float)) and math.isfinite(tol) and 0 <= tol <= MAX_TOL
            ):
                raise InvalidInputError(
                    f"tol must be a number in [0, {MAX_TOL}] (a certification tolerance, not a "
                    f"search setting; use margin for robustness), got {tol!r}")
            if on_outside_region not in _OUTSIDE_POLICIES:
                raise InvalidInputError(f"on_outside_region must be one of {_OUTSIDE_POLICIES}, "
                                        f"got {on_outside_region!r}")
            lower, upper = system.lower_bounds, system.upper_bounds
            if robust is not None:
                lower, upper = _robust_bounds(robust, items, system)
                margin = robust.margin_for(float(tol))
            self.robust_margin: RobustMargin | None = robust
            """The :class:`~delayshield.robust.RobustMargin` given as ``margin`` (None for a
            float): its thresholds, region and input box, which the controllers check."""
            self.on_outside_region: OutsideRegionPolicy = on_outside_region
            if isinstance(search_radius, bool) or not (
                isinstance(search_radius, (int, float)) and math.isfinite(search_radius)
                and search_radius > 0
            ):
                raise InvalidInputError(
                    f"search_radius must be a finite number > 0, got {search_radius!r}"
                )
            grid_points = as_int(grid_points, "grid_points", minimum=4, limit="grid_points")
            check_size("barriers", len(items), what="the number of barriers",
                       estimate=f"about {len(items) * COMPILE_SECONDS_PER_BARRIER:.0f} s to "
                                "compile")
            self.barriers: tuple[HighOrderCBF, ...] = tuple(items)
            self.actions: NDArray[np.float64] | None = None
            """The finite action set as an ``(N, n_u)`` array, or None for continuous inputs."""
            if actions is not None:
                self.actions = as_action_table(actions, system.n_u, lower, upper)
                if solver not in ("auto", "finite"):
                    raise InvalidInputError(
                        f"a shield with a finite action set uses solver 'finite', got {solver!r}")
            elif solver == "finite":
                raise InvalidInputError("solver 'finite' needs the candidate inputs: actions=...")
            if priorities is None:
                prio = tuple(int(getattr(b, "priority", 0)) for b in items)
            else:
                prio_list = list(priorities)
                if len(prio_list) != len(items) or not all(
                        isinstance(p, (int, np.integer)) and not isinstance(p, bool)
                        for p in prio_list):
                    raise InvalidInputError(
                        f"priorities must be {len(items)} integers (one per barrier), got "
                        f"{priorities!r}")
                prio = tuple(int(p) for p in prio_list)
            self.priorities: tuple[int, ...] = prio
            """The priority of each barrier (larger is more important; best effort only)."""
            self.settings: dict[str, Any] = {
                "solver": solver if isinstance(solver, str) else "auto",
                "on_infeasible": on_infeasible, "margin": float(margin), "tol": float(tol),
                "search_radius": float(search_radius), "grid_points": int(grid_points),
                "solver_options": solver_options, "actions": self.actions,
                "priorities": None if priorities is None else prio,
                "on_outside_region": on_outside_region,
            }
            """The constructor settings (a custom solver object is recorded as ``"auto"``), so
            that a shield with the same configuration can be built on other barriers (a
            :class:`~delayshield.robust.RobustMargin` is recorded as its float margin: its
            thresholds belong to these barriers)."""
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
            self._lower, self._upper = lower, upper
            self._bounded = bool(np.isfinite(lower).any() or np.isfinite(upper).any())
            self.structure: ShieldStructure = combine_structures(
                tuple(analyse_barriers([(b.name, b.psi_r_function(x, u)) for b in items], x, u)),
                system.n_u)
            self.solver = self._make_solver(solver, search_radius, grid_points, solver_options)
            self._lexicographic: LexicographicBestEffort | None = None
            builtin = isinstance(self.solver, (ScalarExactSolver, ClosedFormScalarSolver,
                                               AffineProjectionSolver, SequentialProjectionSolver,
                                               NLPSolver, MultiStartSolver))
            if len(set(self.priorities)) > 1 or (system.n_u > 1 and builtin):
                # several inputs: the best effort is the lexicographic search (one group for
                # equal priorities), in Python and in the compiled filter alike
                self._lexicographic = LexicographicBestEffort(
                    self.constraints, self.priorities, self._lower, self._upper,
                    margin=self.margin, search_radius=float(search_radius),
                    grid_points=int(grid_points))
            self._compiled: CompiledFilter | None = None

    def _init_pass_through(self, system: Any, on_infeasible: Any, margin: Any, tol: Any,
                           actions: Any) -> None:
        """``Shield([])``: no constraint; inputs pass (projected onto the box of ``system``)."""
        from .system import DiscreteSystem

        if system is not None and not isinstance(system, DiscreteSystem):
            raise InvalidInputError(
                f"system must be a DiscreteSystem, got {type(system).__name__}")
        if actions is not None:
            raise InvalidInputError("a shield without barriers takes no actions=")
        warnings.warn(
            "Shield([]) has no barrier: it passes every input through (certified, as there "
            "is no constraint to check" + (", projected onto the input bounds)" if system
                                           is not None else ")"),
            PassThroughWarning, stacklevel=3)
        self.barriers = ()
        self.actions = None
        self.settings = {"on_infeasible": on_infeasible, "margin": float(margin),
                         "tol": float(tol), "system": system}
        self.barrier = None  # type: ignore[assignment]
        self.system = system
        self.on_infeasible = on_infeasible
        self.margin, self.tol = float(margin), float(tol)
        self.solver = None  # type: ignore[assignment]
        self._compiled = None
        self._pass_through = True

    _pass_through = False

    def _pass(self, x: Any, u_nominal: Any, p: Any) -> ShieldResult:
        if self.system is not None:
            self.system.state_of(x, p)
            uh = as_vector(u_nominal, self.system.n_u, "u_nominal")
            u = np.clip(uh, self.system.lower_bounds, self.system.upper_bounds)
        else:
            xv = np.atleast_1d(np.asarray(x, dtype=float))
            uh = np.atleast_1d(np.asarray(u_nominal, dtype=float)).astype(float)
            if xv.ndim != 1 or uh.ndim != 1 or not (
                    np.isfinite(xv).all() and np.isfinite(uh).all()):
                raise InvalidInputError(
                    f"x and u_nominal must be finite vectors, got {x!r} and {u_nominal!r}")
            u = uh
        return ShieldResult(u=u, u_nominal=uh.copy(), modified=bool((u != uh).any()),
                            certified=True, feasible=True, psi=math.inf,
                            psi_values=np.empty(0))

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
        lb, ub = self._lower, self._upper
        if self.actions is not None:
            return FiniteInputSolver(self.min_constraint, self.actions, margin=self.margin)
        structure = self.structure
        if solver == "auto":
            if n_u == 1:
                solver = "closed-form" if structure.closed_form else "scalar"
            else:
                solver = "qp" if structure.kind == "affine" else "projection"
        if solver in ("scalar", "closed-form"):
            if n_u != 1:
                raise InvalidInputError(
                    f"solver {solver!r} needs n_u == 1, the system has n_u = {n_u}; use "
                    "'multistart', 'qp', 'sqpmethod' or 'ipopt'"
                )
            grid = ScalarExactSolver(self.min_constraint, float(lb[0]), float(ub[0]),
                                     margin=self.margin, search_radius=search_radius,
                                     grid_points=int(grid_points))
            if solver == "scalar":
                return grid
            return ClosedFormScalarSolver(structure, grid)
        if solver == "qp":
            return AffineProjectionSolver(structure, lb, ub, margin=self.margin)
        if solver == "projection":
            # a convex problem (every permissive set convex): the local answer from u_H is
            # the global one; otherwise corners and centre are tried when it finds nothing
            return SequentialProjectionSolver(
                self.constraints, lb, ub, margin=self.margin, search_radius=search_radius,
                max_corners=4)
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
            # a convex problem (every permissive set convex): a local solution is the
            # global one, u_H and the box centre suffice as starts
            corners = 0 if structure.convex else 4
            return MultiStartSolver(local, search_radius=search_radius, max_corners=corners)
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
        with CASADI_LOCK:
            if self.actions is not None:
                raise InvalidInputError("a shield over a finite action set has no compiled filter")
            search = getattr(self.solver, "native_search", None)
            functions = getattr(self.solver, "native_functions", None)
            native = getattr(self.solver, "native_solver", None)
            solver_spec = native() if callable(native) else None
            if solver_spec is not None and self.system.n_u > 1:
                lex = self._lexicographic
                if lex is None or lex.nlp is None:
                    solver_spec = None  # no native best effort: the caller decides
                else:
                    solver_spec = dataclasses.replace(
                        solver_spec, best_effort=lex.nlp,
                        groups=tuple(tuple(g) for g in lex.groups),
                        search_radius=lex.search_radius)
            scalar = search() if callable(search) else None
            lex = self._lexicographic
            if scalar is not None and self.system.n_u == 1 and lex is not None:
                # one input with priorities: the lexicographic best effort in the same call
                scalar = dataclasses.replace(
                    scalar, priority_groups=tuple(tuple(g) for g in lex.groups),
                    priority_grid_points=lex.grid_points,
                    priority_search_radius=lex.search_radius)
            return FilterSpec(
                n_s=self.system.n_x, n_u=self.system.n_u, m=len(self.barriers),
                psi=self.constraints, psi_min=self.min_constraint,
                lower=tuple(float(v) for v in self._lower),
                upper=tuple(float(v) for v in self._upper),
                margin=self.margin, tol=self.tol,
                scalar=scalar,
                extra=tuple(functions()) if callable(functions) else (),
                solver=solver_spec)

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
            For a finite action set, or a shield without barriers.
        """
        with CASADI_LOCK:
            if self._pass_through:
                raise InvalidInputError(
                    "a shield without barriers has nothing to compile: it passes inputs through")
            if self._compiled is None:
                self._compiled = self.compiled_from(FilterCall(self.filter_spec(), compiler))
            return self._compiled

    def compiled_from(self, call: FilterCall) -> CompiledFilter:
        """A :class:`CompiledFilter` on a library already built from :meth:`filter_spec`
        (for instance a controller's step library, which contains the same ``ds_filter``)."""
        with CASADI_LOCK:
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
        if self._pass_through:
            return np.empty(0)
        xv = self.system.state_of(x, p)
        uv = as_vector(u, self.system.n_u, "u")
        return self._fast_constraints(xv, uv)[0].copy()

    def psi(self, x: Any, u: Any, p: Any = None) -> float:
        """``min_i psi_r^i(x, u)`` (``psi_r(x, u)`` for a single barrier; ``inf`` for none)."""
        if self._pass_through:
            return math.inf
        return float(np.min(self.psi_values(x, u, p)))

    @property
    def input_bounds(self) -> tuple[list[float], list[float]]:
        """The input bounds the shield enforces ``(lower, upper)``: the system's, intersected
        with a :class:`~delayshield.robust.RobustMargin`'s input box."""
        if self._pass_through:
            if self.system is None:
                return [], []
            return self.system.lower_bounds.tolist(), self.system.upper_bounds.tolist()
        return self._lower.tolist(), self._upper.tolist()

    def within_bounds(self, u: NDArray[np.float64]) -> bool:
        """``lower <= u <= upper`` (a validated ``(n_u,)`` array)."""
        return self._within_bounds(u)

    def _within_bounds(self, u: NDArray[np.float64]) -> bool:
        if not self._bounded:
            return True
        return bool((u >= self._lower).all() and (u <= self._upper).all())

    # ------------------------------------------------------------------ the one verdict
    def certify(self, x: Any, u: Any, *, refined: bool = True, p: Any = None) -> Certificate:
        """Is ``u`` a certified answer at ``x``? The one rule every path of the shield uses.

        ``u`` is certified when it is finite, inside the input bounds and
        ``psi_r^i(x, u) >= threshold`` for every barrier, a NaN never certifying, with
        ``threshold = margin - tol`` for a refined answer of a solver (``refined=True``)
        and ``threshold = margin`` for an input taken as it is (``refined=False``: the
        pass-through test of ``u_H``, a candidate of a finite action set). The native code
        applies the same rule (``ds_certified``), and the tests compare the two.

        Raises
        ------
        InvalidInputError
            On wrong shapes or a non-finite state.
        """
        xv = self.system.state_of(x, p)
        uv = np.asarray(u, dtype=float).reshape(-1)
        if uv.shape != (self.system.n_u,):
            as_vector(u, self.system.n_u, "u")  # raises, naming the problem
        return self._certify(xv, uv.copy(), refined)

    def _certify(self, xv: NDArray[np.float64], u: NDArray[np.float64],
                 refined: bool) -> Certificate:
        threshold = self._accept if refined else self.margin
        if not np.isfinite(u).all():
            values = np.full(len(self.barriers), -math.inf)
            return Certificate(certified=False, psi=-math.inf, psi_values=values,
                               within_bounds=self._within_bounds(u), threshold=threshold)
        values = self._fast_constraints(xv, u)[0].copy()
        psi = float(values.min())  # NaN propagates: it never certifies
        if math.isnan(psi):
            psi = -math.inf
        inside = self._within_bounds(u)
        return Certificate(certified=bool(psi >= threshold and inside), psi=psi,
                           psi_values=values, within_bounds=inside, threshold=threshold)

    def refuse(self, x: NDArray[np.float64], u_nominal: NDArray[np.float64],
               best: NDArray[np.float64], psi_values: NDArray[np.float64], *,
               modified: bool = True, action_index: int | None = None,
               among: int | None = None) -> ShieldResult:
        """No certified answer: apply ``on_infeasible`` (the one place that does).

        ``"raise"`` raises :class:`~delayshield.errors.ShieldInfeasible` with the state, the
        best input found and its ``psi_r^i`` values; ``"best_effort"`` returns that input,
        flagged ``certified=False, feasible=False``. ``among`` is the number of candidates
        of a finite action set (for the message).

        Raises
        ------
        ShieldInfeasible
            With ``on_infeasible="raise"``.
        """
        values = np.asarray(psi_values, dtype=float)
        psi = float(values.min()) if values.size else -math.inf
        if math.isnan(psi):
            psi = -math.inf
        if self.on_infeasible == "raise":
            what = ("no permissive action" if among is not None else "no permissive input")
            where = (f" among the {among} candidates" if among is not None else " found")
            prio = ("" if len(set(self.priorities)) <= 1
                    else f" (priorities {list(self.priorities)})")
            raise ShieldInfeasible(
                f"{what} (psi_r >= {self.margin} for all {len(self.barriers)} barrier(s))"
                f"{where} at state {x.tolist()} for u_H = {u_nominal.tolist()}; best "
                f"input {best.tolist()}{prio} has psi_r = {values.tolist()}",
                state=x, best_input=best, psi=psi, psi_values=values)
        return ShieldResult(u=best, u_nominal=u_nominal, modified=modified, certified=False,
                            feasible=False, psi=psi, psi_values=values,
                            action_index=action_index)

    def best_effort(self, x: Any, start: Any, p: Any = None) -> NDArray[np.float64]:
        """The input the ``best_effort`` policy returns when no input is permissive: the
        largest smallest ``psi_r^i`` (equal priorities) or the lexicographic answer of
        :class:`~delayshield.solvers.priority.LexicographicBestEffort` (priorities)."""
        xv = self.system.state_of(x, p)
        sv = as_vector(start, self.system.n_u, "start")
        return self._best_effort(xv, sv, None)

    def _best_effort(self, xv: NDArray[np.float64], uh: NDArray[np.float64],
                     projection: Projection | None) -> NDArray[np.float64]:
        start = uh if projection is None else np.asarray(
            projection.u, dtype=float).reshape(-1)
        if not np.all(np.isfinite(start)):
            start = uh
        candidates = [start]
        if self._lexicographic is not None:
            candidates.append(self._lexicographic.solve(xv, start))
            groups = self._lexicographic.groups
            keys = [lexicographic_key(self._certify(xv, c, True).psi_values, groups,
                                      self.margin) for c in candidates]
            return candidates[1] if keys[1] > keys[0] else candidates[0]
        maximize = getattr(self.solver, "maximize_margin", None)
        if maximize is None:
            return start  # a solver of the user's without a best-effort search
        candidates.append(np.asarray(maximize(xv, start).u, dtype=float).reshape(-1))
        scores = [self._certify(xv, c, True).psi for c in candidates]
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
        if self._pass_through:
            return self._pass(x, u_nominal, p)
        xv = self.system.state_of(x, p)
        uh = as_vector(u_nominal, self.system.n_u, "u_nominal")
        return self.filter_validated(xv, uh)

    def filter_batch(self, states: Any, inputs: Any, signals: Any = None) -> ShieldBatchResult:
        """:meth:`filter` for ``N`` states and candidates; row ``k`` as ``filter`` answers it.

        The Python loop; :meth:`CompiledFilter.filter_batch` answers in one native call.

        Parameters
        ----------
        states : (N, n_x) array_like
            One state per row (with ``signals``: the plant states, ``(N, n_plant)``).
        inputs : (N, n_u) array_like
            The candidates ``u_H`` (``(N,)`` accepted for one input).
        signals : (N, n_p) array_like, optional
            The measured exogenous signal of each row, for a system built by
            :meth:`~delayshield.system.DiscreteSystem.with_signal`.

        Returns
        -------
        ShieldBatchResult

        Raises
        ------
        ShieldInfeasible
            With ``on_infeasible="raise"``, for the first row with no permissive input (its
            message starts with ``"row k of N"``).
        InvalidInputError
            On wrong shapes or non-finite values (naming the first bad row).
        """
        if self._pass_through:  # Shield([]): every row passes (see _pass)
            rows = [self._pass(x, u, None) for x, u in zip(
                np.atleast_2d(np.asarray(states, dtype=float)),
                np.asarray(inputs, dtype=float).reshape(len(states), -1), strict=True)]
            n = len(rows)
            return ShieldBatchResult(
                u=np.array([r.u for r in rows]).reshape(n, -1),
                u_nominal=np.array([r.u_nominal for r in rows]).reshape(n, -1),
                modified=np.array([r.modified for r in rows], dtype=bool),
                certified=np.ones(n, dtype=bool), feasible=np.ones(n, dtype=bool),
                psi=np.full(n, math.inf), psi_values=np.empty((n, 0)), action_index=None)
        xs, us = _batch_arrays(self, states, inputs, signals)
        n = xs.shape[0]
        results: list[ShieldResult] = []
        for k in range(n):
            try:
                results.append(self.filter_validated(xs[k].copy(), us[k].copy()))
            except ShieldInfeasible as exc:
                raise _row_infeasible(exc, k, n) from None
        m = len(self.barriers)
        return ShieldBatchResult(
            u=np.array([r.u for r in results]).reshape(n, self.system.n_u),
            u_nominal=us.copy(), modified=np.array([r.modified for r in results], dtype=bool),
            certified=np.array([r.certified for r in results], dtype=bool),
            feasible=np.array([r.feasible for r in results], dtype=bool),
            psi=np.array([r.psi for r in results], dtype=float),
            psi_values=np.array([r.psi_values for r in results], dtype=float).reshape(n, m),
            action_index=None if self.actions is None else np.array(
                [r.action_index for r in results], dtype=np.int64))

    def filter_validated(
        self, xv: NDArray[np.float64], uh: NDArray[np.float64]
    ) -> ShieldResult:
        """:meth:`filter` for arguments already validated as finite float vectors (no copies)."""
        if self._pass_through:
            return self._pass(xv, uh, None)
        if self.actions is not None:
            return self._filter_finite(xv, uh)
        cert = self._certify(xv, uh, False)
        if cert.certified:
            return ShieldResult(u=uh, u_nominal=uh.copy(), modified=False, certified=True,
                                feasible=True, psi=cert.psi, psi_values=cert.psi_values)
        return self._project(xv, uh)

    def _filter_finite(self, xv: NDArray[np.float64], uh: NDArray[np.float64]) -> ShieldResult:
        """Eq. 21 over the finite action set: one vectorised evaluation of all candidates."""
        assert self.actions is not None and isinstance(self.solver, FiniteInputSolver)
        k, scores = self.solver.select(xv, uh)
        u = self.actions[k].copy()
        cert = self._certify(xv, u, False)  # re-certify the chosen candidate, exactly
        modified = not np.array_equal(u, uh)
        if scores[k] >= self.margin and cert.certified:
            return ShieldResult(u=u, u_nominal=uh, modified=modified, certified=True,
                                feasible=True, psi=cert.psi, psi_values=cert.psi_values,
                                action_index=k)
        return self.refuse(xv, uh, u, cert.psi_values, modified=modified, action_index=k,
                           among=self.actions.shape[0])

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
        cert = self._certify(xv, u, True)
        if projection.found and cert.certified:
            return ShieldResult(u=u, u_nominal=uh, modified=True, certified=True,
                                feasible=True, psi=cert.psi, psi_values=cert.psi_values)
        u = self._best_effort(xv, uh, projection)
        cert = self._certify(xv, u, True)
        if cert.certified:
            # the best-effort search found a permissive input the projection missed
            return ShieldResult(u=u, u_nominal=uh, modified=True, certified=True,
                                feasible=True, psi=cert.psi, psi_values=cert.psi_values)
        return self.refuse(xv, uh, u, cert.psi_values)

    # ------------------------------------------------------------------ pickling
    def __getstate__(self) -> dict[str, Any]:
        """The barriers, the settings and the solver's memory: a shield is rebuilt, never
        copied attribute by attribute (its solvers may hold native functions).

        .. warning:: Unpickling runs code (any pickle can; this one rebuilds the shield,
           deserialises CasADi functions and, for a compiled shield, builds and loads
           native code through the verified cache): only unpickle shields from a source
           you trust.
        """
        if self._pass_through:
            return {"barriers": (), "settings": dict(self.settings), "solver": None,
                    "solver_state": None, "compiled": False}
        builtin = isinstance(self.solver, (ScalarExactSolver, ClosedFormScalarSolver,
                                           AffineProjectionSolver, SequentialProjectionSolver,
                                           NLPSolver, MultiStartSolver, FiniteInputSolver))
        return {"barriers": self.barriers, "settings": dict(self.settings),
                "solver": None if builtin else self.solver,
                "solver_state": self.solver_state(), "compiled": self._compiled is not None,
                "robust_margin": self.robust_margin}

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Rebuild; a compiled shield is compiled again through the verified cache."""
        with CASADI_LOCK:
            settings = dict(state["settings"])
            if state["solver"] is not None:
                settings["solver"] = state["solver"]
            if state.get("robust_margin") is not None:
                settings["margin"] = state["robust_margin"]
            with warnings.catch_warnings():  # warned when it was built
                warnings.simplefilter("ignore", PassThroughWarning)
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

    def filter_batch(self, states: Any, inputs: Any, signals: Any = None) -> ShieldBatchResult:
        """:meth:`Shield.filter_batch` in one native call for all ``N`` rows.

        Row ``k`` is answered exactly as :meth:`filter` answers state ``k`` and candidate
        ``k`` (bit for bit): the pass-through test, the native solver and the
        certification run in C for every row (``ds_filter_batch``); a row the C code has no
        solver for (several inputs) is solved by the Python shield, and the shield's
        ``on_infeasible`` policy applies per row. For a vectorised environment, one call
        per step filters every sub-environment's action.

        Parameters, return value and errors are those of :meth:`Shield.filter_batch`
        (``(N, n_x)`` states, ``(N, n_u)`` candidates, optional ``(N, n_p)`` signals; a
        :class:`ShieldBatchResult`; ``ShieldInfeasible`` names the first infeasible row).

        Examples
        --------
        >>> import numpy as np
        >>> from delayshield import Shield
        >>> from delayshield.systems import unicycle
        >>> system = unicycle.make_system()
        >>> fast = Shield(unicycle.make_barrier(system)).compile()  # doctest: +SKIP
        >>> states = np.array([[-1.2, 0.0, 0.0], [-1.2, 0.5, 0.0], [-3.0, 0.0, 0.0]])
        >>> res = fast.filter_batch(states, np.zeros((3, 1)))  # doctest: +SKIP
        >>> res.certified.tolist(), res.modified.tolist()  # doctest: +SKIP
        ([True, True, True], [True, False, False])
        >>> # the first state heads into the disc
        >>> res.row(0).u.round(3).tolist()  # doctest: +SKIP
        [-4.178]
        """
        shield = self.shield
        xs, us = _batch_arrays(shield, states, inputs, signals)
        n = xs.shape[0]
        call = self.call
        out = np.empty((n, call.out_filter_size))
        status = np.empty(n, dtype=np.int32)
        if n:
            call.filter_batch_unchecked(xs, us, out, status)
        u, psi_values, psi = out[:, self._su], out[:, self._spsi], out[:, self._ipsi]
        certified = status <= STATUS_MODIFIED
        modified = status == STATUS_MODIFIED
        feasible = certified.copy()
        for k in np.flatnonzero(~certified):
            code = int(status[k])
            try:
                if code == STATUS_INFEASIBLE:
                    result = self._infeasible(xs[k], us[k], out[k])
                elif code == STATUS_FALLBACK:
                    # no native solver for this problem: the Python shield solves and decides
                    result = shield.filter_validated(xs[k].copy(), us[k].copy())
                else:
                    raise NativeLibraryError(
                        f"ds_filter_batch answered row {k} with {describe(code)}")
            except ShieldInfeasible as exc:
                raise _row_infeasible(exc, int(k), n) from None
            u[k], psi_values[k], psi[k] = result.u, result.psi_values, result.psi
            modified[k], certified[k], feasible[k] = (result.modified, result.certified,
                                                      result.feasible)
        return ShieldBatchResult(u=np.ascontiguousarray(u), u_nominal=us.copy(), modified=modified,
                                 certified=certified, feasible=feasible,
                                 psi=np.ascontiguousarray(psi),
                                 psi_values=np.ascontiguousarray(psi_values))

    def _infeasible(self, xv: NDArray[np.float64], uh: NDArray[np.float64],
                    out: NDArray[np.float64]) -> ShieldResult:
        """The answer to status ``INFEASIBLE`` (``out``: the C output row): the shield's one
        policy (:meth:`Shield.refuse`): raise under ``on_infeasible="raise"``, else the best
        input found (the native best effort, lexicographic with priorities), flagged
        uncertified."""
        shield = self.shield
        out = out.copy()
        return shield.refuse(xv.copy(), uh.copy(), out[self._su], out[self._spsi])

    def _other(self, status: int, xv: NDArray[np.float64],
               uh: NDArray[np.float64]) -> ShieldResult:
        if status == STATUS_BAD_STATE:
            as_vector(xv, self._n_s, "x")  # raises, naming the problem
        if status == STATUS_BAD_NOMINAL:
            as_vector(uh, self._n_u, "u_nominal")
        if status == STATUS_INFEASIBLE:
            return self._infeasible(xv, uh, self.call.out)
        if status != STATUS_FALLBACK:
            raise NativeLibraryError(f"ds_filter answered {describe(status)}")
        # no native solver for this problem: the Python shield solves and decides
        return self.shield.filter_validated(xv.copy(), uh.copy())


def _recompiled(shield: Shield) -> CompiledFilter:
    """``shield.compile()``: how an unpickled :class:`CompiledFilter` comes back."""
    return shield.compile()
