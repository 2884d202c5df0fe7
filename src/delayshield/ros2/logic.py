"""The shield node's logic as a plain object: measurements and proposals in, one tick per instant.

:class:`ShieldLogic` is what the node's timer callback calls (rclpy's pattern: the executor
owns the loop, the node supplies one callback, the logic lives in an object testable without
ROS). It keeps the latest measured state and signal with their stamps and the proposals
that arrived since the last instant, and drives the runtime's fast stage
(:class:`~delayshield.runtime.FastStage`, which owns the actuator buffer, the proposal table,
the predictor, the filter and the backup chain):

* at instant ``k`` it releases slot ``k`` (the command published now: what was committed to
  the slot in time, else the certified backup chained for it, else the last value, flagged
  uncertified); nothing is applied on arrival;
* it takes the latest state; if that state belongs to an instant more than
  ``max_state_age`` before ``k`` (or there is none, or the signal is stale), it commits
  nothing: slot ``k + tau_s`` will release the backup chained for it, or the held value,
  flagged. A stale input leads to the safe action, never to a guess (Nav2's
  ``Source::sourceValid``);
* otherwise it brings the state to instant ``k`` over the inputs released since it was
  measured (the model, exactly as eq. 18 does over the committed ones), takes the freshest
  proposal for slot ``k + tau_s`` and lets the fast stage predict, filter and commit it.

Times are seconds on one clock (the node's ROS clock); a measurement's *instant* is the
sampling instant nearest its stamp.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from .._tracing import as_nonnegative_int, as_vector
from ..errors import InvalidInputError, ShieldInfeasible
from ..runtime.actuator import Release
from ..runtime.clock import Clock
from ..runtime.fast import Commit, FastStage, FastStageBase
from ..shield import CompiledFilter, Shield
from ..system import DiscreteSystem

__all__ = ["TICK_STATUSES", "ShieldLogic", "ShieldSettings", "Tick"]

FloatArray = NDArray[np.float64]

TICK_STATUSES: tuple[str, ...] = ("committed", "overrun", "infeasible", "no_state",
                                  "stale_state", "future_state", "no_signal", "stale_signal")
"""What a tick did with slot ``k + tau_s``: committed it (``"committed"``); the commit came
after the slot's release time and was refused (``"overrun"``); the shield found no
permissive input and its policy is ``on_infeasible="raise"`` (``"infeasible"``, see
:attr:`ShieldLogic.last_error`); or it committed nothing because the state or the signal was
missing, too old, or stamped after the instant."""

_HISTORY = 32  # released inputs and signal measurements kept (instants)


def _seconds(value: Any, name: str, *, allow_none: bool = False) -> float | None:
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) or not (
            math.isfinite(float(value)) and float(value) > 0):
        raise InvalidInputError(f"{name} must be a positive number of seconds, got {value!r}")
    return float(value)


@dataclass(frozen=True, kw_only=True)
class ShieldSettings:
    """Settings of the shield node (its ROS parameters, see :class:`ShieldNode`).

    Parameters
    ----------
    period : float
        Sampling period ``T`` in seconds.
    shield_delay : int
        ``tau_s >= 1``: the tick of instant ``k`` commits slot ``k + tau_s``.
    backup_chain : int
        Certified backups chained with each commit.
    max_state_age : float, optional
        The oldest state (seconds before the instant, rounded to instants) the fast stage
        uses; default one period.
    max_signal_age : float, optional
        The same for the exogenous signal; default one period.
    max_plan : int
        The longest plan accepted in one proposal message (rows).
    """

    period: float
    shield_delay: int = 1
    backup_chain: int = 1
    max_state_age: float | None = None
    max_signal_age: float | None = None
    max_plan: int = 1000

    def __post_init__(self) -> None:
        _seconds(self.period, "period")
        as_nonnegative_int(self.shield_delay, "shield_delay", allow_zero=False)
        as_nonnegative_int(self.backup_chain, "backup_chain")
        as_nonnegative_int(self.max_plan, "max_plan", allow_zero=False)
        _seconds(self.max_state_age, "max_state_age", allow_none=True)
        _seconds(self.max_signal_age, "max_signal_age", allow_none=True)

    def _slots(self, age: float | None) -> int:
        return 1 if age is None else math.floor(age / self.period + 1e-9)

    @property
    def max_state_instants(self) -> int:
        """``max_state_age`` in whole periods."""
        return self._slots(self.max_state_age)

    @property
    def max_signal_instants(self) -> int:
        """``max_signal_age`` in whole periods."""
        return self._slots(self.max_signal_age)


@dataclass(frozen=True, slots=True)
class Tick:
    """One sampling instant of the shield node.

    Attributes
    ----------
    instant : int
        ``k``.
    time : float
        The instant's scheduled time ``t0 + k T``.
    now : float
        When the tick ran (``now - time`` is its lateness).
    release : Release
        Slot ``k``: the command published now.
    missed : int
        Slots before ``k`` released without being published (the tick came more than a
        period late).
    status : str
        One of :data:`TICK_STATUSES`.
    commit : Commit or None
        What the fast stage committed to slot ``k + tau_s`` (None when nothing was).
    state_age : float
        ``time`` minus the stamp of the latest state (seconds; NaN with none).
    state_instant : int
        The instant the state used belongs to (``-1`` with none).
    signal_age : float
        The same for the signal (NaN without one).
    proposal_source : str
        ``"fresh"`` (a proposal for the slot), ``"plan"`` (a later row of a plan),
        ``"held"``, ``"backup_policy"``, or ``"none"`` when nothing was committed.
    proposal_age : int
        Instants since the proposal used arrived (``-1``: none).
    latency : float
        Wall time of the tick's fast stage (bring the state up, select, predict, filter,
        commit, chain), seconds.
    """

    instant: int
    time: float
    now: float
    release: Release
    missed: int
    status: str
    commit: Commit | None
    state_age: float
    state_instant: int
    signal_age: float
    proposal_source: str
    proposal_age: int
    latency: float

    @property
    def lateness(self) -> float:
        return self.now - self.time


@dataclass
class _Counts:
    states: int = 0
    states_rejected: int = 0
    signals: int = 0
    signals_rejected: int = 0
    proposals: int = 0
    proposals_rejected: int = 0
    proposal_rows_late: int = 0
    ticks: int = 0
    missed_releases: int = 0
    uncertified_releases: int = 0
    statuses: dict[str, int] = field(default_factory=lambda: dict.fromkeys(TICK_STATUSES, 0))


class ShieldLogic:
    """The safety filter between a planner and a robot, one :meth:`tick` per instant.

    Parameters
    ----------
    stage : FastStage or NativeFastStage
        The runtime's fast stage (not reset yet), in Python or as one native call; its
        period, ``tau_s`` and backup chain must be the settings'. :meth:`create` builds one.
    settings : ShieldSettings
    record : int
        Ticks kept in the attribute ``ticks`` (the oldest are dropped; the counts are kept
        whole).

    Examples
    --------
    The unicycle, a planner turning left and a robot simulated by hand, on a virtual clock:

    >>> from delayshield import Shield
    >>> from delayshield.ros2 import ShieldLogic, ShieldSettings
    >>> from delayshield.runtime import VirtualClock
    >>> from delayshield.systems import unicycle
    >>> system = unicycle.make_system()
    >>> logic = ShieldLogic.create(system, Shield([unicycle.make_barrier(system)]),
    ...                            ShieldSettings(period=0.05), clock=VirtualClock())
    >>> x = unicycle.X0.copy()
    >>> logic.on_state(x, stamp=0.0)
    True
    >>> for k in range(40):
    ...     now = 0.05 * k
    ...     tick = logic.tick(now)
    ...     _ = logic.on_proposal(tick.instant + 2, [[1.0]])   # for the next open slot
    ...     x = system.step(x, tick.release.u)                 # the robot applies slot k
    ...     _ = logic.on_state(x, stamp=now + 0.01)
    >>> tick.status, tick.release.source, tick.release.certified, tick.proposal_source
    ('committed', 'committed', True, 'fresh')
    """

    def __init__(self, stage: FastStageBase, settings: ShieldSettings, *,
                 record: int = 100_000) -> None:
        if not isinstance(stage, FastStageBase):
            raise InvalidInputError(f"stage must be a FastStage, got {type(stage).__name__}")
        if not isinstance(settings, ShieldSettings):
            raise InvalidInputError(f"settings must be ShieldSettings, got "
                                    f"{type(settings).__name__}")
        if (stage.period, stage.tau_s, stage.backup_chain) != (
                float(settings.period), int(settings.shield_delay), int(settings.backup_chain)):
            raise InvalidInputError(
                f"the stage runs at T = {stage.period}, tau_s = {stage.tau_s}, backup chain "
                f"{stage.backup_chain}; the settings say {settings.period}, "
                f"{settings.shield_delay}, {settings.backup_chain}")
        self.system: DiscreteSystem = stage.system
        self.fast = stage
        self.settings = settings
        self.ticks: deque[Tick] = deque(maxlen=as_nonnegative_int(record, "record",
                                                                  allow_zero=False))
        self.counts = _Counts()
        self.t0: float | None = None
        self._next = 0  # the next instant
        self._state: tuple[float, FloatArray] | None = None
        self._history = max(_HISTORY, settings.max_state_instants + 2,
                            settings.max_signal_instants + 2)
        self._signals: deque[tuple[float, FloatArray]] = deque(maxlen=self._history)
        self._released: dict[int, FloatArray] = {}
        self._pending: list[tuple[int | None, FloatArray]] = []
        self.last_error: str | None = None
        """The last infeasibility the fast stage reported (one line), if any."""
        self.perf: Callable[[], float] = time.perf_counter

    @classmethod
    def create(cls, system: DiscreteSystem, shield: Shield | CompiledFilter,
               settings: ShieldSettings, *, fallback: Callable[[Any], Any] | None = None,
               clock: Clock | None = None,
               fast_stage: Literal["auto", "native", "python"] = "auto",
               **kw: Any) -> ShieldLogic:
        """The logic on a new fast stage of ``system`` and ``shield`` with the settings'
        period, ``tau_s`` and backup chain.

        Parameters
        ----------
        clock : Clock, optional
            The clock the commits are timed on (the one :meth:`tick` is given times of).
        fast_stage : {"auto", "native", "python"}
            As ``fast_stage`` of :class:`~delayshield.runtime.core.RuntimeConfig`: one
            native call per instant
            (:class:`~delayshield.runtime.native_stage.NativeFastStage`) when the shield
            is compiled and the fallback is symbolic (``"auto"``), required
            (``"native"``), or the Python stage.
        **kw
            Passed to the stage (``compute_time``, ``rng`` on a virtual clock).
        """
        common: dict[str, Any] = dict(
            period=settings.period, shield_delay=settings.shield_delay,
            backup_chain=settings.backup_chain, fallback=fallback, clock=clock, **kw)
        if fast_stage not in ("auto", "native", "python"):
            raise InvalidInputError(f"fast_stage must be auto, native or python, got "
                                    f"{fast_stage!r}")
        if fast_stage != "python":
            from ..runtime.native_stage import NativeFastStage, native_stage_problem

            want = fast_stage == "native"
            problem = ("the shield is not compiled" if not isinstance(shield, CompiledFilter)
                       else native_stage_problem(shield, fallback, system, trace=want))
            if problem is None:
                return cls(NativeFastStage(system, shield, trace=want, **common), settings)
            if want:
                raise InvalidInputError(f"fast_stage='native' is not possible: {problem}")
        return cls(FastStage(system, shield, **common), settings)

    # ------------------------------------------------------------------ time base
    @property
    def started(self) -> bool:
        """Whether the first tick with a state has run (slot 0 was released at ``t0``)."""
        return self.t0 is not None

    @property
    def next_instant(self) -> int:
        return self._next

    def time_of(self, instant: int) -> float:
        """The scheduled time ``t0 + k T`` of an instant (its slot's release time)."""
        if self.t0 is None:
            raise InvalidInputError("the shield has not started (no state yet)")
        return self.t0 + instant * self.settings.period

    def instant_of(self, t: float) -> int:
        """The sampling instant nearest the time ``t``."""
        if self.t0 is None:
            raise InvalidInputError("the shield has not started (no state yet)")
        return round((t - self.t0) / self.settings.period)

    # ------------------------------------------------------------------ inputs
    @property
    def n_state(self) -> int:
        """The number of entries of a measured state, the plant's ``n_plant`` (with a
        signal, the signal arrives on its own)."""
        return self.system.n_plant

    def on_state(self, x: Any, stamp: float) -> bool:
        """A measured state (the plant's, without the signal) with its measurement time.

        Returns False (and counts it) for a malformed or non-finite state, or one older
        than the latest.
        """
        try:
            xv = as_vector(x, self.n_state, "state")
        except InvalidInputError:
            self.counts.states_rejected += 1
            return False
        if self._state is not None and stamp < self._state[0]:
            self.counts.states_rejected += 1
            return False
        self._state = (float(stamp), xv)
        self.counts.states += 1
        return True

    def on_signal(self, p: Any, stamp: float) -> bool:
        """A measured exogenous signal ``p`` with its measurement time (systems built by
        :meth:`~delayshield.system.DiscreteSystem.with_signal`)."""
        if self.system.n_p == 0:
            self.counts.signals_rejected += 1
            return False
        try:
            pv = as_vector(p, self.system.n_p, "signal")
        except InvalidInputError:
            self.counts.signals_rejected += 1
            return False
        if self._signals and stamp < self._signals[-1][0]:
            self.counts.signals_rejected += 1
            return False
        self._signals.append((float(stamp), pv))
        self.counts.signals += 1
        return True

    def on_proposal(self, slot: int | None, plan: Any) -> bool:
        """A proposal for ``slot`` (one input) or a plan for ``slot, slot + 1, ...``
        (``(N, n_u)`` rows); ``slot=None``: for the first slot still open at the next
        instant (a planner that does not stamp its commands, such as a Nav2 controller on
        ``cmd_vel``).

        It is handed to the fast stage's proposal table at the next :meth:`tick`, as a
        computation started at the instant before (the latest arrival wins a slot; rows for
        slots whose commit has run are dropped and counted).

        Returns
        -------
        bool
            False (counted) before the start or for a malformed proposal.
        """
        n_u = self.system.n_u
        arr = np.asarray(plan, dtype=float)
        if arr.ndim == 1:
            arr = arr.reshape(1, -1)
        if (arr.ndim != 2 or arr.shape[1] != n_u or arr.shape[0] < 1
                or arr.shape[0] > self.settings.max_plan or not np.all(np.isfinite(arr))
                or isinstance(slot, bool)
                or not (slot is None or isinstance(slot, (int, np.integer)))):
            self.counts.proposals_rejected += 1
            return False
        self.counts.proposals += 1
        if not self.started:
            self.counts.proposal_rows_late += arr.shape[0]
            return False
        self._pending.append((None if slot is None else int(slot), arr.copy()))
        return True

    def _offer_pending(self, k: int) -> None:
        """The proposals that arrived since instant ``k - 1``, newest first: the stage keeps
        the first offer per slot among computations of the same start instant."""
        stage = self.fast
        open_slot = k + self.settings.shield_delay  # slot k + tau_s commits next
        for slot, arr in reversed(self._pending):
            start = open_slot if slot is None else slot
            late = min(max(open_slot - start, 0), arr.shape[0])
            self.counts.proposal_rows_late += late
            if late < arr.shape[0]:
                stage.offer(start, arr, start=k - 1)
        self._pending.clear()

    # ------------------------------------------------------------------ one instant
    def _signal_at(self, m: int) -> tuple[FloatArray | None, str, float]:
        """The signal at instant ``m`` from the newest measurement not after it."""
        if self.system.n_p == 0:
            return np.zeros(0), "", math.nan
        if not self._signals:
            return None, "no_signal", math.nan
        for stamp, p in reversed(self._signals):
            m_p = self.instant_of(stamp)
            if m_p <= m:
                if m - m_p > self.settings.max_signal_instants:
                    return None, "stale_signal", self.time_of(m) - stamp
                signal = self.system.signal
                assert signal is not None
                return signal.predict(p, m - m_p), "", self.time_of(m) - stamp
        return None, "no_signal", math.nan

    def _state_now(self, k: int) -> tuple[FloatArray | None, str, float, int, float]:
        """``(z(k), status, state age, state instant, signal age)``."""
        if self._state is None:
            return None, "no_state", math.nan, -1, math.nan
        stamp, x = self._state
        m = self.instant_of(stamp)
        age = self.time_of(k) - stamp
        if m > k:
            return None, "future_state", age, m, math.nan
        if k - m > self.settings.max_state_instants:
            return None, "stale_state", age, m, math.nan
        m = max(m, 0)  # before slot 0 the robot held still (it had no command)
        p, problem, p_age = self._signal_at(m)
        if p is None:
            return None, problem, age, m, p_age
        z = np.concatenate([x, p]) if self.system.n_p else x
        for s in range(m, k):  # eq. 18 over the inputs released since the measurement
            z = self.fast.model_step(z, self._released[s])
        return z, "committed", age, m, p_age

    def _start(self, now: float) -> bool:
        assert self._state is not None
        if now - self._state[0] > (self.settings.max_state_instants + 0.5) * \
                self.settings.period:
            return False  # too old to start from
        self.t0 = float(now)
        z0 = self._state_now(0)[0]
        if z0 is None:
            self.t0 = None
            return False
        stage = self.fast
        n_u = self.system.n_u
        try:
            # Step 2 filters the fallback's inputs, else zero
            stage.reset(z0, nominal=None if stage.fallback is not None
                        else (lambda _x: np.zeros(n_u)))
        except Exception:
            self.t0 = None  # not started: the next tick tries again
            raise
        stage.start(self.t0)
        return True

    def tick(self, now: float) -> Tick | None:
        """Run the sampling instant due at ``now``: release, then commit.

        The first call with a usable state starts the shield: ``t0 = now``, Step 2 at that
        state (:meth:`~delayshield.runtime.fast.FastStageBase.reset`) and instant 0. Before
        that it returns None (nothing is released: the robot holds still). A tick that
        comes more than a period late releases the slots it missed without publishing them
        and runs the instant due now.
        Under the shield's ``on_infeasible="raise"`` an instant without a permissive input
        commits nothing (status ``"infeasible"``): its slot releases the certified backup
        chained for it, or the held value, flagged.

        Raises
        ------
        UnsafeInitialStateError
            At the start, when the state is outside ``C_hat`` (the shield does not start;
            the next tick tries again).
        ShieldInfeasible
            At the start, when Step 2 finds no permissive input (``"raise"``).
        """
        T = self.settings.period
        stage = self.fast
        if stage.clock.virtual:
            stage.clock.sleep_until(now)
        if self.t0 is None and (self._state is None or not self._start(now)):
            return None
        assert self.t0 is not None
        k = max(self._next, math.floor((now - self.t0) / T + 1e-6))
        missed = k - self._next
        for s in range(self._next, k):
            self._remember(s, stage.release(s))
        release = stage.release(k)
        self._remember(k, release)
        self._next = k + 1
        self.counts.ticks += 1
        self.counts.missed_releases += missed
        self.counts.uncertified_releases += int(not release.certified)

        f0 = self.perf()
        self._offer_pending(k)
        z, status, age, m, p_age = self._state_now(k)
        commit = None
        if z is not None:
            try:
                commit = stage.step(k, z, started=f0)
            except ShieldInfeasible as exc:  # the slot releases its backup (or is held)
                self.last_error = f"instant {k}: {str(exc).splitlines()[0]}"
                status = "infeasible"
            else:
                status = "committed" if commit.accepted else "overrun"
        latency = self.perf() - f0
        self.counts.statuses[status] += 1
        tick = Tick(instant=k, time=self.time_of(k), now=float(now), release=release,
                    missed=missed, status=status, commit=commit, state_age=age,
                    state_instant=m, signal_age=p_age,
                    proposal_source=commit.source if commit is not None else "none",
                    proposal_age=commit.age if commit is not None else -1, latency=latency)
        self.ticks.append(tick)
        return tick

    def _remember(self, slot: int, release: Release) -> None:
        self._released[slot] = release.u
        self._released.pop(slot - self._history, None)

    # ------------------------------------------------------------------ reporting
    def summary(self) -> dict[str, Any]:
        """Counts and state ages of the run so far (JSON-ready)."""
        c = self.counts
        ages = np.array([t.state_age for t in self.ticks], dtype=float)
        ages = ages[np.isfinite(ages)]
        latency = np.array([t.latency for t in self.ticks], dtype=float)
        lateness = np.array([t.lateness for t in self.ticks], dtype=float)

        def q(v: FloatArray, p: float) -> float | None:
            return float(np.quantile(v, p)) if v.size else None

        return {
            "instants": c.ticks, "missed_releases": c.missed_releases,
            "uncertified_releases": c.uncertified_releases,
            "tick_status": dict(c.statuses),
            "states_received": c.states, "states_rejected": c.states_rejected,
            "signals_received": c.signals, "signals_rejected": c.signals_rejected,
            "proposals_received": c.proposals, "proposals_rejected": c.proposals_rejected,
            "proposal_rows_late": c.proposal_rows_late,
            "state_age": {"p50": q(ages, 0.5), "p99": q(ages, 0.99),
                          "max": float(ages.max()) if ages.size else None},
            "tick_latency": {"p50": q(latency, 0.5), "p99": q(latency, 0.99)},
            "tick_lateness": {"p50": q(lateness, 0.5), "p99": q(lateness, 0.99),
                              "max": float(lateness.max()) if lateness.size else None},
        }
