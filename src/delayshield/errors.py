"""Exception hierarchy of delayshield.

Every error the package raises on purpose derives from :class:`DelayShieldError`, so
callers can catch the package's failures with one ``except`` clause. Each subclass
also derives from the matching built-in exception (``ValueError``, ``RuntimeError``),
so code written against the built-ins keeps working.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = [
    "ClassKWarning",
    "CompilerNotFoundError",
    "DegradedRunWarning",
    "DelayShieldError",
    "DemoProcessError",
    "InvalidInputError",
    "InvalidTypeError",
    "MissingExtraError",
    "NativeLibraryError",
    "NominalStageError",
    "NominalTimeoutError",
    "NonFiniteError",
    "NotClassKError",
    "OutsideRegionError",
    "OutsideRegionWarning",
    "RelativeDegreeError",
    "ShieldInfeasible",
    "SizeLimitError",
    "SweepConfigError",
    "SweepLockedError",
    "TracingError",
    "UnattainableMarginWarning",
    "UnsafeInitialStateError",
]


class DelayShieldError(Exception):
    """Base class of every error raised by delayshield."""


class InvalidInputError(DelayShieldError, ValueError):
    """An argument has the wrong shape, type or value (NaN, inf, negative delay, ...)."""


class InvalidTypeError(InvalidInputError, TypeError):
    """An argument has the wrong type (a string, ``None`` or a boolean where a number is meant).

    Both an :class:`InvalidInputError` (so one ``except`` catches every bad argument) and a
    ``TypeError`` (the built-in for a wrong type), as Gymnasium's wrappers split them: a wrong
    type is a ``TypeError``, a wrong value a ``ValueError``.
    """


class NonFiniteError(InvalidInputError):
    """A computed quantity (predicted state, nominal input) became NaN or infinite.

    :func:`~delayshield.simulate.simulate` ends such a run with ``stop_reason="diverged"``.
    """


class SizeLimitError(InvalidInputError):
    """A size (steps, rollouts, grid points, delay, state dimension) exceeds its documented limit.

    The message states the limit, an estimate of the time or memory the request would take
    and how to override the limit (:func:`delayshield.limits.allow_large`, or ``--force`` on
    the command line).
    """


class NotClassKError(DelayShieldError, ValueError):
    """A function offered as an extended class-K function is not one.

    The HOCBF construction (paper, eq. 3) needs ``alpha(0) = 0``, ``alpha`` strictly
    increasing, and ``alpha(l) <= l`` for ``l >= 0``.
    """


class RelativeDegreeError(DelayShieldError, ValueError):
    """``h`` has no finite relative degree, or the alphas do not match it."""


class TracingError(DelayShieldError, TypeError):
    """A user function could not be traced symbolically with CasADi."""


class UnsafeInitialStateError(DelayShieldError, ValueError):
    """The initial state is outside the set ``C_hat`` (eq. 5) the guarantee starts from."""


class ShieldInfeasible(DelayShieldError, RuntimeError):
    """No permissive input exists (``K_psi_r(x)`` of eq. 7 is empty) where the shield looked.

    Attributes
    ----------
    state : (n_x,) ndarray
        The state at which the shield was evaluated (the predicted state under delay).
    best_input : (n_u,) ndarray or None
        The input with the largest ``psi_r`` the solver found.
    psi : float or None
        ``min_i psi_r^i(state, best_input)`` (negative).
    psi_values : (m,) ndarray or None
        ``psi_r^i(state, best_input)`` for each barrier of the shield.
    """

    def __init__(
        self,
        message: str,
        *,
        state: Any = None,
        best_input: Any = None,
        psi: float | None = None,
        psi_values: Any = None,
    ) -> None:
        super().__init__(message)
        self.state = None if state is None else np.array(state, dtype=float)
        self.best_input = None if best_input is None else np.array(best_input, dtype=float)
        self.psi = psi
        if psi_values is None and psi is not None:
            psi_values = [psi]
        self.psi_values = None if psi_values is None else np.array(psi_values, dtype=float)


class NominalStageError(DelayShieldError, RuntimeError):
    """The runtime's slow (nominal) stage cannot go on.

    Its worker processes did not start or warm up within their timeouts
    (``warmup_timeout`` of :class:`~delayshield.runtime.core.RuntimeConfig`), or died more
    often than its ``max_worker_restarts`` allows. Raised by
    :meth:`~delayshield.runtime.core.Runtime.run` with the record so far attached as
    ``.telemetry`` (``stop_reason="worker_error"``) when it happens during the run.
    """


class NominalTimeoutError(DelayShieldError, RuntimeError):
    """An inline nominal call (simulated executor, paper mode, Step 2) exceeded its time limit.

    ``nominal_time_limit`` of :class:`~delayshield.runtime.core.RuntimeConfig` bounds the
    wall time of a call that runs inside the loop; the call is abandoned (its thread keeps
    running until the nominal returns, and its result is dropped).
    """


class DegradedRunWarning(RuntimeWarning):
    """A run was safe but degraded: mostly on the fallback, the nominal never delivered,
    the state diverged, or the shield never found the margin (see
    :meth:`delayshield.runtime.telemetry.Telemetry.verdict`)."""


class UnattainableMarginWarning(RuntimeWarning):
    """A shield margin exceeds the largest ``psi_r`` attainable on sampled states of ``C_hat``:
    the permissive set is empty everywhere sampled, so nothing can be certified."""


class ClassKWarning(UserWarning):
    """An alpha of a barrier satisfies ``alpha(l) <= l`` only on samples, not by proof over
    the values its level can take (``HighOrderCBF.class_k_proofs``): Prop. 2's invariance
    is then checked, not proven."""


class OutsideRegionWarning(RuntimeWarning):
    """A state (measured or predicted) or an input left the region a
    :class:`~delayshield.robust.RobustMargin` is proven for: from there on the run carries
    no robust guarantee (once per run; ``Shield(on_outside_region=...)``)."""


class OutsideRegionError(DelayShieldError, RuntimeError):
    """A state or input left the region of the shield's
    :class:`~delayshield.robust.RobustMargin` (``Shield(on_outside_region="raise")``).

    Attributes
    ----------
    state : ndarray or None
        The measured state of the step that left the region.
    """

    def __init__(self, message: str, *, state: Any = None) -> None:
        super().__init__(message)
        self.state = state


class CompilerNotFoundError(DelayShieldError, RuntimeError):
    """No C compiler was found (set ``CC`` or install ``gcc``/``clang``)."""


class NativeLibraryError(DelayShieldError, RuntimeError):
    """The native (compiled) backend cannot be built, verified or loaded.

    Raised with ``backend="compiled"`` when the build cache is unusable (not private, not
    writable), a build fails or a library fails its integrity or signature check; with
    ``backend="auto"`` the same conditions warn and fall back to the Python backend.
    """


class SweepConfigError(InvalidInputError):
    """A sweep configuration is malformed; the message names the offending key."""


class SweepLockedError(DelayShieldError, RuntimeError):
    """Another sweep holds the lock on the output directory (the message names its pid)."""


class MissingExtraError(DelayShieldError, ImportError):
    """An optional integration's packages are not installed; the message names the extra
    to install (``pip install "delayshield[ros2]"``)."""


class DemoProcessError(DelayShieldError, RuntimeError):
    """A process of a multi-process demo (``delayshield ros2``) failed or did not finish;
    the message names its log."""
