"""A fast stage's inputs, recorded, and their replay through any fast stage.

A :class:`FastTrace` holds what a fast stage was given during a run: Step 2's answer, and
per instant the measured state, the clock time the step started at, the duration that
timed its commit and the proposals offered before it. :func:`replay` feeds it to a fresh
stage (the Python :class:`~delayshield.runtime.fast.FastStage`, the native one) on a
virtual clock and returns what the stage released and committed as arrays, so that one
recorded run can be compared across every implementation of the fast stage, bit for bit.
:meth:`FastTrace.to_text` writes the plain-text form the exported C fast stage's replay
program reads (every number as a C99 hexadecimal float: exact).

Examples
--------
>>> from delayshield.runtime import Fixed, Runtime, RuntimeConfig, SimulatedPlant
>>> from delayshield.runtime.trace import TraceRecorder, replay
>>> from delayshield.systems import unicycle
>>> system = unicycle.make_system()
>>> cfg = RuntimeConfig(period=0.05, nominal_delay=2, executor="simulated",
...                     nominal_compute_time=Fixed(0.07), fast_compute_time=Fixed(1e-4))
>>> rt = Runtime(system, unicycle.make_barrier(system), unicycle.nominal, cfg)
>>> rec = TraceRecorder()
>>> tel = rt.run(SimulatedPlant(system, unicycle.X0), 50, trace=rec)
>>> again = replay(rt.make_fast_stage(), rec.trace())
>>> bool((again.u_committed == tel.u_committed).all())
True
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from ..controller import InitialInputs
from ..errors import InvalidInputError
from .actuator import Release
from .clock import VirtualClock
from .fast import Commit
from .timing import Fixed

__all__ = ["RELEASE_SOURCES", "FastTrace", "ReplayResult", "TraceRecorder", "replay"]

FloatArray = NDArray[np.float64]
RELEASE_SOURCES: tuple[str, ...] = ("initial", "committed", "backup", "held")
"""Release sources in the order of their native codes."""


class _Stage(Protocol):
    tau_s: int
    backup_chain: int
    period: float

    def load(self, init: InitialInputs) -> None: ...

    def start(self, t0: float | None = None) -> float: ...

    def offer(self, slot: int, plan: Any, *, start: int) -> None: ...

    def release(self, k: int) -> Release: ...

    def step(self, k: int, x: Any, proposal: Any = None, *,
             started: float | None = None) -> Commit: ...


@dataclass(frozen=True, kw_only=True)
class FastTrace:
    """What a fast stage was given during one run.

    Attributes
    ----------
    period : float
    tau_s, backup_chain : int
    t0 : float
        The time origin (slot ``j`` is due at ``t0 + j T``).
    initial_inputs : (tau_s + backup_chain, n_u) ndarray
        Step 2's chain (slots first, then the backups).
    initial_certified : bool
        Step 2's slots were all certified.
    initial_backup_certified : (backup_chain,) bool ndarray
    held : (n_u,) ndarray
        The proposal held until one arrives (Step 2's nominal at the last slot's state).
    states : (n, n_x) ndarray
        ``x(k)`` given to each step.
    now : (n,) ndarray
        Clock time at the start of each step.
    duration : (n,) ndarray
        The duration that timed each commit.
    offer_instant, offer_slot, offer_start, offer_rows : (m,) int ndarray
        Per offered plan: the instant it was offered before the step of, its first slot,
        its computation's start instant and its number of entries.
    offer_inputs : (sum of offer_rows, n_u) ndarray
        The plans' entries, in order.
    """

    period: float
    tau_s: int
    backup_chain: int
    t0: float
    initial_inputs: FloatArray
    initial_certified: bool
    initial_backup_certified: NDArray[np.bool_]
    held: FloatArray
    states: FloatArray
    now: FloatArray
    duration: FloatArray
    offer_instant: NDArray[np.int64]
    offer_slot: NDArray[np.int64]
    offer_start: NDArray[np.int64]
    offer_rows: NDArray[np.int64]
    offer_inputs: FloatArray

    @property
    def steps(self) -> int:
        return int(self.states.shape[0])

    def initial(self) -> InitialInputs:
        """Step 2's answer in the form :meth:`FastStage.load` takes."""
        from ..shield import ShieldResult

        n = self.initial_inputs.shape[0]
        certs = [self.initial_certified] * self.tau_s + list(self.initial_backup_certified)
        results = []
        for i in range(n):
            u = self.initial_inputs[i].copy()
            uh = self.held.copy() if i == self.tau_s - 1 else u.copy()
            results.append(ShieldResult(u=u, u_nominal=uh, modified=False,
                                        certified=bool(certs[i]), feasible=True, psi=0.0,
                                        psi_values=np.zeros(1)))
        return InitialInputs(inputs=self.initial_inputs.copy(),
                             states=np.zeros((n + 1, self.states.shape[1])),
                             certified=bool(self.initial_certified), results=tuple(results))

    def offers(self) -> list[list[tuple[int, int, FloatArray]]]:
        """Per instant, the plans offered before its step: ``(slot, start, plan)``."""
        starts = np.concatenate([[0], np.cumsum(self.offer_rows)]).astype(int)
        out: list[list[tuple[int, int, FloatArray]]] = [[] for _ in range(self.steps)]
        for i in np.argsort(self.offer_instant, kind="stable"):
            out[int(self.offer_instant[i])].append(
                (int(self.offer_slot[i]), int(self.offer_start[i]),
                 self.offer_inputs[starts[i]:starts[i + 1]]))
        return out

    def save(self, path: str | Path) -> Path:
        """Write the trace as ``.npz``."""
        p = Path(path)
        arrays: dict[str, Any] = {name: np.asarray(getattr(self, name)) for name in self._FIELDS}
        np.savez(p, **arrays)
        return p

    @classmethod
    def load(cls, path: str | Path) -> FastTrace:
        """Read a trace written by :meth:`save`."""
        with np.load(Path(path), allow_pickle=False) as data:
            kw: dict[str, Any] = {name: data[name] for name in cls._FIELDS}
        for name in ("period", "t0"):
            kw[name] = float(kw[name])
        for name in ("tau_s", "backup_chain"):
            kw[name] = int(kw[name])
        kw["initial_certified"] = bool(kw["initial_certified"])
        return cls(**kw)

    def to_text(self) -> str:
        """The trace as the text the exported fast stage's replay program reads.

        Header ``n_x n_u tau_s backup_chain steps offers`` then ``period t0``, Step 2
        (``initial_certified``, then per chained input its certified flag and entries),
        the held proposal, then per step ``now duration x...`` followed by its offers
        (``slot start rows`` and the rows). Numbers as C99 hex floats (``%a``): exact.
        """
        n_x = self.states.shape[1]
        n_u = self.initial_inputs.shape[1]
        hx = float.hex
        lines = [f"{n_x} {n_u} {self.tau_s} {self.backup_chain} {self.steps} "
                 f"{self.offer_slot.size}", f"{hx(self.period)} {hx(self.t0)}",
                 f"{int(self.initial_certified)}"]
        certs = [self.initial_certified] * self.tau_s + list(self.initial_backup_certified)
        for i, row in enumerate(self.initial_inputs):
            lines.append(" ".join([str(int(certs[i]))] + [hx(float(v)) for v in row]))
        lines.append(" ".join(hx(float(v)) for v in self.held))
        for k, offers in enumerate(self.offers()):
            lines.append(" ".join([str(len(offers)), hx(float(self.now[k])),
                                   hx(float(self.duration[k]))]
                                  + [hx(float(v)) for v in self.states[k]]))
            for slot, start, plan in offers:
                lines.append(f"{slot} {start} {plan.shape[0]}")
                for row in plan:
                    lines.append(" ".join(hx(float(v)) for v in row))
        return "\n".join(lines) + "\n"

    _FIELDS = ("period", "tau_s", "backup_chain", "t0", "initial_inputs", "initial_certified",
               "initial_backup_certified", "held", "states", "now", "duration",
               "offer_instant", "offer_slot", "offer_start", "offer_rows", "offer_inputs")


class TraceRecorder:
    """Records a fast stage's inputs (give it to :meth:`Runtime.run`'s ``trace=``)."""

    def __init__(self) -> None:
        self._init: InitialInputs | None = None
        self._settings: dict[str, Any] = {}
        self._t0 = 0.0
        self._states: list[FloatArray] = []
        self._now: list[float] = []
        self._duration: list[float] = []
        self._offers: list[tuple[int, int, int, FloatArray]] = []

    def started(self, stage: _Stage, init: InitialInputs, t0: float) -> None:
        """The run started: Step 2's answer and the time origin."""
        self._init = init
        self._settings = {"period": float(stage.period), "tau_s": int(stage.tau_s),
                          "backup_chain": int(stage.backup_chain)}
        self._t0 = float(t0)

    def offered(self, k: int, slot: int, plan: FloatArray, start: int) -> None:
        """A plan was offered before the step of instant ``k``."""
        self._offers.append((int(k), int(slot), int(start),
                             np.array(plan, dtype=float).reshape(plan.shape[0], -1)))

    def stepped(self, x: FloatArray, now: float, commit: Commit) -> None:
        """The step of the next instant ran at clock time ``now`` on ``x``."""
        self._states.append(np.array(x, dtype=float))
        self._now.append(float(now))
        self._duration.append(float(commit.duration))

    def trace(self) -> FastTrace:
        """The recorded :class:`FastTrace`."""
        init = self._init
        if init is None:
            raise InvalidInputError("nothing recorded: pass the recorder to Runtime.run")
        tau_s = self._settings["tau_s"]
        n_u = init.inputs.shape[1]
        n_x = init.states.shape[1]
        offers = self._offers
        return FastTrace(
            **self._settings, t0=self._t0, initial_inputs=init.inputs.copy(),
            initial_certified=bool(init.certified),
            initial_backup_certified=np.array([r.certified for r in init.results[tau_s:]],
                                              dtype=bool),
            held=init.results[tau_s - 1].u_nominal.copy(),
            states=np.array(self._states, dtype=float).reshape(-1, n_x),
            now=np.array(self._now, dtype=float), duration=np.array(self._duration),
            offer_instant=np.array([o[0] for o in offers], dtype=np.int64),
            offer_slot=np.array([o[1] for o in offers], dtype=np.int64),
            offer_start=np.array([o[2] for o in offers], dtype=np.int64),
            offer_rows=np.array([o[3].shape[0] for o in offers], dtype=np.int64),
            offer_inputs=(np.concatenate([o[3] for o in offers]) if offers
                          else np.zeros((0, n_u))))


@dataclass(frozen=True, kw_only=True)
class ReplayResult:
    """What a fast stage released and committed when a trace was replayed through it.

    Per instant ``k``: the release of slot ``k`` (``applied``, ``applied_source``,
    ``applied_certified``) and the commit of slot ``k + tau_s`` (the other arrays, named
    as in :class:`~delayshield.runtime.Telemetry`; ``commit_time`` is the clock time of the
    commit, ``chain`` the backups chained).
    """

    applied: FloatArray
    applied_source: NDArray[np.str_]
    applied_certified: NDArray[np.bool_]
    x_predicted: FloatArray
    proposal_source: NDArray[np.str_]
    proposal_age: NDArray[np.int64]
    u_nominal: FloatArray
    u_committed: FloatArray
    shield_active: NDArray[np.bool_]
    certified: NDArray[np.bool_]
    psi: FloatArray
    fast_overrun: NDArray[np.bool_]
    commit_time: FloatArray
    chain: NDArray[np.int64]

    TELEMETRY_FIELDS = ("applied", "applied_source", "applied_certified", "x_predicted",
                        "proposal_source", "proposal_age", "u_nominal", "u_committed",
                        "shield_active", "certified", "psi", "fast_overrun")
    """The fields a :class:`~delayshield.runtime.Telemetry` has too (same names)."""
    FIELDS = (*TELEMETRY_FIELDS, "commit_time", "chain")

    @classmethod
    def of(cls, releases: list[Release], commits: list[Commit]) -> ReplayResult:
        """Arrays of per-instant releases and commits."""
        return cls(
            applied=np.array([r.u for r in releases], dtype=float),
            applied_source=np.array([r.source for r in releases], dtype=str),
            applied_certified=np.array([r.certified for r in releases], dtype=bool),
            x_predicted=np.array([c.x_predicted for c in commits], dtype=float),
            proposal_source=np.array([c.source for c in commits], dtype=str),
            proposal_age=np.array([c.age for c in commits], dtype=np.int64),
            u_nominal=np.array([c.u_nominal for c in commits], dtype=float),
            u_committed=np.array([c.u for c in commits], dtype=float),
            shield_active=np.array([c.modified for c in commits], dtype=bool),
            certified=np.array([c.certified for c in commits], dtype=bool),
            psi=np.array([c.psi for c in commits], dtype=float),
            fast_overrun=np.array([not c.accepted for c in commits], dtype=bool),
            commit_time=np.array([c.at for c in commits], dtype=float),
            chain=np.array([c.chain for c in commits], dtype=np.int64))

    def differences(self, other: Any) -> list[str]:
        """The fields that differ from ``other`` (bit for bit; NaN equal to NaN): another
        :class:`ReplayResult` (every field), or the
        :class:`~delayshield.runtime.Telemetry` of the recorded run (:attr:`TELEMETRY_FIELDS`,
        over its steps)."""
        names = self.FIELDS if isinstance(other, ReplayResult) else self.TELEMETRY_FIELDS
        n = getattr(other, "steps", None)
        out = []
        for name in names:
            a, b = getattr(self, name), np.asarray(getattr(other, name))
            if n is not None and not isinstance(other, ReplayResult):
                a = a[:n]
            if a.shape != b.shape or not np.array_equal(a, b, equal_nan=a.dtype.kind == "f"):
                out.append(name)
        return out


class _Replayed:
    """A compute time that returns the recorded durations in order."""

    def __init__(self, durations: FloatArray) -> None:
        self._it = iter(durations.tolist())

    def sample(self, rng: np.random.Generator) -> float:
        return float(next(self._it))


def replay(stage: _Stage, trace: FastTrace) -> ReplayResult:
    """Feed ``trace`` to ``stage`` on a fresh virtual clock; its releases and commits.

    The stage's clock is replaced by a :class:`VirtualClock` set to each step's recorded
    start time and its compute time by the recorded durations, so a deterministic stage
    reproduces the recorded commits exactly.

    Raises
    ------
    InvalidInputError
        If the stage's delay, chain or period differ from the trace's.
    """
    if (stage.tau_s, stage.backup_chain, stage.period) != (
            trace.tau_s, trace.backup_chain, trace.period):
        raise InvalidInputError(
            f"the stage has tau_s={stage.tau_s}, backup_chain={stage.backup_chain}, "
            f"period={stage.period}; the trace {trace.tau_s}, {trace.backup_chain}, "
            f"{trace.period}")
    clock = VirtualClock(trace.t0)
    stage.clock = clock  # type: ignore[attr-defined]
    stage.compute_time = _Replayed(trace.duration)  # type: ignore[attr-defined]
    if hasattr(stage, "nominal_compute_time"):  # a paper stage: the durations include it
        stage.nominal_compute_time = Fixed(0.0)
    stage.load(trace.initial())
    stage.start(trace.t0)
    releases, commits = [], []
    for k, offers in enumerate(trace.offers()):
        clock.sleep_until(float(trace.now[k]))
        releases.append(stage.release(k))
        for slot, start, plan in offers:
            stage.offer(slot, plan, start=start)
        commits.append(stage.step(k, trace.states[k]))
    return ReplayResult.of(releases, commits)
