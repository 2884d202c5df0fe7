"""Model error over the prediction horizon, and the sound robust margin it calls for.

The plant is ``x(t+1) = f(x(t), v(t)) + d(t)`` with the model ``f``, the applied input
``v(t) = u(t - tau)`` and a disturbance in the box ``W = {|d_i| <= w_i}``.
:func:`robust_margin` returns the shield margin ``delta`` for which the compensated
controller keeps the plant in the tightened set ``C_hat(c) = {psi_j(x, 0) >= c_j, j < r}``
(inside ``C``) for every such disturbance, for as long as inputs with
``psi_r(xhat(t+tau), u) >= delta`` exist (the derivation is in the documentation's
*Robustness* page, "The sound margin: derivation"):

* every level ``j < r`` gets a threshold, ``c_0 = 0`` and
  ``c_{j+1} = alpha_{j+1}(c_j) + beta_j + gamma_j`` (linear or tanh alphas; for other
  alphas ``c_j - m`` with ``m`` a proven lower bound of ``l - alpha(l)`` over the levels
  ``l >= c_j`` of the region), where ``beta_j`` bounds the one-step loss of ``psi_j(., 0)`` to
  the disturbance and ``gamma_j`` its loss to the input (zero at the structural relative
  degree, see ``HighOrderCBF(relative_degree=...)``);
* the prediction error ``x(t+k) - xhat(t+k)`` lies in a zonotope tube ``E_k``
  (:func:`error_tube`), and ``Delta_tau`` bounds the drop of ``psi_r`` over it;
* ``delta = c_r + Delta_tau``.

Each bound only covers drops that *start* near the boundary of its level set (Lemma 1 of
the derivation): a branch and bound over the region discards boxes where the level is
surely large, which is what keeps the margin tight.

What is proven and what is estimated
------------------------------------
* ``method="interval"`` (default): every supremum is an interval enclosure
  (:mod:`delayshield.interval`, outward rounding) of the traced CasADi graph over boxes
  covering the region: the margin is a theorem for the region, the input box and ``W``,
  provided the states the plant visits and the model predicts stay in the region. Give
  the :class:`RobustMargin` itself to the shield (``Shield(margin=m)``) and the loop
  checks those hypotheses (:class:`RegionMonitor`): the start in ``C_hat(c)``, the region
  and input box at every step, the disturbance it observes against ``W``.
* ``method="sampled"``: the same quantities at sampled points of the region, times
  ``safety_factor``: an **estimate** (``RobustMargin.estimated``), kept for models whose
  graphs have no interval extension (external calls).
* ``w`` from :func:`estimate_model_error` is the largest residual in logged data: an
  estimate too; its held-out check only detects a clearly too small ``w``.

Norms
-----
The disturbance set is a box. A scalar ``w`` bounds every component (max norm); a vector
``w`` gives per-component bounds, the tightest description; ``scale=s`` turns a scalar into
the box ``w s``; ``norm=1`` or ``norm=2`` balls of radius ``w`` are covered by the box of
half-width ``w``. :func:`prediction_error_bound` keeps the classical norm recursion
``e_k = L e_{k-1} + w`` with a proven (``"interval"``) or sampled ``L``.
"""

from __future__ import annotations

import math
import numbers
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ._casadi_lock import CASADI_LOCK
from ._tracing import as_nonnegative_int
from .barrier import HighOrderCBF
from .classk import ClassKFunction, Linear, Tanh
from .delay import CERTIFICATION_TOL
from .errors import InvalidInputError
from .interval import (
    IntervalFunction,
    UnsupportedOperationError,
    box_split,
    infimum_1d,
    minmax_as_abs,
)
from .system import DiscreteSystem

__all__ = [
    "BarrierMargin",
    "ErrorTube",
    "ModelErrorEstimate",
    "ModelErrorWarning",
    "PredictionErrorBound",
    "RegionMonitor",
    "RobustMargin",
    "as_box",
    "error_recursion",
    "error_tube",
    "estimate_model_error",
    "input_box",
    "lipschitz_bound",
    "lipschitz_estimate",
    "prediction_error_bound",
    "robust_margin",
]

FloatArray = NDArray[np.float64]
Method = Literal["interval", "sampled"]
METHODS = ("interval", "sampled")
_CHUNK = 4096
_MAX_CORNERS = 4096
_EPS = float(np.finfo(float).eps)
_BOOKKEEPING = 1e-12
"""Final relative inflation of the margin: covers the rounding of the floating-point
bookkeeping (sums and products of the enclosures' bounds, a few thousand operations at
most, each off by at most ``eps / 2`` relative)."""
DEFAULT_MAX_BOXES = 20000
"""Boxes the branch and bound of :func:`robust_margin` may use per bound."""


class ModelErrorWarning(UserWarning):
    """The held-out residuals of :func:`estimate_model_error` exceed the fitted ``w``."""


# --------------------------------------------------------------------------- validation
def _norm_order(norm: Any) -> float:
    if isinstance(norm, bool) or norm not in (1, 2, np.inf, math.inf, "inf"):
        raise InvalidInputError(f"norm must be 1, 2 or np.inf, got {norm!r}")
    return math.inf if norm in (np.inf, "inf") else float(norm)


def _dual(order: float) -> float:
    return {1.0: math.inf, 2.0: 2.0, math.inf: 1.0}[order]


def _method(method: Any) -> Method:
    if method not in METHODS:
        raise InvalidInputError(f"method must be one of {METHODS}, got {method!r}")
    return method


def _vector_norm(v: FloatArray, order: float) -> FloatArray:
    """Norms of the rows of ``v`` (shape ``(N, n)``)."""
    return np.asarray(np.linalg.norm(v, ord=order, axis=-1), dtype=float)


def _matrix_norms(jac: FloatArray, order: float) -> FloatArray:
    """Induced norms of a stack of matrices ``(N, m, n)``."""
    if order == math.inf:
        return np.abs(jac).sum(axis=2).max(axis=1)
    if order == 1.0:
        return np.abs(jac).sum(axis=1).max(axis=1)
    return np.asarray(np.linalg.norm(jac, ord=2, axis=(1, 2)), dtype=float)


def _positive_number(value: Any, name: str, *, allow_zero: bool = True) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InvalidInputError(f"{name} must be a real number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise InvalidInputError(f"{name} must be a finite number {bound}, got {value!r}")
    return v


def as_box(box: Any, n: int, name: str) -> tuple[FloatArray, FloatArray]:
    """Validate ``(low, high)`` (scalars or ``(n,)`` arrays) as a finite box ``low <= high``."""
    try:
        low, high = box
        lo = np.broadcast_to(np.asarray(low, dtype=float), (n,)).copy()
        hi = np.broadcast_to(np.asarray(high, dtype=float), (n,)).copy()
    except (TypeError, ValueError):
        raise InvalidInputError(
            f"{name} must be a pair (low, high) of scalars or ({n},) arrays, got {box!r}"
        ) from None
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise InvalidInputError(f"{name} must be finite, got low={lo}, high={hi}")
    if np.any(lo > hi):
        raise InvalidInputError(f"{name} needs low <= high, got low={lo}, high={hi}")
    return lo, hi


def input_box(system: DiscreteSystem, input_region: Any) -> tuple[FloatArray, FloatArray]:
    """The inputs a check searches: ``input_region`` (a box), else the system's input bounds,
    which must then be finite."""
    if input_region is not None:
        return as_box(input_region, system.n_u, "input_region")
    lo, hi = system.input_bounds
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise InvalidInputError(
            f"{system.name} has unbounded inputs (bounds {lo.tolist()}, {hi.tolist()}); pass "
            "input_region=(low, high), the inputs the shield may apply"
        )
    return lo, hi


def _system(system: Any) -> DiscreteSystem:
    if not isinstance(system, DiscreteSystem):
        raise InvalidInputError(f"system must be a DiscreteSystem, got {type(system).__name__}")
    return system


def _scale(scale: Any, n_x: int) -> FloatArray | None:
    """``scale`` validated as a positive finite ``(n_x,)`` vector (or ``None``)."""
    if scale is None:
        return None
    try:
        arr = np.broadcast_to(np.asarray(scale, dtype=float), (n_x,)).copy()
    except (TypeError, ValueError):
        raise InvalidInputError(
            f"scale must be a positive number or a ({n_x},) array, got {scale!r}") from None
    if not (np.isfinite(arr).all() and np.all(arr > 0)):
        raise InvalidInputError(f"scale must be positive and finite, got {arr.tolist()}")
    return arr


def _w_array(w: Any, n_x: int) -> FloatArray | float:
    """``w`` as a number or a ``(n_x,)`` vector of per-component bounds, validated."""
    if isinstance(w, bool):
        raise InvalidInputError(f"w must be a number or an array, got {w!r}")
    try:
        arr = np.asarray(w, dtype=float)
    except (TypeError, ValueError):
        raise InvalidInputError(f"w must be a number or an array, got {w!r}") from None
    if arr.ndim == 0:
        return _positive_number(float(arr), "w")
    if arr.shape != (n_x,) or not np.isfinite(arr).all() or np.any(arr < 0):
        raise InvalidInputError(
            f"w must be a number >= 0 or a ({n_x},) array of per-component bounds >= 0, "
            f"got {w!r}"
        )
    return arr.copy()


def _w_norm(w: Any, n_x: int, order: float, scale: FloatArray | None = None) -> float:
    """``w`` as a bound in the chosen norm: a scalar as is, a per-component vector via its norm
    (of ``w / scale`` for a scaled norm)."""
    arr = _w_array(w, n_x)
    if isinstance(arr, float):
        return arr
    return float(np.linalg.norm(arr if scale is None else arr / scale, ord=order))


def _w_box(w: Any, n_x: int, scale: FloatArray | None) -> FloatArray:
    """The half-widths of the disturbance box ``W``: a vector as is; a scalar ``w`` bounds
    every component (``w * scale`` for a scaled norm; a 1- or 2-norm ball of radius ``w``
    lies in the box of half-width ``w``)."""
    arr = _w_array(w, n_x)
    if isinstance(arr, float):
        return np.full(n_x, arr) * (1.0 if scale is None else scale)
    return arr


def _samples(lo: FloatArray, hi: FloatArray, n: int, rng: np.random.Generator) -> FloatArray:
    """Uniform samples of the box plus its centre and, if there are few, its corners."""
    dim = lo.shape[0]
    points = [rng.uniform(lo, hi, size=(n, dim)), ((lo + hi) / 2)[None, :]]
    if 2**dim <= _MAX_CORNERS:
        bits = (np.arange(2**dim)[:, None] >> np.arange(dim)[None, :]) & 1
        points.append(np.where(bits == 1, hi, lo))
    return np.vstack(points)


def _up(x: Any) -> Any:
    """One ulp up; an exact zero stays zero (the bounds rounded with it are sums of
    nonnegative products, zero only when every term is)."""
    return np.where(np.asarray(x) == 0.0, 0.0, np.nextafter(x, math.inf))


def _mag(lo: FloatArray, hi: FloatArray) -> FloatArray:
    """``max(|lo|, |hi|)``: the largest magnitude in ``[lo, hi]``."""
    return np.maximum(np.abs(lo), np.abs(hi))


def _mid_rad(lo: FloatArray, hi: FloatArray) -> tuple[FloatArray, FloatArray]:
    """A centre and a radius (rounded up) with ``[lo, hi] inside [c - r, c + r]``."""
    c = 0.5 * lo + 0.5 * hi
    c = np.where(np.isfinite(c), c, 0.0)
    return c, _up(np.maximum(hi - c, c - lo))


def _radius_about(c: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """A radius (rounded up) with ``[lo, hi] inside [c - r, c + r]`` for the given centre."""
    return np.asarray(_up(np.maximum(hi - c, c - lo)), dtype=float)


def _continuous(expr: ca.SX, syms: Sequence[ca.SX], what: str) -> ca.SX:
    """``expr`` prepared for mean-value bounds: refused if its graph may jump, with every
    ``fmin``/``fmax`` written through ``fabs`` (the same real function, whose derivative
    encloses to ``[-1, 1]`` at a kink instead of the whole line)."""
    fn = ca.Function("g", list(syms), [expr])
    jumps = IntervalFunction(fn).discontinuous_ops
    if jumps:
        raise UnsupportedOperationError(
            f"{what} has operations that may jump ({', '.join(sorted(jumps))}): the "
            "mean-value bounds of method='interval' need a continuous function (write "
            "saturations with np.minimum/np.maximum, which are continuous), or use "
            "method='sampled' (an estimate)")
    return minmax_as_abs(fn)(*syms)


def _smooth_gradient(grad: ca.SX, syms: Sequence[ca.SX]) -> bool:
    """Whether the gradient graph has no jumps, so that its Hessian bounds its variation
    (``sign`` or a comparison in it, from ``fabs``/``fmin``/``fmax``, differentiates to 0)."""
    return not IntervalFunction(ca.Function("grad", list(syms), [grad])).discontinuous_ops


# --------------------------------------------------------------------------- Lipschitz
def lipschitz_estimate(
    expr: ca.SX,
    x: ca.SX,
    u: ca.SX,
    region: Any,
    input_region: Any,
    *,
    norm: Any = np.inf,
    samples: int = 4096,
    seed: int = 0,
    scale: Any = None,
) -> tuple[float, FloatArray, FloatArray]:
    """Sampled maximum of the induced norm of ``d expr / dx`` over a state box x input box.

    For a vector ``expr`` the induced matrix norm of its Jacobian is used; for a scalar, the
    dual norm of its gradient (so that ``|g(x) - g(y)| <= L ||x - y||`` in the norm
    ``norm``). This is an **estimate** of the Lipschitz constant (a lower bound of the true
    supremum), not a bound: :func:`lipschitz_bound` is the proven one.

    Parameters
    ----------
    expr : casadi.SX
        Expression in the symbols ``x`` and ``u``.
    x, u : casadi.SX
        The state and input symbols.
    region : (low, high)
        State box, ``(n_x,)`` arrays or scalars.
    input_region : (low, high)
        Input box, ``(n_u,)`` arrays or scalars.
    norm : {1, 2, np.inf}
        The norm on states.
    samples : int
        Number of uniform samples (the box corners, when ``2^(n_x + n_u) <= 4096``, and
        the centre are added).
    seed : int
        Seed of the sampler.
    scale : (n_x,) array_like, optional
        States measured in ``||x / scale||``: the Jacobian ``J`` of a vector ``expr`` of
        ``n_x`` entries becomes ``S^-1 J S``, the gradient ``g`` of a scalar ``g S``
        (``S = diag(scale)``).

    Returns
    -------
    lipschitz : float
        The largest norm found (no safety factor).
    state, input : ndarray
        Where it was found.
    """
    with CASADI_LOCK:
        order = _norm_order(norm)
        n_x, n_u = x.numel(), u.numel()
        xlo, xhi = as_box(region, n_x, "region")
        ulo, uhi = as_box(input_region, n_u, "input_region")
        samples = as_nonnegative_int(samples, "samples", allow_zero=False)
        s = _scale(scale, n_x)
        _check_scaled_expr(expr, n_x, s)
        rng = np.random.default_rng(seed)
        points = _samples(np.concatenate([xlo, ulo]), np.concatenate([xhi, uhi]), samples, rng)
        jac = ca.Function("lipschitz_jac", [x, u], [ca.jacobian(expr, x)])
        rows = expr.numel()
        values = np.empty(points.shape[0])
        for start in range(0, points.shape[0], _CHUNK):
            chunk = points[start:start + _CHUNK]
            k = chunk.shape[0]
            out = np.asarray(jac.map(k)(chunk[:, :n_x].T, chunk[:, n_x:].T), dtype=float)
            stack = out.reshape(rows, k, n_x).transpose(1, 0, 2)
            values[start:start + k] = _induced(stack, order, s)
        if not np.isfinite(values).all():
            bad = points[int(np.argmax(~np.isfinite(values)))]
            raise InvalidInputError(
                f"the Jacobian is not finite at state {bad[:n_x].tolist()}, input "
                f"{bad[n_x:].tolist()} of the region; shrink the region"
            )
        where = int(np.argmax(values))
        return float(values[where]), points[where, :n_x].copy(), points[where, n_x:].copy()


def _check_scaled_expr(expr: ca.SX, n_x: int, s: FloatArray | None) -> None:
    if s is not None and expr.numel() not in (1, n_x):
        raise InvalidInputError(
            f"a scaled norm needs a scalar expression or one of {n_x} entries (the state), "
            f"got {expr.numel()}")


def _induced(stack: FloatArray, order: float, s: FloatArray | None) -> FloatArray:
    """Induced (or dual, for one row) norms of ``(N, rows, n_x)`` Jacobians, scaled."""
    if s is not None:
        stack = stack * s[None, None, :]
        if stack.shape[1] != 1:
            stack = stack / s[None, :, None]
    if stack.shape[1] == 1:
        return _vector_norm(stack[:, 0, :], _dual(order))
    return _matrix_norms(stack, order)


def lipschitz_bound(
    expr: ca.SX,
    x: ca.SX,
    u: ca.SX,
    region: Any,
    input_region: Any,
    *,
    norm: Any = np.inf,
    scale: Any = None,
    max_boxes: int = 256,
) -> float:
    """A proven Lipschitz constant of ``expr`` in ``x`` over a state box x input box.

    The Jacobian ``d expr / dx`` is enclosed by interval arithmetic
    (:class:`~delayshield.interval.IntervalFunction`) over a uniform subdivision of the
    box into at most ``max_boxes`` boxes; the induced norm of the entrywise magnitude
    ``|J| <= M`` bounds ``||J||`` for the 1, 2 and max norms, so the largest such norm over
    the boxes is a Lipschitz constant on the (convex) box: ``|g(x) - g(y)| <= L ||x - y||``
    (a vector ``expr``: ``||g(x) - g(y)|| <= L ||x - y||``).

    Parameters
    ----------
    expr, x, u, region, input_region, norm, scale
        As for :func:`lipschitz_estimate`.
    max_boxes : int
        Size of the subdivision (a tighter bound with more boxes).

    Returns
    -------
    float

    Raises
    ------
    InvalidInputError
        Malformed arguments, or an enclosure that is not finite (a pole in the region).
    UnsupportedOperationError
        An operation without an interval extension.

    Examples
    --------
    >>> import casadi as ca, numpy as np
    >>> from delayshield.robust import lipschitz_bound
    >>> x, u = ca.SX.sym("x"), ca.SX.sym("u")
    >>> L = lipschitz_bound(x + 0.2 * ca.sin(x) + u, x, u, (-1.0, 1.0), (-1.0, 1.0))
    >>> 1.2 <= L <= 1.2 * (1 + 1e-11)      # 1 + 0.2 cos(0)
    True
    """
    with CASADI_LOCK:
        order = _norm_order(norm)
        n_x, n_u = x.numel(), u.numel()
        xlo, xhi = as_box(region, n_x, "region")
        ulo, uhi = as_box(input_region, n_u, "input_region")
        s = _scale(scale, n_x)
        _check_scaled_expr(expr, n_x, s)
        max_boxes = as_nonnegative_int(max_boxes, "max_boxes", allow_zero=False)
        smooth = _continuous(expr, [x, u], "the expression")
        jac = IntervalFunction(ca.Function("lipschitz_jac", [x, u], [ca.jacobian(smooth, x)]))
        lo, hi = _grid(np.concatenate([xlo, ulo]), np.concatenate([xhi, uhi]), max_boxes)
        (jl,), (jh,) = jac([lo[:, :n_x], lo[:, n_x:]], [hi[:, :n_x], hi[:, n_x:]])
        values = _induced(_mag(jl, jh), order, s)
        if not np.isfinite(values).all():
            raise InvalidInputError(
                "the Jacobian's enclosure is not finite on the region (a pole or a division by "
                "zero?); shrink the region")
        return float(_up(values.max() * (1 + _BOOKKEEPING)))


def _grid(lo: FloatArray, hi: FloatArray, max_boxes: int) -> tuple[FloatArray, FloatArray]:
    """A uniform subdivision of ``[lo, hi]`` into at most ``max_boxes`` boxes (only the sides
    of nonzero width are cut)."""
    wide = hi > lo
    k = int(wide.sum())
    per = max(1, math.floor(max_boxes ** (1.0 / k))) if k else 1
    axes = [np.linspace(lo[i], hi[i], per + 1) if wide[i] else np.array([lo[i], hi[i]])
            for i in range(lo.size)]
    cells = np.meshgrid(*[np.arange(len(a) - 1) for a in axes], indexing="ij")
    idx = np.stack([c.reshape(-1) for c in cells], axis=1)
    blo = np.stack([axes[i][idx[:, i]] for i in range(lo.size)], axis=1)
    bhi = np.stack([axes[i][idx[:, i] + 1] for i in range(lo.size)], axis=1)
    return blo, bhi


def error_recursion(lipschitz: float, w: float, tau: int) -> FloatArray:
    """``e_0..e_tau`` of ``e_k = L e_{k-1} + w``, ``e_0 = 0`` (closed form ``w (L^k - 1)/(L - 1)``).

    Parameters
    ----------
    lipschitz : float
        ``L >= 0``.
    w : float
        One-step error bound ``>= 0``.
    tau : int
        Horizon (the delay).

    Returns
    -------
    (tau + 1,) ndarray

    Examples
    --------
    >>> from delayshield.robust import error_recursion
    >>> error_recursion(2.0, 0.1, 3).round(12).tolist()   # 0.1 * (2^k - 1)
    [0.0, 0.1, 0.3, 0.7]
    >>> error_recursion(1.0, 0.1, 3).round(12).tolist()   # k w for L = 1
    [0.0, 0.1, 0.2, 0.3]
    """
    lip = _positive_number(lipschitz, "lipschitz")
    wv = _positive_number(w, "w")
    tau = as_nonnegative_int(tau, "tau", limit="delay")
    e = np.zeros(tau + 1)
    for k in range(1, tau + 1):
        e[k] = lip * e[k - 1] + wv
    return e


# --------------------------------------------------------------------------- results
@dataclass(frozen=True, kw_only=True)
class PredictionErrorBound:
    """Result of :func:`prediction_error_bound` (and ``RobustMargin.prediction``).

    Attributes
    ----------
    e_tau : float
        Bound on ``||x(t + tau) - xhat(t + tau)||`` (eq. 18), in the norm ``norm``.
    errors : (tau + 1,) ndarray
        ``e_0 = 0, e_1, ..., e_tau``: the recursion ``e_k = L e_{k-1} + w``
        (:func:`prediction_error_bound`) or the norms of the tube's box radii
        (``RobustMargin.prediction``).
    lipschitz_f : float
        ``L``: proven (``method="interval"``), the sampled maximum times
        ``safety_factor`` (``"sampled"``), or the given constant.
    sampled_max : float or None
        The sampled maximum of ``||df/dx||`` (``None`` unless sampled).
    worst_state, worst_input : ndarray or None
        Where the sampled maximum was found.
    w : float
        The one-step error bound in the norm ``norm``.
    tau : int
    norm : float
        ``1.0``, ``2.0`` or ``inf``.
    estimated : bool
        True when ``L`` comes from samples (an estimate).
    scale : (n_x,) ndarray or None
        The scale of a scaled norm ``||x / scale||`` (``None``: unscaled).
    method : str
        ``"interval"``, ``"sampled"`` or ``"given"`` (``lipschitz_f`` was passed).
    """

    e_tau: float
    errors: FloatArray
    lipschitz_f: float
    sampled_max: float | None
    worst_state: FloatArray | None
    worst_input: FloatArray | None
    w: float
    tau: int
    norm: float
    estimated: bool
    scale: FloatArray | None = None
    method: str = "sampled"


@dataclass(frozen=True, kw_only=True)
class ErrorTube:
    """Result of :func:`error_tube`: zonotopes ``E_0..E_tau`` containing the prediction error.

    ``x(t + k) - xhat(t + k)`` lies in ``E_k = {G_k z : ||z||_inf <= 1}`` for every
    disturbance in the box ``|d_i| <= w_i`` (derivation: the documentation's *Robustness*
    page).

    Attributes
    ----------
    generators : tuple of (n_x, m_k) ndarray
        ``G_0`` (no columns), ..., ``G_tau``.
    radii : (tau + 1, n_x) ndarray
        The box radius of each ``E_k`` (row sums of ``|G_k|``, rounded up).
    jacobian_center, jacobian_radius : (n_x, n_x) ndarray or None
        The interval matrix ``J_c +- J_r`` enclosing ``df/dx`` over the region x inputs
        (``None`` with a given ``lipschitz_f``).
    w : (n_x,) ndarray
        The half-widths of the disturbance box.
    tau : int
    method : str
        ``"interval"``, ``"sampled"`` or ``"given"``.
    estimated : bool
        True for ``"sampled"``.
    """

    generators: tuple[FloatArray, ...]
    radii: FloatArray
    jacobian_center: FloatArray | None
    jacobian_radius: FloatArray | None
    w: FloatArray
    tau: int
    method: str
    estimated: bool


@dataclass(frozen=True, kw_only=True)
class BarrierMargin:
    """The margin one barrier needs (an entry of ``RobustMargin.details``).

    Attributes
    ----------
    name : str
        The barrier's name.
    relative_degree : int
        ``r`` (the barrier's, possibly above the structural one).
    thresholds : (r + 1,) ndarray
        ``c_0 = 0, c_1, ..., c_r``: the plant stays in ``psi_j(x, 0) >= c_j`` (``j < r``)
        and meets ``psi_r >= c_r`` with the applied input.
    level_terms : (r,) ndarray
        ``beta_j``: the largest one-step loss of ``psi_j(., 0)`` to the disturbance, near
        the level's boundary.
    input_terms : (r,) ndarray
        ``gamma_j``: the largest loss of ``psi_j(f(x, u), 0)`` against ``u = 0`` near the
        boundary (zero at the structural relative degree).
    prediction_term : float
        ``Delta_tau``: the largest drop of ``psi_r`` over the prediction error tube near
        its boundary.
    step_term : float
        ``c_r`` (0 with ``include_step=False``).
    delta : float
        ``step_term + prediction_term``, rounded up.
    boxes : int
        Boxes (or samples) the bounds used.
    """

    name: str
    relative_degree: int
    thresholds: FloatArray
    level_terms: FloatArray
    input_terms: FloatArray
    prediction_term: float
    step_term: float
    delta: float
    boxes: int


@dataclass(frozen=True, kw_only=True)
class RobustMargin:
    """Result of :func:`robust_margin`: pass ``Shield(..., margin=result)``.

    The shield then keeps what the theorem assumes (:class:`~delayshield.shield.Shield`,
    ``margin=``): it certifies ``psi_r >= required_psi`` (whatever its ``tol``), enforces
    the input box :attr:`input_region`, and the controllers check the start against
    ``C_hat(c)`` (:meth:`in_tightened_set`) and every state against :attr:`region`. The
    float ``delta`` alone (``Shield(margin=result.delta)``) is sound for a shield with
    ``tol <= result.tol`` but monitors nothing.

    Attributes
    ----------
    delta : float
        The float margin for a shield of tolerance ``tol``: the smallest double with
        ``delta - tol >= required_psi`` in floating point (a shield certifies a refined
        answer at ``psi_r >= margin - tol``), so that every certified input meets the
        theorem's bound.
    required_psi : float
        The theorem's ``delta = c_r + Delta_tau``: the largest over the barriers (their
        ``BarrierMargin.delta``). Every applied input needs ``psi_r >= required_psi`` at
        its predicted state.
    tol : float
        The certification tolerance ``delta`` absorbs (``robust_margin(tol=...)``,
        default the shield's default ``1e-9``). :meth:`margin_for` gives the margin for
        another.
    method : str
        ``"interval"`` (proven) or ``"sampled"`` (an estimate); ``"given"`` when both
        ``lipschitz_f`` and ``lipschitz_psi`` were passed.
    estimated : bool
        True when some bound comes from samples.
    w : (n_x,) ndarray
        The half-widths of the disturbance box ``W``.
    tube : ErrorTube
        The prediction error tube.
    e_tau : float
        The norm (the one of ``norm``, scaled by ``scale``) of the tube's box radius at
        ``tau``.
    lipschitz_f : float
        A bound of ``||df/dx||`` over the region (from the tube's interval Jacobian).
    lipschitz_psi : float
        A bound of the dual norm of ``d psi_r / dx`` over the region x inputs (largest over
        the barriers; for information, the margin uses the tube).
    prediction_term : float
        ``Delta_tau`` of the barrier with the largest ``delta``.
    step_term : float
        ``c_r`` of that barrier.
    details : tuple of BarrierMargin
        One entry per barrier.
    prediction : PredictionErrorBound
        The tube's radii as norms (``errors``), with ``lipschitz_f``.
    attainable_psi : float
        See below.
    """

    delta: float
    method: str
    estimated: bool
    w: FloatArray
    tube: ErrorTube
    required_psi: float
    tol: float
    e_tau: float
    lipschitz_f: float
    lipschitz_psi: float
    prediction_term: float
    step_term: float
    details: tuple[BarrierMargin, ...]
    prediction: PredictionErrorBound
    attainable_psi: float = math.nan
    """The largest ``psi_r`` found on sampled states of ``C_hat`` in the region
    (:func:`~delayshield.validity.largest_attainable_psi`): a ``delta`` above it certifies
    nothing there (:func:`robust_margin` warns, ``UnattainableMarginWarning``)."""
    region: tuple[FloatArray, FloatArray] | None = None
    """The state box ``X`` the margin is proven for (``(low, high)``)."""
    input_region: tuple[FloatArray, FloatArray] | None = None
    """The input box ``U`` the margin is proven for."""
    barriers: tuple[HighOrderCBF, ...] = field(default=(), repr=False, compare=False)
    """The barriers, in the order of ``details``."""

    @property
    def tau(self) -> int:
        """The longest prediction the margin covers (every horizon ``k <= tau``); a controller
        compensating a longer delay is not covered."""
        return int(self.tube.tau)

    def margin_for(self, tol: float) -> float:
        """The float margin a shield of tolerance ``tol`` needs: the smallest double ``m``
        with ``m - tol >= required_psi`` in floating point (its certification threshold).

        Examples
        --------
        >>> from delayshield.robust import robust_margin
        >>> from delayshield.systems import cruise
        >>> system = cruise.make_system()
        >>> m = robust_margin(system, cruise.make_barriers(system), [0.01, 0.0], 3,
        ...                   ([0.0, 0.0], [30.0, 100.0]))
        >>> m.margin_for(m.tol) == m.delta and m.margin_for(1e-6) - 1e-6 >= m.required_psi
        True
        """
        return _margin_with_tol(self.required_psi, tol)

    def thresholds_of(self, barrier: HighOrderCBF) -> FloatArray:
        """``c_0, ..., c_{r-1}`` of one of :attr:`barriers` (the levels of ``C_hat(c)``)."""
        for b, d in zip(self.barriers, self.details, strict=True):
            if b is barrier:
                return d.thresholds[:d.relative_degree].copy()
        raise InvalidInputError(f"barrier {barrier.name!r} is not one this margin was "
                                "computed for")

    def covers(self, states: Any, inputs: Any = None) -> bool:
        """Whether the states (and inputs) lie in the region the margin is proven for.

        The theorem assumes every state the plant visits, every model prediction
        ``xhat(t + k)`` and every one-step prediction ``f(x(t), v(t))`` lie in ``X`` and every
        applied input in ``U``; nothing in the loop checks it. Outside, the margin proves
        nothing (a region short of ``C``'s boundary yields a margin that lets ``h`` go
        negative). Check logged trajectories with this.

        Parameters
        ----------
        states : (n_x,) or (N, n_x) array_like
        inputs : (n_u,) or (N, n_u) array_like, optional

        Returns
        -------
        bool
        """
        if self.region is None:
            raise InvalidInputError("this RobustMargin does not record its region")
        xs = np.atleast_2d(np.asarray(states, dtype=float))
        ok = bool(np.all((xs >= self.region[0]) & (xs <= self.region[1])))
        if inputs is not None and self.input_region is not None:
            us = np.atleast_2d(np.asarray(inputs, dtype=float))
            ok = ok and bool(np.all((us >= self.input_region[0])
                                    & (us <= self.input_region[1])))
        return ok

    def in_tightened_set(self, x: Any, p: Any = None, *, tol: float = 0.0) -> bool:
        """``x`` in ``C_hat(c) = {psi_j(x, 0) >= c_j, j < r}`` for every barrier: the set the
        theorem starts from (``C_hat`` itself is not enough: from its boundary a constant
        push takes ``h`` below 0 while the levels climb back to their thresholds). ``tol``
        lowers every threshold by that much (a recovering loop approaches ``C_hat(c)``
        from below)."""
        return not self.tightened_deficits(x, p, tol=tol)

    def tightened_deficits(self, x: Any, p: Any = None, *,
                           tol: float = 0.0) -> list[tuple[HighOrderCBF, FloatArray,
                                                           FloatArray]]:
        """The barriers whose levels are below their thresholds at ``x``:
        ``(barrier, levels psi_j(x, 0), thresholds c_j)`` for each (empty: ``x`` in
        ``C_hat(c)``)."""
        if not self.barriers:
            raise InvalidInputError("this RobustMargin does not record its barriers")
        out = []
        for b, d in zip(self.barriers, self.details, strict=True):
            levels = np.asarray(b.levels(x, p), dtype=float)
            c = d.thresholds[:d.relative_degree]
            if not bool(np.all(levels >= c - tol)):
                out.append((b, levels, c.copy()))
        return out

    def monitor(self, system: DiscreteSystem, delay: int, *,
                policy: Literal["warn", "flag", "raise"] = "flag",
                label: str = "") -> RegionMonitor:
        """The per-step check of the theorem's hypotheses for a compensated controller of
        ``system`` with ``delay`` (see :class:`RegionMonitor`; ``policy``: what its checks
        do when one fails, ``label``: a prefix of their messages)."""
        return RegionMonitor(self, system, delay, policy=policy, label=label)

class RegionMonitor:
    """The theorem's region hypotheses, checked at one step of a compensated loop.

    The theorem of :func:`robust_margin` assumes that every state the plant visits, every
    state of every prediction (eq. 18: ``xhat(t + 1), ..., xhat(t + tau)`` from the
    measured ``x(t)`` and the inputs in flight, the first of them the one-step prediction
    ``f(x(t), v(t))`` of the applied input) and, for ``tau = 0``, the one-step prediction
    ``f(x(t), u(t))`` lie in the region ``X``, and every input in the box ``U``. At step
    ``t`` :meth:`excess` evaluates all of them at once (one call of a traced function): a
    positive value is how far the furthest of them lies outside. A loop that checks every
    step has checked every hypothesis of the theorem about ``X`` and ``U`` up to that step
    (the plant's ``x(t + 1)`` is the next step's measured state).

    The disturbance is observable too: ``d(t) = x(t + 1) - f(x(t), v(t))``, the measured
    next state against the one-step prediction of the applied input, which the same call
    returns (:attr:`one_step`); :meth:`disturbance_excess` compares it with the box ``W``.

    Parameters
    ----------
    margin : RobustMargin
    system : DiscreteSystem
        The controller's model (the margin's).
    delay : int
        The controller's prediction horizon (at most ``margin.tau``).

    Examples
    --------
    >>> import numpy as np
    >>> from delayshield.robust import robust_margin
    >>> from delayshield.systems import cruise
    >>> system = cruise.make_system()
    >>> m = robust_margin(system, cruise.make_barriers(system), 0.01, 2,
    ...                   ([0.0, 0.0], [30.0, 100.0]))
    >>> mon = m.monitor(system, 2)
    >>> inflight = np.array([[0.0, 0.0]])      # (n_u, tau): u(t-2), u(t-1)
    >>> mon.excess([20.0, 50.0], inflight, [0.0]) <= 0.0
    True
    >>> # speeding up at 2 m/s^2 from v = 29.9: 29.9 + 0.2 + 0.2 leaves v <= 30 by 0.3
    >>> round(mon.excess([29.9, 50.0], np.array([[2.0, 2.0]]), [0.0]), 6)
    0.3
    """

    def __init__(self, margin: RobustMargin, system: DiscreteSystem, delay: int, *,
                 policy: Literal["warn", "flag", "raise"] = "flag", label: str = "") -> None:
        if policy not in ("warn", "flag", "raise"):
            raise InvalidInputError(f"policy must be 'warn', 'flag' or 'raise', got {policy!r}")
        if margin.region is None or margin.input_region is None:
            raise InvalidInputError("the RobustMargin does not record its region and input box")
        system = _system(system)
        tau = as_nonnegative_int(delay, "delay", limit="delay")
        if tau > margin.tau:
            raise InvalidInputError(
                f"the robust margin covers predictions of up to tau = {margin.tau} steps; a "
                f"controller compensating {tau} needs robust_margin(..., tau={tau})")
        self.margin = margin
        self.system = system
        self.tau = tau
        n_x, n_u = system.n_x, system.n_u
        x = ca.SX.sym("x", n_x)
        inputs = ca.SX.sym("inputs", n_u, max(tau, 1))
        u = ca.SX.sym("u", n_u)
        states, z = [x], x
        for k in range(tau):
            z = system.symbolic(z, inputs[:, k])
            states.append(z)
        if tau == 0:
            states.append(system.symbolic(x, u))
        applied = [inputs[:, k] for k in range(tau)] + [u]
        (xlo, xhi), (ulo, uhi) = margin.region, margin.input_region
        gaps = [ca.vertcat(ca.DM(xlo) - s, s - ca.DM(xhi)) for s in states]
        gaps += [ca.vertcat(ca.DM(ulo) - v, v - ca.DM(uhi)) for v in applied]
        self.function = ca.Function("region_excess", [x, inputs, u],
                                    [ca.mmax(ca.vertcat(*gaps)), states[1]],
                                    ["x", "inputs", "u"], ["excess", "one_step"])
        # the same and the disturbance's excess over W in one call (the controllers' step)
        expected = ca.SX.sym("expected", n_x)
        wv = ca.DM(np.asarray(margin.w, dtype=float))
        dist = ca.fabs(x - expected) - wv - 2.0 * _EPS * (ca.fabs(x) + ca.fabs(expected))
        self._step_function = ca.Function(
            "hypotheses", [x, inputs, u, expected],
            [ca.mmax(ca.vertcat(*gaps)), states[1], ca.mmax(dist)])
        from ._fast import FastFunction

        self._fast = FastFunction(self.function)
        self._fast_step = FastFunction(self._step_function)
        self.one_step = np.full(n_x, np.nan)
        """``f(x(t), v(t))`` of the last :meth:`excess` call: the model's prediction of the
        next measured state (a copy is kept by the caller)."""
        self._w = np.asarray(margin.w, dtype=float)
        self.policy = policy
        """What :meth:`check` and :meth:`check_disturbance` do beyond returning True (the
        shield's ``on_outside_region``): ``"warn"`` once per run and kind, ``"raise"``
        :class:`~delayshield.errors.OutsideRegionError`, ``"flag"`` nothing."""
        self.label = label
        self.reset()

    def reset(self) -> None:
        """Start a run: no prediction to compare the next state with, nothing warned yet."""
        self._expected: FloatArray | None = None
        self._warned = {"region": False, "disturbance": False}

    def check_step(self, xv: FloatArray, inputs: FloatArray, uv: FloatArray, *,
                   stacklevel: int = 2) -> tuple[bool, bool]:
        """:meth:`check_disturbance` of the measured ``xv`` and :meth:`check` of the step, in
        one call of a traced function: ``(outside_region, model_error_exceeded)``."""
        expected = self._expected
        out = self._fast_step(xv, inputs, uv, xv if expected is None else expected)
        excess, gap = float(out[0][0]), float(out[2][0])
        self.one_step = out[1].copy()
        self._expected = self.one_step
        exceeded = expected is not None and not gap <= 0.0  # NaN: outside
        if exceeded:
            assert expected is not None
            self._report_disturbance(xv, expected, gap, stacklevel + 1)
        outside = not excess <= 0.0
        if outside:
            self._report_region(xv, uv, excess, stacklevel + 1)
        return outside, exceeded

    def check(self, xv: FloatArray, inputs: FloatArray, uv: FloatArray, *,
              stacklevel: int = 2) -> bool:
        """One step's region hypotheses (:meth:`excess`): True when something lies outside,
        then warned or raised by :attr:`policy`; remembers the one-step prediction for
        :meth:`check_disturbance` of the next state."""
        excess = self.excess_validated(xv, inputs, uv)
        self._expected = self.one_step
        if excess <= 0.0:
            return False
        self._report_region(xv, uv, excess, stacklevel + 1)
        return True

    def _report_region(self, xv: FloatArray, uv: FloatArray, excess: float,
                       stacklevel: int) -> None:
        m = self.margin
        assert m.region is not None and m.input_region is not None
        self._report("region", xv, stacklevel, (
            f"at the measured state {xv.tolist()} a state of the prediction, the state itself "
            f"or the input {uv.tolist()} lies {excess:.3g} outside the region the robust "
            f"margin is proven for (states {m.region[0].tolist()} .. {m.region[1].tolist()}, "
            f"inputs {m.input_region[0].tolist()} .. {m.input_region[1].tolist()}): from here "
            "the run carries no robust guarantee (compute the margin on a larger region)"))

    def _report_disturbance(self, x_next: Any, expected: FloatArray, gap: float,
                            stacklevel: int) -> None:
        self._report("disturbance", x_next, stacklevel, (
            f"the measured state {np.asarray(x_next).tolist()} lies {gap:.3g} outside the "
            f"disturbance box W = {self._w.tolist()} around the model's prediction "
            f"{expected.tolist()} of it: the model error exceeds what the robust margin "
            "assumes, the run carries no robust guarantee from here (a larger w)"))

    def check_disturbance(self, x_next: FloatArray, *, stacklevel: int = 2) -> bool:
        """The disturbance the measured ``x_next`` reveals against ``W`` (around the one-step
        prediction of the last :meth:`check`): True when outside, then warned or raised by
        :attr:`policy`."""
        expected = self._expected
        if expected is None:
            return False
        gap = self.disturbance_excess(x_next, expected)
        if gap <= 0.0:
            return False
        self._report_disturbance(x_next, expected, gap, stacklevel + 1)
        return True

    def _report(self, kind: str, state: Any, stacklevel: int, message: str) -> None:
        from .errors import OutsideRegionError, OutsideRegionWarning

        if self.policy == "flag" or (self.policy == "warn" and self._warned[kind]):
            return
        message = f"{self.label}{message}"
        if self.policy == "raise":
            raise OutsideRegionError(message, state=np.array(state, dtype=float))
        self._warned[kind] = True
        category = OutsideRegionWarning if kind == "region" else ModelErrorWarning
        warnings.warn(message, category, stacklevel=stacklevel + 2)

    def excess(self, x: Any, inputs: Any, u: Any) -> float:
        """How far the furthest state or input of the step lies outside the region (``<= 0``:
        all inside; NaN counts as outside, ``inf``).

        Parameters
        ----------
        x : (n_x,) array_like
            The measured state ``x(t)``.
        inputs : (n_u, max(tau, 1)) array_like
            The inputs in flight ``u(t - tau), ..., u(t - 1)`` as columns, oldest first
            (the predictor's ``matrix`` before the step's push; ignored for ``tau = 0``).
        u : (n_u,) array_like
            The input computed at ``t``.
        """
        n_u = self.system.n_u
        xv = np.asarray(x, dtype=float).reshape(self.system.n_x)
        iv = np.asarray(inputs, dtype=float).reshape(n_u, max(self.tau, 1))
        uv = np.asarray(u, dtype=float).reshape(n_u)
        return self.excess_validated(xv, iv, uv)

    def excess_validated(self, xv: FloatArray, inputs: FloatArray, uv: FloatArray) -> float:
        """:meth:`excess` for arrays of the right shapes (the controllers' per-step call)."""
        out = self._fast(xv, inputs, uv)
        self.one_step = out[1].copy()
        value = float(out[0][0])
        return math.inf if math.isnan(value) else value

    def disturbance_excess(self, x_next: Any, predicted: Any) -> float:
        """How far the observed disturbance ``x_next - predicted`` lies outside the box
        ``W`` (``<= 0``: inside), less the rounding of the subtraction (``2 eps`` of the
        operands, so an exact push of ``w`` is not flagged).

        Parameters
        ----------
        x_next : (n_x,) array_like
            The measured state ``x(t + 1)``.
        predicted : (n_x,) array_like
            :attr:`one_step` of the step at ``t``.
        """
        xn = np.asarray(x_next, dtype=float).reshape(-1)
        pr = np.asarray(predicted, dtype=float).reshape(-1)
        slack = 2.0 * _EPS * (np.abs(xn) + np.abs(pr))
        gap = np.abs(xn - pr) - self._w - slack
        value = float(np.max(gap)) if gap.size else 0.0
        return math.inf if math.isnan(value) else value


@dataclass(frozen=True, kw_only=True)
class ModelErrorEstimate:
    """Result of :func:`estimate_model_error`.

    Attributes
    ----------
    w : float
        Largest residual norm ``||x_next - f(x, u)||`` on the fit part (an estimate of ``w``).
    w_components : (n_x,) ndarray
        Largest absolute residual of each component on the fit part.
    holdout_w : float
        Largest residual norm on the held-out part (``nan`` without a held-out part).
    holdout_components : (n_x,) ndarray
        Largest absolute residual of each component on the held-out part.
    underestimates : bool
        True when ``holdout_w > w (1 + rtol)`` or a component exceeds its fitted bound by
        the same factor: the fitted ``w`` is too small for the held-out data.
    n_fit, n_holdout : int
    norm : float
    residuals : (N, n_x) ndarray
        ``x_next - f(x, u)`` of every transition, in the given order.
    holdout_indices : (n_holdout,) ndarray of int
        Which transitions were held out (a function of ``N``, ``holdout`` and ``seed``).
    """

    w: float
    w_components: FloatArray
    holdout_w: float
    holdout_components: FloatArray
    underestimates: bool
    n_fit: int
    n_holdout: int
    norm: float
    residuals: FloatArray
    holdout_indices: NDArray[np.intp]



# --------------------------------------------------------------------------- error tube
def _jacobian_enclosure(system: DiscreteSystem, xbox: tuple[FloatArray, FloatArray],
                        ubox: tuple[FloatArray, FloatArray], method: Method, *,
                        max_boxes: int, samples: int, seed: int,
                        factor: float) -> tuple[FloatArray, FloatArray]:
    """``(J_c, J_r)`` with ``df/dx`` in ``J_c +- J_r`` over the region x inputs."""
    x, u, n_x = system.x_sym, system.u_sym, system.n_x
    jac = ca.jacobian(system.next_state_expr, x)
    lo = np.concatenate([xbox[0], ubox[0]])
    hi = np.concatenate([xbox[1], ubox[1]])
    if method == "interval":
        smooth = _continuous(system.next_state_expr, [x, u], f"the model of {system.name}")
        fn = IntervalFunction(ca.Function("f_jac", [x, u], [ca.jacobian(smooth, x)]))
        blo, bhi = _grid(lo, hi, max_boxes)
        (jl,), (jh,) = fn([blo[:, :n_x], blo[:, n_x:]], [bhi[:, :n_x], bhi[:, n_x:]])
        jlo, jhi = jl.min(axis=0), jh.max(axis=0)
        if not (np.isfinite(jlo).all() and np.isfinite(jhi).all()):
            raise InvalidInputError(
                "the enclosure of df/dx is not finite on the region (a pole or a division "
                "by zero?); shrink the region")
        return _mid_rad(jlo, jhi)
    pts = _samples(lo, hi, samples, np.random.default_rng(seed))
    vals = np.asarray(ca.Function("f_jac", [x, u], [jac]).map(pts.shape[0])(
        pts[:, :n_x].T, pts[:, n_x:].T), dtype=float).reshape(n_x, pts.shape[0], n_x)
    vals = vals.transpose(1, 0, 2)
    if not np.isfinite(vals).all():
        raise InvalidInputError("df/dx is not finite at a sample of the region")
    jc, jr = _mid_rad(vals.min(axis=0), vals.max(axis=0))
    return jc, jr + (factor - 1.0) * (np.abs(jc) + jr)


def _propagate(jc: FloatArray, jr: FloatArray, wbox: FloatArray,
               tau: int) -> tuple[tuple[FloatArray, ...], FloatArray]:
    """Zonotope tube ``E_k = J_c E_{k-1} (+) box(J_r rho_{k-1} + w)``, rounded outwards."""
    n = wbox.size
    gens = [np.zeros((n, 0))]
    radii = np.zeros((tau + 1, n))
    for k in range(1, tau + 1):
        prev = gens[-1]
        mapped = jc @ prev
        # rounding of the product: |fl(J G) - J G| <= n eps |J| |G| (entrywise), boxed
        slack = (n + 1) * _EPS * (np.abs(jc) @ np.abs(prev)).sum(axis=1)
        rho = _up((jr @ radii[k - 1] + wbox + slack) * (1 + 4 * n * _EPS))
        gens.append(np.hstack([mapped, np.diag(rho)]))
        m = gens[-1].shape[1]
        radii[k] = _up(np.abs(gens[-1]).sum(axis=1) * (1 + (m + 1) * _EPS))
    return tuple(gens), radii


def error_tube(
    system: DiscreteSystem,
    w: Any,
    tau: int,
    region: Any,
    *,
    input_region: Any = None,
    scale: Any = None,
    norm: Any = np.inf,
    method: Method = "interval",
    max_boxes: int = 256,
    samples: int = 4096,
    seed: int = 0,
    safety_factor: float = 1.1,
    lipschitz_f: float | None = None,
) -> ErrorTube:
    """Zonotopes ``E_k`` that contain the ``k``-step prediction error (eq. 18), ``k <= tau``.

    With ``df/dx`` enclosed in the interval matrix ``J_c +- J_r`` over the region x input
    box, ``e_k = x(t+k) - xhat(t+k)`` obeys ``e_k = M e_{k-1} + d`` with ``M`` in that
    matrix (mean value theorem on the box), so ``e_k`` lies in
    ``E_k = J_c E_{k-1} (+) {|q| <= J_r rho_{k-1} + w}``, ``E_0 = {0}``, ``rho`` the box
    radius. For a linear model ``J_r = 0`` and ``E_tau = sum_k A^k W`` exactly.

    Parameters
    ----------
    system : DiscreteSystem
        The model.
    w : float or (n_x,) array_like
        The disturbance box (see :func:`robust_margin`).
    tau : int
        Horizon.
    region : (low, high)
        The state box containing the plant's and the model's states.
    input_region : (low, high), optional
        Input box; default the system's bounds.
    scale, norm
        For a scalar ``w``: the box ``w * scale``; ``norm`` only matters with
        ``lipschitz_f`` (the ball of that norm).
    method : {"interval", "sampled"}
        Proven enclosure of ``df/dx`` over ``max_boxes`` boxes, or sampled extremes widened
        by ``safety_factor`` (an estimate).
    lipschitz_f : float, optional
        A known Lipschitz constant in the (scaled) norm: the tube is then the norm ball of
        radius ``e_k = L e_{k-1} + ||w||``, boxed.

    Returns
    -------
    ErrorTube

    Examples
    --------
    >>> import numpy as np
    >>> from delayshield.robust import error_tube
    >>> from delayshield.systems import cruise
    >>> tube = error_tube(cruise.make_system(), [0.1, 0.0], 2, ([0, 0], [30, 100]))
    >>> np.round(tube.radii[-1], 12).tolist()    # v: 2 w; D: T w (the speed error of step 1)
    [0.2, 0.01]
    """
    with CASADI_LOCK:
        system = _system(system)
        tau = as_nonnegative_int(tau, "tau", limit="delay")
        s = _scale(scale, system.n_x)
        order = _norm_order(norm)
        wbox = _w_box(w, system.n_x, s)
        xbox = as_box(region, system.n_x, "region")
        if lipschitz_f is not None:
            lip = _positive_number(lipschitz_f, "lipschitz_f")
            e = error_recursion(lip, _w_norm(w, system.n_x, order, s), tau)
            box = np.ones(system.n_x) if s is None else s
            gens = tuple(np.diag(_up(ek * box)) if k else np.zeros((system.n_x, 0))
                         for k, ek in enumerate(e))
            radii = np.array([_up(ek * box) for ek in e])
            return ErrorTube(generators=gens, radii=radii, jacobian_center=None,
                             jacobian_radius=None, w=wbox, tau=tau, method="given",
                             estimated=False)
        method = _method(method)
        factor = _safety_factor(safety_factor)
        jc, jr = _jacobian_enclosure(system, xbox, input_box(system, input_region), method,
                                     max_boxes=as_nonnegative_int(max_boxes, "max_boxes",
                                                                  allow_zero=False),
                                     samples=samples, seed=seed, factor=factor)
        gens, radii = _propagate(jc, jr, wbox, tau)
        return ErrorTube(generators=gens, radii=radii, jacobian_center=jc, jacobian_radius=jr,
                         w=wbox, tau=tau, method=method, estimated=method == "sampled")


def _safety_factor(value: Any) -> float:
    factor = _positive_number(value, "safety_factor")
    if factor < 1.0:
        raise InvalidInputError(f"safety_factor must be >= 1, got {value!r}")
    return factor


# --------------------------------------------------------------------------- localised bounds
Evaluate = Callable[[FloatArray, FloatArray], tuple[FloatArray, FloatArray, FloatArray,
                                                     FloatArray]]


def _blocking(lower: FloatArray, upper: FloatArray, drops: FloatArray,
              base: float) -> tuple[FloatArray, FloatArray]:
    """The values of ``b`` each cell rules out: ``[lower - base, upper - base]`` (the levels
    ``base + b`` the cell meets) below its drop, as half-open ``[left, right)``."""
    left = np.maximum(lower - base, 0.0)
    top = upper - base
    right = np.where(top < drops, np.nextafter(top, math.inf), drops)
    return left, right


def _fixed_point(lower: FloatArray, upper: FloatArray, drops: FloatArray, base: float,
                 localize: bool) -> float:
    """The smallest ``b >= 0`` with ``b >= max{drop : lower <= base + b <= upper}``.

    That is Lemma 1's hypothesis: its proof lands *on* the level ``{g = base + b}`` by
    continuity, so only the cells whose enclosure ``[lower, upper]`` of ``g`` meets
    ``base + b`` count. A cell rules out the ``b`` in ``[lower - base, upper - base]``
    below its drop; the answer is the smallest ``b >= 0`` no cell rules out (a sweep over
    the intervals sorted by their left ends). Without ``localize``: the largest drop."""
    if not drops.size:
        return 0.0
    if not localize:
        return float(drops.max())
    left, right = _blocking(lower, upper, drops, base)
    keep = right > left
    if not keep.any():
        return 0.0
    left, right = left[keep], right[keep]
    order = np.argsort(left, kind="stable")
    left, right = left[order], right[order]
    reach = np.maximum.accumulate(right)
    covered = np.concatenate([[0.0], reach[:-1]])  # everything below it is ruled out
    gap = left > covered
    return float(covered[int(np.argmax(gap))] if gap.any() else reach[-1])


def _localized_bound(evaluate: Evaluate, lo: FloatArray, hi: FloatArray, base: float, *,
                     localize: bool, refine: bool, max_boxes: int, what: str,
                     frozen: NDArray[np.bool_] | None = None) -> tuple[float, int]:
    """``b >= drop`` over the cells where the level can be ``<= base + b`` (Lemma 1).

    ``evaluate(lo, hi)`` returns, per cell, a lower and an upper bound of the level, an
    upper bound of the drop and the level's *smear* per side (width times the largest
    slope: how much that side's width blurs the level's bound). With ``refine`` (interval
    method) the cells are boxes, bisected where they decide ``b`` (drop >= 0.9 b, active at
    ``b`` or ruling out a smaller value) across the side of the largest smear plus a
    quarter of its relative width, until ``max_boxes`` boxes or the bound settles (less
    than 0.2 % lower over six rounds, ten rounds at least); the bound of every round is
    valid. ``frozen`` sides are never cut.
    """
    boxes_lo, boxes_hi = lo, hi
    values, tops, drops, smear = evaluate(boxes_lo, boxes_hi)
    width = np.max(hi - lo, axis=0) if lo.shape[0] else np.ones(lo.shape[1])
    cuttable = width > 0
    if frozen is not None:
        cuttable &= ~frozen
    scale = np.where(width > 0, width, 1.0)
    history: list[float] = []
    while True:
        b = _fixed_point(values, tops, drops, base, localize)
        history.append(b)
        n = values.size
        room = max_boxes - n
        if not refine or room <= 0 or b == 0.0 or not cuttable.any():
            break
        if (len(history) >= 10 and math.isfinite(b)
                and history[-7] - b <= 2e-3 * history[-7]):
            break
        if localize:  # the cells that rule out values below b, and those active at b
            left, right = _blocking(values, tops, drops, base)
            select = (((right > left) & (left < b)) | (
                (values <= base + b) & (tops >= base + b))) & (drops >= 0.9 * b)
        else:
            select = drops >= 0.9 * b
        if not select.any():
            break
        if int(select.sum()) > room:
            keep = np.argsort(np.where(select, -drops, np.inf), kind="stable")[:room]
            select = np.zeros(n, dtype=bool)
            select[keep] = True
        rel = (boxes_hi[select] - boxes_lo[select]) / scale
        sm = np.where(np.isfinite(smear[select]), smear[select], 1e300)
        top = sm.max(axis=1, keepdims=True)
        score = np.where(top > 0, sm / np.where(top > 0, top, 1.0), 0.0) + 0.25 * rel / (
            rel.max(axis=1, keepdims=True) + 1e-300)
        score = np.where(cuttable[None, :] & (rel > 0), score, -1.0)
        new_lo, new_hi = box_split(boxes_lo[select], boxes_hi[select],
                                   np.argmax(score, axis=1))
        new_values, new_tops, new_drops, new_smear = evaluate(new_lo, new_hi)
        boxes_lo = np.vstack([boxes_lo[~select], new_lo])
        boxes_hi = np.vstack([boxes_hi[~select], new_hi])
        values = np.concatenate([values[~select], new_values])
        tops = np.concatenate([tops[~select], new_tops])
        drops = np.concatenate([drops[~select], new_drops])
        smear = np.vstack([smear[~select], new_smear])
    if not math.isfinite(b):
        raise InvalidInputError(
            f"the bound of {what} is not finite on the region (an enclosure is unbounded: a "
            "pole or a division by zero?); shrink the region or raise max_boxes")
    return b, int(values.size)


def _centered(at_lo: FloatArray, at_hi: FloatArray, grad_lo: FloatArray, grad_hi: FloatArray,
              radius: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Mean-value (centred) bounds ``g(c) -+ sum_i |g_i| r_i`` of a box, rounded outwards
    (``[at_lo, at_hi]`` encloses ``g`` at the centre)."""
    spread = (_mag(grad_lo, grad_hi) * radius).sum(axis=1)
    spread = spread * (1 + (radius.shape[1] + 2) * _EPS)
    with np.errstate(invalid="ignore"):
        lo = np.nextafter(at_lo - spread, -math.inf)
        hi = np.nextafter(at_hi + spread, math.inf)
    return np.where(np.isnan(lo), -math.inf, lo), np.where(np.isnan(hi), math.inf, hi)


@dataclass(frozen=True)
class _Search:
    """How the bounds of :func:`robust_margin` are searched (its keyword arguments)."""

    method: Method
    localize: bool
    max_boxes: int
    samples: int
    seed: int
    factor: float


def _level_bound(expr: ca.SX, system: DiscreteSystem, lo: FloatArray, hi: FloatArray,
                 base: float, drop_of: Callable[[FloatArray, FloatArray, FloatArray,
                                                 FloatArray], FloatArray],
                 grow: FloatArray, search: _Search, *, what: str,
                 frozen_inputs: bool = False,
                 guard: tuple[ca.Function, FloatArray, FloatArray] | None = None
                 ) -> tuple[float, int]:
    """A localised bound (Lemma 1) for a level ``g = expr(x, u)`` on the cells ``[lo, hi]``
    of ``(x, u)``.

    ``drop_of(dg/dx lo, hi, dg/du lo, hi)`` gives the drop bound of a cell from the
    enclosure of the derivatives over the cell with its ``x`` part grown by ``grow`` (the
    displacement set); that enclosure is the intersection of the natural one and the
    mean-value form ``grad g(c) +- |Hessian| r`` (which removes the dependency effect of
    expressions like ``x^2 - (1 - a) x^2``). ``frozen_inputs`` keeps every cell's input
    part whole (a displacement in ``u`` may cross the cell). ``guard = (levels, minimum,
    grow)``: a cell whose ``x`` part, grown by ``grow``, has some ``levels(x)_i < minimum_i``
    everywhere cannot hold a start of the drop and is dropped (the lower levels the
    induction already guarantees)."""
    method, localize, max_boxes = search.method, search.localize, search.max_boxes
    x, u, n_x = system.x_sym, system.u_sym, system.n_x
    z = ca.vertcat(x, u)
    # the derivatives of the same real function with fmin/fmax through fabs (bounded at
    # the kinks); its Hessian refines the gradient only if the gradient cannot jump
    smooth = _continuous(expr, [x, u], what) if method == "interval" else expr
    grad = ca.gradient(smooth, z)
    use_hessian = _smooth_gradient(grad, [x, u])
    hess = ca.jacobian(grad, z) if use_hessian else ca.SX.zeros(z.numel(), z.numel())
    fn = IntervalFunction(ca.Function("level", [x, u], [expr, grad, hess]))
    gfn = None if guard is None else IntervalFunction(guard[0])

    def excluded(blo: FloatArray, bhi: FloatArray) -> NDArray[np.bool_]:
        if gfn is None or guard is None:
            return np.zeros(blo.shape[0], dtype=bool)
        _, minimum, g_grow = guard
        (_,), (gh,) = gfn([np.nextafter(blo[:, :n_x] - g_grow, -math.inf)],
                          [np.nextafter(bhi[:, :n_x] + g_grow, math.inf)])
        return np.any(gh[:, :, 0] < minimum[None, :], axis=1)

    def split(a: FloatArray) -> list[FloatArray]:
        return [a[:, :n_x], a[:, n_x:]]

    if method == "interval":
        def evaluate(blo: FloatArray, bhi: FloatArray) -> tuple[FloatArray, FloatArray,
                                                                FloatArray, FloatArray]:
            glo, ghi = blo.copy(), bhi.copy()
            glo[:, :n_x] = np.nextafter(glo[:, :n_x] - grow, -math.inf)
            ghi[:, :n_x] = np.nextafter(ghi[:, :n_x] + grow, math.inf)
            (vl, dl, hl), (vh, dh, hh) = fn(split(glo), split(ghi))
            c, r = _mid_rad(blo, bhi)
            (cl, dcl, _), (ch, dch, _) = fn(split(c), split(c))
            dlo, dhi = dl[:, :, 0], dh[:, :, 0]
            if use_hessian:  # mean-value form of the gradient about the same centre c
                rg = _radius_about(c, glo, ghi)
                spread = (_mag(hl, hh) * rg[:, None, :]).sum(axis=2)
                spread = spread * (1 + (rg.shape[1] + 2) * _EPS)
                with np.errstate(invalid="ignore"):
                    dlo = np.maximum(dlo, np.nextafter(dcl[:, :, 0] - spread, -math.inf))
                    dhi = np.minimum(dhi, np.nextafter(dch[:, :, 0] + spread, math.inf))
                dlo = np.where(np.isnan(dlo), dl[:, :, 0], dlo)
                dhi = np.where(np.isnan(dhi), dh[:, :, 0], dhi)
            mlo, mhi = _centered(cl[:, 0, 0], ch[:, 0, 0], dlo, dhi, r)
            values = np.maximum(vl[:, 0, 0], mlo)
            tops = np.minimum(vh[:, 0, 0], mhi)
            out = excluded(blo, bhi)
            values, tops = np.where(out, math.inf, values), np.where(out, -math.inf, tops)
            drops = drop_of(dlo[:, :n_x], dhi[:, :n_x], dlo[:, n_x:], dhi[:, n_x:])
            return (values, tops, np.where(np.isnan(drops), math.inf, drops),
                    _mag(dlo, dhi) * (bhi - blo))

        frozen = np.arange(lo.size) >= n_x if frozen_inputs else None
        return _localized_bound(evaluate, lo[None, :], hi[None, :], base, localize=localize,
                                refine=True, max_boxes=max_boxes, what=what, frozen=frozen)
    pts = _samples(lo, hi, search.samples, np.random.default_rng(search.seed))
    factor = search.factor

    def sampled(blo: FloatArray, bhi: FloatArray) -> tuple[FloatArray, FloatArray,
                                                           FloatArray, FloatArray]:
        (v, d, _), _ = fn(split(blo), split(blo))
        d = d[:, :, 0]
        drops = factor * drop_of(d[:, :n_x], d[:, :n_x], d[:, n_x:], d[:, n_x:])
        out = excluded(blo, bhi)
        # a sample never lies exactly on the level: count it on every level above it
        return (np.where(out, math.inf, v[:, 0, 0]), np.where(out, -math.inf, math.inf),
                drops, np.zeros_like(blo))

    return _localized_bound(sampled, pts, pts, base, localize=localize, refine=False,
                            max_boxes=pts.shape[0], what=what)


def _next_threshold(alpha: ClassKFunction, c: float,
                    level_range: Callable[[], float], search: _Search) -> float:
    """``c - inf_{l >= c} (l - alpha(l))``, rounded up: ``alpha(c)`` when ``l - alpha(l)`` is
    nondecreasing (``Linear``, ``Tanh``, proven by their form). For any other alpha the
    infimum is bounded over ``c <= l <= level_range()`` (the largest value of the level in
    the region): ``alpha(l) <= l`` is only *checked on samples* of ``[0, sample_range]`` by
    :class:`~delayshield.classk.Custom`, and an alpha that exceeds ``l`` further out lets a
    level fall from far inside to below 0 in one step."""
    if isinstance(alpha, Linear):
        return 0.0 if c == 0.0 else float(_up(alpha.a * c))
    if isinstance(alpha, Tanh):
        return 0.0 if c == 0.0 else float(_up(float(alpha(c)) * (1 + 2.0**-44)))
    top = level_range()
    if not top > c:  # no state of the region reaches the level c: nothing to bound
        return c
    gap = _alpha_gap_bound(alpha, c, top, search)
    return max(0.0, float(_up(c - gap)))


def _alpha_gap_bound(alpha: ClassKFunction, lo: float, hi: float, search: _Search) -> float:
    """A lower bound of ``min_{lo <= l <= hi} (l - alpha(l))`` (interval method: proven, by
    bisection of the pieces that decide it; sampled: the smallest sampled value)."""
    level = ca.SX.sym("l")
    try:
        expr = level - alpha(level)
    except Exception as exc:  # a user's alpha that cannot be traced
        raise UnsupportedOperationError(
            f"{alpha!r} cannot be traced on a CasADi symbol ({exc}): robust_margin needs "
            "l - alpha(l) over the levels of the region") from None
    if search.method == "sampled":
        pts = np.linspace(lo, hi, search.samples + 1)
        vals = np.asarray(ca.Function("gap", [level], [expr]).map(pts.size)(pts[None, :]),
                          dtype=float).reshape(-1)
        return float(vals.min())
    fn = IntervalFunction(ca.Function("gap", [level], [_continuous(expr, [level],
                                                                    f"{alpha!r}")]))
    best = infimum_1d(fn, lo, hi).lower
    if not math.isfinite(best):
        raise InvalidInputError(f"l - alpha(l) of {alpha!r} is not bounded on [{lo}, {hi}]")
    return best


def _level_top(level: ca.SX, system: DiscreteSystem, xbox: tuple[FloatArray, FloatArray],
               search: _Search) -> float:
    """The largest value of a level over the region (an enclosure; sampled: the largest
    sample times the safety factor)."""
    x, u = system.x_sym, system.u_sym
    fn = ca.Function("level", [x, u], [level])
    n_u = system.n_u
    if search.method == "interval":
        blo, bhi = _grid(xbox[0], xbox[1], min(search.max_boxes, 4096))
        zeros = np.zeros((blo.shape[0], n_u))
        (_,), (vh,) = IntervalFunction(fn)([blo, zeros], [bhi, zeros])
        top = float(vh.max())
    else:
        pts = _samples(xbox[0], xbox[1], search.samples, np.random.default_rng(search.seed))
        vals = np.asarray(fn.map(pts.shape[0])(pts.T, np.zeros((n_u, pts.shape[0]))),
                          dtype=float)
        top = float(vals.max())
        top = top * search.factor if top > 0 else top
    if not math.isfinite(top):
        raise InvalidInputError("a level is not bounded on the region (its enclosure is "
                                "infinite); shrink the region")
    return top


_THRESHOLDS: dict[tuple[Any, ...], tuple[HighOrderCBF, tuple[Any, ...]]] = {}
"""The thresholds of recent :func:`robust_margin` calls: they do not depend on ``tau``, so
a margin for several delays bounds the levels once."""


def _thresholds(b: HighOrderCBF, system: DiscreteSystem, wbox: FloatArray,
                xbox: tuple[FloatArray, FloatArray], ulo0: FloatArray, uhi0: FloatArray,
                umax: FloatArray, levels: list[ca.SX], search: _Search,
                include_step: bool) -> tuple[list[float], FloatArray, FloatArray, int]:
    """``c_0..c_r``, ``beta_j`` and ``gamma_j`` of one barrier (module notes)."""
    x, u = system.x_sym, system.u_sym
    n_x, n_u = system.n_x, system.n_u
    r = b.relative_degree
    zero_u = ca.DM.zeros(n_u)
    c = [0.0]
    betas, gammas = np.zeros(r), np.zeros(r)
    boxes = 0

    def guard(upto: int, grow: FloatArray) -> tuple[ca.Function, FloatArray, FloatArray] | None:
        """Levels ``0..upto - 1`` at their thresholds ``c`` (the induction's invariant)."""
        if upto <= 0 or not search.localize:
            return None
        return (ca.Function("guard", [x], [ca.vertcat(*levels[:upto])]),
                np.array(c[:upto]), grow)

    for j in range(r):
        level = b.psi_functions[j](x, zero_u)
        if include_step and np.any(wbox > 0):
            def beta_drop(dxl: FloatArray, dxh: FloatArray, dul: FloatArray,
                          duh: FloatArray) -> FloatArray:
                return _up((_mag(dxl, dxh) * wbox).sum(axis=1) * (1 + (n_x + 2) * _EPS))

            betas[j], k = _level_bound(
                level, system, np.concatenate([xbox[0], np.zeros(n_u)]),
                np.concatenate([xbox[1], np.zeros(n_u)]), c[j], beta_drop, wbox,
                search, what=f"{b.name}: the disturbance's effect on psi_{j}",
                guard=guard(j, np.zeros(n_x)))
            boxes += k
        moved = b.psi_functions[j](system.next_state_expr, zero_u)
        if j < r - 1 and ca.depends_on(moved, u):
            def gamma_drop(dxl: FloatArray, dxh: FloatArray, dul: FloatArray,
                           duh: FloatArray) -> FloatArray:
                return _up((_mag(dul, duh) * umax).sum(axis=1) * (1 + (n_u + 2) * _EPS))

            gammas[j], k = _level_bound(
                moved, system, np.concatenate([xbox[0], ulo0]),
                np.concatenate([xbox[1], uhi0]), c[j] + betas[j], gamma_drop,
                np.zeros(n_x), search, what=f"{b.name}: the input's effect on psi_{j}",
                frozen_inputs=True, guard=guard(j + 1, np.zeros(n_x)))
            boxes += k
        def top(level: ca.SX = level) -> float:
            return _level_top(level, system, xbox, search)

        nxt = _next_threshold(b.alphas[j], c[j], top, search) if include_step else 0.0
        c.append(float(_up((nxt + betas[j] + gammas[j]) * (1 + 4 * _EPS))))
    return c, betas, gammas, boxes


def _barrier_margin(system: DiscreteSystem, b: HighOrderCBF, wbox: FloatArray,
                    tube: ErrorTube, xbox: tuple[FloatArray, FloatArray],
                    ubox: tuple[FloatArray, FloatArray], *, method: Method, localize: bool,
                    include_step: bool, max_boxes: int, samples: int, seed: int,
                    factor: float, lipschitz_psi: float | None, order: float,
                    s: FloatArray | None) -> BarrierMargin:
    x = system.x_sym
    n_x, n_u = system.n_x, system.n_u
    r = b.relative_degree
    zero_u = ca.DM.zeros(n_u)
    ulo, uhi = ubox
    ulo0, uhi0 = np.minimum(ulo, 0.0), np.maximum(uhi, 0.0)  # hull of U and 0
    umax = np.maximum(-ulo0, uhi0)
    search = _Search(method, localize, max_boxes, samples, seed, factor)
    levels = [b.psi_functions[i](x, zero_u) for i in range(r)]
    key = (id(b), wbox.tobytes(), xbox[0].tobytes(), xbox[1].tobytes(), ulo.tobytes(),
           uhi.tobytes(), search, include_step)
    cached = _THRESHOLDS.get(key)
    if cached is not None and cached[0] is b:  # the same barrier object (ids are reused)
        c, betas, gammas, boxes = cached[1]
        c = list(c)
    else:
        c, betas, gammas, boxes = _thresholds(b, system, wbox, xbox, ulo0, uhi0, umax,
                                              levels, search, include_step)
        if len(_THRESHOLDS) >= 64:
            _THRESHOLDS.pop(next(iter(_THRESHOLDS)))
        _THRESHOLDS[key] = (b, (tuple(c), betas.copy(), gammas.copy(), boxes))

    def guard(upto: int, grow: FloatArray) -> tuple[ca.Function, FloatArray, FloatArray] | None:
        """Levels ``0..upto - 1`` at their thresholds ``c`` (the induction's invariant)."""
        if upto <= 0 or not localize:
            return None
        return (ca.Function("guard", [x], [ca.vertcat(*levels[:upto])]),
                np.array(c[:upto]), grow)

    step = c[r] if include_step else 0.0
    pred = 0.0
    if tube.tau > 0:
        if lipschitz_psi is not None:
            radius = max(float(np.linalg.norm(rk if s is None else rk / s, ord=order))
                         for rk in tube.radii[1:])
            pred = float(_up(lipschitz_psi * radius))
        else:
            top = b.psi_functions[r](x, system.u_sym)
            gens = tube.generators[1:]
            rads = tube.radii[1:]
            hull = rads.max(axis=0)

            def delta_drop(dxl: FloatArray, dxh: FloatArray, dul: FloatArray,
                           duh: FloatArray) -> FloatArray:
                gc, gr = _mid_rad(dxl, dxh)
                best = np.zeros(dxl.shape[0])
                for g, rad in zip(gens, rads, strict=True):
                    lin = np.abs(gc @ g).sum(axis=1)
                    slack = (n_x + g.shape[1] + 2) * _EPS * (np.abs(gc) @ np.abs(g)).sum(axis=1)
                    best = np.maximum(best, lin + gr @ rad + slack)
                return _up(best * (1 + 4 * _EPS))

            pred, k = _level_bound(
                top, system, np.concatenate([xbox[0], ulo]), np.concatenate([xbox[1], uhi]),
                step, delta_drop, hull if method == "interval" else np.zeros(n_x), search,
                what=f"{b.name}: the prediction error's effect on psi_{r}",
                guard=guard(r if include_step else 0,
                            hull if method == "interval" else np.zeros(n_x)))
            boxes += k
    delta = float(_up((step + pred) * (1 + _BOOKKEEPING)))
    return BarrierMargin(
        name=b.name, relative_degree=r, thresholds=np.array(c), level_terms=betas,
        input_terms=gammas, prediction_term=float(pred), step_term=float(step), delta=delta,
        boxes=boxes)


# --------------------------------------------------------------------------- public API
def prediction_error_bound(
    system: DiscreteSystem,
    w: Any,
    tau: int,
    region: Any,
    *,
    input_region: Any = None,
    norm: Any = np.inf,
    method: Method = "interval",
    samples: int = 4096,
    seed: int = 0,
    safety_factor: float = 1.1,
    lipschitz_f: float | None = None,
    scale: Any = None,
    max_boxes: int = 256,
) -> PredictionErrorBound:
    """Bound the error of the ``tau``-step prediction (eq. 18) in a norm: ``e_k = L e_{k-1} + w``.

    ``e_tau = w (L^tau - 1) / (L - 1)`` (``tau w`` if ``L = 1``), exact given a valid ``w``
    and a Lipschitz constant ``L`` of ``f`` in ``x`` on a convex box containing the plant's
    and the model's states over the horizon. :func:`error_tube` is the tighter, per
    component description :func:`robust_margin` uses.

    Parameters
    ----------
    system : DiscreteSystem
        The model ``f``.
    w : float or (n_x,) array_like
        One-step model error bound ``||x_plant(t+1) - f(x(t), u)|| <= w``: a number in the
        norm ``norm``, or per-component bounds (converted to that norm).
    tau : int
        The delay (prediction horizon).
    region : (low, high)
        State box, scalars or ``(n_x,)`` arrays.
    input_region : (low, high), optional
        Input box; default the system's input bounds (required if they are unbounded).
    norm : {np.inf, 1, 2}
        Norm on states (default: max norm, i.e. per-component bounds).
    method : {"interval", "sampled"}
        ``L`` from :func:`lipschitz_bound` (proven, over ``max_boxes`` boxes) or from
        :func:`lipschitz_estimate` times ``safety_factor`` (an estimate).
    samples, seed, safety_factor
        Of the sampled method.
    lipschitz_f : float, optional
        A known Lipschitz constant, used as is, in the (scaled) norm.
    scale : float or (n_x,) array_like, optional
        Measure states in ``||x / scale||``; ``w`` and ``e_tau`` are then in that norm.
    max_boxes : int
        Subdivision of the interval method.

    Returns
    -------
    PredictionErrorBound

    Raises
    ------
    InvalidInputError
        Malformed arguments, an unbounded input without ``input_region``, or a non-finite
        Jacobian in the region.

    Examples
    --------
    >>> import numpy as np
    >>> from delayshield.robust import prediction_error_bound
    >>> from delayshield.systems import double_integrator
    >>> system = double_integrator.make_system(T=0.1)
    >>> b = prediction_error_bound(system, 0.01, 3, (-5.0, 5.0))
    >>> round(b.lipschitz_f, 9), round(b.e_tau, 9), b.estimated  # ||A||_inf = 1 + T
    (1.1, 0.0331, False)
    """
    with CASADI_LOCK:
        system = _system(system)
        order = _norm_order(norm)
        s = _scale(scale, system.n_x)
        wv = _w_norm(w, system.n_x, order, s)
        tau = as_nonnegative_int(tau, "tau", limit="delay")
        factor = _safety_factor(safety_factor)
        method = _method(method)
        xbox = as_box(region, system.n_x, "region")
        sampled = None
        state = inp = None
        if lipschitz_f is not None:
            lip = _positive_number(lipschitz_f, "lipschitz_f")
            used = "given"
        elif method == "interval":
            lip = lipschitz_bound(system.next_state_expr, system.x_sym, system.u_sym, xbox,
                                  input_box(system, input_region), norm=order, scale=s,
                                  max_boxes=max_boxes)
            used = "interval"
        else:
            sampled, state, inp = lipschitz_estimate(
                system.next_state_expr, system.x_sym, system.u_sym, xbox,
                input_box(system, input_region), norm=order, samples=samples, seed=seed,
                scale=s)
            lip = factor * sampled
            used = "sampled"
        errors = error_recursion(lip, wv, tau)
        return PredictionErrorBound(
            e_tau=float(errors[-1]), errors=errors, lipschitz_f=lip, sampled_max=sampled,
            worst_state=state, worst_input=inp, w=wv, tau=tau, norm=order,
            estimated=used == "sampled", scale=s, method=used,
        )


def robust_margin(
    system: DiscreteSystem,
    barrier: HighOrderCBF | Sequence[HighOrderCBF],
    w: Any,
    tau: int,
    region: Any,
    *,
    input_region: Any = None,
    norm: Any = np.inf,
    scale: Any = None,
    method: Method = "interval",
    localize: bool = True,
    max_boxes: int = DEFAULT_MAX_BOXES,
    samples: int = 4096,
    seed: int = 0,
    safety_factor: float = 1.1,
    include_step: bool = True,
    lipschitz_f: float | None = None,
    lipschitz_psi: float | None = None,
    tol: float = CERTIFICATION_TOL,
) -> RobustMargin:
    """The shield margin ``delta`` that keeps the plant safe under model error ``w``, delay ``tau``.

    For a plant ``x(t+1) = f(x(t), v(t)) + d(t)`` with ``d`` in the box ``W``, the
    compensated controller whose every input satisfies ``psi_r(xhat(t + tau), u) >= delta``
    (eq. 18 prediction; Step 2's inputs too) keeps the plant in
    ``C_hat(c) = {psi_j(x, 0) >= c_j, j < r}`` from any start in it, for as long as such
    inputs exist (the theorem of the documentation's *Robustness* page). Per barrier,

    ``delta = c_r + Delta_tau``,  ``c_0 = 0``,  ``c_{j+1} = alpha_{j+1}(c_j) + beta_j + gamma_j``

    (for alphas other than :class:`~delayshield.classk.Linear` and
    :class:`~delayshield.classk.Tanh`: ``c_j - m + beta_j + gamma_j``, ``m`` a proven lower
    bound of ``l - alpha_{j+1}(l)`` over the levels ``l >= c_j`` the region holds), the
    largest over the barriers, where

    * ``beta_j`` bounds ``psi_j(y, 0) - psi_j(y + d, 0)`` over ``d`` in ``W``, for ``y`` near
      the boundary of level ``j`` (``psi_j(y, 0) <= c_j + beta_j``): the disturbance's
      one-step effect on *every* level, not only the top one;
    * ``gamma_j`` bounds ``psi_j(f(x, 0), 0) - psi_j(f(x, u), 0)`` near that boundary: zero at
      the structural relative degree, the input leak of an effective degree
      (``HighOrderCBF(relative_degree=...)``);
    * ``Delta_tau`` bounds ``psi_r(xhat, u) - psi_r(xhat + e, u)`` over the prediction error
      tube ``e in E_k``, ``k <= tau`` (:func:`error_tube`), for ``(xhat, u)`` near the
      boundary (``psi_r <= c_r + Delta``).

    "Near the boundary" is Lemma 1 of the derivation: a drop only matters where it starts
    below the level it could push through, so a branch and bound over the region keeps the
    boxes where the level may be small and bounds the drop there.

    Parameters
    ----------
    system : DiscreteSystem
        The model.
    barrier : HighOrderCBF or sequence of HighOrderCBF
        The shield's barriers (on ``system``).
    w : float or (n_x,) array_like
        The disturbance box: per-component bounds ``|d_i| <= w_i`` (a vector, the tightest
        description), or a number bounding every component (``norm=np.inf``; with
        ``scale=s`` the box ``w s``; a ``norm=1`` or ``norm=2`` ball of radius ``w`` is
        covered by the box of half-width ``w``). ``0`` is allowed (an exact model; an
        effective relative degree still needs its ``gamma``).
    tau : int
        The delay the controller compensates (for the runtime: the shield's own delay
        ``tau_s``).
    region : (low, high)
        A box containing every state the plant visits and the model predicts.
    input_region : (low, high), optional
        The inputs the shield may apply; default the system's input bounds (required
        when they are unbounded).
    norm, scale
        How a scalar ``w`` is read (above); also the norm of ``e_tau``,
        ``lipschitz_f`` and ``lipschitz_psi``.
    method : {"interval", "sampled"}
        ``"interval"`` (default): proven enclosures (:mod:`delayshield.interval`) over a
        branch and bound, the margin is a theorem for the region. ``"sampled"``: the same
        bounds at ``samples`` sampled points times ``safety_factor``, an estimate.
    localize : bool
        Bound the drops only near each level's boundary (Lemma 1; default). ``False``
        bounds them over the whole region (sound, larger).
    max_boxes : int
        Boxes per bound of the branch and bound (more: tighter, slower).
    samples, seed, safety_factor
        Of the sampled method.
    include_step : bool
        ``False`` returns the prediction term ``Delta_tau`` alone, with every threshold 0:
        **not a guarantee** (it ignores the step in which the input acts and every lower
        level), kept as the comparison the documentation makes.
    lipschitz_f : float, optional
        A known Lipschitz constant of ``f`` (norm ``norm``, scaled): the tube becomes the
        norm recursion, boxed.
    lipschitz_psi : float, optional
        A known Lipschitz constant of ``psi_r(., u)`` (dual of the norm): ``Delta_tau =
        L_psi ||radius of E||`` instead of the localised bound.
    tol : float
        The certification tolerance of the shield the margin is for (default the shield's
        default, ``1e-9``; at most ``MAX_TOL``): a shield certifies a refined answer at
        ``psi_r >= margin - tol``, so ``delta`` adds it (``RobustMargin.required_psi`` is
        the theorem's bound, ``delta - tol >= required_psi``).

    Returns
    -------
    RobustMargin

    Raises
    ------
    InvalidInputError
        Malformed arguments, a barrier on another system, unbounded inputs without
        ``input_region``, or an enclosure that is not finite on the region.
    UnsupportedOperationError
        ``method="interval"`` on a graph with an operation that has no interval extension.

    Examples
    --------
    >>> from delayshield.robust import robust_margin
    >>> from delayshield.systems import cruise
    >>> system = cruise.make_system()
    >>> (barrier,) = cruise.make_barriers(system)
    >>> m = robust_margin(system, barrier, [0.01, 0.0], 3, ([0.0, 0.0], [30.0, 100.0]))
    >>> round(m.step_term, 9), round(m.prediction_term, 9), round(m.required_psi, 9)
    (0.018, 0.0144, 0.0324)
    >>> m.delta - m.tol >= m.required_psi       # what Shield(margin=m) certifies
    True
    """
    with CASADI_LOCK:
        system = _system(system)
        items = [barrier] if isinstance(barrier, HighOrderCBF) else list(barrier)
        if not items or not all(isinstance(b, HighOrderCBF) for b in items):
            raise InvalidInputError(
                f"barrier must be a HighOrderCBF or a non-empty sequence of them, got {barrier!r}")
        if any(not system.same_model(b.system) for b in items):
            raise InvalidInputError("every barrier must be built on the given system (the same "
                                    "model: DiscreteSystem.fingerprint)")
        for name, flag in (("include_step", include_step), ("localize", localize)):
            if not isinstance(flag, bool):
                raise InvalidInputError(f"{name} must be a bool, got {flag!r}")
        method = _method(method)
        order = _norm_order(norm)
        s = _scale(scale, system.n_x)
        tau = as_nonnegative_int(tau, "tau", limit="delay")
        factor = _safety_factor(safety_factor)
        max_boxes = as_nonnegative_int(max_boxes, "max_boxes", allow_zero=False)
        samples = as_nonnegative_int(samples, "samples", allow_zero=False)
        xbox = as_box(region, system.n_x, "region")
        ubox = input_box(system, input_region)
        wbox = _w_box(w, system.n_x, s)
        _margin_with_tol(0.0, tol)  # validated before the bounds are computed
        given_psi = None if lipschitz_psi is None else _positive_number(
            lipschitz_psi, "lipschitz_psi")
        tube = error_tube(system, w, tau, xbox, input_region=ubox, scale=s, norm=order,
                          method=method, samples=samples, seed=seed, safety_factor=factor,
                          lipschitz_f=lipschitz_f)
        details = tuple(
            _barrier_margin(system, b, wbox, tube, xbox, ubox, method=method, localize=localize,
                            include_step=include_step, max_boxes=max_boxes, samples=samples,
                            seed=seed, factor=factor, lipschitz_psi=given_psi, order=order, s=s)
            for b in items)
        worst = max(details, key=lambda d: d.delta)
        if tube.jacobian_center is not None:
            assert tube.jacobian_radius is not None
            lip_f = float(_induced((np.abs(tube.jacobian_center) + tube.jacobian_radius)[None],
                                   order, s)[0])
        else:
            lip_f = float(lipschitz_f)  # type: ignore[arg-type]
        lip_psi = given_psi if given_psi is not None else max(
            _psi_lipschitz(b, xbox, ubox, method, order, s, samples, seed, factor) for b in items)
        errors = np.array([float(np.linalg.norm(rk if s is None else rk / s, ord=order))
                           for rk in tube.radii])
        prediction = PredictionErrorBound(
            e_tau=float(errors[-1]), errors=errors, lipschitz_f=lip_f, sampled_max=None,
            worst_state=None, worst_input=None, w=_w_norm(w, system.n_x, order, s), tau=tau,
            norm=order, estimated=tube.estimated, scale=s, method=tube.method)
        from .validity import check_margin  # validity builds on this module

        delta = _margin_with_tol(worst.delta, tol)
        # a margin above every attainable psi_r certifies nothing: say so now, not in the run
        attainable = check_margin(system, items, delta, region, seed=seed,
                                  input_region=input_region, stacklevel=3,
                                  what="robust_margin: the margin delta =")
        return RobustMargin(
            delta=delta, required_psi=worst.delta, tol=float(tol), method=method,
            estimated=method == "sampled", w=wbox, tube=tube,
            e_tau=float(errors[-1]), lipschitz_f=lip_f, lipschitz_psi=float(lip_psi),
            prediction_term=worst.prediction_term, step_term=worst.step_term, details=details,
            prediction=prediction, attainable_psi=attainable,
            region=(xbox[0].copy(), xbox[1].copy()),
            input_region=(ubox[0].copy(), ubox[1].copy()), barriers=tuple(items),
        )


def _margin_with_tol(required: float, tol: Any) -> float:
    """The smallest double ``m >= required + tol`` with ``fl(m - tol) >= required``."""
    from .shield import MAX_TOL  # the shield builds on this module

    t = _positive_number(tol, "tol")
    if t > MAX_TOL:
        raise InvalidInputError(
            f"tol must be a number in [0, {MAX_TOL}] (the shield's certification "
            f"tolerance), got {tol!r}")
    m = float(required) + t
    while m - t < required:  # the sum rounded down: up until the shield's subtraction holds
        m = float(np.nextafter(m, math.inf))
    while (below := float(np.nextafter(m, -math.inf))) - t >= required:
        m = below  # rounded up further than needed
    return m


def _psi_lipschitz(b: HighOrderCBF, xbox: tuple[FloatArray, FloatArray],
                   ubox: tuple[FloatArray, FloatArray], method: Method, order: float,
                   s: FloatArray | None, samples: int, seed: int, factor: float) -> float:
    x, u = b.system.x_sym, b.system.u_sym
    top = b.psi_exprs[b.relative_degree]
    if method == "interval":
        return lipschitz_bound(top, x, u, xbox, ubox, norm=order, scale=s)
    return factor * lipschitz_estimate(top, x, u, xbox, ubox, norm=order, samples=samples,
                                       seed=seed, scale=s)[0]



def estimate_model_error(
    system: DiscreteSystem,
    transitions: Any,
    *,
    holdout: float = 0.2,
    seed: int = 0,
    norm: Any = np.inf,
    rtol: float = 0.05,
    warn: bool = True,
) -> ModelErrorEstimate:
    """Estimate the one-step model error ``w`` from logged transitions of the plant.

    The residuals ``r = x_next - f(x, u)`` are split at random into a fit part and a held-out
    part (fraction ``holdout``). ``w`` is the largest residual norm on the fit part (and
    ``w_components`` the largest absolute residual per component). If the held-out part has
    a residual larger than ``w (1 + rtol)`` (in norm or in any component), ``w``
    underestimates the error: ``underestimates`` is set and, with ``warn``, a
    :class:`ModelErrorWarning` is issued. A sample maximum is an **estimate** of the
    supremum (from below); the check only catches a clearly too small ``w``.

    Parameters
    ----------
    system : DiscreteSystem
        The model ``f``.
    transitions : tuple (X, U, X_next)
        Arrays of shapes ``(N, n_x)``, ``(N, n_u)``, ``(N, n_x)`` of logged data.
    holdout : float
        Held-out fraction in ``[0, 1)`` (``0``: no check).
    seed : int
        Seed of the random split.
    norm : {np.inf, 1, 2}
        Norm of the residuals (default: max norm, so ``w = max(w_components)``).
    rtol : float
        Relative tolerance of the held-out check (``>= 0``): with a held-out fraction ``p``
        the held-out maximum exceeds the fit maximum by chance with probability about
        ``p``, though only by a little when the fit part is large.
    warn : bool
        Issue :class:`ModelErrorWarning` when ``underestimates``.

    Returns
    -------
    ModelErrorEstimate

    Raises
    ------
    InvalidInputError
        Malformed data (shapes, non-finite values) or arguments, or no data left to fit.

    Examples
    --------
    >>> import numpy as np
    >>> from delayshield.robust import estimate_model_error
    >>> from delayshield.systems import double_integrator
    >>> system = double_integrator.make_system()
    >>> rng = np.random.default_rng(1)
    >>> X, U = rng.normal(size=(2000, 4)), rng.uniform(-2, 2, size=(2000, 2))
    >>> X_next = np.array([system.step(x, u) for x, u in zip(X, U)])
    >>> X_next += rng.uniform(-0.01, 0.01, size=X_next.shape)
    >>> est = estimate_model_error(system, (X, U, X_next))
    >>> round(est.w, 3), est.underestimates
    (0.01, False)
    """
    with CASADI_LOCK:
        system = _system(system)
        order = _norm_order(norm)
        try:
            xs, us, xn = (np.asarray(a, dtype=float) for a in transitions)
        except (TypeError, ValueError):
            raise InvalidInputError(
                "transitions must be a tuple (X, U, X_next) of real arrays") from None
        n_x, n_u = system.n_x, system.n_u
        if us.ndim == 1 and n_u == 1:
            us = us[:, None]
        if (xs.ndim != 2 or xs.shape[1] != n_x or xn.shape != xs.shape or us.ndim != 2
                or us.shape != (xs.shape[0], n_u)):
            raise InvalidInputError(
                f"transitions must have shapes (N, {n_x}), (N, {n_u}), (N, {n_x}); got "
                f"{xs.shape}, {us.shape}, {xn.shape}")
        if not (np.isfinite(xs).all() and np.isfinite(us).all() and np.isfinite(xn).all()):
            raise InvalidInputError("transitions must be finite")
        if isinstance(holdout, bool) or not isinstance(holdout, numbers.Real) or not (
                0.0 <= float(holdout) < 1.0):
            raise InvalidInputError(f"holdout must be a number in [0, 1), got {holdout!r}")
        tol = _positive_number(rtol, "rtol")
        n = xs.shape[0]
        n_hold = round(float(holdout) * n)
        if n - n_hold < 1:
            raise InvalidInputError(f"{n} transitions leave nothing to fit with holdout={holdout}")
        predicted = np.empty_like(xn)
        for start in range(0, n, _CHUNK):
            k = min(_CHUNK, n - start)
            out = system.function.map(k)(xs[start:start + k].T, us[start:start + k].T)
            predicted[start:start + k] = np.asarray(out, dtype=float).T
        residuals = xn - predicted
        perm = np.random.default_rng(seed).permutation(n)
        hold, fit = perm[:n_hold], perm[n_hold:]
        fit_norms = _vector_norm(residuals[fit], order)
        w_est = float(fit_norms.max())
        w_comp = np.abs(residuals[fit]).max(axis=0)
        if n_hold:
            hold_w = float(_vector_norm(residuals[hold], order).max())
            hold_comp = np.abs(residuals[hold]).max(axis=0)
            under = bool(hold_w > w_est * (1 + tol)
                         or np.any(hold_comp > w_comp * (1 + tol)))
        else:
            hold_w, hold_comp, under = math.nan, np.full(n_x, np.nan), False
        if under and warn:
            warnings.warn(
                f"the held-out residuals (max {hold_w:.3g}, per component {hold_comp.tolist()}) "
                f"exceed the fitted w = {w_est:.3g} (per component {w_comp.tolist()}) by more "
                f"than rtol = {tol:g}: w underestimates the model error; log more data or "
                "inflate w", ModelErrorWarning, stacklevel=2)
        return ModelErrorEstimate(
            w=w_est, w_components=w_comp, holdout_w=hold_w, holdout_components=hold_comp,
            underestimates=under, n_fit=int(fit.size), n_holdout=int(n_hold), norm=order,
            residuals=residuals, holdout_indices=np.sort(hold),
        )
