"""Tutorial "From a Gymnasium env to a shield": a cart, a wall, a delay.

The page is docs/tutorial_gym.rst.
"""

# --- 1. the environment a user already has --------------------------------------------
import gymnasium as gym
import numpy as np
from gymnasium import spaces

T = 0.1      # sampling period [s]
A_MAX = 2.0  # force limit (per unit mass) [m/s^2]
WALL = 1.0   # the wall [m]: the cart must stay at p <= WALL
GOAL = 1.5   # where the (careless) task wants the cart: behind the wall


class CartEnv(gym.Env):
    """A cart on a rail: state (position p, speed v), action a bounded acceleration."""

    def __init__(self):
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)
        self.action_space = spaces.Box(-A_MAX, A_MAX, shape=(1,), dtype=np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = np.array([self.np_random.uniform(-2.0, -1.0), 0.0])
        return self.state.copy(), {}

    def step(self, action):
        p, v = self.state
        a = float(np.clip(action[0], -A_MAX, A_MAX))
        self.state = np.array([p + T * v, v + T * a])
        reward = -abs(GOAL - self.state[0])
        info = {"crashed": bool(self.state[0] > WALL)}
        return self.state.copy(), reward, False, False, info


def make_env():
    return gym.wrappers.TimeLimit(CartEnv(), max_episode_steps=150)


# --- 2. the model f and the barrier h -------------------------------------------------
import delayshield as ds  # noqa: E402
import delayshield.gym as dsg  # noqa: E402

system = ds.DiscreteSystem(lambda x, u: [x[0] + T * x[1], x[1] + T * u[0]],
                           n_x=2, n_u=1, input_bounds=(-A_MAX, A_MAX), name="cart")

# The input reaches the position two steps later: h = WALL - p has relative degree 2.
print("relative degree:", ds.relative_degree(system, WALL - system.x_sym[0]))

# --- 3. the alphas, checked -----------------------------------------------------------
from delayshield.validity import check_barrier  # noqa: E402

# A first guess, alpha_j(l) = 0.2 l, leaves states of C_hat where the force limit
# cannot stop the cart in time (no permissive input): the check finds them.
first = ds.HighOrderCBF(system, lambda x: WALL - x[0],
                        alphas=[ds.Linear(0.2), ds.Linear(0.2)])
region = ([-3.0, -3.0], [WALL, 3.0])  # positions and speeds the cart may have
check = check_barrier(system, first, region, samples=1000, grid_points=201, T=T)
print(f"alphas 0.2, 0.2:  no permissive input at {check.empty} of {check.in_c_hat} "
      "states")

# A slower first alpha shrinks C_hat to the states from which braking in time is possible.
barrier = ds.HighOrderCBF(system, lambda x: WALL - x[0],
                          alphas=[ds.Linear(0.05), ds.Linear(0.2)])
check = check_barrier(system, barrier, region, samples=1000, grid_points=201, T=T)
print(f"alphas 0.05, 0.2: no permissive input at {check.empty} of {check.in_c_hat} "
      "states")


# --- 4. a policy, with and without the shield, under a delay --------------------------
def make_policy(seed):
    """Drive to GOAL (a PD law) with exploration noise: it happily crosses the wall."""
    rng = np.random.default_rng(seed)

    def policy(obs):
        p, v = obs
        a = 3.0 * (GOAL - p) - 2.0 * v + rng.normal(0.0, 1.0)
        return np.clip([a], -A_MAX, A_MAX)

    return policy


def run(env, episodes=5, seed=0):
    """Episodes with at least one step behind the wall, and steps behind the wall."""
    policy = make_policy(seed)
    bad_episodes = bad_steps = interventions = 0
    for episode in range(episodes):
        obs, info = env.reset(seed=seed + episode)
        crashed = 0
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(policy(obs))
            crashed += info["crashed"]
            interventions += info.get("shield_active", False)
            done = terminated or truncated
        bad_episodes += crashed > 0
        bad_steps += crashed
    return bad_episodes, bad_steps, interventions


tau = 5  # the policy's computation delay, in sampling periods (0.5 s)
plain = dsg.DelayedActionWrapper(make_env(), tau)
shielded = dsg.ShieldWrapper(dsg.DelayedActionWrapper(make_env(), tau),
                             barrier=barrier, system=system, delay=tau, backend="python")
for name, env in (("no shield", plain), ("shield", shielded)):
    episodes, steps, active = run(env)
    print(f"{name:9s}  tau = {tau}: violating episodes {episodes} / 5, steps behind the "
          f"wall {steps}, shield interventions {active}")

# --- 5. the delay must be the one the env has -----------------------------------------
try:
    dsg.ShieldWrapper(dsg.DelayedActionWrapper(make_env(), tau), barrier=barrier,
                         system=system, delay=0)
except ds.InvalidInputError as err:
    print("a shield that ignores the delay is refused:", type(err).__name__)

# Without the wrappers' check, a shield that ignores the delay acts at the stale state
# x(t) instead of the predicted xhat(t + tau): SafeController's "uncompensated" mode does
# that (best effort where no permissive input is left, instead of stopping).
for mode in ("compensated", "uncompensated"):
    ctrl = ds.SafeController(system, barrier, make_policy(0), delay=tau, mode=mode,
                             shield=ds.Shield(barrier, on_infeasible="best_effort"),
                             backend="python")
    traj = ds.simulate(system, ctrl, x0=[-1.5, 0.0], steps=150, delay=tau)
    behind = int(np.sum(traj.states[:, 0] > WALL))
    print(f"{mode:13s} shield: steps behind the wall {behind}, "
          f"max position {traj.states[:, 0].max():.3f}")
