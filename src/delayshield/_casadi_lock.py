"""One process-wide lock around CasADi construction (issue 18: building from threads).

CasADi releases the interpreter lock in most of its calls, so Python threads run its C++
code at the same time. Evaluating *different* CasADi functions, or one SX/MX function, from
several threads is safe (each call checks out its own memory; the package's per-step calls
go through :class:`~delayshield._fast.FastFunction`, one memory per thread, or through
native capsules). Construction is another matter: building symbols and expression graphs,
``casadi.Function`` objects, derivatives, ``nlpsol``/``conic``/``Opti`` solvers (plugin
loading), generating C code and loading libraries touch state shared between objects
(the expression graph of a model and its barriers, plugin and function caches) that CasADi
does not promise to guard, and the native layer keeps a registry of loaded libraries. A
safety filter that crashes is worse than none, so the package serializes all of it.

The rule
--------
Every place in the package that builds CasADi symbolic objects or functions, creates a
solver, generates code or loads a native library runs under :data:`CASADI_LOCK` (the
constructors of :class:`~delayshield.DiscreteSystem`, :class:`~delayshield.HighOrderCBF`,
the class-K functions, :class:`~delayshield.Shield` and its solvers, the controllers and
baselines, the predictor, the native build and load, and the symbolic helpers). It is
re-entrant (a controller's constructor builds a shield, which builds solvers), coarse
(one acquisition per constructor) and never taken on the per-step path: stepping
controllers from several threads pays nothing for it. It is never held while waiting for
another thread of the package (the runtime's workers, a sweep's processes), so it cannot
deadlock them; it is held during a native build (a cache miss compiles for seconds), so
other threads' construction waits for that build.

What is not locked: calling one ``nlpsol`` object (e.g. an IPOPT nominal) from several
threads at once crashes inside CasADi (every ordinary call uses the solver's memory 0);
give each thread its own solver, or wrap the solver in a ``casadi.Function`` called
through separate memory. Your own CasADi construction running in other threads while
delayshield builds can take :data:`CASADI_LOCK` too (``with delayshield.casadi_lock:``).
"""

from __future__ import annotations

import functools
import os
import threading
from collections.abc import Callable
from typing import Any, TypeVar

__all__ = ["CASADI_LOCK", "casadi_guarded"]

F = TypeVar("F", bound=Callable[..., Any])


class _CasadiLock:
    """A re-entrant lock, renewed in a forked child (a fork taken while another thread held
    it would otherwise leave the child's copy held forever)."""

    def __init__(self) -> None:
        self._lock = threading.RLock()

    def _renew(self) -> None:
        self._lock = threading.RLock()

    def acquire(self, blocking: bool = True, timeout: float = -1) -> bool:
        """Acquire (``threading.RLock.acquire``)."""
        return self._lock.acquire(blocking, timeout)

    def release(self) -> None:
        """Release (``threading.RLock.release``)."""
        self._lock.release()

    def __enter__(self) -> bool:
        return self._lock.acquire()

    def __exit__(self, *exc: object) -> None:
        self._lock.release()

    def __repr__(self) -> str:
        return f"<delayshield CasADi lock {self._lock!r}>"


CASADI_LOCK = _CasadiLock()
"""The process-wide re-entrant lock held around every CasADi construction of the package."""

if hasattr(os, "register_at_fork"):  # POSIX
    os.register_at_fork(after_in_child=CASADI_LOCK._renew)


def casadi_guarded(fn: F) -> F:
    """Run ``fn`` under :data:`CASADI_LOCK` (for constructors and symbolic builders).

    The wrapper is one more frame on the stack: a function that warns with a
    ``stacklevel`` pointing at its caller (or calls code that does, through it) takes
    ``with CASADI_LOCK:`` in its body instead, so the warning still names the caller's line.
    """

    @functools.wraps(fn)
    def guarded(*args: Any, **kwargs: Any) -> Any:
        with CASADI_LOCK:
            return fn(*args, **kwargs)

    return guarded  # type: ignore[return-value]
