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

__all__ = ["FilterSpec", "ScalarSearchSpec", "StepSpec"]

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
    """

    grid_points: int
    search_radius: float
    block: ca.Function | None = None
    block_size: int = 1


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

    def __post_init__(self) -> None:
        if len(self.lower) != self.n_u or len(self.upper) != self.n_u:
            raise InvalidInputError("FilterSpec: bounds must have n_u entries")
        if self.scalar is not None and self.n_u != 1:
            raise InvalidInputError("FilterSpec: the scalar search needs n_u == 1")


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
    """The fast stage (``ds_fast_*``) compiled with the step: ``horizon`` is its
    ``tau_s``, ``chain`` is ``tau_s + backup_chain`` (Step 2), ``nominal`` its policy."""

    def __post_init__(self) -> None:
        n_u = self.filter.n_u
        expected = self.n_x if self.shield_state == "predicted" else self.n_x + self.horizon * n_u
        if self.filter.n_s != expected:
            raise InvalidInputError(
                f"StepSpec: the shield's state has {self.filter.n_s} entries, expected "
                f"{expected} for shield_state={self.shield_state!r}")
