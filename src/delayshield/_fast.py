"""Low-overhead calls of CasADi functions through preallocated buffers.

``casadi.Function.__call__`` converts every argument to ``DM`` and back, which costs about
20 us per call; :meth:`casadi.Function.buffer` evaluates on memory we own, in well under a
microsecond. :class:`FastFunction` wraps that for dense inputs and outputs.

Lifetimes: a :class:`FastFunction` holds the function, the ``FunctionBuffer`` (which holds
its own reference to the function and one checked-out memory of it) and the NumPy arrays
whose addresses the buffer was given; the arrays are C-contiguous float64, never resized
or replaced (inputs are copied *into* them), so the addresses stay valid for the buffer's
whole life. Use it only on functions evaluated in this process (never on
``casadi.external`` of a generated library: its memory is static and may be exhausted,
see :mod:`delayshield.native.caller` for the checked path).

Threads: the buffers belong to the thread that created the object; a call from any other
thread runs on a copy of its own (made on that thread's first call), so objects shared by
threads (a :class:`~delayshield.system.DiscreteSystem` stepped by several simulations at
once) never mix their inputs and outputs. The returned views belong to the calling thread.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ._casadi_lock import casadi_guarded

__all__ = ["FastFunction", "copy_inputs"]


def copy_inputs(inputs: Sequence[NDArray[np.float64]], args: Sequence[Any]) -> None:
    """Copy ``args`` into the preallocated ``inputs`` (column-major for 2-D arrays, as
    CasADi stores matrices); an argument given as ``None`` keeps the previous value."""
    for dst, src in zip(inputs, args, strict=True):
        if src is None:
            continue
        if isinstance(src, np.ndarray) and src.ndim == 2:
            dst[:] = src.ravel(order="F")
        else:
            dst[:] = src


class FastFunction:
    """Call ``fn`` on NumPy arrays through CasADi's ``FunctionBuffer``.

    Inputs are copied into preallocated arrays (column-major, as CasADi stores them) and
    the outputs are returned as *views of internal buffers*: copy them if you keep them
    across calls.
    """

    @casadi_guarded
    def __init__(self, fn: ca.Function) -> None:
        for i in range(fn.n_in()):
            if fn.nnz_in(i) != fn.numel_in(i):
                raise ValueError(f"input {i} of {fn.name()} is sparse; FastFunction needs dense")
        if fn.class_name() == "GenericExternal":
            raise ValueError(f"{fn.name()} is a casadi.external: call a delayshield library "
                             "through delayshield.native.caller, not FastFunction")
        self.function = fn
        self._owner = threading.get_ident()
        self._local = threading.local()
        self._inputs = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self._outputs = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        buffer: Any
        buffer, self._trigger = fn.buffer()
        self._buffer = buffer
        for i, arr in enumerate(self._inputs):
            buffer.set_arg(i, arr.data)
        for i, arr in enumerate(self._outputs):
            buffer.set_res(i, arr.data)

    def __reduce__(self) -> tuple[Any, ...]:
        """Pickle the function only; unpickling allocates fresh buffers."""
        return (FastFunction, (self.function,))

    def __call__(self, *args: Any) -> list[NDArray[np.float64]]:
        """Evaluate; an argument given as ``None`` keeps the value of the previous call
        (of the same thread)."""
        if threading.get_ident() != self._owner:
            return self._for_this_thread()(*args)
        copy_inputs(self._inputs, args)
        self._trigger()
        return self._outputs

    def _for_this_thread(self) -> FastFunction:
        """This thread's copy (own FunctionBuffer, memory and arrays)."""
        mine = getattr(self._local, "copy", None)
        if mine is None:
            mine = FastFunction(self.function)
            self._local.copy = mine
        return mine

    def scalar(self, *args: Any) -> float:
        """First output as a float (for scalar-valued functions)."""
        return float(self(*args)[0][0])
