"""The paper's safe controller (Section 4, Steps 1-5): predictor, nominal controller, shield.

:class:`SafeController` is the paper's controller (``"compensated"``) and its
uncompensated variant (Fig. 4). :func:`initial_inputs` is Step 2 on its own (used by the
controllers and the Gymnasium wrapper). :class:`ShieldedController` is the machinery they
share with the baselines of :mod:`delayshield.baselines`: validation, the traced nominal,
the compiled step (one native call: predict, nominal, shield, push) and the Python path.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ._casadi_lock import CASADI_LOCK
from ._fast import FastFunction
from ._tracing import as_nominal_output, as_nonnegative_int, as_vector, trace
from .barrier import HighOrderCBF, min_h_function
from .delay import Predictor
from .errors import (
    InvalidInputError,
    NativeLibraryError,
    NonFiniteError,
    ShieldInfeasible,
    TracingError,
    UnsafeInitialStateError,
)
from .native import (
    STATUS_BAD_NOMINAL,
    STATUS_BAD_STATE,
    STATUS_FALLBACK,
    STATUS_INFEASIBLE,
    STATUS_MODIFIED,
    FastSpec,
    StepCall,
    StepSpec,
    build_or_fall_back,
    export_c,
)
from .native.fast import FastStageCall
from .native.status import describe
from .shield import CompiledFilter, Shield, ShieldResult
from .system import DiscreteSystem, require_same_model

if TYPE_CHECKING:
    from .runtime.fast import FastStageBase

__all__ = ["ControlStep", "InitialInputs", "SafeController", "ShieldedController",
           "initial_inputs"]

Mode = Literal["compensated", "uncompensated"]
Backend = Literal["auto", "python", "compiled"]
TraceNominal = bool | Literal["auto"]
MODES: tuple[str, ...] = ("compensated", "uncompensated")
"""Modes of :class:`SafeController`."""
BACKENDS: tuple[str, ...] = ("auto", "python", "compiled")
_F64 = np.dtype(np.float64)
FloatArray = NDArray[np.float64]


class ControlStep:
    """What a safe controller decided at one time step (read-only, ``__slots__``).

    Attributes
    ----------
    u : (n_u,) ndarray
        The input ``u(t)``; the plant applies it at ``t + tau``.
    u_nominal : (n_u,) ndarray
        The candidate ``u_H(t) = H(xhat(t + tau))`` (eq. 19).
    modified : bool
        The shield replaced ``u_H`` (the paper's ``SH(t) = -1``).
    certified : bool
        ``psi_r(x_predicted, u) >= margin - tol`` was verified.
    psi : float
        ``min_i psi_r^i(x_predicted, u)``; for the augmented baseline the augmented
        barrier's ``psi_{r+tau}`` at ``[x(t), u(t-tau), ..., u(t-1)]``.
    x_predicted : (n_x,) ndarray
        ``xhat(t + tau)`` (eq. 18); the measured state in ``uncompensated`` mode.
    outside_region : bool
        With a shield built on a :class:`~delayshield.robust.RobustMargin`: the measured
        state, a state of the prediction or an input of this step lies outside the region
        (or input box) the margin is proven for (:class:`~delayshield.robust.RegionMonitor`);
        the robust guarantee does not cover the run from here. Always False otherwise.
    model_error_exceeded : bool
        With a :class:`~delayshield.robust.RobustMargin`: the measured state differs from
        the model's prediction of it (from the previous step's state and the input applied
        then) by more than the disturbance box ``W`` in some component: the disturbance of
        the last step was outside what the margin assumed. Always False otherwise.
    """

    __slots__ = ("_certified", "_model_error", "_modified", "_outside", "_psi", "_u",
                 "_u_nominal", "_x_predicted")

    def __init__(self, u: FloatArray, u_nominal: FloatArray, x_predicted: FloatArray,
                 modified: bool, certified: bool, psi: float, *,
                 outside_region: bool = False, model_error_exceeded: bool = False) -> None:
        self._u = u
        self._u_nominal = u_nominal
        self._x_predicted = x_predicted
        self._modified = modified
        self._certified = certified
        self._psi = psi
        self._outside = outside_region
        self._model_error = model_error_exceeded

    u = property(lambda self: self._u, doc="The input u(t).")
    u_nominal = property(lambda self: self._u_nominal, doc="The candidate u_H(t).")
    x_predicted = property(lambda self: self._x_predicted, doc="xhat(t + tau), eq. 18.")
    modified = property(lambda self: self._modified, doc="The shield replaced u_H.")
    certified = property(lambda self: self._certified, doc="psi_r >= margin - tol verified.")
    psi = property(lambda self: self._psi, doc="min_i psi_r^i at the predicted state.")
    outside_region = property(lambda self: self._outside,
                              doc="A state or input of the step left the robust margin's region.")
    model_error_exceeded = property(lambda self: self._model_error,
                                    doc="The last step's disturbance was outside W.")

    def __repr__(self) -> str:
        outside = ", outside_region=True" if self._outside else ""
        if self._model_error:
            outside += ", model_error_exceeded=True"
        return (f"ControlStep(u={self.u.tolist()}, u_nominal={self.u_nominal.tolist()}, "
                f"modified={self._modified}, certified={self._certified}, psi={self._psi!r}, "
                f"x_predicted={self.x_predicted.tolist()}{outside})")


class _StepView(ControlStep):
    """A :class:`ControlStep` of the compiled step: views of one copy of its output."""

    __slots__ = ("_lay", "_o")

    def __init__(self, o: FloatArray, lay: tuple[slice, slice, slice], modified: bool,
                 psi: float) -> None:
        self._o = o
        self._lay = lay
        self._modified = modified
        self._certified = True
        self._psi = psi
        self._outside = False
        self._model_error = False

    u = property(lambda self: self._o[self._lay[0]], doc="The input u(t).")
    u_nominal = property(lambda self: self._o[self._lay[1]], doc="The candidate u_H(t).")
    x_predicted = property(lambda self: self._o[self._lay[2]], doc="xhat(t + tau), eq. 18.")


class _InFlight(Predictor):
    """A controller's predictor while its fast stage holds the inputs in flight: it reads
    them from the slots at every use (``matrix``, ``buffer``, ``predict``: a reference kept
    across steps stays current) and writes changes (``reset``, ``push``, ``replace``)
    through to them; ``matrix`` is read-only."""

    def __init__(self, base: Predictor, owner: ShieldedController) -> None:
        # no Predictor.__init__: the same functions as the controller's own; the buffer is
        # the controller's, synchronised from the slots when read
        self.__dict__.update({k: v for k, v in base.__dict__.items() if k != "matrix"})
        self._owner = owner

    @property
    def matrix(self) -> FloatArray:  # type: ignore[override]
        """The inputs in flight ``(n_u, tau)``, oldest first, as the slots hold them now
        (read-only)."""
        owner = self._owner
        owner._sync_predictor()
        return owner._predictor.matrix

    def _write(self, change: Callable[[Predictor], None]) -> None:
        owner = self._owner
        owner._sync_predictor()  # change the inputs in flight as they are now
        base = owner._predictor
        m = base.matrix
        m.flags.writeable = True
        try:
            change(base)
        finally:
            m.flags.writeable = False
        owner._load_stage(base.buffer)

    def reset(self, inputs: Any) -> None:
        self._write(lambda p: Predictor.reset(p, inputs))

    def push_validated(self, uv: FloatArray) -> None:
        self._write(lambda p: Predictor.push_validated(p, uv))

    def replace(self, index: int, u: Any) -> None:
        self._write(lambda p: Predictor.replace(p, index, u))


@dataclass(frozen=True, kw_only=True)
class InitialInputs:
    """Step 2's answer: chained-permissive initial inputs ``u(-tau), ..., u(-1)``.

    Attributes
    ----------
    inputs : (tau, n_u) ndarray
        Oldest first.
    states : (tau + 1, n_x) ndarray
        ``x(0)`` and the model states the chain passes through (the last is the predicted
        ``xhat(tau)``).
    certified : bool
        Every input was certified at its state (False only with ``allow_uncertified``).
    results : tuple of ShieldResult
        The shield's answer for each input.
    """

    inputs: FloatArray
    states: FloatArray
    certified: bool
    results: tuple[ShieldResult, ...]


def initial_inputs(
    system: DiscreteSystem,
    barriers: Sequence[HighOrderCBF],
    shield_filter: Callable[[FloatArray, FloatArray], ShieldResult],
    nominal: Callable[[FloatArray], FloatArray],
    x0: Any,
    tau: int,
    *,
    allow_uncertified: bool = False,
    require_safe: bool = True,
) -> InitialInputs:
    """Step 2: chained-permissive initial inputs ``u(-tau), ..., u(-1)``.

    ``u(-tau+j)`` is the shielded nominal input at the state the model reaches from
    ``x(0)`` after the earlier initial inputs, so ``[x(0), u(-tau), ..., u(-1)]`` lies in
    ``C_hat_tau`` (eq. 15) and Prop. 2 applies from ``t = 0``.

    Parameters
    ----------
    system : DiscreteSystem
        The model the chain is rolled with.
    barriers : sequence of HighOrderCBF
        ``x(0)`` must lie in ``C_hat`` (eq. 5) of each.
    shield_filter : callable
        ``(x, u_H) -> ShieldResult``: :meth:`Shield.filter` or
        :meth:`CompiledFilter.filter` (its infeasibility policy applies).
    nominal : callable
        ``x -> u_H`` (validated float vectors).
    x0 : (n_x,) array_like
    tau : int
    allow_uncertified : bool
        Keep going with an uncertified (``best_effort``) input instead of raising; the
        answer is then flagged ``certified=False``.
    require_safe : bool
        Refuse an ``x0`` outside ``C_hat`` (default). ``False`` chains permissive inputs
        from any ``x0`` (a start outside the safe set, which the same condition drives
        back: see :meth:`SafeController.reset`'s ``on_unsafe_start="recover"``).

    Returns
    -------
    InitialInputs

    Raises
    ------
    UnsafeInitialStateError
        If ``x0`` is not in ``C_hat`` (with ``require_safe``).
    ShieldInfeasible
        If the chain has no permissive input at some step (and not ``allow_uncertified``).
    """
    x = as_vector(x0, system.n_x, "x0")
    tau = as_nonnegative_int(tau, "tau")
    for b in barriers if require_safe else ():
        if not b.in_safe_set(x):
            raise UnsafeInitialStateError(
                f"x0 = {x.tolist()} is not in C_hat of barrier {b.name!r}: psi_j(x0, 0) "
                f"for j < r = {b.levels(x).tolist()}")
    inputs = np.zeros((tau, system.n_u))
    states = np.zeros((tau + 1, system.n_x))
    states[0] = x
    results = []
    certified = True
    for k in range(tau):
        try:
            result = shield_filter(x, nominal(x))
        except ShieldInfeasible as exc:
            raise ShieldInfeasible(
                f"Step 2: initial input u({k - tau}): {exc}", state=exc.state,
                best_input=exc.best_input, psi=exc.psi, psi_values=exc.psi_values) from exc
        if not result.certified:
            if not allow_uncertified:
                raise ShieldInfeasible(
                    f"Step 2: no permissive initial input u({k - tau}) at predicted state "
                    f"{x.tolist()}",
                    state=x, best_input=result.u, psi=result.psi,
                    psi_values=result.psi_values)
            certified = False
        results.append(result)
        inputs[k] = result.u
        x = system.step(x, result.u)
        states[k + 1] = x
    return InitialInputs(inputs=inputs, states=states, certified=certified,
                         results=tuple(results))


class ShieldedController:
    """Machinery shared by :class:`SafeController` and the baselines (not used directly).

    Subclasses say where the shield acts (the shield they filter with), how far the
    compiled predictor looks ahead (:attr:`horizon`) and what their shield state is
    (``"predicted"`` or ``"augmented"``).
    """

    shield_state: Literal["predicted", "augmented"] = "predicted"
    label = "controller"

    def __init__(
        self,
        system: DiscreteSystem,
        barrier: HighOrderCBF | Sequence[HighOrderCBF],
        nominal: Callable[[FloatArray], Any],
        delay: int,
        *,
        shield: Shield | None = None,
        backend: Backend = "auto",
        trace_nominal: TraceNominal = "auto",
    ) -> None:
        with CASADI_LOCK:
            if not isinstance(system, DiscreteSystem):
                raise InvalidInputError(
                    f"system must be a DiscreteSystem, got {type(system).__name__}")
            barriers = [barrier] if isinstance(barrier, HighOrderCBF) else list(barrier)
            if not barriers or not all(isinstance(b, HighOrderCBF) for b in barriers):
                raise InvalidInputError(
                    "barrier must be a HighOrderCBF or a non-empty sequence of them, got "
                    f"{type(barrier).__name__}")
            for b in barriers:  # the traced models, not only the dimensions
                require_same_model(system, b.system, f"barrier {b.name!r}")
            if not callable(nominal):
                raise InvalidInputError("nominal must be a callable H(x) -> u")
            if backend not in BACKENDS:
                raise InvalidInputError(f"backend must be one of {BACKENDS}, got {backend!r}")
            if trace_nominal not in (True, False, "auto"):
                raise InvalidInputError(
                    f"trace_nominal must be True, False or 'auto', got {trace_nominal!r}")
            if shield is not None and (not isinstance(shield, Shield) or set(
                    map(id, shield.barriers)) != set(map(id, barriers))):
                raise InvalidInputError("shield must be a Shield built on the same barrier(s)")
            self.system = system
            self.barriers: tuple[HighOrderCBF, ...] = tuple(barriers)
            self.barrier = barriers[0]
            self.nominal = nominal
            self.delay = as_nonnegative_int(delay, "delay")
            self.shield = shield if shield is not None else Shield(self.barriers)
            self._predictor = Predictor(system, self.delay)
            self._view: _InFlight | None = None
            self._stage: FastStageBase | None = None
            """The Python fast stage (delay >= 1 on the Python backend), made at reset."""
            self.robust_margin = self.shield.robust_margin
            """The shield's :class:`~delayshield.robust.RobustMargin` (None for a float margin):
            the controller then starts from its tightened set and checks its region."""
            self._monitor = None
            if self.robust_margin is not None:
                if not self._covered_by_robust_margin():
                    raise InvalidInputError(
                        f"{type(self).__name__}: the theorem of a RobustMargin covers the "
                        "compensated SafeController (predictions of the delay it was computed "
                        "for), not this controller; pass its float margin (margin=m.delta) to "
                        "use the margin without the guarantee")
                self._monitor = self.robust_margin.monitor(
                    system, self.delay, policy=self.shield.on_outside_region)
            xs = system.x_sym
            self._h_all = FastFunction(
                ca.Function("h_all", [xs], [ca.vertcat(*[b.h_function(xs) for b in barriers])]))
            self._trace_nominal = trace_nominal
            # "auto" traces only for the compiled step (the Python path calls the nominal)
            self.nominal_function = self._symbolic_nominal(
                nominal,
                False if trace_nominal == "auto" and backend == "python" else trace_nominal,
                backend=backend)
            self.filter_shield = self._make_filter_shield()
            """The shield that filters each step (``shield``, or the augmented one of the
            baseline)."""
            self.compiled: StepCall | None = None
            """The compiled step (library, buffers, named views), or None on the Python path."""
            self.compiled_filter: CompiledFilter | None = None
            """:attr:`filter_shield` as one native call (from the same library), or None."""
            self.backend: Literal["python", "compiled"] = "python"
            finite = self.filter_shield.actions is not None
            if backend == "compiled" and finite:
                warnings.warn("a finite action set has no compiled backend; using the Python "
                              "backend", RuntimeWarning, stacklevel=3)
            elif backend != "python" and not finite:
                self.compiled = self._build_native(required=backend == "compiled")
                if self.compiled is not None:
                    self.compiled_filter = self.filter_shield.compiled_from(self.compiled)
                    self.backend = "compiled"
            self._ready = False
            self._nominal_checked = False
            self._fused = False
            self._fast: Callable[[Any], ControlStep] | None = None
            self._bind_buffers()

    # ------------------------------------------------------------------ pickling
    _NATIVE = ("compiled", "compiled_filter", "_fast", "_buf", "_ptr_buf", "_io_xv", "_stage",
               "_view")

    def __getstate__(self) -> dict[str, Any]:
        """Everything but the native library and its pointers (never pickled).

        The nominal controller must be picklable (a module-level function, not a lambda).

        .. warning:: Unpickling runs code (any pickle can, and this one calls the verified
           native build and the user's unpickled nominal): only unpickle controllers from
           a source you trust, as for NumPy's ``allow_pickle`` and PyTorch's
           ``torch.load``.
        """
        self._sync_predictor()  # the inputs in flight, from the fast stage's slots
        state = self.__dict__.copy()
        for key in self._NATIVE:
            state.pop(key, None)
        state["_rebuild_native"] = self.compiled is not None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Restore, then load the compiled step again through the verified cache.

        The predictor's buffer (the inputs in flight) comes back with the state, so a
        controller pickled mid-run continues where it was.
        """
        with CASADI_LOCK:
            rebuild = state.pop("_rebuild_native", False)
            self.__dict__.update(state)
            self.compiled = self.compiled_filter = None
            self._fast = None
            self._stage = None
            self._view = None
            if rebuild:
                call = self._build_native(required=True)
                assert call is not None  # required=True raises instead
                self.compiled = call
                self.compiled_filter = self.filter_shield.compiled_from(call)
            self._bind_buffers()
            if self._ready and self.delay and self._uses_stage:
                self._load_stage(self._predictor.buffer)  # the slots as they were
            if self._ready and self._fused and self.compiled is not None and not self.recovering:
                self._fast = self._make_fast_step()

    # ------------------------------------------------------------------ set-up
    @property
    def horizon(self) -> int:
        """Prediction steps of the compiled predictor (``delay`` here)."""
        return self.delay

    def _covered_by_robust_margin(self) -> bool:
        """Whether the robust margin's theorem is about this controller (it certifies at
        ``xhat(t + delay)`` the input applied at ``t + delay``)."""
        return self.shield_state == "predicted" and self.horizon == self.delay

    def _make_filter_shield(self) -> Shield:
        return self.shield

    @property
    def nominal_mode(self) -> Literal["fused", "python", "pending"]:
        """How the nominal runs, ``"fused"`` into the native step (traced, checked against
        the Python call), ``"python"`` between native calls or on the Python path, or
        ``"pending"`` until the first ``reset`` checks the traced nominal."""
        if self.nominal_function is not None and not self._nominal_checked:
            return "pending" if self.compiled is not None else "python"
        return "fused" if self._fused else "python"

    def _symbolic_nominal(self, nominal: Any, trace_nominal: TraceNominal, *,
                          backend: Backend = "python") -> ca.Function | None:
        x = self.system.x_sym
        if isinstance(nominal, ca.Function):
            if nominal.n_in() != 1 or nominal.numel_in(0) != self.system.n_x or (
                    nominal.numel_out(0) != self.system.n_u):
                raise InvalidInputError(
                    f"nominal as a casadi.Function must map ({self.system.n_x},) to "
                    f"({self.system.n_u},)")
            fn = nominal
            self.nominal = lambda s: np.asarray(fn(s), dtype=float).reshape(-1)
            if _has_black_box(fn):
                # e.g. an IPOPT MPC: callable from Python, not code-generable
                if backend != "python":
                    warnings.warn(
                        f"nominal {fn.name()!r} calls {_black_box_label(fn)} (not "
                        "code-generable): it runs in Python between the compiled prediction "
                        "and shield", RuntimeWarning, stacklevel=4)
                return None
            return fn
        if trace_nominal is False:
            return None
        try:
            expr = trace(nominal, [x], self.system.n_u, "nominal(x)")
        except TracingError:
            if trace_nominal is True:
                raise
            return None  # "auto": not traceable; it runs in Python
        if trace_nominal == "auto" and not ca.depends_on(expr, x):
            # a policy that ignores the state traces to constants: most likely it draws
            # random numbers or keeps its own state; compiling those constants would build
            # a library per instance for a nominal that the check at reset then rejects
            return None
        return ca.Function("nominal", [x], [expr], ["x"], ["u"])

    def step_spec(self) -> StepSpec:
        """The plain specification of this controller's compiled step.

        With a delay it carries the fast stage (``ds_fast_*``: the slots of the inputs in
        flight, the prediction over them, the nominal, the shield, the commit) that
        :meth:`step` calls; the batch of many rollouts calls ``ds_step_batch`` of the same
        library on buffers of its own.
        """
        with CASADI_LOCK:
            system = self.system
            xs = system.x_sym
            h_min = min_h_function(self.barriers)
            levels: list[Any] = []
            for b in self.barriers:
                levels.extend(b.psi_functions[j](xs, ca.DM.zeros(system.n_u))
                              for j in range(b.relative_degree))
            levels_min = ca.Function("levels_min", [xs], [ca.mmin(ca.vertcat(*levels))])
            # the fast stage of the paper's controller: tau_s = delay, no backups, nothing
            # committed without a certificate (the Python side applies the infeasibility policy)
            fast = FastSpec(backup_chain=0,
                            policy="nominal" if self.nominal_function is not None else "none",
                            on_infeasible="raise", plan_slots=1, on_bad_policy="raise"
                            ) if self.delay and self._uses_stage else None
            return StepSpec(
                filter=self.filter_shield.filter_spec(), n_x=system.n_x, horizon=self.horizon,
                chain=self.delay, model=system.function, nominal=self.nominal_function,
                h_min=h_min, levels_min=levels_min, shield_state=self.shield_state,
                label=f"{self.label}:tau={self.delay}", fast=fast)

    def _build_native(self, required: bool) -> StepCall | None:

        def build() -> StepCall:
            spec = self.step_spec()
            return FastStageCall(spec) if spec.fast is not None else StepCall(spec)

        return build_or_fall_back(build, required, stacklevel=5)

    def _bind_buffers(self) -> None:
        """Cache what the per-step path needs (pointers, slices)."""
        self._shape_x = (self.system.n_x,)
        call = self.compiled
        if call is None:
            return
        if isinstance(call, FastStageCall):  # the fast stage: its record and arguments
            rec, io = call.record, call.io_layout
            self._su, self._suh, self._sx = rec["u"], rec["u_nominal"], rec["x_predicted"]
            self._ipsi, self._imod = rec["psi"].start, rec["modified"].start
            self._iinst, self._islot = rec["instant"].start, rec["slot"].start
            self._io_xv = call.io[io["x"]]
            self._io_u = call.io[io["u"]]
            self._io_cert, self._io_offers = io["certified"].start, io["offers"].start
            return
        # no delay: ds_step with an empty buffer
        self._buf = np.zeros(call.buffer_size)
        self._ptr_buf = call.buffer_address(self._buf)  # checked: contiguous, float64, size
        lay = call.step_layout
        self._su, self._suh, self._sx = lay["u"], lay["u_nominal"], lay["x_predicted"]
        self._ipsi = lay["psi_min"].start

    # ------------------------------------------------------------------ the inputs in flight
    _uses_stage = True
    """The controller's step is the fast stage's (the unshielded reference has none)."""

    @property
    def predictor(self) -> Predictor:
        """Mita's predictor (eq. 18) with the inputs in flight ``u(t-tau)..u(t-1)``.

        With a delay the fast stage's slots hold those inputs: after :meth:`reset` this is
        a synchronised view of them. Read it (``buffer``, ``matrix``, ``predict``), or
        change them through ``reset``, ``push`` and ``replace`` (written through to the
        slots: a causal predictor records an input the actuator really applied); its
        ``matrix`` is read-only.
        """
        if not self._live():  # a plain predictor (e.g. after a reset that raised)
            self._predictor.matrix.flags.writeable = True
            return self._predictor
        self._sync_predictor()
        if self._view is None:
            self._view = _InFlight(self._predictor, self)
        return self._view

    def _live(self) -> bool:
        """A fast stage holds the inputs in flight (delay >= 1, after reset)."""
        return bool(self._ready and self.delay and self._uses_stage)

    def _inflight(self) -> FloatArray:
        """The stage's inputs in flight, ``(delay, n_u)``, oldest first."""
        call = self.compiled
        if isinstance(call, FastStageCall):
            return call.inflight().T
        assert self._stage is not None
        return self._stage.inflight()

    def _sync_predictor(self) -> None:
        """Copy the stage's inputs in flight into the predictor (read-only matrix)."""
        if not self._live():
            return
        m = self._predictor.matrix
        m.flags.writeable = True
        m[:, : self.delay] = self._inflight().T
        self._predictor._loaded = True
        m.flags.writeable = False

    def _load_stage(self, inputs: FloatArray) -> None:
        """Load ``(delay, n_u)`` inputs in flight into the fast stage's slots (Step 2, a
        pickled controller, a write through the predictor)."""
        rows = np.ascontiguousarray(inputs, dtype=float).reshape(self.delay, self.system.n_u)
        call = self.compiled
        if isinstance(call, FastStageCall):
            status = call.load(1.0, rows, True, np.zeros(0, dtype=bool), rows[-1])
            if status == 0:
                status = call.start(0.0)
            if status != 0:
                raise NativeLibraryError(f"ds_fast_load failed: {describe(status)}")
            if call.has_nominal:
                call.use_policy(self._fused)
            return
        if self._stage is None:
            self._stage = self._make_stage()
        self._stage.load_inputs(rows)

    def _make_stage(self) -> FastStageBase:
        """The Python fast stage of this controller: the paper's controller on a virtual
        clock with zero compute time (``tau_s = delay``, the nominal inline, no backups)."""
        from .runtime.clock import VirtualClock
        from .runtime.fast import PaperStage
        from .runtime.timing import Fixed

        zero = Fixed(0.0)
        return PaperStage(
            self.system, self.filter_shield, nominal=self.nominal_input, period=1.0,
            shield_delay=self.delay, backup_chain=0, barriers=self.barriers,
            clock=VirtualClock(), compute_time=zero, nominal_compute_time=zero,
            shield_state=self.shield_state, predict_steps=self.horizon,
            filter=self.filter_shield.filter_validated)


    # ------------------------------------------------------------------ helpers
    def safety_value(self, x: Any, p: Any = None) -> float:
        """``min_i h_i(x)`` over the barriers (``h(x)`` for one barrier)."""
        return float(self._h_all(self.system.state_of(x, p))[0].min())

    def nominal_input(self, x: FloatArray) -> FloatArray:
        """``H(x)`` validated: a finite ``(n_u,)`` float array (clear errors otherwise).

        Raises
        ------
        NonFiniteError
            If ``x`` or the nominal's output is not finite.
        InvalidInputError
            If the output is None, a string, or has the wrong shape or type.
        """
        if not np.isfinite(x).all():
            raise NonFiniteError(f"the predicted state is not finite: {x.tolist()}")
        return as_nominal_output(self.nominal(x), self.system.n_u, "nominal(x)", state=x)

    def _check_traced_nominal(self, x0: FloatArray) -> bool:
        """Does the traced nominal agree with the Python one (pure function of the state)?"""
        assert self.nominal_function is not None
        rng = np.random.default_rng(0)
        for k in range(4):
            xs = x0 if k == 0 else x0 + rng.normal(scale=0.1, size=x0.shape)
            ref = self.nominal_input(xs)
            got = np.asarray(self.nominal_function(xs), dtype=float).reshape(-1)
            if not np.allclose(got, ref, rtol=1e-9, atol=1e-9):
                if self._trace_nominal is True:
                    raise TracingError(
                        f"the traced nominal controller disagrees with the Python one at "
                        f"{xs.tolist()} ({got.tolist()} vs {ref.tolist()}): it is not a pure "
                        "function of the state; use trace_nominal=False")
                return False
        return True

    def _filter(self, s: FloatArray, uh: FloatArray) -> ShieldResult:
        """The acting shield at state ``s``: compiled when available, else Python."""
        if self.compiled_filter is not None:
            return self.compiled_filter.filter(s, uh)
        return self.filter_shield.filter_validated(s, uh)

    def _chain_filter(self, x: FloatArray, uh: FloatArray) -> ShieldResult:
        """Step 2's filter (the plant's own shield at the chain's states)."""
        if self.compiled_filter is not None and self.filter_shield is self.shield:
            return self.compiled_filter.filter(x, uh)
        return self.shield.filter(x, uh)

    # ------------------------------------------------------------------ the loop
    def reset(self, x0: Any, p0: Any = None, *,
              on_unsafe_start: Literal["raise", "recover"] = "raise") -> FloatArray:
        """Step 2: compute chained-permissive initial inputs ``u(-tau), ..., u(-1)``.

        ``u(-tau+j)`` is the shielded nominal input at the state the model reaches from
        ``x(0)`` after the previous initial inputs, so ``[x(0), u(-tau), ..., u(-1)]`` lies
        in ``C_hat_tau`` (eq. 15) and Prop. 2 applies from ``t = 0`` (see
        :func:`initial_inputs`).

        Parameters
        ----------
        x0 : (n_x,) array_like
            The initial state; must lie in ``C_hat`` (eq. 5) unless
            ``on_unsafe_start="recover"``. With a shield on a
            :class:`~delayshield.robust.RobustMargin`: in its tightened set ``C_hat(c)``
            (``psi_j(x0, 0) >= c_j``), where the robust theorem starts.
        p0 : (n_p,) array_like, optional
            The measured exogenous signal at ``t = 0`` for a model built by
            :meth:`~delayshield.system.DiscreteSystem.with_signal` (``x0`` is then the
            plant state); without it ``x0`` is the full state ``[x, p]``.
        on_unsafe_start : {"raise", "recover"}
            ``"recover"``: a start outside ``C_hat`` is accepted and the same condition,
            ``psi_r >= margin`` at every step, drives the state back; :attr:`recovering`
            is True until a measured state lies in ``C_hat`` (to ``1e-9``). For linear
            alphas at the structural relative degree every level's deficit
            ``m_j = max(0, -psi_j(x, 0))`` obeys ``m(t+1) <= M m(t)`` (``M``:
            ``1 - a_{j+1}`` on the diagonal, ones above it), so ``h(t) >= -(M^t m(0))_0``:
            geometric return (``h(t) >= (1 - a)^t h(0)`` for ``r = 1``), for as long as
            permissive inputs exist (documentation: *Robustness*, "Outside the safe
            set"). With a robust margin the same holds for the deficits below the
            thresholds ``c_j`` when its bounds are global (``localize=False``), and
            :attr:`recovering` lasts until ``C_hat(c)``.

        Returns
        -------
        (tau, n_u) ndarray
            The initial inputs, oldest first; they are loaded into the predictor.

        Raises
        ------
        UnsafeInitialStateError
            If ``x0`` is not in ``C_hat`` (with ``on_unsafe_start="raise"``).
        ShieldInfeasible
            If the chain has no permissive input at some step.
        """
        if on_unsafe_start not in ("raise", "recover"):
            raise InvalidInputError(
                f"on_unsafe_start must be 'raise' or 'recover', got {on_unsafe_start!r}")
        x = self.system.state_of(x0, p0, "x0")
        self._ready = False
        self._fast = None
        self.shield.reset()
        if self.filter_shield is not self.shield:
            self.filter_shield.reset()
        outside = self._start_deficits(x, 0.0)
        if outside and on_unsafe_start == "raise":
            b, levels, c = outside[0]
            if self.robust_margin is None:
                raise UnsafeInitialStateError(
                    f"x0 = {x.tolist()} is not in C_hat of barrier {b.name!r}: psi_j(x0, 0) "
                    f"for j < r = {levels.tolist()}")
            raise UnsafeInitialStateError(
                f"x0 = {x.tolist()} is not in the tightened set C_hat(c) of barrier "
                f"{b.name!r}, where the robust margin's guarantee starts: psi_j(x0, 0) for "
                f"j < r = {levels.tolist()}, thresholds c_j = {c.tolist()} "
                "(on_unsafe_start='recover' accepts it, flagged recovering until C_hat(c))")
        self._recovering = bool(outside)
        if self._monitor is not None:
            self._monitor.reset()
        if self.nominal_function is not None and not self._nominal_checked:
            self._fused = self._check_traced_nominal(x)
            self._nominal_checked = True
        call = self.compiled
        self._fused = bool(self._fused and call is not None and call.has_nominal)
        inputs = None
        if self._fused and call is not None and call.native_reset and not outside:
            status = call.reset(x)
            if status <= STATUS_MODIFIED:
                inputs = call.inputs[: self.delay].copy()
        if inputs is None:
            inputs = initial_inputs(self.system, self.barriers, self._chain_filter,
                                    self.nominal_input, x, self.delay,
                                    require_safe=not outside).inputs
        self._after_chain(x, inputs)
        self._predictor.matrix.flags.writeable = True
        self._predictor.reset(inputs)
        if self.delay and self._uses_stage:  # the inputs in flight go to the stage's slots
            self._load_stage(inputs)
        if call is None:
            self.filter_shield.warm_up()
        self._ready = True
        # the fused hot path once back in C_hat (while recovering, step() checks C_hat)
        self._fast = self._make_fast_step() if self._fused and not outside else None
        return inputs

    @property
    def recovering(self) -> bool:
        """Started outside the set the guarantee starts from (``reset(...,
        on_unsafe_start="recover")``) and no measured state has been back in it (to
        ``1e-9``) yet: ``C_hat``, or with a shield on a
        :class:`~delayshield.robust.RobustMargin` its tightened set ``C_hat(c)``."""
        return bool(getattr(self, "_recovering", False))

    def _start_deficits(self, x: FloatArray, tol: float) -> list[tuple[HighOrderCBF,
                                                                      FloatArray, FloatArray]]:
        """The barriers whose start set excludes ``x``: ``(barrier, levels, thresholds)``."""
        if self.robust_margin is not None:
            return self.robust_margin.tightened_deficits(x, tol=tol)
        out = []
        for b in self.barriers:
            levels = b.levels(x)
            if not bool(np.all(levels >= -tol)):
                out.append((b, levels, np.zeros(levels.size)))
        return out

    def _check_recovered(self, x: FloatArray) -> None:
        if not self._start_deficits(x, 1e-9):
            self._recovering = False
            self._fast = self._make_fast_step() if self._fused else None

    def _after_chain(self, x0: FloatArray, inputs: FloatArray) -> None:
        """Hook for subclasses (checks of the augmented state)."""

    def step(self, x: Any, p: Any = None) -> ControlStep:
        """Steps 3-5 at the measured state ``x(t)``: predict, nominal input, shield.

        With a delay this is one instant of the fast stage (:mod:`delayshield.runtime.fast`)
        on a virtual clock with zero compute time: release slot ``t``, predict
        ``xhat(t + tau)`` over the inputs of slots ``t .. t + tau - 1`` (eq. 18), the
        nominal at it, the shield (eqs. 20-21), commit to slot ``t + tau``; one native call
        on the compiled backend (``ds_fast_advance_io``), the Python ``PaperStage``
        otherwise. A step that raises changes nothing.

        ``p`` is the measured exogenous signal ``p(t)`` of a model built by
        :meth:`~delayshield.system.DiscreteSystem.with_signal` (``x`` is then the plant
        state); the predictor rolls it forward with the signal's declared predictor.

        Raises
        ------
        ShieldInfeasible
            If no permissive input exists at the (predicted) state and the shield is
            configured to raise.
        InvalidInputError
            If ``x`` has the wrong shape or is not finite; :class:`NonFiniteError` if the
            prediction or the nominal input is not finite.
        """
        if p is not None:
            x = self.system.join_signal(x, p)
        fast = self._fast
        if fast is not None:
            return fast(x)
        if not self._ready:
            raise InvalidInputError("call reset(x0) before step(x)")
        xv = self.system.state_of(x)
        if getattr(self, "_recovering", False):
            self._check_recovered(xv)
        if self._monitor is not None:
            pre = self._inflight_matrix()  # the inputs in flight, before the step
            return self._watch(xv, pre, self._step_validated(xv))
        return self._step_validated(xv)

    def _inflight_matrix(self) -> FloatArray:
        """The inputs in flight as a fresh ``(n_u, tau)`` matrix, oldest first (the
        predictor's layout): read from the fast stage's slots when it holds them."""
        if self._live():
            return np.array(self._inflight().T, order="F")
        return self._predictor.matrix.copy()

    def _watch(self, xv: FloatArray, inputs: FloatArray, step: ControlStep) -> ControlStep:
        """The robust margin's hypotheses at this step (:class:`RegionMonitor`): the
        disturbance the measured state reveals, then the region and input box; flagged on
        the step, warned once per run (each kind) or raised as the shield says."""
        monitor = self._monitor
        assert monitor is not None
        step._outside, step._model_error = monitor.check_step(xv, inputs, step.u, stacklevel=3)
        return step

    def _step_validated(self, xv: FloatArray) -> ControlStep:
        """Steps 3-5 at a validated measured state (the Python or the compiled path)."""
        if not self.delay:
            return self._step_now(xv)
        call = self.compiled
        if call is None:
            assert self._stage is not None
            _, c = self._stage.advance(xv)
            return ControlStep(c.u, c.u_nominal, c.x_predicted, c.modified, c.certified, c.psi)
        assert isinstance(call, FastStageCall)
        self._io_xv[:] = xv
        if self._fused:
            status = call.advance_io(call.capsule)
        else:  # the nominal in Python between the prediction and the rest of the instant
            status = call.begin_io(call.capsule)
            if status == 0:
                rec = call.rec
                uh = self.nominal_input(rec[self._sx].copy())  # raises: nothing changed
                inbox, n_u = call.inbox, self.system.n_u
                inbox[0], inbox[1], inbox[2] = rec[self._islot], rec[self._iinst], 1.0
                inbox[3:3 + n_u] = uh
                call.io[self._io_offers] = 1.0
                status = call.advance_io(call.capsule)
                call.io[self._io_offers] = 0.0
        if status == 0:
            o = call.rec.copy()
            return ControlStep(o[self._su], o[self._suh], o[self._sx],
                               o.item(self._imod) != 0.0, True, o.item(self._ipsi))
        return self._native_other(status, xv)

    def _step_now(self, xv: FloatArray) -> ControlStep:
        """No delay: the nominal and the shield at ``x(t)``, applied at ``t`` (no slot ahead
        to commit to, so no fast stage: it commits ``tau_s >= 1`` slots ahead)."""
        call = self.compiled
        if call is not None and self._fused:  # ds_step (an empty buffer)
            call.x[:] = xv
            status = call.cstep(call.capsule, call.ptr_x, self._ptr_buf, call.ptr_out_step)
            if status <= STATUS_MODIFIED:
                o = call.out_step.copy()
                return ControlStep(o[self._su], o[self._suh], o[self._sx],
                                   status == STATUS_MODIFIED, True, float(o[self._ipsi]))
            return self._native_other(status, xv)
        u_h = self.nominal_input(xv)
        result = self._filter(self._shield_state_of(xv, xv), u_h)
        return ControlStep(result.u, u_h, xv, result.modified, result.certified, result.psi)

    def _shield_state_of(self, xv: FloatArray, x_pred: FloatArray) -> FloatArray:
        if self.shield_state == "augmented":
            inputs = self._inflight() if self._live() else self._predictor.buffer
            return np.concatenate([xv, inputs.ravel()])
        return x_pred

    def _make_fast_step(self) -> Callable[[Any], ControlStep]:
        """The fused native step with everything it needs bound as locals (the hot path):
        one native call per step, ``ds_fast_advance_io`` (``ds_step`` without a delay)."""
        call = self.compiled
        assert call is not None
        shape, n_x, ndarray, f64 = self._shape_x, self.system.n_x, np.ndarray, _F64
        layout, ipsi = (self._su, self._suh, self._sx), self._ipsi
        make, other = _StepView, self._native_other
        capsule = call.capsule
        if isinstance(call, FastStageCall):
            xio, advance, rec, imod = self._io_xv, call.advance_io, call.rec, self._imod

            def fast_step(x: Any) -> ControlStep:
                if x.__class__ is not ndarray or x.dtype is not f64 or x.shape != shape:
                    x = as_vector(x, n_x, "x")
                xio[:] = x
                status = advance(capsule)
                if status == 0:
                    o = rec.copy()
                    return make(o, layout, o.item(imod) != 0.0, o.item(ipsi))
                return other(status, x)
        else:
            xbuf, cstep, out = call.x, call.cstep, call.out_step
            px, pb, po = call.ptr_x, self._ptr_buf, call.ptr_out_step
            modified = STATUS_MODIFIED

            def fast_step(x: Any) -> ControlStep:
                if x.__class__ is not ndarray or x.dtype is not f64 or x.shape != shape:
                    x = as_vector(x, n_x, "x")
                xbuf[:] = x
                status = cstep(capsule, px, pb, po)
                if status <= modified:
                    o = out.copy()
                    return make(o, layout, status == modified, o.item(ipsi))
                return other(status, x)

        fast_step.caller = call  # type: ignore[attr-defined]  # keeps the capsule alive
        if self._monitor is None:
            return fast_step
        # the inputs in flight before each step, read from the stage's slots at that step
        # (a matrix bound here would be this moment's copy, stale after the first step)
        inflight, watch = self._inflight_matrix, self._watch

        def watched_step(x: Any) -> ControlStep:
            if x.__class__ is not ndarray or x.dtype is not f64 or x.shape != shape:
                x = as_vector(x, n_x, "x")
            pre = inflight()
            return watch(x, pre, fast_step(x))

        watched_step.caller = call  # type: ignore[attr-defined]
        return watched_step

    def _native_other(self, status: int, xv: FloatArray) -> ControlStep:
        """A native step that committed nothing: raise, or filter in Python (an infeasible
        step under the shield's policy, a build without a native solver) and commit."""
        call = self.compiled
        assert call is not None
        staged = isinstance(call, FastStageCall)
        o = call.rec.copy() if isinstance(call, FastStageCall) else call.out_step.copy()
        if status == STATUS_BAD_STATE:
            as_vector(xv, self.system.n_x, "x")  # raises for a non-finite measurement
            raise NonFiniteError(f"the predicted state is not finite: {o[self._sx].tolist()}")
        if status == STATUS_BAD_NOMINAL:
            raise NonFiniteError(f"nominal(x) must be finite, got {o[self._suh].tolist()} at "
                                 f"{o[self._sx].tolist()}")
        if status not in (STATUS_INFEASIBLE, STATUS_FALLBACK):
            raise NativeLibraryError(f"the native step answered {describe(status)}")
        x_pred, uh = o[self._sx], o[self._suh]
        s = self._shield_state_of(xv, x_pred)
        if status == STATUS_INFEASIBLE and self.compiled_filter is not None:
            result = self.compiled_filter.filter(s, uh)  # applies the policy
        else:  # no native solver for this problem: the Python shield solves and decides
            result = self.filter_shield.filter_validated(s.copy(), uh.copy())
        if staged:
            assert isinstance(call, FastStageCall)
            self._io_u[:] = result.u
            call.io[self._io_cert] = float(result.certified)
            done = call.commit_io(call.capsule)
            if done != 0:
                raise NativeLibraryError(f"ds_fast_commit failed: {describe(done)}")
        return ControlStep(result.u, uh, x_pred, result.modified, result.certified, result.psi)


    def filter(self, x_predicted: Any, u_nominal: Any) -> ShieldResult:
        """Step 5 alone: shield a candidate ``u_H`` at the predicted state (eqs. 20-21).

        The compiled filter when the compiled backend is in use, else the Python shield;
        the shield's infeasibility policy applies. It does not touch the predictor.

        Raises
        ------
        ShieldInfeasible
            As :meth:`Shield.filter`.
        """
        xv = as_vector(x_predicted, self.filter_shield.system.n_x, "x_predicted")
        uh = as_vector(u_nominal, self.system.n_u, "u_nominal")
        return self._filter(xv, uh)

    def export_c(self, path: str | Path, *, fast_stage: bool = False) -> list[Path]:
        """Write the C sources of this controller's step to folder ``path``.

        See :func:`delayshield.native.export_c`.

        Parameters
        ----------
        path : str or Path
        fast_stage : bool
            Also write the fast stage (``ds_fast_stage.h``: ``ds_fast_init /
            ds_fast_release / ds_fast_step``, actuator slots, static memory) running this
            controller the paper's way: the nominal inside the stage, ``tau_s = delay``, no
            backup chain (see :meth:`delayshield.runtime.core.Runtime.export_c` for the two-stage
            runtime's). Needs the compensated mode and a traced nominal.

        Raises
        ------
        InvalidInputError
            With ``fast_stage=True``, for a controller that has no such stage.
        """
        with CASADI_LOCK:
            spec = replace(self.step_spec(), fast=None)  # the step alone (ds_step, ds_reset)
            if fast_stage:
                if self.shield_state != "predicted" or self.horizon != self.delay or (
                        self.delay < 1 or self.nominal_function is None):
                    raise InvalidInputError(
                        "export_c(fast_stage=True) needs the compensated controller with delay "
                        ">= 1 and a traced nominal (trace_nominal=True)")
                spec = replace(spec, fast=FastSpec(
                    backup_chain=0, policy="nominal",
                    on_infeasible=self.filter_shield.on_infeasible))
            return export_c(spec, path)


_DEPRECATED_MODES = {"no_shield": "UnshieldedController", "augmented": "AugmentedController"}
"""The first release's ``SafeController`` modes that are now classes of their own."""


class SafeController(ShieldedController):
    """Shield-based safe controller with computation-delay compensation (Fig. 1, Steps 1-5).

    Parameters
    ----------
    system : DiscreteSystem
        Model of the plant ``x(t+1) = f(x(t), u(t))`` used for prediction.
    barrier : HighOrderCBF or sequence of HighOrderCBF
        The barrier(s) of the plant (relative degree ``r``, ``r`` alphas; Step 1). With
        several, the shield enforces all of them at the predicted state.
    nominal : callable or casadi.Function
        The predesigned controller ``H(x) -> u``.
    delay : int
        Computation delay ``tau`` in steps (non-negative integer).
    mode : {"compensated", "uncompensated"}
        ``"compensated"`` is the paper's controller: ``H`` and the shield act on the
        predicted state ``xhat(t + tau)``. ``"uncompensated"`` skips the predictor and acts
        on the measured state ``x(t)`` (the paper's Fig. 4). The existing method and the
        unshielded reference are :class:`~delayshield.baselines.AugmentedController` and
        :class:`~delayshield.baselines.UnshieldedController`.
    shield : Shield, optional
        A configured shield on the same barrier(s) (solver, margin, infeasibility policy);
        default ``Shield(barrier)``.
    backend : {"auto", "python", "compiled"}
        ``"compiled"`` generates C code for the step, compiles it once with the system C
        compiler into the verified cache (:mod:`delayshield.native.cache`) and calls it
        natively; without a compiler it warns and falls back to ``"python"``, and an
        unusable cache raises :class:`~delayshield.errors.NativeLibraryError`.
        ``"auto"`` (default) takes the compiled path whenever it can and otherwise warns
        (unusable cache) or silently (no compiler) uses Python. :attr:`backend` tells which
        is in use. A shield over a finite action set always runs in Python.
    trace_nominal : bool or "auto"
        ``"auto"`` (default): trace ``nominal`` once with CasADi; if it traces and agrees
        with its Python call at ``reset`` (four states near ``x0``), each step is one native
        call (predict, nominal, shield, push); otherwise the nominal runs in Python between
        two native calls. ``True`` raises :class:`~delayshield.errors.TracingError` where
        ``"auto"`` falls back (also for a nominal whose trace does not depend on the state,
        such as a random policy); ``False`` never traces: use it for a nominal with internal
        state (a counter, a warm-started solver), which a trace would freeze. A
        ``casadi.Function`` nominal is used symbolically unless it contains a solver or
        other black box (an IPOPT MPC), which is called from Python.

    Examples
    --------
    >>> from delayshield import SafeController
    >>> from delayshield.systems import unicycle
    >>> system = unicycle.make_system()
    >>> barrier = unicycle.make_barrier(system)
    >>> ctrl = SafeController(system, barrier, unicycle.nominal, delay=1)
    >>> ctrl.reset(unicycle.X0).round(3).tolist()
    [[-12.5]]
    >>> step = ctrl.step(unicycle.X0)
    >>> step.modified
    False
    """

    def __new__(cls, *args: Any, **kwargs: Any) -> Any:
        """Deprecated modes of the first release: ``"no_shield"`` gives an
        :class:`~delayshield.baselines.UnshieldedController`, ``"augmented"`` an
        :class:`~delayshield.baselines.AugmentedController` (with a ``DeprecationWarning``;
        the modes go in the next release)."""
        mode = args[4] if len(args) > 4 else kwargs.get("mode", "compensated")
        if cls is SafeController and mode in _DEPRECATED_MODES:
            from . import baselines

            replacement = _DEPRECATED_MODES[mode]
            warnings.warn(
                f"SafeController(mode={mode!r}) is deprecated and will be removed in 0.4.0: "
                f"use delayshield.{replacement}(system, barrier, nominal, delay, ...)",
                DeprecationWarning, stacklevel=2)
            rest = dict(kwargs)
            rest.pop("mode", None)
            positional = args[:4]
            if mode == "no_shield":  # no shield: nothing to compile or trace
                rest.pop("backend", None)
                rest.pop("trace_nominal", None)
                rest.pop("augmented_alphas", None)
            return getattr(baselines, replacement)(*positional, **rest)
        return super().__new__(cls)

    def __init__(
        self,
        system: DiscreteSystem,
        barrier: HighOrderCBF | Sequence[HighOrderCBF],
        nominal: Callable[[FloatArray], Any],
        delay: int,
        mode: Mode = "compensated",
        *,
        shield: Shield | None = None,
        backend: Backend = "auto",
        trace_nominal: TraceNominal = "auto",
    ) -> None:
        if mode not in MODES:
            hint = (" (the baselines are delayshield.baselines.AugmentedController and "
                    "UnshieldedController)" if mode in ("augmented", "no_shield") else "")
            raise InvalidInputError(f"mode must be one of {MODES}, got {mode!r}{hint}")
        self.mode: Mode = mode
        self.label = mode
        super().__init__(system, barrier, nominal, delay, shield=shield, backend=backend,
                         trace_nominal=trace_nominal)

    @property
    def horizon(self) -> int:
        """Prediction steps of the compiled predictor (``delay`` when compensated, else 0)."""
        return self.delay if self.mode == "compensated" else 0


def _has_black_box(fn: ca.Function) -> bool:
    """Does ``fn`` call something CasADi cannot generate C for (a solver, a callback)?

    CasADi >= 3.6 expands such a call into an SX call node instead of raising, so the
    embedded functions are inspected as well (:func:`_black_boxes`).
    """
    if _black_boxes(fn):
        return True
    if fn.is_a("SXFunction"):
        return False
    try:
        fn.expand()
    except RuntimeError:
        return True
    return False


def _black_boxes(fn: ca.Function) -> list[ca.Function]:
    """The functions ``fn`` embeds (itself included) that wrap an external library
    (``IpoptInterface``, ``QpoasesInterface``, ``CvodesInterface``, ...), Python callbacks
    or compiled externals. CasADi's own solvers (``sqpmethod``, ``qrqp``) generate C."""
    try:
        functions = [fn, *fn.find_functions()]
    except (AttributeError, RuntimeError):  # no find_functions: rely on expand()
        functions = [fn]
    return [g for g in functions if g.class_name().endswith("Interface")
            or g.class_name() in ("CallbackInternal", "GenericExternal")]


def _black_box_label(fn: ca.Function) -> str:
    """What ``fn`` calls that blocks code generation: ``"IPOPT"``, ``"a callback"``, ..."""
    labels: list[str] = []
    for g in _black_boxes(fn):
        cls = g.class_name()
        if cls.endswith("Interface"):  # a plugin: IpoptInterface -> IPOPT
            label = cls[: -len("Interface")].upper()
        elif cls == "CallbackInternal":
            label = "a callback"
        else:
            label = f"an external library ({g.name()})"
        if label not in labels:
            labels.append(label)
    return " and ".join(labels) or "a black box"
