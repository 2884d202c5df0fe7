"""Models from data on Gymnasium's Pendulum-v1: raw observations, no hand filtering.

Pendulum-v1 ships with Gymnasium (no download). Its observation is ``(cos th, sin th,
thdot)`` in float32, with ``th = 0`` upright; the state we log is ``(atan2(sin, cos),
thdot)``, an angle that wraps at +-pi, and the env clips ``|thdot| <= 8``. Both wreck a
plain least-squares fit (w = 5.8 with the wraps, 0.5 with the clip); ``identify(...,
periodic=[0], exclude="auto")`` takes differences of ``th`` on the circle, leaves the
clipped transitions out (and says so) and returns the exact model up to float32 rounding.

The task: swing the pendulum up with an energy pump (``u = 2 sign(thdot)``) while it must
stay 60 degrees or more away from the upright (``cos th <= 0.5``). The barrier bounds the
energy ``E = thdot^2 / 2 + 15 cos th`` by that of the pendulum at rest at 60 degrees,
``h = 7.5 - E`` (relative degree 1: ``thdot`` feels the torque at once), so the shield
brakes on the way up. The torque reaches the env ``TAU = 2`` steps late; the controller
predicts over the buffered torques with the identified model.
"""

import collections
import sys

import numpy as np

try:
    import gymnasium as gym
except ImportError as exc:  # pragma: no cover - depends on the installed extras
    sys.exit(f"this example needs Gymnasium ({exc.name} is missing): "
             'pip install -e ".[gym]"')

import delayshield as ds
from delayshield.identify import collect_transitions, identify

TAU, EPISODES = 2, 5
env = gym.make("Pendulum-v1")


def to_state(obs):
    return [np.arctan2(obs[1], obs[0]), obs[2]]


# ------------------------------------------------------------------ identification
train = collect_transitions(env, episodes=40, seed=0, observation_to_state=to_state)
model = identify(train, periodic=[0], exclude="auto", input_bounds=(-2.0, 2.0))
print(model.report())

# ------------------------------------------------------------------ shield
barrier = ds.HighOrderCBF(model.system, lambda x: 7.5 - 0.5 * x[1] ** 2 - 15 * np.cos(x[0]),
                          [0.2], name="energy")
margin = model.robust_margin(barrier, TAU, ([-np.pi, -8.0], [np.pi, 8.0]))
print(f"robust margin at tau = {TAU}: {margin.delta:.3g}")


def pump(x):
    return [2.0 if x[1] >= 0 else -2.0]


def run(controller, seed):
    obs, _ = env.reset(seed=seed)
    queue = collections.deque(controller.reset(to_state(obs)))
    violations = interventions = 0
    for _ in range(200):
        step = controller.step(to_state(obs))
        interventions += bool(step.modified)
        queue.append(step.u)
        obs, *_ = env.step(queue.popleft().astype(np.float32))
        violations += bool(obs[0] > 0.5)
    return violations, interventions


shield = ds.Shield(barrier, margin=margin.delta)
controllers = {
    "energy pump, no shield": ds.UnshieldedController(model.system, barrier, pump, delay=TAU),
    "energy pump + shield": ds.SafeController(model.system, barrier, pump, delay=TAU,
                                              shield=shield, trace_nominal=False),
}
print(f"\n{EPISODES} episodes of 200 steps, tau = {TAU}, constraint cos(th) <= 0.5")
for label, controller in controllers.items():
    v, i = np.sum([run(controller, seed=100 + k) for k in range(EPISODES)], axis=0)
    print(f"{label:<24} violating steps {v:>4d}   interventions {i:>4d}")
