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
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from .._fast import FastFunction
from .._tracing import as_nominal_output, as_vector
from ..barrier import HighOrderCBF, min_h_function
from ..controller import initial_inputs
from ..delay import Predictor
from ..errors import (
    DegradedRunWarning,
    InvalidInputError,
    NominalStageError,
    NominalTimeoutError,
    ShieldInfeasible,
    SizeLimitError,
    UnattainableMarginWarning,
)
from ..native import build_or_fall_back
from ..shield import CompiledFilter, Shield, ShieldResult
from ..system import DiscreteSystem, require_same_model
from ..validation import as_int, as_number, as_seed
from .actuator import ActuatorBuffer
from .clock import Clock, RealClock, VirtualClock
from .plant import Plant
from .stages import (
    EXECUTORS,
    MAX_WORKER_RESTARTS,
    NOMINAL_TIME_LIMIT,
    WARMUP_TIMEOUT,
    TimeLimitedCall,
    WarmUp,
    make_stage,
    validated_plan,
)
from .telemetry import Telemetry
from .timing import ComputeTime, Never, as_compute_time, sample_seconds

__all__ = ["RUNTIME_MODES", "Runtime", "RuntimeConfig"]

FloatArray = NDArray[np.float64]
RUNTIME_MODES: tuple[str, ...] = ("two_stage", "paper")
"""Modes of :class:`Runtime`."""


_SOURCE = "_delayshield_source"  # the part of the loop an exception came from
_STOP_REASONS = {"plant": "plant_error", "fallback": "fallback_error",
                 "nominal": "nominal_error", "stage": "worker_error"}


def _tag(exc: BaseException, source: str) -> None:
    """Remember where ``exc`` came from (the first tag wins), for ``stop_reason``."""
    if getattr(exc, _SOURCE, None) is None:
        try:
            setattr(exc, _SOURCE, source)
        except AttributeError:  # pragma: no cover - an exception type without a __dict__
            pass


def stop_reason_of(exc: BaseException) -> str:
    """The ``stop_reason`` of a run that ``exc`` ended (see :class:`Telemetry`)."""
    if isinstance(exc, ShieldInfeasible):
        return "infeasible"
    if isinstance(exc, KeyboardInterrupt):
        return "interrupted"
    if isinstance(exc, NominalStageError):
        return "worker_error"
    return _STOP_REASONS.get(getattr(exc, _SOURCE, None) or "", "error")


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
    nominal_compute_time: ComputeTime | None = None
    fast_compute_time: ComputeTime | None = None
    seed: int | None = None
    warmup_timeout: float = WARMUP_TIMEOUT
    nominal_time_limit: float | None = NOMINAL_TIME_LIMIT
    max_worker_restarts: int = MAX_WORKER_RESTARTS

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
        if self.mode not in RUNTIME_MODES:
            raise InvalidInputError(f"mode must be one of {RUNTIME_MODES}, got {self.mode!r}")
        if self.executor not in EXECUTORS:
            raise InvalidInputError(f"executor must be one of {EXECUTORS}, got "
                                    f"{self.executor!r}")
        if self.executor != "simulated" and (self.nominal_compute_time is not None
                                             or self.fast_compute_time is not None):
            raise InvalidInputError("simulated compute times need executor='simulated' (the "
                                    "virtual clock); real executors measure them")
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
        # eq. 18 over the shield's delay; its inputs column-major (n_u, tau_s), slot order
        self._predict = FastFunction(Predictor(system, config.tau_s).function)
        self._f = FastFunction(system.function)

    # -- helpers ------------------------------------------------------------------------
    def _h_of(self, x: FloatArray) -> float:
        return float(self._h(x)[0][0])

    def _step_model(self, x: FloatArray, u: FloatArray) -> FloatArray:
        return self._f(x, u)[0].copy()

    def _validated_nominal(self, fn: Callable[[FloatArray], Any], x: FloatArray,
                           name: str) -> FloatArray:
        try:
            return as_nominal_output(fn(x.copy()), self.system.n_u, name, state=x)
        except BaseException as exc:
            _tag(exc, "fallback" if name.startswith("fallback") else "nominal")
            raise

    @staticmethod
    def _read(plant: Plant, n_x: int, k: int) -> FloatArray:
        try:
            return as_vector(plant.read_state(), n_x, f"plant state x({k})")
        except BaseException as exc:
            _tag(exc, "plant")
            raise

    @staticmethod
    def _apply(plant: Plant, u: FloatArray) -> None:
        try:
            plant.apply(u)
        except BaseException as exc:
            _tag(exc, "plant")
            raise

    def _chain(self, x_pred: FloatArray, result: ShieldResult) -> list[tuple[FloatArray, bool]]:
        """Certified backups for the slots after the commit (Step 2's chain)."""
        out: list[tuple[FloatArray, bool]] = []
        x, u = x_pred, result.u
        for _ in range(self.config.backup_chain):
            x = self._step_model(x, u)
            try:
                uh = (self._validated_nominal(self.fallback, x, "fallback(x)")
                      if self.fallback is not None else u)
                res = self.filter(x, uh)
            except ShieldInfeasible:
                break
            if not res.certified:
                break
            u = res.u
            out.append((u, True))
        return out

    # -- the loop -----------------------------------------------------------------------
    def run(self, plant: Plant, steps: int, *, progress: bool = False,
            task: Callable[[FloatArray], Any] | None = None,
            on_unsafe_start: Literal["raise", "recover"] = "raise") -> Telemetry:
        """Run ``steps`` sampling instants on ``plant`` (stops early when ``plant.done``).

        ``on_unsafe_start="recover"`` accepts a first state outside ``C_hat``: the fast
        stage's condition drives it back (:meth:`SafeController.reset
        <delayshield.controller.SafeController.reset>` states the rate), and
        ``Telemetry.recovering`` flags the instants before a measured state is in ``C_hat``
        again.

        Returns
        -------
        Telemetry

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
        system, clock = self.system, self.clock
        n_x, n_u = system.n_x, system.n_u
        T, tau_s, tau_h, L = float(cfg.period), cfg.tau_s, cfg.tau_h, cfg.backup_chain
        paper = cfg.mode == "paper"
        rng = np.random.default_rng(cfg.seed)
        if task is not None and not callable(task):
            raise InvalidInputError(f"task must be callable (states -> bool), got {task!r}")
        x0 = as_vector(plant.read_state(), n_x, "plant state x(0)")
        notes: list[str] = []

        # Step 2: chained-permissive inputs for slots 0 .. tau_s - 1 and their backups
        init_name = "fallback(x)" if self.fallback is not None else "nominal(x)"
        inline = TimeLimitedCall(self.nominal, cfg.nominal_time_limit)
        init_call = (TimeLimitedCall(self.fallback, cfg.nominal_time_limit, init_name)
                     if self.fallback is not None else inline)
        def first_input(x: FloatArray) -> FloatArray:
            try:
                raw = init_call(x.copy())
            except Exception as exc:  # the user's controller: named, with the state
                raise InvalidInputError(
                    f"Step 2: {init_name} raised at {x.tolist()} ({type(exc).__name__}: "
                    f"{exc}); the initial inputs need a {init_name[:-3]} that answers at the "
                    "first state") from exc
            plan, err = validated_plan(raw, n_u, x)
            if plan is None:
                raise InvalidInputError(f"Step 2: {init_name} at {x.tolist()}: {err}")
            return plan[0]

        try:
            init = initial_inputs(
                system, self.barriers, self.filter, first_input, x0, tau_s + L,
                allow_uncertified=self.shield.on_infeasible == "best_effort",
                require_safe=on_unsafe_start == "raise")
        finally:
            if init_call is not inline:
                init_call.close()
        if not init.certified:
            worst = min(r.psi for r in init.results)
            notes.append(
                f"Step 2: no input reached the margin {float(self.shield.margin):g} at the "
                f"first state (largest psi_r found {worst:.3g}); the initial inputs are "
                "uncertified (best effort)")
            warnings.warn(f"Runtime.run: {notes[-1]}", UnattainableMarginWarning
                          if self.shield.margin > 0 else DegradedRunWarning, stacklevel=2)
        buffer = ActuatorBuffer(n_u)
        buffer.load_initial(init.inputs[:tau_s], certified=init.certified,
                            backups=[(init.inputs[i], init.results[i].certified)
                                     for i in range(tau_s, tau_s + L)])
        last_proposal: FloatArray = init.results[tau_s - 1].u_nominal.copy()
        last_age_start = -1

        stage = None
        try:
            stage = None if paper else make_stage(
                cfg.executor, self.nominal, n_u, workers=cfg.workers,
                compute_time=cfg.nominal_compute_time, rng=rng,
                time_limit=cfg.nominal_time_limit, max_restarts=cfg.max_worker_restarts,
                warmup_timeout=cfg.warmup_timeout)
            # the workers' first call (imports, JIT, a network's first inference) before
            # instant 0, not in the loop's first periods
            warm = (stage.warm_up(x0, cfg.warmup_timeout)
                    if stage is not None and cfg.warmup_timeout > 0 else WarmUp())
        except BaseException:
            inline.close()
            if stage is not None:
                stage.close()
            raise
        if warm.error is not None:
            notes.append(f"warm-up: the nominal failed on the first state: {warm.error}")
        inline_rng = rng

        # recorders
        lateness = np.zeros(steps)
        states = np.zeros((steps + 1, n_x))
        applied = np.zeros((steps, n_u))
        applied_source = np.empty(steps, dtype=object)
        applied_certified = np.zeros(steps, dtype=bool)
        x_pred = np.zeros((steps, n_x))
        prop_source = np.empty(steps, dtype=object)
        prop_age = np.full(steps, -1, dtype=np.int64)
        u_nom = np.zeros((steps, n_u))
        u_com = np.zeros((steps, n_u))
        active = np.zeros(steps, dtype=bool)
        certified = np.zeros(steps, dtype=bool)
        psi = np.zeros(steps)
        fast_latency = np.zeros(steps)
        fast_duration = np.zeros(steps)
        chain_latency = np.zeros(steps)
        overrun = np.zeros(steps, dtype=bool)
        comps: dict[int, list[Any]] = {}  # start_instant -> [slot, started, finished, status]
        errors: list[str] = []
        # slot -> (start instant, input, index in its plan) of the freshest arrived proposal
        received: dict[int, tuple[int, FloatArray, int]] = {}
        given: dict[int, FloatArray] = {}  # slot -> state given to its latest computation

        bar = None
        if progress:
            from tqdm.auto import tqdm
            bar = tqdm(total=steps, desc=f"runtime ({cfg.mode})", unit="step")
        n = steps
        t0 = clock.now()
        perf = time.perf_counter
        plan = np.zeros(n_u * tau_s)  # slots k .. k + tau_s - 1, column-major (n_u, tau_s)
        predict = self._predict
        stop_reason = "completed"
        stopped: BaseException | None = None
        k = recorded = 0
        try:
            for k in range(steps):
                t_k = t0 + k * T
                clock.sleep_until(t_k)
                now = clock.now()
                lateness[k] = now - t_k
                x = self._read(plant, n_x, k)
                states[k] = x
                recorded = k
                rel = buffer.release(k)
                self._apply(plant, rel.u)
                applied[k] = rel.u
                applied_source[k] = rel.source
                applied_certified[k] = rel.certified

                # proposals that finished by now
                f0 = perf()
                if stage is not None:
                    for o in stage.poll(now):
                        rec = comps[o.start_instant]
                        rec[2] = o.finished
                        if o.plan is None:
                            rec[3] = "failed"
                            if len(errors) < 10:
                                errors.append(f"instant {o.start_instant}: {o.error}")
                            continue
                        rec[3] = "on_time" if o.slot - tau_s >= k else "late"
                        if o.start_instant > last_age_start:
                            last_proposal, last_age_start = o.plan[0], o.start_instant
                        for i in range(o.plan.shape[0]):
                            s_i = o.slot + i
                            if s_i < k + tau_s:
                                continue  # that slot's fast stage has run
                            old = received.get(s_i)
                            if old is None or o.start_instant > old[0]:
                                received[s_i] = (o.start_instant, o.plan[i], i)

                # fast stage
                j = k + tau_s
                plan[:n_u] = rel.u
                for i in range(1, tau_s):
                    plan[i * n_u:(i + 1) * n_u] = buffer.planned(k + i)
                xh = predict(x, plan)[0].copy()
                extra = 0.0
                prop = received.pop(j, None)
                if paper:
                    n0 = perf()
                    try:
                        plan_k, err = validated_plan(inline(xh.copy()), n_u, xh)
                    except NominalTimeoutError as exc:  # abandoned: like an overrun
                        plan_k, err = None, str(exc)
                    except BaseException as exc:  # the nominal raised: the run stops
                        _tag(exc, "nominal")
                        raise
                    if plan_k is not None:
                        uh, src, age = plan_k[0], "inline", 0
                    else:
                        if len(errors) < 10:
                            errors.append(f"instant {k}: {err}")
                        uh, src, age = self._fallback_input(xh, last_proposal), "held", -1
                    # the nominal's own time (its thread's hand-over excluded), the
                    # fallback's when it stood in
                    measured_nominal = (inline.last_elapsed if src == "inline"
                                        else perf() - n0)
                    extra = (measured_nominal if cfg.nominal_compute_time is None
                             else sample_seconds(cfg.nominal_compute_time, inline_rng,
                                                 "nominal_compute_time"))
                    last_proposal = uh
                elif prop is not None:
                    uh, src, age = prop[1], ("fresh" if prop[2] == 0 else "plan"), j - prop[0]
                elif self.fallback is not None:
                    uh = self._validated_nominal(self.fallback, xh, "fallback(x)")
                    src, age = "backup_policy", 0
                else:
                    uh, src = last_proposal, "held"
                    age = j - last_age_start if last_age_start >= 0 else -1
                result = self.filter(xh, uh)
                measured = perf() - f0
                fast_latency[k] = measured
                duration = (measured if cfg.fast_compute_time is None
                            else sample_seconds(cfg.fast_compute_time, rng,
                                                "fast_compute_time")) + extra
                fast_duration[k] = duration
                if clock.virtual:
                    clock.advance(duration)  # type: ignore[attr-defined]
                commit_at = clock.now()
                ok = buffer.commit(j, result.u, certified=result.certified, at=commit_at,
                                   deadline=t0 + j * T)
                overrun[k] = not ok
                if ok and L:
                    # the backup chain, in the slack after the commit (it is needed only
                    # from slot j + 1 on)
                    b0 = perf()
                    buffer.chain_backups(j, self._chain(xh, result))
                    chain_latency[k] = perf() - b0
                x_pred[k] = xh
                prop_source[k] = src
                prop_age[k] = age
                u_nom[k] = uh
                u_com[k] = result.u
                active[k] = result.modified
                certified[k] = result.certified
                psi[k] = result.psi
                for s in [s for s in received if s <= j]:
                    del received[s]

                # slow stage
                if stage is not None and not stage.busy:
                    target = j + tau_h
                    z = xh
                    for s in range(j, target):
                        # slot j is committed. Later slots: a proposal already received;
                        # else the fast backup policy's guess of the in-flight computation
                        # for the slot (at the state that computation was given) or, with
                        # none in flight, at the predicted state; else what the buffer holds
                        got = received.get(s) if s > j else None
                        if got is not None:
                            u_s = got[1]
                        elif s > j and self.fallback is not None:
                            u_s = self._validated_nominal(
                                self.fallback, given.get(s, z), "fallback(x)")
                        else:
                            u_s = buffer.planned(s)
                        z = self._step_model(z, u_s)
                    started = clock.now()
                    comps[k] = [target, started, math.inf, "unfinished"]
                    given[target] = z
                    given.pop(j, None)
                    stage.submit(z, target, k, started)
                if bar is not None:
                    bar.update(1)
                if getattr(plant, "done", False):
                    n = k + 1
                    stop_reason = "plant_done"
                    break
            k = n  # a failure of this last read loses only x(n)
            states[n] = self._read(plant, n_x, n)
            recorded = n
        except BaseException as exc:
            # whatever stopped step k (the shield, the plant, the fallback, Ctrl-C): keep
            # what was recorded up to it, attach it to the exception, re-raise
            stopped, stop_reason, n = exc, stop_reason_of(exc), k
            if recorded < n:  # x(k) was never read
                states[n] = np.nan
        finally:
            inline.close()
            if stage is not None:
                stage.close()
            if bar is not None:
                bar.close()

        starts = sorted(comps)
        h = np.array([self._h_of(states[i]) for i in range(n + 1)])
        recovering = np.zeros(n + 1, dtype=bool)
        for i in range(n + 1):  # from the start until a measured state is in C_hat
            if all(b.in_safe_set(states[i], tol=1e-9) for b in self.barriers):
                break
            recovering[i] = True
        telemetry = Telemetry(
            period=T, tau_s=tau_s, tau_h=tau_h, mode=cfg.mode, executor=cfg.executor,
            clock="virtual" if clock.virtual else "real", backup_chain=L,
            margin=float(self.shield.margin),
            time=np.arange(n, dtype=np.float64) * T, lateness=lateness[:n],
            states=states[:n + 1], h=h,
            applied=applied[:n], applied_source=applied_source[:n].astype(str),
            applied_certified=applied_certified[:n],
            target_slot=np.arange(n, dtype=np.int64) + tau_s, x_predicted=x_pred[:n],
            proposal_source=prop_source[:n].astype(str), proposal_age=prop_age[:n],
            u_nominal=u_nom[:n], u_committed=u_com[:n], shield_active=active[:n],
            certified=certified[:n], psi=psi[:n], fast_latency=fast_latency[:n],
            chain_latency=chain_latency[:n],
            fast_duration=fast_duration[:n], fast_overrun=overrun[:n],
            nominal_start_instant=np.array(starts, dtype=np.int64),
            nominal_slot=np.array([comps[s][0] for s in starts], dtype=np.int64),
            nominal_started=np.array([comps[s][1] - t0 for s in starts], dtype=float),
            nominal_finished=np.array([comps[s][2] - t0 for s in starts], dtype=float),
            nominal_status=np.array([comps[s][3] for s in starts], dtype=str),
            nominal_errors=tuple(errors), stop_reason=stop_reason, recovering=recovering,
            stop_message=None if stopped is None else
            f"{type(stopped).__name__}: {stopped}".splitlines()[0][:300],
            warmup_time=warm.seconds,
            worker_restarts=stage.restarts if stage is not None else 0,
            task_met=self._task_met(task, states[:n + 1], notes), notes=tuple(notes))
        if stopped is not None:
            try:
                stopped.telemetry = telemetry  # type: ignore[attr-defined]
            except AttributeError:  # pragma: no cover - an exception without a __dict__
                pass
            raise stopped
        verdict = telemetry.verdict()
        if verdict.degraded:
            warnings.warn("Runtime.run: the run was degraded: " + "; ".join(verdict.reasons),
                          DegradedRunWarning, stacklevel=2)
        return telemetry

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

    def _fallback_input(self, xh: FloatArray, last: FloatArray) -> FloatArray:
        if self.fallback is not None:
            return self._validated_nominal(self.fallback, xh, "fallback(x)")
        return last
