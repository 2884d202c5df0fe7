"""Model error over the prediction horizon, and the robust margin it calls for.

The compensated controller acts on the prediction ``xhat(t + tau)`` of eq. 18, rolled out on
the *model* ``f``. If the plant differs from the model by at most ``w`` per step,

``||x_plant(t+1) - f(x(t), u(t - tau))|| <= w``,

the prediction error ``e_k = ||x(t+k) - xhat(t+k)||`` obeys, on a convex region where ``f`` is
``L``-Lipschitz in ``x`` (for every input of the input box),

``e_k <= L e_{k-1} + w``,  ``e_0 = 0``,  so  ``e_tau <= w (L^tau - 1) / (L - 1)``

(``tau w`` for ``L = 1``). A shield margin ``delta >= L_psi e_tau``, with ``L_psi`` the
Lipschitz constant of ``psi_r(., u)`` (eq. 3), makes ``psi_r(x(t+tau), u) >= 0`` at the
plant's state whenever the shield certified ``psi_r(xhat(t+tau), u) >= delta``.

What is guaranteed and what is estimated
----------------------------------------
* The recursion and the margin are exact consequences of the mean-value theorem **given** a
  valid ``w`` and valid Lipschitz constants on a convex box that contains the plant's and
  the model's states over the horizon.
* The Lipschitz constants computed here are **estimates**: the largest induced norm of the
  exact (CasADi) Jacobian over sampled points of the box (uniform samples, the box corners
  when there are at most 2^12 of them, and the centre), times ``safety_factor``. A sample
  maximum is a lower bound of the true supremum; the factor is a heuristic allowance, not a
  proof. Pass ``lipschitz_f=`` / ``lipschitz_psi=`` to use constants you have proved.
* ``w`` from :func:`estimate_model_error` is the largest residual seen in logged data: an
  estimate too. Its held-out check detects a ``w`` that is clearly too small; it cannot
  prove that ``w`` is large enough.

Norms: ``norm=np.inf`` (default) measures states in the max norm (``w`` is then a bound on
every component of the one-step error); ``norm=1`` and ``norm=2`` are offered too. ``L_f``
is the induced matrix norm of ``df/dx``, ``L_psi`` the dual norm of ``dpsi_r/dx``
(1-norm of the gradient for the max norm).

Scaled norms: ``scale=s`` (a positive ``(n_x,)`` vector) measures states in
``||x||_s = ||x / s||`` (componentwise division), i.e. the same recursion in the
coordinates ``y = S^-1 x`` with ``S = diag(s)``: ``L_f`` becomes the norm of
``S^-1 (df/dx) S`` and ``L_psi`` the dual norm of ``(dpsi_r/dx) S``. When the one-step error
differs by orders of magnitude between components (a position error of ``1e-5`` beside an
angular-velocity error of ``1e-2``), ``scale = w_components`` makes ``w = 1`` in every
scaled component instead of bounding every component by the largest one, which can shrink
the margin by as much as that ratio. The guarantee is unchanged: any positive scale gives a
valid bound, the best one depends on the system.
"""

from __future__ import annotations

import math
import numbers
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ._tracing import as_nonnegative_int
from .barrier import HighOrderCBF
from .errors import InvalidInputError
from .system import DiscreteSystem

__all__ = [
    "BarrierMargin",
    "ModelErrorEstimate",
    "ModelErrorWarning",
    "PredictionErrorBound",
    "RobustMargin",
    "as_box",
    "error_recursion",
    "estimate_model_error",
    "input_box",
    "lipschitz_estimate",
    "prediction_error_bound",
    "robust_margin",
]

FloatArray = NDArray[np.float64]
_CHUNK = 4096
_MAX_CORNERS = 4096


class ModelErrorWarning(UserWarning):
    """The held-out residuals of :func:`estimate_model_error` exceed the fitted ``w``."""


# --------------------------------------------------------------------------- validation
def _norm_order(norm: Any) -> float:
    if isinstance(norm, bool) or norm not in (1, 2, np.inf, math.inf, "inf"):
        raise InvalidInputError(f"norm must be 1, 2 or np.inf, got {norm!r}")
    return math.inf if norm in (np.inf, "inf") else float(norm)


def _dual(order: float) -> float:
    return {1.0: math.inf, 2.0: 2.0, math.inf: 1.0}[order]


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


def _w_norm(w: Any, n_x: int, order: float, scale: FloatArray | None = None) -> float:
    """``w`` as a bound in the chosen norm: a scalar as is, a per-component vector via its norm
    (of ``w / scale`` for a scaled norm)."""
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
    return float(np.linalg.norm(arr if scale is None else arr / scale, ord=order))


def _samples(lo: FloatArray, hi: FloatArray, n: int, rng: np.random.Generator) -> FloatArray:
    """Uniform samples of the box plus its centre and, if there are few, its corners."""
    dim = lo.shape[0]
    points = [rng.uniform(lo, hi, size=(n, dim)), ((lo + hi) / 2)[None, :]]
    if 2**dim <= _MAX_CORNERS:
        bits = (np.arange(2**dim)[:, None] >> np.arange(dim)[None, :]) & 1
        points.append(np.where(bits == 1, hi, lo))
    return np.vstack(points)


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
    supremum), not a bound.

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
    order = _norm_order(norm)
    n_x, n_u = x.numel(), u.numel()
    xlo, xhi = as_box(region, n_x, "region")
    ulo, uhi = as_box(input_region, n_u, "input_region")
    samples = as_nonnegative_int(samples, "samples", allow_zero=False)
    s = _scale(scale, n_x)
    if s is not None and expr.numel() not in (1, n_x):
        raise InvalidInputError(
            f"a scaled norm needs a scalar expression or one of {n_x} entries (the state), "
            f"got {expr.numel()}")
    rng = np.random.default_rng(seed)
    points = _samples(np.concatenate([xlo, ulo]), np.concatenate([xhi, uhi]), samples, rng)
    jac = ca.Function("lipschitz_jac", [x, u], [ca.jacobian(expr, x)])
    rows = expr.numel()
    scalar = rows == 1
    best, where = -math.inf, 0
    values = np.empty(points.shape[0])
    for start in range(0, points.shape[0], _CHUNK):
        chunk = points[start:start + _CHUNK]
        k = chunk.shape[0]
        out = np.asarray(jac.map(k)(chunk[:, :n_x].T, chunk[:, n_x:].T), dtype=float)
        stack = out.reshape(rows, k, n_x).transpose(1, 0, 2)
        if s is not None:
            stack = stack * s[None, None, :]
            if not scalar:
                stack = stack / s[None, :, None]
        if scalar:
            vals = _vector_norm(stack[:, 0, :], _dual(order))
        else:
            vals = _matrix_norms(stack, order)
        values[start:start + k] = vals
    if not np.isfinite(values).all():
        bad = points[int(np.argmax(~np.isfinite(values)))]
        raise InvalidInputError(
            f"the Jacobian is not finite at state {bad[:n_x].tolist()}, input "
            f"{bad[n_x:].tolist()} of the region; shrink the region"
        )
    where = int(np.argmax(values))
    best = float(values[where])
    return best, points[where, :n_x].copy(), points[where, n_x:].copy()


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
    """Result of :func:`prediction_error_bound`.

    Attributes
    ----------
    e_tau : float
        Bound on ``||x(t + tau) - xhat(t + tau)||`` (eq. 18), in the norm ``norm``.
    errors : (tau + 1,) ndarray
        ``e_0 = 0, e_1 = w, ..., e_tau``.
    lipschitz_f : float
        The ``L`` used: the sampled maximum times ``safety_factor``, or the given constant.
    sampled_max : float or None
        The sampled maximum of ``||df/dx||`` (``None`` if ``L`` was given).
    worst_state, worst_input : ndarray or None
        Where the sampled maximum was found.
    w : float
        The one-step error bound in the norm ``norm``.
    tau : int
    norm : float
        ``1.0``, ``2.0`` or ``inf``.
    estimated : bool
        True when ``L`` comes from samples (an estimate); False when it was given.
    scale : (n_x,) ndarray or None
        The scale of a scaled norm ``||x / scale||`` (``None``: unscaled).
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


@dataclass(frozen=True, kw_only=True)
class BarrierMargin:
    """The margin one barrier needs (an entry of ``RobustMargin.details``).

    Attributes
    ----------
    name : str
        The barrier's name.
    relative_degree : int
    lipschitz_psi : float
        ``L_psi``: Lipschitz constant of ``psi_r(., u)`` in ``x`` (dual norm of the gradient,
        over the region x input box), times ``safety_factor`` when estimated.
    lipschitz_lower : float
        Lipschitz constant of ``psi_{r-1}(., 0)`` (``h`` itself for ``r = 1``), used by the
        step term.
    prediction_term : float
        ``L_psi * e_tau``.
    step_term : float
        ``lipschitz_lower * w`` if ``include_step`` else ``0``.
    delta : float
        ``prediction_term + step_term``.
    """

    name: str
    relative_degree: int
    lipschitz_psi: float
    lipschitz_lower: float
    prediction_term: float
    step_term: float
    delta: float


@dataclass(frozen=True, kw_only=True)
class RobustMargin:
    """Result of :func:`robust_margin`: pass ``Shield(..., margin=result.delta)``.

    Attributes
    ----------
    delta : float
        The margin: the largest ``delta`` over the barriers.
    e_tau : float
        The prediction error bound (see :class:`PredictionErrorBound`).
    lipschitz_f : float
        ``L`` of ``f`` in ``x``.
    lipschitz_psi : float
        The largest ``L_psi`` over the barriers.
    prediction_term : float
        The part of ``delta`` due to the prediction error, ``L_psi * e_tau`` (the barrier
        with the largest ``delta``).
    step_term : float
        The part due to the error of the step in which the input is applied.
    details : tuple of BarrierMargin
        One entry per barrier.
    prediction : PredictionErrorBound
    attainable_psi : float
        See below.
    """

    delta: float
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


# --------------------------------------------------------------------------- public API
def prediction_error_bound(
    system: DiscreteSystem,
    w: Any,
    tau: int,
    region: Any,
    *,
    input_region: Any = None,
    norm: Any = np.inf,
    samples: int = 4096,
    seed: int = 0,
    safety_factor: float = 1.1,
    lipschitz_f: float | None = None,
    scale: Any = None,
) -> PredictionErrorBound:
    """Bound the error of the ``tau``-step prediction (eq. 18) under a one-step model error ``w``.

    ``e_k = L e_{k-1} + w``, ``e_0 = 0``; ``e_tau = w (L^tau - 1) / (L - 1)`` (``tau w`` if
    ``L = 1``). The recursion is exact given a valid ``w`` and a valid ``L`` on a convex box
    containing the plant's and the model's states over the horizon. ``L`` is
    **estimated** (the largest induced norm of the CasADi Jacobian ``df/dx`` over sampled
    states of ``region`` and inputs of ``input_region``, times ``safety_factor``) unless
    ``lipschitz_f`` is given.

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
    samples : int
        Uniform samples of the box (corners and centre added).
    seed : int
        Sampler seed.
    safety_factor : float
        ``>= 1``; multiplies the sampled maximum (an allowance for unsampled points, not a
        proof).
    lipschitz_f : float, optional
        A known Lipschitz constant; used as is (no sampling, ``estimated=False``), in the
        (scaled) norm.
    scale : float or (n_x,) array_like, optional
        Measure states in the scaled norm ``||x / scale||`` (see the module notes); ``w``
        and ``e_tau`` are then in that norm. ``scale = w_components`` of a
        :class:`ModelErrorEstimate` makes every component's error count by its own size.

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
    >>> b = prediction_error_bound(system, 0.01, 3, (-5.0, 5.0), safety_factor=1.0)
    >>> round(b.lipschitz_f, 12), round(b.e_tau, 12)      # ||A||_inf = 1 + T
    (1.1, 0.0331)
    """
    system = _system(system)
    order = _norm_order(norm)
    s = _scale(scale, system.n_x)
    wv = _w_norm(w, system.n_x, order, s)
    tau = as_nonnegative_int(tau, "tau", limit="delay")
    factor = _positive_number(safety_factor, "safety_factor")
    if factor < 1.0:
        raise InvalidInputError(f"safety_factor must be >= 1, got {safety_factor!r}")
    xbox = as_box(region, system.n_x, "region")
    if lipschitz_f is not None:
        lip = _positive_number(lipschitz_f, "lipschitz_f")
        sampled = None
        state = inp = None
    else:
        ubox = input_box(system, input_region)
        sampled, state, inp = lipschitz_estimate(
            system.next_state_expr, system.x_sym, system.u_sym, xbox, ubox, norm=order,
            samples=samples, seed=seed, scale=s)
        lip = factor * sampled
    errors = error_recursion(lip, wv, tau)
    return PredictionErrorBound(
        e_tau=float(errors[-1]), errors=errors, lipschitz_f=lip, sampled_max=sampled,
        worst_state=state, worst_input=inp, w=wv, tau=tau, norm=order,
        estimated=lipschitz_f is None, scale=s,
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
    samples: int = 4096,
    seed: int = 0,
    safety_factor: float = 1.1,
    include_step: bool = True,
    lipschitz_f: float | None = None,
    lipschitz_psi: float | None = None,
    scale: Any = None,
) -> RobustMargin:
    """The shield margin ``delta`` that absorbs a one-step model error ``w`` under delay ``tau``.

    ``delta = L_psi e_tau + L_lower w`` per barrier, the largest over the barriers, where

    * ``e_tau`` is :func:`prediction_error_bound` (the error of ``xhat(t + tau)``, eq. 18);
    * ``L_psi`` is the Lipschitz constant of ``psi_r(x, u)`` (eq. 3) in ``x`` over ``region``
      x ``input_region``, so that ``|psi_r(x(t+tau), u) - psi_r(xhat(t+tau), u)| <= L_psi
      e_tau``: an input the shield certifies with ``psi_r(xhat, u) >= delta`` satisfies
      ``psi_r >= 0`` (eq. 6) at the plant's state;
    * the step term ``L_lower w`` (``include_step=True``, default), with ``L_lower`` the
      Lipschitz constant of ``psi_{r-1}(x, 0)``, covers the error of the step in which the
      input is applied: then the *plant's* top-level condition
      ``psi_{r-1}(x(t+1)) - psi_{r-1}(x(t)) + alpha_r(psi_{r-1}(x(t))) >= 0`` holds. For
      ``r = 1`` (``psi_0 = h``) this keeps ``C = {h >= 0}`` invariant for the plant (for
      as long as permissive inputs exist). For ``r >= 2`` the lower levels
      ``psi_j, j < r - 1`` still lose up to ``L_j w`` per step, which no margin on ``psi_r``
      can prevent: expect violations of order ``w / a`` at most, not a guarantee. With
      ``include_step=False``, ``delta = L_psi e_tau`` exactly (prediction error only; note
      that it is 0 at ``tau = 0``).

    All of this is exact given valid ``w`` and Lipschitz constants on a convex region that
    contains the states visited and predicted; the constants computed here are sampled
    **estimates** (see :func:`lipschitz_estimate`) unless given.

    Parameters
    ----------
    system : DiscreteSystem
        The model.
    barrier : HighOrderCBF or sequence of HighOrderCBF
        The shield's barriers (on ``system``).
    w, tau, region, input_region, norm, samples, seed, safety_factor, lipschitz_f
        As for :func:`prediction_error_bound`.
    include_step : bool
        Add the step term (see above).
    lipschitz_psi : float, optional
        A known ``L_psi`` for every barrier (then ``L_lower`` is still sampled when
        ``include_step``).
    scale : float or (n_x,) array_like, optional
        The scaled norm ``||x / scale||`` for ``w``, ``e_tau`` and every Lipschitz constant
        (see :func:`prediction_error_bound`); the margin ``delta`` is in units of ``psi``
        either way.

    Returns
    -------
    RobustMargin

    Raises
    ------
    InvalidInputError
        Malformed arguments, a barrier on another system, or unbounded inputs without
        ``input_region``.

    Examples
    --------
    >>> from delayshield.robust import robust_margin
    >>> from delayshield.systems import cruise
    >>> system = cruise.make_system()
    >>> (barrier,) = cruise.make_barriers(system)
    >>> m = robust_margin(system, barrier, 0.01, 3, ([0.0, 0.0], [30.0, 100.0]),
    ...                   safety_factor=1.0)
    >>> round(m.e_tau, 6), round(m.lipschitz_psi, 6), round(m.delta, 6)
    (0.0331, 0.66, 0.049846)
    """
    system = _system(system)
    items = [barrier] if isinstance(barrier, HighOrderCBF) else list(barrier)
    if not items or not all(isinstance(b, HighOrderCBF) for b in items):
        raise InvalidInputError(
            f"barrier must be a HighOrderCBF or a non-empty sequence of them, got {barrier!r}")
    if any(not system.same_model(b.system) for b in items):
        raise InvalidInputError("every barrier must be built on the given system (the same "
                                "model: DiscreteSystem.fingerprint)")
    if not isinstance(include_step, bool):
        raise InvalidInputError(f"include_step must be a bool, got {include_step!r}")
    order = _norm_order(norm)
    prediction = prediction_error_bound(
        system, w, tau, region, input_region=input_region, norm=order, samples=samples,
        seed=seed, safety_factor=safety_factor, lipschitz_f=lipschitz_f, scale=scale)
    s = prediction.scale
    factor = float(safety_factor)
    xbox = as_box(region, system.n_x, "region")
    ubox = input_box(system, input_region)
    zero_box = (np.zeros(system.n_u), np.zeros(system.n_u))
    given_psi = None if lipschitz_psi is None else _positive_number(
        lipschitz_psi, "lipschitz_psi")
    details = []
    x, u = system.x_sym, system.u_sym
    for b in items:
        r = b.relative_degree
        if given_psi is None:
            lip_psi = factor * lipschitz_estimate(
                b.psi_exprs[r], x, u, xbox, ubox, norm=order, samples=samples, seed=seed,
                scale=s)[0]
        else:
            lip_psi = given_psi
        if include_step:
            lower = ca.substitute(b.psi_exprs[r - 1], u, ca.DM.zeros(system.n_u))
            lip_lower = factor * lipschitz_estimate(
                lower, x, u, xbox, zero_box, norm=order, samples=samples, seed=seed,
                scale=s)[0]
        else:
            lip_lower = 0.0
        pred_term = lip_psi * prediction.e_tau
        step_term = lip_lower * prediction.w if include_step else 0.0
        details.append(BarrierMargin(
            name=b.name, relative_degree=r, lipschitz_psi=lip_psi, lipschitz_lower=lip_lower,
            prediction_term=pred_term, step_term=step_term, delta=pred_term + step_term))
    worst = max(details, key=lambda d: d.delta)
    from .validity import check_margin  # validity builds on this module

    # a margin above every attainable psi_r certifies nothing: say so now, not in the run
    attainable = check_margin(system, items, worst.delta, region, seed=seed,
                              input_region=input_region, stacklevel=3,
                              what="robust_margin: the margin delta =")
    return RobustMargin(
        delta=worst.delta, e_tau=prediction.e_tau, lipschitz_f=prediction.lipschitz_f,
        lipschitz_psi=max(d.lipschitz_psi for d in details),
        prediction_term=worst.prediction_term, step_term=worst.step_term,
        details=tuple(details), prediction=prediction, attainable_psi=attainable,
    )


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
