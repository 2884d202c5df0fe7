"""The native real-time loop: the fast stage in a C thread at absolute deadlines.

:class:`NativeLoop` runs the native fast stage (``ds_fast_*``) in a POSIX thread that wakes
at ``t0 + k T`` (``clock_nanosleep``, ``TIMER_ABSTIME``, ``CLOCK_MONOTONIC``), outside the
interpreter lock. Python (the plant adapter, a ROS callback, the slow stage) feeds it
through single-writer buffers: :meth:`~NativeLoop.write_state` (the latest measured state
and its time stamp) and :meth:`~NativeLoop.offer` (proposals); the thread releases one slot
per instant (apply-on-release: the command is published and an optional C actuator
callback is called in the thread, at the instant) and pushes one :class:`LoopRecord` per
instant into a ring that :meth:`~NativeLoop.read` drains. A state measured more than one
period before the deadline (or none) is stale: the thread makes no commit, so the slot
``k + tau_s`` releases its certified backup or, with the chain exhausted, holds the last
value flagged uncertified; it never predicts from a stale state.

Real-time scheduling (``SCHED_FIFO``) and memory locking (``mlockall(MCL_CURRENT)``) are
asked for when ``realtime`` / ``lock_memory`` are set and reported (:meth:`~NativeLoop.info`),
never required. The stepped mode (``stepped=True``) replaces the clock by
:meth:`~NativeLoop.advance` (virtual time, tests): the same thread and the same code.

:meth:`Runtime.run <delayshield.runtime.core.Runtime.run>` drives it for
``RuntimeConfig(loop="native")``: on the virtual clock it steps the loop and gives the
telemetry of the Python fast stage bit for bit; on the real clock the plant adapter applies
each released input in slot order from the ring (for a simulated plant that is exact; for
hardware, put the actuator in the C callback, ``ds_loop_set_apply``, or let the thread
simulate the model, :meth:`NativeLoop.simulate_plant`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .._tracing import as_vector
from ..controller import InitialInputs
from ..errors import InvalidInputError, ShieldInfeasible
from ..native.fast import LoopCall
from ..native.fast_layout import PROPOSAL_SOURCES, RELEASE_SOURCES
from ..native.status import Status, describe
from .actuator import Release
from .fast import Commit
from .native_stage import NativeFastStage
from .trace import FastTrace, ReplayResult

__all__ = ["LoopRecord", "NativeLoop", "replay_loop"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class LoopRecord:
    """One instant of the native loop.

    Attributes
    ----------
    instant : int
    lateness : float
        Wake-up time minus the deadline ``t0 + k T`` (seconds).
    state_age : float
        Deadline minus the time stamp of the state used (``inf``: none yet).
    stale : bool
        The state was older than one period (or missing): no commit this instant.
    state : (n_x,) ndarray
        The state read (NaN when none).
    release : Release
        What slot ``k`` released.
    commit : Commit or None
        The fast stage's commit (None when ``stale``).
    planned : (loop_plan, n_u) ndarray
        The inputs slots ``k + tau_s, ...`` will release as things stand.
    stopped : bool
        The loop stopped after this instant (a step failed: ``step_status``).
    step_status : int
    step_x_predicted, step_u_nominal : (n_x,), (n_u,) ndarray
        The step's prediction and proposal (also when it failed; NaN when stale).
    """

    instant: int
    lateness: float
    state_age: float
    stale: bool
    state: FloatArray
    release: Release
    commit: Commit | None
    planned: FloatArray
    stopped: bool
    step_status: int
    step_x_predicted: FloatArray
    step_u_nominal: FloatArray

    def step_commit(self, tau_s: int) -> Commit:
        """The commit, or for a stale instant the record of no commit (source
        ``"stale_state"``, NaN input, uncertified, not an overrun)."""
        if self.commit is not None:
            return self.commit
        n_x, n_u = self.state.size, self.release.u.size
        nan_x, nan_u = np.full(n_x, np.nan), np.full(n_u, np.nan)
        return Commit(instant=self.instant, slot=self.instant + tau_s, x_predicted=nan_x,
                      u_nominal=nan_u, u=nan_u.copy(), source="stale_state", age=-1,
                      modified=False, certified=False, psi=math.nan, accepted=False,
                      at=math.nan, duration=0.0, latency=0.0, chain=0, chain_latency=0.0)


class NativeLoop:
    """The fast stage of ``stage``'s library in a C thread (see the module documentation).

    Parameters
    ----------
    stage : NativeFastStage
        Built with ``loop=True`` (its library holds the loop); it supplies the settings and
        Step 2 (:meth:`load`). The loop has a capsule of its own.
    steps : int
        Instants to run (0: until :meth:`stop`).
    stepped : bool
        Wait for :meth:`advance` instead of the clock.
    realtime : bool
        Ask for ``SCHED_FIFO`` at ``priority``.
    lock_memory : bool
        Ask for ``mlockall(MCL_CURRENT)`` (the whole process's current pages).
    start_delay : float, optional
        Seconds from :meth:`start` to ``t0`` (default two periods).
    """

    def __init__(self, stage: NativeFastStage, *, steps: int = 0, stepped: bool = False,
                 realtime: bool = True, priority: int = 80, lock_memory: bool = False,
                 start_delay: float | None = None) -> None:
        if not isinstance(stage, NativeFastStage):
            raise InvalidInputError("NativeLoop needs a NativeFastStage built with loop=True")
        if stage.spec.fast is None or not stage.spec.fast.loop:
            raise InvalidInputError("the stage's library has no loop: build it with loop=True")
        self.stage = stage
        self.period = stage.period
        self.tau_s = stage.tau_s
        self.stepped = bool(stepped)
        self.call = LoopCall(stage.call, period=stage.period, steps=int(steps),
                             stepped=self.stepped, realtime=realtime, priority=priority,
                             lock_memory=lock_memory,
                             start_delay=2 * stage.period if start_delay is None
                             else float(start_delay))
        n_u = stage.system.n_u
        lay, rel, rec = self.call.loop_layout, self.call.release_layout, self.call.record
        self._n_u = n_u
        self._lay, self._rel, self._rec = lay, rel, rec
        self._plan_rows = stage.spec.fast.loop_plan
        self.t0: float | None = None

    # -- set-up ---------------------------------------------------------------------------
    def load(self, init: InitialInputs) -> None:
        """Load Step 2's answer (``stage.reset(x0)`` computes it) into the loop."""
        status = self.call.load(self.period, *self.stage.chain_of(init))
        if status != Status.PASS:
            raise InvalidInputError(f"ds_fast_load failed: {describe(status)}")

    def start(self, t0: float | None = None) -> float:
        """Start the thread; ``t0`` default: now plus ``start_delay`` (``CLOCK_MONOTONIC``,
        the clock of :class:`~delayshield.runtime.RealClock`)."""
        status = self.call.start(t0)
        if status != Status.PASS:
            raise InvalidInputError(f"the loop did not start: {describe(status)} (load Step "
                                    "2 first; start once)")
        self.t0 = float(self.call.info()["t0"])  # type: ignore[arg-type]
        return self.t0

    def simulate_plant(self, x0: Any) -> None:
        """Let the thread simulate the plant with the model (before :meth:`start`): each
        release steps ``x <- f(x, u)`` in the thread and writes the state slot at once, so
        the loop runs closed without Python (benchmarks, hardware-in-the-loop tests). Do not
        call :meth:`write_state` then."""
        if self.call.set_model_plant(as_vector(x0, self.stage.system.n_x, "x0")) != 0:
            raise InvalidInputError("simulate_plant must come before start()")

    def stop(self) -> None:
        """Ask the thread to stop and join it (within about 20 ms)."""
        self.call.stop()

    def close(self) -> None:
        """Stop the thread and free the loop."""
        self.call.close()

    def info(self) -> dict[str, Any]:
        """Whether the thread runs, why it stopped, ``sched_fifo`` and ``memory_locked``
        (granted or not), instants run, records ``dropped`` (ring full) and offers
        ``rejected`` (inbox full)."""
        return self.call.info()

    # -- the single-writer inputs -------------------------------------------------------
    def write_state(self, x: Any, stamp: float) -> None:
        """The latest measured state and its measurement time (one writer)."""
        self.call.write_state(as_vector(x, self.stage.system.n_x, "x"), stamp)

    def offer(self, slot: int, plan: Any, *, start: int) -> bool:
        """Queue a proposal or plan (one writer); False when the inbox was full."""
        return self.call.offer(int(slot), int(start), self.stage._plan_of(plan))

    def advance(self, k: int, now: float, duration: float = -1.0) -> None:
        """Stepped mode: run instant ``k`` at clock time ``now`` with fast-stage duration
        ``duration`` (``< 0``: measured); returns when it is done."""
        if self.call.advance(k, now, duration) != Status.PASS:
            raise InvalidInputError(f"instant {k} cannot run now (stepped loop, instants in "
                                    "order, while the loop runs)")

    # -- the outputs --------------------------------------------------------------------
    def command(self) -> Release | None:
        """The latest released command."""
        rel = self.call.command()
        if rel is None:
            return None
        return _release(rel, self.stage.call.release_layout)

    def read(self) -> list[LoopRecord]:
        """The records pushed since the last read, in instant order."""
        rows = self.call.read()
        lay, rec, n_u = self._lay, self._rec, self._n_u
        out = []
        for row in rows:
            flags = int(row[lay["flags"].start])
            status = int(row[lay["step_status"].start])
            release = _release(row, self._rel)
            commit = None
            k = release.slot
            if flags & 1 and status == Status.PASS:
                commit = Commit(
                    instant=k, slot=k + self.tau_s, x_predicted=row[rec["x_predicted"]].copy(),
                    u_nominal=row[rec["u_nominal"]].copy(), u=row[rec["u"]].copy(),
                    source=PROPOSAL_SOURCES[int(row[rec["source"].start])],  # type: ignore
                    age=int(row[rec["age"].start]), modified=bool(row[rec["modified"].start]),
                    certified=bool(row[rec["certified"].start]),
                    psi=float(row[rec["psi"].start]),
                    accepted=bool(row[rec["accepted"].start]), at=float(row[rec["at"].start]),
                    duration=float(row[rec["duration"].start]),
                    latency=float(row[rec["latency"].start]), chain=int(row[rec["chain"].start]),
                    chain_latency=float(row[rec["chain_latency"].start]))
            out.append(LoopRecord(
                instant=k, lateness=float(row[lay["lateness"].start]),
                state_age=float(row[lay["state_age"].start]), stale=bool(flags & 2),
                state=row[lay["state"]].copy(), release=release, commit=commit,
                planned=row[lay["planned"]].reshape(self._plan_rows, n_u).copy(),
                stopped=bool(flags & 4), step_status=status,
                step_x_predicted=row[rec["x_predicted"]].copy(),
                step_u_nominal=row[rec["u_nominal"]].copy()))
        return out

    def failure(self, rec: LoopRecord) -> Exception:
        """The exception of the step that stopped the loop (the one the Python fast stage
        raises for the same failure: :class:`~delayshield.errors.ShieldInfeasible` with the
        shield's message when no permissive input existed)."""
        if rec.step_status == Status.INFEASIBLE:
            try:
                self.stage.filter(rec.step_x_predicted, rec.step_u_nominal)
            except ShieldInfeasible as exc:
                return exc
        return InvalidInputError(f"the native loop stopped at instant {rec.instant}: "
                                 f"{describe(rec.step_status)}")

    def __enter__(self) -> NativeLoop:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _release(row: FloatArray, r: dict[str, slice]) -> Release:
    return Release(int(row[r["slot"].start]), row[r["u"]].copy(),
                   RELEASE_SOURCES[int(row[r["source"].start])],  # type: ignore[arg-type]
                   bool(row[r["certified"].start]))


def replay_loop(loop: NativeLoop, trace: FastTrace) -> ReplayResult:
    """Replay ``trace`` through a stepped :class:`NativeLoop` (not yet started): each
    instant's state is written with its recorded clock time as stamp, its proposals are
    queued, and the thread runs the instant at the recorded time and duration."""
    if not loop.stepped:
        raise InvalidInputError("replay_loop needs a stepped loop (stepped=True)")
    loop.load(trace.initial())
    loop.start(trace.t0)
    releases, commits = [], []
    for k, offers in enumerate(trace.offers()):
        now = float(trace.now[k])
        loop.write_state(trace.states[k], now)
        for slot, start, plan in offers:
            loop.offer(slot, plan, start=start)
        loop.advance(k, now, float(trace.duration[k]))
        (rec,) = loop.read()
        if rec.commit is None:
            raise InvalidInputError(f"instant {k}: no commit ({describe(rec.step_status)})")
        releases.append(rec.release)
        commits.append(rec.commit)
    loop.stop()
    return ReplayResult.of(releases, commits)
