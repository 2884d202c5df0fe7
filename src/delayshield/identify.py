"""Models from data: least-squares identification of ``x(t+1) = f(x(t), u(t))``.

A plant without a model (a simulator, a real machine) still yields transitions
``(x, u, x_next)``. :func:`identify` fits

``x_next = x + W phi(x, u)``  (``increment=True``, default)  or  ``x_next = W phi(x, u)``

by linear least squares on features ``phi``: by default the affine features
``[x, u, 1]`` (so ``x_next = A x + B u + c``), or any features written like a model, with
arithmetic and ``numpy`` or ``casadi`` math (``np.sin(x[0])``). The features are traced
once with CasADi (as :class:`~delayshield.system.DiscreteSystem` traces ``f``); the data
are evaluated with that traced graph and the returned system is built from it, so the
fitted model and the model the shield uses are the same expression, and barriers,
relative degrees and code generation work on it as on a hand-written model.

The fit is checked on transitions it did not see (a random ``validation`` fraction or an
explicit validation set): their residuals give the one-step model error ``w`` through
:func:`~delayshield.robust.estimate_model_error`, which
:func:`~delayshield.robust.robust_margin` turns into a shield margin
(:meth:`IdentifiedModel.robust_margin`). That ``w`` is a sample maximum, an **estimate**
of the supremum from below, valid for states and inputs like those of the data: it says
nothing about regions the data did not visit.
"""

from __future__ import annotations

import math
import numbers
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ._casadi_lock import CASADI_LOCK
from ._tracing import as_nonnegative_int, to_sx, trace
from .barrier import HighOrderCBF
from .errors import InvalidInputError, TracingError, UnattainableMarginWarning
from .robust import (
    ModelErrorEstimate,
    ModelErrorWarning,
    RobustMargin,
    estimate_model_error,
    robust_margin,
)
from .system import BoundsLike, DiscreteSystem, validate_dimensions

__all__ = [
    "DataRegion",
    "ExcludedTransitions",
    "FitStatistics",
    "IdentificationWarning",
    "IdentifiedModel",
    "collect_transitions",
    "identify",
    "transitions_from_trajectories",
]

FloatArray = NDArray[np.float64]
Transitions = tuple[FloatArray, FloatArray, FloatArray]
_CHUNK = 4096
_COND_WARN = 1e10
_JUMP_QUANTILE = 0.9


class IdentificationWarning(UserWarning):
    """A fit is ill-conditioned or rank deficient, or its error is estimated from training data."""


# --------------------------------------------------------------------------- results
@dataclass(frozen=True, kw_only=True)
class FitStatistics:
    """Residuals ``x_next - f_hat(x, u)`` of a model on a set of transitions.

    Attributes
    ----------
    n : int
        Number of transitions.
    rms : (n_x,) ndarray
        Root mean square residual of each state component.
    max_abs : (n_x,) ndarray
        Largest absolute residual of each component.
    max_norm : float
        Largest residual norm (in the norm of the fit, default max norm).
    r_squared : (n_x,) ndarray
        ``1 - sum(residual^2) / sum((target - mean(target))^2)`` per component, with the
        target the one the fit explains (``x_next - x`` for ``increment=True``, else
        ``x_next``); ``nan`` for a constant target.
    residuals : (n, n_x) ndarray
        ``x_next - f_hat(x, u)``.
    """

    n: int
    rms: FloatArray
    max_abs: FloatArray
    max_norm: float
    r_squared: FloatArray
    residuals: FloatArray


@dataclass(frozen=True, kw_only=True)
class ExcludedTransitions:
    """Which transitions :func:`identify` left out (or only flagged), and why.

    Attributes
    ----------
    n_given : int
        Number of transitions given (training data, or the explicit validation set).
    indices : (k,) ndarray of int
        Their positions in the data as given, sorted.
    reasons : tuple of str
        One line per index: the criterion and the evidence (``"saturation: x_next[1] =
        8 is the largest value of that component, reached by 41 transitions"``).
    counts : tuple of (str, int)
        Transitions per criterion: ``"saturation"``, ``"jump"``, ``"input_bounds"``,
        ``"user"``.
    applied : bool
        Whether they were left out of the fit and of ``w`` (``False``: ``exclude=None``,
        detected and reported only).
    """

    n_given: int
    indices: NDArray[np.int64]
    reasons: tuple[str, ...]
    counts: tuple[tuple[str, int], ...]
    applied: bool

    @property
    def n(self) -> int:
        """Number of transitions excluded (or flagged)."""
        return int(self.indices.size)

    def summary(self) -> str:
        """One line: how many, by which criterion."""
        if not self.n:
            return f"none of the {self.n_given} transitions excluded"
        parts = ", ".join(f"{k}: {v}" for k, v in self.counts)
        verb = "excluded" if self.applied else "flagged (not excluded)"
        return f"{self.n} of {self.n_given} transitions {verb} ({parts})"


@dataclass(frozen=True, kw_only=True)
class DataRegion:
    """The data a model error ``w`` was computed from: what it holds for.

    Attributes
    ----------
    n : int
        Number of transitions.
    source : {"validation", "training"}
        Which transitions.
    state_low, state_high : (n_x,) ndarray
        The box of their states ``x``.
    input_low, input_high : (n_u,) ndarray
        The box of their inputs ``u``.
    excluded : int
        Transitions of that set left out (saturations, jumps, ...): ``w`` says nothing
        about them.
    """

    n: int
    source: str
    state_low: FloatArray
    state_high: FloatArray
    input_low: FloatArray
    input_high: FloatArray
    excluded: int

    def contains(self, x: Any, u: Any | None = None) -> bool:
        """Whether ``x`` (and ``u``) lie in the data's box (a necessary condition only)."""
        xa = np.asarray(x, dtype=float).ravel()
        ok = bool(np.all(xa >= self.state_low) and np.all(xa <= self.state_high))
        if u is not None:
            ua = np.asarray(u, dtype=float).ravel()
            ok = ok and bool(np.all(ua >= self.input_low) and np.all(ua <= self.input_high))
        return ok

    def describe(self) -> str:
        """A sentence for reports."""
        def box(lo: FloatArray, hi: FloatArray) -> str:
            return ", ".join(f"[{a:.3g}, {b:.3g}]" for a, b in zip(lo, hi, strict=True))

        left = (f"; {self.excluded} transitions of the data were excluded (see "
                "IdentifiedModel.excluded) and are not covered") if self.excluded else ""
        states = box(self.state_low, self.state_high)
        return (f"{self.n} {self.source} transitions, states in {states}"
                f", inputs in {box(self.input_low, self.input_high)}{left}")


@dataclass(frozen=True, kw_only=True, eq=False)
class IdentifiedModel:
    """Result of :func:`identify`: the model, its coefficients, and how well it fits.

    Attributes
    ----------
    system : DiscreteSystem
        The identified model ``x_next = x + W phi(x, u)`` (or ``W phi(x, u)``), a traced
        CasADi model like a hand-written one.
    weights : (n_x, n_features) ndarray
        ``W``.
    feature_names : tuple of str
        A label for each feature (``"x[0]"``, ``"u[0]"``, ``"1"`` for the defaults).
    increment : bool
        Whether ``W phi`` predicts the increment ``x_next - x``.
    A, B, c : ndarray or None
        For the affine default features, ``x_next = A x + B u + c`` (``A`` includes the
        identity when ``increment``); ``None`` for other features (use
        :meth:`DiscreteSystem.linearize <delayshield.system.DiscreteSystem.linearize>`).
    regularization : float
        The ridge weight ``lambda``.
    rank : int
        Numerical rank of the column-scaled feature matrix of the training data.
    condition_number : float
        Its condition number (``inf`` when rank deficient): large values mean features
        that the data cannot tell apart.
    singular_values : (n_features,) ndarray
        Its singular values, largest first.
    training : FitStatistics
        Residuals on the transitions used for the fit.
    validation : FitStatistics or None
        Residuals on the held-out transitions (``None`` without any).
    error : ModelErrorEstimate
        :func:`~delayshield.robust.estimate_model_error` on the validation transitions (on
        the training transitions when there are none, see ``error_source``).
    error_source : {"validation", "training"}
        Which transitions ``error`` comes from; ``"training"`` underestimates.
    w : float
        The one-step error bound for :func:`~delayshield.robust.robust_margin`: the largest
        residual norm of all the transitions ``error`` was computed from, i.e.
        ``max(error.w, error.holdout_w)``. An estimate (a sample maximum), not a bound.
    w_components : (n_x,) ndarray
        The largest absolute residual of each component over the same transitions.
    w_holds_on : DataRegion
        The transitions ``w`` was computed from (their number, their state and input
        box, and how many of that set were excluded): ``w`` says nothing outside them.
    periodic : tuple of (int, float)
        The periodic state components and their periods: their differences are taken on
        the circle (``x_next - x`` wrapped into ``[-P/2, P/2)``).
    excluded : ExcludedTransitions
        The training data's transitions that were excluded (or, ``exclude=None``, only
        flagged), with the reason of each.
    validation_excluded : ExcludedTransitions or None
        The same for an explicit validation set.
    """

    system: DiscreteSystem
    weights: FloatArray
    feature_names: tuple[str, ...]
    increment: bool
    A: FloatArray | None
    B: FloatArray | None
    c: FloatArray | None
    regularization: float
    rank: int
    condition_number: float
    singular_values: FloatArray
    training: FitStatistics
    validation: FitStatistics | None
    error: ModelErrorEstimate
    error_source: Literal["validation", "training"]
    w: float
    w_components: FloatArray
    w_holds_on: DataRegion
    periodic: tuple[tuple[int, float], ...] = ()
    excluded: ExcludedTransitions
    validation_excluded: ExcludedTransitions | None = None

    @property
    def n_features(self) -> int:
        """Number of features (columns of ``weights``)."""
        return int(self.weights.shape[1])

    def model_error(self, transitions: Any, **kwargs: Any) -> ModelErrorEstimate:
        """:func:`~delayshield.robust.estimate_model_error` of ``system`` on new data.

        Parameters
        ----------
        transitions
            As for :func:`identify`.
        **kwargs
            ``holdout``, ``seed``, ``norm``, ``rtol``, ``warn`` of
            :func:`~delayshield.robust.estimate_model_error`.
        """
        data = _as_transitions(transitions, self.system.n_x, self.system.n_u, "transitions")
        return estimate_model_error(self.system, _unwrap(data, dict(self.periodic)), **kwargs)

    def robust_margin(
        self,
        barrier: HighOrderCBF | Sequence[HighOrderCBF],
        tau: int,
        region: Any,
        *,
        scaled: bool = True,
        **kwargs: Any,
    ) -> RobustMargin:
        """:func:`~delayshield.robust.robust_margin` of ``system`` with the identified error.

        Parameters
        ----------
        barrier : HighOrderCBF or sequence of HighOrderCBF
            Barriers built on ``system``.
        tau : int
            The delay.
        region : (low, high)
            The state box the loop stays in (it should lie inside the data's range).
        scaled : bool
            Also try norms scaled by the components' errors (default): with
            ``scale = max(w_components, f max(w_components))`` for ``f`` in 0.1, 0.01 and
            0.001 each component's one-step error counts by its own size instead of
            bounding every component by the largest, ``self.w``. Every scale gives a valid
            bound (given the same sampled Lipschitz estimates), so the smallest margin of
            these and of the unscaled norm is returned; its ``prediction.scale`` says
            which (``None``: unscaled). ``scaled=False``, ``w=`` or ``scale=``: the one
            given.
        **kwargs
            Other arguments of :func:`~delayshield.robust.robust_margin`; ``norm``
            defaults to the norm of ``error``, ``w`` may be overridden (e.g. inflated).

        Returns
        -------
        RobustMargin
            Pass ``Shield(barrier, margin=result.delta)``.
        """
        kwargs.setdefault("norm", self.error.norm)
        if "w" in kwargs or "scale" in kwargs or not scaled:
            w = kwargs.pop("w", self.w)
            return robust_margin(self.system, barrier, w, tau, region, **kwargs)
        # Every positive scale gives a valid bound; the best one depends on the coupling of
        # the components (a component with no error next to one it is driven by makes a
        # pure w_components scale blow up), so try a few and keep the smallest margin.
        comps = np.asarray(self.w_components, dtype=float)
        with warnings.catch_warnings():  # judged once, on the margin kept
            warnings.simplefilter("ignore", UnattainableMarginWarning)
            best = robust_margin(self.system, barrier, self.w, tau, region, **kwargs)
            top = float(comps.max())
            if top > 0:
                for floor in (1e-1, 1e-2, 1e-3):
                    candidate = robust_margin(self.system, barrier, comps, tau, region,
                                              scale=np.maximum(comps, floor * top), **kwargs)
                    if candidate.delta < best.delta:
                        best = candidate
        if best.delta > best.attainable_psi:
            warnings.warn(
                f"IdentifiedModel.robust_margin: the margin delta = {best.delta:.4g} exceeds "
                f"the largest psi_r attainable on sampled states of C_hat in the region "
                f"({best.attainable_psi:.4g}): a shield with it certifies nothing there; "
                "collect more (or more accurate) data, or shrink the delay or the region",
                UnattainableMarginWarning, stacklevel=2)
        return best

    def __repr__(self) -> str:
        val = "" if self.validation is None else (
            f", validation_rms={np.round(self.validation.rms, 6).tolist()}")
        return (f"IdentifiedModel(system={self.system!r}, n_features={self.n_features}, "
                f"training_rms={np.round(self.training.rms, 6).tolist()}{val}, "
                f"w={self.w:.6g}, excluded={self.excluded.n})")

    def report(self) -> str:
        """What was fitted, what was left out and why, and on what data ``w`` holds."""
        lines = [f"w = {self.w:.4g} ({self.error.norm!s} norm), per component "
                 f"{np.array2string(self.w_components, precision=3)}",
                 f"w holds on {self.w_holds_on.describe()}",
                 f"training data: {self.excluded.summary()}"]
        if self.validation_excluded is not None:
            lines.append(f"validation data: {self.validation_excluded.summary()}")
        if self.periodic:
            lines.append("periodic components: " + ", ".join(
                f"x[{i}] (period {p:.6g})" for i, p in self.periodic))
        shown = self.excluded.reasons[:5]
        lines += [f"  {r}" for r in shown]
        if self.excluded.n > len(shown):
            lines.append(f"  ... and {self.excluded.n - len(shown)} more (see .excluded)")
        return "\n".join(lines)


# --------------------------------------------------------------------------- data
def _as_transitions(transitions: Any, n_x: int | None, n_u: int | None,
                    what: str) -> Transitions:
    """``(X, U, X_next)`` as float arrays of shapes ``(N, n_x), (N, n_u), (N, n_x)``.

    Accepts a tuple ``(X, U, X_next)`` of arrays (a tuple of exactly three entries whose
    first entry is 2-D) or a sequence of ``(x, u, x_next)`` tuples. Non-finite values are
    refused, naming the first offending transition.
    """
    if isinstance(transitions, (str, bytes)) or not hasattr(transitions, "__len__"):
        raise InvalidInputError(
            f"{what} must be a tuple (X, U, X_next) of arrays or a sequence of (x, u, x_next) "
            f"tuples, got {type(transitions).__name__}")
    arrays = (isinstance(transitions, tuple) and len(transitions) == 3
              and np.ndim(transitions[0]) == 2)
    try:
        if arrays:
            xs, us, xn = (np.array(a, dtype=float) for a in transitions)
        else:
            if len(transitions) == 0:
                raise InvalidInputError(f"{what} is empty")
            rows = []
            for k, item in enumerate(transitions):
                if not isinstance(item, (tuple, list)) or len(item) != 3:
                    raise InvalidInputError(
                        f"{what}[{k}] must be a tuple (x, u, x_next), got {item!r}")
                rows.append([np.atleast_1d(np.asarray(v, dtype=float)).ravel() for v in item])
            xs, us, xn = (np.array([r[j] for r in rows]) for j in range(3))
    except (TypeError, ValueError) as exc:
        if isinstance(exc, InvalidInputError):
            raise
        raise InvalidInputError(
            f"{what} must hold real numbers of consistent shapes: {exc}") from None
    if us.ndim == 1:
        us = us[:, None]
    if xs.ndim != 2 or xn.ndim != 2 or us.ndim != 2:
        raise InvalidInputError(
            f"{what}: X, U, X_next must be 2-D (N rows), got shapes {xs.shape}, {us.shape}, "
            f"{xn.shape}")
    n = xs.shape[0]
    if n == 0:
        raise InvalidInputError(f"{what} is empty")
    nx = xs.shape[1] if n_x is None else n_x
    nu = us.shape[1] if n_u is None else n_u
    if xs.shape != (n, nx) or xn.shape != (n, nx) or us.shape != (n, nu):
        raise InvalidInputError(
            f"{what} must have shapes (N, {nx}), (N, {nu}), (N, {nx}) for n_x={nx}, "
            f"n_u={nu}; got {xs.shape}, {us.shape}, {xn.shape}")
    for label, arr in (("x", xs), ("u", us), ("x_next", xn)):
        bad = ~np.isfinite(arr).all(axis=1)
        if bad.any():
            k = int(np.argmax(bad))
            raise InvalidInputError(
                f"{what}: transition {k} has a non-finite {label} ({arr[k].tolist()}); "
                f"{int(bad.sum())} transition(s) in all. Drop them before identifying")
    return xs, us, xn


def transitions_from_trajectories(states: Any, inputs: Any) -> Transitions:
    """Transitions ``(X, U, X_next)`` of one or several trajectories.

    Parameters
    ----------
    states : (T + 1, n_x) array_like or sequence of them
        The states ``x(0), ..., x(T)`` of each trajectory.
    inputs : (T, n_u) array_like or sequence of them
        The inputs **applied** at ``x(0), ..., x(T - 1)`` (under a delay ``tau``, the input
        applied at ``t`` is the one sent at ``t - tau``). For ``n_u = 1`` a ``(T,)`` array
        is accepted.

    Returns
    -------
    X, U, X_next : ndarray
        Shapes ``(N, n_x)``, ``(N, n_u)``, ``(N, n_x)``, ``N = sum T``.

    Raises
    ------
    InvalidInputError
        Mismatched lengths or dimensions, or non-finite values.

    Examples
    --------
    >>> import numpy as np
    >>> from delayshield.identify import transitions_from_trajectories
    >>> states = np.arange(4.0).reshape(4, 1)
    >>> X, U, Xn = transitions_from_trajectories(states, [1.0, 1.0, 1.0])
    >>> X.ravel().tolist(), U.shape, Xn.ravel().tolist()
    ([0.0, 1.0, 2.0], (3, 1), [1.0, 2.0, 3.0])
    """
    try:
        first = np.asarray(states, dtype=float)
        single = first.ndim == 2
    except (TypeError, ValueError):
        single = False  # ragged: several trajectories of different lengths
    state_list = [states] if single else list(states)
    input_list = [inputs] if single else list(inputs)
    if len(state_list) != len(input_list) or not state_list:
        raise InvalidInputError(
            f"need one input sequence per state trajectory, got {len(state_list)} state "
            f"trajectories and {len(input_list)} input sequences")
    xs, us, xn = [], [], []
    for k, (s, u) in enumerate(zip(state_list, input_list, strict=True)):
        try:
            sa = np.asarray(s, dtype=float)
            ua = np.asarray(u, dtype=float)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"trajectory {k}: not an array of numbers ({exc})") from None
        if ua.ndim == 1:
            ua = ua[:, None]
        if sa.ndim != 2 or ua.ndim != 2 or sa.shape[0] != ua.shape[0] + 1:
            raise InvalidInputError(
                f"trajectory {k}: states must be (T + 1, n_x) and inputs (T, n_u), got "
                f"{sa.shape} and {ua.shape}")
        xs.append(sa[:-1])
        us.append(ua)
        xn.append(sa[1:])
    try:
        data = (np.vstack(xs), np.vstack(us), np.vstack(xn))
    except ValueError as exc:
        raise InvalidInputError(f"trajectories of different dimensions: {exc}") from None
    return _as_transitions(data, None, None, "trajectories")


def collect_transitions(
    env: Any,
    policy: Callable[[FloatArray], Any] | None = None,
    *,
    episodes: int = 1,
    max_steps: int | None = None,
    seed: int | None = 0,
    observation_to_state: Callable[[Any], Any] | None = None,
) -> Transitions:
    """Run a Gymnasium-style environment and log its transitions ``(x, a, x_next)``.

    Works with any object with ``reset(seed=...) -> (obs, info)`` and ``step(action) ->
    (obs, reward, terminated, truncated, info)`` (Gymnasium's API; Gymnasium is not
    imported). The transition into a terminal state is kept (its ``x_next`` is a real
    observation); the episode then ends. The observation must be the full state, or
    ``observation_to_state`` must map it to the state.

    Parameters
    ----------
    env : gymnasium.Env
        The environment (its actions are logged as the inputs ``u``).
    policy : callable, optional
        ``policy(x) -> action`` (``x`` the state); default random actions
        ``env.action_space.sample()`` (seeded with ``seed``).
    episodes : int
        Number of episodes (positive).
    max_steps : int, optional
        Steps per episode at most (default: until ``terminated`` or ``truncated``).
    seed : int or None
        ``env.reset(seed=seed)`` for the first episode (later ones continue its random
        stream, the Gymnasium convention) and the action space's seed.
    observation_to_state : callable, optional
        Maps an observation to the state.

    Returns
    -------
    X, U, X_next : ndarray
        The transitions of all episodes, in order.

    Raises
    ------
    InvalidInputError
        Bad arguments, no transition at all, or non-finite data.
    """
    episodes = as_nonnegative_int(episodes, "episodes", allow_zero=False)
    limit = None if max_steps is None else as_nonnegative_int(
        max_steps, "max_steps", allow_zero=False)
    if policy is not None and not callable(policy):
        raise InvalidInputError(f"policy must be callable, got {type(policy).__name__}")
    to_state = observation_to_state or (lambda o: o)
    if policy is None and seed is not None:
        env.action_space.seed(seed)
    xs: list[FloatArray] = []
    us: list[FloatArray] = []
    xn: list[FloatArray] = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed if episode == 0 else None)
        x = np.asarray(to_state(obs), dtype=float).ravel()
        steps = 0
        while limit is None or steps < limit:
            action = env.action_space.sample() if policy is None else policy(x)
            obs, _, terminated, truncated, _ = env.step(action)
            x_next = np.asarray(to_state(obs), dtype=float).ravel()
            xs.append(x)
            us.append(np.atleast_1d(np.asarray(action, dtype=float)).ravel())
            xn.append(x_next)
            x = x_next
            steps += 1
            if terminated or truncated:
                break
    if not xs:
        raise InvalidInputError("the environment produced no transition")
    return _as_transitions((np.array(xs), np.array(us), np.array(xn)), None, None,
                           "collected transitions")


# --------------------------------------------------------------------------- features
def _feature_expr(features: Any, x: ca.SX, u: ca.SX, periodic: dict[int, float] | None = None,
                  ) -> tuple[ca.SX, tuple[str, ...], bool]:
    """The feature column ``phi(x, u)``, its labels, and whether it is the affine default.

    With periodic components the defaults put ``sin, cos`` of those in place of ``x_i``
    (and are then not affine).
    """
    n_x, n_u = x.numel(), u.numel()
    periodic = periodic or {}
    if features is None or (isinstance(features, str) and features in ("affine", "linear")):
        labels: list[str] = []
        parts: list[Any] = []
        for i in range(n_x):
            if i in periodic:
                arg = x[i] if periodic[i] == 2 * math.pi else 2 * math.pi * x[i] / periodic[i]
                parts += [ca.sin(arg), ca.cos(arg)]
                labels += [f"sin(x[{i}])", f"cos(x[{i}])"]
            else:
                parts.append(x[i])
                labels.append(f"x[{i}]")
        labels += [f"u[{j}]" for j in range(n_u)]
        parts.append(u)
        if features != "linear":
            parts.append(ca.SX(1.0))
            labels.append("1")
        return ca.vertcat(*parts), tuple(labels), not periodic
    if isinstance(features, str):
        raise InvalidInputError(
            f"features must be None, 'affine', 'linear', a callable phi(x, u) or a list of "
            f"callables, got {features!r}")
    items = [features] if callable(features) else list(features)
    if not items or not all(callable(f) for f in items):
        raise InvalidInputError(
            "features must be a callable phi(x, u) or a non-empty list of callables, got "
            f"{features!r}")
    exprs: list[ca.SX] = []
    names: list[str] = []
    for k, fn in enumerate(items):
        label = getattr(fn, "__name__", "")
        if not label.isidentifier():
            label = f"phi{k}"
        what = f"feature {label}(x, u)"
        if isinstance(fn, ca.Function):
            if fn.n_in() != 2 or fn.numel_in(0) != n_x or fn.numel_in(1) != n_u:
                raise InvalidInputError(
                    f"{what} as a casadi.Function must take (x, u) of sizes ({n_x}, {n_u})")
            expr = ca.vec(ca.SX(fn(x, u)))
        else:
            expr = _trace_any_size(fn, x, u, what)
        if expr.numel() == 0:
            raise InvalidInputError(f"{what} returned no value")
        exprs.append(expr)
        names += [label] if expr.numel() == 1 else [
            f"{label}[{i}]" for i in range(expr.numel())]
    return ca.vertcat(*exprs), tuple(names), False


def _trace_any_size(fn: Callable[..., Any], x: ca.SX, u: ca.SX, what: str) -> ca.SX:
    """:func:`~delayshield._tracing.trace` for a function whose output size is not known."""
    sizes: list[int] = []

    def probe(*args: Any) -> Any:
        out = fn(*args)
        try:
            sizes.append(int(to_sx(out).numel()))
        except Exception:  # an exotic return value: trace() reports it
            pass
        return out

    try:
        return trace(probe, [x, u], -1, what)
    except TracingError:
        if not sizes:
            raise
    return trace(fn, [x, u], sizes[-1], what)


def _evaluate(fn: ca.Function, xs: FloatArray, us: FloatArray) -> FloatArray:
    """``fn(x_k, u_k)`` for every row, as an ``(N, n_out)`` array."""
    n = xs.shape[0]
    out = np.empty((n, fn.numel_out(0)))
    for start in range(0, n, _CHUNK):
        k = min(_CHUNK, n - start)
        val = fn.map(k)(xs[start:start + k].T, us[start:start + k].T)
        out[start:start + k] = np.asarray(val, dtype=float).reshape(-1, k).T
    return out


def _statistics(residuals: FloatArray, target: FloatArray, order: float) -> FitStatistics:
    centred = target - target.mean(axis=0)
    ss_tot = (centred ** 2).sum(axis=0)
    ss_res = (residuals ** 2).sum(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        r2 = np.where(ss_tot > 0, 1.0 - ss_res / np.where(ss_tot > 0, ss_tot, 1.0), np.nan)
    return FitStatistics(
        n=int(residuals.shape[0]),
        rms=np.sqrt((residuals ** 2).mean(axis=0)),
        max_abs=np.abs(residuals).max(axis=0),
        max_norm=float(np.linalg.norm(residuals, ord=order, axis=1).max()),
        r_squared=r2,
        residuals=residuals,
    )


def _fraction(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (
            0.0 <= float(value) < 1.0):
        raise InvalidInputError(f"{name} must be a number in [0, 1), got {value!r}")
    return float(value)


# --------------------------------------------------------------------------- identify
def identify(
    transitions: Any,
    features: Any = None,
    *,
    n_x: int | None = None,
    n_u: int | None = None,
    increment: bool = True,
    mask: Any = None,
    regularization: float = 0.0,
    validation: Any = 0.25,
    error_holdout: float = 0.2,
    seed: int = 0,
    norm: Any = np.inf,
    input_bounds: BoundsLike | None = None,
    periodic: Any = None,
    exclude: Any = None,
    jump_factor: float = 10.0,
    name: str | None = None,
    warn: bool = True,
) -> IdentifiedModel:
    """Fit ``x_next = x + W phi(x, u)`` by least squares and return the model as a system.

    The weights minimise ``sum_k ||target_k - W phi(x_k, u_k)||^2 + lambda ||W||_F^2`` over
    the training transitions, with ``target = x_next - x`` (``increment=True``) or
    ``x_next``. The features' columns are scaled to unit norm before the solve (SVD-based
    ``numpy.linalg.lstsq``), so the rank and the condition number do not depend on units;
    a rank-deficient fit (features the data cannot tell apart) warns and returns the
    minimum-norm solution in those scaled coordinates.

    Why increments: with features that contain ``x`` (the default) both targets give the
    same fit without ridge, but the ridge then shrinks towards "the state does not change"
    rather than towards ``x_next = 0``, and features without ``x`` (e.g. ``[sin(x0), u]``)
    model the change of the state, the usual form of a discretised ODE.

    Parameters
    ----------
    transitions : tuple (X, U, X_next) or sequence of (x, u, x_next)
        Arrays of shapes ``(N, n_x)``, ``(N, n_u)`` (or ``(N,)`` for one input),
        ``(N, n_x)``; or a list of ``(x, u, x_next)`` tuples. A tuple of exactly three
        entries whose first is 2-D is read as ``(X, U, X_next)``.
    features : None, "affine", "linear", callable or list of callables
        ``None``/``"affine"``: ``[x, u, 1]`` (``x_next = A x + B u + c``); ``"linear"``:
        ``[x, u]``; a callable ``phi(x, u)`` returning a scalar or a vector, written with
        arithmetic and ``numpy`` or ``casadi`` math (traced once with CasADi; a
        ``casadi.Function`` of ``(x, u)`` works too), or a list of such callables whose
        outputs are stacked. Include a constant (``lambda x, u: 1.0``) for an offset.
    n_x, n_u : int, optional
        Dimensions, checked against the data (default: from the data).
    increment : bool
        Predict ``x_next - x`` (default) rather than ``x_next``.
    mask : (n_x, n_features) array_like of bool, optional
        Known structure: ``False`` fixes a weight at zero (component ``i`` of the target
        does not depend on feature ``j``); each row is then fitted on its own features.
        This matters for barriers: an input weight that should be zero (the position of a
        sampled mechanical system, ``theta(t+1) = theta + T omega``) comes out of the fit
        as a tiny nonzero number, and the relative degree of a barrier on that component
        drops from 2 to 1 with almost no control authority. Fixing it at zero moves that
        small effect into the model error ``w`` instead.
    regularization : float
        Ridge weight ``lambda >= 0`` on the raw weights (0: plain least squares).
    validation : float or transitions
        A fraction in ``[0, 1)`` of the transitions held out at random (``seed``) from the
        fit, or an explicit validation set (same forms as ``transitions``), e.g. other
        episodes: a random split of one long, correlated trajectory is optimistic.
    error_holdout : float
        ``holdout`` of :func:`~delayshield.robust.estimate_model_error` on the validation
        transitions: the part used to check that the error estimate is not too small.
    seed : int
        Seed of the random splits.
    norm : {np.inf, 1, 2}
        Norm of the residuals for ``w`` (default max norm, as
        :func:`~delayshield.robust.robust_margin` expects by default).
    input_bounds : (lower, upper), optional
        Input bounds of the returned system (the shield's input box). With ``exclude``,
        transitions whose logged input lies outside them are criterion ``"input_bounds"``
        (the plant applied another input, e.g. its own clip).
    periodic : int, sequence of int or mapping {int: float}, optional
        State components that live on a circle (angles), with their periods (default
        ``2 pi``), e.g. ``periodic=[0]`` for an observation that wraps ``theta`` into
        ``[-pi, pi)``. Their differences ``x_next - x`` are taken on the circle (wrapped
        into ``[-P/2, P/2)``) in the fit and in every residual, so a wrap is not a jump;
        the default features use ``sin(2 pi x_i / P), cos(2 pi x_i / P)`` instead of
        ``x_i`` (``A, B, c`` are then ``None``), and your own features are checked to be
        periodic in them (a warning names those that are not). The returned model
        predicts a continuous angle: ``x + W phi`` is not wrapped.
    exclude : None, "auto", criterion, sequence of them or (N,) bool array
        Transitions to leave out of the fit and of ``w``, each reported with its reason in
        ``.excluded``: ``"saturation"`` (a state component that reaches its largest or
        smallest value exactly, from elsewhere, in three transitions or more: a clip such
        as Pendulum-v1's ``|theta_dot| <= 8``), ``"jump"`` (residuals separated from the
        bulk: more than ``jump_factor`` times the 90th percentile of the others, per
        component, after a refit without them: contacts, joint limits, resets), and
        ``"input_bounds"`` (see ``input_bounds``); ``"auto"`` is all three; a boolean
        array marks your own (``True``: leave out). ``None`` (default) excludes nothing
        but still detects the three and warns when it finds any. ``w`` then holds on the
        transitions left (``.w_holds_on``), not on the excluded ones: a shield that
        meets a saturation or a contact needs a model of it.
    jump_factor : float
        How many times the 90th percentile of the residuals a jump's residual exceeds
        (> 1, default 10). A smooth model error or noise stays within a few times it; the
        test tolerates up to about 10 % of jumps.
    name : str, optional
        Name of the returned system (default ``"identified"``).
    warn : bool
        Issue :class:`IdentificationWarning` (ill-conditioned or rank-deficient fit, error
        estimated from training data) and :class:`~delayshield.robust.ModelErrorWarning`.

    Returns
    -------
    IdentifiedModel
        ``.system`` is the model; ``.w`` the one-step error estimate for
        :meth:`IdentifiedModel.robust_margin`.

    Raises
    ------
    InvalidInputError
        Malformed or non-finite transitions (the message names the first bad
        transition), non-finite feature values, fewer training transitions than features
        without ridge (an underdetermined fit), or bad arguments.
    TracingError
        A feature cannot be traced with CasADi symbols.

    Examples
    --------
    Recover ``x_next = A x + B u + c`` from exact data:

    >>> import numpy as np
    >>> from delayshield.identify import identify
    >>> A, B, c = np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.0], [0.1]]), [0.0, -0.05]
    >>> rng = np.random.default_rng(0)
    >>> X, U = rng.normal(size=(200, 2)), rng.uniform(-1, 1, size=(200, 1))
    >>> model = identify((X, U, X @ A.T + U @ B.T + c), input_bounds=(-1.0, 1.0))
    >>> bool(np.allclose(model.A, A, atol=1e-12) and np.allclose(model.c, c, atol=1e-12))
    True
    >>> model.B.round(10).ravel().tolist(), model.rank, model.n_features
    ([0.0, 0.1], 4, 4)
    >>> model.system.step([1.0, 0.0], [1.0]).round(10).tolist()
    [1.0, 0.05]

    A pendulum with the feature ``sin(theta)``:

    >>> T = 0.05
    >>> def plant(x, u):
    ...     return [x[0] + T * x[1], x[1] + T * (-9.81 * np.sin(x[0]) + u[0])]
    >>> Xn = np.array([plant(x, u) for x, u in zip(X, U)])
    >>> model = identify((X, U, Xn), [lambda x, u: x[1], lambda x, u: np.sin(x[0]),
    ...                               lambda x, u: u[0]])
    >>> (model.weights.round(10) + 0.0).tolist()   # + 0.0: no -0.0
    [[0.05, 0.0, 0.0], [0.0, -0.4905, 0.05]]
    >>> bool(model.w < 1e-12), model.feature_names
    (True, ('phi0', 'phi1', 'phi2'))
    """
    with CASADI_LOCK:
        if not isinstance(increment, bool):
            raise InvalidInputError(f"increment must be a bool, got {increment!r}")
        if not isinstance(warn, bool):
            raise InvalidInputError(f"warn must be a bool, got {warn!r}")
        if isinstance(regularization, bool) or not isinstance(regularization, numbers.Real) or (
                not math.isfinite(float(regularization)) or float(regularization) < 0):
            raise InvalidInputError(
                f"regularization must be a finite number >= 0, got {regularization!r}")
        lam = float(regularization)
        order = _norm_from(norm)
        hold_fraction = _fraction(error_holdout, "error_holdout")
        if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
            raise InvalidInputError(f"seed must be an integer, got {seed!r}")
        if n_x is not None or n_u is not None:
            checked = validate_dimensions(1 if n_x is None else n_x, 1 if n_u is None else n_u)
            n_x = None if n_x is None else checked[0]
            n_u = None if n_u is None else checked[1]
        if isinstance(jump_factor, bool) or not isinstance(jump_factor, numbers.Real) or not (
                math.isfinite(float(jump_factor)) and float(jump_factor) > 1):
            raise InvalidInputError(
                f"jump_factor must be a finite number > 1, got {jump_factor!r}")
        xs, us, xn = _as_transitions(transitions, n_x, n_u, "transitions")
        nx, nu = validate_dimensions(xs.shape[1], us.shape[1])
        period = _periodic_spec(periodic, nx)
        xs, us, xn = _unwrap((xs, us, xn), period)
        n_given = xs.shape[0]
        criteria, user_mask = _exclude_spec(exclude, n_given)
        applied = bool(criteria) or user_mask is not None

        x_sym, u_sym = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        phi_expr, names, affine = _feature_expr(features, x_sym, u_sym, period)
        p = phi_expr.numel()
        mask_arr = None
        if mask is not None:
            try:
                mask_arr = np.asarray(mask)
            except (TypeError, ValueError):
                mask_arr = None
            if mask_arr is None or mask_arr.dtype != bool or mask_arr.shape != (nx, p):
                raise InvalidInputError(
                    f"mask must be a ({nx}, {p}) array of bools (state components x features "
                    f"{', '.join(names)}), got {mask!r}")
        phi_fn = ca.Function("features", [x_sym, u_sym], [phi_expr])
        phi_all = _evaluate(phi_fn, xs, us)
        bad = ~np.isfinite(phi_all).all(axis=1)
        if bad.any():
            k = int(np.argmax(bad))
            cols = [names[j] for j in np.flatnonzero(~np.isfinite(phi_all[k]))]
            raise InvalidInputError(
                f"the features are not finite at transition {k} (x={xs[k].tolist()}, "
                f"u={us[k].tolist()}): {', '.join(cols)}")
        if warn and period and not affine:
            _check_periodic_features(phi_fn, xs, us, phi_all, period, names)

        # ---- saturations, input bounds, jumps: detected on all the data, before the split
        detect = criteria if applied else _CRITERIA
        reasons: dict[int, str] = {}
        if user_mask is not None:
            for k in np.flatnonzero(user_mask):
                reasons[int(k)] = "user: marked in exclude"
        bounds = _saturation_bounds(xs, xn) if "saturation" in detect else []
        _saturated_rows(xn, bounds, reasons)
        if "input_bounds" in detect:
            _input_rows(us, input_bounds, reasons)
        target_all = xn - xs if increment else xn
        floor = 1e-10 * (1.0 + np.abs(target_all).max(axis=0))
        if "jump" in detect:
            for _ in range(10):
                keep = np.setdiff1d(np.arange(n_given), np.fromiter(reasons, dtype=np.int64))
                if keep.size < max(p, 20):
                    break
                w_pre = _solve(phi_all[keep], target_all[keep], lam, mask_arr)
                res = target_all - phi_all @ w_pre.T
                rows, _ = _jump_rows(res, keep, float(jump_factor), floor)
                if not rows.size:
                    break
                for k in rows:
                    reasons[int(k)] = "jump"
            jumps = [k for k, r in reasons.items() if r == "jump"]
            if jumps:  # the evidence against the final fit of the rest
                keep = np.setdiff1d(np.arange(n_given), np.fromiter(reasons, dtype=np.int64))
                res = target_all - phi_all @ _solve(phi_all[keep], target_all[keep], lam,
                                                    mask_arr).T
                bulk = np.maximum(np.quantile(np.abs(res[keep]), _JUMP_QUANTILE, axis=0), floor)
                for k in jumps:
                    i = int(np.argmax(np.abs(res[k]) / bulk))
                    reasons[k] = (
                        f"jump: residual {res[k, i]:.3g} of component {i}, "
                        f"{abs(res[k, i]) / bulk[i]:.3g} times the 90th percentile "
                        f"{bulk[i]:.3g} of the others (a contact, a limit, a reset)")
        excluded = _report(n_given, reasons, applied)
        if warn and not applied and excluded.n:
            warnings.warn(
                f"{excluded.summary()}: they look like saturations, jumps or clipped inputs, "
                "which no smooth model fits and which would dominate w; pass exclude='auto' to "
                "leave them out (w then holds on the rest only), see .excluded for each",
                IdentificationWarning, stacklevel=2)
        if applied and excluded.n:
            keep = np.setdiff1d(np.arange(n_given), excluded.indices)
            if keep.size == 0:
                raise InvalidInputError(
                    f"exclude left no transition ({excluded.summary()})")
            xs, us, xn, phi_all = xs[keep], us[keep], xn[keep], phi_all[keep]

        if isinstance(validation, numbers.Real) and not isinstance(validation, bool):
            fraction = _fraction(validation, "validation")
            perm = np.random.default_rng(seed).permutation(xs.shape[0])
            n_val = round(fraction * xs.shape[0])
            val_idx, fit_idx = np.sort(perm[:n_val]), np.sort(perm[n_val:])
            val_data: Transitions | None = (
                (xs[val_idx], us[val_idx], xn[val_idx]) if n_val else None)
            xs, us, xn, phi = xs[fit_idx], us[fit_idx], xn[fit_idx], phi_all[fit_idx]
        elif validation is None:
            val_data = None
            phi = phi_all
        else:
            val_data = _unwrap(_as_transitions(validation, nx, nu, "validation"), period)
            phi = phi_all

        n = xs.shape[0]
        if n < p and lam == 0.0:
            raise InvalidInputError(
                f"underdetermined fit: {n} training transitions for {p} features "
                f"({', '.join(names)}); log at least {p} transitions (more than {p} in "
                "practice, plus the validation part), use fewer features or set regularization > 0")
        target = xn - xs if increment else xn

        scale = np.linalg.norm(phi, axis=0)
        zero = scale == 0
        scale[zero] = 1.0
        phi_s = phi / scale
        svals = np.linalg.svd(phi_s, compute_uv=False)
        tol = svals[0] * max(phi_s.shape) * np.finfo(float).eps if svals.size and svals[0] else 0
        rank = int((svals > tol).sum())
        full = rank == p
        cond = float(svals[0] / svals[-1]) if full and svals[-1] > 0 else math.inf
        weights = _solve(phi, target, lam, mask_arr)  # (n_x, p)
        if warn and not full and lam == 0.0:
            unused = [names[j] for j in np.flatnonzero(zero)]
            hint = f" (features zero on all the data: {', '.join(unused)})" if unused else ""
            warnings.warn(
                f"rank-deficient fit: the {p} features have rank {rank} on the {n} training "
                f"transitions{hint}; the data cannot tell some features apart, so the weights are "
                "the minimum-norm solution and the model is unreliable away from the data. Excite "
                "the system more, drop features or set regularization > 0",
                IdentificationWarning, stacklevel=2)
        elif warn and cond > _COND_WARN and lam == 0.0:
            warnings.warn(
                f"ill-conditioned fit: condition number {cond:.3g} of the (column-scaled) "
                f"features on the {n} training transitions; the weights are sensitive to noise. "
                "Excite the system more, drop features or set regularization > 0",
                IdentificationWarning, stacklevel=2)

        model_expr = ca.mtimes(ca.DM(weights), phi_expr)
        if increment:
            model_expr = x_sym + model_expr
        system = DiscreteSystem(ca.Function("f_hat", [x_sym, u_sym], [model_expr]), nx, nu,
                                input_bounds=input_bounds, name=name or "identified")
        training = _statistics(target - phi @ weights.T, target, order)
        validation_stats = None
        val_excluded: ExcludedTransitions | None = None
        explicit = val_data is not None and not (
            isinstance(validation, numbers.Real) and not isinstance(validation, bool))
        if explicit and val_data is not None:
            # the same criteria on the explicit set: the training data's clip values, its own
            # input bounds, and the gap test on the fitted model's residuals
            vx, vu, vn = val_data
            v_reasons: dict[int, str] = {}
            _saturated_rows(vn, bounds, v_reasons, " in the training data")
            if "input_bounds" in detect:
                _input_rows(vu, input_bounds, v_reasons)
            if "jump" in detect:
                rest = np.setdiff1d(np.arange(vx.shape[0]), np.fromiter(v_reasons, dtype=np.int64))
                v_res = vn - _evaluate(system.function, vx, vu)
                rows, _ = _jump_rows(v_res, rest, float(jump_factor), floor)
                bulk = np.maximum(np.quantile(np.abs(v_res[rest]), _JUMP_QUANTILE, axis=0)
                                  if rest.size else floor, floor)
                for k in rows:
                    i = int(np.argmax(np.abs(v_res[k]) / bulk))
                    v_reasons[int(k)] = (
                        f"jump: residual {v_res[k, i]:.3g} of component {i}, more than "
                        f"{jump_factor:g} times the 90th percentile {bulk[i]:.3g} of the others")
            val_excluded = _report(vx.shape[0], v_reasons, applied)
            if warn and not applied and val_excluded.n:
                warnings.warn(
                    f"validation data: {val_excluded.summary()}: saturations, jumps or clipped "
                    "inputs; pass exclude='auto' to leave them out", IdentificationWarning,
                    stacklevel=2)
            if applied and val_excluded.n:
                keep_v = np.setdiff1d(np.arange(vx.shape[0]), val_excluded.indices)
                if keep_v.size == 0:
                    raise InvalidInputError(
                        f"exclude left no validation transition ({val_excluded.summary()})")
                val_data = (vx[keep_v], vu[keep_v], vn[keep_v])
        if val_data is not None:
            vx, vu, vn = val_data
            v_target = vn - vx if increment else vn
            v_res = vn - _evaluate(system.function, vx, vu)
            validation_stats = _statistics(v_res, v_target, order)
            error_data, source = val_data, "validation"
        else:
            error_data, source = (xs, us, xn), "training"
            if warn:
                warnings.warn(
                    "no validation transitions: the model error w is estimated from the training "
                    "residuals, which underestimate it; pass validation=0.25 or a validation set",
                    IdentificationWarning, stacklevel=2)
        n_err = error_data[0].shape[0]
        holdout = hold_fraction if n_err - round(hold_fraction * n_err) >= 1 else 0.0
        error = estimate_model_error(system, error_data, holdout=holdout, seed=seed, norm=norm,
                                     warn=False)
        scale_x = float(np.abs(error_data[2]).max()) or 1.0
        if warn and error.underestimates and error.holdout_w > 1e3 * np.finfo(float).eps * scale_x:
            warnings.warn(
                f"the model error estimate is not settled: on the {source} transitions, the "
                f"held-out check part has residuals up to {error.holdout_w:.3g} against "
                f"{error.w:.3g} on the rest; w = {max(error.w, error.holdout_w):.3g} (the larger) "
                "is used, but more data or an inflated w would be safer",
                ModelErrorWarning, stacklevel=2)
        w = error.w if math.isnan(error.holdout_w) else max(error.w, error.holdout_w)
        w_comp = error.w_components if math.isnan(error.holdout_w) else np.maximum(
            error.w_components, error.holdout_components)
        a_mat = b_mat = c_vec = None
        if affine:
            a_mat = weights[:, :nx] + (np.eye(nx) if increment else 0.0)
            b_mat = weights[:, nx:nx + nu].copy()
            c_vec = weights[:, nx + nu].copy() if p == nx + nu + 1 else np.zeros(nx)
        return IdentifiedModel(
            system=system, weights=weights, feature_names=names, increment=increment,
            A=a_mat, B=b_mat, c=c_vec, regularization=lam, rank=rank, condition_number=cond,
            singular_values=svals, training=training, validation=validation_stats, error=error,
            error_source=source, w=float(w), w_components=w_comp,
            w_holds_on=_region(error_data, source, (
                val_excluded.n if explicit and val_excluded is not None and applied
                else excluded.n if applied else 0)),
            periodic=tuple(period.items()), excluded=excluded, validation_excluded=val_excluded,
        )


def _norm_from(norm: Any) -> float:
    if isinstance(norm, bool) or norm not in (1, 2, np.inf, math.inf, "inf"):
        raise InvalidInputError(f"norm must be 1, 2 or np.inf, got {norm!r}")
    return math.inf if norm in (np.inf, "inf") else float(norm)


# --------------------------------------------------------------------------- periodic, exclusions
_CRITERIA = ("saturation", "jump", "input_bounds")


def _periodic_spec(periodic: Any, n_x: int) -> dict[int, float]:
    """``{component: period}`` from ``None``, an index, indices or a mapping."""
    if periodic is None:
        return {}
    items: list[tuple[Any, Any]]
    if isinstance(periodic, dict):
        items = list(periodic.items())
    elif isinstance(periodic, (int, np.integer)) and not isinstance(periodic, bool):
        items = [(periodic, 2 * math.pi)]
    else:
        try:
            items = [(i, 2 * math.pi) for i in periodic]
        except TypeError:
            raise InvalidInputError(
                f"periodic must be a state index, a sequence of indices or a mapping "
                f"{{index: period}}, got {periodic!r}") from None
    spec: dict[int, float] = {}
    for i, period in items:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= i < n_x:
            raise InvalidInputError(
                f"periodic: {i!r} is not a state index in 0..{n_x - 1}")
        if isinstance(period, bool) or not isinstance(period, numbers.Real) or not (
                math.isfinite(float(period)) and float(period) > 0):
            raise InvalidInputError(
                f"periodic: the period of x[{i}] must be a positive number, got {period!r}")
        spec[int(i)] = float(period)
    return dict(sorted(spec.items()))


def _wrap(d: FloatArray, period: float) -> FloatArray:
    """``d`` wrapped into ``[-period/2, period/2)``."""
    return np.asarray((d + period / 2) % period - period / 2, dtype=float)


def _unwrap(data: Transitions, periodic: dict[int, float]) -> Transitions:
    """``x_next`` of the periodic components moved next to ``x``: ``x + wrap(x_next - x)``.

    The model then predicts a continuous angle (no jump at the wrap), and every residual
    below (fit, validation, ``estimate_model_error``) is the difference on the circle.
    """
    if not periodic:
        return data
    xs, us, xn = data
    xn = xn.copy()
    for i, period in periodic.items():
        xn[:, i] = xs[:, i] + _wrap(xn[:, i] - xs[:, i], period)
    return xs, us, xn


def _exclude_spec(exclude: Any, n: int) -> tuple[tuple[str, ...], NDArray[np.bool_] | None]:
    """The criteria to apply and a user's own mask (``True``: exclude)."""
    if exclude is None:
        return (), None
    if isinstance(exclude, str):
        exclude = [exclude]
    if isinstance(exclude, np.ndarray) and exclude.dtype == bool:
        exclude = [exclude]
    criteria: list[str] = []
    user: NDArray[np.bool_] | None = None
    for item in exclude:
        if isinstance(item, str):
            if item == "auto":
                criteria += list(_CRITERIA)
            elif item in _CRITERIA:
                criteria.append(item)
            else:
                raise InvalidInputError(
                    f"exclude: unknown criterion {item!r}; expected 'auto', "
                    f"{', '.join(map(repr, _CRITERIA))} or a boolean array of shape ({n},)")
        else:
            arr = np.asarray(item)
            if arr.dtype != bool or arr.shape != (n,):
                raise InvalidInputError(
                    f"exclude: a mask must be a boolean array of shape ({n},) (True: leave "
                    f"the transition out), got {item!r}")
            user = arr if user is None else (user | arr)
    return tuple(dict.fromkeys(criteria)), user


def _saturation_bounds(xs: FloatArray, xn: FloatArray) -> list[tuple[int, float, str]]:
    """State components that pile up at an extreme value: ``(component, value, side)``.

    A measured continuous quantity does not take the same value twice; one that reaches its
    largest (or smallest) value exactly, from elsewhere, in at least three transitions is
    clipped there (a velocity limit, an observation clip). Components that never change
    (a target's coordinate) are not flagged: they are not reached from elsewhere.
    """
    found = []
    for i in range(xn.shape[1]):
        col, prev = xn[:, i], xs[:, i]
        for side, value in (("largest", float(col.max())), ("smallest", float(col.min()))):
            tol = 1e-9 * max(1.0, abs(value))
            at = np.abs(col - value) <= tol
            reached = at & (np.abs(prev - value) > tol)
            if at.sum() >= 3 and reached.sum() >= 2 and at.mean() < 0.5:
                found.append((i, value, side))
    return found


def _saturated_rows(xn: FloatArray, bounds: list[tuple[int, float, str]],
                    reasons: dict[int, str], what: str = "") -> None:
    for i, value, side in bounds:
        tol = 1e-9 * max(1.0, abs(value))
        rows = np.flatnonzero(np.abs(xn[:, i] - value) <= tol)
        for k in rows:
            reasons.setdefault(int(k), (
                f"saturation: x_next[{i}] = {value:.6g} is the {side} value of that "
                f"component{what}, reached by {rows.size} transitions (clipped there)"))


def _input_rows(us: FloatArray, input_bounds: Any, reasons: dict[int, str]) -> None:
    if input_bounds is None:
        return
    lo, hi = (np.broadcast_to(np.asarray(b, dtype=float), (us.shape[1],)) for b in input_bounds)
    tol = 1e-12 * np.maximum(1.0, np.maximum(np.abs(lo), np.abs(hi)))
    out = (us < lo - tol) | (us > hi + tol)
    for k in np.flatnonzero(out.any(axis=1)):
        j = int(np.argmax(out[k]))
        reasons.setdefault(int(k), (
            f"input_bounds: u[{j}] = {us[k, j]:.6g} is outside the input bounds "
            f"[{lo[j]:.6g}, {hi[j]:.6g}] (the plant applied something else, e.g. its clip)"))


def _jump_rows(residuals: FloatArray, candidates: NDArray[np.int64], factor: float,
               floor: FloatArray) -> tuple[NDArray[np.int64], float]:
    """Rows whose residual is ``factor`` times beyond the bulk's.

    Each component's residuals are scaled by their 90th percentile over ``candidates``
    (robust to up to 10 % of jumps; floored at ``floor``, round-off); a transition's score
    is its largest scaled residual. A smooth model error (the tail of ``sin`` against a
    line) or noise stays within a few times its 90th percentile; contacts, joint limits,
    resets do not. Returns the rows and the score's cut.
    """
    r = np.abs(residuals[candidates])
    if r.shape[0] < 20:
        return np.array([], dtype=np.int64), math.nan
    scale = np.maximum(np.quantile(r, _JUMP_QUANTILE, axis=0), floor)
    score = (r / scale).max(axis=1)
    return np.sort(candidates[score > factor]), factor


def _solve(phi: FloatArray, target: FloatArray, lam: float,
           mask_arr: NDArray[np.bool_] | None) -> FloatArray:
    """Least-squares weights ``(n_x, p)`` on column-scaled features (ridge ``lam``)."""
    p, nx = phi.shape[1], target.shape[1]
    scale = np.linalg.norm(phi, axis=0)
    scale[scale == 0] = 1.0
    phi_s = phi / scale
    if lam > 0:
        lhs = np.vstack([phi_s, math.sqrt(lam) * np.diag(1.0 / scale)])
        rhs = np.vstack([target, np.zeros((p, nx))])
    else:
        lhs, rhs = phi_s, target
    if mask_arr is None:
        coef_s = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
    else:
        coef_s = np.zeros((p, nx))
        for i in range(nx):
            cols = np.flatnonzero(mask_arr[i])
            if cols.size:
                coef_s[cols, i] = np.linalg.lstsq(lhs[:, cols], rhs[:, i], rcond=None)[0]
    return np.asarray((coef_s / scale[:, None]).T)


def _report(n: int, reasons: dict[int, str], applied: bool) -> ExcludedTransitions:
    idx = np.array(sorted(reasons), dtype=np.int64)
    counts: dict[str, int] = {}
    for k in idx:
        key = reasons[int(k)].split(":", 1)[0]
        counts[key] = counts.get(key, 0) + 1
    return ExcludedTransitions(
        n_given=n, indices=idx, reasons=tuple(f"transition {k}: {reasons[int(k)]}" for k in idx),
        counts=tuple(counts.items()), applied=applied)


def _region(data: Transitions, source: str, excluded: int) -> DataRegion:
    xs, us, _ = data
    return DataRegion(n=int(xs.shape[0]), source=source, state_low=xs.min(axis=0),
                      state_high=xs.max(axis=0), input_low=us.min(axis=0),
                      input_high=us.max(axis=0), excluded=excluded)


def _check_periodic_features(phi_fn: ca.Function, xs: FloatArray, us: FloatArray,
                             phi: FloatArray, periodic: dict[int, float],
                             names: tuple[str, ...]) -> None:
    """Warn about features that change when a periodic component moves by its period."""
    rows = np.linspace(0, xs.shape[0] - 1, min(xs.shape[0], 200)).astype(int)
    for i, period in periodic.items():
        shifted = xs[rows].copy()
        shifted[:, i] += period
        diff = np.abs(_evaluate(phi_fn, shifted, us[rows]) - phi[rows])
        tol = 1e-8 * np.maximum(1.0, np.abs(phi[rows]))
        bad = [names[j] for j in np.flatnonzero((diff > tol).any(axis=0))]
        if bad:
            warnings.warn(
                f"features {', '.join(bad)} are not periodic in x[{i}] (period {period:.6g}): "
                "the fit then depends on where the data wrap the angle; write them with "
                f"sin/cos of x[{i}]", IdentificationWarning, stacklevel=3)
