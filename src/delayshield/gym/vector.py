"""Shielding a vector environment: N sub-environments, batched native calls per step.

:class:`ShieldVectorWrapper` wraps a Gymnasium :class:`~gymnasium.vector.VectorEnv` (e.g.
``gymnasium.make_vec(ENV_ID, num_envs=N)``, ``SyncVectorEnv``, ``AsyncVectorEnv``) of
environments with a known model and runs, for all ``N`` rows at once, what
:class:`~delayshield.gym.wrappers.ShieldWrapper` runs for one environment: with a computation
delay ``tau`` the prediction ``xhat(t + tau)`` of every row (Mita's method, eq. 18) in one
native call (``ds_predict_batch``), the shield at the ``N`` predicted states in one call of
:func:`filter_batch` (eqs. 20-21; the compiled filter's ``ds_filter_batch``), and at an
episode start the chained-permissive initial inputs (Step 2) of the rows that start, one
batched filter and one batched model step (``ds_f_batch``) per link of the chain.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import casadi as ca
import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper
from gymnasium.vector.utils import batch_space
from numpy.typing import NDArray

from .._casadi_lock import casadi_guarded
from .._fast import FastFunction
from .._tracing import as_nonnegative_int, as_vector
from ..barrier import HighOrderCBF, min_h_function
from ..controller import BACKENDS
from ..delay import Predictor
from ..errors import (
    InvalidInputError,
    ShieldInfeasible,
    UnattainableMarginWarning,
    UnsafeInitialStateError,
)
from ..native import STATUS_PASS, StepCall, StepSpec, build_or_fall_back
from ..shield import CompiledFilter, Shield, ShieldBatchResult, ShieldResult
from ..system import DiscreteSystem, require_same_model
from ._common import check_signal, default_action, delay_layer, sendable_action
from .action_maps import ActionMap, AffineActionMap, IdentityActionMap, action_map_of, input_range
from .wrappers import (
    SAFE_TOL,
    UNSAFE_STARTS,
    InterventionPenalty,
)

__all__ = ["ShieldVectorWrapper", "filter_batch"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]


def filter_batch(filt: Any, states: Any, inputs: Any) -> ShieldBatchResult:
    """Filter ``N`` candidate inputs at ``N`` states in one call: a :class:`ShieldBatchResult`.

    ``filt.filter_batch(states, inputs)``: for a
    :class:`~delayshield.shield.CompiledFilter` one native call for all rows, for a
    :class:`~delayshield.shield.Shield` its loop; row ``k`` is what ``filt.filter`` answers
    (``on_infeasible`` applies per row: ``"raise"`` names the first infeasible row,
    ``"best_effort"`` flags that row). A filter of your own with only ``filter(x, u_H)`` is
    looped over here, with the same result.

    Parameters
    ----------
    filt : Shield, CompiledFilter or an object with ``filter(x, u_H)``
    states : (N, n_s) array_like
    inputs : (N, n_u) array_like

    Returns
    -------
    ShieldBatchResult
    """
    batched = getattr(filt, "filter_batch", None)
    if callable(batched):
        return batched(states, inputs)
    xs = np.ascontiguousarray(states, dtype=float)
    us = np.ascontiguousarray(inputs, dtype=float)
    if xs.ndim != 2 or us.ndim != 2 or xs.shape[0] != us.shape[0]:
        raise InvalidInputError(
            f"states and inputs must be (N, n_x) and (N, n_u) arrays with the same N, got "
            f"shapes {xs.shape} and {us.shape}")
    rows = [filt.filter(xs[k], us[k]) for k in range(xs.shape[0])]
    n = len(rows)
    return ShieldBatchResult(
        u=np.array([r.u for r in rows], dtype=float).reshape(n, -1), u_nominal=us.copy(),
        modified=np.array([r.modified for r in rows], dtype=bool),
        certified=np.array([r.certified for r in rows], dtype=bool),
        feasible=np.array([r.feasible for r in rows], dtype=bool),
        psi=np.array([r.psi for r in rows], dtype=float),
        psi_values=np.array([r.psi_values for r in rows], dtype=float).reshape(n, -1))


@casadi_guarded
def _step_spec(system: DiscreteSystem, shield: Shield, tau: int) -> StepSpec:
    """The native build of a vector env: the shield, the predictor over ``tau`` inputs,
    the model and ``min_i h_i`` (no nominal: the agents' actions are the candidates)."""
    xs = system.x_sym
    levels: list[Any] = []
    for b in shield.barriers:
        levels.extend(b.psi_functions[j](xs, ca.DM.zeros(system.n_u))
                      for j in range(b.relative_degree))
    levels_min = ca.Function("levels_min", [xs], [ca.mmin(ca.vertcat(*levels))])
    return StepSpec(filter=shield.filter_spec(), n_x=system.n_x, horizon=tau, chain=tau,
                    model=system.function, nominal=None,
                    h_min=min_h_function(list(shield.barriers)), levels_min=levels_min,
                    label=f"vector:tau={tau}", vector=True)


class _Rows:
    """The answers of one batched shield call after the actions' round trip (per row)."""

    def __init__(self, batch: ShieldBatchResult) -> None:
        self.u = np.array(batch.u, dtype=float)
        self.psi = np.array(batch.psi, dtype=float)
        self.psi_values = np.array(batch.psi_values, dtype=float)
        self.modified = np.array(batch.modified, dtype=bool)
        self.certified = np.array(batch.certified, dtype=bool)
        self.feasible = np.array(batch.feasible, dtype=bool)
        self.actions: NDArray[Any] = self.u.copy()

    def set(self, i: int, action: Any, result: ShieldResult) -> None:
        self.actions[i] = action
        self.u[i], self.psi[i], self.psi_values[i] = result.u, result.psi, result.psi_values
        self.modified[i], self.certified[i], self.feasible[i] = (
            result.modified, result.certified, result.feasible)


class ShieldVectorWrapper(VectorWrapper):
    """Shield all sub-environments of a vector env, delay compensation included (eqs. 18-21).

    The counterpart of :class:`~delayshield.gym.wrappers.ShieldWrapper` for ``N``
    environments stepped together, row ``k`` answering exactly (bit for bit) as a
    ``ShieldWrapper`` on sub-environment ``k`` would. At every step the ``N`` actions are
    read as the candidates ``u_H``, mapped to system inputs through the sub-environments'
    action map, and filtered at the ``N`` states the shield acts at in **one** call of
    :func:`filter_batch`; an answer the action's type (float32) or map rounds out of the
    permissive set is moved to the nearest representable action that is still permissive,
    as in ``ShieldWrapper``.

    With ``delay = tau > 0`` every sub-environment must apply actions ``tau`` steps late
    (``gymnasium.make_vec(..., wrappers=[lambda e: DelayedActionWrapper(e, tau)])``). The
    wrapper then keeps, per row, the ``tau`` inputs committed and not yet applied; the
    agent observes the predicted states ``xhat(t + tau)`` (eq. 18) of all rows, computed in
    one native call, and the shield acts at them. When a row starts an episode (``reset``,
    an autoreset, a ``reset_mask``), its chained-permissive initial inputs (Step 2) are
    computed from the delayed layer's ``initial_action`` (one batched filter call and one
    batched model step per link, for all rows that start together) and loaded into its
    delayed layer.

    Parameters
    ----------
    env : gymnasium.vector.VectorEnv
        ``N`` copies of an environment with a ``Box`` action space. Their ``system``,
        ``barrier``, ``action_map``, ``delay`` and (with a delay) ``initial_action``
        attributes are read with ``env.get_attr``; for a ``SyncVectorEnv`` the first
        sub-environment's stack is read as :class:`ShieldWrapper` reads it
        (``RescaleAction``/``ClipAction`` in it are applied through their own functions),
        and every sub-environment must have the same stack.
    barrier : HighOrderCBF or sequence of HighOrderCBF, optional
        Default: the sub-environments' ``barrier``.
    delay : int
        The computation delay ``tau`` the sub-environments apply.
    system : DiscreteSystem, optional
        The model used for prediction; default the sub-environments' ``system``, else the
        barrier's. It must be the model the barriers are built on (same fingerprint).
    shield : Shield, optional
        A configured shield on the same barrier(s); else built with ``on_infeasible``
        and ``margin``.
    on_infeasible : {"raise", "best_effort"}
    margin : float
    observation_to_state : callable, optional
        Maps the *batched* observation to the ``(N, n_x)`` states; default: the
        sub-environments' ``infos["state"]`` where they report it, else the observation.
    backend : {"auto", "python", "compiled"}
        ``"auto"``: the native calls when a C compiler and the cache are usable.
    action_map : ActionMap, optional
        How the *base* environment's actions map to inputs; default its ``action_map``.
    penalty : InterventionPenalty, optional
        Subtracted from the reward of each row the shield modified.
    on_unsafe_start : {"raise", "recover", "resample"}
        What a row's episode start does when its initial state is outside ``C_hat``, as
        for :class:`ShieldWrapper` (``"resample"`` resets that row again through
        ``reset(options={"reset_mask": ...})``, at most ``max_resamples`` times).
    max_resamples : int
    signal : str or callable, optional
        For a model with an exogenous signal: a key of a ``Dict`` observation or of
        ``infos`` holding the ``(N, n_p)`` signals, or ``signal(obs, infos) -> (N, n_p)``;
        the state is then the plant's ``x`` without it. Default: the state carries it.

    Raises
    ------
    InvalidInputError
        For a non-vector env, a non-``Box`` action space, a delay the sub-environments do
        not apply, a model other than the barriers', inputs the actions cannot reach, or a
        bad argument.

    Notes
    -----
    ``infos`` gains, for the rows stepped, the keys :class:`ShieldWrapper` adds to its
    ``info`` (``"u_H"``, ``"u"``, ``"shield_active"``, ``"psi"``, ``"psi_values"``,
    ``"certified"``, ``"feasible"``, ``"x_predicted"``, ``"episode_interventions"``,
    ``"episode_violations"``, ``"recovering"``; ``"intervention_penalty"`` with a penalty)
    and, for the rows that start an episode, its reset keys (``"x_predicted"``,
    ``"initial_inputs"``, ``"initial_inputs_certified_each"``,
    ``"initial_inputs_certified"``, ``"certified"``, the episode counts,
    ``"recovering"``, ``"resamples"``), each with its Gymnasium mask ``"_key"``: the
    ``infos`` a ``SyncVectorEnv`` of ``ShieldWrapper``-s returns (tested). The
    autoreset mode of ``env.metadata["autoreset_mode"]`` is followed per row: next-step
    (a row that ended is reset by the next ``step``, its action ignored and not
    filtered; its Step 2 runs in that step), same-step (the step's keys go to
    ``infos["final_info"]``, ``infos["final_obs"]`` is the predicted state) or disabled
    (``reset(options={"reset_mask": mask})`` starts the masked rows).

    With ``delay > 0`` the observation is the ``(N, n_x)`` float64 array of predicted
    states. :attr:`shield_calls` counts the batched filter calls (one per step with a row
    to filter, ``tau`` per episode start). One shield serves all rows, so rows equal
    per-env shields for solvers without warm starts (the native and exact solvers);
    ``shield.reset()`` runs at every episode start.

    Examples
    --------
    >>> import gymnasium as gym
    >>> import numpy as np
    >>> import delayshield.gym as dsg
    >>> tau = 2
    >>> envs = dsg.ShieldVectorWrapper(gym.make_vec(dsg.ENV_ID, num_envs=4, wrappers=[
    ...     lambda e: dsg.DelayedActionWrapper(e, tau)]), delay=tau, backend="python")
    >>> obs, infos = envs.reset(seed=0)   # obs: the predicted states xhat(tau), (4, 3)
    >>> obs, rewards, term, trunc, infos = envs.step(np.zeros((4, 1), dtype=np.float32))
    >>> obs.shape, bool(infos["certified"].all()), envs.shield_calls
    ((4, 3), True, 3)
    """

    def __init__(
        self,
        env: VectorEnv[Any, Any, Any],
        barrier: HighOrderCBF | Sequence[HighOrderCBF] | None = None,
        delay: int = 0,
        system: DiscreteSystem | None = None,
        *,
        shield: Shield | None = None,
        on_infeasible: str = "raise",
        margin: float = 0.0,
        observation_to_state: Callable[[Any], Any] | None = None,
        backend: str = "auto",
        action_map: ActionMap | None = None,
        penalty: InterventionPenalty | None = None,
        on_unsafe_start: str = "raise",
        max_resamples: int = 100,
        signal: str | Callable[[Any, dict[str, Any]], Any] | None = None,
    ) -> None:
        if not isinstance(env, VectorEnv):
            raise InvalidInputError(
                f"env must be a gymnasium.vector.VectorEnv, got {type(env).__name__}; for one "
                "environment use ShieldWrapper")
        super().__init__(env)
        if on_unsafe_start not in UNSAFE_STARTS:
            raise InvalidInputError(
                f"on_unsafe_start must be one of {UNSAFE_STARTS}, got {on_unsafe_start!r}")
        self.on_unsafe_start = on_unsafe_start
        self.max_resamples = as_nonnegative_int(max_resamples, "max_resamples",
                                                allow_zero=False)
        self.delay = as_nonnegative_int(delay, "delay", limit="delay")
        """The computation delay ``tau`` (steps)."""
        if penalty is not None and not isinstance(penalty, InterventionPenalty):
            raise InvalidInputError(f"penalty must be an InterventionPenalty, got {penalty!r}")
        self.penalty = penalty
        if backend not in BACKENDS:
            raise InvalidInputError(f"backend must be one of {BACKENDS}, got {backend!r}")
        space = env.single_action_space
        if not isinstance(space, spaces.Box):
            raise InvalidInputError(
                f"ShieldVectorWrapper supports Box action spaces, got {space}; shield each "
                "sub-environment with ShieldWrapper instead")
        if barrier is None:
            barrier = shield.barriers if shield is not None else self._attr("barrier")
            if barrier is None:
                raise InvalidInputError(
                    "barrier not given and the sub-environments have no attribute 'barrier'")
        barriers = [barrier] if isinstance(barrier, HighOrderCBF) else list(barrier)
        if not barriers or not all(isinstance(b, HighOrderCBF) for b in barriers):
            raise InvalidInputError(f"barrier must be a HighOrderCBF or a sequence of them, "
                                    f"got {barrier!r}")
        model = barriers[0].system
        if shield is not None and shield.robust_margin is not None:
            raise InvalidInputError(
                "ShieldVectorWrapper does not check a RobustMargin's region and disturbance "
                "hypotheses per row; shield each sub-environment with ShieldWrapper, which "
                "does (info['outside_region'], info['model_error_exceeded'])")
        if system is None:
            system = self._attr("system") or model
        if not isinstance(system, DiscreteSystem):
            raise InvalidInputError(f"system must be a DiscreteSystem, got {system!r}")
        for b in (*barriers, *(shield.barriers if shield is not None else ())):
            require_same_model(system, b.system, f"barrier {b.name!r}")
        check_signal(signal, system, "(obs, infos)")
        self._signal = signal
        self._to_state = observation_to_state
        self.system = system
        if space.shape != (model.n_u,):
            raise InvalidInputError(
                f"the Box action space has shape {space.shape}, the system n_u = {model.n_u}")
        self._space: spaces.Box = space
        assert space.dtype is not None
        self._dtype: np.dtype[Any] = space.dtype

        # the sub-environments' stack: action maps and the delayed layer
        first = self._first_env()
        layer = None
        if first is not None:
            self.action_map: ActionMap = action_map_of(first, action_map)
            layer = delay_layer(first) if self.delay > 0 else None
        else:
            amap = action_map if action_map is not None else self._attr("action_map")
            if amap is not None and not isinstance(amap, ActionMap):
                raise InvalidInputError(f"action_map must be an ActionMap, got {amap!r}")
            self.action_map = amap or IdentityActionMap()
        """The map from this wrapper's actions to system inputs."""
        delays = self._attr_all("delay")
        if delays is not None:
            for k, d in enumerate(delays):
                if d != self.delay:
                    raise InvalidInputError(
                        f"sub-environment {k} applies actions {d} steps late but "
                        f"delay={self.delay}: the shield would act at the wrong state; pass "
                        f"delay={d}")
        self._pending_map: ActionMap = self.action_map
        self._pending_space: spaces.Box = space
        if self.delay > 0:
            missing = delays is None or self._attr("initial_action") is None or (
                first is not None and layer is None)
            if missing:
                raise InvalidInputError(
                    "delay > 0 needs sub-environments that apply actions late: "
                    "gymnasium.make_vec(..., wrappers=[lambda e: DelayedActionWrapper(e, "
                    "tau)]) before ShieldVectorWrapper")
            if layer is not None:
                self._pending_map = action_map_of(layer, action_map)
                pending_space = layer.action_space
                if not isinstance(pending_space, spaces.Box):
                    raise InvalidInputError(
                        f"the delayed layer's action space must be a Box, got {pending_space}")
                self._pending_space = pending_space
        # every shielded input must be reachable by an action of the space
        lo, hi = input_range(self.action_map, space)
        slack = 1e-6 * (1.0 + np.abs(np.concatenate([lo, hi])))
        if np.any(model.lower_bounds < lo - slack[: lo.size]) or np.any(
                model.upper_bounds > hi + slack[lo.size:]):
            raise InvalidInputError(
                f"the system's input bounds ({model.lower_bounds.tolist()}, "
                f"{model.upper_bounds.tolist()}) are wider than the action space "
                f"[{space.low.tolist()}, {space.high.tolist()}] reaches (inputs "
                f"[{lo.tolist()}, {hi.tolist()}]): declare input_bounds on the DiscreteSystem")
        self._identity = (isinstance(self.action_map, IdentityActionMap)
                          and space.dtype == np.float64
                          and bool(np.all(model.lower_bounds >= space.low))
                          and bool(np.all(model.upper_bounds <= space.high)))

        if shield is None:
            shield = Shield(barriers, on_infeasible=on_infeasible,  # type: ignore[arg-type]
                            margin=margin)
        elif not isinstance(shield, Shield) or set(map(id, shield.barriers)) != set(
                map(id, barriers)):
            raise InvalidInputError("shield must be a Shield built on the same barrier(s)")
        if shield.actions is not None:
            raise InvalidInputError("a shield over a finite action set needs a Discrete "
                                    "action space: shield each sub-environment with "
                                    "ShieldWrapper")
        self.shield = shield
        self.native: StepCall | None = None
        """The native library's caller (batched filter, prediction, model, ``h``), or
        None (Python)."""
        self.compiled_filter: CompiledFilter | None = None
        """The shield as native calls (``filter_batch``), or None (Python)."""
        if backend != "python":
            tau = self.delay
            self.native = build_or_fall_back(
                lambda: StepCall(_step_spec(system, shield, tau)), backend == "compiled")
            if self.native is not None:
                self.compiled_filter = shield.compiled_from(self.native)
        self.backend = "compiled" if self.native is not None else "python"
        """``"compiled"`` or ``"python"``: how the shield and the prediction run."""
        self._predict_fn = (FastFunction(Predictor(system, self.delay).function)
                            if self.delay > 0 else None)
        self._h_fn = FastFunction(min_h_function(list(shield.barriers)))
        if self.delay > 0:
            self.single_observation_space = spaces.Box(
                -np.inf, np.inf, shape=(system.n_x,), dtype=np.float64)
            self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        mode = env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        self.autoreset_mode = AutoresetMode(mode) if isinstance(mode, str) else mode
        """The env's autoreset mode (``metadata["autoreset_mode"]``), followed per row."""

        n, n_u = self.num_envs, system.n_u
        self._x_pred = np.zeros((n, system.n_x))
        self._buf = np.zeros((n, n_u * max(self.delay, 1)))  # per row: oldest input first
        self._autoreset = np.zeros(n, dtype=bool)
        idle = default_action(space)
        self._idle = np.tile(np.asarray(idle, dtype=float if self._identity else space.dtype),
                             (n, 1))
        self.episode_interventions = np.zeros(n, dtype=np.int64)
        """Per row, the steps of its episode on which the shield modified the action."""
        self.episode_violations = np.zeros(n, dtype=np.int64)
        """Per row, the steps of its episode whose true state left the safe set."""
        self.recovering = np.zeros(n, dtype=bool)
        """Per row, whether the episode started outside ``C_hat`` and has not been back in it."""
        self.shield_calls = 0
        """Batched filter calls so far (one per step, ``tau`` per episode start)."""
        self._needs_reset = True

    # ------------------------------------------------------------------ the sub-environments
    @property
    def _vector(self) -> Any:
        """The wrapped vector env, with its ``get_attr``/``set_attr`` and list seeds
        (``SyncVectorEnv``, ``AsyncVectorEnv`` and vector wrappers have them)."""
        return self.env

    def _attr_all(self, name: str) -> tuple[Any, ...] | None:
        try:
            values = tuple(self._vector.get_attr(name))
        except Exception:  # a missing attribute (AsyncVectorEnv raises from the worker)
            return None
        return values if values else None

    def _attr(self, name: str) -> Any:
        values = self._attr_all(name)
        return values[0] if values else None

    def _first_env(self) -> gymnasium.Env[Any, Any] | None:
        """The first sub-environment, where the vector env holds them (``SyncVectorEnv``)."""
        envs = getattr(self.env.unwrapped, "envs", None)
        if isinstance(envs, (list, tuple)) and envs and isinstance(envs[0], gymnasium.Env):
            return envs[0]
        return None

    def _states(self, obs: Any, infos: Mapping[str, Any], rows: IntArray) -> FloatArray:
        """``x`` (with a signal ``[x, p]``) of ``rows``: ``observation_to_state(obs)``, else
        ``infos["state"]`` where a row reports it, else the observation."""
        n_x = self.system.n_plant if self._signal is not None else self.system.n_x
        if self._to_state is not None:
            x = self._rows_of(self._to_state(obs), rows, n_x, "observation_to_state(obs)")
        else:
            state, mask = infos.get("state"), infos.get("_state")
            have = (np.ones(rows.size, dtype=bool) if state is not None and mask is None
                    else np.zeros(rows.size, dtype=bool) if state is None
                    else np.asarray(mask, dtype=bool)[rows])
            if have.all():
                x = self._rows_of(state, rows, n_x, "infos['state']")
            else:
                x = self._rows_of(obs, rows, n_x, "the observation")
                if have.any():
                    x[have] = self._rows_of(state, rows[have], n_x, "infos['state']")
        signal = self._signal
        if signal is None:
            return x
        if callable(signal):
            raw = signal(obs, dict(infos))
        elif isinstance(obs, Mapping) and signal in obs:
            raw = obs[signal]
        elif signal in infos:
            raw = infos[signal]
        else:
            raise InvalidInputError(f"signal={signal!r}: neither the observation nor infos "
                                    "has that key")
        p = self._rows_of(raw, rows, self.system.n_p, f"signal {signal!r}")
        return np.concatenate([x, p], axis=1)

    def _rows_of(self, raw: Any, rows: IntArray, n: int, name: str) -> FloatArray:
        n_env = self.num_envs
        try:
            arr = np.asarray(raw, dtype=float)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"{name} must be a real ({n_env}, {n}) array: {exc}"
                                    ) from None
        if arr.size != n_env * n:
            raise InvalidInputError(
                f"{name} must have shape ({n_env}, {n}), got shape {arr.shape}: the state "
                "must be the observation or infos['state'] (or give observation_to_state)")
        out = arr.reshape(n_env, n)[rows]
        bad = ~np.isfinite(out).all(axis=1)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise InvalidInputError(f"{name} of sub-environment {int(rows[k])} must be finite, "
                                    f"got {out[k].tolist()}")
        return np.ascontiguousarray(out)

    # ------------------------------------------------------------------ batched model calls
    def _predict(self, x: FloatArray, buf: FloatArray) -> FloatArray:
        """``xhat(t + tau)`` (eq. 18) of each row from its state and its buffer."""
        if self.delay == 0:
            return x.copy()
        out = np.empty_like(x)
        if self.native is not None:
            self.native.predict_batch(np.ascontiguousarray(x), np.ascontiguousarray(buf), out)
            return out
        assert self._predict_fn is not None
        for i in range(x.shape[0]):
            out[i] = self._predict_fn(x[i], buf[i])[0]
        return out

    def _model_step(self, x: FloatArray, u: FloatArray) -> FloatArray:
        """``f(x_k, u_k)`` of each row (the model's step, Step 2's chain)."""
        if self.native is not None:
            out = np.empty_like(x)
            self.native.model_step_batch(np.ascontiguousarray(x), np.ascontiguousarray(u), out)
            return out
        return np.array([self.system.step(xk, uk) for xk, uk in zip(x, u, strict=True)]
                        ).reshape(x.shape)

    def _violated(self, x: FloatArray) -> BoolArray:
        """``min_i h_i(x_k) < -1e-9`` per row (as ``ShieldWrapper`` counts violations)."""
        h = np.empty(x.shape[0])
        if self.native is not None:
            self.native.h_batch(np.ascontiguousarray(x), h)
        else:
            for i in range(x.shape[0]):
                h[i] = self._h_fn(x[i])[0][0]
        return np.asarray(h < -SAFE_TOL, dtype=bool)

    def _in_c_hat(self, x: FloatArray) -> bool:
        return all(b.in_safe_set(x, tol=1e-9) for b in self.shield.barriers)

    # ------------------------------------------------------------------ actions and inputs
    def _inputs(self, actions: FloatArray, amap: ActionMap) -> FloatArray:
        """The inputs of the actions (rows), as ``ShieldWrapper`` maps one action: the
        action in the space's type through the map (the identity: the values)."""
        if isinstance(amap, IdentityActionMap):
            return actions.copy()
        typed = actions.astype(self._dtype)
        if isinstance(amap, AffineActionMap):  # to_input on all rows at once
            u = np.asarray(amap.offset) + np.asarray(amap.scale) * typed.astype(float)
            if np.isfinite(u).all():
                return np.asarray(u, dtype=float)
        n_u = self.system.n_u
        return np.array([as_vector(amap.to_input(a), n_u, "action input") for a in typed]
                        ).reshape(-1, n_u)

    def _action_inputs(self, amap: ActionMap, cand: NDArray[Any]) -> FloatArray:
        """``amap.to_input`` of each action row (the input the plant applies)."""
        if isinstance(amap, IdentityActionMap):
            return np.asarray(cand, dtype=float).copy()
        if isinstance(amap, AffineActionMap):
            return np.asarray(amap.offset) + np.asarray(amap.scale) * np.asarray(
                cand, dtype=float)
        n_u = self.system.n_u
        return np.array([as_vector(amap.to_input(c), n_u, "input") for c in cand]
                        ).reshape(-1, n_u)

    def _to_actions(self, amap: ActionMap, u: FloatArray) -> FloatArray:
        """``amap.to_action`` of each input row (before clipping into the space)."""
        if isinstance(amap, IdentityActionMap):
            return u.copy()
        if isinstance(amap, AffineActionMap):
            return (u - np.asarray(amap.offset)) / np.asarray(amap.scale)
        return np.array([np.asarray(amap.to_action(uk), dtype=float).reshape(-1)
                         for uk in u]).reshape(u.shape)

    def _sendable(self, x: FloatArray, batch: ShieldBatchResult, agent: FloatArray | None,
                  pending: bool, rows: IntArray, what: str = "") -> _Rows:
        """The actions to send for a batch and the answers for the inputs they apply.

        Row by row what ``ShieldWrapper`` does after its filter call: the agent's own
        action (cast to the space's type) where the shield kept ``u_H``, else the answer
        mapped to an action and clipped into the space; where the round trip changes the
        input, it is re-certified and, if it fell out of the permissive set, the nearest
        representable action that is permissive is searched. ``pending``: for the delayed
        layer's initial actions (Step 2).
        """
        out = _Rows(batch)
        if self._identity and not pending:
            return out
        amap = self._pending_map if pending else self.action_map
        space = self._pending_space if pending else self._space
        assert space.dtype is not None
        r = x.shape[0]
        cand = np.empty((r, self.system.n_u), dtype=space.dtype)
        own = ~out.modified if agent is not None else np.zeros(r, dtype=bool)
        if own.any():
            assert agent is not None
            cand[own] = agent[own].astype(space.dtype)
        if (~own).any():
            cand[~own] = np.clip(self._to_actions(amap, out.u[~own]), space.low,
                                 space.high).astype(space.dtype)
        sent = self._action_inputs(amap, cand)
        inside = np.all((cand >= space.low) & (cand <= space.high), axis=1)
        out.actions = cand
        redo = ~(np.all(sent == out.u, axis=1) & inside)
        if redo.any() and self.native is not None:
            # the inputs the actions apply, certified in one native call (ds_filter's
            # pass-through test is Shield.certify(refined=False), value for value): a row
            # that passes is sent as it is, as ShieldWrapper sends it
            idx = np.flatnonzero(redo & out.certified & inside)
            passed, values = self._certify_batch(x[idx], sent[idx])
            _accept(out, batch, idx[passed], sent[idx[passed]], values[passed])
            redo[idx[passed]] = False
            # rounded out of the permissive set: the nearest representable action that is
            # permissive, all rows at once (ShieldWrapper's search, cursor for cursor)
            idx = np.flatnonzero(redo & out.certified)
            if idx.size:
                found, actions, inputs, values = self._search(x[idx], cand[idx], amap, space)
                hit = idx[found]
                out.actions[hit] = actions[found]
                _accept(out, batch, hit, inputs[found], values[found])
                redo[hit] = False
        for i in np.flatnonzero(redo):  # Python: every such row; native: the rare rest
            try:
                action, result = self._round_trip(x[i], batch.row(int(i)), cand[i].copy(),
                                                  amap, space)
            except ShieldInfeasible as exc:
                raise _named(exc, int(rows[i]), what) from None
            out.set(int(i), action, result)
        return out

    def _search(self, x: FloatArray, cand: NDArray[Any], amap: ActionMap, space: spaces.Box
                ) -> tuple[BoolArray, NDArray[Any], FloatArray, FloatArray]:
        """ShieldWrapper's search of the representable neighbours of each row's action,
        nearest first (a cursor per axis and direction, one ulp per round, 64 rounds), as
        one native certification per cursor and round for the rows still searching:
        (found, actions, their inputs, their ``psi_r^i``)."""
        assert space.dtype is not None
        r, n_u = cand.shape
        cursors = [(i, space.dtype.type(toward)) for i in range(n_u)
                   for toward in (np.inf, -np.inf)]
        moved = np.repeat(cand[:, None, :], len(cursors), axis=1)
        found = np.zeros(r, dtype=bool)
        actions = cand.copy()
        inputs = np.zeros((r, n_u))
        values = np.zeros((r, len(self.shield.barriers)))
        for _ in range(64):
            for j, (i, toward) in enumerate(cursors):
                live = np.flatnonzero(~found)
                if not live.size:
                    return found, actions, inputs, values
                moved[live, j, i] = np.nextafter(moved[live, j, i], toward)
                c = moved[live, j]
                sent = self._action_inputs(amap, c)
                passed, psi = self._certify_batch(x[live], sent)
                hit = passed & np.all((c >= space.low) & (c <= space.high), axis=1)
                rows = live[hit]
                found[rows], actions[rows], inputs[rows], values[rows] = (
                    True, c[hit], sent[hit], psi[hit])
        return found, actions, inputs, values

    def _certify_batch(self, x: FloatArray, u: FloatArray) -> tuple[BoolArray, FloatArray]:
        """``Shield.certify(x_k, u_k, refined=False)`` of every row in one native call:
        (certified, ``psi_r^i`` per barrier)."""
        call = self.native
        assert call is not None
        r = x.shape[0]
        out = np.empty((r, call.out_filter_size))
        status = np.empty(r, dtype=np.int32)
        if r:
            call.filter_batch_unchecked(np.ascontiguousarray(x), np.ascontiguousarray(u), out,
                                        status)
        return status == STATUS_PASS, out[:, call.layout["psi"]]

    def _round_trip(self, x: FloatArray, result: ShieldResult, cand: NDArray[Any],
                    amap: ActionMap, space: spaces.Box) -> tuple[NDArray[Any], ShieldResult]:
        """One row of :meth:`_sendable` whose action does not apply the answer exactly."""
        sent = as_vector(amap.to_input(cand), self.system.n_u, "input")
        return sendable_action(self.shield, x, result, cand, sent, amap, space)

    def _filter(self, x: FloatArray, u_h: FloatArray, rows: IntArray,
                what: str = "") -> ShieldBatchResult:
        """One batched filter call at the rows' states (a raised row named by its env)."""
        filt: Shield | CompiledFilter = (
            self.compiled_filter if self.compiled_filter is not None else self.shield)
        self.shield_calls += 1
        try:
            return filter_batch(filt, x, u_h)
        except ShieldInfeasible as exc:
            found = re.match(r"row (\d+) of \d+: ", str(exc))
            if found is None:
                raise
            trimmed = ShieldInfeasible(str(exc)[found.end():], state=exc.state,
                                       best_input=exc.best_input, psi=exc.psi,
                                       psi_values=exc.psi_values)
            raise _named(trimmed, int(rows[int(found.group(1))]), what) from None

    # ------------------------------------------------------------------ episode starts
    def _begin(self, rows: IntArray, obs: Any, infos: dict[str, Any],
               options: dict[str, Any] | None) -> tuple[Any, dict[str, Any]]:
        """Start the episodes of ``rows`` (their envs were just reset): the C_hat check of
        ``on_unsafe_start``, Step 2 batched over the rows, the delayed layers loaded."""
        n, n_u, tau = self.num_envs, self.system.n_u, self.delay
        x0 = self._states(obs, infos, rows)
        resamples = np.zeros(rows.size, dtype=np.int64)
        while self.on_unsafe_start == "resample":
            bad = np.array([not self._in_c_hat(x) for x in x0], dtype=bool)
            if not bad.any():
                break
            over = np.flatnonzero(bad & (resamples == self.max_resamples))
            if over.size:
                k = int(over[0])
                raise UnsafeInitialStateError(
                    f"sub-environment {int(rows[k])}: no initial state in C_hat after "
                    f"{int(resamples[k])} resets of the env (the last: {x0[k].tolist()})")
            resamples[bad] += 1
            mask = np.zeros(n, dtype=bool)
            mask[rows[bad]] = True
            obs, again = self.env.reset(seed=None, options={**(options or {}),
                                                            "reset_mask": mask})
            _replace_rows(infos, dict(again), mask)
            x0[bad] = self._states(obs, infos, rows[bad])
        inside = np.array([self._in_c_hat(x) for x in x0], dtype=bool)
        if self.on_unsafe_start == "raise" and not inside.all():
            k = int(np.flatnonzero(~inside)[0])
            b = next(b for b in self.shield.barriers if not b.in_safe_set(x0[k]))
            raise UnsafeInitialStateError(
                f"sub-environment {int(rows[k])}: x0 = {x0[k].tolist()} is not in C_hat of "
                f"barrier {b.name!r}: psi_j(x0, 0) for j < r = {b.levels(x0[k]).tolist()}")
        self.recovering[rows] = ~inside
        self.shield.reset()
        r = rows.size
        inputs = np.zeros((r, tau, n_u))
        certified = np.ones((r, tau), dtype=bool)
        if tau > 0:
            initial = self._attr_all("initial_action")
            assert initial is not None
            u_init = np.array([self._input_of(initial[k]) for k in rows]).reshape(r, n_u)
            actions = np.empty((r, tau, n_u), dtype=self._pending_space.dtype)
            worst = np.full(r, np.inf)
            x = x0.copy()
            allow = self.shield.on_infeasible == "best_effort"
            for j in range(tau):
                what = f"Step 2: initial input u({j - tau}): "
                link = self._sendable(x, self._filter(x, u_init, rows, what), None, True, rows,
                                      what)
                if not allow and not link.certified.all():
                    k = int(np.flatnonzero(~link.certified)[0])
                    raise ShieldInfeasible(
                        f"sub-environment {int(rows[k])}: Step 2: no permissive initial input "
                        f"u({j - tau}) at predicted state {x[k].tolist()}", state=x[k],
                        best_input=link.u[k], psi=float(link.psi[k]),
                        psi_values=link.psi_values[k])
                inputs[:, j], certified[:, j], actions[:, j] = link.u, link.certified, link.actions
                worst = np.minimum(worst, link.psi)
                x = self._model_step(x, link.u)
            failed = np.flatnonzero(~certified.all(axis=1))
            if failed.size:  # best effort: say so (a margin above what is attainable?)
                warnings.warn(
                    f"ShieldVectorWrapper: Step 2 found no input with psi_r >= margin "
                    f"{self.shield.margin:g} at the first state of sub-environment(s) "
                    f"{rows[failed].tolist()} (largest psi_r found "
                    f"{float(worst[failed].min()):.3g}); their initial inputs are uncertified "
                    "(best effort)",
                    UnattainableMarginWarning if self.shield.margin > 0 else RuntimeWarning,
                    stacklevel=3)
            self._load_pending(rows, actions)
            self._buf[rows] = inputs.reshape(r, tau * n_u)
        self._x_pred[rows] = self._predict(x0, self._buf[rows])
        self.episode_interventions[rows] = 0
        self.episode_violations[rows] = self._violated(x0)
        every = certified.all(axis=1)
        for key, values in (
                ("x_predicted", self._x_pred[rows]), ("initial_inputs", inputs),
                ("initial_inputs_certified_each", certified),
                ("initial_inputs_certified", every), ("certified", every),
                ("episode_interventions", self.episode_interventions[rows]),
                ("episode_violations", self.episode_violations[rows]),
                ("recovering", self.recovering[rows]), ("resamples", resamples)):
            _put(infos, key, rows, values, n)
        return obs, infos

    def _input_of(self, action: Any) -> FloatArray:
        """The input of one of the delayed layer's actions (``ShieldWrapper``'s map)."""
        checked = as_vector(action, self.system.n_u, "action")
        amap = self._pending_map
        if isinstance(amap, IdentityActionMap):
            return checked
        return as_vector(amap.to_input(checked.astype(self._dtype)), self.system.n_u,
                         "action input")

    def _load_pending(self, rows: IntArray, actions: NDArray[Any]) -> None:
        """Load the Step-2 actions into the delayed layers of ``rows`` (``set_attr``)."""
        pending = list(self._vector.get_attr("pending_actions"))
        for i, k in enumerate(rows):
            pending[int(k)] = [actions[i, j].copy() for j in range(self.delay)]
        self._vector.set_attr("pending_actions", pending)

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | list[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset the sub-environments (``options["reset_mask"]``: those masked) and start
        their episodes: the ``C_hat`` check, Step 2 with a delay, the predicted states.

        ``infos`` gains the reset keys of :class:`ShieldWrapper` for the rows reset.

        Raises
        ------
        UnsafeInitialStateError
            If a row's initial state is not in ``C_hat`` (``on_unsafe_start="raise"``, or
            after ``max_resamples`` resets with ``"resample"``).
        ShieldInfeasible
            With ``on_infeasible="raise"``, if a row has no permissive initial input.
        gymnasium.error.ResetNeeded
            For a ``reset_mask`` before the first full reset.
        """
        opts = dict(options) if options is not None else None
        mask = None
        if opts is not None and "reset_mask" in opts:
            mask = np.asarray(opts["reset_mask"])
            if self._needs_reset and not (mask.dtype == np.bool_ and mask.all()):
                raise gymnasium.error.ResetNeeded(
                    "ShieldVectorWrapper.reset with a reset_mask needs a full reset() first: "
                    "the rows not reset have no state to act at")
        rest = None if opts is None else {k: v for k, v in opts.items() if k != "reset_mask"}
        self._needs_reset = True
        obs, infos = self._vector.reset(seed=seed, options=opts)
        rows = np.arange(self.num_envs) if mask is None else np.flatnonzero(mask)
        obs, infos = self._begin(rows, obs, dict(infos), rest)
        self._autoreset[rows] = False
        self._needs_reset = False
        return (self._x_pred.copy() if self.delay > 0 else obs), infos

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        """Shield the actions at the rows' (predicted) states in one call, step every
        sub-environment, predict the next states in one call; start the episodes of the
        rows the env resets.

        Raises
        ------
        gymnasium.error.ResetNeeded
            Before the first :meth:`reset`.
        InvalidInputError
            If ``actions`` is not ``(N, n_u)`` numbers, finite for every row stepped.
        ShieldInfeasible
            With ``on_infeasible="raise"``, naming the first row with no permissive input.
        """
        if self._needs_reset:
            raise gymnasium.error.ResetNeeded(
                "ShieldVectorWrapper.step was called before reset(): the shield has no "
                "(predicted) state to act at; call envs.reset() first")
        n, n_u, tau = self.num_envs, self.system.n_u, self.delay
        next_step = self.autoreset_mode is AutoresetMode.NEXT_STEP
        same_step = self.autoreset_mode is AutoresetMode.SAME_STEP
        starting = next_step and bool(self._autoreset.any())  # rows the env resets now
        rows = np.flatnonzero(~self._autoreset) if starting else np.arange(n)
        agent = _actions(actions, n, n_u, rows)
        u_h = self._inputs(agent[rows], self.action_map)
        x_acted = self._x_pred[rows]
        env_actions = self._idle.copy()
        answers = None
        if rows.size:
            answers = self._sendable(x_acted, self._filter(x_acted, u_h, rows), agent[rows],
                                     False, rows)
            env_actions[rows] = answers.actions
        obs, rewards, terminations, truncations, infos = self.env.step(env_actions)
        infos = dict(infos)
        rewards = np.array(rewards, dtype=float)
        ended = np.logical_or(terminations, truncations)
        if answers is not None:
            final = ended[rows] if same_step else np.zeros(rows.size, dtype=bool)
            ending = bool(final.any())  # same-step: rows whose step went to final_obs
            if ending:
                x_next = np.empty((rows.size, self.system.n_x))
                if not final.all():
                    x_next[~final] = self._states(obs, infos, rows[~final])
                final_obs = _final_batch(infos["final_obs"], obs, rows[final])
                x_next[final] = self._states(final_obs, infos["final_info"], rows[final])
            else:
                x_next = self._states(obs, infos, rows)
            if self.recovering.any():
                for i in np.flatnonzero(self.recovering[rows]):
                    if self._in_c_hat(x_next[i]):
                        self.recovering[rows[i]] = False
            self.episode_interventions[rows] += answers.modified
            self.episode_violations[rows] += self._violated(x_next)
            step_keys: dict[str, Any] = {
                "u_H": u_h, "u": answers.u, "shield_active": answers.modified,
                "psi": answers.psi, "psi_values": answers.psi_values,
                "certified": answers.certified, "feasible": answers.feasible,
                "x_predicted": x_acted,
                "episode_interventions": self.episode_interventions[rows],
                "episode_violations": self.episode_violations[rows],
                "recovering": self.recovering[rows],
                # ShieldWrapper's keys of a RobustMargin's hypotheses (refused here: False)
                "outside_region": np.zeros(rows.size, dtype=bool),
                "model_error_exceeded": np.zeros(rows.size, dtype=bool)}
            if self.penalty is not None:
                cost = np.array([self.penalty(answers.u[i], u_h[i], bool(answers.modified[i]))
                                 for i in range(rows.size)], dtype=float)
                step_keys["intervention_penalty"] = cost
                rewards[rows] = rewards[rows] - cost
            if tau > 0:
                buf = self._buf[rows]
                self._buf[rows] = np.concatenate([buf[:, n_u:], answers.u], axis=1)
                self._x_pred[rows] = self._predict(x_next, self._buf[rows])
            else:
                self._x_pred[rows] = x_next
            if not ending:
                for key, values in step_keys.items():
                    _put(infos, key, rows, values, n)
            else:
                nested = infos.setdefault("final_info", {})
                for key, values in step_keys.items():
                    values = np.asarray(values)
                    _put(infos, key, rows[~final], values[~final], n)
                    _put(nested, key, rows[final], values[final], n)
                if tau > 0:
                    final_obs = np.array(infos["final_obs"], dtype=object)
                    for k in rows[final]:
                        final_obs[k] = self._x_pred[k].copy()
                    infos["final_obs"] = final_obs
        if starting:
            obs, infos = self._begin(np.flatnonzero(self._autoreset), obs, infos, None)
        elif same_step and ended.any():
            obs, infos = self._begin(np.flatnonzero(ended), obs, infos, None)
        if next_step:
            self._autoreset = np.array(ended, dtype=bool)
        out = self._x_pred.copy() if tau > 0 else obs
        return out, rewards, terminations, truncations, infos


def _actions(actions: Any, n: int, n_u: int, rows: IntArray) -> FloatArray:
    """The agent's ``(N, n_u)`` actions as float64, finite in ``rows``."""
    try:
        arr = np.asarray(actions, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"actions must be a real ({n}, {n_u}) array: {exc}") from None
    if arr.size != n * n_u:
        raise InvalidInputError(f"actions must have shape ({n}, {n_u}), got {arr.shape}")
    arr = arr.reshape(n, n_u)
    if np.isfinite(arr).all():
        return arr
    bad = ~np.isfinite(arr[rows]).all(axis=1)
    if bad.any():  # rows the env resets now need no action
        k = int(rows[np.flatnonzero(bad)[0]])
        raise InvalidInputError(f"the action of sub-environment {k} must be finite, got "
                                f"{arr[k].tolist()}")
    return arr


def _accept(out: _Rows, batch: ShieldBatchResult, rows: IntArray, sent: FloatArray,
            values: FloatArray) -> None:
    """Rows whose sent input ``sent`` was certified with ``psi_r^i = values``: the
    answer for that input (``with_input``, as ``ShieldWrapper`` does)."""
    out.u[rows], out.psi_values[rows] = sent, values
    out.psi[rows] = values.min(axis=1)
    out.modified[rows] |= ~np.all(sent == batch.u_nominal[rows], axis=1)


def _named(exc: ShieldInfeasible, row: int, what: str) -> ShieldInfeasible:
    """``exc`` with its sub-environment (and what was being computed) first."""
    return ShieldInfeasible(f"sub-environment {row}: {what}{exc}", state=exc.state,
                            best_input=exc.best_input, psi=exc.psi, psi_values=exc.psi_values)


def _put(infos: dict[str, Any], key: str, rows: IntArray, values: Any, n: int) -> None:
    """``infos[key][rows] = values`` with its mask ``infos["_" + key]``, as a vector env
    merges its sub-environments' ``info`` (one array per key, a row per env)."""
    if rows.size == 0:
        return
    if rows.size == n and key not in infos:  # every row (rows is 0..n-1): new arrays
        infos[key], infos[f"_{key}"] = np.array(values), np.ones(n, dtype=bool)
        return
    values = np.asarray(values)
    arr, mask = infos.get(key), infos.get(f"_{key}")
    if not (isinstance(arr, np.ndarray) and arr.shape == (n, *values.shape[1:])
            and arr.dtype == values.dtype and isinstance(mask, np.ndarray)):
        arr = np.zeros((n, *values.shape[1:]), dtype=values.dtype)
        mask = np.zeros(n, dtype=bool)
    arr[rows] = values
    mask[rows] = True
    infos[key], infos[f"_{key}"] = arr, mask


def _replace_rows(infos: dict[str, Any], again: dict[str, Any], mask: BoolArray) -> None:
    """The ``infos`` of a partial reset (``reset_mask``) written over the masked rows."""
    rows = np.flatnonzero(mask)
    for key, value in again.items():
        if key.startswith("_") or f"_{key}" not in again:
            continue
        have = rows[np.asarray(again[f"_{key}"], dtype=bool)[rows]]
        if isinstance(value, dict):
            nested = infos.setdefault(key, {})
            _replace_rows(nested, value, mask)
        else:
            _put(infos, key, have, np.asarray(value)[have], mask.size)


def _final_batch(final_obs: Any, obs: Any, rows: IntArray) -> Any:
    """The batched observation with the ``final_obs`` of ``rows`` (same-step autoreset)."""
    batch = np.array(obs, copy=True)
    for k in rows:
        batch[k] = final_obs[k]
    return batch
