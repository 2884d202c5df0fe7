"""Shielding a vector environment: N sub-environments, one batched filter call per step.

:class:`ShieldVectorWrapper` wraps a Gymnasium :class:`~gymnasium.vector.VectorEnv` (e.g.
``gymnasium.make_vec(ENV_ID, num_envs=N)``, ``SyncVectorEnv``, ``AsyncVectorEnv``) of
environments with a known model, and filters the ``N`` actions of a step with **one** call
of the shield (:func:`filter_batch`): the compiled filter's batched native call
:meth:`CompiledFilter.filter_batch <delayshield.shield.CompiledFilter.filter_batch>` (or
:meth:`Shield.filter_batch <delayshield.shield.Shield.filter_batch>`, its Python loop, for
the Python backend), with the per-row answers of ``filter``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import VectorEnv, VectorWrapper
from numpy.typing import NDArray

from ..barrier import HighOrderCBF
from ..errors import InvalidInputError, ShieldInfeasible
from ..native import build_or_fall_back
from ..shield import CompiledFilter, Shield, ShieldBatchResult, ShieldResult
from ..system import DiscreteSystem
from .action_maps import ActionMap, AffineActionMap, IdentityActionMap

__all__ = ["ShieldVectorWrapper", "filter_batch"]

FloatArray = NDArray[np.float64]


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


class ShieldVectorWrapper(VectorWrapper):
    """Shield the actions of all sub-environments of a vector env in one batched call.

    The counterpart of :class:`~delayshield.gym.wrappers.ShieldWrapper` (``delay=0``) for
    ``N`` environments stepped together: at every step the ``N`` actions are read as the
    candidates ``u_H``, mapped to inputs through the sub-environments' action map
    (``action_map=`` or their ``action_map`` attribute, e.g. the normalised action of
    ``delayshield/UnicycleObstacle-v0``), filtered at the ``N`` states in one call of
    :func:`filter_batch`, and sent back as actions; an answer that the action's type
    (float32) rounds out of the permissive set is moved to the nearest representable
    action that is still permissive, as in ``ShieldWrapper``.

    Parameters
    ----------
    env : gymnasium.vector.VectorEnv
        ``N`` copies of an environment with a ``Box`` action space. Its sub-environments'
        ``system``, ``barrier`` and ``action_map`` attributes are read with
        ``env.get_attr`` where not given.
    barrier : HighOrderCBF or sequence of HighOrderCBF, optional
    system : DiscreteSystem, optional
    shield : Shield, optional
        A configured shield on the barrier(s); else built with ``margin`` and
        ``on_infeasible``.
    margin : float
    on_infeasible : {"raise", "best_effort"}
    backend : {"auto", "python", "compiled"}
        ``"auto"``: the compiled filter when a C compiler and the cache are usable.
    action_map : ActionMap, optional

    Notes
    -----
    The state is ``infos["state"]`` when the sub-environments report it (a float32 env's
    exact float64 state), else the observation. ``infos`` gains ``"u_H"``, ``"u"`` (the
    inputs sent, ``(N, n_u)``), ``"shield_active"``, ``"certified"``, ``"feasible"`` and
    ``"psi"`` (``(N,)``); ``shield_calls`` counts the batched calls. A computation delay
    (``tau > 0``) is not handled here: shield each sub-environment with ``ShieldWrapper``
    and ``DelayedActionWrapper`` instead.

    Examples
    --------
    >>> import gymnasium as gym
    >>> import numpy as np
    >>> import delayshield.gym as dsg
    >>> envs = dsg.ShieldVectorWrapper(gym.make_vec(dsg.ENV_ID, num_envs=4), backend="python")
    >>> obs, infos = envs.reset(seed=0)
    >>> obs, rewards, term, trunc, infos = envs.step(np.zeros((4, 1), dtype=np.float32))
    >>> bool(infos["certified"].all()), envs.shield_calls
    (True, 1)
    """

    def __init__(
        self,
        env: VectorEnv[Any, Any, Any],
        barrier: HighOrderCBF | Sequence[HighOrderCBF] | None = None,
        system: DiscreteSystem | None = None,
        *,
        shield: Shield | None = None,
        margin: float = 0.0,
        on_infeasible: str = "raise",
        backend: str = "auto",
        action_map: ActionMap | None = None,
    ) -> None:
        if not isinstance(env, VectorEnv):
            raise InvalidInputError(
                f"env must be a gymnasium.vector.VectorEnv, got {type(env).__name__}; for one "
                "environment use ShieldWrapper")
        super().__init__(env)
        space = env.single_action_space
        if not isinstance(space, spaces.Box):
            raise InvalidInputError(
                f"ShieldVectorWrapper supports Box action spaces, got {space}")
        if barrier is None:
            barrier = self._attr("barrier")
        barriers = [barrier] if isinstance(barrier, HighOrderCBF) else list(barrier)
        if system is None:
            system = barriers[0].system
        if shield is None:
            shield = Shield(barriers, margin=margin,
                            on_infeasible=on_infeasible)  # type: ignore[arg-type]
        elif not isinstance(shield, Shield):
            raise InvalidInputError(f"shield must be a Shield, got {type(shield).__name__}")
        if backend not in ("auto", "python", "compiled"):
            raise InvalidInputError(
                f"backend must be 'auto', 'python' or 'compiled', got {backend!r}")
        self.shield = shield
        self.system = system
        self.compiled_filter: CompiledFilter | None = None
        if backend != "python":
            self.compiled_filter = build_or_fall_back(shield.compile, backend == "compiled")
        self.backend = "compiled" if self.compiled_filter is not None else "python"
        """``"compiled"`` or ``"python"``: how the shield runs."""
        self.action_map: ActionMap = action_map or self._attr(
            "action_map", IdentityActionMap())
        self._space = space
        self._dtype = space.dtype
        self._states = np.zeros((self.num_envs, system.n_x))
        self.shield_calls = 0
        """Batched filter calls so far (one per step)."""

    def _attr(self, name: str, default: Any = None) -> Any:
        try:
            values = self.env.get_attr(name)  # type: ignore[attr-defined]
        except (AttributeError, Exception):  # AsyncVectorEnv raises from the worker
            values = None
        if not values or values[0] is None:
            if default is not None:
                return default
            raise InvalidInputError(
                f"the sub-environments have no attribute {name!r}: pass {name}=...")
        return values[0]

    def _read_states(self, obs: Any, infos: dict[str, Any]) -> None:
        state = infos.get("state") if isinstance(infos, dict) else None
        src = state if state is not None else obs
        states = np.asarray(src, dtype=float).reshape(self.num_envs, -1)
        if states.shape[1] != self.system.n_x:
            raise InvalidInputError(
                f"the observations have {states.shape[1]} components, the system n_x = "
                f"{self.system.n_x}; the state must be the observation or infos['state']")
        self._states = states.copy()

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset every sub-environment."""
        obs, infos = self.env.reset(seed=seed, options=options)
        self._read_states(obs, infos)
        self.shield.reset()
        return obs, infos

    def _action(self, x: FloatArray, result: ShieldResult,
                agent: FloatArray) -> tuple[Any, ShieldResult]:
        """The action to send for one row and the result for the input it applies."""
        amap, space, dtype = self.action_map, self._space, self._dtype
        assert dtype is not None
        if not result.modified:
            cand = agent.astype(dtype)
        else:
            cand = np.clip(np.asarray(amap.to_action(result.u), dtype=float).reshape(
                space.shape), space.low, space.high).astype(dtype)
        sent = np.asarray(amap.to_input(cand), dtype=float).reshape(-1)
        if np.array_equal(sent, result.u):
            return cand, result
        values = self.shield.psi_values(x, sent)
        if not result.certified or self._ok(values, sent):
            return cand, _result(result, sent, values)
        # the representable neighbours, nearest first: a cursor per axis and direction
        cursors = [(i, toward, cand.copy()) for i in range(cand.size)
                   for toward in (np.inf, -np.inf)]
        for _ in range(64):
            for i, toward, c in cursors:
                c[i] = np.nextafter(c[i], c.dtype.type(toward))
                sent = np.asarray(amap.to_input(c), dtype=float).reshape(-1)
                values = self.shield.psi_values(x, sent)
                if self._ok(values, sent) and space.contains(c):
                    return c.copy(), _result(result, sent, values)
        raise ShieldInfeasible(
            f"the certified input {result.u.tolist()} cannot be sent as an action of {space} "
            "without leaving the permissive set", state=x, best_input=result.u,
            psi=result.psi, psi_values=result.psi_values)

    def _ok(self, values: FloatArray, sent: FloatArray) -> bool:
        return bool(values.min() >= self.shield.margin and self.shield.within_bounds(sent))

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        """Filter the ``N`` actions in one call and step every sub-environment."""
        n, n_u = self.num_envs, self.system.n_u
        agent = np.asarray(actions, dtype=float).reshape(n, n_u)
        if not np.isfinite(agent).all():
            raise InvalidInputError("actions must be finite")
        amap = self.action_map
        typed = agent.astype(self._dtype)  # the actions as the space holds them
        if isinstance(amap, IdentityActionMap):
            u_h = typed.astype(float)
        elif isinstance(amap, AffineActionMap):  # all rows at once, as to_input computes
            u_h = np.asarray(amap.offset) + np.asarray(amap.scale) * typed.astype(float)
        else:
            u_h = np.array([amap.to_input(a) for a in typed], dtype=float)
        filt: Shield | CompiledFilter = (
            self.compiled_filter if self.compiled_filter is not None else self.shield)
        batch = filter_batch(filt, self._states, u_h)
        self.shield_calls += 1
        sent_actions = typed.reshape(n, *self._space.shape).copy()
        u_sent = np.array(batch.u, dtype=float)
        psi = np.array(batch.psi, dtype=float)
        certified = np.array(batch.certified, dtype=bool)
        # a kept u_H is the agent's own action, sent as it is; the others are mapped back
        # to actions and re-certified as the space holds them
        for k in np.flatnonzero(batch.modified | ~batch.certified):
            sent_actions[k], res = self._action(self._states[k], batch.row(int(k)), agent[k])
            u_sent[k], psi[k], certified[k] = res.u, res.psi, res.certified
        obs, rewards, terminations, truncations, infos = self.env.step(sent_actions)
        infos = dict(infos)
        infos["u_H"] = u_h
        infos["u"] = u_sent
        infos["shield_active"] = np.array(batch.modified, dtype=bool)
        infos["certified"] = certified
        infos["feasible"] = np.array(batch.feasible, dtype=bool)
        infos["psi"] = psi
        self._read_states(obs, infos)
        return obs, rewards, terminations, truncations, infos


def _result(result: ShieldResult, sent: FloatArray, values: FloatArray) -> ShieldResult:
    return ShieldResult(u=sent, u_nominal=result.u_nominal, modified=True,
                        certified=result.certified, feasible=result.feasible,
                        psi=float(values.min()), psi_values=values)

