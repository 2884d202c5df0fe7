"""The paper's safe controller (Section 4, Steps 1-5): predictor, nominal controller, shield."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ._tracing import as_nonnegative_int, as_vector
from .barrier import HighOrderCBF
from .delay import Predictor
from .errors import InvalidInputError, ShieldInfeasible, UnsafeInitialStateError
from .shield import Shield
from .system import DiscreteSystem

__all__ = ["ControlStep", "SafeController"]

Mode = Literal["compensated", "uncompensated"]
_MODES = ("compensated", "uncompensated")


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
        ``psi_r(x_predicted, u)``.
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
    mode : {"compensated", "uncompensated"}
        ``"compensated"`` is the paper's controller: ``H`` and the shield act on the
        predicted state ``xhat(t + tau)``. ``"uncompensated"`` skips the predictor and
        acts on the measured state ``x(t)`` (the paper's Fig. 4).
    shield : Shield, optional
        A configured shield on the same barrier(s) (solver, margin, infeasibility
        policy); default ``Shield(barrier)``.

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
        self._ready = False

    def safety_value(self, x: Any) -> float:
        """``min_i h_i(x)`` over the barriers (``h(x)`` for one barrier)."""
        return min(b.h(x) for b in self.barriers)

    def _nominal(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        return as_vector(self.nominal(x), self.system.n_u, "nominal(x)")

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
        for b in self.barriers:
            if not b.in_safe_set(x):
                raise UnsafeInitialStateError(
                    f"x0 = {x.tolist()} is not in C_hat of barrier {b.name!r}: psi_j(x0, 0) "
                    f"for j < r = {b.levels(x).tolist()}"
                )
        inputs = np.zeros((self.delay, self.system.n_u))
        for k in range(self.delay):
            result = self.shield.filter(x, self._nominal(x))
            if not result.certified:
                raise ShieldInfeasible(
                    f"Step 2: no permissive initial input u({k - self.delay}) at predicted "
                    f"state {x.tolist()}",
                    state=x, best_input=result.u, psi=result.psi,
                )
            inputs[k] = result.u
            x = self.system.step(x, result.u)
        self.predictor.reset(inputs)
        self.shield.warm_up()
        self._ready = True
        return inputs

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
        x_pred = self.predictor.predict_validated(xv) if self.mode == "compensated" else xv
        u_h = self._nominal(x_pred)
        result = self.shield.filter_validated(x_pred, u_h)
        self.predictor.push_validated(result.u)
        return ControlStep(u=result.u, u_nominal=u_h, modified=result.modified,
                           certified=result.certified, psi=result.psi, x_predicted=x_pred)
