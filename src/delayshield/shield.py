"""The shield (Step 5, eqs. 20-21): keep ``u_H`` if permissive, else the nearest permissive one."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ._tracing import as_vector
from .barrier import HighOrderCBF
from .errors import InvalidInputError, ShieldInfeasible
from .solvers.base import ProjectionSolver
from .solvers.scalar import ScalarExactSolver

__all__ = ["Shield", "ShieldResult"]

InfeasiblePolicy = Literal["raise", "best_effort"]
_POLICIES = ("raise", "best_effort")
_SOLVERS = ("auto", "scalar")


@dataclass(frozen=True, kw_only=True)
class ShieldResult:
    """The shield's answer at one state.

    Attributes
    ----------
    u : (n_u,) ndarray
        The input to apply.
    u_nominal : (n_u,) ndarray
        The candidate ``u_H`` that was filtered.
    modified : bool
        True when ``u`` differs from ``u_H`` (the paper's ``SH = -1``).
    certified : bool
        True when ``psi_r(x, u) >= margin - tol`` was re-checked on the returned ``u`` and
        ``u`` lies inside the input bounds. Only a ``best_effort`` answer can be False.
    feasible : bool
        False when no permissive input was found (then ``certified`` is False as well).
    psi : float
        ``psi_r(x, u)`` of the returned input.
    """

    u: NDArray[np.float64]
    u_nominal: NDArray[np.float64]
    modified: bool
    certified: bool
    feasible: bool
    psi: float


class Shield:
    """Runtime safety filter for one :class:`HighOrderCBF` (eqs. 20-21).

    ``filter(x, u_H)`` returns ``u_H`` when ``psi_r(x, u_H) >= margin`` and ``u_H`` is
    inside the input bounds; otherwise the permissive input nearest to ``u_H``
    (``min ||u - u_H||`` s.t. ``psi_r(x, u) >= margin``, ``lb <= u <= ub``, eq. 21).
    Every answer is re-evaluated with ``psi_r`` before it is returned.

    Parameters
    ----------
    barrier : HighOrderCBF
        Barrier of the plant (the shield is evaluated at the predicted state under delay).
    solver : {"auto", "scalar"} or ProjectionSolver
        Back-end for eq. 21. ``"scalar"`` is the exact global search for one input;
        ``"auto"`` picks it when ``n_u == 1``. Any object with a ``solve(x, u_H)`` method
        returning a :class:`~delayshield.solvers.base.Projection` is accepted.
    on_infeasible : {"raise", "best_effort"}
        ``"raise"`` raises :class:`ShieldInfeasible` (carrying the state, the best input
        found and its ``psi_r``); ``"best_effort"`` returns the input with the largest
        ``psi_r`` found, flagged ``certified=False, feasible=False``.
    margin : float
        Robust margin ``delta >= 0``: inputs must satisfy ``psi_r >= delta``.
    tol : float
        Certification tolerance: a returned input is certified if ``psi_r >= margin - tol``.
    search_radius : float
        For unbounded inputs, the search covers ``u_H ± search_radius``; no permissive
        input within it counts as infeasible.
    grid_points : int
        Grid size of the scalar solver.

    Examples
    --------
    >>> from delayshield import Shield
    >>> from delayshield.systems import unicycle
    >>> system = unicycle.make_system()
    >>> shield = Shield(unicycle.make_barrier(system))
    >>> result = shield.filter([-1.3, 0.1, 0.0], [0.0])
    >>> result.modified, result.certified
    (True, True)
    """

    def __init__(
        self,
        barrier: HighOrderCBF,
        *,
        solver: str | ProjectionSolver = "auto",
        on_infeasible: InfeasiblePolicy = "raise",
        margin: float = 0.0,
        tol: float = 1e-9,
        search_radius: float = 100.0,
        grid_points: int = 2001,
    ) -> None:
        if not isinstance(barrier, HighOrderCBF):
            raise InvalidInputError(f"barrier must be a HighOrderCBF, got {type(barrier).__name__}")
        if on_infeasible not in _POLICIES:
            raise InvalidInputError(
                f"on_infeasible must be one of {_POLICIES}, got {on_infeasible!r}"
            )
        if not (isinstance(margin, (int, float)) and math.isfinite(margin) and margin >= 0):
            raise InvalidInputError(f"margin must be a finite number >= 0, got {margin!r}")
        if not (isinstance(tol, (int, float)) and math.isfinite(tol) and tol >= 0):
            raise InvalidInputError(f"tol must be a finite number >= 0, got {tol!r}")
        self.barrier = barrier
        self.system = barrier.system
        self.on_infeasible: InfeasiblePolicy = on_infeasible
        self.margin = float(margin)
        self.tol = float(tol)
        self._psi_r = barrier.psi_r_function
        self.solver = self._make_solver(solver, search_radius, grid_points)

    def _make_solver(
        self, solver: str | ProjectionSolver, search_radius: float, grid_points: int
    ) -> ProjectionSolver:
        if not isinstance(solver, str):
            if not callable(getattr(solver, "solve", None)):
                raise InvalidInputError("solver must be a name or an object with a solve() method")
            return solver
        if solver not in _SOLVERS:
            raise InvalidInputError(f"solver must be one of {_SOLVERS}, got {solver!r}")
        if self.system.n_u != 1:
            raise InvalidInputError(
                f"solver {solver!r}: the exact scalar solver needs n_u == 1, the system has "
                f"n_u = {self.system.n_u}"
            )
        return ScalarExactSolver(
            self._psi_r,
            float(self.system.lower_bounds[0]),
            float(self.system.upper_bounds[0]),
            margin=self.margin,
            search_radius=search_radius,
            grid_points=grid_points,
        )

    # ------------------------------------------------------------------ evaluation
    def psi(self, x: Any, u: Any) -> float:
        """``psi_r(x, u)``."""
        return float(self._psi_r(x, u))

    def _within_bounds(self, u: NDArray[np.float64]) -> bool:
        return bool(np.all(u >= self.system.lower_bounds) and np.all(u <= self.system.upper_bounds))

    def filter(self, x: Any, u_nominal: Any) -> ShieldResult:
        """Filter a candidate input ``u_H`` at state ``x`` (eq. 20).

        Parameters
        ----------
        x : (n_x,) array_like
            The state the permissive set is evaluated at (the predicted state
            ``xhat(t + tau)`` in the delay-compensated controller).
        u_nominal : (n_u,) array_like or float
            The candidate ``u_H``.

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
        xv = as_vector(x, self.system.n_x, "x")
        uh = as_vector(u_nominal, self.system.n_u, "u_nominal")
        psi_h = self.psi(xv, uh)
        if psi_h >= self.margin and self._within_bounds(uh):
            return ShieldResult(u=uh, u_nominal=uh, modified=False, certified=True,
                                feasible=True, psi=psi_h)
        projection = self.solver.solve(xv, uh)
        u = np.asarray(projection.u, dtype=float).reshape(self.system.n_u)
        psi = self.psi(xv, u) if np.all(np.isfinite(u)) else -math.inf
        certified = bool(
            projection.found and np.isfinite(psi) and psi >= self.margin - self.tol
            and self._within_bounds(u)
        )
        if certified:
            return ShieldResult(u=u, u_nominal=uh, modified=True, certified=True,
                                feasible=True, psi=psi)
        if self.on_infeasible == "raise":
            raise ShieldInfeasible(
                f"no permissive input (psi_r >= {self.margin}) found at state {xv.tolist()} for "
                f"u_H = {uh.tolist()}; best input {u.tolist()} has psi_r = {psi:.6g}",
                state=xv, best_input=u, psi=psi,
            )
        return ShieldResult(u=u, u_nominal=uh, modified=True, certified=False, feasible=False,
                            psi=psi)
