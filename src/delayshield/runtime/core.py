"""The two-stage real-time runtime: a slow nominal stage and a fast certified shield stage.

At every sampling instant ``k`` (period ``T``):

1. the plant's state ``x(k)`` is read and the actuator releases slot ``k``: the input
   committed to it in time, else the certified backup chained for it, else the last value
   (flagged);
2. the proposals that finished by now are collected;
3. the **fast stage** predicts ``xhat(k + tau_s)`` exactly from ``x(k)`` and the inputs
   already committed to slots ``k .. k + tau_s - 1`` (eq. 18 with the shield's delay
   ``tau_s``), takes the freshest proposal for slot ``k + tau_s`` (else the fallback),
   filters it with the compiled shield at ``xhat(k + tau_s)`` (eqs. 20-21) and commits it,
   with a chain of certified backups for the following slots (Step 2's construction);
4. the **slow stage**, when a worker is free, starts the nominal on the state predicted for
   slot ``k + tau_s + tau_h`` (the inputs committed by now, then the plan: proposals
   already received, backups, held values); its output is a proposal for that slot.

Every committed input is certified at an exactly predicted state (exact model), so Prop. 2
holds with delay ``tau_s`` however long the nominal takes: its delay ``tau_h`` (large,
jittery, overrunning, or a nominal that never answers) affects performance only. A
computation uses only inputs committed when it starts: the runtime never predicts with an
input that is still being computed.

``mode="paper"`` is the paper's single-stage controller for comparison: the nominal runs
inside the fast stage on ``xhat(k + tau)`` and the shield's delay is ``tau``; its compute
time must fit in ``tau`` periods, and the loop falls behind when it does not.

Nothing is lost: whatever stops a run early (the plant or the fallback raising, a NaN
measurement, the nominal raising in paper mode, the worker processes giving up, Ctrl-C), the
exception is re-raised with the record up to that instant attached as ``.telemetry``, its
``stop_reason`` naming the cause (see :class:`~delayshield.runtime.telemetry.Telemetry`).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from .._fast import FastFunction
from ..barrier import HighOrderCBF, min_h_function
from ..controller import InitialInputs
from ..errors import (
    DegradedRunWarning,
    InvalidInputError,
    OutsideRegionError,
    SizeLimitError,
    UnattainableMarginWarning,
)
from ..native import build_or_fall_back
from ..shield import CompiledFilter, Shield, ShieldResult
from ..system import DiscreteSystem, require_same_model
from ..validation import as_int, as_number, as_seed
from .clock import Clock, RealClock, VirtualClock
from .fast import Commit, FastStage, FastStageBase, PaperStage, Proposal, ProposalTable
from .native_loop import LoopRecord, NativeLoop
from .native_stage import NativeFastStage, export_fast_stage, native_stage_problem
from .plant import Plant, read_measured_state
from .stages import (
    EXECUTORS,
    MAX_WORKER_RESTARTS,
    NOMINAL_TIME_LIMIT,
    WARMUP_TIMEOUT,
    NominalOutcome,
    NominalStage,
    TimeLimitedCall,
    WarmUp,
    make_stage,
)
from .telemetry import StepRecord, Telemetry, TelemetryRecorder, stop_reason_of, tag_source
from .timing import ComputeTime, Never, as_compute_time, sample_seconds
from .trace import TraceRecorder

__all__ = ["FAST_STAGES", "RUNTIME_MODES", "Runtime", "RuntimeConfig"]

FloatArray = NDArray[np.float64]
RUNTIME_MODES: tuple[str, ...] = ("two_stage", "paper")
"""Modes of :class:`Runtime`."""
FAST_STAGES: tuple[str, ...] = ("auto", "native", "python")
"""Values of ``RuntimeConfig.fast_stage``."""


def _check_memory(steps: int, n_x: int, n_u: int) -> None:
    """The telemetry of ``steps`` steps can be allocated (above the limit, inside
    ``allow_large()``): the package's error instead of a raw ``MemoryError`` mid-set-up."""
    n_bytes = steps * (8 * (3 * n_x + 3 * n_u + 9) + 2 * 8 + 3)
    try:
        np.empty(n_bytes, dtype=np.uint8)
    except MemoryError:
        raise SizeLimitError(
            f"steps = {steps} needs about {n_bytes / 1e9:.3g} GB of telemetry: more memory "
            "than this machine can allocate; run fewer steps (or in segments)") from None


def _run_cost(steps: int) -> str:
    return (f"about {8.0 * steps * 40 / 1e9:.1f} GB of telemetry and, at a typical 50 us "
            f"per step on the virtual clock, {50e-6 * steps / 3600:.1f} h")


@dataclass(frozen=True, kw_only=True)
class RuntimeConfig:
    """Settings of a :class:`Runtime`.

    Parameters
    ----------
    period : float
        Sampling period ``T`` in seconds.
    shield_delay : int
        ``tau_s >= 1``: the fast stage at instant ``k`` commits slot ``k + tau_s``; the
        guarantee (Prop. 2) is stated for this delay. 1 unless the fast stage itself needs
        more than a period.
    nominal_delay : int
        ``tau_h >= 1``: periods the nominal may take (e.g.
        :func:`~delayshield.runtime.latency.suggest_delay` of its measured latency). A computation
        started at instant ``k`` is for slot ``k + tau_s + tau_h``. Ignored in paper mode.
    mode : {"two_stage", "paper"}
        ``"paper"``: the nominal runs inside the fast stage (the paper's controller with
        ``tau = shield_delay``).
    backup_chain : int
        Certified backups chained with each commit (for the next ``backup_chain`` slots).
    executor : {"simulated", "thread", "process"}
        How the slow stage runs (see :mod:`delayshield.runtime.stages`); ``"simulated"``
        needs the virtual clock, the others the real one.
    workers : int
        Concurrent nominal computations.
    nominal_reentrant : bool
        With ``executor="thread"`` and several workers: the nominal may be entered by
        several threads at once (it keeps no state between calls and calls no shared
        CasADi solver object). Default ``False``: one worker thread at a time runs it (the
        others wait), since one ``nlpsol`` or ``Opti`` called from two threads at once
        crashes the process. The process executor's workers are separate processes.
    nominal_compute_time, fast_compute_time : ComputeTime, optional
        Simulated compute times (virtual clock only); ``None``: the measured wall time.
    seed : int, optional
        Seed of the compute-time samples.
    warmup_timeout : float
        Seconds the warm-up may take: before instant 0 every worker process (one worker
        thread for ``"thread"``) calls the nominal once on the first state, so its
        first-call costs (imports, JIT, a network's first inference) are paid before the
        loop; past it the run raises :class:`~delayshield.errors.NominalStageError`.
        ``0`` skips the warm-up. Default :data:`~delayshield.runtime.stages.WARMUP_TIMEOUT`
        (60 s). The time taken is the telemetry's ``warmup_time``.
    nominal_time_limit : float or None
        Wall-time limit (seconds) of an inline nominal call: the simulated executor's calls,
        paper mode's and Step 2's (:class:`~delayshield.runtime.stages.TimeLimitedCall`). A
        call past it is abandoned (its thread finishes in the background) and recorded as a
        failed computation; the loop goes on. ``None``: no limit (the call runs in the
        loop's thread). Default
        :data:`~delayshield.runtime.stages.NOMINAL_TIME_LIMIT` (60 s).
    max_worker_restarts : int
        Dead worker processes replaced during a run (each death is recorded as a failed
        computation); the next death raises
        :class:`~delayshield.errors.NominalStageError`. Default
        :data:`~delayshield.runtime.stages.MAX_WORKER_RESTARTS`.

    fast_stage : {"auto", "native", "python"}
        How the fast stage runs. ``"native"``: one native call per instant
        (:class:`~delayshield.runtime.native_stage.NativeFastStage`: prediction, proposal
        or backup policy, shield, commit and backup chain in C); it needs the compiled
        filter with a native solver and a symbolic backup policy (a ``casadi.Function``, or
        a Python function CasADi can trace; in paper mode a symbolic nominal), and raises
        otherwise. ``"python"``: :class:`~delayshield.runtime.fast.FastStage` (the compiled
        filter called from Python). ``"auto"``: native when the settings allow it without
        tracing, else Python. Both give the same commits bit for bit.
    loop : {"python", "native"}
        Who runs the instants. ``"python"``: :meth:`Runtime.run`'s driver (sleeps to each
        deadline, then releases and steps). ``"native"``: the native real-time loop
        (:mod:`~delayshield.runtime.native_loop`): a C thread at absolute deadlines runs the
        native fast stage outside the interpreter lock, fed with states and proposals
        through single-writer buffers; it needs ``fast_stage`` native-capable and the
        two-stage mode. On the virtual clock (``executor="simulated"``) the loop is stepped
        and gives the Python driver's telemetry bit for bit.
    realtime : bool
        Native loop: ask for ``SCHED_FIFO`` scheduling of its thread (granted or not: the
        telemetry's ``realtime``); never required.

    Raises
    ------
    InvalidTypeError
        A field of the wrong type (``period=True``, ``workers="2"``, a compute time without
        ``sample``).
    InvalidInputError
        A value out of range.
    SizeLimitError
        ``shield_delay``/``nominal_delay``/``backup_chain`` above the ``delay`` limit or
        ``workers`` above the ``workers`` limit of :data:`delayshield.limits.LIMITS`
        (override: :func:`delayshield.limits.allow_large`).
    """

    period: float
    shield_delay: int = 1
    nominal_delay: int = 1
    mode: Literal["two_stage", "paper"] = "two_stage"
    backup_chain: int = 1
    executor: Literal["simulated", "thread", "process"] = "thread"
    workers: int = 1
    nominal_reentrant: bool = False
    nominal_compute_time: ComputeTime | None = None
    fast_compute_time: ComputeTime | None = None
    seed: int | None = None
    warmup_timeout: float = WARMUP_TIMEOUT
    nominal_time_limit: float | None = NOMINAL_TIME_LIMIT
    max_worker_restarts: int = MAX_WORKER_RESTARTS
    fast_stage: Literal["auto", "native", "python"] = "auto"
    loop: Literal["python", "native"] = "python"
    realtime: bool = True

    def __post_init__(self) -> None:
        as_number(self.period, "period", positive=True, unit=" seconds")
        as_int(self.shield_delay, "shield_delay", minimum=1, limit="delay")
        as_int(self.nominal_delay, "nominal_delay",
               minimum=1 if self.mode == "two_stage" else 0, limit="delay")
        as_int(self.backup_chain, "backup_chain", limit="backup_chain",
               estimate=lambda n: f"{n} shield calls after every commit")
        as_int(self.workers, "workers", minimum=1, limit="workers",
               estimate=lambda n: f"{n} worker threads or processes")
        as_seed(self.seed)
        for name in ("nominal_compute_time", "fast_compute_time"):
            if getattr(self, name) is not None:
                as_compute_time(getattr(self, name), name)
        as_number(self.warmup_timeout, "warmup_timeout", minimum=0.0, allow_inf=True,
                  unit=" seconds")
        if self.nominal_time_limit is not None:
            as_number(self.nominal_time_limit, "nominal_time_limit", positive=True,
                      allow_inf=True, unit=" seconds")
        as_int(self.max_worker_restarts, "max_worker_restarts")
        if not isinstance(self.nominal_reentrant, bool):
            raise InvalidInputError(f"nominal_reentrant must be True or False, got "
                                    f"{self.nominal_reentrant!r}")
        if self.mode not in RUNTIME_MODES:
            raise InvalidInputError(f"mode must be one of {RUNTIME_MODES}, got {self.mode!r}")
        if self.executor not in EXECUTORS:
            raise InvalidInputError(f"executor must be one of {EXECUTORS}, got "
                                    f"{self.executor!r}")
        if self.executor != "simulated" and (self.nominal_compute_time is not None
                                             or self.fast_compute_time is not None):
            raise InvalidInputError("simulated compute times need executor='simulated' (the "
                                    "virtual clock); real executors measure them")
        if self.loop not in ("python", "native"):
            raise InvalidInputError(f"loop must be 'python' or 'native', got {self.loop!r}")
        if self.loop == "native" and (self.mode != "two_stage" or self.fast_stage == "python"):
            raise InvalidInputError("loop='native' runs the native fast stage of the two-stage "
                                    "runtime (mode='two_stage', fast_stage 'auto' or 'native')")
        if self.fast_stage not in FAST_STAGES:
            raise InvalidInputError(f"fast_stage must be one of {FAST_STAGES}, got "
                                    f"{self.fast_stage!r}")
        if self.mode == "paper" and isinstance(self.nominal_compute_time, Never):
            raise InvalidInputError("in paper mode the nominal runs inside the loop: a nominal "
                                    "that never answers would stop it")

    @property
    def tau_s(self) -> int:
        return int(self.shield_delay)

    @property
    def tau_h(self) -> int:
        """The nominal's delay; in paper mode the shield's (the two are one)."""
        return int(self.shield_delay if self.mode == "paper" else self.nominal_delay)

    @classmethod
    def paper(cls, period: float, tau: int, **kw: Any) -> RuntimeConfig:
        """The paper's controller: one stage, ``tau_s = tau_h = tau``."""
        return cls(period=period, shield_delay=tau, nominal_delay=tau, mode="paper", **kw)


class Runtime:
    """The two-stage runtime (see the module documentation).

    Parameters
    ----------
    system : DiscreteSystem
        The model (prediction, backup chain).
    barriers : HighOrderCBF or sequence of HighOrderCBF
    nominal : callable
        ``H(x) -> u``, the slow controller (an MPC, a policy). For ``executor="process"``
        it must be picklable.
    config : RuntimeConfig
    shield : Shield or CompiledFilter, optional
        Default ``Shield(barriers)``. A :class:`~delayshield.shield.Shield` is compiled
        (:meth:`~delayshield.shield.Shield.compile`; without a C compiler, under
        ``backend="auto"``, its Python filter is used, with a warning). Its
        ``on_infeasible`` policy applies: ``"raise"`` stops the run with
        :class:`~delayshield.errors.ShieldInfeasible`; ``"best_effort"`` commits the best
        input flagged uncertified. A shield on a :class:`~delayshield.robust.RobustMargin`
        (computed for ``tau >= tau_s``, the shield's delay) starts the run from its
        tightened set ``C_hat(c)`` and has its hypotheses checked after the run
        (``Telemetry.outside_region``, ``model_error_exceeded``, the verdict; its
        ``on_outside_region="raise"`` raises then, with the telemetry attached).
    fallback : callable, optional
        A fast backup policy ``x -> u`` used when no proposal for a slot arrived in time
        (and as the backup chain's nominal); default: hold the last proposal.
    clock : Clock, optional
        Default: :class:`VirtualClock` for ``executor="simulated"``, else
        :class:`RealClock`.
    backend : {"auto", "compiled", "python"}
        For a :class:`Shield`: compile it (``"auto"`` falls back to Python without a
        compiler), require the compiled filter, or use the Python filter.

    Examples
    --------
    >>> from delayshield.runtime import Runtime, RuntimeConfig, SimulatedPlant, Fixed
    >>> from delayshield.systems import unicycle
    >>> system = unicycle.make_system()
    >>> config = RuntimeConfig(period=0.05, nominal_delay=3, executor="simulated",
    ...                        nominal_compute_time=Fixed(0.12))
    >>> rt = Runtime(system, unicycle.make_barrier(system), unicycle.nominal, config)
    >>> tel = rt.run(SimulatedPlant(system, unicycle.X0), steps=200)  # doctest: +SKIP
    >>> tel.safe, tel.summary()["uncertified_steps"]  # doctest: +SKIP
    (True, 0)
    """

    def __init__(self, system: DiscreteSystem, barriers: HighOrderCBF | Sequence[HighOrderCBF],
                 nominal: Callable[[FloatArray], Any], config: RuntimeConfig, *,
                 shield: Shield | CompiledFilter | None = None,
                 fallback: Callable[[FloatArray], Any] | None = None,
                 clock: Clock | None = None,
                 backend: Literal["auto", "compiled", "python"] = "auto") -> None:
        if not isinstance(system, DiscreteSystem):
            raise InvalidInputError(f"system must be a DiscreteSystem, got "
                                    f"{type(system).__name__}")
        if not isinstance(config, RuntimeConfig):
            raise InvalidInputError(f"config must be a RuntimeConfig, got "
                                    f"{type(config).__name__}")
        if not callable(nominal):
            raise InvalidInputError("nominal must be callable: x -> u")
        if fallback is not None and not callable(fallback):
            raise InvalidInputError("fallback must be callable (x -> u) or None")
        self.barriers = (barriers,) if isinstance(barriers, HighOrderCBF) else tuple(barriers)
        if not self.barriers or not all(isinstance(b, HighOrderCBF) for b in self.barriers):
            raise InvalidInputError("barriers must be one or more HighOrderCBF")
        self.system = system
        self.nominal = nominal
        self.config = config
        self.fallback = fallback
        if backend not in ("auto", "compiled", "python"):
            raise InvalidInputError(f"backend must be auto, compiled or python, got {backend!r}")
        if shield is None:
            shield = Shield(list(self.barriers))
        if isinstance(shield, CompiledFilter):
            self.shield = shield.shield
            self.compiled: CompiledFilter | None = shield
        elif isinstance(shield, Shield):
            self.shield = shield
            self.compiled = None if backend == "python" else build_or_fall_back(
                shield.compile, backend == "compiled")
        else:
            raise InvalidInputError(f"shield must be a Shield or CompiledFilter, got "
                                    f"{type(shield).__name__}")
        for b in (*self.barriers, *self.shield.barriers):
            require_same_model(system, b.system, f"barrier {b.name!r}")
        self.filter: Callable[[Any, Any], ShieldResult] = (
            self.compiled.filter if self.compiled is not None else self.shield.filter)
        if clock is None:
            clock = VirtualClock() if config.executor == "simulated" else RealClock()
        if not isinstance(clock, Clock):
            raise InvalidInputError("clock must implement the Clock protocol (now, "
                                    "sleep_until, virtual)")
        if bool(clock.virtual) != (config.executor == "simulated"):
            raise InvalidInputError(
                "executor='simulated' runs on a virtual clock and the real executors on a real "
                f"one; got executor={config.executor!r} with a "
                f"{'virtual' if clock.virtual else 'real'} clock")
        self.clock = clock
        self._h = FastFunction(min_h_function(self.barriers))
        self._f = FastFunction(system.function)
        self.fast_backend: Literal["native", "python"] = self._choose_fast_backend()
        """How the fast stage runs (see ``RuntimeConfig.fast_stage``)."""
        robust = self.shield.robust_margin
        # a RobustMargin's hypotheses, for the shield's delay tau_s (refused above its tau)
        self._monitor = None if robust is None else robust.monitor(system, config.tau_s)

    def _choose_fast_backend(self) -> Literal["native", "python"]:
        cfg = self.config
        if cfg.fast_stage == "python":
            return "python"
        want = cfg.fast_stage == "native" or cfg.loop == "native"
        if self.compiled is None:
            problem: str | None = "the shield is not compiled (backend='python' or no C " \
                                  "compiler)"
        else:
            problem = native_stage_problem(self.compiled, self.fallback, self.system,
                                           mode=cfg.mode, nominal=self.nominal, trace=want)
        if problem is not None and want:
            what = "loop='native'" if cfg.loop == "native" else "fast_stage='native'"
            raise InvalidInputError(f"{what} is not possible: {problem}")
        return "python" if problem is not None else "native"

    # -- helpers ------------------------------------------------------------------------
    def _h_of(self, x: FloatArray) -> float:
        return float(self._h(x)[0][0])

    def _step_model(self, x: FloatArray, u: FloatArray) -> FloatArray:
        return self._f(x, u)[0].copy()

    def make_fast_stage(self, *, clock: Clock | None = None,
                        rng: np.random.Generator | None = None,
                        nominal: Callable[[FloatArray], Any] | None = None) -> FastStageBase:
        """The fast stage this runtime drives, for a driver of your own (a ROS timer).

        A :class:`~delayshield.runtime.native_stage.NativeFastStage` when
        :attr:`fast_backend` is ``"native"``; else a
        :class:`~delayshield.runtime.fast.PaperStage` in paper mode or a
        :class:`~delayshield.runtime.fast.FastStage`, configured from ``config``
        (delay, backup chain, fast compute time), the shield and the fallback.

        Parameters
        ----------
        clock : Clock, optional
            Default: the runtime's clock.
        rng : numpy.random.Generator, optional
            Draws the simulated compute times (default: seeded with ``config.seed``).
        nominal : callable, optional
            Paper mode: the inline nominal (default the runtime's; :meth:`run` passes it
            wrapped in its wall-time limit).
        """
        cfg = self.config
        common: dict[str, Any] = dict(
            period=float(cfg.period), shield_delay=cfg.tau_s, backup_chain=cfg.backup_chain,
            fallback=self.fallback, barriers=self.barriers,
            clock=clock if clock is not None else self.clock,
            compute_time=cfg.fast_compute_time,
            rng=rng if rng is not None else np.random.default_rng(cfg.seed))
        shield: Shield | CompiledFilter = (self.compiled if self.compiled is not None
                                           else self.shield)
        if self.fast_backend == "native":
            return NativeFastStage(self.system, shield, mode=cfg.mode, nominal=self.nominal,
                                   nominal_compute_time=cfg.nominal_compute_time,
                                   trace=cfg.fast_stage == "native" or cfg.loop == "native",
                                   loop=cfg.loop == "native", loop_plan=cfg.tau_h, **common)
        if cfg.mode == "paper":
            return PaperStage(self.system, shield,
                              nominal=nominal if nominal is not None else self.nominal,
                              nominal_compute_time=cfg.nominal_compute_time, **common)
        return FastStage(self.system, shield, **common)

    def export_c(self, path: str | Path) -> list[Path]:
        """Write this runtime's fast stage as self-contained C to the folder ``path``.

        The stage of :meth:`make_fast_stage` (its delay, backup chain, shield and backup
        policy, which must be symbolic or traceable; in paper mode the nominal) for a C/C++
        control loop: see :func:`~delayshield.runtime.native_stage.export_fast_stage`.

        Raises
        ------
        InvalidInputError
            If the fast stage cannot be compiled (no native solver, a policy that does not
            trace).
        """
        cfg = self.config
        return export_fast_stage(path, self.system, self.shield, shield_delay=cfg.tau_s,
                                 backup_chain=cfg.backup_chain, fallback=self.fallback,
                                 mode=cfg.mode, nominal=self.nominal, barriers=self.barriers)

    def _record_outcomes(self, outcomes: list[NominalOutcome], recorder: TelemetryRecorder,
                         k: int, trace: TraceRecorder | None) -> None:
        """Record the computations that finished by instant ``k`` (after the step: the
        bookkeeping is not part of the fast stage's time)."""
        tau_s = self.config.tau_s
        for o in outcomes:
            if o.plan is None:
                recorder.finished(o, "failed")
                continue
            recorder.finished(o, "on_time" if o.slot - tau_s >= k else "late")
            if trace is not None:
                trace.offered(k, o.slot, o.plan, o.start_instant)

    def _target_state(self, stage: FastStageBase, commit: Commit, target: int,
                      given: dict[int, FloatArray], *,
                      proposal_for: Callable[[int], Proposal | None] | None = None,
                      planned: Callable[[int], FloatArray] | None = None) -> FloatArray:
        """The state predicted for slot ``target`` from the commit of slot ``j``.

        Slot ``j`` is committed. Later slots: a proposal already received; else the fast
        backup policy's guess of the in-flight computation for the slot (at the state that
        computation was given) or, with none in flight, at the predicted state; else what
        the buffer holds. ``proposal_for`` and ``planned`` default to the stage's (the
        native loop's driver passes what it offered and what the loop reported).
        """
        proposal_for = proposal_for or stage.proposal_for
        planned = planned or stage.planned
        j = commit.slot
        z = commit.x_predicted
        for s in range(j, target):
            got = proposal_for(s) if s > j else None
            if got is not None:
                u_s = got.u
            elif s > j and self.fallback is not None:
                u_s = stage.fallback_input(given.get(s, z))
            else:
                u_s = planned(s)
            z = self._step_model(z, u_s)
        return z

    def _slow_stage(self, x0: FloatArray, rng: np.random.Generator, notes: list[str],
                    cleanup: Callable[[], None]) -> tuple[NominalStage, WarmUp]:
        """The slow stage, warmed up on the first state (its first call's costs before
        instant 0); on failure ``cleanup`` runs before the exception propagates."""
        cfg = self.config
        slow = None
        try:
            slow = make_stage(
                cfg.executor, self.nominal, self.system.n_u, workers=cfg.workers,
                compute_time=cfg.nominal_compute_time, rng=rng,
                time_limit=cfg.nominal_time_limit, max_restarts=cfg.max_worker_restarts,
                warmup_timeout=cfg.warmup_timeout, reentrant=cfg.nominal_reentrant)
            warm = slow.warm_up(x0, cfg.warmup_timeout) if cfg.warmup_timeout > 0 else WarmUp()
        except BaseException:
            cleanup()
            if slow is not None:
                slow.close()
            raise
        if warm.error is not None:
            notes.append(f"warm-up: the nominal failed on the first state: {warm.error}")
        return slow, warm

    def _telemetry(self, recorder: TelemetryRecorder, last: FloatArray | None,
                   stopped: BaseException | None, stop_reason: str, warm: WarmUp,
                   slow: NominalStage | None, task: Callable[[FloatArray], Any] | None,
                   notes: list[str], *, depth: int = 0) -> Telemetry:
        """The record of a run: its steps, the last state (None: it was never read), why and
        how it ended; re-raises ``stopped`` with the record attached."""
        n_x = self.system.n_x
        states = [s.state for s in recorder.steps] + [
            last if last is not None else np.full(n_x, np.nan)]
        telemetry = recorder.finish(
            states[-1], self._h_of, stop_reason=stop_reason,
            stop_message=None if stopped is None else
            f"{type(stopped).__name__}: {stopped}".splitlines()[0][:300],
            warmup_time=warm.seconds,
            worker_restarts=slow.restarts if slow is not None else 0,
            task_met=self._task_met(task, np.array(states), notes), notes=tuple(notes),
            recovering=self._recovering(states))
        telemetry = self._robust_checks(telemetry)
        if stopped is None and self.shield.on_outside_region == "raise" and (
                telemetry.outside_region.any() or telemetry.model_error_exceeded.any()):
            stopped = OutsideRegionError(
                "Runtime.run: the run left the robust margin's region or its disturbance "
                "box (Telemetry.outside_region, model_error_exceeded; checked after the run): "
                "it carries no robust guarantee from there")
        return self._finished(telemetry, stopped, stacklevel=4 + depth)

    # -- the loop -----------------------------------------------------------------------
    def run(self, plant: Plant, steps: int, *, progress: bool = False,
            task: Callable[[FloatArray], Any] | None = None,
            on_unsafe_start: Literal["raise", "recover"] = "raise",
            trace: TraceRecorder | None = None) -> Telemetry:
        """Run ``steps`` sampling instants on ``plant`` (stops early when ``plant.done``).

        ``on_unsafe_start="recover"`` accepts a first state outside ``C_hat``: the fast
        stage's condition drives it back (:meth:`SafeController.reset
        <delayshield.controller.SafeController.reset>` states the rate), and
        ``Telemetry.recovering`` flags the instants before a measured state is in ``C_hat``
        again (``C_hat(c)`` with a :class:`~delayshield.robust.RobustMargin`).

        At each instant the driver sleeps to ``t0 + k T``, reads ``x(k)``, releases slot
        ``k`` to the plant, hands the slow stage's finished proposals to the fast stage,
        steps the fast stage (:meth:`~delayshield.runtime.fast.FastStage.step`) and starts
        a nominal computation when a worker is free. With ``config.loop="native"`` the
        instants run in the native loop's thread instead
        (:class:`~delayshield.runtime.native_loop.NativeLoop`).

        Parameters
        ----------
        plant : Plant
        steps : int
            Sampling instants (positive, at most the ``steps`` limit of
            :data:`delayshield.limits.LIMITS`).
        progress : bool
            Show a progress bar.
        task : callable, optional
            ``task(states) -> bool``: whether the run did what it was for (e.g. a
            scenario's ``task_met``); recorded as ``task_met`` in the telemetry and its
            verdict (None without a task).
        on_unsafe_start : {"raise", "recover"}
            What a first state outside ``C_hat`` does (see above).
        trace : TraceRecorder, optional
            Records the fast stage's inputs (:mod:`delayshield.runtime.trace`), to replay
            the run through another implementation of the fast stage (Python driver only).

        Returns
        -------
        Telemetry
            Its :meth:`~delayshield.runtime.telemetry.Telemetry.verdict` says whether the
            run was degraded; a degraded run also warns (:class:`DegradedRunWarning`).

        Raises
        ------
        UnsafeInitialStateError
            If the plant's first state is outside ``C_hat`` (``on_unsafe_start="raise"``).
        ShieldInfeasible
            With the shield's ``on_infeasible="raise"``, when a commit (or Step 2) has no
            permissive input; the workers are stopped first, and the exception's
            ``telemetry`` attribute holds the run up to that instant
            (``stop_reason="infeasible"``).
        InvalidInputError
            Step 2's nominal (the fallback, if given) raised or returned no valid input at
            the first state.
        NominalStageError
            The worker processes did not warm up in time or died more often than
            ``max_worker_restarts`` (``stop_reason="worker_error"``).
        Exception
            Any other exception that stops the loop (``plant.apply`` or
            ``plant.read_state`` raising or a non-finite measurement: ``"plant_error"``;
            the fallback raising: ``"fallback_error"``; the nominal raising in paper mode:
            ``"nominal_error"``; ``KeyboardInterrupt``: ``"interrupted"``; anything else:
            ``"error"``) is re-raised unchanged after the workers are stopped, with the
            run up to that instant attached as its ``telemetry`` attribute.
        """
        steps = as_int(steps, "steps", minimum=1, limit="steps", estimate=_run_cost)
        _check_memory(steps, self.system.n_x, self.system.n_u)
        if on_unsafe_start not in ("raise", "recover"):
            raise InvalidInputError(
                f"on_unsafe_start must be 'raise' or 'recover', got {on_unsafe_start!r}")
        cfg = self.config
        if not self.clock.virtual:  # a real-clock run lasts steps x period of wall time
            as_int(math.ceil(steps * cfg.period), "steps x period (seconds of real time)",
                   limit="real_time", estimate=lambda s: f"{s / 86400:.3g} days of wall time")
        if task is not None and not callable(task):
            raise InvalidInputError(f"task must be callable (states -> bool), got {task!r}")
        if cfg.loop == "native":
            if trace is not None:
                raise InvalidInputError("trace= records the Python driver's fast stage; the "
                                        "native loop records its own (Telemetry)")
            return self._run_native(plant, steps, progress=progress, task=task,
                                    require_safe=on_unsafe_start == "raise")
        system, clock = self.system, self.clock
        n_x, n_u = system.n_x, system.n_u
        T, tau_s, tau_h = float(cfg.period), cfg.tau_s, cfg.tau_h
        paper = cfg.mode == "paper"
        rng = np.random.default_rng(cfg.seed)
        x0 = read_measured_state(plant, system, "x(0)")
        notes: list[str] = []

        # the paper mode's nominal runs inline, under its wall-time limit
        inline = TimeLimitedCall(self.nominal, cfg.nominal_time_limit)
        try:
            stage = self.make_fast_stage(rng=rng, nominal=inline)
            init = self._step2(stage, x0, notes, require_safe=on_unsafe_start == "raise")
        except BaseException:
            inline.close()
            raise
        slow: NominalStage | None = None
        warm = WarmUp()
        if not paper:
            slow, warm = self._slow_stage(x0, rng, notes, inline.close)
        recorder = TelemetryRecorder(
            n_x, n_u, period=T, tau_s=tau_s, tau_h=tau_h, mode=cfg.mode,
            executor=cfg.executor, clock="virtual" if clock.virtual else "real",
            backup_chain=cfg.backup_chain, margin=float(self.shield.margin))
        given: dict[int, FloatArray] = {}  # slot -> state given to its latest computation

        bar = None
        if progress:
            from tqdm.auto import tqdm
            bar = tqdm(total=steps, desc=f"runtime ({cfg.mode})", unit="step")
        t0 = recorder.t0 = stage.start()
        if trace is not None:
            trace.started(stage, init, t0)
        perf = time.perf_counter
        stop_reason = "completed"
        stopped: BaseException | None = None
        x: FloatArray = x0
        read = True  # the last state the loop needed was read
        try:
            for k in range(steps):
                t_k = t0 + k * T
                clock.sleep_until(t_k)
                now = clock.now()
                read = False
                x = self._read(plant, k)
                read = True
                rel = stage.release(k)
                self._apply(plant, rel.u)
                f0 = perf()
                # the proposals that finished by now (validated by the slow stage)
                arrived = slow.poll(now) if slow is not None else ()
                if arrived:
                    stage.hand_over(arrived)
                try:
                    commit = stage.step(k, x, started=f0)
                finally:
                    if arrived:
                        self._record_outcomes(arrived, recorder, k, trace)
                if trace is not None:
                    trace.stepped(x, now, commit)
                recorder.record(StepRecord(k, now - t_k, x, rel, commit))
                if slow is not None and not slow.busy:
                    target = commit.slot + tau_h
                    z = self._target_state(stage, commit, target, given)
                    started = clock.now()
                    recorder.started(k, target, started)
                    given[target] = z
                    given.pop(commit.slot, None)
                    slow.submit(z, target, k, started)
                if bar is not None:
                    bar.update(1)
                if getattr(plant, "done", False):
                    stop_reason = "plant_done"
                    break
            read = False  # a failure of this last read loses only x(n)
            x = self._read(plant, len(recorder.steps))
            read = True
        except BaseException as exc:
            # whatever stopped step k (the shield, the plant, the fallback, Ctrl-C): keep
            # what was recorded up to it, attach it to the exception, re-raise
            stopped, stop_reason = exc, stop_reason_of(exc)
        finally:
            inline.close()
            if slow is not None:
                slow.close()
            if bar is not None:
                bar.close()

        return self._telemetry(recorder, x if read else None, stopped, stop_reason, warm,
                               slow, task, notes)

    def _run_native(self, plant: Plant, steps: int, *, progress: bool,
                    task: Callable[[FloatArray], Any] | None,
                    require_safe: bool) -> Telemetry:
        """:meth:`run` with the instants in the native loop's thread (see
        :mod:`~delayshield.runtime.native_loop`): stepped on the virtual clock (the Python
        driver's telemetry bit for bit), at its own deadlines on the real clock."""
        cfg = self.config
        system, clock = self.system, self.clock
        n_x, n_u = system.n_x, system.n_u
        T, tau_s, tau_h = float(cfg.period), cfg.tau_s, cfg.tau_h
        rng = np.random.default_rng(cfg.seed)
        x0 = read_measured_state(plant, system, "x(0)")
        notes: list[str] = []
        stage = self.make_fast_stage(rng=rng)
        assert isinstance(stage, NativeFastStage)
        init = self._step2(stage, x0, notes, require_safe=require_safe, depth=1)
        virtual = bool(clock.virtual)
        loop = NativeLoop(stage, steps=steps, stepped=virtual, realtime=cfg.realtime)
        try:
            loop.load(init)
        except BaseException:
            loop.close()
            raise
        slow, warm = self._slow_stage(x0, rng, notes, loop.close)
        recorder = TelemetryRecorder(
            n_x, n_u, period=T, tau_s=tau_s, tau_h=tau_h, mode=cfg.mode,
            executor=cfg.executor, clock="virtual" if virtual else "real",
            backup_chain=cfg.backup_chain, margin=float(self.shield.margin), loop="native")
        mirror = ProposalTable(n_u, stage.plan_slots)  # what was offered: the slow stage's
        given: dict[int, FloatArray] = {}                # guess of the slots ahead
        bar = None
        if progress:
            from tqdm.auto import tqdm
            bar = tqdm(total=steps, desc="runtime (native loop)", unit="step")
        perf = time.perf_counter

        def hand_over(arrived: list[NominalOutcome], k: int) -> None:
            for o in arrived:
                if o.plan is None:
                    recorder.finished(o, "failed")
                    continue
                recorder.finished(o, "on_time" if o.slot - tau_s >= k else "late")
                loop.offer(o.slot, o.plan, start=o.start_instant)
                mirror.offer(o.slot, o.plan, o.start_instant, k + tau_s)

        def take(rec: LoopRecord, latency: float | None = None) -> None:
            commit = rec.step_commit(tau_s)
            if latency is not None and rec.commit is not None:
                commit = commit.replace(latency=latency)
            recorder.record(StepRecord(rec.instant, rec.lateness, rec.state, rec.release,
                                       commit))
            recorder.stale(rec.instant, rec.stale, rec.state_age)
            mirror.take(rec.instant + tau_s)

        def submit(rec: LoopRecord, started: float) -> None:
            commit = rec.commit
            if commit is None or slow.busy:
                return
            target = commit.slot + tau_h
            z = self._target_state(stage, commit, target, given, proposal_for=mirror.peek,
                                   planned=lambda s: rec.planned[s - commit.slot])
            recorder.started(rec.instant, target, started)
            given[target] = z
            given.pop(commit.slot, None)
            slow.submit(z, target, rec.instant, started)

        stop_reason = "completed"
        stopped: BaseException | None = None
        x: FloatArray = x0
        read = True
        try:
            if virtual:
                t0 = recorder.t0 = clock.now()
                loop.start(t0)
                for k in range(steps):
                    t_k = t0 + k * T
                    clock.sleep_until(t_k)
                    now = clock.now()
                    read = False
                    x = self._read(plant, k)
                    read = True
                    loop.write_state(x, now)
                    f0 = perf()
                    arrived = slow.poll(now)
                    hand_over(arrived, k)
                    duration = (-1.0 if cfg.fast_compute_time is None
                                else sample_seconds(cfg.fast_compute_time, rng,
                                                    "fast_compute_time"))
                    loop.advance(k, now, duration)
                    (rec,) = loop.read()
                    self._apply(plant, rec.release.u)
                    if rec.stopped:
                        raise loop.failure(rec)
                    assert rec.commit is not None
                    clock.advance(rec.commit.duration)  # type: ignore[attr-defined]
                    take(rec, perf() - f0)
                    submit(rec, clock.now())
                    if bar is not None:
                        bar.update(1)
                    if getattr(plant, "done", False):
                        stop_reason = "plant_done"
                        break
            else:
                t0 = recorder.t0 = loop.start()
                clock.sleep_until(t0 - T / 2)
                x = self._read(plant, 0)
                loop.write_state(x, clock.now())
                done = 0
                while done < steps:
                    pause = t0 + (done + 0.25) * T - clock.now()
                    if pause > 0:  # no spinning: the loop's thread keeps the time
                        time.sleep(pause)
                    recs = loop.read()
                    for rec in recs:  # each release in slot order, each once
                        self._apply(plant, rec.release.u)
                    if recs:
                        read = False
                        x = self._read(plant, done + len(recs))
                        read = True
                        loop.write_state(x, clock.now())
                    now = clock.now()
                    hand_over(slow.poll(now), done + len(recs))
                    for rec in recs:
                        if rec.stopped:
                            x, read = rec.state, True
                            raise loop.failure(rec)
                        take(rec)
                        done += 1
                    if bar is not None:
                        bar.update(len(recs))
                    if recs:
                        submit(recs[-1], now)
                    if getattr(plant, "done", False):
                        stop_reason = "plant_done"
                        break
                    if not recs and not loop.info()["running"]:
                        break
            read = False
            x = self._read(plant, len(recorder.steps))
            read = True
        except BaseException as exc:
            stopped, stop_reason = exc, stop_reason_of(exc)
        finally:
            loop.stop()
            info = loop.info()
            loop.close()
            slow.close()
            if bar is not None:
                bar.close()
        recorder.realtime = {key: info[key] for key in ("sched_fifo", "memory_locked",
                                                         "dropped", "rejected")}
        return self._telemetry(recorder, x if read else None, stopped, stop_reason, warm,
                               slow, task, notes, depth=1)

    def _step2(self, stage: FastStageBase, x0: FloatArray, notes: list[str], *,
               require_safe: bool = True, depth: int = 0) -> InitialInputs:
        """Step 2 on ``stage`` with the fallback (else the nominal) under the time limit;
        an uncertified (best-effort) chain is noted and warned about."""
        cfg = self.config
        name = "fallback(x)" if self.fallback is not None else "nominal(x)"
        call = TimeLimitedCall(self.fallback if self.fallback is not None else self.nominal,
                               cfg.nominal_time_limit, name)
        try:
            init = stage.reset(x0, nominal=call, name=name, require_safe=require_safe)
        finally:
            call.close()
        if not init.certified:
            worst = min(r.psi for r in init.results)
            notes.append(
                f"Step 2: no input reached the margin {float(self.shield.margin):g} at the "
                f"first state (largest psi_r found {worst:.3g}); the initial inputs are "
                "uncertified (best effort)")
            warnings.warn(f"Runtime.run: {notes[-1]}", UnattainableMarginWarning
                          if self.shield.margin > 0 else DegradedRunWarning,
                          stacklevel=3 + depth)
        return init

    @staticmethod
    def _finished(telemetry: Telemetry, stopped: BaseException | None, *,
                  stacklevel: int = 3) -> Telemetry:
        """Attach the record to the exception that stopped the run and re-raise it; warn
        about a degraded run."""
        if stopped is not None:
            try:
                stopped.telemetry = telemetry  # type: ignore[attr-defined]
            except AttributeError:  # pragma: no cover - an exception without a __dict__
                pass
            raise stopped
        verdict = telemetry.verdict()
        if verdict.degraded:
            warnings.warn("Runtime.run: the run was degraded: " + "; ".join(verdict.reasons),
                          DegradedRunWarning, stacklevel=stacklevel)
        return telemetry

    def _recovering(self, states: list[FloatArray]) -> NDArray[np.bool_]:
        """From the start until a measured state is in ``C_hat`` (to ``1e-9``; ``C_hat(c)``
        with a :class:`~delayshield.robust.RobustMargin`)."""
        robust = self.shield.robust_margin
        out = np.zeros(len(states), dtype=bool)
        for i, x in enumerate(states):
            if robust is not None:
                if np.all(np.isfinite(x)) and robust.in_tightened_set(x, tol=1e-9):
                    break
            elif all(b.in_safe_set(x, tol=1e-9) for b in self.barriers):
                break
            out[i] = True
        return out

    def _robust_checks(self, telemetry: Telemetry) -> Telemetry:
        """The robust margin's hypotheses over the recorded run (both drivers, after the
        run): per instant the measured state, the prediction chain through the inputs of
        slots ``k .. k + tau_s - 1`` (released, or committed for slots after the run), the
        state the commit was certified at and the committed input against the region and
        input box; the disturbance ``x(k + 1) - f(x(k), applied(k))`` against ``W``."""
        monitor = self._monitor
        if monitor is None or not telemetry.steps:
            return telemetry
        m = monitor.margin
        assert m.region is not None
        n, tau_s = telemetry.steps, self.config.tau_s
        xs, applied, committed = telemetry.states, telemetry.applied, telemetry.u_committed
        outside = np.zeros(n, dtype=bool)
        exceeded = np.zeros(n, dtype=bool)
        stale = telemetry._stale
        for k in range(n):
            x = xs[k]
            if not np.all(np.isfinite(x)):
                outside[k] = True
                continue
            slots = [applied[j] if j < n else committed[j - tau_s]
                     for j in range(k, k + tau_s)]
            inflight = np.array(slots, dtype=float).T.reshape(-1, tau_s)
            u = committed[k] if not stale[k] and np.all(np.isfinite(committed[k])) else (
                inflight[:, -1])
            excess = monitor.excess(x, inflight, u)
            if not stale[k]:
                excess = max(excess, 0.0 if m.covers(telemetry.x_predicted[k]) else math.inf)
            outside[k] = excess > 0.0
            if k + 1 <= n and np.all(np.isfinite(xs[k + 1])):
                exceeded[k] = monitor.disturbance_excess(xs[k + 1], monitor.one_step) > 0.0
        return replace(telemetry, outside_region=outside, model_error_exceeded=exceeded)

    @staticmethod
    def _task_met(task: Callable[[FloatArray], Any] | None, states: FloatArray,
                  notes: list[str]) -> bool | None:
        if task is None:
            return None
        try:
            return bool(task(states.copy()))
        except Exception as exc:  # the record matters more than the task's verdict
            notes.append(f"task(states) raised {type(exc).__name__}: {exc}")
            return None

    def _read(self, plant: Plant, k: int) -> FloatArray:
        try:
            return read_measured_state(plant, self.system, f"x({k})")
        except BaseException as exc:
            tag_source(exc, "plant")
            raise

    @staticmethod
    def _apply(plant: Plant, u: FloatArray) -> None:
        try:
            plant.apply(u)
        except BaseException as exc:
            tag_source(exc, "plant")
            raise
