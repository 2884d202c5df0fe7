"""Shield a random policy on a kinematic bicycle with three obstacles and input bounds.

The "learned policy" here is uniform noise over the input box (acceleration, steering
angle); each input takes tau = 2 steps to compute. The shield enforces all three obstacle
barriers at the predicted state; the same policy without the shield hits an obstacle.

Run: python examples/bicycle_random_policy.py
"""

import numpy as np

import delayshield as ds
from delayshield.systems import bicycle

scenario = bicycle.make_scenario()
system, barriers = scenario.system, scenario.barriers
rng = np.random.default_rng(0)


def policy(x):
    # ignores the state: a stand-in for an untrained RL agent
    return rng.uniform(system.lower_bounds, system.upper_bounds)


tau = 2
x0 = np.array([-4.6, 0.05, 0.0, 1.2])  # heading at the first obstacle
shield = ds.Shield(barriers, on_infeasible="best_effort")
controller = ds.SafeController(system, barriers, policy, delay=tau, shield=shield)
traj = ds.simulate(system, controller, x0, steps=200, delay=tau)
active = int(traj.shield_active.sum())
print(f"shielded:   min h = {traj.min_h:+.4f}, shield active on {active} "
      f"of {traj.steps} steps, all certified: {bool(traj.certified.all())}, "
      f"backend: {controller.backend}")

unshielded = ds.UnshieldedController(system, barriers, policy, delay=tau)
raw = ds.simulate(system, unshielded, x0, steps=200, delay=tau)
print(f"unshielded: min h = {raw.min_h:+.4f} "
      f"(first unsafe step: {raw.first_unsafe_step})")
assert traj.is_safe and raw.first_unsafe_step is not None
