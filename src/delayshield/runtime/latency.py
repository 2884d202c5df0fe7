"""Latency of a controller, and the computation delay it calls for.

A nominal controller that takes longer than one sampling period ``T`` to compute its input
cannot act on the state it was started from: its input reaches the plant ``tau`` periods
later. The paper compensates this delay with Mita's predictor (Section 4), given the
integer ``tau``. This module measures how long a controller takes
(:func:`measure_latency`, a :class:`LatencyProfile` of wall-clock samples) and turns a
quantile of that profile into the delay in periods (:func:`suggest_delay`).

Examples
--------
>>> import numpy as np
>>> from delayshield.runtime.latency import LatencyProfile, suggest_delay
>>> profile = LatencyProfile.from_samples([0.004, 0.006, 0.012, 0.030])
>>> profile.max
0.03
>>> suggest_delay(profile, period=0.01, quantile=1.0)
3
>>> suggest_delay(profile, period=0.05, quantile=1.0)
1
"""

from __future__ import annotations

import math
import numbers
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

# absolute, so that pytest's doctest collection can import this file before the package's
# runtime/__init__.py exists
from delayshield.errors import InvalidInputError

__all__ = ["LatencyProfile", "measure_latency", "suggest_delay"]

FloatArray = NDArray[np.float64]

_MAX_BINS = 50
"""Most histogram bins of a profile (``ceil(sqrt(n))`` bins below that)."""

_ROUND_OFF = 1e-9
"""Relative distance to a whole number of periods treated as floating round-off."""


@dataclass(frozen=True, kw_only=True, eq=False)
class LatencyProfile:
    """Wall-clock durations of repeated calls of a function, with their summary.

    Build one with :meth:`from_samples` or :func:`measure_latency`; the summary fields are
    computed from ``samples`` there. Quantiles use numpy's default (linear) interpolation.

    Attributes
    ----------
    samples : (n,) ndarray
        Durations in seconds, in call order (``n >= 1``; calls that raised are not in it).
    p50, p90, p99, p999 : float
        The 0.5, 0.9, 0.99 and 0.999 quantiles of ``samples`` (seconds).
    max, mean : float
        Largest and mean sample (seconds).
    histogram : tuple of (counts, edges)
        ``counts`` (``(b,)`` int ndarray) of the samples in the ``b`` bins whose edges, in
        seconds, are ``edges`` (``(b + 1,)`` ndarray). The bins are log-spaced when the
        samples span more than one decade (``max > 10 min > 0``), else equally spaced.
    errors : int
        Calls that raised (not timed).
    """

    samples: FloatArray
    p50: float
    p90: float
    p99: float
    p999: float
    max: float
    mean: float
    histogram: tuple[NDArray[np.int64], FloatArray]
    errors: int = 0

    @classmethod
    def from_samples(cls, samples: Any, errors: int = 0) -> LatencyProfile:
        """A profile of the durations ``samples`` (seconds, in call order).

        Parameters
        ----------
        samples : (n,) array_like
            Durations in seconds; finite, non-negative, at least one.
        errors : int
            Calls that raised (non-negative integer).

        Returns
        -------
        LatencyProfile

        Raises
        ------
        InvalidInputError
            ``samples`` empty, not one-dimensional, not finite or negative; ``errors`` not
            a non-negative integer.

        Examples
        --------
        >>> from delayshield.runtime.latency import LatencyProfile
        >>> p = LatencyProfile.from_samples([1e-3, 2e-3, 3e-3], errors=1)
        >>> p.p50, p.errors
        (0.002, 1)
        """
        try:
            values = np.array(samples, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"samples must be numbers (seconds): {exc}") from exc
        if values.ndim != 1:
            raise InvalidInputError(
                f"samples must be a one-dimensional sequence, got shape {values.shape}")
        if values.size == 0:
            raise InvalidInputError(
                "samples is empty: a latency profile needs at least one timed call")
        if not np.isfinite(values).all():
            raise InvalidInputError("samples must be finite (seconds)")
        if (values < 0).any():
            raise InvalidInputError(
                f"samples must be non-negative (seconds), got min {values.min():g}")
        n_errors = _nonnegative_int(errors, "errors")
        p50, p90, p99, p999 = (float(v) for v in np.quantile(values, [0.5, 0.9, 0.99, 0.999]))
        values.setflags(write=False)
        return cls(samples=values, p50=p50, p90=p90, p99=p99, p999=p999,
                   max=float(values.max()), mean=float(values.mean()),
                   histogram=_histogram(values), errors=n_errors)

    @property
    def n(self) -> int:
        """Number of timed calls (``len(samples)``)."""
        return int(self.samples.size)

    def quantile(self, q: float) -> float:
        """The ``q`` quantile of the samples in seconds (numpy's linear interpolation).

        Parameters
        ----------
        q : float
            In ``[0, 1]``; ``1`` gives ``max``.

        Raises
        ------
        InvalidInputError
            ``q`` not a number in ``[0, 1]``.
        """
        qv = _real(q, "q")
        if not 0.0 <= qv <= 1.0:
            raise InvalidInputError(f"q must be in [0, 1], got {q!r}")
        return float(np.quantile(self.samples, qv))

    def to_dict(self, *, include_samples: bool = True) -> dict[str, Any]:
        """The profile as plain JSON-ready types, every time in seconds.

        Parameters
        ----------
        include_samples : bool
            Include the list of samples (``"samples"``).

        Returns
        -------
        dict
            ``n``, ``errors``, ``p50``, ``p90``, ``p99``, ``p999``, ``max``, ``mean``,
            ``histogram`` (``{"counts": [...], "edges": [...]}``) and, with
            ``include_samples``, ``samples``.
        """
        counts, edges = self.histogram
        out: dict[str, Any] = {
            "n": self.n, "errors": int(self.errors), "p50": self.p50, "p90": self.p90,
            "p99": self.p99, "p999": self.p999, "max": self.max, "mean": self.mean,
            "histogram": {"counts": [int(c) for c in counts],
                          "edges": [float(e) for e in edges]},
        }
        if include_samples:
            out["samples"] = [float(s) for s in self.samples]
        return out


def measure_latency(
    fn: Callable[[FloatArray], Any],
    states: Iterable[Any],
    repeats: int = 1,
    *,
    warmup: int = 1,
    clock: Callable[[], float] = time.perf_counter,
    progress: bool = False,
) -> LatencyProfile:
    """Time ``fn(x)`` for each state ``x`` of ``states``, ``repeats`` times each.

    First ``warmup`` untimed calls on the first state (a solver's set-up, caches); their
    exceptions are ignored. Then, state by state, ``repeats`` timed calls: ``clock()`` is
    read right before each call and right after each call that returns. A call that raises
    counts in ``LatencyProfile.errors`` and is not timed.

    Parameters
    ----------
    fn : callable
        ``fn(x)``; its result is discarded. A stateful ``fn`` (a warm-started solver) sees
        the states in order, so pass them along a trajectory to time it as in closed loop.
    states : iterable of (n_x,) array_like, or (n, n_x) array_like
        The states, at least one. Each is passed as a fresh float ndarray.
    repeats : int
        Timed calls per state (``>= 1``).
    warmup : int
        Untimed calls on the first state before timing (``>= 0``).
    clock : callable
        ``clock() -> float`` seconds; default ``time.perf_counter``.
    progress : bool
        Show a tqdm progress bar on standard error.

    Returns
    -------
    LatencyProfile
        The durations in call order, and the number of calls that raised.

    Raises
    ------
    InvalidInputError
        ``fn`` not callable, no states, ``repeats`` / ``warmup`` not valid integers, a
        duration negative or not finite (a bad ``clock``), or every timed call raised (the
        last exception is chained as ``__cause__``).

    Examples
    --------
    >>> import numpy as np
    >>> from delayshield.runtime.latency import measure_latency
    >>> ticks = iter([0.0, 0.5, 1.0, 1.25])
    >>> profile = measure_latency(np.sum, [[1.0, 2.0], [3.0, 4.0]], warmup=0,
    ...                           clock=lambda: next(ticks))
    >>> profile.samples.tolist()
    [0.5, 0.25]
    """
    if not callable(fn):
        raise InvalidInputError(f"fn must be callable, got {type(fn).__name__}")
    n_repeats = _nonnegative_int(repeats, "repeats", allow_zero=False)
    n_warmup = _nonnegative_int(warmup, "warmup")
    xs = _as_states(states)
    for _ in range(n_warmup):
        try:
            fn(xs[0].copy())
        except Exception:  # the timed calls count the errors
            pass
    samples: list[float] = []
    errors = 0
    last_error: Exception | None = None
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(xs) * n_repeats, desc="latency", unit="call")
    try:
        for x in xs:
            for _ in range(n_repeats):
                arg = x.copy()
                start = clock()
                try:
                    fn(arg)
                except Exception as exc:  # counted, not timed
                    errors += 1
                    last_error = exc
                else:
                    samples.append(clock() - start)
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    if not samples:
        raise InvalidInputError(
            f"all {errors} timed calls of fn raised; last: {last_error!r}") from last_error
    return LatencyProfile.from_samples(samples, errors=errors)


def suggest_delay(
    profile: LatencyProfile, period: float, quantile: float = 0.999, *, margin: float = 0.0
) -> int:
    """The computation delay ``tau`` in sampling periods that the latency ``profile`` needs.

    A computation started at a sampling instant must finish before the instant ``tau``
    periods later, where its input is applied::

        tau = max(1, ceil((profile.quantile(quantile) + margin) / period))

    A latency of exactly ``k`` periods gives ``k`` (a relative distance to ``k`` below
    ``1e-9`` is treated as floating round-off: ``0.3 / 0.1`` is ``3``), a latency just above
    gives ``k + 1``. At least one period: the input is never applied at the instant its
    state was measured.

    Parameters
    ----------
    profile : LatencyProfile
        Measured durations (seconds).
    period : float
        Sampling period ``T`` in seconds (positive, finite).
    quantile : float
        Quantile of the profile the delay covers, in ``(0, 1]``; ``1`` covers the slowest
        sample. Default ``0.999``.
    margin : float
        Seconds added to the quantile (non-negative, finite), e.g. for the time to read the
        sensor and write the actuator.

    Returns
    -------
    int
        ``tau >= 1``.

    Raises
    ------
    InvalidInputError
        ``profile`` not a :class:`LatencyProfile`, ``period`` not positive and finite,
        ``quantile`` outside ``(0, 1]``, ``margin`` negative or not finite.

    Examples
    --------
    >>> from delayshield.runtime.latency import LatencyProfile, suggest_delay
    >>> p = LatencyProfile.from_samples([0.1])
    >>> suggest_delay(p, 0.05, quantile=1.0), suggest_delay(p, 0.05, 1.0, margin=1e-6)
    (2, 3)
    """
    if not isinstance(profile, LatencyProfile):
        raise InvalidInputError(
            f"profile must be a LatencyProfile, got {type(profile).__name__}")
    t = _real(period, "period")
    if not (math.isfinite(t) and t > 0.0):
        raise InvalidInputError(f"period must be positive and finite, got {period!r}")
    q = _real(quantile, "quantile")
    if not 0.0 < q <= 1.0:
        raise InvalidInputError(f"quantile must be in (0, 1], got {quantile!r}")
    m = _real(margin, "margin")
    if not (math.isfinite(m) and m >= 0.0):
        raise InvalidInputError(f"margin must be non-negative and finite, got {margin!r}")
    ratio = (profile.quantile(q) + m) / t
    nearest = round(ratio)
    periods = nearest if math.isclose(ratio, nearest, rel_tol=_ROUND_OFF) else math.ceil(ratio)
    return max(1, int(periods))


# --------------------------------------------------------------------------- helpers
def _real(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InvalidInputError(f"{name} must be a real number, got {value!r}")
    return float(value)


def _nonnegative_int(value: Any, name: str, *, allow_zero: bool = True) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InvalidInputError(
            f"{name} must be an integer, got {value!r} ({type(value).__name__})")
    if value < 0 or (value == 0 and not allow_zero):
        bound = "non-negative" if allow_zero else "positive"
        raise InvalidInputError(f"{name} must be a {bound} integer, got {value}")
    return int(value)


def _as_states(states: Any) -> list[FloatArray]:
    if isinstance(states, np.ndarray) and states.ndim != 2:
        raise InvalidInputError(
            f"states as an array must have shape (n, n_x), got {states.shape}")
    try:
        xs = [np.array(s, dtype=np.float64) for s in states]
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"states must be an iterable of state vectors: {exc}") from exc
    if not xs:
        raise InvalidInputError("states is empty: give at least one state")
    return xs


def _histogram(values: FloatArray) -> tuple[NDArray[np.int64], FloatArray]:
    n_bins = int(min(_MAX_BINS, max(1, math.ceil(math.sqrt(values.size)))))
    lo, hi = float(values.min()), float(values.max())
    if lo > 0.0 and hi > 10.0 * lo:
        edges = np.geomspace(lo, hi, n_bins + 1)
        edges[0], edges[-1] = lo, hi
        counts, edges = np.histogram(values, bins=edges)
    else:
        counts, edges = np.histogram(values, bins=n_bins)
    return counts.astype(np.int64), edges.astype(np.float64)
