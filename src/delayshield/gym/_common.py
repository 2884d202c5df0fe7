"""What both Gymnasium wrappers share: the delayed layer of a stack, the default action,
the ``signal=`` check, and sending a certified input as an action of the env's space
(:func:`sendable_action`)."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from .._tracing import as_vector
from ..errors import InvalidInputError, ShieldInfeasible
from ..shield import Shield, ShieldResult
from ..system import DiscreteSystem
from .action_maps import ActionMap

FloatArray = NDArray[np.float64]


def check_signal(signal: Any, system: DiscreteSystem, form: str) -> None:
    """Refuse a ``signal=`` argument that is neither a key nor a callable ``form``, or one
    given for a model without an exogenous signal (both wrappers)."""
    if signal is None:
        return
    if not (isinstance(signal, str) or callable(signal)):
        raise InvalidInputError(f"signal must be a key (str) or callable {form} -> p, got "
                                f"{signal!r}")
    if system.n_p == 0:
        raise InvalidInputError(
            f"signal= is for a model with an exogenous signal "
            f"(DiscreteSystem.with_signal); {system.name} has none")


def delay_layer(env: gymnasium.Env[Any, Any]) -> Any:
    """The outermost layer of the stack with ``set_pending_actions`` (a delayed wrapper)."""
    layer: Any = env
    while True:
        if callable(getattr(layer, "set_pending_actions", None)) and hasattr(
                layer, "initial_action"):
            return layer
        if not isinstance(layer, gymnasium.Wrapper):
            return None
        layer = layer.env


def default_action(space: spaces.Space[Any]) -> Any:
    """Zero clipped into a ``Box``; the first index of a ``Discrete`` space."""
    if isinstance(space, spaces.Box):
        return np.clip(np.zeros(space.shape), space.low, space.high).astype(space.dtype)
    if isinstance(space, spaces.Discrete):
        return np.int64(space.start)
    raise InvalidInputError(
        f"initial_action is required for action spaces of type {type(space).__name__}"
    )


def with_input(result: ShieldResult, u: FloatArray, values: FloatArray) -> ShieldResult:
    """``result`` for the input ``u`` actually sent (after a cast to the action dtype)."""
    return ShieldResult(u=u, u_nominal=result.u_nominal,
                        modified=bool(result.modified or not np.array_equal(u, result.u_nominal)),
                        certified=result.certified, feasible=result.feasible,
                        psi=float(values.min()), psi_values=values,
                        action_index=result.action_index)


def sendable_action(shield: Shield, x: FloatArray, result: ShieldResult, cand: NDArray[Any],
                    sent: FloatArray, amap: ActionMap, space: spaces.Box
                    ) -> tuple[NDArray[Any], ShieldResult]:
    """The action to send for the shield's answer ``result`` at ``x`` when the action
    ``cand`` does not apply ``result.u`` exactly (``sent = amap.to_input(cand)``, the input
    it applies).

    ``cand`` is kept when the input it sends passes the shield's own test
    (:meth:`Shield.certify` at the margin itself, a rounded input taken as it is) and it lies
    in ``space`` (or the answer was not certified anyway). Otherwise the representable
    neighbours are searched, nearest first: one cursor per axis and direction, each moved
    one ulp per round, for 64 rounds. With none found the shield's ``on_infeasible`` policy
    decides: raise :class:`ShieldInfeasible`, or send ``cand`` flagged uncertified.
    """
    n_u = sent.shape[0]
    cert = shield.certify(x, sent, refined=False)
    if not result.certified or (cert.certified and space.contains(cand)):
        return cand, with_input(result, sent, cert.psi_values)
    assert space.dtype is not None
    cursors = [(i, space.dtype.type(toward), cand.copy())
               for i in range(n_u) for toward in (np.inf, -np.inf)]
    for _ in range(64):
        for i, toward, c in cursors:
            c[i] = np.nextafter(c[i], toward)
            sent = as_vector(amap.to_input(c), n_u, "input")
            cert = shield.certify(x, sent, refined=False)
            if cert.certified and space.contains(c):
                return c.copy(), with_input(result, sent, cert.psi_values)
    message = (f"the certified input {result.u.tolist()} cannot be sent as an action of "
               f"{space} without leaving the permissive set")
    if shield.on_infeasible == "raise":
        raise ShieldInfeasible(message, state=x, best_input=result.u, psi=result.psi,
                               psi_values=result.psi_values)
    sent = as_vector(amap.to_input(cand), n_u, "input")
    values = shield.psi_values(x, sent)
    return cand, ShieldResult(u=sent, u_nominal=result.u_nominal, modified=True,
                              certified=False, feasible=False, psi=float(values.min()),
                              psi_values=values)
