"""The interface every projection back-end implements (eq. 21)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

__all__ = ["Projection", "ProjectionSolver"]


@dataclass(frozen=True, kw_only=True)
class Projection:
    """What a back-end found for ``min ||u - u_H||`` s.t. ``psi_r(x, u) >= margin``, bounds.

    Attributes
    ----------
    u : (n_u,) ndarray
        The nearest permissive input found, or (when ``found`` is False) the input with
        the largest ``psi_r`` found.
    psi : float
        ``psi_r(x, u)`` as evaluated by the back-end.
    found : bool
        Whether ``u`` satisfies the constraint according to the back-end. The shield
        re-checks this independently before trusting it.
    evaluations : int
        Number of ``psi_r`` evaluations spent (grid points count individually).
    """

    u: NDArray[np.float64]
    psi: float
    found: bool
    evaluations: int = 0


class ProjectionSolver(Protocol):
    """A back-end that solves eq. 21 at one state: what :class:`~delayshield.shield.Shield`
    calls.

    Required: :meth:`solve`. Optional hooks, each looked up on the object and called only
    if present:

    * ``configure(margin=...)``: the shield tells a solver object it did not build the
      margin ``delta`` it enforces (answers must have ``min_i psi_r^i >= delta``);
    * ``reset()``: forget warm starts and seeds (start of a closed loop);
    * ``warm_up()``: build what the first active step would build (Python path only);
    * ``maximize_margin(x, start) -> Projection``: the input maximising ``min_i psi_r^i``
      (``best_effort`` policy);
    * ``get_state()`` / ``set_state(state)``: the memory between solves (lockstep rollouts);
    * ``native_search() -> ScalarSearchSpec | None``: settings of an exact scalar search the
      compiled filter runs natively, step for step like this solver;
    * ``native_functions() -> tuple[casadi.Function, ...]`` and ``attach_native(call)``:
      CasADi functions to compile into the shield's library, and the hook to use them.

    Whatever a solver claims, the shield re-certifies every answer.
    """

    name: str

    def solve(self, x: NDArray[np.float64], u_nominal: NDArray[np.float64]) -> Projection:
        """Nearest input to ``u_nominal`` with ``psi_r(x, u) >= margin`` inside the bounds."""
        ...
