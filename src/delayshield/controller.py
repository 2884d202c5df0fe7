"""The paper's safe controller (Section 4, Steps 1-5): predictor, nominal controller, shield."""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ._fast import FastFunction
from ._tracing import as_nonnegative_int, as_vector, trace
from .barrier import HighOrderCBF
from .codegen import (
    STATUS_BAD_NOMINAL,
    STATUS_MODIFIED,
    CompilerNotFoundError,
    NativeStep,
)
from .delay import Predictor, augment
from .errors import (
    DelayShieldError,
    InvalidInputError,
    NonFiniteError,
    ShieldInfeasible,
    TracingError,
    UnsafeInitialStateError,
)
from .shield import Shield, ShieldResult
from .system import DiscreteSystem

__all__ = ["ControlStep", "SafeController"]

Mode = Literal["compensated", "uncompensated", "augmented", "no_shield"]
Backend = Literal["auto", "python", "compiled"]
_MODES = ("compensated", "uncompensated", "augmented", "no_shield")
_BACKENDS = ("auto", "python", "compiled")


@dataclass(frozen=True, kw_only=True)
class ControlStep:
    """What the safe controller decided at one time step.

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
        ``min_i psi_r^i(x_predicted, u)``; in mode ``"augmented"`` the augmented barrier's
        ``psi_{r+tau}`` at ``[x(t), u(t-tau), ..., u(t-1)]``.
    x_predicted : (n_x,) ndarray
        ``xhat(t + tau)`` (eq. 18); the measured state in ``uncompensated`` mode.
    """

    u: NDArray[np.float64]
    u_nominal: NDArray[np.float64]
    modified: bool
    certified: bool
    psi: float
    x_predicted: NDArray[np.float64]


class SafeController:
    """Shield-based safe controller with computation-delay compensation (Fig. 1, Steps 1-5).

    Parameters
    ----------
    system : DiscreteSystem
        Model of the plant ``x(t+1) = f(x(t), u(t))`` used for prediction.
    barrier : HighOrderCBF or sequence of HighOrderCBF
        The barrier(s) of the plant (relative degree ``r``, ``r`` alphas; Step 1). With
        several, the shield enforces all of them at the predicted state.
    nominal : callable
        The predesigned controller ``H(x) -> u`` (any callable on NumPy arrays).
    delay : int
        Computation delay ``tau`` in steps (non-negative integer).
    mode : {"compensated", "uncompensated", "augmented", "no_shield"}
        ``"compensated"`` is the paper's controller: ``H`` and the shield act on the
        predicted state ``xhat(t + tau)``. ``"uncompensated"`` skips the predictor and
        acts on the measured state ``x(t)`` (the paper's Fig. 4). ``"augmented"`` is the
        "existing method" the paper improves on: the shield uses a HOCBF of relative
        degree ``r + tau`` of the lifted ``h`` on the augmented system ``F_tau`` (eq. 9,
        Prop. 1), evaluated at ``[x(t), u(t-tau), ..., u(t-1)]``, with ``r + tau`` alphas
        (``augmented_alphas``); ``H`` still acts on ``xhat(t + tau)``. ``"no_shield"``
        applies ``H(xhat(t + tau))`` unfiltered (a reference for the cost of safety).
    shield : Shield, optional
        A configured shield on the same barrier(s) (solver, margin, infeasibility
        policy); default ``Shield(barrier)``.
    backend : {"auto", "python", "compiled"}
        ``"compiled"`` generates C code for the step (predictor, the nominal controller
        when it is symbolic, the permissive test and the exact scalar solver), compiles it
        once with the system C compiler (cached on disk by a hash of the sources) and calls
        it natively; without a compiler it warns and falls back to ``"python"``.
        ``"auto"`` (default) takes the compiled path whenever a compiler is available.
        The attribute :attr:`backend` tells which one is in use. Several inputs: the
        pass-through test runs natively, an active step calls the Python NLP back-end.
        A shield over a finite action set always runs in Python (one vectorised call).
    trace_nominal : bool
        Trace ``nominal`` once with CasADi so that it runs inside the compiled step. Only
        for pure functions of the state (checked against the Python call at ``reset``).
        A ``casadi.Function`` nominal is used symbolically without this flag.
    augmented_alphas : sequence, optional
        Mode ``"augmented"`` only: the ``r + tau`` class-K functions of the augmented HOCBF
        (the same for every barrier). Default: the barrier's own ``r`` alphas followed by
        ``tau`` copies of its last one.

    Examples
    --------
    >>> from delayshield import SafeController
    >>> from delayshield.systems import unicycle
    >>> system = unicycle.make_system()
    >>> ctrl = SafeController(system, unicycle.make_barrier(system), unicycle.nominal, delay=1)
    >>> ctrl.reset(unicycle.X0).round(3).tolist()
    [[-12.5]]
    >>> step = ctrl.step(unicycle.X0)
    >>> step.modified
    False
    """

    def __init__(
        self,
        system: DiscreteSystem,
        barrier: HighOrderCBF | Sequence[HighOrderCBF],
        nominal: Callable[[NDArray[np.float64]], Any],
        delay: int,
        mode: Mode = "compensated",
        *,
        shield: Shield | None = None,
        backend: Backend = "auto",
        trace_nominal: bool = False,
        augmented_alphas: Sequence[Any] | None = None,
    ) -> None:
        if not isinstance(system, DiscreteSystem):
            raise InvalidInputError(f"system must be a DiscreteSystem, got {type(system).__name__}")
        barriers = [barrier] if isinstance(barrier, HighOrderCBF) else list(barrier)
        if not barriers or not all(isinstance(b, HighOrderCBF) for b in barriers):
            raise InvalidInputError(
                "barrier must be a HighOrderCBF or a non-empty sequence of them, got "
                f"{type(barrier).__name__}"
            )
        for b in barriers:
            if b.system.n_x != system.n_x or b.system.n_u != system.n_u:
                raise InvalidInputError(
                    "barrier was built for a system of different dimensions "
                    f"({b.system.n_x}, {b.system.n_u}) than ({system.n_x}, {system.n_u})"
                )
        if not callable(nominal):
            raise InvalidInputError("nominal must be a callable H(x) -> u")
        if backend not in _BACKENDS:
            raise InvalidInputError(f"backend must be one of {_BACKENDS}, got {backend!r}")
        if mode not in _MODES:
            raise InvalidInputError(f"mode must be one of {_MODES}, got {mode!r}")
        if shield is not None and set(map(id, shield.barriers)) != set(map(id, barriers)):
            raise InvalidInputError("shield must be built on the same barrier(s)")
        self.system = system
        self.barriers: tuple[HighOrderCBF, ...] = tuple(barriers)
        self.barrier = barriers[0]
        self.nominal = nominal
        self.delay = as_nonnegative_int(delay, "delay")
        self.mode: Mode = mode
        self.shield = shield if shield is not None else Shield(self.barriers)
        self.predictor = Predictor(system, self.delay)
        xs = system.x_sym
        self._h_all = FastFunction(
            ca.Function("h_all", [xs], [ca.vertcat(*[b.h_function(xs) for b in barriers])])
        )
        self.nominal_function = self._symbolic_nominal(nominal, trace_nominal)
        if augmented_alphas is not None and mode != "augmented":
            raise InvalidInputError("augmented_alphas is only used with mode='augmented'")
        self.augmented_shield: Shield | None = None
        if mode == "augmented":
            self.augmented_shield = self._augmented_shield(augmented_alphas)
        native_modes = ("compensated", "uncompensated")
        finite = self.shield.actions is not None
        self._fused = self._build_fused() if mode in native_modes and not finite else None
        self._native: NativeStep | None = None
        self.backend: Literal["python", "compiled"] = "python"
        if backend == "compiled" and (mode not in native_modes or finite):
            what = "a finite action set" if finite else f"mode {mode!r}"
            warnings.warn(f"{what} has no compiled backend; using the Python backend",
                          RuntimeWarning, stacklevel=2)
        elif backend != "python" and mode in native_modes and not finite:
            self._native = self._build_native(required=backend == "compiled")
            if self._native is not None:
                self.backend = "compiled"
        self._ready = False
        self._nominal_checked = False

    def _augmented_shield(self, alphas: Sequence[Any] | None) -> Shield:
        """The existing method's shield: HOCBF of degree r + tau on F_tau (eq. 9, Prop. 1)."""
        aug = augment(self.system, self.delay)
        x_tau = aug.x_sym
        barriers = []
        for b in self.barriers:
            h_tau = ca.Function("h_tau", [x_tau], [b.h_function(x_tau[: self.system.n_x])])
            chosen = list(alphas) if alphas is not None else [
                *b.alphas, *([b.alphas[-1]] * self.delay)]
            barriers.append(HighOrderCBF(aug, h_tau, chosen, name=f"{b.name} (augmented)"))
        settings = dict(self.shield.settings)
        if settings["solver"] == "scalar" and self.system.n_u != 1:
            settings["solver"] = "auto"
        return Shield(barriers, **settings)

    def _symbolic_nominal(self, nominal: Any, trace_nominal: bool) -> ca.Function | None:
        x = self.system.x_sym
        if isinstance(nominal, ca.Function):
            if nominal.n_in() != 1 or nominal.numel_in(0) != self.system.n_x or (
                nominal.numel_out(0) != self.system.n_u
            ):
                raise InvalidInputError(
                    f"nominal as a casadi.Function must map ({self.system.n_x},) to "
                    f"({self.system.n_u},)"
                )
            fn = nominal
            self.nominal = lambda s: np.asarray(fn(s), dtype=float).reshape(-1)
            return fn
        if not trace_nominal:
            return None
        expr = trace(nominal, [x], self.system.n_u, "nominal(x)")
        return ca.Function("nominal", [x], [expr], ["x"], ["u"])

    def _build_native(self, required: bool) -> NativeStep | None:
        try:
            return NativeStep(self)
        except CompilerNotFoundError as exc:
            if required:
                warnings.warn(f"{exc}; falling back to the Python backend", RuntimeWarning,
                              stacklevel=3)
            return None
        except DelayShieldError as exc:
            warnings.warn(f"{exc}; falling back to the Python backend", RuntimeWarning,
                          stacklevel=3)
            return None

    def safety_value(self, x: Any) -> float:
        """``min_i h_i(x)`` over the barriers (``h(x)`` for one barrier)."""
        return float(self._h_all(as_vector(x, self.system.n_x, "x"))[0].min())

    def _nominal(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        if not np.isfinite(x).all():
            raise NonFiniteError(f"the predicted state is not finite: {x.tolist()}")
        raw = self.nominal(x)
        try:
            values = np.array(raw, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            return as_vector(raw, self.system.n_u, "nominal(x)")  # raises with a message
        if values.shape != (self.system.n_u,):
            return as_vector(raw, self.system.n_u, "nominal(x)")  # raises with a message
        if not np.isfinite(values).all():
            raise NonFiniteError(
                f"nominal(x) must be finite, got {values.tolist()} at {x.tolist()}"
            )
        return values

    def reset(self, x0: Any) -> NDArray[np.float64]:
        """Step 2: compute chained-permissive initial inputs ``u(-tau), ..., u(-1)``.

        ``u(-tau+j)`` is the shielded nominal input at the state the model reaches from
        ``x(0)`` after the previous initial inputs, so ``[x(0), u(-tau), ..., u(-1)]`` lies
        in ``C_hat_tau`` (eq. 15) and Prop. 2 applies from ``t = 0``.

        Parameters
        ----------
        x0 : (n_x,) array_like
            The initial state; must lie in ``C_hat`` (eq. 5).

        Returns
        -------
        (tau, n_u) ndarray
            The initial inputs, oldest first; they are loaded into the predictor.

        Raises
        ------
        UnsafeInitialStateError
            If ``x0`` is not in ``C_hat``.
        ShieldInfeasible
            If the chain has no permissive input at some step.
        """
        x = as_vector(x0, self.system.n_x, "x0")
        self.shield.reset()
        if self.augmented_shield is not None:
            self.augmented_shield.reset()
        if self.mode == "no_shield":
            return self._reset_unshielded(x)
        for b in self.barriers:
            if not b.in_safe_set(x):
                raise UnsafeInitialStateError(
                    f"x0 = {x.tolist()} is not in C_hat of barrier {b.name!r}: psi_j(x0, 0) "
                    f"for j < r = {b.levels(x).tolist()}"
                )
        if self.nominal_function is not None and not self._nominal_checked:
            self._check_traced_nominal(x)
            self._nominal_checked = True
        inputs = np.zeros((self.delay, self.system.n_u))
        for k in range(self.delay):
            result = self.shield.filter(x, self._nominal(x))
            if not result.certified:
                raise ShieldInfeasible(
                    f"Step 2: no permissive initial input u({k - self.delay}) at predicted "
                    f"state {x.tolist()}",
                    state=x, best_input=result.u, psi=result.psi, psi_values=result.psi_values,
                )
            inputs[k] = result.u
            x = self.system.step(x, result.u)
        if self.augmented_shield is not None:
            x_tau = np.concatenate([as_vector(x0, self.system.n_x, "x0"), inputs.ravel()])
            for b in self.augmented_shield.barriers:
                if not b.in_safe_set(x_tau):
                    raise UnsafeInitialStateError(
                        f"[x0, u(-tau..-1)] is not in C_hat of the augmented barrier "
                        f"{b.name!r}: psi_j = {b.levels(x_tau).tolist()}"
                    )
            self.augmented_shield.warm_up()
        self.predictor.reset(inputs)
        self.shield.warm_up()
        self._ready = True
        return inputs

    def _reset_unshielded(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Initial inputs of the ``no_shield`` reference: the nominal along the model chain."""
        inputs = np.zeros((self.delay, self.system.n_u))
        for k in range(self.delay):
            inputs[k] = self._nominal(x)
            x = self.system.step(x, inputs[k])
        self.predictor.reset(inputs)
        self._ready = True
        return inputs

    def _check_traced_nominal(self, x0: NDArray[np.float64]) -> None:
        """The traced nominal must agree with the Python one (catches impure callables)."""
        assert self.nominal_function is not None
        rng = np.random.default_rng(0)
        for k in range(4):
            xs = x0 if k == 0 else x0 + rng.normal(scale=0.1, size=x0.shape)
            ref = self._nominal(xs)
            got = np.asarray(self.nominal_function(xs), dtype=float).reshape(-1)
            if not np.allclose(got, ref, rtol=1e-9, atol=1e-9):
                raise TracingError(
                    f"the traced nominal controller disagrees with the Python one at {xs.tolist()}"
                    f" ({got.tolist()} vs {ref.tolist()}): it is not a pure function of the "
                    "state; use trace_nominal=False"
                )

    def step(self, x: Any) -> ControlStep:
        """Steps 3-5 at the measured state ``x(t)``: predict, nominal input, shield.

        Raises
        ------
        ShieldInfeasible
            If no permissive input exists at the (predicted) state and the shield is
            configured to raise.
        """
        if not self._ready:
            raise InvalidInputError("call reset(x0) before step(x)")
        xv = as_vector(x, self.system.n_x, "x")
        if self._native is not None:
            return self._native_step(xv)
        if self._fused is not None:
            return self._fused_step(xv)
        x_pred = self.predictor.predict_validated(xv) if self.mode != "uncompensated" else xv
        u_h = self._nominal(x_pred)
        if self.mode == "no_shield":
            self.predictor.push_validated(u_h)
            psi = float(self.shield.psi_values(x_pred, u_h).min())
            permissive = bool(psi >= self.shield.margin - self.shield.tol
                              and self.shield._within_bounds(u_h))
            return ControlStep(u=u_h, u_nominal=u_h.copy(), modified=False,
                               certified=permissive, psi=psi, x_predicted=x_pred)
        if self.augmented_shield is not None:
            x_tau = np.concatenate([xv, self.predictor.matrix[:, : self.delay].ravel(order="F")])
            result = self.augmented_shield.filter_validated(x_tau, u_h)
        else:
            result = self.shield.filter_validated(x_pred, u_h)
        self.predictor.push_validated(result.u)
        return ControlStep(u=result.u, u_nominal=u_h, modified=result.modified,
                           certified=result.certified, psi=result.psi, x_predicted=x_pred)

    def filter(self, x_predicted: Any, u_nominal: Any) -> ShieldResult:
        """Step 5 alone: shield a candidate ``u_H`` at the predicted state (eqs. 20-21).

        For loops where the candidate comes from outside (an RL agent that observes
        ``xhat(t + tau)``, a remote planner): the caller predicts (``predictor``) and
        this applies ``shield`` through the compiled backend when it is in use (else
        the Python shield), with the shield's infeasibility policy. It does not touch the
        predictor's buffer.

        Returns
        -------
        ShieldResult

        Raises
        ------
        ShieldInfeasible
            As :meth:`Shield.filter`.
        """
        xv = as_vector(x_predicted, self.system.n_x, "x_predicted")
        uh = as_vector(u_nominal, self.system.n_u, "u_nominal")
        native = self._native
        if native is not None:
            status = native.filter(xv, uh)
            if status <= STATUS_MODIFIED:
                n_u = self.system.n_u
                u, values = native.filter_out[:n_u].copy(), native.filter_out[n_u:].copy()
                return ShieldResult(u=u, u_nominal=uh, modified=status == STATUS_MODIFIED,
                                    certified=True, feasible=True, psi=float(values.min()),
                                    psi_values=values)
        return self.shield.filter_validated(xv, uh)

    def _build_fused(self) -> FastFunction | None:
        """One CasADi function for the pass-through step: (x, buf) -> (x_hat, u_H, psi_r^i)."""
        if self.nominal_function is None:
            return None
        system = self.system
        x = ca.SX.sym("x", system.n_x)
        buf = ca.SX.sym("buf", system.n_u, max(self.delay, 1))
        x_hat = x
        if self.mode == "compensated":
            for k in range(self.delay):
                x_hat = system.symbolic(x_hat, buf[:, k])
        u_h = self.nominal_function(x_hat)
        psi = self.shield.constraints(x_hat, u_h)
        return FastFunction(ca.Function("fused_step", [x, buf], [x_hat, u_h, psi]))

    def _fused_step(self, xv: NDArray[np.float64]) -> ControlStep:
        assert self._fused is not None
        x_hat, u_h, psi = self._fused(xv, self.predictor.matrix)
        if not np.isfinite(u_h).all():
            raise NonFiniteError(f"nominal(x) must be finite, got {u_h.tolist()}")
        x_pred, uh = x_hat.copy(), u_h.copy()
        if psi.min() >= self.shield.margin and self.shield._within_bounds(uh):
            self.predictor.push_validated(uh)
            return ControlStep(u=uh, u_nominal=uh.copy(), modified=False, certified=True,
                               psi=float(psi.min()), x_predicted=x_pred)
        result = self.shield.filter_validated(x_pred, uh)
        self.predictor.push_validated(result.u)
        return ControlStep(u=result.u, u_nominal=uh, modified=result.modified,
                           certified=result.certified, psi=result.psi, x_predicted=x_pred)

    def _native_step(self, xv: NDArray[np.float64]) -> ControlStep:
        native = self._native
        assert native is not None
        n_u, n_x = self.system.n_u, self.system.n_x
        buf = self.predictor.matrix
        if native.has_nominal:
            status = native.step(xv, buf)
            out = native.step_out
            if status == STATUS_BAD_NOMINAL:
                raise NonFiniteError(f"nominal(x) must be finite, got {out[n_u:2 * n_u]}")
            u, u_h = out[:n_u].copy(), out[n_u : 2 * n_u].copy()
            x_pred = out[2 * n_u : 2 * n_u + n_x].copy()
            psi = out[2 * n_u + n_x :]
            if self.mode == "uncompensated" and status <= STATUS_MODIFIED:
                # compiled without prediction (horizon 0): keep the record of sent inputs
                self.predictor.push_validated(u)
        else:
            x_pred = native.predict(xv, buf).copy()
            u_h = self._nominal(x_pred)
            status = native.filter(x_pred, u_h)
            u, psi = native.filter_out[:n_u].copy(), native.filter_out[n_u:]
            if status <= STATUS_MODIFIED:
                self.predictor.push_validated(u)
        if status <= STATUS_MODIFIED:
            return ControlStep(u=u, u_nominal=u_h, modified=status == STATUS_MODIFIED,
                               certified=True, psi=float(psi.min()), x_predicted=x_pred)
        # No native answer (several inputs, or infeasible): the Python shield decides and
        # applies the infeasibility policy.
        result = self.shield.filter_validated(x_pred, u_h)
        self.predictor.push_validated(result.u)
        return ControlStep(u=result.u, u_nominal=u_h, modified=result.modified,
                           certified=result.certified, psi=result.psi, x_predicted=x_pred)

    def export_c(self, path: str | Path) -> list[Path]:
        """Write the C sources of this controller's step to folder ``path`` (see ``codegen``)."""
        from .codegen import export_c

        return export_c(self, path)
