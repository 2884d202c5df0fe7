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
from typing import Any

import casadi as ca
import numpy as np

from ._casadi_lock import casadi_guarded
from ._tracing import FloatArray, trace
from .errors import InvalidInputError, NotClassKError

__all__ = ["ClassKFunction", "Custom", "Linear", "Tanh", "check_class_k"]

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
