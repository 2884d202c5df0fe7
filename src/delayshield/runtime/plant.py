"""The plant the runtime controls: a protocol, a simulated plant, a Gymnasium adapter.

For hardware, implement :class:`Plant`: ``read_state()`` samples the sensors at the
sampling instant, ``apply(u)`` writes the input the actuator holds until the next instant.
A model with an exogenous signal (:meth:`~delayshield.system.DiscreteSystem.with_signal`)
needs the measured signal ``p(k)`` too: either ``read_state()`` returns the joint state
``z = [x, p]``, or the plant also has ``read_signal()`` (optional, see
:class:`SignalPlant`), and ``read_state()`` returns the plant's own state ``x``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from .._tracing import as_vector
from ..errors import InvalidInputError
from ..system import DiscreteSystem
from ..validation import as_seed

__all__ = ["GymPlant", "Plant", "SignalPlant", "SimulatedPlant", "read_measured_state"]

FloatArray = NDArray[np.float64]


@runtime_checkable
class Plant(Protocol):
    """A plant sampled and actuated at every sampling instant.

    ``done`` (optional attribute) tells the runtime to stop early (an episode ended).
    """

    def read_state(self) -> FloatArray:
        """The measured state ``x(k)`` at the current instant."""
        ...

    def apply(self, u: FloatArray) -> None:
        """Apply ``u`` from this instant to the next (zero-order hold)."""
        ...


@runtime_checkable
class SignalPlant(Plant, Protocol):
    """A :class:`Plant` that measures the exogenous signal on its own.

    ``read_signal()`` returns ``p(k)`` at the current instant (the other agents' states, a
    lead vehicle's speed), and ``read_state()`` the plant's ``x(k)`` without it; the runtime
    joins them into ``z = [x, p]`` (:func:`read_measured_state`). ``read_signal()`` may
    return None: the signal is then inside ``read_state()`` (the full ``z``). Plants without
    ``read_signal`` keep working (their ``read_state()`` is ``z``).
    """

    def read_signal(self) -> FloatArray | None:
        """The measured signal ``p(k)`` (``(n_p,)``), or None when ``read_state`` has it."""
        ...


def read_measured_state(plant: Plant, system: DiscreteSystem, name: str = "x") -> FloatArray:
    """The model state the plant measures now: ``read_state()``, joined with
    ``read_signal()`` when the plant has one and the model carries a signal.

    Raises
    ------
    InvalidInputError
        A state or signal of the wrong size or not finite (``name`` in the message).

    Examples
    --------
    >>> import numpy as np
    >>> from delayshield.systems import moving_obstacles
    >>> system = moving_obstacles.make_system(1)
    >>> class Robot:
    ...     def read_state(self): return np.array([-4.0, 0.0, 0.0])
    ...     def read_signal(self): return np.array([0.0, 1.0, 0.0, -0.4])
    ...     def apply(self, u): pass
    >>> read_measured_state(Robot(), system).tolist()
    [-4.0, 0.0, 0.0, 0.0, 1.0, 0.0, -0.4]
    """
    reader = getattr(plant, "read_signal", None)
    p = reader() if system.n_p and callable(reader) else None
    if p is None:
        return as_vector(plant.read_state(), system.n_x, f"plant state {name}")
    return np.concatenate([as_vector(plant.read_state(), system.n_plant, f"plant state {name}"),
                           as_vector(p, system.n_p, f"plant signal p at {name}")])


class SimulatedPlant:
    """A :class:`~delayshield.system.DiscreteSystem` as a plant, one step per :meth:`apply`.

    Parameters
    ----------
    system : DiscreteSystem
        The true dynamics (it may differ from the controller's model: model mismatch).
    x0 : (n_x,) array_like
        The initial state.
    disturbance : callable, optional
        ``disturbance(k, x, u, rng) -> (n_x,)`` added to ``f(x, u)`` at step ``k``.
    seed : int, optional
        Seed of the generator passed to ``disturbance``.
    signal : callable, optional
        ``signal(k) -> (n_p,)``: the true exogenous signal at step ``k`` of a system built
        by :meth:`~delayshield.system.DiscreteSystem.with_signal`; it replaces the signal
        part of the state (as in :func:`~delayshield.simulate.simulate`). Without it the
        signal evolves by the system's own signal model.

    Examples
    --------
    >>> from delayshield.systems import unicycle
    >>> plant = SimulatedPlant(unicycle.make_system(), [0.0, 0.0, 0.0])
    >>> plant.apply([0.0]); plant.read_state().round(3).tolist()
    [0.05, 0.0, 0.0]
    """

    def __init__(self, system: DiscreteSystem, x0: Any, *,
                 disturbance: Callable[[int, FloatArray, FloatArray, np.random.Generator], Any]
                 | None = None, seed: int | None = None,
                 signal: Callable[[int], Any] | None = None) -> None:
        self.system = system
        if signal is not None and system.n_p == 0:
            raise InvalidInputError(
                f"signal= needs a system with an exogenous signal; {system.name} has none")
        self.signal = signal
        self._x = as_vector(x0, system.n_x, "x0")
        if signal is not None:
            self._x[system.n_plant:] = as_vector(signal(0), system.n_p, "signal(0)")
        self.disturbance = disturbance
        self.rng = np.random.default_rng(as_seed(seed))
        self.k = 0
        self.done = False

    def read_state(self) -> FloatArray:
        return self._x.copy()

    def apply(self, u: FloatArray) -> None:
        x = self.system.step(self._x, u)
        if self.disturbance is not None:
            x = x + as_vector(self.disturbance(self.k, self._x.copy(), np.asarray(u, float),
                                               self.rng), self.system.n_x, "disturbance")
        if self.signal is not None:
            x[self.system.n_plant:] = as_vector(self.signal(self.k + 1), self.system.n_p,
                                                f"signal({self.k + 1})")
        self._x = x
        self.k += 1


class GymPlant:
    """A Gymnasium environment as a plant: ``apply(u)`` is ``env.step(u)``.

    Parameters
    ----------
    env : gymnasium.Env
        An environment whose observation is the state (e.g.
        ``delayshield/UnicycleObstacle-v0``), or give ``state``.
    state : callable, optional
        ``state(observation, env) -> x``; default: the observation itself.
    signal : callable, optional
        ``signal(observation, env) -> p``: the exogenous signal measured on its own
        (:meth:`read_signal`); ``state`` then gives the plant's ``x`` without it. Default:
        none (the state carries the signal, if the model has one).
    seed, options :
        Passed to ``env.reset`` (done here, at construction).

    Attributes
    ----------
    rewards : list of float
    infos : list of dict
    done : bool
        The episode terminated or was truncated; the runtime stops.
    """

    def __init__(self, env: Any, *, state: Callable[[Any, Any], Any] | None = None,
                 signal: Callable[[Any, Any], Any] | None = None,
                 seed: int | None = None, options: dict[str, Any] | None = None) -> None:
        if signal is not None and not callable(signal):
            raise InvalidInputError("signal must be callable: (observation, env) -> p")
        self.env = env
        self._state = state or (lambda obs, _env: obs)
        self._signal = signal
        self._obs, info = env.reset(seed=seed, options=options)
        self.rewards: list[float] = []
        self.infos: list[dict[str, Any]] = [info]
        self.done = False

    def read_state(self) -> FloatArray:
        return np.asarray(self._state(self._obs, self.env), dtype=float).reshape(-1).copy()

    def read_signal(self) -> FloatArray | None:
        """``signal(observation, env)``, or None without a ``signal``."""
        if self._signal is None:
            return None
        return np.asarray(self._signal(self._obs, self.env), dtype=float).reshape(-1).copy()

    def apply(self, u: FloatArray) -> None:
        space = getattr(self.env, "action_space", None)
        action = np.asarray(u, dtype=getattr(space, "dtype", None) or float)
        self._obs, reward, terminated, truncated, info = self.env.step(action)
        self.rewards.append(float(reward))
        self.infos.append(info)
        self.done = bool(terminated or truncated)
