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
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from .._fast import FastFunction
from ..barrier import HighOrderCBF, min_h_function
from ..errors import InvalidInputError, ShieldInfeasible
from ..native import build_or_fall_back
from ..shield import CompiledFilter, Shield, ShieldResult
from ..system import DiscreteSystem
from .clock import Clock, RealClock, VirtualClock
from .fast import Commit, FastStage, FastStageBase, PaperStage
from .native_stage import NativeFastStage, native_stage_problem
from .plant import Plant, read_measured_state
from .stages import EXECUTORS, NominalOutcome, make_stage
from .telemetry import StepRecord, Telemetry, TelemetryRecorder
from .timing import ComputeTime, Never
from .trace import TraceRecorder

__all__ = ["FAST_STAGES", "RUNTIME_MODES", "Runtime", "RuntimeConfig"]

FloatArray = NDArray[np.float64]
RUNTIME_MODES: tuple[str, ...] = ("two_stage", "paper")
"""Modes of :class:`Runtime`."""
FAST_STAGES: tuple[str, ...] = ("auto", "native", "python")
"""Values of :attr:`RuntimeConfig.fast_stage`."""


def _int(value: Any, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise InvalidInputError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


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
    nominal_compute_time, fast_compute_time : ComputeTime, optional
        Simulated compute times (virtual clock only); ``None``: the measured wall time.
    seed : int, optional
        Seed of the compute-time samples.
    fast_stage : {"auto", "native", "python"}
        How the fast stage runs. ``"native"``: one native call per instant
        (:class:`~delayshield.runtime.native_stage.NativeFastStage`: prediction, proposal
        or backup policy, shield, commit and backup chain in C); it needs the compiled
        filter with a native solver and a symbolic backup policy (a ``casadi.Function``, or
        a Python function CasADi can trace; in paper mode a symbolic nominal), and raises
        otherwise. ``"python"``: :class:`~delayshield.runtime.fast.FastStage` (the compiled
        filter called from Python). ``"auto"``: native when the settings allow it without
        tracing, else Python. Both give the same commits bit for bit.
    """

    period: float
    shield_delay: int = 1
    nominal_delay: int = 1
    mode: Literal["two_stage", "paper"] = "two_stage"
    backup_chain: int = 1
    executor: Literal["simulated", "thread", "process"] = "thread"
    workers: int = 1
    nominal_compute_time: ComputeTime | None = None
    fast_compute_time: ComputeTime | None = None
    seed: int | None = None
    fast_stage: Literal["auto", "native", "python"] = "auto"

    def __post_init__(self) -> None:
        if not (isinstance(self.period, (int, float)) and math.isfinite(self.period)
                and self.period > 0):
            raise InvalidInputError(f"period must be a positive number of seconds, got "
                                    f"{self.period!r}")
        _int(self.shield_delay, "shield_delay", 1)
        _int(self.nominal_delay, "nominal_delay", 1 if self.mode == "two_stage" else 0)
        _int(self.backup_chain, "backup_chain", 0)
        _int(self.workers, "workers", 1)
        if self.mode not in RUNTIME_MODES:
            raise InvalidInputError(f"mode must be one of {RUNTIME_MODES}, got {self.mode!r}")
        if self.executor not in EXECUTORS:
            raise InvalidInputError(f"executor must be one of {EXECUTORS}, got "
                                    f"{self.executor!r}")
        if self.executor != "simulated" and (self.nominal_compute_time is not None
                                             or self.fast_compute_time is not None):
            raise InvalidInputError("simulated compute times need executor='simulated' (the "
                                    "virtual clock); real executors measure them")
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
        input flagged uncertified.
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
        if self.shield.barriers[0].system.n_x != system.n_x:
            raise InvalidInputError("the shield's state dimension differs from the system's")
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
        """How the fast stage runs (see :attr:`RuntimeConfig.fast_stage`)."""
        self._native: NativeFastStage | None = None

    def _choose_fast_backend(self) -> Literal["native", "python"]:
        cfg = self.config
        if cfg.fast_stage == "python":
            return "python"
        want = cfg.fast_stage == "native"
        if self.compiled is None:
            problem: str | None = "the shield is not compiled (backend='python' or no C " \
                                  "compiler)"
        else:
            problem = native_stage_problem(self.compiled, self.fallback, self.system,
                                           mode=cfg.mode, nominal=self.nominal, trace=want)
        if problem is not None and want:
            raise InvalidInputError(f"fast_stage='native' is not possible: {problem}")
        return "python" if problem is not None else "native"

    # -- helpers ------------------------------------------------------------------------
    def _h_of(self, x: FloatArray) -> float:
        return float(self._h(x)[0][0])

    def _step_model(self, x: FloatArray, u: FloatArray) -> FloatArray:
        return self._f(x, u)[0].copy()

    def make_fast_stage(self, *, clock: Clock | None = None,
                        rng: np.random.Generator | None = None) -> FastStageBase:
        """The fast stage this runtime drives, for a driver of your own (a ROS timer).

        A :class:`~delayshield.runtime.native_stage.NativeFastStage` when
        :attr:`fast_backend` is ``"native"``; else a
        :class:`~delayshield.runtime.fast.PaperStage` in paper mode or a
        :class:`~delayshield.runtime.fast.FastStage`, configured from :attr:`config`
        (delay, backup chain, fast compute time), the shield and the fallback.

        Parameters
        ----------
        clock : Clock, optional
            Default: the runtime's clock.
        rng : numpy.random.Generator, optional
            Draws the simulated compute times (default: seeded with ``config.seed``).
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
                                   trace=cfg.fast_stage == "native", **common)
        if cfg.mode == "paper":
            return PaperStage(self.system, shield, nominal=self.nominal,
                              nominal_compute_time=cfg.nominal_compute_time, **common)
        return FastStage(self.system, shield, **common)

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
                      given: dict[int, FloatArray]) -> FloatArray:
        """The state predicted for slot ``target`` from the commit of slot ``j``.

        Slot ``j`` is committed. Later slots: a proposal already received; else the fast
        backup policy's guess of the in-flight computation for the slot (at the state that
        computation was given) or, with none in flight, at the predicted state; else what
        the buffer holds.
        """
        j = commit.slot
        z = commit.x_predicted
        for s in range(j, target):
            got = stage.proposal_for(s) if s > j else None
            if got is not None:
                u_s = got.u
            elif s > j and self.fallback is not None:
                u_s = stage.fallback_input(given.get(s, z))
            else:
                u_s = stage.planned(s)
            z = self._step_model(z, u_s)
        return z

    # -- the loop -----------------------------------------------------------------------
    def run(self, plant: Plant, steps: int, *, progress: bool = False,
            trace: TraceRecorder | None = None) -> Telemetry:
        """Run ``steps`` sampling instants on ``plant`` (stops early when ``plant.done``).

        At each instant the driver sleeps to ``t0 + k T``, reads ``x(k)``, releases slot
        ``k`` to the plant, hands the slow stage's finished proposals to the fast stage,
        steps the fast stage (:meth:`FastStage.step`) and starts a nominal computation
        when a worker is free.

        Returns
        -------
        Telemetry

        Raises
        ------
        UnsafeInitialStateError
            If the plant's first state is outside ``C_hat``.
        ShieldInfeasible
            With the shield's ``on_infeasible="raise"``, when a commit (or Step 2) has no
            permissive input; the workers are stopped first, and the exception's
            ``telemetry`` attribute holds the run up to that instant
            (``stop_reason="infeasible"``).
        """
        steps = _int(steps, "steps", 1)
        cfg = self.config
        system, clock = self.system, self.clock
        n_x, n_u = system.n_x, system.n_u
        T, tau_s, tau_h = float(cfg.period), cfg.tau_s, cfg.tau_h
        paper = cfg.mode == "paper"
        rng = np.random.default_rng(cfg.seed)
        x0 = read_measured_state(plant, system, "x(0)")

        stage = self.make_fast_stage(rng=rng)
        # Step 2: chained-permissive inputs for slots 0 .. tau_s - 1 and their backups
        init = stage.reset(x0, nominal=self.fallback if self.fallback is not None
                           else self.nominal)
        slow = None if paper else make_stage(
            cfg.executor, self.nominal, n_u, workers=cfg.workers,
            compute_time=cfg.nominal_compute_time, rng=rng)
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
        infeasible: ShieldInfeasible | None = None
        x = x0
        try:
            for k in range(steps):
                t_k = t0 + k * T
                clock.sleep_until(t_k)
                now = clock.now()
                x = read_measured_state(plant, system, f"x({k})")
                rel = stage.release(k)
                plant.apply(rel.u)
                f0 = perf()
                # the proposals that finished by now (validated by the slow stage)
                arrived = slow.poll(now) if slow is not None else ()
                for o in arrived:
                    if o.plan is not None:
                        stage.offer_validated(o.slot, o.plan, o.start_instant)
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
            x = read_measured_state(plant, system, f"x({len(recorder.steps)})")
        except ShieldInfeasible as exc:
            # the commit of step k found no permissive input: keep what was recorded
            infeasible, stop_reason = exc, "infeasible"
        finally:
            if slow is not None:
                slow.close()
            if bar is not None:
                bar.close()

        telemetry = recorder.finish(x, self._h_of, stop_reason=stop_reason)
        if infeasible is not None:
            infeasible.telemetry = telemetry  # type: ignore[attr-defined]
            raise infeasible
        return telemetry

