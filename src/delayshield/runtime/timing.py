"""Models of compute time for simulated (virtual-clock) runs: fixed, jittered, heavy-tailed,
overrunning, never answering; and a parser for the CLI's ``--compute-time``."""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..errors import InvalidInputError, InvalidTypeError
from ..validation import as_number

__all__ = ["ComputeTime", "Fixed", "LogNormal", "Never", "Overrunning", "Pareto", "Uniform",
           "as_compute_time", "parse_compute_time", "sample_seconds"]


@runtime_checkable
class ComputeTime(Protocol):
    """A distribution of compute times in seconds: ``sample(rng) -> float`` (``inf``: never)."""

    def sample(self, rng: np.random.Generator) -> float: ...


def _seconds(value: Any, name: str, *, allow_zero: bool = True) -> float:
    return as_number(value, name, minimum=0.0 if allow_zero else None,
                     positive=not allow_zero, unit=" seconds")


def as_compute_time(value: Any, name: str) -> ComputeTime:
    """``value`` if it has a ``sample(rng)`` method (a :class:`ComputeTime`), else the
    package's :class:`~delayshield.errors.InvalidTypeError` naming ``name``."""
    if not callable(getattr(value, "sample", None)):
        raise InvalidTypeError(
            f"{name} must be a compute-time model with a sample(rng) method (Fixed, Uniform, "
            f"LogNormal, Pareto, Overrunning, Never), got {value!r} ({type(value).__name__})")
    return value


def sample_seconds(model: ComputeTime, rng: np.random.Generator, name: str) -> float:
    """One sample of ``model``, checked: a number of seconds ``>= 0`` (``inf``: never).

    A model of the user's that returns something else (a string, NaN, a negative time)
    raises the package's error naming ``name`` instead of failing later in the loop.
    """
    value = model.sample(rng)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InvalidTypeError(f"{name}.sample(rng) must return a number of seconds, got "
                               f"{value!r} ({type(value).__name__})")
    v = float(value)
    if not v >= 0.0:  # NaN included
        raise InvalidInputError(f"{name}.sample(rng) must return seconds >= 0 (inf: never), "
                                f"got {v!r}")
    return v


_MAX_EXPONENT = 709.0  # math.exp overflows a float above ~709.78


@dataclass(frozen=True)
class Fixed:
    """Always ``seconds``."""

    seconds: float

    def __post_init__(self) -> None:
        _seconds(self.seconds, "Fixed.seconds")

    def sample(self, rng: np.random.Generator) -> float:
        return float(self.seconds)


@dataclass(frozen=True)
class Uniform:
    """Uniform on ``[low, high]`` (jitter)."""

    low: float
    high: float

    def __post_init__(self) -> None:
        if _seconds(self.high, "Uniform.high") < _seconds(self.low, "Uniform.low"):
            raise InvalidInputError(f"Uniform needs low <= high, got {self.low}, {self.high}")

    def sample(self, rng: np.random.Generator) -> float:
        return float(rng.uniform(self.low, self.high))


@dataclass(frozen=True)
class LogNormal:
    """Log-normal with the given ``median`` and log-standard deviation ``sigma`` (jitter with
    a moderate right tail, typical of solver iterations)."""

    median: float
    sigma: float

    def __post_init__(self) -> None:
        _seconds(self.median, "LogNormal.median", allow_zero=False)
        _seconds(self.sigma, "LogNormal.sigma")

    def sample(self, rng: np.random.Generator) -> float:
        exponent = self.sigma * rng.standard_normal()
        if exponent > _MAX_EXPONENT:  # beyond any float: a computation that never ends
            return math.inf
        return float(self.median * math.exp(exponent))


@dataclass(frozen=True)
class Pareto:
    """Heavy tail: ``minimum + scale * Lomax(tail_index)``; a smaller ``tail_index`` is a
    heavier tail (infinite variance below 2, infinite mean below 1)."""

    minimum: float
    scale: float
    tail_index: float

    def __post_init__(self) -> None:
        _seconds(self.minimum, "Pareto.minimum")
        _seconds(self.scale, "Pareto.scale")
        as_number(self.tail_index, "Pareto.tail_index", positive=True)

    def sample(self, rng: np.random.Generator) -> float:
        return float(self.minimum + self.scale * rng.pareto(self.tail_index))


@dataclass(frozen=True)
class Overrunning:
    """``base``; with probability ``probability`` an overrun adds ``extra`` to it."""

    base: ComputeTime
    probability: float
    extra: ComputeTime

    def __post_init__(self) -> None:
        as_compute_time(self.base, "Overrunning.base")
        as_compute_time(self.extra, "Overrunning.extra")
        as_number(self.probability, "Overrunning.probability", minimum=0.0, maximum=1.0)

    def sample(self, rng: np.random.Generator) -> float:
        t = self.base.sample(rng)
        if rng.random() < self.probability:
            t += self.extra.sample(rng)
        return t


@dataclass(frozen=True)
class Never:
    """A computation that never answers (``inf``)."""

    def sample(self, rng: np.random.Generator) -> float:
        return math.inf


def _numbers(text: str, count: int, form: str) -> list[float]:
    parts = [p for p in text.split(",") if p.strip()]
    if len(parts) != count:
        raise InvalidInputError(f"expected {form}, got {text!r}")
    try:
        return [float(p) for p in parts]
    except ValueError:
        raise InvalidInputError(f"expected {form}, got {text!r}") from None


def parse_compute_time(text: str) -> ComputeTime:
    """A compute-time model from text (seconds).

    Forms: ``fixed:S``, ``uniform:LOW,HIGH``, ``lognormal:MEDIAN,SIGMA``,
    ``pareto:MIN,SCALE,TAIL_INDEX``, ``overrun:BASE,P,EXTRA`` (``BASE`` with probability
    ``1 - P``, ``BASE + EXTRA`` with probability ``P``), ``never``.

    Examples
    --------
    >>> parse_compute_time("overrun:0.04,0.1,0.05")
    Overrunning(base=Fixed(seconds=0.04), probability=0.1, extra=Fixed(seconds=0.05))
    """
    if not isinstance(text, str):
        raise InvalidTypeError(f"a compute-time model must be given as text (e.g. "
                               f"'fixed:0.04'), got {text!r} ({type(text).__name__})")
    kind, _, rest = text.strip().partition(":")
    kind = kind.lower()
    if kind == "never" and not rest:
        return Never()
    if kind == "fixed":
        (s,) = _numbers(rest, 1, "fixed:SECONDS")
        return Fixed(s)
    if kind == "uniform":
        lo, hi = _numbers(rest, 2, "uniform:LOW,HIGH")
        return Uniform(lo, hi)
    if kind == "lognormal":
        med, sig = _numbers(rest, 2, "lognormal:MEDIAN,SIGMA")
        return LogNormal(med, sig)
    if kind == "pareto":
        mn, sc, a = _numbers(rest, 3, "pareto:MIN,SCALE,TAIL_INDEX")
        return Pareto(mn, sc, a)
    if kind == "overrun":
        base, p, extra = _numbers(rest, 3, "overrun:BASE,P,EXTRA")
        return Overrunning(Fixed(base), p, Fixed(extra))
    raise InvalidInputError(
        f"unknown compute-time model {text!r}: use fixed:S, uniform:LOW,HIGH, "
        "lognormal:MEDIAN,SIGMA, pareto:MIN,SCALE,TAIL_INDEX, overrun:BASE,P,EXTRA or never")
