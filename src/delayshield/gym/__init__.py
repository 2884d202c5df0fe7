"""Gymnasium integration (extra ``gym``): shield any agent, create computation delays.

* :class:`ShieldWrapper` filters an agent's actions through a :class:`~delayshield.Shield`
  on an environment whose model is known; with ``delay > 0`` it runs the paper's delay
  compensation: the agent observes the predicted state ``xhat(t + tau)`` (eq. 18) and the
  shield acts at that state (eqs. 20-21).
* :class:`DelayedActionWrapper` makes any environment apply each action ``tau`` steps
  late: the computation-delay setting of the paper, for benchmarking.
* :class:`PredictionWrapper` gives an unshielded agent the same observation
  ``xhat(t + tau)`` as a shielded one (a fair baseline).
* :class:`AffineActionMap` (and ``RescaleAction``/``ClipAction`` in the stack, read
  automatically) map the agent's actions to the system inputs the shield certifies.
* ``delayshield/UnicycleObstacle-v0`` (:class:`UnicycleObstacleEnv`): the paper's unicycle
  (eq. 22) that should reach the x-axis without entering the unit disc.

Importing this module registers the environment id::

    import gymnasium as gym
    import delayshield.gym  # noqa: F401  (registers delayshield/UnicycleObstacle-v0)

    env = gym.make("delayshield/UnicycleObstacle-v0")

or, without the import, ``gym.make("delayshield.gym:delayshield/UnicycleObstacle-v0")``.
"""

from __future__ import annotations

try:
    import gymnasium
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        "delayshield.gym needs Gymnasium: pip install -e '.[gym]' (from the repository)"
    ) from exc

from .action_maps import ActionMap, AffineActionMap, IdentityActionMap, action_map_of
from .envs import UnicycleObstacleEnv
from .vector import ShieldVectorWrapper, filter_batch
from .wrappers import DelayedActionWrapper, InterventionPenalty, PredictionWrapper, ShieldWrapper

__all__ = [
    "ENV_ID",
    "ActionMap",
    "AffineActionMap",
    "DelayedActionWrapper",
    "IdentityActionMap",
    "InterventionPenalty",
    "PredictionWrapper",
    "ShieldVectorWrapper",
    "ShieldWrapper",
    "UnicycleObstacleEnv",
    "action_map_of",
    "filter_batch",
]

ENV_ID = "delayshield/UnicycleObstacle-v0"
"""The registered id of :class:`UnicycleObstacleEnv` (400 steps per episode)."""

if ENV_ID not in gymnasium.registry:
    gymnasium.register(
        id=ENV_ID,
        entry_point="delayshield.gym.envs:UnicycleObstacleEnv",
        max_episode_steps=400,
    )
