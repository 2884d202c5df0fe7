"""The fast stage as one native call per instant (``ds_fast_release`` / ``ds_fast_step``).

:class:`NativeFastStage` has the interface and the rules of
:class:`~delayshield.runtime.fast.FastStage`; the actuator's slots, the proposal table, the
prediction (eq. 18), the proposal or backup policy, the shield (eqs. 20-21), the commit and
the backup chain run in C (``c/ds_fast.c``), compiled with the model and the shield into
one library of the verified cache. Python keeps Step 2
(:meth:`~delayshield.runtime.fast.FastStageBase.reset`, the same function as the Python
stage) and turns the C records into :class:`~delayshield.runtime.fast.Commit` and
:class:`~delayshield.runtime.actuator.Release` objects.

The backup policy (two-stage mode) or the nominal (paper mode) runs inside the C call, so it
must be symbolic: a ``casadi.Function`` (compiled as it is) or, with ``trace=True``, a
Python function CasADi can trace (checked against its Python call at
:meth:`~delayshield.runtime.fast.FastStageBase.reset`). A Python fallback that does not
trace runs on the Python stage (see :func:`native_stage_problem`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from .._casadi_lock import casadi_guarded
from .._tracing import trace as trace_function
from ..barrier import HighOrderCBF, min_h_function
from ..controller import InitialInputs
from ..errors import InvalidInputError, NonFiniteError, TracingError
from ..native import export_c
from ..native.fast import FastStageCall
from ..native.fast_layout import PROPOSAL_SOURCES, RELEASE_SOURCES, FastSpec
from ..native.sources import solver_of
from ..native.spec import StepSpec
from ..native.status import Status, describe
from ..shield import CompiledFilter, Shield
from ..system import DiscreteSystem
from .actuator import Release
from .fast import Commit, FastStageBase, Proposal
from .timing import ComputeTime, sample_seconds

__all__ = ["NativeFastStage", "export_fast_stage", "fast_step_spec", "native_stage_problem",
           "symbolic_policy"]

FloatArray = NDArray[np.float64]
_F64 = np.dtype(np.float64)


@casadi_guarded
def symbolic_policy(fn: Any, system: DiscreteSystem, name: str, *, trace: bool = False
                    ) -> ca.Function | None:
    """``fn`` as a ``casadi.Function`` the fast stage can compile, or None.

    A ``casadi.Function`` of the right dimensions is used as it is; a Python callable is
    traced only with ``trace=True`` (its Python and traced values may differ in round-off).

    Raises
    ------
    TracingError
        With ``trace=True``, when ``fn`` does not trace.
    """
    if fn is None:
        return None
    if isinstance(fn, ca.Function):
        if fn.n_in() != 1 or fn.n_out() < 1 or fn.numel_in(0) != system.n_x or (
                fn.numel_out(0) != system.n_u):
            raise InvalidInputError(f"{name} as a casadi.Function must map ({system.n_x},) "
                                    f"to ({system.n_u},)")
        x = ca.SX.sym("x", system.n_x)
        try:
            return ca.Function(name, [x], [fn(x)])
        except RuntimeError:
            return None  # not code-generable (a solver inside)
    if not trace:
        return None
    expr = trace_function(fn, [system.x_sym], system.n_u, f"{name}(x)")
    if not ca.depends_on(expr, system.x_sym):
        # a policy that ignores the state traces to constants: most likely it draws random
        # numbers or keeps a state of its own, which a compiled constant would freeze
        raise TracingError(f"{name}(x) traces to a constant (it does not depend on the state "
                           "as CasADi sees it); run it on the Python fast stage")
    return ca.Function(name, [system.x_sym], [expr])


@casadi_guarded
def fast_step_spec(system: DiscreteSystem, shield: Shield, barriers: Sequence[HighOrderCBF],
                   *, shield_delay: int, backup_chain: int, policy: ca.Function | None,
                   role: Literal["fallback", "nominal"], plan_slots: int,
                   loop: bool = False, loop_plan: int = 1) -> StepSpec:
    """The plain specification of a native fast stage (see :class:`NativeFastStage`)."""
    xs = system.x_sym
    levels: list[Any] = []
    for b in barriers:
        levels.extend(b.psi_functions[j](xs, ca.DM.zeros(system.n_u))
                      for j in range(b.relative_degree))
    levels_min = ca.Function("levels_min", [xs], [ca.mmin(ca.vertcat(*levels))])
    fast = FastSpec(backup_chain=backup_chain, policy=role if policy is not None else "none",
                    on_infeasible=shield.on_infeasible, plan_slots=plan_slots, loop=loop,
                    loop_plan=loop_plan)
    return StepSpec(filter=shield.filter_spec(), n_x=system.n_x, horizon=shield_delay,
                    chain=shield_delay + backup_chain, model=system.function, nominal=policy,
                    h_min=min_h_function(list(barriers)), levels_min=levels_min,
                    label=f"fast_stage:tau_s={shield_delay}", fast=fast)


def export_fast_stage(path: str | Path, system: DiscreteSystem, shield: Shield, *,
                      shield_delay: int = 1, backup_chain: int = 1, fallback: Any = None,
                      mode: Literal["two_stage", "paper"] = "two_stage", nominal: Any = None,
                      barriers: Sequence[HighOrderCBF] | None = None,
                      plan_slots: int = 256, loop: bool = False) -> list[Path]:
    """Write a self-contained C fast stage to the folder ``path`` (static memory, C99).

    The files are those of :func:`delayshield.native.export_c` plus ``ds_fast_stage.h``
    (the interface: ``ds_fast_init``, ``ds_fast_release``, ``ds_fast_step``,
    ``ds_fast_offer``, ``ds_fast_update``), ``ds_fast.c`` and ``ds_fast_config.h`` (the
    settings and the record layouts); with ``loop=True`` also the native real-time loop
    (``ds_loop.h``, POSIX threads). Compile them with your loop, e.g.
    ``cc -std=c99 -O2 -DDS_NO_MALLOC -c *.c``; ``examples/fast_stage/loop.c`` is a complete
    loop.

    Parameters
    ----------
    path : str or Path
    system : DiscreteSystem
    shield : Shield
        Its filter must have a native solver (:func:`native_stage_problem`).
    shield_delay, backup_chain, plan_slots :
        As :class:`~delayshield.runtime.fast.FastStage`.
    fallback : casadi.Function or callable, optional
        The backup policy, compiled in (a Python callable is traced).
    mode : {"two_stage", "paper"}
        ``"paper"``: ``nominal`` runs inside the stage.
    nominal : casadi.Function or callable, optional
    barriers : sequence of HighOrderCBF, optional
        For Step 2's check of ``x(0)`` (default: the shield's).
    loop : bool

    Returns
    -------
    list of Path

    Raises
    ------
    InvalidInputError
        If these settings cannot run natively.
    """
    problem = native_stage_problem(shield, fallback, system, mode=mode, nominal=nominal,
                                   trace=True)
    if problem is not None:
        raise InvalidInputError(f"no native fast stage to export: {problem}")
    policy = symbolic_policy(nominal if mode == "paper" else fallback, system, "policy",
                             trace=True)
    spec = fast_step_spec(system, shield, barriers if barriers is not None else shield.barriers,
                          shield_delay=shield_delay, backup_chain=backup_chain,
                          policy=policy, role="nominal" if mode == "paper" else "fallback",
                          plan_slots=plan_slots, loop=loop)
    return export_c(spec, path)


def native_stage_problem(shield: Shield | CompiledFilter, fallback: Any, system: DiscreteSystem,
                         *, mode: str = "two_stage", nominal: Any = None,
                         trace: bool = False) -> str | None:
    """Why these settings cannot run as a native fast stage (None when they can)."""
    sh = shield.shield if isinstance(shield, CompiledFilter) else shield
    if sh.actions is not None:
        return "a shield over a finite action set has no compiled filter"
    if solver_of(sh.filter_spec()) == "none":
        return ("this shield has no native solver (an active step would need the Python "
                "solver)")
    fn = nominal if mode == "paper" else fallback
    if fn is None:
        return "the paper mode's nominal is missing" if mode == "paper" else None
    try:
        if symbolic_policy(fn, system, "policy", trace=trace) is None:
            what = "nominal" if mode == "paper" else "fallback"
            return (f"the {what} is not symbolic: pass a casadi.Function (or a traceable "
                    f"function with fast_stage='native')")
    except TracingError as exc:
        return f"the policy does not trace: {exc}"
    return None


class NativeFastStage(FastStageBase):
    """The fast stage as one native call (see the module documentation).

    Parameters
    ----------
    system, shield, period, shield_delay, backup_chain, barriers, clock, compute_time, rng,
    plan_slots :
        As :class:`~delayshield.runtime.fast.FastStage`.
    fallback : casadi.Function or callable, optional
        The backup policy, compiled into the stage (a Python callable only with
        ``trace=True``).
    mode : {"two_stage", "paper"}
        ``"paper"``: ``nominal`` runs inside the stage (the paper's controller).
    nominal : casadi.Function or callable, optional
        Paper mode: the nominal controller (compiled as ``fallback`` is).
    nominal_compute_time : ComputeTime, optional
        Paper mode, virtual clock: the nominal's simulated compute time (added to the
        stage's duration, drawn before it as the Python stage does).
    trace : bool
        Trace a Python ``fallback`` / ``nominal`` (checked at :meth:`reset` against its
        Python call at four states near ``x0``).
    loop : bool
        Compile the native real-time loop into the same library
        (:class:`~delayshield.runtime.native_loop.NativeLoop`).
    loop_plan : int
        Planned inputs in each loop record (the slow stage's ``tau_h``).

    Raises
    ------
    InvalidInputError
        If the settings cannot run natively (:func:`native_stage_problem`).
    """

    backend = "native"

    @casadi_guarded
    def __init__(self, system: DiscreteSystem, shield: Shield | CompiledFilter, *,
                 mode: Literal["two_stage", "paper"] = "two_stage",
                 nominal: Callable[[FloatArray], Any] | None = None,
                 nominal_compute_time: ComputeTime | None = None, trace: bool = False,
                 loop: bool = False, loop_plan: int = 1, **kwargs: Any) -> None:
        super().__init__(system, shield, **kwargs)
        if mode not in ("two_stage", "paper"):
            raise InvalidInputError(f"mode must be two_stage or paper, got {mode!r}")
        problem = native_stage_problem(shield, self.fallback, system, mode=mode,
                                       nominal=nominal, trace=trace)
        if problem is not None:
            raise InvalidInputError(f"no native fast stage: {problem}")
        if nominal_compute_time is not None and not self.clock.virtual:
            raise InvalidInputError("a simulated compute time needs a virtual clock")
        self.mode = mode
        self.nominal = nominal
        self.nominal_compute_time = nominal_compute_time
        source = nominal if mode == "paper" else self.fallback
        self._python_policy = source if not isinstance(source, ca.Function) else None
        policy = symbolic_policy(source, system, "policy", trace=trace)
        self._policy_checked = self._python_policy is None
        self.spec = fast_step_spec(
            system, self.shield, self.barriers, shield_delay=self.tau_s,
            backup_chain=self.backup_chain, policy=policy,
            role="nominal" if mode == "paper" else "fallback", plan_slots=self.plan_slots,
            loop=loop, loop_plan=loop_plan)
        self.call = FastStageCall(self.spec)
        if self.compiled is None:
            self.compiled = self.shield.compiled_from(self.call)
            self.filter = self.compiled.filter
        n_x, n_u = system.n_x, system.n_u
        rec, rel = self.call.record, self.call.release_layout
        self._sx, self._suh, self._su = rec["x_predicted"], rec["u_nominal"], rec["u"]
        self._rel_u, self._rel = rel["u"], {name: sl.start for name, sl in rel.items()}
        self._shape_x = (n_x,)
        self._n_u = n_u
        self._loaded = False
        self._next = 0  # the next slot to release
        call = self.call
        self._capsule = call.capsule
        self._io = call.io
        io = call.io_layout
        self._io_k, self._io_now, self._io_duration, self._io_extra = (
            io["k"].start, io["now"].start, io["duration"].start, io["extra"].start)
        self._io_offers = io["offers"].start
        self._io_xv = call.io[io["x"]]  # a view: the state is written through it
        self._offer_io, self._step_io, self._release_io = (
            call.offer_io, call.step_io, call.release_io)
        self._pos = tuple(rec[name].start for name in (
            "source", "age", "modified", "certified", "psi", "accepted", "at", "duration",
            "chain", "chain_latency", "latency"))
        # offers staged in the inbox for the next native call (hand_over)
        self._inbox = call.inbox
        self._inbox_rows = call.plan_buf.shape[0]
        self._staged = 0
        self._inbox_pos = 0
        # the simulated compute times drawn per step (None: measured / none)
        self._draw_extra = (nominal_compute_time if mode == "paper" else None)
        self._drop_staged()

    # -- Step 2 -------------------------------------------------------------------------
    def reset(self, x0: Any, *, nominal: Callable[[FloatArray], Any] | None = None,
              name: str | None = None, require_safe: bool = True) -> InitialInputs:
        """Step 2 (as :meth:`~delayshield.runtime.fast.FastStageBase.reset`; paper mode: the
        fallback, else the
        nominal)."""
        if nominal is None and self.mode == "paper":
            nominal = self.fallback if self.fallback is not None else self.nominal
        if not self._policy_checked:
            self._check_policy(np.asarray(x0, dtype=float).reshape(-1))
        return super().reset(x0, nominal=nominal, name=name, require_safe=require_safe)

    def _check_policy(self, x0: FloatArray) -> None:
        """A traced policy agrees with its Python call near ``x0``."""
        assert self._python_policy is not None and self.spec.nominal is not None
        rng = np.random.default_rng(0)
        for k in range(4):
            xs = x0 if k == 0 else x0 + rng.normal(scale=0.1, size=x0.shape)
            ref = np.asarray(self._python_policy(xs.copy()), dtype=float).reshape(-1)
            got = np.asarray(self.spec.nominal(xs), dtype=float).reshape(-1)
            if not np.allclose(got, ref, rtol=1e-9, atol=1e-9):
                raise TracingError(
                    f"the traced policy disagrees with the Python one at {xs.tolist()} "
                    f"({got.tolist()} vs {ref.tolist()}): it is not a pure function of the "
                    "state; run it on the Python fast stage")
        self._policy_checked = True

    def chain_of(self, init: InitialInputs) -> tuple[FloatArray, bool, NDArray[np.bool_],
                                                      FloatArray]:
        """Step 2's answer as ``ds_fast_load`` takes it: the inputs, whether they are all
        certified, each backup's flag, the held proposal."""
        tau_s, L = self.tau_s, self.backup_chain
        if init.inputs.shape[0] != tau_s + L:
            raise InvalidInputError(f"Step 2 must give tau_s + backup_chain = {tau_s + L} "
                                    f"inputs, got {init.inputs.shape[0]}")
        flags = np.array([r.certified for r in init.results[tau_s:]], dtype=bool)
        return init.inputs, bool(init.certified), flags, init.results[tau_s - 1].u_nominal

    def load(self, init: InitialInputs) -> None:
        self._drop_staged()
        status = self.call.load(self.period, *self.chain_of(init))
        if status != Status.PASS:
            raise InvalidInputError(f"ds_fast_load failed: {describe(status)}")
        self.t0 = None
        self._loaded = True
        self._next = 0

    def init_native(self, x0: Any, u0: Any = None) -> None:
        """Step 2 in C (``ds_fast_init``): the compiled policy, else the constant ``u0``,
        as the chain's nominal (what the exported fast stage does at start-up)."""
        x = np.asarray(x0, dtype=float).reshape(self.system.n_x)
        self._drop_staged()
        status = self.call.init(self.period, x, None if u0 is None else np.asarray(
            u0, dtype=float).reshape(self._n_u))
        if status != Status.PASS:
            raise InvalidInputError(f"ds_fast_init failed: {describe(status)}")
        self.t0 = None
        self._loaded = True
        self._next = 0

    def start(self, t0: float | None = None) -> float:
        if not self._loaded:
            raise InvalidInputError("call reset(x0) before start()")
        self.t0 = float(self.clock.now() if t0 is None else t0)
        self.call.start(self.t0)
        return self.t0

    # -- per instant --------------------------------------------------------------------
    def _stage_offer(self, slot: int, plan: FloatArray, start: int) -> None:
        """Put one validated plan in the inbox (handed over by the next native call)."""
        if self.mode == "paper":
            raise InvalidInputError("the paper's stage computes its own proposals (the "
                                    "nominal runs inline); it takes no offers")
        rows = plan.shape[0]
        if rows > self._inbox_rows:
            plan = plan[:self._inbox_rows]  # entries past the table are dropped anyway
            rows = self._inbox_rows
        pos = self._inbox_pos
        end = pos + 3 + rows * self._n_u
        inbox = self._inbox
        if end > inbox.size:  # full: hand the staged ones over first
            self._flush()
            pos, end = 0, 3 + rows * self._n_u
        inbox[pos] = slot
        inbox[pos + 1] = start
        inbox[pos + 2] = rows
        inbox[pos + 3:end] = plan.ravel()
        self._inbox_pos = end
        self._staged += 1
        self._io[self._io_offers] = self._staged

    def _unstage(self) -> bool:
        """Forget the staged offers after a native call took them; True when one failed."""
        self._staged = self._inbox_pos = 0
        io = self._io
        failed = io[self._io_offers] < 0
        io[self._io_offers] = 0.0
        return bool(failed)

    def _flush(self) -> None:
        """Hand the staged offers over now (one native call)."""
        if self._staged:
            status = self._offer_io(self._capsule)
            if self._unstage() or status != 0:
                raise InvalidInputError(f"ds_fast_offer failed: {describe(status)}")

    def offer_validated(self, slot: int, plan: FloatArray, start: int) -> None:
        self._stage_offer(slot, plan, start)
        self._flush()

    def hand_over(self, outcomes: Sequence[Any]) -> None:
        """Offer the plans of the slow stage's finished computations (``NominalOutcome``:
        ``slot``, ``plan``, ``start_instant``; those without a plan are skipped), in order.

        They are staged in the inbox and handed over by the next native call (the step's,
        normally: one call for the offers and the step); any other operation of the stage
        hands them over first, so the rules are those of :meth:`offer_validated` called for
        each.
        """
        if self.mode == "paper":
            raise InvalidInputError("the paper's stage computes its own proposals (the "
                                    "nominal runs inline); it takes no offers")
        inbox, n_u, most = self._inbox, self._n_u, self._inbox_rows
        cap = inbox.size
        pos, n = self._inbox_pos, self._staged
        for o in outcomes:  # _stage_offer inlined: this runs inside the fast stage's time
            plan = o.plan
            if plan is None:
                continue
            rows = plan.shape[0]
            if rows > most:
                plan, rows = plan[:most], most
            end = pos + 3 + rows * n_u
            if end > cap:
                self._inbox_pos, self._staged = pos, n
                self._flush()
                pos, n, end = 0, 0, 3 + rows * n_u
            inbox[pos] = o.slot
            inbox[pos + 1] = o.start_instant
            inbox[pos + 2] = rows
            inbox[pos + 3:end] = plan.ravel()
            pos, n = end, n + 1
        self._inbox_pos, self._staged = pos, n
        self._io[self._io_offers] = n

    def release(self, k: int) -> Release:
        if self._staged:
            self._flush()
        self._io[self._io_k] = k
        if self._release_io(self._capsule) != 0:
            raise InvalidInputError(f"slot {k} cannot be released now (slots are released in "
                                    "order, after reset)")
        self._next = k + 1
        return self._release_of(k)

    def _release_of(self, k: int) -> Release:
        rel, r = self.call.rel, self._rel
        return Release(k, rel[self._rel_u].copy(),
                       RELEASE_SOURCES[int(rel[r["source"]])],  # type: ignore[arg-type]
                       rel[r["certified"]] != 0.0)

    def predict(self, k: int, x: Any) -> FloatArray:
        if not self._loaded:
            raise InvalidInputError("call reset(x0) before predict()")
        if self._staged:
            self._flush()
        xv = np.asarray(x, dtype=float).reshape(self._shape_x)
        status = self.call.predict_state(k, xv)
        if status != 0:
            if status == Status.BAD_ARGUMENT:
                raise InvalidInputError(f"instant {k} is not the current one (the next slot "
                                        f"to release is {self._next})")
            self._raise(status, k)
        return self.call.rec[self._sx].copy()

    def advance(self, x: Any, proposal: FloatArray | None = None) -> tuple[Release, Commit]:
        if self.t0 is None:
            raise InvalidInputError("call reset(x0) and start() before advance()")
        k = self._next
        if proposal is not None:
            self._stage_offer(k + self.tau_s, proposal.reshape(1, -1), k)
        if x.__class__ is not np.ndarray or x.dtype is not _F64 or x.shape != self._shape_x:
            x = np.asarray(x, dtype=float).reshape(self._shape_x)
        self._io_xv[:] = x
        c0 = time.perf_counter()
        status = self.call.advance_io(self._capsule)  # undone in C when it fails
        if self._staged and self._unstage():
            raise InvalidInputError(f"ds_fast_offer failed at instant {k}: "
                                    f"{describe(status)}")
        if status != 0:
            self._raise(status, k)
        self._next = k + 1
        return self._release_of(k), self._commit_of(k, c0, c0, advance=False)

    def load_inputs(self, inputs: Any, *, certified: bool = True) -> None:
        rows = self._inputs_of(inputs)
        self._drop_staged()
        status = self.call.load(self.period, rows, certified, np.zeros(0, dtype=bool),
                                rows[-1])
        if status != Status.PASS:
            raise InvalidInputError(f"ds_fast_load failed: {describe(status)}")
        self.t0 = None
        self._loaded = True
        self._next = 0
        self.start(0.0)

    def inflight(self) -> FloatArray:
        if self._staged:
            self._flush()
        return np.ascontiguousarray(self.call.inflight().T)

    def step(self, k: int, x: Any, proposal: Any = None, *,
             started: float | None = None) -> Commit:
        f0 = time.perf_counter() if started is None else started
        if self.t0 is None:
            raise InvalidInputError("call reset(x0) and start() before step()")
        if proposal is not None:
            self._stage_offer(k + self.tau_s, self._plan_of(proposal), k)
        io = self._io
        if self._draw_extra is not None:
            io[self._io_extra] = sample_seconds(self._draw_extra, self.rng,
                                                "nominal_compute_time")
        if self.compute_time is not None:
            io[self._io_duration] = sample_seconds(self.compute_time, self.rng,
                                                   "fast_compute_time")
        clock = self.clock
        if x.__class__ is not np.ndarray or x.dtype is not _F64 or x.shape != self._shape_x:
            x = np.asarray(x, dtype=float).reshape(self._shape_x)
        self._io_xv[:] = x
        io[self._io_k] = k
        io[self._io_now] = clock.now()
        c0 = time.perf_counter()
        status = self._step_io(self._capsule)  # the staged offers, then the step
        if self._staged and self._unstage():
            raise InvalidInputError(f"ds_fast_offer failed before the step of instant {k}: "
                                    f"{describe(status)}")
        if status != 0:
            self._raise(status, k)
        return self._commit_of(k, f0, c0, advance=clock.virtual)

    def _commit_of(self, k: int, f0: float, c0: float, *, advance: bool) -> Commit:
        """The :class:`Commit` of the step record (``advance``: move the virtual clock by
        the step's duration)."""
        rec = self.call.rec
        (source, age, modified, certified, psi, accepted, at, took, chain, chain_latency,
         to_commit) = rec.take(self._pos).tolist()
        if advance:
            self.clock.advance(took)  # type: ignore[attr-defined]
        # from the start to the commit inside the call (the chain runs after it)
        measured = c0 - f0 + to_commit
        src = PROPOSAL_SOURCES[int(source)]
        return Commit(instant=k, slot=k + self.tau_s, x_predicted=rec[self._sx].copy(),
                      u_nominal=rec[self._suh].copy(), u=rec[self._su].copy(),
                      source=src,  # type: ignore[arg-type]
                      age=int(age), modified=modified != 0.0, certified=certified != 0.0,
                      psi=psi, accepted=accepted != 0.0, at=at, duration=took,
                      latency=measured, chain=int(chain), chain_latency=chain_latency,
                      error=(f"instant {k}: the compiled nominal is not finite"
                             if src == "held" and self.mode == "paper" else None))

    def _raise(self, status: int, k: int) -> None:
        """The exception the Python stage raises for the same failure."""
        rec = self.call.rec
        xh, uh = rec[self._sx].copy(), rec[self._suh].copy()
        if status == Status.INFEASIBLE:
            self.filter(xh, uh)  # raises ShieldInfeasible with the shield's own message
        if status == Status.BAD_STATE:
            raise InvalidInputError(f"x({k}) or its prediction is not finite: "
                                    f"{xh.tolist()}")
        if status == Status.BAD_NOMINAL:
            raise NonFiniteError(f"the backup policy is not finite at instant {k}")
        if status == Status.BAD_ARGUMENT:
            raise InvalidInputError(f"step({k}) must follow release({k}), once per instant")
        raise InvalidInputError(f"ds_fast_step failed at instant {k}: {describe(status)}")

    def _drop_staged(self) -> None:
        """Forget staged offers (a new Step 2 starts over) and reset the step's defaults."""
        self._unstage()
        io = self._io
        io[self._io_duration] = -1.0  # measured, unless a compute time is drawn
        io[self._io_extra] = 0.0

    def planned(self, slot: int) -> FloatArray:
        if self._staged:
            self._flush()
        u = self.call.planned(slot)
        if u is None:
            raise InvalidInputError(f"slot {slot} was already released")
        return u

    def proposal_for(self, slot: int) -> Proposal | None:
        if self._staged:
            self._flush()
        got = self.call.peek(slot)
        return None if got is None else Proposal(int(slot), got[0], got[1], got[2])
