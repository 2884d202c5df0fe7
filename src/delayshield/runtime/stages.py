"""The slow nominal stage: the user's controller run asynchronously on predicted states.

A computation is submitted at a sampling instant with the state predicted for the slot it
is meant for; its outcome (a *proposal* for that slot, or the exception it raised) becomes
available when it finishes. Three executors:

* ``"simulated"``: virtual time. The nominal is called at once (in the caller's thread) and
  its outcome is held back until the virtual clock reaches ``start + duration``, the
  duration drawn from a :class:`~delayshield.runtime.timing.ComputeTime` (or, without one,
  the call's measured wall time). Deterministic.
* ``"thread"``: daemon worker threads (a nominal that never answers does not keep the
  interpreter alive). CasADi releases the interpreter lock during an IPOPT solve, the
  Python parts of a nominal hold it; prefer ``"process"`` for heavy Python nominals. With
  several workers the nominal is entered by one thread at a time unless it is declared
  re-entrant (``reentrant=True``, :class:`~delayshield.runtime.core.RuntimeConfig`'s
  ``nominal_reentrant``): one CasADi solver object (``nlpsol``, ``Opti``) called from two
  threads at once crashes the process (a SIGSEGV inside IPOPT, reproduced), and most
  controllers keep state between calls.
* ``"process"``: worker processes (``spawn``); the nominal must pickle (lambdas and closures
  by value with cloudpickle) and is sent once per worker, not per call. Worker time stamps
  use ``CLOCK_MONOTONIC``, the real clock.

Nothing here fails silently:

* **Warm-up.** Before instant 0 the runtime calls :meth:`NominalStage.warm_up` with the first
  state: every worker process (and, for ``"thread"``, one worker thread) calls the nominal
  once, so imports, JIT compilation or a neural network's first call (seconds, in each
  spawned process) happen before the loop starts, not during its first periods. The warm-up
  may take up to ``warmup_timeout`` seconds (a field of
  :class:`~delayshield.runtime.core.RuntimeConfig`, default :data:`WARMUP_TIMEOUT`); past
  it, :class:`~delayshield.errors.NominalStageError`. Its wall time is the telemetry's
  ``warmup_time``. The simulated executor needs none (its compute
  times are simulated, or measured per call).
* **Dead workers.** A worker process that dies (killed, crashed in native code) is detected
  at the next poll: its computation is recorded as ``"failed"`` (with the exit code or
  signal), and the worker is replaced (started and warmed up again) while the others keep
  working. After ``max_worker_restarts`` replacements (a field of
  :class:`~delayshield.runtime.core.RuntimeConfig`) the next death raises
  :class:`~delayshield.errors.NominalStageError`.
* **Inline time limit.** Where the nominal runs inside the loop (the simulated executor, and
  the paper mode and Step 2 in :mod:`~delayshield.runtime.core`), it is called through
  :class:`TimeLimitedCall`: a call that has not returned after ``nominal_time_limit``
  seconds of wall time (a field of :class:`~delayshield.runtime.core.RuntimeConfig`) fails
  with :class:`~delayshield.errors.NominalTimeoutError`, recorded like any failed
  computation, and the loop goes on. The stuck call is abandoned, not killed (Python cannot
  stop a thread): it keeps running in its daemon thread until the nominal returns, its result
  is dropped, and until then every further inline call fails at once, so the nominal is
  never entered twice at the same time and at most one thread is ever stuck.
"""

from __future__ import annotations

import math
import multiprocessing
import multiprocessing.connection
import queue
import signal
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from .._portable import portable
from .._tracing import as_nominal_output
from ..errors import InvalidInputError, NominalStageError, NominalTimeoutError
from .timing import ComputeTime, sample_seconds

__all__ = ["EXECUTORS", "MAX_WORKER_RESTARTS", "NOMINAL_TIME_LIMIT", "PROCESS_START_TIMEOUT",
           "WARMUP_TIMEOUT", "NominalOutcome", "NominalStage", "TimeLimitedCall", "WarmUp",
           "make_stage"]

FloatArray = NDArray[np.float64]
Executor = Literal["simulated", "thread", "process"]
EXECUTORS: tuple[str, ...] = ("simulated", "thread", "process")
"""Executors of the slow stage."""


@dataclass(frozen=True, slots=True)
class NominalOutcome:
    """One finished nominal computation.

    Attributes
    ----------
    slot : int
        The slot the proposal is meant for.
    start_instant : int
        The sampling instant the computation started at.
    started, finished : float
        Clock times (seconds).
    plan : (N, n_u) ndarray or None
        The proposal for slots ``slot, ..., slot + N - 1`` (``N = 1`` for a nominal that
        returns one input; an MPC may return its whole plan); None when the nominal raised
        or returned an invalid input.
    error : str or None
        What went wrong (one line), when ``plan`` is None.
    """

    slot: int
    start_instant: int
    started: float
    finished: float
    plan: FloatArray | None
    error: str | None = None

    @property
    def u(self) -> FloatArray | None:
        """The proposal for ``slot`` (the plan's first input)."""
        return None if self.plan is None else self.plan[0]

    @property
    def latency(self) -> float:
        return self.finished - self.started


WARMUP_TIMEOUT = 60.0
"""Default seconds the warm-up (the first call of the nominal in every worker) may take."""

NOMINAL_TIME_LIMIT = 60.0
"""Default wall-time limit (seconds) of an inline nominal call (:class:`TimeLimitedCall`)."""

MAX_WORKER_RESTARTS = 3
"""Default number of dead worker processes replaced before the stage gives up."""

PROCESS_START_TIMEOUT = 120.0
"""Seconds a worker process may take to start (imports, unpickling the nominal)."""


def _one_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}".splitlines()[0][:300]


@dataclass(frozen=True, slots=True)
class WarmUp:
    """What :meth:`NominalStage.warm_up` did.

    Attributes
    ----------
    seconds : float
        Wall time from the start of the warm-up until the slowest worker answered (0 when
        the stage needs no warm-up).
    error : str or None
        What the nominal raised (or why its output was invalid) on the first state; the run
        goes on (a failing nominal is recorded call by call), the message is kept.
    """

    seconds: float = 0.0
    error: str | None = None


class _Job:
    __slots__ = ("done", "elapsed", "error", "value", "x")

    def __init__(self, x: Any) -> None:
        self.x = x
        self.done = threading.Event()
        self.value: Any = None
        self.error: BaseException | None = None
        self.elapsed = 0.0


class TimeLimitedCall:
    """``fn(x)`` with a wall-time limit: run in one daemon worker thread, waited for at most
    ``limit`` seconds.

    A call that does not return in time raises
    :class:`~delayshield.errors.NominalTimeoutError` and is abandoned: Python cannot stop a
    thread, so the call keeps running in its (daemon) thread until ``fn`` returns, and its
    result is then dropped. Until it has returned, every further call raises
    :class:`~delayshield.errors.NominalTimeoutError` at once: ``fn`` is never entered twice
    at the same time, and at most one thread is ever stuck. An exception of ``fn`` is
    re-raised in the caller.

    Parameters
    ----------
    fn : callable
        ``fn(x) -> anything``.
    limit : float or None
        Seconds; ``None`` calls ``fn`` in the caller's thread, without a limit.
    name : str
        How the messages call ``fn``.

    Examples
    --------
    >>> import time
    >>> from delayshield.runtime.stages import TimeLimitedCall
    >>> call = TimeLimitedCall(lambda x: 2 * x, limit=5.0)
    >>> call(21)
    42
    >>> stuck = TimeLimitedCall(lambda x: time.sleep(0.3), limit=0.01, name="nominal(x)")
    >>> stuck(0)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    delayshield.errors.NominalTimeoutError: nominal(x) did not return within 0.01 s ...
    >>> call.close(); stuck.close()
    """

    def __init__(self, fn: Callable[[Any], Any], limit: float | None,
                 name: str = "nominal(x)") -> None:
        self.fn = fn
        self.limit = limit
        self.name = name
        self._jobs: queue.SimpleQueue[_Job | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._stuck: _Job | None = None
        self.timeouts = 0
        """Calls that timed out or were refused because an earlier one was still running."""
        self.last_elapsed = 0.0
        """Wall time of the last call inside its thread (the hand-over excluded; the limit
        for a call that timed out, 0 for one refused)."""

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            t0 = time.perf_counter()
            try:
                job.value = self.fn(job.x)
            except BaseException as exc:  # handed to the caller, whatever it is
                job.error = exc
            job.elapsed = time.perf_counter() - t0
            job.done.set()

    def __call__(self, x: Any) -> Any:
        if self.limit is None:
            t0 = time.perf_counter()
            try:
                return self.fn(x)
            finally:
                self.last_elapsed = time.perf_counter() - t0
        if self._stuck is not None:
            if not self._stuck.done.is_set():
                self.timeouts += 1
                self.last_elapsed = 0.0
                raise NominalTimeoutError(
                    f"{self.name}: an earlier call (abandoned after {self.limit:g} s) has not "
                    "returned yet; the nominal is not called again until it has")
            self._stuck = None
        if self._thread is None:
            self._thread = threading.Thread(target=self._work, daemon=True,
                                            name=f"delayshield-inline-{self.name}")
            self._thread.start()
        job = _Job(x)
        self._jobs.put(job)
        try:
            finished = job.done.wait(self.limit)
        except BaseException:  # KeyboardInterrupt while waiting: the call may still run
            self._stuck = job
            raise
        self.last_elapsed = job.elapsed if finished else self.limit
        if not finished:
            self._stuck = job
            self.timeouts += 1
            raise NominalTimeoutError(
                f"{self.name} did not return within {self.limit:g} s (wall time); the call "
                "is abandoned (it finishes in the background and its result is dropped)")
        if job.error is not None:
            raise job.error
        return job.value

    def close(self) -> None:
        """Stop the worker thread once it is idle (a stuck call keeps it until it returns)."""
        if self._thread is not None:
            self._jobs.put(None)
            self._thread = None


def validated_plan(raw: Any, n_u: int, x: FloatArray) -> tuple[FloatArray | None, str | None]:
    """A nominal's output as an ``(N, n_u)`` plan: one input (``(n_u,)``) or ``(N, n_u)``
    inputs for successive slots; ``(None, message)`` when it is not valid."""
    try:
        if isinstance(raw, np.ndarray) and raw.ndim == 2 and raw.shape[0] > 1:
            plan = np.array(raw, dtype=float)
            if plan.shape[1] != n_u or not np.all(np.isfinite(plan)):
                raise InvalidInputError(
                    f"a nominal plan must be a finite (N, {n_u}) array, got shape {plan.shape}"
                    + ("" if plan.shape[1] != n_u else " with non-finite entries"))
            return plan, None
        return as_nominal_output(raw, n_u, state=x).reshape(1, n_u), None
    except Exception as exc:  # a wrong output is an outcome, not a crash of the loop
        return None, _one_line(exc)


class NominalStage:
    """Base of the executors: warm up, submit, poll, close."""

    def __init__(self, nominal: Callable[[FloatArray], Any], n_u: int, workers: int) -> None:
        self.nominal = nominal
        self.n_u = n_u
        self.workers = workers
        self.in_flight = 0
        self.restarts = 0
        """Dead worker processes replaced so far."""

    @property
    def busy(self) -> bool:
        """Every worker is computing."""
        return self.in_flight >= self.workers

    def warm_up(self, x: FloatArray, timeout: float) -> WarmUp:
        """Call the nominal once on ``x`` in every worker before the loop starts.

        Raises
        ------
        NominalStageError
            A worker did not answer within ``timeout`` seconds, or died.
        """
        return WarmUp()

    def submit(self, x_predicted: FloatArray, slot: int, start_instant: int,
               now: float) -> None:
        raise NotImplementedError

    def poll(self, now: float) -> list[NominalOutcome]:
        """The computations that finished by ``now``, oldest start first."""
        raise NotImplementedError


    def close(self) -> None:
        """Stop the workers (a computation still running is abandoned)."""

    def _validated(self, raw: Any, x: FloatArray) -> tuple[FloatArray | None, str | None]:
        return validated_plan(raw, self.n_u, x)


class _SimulatedStage(NominalStage):
    def __init__(self, nominal: Callable[[FloatArray], Any], n_u: int, workers: int,
                 compute_time: ComputeTime | None, rng: np.random.Generator,
                 time_limit: float | None = NOMINAL_TIME_LIMIT) -> None:
        super().__init__(nominal, n_u, workers)
        self.compute_time = compute_time
        self.rng = rng
        self._pending: list[NominalOutcome] = []
        self._next_due = math.inf
        self._call = TimeLimitedCall(nominal, time_limit)

    def submit(self, x_predicted: FloatArray, slot: int, start_instant: int,
               now: float) -> None:
        try:
            u, err = self._validated(self._call(x_predicted.copy()), x_predicted)
        except Exception as exc:
            u, err = None, _one_line(exc)
        measured = self._call.last_elapsed  # the nominal's own time, not the hand-over
        duration = measured if self.compute_time is None else sample_seconds(
            self.compute_time, self.rng, "nominal_compute_time")
        self._pending.append(NominalOutcome(slot, start_instant, now, now + duration, u, err))
        self._next_due = min(self._next_due, now + duration)
        self.in_flight += 1

    def poll(self, now: float) -> list[NominalOutcome]:
        if now < self._next_due:  # nothing can have finished
            return []
        done: list[NominalOutcome] = []
        keep: list[NominalOutcome] = []
        due = math.inf
        for o in self._pending:  # in submission order: oldest start first
            f = o.finished
            if f <= now:
                done.append(o)
            else:
                keep.append(o)
                if f < due:
                    due = f
        self._pending = keep
        self._next_due = due
        self.in_flight -= len(done)
        return done

    def close(self) -> None:
        self._call.close()


class _ThreadStage(NominalStage):
    def __init__(self, nominal: Callable[[FloatArray], Any], n_u: int, workers: int,
                 reentrant: bool = False) -> None:
        super().__init__(nominal, n_u, workers)
        self.reentrant = reentrant
        """Whether worker threads may run the nominal at the same time (else one at a
        time: :data:`_enter`)."""
        self._enter = threading.Lock() if not reentrant and workers > 1 else None
        self._jobs: queue.SimpleQueue[tuple[FloatArray, int, int, float] | None] = (
            queue.SimpleQueue())
        self._done: list[NominalOutcome] = []
        self._lock = threading.Lock()
        self._threads = [threading.Thread(target=self._work, name=f"delayshield-nominal-{i}",
                                          daemon=True) for i in range(workers)]
        for t in self._threads:
            t.start()

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            x, slot, start_instant, started = job
            try:
                if self._enter is None:
                    raw = self.nominal(x)
                else:  # one thread at a time in a nominal not declared re-entrant
                    with self._enter:
                        raw = self.nominal(x)
                u, err = self._validated(raw, x)
            except Exception as exc:
                u, err = None, _one_line(exc)
            finished = time.monotonic()
            with self._lock:
                self._done.append(NominalOutcome(slot, start_instant, started, finished, u, err))

    def warm_up(self, x: FloatArray, timeout: float) -> WarmUp:
        # the threads share one interpreter: one call loads what the nominal loads
        call = TimeLimitedCall(self.nominal, timeout, name="the nominal's warm-up call")
        t0 = time.monotonic()
        try:
            _, err = self._validated(call(x.copy()), x)
        except NominalTimeoutError as exc:
            raise NominalStageError(
                f"{exc}; a first call that slow would stall the slow stage: raise "
                "RuntimeConfig.warmup_timeout if it is expected") from None
        except Exception as exc:
            err = _one_line(exc)
        finally:
            call.close()
        return WarmUp(time.monotonic() - t0, err)

    def submit(self, x_predicted: FloatArray, slot: int, start_instant: int,
               now: float) -> None:
        self.in_flight += 1
        self._jobs.put((x_predicted.copy(), slot, start_instant, now))

    def poll(self, now: float) -> list[NominalOutcome]:
        if not self._done:  # nothing finished (a list's truth value is read atomically)
            return []
        with self._lock:
            done = [o for o in self._done if o.finished <= now]
            self._done = [o for o in self._done if o.finished > now]
        self.in_flight -= len(done)
        return sorted(done, key=lambda o: o.start_instant)


    def close(self) -> None:
        for _ in self._threads:
            self._jobs.put(None)


def _call_nominal(nominal: Callable[[FloatArray], Any],
                  x: FloatArray) -> tuple[Any, str | None, float]:
    try:
        raw = np.asarray(nominal(x), dtype=float)
        err = None
    except Exception as exc:
        raw, err = None, _one_line(exc) + "\n" + traceback.format_exc(limit=3)
    return raw, err, time.monotonic()


def _worker_main(conn: Any, nominal: Callable[[FloatArray], Any]) -> None:
    """A worker process: answer each state sent with ``(output, error, finished)``."""
    # Ctrl-C goes to the whole process group: the parent decides when workers stop
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        conn.send(("ready", time.monotonic()))
        while True:
            x = conn.recv()
            if x is None:
                return
            conn.send(_call_nominal(nominal, x))
    except (EOFError, OSError):  # the parent went away
        return


_SPAWN_HINT = (
    "with executor='process' the nominal is sent to worker processes started with "
    "multiprocessing's 'spawn' method: it must pickle (by the standard pickle, or by value "
    "with cloudpickle for lambdas and closures; what it holds must pickle too, e.g. no open "
    "solver handles or locks), and a script that starts the runtime must guard its entry point "
    "with `if __name__ == \"__main__\":`")


def _death(exitcode: int | None) -> str:
    if exitcode is None:
        return "did not answer"
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        return f"was killed by {name}"
    return f"exited with code {exitcode}"


class _Worker:
    """One worker process and the parent's end of its pipe."""

    def __init__(self, ctx: Any, nominal: Callable[[FloatArray], Any], index: int) -> None:
        parent, child = ctx.Pipe(duplex=True)
        # lambdas and closures go by value (cloudpickle) where the standard pickle fails
        self.proc = ctx.Process(target=_worker_main, args=(child, portable(nominal)), daemon=True,
                                name=f"delayshield-nominal-{index}")
        try:
            self.proc.start()
        except Exception as exc:  # pickling the nominal failed in this process
            parent.close()
            raise InvalidInputError(f"{_SPAWN_HINT}; starting a worker failed: "
                                    f"{_one_line(exc)}") from exc
        finally:
            child.close()
        self.conn = parent
        # "starting" -> ("warming" ->) "idle" <-> "busy"; "closed"
        self.state = "starting"
        self.since = time.monotonic()
        self.job: tuple[int, int, float, FloatArray] | None = None
        self.result: tuple[Any, str | None, float] | None = None

    def send(self, message: Any) -> bool:
        try:
            self.conn.send(message)
            return True
        except (OSError, ValueError):  # the worker died: noticed by the next poll
            return False

    def receive(self) -> Any:
        """The next message, None if there is none yet; raises EOFError if the worker died."""
        if self.conn.poll():
            return self.conn.recv()
        if self.proc.exitcode is not None:
            raise EOFError
        return None

    def stop(self) -> None:
        if self.state in ("idle", "starting"):
            self.send(None)
        else:
            self.proc.terminate()
        self.state = "closed"

    def reap(self, deadline: float) -> None:
        self.proc.join(max(0.0, deadline - time.monotonic()))
        if self.proc.exitcode is None:
            self.proc.kill()
            self.proc.join(1.0)
        self.conn.close()


class _Spawning:
    """A replacement worker being started in a background thread: ``Process.start`` under
    ``spawn`` writes the pickled nominal to the child and may block until the child reads
    it (its interpreter starting up), which must not stall the fast stage."""

    state = "spawning"

    def __init__(self, ctx: Any, nominal: Callable[[FloatArray], Any], index: int) -> None:
        self.worker: _Worker | None = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._start, args=(ctx, nominal, index),
                                       daemon=True, name=f"delayshield-spawn-{index}")
        self.thread.start()

    def _start(self, ctx: Any, nominal: Callable[[FloatArray], Any], index: int) -> None:
        try:
            self.worker = _Worker(ctx, nominal, index)
        except BaseException as exc:  # reported by the next poll
            self.error = exc


class _ProcessStage(NominalStage):
    """Worker processes of our own (not a ``multiprocessing.Pool``: a pool loses the task of
    a worker that dies, and the stage would wait for it for ever)."""

    def __init__(self, nominal: Callable[[FloatArray], Any], n_u: int, workers: int, *,
                 max_restarts: int = MAX_WORKER_RESTARTS,
                 warmup_timeout: float = WARMUP_TIMEOUT) -> None:
        super().__init__(nominal, n_u, workers)
        self._ctx = multiprocessing.get_context("spawn")
        self.max_restarts = max_restarts
        self.warmup_timeout = warmup_timeout
        self._warm_state: FloatArray | None = None
        self._gave_up: str | None = None
        self._workers: list[Any] = []  # _Worker, or _Spawning while a replacement starts
        try:
            for i in range(workers):
                self._workers.append(_Worker(self._ctx, nominal, i))
            self._wait_started()
        except BaseException:
            self.close()
            raise

    def _wait_started(self) -> None:
        """Every worker up (imports, the nominal unpickled), or a clear error."""
        deadline = time.monotonic() + PROCESS_START_TIMEOUT
        for w in self._workers:
            if not multiprocessing.connection.wait([w.conn, w.proc.sentinel],
                                                   max(0.0, deadline - time.monotonic())):
                raise NominalStageError(f"a worker process did not start within "
                                        f"{PROCESS_START_TIMEOUT:g} s; {_SPAWN_HINT}")
            try:
                message = w.conn.recv() if w.conn.poll() else None
            except (EOFError, OSError):
                message = None
            if message is None:
                w.proc.join(5.0)
                raise InvalidInputError(f"a worker process failed to start (it "
                                        f"{_death(w.proc.exitcode)}); {_SPAWN_HINT}")
            w.state = "idle"

    @property
    def busy(self) -> bool:
        return not any(w.state == "idle" for w in self._workers)

    def warm_up(self, x: FloatArray, timeout: float) -> WarmUp:
        self._warm_state = x.copy()
        t0 = time.monotonic()
        for w in self._workers:
            w.send(x.copy())
        errors = []
        deadline = t0 + timeout
        for w in self._workers:
            ready = multiprocessing.connection.wait([w.conn, w.proc.sentinel],
                                                    max(0.0, deadline - time.monotonic()))
            try:
                raw, err, _ = w.conn.recv() if w.conn.poll() else (None, None, None)
            except (EOFError, OSError):
                raw = err = None
            if raw is None and err is None:
                if ready:  # the sentinel: it died (reap it for its exit code)
                    w.proc.join(5.0)
                what = (_death(w.proc.exitcode) if ready and w.proc.exitcode is not None
                        else f"did not answer within {timeout:g} s")
                raise NominalStageError(
                    f"warm-up: a worker process {what} on its first call of the nominal (at "
                    f"{x.tolist()}); a first call that slow would stall the slow stage: raise "
                    "RuntimeConfig.warmup_timeout if it is expected")
            if err is not None:
                errors.append(err.splitlines()[0])
            else:
                _, verr = self._validated(raw, x)
                if verr is not None:
                    errors.append(verr)
        return WarmUp(time.monotonic() - t0, errors[0] if errors else None)

    def submit(self, x_predicted: FloatArray, slot: int, start_instant: int,
               now: float) -> None:
        w = next(w for w in self._workers if w.state == "idle")
        w.state = "busy"
        w.job = (slot, start_instant, now, x_predicted.copy())
        w.result = None
        w.send(x_predicted.copy())
        self.in_flight += 1

    def _replace(self, i: int, what: str) -> str:
        """Start a fresh worker in place of dead worker ``i`` (it warms up as it starts);
        past the restart budget, the next :meth:`poll` raises instead."""
        old = self._workers[i]
        old.state = "closed"
        old.reap(time.monotonic() + 1.0)
        if self.restarts >= self.max_restarts:
            self._gave_up = (
                f"a nominal worker process {what}, after {self.restarts} replaced worker(s) "
                f"(RuntimeConfig.max_worker_restarts = {self.max_restarts}); the slow stage "
                "gives up")
            return "not replaced: the restart budget is spent"
        self.restarts += 1
        self._workers[i] = _Spawning(self._ctx, self.nominal, i)
        return f"replaced: restart {self.restarts} of at most {self.max_restarts}"

    def poll(self, now: float) -> list[NominalOutcome]:
        if self._gave_up is not None:
            raise NominalStageError(self._gave_up)
        out: list[NominalOutcome] = []
        for i, w in enumerate(self._workers):
            if isinstance(w, _Spawning):
                if not w.thread.is_alive():
                    if w.worker is None:
                        self._gave_up = (f"a dead nominal worker could not be replaced: "
                                         f"{_one_line(w.error or RuntimeError('?'))}")
                    else:
                        self._workers[i] = w.worker  # "starting": it warms up next
                continue
            if w.state in ("idle", "closed"):
                continue
            if w.state == "busy" and w.result is None:
                try:
                    w.result = w.receive()
                except (EOFError, OSError):
                    assert w.job is not None
                    slot, start_instant, started, _ = w.job
                    what = _death(w.proc.exitcode)
                    self.in_flight -= 1
                    done = self._replace(i, what)
                    out.append(NominalOutcome(
                        slot, start_instant, started, now, None,
                        f"the worker process {what} during this computation ({done})"))
                    continue
            if w.state == "busy":
                if w.result is not None and w.result[2] <= now:
                    assert w.job is not None
                    slot, start_instant, started, x = w.job
                    raw, err, finished = w.result
                    u, verr = (None, err) if raw is None else self._validated(raw, x)
                    out.append(NominalOutcome(slot, start_instant, started, finished, u,
                                              err.splitlines()[0] if err else verr))
                    w.state, w.job, w.result = "idle", None, None
                    self.in_flight -= 1
                continue
            # a replacement: starting, then warming up on the first state
            try:
                message = w.receive()
            except (EOFError, OSError):
                self._replace(i, f"{_death(w.proc.exitcode)} while it started")
                continue
            limit = PROCESS_START_TIMEOUT if w.state == "starting" else self.warmup_timeout
            if message is None:
                if time.monotonic() - w.since > limit:
                    w.proc.kill()
                    self._replace(i, f"did not {'start' if w.state == 'starting' else 'warm up'}"
                                     f" within {limit:g} s")
                continue
            if w.state == "starting" and self._warm_state is not None:
                w.state, w.since = "warming", time.monotonic()
                w.send(self._warm_state.copy())
            else:
                w.state = "idle"
        out.sort(key=lambda o: o.start_instant)
        return out

    def close(self) -> None:
        for i, w in enumerate(self._workers):
            if isinstance(w, _Spawning):
                w.thread.join(PROCESS_START_TIMEOUT)
                if w.worker is None:
                    continue
                self._workers[i] = w = w.worker
            if w.state != "closed":
                w.stop()
        deadline = time.monotonic() + 1.0
        for w in self._workers:
            if isinstance(w, _Worker):
                w.reap(deadline)


def make_stage(executor: str, nominal: Callable[[FloatArray], Any], n_u: int, *,
               workers: int = 1, compute_time: ComputeTime | None = None,
               rng: np.random.Generator | None = None,
               time_limit: float | None = NOMINAL_TIME_LIMIT,
               max_restarts: int = MAX_WORKER_RESTARTS,
               warmup_timeout: float = WARMUP_TIMEOUT,
               reentrant: bool = False) -> NominalStage:
    """The slow stage for ``executor`` in :data:`EXECUTORS`.

    ``time_limit`` bounds each call of the simulated executor (:class:`TimeLimitedCall`);
    ``max_restarts`` and ``warmup_timeout`` are for the process executor's workers;
    ``reentrant`` lets the thread executor's workers enter the nominal at the same time
    (default: one at a time).
    """
    if executor == "simulated":
        return _SimulatedStage(nominal, n_u, workers, compute_time,
                               rng if rng is not None else np.random.default_rng(),
                               time_limit)
    if compute_time is not None:
        raise InvalidInputError(
            "a simulated compute time needs the virtual clock (executor='simulated'); with "
            f"executor={executor!r} compute times are measured")
    if executor == "thread":
        return _ThreadStage(nominal, n_u, workers, reentrant)
    if executor == "process":
        return _ProcessStage(nominal, n_u, workers, max_restarts=max_restarts,
                             warmup_timeout=warmup_timeout)
    raise InvalidInputError(f"executor must be one of {EXECUTORS}, got {executor!r}")

