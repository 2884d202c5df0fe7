"""The slow nominal stage: the user's controller run asynchronously on predicted states.

A computation is submitted at a sampling instant with the state predicted for the slot it
is meant for; its outcome (a *proposal* for that slot, or the exception it raised) becomes
available when it finishes. Three executors:

* ``"simulated"``: virtual time. The nominal is called at once (in the caller's thread) and
  its outcome is held back until the virtual clock reaches ``start + duration``, the
  duration drawn from a :class:`~delayshield.runtime.timing.ComputeTime` (or, without one,
  the call's measured wall time). Deterministic.
* ``"thread"``: daemon worker threads (a nominal that never answers does not keep the
  interpreter alive). NumPy/CasADi/IPOPT release the interpreter lock only partly; prefer
  ``"process"`` for heavy Python nominals.
* ``"process"``: worker processes (``spawn``); the nominal must pickle (lambdas and closures
  by value with cloudpickle) and is sent once per worker, not per call. Worker time stamps
  use ``CLOCK_MONOTONIC``, the real clock.
"""

from __future__ import annotations

import math
import multiprocessing
import queue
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
from ..errors import InvalidInputError
from .timing import ComputeTime

__all__ = ["EXECUTORS", "NominalOutcome", "NominalStage", "make_stage"]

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


def _one_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}".splitlines()[0][:300]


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
    """Base of the executors: submit, poll, close."""

    def __init__(self, nominal: Callable[[FloatArray], Any], n_u: int, workers: int) -> None:
        self.nominal = nominal
        self.n_u = n_u
        self.workers = workers
        self.in_flight = 0

    @property
    def busy(self) -> bool:
        """Every worker is computing."""
        return self.in_flight >= self.workers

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
                 compute_time: ComputeTime | None, rng: np.random.Generator) -> None:
        super().__init__(nominal, n_u, workers)
        self.compute_time = compute_time
        self.rng = rng
        self._pending: list[NominalOutcome] = []
        self._next_due = math.inf

    def submit(self, x_predicted: FloatArray, slot: int, start_instant: int,
               now: float) -> None:
        t0 = time.perf_counter()
        try:
            u, err = self._validated(self.nominal(x_predicted.copy()), x_predicted)
        except Exception as exc:
            u, err = None, _one_line(exc)
        measured = time.perf_counter() - t0
        duration = measured if self.compute_time is None else self.compute_time.sample(self.rng)
        if not duration >= 0.0:
            raise InvalidInputError(f"a compute time must be >= 0 seconds, got {duration!r}")
        self._pending.append(NominalOutcome(slot, start_instant, now, now + duration, u, err))
        self._next_due = min(self._next_due, now + duration)
        self.in_flight += 1

    def poll(self, now: float) -> list[NominalOutcome]:
        if now < self._next_due:  # nothing can have finished
            return []
        done = [o for o in self._pending if o.finished <= now]
        if done:
            self._pending = [o for o in self._pending if o.finished > now]
            self.in_flight -= len(done)
        self._next_due = min((o.finished for o in self._pending), default=math.inf)
        return done



class _ThreadStage(NominalStage):
    def __init__(self, nominal: Callable[[FloatArray], Any], n_u: int, workers: int) -> None:
        super().__init__(nominal, n_u, workers)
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
                u, err = self._validated(self.nominal(x), x)
            except Exception as exc:
                u, err = None, _one_line(exc)
            finished = time.monotonic()
            with self._lock:
                self._done.append(NominalOutcome(slot, start_instant, started, finished, u, err))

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


_WORKER_NOMINAL: Callable[[FloatArray], Any] | None = None


def _install(nominal: Callable[[FloatArray], Any]) -> None:
    global _WORKER_NOMINAL
    _WORKER_NOMINAL = nominal


def _call_installed(x: FloatArray) -> tuple[Any, str | None, float]:
    assert _WORKER_NOMINAL is not None
    try:
        raw = np.asarray(_WORKER_NOMINAL(x), dtype=float)
        err = None
    except Exception as exc:
        raw, err = None, _one_line(exc) + "\n" + traceback.format_exc(limit=3)
    return raw, err, time.monotonic()


PROCESS_START_TIMEOUT = 120.0
"""Seconds a worker process may take to start (imports, the nominal's set-up)."""

_SPAWN_HINT = (
    "with executor='process' the nominal is sent to worker processes started with "
    "multiprocessing's 'spawn' method: it must pickle (by the standard pickle, or by value "
    "with cloudpickle for lambdas and closures; what it holds must pickle too, e.g. no open "
    "solver handles or locks), and a script that starts the runtime must guard its entry point "
    "with `if __name__ == \"__main__\":`")


def _probe_worker(ctx: Any, nominal: Callable[[FloatArray], Any]) -> None:
    """Start one worker the way the pool will and check it comes up (a pool would restart
    a worker that dies at start-up forever: a script without the main guard, say)."""
    proc = ctx.Process(target=_install, args=(nominal,), daemon=True)
    try:
        proc.start()
    except Exception as exc:  # pickling the nominal failed in this process
        raise InvalidInputError(f"{_SPAWN_HINT}; starting a worker failed: "
                                f"{_one_line(exc)}") from exc
    proc.join(PROCESS_START_TIMEOUT)
    if proc.exitcode is None:
        proc.kill()
        raise InvalidInputError(f"a worker process did not start within "
                                f"{PROCESS_START_TIMEOUT:g} s; {_SPAWN_HINT}")
    if proc.exitcode != 0:
        raise InvalidInputError(f"a worker process failed to start (exit code "
                                f"{proc.exitcode}); {_SPAWN_HINT}")


class _ProcessStage(NominalStage):
    def __init__(self, nominal: Callable[[FloatArray], Any], n_u: int, workers: int) -> None:
        super().__init__(nominal, n_u, workers)
        ctx = multiprocessing.get_context("spawn")
        sent = portable(nominal)  # lambdas and closures by value (cloudpickle)
        _probe_worker(ctx, sent)
        self._pool = ctx.Pool(workers, initializer=_install, initargs=(sent,))
        self._running: list[tuple[Any, int, int, float, FloatArray]] = []
        # start the workers (imports, the nominal's set-up) before the loop does
        try:
            self._pool.apply_async(time.monotonic).get(timeout=PROCESS_START_TIMEOUT)
        except multiprocessing.TimeoutError:
            self._pool.terminate()
            raise InvalidInputError(
                f"the nominal's worker processes did not start within "
                f"{PROCESS_START_TIMEOUT:g} s") from None

    def submit(self, x_predicted: FloatArray, slot: int, start_instant: int,
               now: float) -> None:
        res = self._pool.apply_async(_call_installed, (x_predicted.copy(),))
        self._running.append((res, slot, start_instant, now, x_predicted.copy()))
        self.in_flight += 1

    def poll(self, now: float) -> list[NominalOutcome]:
        if not self._running:
            return []
        out: list[NominalOutcome] = []
        keep = []
        for item in self._running:
            res, slot, start_instant, started, x = item
            if res.ready():
                try:
                    raw, err, finished = res.get()
                except Exception as exc:  # the worker died, or the result did not pickle
                    raw, err, finished = None, _one_line(exc), time.monotonic()
                if finished <= now:
                    u, verr = (None, err) if raw is None else self._validated(raw, x)
                    out.append(NominalOutcome(slot, start_instant, started, finished, u,
                                              err.splitlines()[0] if err else verr))
                    continue
            keep.append(item)
        self._running = keep
        self.in_flight -= len(out)
        return out


    def close(self) -> None:
        self._pool.terminate()


def make_stage(executor: str, nominal: Callable[[FloatArray], Any], n_u: int, *,
               workers: int = 1, compute_time: ComputeTime | None = None,
               rng: np.random.Generator | None = None) -> NominalStage:
    """The slow stage for ``executor`` in :data:`EXECUTORS`."""
    if executor == "simulated":
        return _SimulatedStage(nominal, n_u, workers, compute_time,
                               rng if rng is not None else np.random.default_rng())
    if compute_time is not None:
        raise InvalidInputError(
            "a simulated compute time needs the virtual clock (executor='simulated'); with "
            f"executor={executor!r} compute times are measured")
    if executor == "thread":
        return _ThreadStage(nominal, n_u, workers)
    if executor == "process":
        return _ProcessStage(nominal, n_u, workers)
    raise InvalidInputError(f"executor must be one of {EXECUTORS}, got {executor!r}")

