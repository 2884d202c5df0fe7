"""The thin caller of the native fast stage (``ds_fast_*``, see ``c/ds_fast_stage.h``).

:class:`FastStageCall` owns a capsule of a library built from a
:class:`~delayshield.native.spec.StepSpec` with a
:class:`~delayshield.native.fast_layout.FastSpec`; each method is one C call on
preallocated buffers, and records are read through the named slices of
:mod:`~delayshield.native.fast_layout` (``record``, ``release``), never through offsets.
It knows nothing of the runtime: :class:`~delayshield.runtime.native_stage.NativeFastStage`
turns its records into :class:`~delayshield.runtime.fast.Commit` objects.
"""

from __future__ import annotations

import ctypes

import numpy as np
from numpy.typing import NDArray

from ..errors import InvalidInputError
from .caller import StepCall
from .fast_layout import IO, RECORD, RELEASE, layout, size
from .spec import StepSpec

__all__ = ["FastStageCall"]

FloatArray = NDArray[np.float64]
_VP = ctypes.c_void_p
_INT = ctypes.c_int
_LL = ctypes.c_longlong
_D = ctypes.c_double
INBOX_PLANS = 4
"""Full-length plans the inbox of staged offers holds (more are handed over in parts)."""


class FastStageCall(StepCall):
    """``ds_fast_*`` of a library built from a :class:`StepSpec` whose ``fast`` is set.

    Attributes
    ----------
    rec : ndarray
        The step record of the last :meth:`fast_step` or bound step call (``record``
        names its fields).
    rel : ndarray
        The release record of the last :meth:`release` (``release`` names its fields).
    io : ndarray
        The arguments of the bound calls (``io_layout`` names them): ``release_io``,
        ``step_io``, ``offer_io``, ``advance_io``, ``begin_io`` and ``commit_io`` take
        only the capsule (ctypes costs about 0.3 us per argument).
    inbox : ndarray
        Offers staged for the next bound call (``io["offers"]`` entries of ``slot, start,
        rows`` and ``rows x n_u`` inputs; see ``ds_fast_stage.h``).
    record, release_layout, io_layout : dict of slice
        Named fields of ``rec``, ``rel`` and ``io``.
    """

    def __init__(self, spec: StepSpec, compiler: str | None = None) -> None:
        if spec.fast is None:
            raise InvalidInputError("FastStageCall needs a StepSpec with fast= set")
        super().__init__(spec, compiler)
        fast = spec.fast
        n_x, n_u = spec.n_x, spec.filter.n_u
        self.fast = fast
        # the slots from an instant to the one it commits (the prediction may be
        # shorter: the uncompensated controller's is 0 steps)
        self.tau_s, self.backup_chain = spec.chain - fast.backup_chain, fast.backup_chain
        self.record = layout(RECORD, n_x, n_u)
        self.release_layout = layout(RELEASE, n_x, n_u)
        self.rec = np.zeros(size(RECORD, n_x, n_u))
        self.rel = np.zeros(size(RELEASE, n_x, n_u))
        self.io_layout = layout(IO, n_x, n_u)
        self.io = np.zeros(size(IO, n_x, n_u))
        self.u = np.zeros(n_u)
        self.plan_buf = np.zeros((max(fast.plan_slots, 1) + 1, n_u))
        # the inbox of staged offers: room for INBOX_PLANS full-length plans per hand-over
        self.inbox = np.zeros(INBOX_PLANS * (3 + self.plan_buf.size))
        self.io[self.io_layout["inbox"].start] = self.inbox.size
        self.inflight_buf = np.zeros((n_u, self.tau_s), order="F")
        self.ptr_rec, self.ptr_rel, self.ptr_u = (self.rec.ctypes.data, self.rel.ctypes.data,
                                                  self.u.ctypes.data)
        self.ptr_plan = self.plan_buf.ctypes.data
        lib = self.library
        f = lib.function
        self._load = f("ds_fast_load", [_VP, _D, _VP, _INT, _VP, _VP], _INT)
        self._init = f("ds_fast_init", [_VP, _D, _VP, _VP], _INT)
        self._start = f("ds_fast_start", [_VP, _D], _INT)
        self._offer = f("ds_fast_offer", [_VP, _LL, _LL, _INT, _VP], _INT)
        self.crelease = f("ds_fast_release", [_VP, _LL, _VP], _INT)
        self.cstep_fast = f("ds_fast_step", [_VP, _LL, _VP, _D, _D, _D, _VP], _INT)
        self._peek = f("ds_fast_peek", [_VP, _LL, _VP, _VP, _VP], _INT)
        self._peek_start, self._peek_index = _LL(), _INT()
        self._planned = f("ds_fast_planned", [_VP, _LL, _VP], _INT)
        self._commit = f("ds_fast_commit", [_VP, _LL, _VP, _INT, _D, _VP], _INT)
        self._inflight = f("ds_fast_inflight", [_VP, _VP], _INT)
        self._predict_state = f("ds_fast_predict_state", [_VP, _LL, _VP, _VP], _INT)
        self._use_policy = f("ds_fast_use_policy", [_VP, _INT], _INT)
        bind = f("ds_fast_bind", [_VP, _VP, _VP, _VP, _VP], _INT)
        if bind(self.capsule, self.io.ctypes.data, self.ptr_rec, self.ptr_rel,
                self.inbox.ctypes.data) != 0:
            raise InvalidInputError("ds_fast_bind failed")
        self.release_io = f("ds_fast_release_io", [_VP], _INT)
        self.step_io = f("ds_fast_step_io", [_VP], _INT)
        self.offer_io = f("ds_fast_offer_io", [_VP], _INT)
        self.advance_io = f("ds_fast_advance_io", [_VP], _INT)
        self.begin_io = f("ds_fast_begin_io", [_VP], _INT)
        self.commit_io = f("ds_fast_commit_io", [_VP], _INT)
        sizes = (int(f("ds_fast_record_size", [], _INT)()),
                 int(f("ds_fast_release_size", [], _INT)()))
        if sizes != (self.rec.size, self.rel.size):
            raise InvalidInputError(f"the library's record sizes {sizes} differ from the "
                                    f"layout's ({self.rec.size}, {self.rel.size})")

    def load(self, period: float, inputs: FloatArray, certified: bool,
             backup_certified: NDArray[np.bool_], held: FloatArray) -> int:
        """``ds_fast_load``: Step 2's chain (``(tau_s + backup_chain, n_u)``)."""
        rows = np.ascontiguousarray(inputs, dtype=np.float64)
        flags = np.ascontiguousarray(backup_certified, dtype=np.intc)
        hv = np.ascontiguousarray(held, dtype=np.float64)
        if rows.shape != (self.tau_s + self.backup_chain, self.n_u) or flags.shape != (
                self.backup_chain,) or hv.shape != (self.n_u,):
            raise InvalidInputError("ds_fast_load: wrong shapes of the chain")
        return int(self._load(self.capsule, float(period), rows.ctypes.data, int(certified),
                              flags.ctypes.data if flags.size else None, hv.ctypes.data))

    def init(self, period: float, x0: FloatArray, u0: FloatArray | None) -> int:
        """``ds_fast_init``: Step 2 in C (the compiled policy, else the constant ``u0``)."""
        self.x[:] = x0
        uv = None if u0 is None else np.ascontiguousarray(u0, dtype=np.float64)
        return int(self._init(self.capsule, float(period), self.ptr_x,
                              None if uv is None else uv.ctypes.data))

    def start(self, t0: float) -> int:
        return int(self._start(self.capsule, float(t0)))

    def offer(self, slot: int, start: int, plan: FloatArray) -> int:
        """``ds_fast_offer`` of an ``(N, n_u)`` plan."""
        rows = np.ascontiguousarray(plan, dtype=np.float64)
        return int(self._offer(self.capsule, int(slot), int(start), rows.shape[0],
                               rows.ctypes.data))

    def release(self, k: int) -> int:
        """``ds_fast_release``; the record in ``rel``."""
        return int(self.crelease(self.capsule, k, self.ptr_rel))

    def fast_step(self, k: int, x: FloatArray, now: float, duration: float,
                  extra: float = 0.0) -> int:
        """``ds_fast_step``; the record in ``rec``
        (:meth:`~delayshield.native.caller.StepCall.step` is the library's ``ds_step``,
        the controller step on a buffer of the caller's)."""
        self.x[:] = x
        return int(self.cstep_fast(self.capsule, k, self.ptr_x, now, duration, extra,
                                   self.ptr_rec))

    def inflight(self) -> FloatArray:
        """``ds_fast_inflight``: the inputs of the next ``tau_s`` slots to release, as things
        stand, ``(n_u, tau_s)`` (a copy), oldest first."""
        if self._inflight(self.capsule, self.inflight_buf.ctypes.data) != 0:
            raise InvalidInputError("ds_fast_inflight failed (call ds_fast_load first)")
        return self.inflight_buf.copy(order="F")

    def predict_state(self, k: int, x: FloatArray) -> int:
        """``ds_fast_predict_state`` for instant ``k`` at ``x``; the state in ``rec``'s
        ``x_predicted``."""
        self.x[:] = x
        return int(self._predict_state(self.capsule, int(k), self.ptr_x,
                                       self.ptr_rec + 8 * self.record["x_predicted"].start))

    def use_policy(self, on: bool) -> None:
        """``ds_fast_use_policy``: paper mode with (default) or without the compiled
        nominal (then the proposals offered decide)."""
        if self._use_policy(self.capsule, int(bool(on))) != 0:
            raise InvalidInputError("ds_fast_use_policy failed")

    def commit(self, k: int, u: FloatArray, certified: bool, at: float) -> int:
        """``ds_fast_commit`` of ``u`` after a step of instant ``k`` that committed
        nothing; the record in ``rec``."""
        uv = np.ascontiguousarray(u, dtype=np.float64)
        return int(self._commit(self.capsule, int(k), uv.ctypes.data, int(bool(certified)),
                                float(at), self.ptr_rec))

    def peek(self, slot: int) -> tuple[FloatArray, int, int] | None:
        """The proposal held for ``slot`` (a copy), its start instant and plan index."""
        if self._peek(self.capsule, int(slot), self.ptr_u, ctypes.byref(self._peek_start),
                      ctypes.byref(self._peek_index)):
            return self.u.copy(), int(self._peek_start.value), int(self._peek_index.value)
        return None

    def planned(self, slot: int) -> FloatArray | None:
        """The input ``slot`` will release as things stand (a copy), or None."""
        if self._planned(self.capsule, int(slot), self.ptr_u) == 0:
            return self.u.copy()
        return None


class _LoopConfig(ctypes.Structure):
    _fields_ = [("period", _D), ("steps", _LL), ("stepped", _INT), ("realtime", _INT),
                ("priority", _INT), ("lock_memory", _INT), ("start_delay", _D)]


class _LoopStatus(ctypes.Structure):
    _fields_ = [("running", _INT), ("stop_reason", _INT), ("step_status", _INT),
                ("sched_fifo", _INT), ("memory_locked", _INT), ("instants", _LL),
                ("dropped", _LL), ("rejected", _LL), ("t0", _D)]


LOOP_STOP_REASONS = ("running", "completed", "stopped", "step_failed")
"""``ds_loop_status.stop_reason`` by code."""


class LoopCall:
    """The native real-time loop (``ds_loop_*``, see ``c/ds_loop.h``) of a library built
    with ``FastSpec(loop=True)``.

    It owns a ``ds_loop`` (its thread, its own fast-stage capsule, the single-writer
    buffers); :meth:`close` (or garbage collection) stops the thread and frees it.

    Parameters
    ----------
    call : FastStageCall
        A caller of the same library (its functions; the loop has a capsule of its own).
    period : float
    steps : int
        Instants to run (0: until :meth:`stop`).
    stepped : bool
        Wait for :meth:`advance` instead of the clock.
    realtime, lock_memory : bool
        Ask for ``SCHED_FIFO`` (at ``priority``) and ``mlockall(MCL_CURRENT)``; whether they
        were granted is in :meth:`info`.
    start_delay : float
        Seconds from :meth:`start` to ``t0``.
    """

    def __init__(self, call: FastStageCall, *, period: float, steps: int,
                 stepped: bool = False, realtime: bool = True, priority: int = 80,
                 lock_memory: bool = False, start_delay: float = 0.0) -> None:
        spec = call.spec
        if spec.fast is None or not spec.fast.loop:
            raise InvalidInputError("the library has no native loop (FastSpec(loop=True))")
        from .fast_layout import LOOP_RECORD

        self.call = call
        lib = call.library
        f = lib.function
        n_x, n_u, plan = spec.n_x, spec.filter.n_u, spec.fast.loop_plan
        self.loop_layout = layout(LOOP_RECORD, n_x, n_u, plan=plan)
        loop_len = size(LOOP_RECORD, n_x, n_u, plan)
        self.release_layout = layout(RELEASE, n_x, n_u, start=loop_len)
        rel_len = size(RELEASE, n_x, n_u)
        self.record = layout(RECORD, n_x, n_u, start=loop_len + rel_len)
        self.entry_size = loop_len + rel_len + size(RECORD, n_x, n_u)
        self.ring_size = spec.fast.loop_ring
        self.entries = np.zeros((self.ring_size, self.entry_size))
        self.command_buf = np.zeros(size(RELEASE, n_x, n_u))
        self._create = f("ds_loop_create", [_VP, _VP], _INT)
        self._free = f("ds_loop_free", [_VP], None)
        self._stage = f("ds_loop_stage", [_VP], _VP)
        self._start = f("ds_loop_start", [_VP], _INT)
        self._start_at = f("ds_loop_start_at", [_VP, _D], _INT)
        self._stop = f("ds_loop_stop", [_VP], _INT)
        self._info = f("ds_loop_info", [_VP, _VP], _INT)
        self._write_state = f("ds_loop_write_state", [_VP, _VP, _D], _INT)
        self._offer = f("ds_loop_offer", [_VP, _LL, _LL, _INT, _VP], _INT)
        self._command = f("ds_loop_command", [_VP, _VP], _INT)
        self._read = f("ds_loop_read", [_VP, _VP, _INT], _INT)
        self._advance = f("ds_loop_advance", [_VP, _LL, _D, _D], _INT)
        self._model_plant = f("ds_loop_set_model_plant", [_VP, _VP], _INT)
        self._load = f("ds_fast_load", [_VP, _D, _VP, _INT, _VP, _VP], _INT)
        cfg = _LoopConfig(float(period), int(steps), int(stepped), int(realtime),
                          int(priority), int(lock_memory), float(start_delay))
        ptr = _VP()
        status = int(self._create(ctypes.byref(ptr), ctypes.byref(cfg)))
        if status != 0 or not ptr.value:
            raise InvalidInputError(f"ds_loop_create failed (status {status})")
        self.loop = int(ptr.value)
        self.stage_capsule = int(self._stage(self.loop))
        self.x = np.zeros(n_x)
        self.plan_buf = np.zeros_like(call.plan_buf)
        self._status = _LoopStatus()
        import weakref

        self._finalizer = weakref.finalize(self, self._free, self.loop)

    def load(self, period: float, inputs: FloatArray, certified: bool,
             backup_certified: NDArray[np.bool_], held: FloatArray) -> int:
        """``ds_fast_load`` on the loop's capsule (Step 2, before :meth:`start`)."""
        rows = np.ascontiguousarray(inputs, dtype=np.float64)
        flags = np.ascontiguousarray(backup_certified, dtype=np.intc)
        hv = np.ascontiguousarray(held, dtype=np.float64)
        return int(self._load(self.stage_capsule, float(period), rows.ctypes.data,
                              int(certified), flags.ctypes.data if flags.size else None,
                              hv.ctypes.data))

    def start(self, t0: float | None = None) -> int:
        return int(self._start(self.loop) if t0 is None else self._start_at(self.loop, t0))

    def set_model_plant(self, x0: FloatArray) -> int:
        """``ds_loop_set_model_plant``: the thread simulates the plant with the model."""
        self.x[:] = x0
        return int(self._model_plant(self.loop, self.x.ctypes.data))

    def stop(self) -> None:
        self._stop(self.loop)

    def close(self) -> None:
        """Stop the thread and free the loop."""
        self._finalizer()

    def info(self) -> dict[str, object]:
        """``ds_loop_info`` as a dict (``stop_reason`` named)."""
        self._info(self.loop, ctypes.byref(self._status))
        s = self._status
        return {"running": bool(s.running), "stop_reason": LOOP_STOP_REASONS[s.stop_reason],
                "step_status": int(s.step_status), "sched_fifo": bool(s.sched_fifo),
                "memory_locked": bool(s.memory_locked), "instants": int(s.instants),
                "dropped": int(s.dropped), "rejected": int(s.rejected), "t0": float(s.t0)}

    def write_state(self, x: FloatArray, stamp: float) -> None:
        self.x[:] = x
        self._write_state(self.loop, self.x.ctypes.data, float(stamp))

    def offer(self, slot: int, start: int, plan: FloatArray) -> bool:
        """Queue a plan; False when the inbox is full (the offer is dropped)."""
        rows = plan.shape[0]
        self.plan_buf[:rows] = plan[:self.plan_buf.shape[0]]
        return self._offer(self.loop, int(slot), int(start), min(rows, self.plan_buf.shape[0]),
                           self.plan_buf.ctypes.data) == 0

    def command(self) -> FloatArray | None:
        """The latest release record (a copy), or None before the first release."""
        if self._command(self.loop, self.command_buf.ctypes.data):
            return self.command_buf.copy()
        return None

    def read(self) -> FloatArray:
        """The records the thread pushed since the last read (``(n, entry_size)``)."""
        n = int(self._read(self.loop, self.entries.ctypes.data, self.ring_size))
        return self.entries[:n].copy()

    def advance(self, k: int, now: float, duration: float) -> int:
        """Stepped mode: run instant ``k`` at clock time ``now``; returns when done."""
        return int(self._advance(self.loop, int(k), float(now), float(duration)))
