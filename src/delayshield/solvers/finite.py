"""Exact solver of eq. 21 over a finite set of candidate inputs (discrete action spaces).

When the plant accepts only finitely many inputs ``a_1, ..., a_N`` (a Gymnasium
``Discrete`` space, a bank of motion primitives, quantised actuators), eq. 21 becomes

    min_k ||a_k - u_H||   s.t.   min_i psi_r^i(x, a_k) >= margin,

which is solved exactly by evaluating ``psi_r`` of every barrier on every candidate in one
vectorised CasADi call (the candidates are constants of the generated function) and taking
the nearest permissive candidate; ties go to the smallest index.
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from .._casadi_lock import casadi_guarded
from .._fast import FastFunction
from ..errors import InvalidInputError
from .base import Projection

__all__ = ["FiniteInputSolver", "as_action_table"]

FloatArray = NDArray[np.float64]


def as_action_table(
    actions: Any, n_u: int, lower: FloatArray | None = None, upper: FloatArray | None = None
) -> FloatArray:
    """Validate candidate inputs as a finite ``(N, n_u)`` float array inside the input box.

    A 1-D sequence is read as ``N`` scalar inputs when ``n_u == 1``.
    """
    try:
        table = np.array(actions, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"actions must be an (N, {n_u}) array of inputs: {exc}") from None
    if table.ndim == 1 and n_u == 1:
        table = table.reshape(-1, 1)
    if table.ndim != 2 or table.shape[1] != n_u or table.shape[0] == 0:
        raise InvalidInputError(
            f"actions must be a non-empty (N, {n_u}) array of inputs, got shape {table.shape}"
        )
    if not np.isfinite(table).all():
        raise InvalidInputError("actions must be finite")
    if lower is not None and upper is not None:
        outside = np.flatnonzero(((table < lower) | (table > upper)).any(axis=1))
        if outside.size:
            raise InvalidInputError(
                f"actions {outside.tolist()} lie outside the input bounds "
                f"({lower.tolist()}, {upper.tolist()})"
            )
    return table


class FiniteInputSolver:
    """Nearest permissive input among finitely many candidates (exact, vectorised).

    Parameters
    ----------
    min_constraint : casadi.Function
        ``(x, u) -> min_i psi_r^i(x, u)`` (NaN mapped to ``-inf``), as built by
        :class:`~delayshield.Shield`.
    actions : (N, n_u) array_like
        The candidate inputs.
    margin : float
        Required ``min_i psi_r^i >= margin``.
    """

    name = "finite"

    @casadi_guarded
    def __init__(self, min_constraint: ca.Function, actions: Any, margin: float = 0.0) -> None:
        n_x, n_u = min_constraint.numel_in(0), min_constraint.numel_in(1)
        self.actions = as_action_table(actions, n_u)
        self.margin = float(margin)
        x = ca.SX.sym("x", n_x)
        n = self.actions.shape[0]
        values = min_constraint.map(n)(x, ca.DM(self.actions.T))
        self.function = ca.Function("psi_r_actions", [x], [ca.vec(values)], ["x"], ["psi"])
        """``x -> (N,)`` values ``min_i psi_r^i(x, a_k)`` of every candidate."""
        self._fast = FastFunction(self.function)

    def values(self, x: FloatArray) -> FloatArray:
        """``min_i psi_r^i(x, a_k)`` for every candidate ``k`` (one call; NaN -> -inf)."""
        out = self._fast(x)[0].copy()
        out[np.isnan(out)] = -math.inf
        return out

    def select(self, x: FloatArray, u_nominal: FloatArray) -> tuple[int, FloatArray]:
        """Index of the candidate to return, and the values of all candidates.

        The permissive candidate nearest to ``u_nominal`` (``u_nominal`` itself when it is
        a permissive candidate: distance 0), ties to the smallest index; when none is
        permissive, the candidate with the largest ``min_i psi_r^i``.
        """
        scores = self.values(x)
        permissive = scores >= self.margin
        if not permissive.any():
            return int(np.argmax(scores)), scores
        if self.actions.shape[1] == 1:
            dist = np.abs(self.actions[:, 0] - u_nominal[0])
        else:
            dist = np.sqrt(((self.actions - u_nominal) ** 2).sum(axis=1))
        dist[~permissive] = math.inf
        return int(np.argmin(dist)), scores  # the first minimum: ties to the smaller index

    def solve(self, x: FloatArray, u_nominal: FloatArray) -> Projection:
        """The candidate nearest to ``u_nominal`` with ``psi >= margin``; else the best one."""
        k, scores = self.select(x, u_nominal)
        return Projection(u=self.actions[k].copy(), psi=float(scores[k]),
                          found=bool(scores[k] >= self.margin), evaluations=scores.size)
