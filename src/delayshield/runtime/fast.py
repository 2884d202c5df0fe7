"""The fast stage: one object per deployment that turns a measured state into a commit.

At sampling instant ``k`` (period ``T``) the fast stage

1. **releases** slot ``k`` (:meth:`FastStage.release`): the input committed to it in time,
   else the certified backup chained for it, else the last value (flagged uncertified);
2. **steps** (:meth:`FastStage.step`): predicts ``xhat(k + tau_s)`` from the measured
   ``x(k)`` and the inputs committed to slots ``k .. k + tau_s - 1`` (eq. 18), takes the
   freshest proposal for slot ``j = k + tau_s`` (else the fast backup policy at ``xhat``,
   else the last proposal held), filters it with the shield at ``xhat`` (eqs. 20-21),
   commits it to slot ``j`` when the commit is in time (before ``t0 + j T``), and chains
   certified backups for the next ``backup_chain`` slots (Step 2's construction).

The stage owns the actuator buffer, the predictor, the filter, the backup chain and the
table of proposals (:meth:`FastStage.offer`); it does not own the clock's schedule or the
slow nominal stage: a driver calls :meth:`~FastStage.release` and :meth:`~FastStage.step`
once per instant (:class:`~delayshield.runtime.Runtime`, a ROS timer callback, a test).
:meth:`FastStageBase.reset` is Step 2. :class:`PaperStage` is the paper's single-stage
controller (the nominal runs inside the stage, ``tau_s = tau_h = tau``).

The native fast stage (:class:`~delayshield.runtime.native_stage.NativeFastStage`), the
native real-time loop and the exported C fast stage (``ds_fast_init / ds_fast_release /
ds_fast_step``) implement the same rules; one recorded run replayed through each gives
equal arrays.

Examples
--------
>>> from delayshield import Shield
>>> from delayshield.runtime import FastStage, VirtualClock
>>> from delayshield.systems import unicycle
>>> system = unicycle.make_system()
>>> stage = FastStage(system, Shield(unicycle.make_barrier(system)), period=0.05,
...                   fallback=unicycle.nominal, clock=VirtualClock())
>>> init = stage.reset(unicycle.X0)
>>> t0 = stage.start()
>>> stage.release(0).source
'initial'
>>> commit = stage.step(0, unicycle.X0, [0.1])  # a proposal for slot 1
>>> commit.slot, commit.source, commit.certified, commit.accepted
(1, 'fresh', True, True)
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from .._fast import FastFunction
from .._tracing import as_nominal_output, as_nonnegative_int, as_vector
from ..barrier import HighOrderCBF
from ..controller import InitialInputs, initial_inputs
from ..delay import Predictor
from ..errors import (
    InvalidInputError,
    NominalTimeoutError,
    ShieldInfeasible,
    UnsafeInitialStateError,
)
from ..native.fast_layout import PROPOSAL_SOURCES
from ..shield import CompiledFilter, Shield, ShieldResult
from ..system import DiscreteSystem
from ._records import FrozenRecord, field_properties
from .actuator import ActuatorBuffer, Release
from .clock import Clock, RealClock
from .stages import validated_plan
from .telemetry import tag_source
from .timing import ComputeTime, Fixed, sample_seconds

__all__ = ["PLAN_SLOTS", "PROPOSAL_SOURCES", "Commit", "FastStage", "FastStageBase",
           "PaperStage", "Proposal", "ProposalSource", "ProposalTable"]

FloatArray = NDArray[np.float64]
ProposalSource = Literal["fresh", "plan", "held", "backup_policy", "inline", "stale_state"]
_set = object.__setattr__
PLAN_SLOTS = 256
"""Slots ahead of the next commit a proposal may be for; entries further out are dropped
(the native stage's table has this many entries)."""


def _seconds_of(model: ComputeTime | None, measured: float, rng: np.random.Generator,
                name: str) -> float:
    """The duration a compute time model gives (``measured`` without one). A
    :class:`~delayshield.runtime.timing.Fixed` one is read without a draw (it takes no
    random numbers, so the result is the same); the model is read at every call (a replay
    replaces it)."""
    if model is None:
        return measured
    if model.__class__ is Fixed:
        return float(model.seconds)
    return sample_seconds(model, rng, name)


@field_properties
class Proposal(FrozenRecord):
    """A nominal input offered for one slot.

    Attributes
    ----------
    slot : int
        The slot the input is meant for.
    u : (n_u,) ndarray
    start : int
        The instant its computation started (``-1``: Step 2's nominal).
    index : int
        Its position in the plan it came with (0: the plan's first entry).
    """

    __slots__ = ()
    _fields = ("slot", "u", "start", "index")
    if TYPE_CHECKING:
        slot: int
        u: FloatArray
        start: int
        index: int

    def __init__(self, slot: int, u: FloatArray, start: int, index: int = 0) -> None:
        _set(self, "_v", (slot, u, start, index))


class ProposalTable:
    """The freshest proposal per slot, and the proposal held when a slot has none.

    For each slot the entry from the computation that started latest wins; entries for a
    slot whose commit has run (``slot < open_slot``) or more than ``capacity`` slots ahead
    of it are dropped. The held proposal is the first entry of the latest-started plan
    that arrived (Step 2's nominal until one does).
    """

    def __init__(self, n_u: int, capacity: int = PLAN_SLOTS) -> None:
        self.n_u = int(n_u)
        self.capacity = as_nonnegative_int(capacity, "capacity", allow_zero=False)
        self._entries: dict[int, Proposal] = {}
        self.held: Proposal | None = None

    def clear(self, held: Proposal | None = None) -> None:
        self._entries.clear()
        self.held = held

    def offer(self, slot: int, plan: FloatArray, start: int, open_slot: int) -> None:
        """Record the ``(N, n_u)`` plan of a computation started at ``start`` for slots
        ``slot .. slot + N - 1`` (validated by the caller)."""
        held = self.held
        if held is None or start > held.start:
            self.held = Proposal(slot, plan[0], start, 0)
        entries = self._entries
        last = open_slot + self.capacity
        for i in range(plan.shape[0]):
            s = slot + i
            if s < open_slot or s >= last:
                continue
            old = entries.get(s)
            if old is None or start > old.start:
                entries[s] = Proposal(s, plan[i], start, i)

    def take(self, slot: int) -> Proposal | None:
        """Remove and return the entry for ``slot`` (with every older slot's)."""
        p = self._entries.pop(slot, None)
        if self._entries:
            for s in [s for s in self._entries if s <= slot]:
                del self._entries[s]
        return p

    def peek(self, slot: int) -> Proposal | None:
        """The entry for ``slot``, left in the table."""
        return self._entries.get(slot)

    def drop(self, slot: int, *, start: int) -> None:
        """Remove the entry for ``slot`` if it came from the computation started at
        ``start`` (an instant that failed takes its own proposal back)."""
        p = self._entries.get(slot)
        if p is not None and p.start == start:
            del self._entries[slot]


@field_properties
class Commit(FrozenRecord):
    """What the fast stage did at one instant (immutable; :meth:`replace` makes a changed
    copy).

    Attributes
    ----------
    instant : int
        The sampling instant ``k``.
    slot : int
        ``j = k + tau_s``, the slot committed.
    x_predicted : (n_x,) ndarray
        ``xhat(j)`` (eq. 18), where the input was certified.
    u_nominal : (n_u,) ndarray
        The filtered proposal.
    u : (n_u,) ndarray
        The shield's answer (eqs. 20-21).
    source : {"fresh", "plan", "held", "backup_policy", "inline"}
        Where ``u_nominal`` came from (see :class:`~delayshield.runtime.Telemetry`).
    age : int
        Slots between the instant the proposal's computation started and ``j`` (``-1``:
        none had arrived; 0 for the backup policy and inline).
    modified, certified : bool
        The shield replaced the proposal; ``u`` is certified at ``x_predicted``.
    psi : float
        ``min_i psi_r^i(x_predicted, u)``.
    accepted : bool
        The commit reached the actuator before slot ``j``'s release time (else it was
        refused: a fast-stage overrun, and the slot releases its backup).
    at : float
        Clock time of the commit.
    duration : float
        The duration that timed the commit (simulated on a virtual clock when a compute
        time is configured, else the measured one).
    latency : float
        Measured wall time of the stage from its start to the commit (seconds).
    chain : int
        Certified backups chained after the commit.
    chain_latency : float
        Measured wall time of the backup chain (seconds; 0 when none ran).
    error : str or None
        Paper mode: why the inline nominal failed (the held or backup input was used).
    """

    __slots__ = ()
    _fields = ("instant", "slot", "x_predicted", "u_nominal", "u", "source", "age",
               "modified", "certified", "psi", "accepted", "at", "duration", "latency",
               "chain", "chain_latency", "error")
    if TYPE_CHECKING:
        instant: int
        slot: int
        x_predicted: FloatArray
        u_nominal: FloatArray
        u: FloatArray
        source: ProposalSource
        age: int
        modified: bool
        certified: bool
        psi: float
        accepted: bool
        at: float
        duration: float
        latency: float
        chain: int
        chain_latency: float
        error: str | None

    def __init__(self, instant: int, slot: int, x_predicted: FloatArray,
                 u_nominal: FloatArray, u: FloatArray, source: ProposalSource, age: int,
                 modified: bool, certified: bool, psi: float, accepted: bool, at: float,
                 duration: float, latency: float, chain: int, chain_latency: float,
                 error: str | None = None) -> None:
        _set(self, "_v", (instant, slot, x_predicted, u_nominal, u, source, age, modified,
                          certified, psi, accepted, at, duration, latency, chain,
                          chain_latency, error))


class FastStageBase:
    """What every fast stage shares: settings, validation, Step 2, the model and fallback.

    Subclasses (:class:`FastStage` in Python,
    :class:`~delayshield.runtime.native_stage.NativeFastStage` as one native call) implement
    :meth:`load`, :meth:`start`, :meth:`offer`, :meth:`release`, :meth:`step`,
    :meth:`planned` and :meth:`proposal_for` with the same rules. The parameters are
    :class:`FastStage`'s.
    """

    mode = "two_stage"
    backend = "python"

    def __init__(self, system: DiscreteSystem, shield: Shield | CompiledFilter, *,
                 period: float, shield_delay: int = 1, backup_chain: int = 1,
                 fallback: Callable[[FloatArray], Any] | None = None,
                 barriers: Sequence[HighOrderCBF] | None = None,
                 clock: Clock | None = None, compute_time: ComputeTime | None = None,
                 rng: np.random.Generator | None = None,
                 plan_slots: int = PLAN_SLOTS,
                 shield_state: Literal["predicted", "augmented"] = "predicted",
                 predict_steps: int | None = None,
                 filter: Callable[[FloatArray, FloatArray], ShieldResult] | None = None
                 ) -> None:
        if not isinstance(system, DiscreteSystem):
            raise InvalidInputError(f"system must be a DiscreteSystem, got "
                                    f"{type(system).__name__}")
        self.compiled: CompiledFilter | None
        if isinstance(shield, CompiledFilter):
            self.shield, self.compiled = shield.shield, shield
        elif isinstance(shield, Shield):
            self.shield, self.compiled = shield, None
        else:
            raise InvalidInputError(f"shield must be a Shield or CompiledFilter, got "
                                    f"{type(shield).__name__}")
        if not (isinstance(period, (int, float)) and np.isfinite(period) and period > 0):
            raise InvalidInputError(f"period must be a positive number of seconds, got "
                                    f"{period!r}")
        if fallback is not None and not callable(fallback):
            raise InvalidInputError("fallback must be callable (x -> u) or None")
        self.system = system
        self.barriers = tuple(barriers) if barriers is not None else tuple(self.shield.barriers)
        self.period = float(period)
        self.tau_s = as_nonnegative_int(shield_delay, "shield_delay", allow_zero=False)
        self.backup_chain = as_nonnegative_int(backup_chain, "backup_chain")
        self.plan_slots = as_nonnegative_int(plan_slots, "plan_slots", allow_zero=False)
        self.fallback = fallback
        self.clock: Clock = clock if clock is not None else RealClock()
        if compute_time is not None and not self.clock.virtual:
            raise InvalidInputError("a simulated compute time needs a virtual clock")
        self.compute_time = compute_time
        self.rng = rng if rng is not None else np.random.default_rng()
        if shield_state not in ("predicted", "augmented"):
            raise InvalidInputError(f"shield_state must be 'predicted' or 'augmented', got "
                                    f"{shield_state!r}")
        if shield_state == "augmented" and self.backup_chain:
            raise InvalidInputError("the augmented shield state has no backup chain "
                                    "(backup_chain=0)")
        self.shield_state = shield_state
        n_s = system.n_x + (self.tau_s * system.n_u if shield_state == "augmented" else 0)
        if self.shield.barriers[0].system.n_x != n_s:
            raise InvalidInputError("the shield's state dimension differs from the system's")
        self.predict_steps = (self.tau_s if predict_steps is None else as_nonnegative_int(
            predict_steps, "predict_steps"))
        if self.predict_steps not in (0, self.tau_s):
            raise InvalidInputError(f"predict_steps must be tau_s = {self.tau_s} (eq. 18) or "
                                    f"0 (the uncompensated controller), got {predict_steps!r}")
        if filter is not None and not callable(filter):
            raise InvalidInputError("filter must be callable: (x, u_H) -> ShieldResult")
        self.filter: Callable[[Any, Any], ShieldResult] = filter if filter is not None else (
            self.compiled.filter if self.compiled is not None else self.shield.filter)
        self._f = FastFunction(system.function)
        self.t0: float | None = None

    # -- helpers ------------------------------------------------------------------------
    def _duration(self, measured: float) -> float:
        """The duration that times a commit: the configured compute time, else measured."""
        return _seconds_of(self.compute_time, measured, self.rng, "fast_compute_time")

    def model_step(self, x: FloatArray, u: FloatArray) -> FloatArray:
        """``f(x, u)`` of the model (a new array)."""
        return self._f(x, u)[0].copy()

    def fallback_input(self, x: FloatArray) -> FloatArray:
        """The backup policy's input at ``x``, validated (requires a ``fallback``); an
        exception is tagged ``"fallback"`` (the run's ``stop_reason``)."""
        assert self.fallback is not None
        try:
            return as_nominal_output(self.fallback(x.copy()), self.system.n_u, "fallback(x)",
                                     state=x)
        except BaseException as exc:
            tag_source(exc, "fallback")
            raise

    def _plan_of(self, plan: Any) -> FloatArray:
        """An offered proposal as a validated ``(N, n_u)`` plan."""
        n_u = self.system.n_u
        try:
            arr = np.array(plan, dtype=float)
        except (TypeError, ValueError):
            arr = np.full(0, np.nan)
        if arr.ndim < 2:
            arr = arr.reshape(1, -1)
        if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] != n_u or not np.all(
                np.isfinite(arr)):
            raise InvalidInputError(f"a proposal must be a finite ({n_u},) input or (N, "
                                    f"{n_u}) plan, got {np.asarray(plan).tolist()!r}")
        return arr

    # -- the interface ------------------------------------------------------------------
    def reset(self, x0: Any, *, nominal: Callable[[FloatArray], Any] | None = None,
              name: str | None = None, require_safe: bool = True) -> InitialInputs:
        """Step 2: chained-permissive inputs for slots ``0 .. tau_s - 1`` and their backups.

        Parameters
        ----------
        x0 : (n_x,) array_like
            The measured initial state (must lie in ``C_hat``; in the tightened set
            ``C_hat(c)`` with a shield on a :class:`~delayshield.robust.RobustMargin`).
        nominal : callable, optional
            ``x -> u`` (or a plan) for the chain; default the ``fallback``. Its input at the
            last slot's state is the proposal held until one arrives.
        name : str, optional
            How the messages call ``nominal`` (default ``"fallback(x)"`` or
            ``"nominal(x)"``).
        require_safe : bool
            Refuse an ``x0`` outside ``C_hat`` (default); ``False`` chains permissive inputs
            from any ``x0`` (a recovery start, see :func:`~delayshield.controller.initial_inputs`).

        Returns
        -------
        InitialInputs
            ``tau_s + backup_chain`` chained inputs (the first ``tau_s`` fill the slots).

        Raises
        ------
        UnsafeInitialStateError
            If ``x0`` is not in ``C_hat`` (``C_hat(c)``), with ``require_safe``.
        ShieldInfeasible
            If the chain has no permissive input (with ``on_infeasible="raise"``).
        InvalidInputError
            If the chain's nominal raised or returned no valid input.
        """
        n_x, n_u, tau_s, L = self.system.n_x, self.system.n_u, self.tau_s, self.backup_chain
        x0v = as_vector(x0, n_x, "plant state x(0)")
        chain_nominal = nominal if nominal is not None else self.fallback
        if chain_nominal is None:
            raise InvalidInputError("reset needs a nominal for Step 2 (or a fallback)")
        label = name if name is not None else (
            "nominal(x)" if nominal is not None else "fallback(x)")

        def first_input(x: FloatArray) -> FloatArray:
            try:
                raw = chain_nominal(x.copy())
            except Exception as exc:  # the user's controller: named, with the state
                raise InvalidInputError(
                    f"Step 2: {label} raised at {x.tolist()} ({type(exc).__name__}: "
                    f"{exc}); the initial inputs need a {label[:-3]} that answers at the "
                    "first state") from exc
            plan, err = validated_plan(raw, n_u, x)
            if plan is None:
                raise InvalidInputError(f"Step 2: {label} at {x.tolist()}: {err}")
            return plan[0]

        robust = self.shield.robust_margin
        if robust is not None:  # its theorem starts in the tightened set C_hat(c)
            short = robust.tightened_deficits(x0v)
            if short and require_safe:
                b, levels, c = short[0]
                raise UnsafeInitialStateError(
                    f"x0 = {x0v.tolist()} is not in the tightened set C_hat(c) of barrier "
                    f"{b.name!r}, where the robust margin's guarantee starts: psi_j(x0, 0) "
                    f"= {levels.tolist()}, thresholds c_j = {c.tolist()}")
            require_safe = require_safe and not short
        init = initial_inputs(
            self.system, self.barriers, self.filter, first_input, x0v, tau_s + L,
            allow_uncertified=self.shield.on_infeasible == "best_effort",
            require_safe=require_safe)
        self.load(init)
        return init

    def load(self, init: InitialInputs) -> None:
        """Load Step 2's answer (:meth:`FastStageBase.reset` does; for a chain computed
        elsewhere)."""
        raise NotImplementedError

    def start(self, t0: float | None = None) -> float:
        """Set the time origin (slot ``j`` is released at ``t0 + j T``); default now."""
        raise NotImplementedError

    def offer(self, slot: int, plan: Any, *, start: int) -> None:
        """Offer a proposal (see :meth:`FastStage.offer`)."""
        self.offer_validated(int(slot), self._plan_of(plan), int(start))

    def offer_validated(self, slot: int, plan: FloatArray, start: int) -> None:
        """:meth:`FastStageBase.offer` of a plan already validated: a finite
        C-contiguous float64 ``(N, n_u)`` array (the slow stage's outcomes are)."""
        raise NotImplementedError

    def hand_over(self, outcomes: Sequence[Any]) -> None:
        """Offer the plans of the slow stage's finished computations, in order
        (:class:`~delayshield.runtime.stages.NominalOutcome`: ``slot``, ``plan``,
        ``start_instant``; those without a plan are skipped): :meth:`offer_validated` for
        each (the native stage hands them over with its next call)."""
        for o in outcomes:
            if o.plan is not None:
                self.offer_validated(o.slot, o.plan, o.start_instant)

    def release(self, k: int) -> Release:
        """Release slot ``k``; apply the returned input now, in slot ``k``."""
        raise NotImplementedError

    def predict(self, k: int, x: Any) -> FloatArray:
        """``xhat(k + tau_s)`` (eq. 18) from ``x(k)`` and the inputs of slots ``k .. k +
        tau_s - 1`` as things stand: the state the step of instant ``k`` certifies at, for
        a nominal that must see it before it proposes (an agent in a Gymnasium loop).
        Before or after :meth:`release` of slot ``k`` (the same state)."""
        raise NotImplementedError

    def advance(self, x: Any, proposal: FloatArray | None = None) -> tuple[Release, Commit]:
        """The paper's controller on a virtual clock with zero compute time: release the
        next slot ``k`` and step instant ``k`` at ``t0 + k T`` (``proposal``: a validated
        ``(n_u,)`` float array for slot ``k + tau_s``).

        An instant that fails changes nothing: when the step raises (the nominal,
        ``ShieldInfeasible``), the release is undone and the proposal dropped, so the
        controller that drives the stage can be stepped again at the same instant.
        """
        raise NotImplementedError

    def load_inputs(self, inputs: Any, *, certified: bool = True) -> None:
        """Restart the slots with ``(tau_s, n_u)`` inputs in flight for slots ``0 ..
        tau_s - 1`` (oldest first; no backups: ``backup_chain`` must be 0), then
        :meth:`start` at the clock's time: a controller's Step 2, or the inputs a pickled
        controller had in flight."""
        raise NotImplementedError

    def inflight(self) -> FloatArray:
        """The inputs the next ``tau_s`` slots to release will release as things stand,
        ``(tau_s, n_u)``, oldest first (the inputs in flight of a controller)."""
        raise NotImplementedError

    def _inputs_of(self, inputs: Any) -> FloatArray:
        tau_s, n_u = self.tau_s, self.system.n_u
        if self.backup_chain:
            raise InvalidInputError("load_inputs loads no backups (backup_chain must be 0); "
                                    "use reset or load")
        try:
            rows = np.array(inputs, dtype=float).reshape(tau_s, n_u)
        except (TypeError, ValueError):
            raise InvalidInputError(f"inputs in flight must be ({tau_s}, {n_u}), got "
                                    f"{np.shape(inputs)}") from None
        if not np.all(np.isfinite(rows)):
            raise InvalidInputError("inputs in flight must be finite")
        return rows

    def step(self, k: int, x: Any, proposal: Any = None, *,
             started: float | None = None) -> Commit:
        """The fast stage of instant ``k`` (see :meth:`FastStage.step`)."""
        raise NotImplementedError

    def planned(self, slot: int) -> FloatArray:
        """The input ``slot`` will release as things stand."""
        raise NotImplementedError

    def proposal_for(self, slot: int) -> Proposal | None:
        """The proposal the table holds for ``slot`` (not removed; None for a slot whose
        commit has run)."""
        raise NotImplementedError


class FastStage(FastStageBase):
    """The certified fast stage in Python (see the module documentation).

    Parameters
    ----------
    system : DiscreteSystem
        The model (prediction, backup chain).
    shield : Shield or CompiledFilter
        The filter: a :class:`~delayshield.shield.CompiledFilter` (one native call) or a
        :class:`~delayshield.shield.Shield` (its Python filter). Its ``on_infeasible``
        policy applies: ``"raise"`` makes :meth:`step` raise
        :class:`~delayshield.errors.ShieldInfeasible`; ``"best_effort"`` commits the best
        input flagged uncertified.
    period : float
        ``T`` in seconds: slot ``j``'s commit deadline is ``t0 + j T``.
    shield_delay : int
        ``tau_s >= 1``.
    backup_chain : int
        Certified backups chained with each commit.
    fallback : callable, optional
        ``x -> u``: the fast backup policy for a slot without a proposal (and the backup
        chain's nominal); default: hold the last proposal.
    barriers : sequence of HighOrderCBF, optional
        For Step 2's check of ``x(0)`` (default: the shield's).
    clock : Clock, optional
        Times the commits (default :class:`~delayshield.runtime.RealClock`). On a virtual
        clock the stage advances it by each step's duration.
    compute_time : ComputeTime, optional
        Virtual clock only: the simulated duration of each step (default: measured).
    rng : numpy.random.Generator, optional
        Draws ``compute_time``.
    plan_slots : int
        Capacity of the proposal table (:data:`PLAN_SLOTS`).
    """

    def __init__(self, system: DiscreteSystem, shield: Shield | CompiledFilter, **kwargs: Any
                 ) -> None:
        super().__init__(system, shield, **kwargs)
        n_u = system.n_u
        self.buffer = ActuatorBuffer(n_u)
        self.proposals = ProposalTable(n_u, self.plan_slots)
        # eq. 18 over tau_s steps (or none: the uncompensated controller); its inputs
        # column-major (n_u, tau_s), slot order
        self._predict = (FastFunction(Predictor(system, self.tau_s).function)
                         if self.predict_steps else None)
        self._plan = np.zeros(n_u * self.tau_s)
        self._next_commit = self.tau_s
        self._undo: tuple[Any, ...] | None = None
        self._ready = False

    def planned(self, slot: int) -> FloatArray:
        """The input ``slot`` will release as things stand (see
        :meth:`ActuatorBuffer.planned`)."""
        return self.buffer.planned(slot)

    def proposal_for(self, slot: int) -> Proposal | None:
        """The proposal the table holds for ``slot`` (not removed; None for a slot whose
        commit has run)."""
        return None if slot < self.open_slot else self.proposals.peek(slot)

    @property
    def open_slot(self) -> int:
        """The first slot whose commit has not run (proposals for earlier ones are dropped)."""
        return max(self._next_commit, self.buffer.next_slot - 1 + self.tau_s)

    def _chain(self, x_pred: FloatArray, result: ShieldResult) -> list[tuple[FloatArray, bool]]:
        """Certified backups for the slots after the commit (Step 2's chain)."""
        out: list[tuple[FloatArray, bool]] = []
        x, u = x_pred, result.u
        for _ in range(self.backup_chain):
            x = self.model_step(x, u)
            try:
                uh = self.fallback_input(x) if self.fallback is not None else u
                res = self.filter(x, uh)
            except ShieldInfeasible:
                break
            if not res.certified:
                break
            u = res.u
            out.append((u, True))
        return out

    # -- the interface ------------------------------------------------------------------
    def load(self, init: InitialInputs) -> None:
        """Load Step 2's answer (:meth:`FastStageBase.reset` does; for a chain computed
        elsewhere)."""
        tau_s, L = self.tau_s, self.backup_chain
        if init.inputs.shape[0] != tau_s + L:
            raise InvalidInputError(f"Step 2 must give tau_s + backup_chain = {tau_s + L} "
                                    f"inputs, got {init.inputs.shape[0]}")
        self.buffer = ActuatorBuffer(self.system.n_u)
        self.buffer.load_initial(init.inputs[:tau_s], certified=init.certified,
                                 backups=[(init.inputs[i], init.results[i].certified)
                                          for i in range(tau_s, tau_s + L)])
        self.proposals.clear(Proposal(tau_s - 1, init.results[tau_s - 1].u_nominal.copy(), -1))
        self._next_commit = tau_s
        self._undo = None
        self.t0 = None
        self._ready = True

    def start(self, t0: float | None = None) -> float:
        """Set the time origin (slot ``j`` is released at ``t0 + j T``); default now."""
        if not self._ready:
            raise InvalidInputError("call reset(x0) before start()")
        self.t0 = float(self.clock.now() if t0 is None else t0)
        return self.t0

    def offer(self, slot: int, plan: Any, *, start: int) -> None:
        """Offer a proposal: ``(n_u,)`` for ``slot`` or an ``(N, n_u)`` plan for slots
        ``slot .. slot + N - 1``, from a computation started at instant ``start``.

        For each slot the proposal of the latest-started computation wins; slots whose
        commit has run are ignored. The plan's first entry becomes the held proposal when
        its computation is the latest to arrive.
        """
        self.offer_validated(int(slot), self._plan_of(plan), int(start))

    def offer_validated(self, slot: int, plan: FloatArray, start: int) -> None:
        self.proposals.offer(slot, plan, start, self.open_slot)

    def release(self, k: int) -> Release:
        """Release slot ``k`` (see :meth:`ActuatorBuffer.release`); apply the returned
        input now, in slot ``k``."""
        return self.buffer.release(k)

    def _fill_plan(self, k: int) -> FloatArray:
        """The inputs of slots ``k .. k + tau_s - 1`` into the plan (slot ``k``: the input
        released last when it has been released)."""
        buffer, n_u, plan = self.buffer, self.system.n_u, self._plan
        nxt = buffer.next_slot
        if k == nxt - 1:
            last = buffer.last
            assert last is not None
            plan[:n_u] = last.u
        elif k == nxt:
            plan[:n_u] = buffer.planned(k)
        else:
            raise InvalidInputError(f"instant {k} is not the current one (the next slot to "
                                    f"release is {nxt})")
        for i in range(1, self.tau_s):
            plan[i * n_u:(i + 1) * n_u] = buffer.planned(k + i)
        return plan

    def _predict_at(self, x: Any, plan: FloatArray) -> FloatArray:
        if self._predict is None:  # the uncompensated controller acts at x(k)
            return np.array(x, dtype=float)
        return self._predict(x, plan)[0].copy()

    def predict(self, k: int, x: Any) -> FloatArray:
        if not self._ready:
            raise InvalidInputError("call reset(x0) before predict()")
        xv = as_vector(x, self.system.n_x, "x")
        return self._predict_at(xv, self._fill_plan(k))

    def advance(self, x: Any, proposal: FloatArray | None = None) -> tuple[Release, Commit]:
        if self.t0 is None:
            raise InvalidInputError("call reset(x0) and start() before advance()")
        buffer, proposals = self.buffer, self.proposals
        k = buffer.next_slot
        saved, held, next_commit = buffer.snapshot(), proposals.held, self._next_commit
        rel = buffer.release(k)
        try:
            if proposal is not None:
                self.offer_validated(k + self.tau_s, proposal.reshape(1, -1), k)
            clock = self.clock
            if clock.virtual:
                clock.sleep_until(self.t0 + k * self.period)
            commit = self.step(k, x)
        except BaseException:
            buffer.restore(saved)
            proposals.held = held
            proposals.drop(k + self.tau_s, start=k)
            raise
        self._undo = (saved, held, k, next_commit)
        return rel, commit

    def undo_advance(self) -> None:
        """Undo the last successful :meth:`advance` (its release and its commit), as if it
        had not happened: for a caller whose own part of the instant failed after the
        stage's (a Gymnasium env whose ``step`` raised), so that it can step the same
        instant again. Its proposal is not offered again (the caller offers it anew).

        Raises
        ------
        InvalidInputError
            Without such an advance since the last undo, load or reset.
        """
        undo = self._undo
        if undo is None or self.buffer.next_slot != undo[2] + 1 or self.backup_chain:
            raise InvalidInputError("undo_advance undoes the last advance only (without "
                                    "backups)")
        saved, held, k, next_commit = undo
        self.buffer.uncommit(k + self.tau_s)
        self.buffer.restore(saved)
        self.proposals.held = held
        self._next_commit = next_commit
        self._undo = None

    def load_inputs(self, inputs: Any, *, certified: bool = True) -> None:
        rows = self._inputs_of(inputs)
        self.buffer = ActuatorBuffer(self.system.n_u)
        self.buffer.load_initial(rows, certified=certified)
        self.proposals.clear(Proposal(self.tau_s - 1, rows[-1].copy(), -1))
        self._next_commit = self.tau_s
        self._undo = None
        self.t0 = None
        self._ready = True
        self.start()  # now: a clock reused by an earlier run has moved on

    def inflight(self) -> FloatArray:
        buffer = self.buffer
        nxt = buffer.next_slot
        return np.array([buffer.planned(nxt + i) for i in range(self.tau_s)]).reshape(
            self.tau_s, self.system.n_u)

    def _select(self, k: int, j: int, xh: FloatArray
                ) -> tuple[FloatArray, ProposalSource, int, float, str | None]:
        """(u_H, source, age, extra duration, error) for slot ``j``."""
        prop = self.proposals.take(j)
        if prop is not None:
            return prop.u, ("fresh" if prop.index == 0 else "plan"), j - prop.start, 0.0, None
        if self.fallback is not None:
            return self.fallback_input(xh), "backup_policy", 0, 0.0, None
        held = self.proposals.held
        assert held is not None
        return held.u, "held", (j - held.start if held.start >= 0 else -1), 0.0, None

    def step(self, k: int, x: Any, proposal: Any = None, *,
             started: float | None = None) -> Commit:
        """The fast stage of instant ``k`` at the measured state ``x(k)`` (after
        :meth:`release` of slot ``k``).

        Parameters
        ----------
        k : int
        x : (n_x,) array_like
        proposal : (n_u,) array_like, optional
            A proposal for slot ``k + tau_s`` arriving now (offered with ``start=k``).
        started : float, optional
            ``time.perf_counter()`` when this instant's fast work began (the commit's
            measured duration counts from it); default: now.

        Returns
        -------
        Commit

        Raises
        ------
        ShieldInfeasible
            With ``on_infeasible="raise"`` when no permissive input exists (nothing is
            committed).
        """
        f0 = time.perf_counter() if started is None else started
        if self.t0 is None:
            raise InvalidInputError("call reset(x0) and start() before step()")
        buffer = self.buffer
        if buffer.next_slot != k + 1:
            raise InvalidInputError(f"step({k}) must follow release({k}); the next slot to "
                                    f"release is {buffer.next_slot}")
        if proposal is not None:
            self.offer(k + self.tau_s, proposal, start=k)
        j = k + self.tau_s
        plan = self._fill_plan(k)
        xh = self._predict_at(x, plan)
        uh, src, age, extra, error = self._select(k, j, xh)
        if self.shield_state == "augmented":  # Prop. 1: [x(k), inputs of slots k ..]
            result = self.filter(np.concatenate([np.asarray(x, dtype=float), plan]), uh)
        else:
            result = self.filter(xh, uh)
        measured = time.perf_counter() - f0
        duration = self._duration(measured) + extra
        clock = self.clock
        if clock.virtual:
            if duration:
                clock.advance(duration)  # type: ignore[attr-defined]
        at = clock.now()
        ok = buffer.commit_validated(j, result.u, certified=result.certified, at=at,
                                     deadline=self.t0 + j * self.period)
        self._next_commit = j + 1
        chain, chain_latency = 0, 0.0
        if ok and self.backup_chain:
            # in the slack after the commit: needed only from slot j + 1 on
            b0 = time.perf_counter()
            backups = self._chain(xh, result)
            buffer.chain_backups(j, backups)
            chain_latency = time.perf_counter() - b0
            chain = len(backups)
        return Commit(instant=k, slot=j, x_predicted=xh, u_nominal=uh, u=result.u, source=src,
                      age=age, modified=result.modified, certified=result.certified,
                      psi=result.psi, accepted=ok, at=at, duration=duration,
                      latency=measured, chain=chain, chain_latency=chain_latency,
                      error=error)


class PaperStage(FastStage):
    """The paper's controller as a fast stage: the nominal runs inside it.

    ``tau_s = tau_h = tau``: at instant ``k`` the nominal is called on ``xhat(k + tau)``
    and its input filtered and committed; if it returns an invalid input or times out
    (:class:`~delayshield.errors.NominalTimeoutError`, e.g. under
    :class:`~delayshield.runtime.stages.TimeLimitedCall`), the fallback (at ``xhat``) or
    the last input is used (source ``"held"``) and the error is recorded; if it raises, the
    exception stops the run (tagged ``"nominal"``). Its compute time counts towards the
    commit's deadline: the stage falls behind when it does not fit in ``tau`` periods.

    Parameters
    ----------
    nominal : callable
        ``H(x) -> u`` (or a plan; its first entry is used).
    nominal_compute_time : ComputeTime, optional
        Virtual clock only: the nominal's simulated compute time (default: measured).
    **kwargs
        As :class:`FastStage`.
    """

    mode = "paper"

    def __init__(self, system: DiscreteSystem, shield: Shield | CompiledFilter, *,
                 nominal: Callable[[FloatArray], Any],
                 nominal_compute_time: ComputeTime | None = None, **kwargs: Any) -> None:
        super().__init__(system, shield, **kwargs)
        if not callable(nominal):
            raise InvalidInputError("nominal must be callable: x -> u")
        if nominal_compute_time is not None and not self.clock.virtual:
            raise InvalidInputError("a simulated compute time needs a virtual clock")
        self.nominal = nominal
        self.nominal_compute_time = nominal_compute_time

    def reset(self, x0: Any, *, nominal: Callable[[FloatArray], Any] | None = None,
              name: str | None = None, require_safe: bool = True) -> InitialInputs:
        """Step 2 with the fallback, else the nominal (see :meth:`FastStageBase.reset`)."""
        if nominal is None:
            nominal = self.fallback if self.fallback is not None else self.nominal
        return super().reset(x0, nominal=nominal, name=name, require_safe=require_safe)

    def offer_validated(self, slot: int, plan: FloatArray, start: int) -> None:
        raise InvalidInputError("the paper's stage computes its own proposals (the nominal "
                                "runs inline); it takes no offers")

    def _select(self, k: int, j: int, xh: FloatArray
                ) -> tuple[FloatArray, ProposalSource, int, float, str | None]:
        n_u = self.system.n_u
        n0 = time.perf_counter()
        error = None
        src: ProposalSource
        try:
            plan, err = validated_plan(self.nominal(xh.copy()), n_u, xh)
        except NominalTimeoutError as exc:  # abandoned: like an overrun
            plan, err = None, str(exc)
        except BaseException as exc:  # the nominal raised: the run stops
            tag_source(exc, "nominal")
            raise
        if plan is not None:
            uh, src, age = plan[0], "inline", 0
        else:  # an invalid output or a timeout: recorded, the fallback or the last input
            error = f"instant {k}: {err}"
            held = self.proposals.held
            assert held is not None
            uh = self.fallback_input(xh) if self.fallback is not None else held.u
            src, age = "held", -1
        # the nominal's own time (a TimeLimitedCall's hand-over excluded), the fallback's
        # when it stood in
        own = getattr(self.nominal, "last_elapsed", None) if src == "inline" else None
        measured = float(own) if own is not None else time.perf_counter() - n0
        extra = _seconds_of(self.nominal_compute_time, measured, self.rng,
                            "nominal_compute_time")
        self.proposals.held = Proposal(j, uh, k, 0)
        return uh, src, age, extra, error
