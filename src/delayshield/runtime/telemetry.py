"""What a runtime run recorded: per step, per nominal computation, and a summary.

:class:`TelemetryRecorder` sits beside the fast stage: the driver hands it one
:class:`StepRecord` per instant (the release, the commit, the measured state) and the
nominal computations as they start and finish; :meth:`TelemetryRecorder.finish` builds the
:class:`Telemetry` arrays once, at the end.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from .actuator import Release
    from .fast import Commit
    from .stages import NominalOutcome


_SOURCE = "_delayshield_source"  # the part of the loop an exception came from
_STOP_REASONS = {"plant": "plant_error", "fallback": "fallback_error",
                 "nominal": "nominal_error", "stage": "worker_error"}


def tag_source(exc: BaseException, source: str) -> None:
    """Remember where ``exc`` came from (``"plant"``, ``"fallback"``, ``"nominal"``,
    ``"stage"``; the first tag wins), for the run's ``stop_reason``."""
    if getattr(exc, _SOURCE, None) is None:
        try:
            setattr(exc, _SOURCE, source)
        except AttributeError:  # pragma: no cover - an exception type without a __dict__
            pass


def stop_reason_of(exc: BaseException) -> str:
    """The ``stop_reason`` of a run that ``exc`` ended (see :class:`Telemetry`)."""
    from ..errors import NominalStageError, ShieldInfeasible

    if isinstance(exc, ShieldInfeasible):
        return "infeasible"
    if isinstance(exc, KeyboardInterrupt):
        return "interrupted"
    if isinstance(exc, NominalStageError):
        return "worker_error"
    return _STOP_REASONS.get(getattr(exc, _SOURCE, None) or "", "error")


__all__ = ["DEGRADED_FAILURE_FRACTION", "DEGRADED_FALLBACK_FRACTION", "DEGRADED_HELD_FRACTION",
           "DIVERGENCE_RATIO", "ComputationRecord", "StepRecord", "Telemetry",
           "TelemetryRecorder", "Verdict", "stop_reason_of", "tag_source"]

FloatArray = NDArray[np.float64]
SAFE_TOL = 1e-9
"""A state is safe when ``h >= -SAFE_TOL`` (round-off on the boundary)."""

DEGRADED_FALLBACK_FRACTION = 0.5
"""A run is degraded when more than this fraction of its commits filtered a fallback (the
held proposal or the backup policy) instead of a proposal of the nominal."""

DEGRADED_HELD_FRACTION = 0.01
"""A run is degraded when more than this fraction of its releases held the last value
(uncertified: neither a commit nor a backup was there in time)."""

DEGRADED_FAILURE_FRACTION = 0.5
"""A run is degraded when more than this fraction of its nominal computations failed."""

DIVERGENCE_RATIO = 1e6
"""A run is degraded when a state entry grows beyond ``DIVERGENCE_RATIO * (1 + max |x(0)|)``
(or becomes non-finite): safe as far as ``h`` can tell, but the loop is unstable and, far
enough out, the model's arithmetic loses every digit (a heading of ``4e16`` rad has no
fractional part left)."""

_DELIVERED = ("fresh", "plan", "inline")


@dataclass(frozen=True, kw_only=True)
class Verdict:
    """The run judged beside ``safe`` (:meth:`Telemetry.verdict`).

    Attributes
    ----------
    label : {"ok", "unsafe", "aborted", "degraded", "task_not_met"}
        ``"unsafe"``: a state left the safe set or an applied input was uncertified;
        ``"aborted"``: the run stopped early on an exception (``stop_reason``); else
        ``"degraded"`` (see ``reasons``), ``"task_not_met"`` (a task was given and not met)
        or ``"ok"``.
    safe : bool
        ``h >= -1e-9`` at every measured state.
    certified : bool
        Every applied input was certified.
    completed : bool
        The run ran all its steps (or the plant said it was done).
    degraded : bool
        Safe or not, the run did not do what a working loop does: more than
        :data:`DEGRADED_FALLBACK_FRACTION` of the commits on the fallback, more than
        :data:`DEGRADED_HELD_FRACTION` of the releases held, the nominal never delivered
        or more than :data:`DEGRADED_FAILURE_FRACTION` of its computations failed, a
        worker process died, the state diverged (:data:`DIVERGENCE_RATIO`), or commits
        without an input reaching the margin.
    task_met : bool or None
        The run's task (``Runtime.run(..., task=...)``); None without one.
    reasons : tuple of str
        Why it is degraded, one sentence each (empty when it is not).
    """

    label: str
    safe: bool
    certified: bool
    completed: bool
    degraded: bool
    task_met: bool | None
    reasons: tuple[str, ...]


def _stats(values: FloatArray) -> dict[str, float | None]:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return {"p50": None, "p99": None, "max": None, "mean": None, "count": 0}
    return {"p50": float(np.quantile(v, 0.5)), "p99": float(np.quantile(v, 0.99)),
            "max": float(v.max()), "mean": float(v.mean()), "count": int(v.size)}


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return _jsonable(value.item())
    return value


@dataclass(frozen=True, kw_only=True)
class Telemetry:
    """A run of :class:`~delayshield.runtime.Runtime`, step by step.

    Step ``k`` is the sampling instant ``k``: the actuator released slot ``k``, the fast
    stage committed slot ``k + tau_s`` (``target_slot``).

    Attributes
    ----------
    period, tau_s, tau_h, mode, executor, clock, backup_chain, margin :
        The run's settings (``clock`` is ``"virtual"`` or ``"real"``).
    time : (n,) ndarray
        Scheduled instant times ``k T`` (seconds from the start).
    lateness : (n,) ndarray
        How late the loop woke up for each instant (seconds; 0 on the virtual clock).
    states : (n + 1, n_x) ndarray
        Measured states ``x(0), ..., x(n)``.
    h : (n + 1,) ndarray
        ``min_i h_i`` of each measured state.
    applied, applied_source, applied_certified :
        What the actuator released in slot ``k`` (``"initial"``, ``"committed"``,
        ``"backup"``, ``"held"``) and whether it was certified.
    target_slot : (n,) int ndarray
    x_predicted : (n, n_x) ndarray
        ``xhat(k + tau_s)`` the commit of step ``k`` was certified at (eq. 18).
    proposal_source : (n,) str ndarray
        ``"fresh"`` (a proposal for this slot arrived in time), ``"plan"`` (a later entry of
        an earlier computation's plan), ``"held"`` (the last
        proposal held), ``"backup_policy"`` (the fast backup policy), ``"inline"`` (paper
        mode: the nominal ran in the fast stage).
    proposal_age : (n,) int ndarray
        Slots between the instant the filtered proposal's computation started and the slot
        it was used for (``-1`` when none had arrived yet).
    u_nominal, u_committed : (n, n_u) ndarray
        The filtered proposal and the shield's answer.
    shield_active, certified : (n,) bool ndarray
        The shield modified the proposal; the answer was certified
        (``psi_r >= margin - tol`` at ``x_predicted``).
    psi : (n,) ndarray
        ``min_i psi_r^i(x_predicted, u_committed)``.
    fast_latency : (n,) ndarray
        Measured wall time of the fast stage, from the release of slot ``k`` to the commit
        of slot ``k + tau_s`` (collect proposals, predict, select, filter), seconds.
    chain_latency : (n,) ndarray
        Measured wall time of the backup chain, computed after the commit (seconds).
    fast_duration : (n,) ndarray
        The duration that timed the commit (simulated on the virtual clock when a fast
        compute time was given, else the measured one; paper mode adds the nominal's).
    fast_overrun : (n,) bool ndarray
        The commit came after its slot's release time and was refused.
    nominal_start_instant, nominal_slot : (m,) int ndarray
        Per nominal computation: the instant it started and the slot it was for.
    nominal_started, nominal_finished : (m,) ndarray
        Clock times relative to the start (``inf``: not finished when the run ended).
    nominal_status : (m,) str ndarray
        ``"on_time"``, ``"late"`` (arrived after its slot's fast stage ran), ``"failed"``
        (raised or returned an invalid input), ``"unfinished"``.
    nominal_errors : tuple of str
        The first few failure messages.
    loop : {"python", "native"}
        Who ran the instants: the Python driver or the native loop's thread.
    stale_state : (n,) bool ndarray or None
        Native loop: the state was older than one period at the deadline (no commit;
        the slot released its backup or held, flagged). None for the Python loop.
    state_age : (n,) ndarray or None
        Native loop: deadline minus the time stamp of the state read (seconds).
    realtime : dict
        Native loop: ``sched_fifo`` and ``memory_locked`` (granted or not), records
        ``dropped`` and offers ``rejected``.
    stop_reason : str
        Why the run ended: ``"completed"``, ``"plant_done"``; or, with the telemetry
        attached to the exception that ended it (``.telemetry``): ``"infeasible"`` (the
        shield raised), ``"plant_error"`` (the plant raised or measured a non-finite
        state), ``"fallback_error"``, ``"nominal_error"`` (paper mode), ``"worker_error"``
        (the worker processes gave up), ``"interrupted"`` (``KeyboardInterrupt``),
        ``"error"`` (anything else).
    stop_message : str or None
        The exception that ended the run (type and first line), else None.
    warmup_time : float
        Wall time of the workers' warm-up before instant 0 (seconds; 0 without one).
    worker_restarts : int
        Dead worker processes replaced during the run.
    task_met : bool or None
        Whether the task given to :meth:`~delayshield.runtime.core.Runtime.run` was met.
    notes : tuple of str
        Other things worth knowing (Step 2 found no input reaching the margin, the warm-up
        call failed, the task raised).
    recovering : (n + 1,) bool ndarray
        The run started outside ``C_hat`` (``run(..., on_unsafe_start="recover")``) and the
        measured state was not back in it yet (all False otherwise); with a shield on a
        :class:`~delayshield.robust.RobustMargin`, outside its tightened set ``C_hat(c)``.
    outside_region : (n,) bool ndarray
        With a shield on a :class:`~delayshield.robust.RobustMargin`: at instant ``k`` the
        measured state, the prediction chain to ``xhat(k + tau_s)`` (through the inputs of
        slots ``k .. k + tau_s - 1``), the state the commit was certified at or the
        committed input lay outside the margin's region or input box; the robust guarantee
        covers the run only up to the first such instant (all False otherwise).
    model_error_exceeded : (n,) bool ndarray
        With a :class:`~delayshield.robust.RobustMargin`: the disturbance of slot ``k``,
        ``x(k + 1) - f(x(k), applied(k))``, lay outside the margin's box ``W``.
    """

    period: float
    tau_s: int
    tau_h: int
    mode: str
    executor: str
    clock: str
    backup_chain: int
    margin: float
    time: FloatArray
    lateness: FloatArray
    states: FloatArray
    h: FloatArray
    applied: FloatArray
    applied_source: NDArray[np.str_]
    applied_certified: NDArray[np.bool_]
    target_slot: NDArray[np.int64]
    x_predicted: FloatArray
    proposal_source: NDArray[np.str_]
    proposal_age: NDArray[np.int64]
    u_nominal: FloatArray
    u_committed: FloatArray
    shield_active: NDArray[np.bool_]
    certified: NDArray[np.bool_]
    psi: FloatArray
    fast_latency: FloatArray
    chain_latency: FloatArray
    fast_duration: FloatArray
    fast_overrun: NDArray[np.bool_]
    nominal_start_instant: NDArray[np.int64]
    nominal_slot: NDArray[np.int64]
    nominal_started: FloatArray
    nominal_finished: FloatArray
    nominal_status: NDArray[np.str_]
    nominal_errors: tuple[str, ...] = field(default=())
    stop_reason: str = "completed"
    stop_message: str | None = None
    warmup_time: float = 0.0
    worker_restarts: int = 0
    task_met: bool | None = None
    notes: tuple[str, ...] = field(default=())
    loop: str = "python"
    stale_state: NDArray[np.bool_] | None = None
    state_age: FloatArray | None = None
    realtime: dict[str, Any] = field(default_factory=dict)
    recovering: NDArray[np.bool_] = None  # type: ignore[assignment]
    outside_region: NDArray[np.bool_] = None  # type: ignore[assignment]
    model_error_exceeded: NDArray[np.bool_] = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.recovering is None:
            object.__setattr__(self, "recovering", np.zeros(self.h.shape, dtype=bool))
        for name in ("outside_region", "model_error_exceeded"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.zeros(self.time.shape, dtype=bool))

    @property
    def steps(self) -> int:
        """Sampling instants run."""
        return int(self.time.size)

    @property
    def _stale(self) -> NDArray[np.bool_]:
        if self.stale_state is None:
            return np.zeros(self.steps, dtype=bool)
        return self.stale_state

    @property
    def nominal_latency(self) -> FloatArray:
        """Latencies of the nominal computations that finished (seconds)."""
        done = np.isfinite(self.nominal_finished)
        return self.nominal_finished[done] - self.nominal_started[done]

    @property
    def deadline_misses(self) -> int:
        """Nominal computations that missed their slot (arrived late, or were still
        running when their slot's fast stage ran)."""
        deadline_passed = self.nominal_slot - self.tau_s < self.steps
        unfinished = (self.nominal_status == "unfinished") & deadline_passed
        return int(np.sum(self.nominal_status == "late") + np.sum(unfinished))

    @property
    def safe(self) -> bool:
        """Every measured state had ``h >= -1e-9`` (the tolerance of
        :attr:`delayshield.simulate.Trajectory.is_safe` and the studies)."""
        return bool(np.all(self.h >= -SAFE_TOL))

    def verdict(self) -> Verdict:
        """The run judged: safe, certified, completed, degraded (and why), task met.

        Examples
        --------
        >>> from delayshield.runtime import Fixed, Runtime, RuntimeConfig, SimulatedPlant
        >>> from delayshield.systems import unicycle
        >>> system = unicycle.make_system()
        >>> config = RuntimeConfig(period=0.05, nominal_delay=1, executor="simulated",
        ...                        nominal_compute_time=Fixed(0.04),
        ...                        fast_compute_time=Fixed(1e-4))
        >>> rt = Runtime(system, unicycle.make_barrier(system), unicycle.nominal, config,
        ...              backend="python")
        >>> tel = rt.run(SimulatedPlant(system, unicycle.X0), steps=600,
        ...              task=unicycle.make_scenario().task_met)
        >>> v = tel.verdict()
        >>> v.label, v.safe, v.degraded, v.task_met
        ('ok', True, False, True)
        """
        n = self.steps
        reasons: list[str] = []
        if n:
            fallback = int(np.sum(~np.isin(self.proposal_source, _DELIVERED)))
            if fallback > DEGRADED_FALLBACK_FRACTION * n:
                reasons.append(
                    f"{fallback} of {n} commits ({fallback / n:.0%}) filtered a fallback (the "
                    "held proposal or the backup policy), not a proposal of the nominal "
                    f"(more than {DEGRADED_FALLBACK_FRACTION:.0%})")
            held = int(np.sum(self.applied_source == "held"))
            if held > DEGRADED_HELD_FRACTION * n:
                reasons.append(f"{held} of {n} releases ({held / n:.0%}) held the last value, "
                               f"uncertified (more than {DEGRADED_HELD_FRACTION:.0%})")
            # a proposal can be used from instant tau_h on (paper mode: at once)
            could_deliver = n > (0 if self.mode == "paper" else self.tau_h)
            if could_deliver and not np.any(np.isin(self.proposal_source, _DELIVERED)):
                reasons.append(
                    f"the nominal never delivered a proposal in {n} steps "
                    f"({int(self.nominal_status.size)} computations started, "
                    f"{int(np.sum(self.nominal_status == 'failed'))} failed)")
        n_comp = int(self.nominal_status.size)
        failed = int(np.sum(self.nominal_status == "failed"))
        if n_comp and failed > DEGRADED_FAILURE_FRACTION * n_comp:
            reasons.append(f"{failed} of {n_comp} nominal computations failed")
        if self.worker_restarts:
            reasons.append(f"{self.worker_restarts} worker process(es) died and were replaced")
        scale = 1.0 + float(np.max(np.abs(self.states[0]))) if np.all(
            np.isfinite(self.states[0])) else math.inf
        finite = np.isfinite(self.states)
        if not finite.all():
            reasons.append("the state became non-finite")
        elif self.states.size:
            big = np.abs(self.states).max(axis=0)
            i = int(np.argmax(big))
            if big[i] > DIVERGENCE_RATIO * scale:
                t = int(np.argmax(np.abs(self.states[:, i]) > DIVERGENCE_RATIO * scale))
                reasons.append(
                    f"the state diverged: |x[{i}]| reached {big[i]:.3g}, more than "
                    f"{DIVERGENCE_RATIO:g} times the initial scale (from step {t}); "
                    "h stayed safe but the loop is unstable")
        stale = int(np.sum(self._stale))
        if stale > DEGRADED_HELD_FRACTION * max(n, 1):
            reasons.append(f"{stale} of {n} instants ({stale / n:.0%}) had a stale state (older "
                           "than one period at the deadline): no commit, the backup or the "
                           "held value was released")
        missed = ~self.certified & ~self._stale
        short = int(np.sum(missed))
        if short:
            best = float(np.max(self.psi[missed]))
            reasons.append(
                f"{short} of {n} commits found no input with psi_r >= margin "
                f"{self.margin:g} (the largest psi_r found there: {best:.3g}); "
                + ("the margin may exceed what is attainable" if self.margin > 0 and
                   best < self.margin and short == n else "best effort, uncertified"))
        outside = np.flatnonzero(self.outside_region)
        if outside.size:
            reasons.append(
                f"the run left the region of the shield's robust margin at instant "
                f"{int(outside[0])} ({outside.size} of {n} instants): the margin's guarantee "
                "covers it only up to there")
        exceeded = np.flatnonzero(self.model_error_exceeded)
        if exceeded.size:
            reasons.append(
                f"the observed disturbance x(k+1) - f(x(k), u(k)) left the robust margin's "
                f"box W at {exceeded.size} of {n} instants (first at {int(exceeded[0])}): the "
                "margin's guarantee assumes it inside")
        safe = self.safe
        certified = bool(np.all(self.applied_certified))
        completed = self.stop_reason in ("completed", "plant_done")
        degraded = bool(reasons)
        if not (safe and certified):
            label = "unsafe"
        elif not completed:
            label = "aborted"
        elif degraded:
            label = "degraded"
        elif self.task_met is False:
            label = "task_not_met"
        else:
            label = "ok"
        return Verdict(label=label, safe=safe, certified=certified, completed=completed,
                       degraded=degraded, task_met=self.task_met, reasons=tuple(reasons))

    def summary(self) -> dict[str, Any]:
        """The run in numbers (JSON-ready), with its :meth:`verdict`."""
        verdict = self.verdict()
        n_comp = int(self.nominal_status.size)
        deadline_passed = int(np.sum(self.nominal_slot - self.tau_s < self.steps))
        released = self.applied_source
        return _jsonable({
            "steps": self.steps,
            "safe": self.safe,
            "min_h": float(self.h.min()),
            "uncertified_steps": int(np.sum(~self.applied_certified)),
            "uncertified_commits": int(np.sum(~self.certified & ~self._stale)),
            "stale_states": int(np.sum(self._stale)),
            "deadline_misses": self.deadline_misses,
            "deadline_miss_rate": self.deadline_misses / deadline_passed if deadline_passed
            else 0.0,
            "fallback_rate": float(np.mean(~np.isin(self.proposal_source,
                                                    ("fresh", "plan", "inline"))))
            if self.steps else 0.0,
            "fallback_steps": int(np.sum(~np.isin(self.proposal_source,
                                                  ("fresh", "plan", "inline")))),
            "fast_overruns": int(np.sum(self.fast_overrun)),
            "backup_releases": int(np.sum(released == "backup")),
            "held_releases": int(np.sum(released == "held")),
            "shield_active_steps": int(np.sum(self.shield_active)),
            "outside_region_steps": int(np.sum(self.outside_region)),
            "model_error_exceeded_steps": int(np.sum(self.model_error_exceeded)),
            "nominal_computations": n_comp,
            "nominal_failures": int(np.sum(self.nominal_status == "failed")),
            "nominal_latency": _stats(self.nominal_latency),
            "shield_latency": _stats(self.fast_latency),
            "backup_chain_latency": _stats(self.chain_latency),
            "max_lateness": float(self.lateness.max()) if self.steps else 0.0,
            "proposal_age": {"mean": float(self.proposal_age[self.proposal_age >= 0].mean())
                             if np.any(self.proposal_age >= 0) else None,
                             "max": int(self.proposal_age.max()) if self.steps else None},
            "tau_h": self.tau_h,
            "tau_s": self.tau_s,
            "mode": self.mode,
            "executor": self.executor,
            "clock": self.clock,
            "period": self.period,
            "backup_chain": self.backup_chain,
            "nominal_errors": list(self.nominal_errors),
            "stop_reason": self.stop_reason,
            "stop_message": self.stop_message,
            "verdict": verdict.label,
            "degraded": verdict.degraded,
            "degraded_reasons": list(verdict.reasons),
            "task_met": verdict.task_met,
            "margin": self.margin,
            "max_psi": float(self.psi.max()) if self.steps else None,
            "warmup_time": self.warmup_time,
            "worker_restarts": self.worker_restarts,
            "notes": list(self.notes),
            "loop": self.loop,
            "state_age": (_stats(self.state_age) if self.state_age is not None else None),
            "realtime": dict(self.realtime),
        })

    _STEP_FIELDS = ("time", "lateness", "applied_source", "applied_certified", "target_slot",
                    "proposal_source", "proposal_age", "shield_active", "certified", "psi",
                    "fast_latency", "chain_latency", "fast_duration", "fast_overrun",
                    "outside_region", "model_error_exceeded")

    def to_dict(self) -> dict[str, Any]:
        """Summary, per-step series and per-computation records (JSON-ready)."""
        steps = {name: getattr(self, name) for name in self._STEP_FIELDS}
        steps.update(states=self.states, h=self.h, applied=self.applied,
                     x_predicted=self.x_predicted, u_nominal=self.u_nominal,
                     u_committed=self.u_committed)
        nominal = {"start_instant": self.nominal_start_instant, "slot": self.nominal_slot,
                   "started": self.nominal_started, "finished": self.nominal_finished,
                   "status": self.nominal_status}
        return _jsonable({"summary": self.summary(), "steps": steps, "nominal": nominal})

    def to_json(self, path: str | Path) -> Path:
        """Write :meth:`to_dict` as JSON (``inf``/``nan`` as ``null``)."""
        p = Path(path)
        p.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        return p

    def to_csv(self, path: str | Path) -> Path:
        """Write one row per step (vectors as ``name_0, name_1, ...`` columns)."""
        p = Path(path)
        n = self.steps
        cols: dict[str, Any] = {"k": np.arange(n)}
        for name in self._STEP_FIELDS:
            cols[name] = getattr(self, name)
        cols["h"] = self.h[:n]
        for name, arr in (("x", self.states[:n]), ("u", self.applied),
                          ("x_predicted", self.x_predicted), ("u_nominal", self.u_nominal),
                          ("u_committed", self.u_committed)):
            for i in range(arr.shape[1]):
                cols[f"{name}_{i}"] = arr[:, i]
        with p.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            for k in range(n):
                w.writerow([_jsonable(col[k]) for col in cols.values()])
        return p


@dataclass(frozen=True, slots=True)
class StepRecord:
    """One sampling instant as the driver saw it.

    Attributes
    ----------
    instant : int
    lateness : float
        How late the driver woke up for the instant (seconds).
    state : (n_x,) ndarray
        The measured ``x(k)``.
    release : Release
        What the actuator released in slot ``k``.
    commit : Commit
        What the fast stage committed to slot ``k + tau_s``.
    """

    instant: int
    lateness: float
    state: FloatArray
    release: Release
    commit: Commit


@dataclass(frozen=True, slots=True)
class ComputationRecord:
    """One nominal computation of the slow stage.

    Attributes
    ----------
    start_instant, slot : int
        The instant it started at and the slot it was for.
    started, finished : float
        Clock times (``finished = inf`` while it runs).
    status : {"unfinished", "on_time", "late", "failed"}
    """

    start_instant: int
    slot: int
    started: float
    finished: float = math.inf
    status: str = "unfinished"


class TelemetryRecorder:
    """Collects a run's records; :meth:`finish` turns them into :class:`Telemetry`.

    Parameters
    ----------
    n_x, n_u : int
        Dimensions (for empty runs).
    max_errors : int
        Failure messages kept (the first ones).
    **settings
        The :class:`Telemetry` settings fields (``period``, ``tau_s``, ``tau_h``, ``mode``,
        ``executor``, ``clock``, ``backup_chain``, ``margin``).
    """

    def __init__(self, n_x: int, n_u: int, *, max_errors: int = 10, **settings: Any) -> None:
        self.n_x, self.n_u = int(n_x), int(n_u)
        self.settings = settings
        self.steps: list[StepRecord] = []
        self.computations: dict[int, ComputationRecord] = {}
        self.errors: list[str] = []
        self.max_errors = int(max_errors)
        self.t0 = 0.0
        self.realtime: dict[str, Any] = {}
        self._stale: list[bool] = []
        self._age: list[float] = []

    def stale(self, instant: int, stale: bool, state_age: float) -> None:
        """Native loop: whether instant ``instant``'s state was stale, and its age."""
        self._stale.append(bool(stale))
        self._age.append(float(state_age))

    def record(self, step: StepRecord) -> None:
        """Record one instant (its commit included)."""
        self.steps.append(step)
        if step.commit.error is not None:
            self.error(step.commit.error)

    def error(self, message: str) -> None:
        """Keep a failure message (the first ``max_errors``)."""
        if len(self.errors) < self.max_errors:
            self.errors.append(message)

    def started(self, start_instant: int, slot: int, started: float) -> None:
        """A nominal computation started (clock time ``started``)."""
        self.computations[start_instant] = ComputationRecord(start_instant, slot, started)

    def finished(self, outcome: NominalOutcome, status: str) -> None:
        """A computation's outcome arrived with ``status`` (``on_time``/``late``/
        ``failed``)."""
        rec = self.computations[outcome.start_instant]
        self.computations[outcome.start_instant] = replace(rec, finished=outcome.finished,
                                                           status=status)
        if outcome.plan is None:
            self.error(f"instant {outcome.start_instant}: {outcome.error}")

    def finish(self, final_state: FloatArray, h_of: Callable[[FloatArray], float], *,
               stop_reason: str = "completed", **extra: Any) -> Telemetry:
        """The :class:`Telemetry` of the recorded steps and ``final_state`` (``x(n)``;
        NaN when it was never read); ``extra``: further :class:`Telemetry` fields
        (``stop_message``, ``warmup_time``, ``worker_restarts``, ``task_met``,
        ``notes``)."""
        steps = self.steps
        n, n_x, n_u = len(steps), self.n_x, self.n_u
        T = float(self.settings["period"])
        states = np.empty((n + 1, n_x))
        for i, s in enumerate(steps):
            states[i] = s.state
        states[n] = final_state

        def floats(get: Callable[[StepRecord], Any], width: int = 0) -> FloatArray:
            if width:
                out = np.empty((n, width))
                for i, s in enumerate(steps):
                    out[i] = get(s)
                return out
            return np.array([get(s) for s in steps], dtype=np.float64).reshape(n)

        def typed(get: Callable[[StepRecord], Any], dtype: Any) -> NDArray[Any]:
            return np.array([get(s) for s in steps], dtype=dtype).reshape(n)

        comps = [self.computations[k] for k in sorted(self.computations)]
        t0 = self.t0
        return Telemetry(
            **self.settings,
            time=np.arange(n, dtype=np.float64) * T,
            lateness=floats(lambda s: s.lateness),
            states=states, h=np.array([h_of(states[i]) for i in range(n + 1)]),
            applied=floats(lambda s: s.release.u, n_u),
            applied_source=typed(lambda s: s.release.source, str),
            applied_certified=typed(lambda s: s.release.certified, bool),
            target_slot=typed(lambda s: s.commit.slot, np.int64),
            x_predicted=floats(lambda s: s.commit.x_predicted, n_x),
            proposal_source=typed(lambda s: s.commit.source, str),
            proposal_age=typed(lambda s: s.commit.age, np.int64),
            u_nominal=floats(lambda s: s.commit.u_nominal, n_u),
            u_committed=floats(lambda s: s.commit.u, n_u),
            shield_active=typed(lambda s: s.commit.modified, bool),
            certified=typed(lambda s: s.commit.certified, bool),
            psi=floats(lambda s: s.commit.psi),
            fast_latency=floats(lambda s: s.commit.latency),
            chain_latency=floats(lambda s: s.commit.chain_latency),
            fast_duration=floats(lambda s: s.commit.duration),
            fast_overrun=typed(lambda s: not s.commit.accepted
                               and s.commit.source != "stale_state", bool),
            nominal_start_instant=np.array([c.start_instant for c in comps], dtype=np.int64),
            nominal_slot=np.array([c.slot for c in comps], dtype=np.int64),
            nominal_started=np.array([c.started - t0 for c in comps], dtype=float),
            nominal_finished=np.array([c.finished - t0 for c in comps], dtype=float),
            nominal_status=np.array([c.status for c in comps], dtype=str),
            nominal_errors=tuple(self.errors), stop_reason=stop_reason,
            stale_state=(np.array(self._stale[:n], dtype=bool) if self._stale else None),
            state_age=(np.array(self._age[:n], dtype=float) if self._age else None),
            realtime=dict(self.realtime), **extra)
