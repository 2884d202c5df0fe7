"""Models from data on MuJoCo's Reacher-v5: a joint limit's contacts left out of the fit.

Needs the ``mujoco`` extra: ``pip install -e ".[mujoco]"``. The state we log from
the 10-dim observation is ``(q1, q2, q1dot, q2dot)``, with the joint angles from
``atan2(sin, cos)``: ``q1`` wraps at +-pi and the elbow ``q2`` stops at MuJoCo's joint
limit +-3 rad, where the contact reverses its velocity. ``identify(..., periodic=[0, 1],
exclude="auto")`` takes the angles' differences on the circle and leaves the contacts
out as jumps (w = 16 with them). ``mask`` keeps the torques out of the angles' rows (the
integrator's direct effect goes into w), so barriers on ``q2`` have relative degree 2.

The task: random torques (an exploring agent) while the elbow must stay within
``|q2| <= 2`` rad, away from the hard limit where the model does not hold. The torques
reach the env ``TAU = 2`` steps late. Runs in about 20 s.
"""

import collections
import sys

import numpy as np

try:
    import gymnasium as gym
    import mujoco  # noqa: F401  (gymnasium's MuJoCo envs need it)
except ImportError as exc:  # pragma: no cover - depends on the installed extras
    sys.exit(f"this example needs Gymnasium with MuJoCo ({exc.name} is missing): "
             'pip install -e ".[mujoco]"')

import delayshield as ds
from delayshield.identify import collect_transitions, identify

TAU, Q2_MAX, EPISODES, STEPS = 2, 2.0, 10, 50
env = gym.make("Reacher-v5")


def to_state(obs):
    return [np.arctan2(obs[2], obs[0]), np.arctan2(obs[3], obs[1]), obs[6], obs[7]]


# ------------------------------------------------------------------ identification
train = collect_transitions(env, episodes=200, seed=0, observation_to_state=to_state)
validation = collect_transitions(env, episodes=50, seed=1, observation_to_state=to_state)
mask = np.ones((4, 9), dtype=bool)          # features sin q1, cos q1, sin q2, cos q2,
mask[:2, 6:8] = False                       # q1dot, q2dot, u1, u2, 1: no torque in q1, q2
model = identify(train, validation=validation, periodic=[0, 1], exclude="auto", mask=mask,
                 input_bounds=(-1.0, 1.0))
print(model.report())

# ------------------------------------------------------------------ shield
barriers = [ds.HighOrderCBF(model.system, lambda x: Q2_MAX - x[1], [0.3, 0.3], name="up"),
            ds.HighOrderCBF(model.system, lambda x: Q2_MAX + x[1], [0.3, 0.3], name="down")]
region = ([-np.pi, -2.1, -20.0, -20.0], [np.pi, 2.1, 20.0, 20.0])
margin = model.robust_margin(barriers, TAU, region)
print(f"robust margin at tau = {TAU}: {margin.delta:.3g}")
rng = np.random.default_rng(5)


def explore(x):
    return rng.uniform(-1.0, 1.0, size=2)


def run(controller, seed):
    obs, _ = env.reset(seed=seed)
    queue = collections.deque(controller.reset(to_state(obs)))
    violations = interventions = 0
    for _ in range(STEPS):
        step = controller.step(to_state(obs))
        interventions += bool(step.modified)
        queue.append(step.u)
        obs, *_ = env.step(queue.popleft().astype(np.float32))
        violations += bool(abs(to_state(obs)[1]) > Q2_MAX)
    return violations, interventions


shield = ds.Shield(barriers, margin=margin.delta)
controllers = {
    "random torques, no shield": ds.UnshieldedController(model.system, barriers, explore,
                                                         delay=TAU),
    "random torques + shield": ds.SafeController(model.system, barriers, explore, delay=TAU,
                                                 shield=shield, trace_nominal=False),
}
print(f"\n{EPISODES} episodes of {STEPS} steps, tau = {TAU}, constraint |q2| <= {Q2_MAX}")
for label, controller in controllers.items():
    v, i = np.sum([run(controller, seed=100 + k) for k in range(EPISODES)], axis=0)
    print(f"{label:<27} violating steps {v:>4d}   interventions {i:>4d}")
