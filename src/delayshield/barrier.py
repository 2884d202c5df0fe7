"""Discrete-time high-order control barrier functions (paper, Section 2, eqs. 3-7)."""

from __future__ import annotations

import numbers
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import casadi as ca
import numpy as np

from ._tracing import FloatArray, as_nonnegative_int, as_vector, trace
from .classk import ClassKFunction, as_class_k
from .errors import InvalidInputError, RelativeDegreeError
from .system import DiscreteSystem

__all__ = ["HighOrderCBF", "relative_degree"]


def _sample_points(
    system: DiscreteSystem, n: int, seed: int, sample_states: Any | None
) -> tuple[FloatArray, FloatArray]:
    """States and inputs at which structural dependencies are confirmed numerically."""
    rng = np.random.default_rng(seed)
    if sample_states is not None:
        xs = np.atleast_2d(np.asarray(sample_states, dtype=float))
        if xs.shape[1] != system.n_x:
            raise InvalidInputError(
                f"sample_states must have shape (k, {system.n_x}), got {np.shape(sample_states)}"
            )
        n = xs.shape[0]
    else:
        scales = np.repeat([0.5, 2.0, 5.0], -(-n // 3))[:n, None]
        xs = rng.standard_normal((n, system.n_x)) * scales
    lb, ub = system.lower_bounds, system.upper_bounds
    us = rng.standard_normal((n, system.n_u)) * 2.0
    finite = np.isfinite(lb) & np.isfinite(ub)
    us[:, finite] = rng.uniform(lb[finite], ub[finite], size=(n, int(finite.sum())))
    us = np.clip(us, lb, ub)
    return xs, us


def relative_degree(
    system: DiscreteSystem,
    h_expr: ca.SX,
    *,
    max_degree: int | None = None,
    n_samples: int = 48,
    seed: int = 0,
    sample_states: Any | None = None,
    tol: float = 1e-10,
) -> int:
    """Relative degree of ``h`` with respect to ``system`` (paper, Section 2, conditions 1-2).

    ``r`` is the smallest ``r >= 1`` with ``d/du [h(fbar^{r-1}(f(x, u)))] != 0`` while the
    same derivative vanishes identically for every smaller index. Each candidate is
    tested structurally (CasADi's sparsity-based ``depends_on``); a structural dependency
    is then confirmed numerically on sample points, so that expressions such as
    ``sin(u)**2 + cos(u)**2`` that depend on ``u`` only formally do not count.

    Parameters
    ----------
    system : DiscreteSystem
    h_expr : casadi.SX
        ``h`` as an expression of ``system.x_sym``.
    max_degree : int, optional
        Largest degree searched; default ``system.n_x`` (the bound for linear systems)
        plus 2.
    n_samples, seed, sample_states
        Where the numeric confirmation evaluates the Jacobian.
    tol : float
        A Jacobian entry counts as nonzero above ``tol * (1 + |h|)``.

    Raises
    ------
    RelativeDegreeError
        If no finite relative degree up to ``max_degree`` exists.
    """
    if not isinstance(system, DiscreteSystem):
        raise InvalidInputError(f"system must be a DiscreteSystem, got {type(system).__name__}")
    if not isinstance(h_expr, ca.SX) or h_expr.numel() != 1:
        raise InvalidInputError("h_expr must be a scalar casadi.SX expression of system.x_sym")
    if isinstance(n_samples, bool) or not isinstance(n_samples, numbers.Integral) or (
        n_samples < 1
    ):
        raise InvalidInputError(f"n_samples must be a positive integer, got {n_samples!r}")
    x, u = system.x_sym, system.u_sym
    limit = system.n_x + 2 if max_degree is None else as_nonnegative_int(max_degree, "max_degree")
    h_fun = ca.Function("h", [x], [h_expr])
    zero_u = ca.SX.zeros(system.n_u)
    xs, us = _sample_points(system, n_samples, seed, sample_states)
    z = system.symbolic(x, u)
    for j in range(limit):
        expr = h_fun(z)
        if ca.depends_on(expr, u):
            jac = ca.Function("dh_du", [x, u], [ca.jacobian(expr, u), expr])
            jm = jac.map(xs.shape[0])
            jac_out, h_out = jm(xs.T, us.T)
            # the map stacks the (1, n_u) Jacobians side by side: one row per sample
            jvals = np.asarray(jac_out, dtype=float).reshape(xs.shape[0], system.n_u)
            hvals = np.asarray(h_out, dtype=float).reshape(-1)
            finite = np.isfinite(jvals).all(axis=1) & np.isfinite(hvals)
            if not finite.any():
                raise RelativeDegreeError(
                    "could not confirm the relative degree numerically: d/du h(fbar^"
                    f"{j}(f(x, u))) is not finite at any sample point; pass sample_states "
                    "inside the domain of f and h"
                )
            scale = tol * (1.0 + np.abs(hvals[finite]))
            if np.any(np.abs(jvals[finite]) > scale[:, None]):
                return j + 1
        z = system.symbolic(z, zero_u)
    raise RelativeDegreeError(
        f"h has no finite relative degree <= {limit} with respect to {system.name}: "
        "h(fbar^j(f(x, u))) does not depend on u for any j < "
        f"{limit} (no input chain reaches h)"
    )


class HighOrderCBF:
    """Discrete-time high-order control barrier function (paper, eqs. 3-7).

    Builds ``psi_0 = h`` and, for ``j = 1..r`` (eq. 3),
    ``psi_j(x, u) = psi_{j-1}(f(x, u), 0) - psi_{j-1}(x, 0) + alpha_j(psi_{j-1}(x, 0))``,
    the sets ``C_j = {x | psi_j(x, 0) >= 0}`` (eq. 4), ``C_hat`` = their intersection for
    ``j < r`` (eq. 5) and the permissive inputs ``K(x) = {u | psi_r(x, u) >= 0}`` (eq. 7).

    Parameters
    ----------
    system : DiscreteSystem
        The plant (or an augmented system from :func:`~delayshield.delay.augment`).
    h : callable
        ``h(x) -> float`` defining the safe set ``C = {h >= 0}`` (eq. 2), traced once.
    alphas : sequence
        ``r`` extended class-K functions (:class:`~delayshield.classk.Linear`,
        :class:`~delayshield.classk.Tanh`, :class:`~delayshield.classk.Custom`, a float ``a``
        meaning ``Linear(a)``, or a callable), one per order.
    max_relative_degree : int, optional
        Search bound for the relative degree (default ``n_x + 2``).
    sample_states : (k, n_x) array_like, optional
        Points for the numeric confirmation of the relative degree.
    name : str, optional
        Label for messages.

    Attributes
    ----------
    relative_degree : int
        ``r`` of the paper's conditions 1-2.
    alphas : tuple of ClassKFunction
    psi_functions : tuple of casadi.Function
        ``psi_functions[j](x, u)`` for ``j = 0..r``.

    Raises
    ------
    RelativeDegreeError
        ``h`` has no finite relative degree, or ``len(alphas) != r``.
    NotClassKError
        An alpha is not an extended class-K function with ``alpha(l) <= l``.

    Examples
    --------
    >>> from delayshield.systems import unicycle
    >>> system = unicycle.make_system()
    >>> cbf = unicycle.make_barrier(system)
    >>> cbf.relative_degree
    2
    >>> bool(cbf.in_safe_set(unicycle.X0))
    True
    """

    def __init__(
        self,
        system: DiscreteSystem,
        h: Callable[[Any], Any],
        alphas: Sequence[ClassKFunction | float | Callable[[Any], Any]],
        *,
        max_relative_degree: int | None = None,
        sample_states: Any | None = None,
        name: str | None = None,
    ) -> None:
        if not isinstance(system, DiscreteSystem):
            raise InvalidInputError(
                f"system must be a DiscreteSystem, got {type(system).__name__}"
            )
        self.system = system
        self.name = name or "h"
        x, u = system.x_sym, system.u_sym
        if isinstance(h, ca.Function):
            if h.n_in() != 1 or h.numel_in(0) != system.n_x or h.numel_out(0) != 1:
                raise InvalidInputError(
                    f"h as a casadi.Function must map ({system.n_x},) to a scalar, got "
                    f"{h.n_in()} input(s) of size {h.numel_in(0)} and output size "
                    f"{h.numel_out(0)}"
                )
            h_expr = h(x)
        else:
            h_expr = trace(h, [x], 1, "h(x)")
        self.h_expr: ca.SX = h_expr
        self.h_function = ca.Function("h", [x], [h_expr], ["x"], ["h"])
        self.relative_degree = relative_degree(
            system, h_expr, max_degree=max_relative_degree, sample_states=sample_states
        )
        given: Any = alphas
        if isinstance(given, (ClassKFunction, numbers.Real)) or callable(given):
            given = [given]
        if given is None or isinstance(given, (str, bytes)) or not isinstance(given, Iterable):
            raise InvalidInputError(
                f"alphas must be a sequence of class-K functions or gains, got {alphas!r}"
            )
        alphas = list(given)
        r = self.relative_degree
        if len(alphas) != r:
            raise RelativeDegreeError(
                f"h has relative degree {r} with respect to {system.name}, so exactly {r} "
                f"class-K function{'s' if r != 1 else ''} (alphas) are needed; got {len(alphas)}"
            )
        self.alphas: tuple[ClassKFunction, ...] = tuple(
            as_class_k(a, j + 1) for j, a in enumerate(alphas)
        )
        for a in self.alphas:
            a.validate()
        zero_u = ca.DM.zeros(system.n_u)
        fxu = system.symbolic(x, u)
        psi_exprs = [h_expr]
        psi_funs = [ca.Function("psi_0", [x, u], [h_expr], ["x", "u"], ["psi"])]
        for j, alpha in enumerate(self.alphas, start=1):
            prev = psi_funs[-1]
            at_x = prev(x, zero_u)
            expr = prev(fxu, zero_u) - at_x + alpha(at_x)
            psi_exprs.append(expr)
            psi_funs.append(ca.Function(f"psi_{j}", [x, u], [expr], ["x", "u"], ["psi"]))
        self.psi_exprs: tuple[ca.SX, ...] = tuple(psi_exprs)
        self.psi_functions: tuple[ca.Function, ...] = tuple(psi_funs)
        lower = ca.vertcat(*[psi_funs[j](x, zero_u) for j in range(r)])
        self._levels = ca.Function("c_hat_levels", [x], [lower], ["x"], ["psi"])

    # ------------------------------------------------------------------ evaluation
    @property
    def psi_r_function(self) -> ca.Function:
        """``psi_r(x, u)`` as a CasADi function (the permissive test of eq. 7)."""
        return self.psi_functions[-1]

    def h(self, x: Any) -> float:
        """``h(x)``."""
        return float(self.h_function(as_vector(x, self.system.n_x, "x")))

    def psi(self, j: int, x: Any, u: Any = None) -> float:
        """``psi_j(x, u)`` of eq. 3 (``u`` defaults to zero; it matters only for ``j = r``).

        Raises
        ------
        InvalidInputError
            If ``j`` is not in ``0..r`` or ``x``/``u`` have the wrong shape or are not finite.
        """
        r = self.relative_degree
        if isinstance(j, bool) or not isinstance(j, (int, np.integer)) or not 0 <= j <= r:
            raise InvalidInputError(f"j must be an integer in 0..{r}, got {j!r}")
        xv = as_vector(x, self.system.n_x, "x")
        uv = np.zeros(self.system.n_u) if u is None else as_vector(u, self.system.n_u, "u")
        return float(self.psi_functions[int(j)](xv, uv))

    def levels(self, x: Any) -> FloatArray:
        """``[psi_0(x, 0), ..., psi_{r-1}(x, 0)]``: membership margins of ``C_0..C_{r-1}``."""
        return np.asarray(self._levels(as_vector(x, self.system.n_x, "x")), dtype=float).reshape(-1)

    def in_set(self, j: int, x: Any, tol: float = 0.0) -> bool:
        """``x in C_j`` (eq. 4), i.e. ``psi_j(x, 0) >= -tol``, for ``j < r``."""
        r = self.relative_degree
        if isinstance(j, bool) or not isinstance(j, (int, np.integer)) or not 0 <= j < r:
            raise InvalidInputError(f"C_j is defined for integer j in 0..{r - 1}, got {j!r}")
        return bool(self.levels(x)[j] >= -tol)

    def in_safe_set(self, x: Any, tol: float = 0.0) -> bool:
        """``x in C_hat`` (eq. 5): ``psi_j(x, 0) >= -tol`` for every ``j < r``."""
        return bool(np.all(self.levels(x) >= -tol))

    def is_permissive(self, x: Any, u: Any, tol: float = 0.0) -> bool:
        """``u in K_psi_r(x)`` (eq. 7): ``psi_r(x, u) >= -tol``."""
        return self.psi(self.relative_degree, x, u) >= -tol

    def __repr__(self) -> str:
        return (
            f"HighOrderCBF(name={self.name!r}, system={self.system.name!r}, "
            f"relative_degree={self.relative_degree}, alphas={list(self.alphas)})"
        )
