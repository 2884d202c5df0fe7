"""PPO (stable-baselines3) on ``delayshield/UnicycleObstacle-v0`` with a delay of 2 steps.

Three agents learn on the same delayed environment (``DelayedActionWrapper``, tau = 2),
all with normalised float32 actions in ``[-1, 1]`` (``gymnasium.wrappers.RescaleAction``
on a ``dtype=np.float32`` env, which is what stable-baselines3 expects):

* ``unshielded``: observes the measured state ``x(t)``;
* ``prediction``: unshielded, observes the predicted state ``xhat(t + 2)``
  (``PredictionWrapper``): the same observation as the shielded agent, for fairness;
* ``shielded``: ``ShieldWrapper`` (the shield certifies in turn-rate units; the action
  rescaling sits inside it and is read off the stack).

Each is trained with ``DummyVecEnv`` and with ``SubprocVecEnv`` (the wrapped envs are built
in worker processes). The table reports the violating steps (``info["cost"] > 0``) during
training and in a deterministic evaluation, the shield's interventions, the mean evaluation
return, the training wall time and the wrapper's overhead per step (against the bare
``gym.make`` env, random actions).

stable-baselines3 is not a dependency of delayshield (it needs PyTorch). A CPU-only setup::

    python -m venv venv-sb3
    venv-sb3/bin/pip install torch --index-url https://download.pytorch.org/whl/cpu
    venv-sb3/bin/pip install stable-baselines3 "delayshield[gym]"
    venv-sb3/bin/python examples/sb3_ppo.py --timesteps 20000

(plain ``pip install torch`` on Linux fetches the multi-GB CUDA build.)
"""

from __future__ import annotations

import argparse
import functools
import time

import gymnasium as gym
import numpy as np
import stable_baselines3
import torch
from gymnasium.wrappers import RescaleAction
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import delayshield.gym as dsg

TAU = 2
KINDS = ("unshielded", "prediction", "shielded")


MAX_TURN_RATE = 5.0
"""rad/s: a robot's turn-rate limit. The env's default, pi/T = 62.8 rad/s, rescaled to
[-1, 1] makes PPO's initial exploration (std 1) spin the robot in place: it never reaches
the disc, and no comparison is possible."""
ALPHAS = (0.2, 0.2)
"""With the turn rate bounded, the paper's 0.5 l leaves states near the disc without a
permissive input (ShieldInfeasible); 0.2 l keeps every episode feasible."""


def make_env(kind: str, penalty: float = 0.0, max_turn_rate: float = MAX_TURN_RATE) -> gym.Env:
    """The delayed env with float32 actions in [-1, 1], shielded or not."""
    base = gym.make(dsg.ENV_ID, dtype=np.float32, max_turn_rate=max_turn_rate, alphas=ALPHAS)
    env = dsg.DelayedActionWrapper(base, TAU)
    env = RescaleAction(env, np.float32(-1.0), np.float32(1.0))
    if kind == "prediction":
        return dsg.PredictionWrapper(env)
    if kind == "shielded":
        return dsg.ShieldWrapper(env, delay=TAU, penalty=dsg.InterventionPenalty(penalty)
                                 if penalty > 0 else None)
    return env


class Counter(BaseCallback):
    """Violating steps and interventions over all training steps."""

    def __init__(self) -> None:
        super().__init__()
        self.violations = 0
        self.interventions = 0

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            self.violations += info.get("cost", 0.0) > 0
            self.interventions += bool(info.get("shield_active", False))
        return True


def evaluate(model: PPO, kind: str, episodes: int,
             max_turn_rate: float = MAX_TURN_RATE) -> tuple[int, int, float]:
    """(violating steps, interventions, mean return) of the deterministic policy."""
    env = make_env(kind, max_turn_rate=max_turn_rate)
    violations = interventions = 0
    returns = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=1000 + episode)
        total, done = 0.0, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, info = env.step(action)
            total += float(reward)
            violations += info["cost"] > 0
            interventions += bool(info.get("shield_active", False))
            done = terminated or truncated
        returns.append(total)
    return violations, interventions, float(np.mean(returns))


def overhead_us(kind: str, steps: int = 2000) -> float:
    """Microseconds per step above the bare ``gym.make`` env (random actions)."""

    def per_step(env: gym.Env) -> float:
        env.reset(seed=0)
        env.action_space.seed(0)
        actions = [env.action_space.sample() for _ in range(steps)]
        t0 = time.perf_counter()
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
        return (time.perf_counter() - t0) / steps

    bare = min(per_step(gym.make(dsg.ENV_ID, dtype=np.float32)) for _ in range(2))
    wrapped = min(per_step(make_env(kind)) for _ in range(2))
    return 1e6 * (wrapped - bare)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=20_000)
    parser.add_argument("--n-envs", type=int, default=4)
    parser.add_argument("--episodes", type=int, default=5, help="evaluation episodes")
    parser.add_argument("--vec", nargs="+", default=["dummy", "subproc"],
                        choices=["dummy", "subproc"])
    parser.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    parser.add_argument("--penalty", type=float, default=0.0,
                        help="intervention penalty of the shielded agent (indicator)")
    parser.add_argument("--max-turn-rate", type=float, default=MAX_TURN_RATE,
                        help="turn-rate bound of the env in rad/s (the action [-1, 1] maps "
                             "onto it)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"stable-baselines3 {stable_baselines3.__version__}, torch {torch.__version__}, "
          f"PPO, {args.timesteps} timesteps, {args.n_envs} envs, tau = {TAU}, "
          f"{args.episodes} evaluation episodes of 400 steps, |u| <= {args.max_turn_rate:g} "
          f"rad/s, alphas {ALPHAS}")
    header = (f"{'agent':<11} {'vec env':<8} {'train viol.':>11} {'train interv.':>13} "
              f"{'eval viol.':>10} {'eval interv.':>12} {'mean return':>11} "
              f"{'wall s':>7} {'overhead us/step':>16}")
    print(header)
    print("-" * len(header))
    overhead = {kind: overhead_us(kind) for kind in args.kinds}
    for kind in args.kinds:
        for vec in args.vec:
            factory = functools.partial(make_env, kind, args.penalty, args.max_turn_rate)
            vec_cls = DummyVecEnv if vec == "dummy" else SubprocVecEnv
            envs = make_vec_env(factory, n_envs=args.n_envs, seed=args.seed,
                                vec_env_cls=vec_cls)
            model = PPO("MlpPolicy", envs, n_steps=512, batch_size=128, seed=args.seed,
                        device="cpu", verbose=0)
            counter = Counter()
            t0 = time.perf_counter()
            model.learn(total_timesteps=args.timesteps, callback=counter)
            wall = time.perf_counter() - t0
            envs.close()
            viol, interv, ret = evaluate(model, kind, args.episodes, args.max_turn_rate)
            print(f"{kind:<11} {vec:<8} {counter.violations:>11} {counter.interventions:>13} "
                  f"{viol:>10} {interv:>12} {ret:>11.2f} {wall:>7.1f} {overhead[kind]:>16.1f}",
                  flush=True)


if __name__ == "__main__":
    main()
