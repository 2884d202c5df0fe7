"""The plain specification of a compiled artefact: functions, dimensions and settings.

A :class:`FilterSpec` describes the shield of eqs. 20-21 at one state (the compiled filter
of a :class:`~delayshield.shield.Shield`); a :class:`StepSpec` adds the predictor (eq. 18),
the nominal controller and the model for one whole controller step. Higher layers build
these from their own objects; this package never sees a shield or a controller.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import casadi as ca

from ..errors import InvalidInputError
from .fast_layout import FastSpec

__all__ = ["FilterSpec", "NativeSolverSpec", "ScalarSearchSpec", "StepSpec"]

ShieldState = Literal["predicted", "augmented"]


@dataclass(frozen=True, kw_only=True)
class ScalarSearchSpec:
    """Settings of the exact scalar search (one input), as the Python solver uses them.

    Attributes
    ----------
    grid_points : int
        Grid size (the clipped ``u_H`` is one of the points).
    search_radius : float
        Half-width of the searched interval along an unbounded side.
    block : casadi.Function or None
        ``(x, u (1, block_size)) -> psi_min`` on ``block_size`` inputs at once (terms that
        depend on ``x`` only shared); None to sample point by point.
    block_size : int
        Inputs per block call (1 without ``block``).
    priority_groups : tuple of tuple of int
        Barrier indices by priority, the highest first, when the best effort is
        lexicographic (barriers of different priorities); ``()`` otherwise.
    priority_grid_points, priority_search_radius : int, float
        The grid of the lexicographic best effort (``np.linspace`` over the bounds, or the
        start ``± priority_search_radius`` on an unbounded side).
    """

    grid_points: int
    search_radius: float
    block: ca.Function | None = None
    block_size: int = 1
    priority_groups: tuple[tuple[int, ...], ...] = ()
    priority_grid_points: int = 0
    priority_search_radius: float = 100.0


NativeSolverKind = Literal["closed_form", "qp", "projection", "multistart"]


@dataclass(frozen=True, kw_only=True)
class NativeSolverSpec:
    """A structured native solver of eq. 21 (the exact solvers of
    :mod:`delayshield.solvers.exact` and the multi-start local solver), as the Python
    solver runs it, operation for operation.

    Attributes
    ----------
    kind : {"closed_form", "qp", "multistart"}
        ``"closed_form"``: one input, permissive sets in closed form (the grid search of
        ``FilterSpec.scalar`` answers when refused); ``"qp"``: several inputs, every
        barrier affine, the exact projection (DAQP) polished; ``"multistart"``: several
        inputs, the local SQP ``projection`` from deterministic starts; ``"projection"``:
        several inputs, sequential exact projections onto the linearised barriers
        (``coefficients`` is then the linearisation ``(x, u) -> (psi, jac)``).
    coefficients : casadi.Function or None
        The stacked coefficients of every barrier as a function of ``x`` (closed form,
        QP).
    layout : tuple of (int, int, float)
        Closed form: per barrier (class code 0 affine / 1 quadratic / 2 trig-affine,
        offset in the coefficients, frequency).
    projection : casadi.Function or None
        Multi-start: CasADi's ``sqpmethod`` for ``min |u - u_H|^2`` s.t. ``psi >= margin``,
        bounds (inputs ``x0, p = [x, u_H], lbx, ubx, lbg, ubg, lam_x0, lam_g0``).
    max_corners : int
        Multi-start: box corners used as starts (after the clipped ``u_H``), 0 for one
        start only (a convex problem).
    accept_tol : float
        Multi-start: a local solution counts as found when ``psi >= margin - accept_tol``.
    best_effort : casadi.Function or None
        Several inputs: the epigraph ``sqpmethod`` of the lexicographic best effort
        (inputs ``x0 = [u, s], p = [x, w], lbx, ubx, lbg, ubg, lam_x0, lam_g0``).
    groups : tuple of tuple of int
        Barrier indices by priority, the highest first.
    search_radius : float
        Half-width of the searched box on unbounded sides (starts, best effort).
    max_iter : int
        Sequential projection: iterations per start.
    """

    kind: NativeSolverKind
    coefficients: ca.Function | None = None
    layout: tuple[tuple[int, int, float], ...] = ()
    projection: ca.Function | None = None
    max_corners: int = 4
    accept_tol: float = 1e-10
    best_effort: ca.Function | None = None
    groups: tuple[tuple[int, ...], ...] = ()
    search_radius: float = 100.0
    max_iter: int = 50

    def functions(self) -> tuple[ca.Function, ...]:
        """The CasADi functions the native solver calls (compiled into the library)."""
        return tuple(f for f in (self.coefficients, self.projection, self.best_effort)
                     if f is not None)


@dataclass(frozen=True, kw_only=True)
class FilterSpec:
    """The shield at one state: ``psi_r^i(s, u)``, bounds, margin, certification tolerance.

    Attributes
    ----------
    n_s, n_u, m : int
        Dimension of the shield's state, inputs, number of barriers.
    psi : casadi.Function
        ``(s, u) -> [psi_r^1, ..., psi_r^m]``.
    psi_min : casadi.Function
        ``(s, u) -> min_i psi_r^i`` with NaN in any barrier giving ``-inf``.
    lower, upper : tuple of float
        Input bounds (``-inf``/``inf`` where unbounded).
    margin, tol : float
        Certified means ``min_i psi_r^i >= margin - tol`` for a refined root and
        ``>= margin`` for the pass-through test, inside the bounds.
    scalar : ScalarSearchSpec or None
        The exact scalar search (``n_u == 1``); None: an active step is left to the caller.
    extra : tuple of casadi.Function
        Further functions the solver wants compiled into the same library (looked up by
        name with :meth:`NativeLibrary.function`).
    solver : NativeSolverSpec or None
        A structured native solver (closed forms, the exact QP, multi-start); it takes
        precedence over ``scalar``, which a closed form keeps as its fallback.
    """

    n_s: int
    n_u: int
    m: int
    psi: ca.Function
    psi_min: ca.Function
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    margin: float
    tol: float
    scalar: ScalarSearchSpec | None = None
    extra: tuple[ca.Function, ...] = ()
    solver: NativeSolverSpec | None = None

    def __post_init__(self) -> None:
        if len(self.lower) != self.n_u or len(self.upper) != self.n_u:
            raise InvalidInputError("FilterSpec: bounds must have n_u entries")
        if self.scalar is not None and self.n_u != 1:
            raise InvalidInputError("FilterSpec: the scalar search needs n_u == 1")
        if self.solver is not None:
            if self.solver.kind == "closed_form" and (self.n_u != 1 or self.scalar is None):
                raise InvalidInputError(
                    "FilterSpec: the closed form needs n_u == 1 and the scalar search as its "
                    "fallback")
            if self.solver.kind != "closed_form" and self.n_u < 2:
                raise InvalidInputError(f"FilterSpec: solver {self.solver.kind!r} needs "
                                        "n_u >= 2")


@dataclass(frozen=True, kw_only=True)
class StepSpec:
    """One controller step: predict, nominal input, shield (Steps 3-5) and Step 2.

    Attributes
    ----------
    filter : FilterSpec
        The shield; its state is the predicted state (``shield_state="predicted"``, the
        paper's controller) or ``[x, u(t-tau), ..., u(t-1)]`` (``"augmented"``, the
        existing method of Prop. 1).
    n_x : int
        Plant state dimension.
    horizon : int
        Prediction steps compiled into the predictor (0: the shield acts at ``x(t)``).
    chain : int
        Length of the Step-2 chain of initial inputs (the controller's delay).
    model : casadi.Function
        ``(x, u) -> f(x, u)``.
    nominal : casadi.Function or None
        ``x -> u_H``; None when the nominal runs in Python (the library then has no
        ``ds_step``).
    h_min : casadi.Function
        ``x -> min_i h_i(x)`` (for batched rollouts).
    levels_min : casadi.Function
        ``x -> min_i min_{j < r} psi_j^i(x, 0)``: ``x`` is in ``C_hat`` when ``>= 0``.
    shield_state : {"predicted", "augmented"}
    label : str
        Recorded in the library's signature (e.g. the controller mode).
    """

    filter: FilterSpec
    n_x: int
    horizon: int
    chain: int
    model: ca.Function
    nominal: ca.Function | None
    h_min: ca.Function
    levels_min: ca.Function
    shield_state: ShieldState = "predicted"
    label: str = "compensated"
    fast: FastSpec | None = None
    """The fast stage (``ds_fast_*``) compiled with the step: ``chain`` is ``tau_s +
    backup_chain`` (Step 2; ``tau_s``: the slots from an instant to the slot it commits),
    ``horizon`` its prediction steps (``tau_s``; 0 for the uncompensated controller, which
    commits ``tau`` slots ahead but acts at the measured state), ``nominal`` its policy."""
    vector: bool = False
    """Compile the batched calls of a vector environment (``ds_vector.c``:
    ``ds_predict_batch``) with the step."""

    def __post_init__(self) -> None:
        n_u = self.filter.n_u
        expected = self.n_x if self.shield_state == "predicted" else self.n_x + self.horizon * n_u
        if self.filter.n_s != expected:
            raise InvalidInputError(
                f"StepSpec: the shield's state has {self.filter.n_s} entries, expected "
                f"{expected} for shield_state={self.shield_state!r}")
        if self.fast is not None:
            tau_s = self.chain - self.fast.backup_chain
            if tau_s < 1 or self.horizon > tau_s:
                raise InvalidInputError(
                    f"StepSpec: a fast stage needs chain - backup_chain = tau_s >= 1 and "
                    f"horizon <= tau_s, got chain {self.chain}, backup_chain "
                    f"{self.fast.backup_chain}, horizon {self.horizon}")
            if self.shield_state == "augmented" and self.fast.backup_chain:
                raise InvalidInputError("StepSpec: the augmented shield state has no backup "
                                        "chain")
