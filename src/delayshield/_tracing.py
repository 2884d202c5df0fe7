"""Tracing user functions into CasADi expressions, and argument validation helpers.

Users write models ``f(x, u)`` and barriers ``h(x)`` as ordinary Python functions with
arithmetic and either ``numpy`` or ``casadi`` math (``np.cos`` or ``ca.cos``). We call
them once on CasADi ``SX`` symbols.

CasADi 3.8 routes ``numpy`` functions applied to its symbols according to a *global*
switch, ``casadi.GlobalOptions.setNumpyMode`` (issue casadi#2959): mode 1 is the
casadi-aware numpy support (``np.cos(sym)`` returns a numpy-semantics wrapper,
``np.stack``/``@``/``np.concatenate`` work), mode 0 is the legacy behaviour with a
``FutureWarning``, mode -1 the legacy behaviour silently. Since that switch is global
process state, we never change it at import time: :func:`numpy_mode` sets it only for the
duration of one trace and restores the caller's value afterwards.

A trace is first attempted in mode 1 with the arguments wrapped as 1-D numpy-semantics
arrays (``x[0]``, ``x @ A``, ``np.stack([...])`` all behave as with NumPy). Code that
builds ``np.array([...])`` out of symbols cannot work in mode 1 (NumPy cannot hold
symbols in a float array); for such code we retry in the silent legacy mode, where
``np.array`` of symbols makes an object array that we concatenate.
"""

from __future__ import annotations

import inspect
import math
import numbers
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, NoReturn

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ._casadi_lock import casadi_guarded
from .errors import InvalidInputError, NonFiniteError, TracingError
from .limits import LIMITS, check_size, large_allowed
from .validation import as_int

__all__ = [
    "FloatArray",
    "as_nominal_output",
    "as_nonnegative_int",
    "as_vector",
    "check_limit",
    "format_bytes",
    "numpy_mode",
    "takes_positional",
    "to_sx",
    "trace",
]

FloatArray = NDArray[np.float64]


@contextmanager
def numpy_mode(mode: int) -> Iterator[None]:
    """Temporarily set CasADi's numpy interoperability mode, restoring it afterwards."""
    options = ca.GlobalOptions
    if not hasattr(options, "setNumpyMode"):  # CasADi older than 3.8: nothing to switch
        yield
        return
    previous = options.getNumpyMode()
    options.setNumpyMode(mode)
    try:
        yield
    finally:
        options.setNumpyMode(previous)


def to_sx(value: Any) -> ca.SX:
    """Convert whatever a traced user function returned into a column ``SX``."""
    array_interface = getattr(ca, "ArrayInterface", None)
    if array_interface is not None and isinstance(value, array_interface):
        value = value.to_casadi()
    if isinstance(value, ca.SX):
        return ca.vec(value)
    if isinstance(value, ca.DM):
        return ca.SX(ca.vec(value))
    if isinstance(value, ca.MX):
        if ca.symvar(value):
            raise _ReturnedMX(value)
        raise TracingError("user functions must not return CasADi MX expressions; use SX or numpy")
    if isinstance(value, numbers.Real):
        return ca.SX(float(value))
    if isinstance(value, np.ndarray):
        if value.dtype != object:
            return ca.SX(ca.DM(np.asarray(value, dtype=float).reshape(-1, 1)))
        return to_sx(list(value.ravel()))
    if isinstance(value, (list, tuple)):
        if not value:
            return ca.SX(0, 1)
        return ca.vertcat(*[to_sx(v) for v in value])
    raise TracingError(
        f"cannot convert a value of type {type(value).__name__} to a CasADi expression"
    )


def _wrap_argument(sym: ca.SX) -> Any:
    """A 1-D numpy-semantics view of a column symbol (CasADi numpy mode 1)."""
    array_interface = getattr(ca, "ArrayInterface", None)
    if array_interface is None:
        return sym
    return array_interface.SX(sym, shape=(sym.numel(),))


@casadi_guarded
def trace(
    fn: Callable[..., Any],
    symbols: Sequence[ca.SX],
    n_out: int,
    what: str,
) -> ca.SX:
    """Call ``fn`` on CasADi symbols and return its output as a column ``SX`` of length ``n_out``.

    Parameters
    ----------
    fn : callable
        The user's function.
    symbols : sequence of SX
        Column symbols passed positionally.
    n_out : int
        Expected number of output elements.
    what : str
        Name used in error messages, e.g. ``"f(x, u)"``.

    Raises
    ------
    TracingError
        If ``fn`` cannot be evaluated on symbols, or returns something of the wrong size.
    """
    if not callable(fn):
        raise TracingError(f"{what} must be callable, got {type(fn).__name__}")
    errors: list[str] = []
    out: ca.SX | None = None
    for mode, wrap in ((1, True), (-1, False)):
        args = [_wrap_argument(s) if wrap else s for s in symbols]
        try:
            with numpy_mode(mode):
                out = to_sx(fn(*args))
            break
        except _ReturnedMX as exc:
            raise _free_symbol_error(what, _mx_names(exc.value)) from None
        except TracingError:
            raise
        except Exception as exc:  # user code: any failure means "retry, then report"
            errors.append(f"{type(exc).__name__}: {exc}")
    if out is None:
        if any("MX" in e for e in errors):
            names = _free_mx_symbols(fn, symbols)
            if names:
                raise _free_symbol_error(what, names) from None
        raise TracingError(
            f"could not trace {what} with CasADi symbols ({'; '.join(errors)}). Write it with "
            "arithmetic and numpy or casadi functions (np.cos or ca.cos, not math.cos), "
            "without Python 'if' on the state, and return a list or array."
        )
    if out.numel() != n_out:
        raise TracingError(f"{what} must return {n_out} value(s), got {out.numel()}")
    # before anything builds a ca.Function, which raises CasADi's RuntimeError on free symbols
    known = {s.element_hash() for sym in symbols for s in ca.symvar(sym)}
    free = [s.name() for s in ca.symvar(out) if s.element_hash() not in known]
    if free:
        raise _free_symbol_error(what, free)
    _reject_nan_constants(out, symbols, what)
    return out


def takes_positional(fn: Any, count: int) -> bool:
    """``fn`` has (at least) ``count`` positional parameters without defaults.

    How :meth:`~delayshield.system.DiscreteSystem.with_signal` and
    :class:`~delayshield.barrier.HighOrderCBF` tell ``f(x, u, p)`` from ``f(x, u)`` and
    ``h(x, p)`` from ``h(z)``: a parameter with a default (``h(s, radius=1.0)``) is
    not a signal argument.
    """
    if isinstance(fn, ca.Function):
        return bool(fn.n_in() >= count)
    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):  # builtins without a signature
        return False
    if any(q.kind is q.VAR_POSITIONAL for q in params):
        return False
    required = [q for q in params if q.default is q.empty
                and q.kind in (q.POSITIONAL_ONLY, q.POSITIONAL_OR_KEYWORD)]
    return len(required) >= count


class _ReturnedMX(TracingError):
    """A traced function returned an MX expression (carried to name its free symbols)."""

    def __init__(self, value: ca.MX) -> None:
        super().__init__("user functions must not return CasADi MX expressions")
        self.value = value


def _mx_names(value: ca.MX) -> list[str]:
    return [s.name() for s in ca.symvar(value)]


def _free_mx_symbols(fn: Callable[..., Any], symbols: Sequence[ca.SX]) -> list[str]:
    """Names of the MX symbols ``fn`` brings in, found by calling it on MX arguments.

    Only used to explain a failed trace: ``MX * SX`` raises a bare ``TypeError`` that does not
    say which symbol was foreign.
    """
    args = [ca.MX.sym(f"_ds_arg{k}", s.numel()) for k, s in enumerate(symbols)]
    try:
        with numpy_mode(-1):
            value = fn(*args)
        if isinstance(value, (list, tuple)):
            value = ca.vertcat(*[ca.MX(float(v)) if isinstance(v, numbers.Real) else v
                                 for v in value])
        if not isinstance(value, ca.MX):
            return []
    except Exception:  # user code: the diagnosis is best effort
        return []
    own = {f"_ds_arg{k}" for k in range(len(symbols))}
    return [name for name in _mx_names(value) if name not in own]


def _free_symbol_error(what: str, names: Sequence[str]) -> TracingError:
    listed = ", ".join(repr(n) for n in names) if names else "(unnamed)"
    plural = "s" if len(names) != 1 else ""
    return TracingError(
        f"{what} uses free CasADi symbol{plural} {listed} besides its arguments: every "
        "quantity other than the arguments must be a number when it is traced. Pass "
        "parameters as constants or closure variables (p = 0.3; lambda x, u: x + p * u), "
        "not as ca.SX.sym/ca.MX.sym"
    )


def _reject_nan_constants(expr: ca.SX, symbols: Sequence[ca.SX], what: str) -> None:
    """Refuse expressions holding NaN constants.

    ``math.cos(symbol)`` and similar calls that convert a symbol to ``float`` do not fail:
    CasADi returns NaN for them, which would silently poison the model.
    """
    fn = ca.Function("check", list(symbols), [expr])
    for k in range(fn.n_instructions()):
        if fn.instruction_id(k) == ca.OP_CONST and math.isnan(fn.instruction_constant(k)):
            raise TracingError(
                f"{what} produced a NaN constant while tracing: a symbol was converted to a "
                "Python float, typically by math.cos/math.sqrt/float(...) or numpy code that "
                "leaves CasADi. Use np.cos or ca.cos (and np.where/ca.if_else instead of 'if')."
            )


def as_vector(value: Any, n: int, name: str) -> FloatArray:
    """Validate ``value`` as a finite real vector of length ``n`` and return it as a float array.

    Scalars are accepted for ``n == 1``. Raises :class:`InvalidInputError` naming ``name``.
    Always returns a new array (never a view of the caller's data).
    """
    if type(value) is np.ndarray and value.dtype == np.float64 and value.shape == (n,):
        if np.isfinite(value).all():  # the hot path: already a finite float vector
            return value.copy()
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be a real vector of length {n}: {exc}") from None
    if arr.ndim == 0:
        arr = arr.reshape(1)
    elif arr.ndim == 2 and 1 in arr.shape:
        arr = arr.reshape(-1)
    if arr.shape != (n,):
        raise InvalidInputError(f"{name} must have shape ({n},), got shape {np.shape(value)}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def as_nominal_output(raw: Any, n_u: int, name: str = "nominal(x)", *,
                      state: FloatArray | None = None) -> FloatArray:
    """Validate what a nominal controller (or policy) returned as a finite ``(n_u,)`` input.

    This is on the per-step path: a finite ``float64`` array of shape ``(n_u,)``, a list or
    tuple of ``n_u`` Python floats or, for ``n_u == 1``, a float take a fast path of one or
    two microseconds.

    Parameters
    ----------
    raw : object
        The returned value. Accepted: a real number (for ``n_u == 1``), or an array-like of
        real numbers (NumPy integer or float arrays, lists, tuples, ``casadi.DM``, any object
        with ``__array__``) of shape ``(n_u,)``, ``(n_u, 1)`` or ``(1, n_u)``.
    n_u : int
        The input dimension.
    name : str
        How the messages call the function, e.g. ``"nominal(x)"``.
    state : (n_x,) ndarray, optional
        The state the function was called at, added to the messages.

    Returns
    -------
    (n_u,) ndarray of float64
        A new array (never a view of ``raw``).

    Raises
    ------
    InvalidInputError
        ``raw`` is ``None``, a string or bytes, a boolean, a complex number, an object that
        is not an array of real numbers, or has the wrong shape.
    NonFiniteError
        ``raw`` holds NaN or an infinity (a subclass of :class:`InvalidInputError`).

    Examples
    --------
    >>> from delayshield._tracing import as_nominal_output
    >>> as_nominal_output(0.5, 1).tolist()
    [0.5]
    >>> as_nominal_output(None, 2)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    delayshield.errors.InvalidInputError: nominal(x) returned None; it must return a (2,) ...
    """
    # the hot paths: a finite float vector, or a finite float for a single input
    if type(raw) is np.ndarray and raw.dtype == np.float64 and raw.shape == (n_u,):
        # a NaN or an infinity makes the sum non-finite; a finite sum that overflowed is
        # sorted out by the full check below
        if math.isfinite(sum(raw.tolist())):
            return raw.copy()
    elif isinstance(raw, float):
        if n_u == 1 and math.isfinite(raw):
            return np.array([raw], dtype=np.float64)
    elif type(raw) is list or type(raw) is tuple:
        if len(raw) == n_u and all(type(v) is float for v in raw) and math.isfinite(sum(raw)):
            return np.array(raw, dtype=np.float64)
    return _nominal_slow(raw, n_u, name, state)



def _nominal_slow(raw: Any, n_u: int, name: str, state: FloatArray | None) -> FloatArray:
    """:func:`as_nominal_output` for everything but the hot paths."""

    def refuse(what: str, error: type[InvalidInputError] = InvalidInputError) -> NoReturn:
        at = "" if state is None else f" at {np.asarray(state).tolist()}"
        raise error(f"{name} {what}{at}; it must return a ({n_u},) array of numbers")

    if raw is None:
        refuse("returned None")
    if isinstance(raw, (str, bytes, bytearray, bool, np.bool_)):
        refuse(f"returned {raw!r} ({type(raw).__name__})")
    try:
        arr = np.asarray(raw)
    except Exception as exc:  # any __array__ or sequence protocol failure
        refuse(f"returned a {type(raw).__name__} that is not an array of numbers ({exc})")
    if arr.dtype == object and arr.size and all(
            isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))
            for v in arr.flat):
        try:
            arr = arr.astype(float)  # e.g. [np.float32(1.0), 2] or Fraction entries
        except OverflowError:
            refuse(f"returned a number too large for a float ({raw!r})", NonFiniteError)
    if arr.dtype.kind not in "fiu":
        kind = {"b": "booleans", "c": "complex numbers", "U": "strings", "S": "bytes",
                "O": "objects"}.get(arr.dtype.kind, f"dtype {arr.dtype}")
        refuse(f"returned {kind} ({raw!r}, {type(raw).__name__})")
    shape = arr.shape
    if arr.ndim == 0 and n_u == 1:
        arr = arr.reshape(1)
    elif arr.ndim == 2 and 1 in shape:
        arr = arr.reshape(-1)
    if arr.shape != (n_u,):
        refuse(f"must return shape ({n_u},), got shape {shape}")
    values = np.array(arr, dtype=np.float64)  # a copy, never a view of raw
    if not np.isfinite(values).all():
        refuse(f"must be finite, got {values.tolist()}", NonFiniteError)
    return values


def as_nonnegative_int(value: Any, name: str, *, allow_zero: bool = True,
                       limit: str | None = None,
                       estimate: Callable[[int], str] | None = None) -> int:
    """:func:`delayshield.validation.as_int` with ``minimum`` 0 (or 1 without ``allow_zero``).

    Kept for the modules that call it by this name; the check itself lives in
    :func:`~delayshield.validation.as_int` (one integer check for the whole package).

    Examples
    --------
    >>> from delayshield._tracing import as_nonnegative_int
    >>> as_nonnegative_int(3, "tau", limit="delay")
    3
    >>> as_nonnegative_int(10**6, "tau", limit="delay")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    delayshield.errors.SizeLimitError: tau = 1000000 exceeds the limit of 1000 (delay); ...
    """
    return as_int(value, name, minimum=0 if allow_zero else 1, limit=limit, estimate=estimate)


def check_limit(limit: str, value: int, what: str,
                estimate: Callable[[int], str] | None = None) -> None:
    """:func:`delayshield.limits.check_size` with the estimate computed only when needed."""
    if value <= LIMITS[limit] or large_allowed():
        return
    check_size(limit, value, what=what, estimate=None if estimate is None else estimate(value))


def format_bytes(n_bytes: float) -> str:
    """``n_bytes`` in the largest binary-free unit that keeps it readable (``"8.0 GB"``).

    Examples
    --------
    >>> from delayshield._tracing import format_bytes
    >>> format_bytes(8e12), format_bytes(512)
    ('8.0 TB', '512 bytes')
    """
    for unit, size in (("PB", 1e15), ("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n_bytes >= size:
            return f"{n_bytes / size:.1f} {unit}"
    return f"{int(n_bytes)} bytes"
