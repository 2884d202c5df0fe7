"""Thin callers of a loaded library: a capsule each, preallocated buffers, named views.

:class:`FilterCall` runs ``ds_filter`` (the shield at one state) and its batched form;
:class:`StepCall` runs ``ds_step`` (one controller step), ``ds_reset`` (Step 2) and their
batched forms; :class:`NativeFunction` calls any other function compiled into the library
(a solver's ``nlpsol``). Each caller owns a capsule (``ds_create``/``ds_free``: all work
memory of the C code), so callers need no lock and never share memory (the batched calls
even release the interpreter lock while they run). Inputs are copied
into preallocated buffers (batched arrays are checked: C-contiguous, dtype, shape) and
results are read through named views of the output buffer (``u``, ``psi``, ...), never
through offsets. Nothing here opens a library by its path: every call goes through the
verified handle of :func:`~delayshield.native.cache.load_library`.
"""

from __future__ import annotations

import ctypes
import gc
import threading
import warnings
import weakref
from collections.abc import Callable
from typing import Any, TypeVar

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from .._casadi_lock import CASADI_LOCK
from .._fast import copy_inputs
from ..errors import CompilerNotFoundError, InvalidInputError, NativeLibraryError
from ..limits import warn_long_build
from .cache import NativeLibrary, load_library
from .sources import keyed_sources, signature_text
from .spec import FilterSpec, StepSpec
from .status import Status, describe

__all__ = [
    "STATUS_BAD_NOMINAL",
    "STATUS_BAD_STATE",
    "STATUS_FALLBACK",
    "STATUS_INFEASIBLE",
    "STATUS_MODIFIED",
    "STATUS_NOT_IN_SAFE_SET",
    "STATUS_PASS",
    "FilterCall",
    "NativeFunction",
    "StepCall",
    "build_or_fall_back",
]

T = TypeVar("T")


def build_or_fall_back(build: Callable[[], T], required: bool, *, stacklevel: int = 3) -> T | None:
    """The one policy of ``backend="auto"`` / ``"compiled"`` for building native code.

    ``build()`` is tried; without a compiler it returns None (with a warning when
    ``required``, i.e. ``backend="compiled"``); an unusable cache or failed build
    (:class:`~delayshield.errors.NativeLibraryError`) raises when ``required`` and otherwise
    warns and returns None, so that the caller runs in Python.
    """
    try:
        return build()
    except CompilerNotFoundError as exc:
        if required:
            warnings.warn(f"{exc}; falling back to the Python backend", RuntimeWarning,
                          stacklevel=stacklevel)
        return None
    except NativeLibraryError as exc:
        if required:
            raise
        warnings.warn(f"{exc}; falling back to the Python backend", RuntimeWarning,
                      stacklevel=stacklevel)
        return None


STATUS_PASS = int(Status.PASS)
STATUS_MODIFIED = int(Status.MODIFIED)
STATUS_FALLBACK = int(Status.FALLBACK)
STATUS_INFEASIBLE = int(Status.INFEASIBLE)
STATUS_BAD_NOMINAL = int(Status.BAD_NOMINAL)
STATUS_BAD_STATE = int(Status.BAD_STATE)
STATUS_NOT_IN_SAFE_SET = int(Status.NOT_IN_SAFE_SET)
"""The answers of the native runtime as plain ints (fast to compare; :class:`Status` names
them and holds the whole table)."""

FloatArray = NDArray[np.float64]
_VP = ctypes.c_void_p
_INT = ctypes.c_int

# ds_create/ds_free check memory slots of the generated functions out and in again; the
# generated checkout is not thread-safe, so creation and release are serialised (calls are
# not: each capsule is used by its own caller). Re-entrant: a capsule's finalizer (ds_free,
# run by the garbage collector) may fire on a thread that holds the guard.
_CAPSULE_GUARD = threading.RLock()


def _slices(sizes: list[tuple[str, int]]) -> dict[str, slice]:
    out, start = {}, 0
    for name, size in sizes:
        out[name] = slice(start, start + size)
        start += size
    return out


def _load(spec: FilterSpec | StepSpec,
          compiler: str | None) -> tuple[NativeLibrary, dict[str, str] | None]:
    with CASADI_LOCK:  # the key, the code generation and the load build CasADi objects
        key, sources = keyed_sources(spec)
        if callable(sources):
            generate = sources
            barriers = spec.filter.m if isinstance(spec, StepSpec) else spec.m

            def sources() -> dict[str, str]:
                # called on a cache miss only: a long first build is announced, a warm load
                # is silent
                warn_long_build(barriers, "delayshield native build", stacklevel=6)
                return generate()

        lib = load_library(key, sources, signature_text(spec, "{key}"), compiler=compiler)
        return lib, lib.sources


def _releasing_gil(library: NativeLibrary, name: str, argtypes: list[Any], restype: Any) -> Any:
    """The C function ``name`` of the verified handle, called *without* the interpreter
    lock: for the batched calls, which may run for milliseconds. Safe because the memory
    they touch is the caller's capsule and arrays, never shared state of the library."""
    return ctypes.CFUNCTYPE(restype, *argtypes)((name, library.cdll))


def _free_capsule(free: Any, capsule: int) -> None:
    with _CAPSULE_GUARD:
        free(capsule)


def _c_array(a: np.ndarray, dtype: Any, shape: tuple[int, ...], name: str) -> int:
    """The address of ``a`` after checking that C may read (and, unless ``name`` starts
    with ``in:``, write) ``shape`` of ``dtype`` there, row-major."""
    ok = isinstance(a, np.ndarray) and a.dtype == dtype and a.shape == shape and (
        a.flags.c_contiguous and (a.flags.writeable or name.startswith("in:")))
    if not ok:
        got = f"{type(a).__name__} {getattr(a, 'dtype', '')} {getattr(a, 'shape', '')}"
        if isinstance(a, np.ndarray) and not a.flags.c_contiguous:
            got += " (not C-contiguous)"
        raise InvalidInputError(f"{name.removeprefix('in:')} must be a C-contiguous "
                                f"{np.dtype(dtype).name} array of shape {shape}, got {got}")
    return int(a.ctypes.data)


class FilterCall:
    """``ds_filter`` of a library built from a :class:`FilterSpec`, on a capsule of its own.

    The capsule (``ds_create``) owns all work memory of this caller; it is released
    (``ds_free``) when the caller is garbage-collected. Callers do not share memory, so
    calls need no lock; one caller is used by one thread at a time (its buffers are its
    own).

    Attributes
    ----------
    library : NativeLibrary
    sources : dict or None
        The C sources, when this process generated them (without the signature file);
        None when the verified cache had the build (a warm cache generates nothing).
    capsule : int
        Address of this caller's capsule (pass it as the first argument of every C call).
    out : (n_u + m + 1,) ndarray
        Output buffer of the last call.
    layout : dict of slice
        ``{"u", "psi", "psi_min"}`` positions in ``out``.

    Raises
    ------
    NativeLibraryError
        If the capsule cannot be created (no memory, or a generated function has no free
        memory slot: more than :data:`~delayshield.native.build.MAX_CAPSULES` callers of one
        library alive).
    """

    def __init__(self, spec: FilterSpec, compiler: str | None = None,
                 library: tuple[NativeLibrary, dict[str, str] | None] | None = None) -> None:
        self.library, self.sources = library or _load(spec, compiler)
        self.n_s, self.n_u, self.m = spec.n_s, spec.n_u, spec.m
        self.layout = _slices([("u", spec.n_u), ("psi", spec.m), ("psi_min", 1)])
        self.out_filter_size = spec.n_u + spec.m + 1
        self.s = np.zeros(spec.n_s)
        self.uh = np.zeros(spec.n_u)
        self.out = np.zeros(self.out_filter_size)
        self.ptr_s, self.ptr_uh, self.ptr_out = (
            self.s.ctypes.data, self.uh.ctypes.data, self.out.ctypes.data)
        lib = self.library
        self.cfunc = lib.function("ds_filter", [_VP, _VP, _VP, _VP], _INT)
        self._filter_batch = _releasing_gil(lib, "ds_filter_batch",
                                            [_VP, _INT, _VP, _VP, _VP, _VP], _INT)
        self._call_fn = lib.function("ds_call", [_VP, _INT, _VP, _VP], _INT)
        self._index = lib.function("ds_function_index", [ctypes.c_char_p], _INT)
        self._arity = lib.function("ds_function_arity", [_INT, _VP, _VP], _INT)
        self.capsule = self._create_capsule()

    def _create_capsule(self) -> int:
        create = self.library.function("ds_create", [_VP], _INT)
        free = self.library.function("ds_free", [_VP], None)
        ptr = _VP()
        ref = ctypes.byref(ptr)
        for attempt in range(2):
            with _CAPSULE_GUARD:
                status = int(create(ref))
            if status != Status.NO_SLOT or attempt:
                break
            gc.collect()  # callers that are unreachable but not yet collected hold slots
        if status != Status.PASS or not ptr.value:
            raise NativeLibraryError(
                f"cannot create a capsule of {self.library.path.name}: {describe(status)}")
        weakref.finalize(self, _free_capsule, free, ptr.value)
        return int(ptr.value)

    def __reduce__(self) -> Any:
        """Refused: a copy would share (and outlive) this caller's capsule."""
        raise TypeError(f"{type(self).__name__} owns native memory and cannot be copied or "
                        "pickled; pickle the shield or controller, which compiles again")

    def __call__(self, s: FloatArray, uh: FloatArray) -> int:
        """Run ``ds_filter(s, uh)``; the answer is in ``out``. Returns the status."""
        self.s[:] = s
        self.uh[:] = uh
        return int(self.cfunc(self.capsule, self.ptr_s, self.ptr_uh, self.ptr_out))

    def view(self, name: str) -> FloatArray:
        """The named part of ``out`` (a view)."""
        return self.out[self.layout[name]]

    def filter_batch(self, S: FloatArray, UH: FloatArray, OUT: FloatArray,
                     status: NDArray[np.int32]) -> None:
        """``ds_filter_batch``: ``S (n, n_s)``, ``UH (n, n_u)`` -> ``OUT (n, n_u + m + 1)``
        (rows laid out as ``out``, named by ``layout``), ``status (n,)`` int32; one call.

        Raises
        ------
        InvalidInputError
            If an array is not C-contiguous or has the wrong dtype or shape.
        """
        n = S.shape[0] if isinstance(S, np.ndarray) and S.ndim == 2 else -1
        ptrs = (_c_array(S, np.float64, (n, self.n_s), "in:states"),
                _c_array(UH, np.float64, (n, self.n_u), "in:inputs"),
                _c_array(OUT, np.float64, (n, self.out_filter_size), "out"),
                _c_array(status, np.int32, (n,), "status"))
        _check(self._filter_batch(self.capsule, n, *ptrs), "ds_filter_batch")

    def filter_batch_unchecked(self, S: FloatArray, UH: FloatArray, OUT: FloatArray,
                               status: NDArray[np.int32]) -> None:
        """:meth:`filter_batch` for arrays the caller made itself: C-contiguous, of the
        right dtype and shapes (not checked here)."""
        _check(self._filter_batch(self.capsule, S.shape[0], S.ctypes.data, UH.ctypes.data,
                                  OUT.ctypes.data, status.ctypes.data), "ds_filter_batch")

    def native_function(self, fn: ca.Function) -> NativeFunction:
        """``fn``, compiled into this library (a :class:`FilterSpec` ``extra``), called
        through this caller's capsule.

        Raises
        ------
        NativeLibraryError
            If the library has no function of that name and arity.
        """
        return NativeFunction(self, fn)

    def function_index(self, fn: ca.Function) -> int:
        """Index of ``fn`` (by name) in the library's table, its arity checked."""
        index = int(self._index(fn.name().encode()))
        n_in, n_out = _INT(), _INT()
        if index < 0 or self._arity(index, ctypes.byref(n_in), ctypes.byref(n_out)) != 0 or (
                (n_in.value, n_out.value) != (fn.n_in(), fn.n_out())):
            raise NativeLibraryError(
                f"{self.library.path.name} has no compiled function {fn.name()!r} with "
                f"{fn.n_in()} inputs and {fn.n_out()} outputs")
        return index


def _check(status: int, what: str) -> None:
    if status != Status.PASS:
        raise NativeLibraryError(f"{what} failed: {describe(status)}")


class NativeFunction:
    """A CasADi function compiled into a loaded library, called through a capsule.

    The interface of ``delayshield._fast.FastFunction`` (inputs copied into
    preallocated column-major buffers; outputs returned as *views of internal buffers*;
    ``None`` keeps the previous value of an input), but the call goes through the verified
    library handle (``ds_call``) on the caller's capsule, which holds this function's
    memory: nothing opens the library by its path (``casadi.external`` would), and no
    memory slot is shared with another caller.

    Attributes
    ----------
    status : int
        :class:`Status` of the last call: ``PASS``, or ``EVAL_FAILED`` (the outputs are
        then NaN).
    """

    def __init__(self, call: FilterCall, fn: ca.Function) -> None:
        for kind, n, nnz, numel in (("input", fn.n_in(), fn.nnz_in, fn.numel_in),
                                    ("output", fn.n_out(), fn.nnz_out, fn.numel_out)):
            for i in range(n):
                if nnz(i) != numel(i):
                    raise InvalidInputError(
                        f"{kind} {i} of {fn.name()} is sparse; NativeFunction needs dense")
        self.function = fn
        self._call = call  # keeps the capsule (and so the library) alive
        self._index = call.function_index(fn)
        self._inputs = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self._outputs = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        self._arg = (_VP * max(1, fn.n_in()))(*(a.ctypes.data for a in self._inputs))
        self._res = (_VP * max(1, fn.n_out()))(*(a.ctypes.data for a in self._outputs))
        self._cfn = call._call_fn
        self.status = int(Status.PASS)

    def __reduce__(self) -> Any:
        """Refused: it runs on a caller's capsule (see :meth:`FilterCall.__reduce__`)."""
        raise TypeError("NativeFunction runs on native memory and cannot be copied or pickled")

    def __call__(self, *args: Any) -> list[FloatArray]:
        """Evaluate; an argument given as ``None`` keeps the value of the previous call.

        Raises
        ------
        NativeLibraryError
            If the call is refused (a bad capsule or index: a bug, never an answer).
        """
        copy_inputs(self._inputs, args)
        status = int(self._cfn(self._call.capsule, self._index, self._arg, self._res))
        self.status = status
        if status == Status.EVAL_FAILED:
            for out in self._outputs:
                out.fill(np.nan)
        elif status != Status.PASS:
            _check(status, f"ds_call({self.function.name()!r})")
        return self._outputs

class StepCall(FilterCall):
    """``ds_step`` / ``ds_reset`` of a library built from a :class:`StepSpec`.

    Attributes
    ----------
    out_step : (2 n_u + n_x + m + 1,) ndarray
        Output buffer of :meth:`step`; ``step_layout`` names its parts
        ``{"u", "u_nominal", "x_predicted", "psi", "psi_min"}``.
    buffer_size : int
        Doubles in one input buffer (``n_u * max(horizon, 1)``).
    has_nominal : bool
        The library contains the nominal controller (``ds_step`` exists).
    native_reset : bool
        ``ds_reset`` exists (not for the augmented shield state).
    """

    def __init__(self, spec: StepSpec, compiler: str | None = None) -> None:
        super().__init__(spec.filter, compiler, _load(spec, compiler))
        self.spec = spec
        n_x, n_u, m = spec.n_x, spec.filter.n_u, spec.filter.m
        self.n_x = n_x
        self.horizon, self.chain = spec.horizon, spec.chain
        self.buffer_size = n_u * max(spec.horizon, 1)
        self.step_layout = _slices([("u", n_u), ("u_nominal", n_u), ("x_predicted", n_x),
                                    ("psi", m), ("psi_min", 1)])
        self.out_size = 2 * n_u + n_x + m + 1
        self.x = np.zeros(n_x)
        self.out_step = np.zeros(self.out_size)
        self.inputs = np.zeros((max(spec.chain, 1), n_u))
        self.ptr_x, self.ptr_out_step = self.x.ctypes.data, self.out_step.ctypes.data
        self.ptr_inputs = self.inputs.ctypes.data
        lib = self.library
        self.has_nominal = spec.nominal is not None
        self.native_reset = self.has_nominal and spec.shield_state == "predicted"
        self._predict = lib.function("ds_predict_state", [_VP, _VP, _VP, _VP], _INT)
        self.cbegin = lib.function("ds_begin", [_VP, _VP, _VP, _VP], _INT)
        self.cfinish = lib.function("ds_finish", [_VP, _VP, _VP, _VP], _INT)
        self._f_batch = _releasing_gil(lib, "ds_f_batch", [_VP, _INT, _VP, _VP, _VP], _INT)
        self._h_batch = _releasing_gil(lib, "ds_h_batch", [_VP, _INT, _VP, _VP], _INT)
        self._predict_batch = _releasing_gil(lib, "ds_predict_batch",
                                             [_VP, _INT, _VP, _VP, _VP], _INT
                                             ) if spec.vector else None
        if self.has_nominal:
            self.cstep = lib.function("ds_step", [_VP, _VP, _VP, _VP], _INT)
            self._step_batch = _releasing_gil(lib, "ds_step_batch",
                                              [_VP, _INT, _VP, _VP, _VP, _VP, _VP], _INT)
        if self.native_reset:
            self._reset = lib.function("ds_reset", [_VP, _VP, _VP], _INT)
            self._reset_batch = _releasing_gil(lib, "ds_reset_batch",
                                               [_VP, _INT, _VP, _VP, _VP], _INT)
        self.xhat = np.zeros(n_x)

    def step_view(self, name: str) -> FloatArray:
        """The named part of ``out_step`` (a view)."""
        return self.out_step[self.step_layout[name]]

    def buffer_address(self, buf: FloatArray) -> int:
        """The address of one input buffer, checked: ``buffer_size`` writable float64,
        column-major ``(n_u, horizon)`` (or 1-D).

        Raises
        ------
        InvalidInputError
            If C could not read and write the buffer there as it expects.
        """
        if not (isinstance(buf, np.ndarray) and buf.dtype == np.float64
                and buf.size == self.buffer_size and buf.flags.writeable
                and (buf.flags.f_contiguous if buf.ndim == 2 else buf.flags.c_contiguous)):
            raise InvalidInputError(
                f"the input buffer must be a writable contiguous float64 array of "
                f"{self.buffer_size} entries (n_u x horizon, column-major)")
        return int(buf.ctypes.data)

    def step(self, x: FloatArray, buf: FloatArray) -> int:
        """``ds_step``: one whole controller step; the result in ``out_step``.

        ``buf`` (``buffer_size`` doubles, column-major ``(n_u, horizon)``) is updated in
        place on status 0 or 1.
        """
        self.x[:] = x
        pbuf = self.buffer_address(buf)
        return int(self.cstep(self.capsule, self.ptr_x, pbuf, self.ptr_out_step))

    def reset(self, x0: FloatArray) -> int:
        """``ds_reset``: Step 2 from ``x0``; the chain in ``inputs`` (oldest first)."""
        self.x[:] = x0
        return int(self._reset(self.capsule, self.ptr_x, self.ptr_inputs))

    def predict(self, x: FloatArray, buf: FloatArray) -> FloatArray:
        """``ds_predict_state``; returns a view of an internal buffer."""
        self.x[:] = x
        pbuf = self.buffer_address(buf)
        _check(self._predict(self.capsule, self.ptr_x, pbuf, self.xhat.ctypes.data),
               "ds_predict_state")
        return self.xhat

    def step_batch(self, X: FloatArray, BUF: FloatArray, OUT: FloatArray,
                   status: NDArray[np.int32], alive: NDArray[np.int32]) -> None:
        """``ds_step_batch`` for ``n`` rollouts: ``X (n, n_x)``, ``BUF (n, buffer_size)``
        (updated in place), ``OUT (n, out_size)``, ``status``/``alive`` int32; C-contiguous."""
        n = X.shape[0] if isinstance(X, np.ndarray) and X.ndim == 2 else -1
        ptrs = (_c_array(X, np.float64, (n, self.n_x), "in:X"),
                _c_array(BUF, np.float64, (n, self.buffer_size), "BUF"),
                _c_array(OUT, np.float64, (n, self.out_size), "OUT"),
                _c_array(status, np.int32, (n,), "status"),
                _c_array(alive, np.int32, (n,), "in:alive"))
        _check(self._step_batch(self.capsule, n, *ptrs), "ds_step_batch")

    def step_batch_unchecked(self, n: int, X: int, BUF: int, OUT: int, status: int,
                             alive: int) -> None:
        """:meth:`step_batch` on the addresses of arrays the caller made itself (C-contiguous,
        float64/int32, the shapes :meth:`step_batch` checks; not checked here): for a loop
        that steps the same arrays many times."""
        _check(self._step_batch(self.capsule, n, X, BUF, OUT, status, alive), "ds_step_batch")

    def model_step_batch_unchecked(self, n: int, X: int, U: int, out: int) -> None:
        """:meth:`model_step_batch` on addresses (see :meth:`step_batch_unchecked`)."""
        _check(self._f_batch(self.capsule, n, X, U, out), "ds_f_batch")

    def reset_batch(self, X0: FloatArray, INPUTS: FloatArray,
                    status: NDArray[np.int32]) -> None:
        """``ds_reset_batch``: ``X0 (n, n_x)``, ``INPUTS (n, n_u * max(chain, 1))``."""
        n = X0.shape[0] if isinstance(X0, np.ndarray) and X0.ndim == 2 else -1
        ptrs = (_c_array(X0, np.float64, (n, self.n_x), "in:X0"),
                _c_array(INPUTS, np.float64, (n, self.n_u * max(self.chain, 1)), "INPUTS"),
                _c_array(status, np.int32, (n,), "status"))
        _check(self._reset_batch(self.capsule, n, *ptrs), "ds_reset_batch")

    def model_step_batch(self, X: FloatArray, U: FloatArray, out: FloatArray) -> None:
        """``out[k] = f(X[k], U[k])`` for C-contiguous ``(n, n_x)``/``(n, n_u)`` arrays."""
        n = X.shape[0] if isinstance(X, np.ndarray) and X.ndim == 2 else -1
        ptrs = (_c_array(X, np.float64, (n, self.n_x), "in:X"),
                _c_array(U, np.float64, (n, self.n_u), "in:U"),
                _c_array(out, np.float64, (n, self.n_x), "out"))
        _check(self._f_batch(self.capsule, n, *ptrs), "ds_f_batch")

    def predict_batch(self, X: FloatArray, BUF: FloatArray, out: FloatArray) -> None:
        """``ds_predict_batch``: ``out[k] = xhat`` (eq. 18) from ``X[k]`` and the buffer
        ``BUF[k]`` (``buffer_size`` doubles, oldest input first, as :meth:`predict` reads
        one) for C-contiguous ``(n, n_x)``, ``(n, buffer_size)`` and ``(n, n_x)`` arrays, in
        one call (a vector environment's rows; a library built with
        ``StepSpec(vector=True)``).

        Raises
        ------
        InvalidInputError
            If an array is not C-contiguous or has the wrong dtype or shape.
        NativeLibraryError
            If a row's prediction could not be evaluated (its row of ``out`` is then NaN),
            or the library has no ``ds_predict_batch``.
        """
        if self._predict_batch is None:
            raise NativeLibraryError(
                f"{self.library.path.name} has no ds_predict_batch: build the step with "
                "StepSpec(vector=True)")
        n = X.shape[0] if isinstance(X, np.ndarray) and X.ndim == 2 else -1
        ptrs = (_c_array(X, np.float64, (n, self.n_x), "in:X"),
                _c_array(BUF, np.float64, (n, self.buffer_size), "in:BUF"),
                _c_array(out, np.float64, (n, self.n_x), "out"))
        _check(self._predict_batch(self.capsule, n, *ptrs), "ds_predict_batch")

    def h_batch(self, X: FloatArray, out: FloatArray) -> None:
        """``out[k] = min_i h_i(X[k])`` for a C-contiguous ``(n, n_x)`` array."""
        n = X.shape[0] if isinstance(X, np.ndarray) and X.ndim == 2 else -1
        ptrs = (_c_array(X, np.float64, (n, self.n_x), "in:X"),
                _c_array(out, np.float64, (n,), "out"))
        _check(self._h_batch(self.capsule, n, *ptrs), "ds_h_batch")
