"""Computation delay: augmented system (eq. 9), Mita's predictor (eq. 18), C_hat_tau (eq. 15)."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import casadi as ca
import numpy as np

from ._casadi_lock import casadi_guarded
from ._fast import FastFunction
from ._tracing import FloatArray, as_nonnegative_int, as_vector, check_limit, format_bytes
from .barrier import HighOrderCBF
from .errors import InvalidInputError
from .system import DiscreteSystem

__all__ = ["CERTIFICATION_TOL", "AugmentedSystem", "Predictor", "augment", "in_induced_safe_set"]


def _augmented_cost(n_x: int, n_u: int) -> Callable[[int], str]:
    def cost(n: int) -> str:
        return (f"a state x_tau of {n} entries ({n_x} + tau * {n_u}), dense Jacobians of "
                f"{format_bytes(8.0 * n * n)} and a relative degree r + tau searched through "
                "as many compositions of F_tau")
    return cost


def _unrolling_cost(system: DiscreteSystem) -> Callable[[int], str]:
    def cost(tau: int) -> str:
        size = system.function.n_instructions()
        return (f"a CasADi graph of {tau} copies of f (about {tau * size:,} instructions, "
                f"{size} per copy) built and evaluated at every step")
    return cost


def _validate_tau(system: DiscreteSystem, tau: Any, name: str = "tau") -> int:
    """``tau`` as a non-negative integer within the ``delay`` size limit."""
    return as_nonnegative_int(tau, name, limit="delay", estimate=_unrolling_cost(system))


class AugmentedSystem(DiscreteSystem):
    """The system ``F_tau`` of eq. 9 with state ``x_tau = [x, v_1, ..., v_tau]``.

    ``F_tau(x_tau, u) = [f(x, v_1), v_2, ..., v_tau, u]``: ``v_1`` is the input the plant
    applies now, ``u`` the input just computed, applied ``tau`` steps later.

    Use :func:`augment` to build one. ``base`` is the original system and ``tau`` the delay.
    """

    @casadi_guarded
    def __init__(self, base: DiscreteSystem, tau: int) -> None:
        if not isinstance(base, DiscreteSystem):
            raise InvalidInputError(f"base must be a DiscreteSystem, got {type(base).__name__}")
        tau = _validate_tau(base, tau)
        n_x, n_u = base.n_x, base.n_u
        # before any symbol of the augmented state exists
        check_limit("state_dim", n_x + tau * n_u, "the augmented dimension n_x + tau * n_u",
                    _augmented_cost(n_x, n_u))
        self.base = base
        self.tau = tau

        x = ca.SX.sym("x", n_x + tau * n_u)
        u = ca.SX.sym("u", n_u)
        if tau == 0:
            x_next = base.symbolic(x, u)
        else:
            v = [x[n_x + k * n_u : n_x + (k + 1) * n_u] for k in range(tau)]
            x_next = ca.vertcat(base.symbolic(x[:n_x], v[0]), *v[1:], u)
        fa = ca.Function("F_tau", [x, u], [x_next])
        super().__init__(
            fa,
            n_x + tau * n_u,
            n_u,
            input_bounds=(base.lower_bounds, base.upper_bounds),
            name=f"{base.name}[tau={tau}]",
        )

    def lift(self, h: Callable[[Any], Any]) -> Callable[[Any], Any]:
        """``h_tau(x_tau) = h(x)`` (Prop. 1): ``h`` of the plant state part of ``x_tau``."""
        n_x = self.base.n_x

        def h_tau(x_tau: Any) -> Any:
            return h(x_tau[:n_x])

        return h_tau

    def split(self, x_tau: Any) -> tuple[FloatArray, FloatArray]:
        """``(x, V)`` with ``V`` of shape ``(tau, n_u)``, rows ``v_1..v_tau``."""
        arr = as_vector(x_tau, self.n_x, "x_tau")
        n_x = self.base.n_x
        return arr[:n_x], arr[n_x:].reshape(self.tau, self.base.n_u)

    def join(self, x: Any, inputs: Any) -> FloatArray:
        """Stack a plant state and ``tau`` buffered inputs into ``x_tau``."""
        xv = as_vector(x, self.base.n_x, "x")
        vs = np.asarray(inputs, dtype=float).reshape(-1)
        if vs.size != self.tau * self.base.n_u:
            raise InvalidInputError(
                f"need {self.tau} inputs of size {self.base.n_u}, got {vs.size} numbers"
            )
        return np.concatenate([xv, vs])


def augment(system: DiscreteSystem, tau: int) -> AugmentedSystem:
    """The augmented system ``F_tau`` of eq. 9 for a computation delay of ``tau`` steps.

    Parameters
    ----------
    system : DiscreteSystem
        The plant ``x(t+1) = f(x(t), u(t))``.
    tau : int
        Delay in sampling periods (non-negative integer).

    Returns
    -------
    AugmentedSystem
        A :class:`~delayshield.system.DiscreteSystem` of dimension ``n_x + tau * n_u``.
        With ``h_tau = aug.lift(h)``, ``h_tau`` has relative degree ``r + tau`` (Prop. 1), so the
        "existing method" baseline is
        ``HighOrderCBF(aug, aug.lift(h), alphas_of_length_r_plus_tau)``.

    Raises
    ------
    InvalidInputError
        If ``tau`` is not a non-negative integer.
    SizeLimitError
        If ``tau`` exceeds the ``delay`` limit (1000) or ``n_x + tau * n_u`` the
        ``state_dim`` limit (1000) of :data:`delayshield.limits.LIMITS`, checked before
        anything is built; :func:`delayshield.limits.allow_large` overrides both.

    Examples
    --------
    >>> from delayshield import augment
    >>> from delayshield.systems import unicycle
    >>> aug = augment(unicycle.make_system(), 2)
    >>> aug.n_x, aug.n_u
    (5, 1)
    """
    if not isinstance(system, DiscreteSystem):
        raise InvalidInputError(f"system must be a DiscreteSystem, got {type(system).__name__}")
    return AugmentedSystem(system, _validate_tau(system, tau))


class Predictor:
    """Mita's predictor (eq. 18).

    ``xhat(t+tau) = f(...f(f(x(t), u(t-tau)), u(t-tau+1))..., u(t-1))``.

    Holds the ``tau`` inputs already sent to the plant but not yet applied, oldest first.

    Parameters
    ----------
    system : DiscreteSystem
        The model used for prediction.
    tau : int
        The computation delay in steps (at most the ``delay`` limit, 1000, of
        :data:`delayshield.limits.LIMITS` outside :func:`delayshield.limits.allow_large`).

    Raises
    ------
    InvalidInputError
        If ``tau`` is not a non-negative integer.
    SizeLimitError
        If ``tau`` exceeds the ``delay`` limit (checked before the prediction is unrolled).

    Examples
    --------
    >>> from delayshield import Predictor
    >>> from delayshield.systems import unicycle
    >>> p = Predictor(unicycle.make_system(), tau=1)
    >>> p.reset([[0.0]])
    >>> p.predict([0.0, 0.0, 0.0]).round(3).tolist()
    [0.05, 0.0, 0.0]
    """

    @casadi_guarded
    def __init__(self, system: DiscreteSystem, tau: int) -> None:
        if not isinstance(system, DiscreteSystem):
            raise InvalidInputError(
                f"system must be a DiscreteSystem, got {type(system).__name__}"
            )
        self.system = system
        self.tau = _validate_tau(system, tau)
        n_x, n_u = system.n_x, system.n_u
        x = ca.SX.sym("x", n_x)
        inputs = ca.SX.sym("inputs", n_u, max(self.tau, 1))
        z = x
        for k in range(self.tau):
            z = system.symbolic(z, inputs[:, k])
        self.function = ca.Function("predict", [x, inputs], [z], ["x", "inputs"], ["x_hat"])
        self._fast = FastFunction(self.function)
        # Column k holds u(t - tau + k): oldest first. Shared with the compiled backend,
        # which shifts it in place.
        self.matrix = np.zeros((n_u, max(self.tau, 1)), order="F")
        self._loaded = self.tau == 0

    @property
    def buffer(self) -> FloatArray:
        """The buffered inputs ``u(t-tau)..u(t-1)`` as a ``(tau, n_u)`` array, oldest first."""
        return self.matrix[:, : self.tau].T.copy()

    def reset(self, inputs: Iterable[Any]) -> None:
        """Load the buffer with ``tau`` inputs ``u(-tau), ..., u(-1)`` (Step 2)."""
        if inputs is None or isinstance(inputs, (str, bytes)):
            raise InvalidInputError(f"inputs must be a sequence of {self.tau} inputs")
        try:
            rows = [as_vector(v, self.system.n_u, "initial input") for v in inputs]
        except TypeError:
            raise InvalidInputError(f"inputs must be a sequence of {self.tau} inputs") from None
        if len(rows) != self.tau:
            raise InvalidInputError(
                f"the predictor needs {self.tau} initial inputs, got {len(rows)}"
            )
        for k, v in enumerate(rows):
            self.matrix[:, k] = v
        self._loaded = True

    def push(self, u: Any) -> None:
        """Record the input just computed; the oldest one leaves the buffer."""
        if self.tau == 0:
            return
        self.push_validated(as_vector(u, self.system.n_u, "u"))

    def predict(self, x: Any, inputs: Any = None) -> FloatArray:
        """``xhat(t+tau)`` from the current state and the buffered (or given) inputs, eq. 18.

        Parameters
        ----------
        x : (n_x,) array_like
            The measured state ``x(t)``.
        inputs : (tau, n_u) array_like, optional
            Inputs to roll forward with instead of the buffer.
        """
        xv = as_vector(x, self.system.n_x, "x")
        if inputs is None:
            return self.predict_validated(xv)
        if self.tau == 0:
            return xv
        try:
            arr = np.asarray(inputs, dtype=float).reshape(self.tau, self.system.n_u)
        except (TypeError, ValueError):
            raise InvalidInputError(
                f"inputs must have shape ({self.tau}, {self.system.n_u}), got "
                f"{np.shape(inputs)}"
            ) from None
        if not np.all(np.isfinite(arr)):
            raise InvalidInputError("inputs must be finite")
        return self._fast(xv, arr.T)[0].copy()

    def predict_validated(self, xv: FloatArray) -> FloatArray:
        """:meth:`predict` from the buffer for an already validated state."""
        if self.tau == 0:
            return xv
        if not self._loaded:
            raise InvalidInputError("the predictor buffer is empty: call reset() first")
        return self._fast(xv, self.matrix)[0].copy()

    def replace(self, index: int, u: Any) -> None:
        """Overwrite the buffered input ``u(t - tau + index)`` (``index = -1``: the newest).

        For a loop whose inputs do not all arrive as sent: a causal predictor records the
        input actually applied in a slot instead of the one it computed for it.
        """
        if self.tau == 0:
            raise InvalidInputError("a predictor with tau = 0 buffers no inputs")
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not (
                -self.tau <= index < self.tau):
            raise InvalidInputError(
                f"index must be an integer in [-{self.tau}, {self.tau}), got {index!r}")
        self.matrix[:, int(index)] = as_vector(u, self.system.n_u, "u")

    def push_validated(self, uv: FloatArray) -> None:
        """:meth:`push` for an already validated input."""
        if self.tau:
            self.matrix[:, :-1] = self.matrix[:, 1:]
            self.matrix[:, -1] = uv


CERTIFICATION_TOL = 1e-9
"""The default certification tolerance of :class:`~delayshield.shield.Shield` (``tol``)."""


def in_induced_safe_set(
    barrier: HighOrderCBF, x_tau: Any, tol: float = CERTIFICATION_TOL
) -> bool:
    """``x_tau in C_hat_tau`` (eq. 15) for a barrier of the *plant* (not the augmented system).

    ``x_tau = [x, v_1, ..., v_tau]`` is in ``C_hat_tau`` when ``x in C_hat``,
    ``v_1 in K(x)`` and each ``v_j`` is permissive at the state reached by
    ``v_1..v_{j-1}``, every level and ``psi_r`` being allowed down to ``-tol``. ``tau`` is
    inferred from the length of ``x_tau``.

    Parameters
    ----------
    barrier : HighOrderCBF
    x_tau : (n_x + tau * n_u,) array_like
    tol : float
        Default ``1e-9``, the shield's default certification tolerance: the shield
        certifies a refined root with ``psi_r >= margin - tol``, so a closed loop of
        certified inputs can carry buffered inputs with ``psi_r`` just below zero (round-off
        on the boundary). With ``tol = 0`` such states of certified runs are rejected.
        Pass the ``tol`` of your shield if it differs.
    """
    if not isinstance(barrier, HighOrderCBF):
        raise InvalidInputError(f"barrier must be a HighOrderCBF, got {type(barrier).__name__}")
    system = barrier.system
    try:
        arr = np.asarray(x_tau, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InvalidInputError(f"x_tau must be a real vector, got {x_tau!r}") from None
    extra = arr.size - system.n_x
    if extra < 0 or extra % system.n_u:
        raise InvalidInputError(
            f"x_tau must have length n_x + tau * n_u = {system.n_x} + tau * {system.n_u}, "
            f"got {arr.size}"
        )
    x = as_vector(arr[: system.n_x], system.n_x, "x")
    if not barrier.in_safe_set(x, tol):
        return False
    for v in arr[system.n_x :].reshape(-1, system.n_u):
        if not barrier.is_permissive(x, v, tol):
            return False
        x = system.step(x, v)
    return True
