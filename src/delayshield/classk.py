"""Extended class-K functions for the discrete-time HOCBF (paper, eq. 3).

An extended class-K function ``alpha: R -> R`` is continuous, strictly increasing and
satisfies ``alpha(0) = 0``. The discrete-time construction additionally needs
``alpha(l) <= l`` for ``l >= 0`` so that the set ``C_j`` can only shrink towards its
boundary by at most the current margin per step.

Every function here can be applied to floats, NumPy arrays and CasADi symbols.
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np

from ._casadi_lock import casadi_guarded
from ._tracing import FloatArray, trace
from .errors import InvalidInputError, NotClassKError

__all__ = ["ClassKFunction", "ClassKProof", "Custom", "Linear", "Tanh", "check_class_k",
           "prove_below_identity"]

_SYMBOLIC = (ca.SX, ca.MX, ca.DM)


def _is_symbolic(value: Any) -> bool:
    return isinstance(value, _SYMBOLIC) or type(value).__name__.startswith("ArrayInterface")


class ClassKFunction:
    """Base class: an extended class-K function with ``alpha(l) <= l`` for ``l >= 0``."""

    def __call__(self, level: Any) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError

    def validate(self) -> None:
        """Check the defining properties on sample points.

        Raises :class:`~delayshield.errors.NotClassKError` naming the violated property.
        (A function found valid once is not sampled again: they are frozen.)
        """
        try:
            known = self in _VALID
        except TypeError:  # unhashable parameters
            known = False
        if not known:
            check_class_k(self)
            with contextlib.suppress(TypeError):
                _VALID.add(self)


_VALID: set[ClassKFunction] = set()


@dataclass(frozen=True, kw_only=False)
class Linear(ClassKFunction):
    """``alpha(l) = a * l`` with ``0 < a <= 1`` (the paper's Section 5 choice).

    Parameters
    ----------
    a : float
        Gain in ``(0, 1]``. ``a = 1`` makes ``psi_j`` only require ``psi_{j-1}`` to stay
        non-negative one step ahead; smaller values let the margin decay more slowly.

    Raises
    ------
    NotClassKError
        If ``a`` is not in ``(0, 1]``.

    Examples
    --------
    >>> from delayshield import Linear
    >>> Linear(0.5)(2.0)
    1.0
    """

    a: float

    def __post_init__(self) -> None:
        a = self.a
        if isinstance(a, bool) or not isinstance(a, (int, float, np.floating, np.integer)):
            raise NotClassKError(f"Linear(a): a must be a real number in (0, 1], got {a!r}")
        if not math.isfinite(float(a)) or not 0.0 < float(a) <= 1.0:
            raise NotClassKError(
                f"Linear(a): a must be in (0, 1] (a <= 0 is not class-K, a > 1 breaks "
                f"alpha(l) <= l), got a={a!r}"
            )
        object.__setattr__(self, "a", float(a))

    def __call__(self, level: Any) -> Any:
        return self.a * level

    @classmethod
    def from_rate(cls, rate: float, T: float) -> Linear:
        """The discrete gain of the continuous-time condition ``dh/dt >= -rate * h``.

        With the input held over a period ``T``, the boundary case ``dh/dt = -rate h``
        gives ``h(t + T) = exp(-rate T) h(t)``, i.e. ``Delta h = -(1 - exp(-rate T)) h``:
        the exact discretisation is ``alpha(l) = a l`` with

        ``a = 1 - exp(-rate * T)``,

        which lies in ``(0, 1)`` for every ``rate > 0`` and ``T > 0`` (``a -> 1`` is an
        infinitely fast decay: the level may reach the boundary in one step).

        Parameters
        ----------
        rate : float
            Continuous-time decay rate ``> 0`` (1/s).
        T : float
            Sampling period ``> 0`` (s).

        Raises
        ------
        InvalidInputError
            If ``rate`` or ``T`` is not a finite number ``> 0``.

        Examples
        --------
        >>> from delayshield import Linear
        >>> round(Linear.from_rate(10.0, 0.05).a, 6)   # 1 - exp(-0.5)
        0.393469
        >>> round(Linear(0.5).rate(0.05), 4)             # ln(2) / 0.05
        13.8629
        """
        for name, value in (("rate", rate), ("T", T)):
            if isinstance(value, bool) or not isinstance(
                value, (int, float, np.floating, np.integer)
            ) or not math.isfinite(float(value)) or float(value) <= 0.0:
                raise InvalidInputError(
                    f"Linear.from_rate: {name} must be a finite number > 0, got {value!r}"
                )
        a = -math.expm1(-float(rate) * float(T))
        if a <= 0.0:  # rate * T below the resolution of a double
            raise InvalidInputError(
                f"Linear.from_rate: rate * T = {float(rate) * float(T):g} is too small to "
                "give a gain > 0 in double precision"
            )
        return cls(a)

    def rate(self, T: float) -> float:
        """The continuous-time rate of :meth:`from_rate`: ``-ln(1 - a) / T`` (``inf`` at ``a = 1``).

        Parameters
        ----------
        T : float
            Sampling period ``> 0``.

        Raises
        ------
        InvalidInputError
            If ``T`` is not a finite number ``> 0``.
        """
        if isinstance(T, bool) or not isinstance(T, (int, float, np.floating, np.integer)) or (
            not math.isfinite(float(T)) or float(T) <= 0.0
        ):
            raise InvalidInputError(f"Linear.rate: T must be a finite number > 0, got {T!r}")
        if self.a >= 1.0:
            return math.inf
        return -math.log1p(-self.a) / float(T)


@dataclass(frozen=True)
class Tanh(ClassKFunction):
    """``alpha(l) = a * s * tanh(l / s)``: linear with slope ``a`` near 0, saturating at ``a*s``.

    A saturating choice keeps far-away states from granting huge margins, which makes
    the shield act more gradually than a linear alpha with the same slope at 0.

    Parameters
    ----------
    a : float
        Slope at zero, in ``(0, 1]``.
    scale : float
        Saturation scale ``s > 0``; ``|alpha(l)| < a * s``.

    Examples
    --------
    >>> from delayshield import Tanh
    >>> round(float(Tanh(1.0, 2.0)(2.0)), 6)
    1.523188
    """

    a: float
    scale: float = 1.0

    def __post_init__(self) -> None:
        try:
            if isinstance(self.a, bool) or isinstance(self.scale, bool):
                raise TypeError("bool")
            a, s = float(self.a), float(self.scale)
        except (TypeError, ValueError):
            raise NotClassKError(
                f"Tanh(a, scale): a and scale must be real numbers, got {self.a!r}, {self.scale!r}"
            ) from None
        if not math.isfinite(a) or not 0.0 < a <= 1.0:
            raise NotClassKError(f"Tanh(a, scale): a must be in (0, 1], got a={self.a!r}")
        if not math.isfinite(s) or s <= 0.0:
            raise NotClassKError(f"Tanh(a, scale): scale must be positive, got {self.scale!r}")
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "scale", s)

    def __call__(self, level: Any) -> Any:
        tanh = ca.tanh if _is_symbolic(level) else np.tanh
        return self.a * self.scale * tanh(level / self.scale)


@dataclass(frozen=True)
class Custom(ClassKFunction):
    """A user-supplied extended class-K function, traced once and checked on sample points.

    Parameters
    ----------
    fn : callable
        ``fn(l) -> alpha(l)`` written with arithmetic and numpy/casadi math.
    name : str
        Label for messages.
    sample_range : float
        The checks run on ``l`` in ``[-sample_range, sample_range]``.

    Raises
    ------
    NotClassKError
        If ``alpha(0) != 0``, ``alpha`` decreases somewhere on the samples or is flat on
        ``|l| <= 1``, or ``alpha(l) > l`` for some sampled ``l >= 0`` (see
        :func:`check_class_k`).

    Examples
    --------
    >>> import numpy as np
    >>> from delayshield import Custom
    >>> alpha = Custom(lambda l: 0.5 * l + 0.1 * np.arctan(l))
    >>> round(float(alpha(1.0)), 6)
    0.57854
    """

    fn: Callable[[Any], Any]
    name: str = "custom"
    sample_range: float = 100.0
    _function: ca.Function = field(init=False, repr=False, compare=False)

    @casadi_guarded
    def __post_init__(self) -> None:
        level = ca.SX.sym("l")
        expr = trace(self.fn, [level], 1, f"class-K function {self.name!r}")
        object.__setattr__(self, "_function", ca.Function(self.name, [level], [expr]))
        check_class_k(self, sample_range=self.sample_range)

    def __call__(self, level: Any) -> Any:
        if _is_symbolic(level):
            return self._function(level)
        arr = np.asarray(level, dtype=float)
        out = np.asarray(self._function(arr.reshape(1, -1)), dtype=float).reshape(arr.shape)
        return float(out) if out.ndim == 0 else out


def check_class_k(
    alpha: Callable[[Any], Any], *, sample_range: float = 100.0, n_samples: int = 4001
) -> None:
    """Check the extended class-K properties needed by eq. 3 on a grid of sample points.

    Checks ``alpha(0) = 0``, monotonicity on ``[-sample_range, sample_range]`` (no decrease
    anywhere, strict increase on ``|l| <= 1``, where floating point resolves it even for
    saturating functions) and ``alpha(l) <= l`` for sampled ``l >= 0``.

    Raises
    ------
    NotClassKError
        Naming the violated property and a witness point.
    """
    if not callable(alpha):
        raise NotClassKError(f"an alpha must be callable, got {type(alpha).__name__}")
    if not (isinstance(sample_range, (int, float)) and math.isfinite(sample_range)
            and sample_range > 1e-6):
        raise InvalidInputError(
            f"sample_range must be a finite number > 1e-6, got {sample_range!r}"
        )
    grid = _sample_grid(float(sample_range), int(n_samples))
    try:
        values = np.asarray(alpha(grid), dtype=float).reshape(-1)
        if values.shape != grid.shape:
            raise ValueError("not elementwise")
    except Exception:
        try:
            values = np.asarray([float(alpha(float(v))) for v in grid])
        except Exception as exc:
            raise NotClassKError(f"alpha could not be evaluated on numbers: {exc}") from None
    name = repr(alpha)
    zero = values[len(grid) // 2]
    if not np.isfinite(values).all():
        raise NotClassKError(
            f"{name} returns non-finite values on [-{sample_range}, {sample_range}]"
        )
    if abs(zero) > 1e-12:
        raise NotClassKError(f"{name} is not class-K: alpha(0) = {zero} != 0")
    # Strict increase is checked where floating point can resolve it: no decrease anywhere,
    # and no flat step on |l| <= 1 (a saturating alpha is numerically flat far out).
    diffs = np.diff(values)
    core = (np.abs(grid[:-1]) <= 1.0) & (np.abs(grid[1:]) <= 1.0)
    bad = (diffs < 0) | ((diffs <= 0) & core)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise NotClassKError(
            f"{name} is not strictly increasing: alpha({grid[i]:.6g}) = {values[i]:.6g} >= "
            f"alpha({grid[i + 1]:.6g}) = {values[i + 1]:.6g}"
        )
    pos = grid >= 0
    excess = values[pos] - grid[pos]
    if np.any(excess > 1e-12 * np.maximum(1.0, grid[pos])):
        i = int(np.argmax(excess))
        raise NotClassKError(
            f"{name} violates alpha(l) <= l for l >= 0: alpha({grid[pos][i]:.6g}) = "
            f"{values[pos][i]:.6g}"
        )


@functools.lru_cache(maxsize=16)
def _sample_grid(sample_range: float, n_samples: int) -> FloatArray:
    half = np.logspace(-6, np.log10(sample_range), n_samples // 2)
    grid = np.concatenate([-half[::-1], [0.0], half])
    grid.flags.writeable = False
    return grid


def as_class_k(alpha: Any, position: int) -> ClassKFunction:
    """Accept a :class:`ClassKFunction`, a float ``a`` (meaning ``Linear(a)``) or a callable."""
    if isinstance(alpha, ClassKFunction):
        return alpha
    if isinstance(alpha, bool):
        raise NotClassKError(f"alpha_{position} must not be a bool, got {alpha!r}")
    if isinstance(alpha, (int, float, np.integer, np.floating)):
        return Linear(float(alpha))
    if callable(alpha):
        return Custom(alpha, name=f"alpha_{position}")
    raise NotClassKError(
        f"alpha_{position} must be a ClassKFunction, a gain in (0, 1] or a callable, got {alpha!r}"
    )


# ---------------------------------------------------------------------------- the proof
ProofStatus = Literal["exact", "proven", "sampled"]
_PROOF_EDGES = np.concatenate([2.0 ** np.arange(-40, 1021, 4), [np.finfo(float).max]])
"""The geometric cover of ``[0, inf)`` the proof starts from (2^-40 .. 2^1020, then the
largest double: every finite level)."""


@dataclass(frozen=True)
class ClassKProof:
    """How ``alpha(l) <= l`` on the levels ``0 <= l <= upto`` is established
    (:func:`prove_below_identity`; ``HighOrderCBF.class_k_proofs``).

    Prop. 2's invariance needs exactly this for each ``alpha_j`` on the values its level
    ``psi_{j-1}(x, 0)`` can take: ``psi_{j-1}(f(x, 0), 0) = l - alpha_j(l) + psi_j >= 0``
    from ``l >= 0`` and ``psi_j >= 0``.

    Attributes
    ----------
    status : {"exact", "proven", "sampled"}
        ``"exact"``: by the form of the function (:class:`Linear`, :class:`Tanh`);
        ``"proven"``: by interval arithmetic on its traced graph over ``[0, upto]``;
        ``"sampled"``: only the sampled check of :func:`check_class_k` holds (see
        ``reason``, and ``counterexample`` when a violation was found).
    upto : float
        The largest level covered (``inf``: every ``l >= 0`` a double can hold, up to the
        largest double): for a barrier, an upper bound of its level over the whole state
        space.
    counterexample : float or None
        A level ``l`` in ``[0, upto]`` with ``alpha(l) > l`` (proven by interval
        arithmetic), if one was found.
    reason : str
        What is missing when ``status == "sampled"``.
    """

    status: ProofStatus
    upto: float
    counterexample: float | None = None
    reason: str = ""
    proven_upto: float = math.nan
    """Levels ``0 <= l <= proven_upto`` are proven (``upto`` when ``"exact"`` or
    ``"proven"``; where the proof stopped when ``"sampled"``)."""

    def __post_init__(self) -> None:
        if math.isnan(self.proven_upto) and self.status != "sampled":
            object.__setattr__(self, "proven_upto", self.upto)


def _trace_gap(alpha: Any) -> ca.Function:
    """``l -> l - alpha(l)`` traced to an SX function."""
    level = ca.SX.sym("l")
    expr = trace(lambda v: v[0] - alpha(v[0]), [level], 1, f"{alpha!r}")
    return ca.Function("gap", [level], [expr])


@casadi_guarded
def prove_below_identity(alpha: ClassKFunction, upto: float = math.inf) -> ClassKProof:
    """Prove ``alpha(l) <= l`` for ``0 <= l <= upto`` by interval arithmetic, where possible.

    :class:`Linear` and :class:`Tanh` satisfy it by their form (``"exact"``). For any other
    alpha the gap ``g(l) = l - alpha(l)`` of its traced graph is examined on a geometric
    cover of ``[0, upto]`` (``2^-40, 2^-36, ..., 2^1020``, the largest double; cut at
    ``upto`` when it is finite): a piece holds when ``g' >= 0`` on it (interval enclosure
    of the derivative, ``fmin``/``fmax`` through ``fabs``) and ``g >= 0`` at its left end,
    which chains from
    ``g(0) = -alpha(0) = 0`` (``alpha(0)`` evaluated) through every piece already held,
    or when a branch and bound (:func:`~delayshield.interval.infimum_1d`) proves ``min g >=
    0`` on it. A piece whose enclosure at a point is below 0 is a proven violation
    (``counterexample``). Graphs that may jump (``if_else``, ``floor``) get no
    derivative argument.

    Parameters
    ----------
    alpha : ClassKFunction
    upto : float
        The largest level of interest (``inf``: all ``l >= 0``; below 0 nothing needs
        proving).

    Returns
    -------
    ClassKProof

    Examples
    --------
    >>> import numpy as np
    >>> from delayshield import Custom
    >>> from delayshield.classk import prove_below_identity
    >>> prove_below_identity(Custom(lambda v: 0.5 * v + 0.1 * np.arctan(v))).status
    'proven'
    >>> late = Custom(lambda v: 0.5 * v + 0.6 * np.maximum(v - 150.0, 0.0))  # > v past 900
    >>> proof = prove_below_identity(late)
    >>> proof.status, 900.0 < proof.counterexample
    ('sampled', True)
    >>> prove_below_identity(late, upto=800.0).status    # a level that never exceeds 800
    'proven'
    """
    top = float(upto)
    if isinstance(alpha, (Linear, Tanh)):
        return ClassKProof("exact", math.inf)
    with np.errstate(all="ignore"):  # enclosures near the largest double overflow to inf
        return _prove_below_identity(alpha, top)


def _prove_below_identity(alpha: ClassKFunction, top: float) -> ClassKProof:
    if not top >= 0.0:  # the level is never >= 0 (nan: nothing known, handled below)
        if top < 0.0:
            return ClassKProof("proven", top, reason="the level is never >= 0")
        top = math.inf
    from .interval import IntervalFunction, infimum_1d, minmax_as_abs

    try:
        fn = _trace_gap(alpha)
        gap = IntervalFunction(fn)
    except Exception as exc:  # a graph without an interval extension, or not traceable
        return ClassKProof("sampled", top, reason=f"no interval extension ({exc})")
    try:
        at_zero = float(np.asarray(alpha(0.0), dtype=float).reshape(-1)[0])
    except Exception as exc:  # pragma: no cover - validated callables evaluate at 0
        return ClassKProof("sampled", top, reason=f"alpha(0) could not be evaluated ({exc})")
    edges = _PROOF_EDGES[_PROOF_EDGES < top]
    # an unbounded level: every finite one, the cover ends at the largest double
    cuts = np.concatenate([[0.0], edges] if top == math.inf else [[0.0], edges, [top]])
    lo, hi = cuts[:-1, None], cuts[1:, None]
    monotone = np.zeros(lo.shape[0], dtype=bool)
    if not gap.discontinuous_ops:
        level = ca.SX.sym("l")
        slope = ca.gradient(minmax_as_abs(fn)(level), level)
        (dl,), _ = IntervalFunction(ca.Function("dgap", [level], [slope]))([lo], [hi])
        monotone = dl[:, 0, 0] >= 0.0
    held = at_zero <= 0.0  # g(0) = -alpha(0) >= 0: where the chain starts
    for k in range(lo.shape[0]):
        a, b = float(lo[k, 0]), float(hi[k, 0])
        if held and monotone[k]:
            continue
        if math.isfinite(b):
            res = infimum_1d(gap, a, b, rounds=40, max_boxes=4000)
            if res.upper < 0.0:
                return _violated(top, res.at, a)
            if res.lower >= 0.0:
                held = True
                continue
        # not proven from here on: look for a violation further out, at the cover's points
        points = np.unique(np.concatenate([lo[k:, 0], hi[k:, 0], 0.5 * (lo[k:, 0] + hi[k:, 0])]))
        points = points[np.isfinite(points)][:, None]
        _, (vh,) = gap([points], [points])
        bad = np.flatnonzero(vh[:, 0, 0] < 0.0)  # g(l) < 0 proven at a point
        if bad.size:
            return _violated(top, float(points[bad[0], 0]), a)
        return ClassKProof(
            "sampled", top, proven_upto=a,
            reason=f"alpha(l) <= l is proven for 0 <= l <= {a:.6g} only, not on "
                   f"[{a:.6g}, {b:.6g}]")
    return ClassKProof("proven", top)


def _violated(top: float, at: float, proven: float) -> ClassKProof:
    return ClassKProof(
        "sampled", top, counterexample=at, proven_upto=min(proven, at),
        reason=f"alpha({at:.6g}) > {at:.6g} (proven by interval arithmetic): Prop. 2's "
               "invariance fails for levels there")
