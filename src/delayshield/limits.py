"""Documented size limits, checked before anything is allocated.

Requests far beyond what a closed-loop study on one machine needs (``steps=1e12``, a grid
of ten million rollouts, a delay of ten thousand steps, a million states) would otherwise
raise a raw :class:`MemoryError` deep inside NumPy or CasADi, or run for hours without a
word. Each size below has a limit; a request above it raises
:class:`~delayshield.errors.SizeLimitError` naming the size, the limit, an estimate of the
cost where one is known, and the override.

The override is explicit: wrap the call in :func:`allow_large` (the command line's
``--force`` does this), and the checks are skipped for the calls made inside it.

=================  ==========  =====================================================
size               limit       what it bounds
=================  ==========  =====================================================
``steps``          1,000,000   time steps of one closed loop, rollout, runtime run or
                               signal prediction (``ExogenousSignal.predict``)
``rollouts``       1,000,000   rollouts of one sweep (grid x Monte Carlo)
``grid_points``    100,000     grid of the exact scalar solver, or of a state grid
``delay``          1,000       delay ``tau`` in sampling periods (any of the delays:
                               ``shield_delay``, ``nominal_delay`` of the runtime)
``backup_chain``   1,000       certified backups chained with each runtime commit
``workers``        256         worker threads or processes of the runtime's slow stage
``samples``        10,000,000  sampled states of a check (``check_barrier``,
                               ``delayshield check --samples``)
``barriers``       1,000       barriers of one shield (each adds a CasADi function and
                               its share of the generated C)
``real_time``      86,400      seconds of wall-clock time of one runtime run on the real
                               clock (``steps x period``: ``--period 1e10`` is refused)
``state_dim``      1,000       state dimension ``n_x`` (also ``n_x + tau n_u``)
``input_dim``      100         input dimension ``n_u``
=================  ==========  =====================================================

What a request near a limit costs (the estimates in the messages): a run keeps about 40
floats per step (``steps = 10**6``: ~0.3 GB, tens of seconds); a worker process is a Python
interpreter with the nominal's imports (~0.1-0.5 GB and 1-3 s to start each); a check
evaluates ``psi_r`` on every sample times its input grid; the C of a shield grows with its
barriers (``Shield.compile`` warns with an estimate from
:data:`COMPILE_WARN_BARRIERS` barriers on).
"""

from __future__ import annotations

import contextlib
import contextvars
import warnings
from collections.abc import Iterator
from typing import Final

from .errors import SizeLimitError

__all__ = ["COMPILE_SECONDS_PER_BARRIER", "COMPILE_WARN_BARRIERS", "LIMITS", "allow_large",
           "check_size", "large_allowed", "warn_long_build"]

LIMITS: Final[dict[str, int]] = {
    "steps": 1_000_000,
    "rollouts": 1_000_000,
    "grid_points": 100_000,
    "delay": 1_000,
    "backup_chain": 1_000,
    "workers": 256,
    "samples": 10_000_000,
    "barriers": 1_000,
    "real_time": 86_400,
    "state_dim": 1_000,
    "input_dim": 100,
}
"""The limit of each size (inclusive)."""

COMPILE_WARN_BARRIERS: Final[int] = 50
"""From this many barriers on, compiling a shield warns first (with an estimate of the time),
so a long build is never silent."""

COMPILE_SECONDS_PER_BARRIER: Final[float] = 0.07
"""Measured cost of one barrier in a first native build (code generation and the C compiler,
2 cores under load: 100 unicycle disc barriers took 7.3 s); the estimate of the warning."""


def warn_long_build(barriers: int, what: str, stacklevel: int = 3) -> None:
    """Warn before a native build of ``barriers`` barriers that will take long (a word of
    progress instead of minutes of silence); nothing below :data:`COMPILE_WARN_BARRIERS`.

    The native layer calls it on a cache miss only, just before generating the code: a
    library found in the verified cache loads without a word.

    Examples
    --------
    >>> import warnings
    >>> from delayshield.limits import warn_long_build
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     warnings.simplefilter("always")
    ...     warn_long_build(1000, "Shield.compile")
    >>> str(caught[0].message)  # doctest: +ELLIPSIS
    'Shield.compile: building native code for 1000 barriers: about 70 s the first time ...'
    """
    if barriers < COMPILE_WARN_BARRIERS:
        return
    seconds = barriers * COMPILE_SECONDS_PER_BARRIER
    warnings.warn(
        f"{what}: building native code for {barriers} barriers: about {seconds:.0f} s the "
        f"first time (~{COMPILE_SECONDS_PER_BARRIER * 1e3:.0f} ms per barrier; later builds "
        "of the same shield load from the cache)", RuntimeWarning, stacklevel=stacklevel)

_ALLOW: contextvars.ContextVar[bool] = contextvars.ContextVar("delayshield_allow_large",
                                                              default=False)


@contextlib.contextmanager
def allow_large() -> Iterator[None]:
    """Skip the size checks for the calls made inside the ``with`` block.

    Examples
    --------
    >>> from delayshield.limits import allow_large, check_size
    >>> with allow_large():
    ...     check_size("steps", 5_000_000)
    """
    token = _ALLOW.set(True)
    try:
        yield
    finally:
        _ALLOW.reset(token)


def large_allowed() -> bool:
    """True inside :func:`allow_large`."""
    return _ALLOW.get()


def check_size(name: str, value: int, *, what: str | None = None,
               estimate: str | None = None) -> None:
    """Refuse ``value`` if it exceeds ``LIMITS[name]`` (unless :func:`allow_large` is active).

    Parameters
    ----------
    name : str
        A key of :data:`LIMITS`.
    value : int
        The requested size.
    what : str, optional
        How the caller calls it in the message (e.g. ``"--steps"`` or ``"sweep.rollouts"``);
        default ``name``.
    estimate : str, optional
        What the request would cost (e.g. ``"about 3 h and 12 GB"``), added to the message.

    Raises
    ------
    SizeLimitError
        If ``value > LIMITS[name]`` outside :func:`allow_large`.

    Examples
    --------
    >>> from delayshield.limits import check_size
    >>> check_size("delay", 8)
    >>> check_size("delay", 10_000, what="--tau")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    delayshield.errors.SizeLimitError: --tau = 10000 exceeds the limit of 1000 (delay); ...
    """
    limit = LIMITS[name]
    if value <= limit or _ALLOW.get():
        return
    cost = f"; it would take {estimate}" if estimate else ""
    raise SizeLimitError(
        f"{what or name} = {value} exceeds the limit of {limit} ({name}){cost}; to run it "
        "anyway, call it inside delayshield.limits.allow_large() (command line: --force)"
    )
