"""Maps between an environment's actions and the system's inputs (certification units).

The shield certifies ``psi_r(x, u) >= margin`` for the *system input* ``u``; an agent may
act in other units (``[-1, 1]``, ``float32``). An :class:`ActionMap` converts both ways:
:meth:`~ActionMap.to_input` is the map the environment applies (so that the certified
input is exactly the one the plant gets), :meth:`~ActionMap.to_action` its inverse (used to
send a shielded input as an action; the wrappers re-certify the round trip).

:func:`action_map_of` reads the map of an environment stack: the base environment's own
map (``env.unwrapped.action_map``, else the identity) composed with every
``gymnasium.wrappers.RescaleAction`` and ``ClipAction`` in the stack, each applied through
the wrapper's own function, bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers import ClipAction, RescaleAction
from gymnasium.wrappers.utils import rescale_box
from numpy.typing import NDArray

from ..errors import InvalidInputError

__all__ = ["ActionMap", "AffineActionMap", "IdentityActionMap", "action_map_of"]

FloatArray = NDArray[np.float64]


class ActionMap:
    """Base class: ``u = to_input(action)`` and its inverse ``action = to_action(u)``.

    Subclasses implement both; :meth:`to_input` must be exactly the map the environment
    applies to an action (the shield certifies its value), :meth:`to_action` may round
    (the wrappers check the round trip ``to_input(to_action(u))``).
    """

    def to_input(self, action: Any) -> FloatArray:
        """The system input (float64) the environment applies for ``action``."""
        raise NotImplementedError

    def to_action(self, u: Any) -> NDArray[Any]:
        """An action whose input is ``u`` (up to rounding)."""
        raise NotImplementedError


@dataclass(frozen=True)
class IdentityActionMap(ActionMap):
    """Actions are the system inputs (the default)."""

    def to_input(self, action: Any) -> FloatArray:
        """``action`` as a float64 array."""
        return np.asarray(action, dtype=float).reshape(-1).copy()

    def to_action(self, u: Any) -> NDArray[Any]:
        """``u`` itself."""
        return np.asarray(u, dtype=float).reshape(-1).copy()


def _floats(values: Any, name: str) -> tuple[float, ...]:
    try:
        arr = np.asarray(values, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be numbers, got {values!r}") from None
    if arr.size == 0 or not np.isfinite(arr).all():
        raise InvalidInputError(f"{name} must be finite numbers, got {values!r}")
    return tuple(float(v) for v in arr)


@dataclass(frozen=True)
class AffineActionMap(ActionMap):
    """``u = offset + scale * action`` componentwise (``scale != 0``).

    Parameters
    ----------
    scale, offset : sequence of float
        One entry per input (a scalar broadcasts when the other has several).

    Examples
    --------
    >>> from delayshield.gym import AffineActionMap
    >>> m = AffineActionMap.normalized(-60.0, 60.0)  # actions in [-1, 1]
    >>> m.to_input([0.5]).tolist(), m.to_action([-30.0]).tolist()
    ([30.0], [-0.5])
    """

    scale: tuple[float, ...]
    offset: tuple[float, ...] = (0.0,)
    _scale: FloatArray = field(init=False, repr=False, compare=False)
    _offset: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        scale = np.asarray(_floats(self.scale, "scale"))
        offset = np.asarray(_floats(self.offset, "offset"))
        try:
            scale, offset = np.broadcast_arrays(scale, offset)
        except ValueError:
            raise InvalidInputError(
                f"scale and offset must have the same length, got {self.scale!r} and "
                f"{self.offset!r}") from None
        if np.any(scale == 0):
            raise InvalidInputError(f"scale must be nonzero (the map must be invertible), "
                                    f"got {self.scale!r}")
        object.__setattr__(self, "scale", tuple(float(v) for v in scale))
        object.__setattr__(self, "offset", tuple(float(v) for v in offset))
        object.__setattr__(self, "_scale", scale.astype(float).copy())
        object.__setattr__(self, "_offset", offset.astype(float).copy())

    @classmethod
    def between(cls, action_low: Any, action_high: Any, input_low: Any,
                input_high: Any) -> AffineActionMap:
        """The affine map sending ``[action_low, action_high]`` onto ``[input_low, input_high]``."""
        a_lo, a_hi = np.asarray(_floats(action_low, "action_low")), np.asarray(
            _floats(action_high, "action_high"))
        u_lo, u_hi = np.asarray(_floats(input_low, "input_low")), np.asarray(
            _floats(input_high, "input_high"))
        if np.any(a_hi <= a_lo) or np.any(u_hi <= u_lo):
            raise InvalidInputError("between() needs low < high for the actions and inputs")
        scale = (u_hi - u_lo) / (a_hi - a_lo)
        return cls(tuple(scale.tolist()), tuple((u_lo - scale * a_lo).tolist()))

    @classmethod
    def normalized(cls, input_low: Any, input_high: Any) -> AffineActionMap:
        """Actions in ``[-1, 1]`` for inputs in ``[input_low, input_high]``."""
        return cls.between(-1.0, 1.0, input_low, input_high)

    @property
    def size(self) -> int:
        """The number of inputs."""
        return len(self.scale)

    def inverse(self) -> AffineActionMap:
        """The map ``action = (u - offset) / scale`` as an :class:`AffineActionMap`."""
        return AffineActionMap(tuple((1.0 / self._scale).tolist()),
                               tuple((-self._offset / self._scale).tolist()))

    def to_input(self, action: Any) -> FloatArray:
        """``offset + scale * action`` in float64."""
        return self._offset + self._scale * np.asarray(action, dtype=float).reshape(-1)

    def to_action(self, u: Any) -> FloatArray:
        """``(u - offset) / scale`` in float64."""
        return (np.asarray(u, dtype=float).reshape(-1) - self._offset) / self._scale

    def action_space(self, input_low: Any, input_high: Any,
                     dtype: Any = np.float64) -> spaces.Box:
        """The ``Box`` of actions whose inputs span ``[input_low, input_high]``."""
        ends = np.stack([self.to_action(input_low), self.to_action(input_high)])
        return spaces.Box(ends.min(axis=0), ends.max(axis=0), dtype=dtype)


@dataclass(frozen=True)
class _WrapperStep(ActionMap):
    """One action wrapper of a stack: its own function forward, an inverse backward."""

    wrapper: Any
    backward: Any

    def to_input(self, action: Any) -> Any:
        return self.wrapper.action(action)

    def to_action(self, u: Any) -> Any:
        return self.backward(u)


@dataclass(frozen=True)
class _Chain(ActionMap):
    """``base`` after the wrappers ``steps`` (outermost first)."""

    steps: tuple[_WrapperStep, ...]
    base: ActionMap

    def to_input(self, action: Any) -> FloatArray:
        for step in self.steps:
            action = step.to_input(action)
        return self.base.to_input(action)

    def to_action(self, u: Any) -> NDArray[Any]:
        action: Any = self.base.to_action(u)
        for step in reversed(self.steps):
            action = step.to_action(action)
        return np.asarray(action)


def _same(u: Any) -> Any:
    return u


def _wrapper_step(wrapper: gymnasium.Wrapper[Any, Any, Any, Any]) -> _WrapperStep:
    inner = wrapper.env.action_space
    if isinstance(wrapper, RescaleAction):
        # the wrapper applies rescale_box's backward (new -> original): invert with forward
        outer = wrapper.action_space
        assert isinstance(inner, spaces.Box) and isinstance(outer, spaces.Box)
        _, forward, _ = rescale_box(inner, outer.low, outer.high)
        return _WrapperStep(wrapper, forward)
    if isinstance(wrapper, ClipAction):
        return _WrapperStep(wrapper, _same)  # an input inside the box is kept
    raise InvalidInputError(
        f"{type(wrapper).__name__} changes the actions in a way ShieldWrapper cannot invert: "
        "put it outside ShieldWrapper, or (for RescaleAction/ClipAction-like maps) give the "
        "base environment an action_map")


def action_map_of(env: gymnasium.Env[Any, Any], base: ActionMap | None = None,
                  stop: gymnasium.Env[Any, Any] | None = None) -> ActionMap:
    """The map from ``env``'s actions to the system inputs of its base environment.

    Parameters
    ----------
    env : gymnasium.Env
        An environment stack.
    base : ActionMap, optional
        How the base environment's actions map to inputs; default
        ``env.unwrapped.action_map`` if it has one, else :class:`IdentityActionMap`.
    stop : gymnasium.Env, optional
        Read the stack down to this layer only (exclusive): the map of ``env``'s actions to
        ``stop``'s actions is then composed with ``base``.

    Raises
    ------
    InvalidInputError
        If an action wrapper other than ``RescaleAction``/``ClipAction`` is in the stack.
    """
    if base is None:
        base = getattr(env.unwrapped, "action_map", None) or IdentityActionMap()
    if not isinstance(base, ActionMap):
        raise InvalidInputError(f"action_map must be an ActionMap, got {base!r}")
    steps: list[_WrapperStep] = []
    layer: Any = env
    while isinstance(layer, gymnasium.Wrapper) and layer is not stop:
        if isinstance(layer, gymnasium.ActionWrapper):
            steps.append(_wrapper_step(layer))
        layer = layer.env
    if not steps:
        return base
    return _Chain(tuple(steps), base)


def input_range(amap: ActionMap, space: spaces.Box) -> tuple[FloatArray, FloatArray]:
    """``(lowest, highest)`` inputs the actions of ``space`` reach (for monotone maps)."""
    ends = [amap.to_input(np.asarray(v, dtype=space.dtype)) for v in (space.low, space.high)]
    return np.minimum(*ends), np.maximum(*ends)

