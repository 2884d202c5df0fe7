"""Baselines the paper's controller is compared with, on the ``simulate`` protocol.

* :class:`AugmentedController`, the *existing method* the paper improves on: the shield
  uses a HOCBF of relative degree ``r + tau`` of the lifted ``h`` on the augmented system
  ``F_tau`` (eq. 9, Prop. 1), evaluated at ``[x(t), u(t-tau), ..., u(t-1)]``, with
  ``r + tau`` class-K functions; the nominal controller still acts on ``xhat(t + tau)``.
* :class:`UnshieldedController`, the reference for the cost of safety: ``H(xhat(t + tau))``
  applied unfiltered (its ``certified`` flag reports whether that input happened to be
  permissive at the predicted state).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from .barrier import HighOrderCBF
from .controller import Backend, ControlStep, ShieldedController, TraceNominal
from .delay import augment
from .errors import InvalidInputError, UnsafeInitialStateError
from .shield import Shield
from .system import DiscreteSystem

__all__ = ["AugmentedController", "UnshieldedController"]

FloatArray = NDArray[np.float64]


class AugmentedController(ShieldedController):
    """The existing method (Prop. 1): HOCBF of degree ``r + tau`` on ``F_tau`` (eq. 9).

    Parameters
    ----------
    system, barrier, nominal, delay, shield, backend, trace_nominal
        As for :class:`~delayshield.controller.SafeController`; ``shield`` supplies the
        settings (solver, margin, policy) of the augmented shield and runs Step 2.
    augmented_alphas : sequence, optional
        The ``r + tau`` class-K functions of the augmented HOCBF (the same for every
        barrier), ``augmented_alphas[j - 1]`` defining ``psi_j`` of the augmented barrier.
        Default: the barrier's own ``r`` alphas followed by ``tau`` copies of its last one.
    delay_alpha : ClassKFunction or float, optional
        Instead of ``augmented_alphas``: one class-K function (or gain) for the ``tau``
        *delay levels*, placed first, followed by each barrier's own ``r`` alphas, i.e.
        ``[delay_alpha] * tau + barrier.alphas``. The augmented barrier's first ``tau``
        levels then look ahead through the buffered inputs: with the identity
        ``delay_alpha = Linear(1)`` (or ``1.0``), ``psi_j(x_tau) = h(xhat(t + j))`` for
        ``j <= tau`` and ``psi_{tau + r}(x_tau, u) = psi_r(xhat(t + tau), u)``, so the
        method coincides with the proposed controller (bit for bit on the unicycle; see
        the docs, "Method"). Any other gain is more conservative.

    Raises
    ------
    InvalidInputError
        If both ``augmented_alphas`` and ``delay_alpha`` are given.

    Examples
    --------
    >>> from delayshield.baselines import AugmentedController
    >>> from delayshield.systems import unicycle
    >>> system = unicycle.make_system()
    >>> ctrl = AugmentedController(system, unicycle.make_barrier(system), unicycle.nominal,
    ...                            delay=2, backend="python")
    >>> ctrl.augmented_shield.barrier.relative_degree
    4
    """

    shield_state = "augmented"
    label = "augmented"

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
        augmented_alphas: Sequence[Any] | None = None,
        delay_alpha: Any = None,
    ) -> None:
        if augmented_alphas is not None and delay_alpha is not None:
            raise InvalidInputError("give augmented_alphas or delay_alpha, not both")
        self._augmented_alphas = None if augmented_alphas is None else list(augmented_alphas)
        self._delay_alpha = delay_alpha
        super().__init__(system, barrier, nominal, delay, shield=shield, backend=backend,
                         trace_nominal=trace_nominal)
        self.mode = "augmented"

    @property
    def augmented_shield(self) -> Shield:
        """The shield on the augmented barriers (it filters every step)."""
        return self.filter_shield

    def _make_filter_shield(self) -> Shield:
        aug = augment(self.system, self.delay)
        x_tau = aug.x_sym
        barriers = []
        for b in self.barriers:
            h_tau = ca.Function("h_tau", [x_tau], [b.h_function(x_tau[: self.system.n_x])])
            if self._augmented_alphas is not None:
                chosen = self._augmented_alphas
            elif self._delay_alpha is not None:
                chosen = [*([self._delay_alpha] * self.delay), *b.alphas]
            else:
                chosen = [*b.alphas, *([b.alphas[-1]] * self.delay)]
            barriers.append(HighOrderCBF(aug, h_tau, chosen, name=f"{b.name} (augmented)"))
        settings = dict(self.shield.settings)
        if settings["solver"] == "scalar" and self.system.n_u != 1:
            settings["solver"] = "auto"
        return Shield(barriers, **settings)

    def _after_chain(self, x0: FloatArray, inputs: FloatArray) -> None:
        x_tau = np.concatenate([x0, inputs.ravel()])
        for b in self.filter_shield.barriers:
            if not b.in_safe_set(x_tau):
                raise UnsafeInitialStateError(
                    f"[x0, u(-tau..-1)] is not in C_hat of the augmented barrier {b.name!r}: "
                    f"psi_j = {b.levels(x_tau).tolist()}")


class UnshieldedController(ShieldedController):
    """``H(xhat(t + tau))`` applied unfiltered: the reference for the cost of safety.

    Initial inputs are the nominal along the model chain from ``x0``. Each
    :class:`~delayshield.controller.ControlStep` reports ``psi`` of the plant's shield at the
    predicted state and ``certified`` when that input happened to be permissive. It runs in
    Python (a reference, not a filter).

    Parameters
    ----------
    system, barrier, nominal, delay
        As for :class:`~delayshield.controller.SafeController`.
    shield : Shield, optional
        Used only to evaluate ``psi_r`` (margin, tolerance, bounds).

    Examples
    --------
    >>> from delayshield.baselines import UnshieldedController
    >>> from delayshield.systems import unicycle
    >>> system = unicycle.make_system()
    >>> ref = UnshieldedController(system, unicycle.make_barrier(system), unicycle.nominal, 1)
    >>> ref.reset(unicycle.X0).round(3).tolist()
    [[-12.5]]
    """

    label = "no_shield"
    _uses_stage = False  # a reference with no shield: its own predictor, no fast stage

    def __init__(
        self,
        system: DiscreteSystem,
        barrier: HighOrderCBF | Sequence[HighOrderCBF],
        nominal: Callable[[FloatArray], Any],
        delay: int,
        *,
        shield: Shield | None = None,
    ) -> None:
        super().__init__(system, barrier, nominal, delay, shield=shield, backend="python",
                         trace_nominal=False)
        self.mode = "no_shield"

    def _covered_by_robust_margin(self) -> bool:
        return False  # nothing is filtered: no theorem to monitor

    def reset(self, x0: Any, p0: Any = None, *,
              on_unsafe_start: Literal["raise", "recover"] = "raise") -> FloatArray:
        """Initial inputs: the nominal along the model chain from ``x0`` (oldest first).

        The unshielded reference accepts every ``x0`` (``on_unsafe_start`` is validated
        for the common signature, it changes nothing)."""
        if on_unsafe_start not in ("raise", "recover"):
            raise InvalidInputError(
                f"on_unsafe_start must be 'raise' or 'recover', got {on_unsafe_start!r}")
        x = self.system.state_of(x0, p0, "x0")
        inputs = np.zeros((self.delay, self.system.n_u))
        for k in range(self.delay):
            inputs[k] = self.nominal_input(x)
            x = self.system.step(x, inputs[k])
        self.predictor.reset(inputs)
        self._ready = True
        return inputs

    def step(self, x: Any, p: Any = None) -> ControlStep:
        """``u(t) = H(xhat(t + tau))``, unfiltered (``p``: the measured signal, if any)."""
        if not self._ready:
            raise InvalidInputError("call reset(x0) before step(x)")
        xv = self.system.state_of(x, p)
        x_pred = self.predictor.predict_validated(xv)
        u_h = self.nominal_input(x_pred)
        self.predictor.push_validated(u_h)
        cert = self.shield.certify(x_pred, u_h)  # the shield's one rule (margin - tol)
        return ControlStep(u_h, u_h.copy(), x_pred, False, cert.certified, cert.psi)
