"""Gymnasium wrappers: a shield in front of any agent, and computation delays for any env."""

from __future__ import annotations

import collections
import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.utils import RecordConstructorArgs
from numpy.typing import NDArray

from .._fast import FastFunction
from .._tracing import as_nonnegative_int, as_vector
from ..barrier import HighOrderCBF, min_h_function
from ..controller import BACKENDS, initial_inputs
from ..delay import Predictor
from ..errors import (
    InvalidInputError,
    UnattainableMarginWarning,
    UnsafeInitialStateError,
)
from ..native import build_or_fall_back
from ..shield import CompiledFilter, Shield, ShieldResult
from ..system import DiscreteSystem, require_same_model
from ._common import check_signal, default_action, delay_layer, sendable_action
from .action_maps import ActionMap, IdentityActionMap, action_map_of, input_range

if TYPE_CHECKING:
    from ..runtime.fast import FastStage

__all__ = ["DelayedActionWrapper", "InterventionPenalty", "PredictionWrapper", "ShieldWrapper"]

FloatArray = NDArray[np.float64]
UNSAFE_STARTS = ("raise", "recover", "resample")
"""What :meth:`ShieldWrapper.reset` does with an initial state outside ``C_hat``."""

SAFE_TOL = 1e-9
"""A true state violates a barrier when ``h < -SAFE_TOL`` (as ``Trajectory`` counts)."""


@dataclass(frozen=True)
class InterventionPenalty:
    """A reward penalty for shield interventions (:class:`ShieldWrapper`, ``penalty=``).

    Parameters
    ----------
    weight : float
        Non-negative factor.
    kind : {"indicator", "distance"}
        ``"indicator"``: ``reward -= weight`` on every step the shield modified the action;
        ``"distance"``: ``reward -= weight * ||u - u_H||_2``, the Euclidean distance between
        the input sent and the agent's candidate, in system-input units.
    """

    weight: float
    kind: Literal["indicator", "distance"] = "indicator"

    def __post_init__(self) -> None:
        w = self.weight
        if isinstance(w, bool) or not isinstance(w, (int, float, np.floating)) or not (
                math.isfinite(w) and w >= 0):
            raise InvalidInputError(f"weight must be a finite number >= 0, got {w!r}")
        if self.kind not in ("indicator", "distance"):
            raise InvalidInputError(
                f"kind must be 'indicator' or 'distance', got {self.kind!r}")
        object.__setattr__(self, "weight", float(w))

    def __call__(self, u: FloatArray, u_h: FloatArray, modified: bool) -> float:
        """The amount subtracted from the reward."""
        if self.kind == "indicator":
            return self.weight if modified else 0.0
        return self.weight * float(np.linalg.norm(u - u_h))


def _true_state(obs: Any, info: dict[str, Any], to_state: Callable[[Any], Any] | None,
                n_x: int) -> FloatArray:
    """``x(t)``: ``to_state(obs)``, else the env's exact ``info["state"]``, else ``obs``."""
    if to_state is not None:
        raw = to_state(obs)
    elif "state" in info:
        raw = info["state"]
    else:
        raw = obs
    return as_vector(raw, n_x, "state (observation)")


def _box_problem(action: Any, space: spaces.Box) -> str | None:
    """Why ``action`` is not a valid action of the ``Box`` ``space`` (values, not dtype)."""
    expected = f"expected finite numbers of shape {space.shape} in [low, high]"
    try:
        values = np.asarray(action)
    except Exception:  # any __array__ or sequence protocol failure
        return f"{expected}, got a {type(action).__name__}"
    if values.dtype.kind not in "fiu":
        return f"{expected}, got dtype {values.dtype}"
    if values.shape != space.shape:
        return f"{expected}, got shape {values.shape}"
    values = values.astype(float)
    if not np.isfinite(values).all():
        return f"{expected}, got non-finite values"
    if np.any(values < space.low) or np.any(values > space.high):
        return f"{expected}, got values outside the bounds"
    return None


class DelayedActionWrapper(gymnasium.Wrapper[Any, Any, Any, Any], RecordConstructorArgs):
    """Apply every action ``tau`` steps late: ``u_applied(t) = a(t - tau)``.

    This creates the computation-delay setting of the paper (the plant of eq. 1 driven by
    ``u(t - tau)``) around any environment, e.g. to benchmark a policy or a shield under
    delay. During the first ``tau`` steps the env applies the initial actions (``tau``
    copies of ``initial_action``, or what :meth:`set_pending_actions` loaded after reset).

    Parameters
    ----------
    env : gymnasium.Env
        Any environment.
    tau : int
        The delay in steps (non-negative; 0 passes actions straight through).
    initial_action : action, optional
        The action applied before the agent's first action arrives. Default: zero clipped
        into a ``Box`` space, index ``start`` of a ``Discrete`` space.

    Notes
    -----
    ``info["applied_action"]`` is the action the environment applied at this step. Every
    action is checked against the env's action space when it is queued (see :meth:`step`),
    so nothing outside the space reaches the env ``tau`` steps later.
    """

    def __init__(self, env: gymnasium.Env[Any, Any], tau: int, initial_action: Any = None) -> None:
        RecordConstructorArgs.__init__(self, tau=tau, initial_action=initial_action)
        gymnasium.Wrapper.__init__(self, env)
        self.delay = as_nonnegative_int(tau, "tau", limit="delay")
        action = default_action(env.action_space) if initial_action is None else initial_action
        if not env.action_space.contains(action):
            raise InvalidInputError(
                f"initial_action {action!r} is not in the action space {env.action_space}"
            )
        self.initial_action = action
        self._pending: collections.deque[Any] = collections.deque()
        self._needs_reset = True

    @property
    def pending_actions(self) -> list[Any]:
        """The actions not yet applied, oldest first (``tau`` of them); assigning a list
        is :meth:`set_pending_actions` (so that a vector env's ``set_attr`` loads them)."""
        return list(self._pending)

    @pending_actions.setter
    def pending_actions(self, actions: Sequence[Any]) -> None:
        self.set_pending_actions(actions)

    def set_pending_actions(self, actions: Sequence[Any]) -> None:
        """Replace the ``tau`` pending actions (call after :meth:`reset`)."""
        actions = list(actions)
        if len(actions) != self.delay:
            raise InvalidInputError(f"need {self.delay} pending actions, got {len(actions)}")
        for a in actions:
            if not self.env.action_space.contains(a):
                raise InvalidInputError(f"pending action {a!r} is not in {self.env.action_space}")
        self._pending = collections.deque(actions)

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset the env and load ``tau`` copies of the initial action."""
        self._needs_reset = True
        obs, info = self.env.reset(seed=seed, options=options)
        self._pending = collections.deque(
            [self._copy(self.initial_action) for _ in range(self.delay)])
        self._needs_reset = False
        return obs, info

    @staticmethod
    def _copy(action: Any) -> Any:
        return action.copy() if isinstance(action, np.ndarray) else action

    def _check(self, action: Any) -> None:
        """Refuse an action outside the env's action space before it is queued.

        A queued action reaches the env ``tau`` steps later, when the agent that sent it can
        no longer be told; so it is checked now. For a ``Box`` the values decide (numbers of
        the space's shape, finite, inside ``[low, high]``), not the dtype: a float64 agent
        on a float32 space is the env's business, as in the undelayed loop.
        """
        space = self.env.action_space
        if isinstance(space, spaces.Box):
            problem = _box_problem(action, space)
            if problem is not None:
                raise InvalidInputError(
                    f"action {action!r} is not in the action space {space}: {problem}")
        elif not space.contains(action):
            raise InvalidInputError(f"action {action!r} is not in the action space {space}")

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        """Queue ``action``; the env applies the one queued ``tau`` steps ago.

        Raises
        ------
        gymnasium.error.ResetNeeded
            Before the first :meth:`reset` (the queue of pending actions is not loaded).
        InvalidInputError
            If ``action`` is not in the env's action space (for a ``Box``: not numbers of
            its shape, not finite, or outside ``[low, high]``); nothing is queued then.
        """
        if self._needs_reset:
            raise gymnasium.error.ResetNeeded(
                "DelayedActionWrapper.step was called before reset(): the pending actions "
                "are loaded by reset(); call env.reset() first")
        self._check(action)
        self._pending.append(self._copy(action))
        applied = self._pending.popleft()
        obs, reward, terminated, truncated, info = self.env.step(applied)
        info = dict(info)
        info["applied_action"] = applied
        return obs, reward, terminated, truncated, info


class ShieldWrapper(gymnasium.Wrapper[Any, Any, Any, Any], RecordConstructorArgs):
    """Shield an agent's actions on an environment whose model is known (eqs. 18-21).

    At every step the agent's action is read as the candidate ``u_H``; the shield keeps it
    if it is permissive (``psi_r^i(xhat, u_H) >= margin`` for every barrier) and otherwise
    sends the nearest permissive input to the environment. ``Box`` actions use the exact
    continuous shield (through the compiled backend when a C compiler is available);
    ``Discrete`` actions the finite-set shield over ``env.unwrapped.action_inputs`` (or
    ``action_inputs``).

    With ``delay = tau > 0`` the environment must apply actions ``tau`` steps late (wrap it
    in :class:`DelayedActionWrapper` first). The wrapper then runs the paper's
    compensation: it keeps the ``tau`` inputs in flight, the agent observes the predicted
    state ``xhat(t + tau)`` (Mita's method, eq. 18) and the shield acts at that state. On
    reset it computes chained-permissive initial inputs (Step 2) from the delayed env's
    ``initial_action`` and loads them into the env. A delay declared by the env (an
    attribute ``delay`` in its wrapper stack) must equal ``delay``.

    **Actions and inputs.** The shield certifies the *system input*. For a ``Box`` space
    the wrapper reads the map from its actions to inputs off the stack
    (:func:`~delayshield.gym.action_maps.action_map_of`): ``gymnasium.wrappers.RescaleAction``
    and ``ClipAction`` between this wrapper and the base env are applied through their own
    functions, on top of the base env's map (``action_map``, else
    ``env.unwrapped.action_map``, else the identity). Every input reported as certified is
    the value the plant applies: the action sent is mapped back through the stack and
    re-certified (for a ``float32`` space or a rescaled one, the nearest representable
    action that stays permissive is sent).

    Parameters
    ----------
    env : gymnasium.Env
        The environment; its observation is the state unless ``observation_to_state`` is
        given or the env reports the exact state in ``info["state"]``.
    barrier : HighOrderCBF or sequence of HighOrderCBF, optional
        The barrier(s); default ``env.unwrapped.barrier``.
    delay : int
        The computation delay ``tau`` the environment applies.
    system : DiscreteSystem, optional
        The model used for prediction; default ``env.unwrapped.system``, else the
        barrier's system. It must be the model the barriers (and ``shield``) are built on
        (the same :attr:`~delayshield.system.DiscreteSystem.fingerprint`: the traced
        ``f``, dimensions, bounds), or the shield would certify for another model.
    shield : Shield, optional
        A configured shield on the same barrier(s); built from the arguments below if not
        given.
    on_infeasible : {"raise", "best_effort"}
        What to do when no permissive action exists (see :class:`~delayshield.Shield`).
    margin : float
        Robust margin ``delta >= 0`` of the shield.
    action_inputs : (N, n_u) array_like, optional
        For ``Discrete`` action spaces: the input of each action index; default
        ``env.unwrapped.action_inputs``.
    observation_to_state : callable, optional
        Maps the env's observation to the state ``x(t)``; default: ``info["state"]`` if the
        env reports it, else the observation itself.
    backend : {"auto", "python", "compiled"}
        For ``Box`` actions: run the shield as one native call
        (:meth:`Shield.compile() <delayshield.shield.Shield.compile>`; ``"auto"``: when a
        compiler is found and the cache is usable). :attr:`backend` says which is in use.
    action_map : ActionMap, optional
        For ``Box`` spaces: how the *base* environment's actions map to system inputs
        (:class:`~delayshield.gym.action_maps.AffineActionMap`, ...); default
        ``env.unwrapped.action_map`` or the identity. Action wrappers in the stack are
        composed on top of it.
    penalty : InterventionPenalty, optional
        Subtract a penalty for interventions from the reward (default: none).
    on_unsafe_start : {"raise", "recover", "resample"}
        What :meth:`reset` does when the env's initial state is outside ``C_hat``:
        ``"raise"`` (default) raises :class:`~delayshield.errors.UnsafeInitialStateError`;
        ``"recover"`` starts anyway and the same condition drives the state back (the rate
        is stated at :meth:`SafeController.reset <delayshield.controller.SafeController.reset>`),
        ``info["recovering"]`` flags the steps until the state is in ``C_hat``;
        ``"resample"`` resets the env again (with the seed of the first call, then the
        env's own random stream) until the start is in ``C_hat``, at most
        ``max_resamples`` times, then raises.
    max_resamples : int
        Resets tried by ``on_unsafe_start="resample"``.
    signal : str or callable, optional
        For a model with an exogenous signal (:meth:`DiscreteSystem.with_signal
        <delayshield.system.DiscreteSystem.with_signal>`: other agents, a lead vehicle): where
        the measured ``p(t)`` comes from, on its own instead of packed into the state. A key
        of a ``Dict`` observation, else of ``info`` (``"obstacles"``), or
        ``signal(observation, info) -> p``. The state (``observation_to_state``,
        ``info["state"]`` or the observation) is then the plant's ``x`` without it, and the
        shield works on ``z = [x, p]``. Default: the state carries the signal.

    Notes
    -----
    ``info`` gains ``"u_H"`` (the agent's candidate input), ``"u"`` (the input sent, which
    the plant applies ``tau`` steps later), ``"shield_active"``, ``"psi"`` (the smallest
    ``psi_r^i`` of the input sent), ``"psi_values"``, ``"certified"``, ``"feasible"``,
    ``"x_predicted"`` (the state the shield acted at), ``"episode_interventions"`` and
    ``"episode_violations"`` (steps of this episode on which the shield was active, and on
    which the true state left the safe set, ``min_i h_i < -1e-9``; both reset by
    :meth:`reset`), ``"recovering"``, ``"outside_region"`` (with a shield on a
    :class:`~delayshield.robust.RobustMargin`: the state, its prediction or the input left
    the margin's region this step, as for :class:`~delayshield.SafeController`; starts are
    then judged against its tightened set ``C_hat(c)``), ``"model_error_exceeded"`` (the
    new state lies outside the margin's disturbance box around the model's prediction of
    it) and, with a penalty,
    ``"intervention_penalty"``; for ``Discrete`` spaces also ``"action"``, the index sent.
    The observation space is the env's when ``delay == 0``; with a delay the agent
    observes the predicted state, an unbounded float64 ``Box`` of shape ``(n_x,)``.

    The wrapper pickles and deep-copies with its env (CasADi objects are serialised, a
    compiled shield is loaded again through the verified cache), as long as the env and
    ``observation_to_state`` do (``RescaleAction``/``ClipAction`` hold lambdas and do not).
    Unpickling runs code, as any pickle can: only unpickle wrappers (and vector-env
    payloads) from a source you trust.
    """

    def __init__(
        self,
        env: gymnasium.Env[Any, Any],
        barrier: HighOrderCBF | Sequence[HighOrderCBF] | None = None,
        delay: int = 0,
        system: DiscreteSystem | None = None,
        *,
        shield: Shield | None = None,
        on_infeasible: str = "raise",
        margin: float = 0.0,
        action_inputs: Any = None,
        observation_to_state: Callable[[Any], Any] | None = None,
        backend: str = "auto",
        action_map: ActionMap | None = None,
        penalty: InterventionPenalty | None = None,
        on_unsafe_start: str = "raise",
        max_resamples: int = 100,
        signal: str | Callable[[Any, dict[str, Any]], Any] | None = None,
    ) -> None:
        # the kwargs hold CasADi objects: recorded, not deep-copied
        RecordConstructorArgs.__init__(
            self, _disable_deepcopy=True, barrier=barrier, delay=delay, system=system,
            shield=shield, on_infeasible=on_infeasible, margin=margin,
            action_inputs=action_inputs, observation_to_state=observation_to_state,
            backend=backend, action_map=action_map, penalty=penalty,
            on_unsafe_start=on_unsafe_start, max_resamples=max_resamples,
            signal=signal)
        if on_unsafe_start not in UNSAFE_STARTS:
            raise InvalidInputError(
                f"on_unsafe_start must be one of {UNSAFE_STARTS}, got {on_unsafe_start!r}")
        self.on_unsafe_start = on_unsafe_start
        self.max_resamples = as_nonnegative_int(max_resamples, "max_resamples",
                                                allow_zero=False)
        self.recovering = False
        """The episode started outside ``C_hat`` and has not been back in it yet."""
        gymnasium.Wrapper.__init__(self, env)
        unwrapped = env.unwrapped
        if barrier is None:
            barrier = shield.barriers if shield is not None else getattr(unwrapped, "barrier", None)
            if barrier is None:
                raise InvalidInputError(
                    "barrier not given and the env has no attribute 'barrier'")
        barriers = [barrier] if isinstance(barrier, HighOrderCBF) else list(barrier)
        if not barriers or not all(isinstance(b, HighOrderCBF) for b in barriers):
            raise InvalidInputError(f"barrier must be a HighOrderCBF or a sequence of them, "
                                    f"got {barrier!r}")
        model = barriers[0].system
        if system is None:
            system = getattr(unwrapped, "system", None) or model
        if not isinstance(system, DiscreteSystem):
            raise InvalidInputError(f"system must be a DiscreteSystem, got {system!r}")
        for b in (*barriers, *(shield.barriers if shield is not None else ())):
            require_same_model(system, b.system, f"barrier {b.name!r}")
        if penalty is not None and not isinstance(penalty, InterventionPenalty):
            raise InvalidInputError(f"penalty must be an InterventionPenalty, got {penalty!r}")
        check_signal(signal, system, "(observation, info)")
        self._signal = signal
        self.penalty = penalty
        self.system = system
        self.delay = as_nonnegative_int(delay, "delay", limit="delay")
        space = env.action_space
        self._discrete = isinstance(space, spaces.Discrete)
        layer = delay_layer(env) if self.delay > 0 else None
        self.action_map: ActionMap | None = None
        """The map from this wrapper's actions to system inputs (``Box`` spaces)."""
        self._pending_map: ActionMap | None = None
        self._pending_space: Any = None
        self._identity = False
        table = None
        if isinstance(space, spaces.Discrete):
            if action_map is not None:
                raise InvalidInputError("action_map is for Box action spaces; a Discrete "
                                        "space maps indices through action_inputs")
            table = action_inputs if action_inputs is not None else getattr(
                unwrapped, "action_inputs", None)
            if table is None:
                raise InvalidInputError(
                    "a Discrete action space needs the input of every action: pass "
                    "action_inputs=... or give the env an attribute 'action_inputs'")
            table = np.asarray(table, dtype=float)
            if table.ndim == 1:
                table = table.reshape(-1, 1)
            if table.shape != (int(space.n), model.n_u):
                raise InvalidInputError(
                    f"action_inputs must have shape ({int(space.n)}, {model.n_u}) for "
                    f"{space}, got {table.shape}")
            self._start = int(space.start)
        elif isinstance(space, spaces.Box):
            if space.shape != (model.n_u,):
                raise InvalidInputError(
                    f"the Box action space has shape {space.shape}, the system n_u = "
                    f"{model.n_u}")
            self.action_map = action_map_of(env, action_map)
            if layer is not None:
                self._pending_map = action_map_of(layer, action_map)
                self._pending_space = layer.action_space
            # every shielded input must be reachable by an action of the space
            lo, hi = input_range(self.action_map, space)
            slack = 1e-6 * (1.0 + np.abs(np.concatenate([lo, hi])))
            if np.any(model.lower_bounds < lo - slack[: lo.size]) or np.any(
                    model.upper_bounds > hi + slack[lo.size:]):
                raise InvalidInputError(
                    f"the system's input bounds ({model.lower_bounds.tolist()}, "
                    f"{model.upper_bounds.tolist()}) are wider than the action space "
                    f"[{space.low.tolist()}, {space.high.tolist()}] reaches (inputs "
                    f"[{lo.tolist()}, {hi.tolist()}]): declare input_bounds on the "
                    "DiscreteSystem (for the unicycle env: max_turn_rate=...) so that every "
                    "shielded input is a valid action")
            # inputs inside the bounds are valid actions as they are (no per-step check)
            self._identity = (isinstance(self.action_map, IdentityActionMap)
                              and space.dtype == np.float64
                              and bool(np.all(model.lower_bounds >= space.low))
                              and bool(np.all(model.upper_bounds <= space.high)))
        else:
            raise InvalidInputError(
                f"ShieldWrapper supports Box and Discrete action spaces, got {space}")
        if shield is None:
            shield = Shield(barriers, on_infeasible=on_infeasible,  # type: ignore[arg-type]
                            margin=margin, actions=table)
        elif not isinstance(shield, Shield) or set(map(id, shield.barriers)) != set(
                map(id, barriers)):
            raise InvalidInputError("shield must be a Shield built on the same barrier(s)")
        if table is not None and (shield.actions is None or not np.array_equal(
                shield.actions, table)):
            raise InvalidInputError("for a Discrete space the shield must be built with "
                                    "actions=action_inputs")
        if table is None and shield.actions is not None:
            raise InvalidInputError("a shield over a finite action set needs a Discrete "
                                    "action space")
        self.shield = shield
        if backend not in BACKENDS:
            raise InvalidInputError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.compiled_filter: CompiledFilter | None = None
        """The shield as one native call (:meth:`Shield.compile`), or None (Python)."""
        if table is None and backend != "python":
            self.compiled_filter = build_or_fall_back(shield.compile, backend == "compiled")
        self.backend = "compiled" if self.compiled_filter is not None else "python"
        """``"compiled"`` or ``"python"``: how the shield runs (finite sets: Python)."""
        self._box_dtype: Any = None if self._discrete else space.dtype
        self._to_state = observation_to_state
        self._predictor = Predictor(system, self.delay)
        self._stage: FastStage | None = None
        """With a delay, the fast stage that steps the wrapper (made at the first reset)."""
        self._sent: tuple[Any, ShieldResult] | None = None
        self._agent_action: Any = None
        self._h_min = FastFunction(min_h_function(shield.barriers))
        try:
            env_delay = env.get_wrapper_attr("delay")
        except AttributeError:
            env_delay = None
        if env_delay is not None and env_delay != self.delay:
            raise InvalidInputError(
                f"the env applies actions {env_delay} steps late but delay={self.delay}: "
                "the shield would act at the wrong state; pass delay="
                f"{env_delay}")
        if self.delay > 0:
            if layer is None:
                raise InvalidInputError(
                    "delay > 0 needs an env that applies actions late: wrap it in "
                    "DelayedActionWrapper(env, tau) before ShieldWrapper")
            self._delay_env = layer
            self.observation_space = spaces.Box(-np.inf, np.inf, shape=(system.n_x,),
                                                dtype=np.float64)
        self._x_pred = np.zeros(system.n_x)
        self._x = np.zeros(system.n_x)  # the measured state the prediction was made from
        # a RobustMargin's region hypotheses, checked at every step (SafeController's rule)
        robust = shield.robust_margin
        self._monitor = None if robust is None else robust.monitor(
            system, self.delay, policy=shield.on_outside_region, label="ShieldWrapper: ")
        self.episode_interventions = 0
        """Steps of the current episode on which the shield modified the action."""
        self.episode_violations = 0
        """Steps of the current episode whose true state left the safe set."""
        self._needs_reset = True

    # ------------------------------------------------------------------ conversions
    def _state(self, obs: Any, info: dict[str, Any]) -> FloatArray:
        signal = self._signal
        if signal is None:
            return _true_state(obs, info, self._to_state, self.system.n_x)
        x = _true_state(obs, info, self._to_state, self.system.n_plant)
        if callable(signal):
            raw = signal(obs, info)
        elif isinstance(obs, Mapping) and signal in obs:
            raw = obs[signal]
        elif signal in info:
            raw = info[signal]
        else:
            raise InvalidInputError(f"signal={signal!r}: neither the observation nor info "
                                    "has that key")
        return np.concatenate([x, as_vector(raw, self.system.n_p, f"signal {signal!r}")])

    def _input(self, action: Any, amap: ActionMap | None) -> FloatArray:
        if self._discrete:
            assert self.shield.actions is not None
            index = _as_index(action) - self._start
            if not 0 <= index < self.shield.actions.shape[0]:
                raise InvalidInputError(f"action {action!r} is not in {self.env.action_space}")
            return self.shield.actions[index].copy()
        checked = as_vector(action, self.system.n_u, "action")
        if amap is None or isinstance(amap, IdentityActionMap):
            return checked
        # the input the stack applies to the action in the space's type (a RescaleAction
        # computes in that type)
        return as_vector(amap.to_input(checked.astype(self._box_dtype)), self.system.n_u,
                         "action input")

    def _filter(self, x: FloatArray, u_h: FloatArray, action: Any = None,
                pending: bool = False) -> tuple[Any, ShieldResult]:
        """(env action, shield result for the input actually applied).

        ``action`` is the agent's own action (sent unchanged, cast to the space's dtype,
        when the shield keeps ``u_H``); ``pending`` sends to the delayed layer's units.
        """
        if self.compiled_filter is not None:
            result = self.compiled_filter.filter(x, u_h)
        else:
            result = self.shield.filter_validated(x, u_h)
        if self._discrete:
            assert result.action_index is not None
            return np.int64(result.action_index + self._start), result
        if self._identity and not pending:
            return result.u.copy(), result
        amap = self._pending_map if pending else self.action_map
        space = self._pending_space if pending else self.env.action_space
        assert amap is not None and isinstance(space, spaces.Box) and space.dtype is not None
        dtype = space.dtype
        if action is not None and not result.modified:
            cand = np.asarray(action).astype(dtype).reshape(space.shape)
        else:
            cand = np.clip(np.asarray(amap.to_action(result.u), dtype=float).reshape(
                space.shape), space.low, space.high).astype(dtype)
        sent = as_vector(amap.to_input(cand), self.system.n_u, "input")
        if np.array_equal(sent, result.u) and space.contains(cand):
            return cand, result
        return sendable_action(self.shield, x, result, cand, sent, amap, space)

    @property
    def controller(self) -> Any:
        """Deprecated (the first release's ``SafeController`` inside the wrapper): what it
        was used for is now :attr:`backend` (``"compiled"`` or ``"python"``), ``shield``
        and :attr:`compiled_filter`; this view serves ``.backend``, ``.shield`` and
        ``.filter(x, u_H)`` for one more release."""
        warnings.warn(
            "ShieldWrapper.controller is deprecated and will be removed in 0.4.0: use "
            "ShieldWrapper.backend ('compiled' or 'python'), .shield or .compiled_filter",
            DeprecationWarning, stacklevel=2)
        return _ControllerView(self.backend, self.shield, self.compiled_filter)

    def _violated(self, x: FloatArray) -> bool:
        return bool(self._h_min(x)[0][0] < -SAFE_TOL)

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset; with a delay, compute and load chained-permissive initial inputs (Step 2).

        ``info`` gains ``"x_predicted"``, ``"initial_inputs"`` (the ``(tau, n_u)`` inputs
        ``u(-tau)..u(-1)`` loaded into the env), ``"initial_inputs_certified_each"`` (one
        flag per input), ``"initial_inputs_certified"`` and ``"certified"`` (all of
        them certified; ``True`` without a delay), ``"recovering"`` and ``"resamples"``
        (see ``on_unsafe_start``), and the episode counts (0).

        Raises
        ------
        UnsafeInitialStateError
            If the initial state is not in ``C_hat`` of every barrier (with
            ``on_unsafe_start="raise"``, or after ``max_resamples`` resets with
            ``"resample"``).
        ShieldInfeasible
            With ``on_infeasible="raise"``, if no permissive initial input exists at one of
            the predicted states; with ``"best_effort"`` the shield's best input is loaded
            instead and flagged ``False`` in ``info``.
        """
        self._needs_reset = True  # until this reset has succeeded
        obs, info = self.env.reset(seed=seed, options=options)
        x0 = self._state(obs, info)
        resamples = 0
        while self.on_unsafe_start == "resample" and not self._in_c_hat(x0):
            if resamples == self.max_resamples:
                raise UnsafeInitialStateError(
                    f"no initial state in C_hat after {resamples} resets of the env (the "
                    f"last: {x0.tolist()})")
            resamples += 1
            obs, info = self.env.reset(seed=None, options=options)
            x0 = self._state(obs, info)
        if self.on_unsafe_start == "raise" and not self._in_c_hat(x0):
            robust = self.shield.robust_margin
            if robust is not None:
                b, levels, c = robust.tightened_deficits(x0, tol=1e-9)[0]
                raise UnsafeInitialStateError(
                    f"x0 = {x0.tolist()} is not in the tightened set C_hat(c) of barrier "
                    f"{b.name!r}, where the robust margin's guarantee starts: psi_j(x0, 0) "
                    f"= {levels.tolist()}, thresholds c_j = {c.tolist()}")
            b = next(b for b in self.shield.barriers if not b.in_safe_set(x0))
            raise UnsafeInitialStateError(
                f"x0 = {x0.tolist()} is not in C_hat of barrier {b.name!r}: psi_j(x0, 0) "
                f"for j < r = {b.levels(x0).tolist()}")
        self.recovering = not self._in_c_hat(x0)
        self._x = x0.copy()
        if self._monitor is not None:
            self._monitor.reset()
        self.shield.reset()
        if self.delay > 0:
            initial = self._delay_env.initial_action
            u_init = self._input(initial, self._pending_map)
        else:
            u_init = np.zeros(self.system.n_u)  # no chain without a delay
        actions: list[Any] = []

        def sent(x: FloatArray, u_h: FloatArray) -> ShieldResult:
            action, result = self._filter(x, u_h, pending=True)
            actions.append(action)
            return result

        # Step 2 (the public function): the env's initial action as the nominal input;
        # under best_effort the shield's best uncertified input is loaded and flagged
        chain = initial_inputs(self.system, self.shield.barriers, sent, lambda x: u_init,
                               x0, self.delay,
                               allow_uncertified=self.shield.on_infeasible == "best_effort",
                               require_safe=False)  # C_hat decided above
        inputs = chain.inputs
        certified = np.array([r.certified for r in chain.results], dtype=bool)
        if not certified.all():  # best effort: say so (a margin above what is attainable?)
            worst = min(r.psi for r in chain.results)
            warnings.warn(
                f"ShieldWrapper.reset: Step 2 found no input with psi_r >= margin "
                f"{self.shield.margin:g} at the first state (largest psi_r found {worst:.3g}); "
                "the initial inputs are uncertified (best effort)",
                UnattainableMarginWarning if self.shield.margin > 0 else RuntimeWarning,
                stacklevel=2)
        if self.delay > 0:
            self._delay_env.set_pending_actions(actions)
            stage = self._stage if self._stage is not None else self._make_stage()
            stage.load_inputs(inputs)  # the inputs in flight, slots 0 .. tau - 1
            self._stage = stage
            self._x_pred = stage.predict(0, x0)
        else:
            self._x_pred = x0
        self.episode_interventions = 0
        self.episode_violations = int(self._violated(x0))
        info = dict(info)
        info["x_predicted"] = self._x_pred.copy()
        info["initial_inputs"] = inputs.copy()
        info["initial_inputs_certified_each"] = certified
        info["initial_inputs_certified"] = info["certified"] = bool(certified.all())
        info["episode_interventions"] = self.episode_interventions
        info["episode_violations"] = self.episode_violations
        info["recovering"] = self.recovering
        info["resamples"] = resamples
        self._needs_reset = False
        return (self._x_pred.copy() if self.delay > 0 else obs), info

    def _in_c_hat(self, x: FloatArray) -> bool:
        """``x`` in the set the guarantee starts from: ``C_hat``, or ``C_hat(c)`` of the
        shield's :class:`~delayshield.robust.RobustMargin`."""
        robust = self.shield.robust_margin
        if robust is not None:
            return robust.in_tightened_set(x, tol=1e-9)
        return all(b.in_safe_set(x, tol=1e-9) for b in self.shield.barriers)

    # ------------------------------------------------------------------ the fast stage
    def _make_stage(self) -> FastStage:
        """The runtime's fast stage for this wrapper: ``tau_s = delay``, the agent's action
        the proposal for slot ``t + tau``, the wrapper's filter (the shield, then the
        action the stack can send), no backups, a virtual clock with zero compute time
        (every commit in time)."""
        from ..runtime.clock import VirtualClock
        from ..runtime.fast import FastStage
        from ..runtime.timing import Fixed

        return FastStage(self.system, self.shield, period=1.0, shield_delay=self.delay,
                         backup_chain=0, clock=VirtualClock(), compute_time=Fixed(0.0),
                         rng=np.random.default_rng(0), plan_slots=1,
                         filter=self._stage_filter)

    def _stage_filter(self, x: FloatArray, u_h: FloatArray) -> ShieldResult:
        """The fast stage's filter: :meth:`_filter` of the agent's action at ``xhat``; the
        env action to send is kept for :meth:`step`."""
        self._sent = self._filter(x, u_h, self._agent_action)
        return self._sent[1]

    @property
    def predictor(self) -> Predictor:
        """Mita's predictor (eq. 18) loaded with the inputs in flight ``u(t-tau) ..
        u(t-1)``, read from the fast stage's slots (a copy: changing it changes nothing
        the wrapper sends)."""
        p = self._predictor
        if self._stage is not None and self.delay > 0:
            p.reset(self._stage.inflight())
        return p

    def _outside_region(self, inputs: FloatArray | None, u: FloatArray) -> bool:
        """The robust margin's region hypotheses at this step (the measured state, its
        prediction chain over ``inputs``, the inputs in flight before the step, the input;
        :class:`~delayshield.robust.RegionMonitor`)."""
        if self._monitor is None:
            return False
        assert inputs is not None
        return self._monitor.check(self._x, inputs, u, stacklevel=3)

    def _model_error_exceeded(self, x: FloatArray) -> bool:
        """The new state ``x`` lies outside the robust margin's disturbance box ``W``
        around the model's prediction of it."""
        if self._monitor is None:
            return False
        return self._monitor.check_disturbance(x, stacklevel=3)

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        """Shield ``action`` at the predicted state, send it, predict the next state.

        Raises
        ------
        gymnasium.error.ResetNeeded
            Before the first successful :meth:`reset` (there is no state to act at).
        """
        if self._needs_reset:
            raise gymnasium.error.ResetNeeded(
                "ShieldWrapper.step was called before a successful reset(): the shield has "
                "no (predicted) state to act at; call env.reset() first")
        u_h = self._input(action, self.action_map)
        stage = self._stage
        # the inputs in flight before this step (the robust margin's prediction chain)
        pre = self.predictor.matrix.copy() if self._monitor is not None else None
        if stage is not None and self.delay > 0:
            # one instant of the fast stage: release slot t, predict xhat(t + tau) over the
            # inputs of slots t .. t + tau - 1 (eq. 18), filter the agent's input, commit it
            # to slot t + tau (an instant that raises changes nothing)
            self._agent_action = action
            try:
                stage.advance(self._x, u_h)
            finally:
                self._agent_action = None
            assert self._sent is not None
            (env_action, result), self._sent = self._sent, None
        else:
            env_action, result = self._filter(self._x_pred, u_h, action)
        try:
            outside = self._outside_region(pre, result.u)
            obs, reward, terminated, truncated, info = self.env.step(env_action)
        except BaseException:
            if stage is not None and self.delay > 0:
                stage.undo_advance()  # a step that raises leaves the inputs in flight
            raise
        info = dict(info)
        x = self._state(obs, info)
        exceeded = self._model_error_exceeded(x)
        if self.recovering and self._in_c_hat(x):
            self.recovering = False
        self.episode_interventions += bool(result.modified)
        self.episode_violations += self._violated(x)
        info.update({
            "u_H": u_h, "u": result.u.copy(), "shield_active": bool(result.modified),
            "psi": result.psi, "psi_values": result.psi_values.copy(),
            "certified": result.certified, "feasible": result.feasible,
            "x_predicted": self._x_pred.copy(),
            "episode_interventions": self.episode_interventions,
            "episode_violations": self.episode_violations, "recovering": self.recovering,
            "outside_region": outside, "model_error_exceeded": exceeded,
        })
        if self.penalty is not None:
            cost = self.penalty(result.u, u_h, bool(result.modified))
            info["intervention_penalty"] = cost
            reward = float(reward) - cost
        if self._discrete:
            info["action"] = env_action
        self._x = x
        if stage is not None and self.delay > 0:
            self._x_pred = stage.predict(stage.buffer.next_slot, x)
            return self._x_pred.copy(), reward, terminated, truncated, info
        self._x_pred = x
        return obs, reward, terminated, truncated, info


class PredictionWrapper(gymnasium.Wrapper[Any, Any, Any, Any], RecordConstructorArgs):
    """Observe the predicted state ``xhat(t + tau)`` (eq. 18) without a shield.

    The observation :class:`ShieldWrapper` gives its agent, for an unshielded agent: a fair
    baseline on a delayed environment (both agents then see the same kind of state). The
    ``tau`` actions in flight are read off the :class:`DelayedActionWrapper` below it,
    mapped to inputs as :class:`ShieldWrapper` does (``RescaleAction``/``ClipAction``, the
    base env's ``action_map``), and rolled forward with the model (the package's
    :class:`~delayshield.delay.Predictor`).

    Parameters
    ----------
    env : gymnasium.Env
        A stack containing a :class:`DelayedActionWrapper` (or ``delay=0``).
    system : DiscreteSystem, optional
        The model; default ``env.unwrapped.system``.
    delay : int, optional
        ``tau``; default: the delay the stack declares (attribute ``delay``).
    barrier : HighOrderCBF or sequence, optional
        For ``info["episode_violations"]``; default ``env.unwrapped.barrier`` if any. Only
        its ``h`` is evaluated (nothing is certified here), so it may be built on another
        model of the same state.
    observation_to_state : callable, optional
        As for :class:`ShieldWrapper`.
    action_map : ActionMap, optional
        As for :class:`ShieldWrapper` (``Box`` spaces).
    action_inputs : (N, n_u) array_like, optional
        For ``Discrete`` spaces; default ``env.unwrapped.action_inputs``.

    Notes
    -----
    ``info`` gains ``"x_predicted"`` (the observation), ``"u"`` (the input of the action
    sent) and, with a barrier, ``"episode_violations"``. The observation space is an
    unbounded float64 ``Box`` of shape ``(n_x,)``.
    """

    def __init__(
        self,
        env: gymnasium.Env[Any, Any],
        system: DiscreteSystem | None = None,
        delay: int | None = None,
        *,
        barrier: HighOrderCBF | Sequence[HighOrderCBF] | None = None,
        observation_to_state: Callable[[Any], Any] | None = None,
        action_map: ActionMap | None = None,
        action_inputs: Any = None,
    ) -> None:
        RecordConstructorArgs.__init__(
            self, _disable_deepcopy=True, system=system, delay=delay, barrier=barrier,
            observation_to_state=observation_to_state, action_map=action_map,
            action_inputs=action_inputs)
        gymnasium.Wrapper.__init__(self, env)
        unwrapped = env.unwrapped
        system = system if system is not None else getattr(unwrapped, "system", None)
        if not isinstance(system, DiscreteSystem):
            raise InvalidInputError(
                f"system must be a DiscreteSystem (or the env an attribute 'system'), "
                f"got {system!r}")
        self.system = system
        if delay is None:
            try:
                delay = env.get_wrapper_attr("delay")
            except AttributeError:
                delay = 0
        self.delay = as_nonnegative_int(delay, "delay", limit="delay")
        self._layer = delay_layer(env) if self.delay > 0 else None
        if self.delay > 0 and self._layer is None:
            raise InvalidInputError(
                "delay > 0 needs an env that applies actions late: wrap it in "
                "DelayedActionWrapper(env, tau) before PredictionWrapper")
        if self._layer is not None and getattr(self._layer, "delay", self.delay) != self.delay:
            raise InvalidInputError(
                f"the env applies actions {self._layer.delay} steps late but "
                f"delay={self.delay}")
        space = env.action_space
        self._table: FloatArray | None = None
        self.action_map: ActionMap | None = None
        self._pending_map: ActionMap | None = None
        if isinstance(space, spaces.Discrete):
            table = action_inputs if action_inputs is not None else getattr(
                unwrapped, "action_inputs", None)
            if table is None:
                raise InvalidInputError("a Discrete action space needs action_inputs")
            self._table = np.asarray(table, dtype=float).reshape(int(space.n), system.n_u)
            self._start = int(space.start)
        elif isinstance(space, spaces.Box):
            self.action_map = action_map_of(env, action_map)
            if self._layer is not None:
                self._pending_map = action_map_of(self._layer, action_map)
        else:
            raise InvalidInputError(
                f"PredictionWrapper supports Box and Discrete action spaces, got {space}")
        if barrier is None:
            barrier = getattr(unwrapped, "barrier", None)
        barriers = [] if barrier is None else (
            [barrier] if isinstance(barrier, HighOrderCBF) else list(barrier))
        for b in barriers:  # only h(x) is evaluated here (no certificate): same state suffices
            if b.system.n_x != system.n_x:
                raise InvalidInputError(
                    f"barrier {b.name!r} is on {b.system.n_x} states, the system has "
                    f"{system.n_x}")
        self._h_min = FastFunction(min_h_function(barriers)) if barriers else None
        self._to_state = observation_to_state
        self.predictor = Predictor(system, self.delay)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(system.n_x,),
                                            dtype=np.float64)
        self.episode_violations = 0
        """Steps of the current episode whose true state left the safe set."""

    def _input(self, action: Any, amap: ActionMap | None) -> FloatArray:
        if self._table is not None:
            return self._table[_as_index(action) - self._start].copy()
        assert amap is not None
        return as_vector(amap.to_input(action), self.system.n_u, "action input")

    def _count(self, x: FloatArray) -> None:
        if self._h_min is not None and self._h_min(x)[0][0] < -SAFE_TOL:
            self.episode_violations += 1

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[FloatArray, dict[str, Any]]:
        """Reset; predict from the initial actions the delayed layer loaded."""
        obs, info = self.env.reset(seed=seed, options=options)
        x0 = _true_state(obs, info, self._to_state, self.system.n_x)
        if self.delay > 0:
            assert self._layer is not None
            self.predictor.reset([self._input(a, self._pending_map)
                                  for a in self._layer.pending_actions])
        x_pred = self.predictor.predict(x0)
        self.episode_violations = 0
        self._count(x0)
        info = dict(info)
        info["x_predicted"] = x_pred.copy()
        if self._h_min is not None:
            info["episode_violations"] = self.episode_violations
        return x_pred, info

    def step(self, action: Any) -> tuple[FloatArray, Any, bool, bool, dict[str, Any]]:
        """Send ``action`` unchanged; observe the predicted state."""
        u = self._input(action, self.action_map)
        obs, reward, terminated, truncated, info = self.env.step(action)
        x = _true_state(obs, info, self._to_state, self.system.n_x)
        self.predictor.push(u)
        x_pred = self.predictor.predict(x)
        self._count(x)
        info = dict(info)
        info["u"] = u
        info["x_predicted"] = x_pred.copy()
        if self._h_min is not None:
            info["episode_violations"] = self.episode_violations
        return x_pred, reward, terminated, truncated, info


def _as_index(action: Any) -> int:
    """An integer action index (Python/NumPy integers and 0-d integer arrays)."""
    if isinstance(action, np.ndarray) and action.shape == () and np.issubdtype(
            action.dtype, np.integer):
        return int(action.item())
    if isinstance(action, bool) or not isinstance(action, (int, np.integer)):
        raise InvalidInputError(f"action must be an integer index, got {action!r}")
    return int(action)


class _ControllerView:
    """What ``ShieldWrapper.controller`` offered in the first release (deprecated)."""

    def __init__(self, backend: str, shield: Shield, compiled: CompiledFilter | None) -> None:
        self.backend = backend
        self.shield = shield
        self._compiled = compiled

    def filter(self, x: Any, u_nominal: Any) -> ShieldResult:
        """The shield's answer at ``x`` (compiled where the wrapper's shield is)."""
        if self._compiled is not None:
            return self._compiled.filter(x, u_nominal)
        return self.shield.filter(x, u_nominal)
