"""Thin callers of a loaded library: preallocated buffers, cached pointers, named views.

:class:`FilterCall` runs ``ds_filter`` (the shield at one state); :class:`StepCall` runs
``ds_step`` (one controller step), ``ds_reset`` (Step 2) and their batched forms. Each call
copies its inputs into preallocated buffers and holds the library's lock; results are read
through named views of the output buffer (``u``, ``psi``, ...), never through offsets.
"""

from __future__ import annotations

import ctypes
import warnings
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from ..errors import CompilerNotFoundError, NativeLibraryError
from .cache import NativeLibrary, load_library
from .sources import keyed_sources, signature_text
from .spec import FilterSpec, StepSpec

__all__ = [
    "STATUS_BAD_NOMINAL",
    "STATUS_BAD_STATE",
    "STATUS_FALLBACK",
    "STATUS_INFEASIBLE",
    "STATUS_MODIFIED",
    "STATUS_NOT_IN_SAFE_SET",
    "STATUS_PASS",
    "FilterCall",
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

(STATUS_PASS, STATUS_MODIFIED, STATUS_FALLBACK, STATUS_INFEASIBLE, STATUS_BAD_NOMINAL,
 STATUS_BAD_STATE, STATUS_NOT_IN_SAFE_SET) = range(7)
"""Status codes of the native runtime (see ``runtime.c``)."""

FloatArray = NDArray[np.float64]
_VP = ctypes.c_void_p
_INT = ctypes.c_int


def _slices(sizes: list[tuple[str, int]]) -> dict[str, slice]:
    out, start = {}, 0
    for name, size in sizes:
        out[name] = slice(start, start + size)
        start += size
    return out


def _load(spec: FilterSpec | StepSpec,
          compiler: str | None) -> tuple[NativeLibrary, dict[str, str] | None]:
    lib = load_library(*keyed_sources(spec), signature_text(spec, "{key}"), compiler=compiler)
    return lib, lib.sources


class FilterCall:
    """``ds_filter`` of a library built from a :class:`FilterSpec`.

    Attributes
    ----------
    library : NativeLibrary
    sources : dict or None
        The C sources, when this process generated them (without the signature file);
        None when the verified cache had the build (a warm cache generates nothing).
    out : (n_u + m + 1,) ndarray
        Output buffer of the last call.
    layout : dict of slice
        ``{"u", "psi", "psi_min"}`` positions in ``out``.
    """

    def __init__(self, spec: FilterSpec, compiler: str | None = None,
                 library: tuple[NativeLibrary, dict[str, str] | None] | None = None) -> None:
        self.library, self.sources = library or _load(spec, compiler)
        self.n_s, self.n_u, self.m = spec.n_s, spec.n_u, spec.m
        self.layout = _slices([("u", spec.n_u), ("psi", spec.m), ("psi_min", 1)])
        self.s = np.zeros(spec.n_s)
        self.uh = np.zeros(spec.n_u)
        self.out = np.zeros(spec.n_u + spec.m + 1)
        self.ptr_s, self.ptr_uh, self.ptr_out = (
            self.s.ctypes.data, self.uh.ctypes.data, self.out.ctypes.data)
        self.cfunc = self.library.function("ds_filter", [_VP, _VP, _VP], _INT)
        self.lock = self.library.lock

    def __call__(self, s: FloatArray, uh: FloatArray) -> int:
        """Run ``ds_filter(s, uh)``; the answer is in ``out``. Returns the status."""
        with self.lock:
            self.s[:] = s
            self.uh[:] = uh
            return int(self.cfunc(self.ptr_s, self.ptr_uh, self.ptr_out))

    def view(self, name: str) -> FloatArray:
        """The named part of ``out`` (a view)."""
        return self.out[self.layout[name]]

    def external(self, name: str) -> Any:
        """A CasADi function compiled into this library (``casadi.external``)."""
        import casadi as ca

        return ca.external(name, str(self.library.path))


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
        self._predict = lib.function("ds_predict_state", [_VP, _VP, _VP], None)
        self._push = lib.function("ds_push", [_VP, _VP], None)
        self.cbegin = lib.function("ds_begin", [_VP, _VP, _VP], _INT)
        self.cfinish = lib.function("ds_finish", [_VP, _VP, _VP], _INT)
        self._f_batch = lib.function("ds_f_batch", [_INT, _VP, _VP, _VP], None)
        self._h_batch = lib.function("ds_h_batch", [_INT, _VP, _VP], None)
        if self.has_nominal:
            self.cstep = lib.function("ds_step", [_VP, _VP, _VP], _INT)
            self._step_batch = lib.function("ds_step_batch", [_INT, _VP, _VP, _VP, _VP, _VP],
                                            None)
        if self.native_reset:
            self._reset = lib.function("ds_reset", [_VP, _VP], _INT)
            self._reset_batch = lib.function("ds_reset_batch", [_INT, _VP, _VP, _VP], None)
        self.xhat = np.zeros(n_x)

    def step_view(self, name: str) -> FloatArray:
        """The named part of ``out_step`` (a view)."""
        return self.out_step[self.step_layout[name]]

    def step(self, x: FloatArray, buf: FloatArray) -> int:
        """``ds_step``: one whole controller step; the result in ``out_step``.

        ``buf`` (``buffer_size`` doubles, C- or Fortran-contiguous) is updated in place on
        status 0 or 1.
        """
        with self.lock:
            self.x[:] = x
            return int(self.cstep(self.ptr_x, buf.ctypes.data, self.ptr_out_step))

    def reset(self, x0: FloatArray) -> int:
        """``ds_reset``: Step 2 from ``x0``; the chain in ``inputs`` (oldest first)."""
        with self.lock:
            self.x[:] = x0
            return int(self._reset(self.ptr_x, self.ptr_inputs))

    def predict(self, x: FloatArray, buf: FloatArray) -> FloatArray:
        """``ds_predict_state``; returns a view of an internal buffer."""
        with self.lock:
            self.x[:] = x
            self._predict(self.ptr_x, buf.ctypes.data, self.xhat.ctypes.data)
            return self.xhat

    def step_batch(self, X: FloatArray, BUF: FloatArray, OUT: FloatArray,
                   status: NDArray[np.int32], alive: NDArray[np.int32]) -> None:
        """``ds_step_batch`` for ``n`` rollouts: ``X (n, n_x)``, ``BUF (n, buffer_size)``
        (updated in place), ``OUT (n, out_size)``, ``status``/``alive`` int32; C-contiguous."""
        with self.lock:
            self._step_batch(X.shape[0], X.ctypes.data, BUF.ctypes.data, OUT.ctypes.data,
                             status.ctypes.data, alive.ctypes.data)

    def reset_batch(self, X0: FloatArray, INPUTS: FloatArray,
                    status: NDArray[np.int32]) -> None:
        """``ds_reset_batch``: ``X0 (n, n_x)``, ``INPUTS (n, n_u * max(chain, 1))``."""
        with self.lock:
            self._reset_batch(X0.shape[0], X0.ctypes.data, INPUTS.ctypes.data,
                              status.ctypes.data)

    def model_step_batch(self, X: FloatArray, U: FloatArray, out: FloatArray) -> None:
        """``out[k] = f(X[k], U[k])`` for C-contiguous ``(n, n_x)``/``(n, n_u)`` arrays."""
        with self.lock:
            self._f_batch(X.shape[0], X.ctypes.data, U.ctypes.data, out.ctypes.data)

    def h_batch(self, X: FloatArray, out: FloatArray) -> None:
        """``out[k] = min_i h_i(X[k])`` for a C-contiguous ``(n, n_x)`` array."""
        with self.lock:
            self._h_batch(X.shape[0], X.ctypes.data, out.ctypes.data)
