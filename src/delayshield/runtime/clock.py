"""Clocks: real (monotonic) time and a virtual clock for deterministic runs and tests."""

from __future__ import annotations

import time
from typing import Protocol, runtime_checkable

from ..errors import InvalidInputError

__all__ = ["Clock", "RealClock", "VirtualClock"]


@runtime_checkable
class Clock(Protocol):
    """What the runtime needs from a clock (seconds, monotonic, arbitrary origin).

    ``virtual`` tells the runtime whether time is simulated: a virtual clock only moves
    when the runtime advances it (by simulated compute times), so the same run is
    reproduced exactly; a real clock moves by itself.
    """

    virtual: bool

    def now(self) -> float:
        """The current time in seconds."""
        ...

    def sleep_until(self, t: float) -> None:
        """Return at time ``t`` (at once when ``t`` has passed)."""
        ...


_MAX_SLEEP = 3600.0  # seconds per time.sleep call


class RealClock:
    """``time.monotonic`` (``CLOCK_MONOTONIC``: the same clock in every process).

    ``sleep_until`` sleeps to ``spin`` seconds before the deadline, then spins on the clock,
    so that wake-ups are late by microseconds rather than by the scheduler's slice.

    Parameters
    ----------
    spin : float
        Seconds before a deadline at which to stop sleeping and spin (default 0.5 ms).
    """

    virtual = False

    def __init__(self, spin: float = 5e-4) -> None:
        if not (spin >= 0.0 and spin < 1.0):
            raise InvalidInputError(f"spin must be in [0, 1) seconds, got {spin!r}")
        self.spin = float(spin)

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        while True:
            remaining = t - time.monotonic()
            if remaining <= 0.0:
                return
            if remaining > self.spin:  # in chunks: time.sleep refuses years (OverflowError)
                time.sleep(min(remaining - self.spin, _MAX_SLEEP))


class VirtualClock:
    """Simulated time: it moves only by :meth:`sleep_until` and :meth:`advance`.

    Parameters
    ----------
    start : float
        The initial time in seconds.

    Examples
    --------
    >>> clock = VirtualClock()
    >>> clock.sleep_until(0.05); clock.advance(0.01); clock.now()
    0.060000000000000005
    """

    virtual = True

    def __init__(self, start: float = 0.0) -> None:
        self._t = float(start)

    def now(self) -> float:
        return self._t

    def sleep_until(self, t: float) -> None:
        if t > self._t:
            self._t = float(t)

    def advance(self, dt: float) -> None:
        """Let ``dt >= 0`` seconds pass (a simulated computation)."""
        if not dt >= 0.0:
            raise InvalidInputError(f"a clock cannot go back: dt = {dt!r}")
        self._t += float(dt)
