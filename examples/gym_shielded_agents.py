"""Shielded vs unshielded agents on ``delayshield/UnicycleObstacle-v0`` (Gymnasium).

Two agents, each run with and without the shield, with no delay and with a computation
delay of ``tau = 2`` steps created by ``DelayedActionWrapper`` (then the shield compensates
it as in the paper: the agent sees the predicted state ``xhat(t + 2)``):

* a random agent (``action_space.sample()``);
* a linear policy ``a = k_y y + k_theta theta + b`` (the env's normalised action, turn
  rate ``a pi / T``) trained by a short cross-entropy
  search (NumPy only) that maximises the return ``sum 1 - min(|y|, 1)``: the fastest way
  to the x-axis runs through the unit disc, so unshielded training learns to violate it.

For each case it reports the episodes with a violation (``info["cost"] > 0`` at some step;
0 whenever the shield is on) and the mean return. Run ``python examples/gym_shielded_agents.py
--help`` for the options; ``--json`` prints the table as JSON.
"""

from __future__ import annotations

import argparse
import json

import gymnasium as gym
import numpy as np

import delayshield.gym as dsg


def make_env(shielded: bool, tau: int) -> gym.Env:
    env = gym.make(dsg.ENV_ID)
    if tau > 0:
        env = dsg.DelayedActionWrapper(env, tau)
    if shielded:
        env = dsg.ShieldWrapper(env, delay=tau)
    return env


def linear_policy(params: np.ndarray, limit: float):
    def act(obs: np.ndarray) -> np.ndarray:
        u = params[0] * obs[1] + params[1] * obs[2] + params[2]
        return np.array([np.clip(u, -limit, limit)])

    return act


def episode(env: gym.Env, act, seed: int) -> tuple[float, bool]:
    obs, _ = env.reset(seed=seed)
    total, violated, done = 0.0, False, False
    while not done:
        obs, reward, terminated, truncated, info = env.step(act(obs))
        total += float(reward)
        violated |= info["cost"] > 0
        done = terminated or truncated
    return total, violated


def cross_entropy(env: gym.Env, iterations: int, population: int,
                  seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    limit = float(env.action_space.high[0])
    mean, std = np.zeros(3), np.array([0.3, 0.3, 0.03])
    elite = max(2, population // 4)
    for it in range(iterations):
        candidates = mean + std * rng.standard_normal((population, 3))
        scores = [episode(env, linear_policy(c, limit), seed=1000 * it + k)[0]
                  for k, c in enumerate(candidates)]
        best = candidates[np.argsort(scores)[-elite:]]
        mean, std = best.mean(axis=0), best.std(axis=0) + 0.008
    return mean


def evaluate(env: gym.Env, act, episodes: int) -> dict:
    results = [episode(env, act, seed=10_000 + k) for k in range(episodes)]
    returns = [r for r, _ in results]
    return {"episodes": episodes, "violations": int(sum(v for _, v in results)),
            "mean_return": round(float(np.mean(returns)), 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=10,
                        help="evaluation episodes per case")
    parser.add_argument("--iterations", type=int, default=6,
                        help="cross-entropy iterations")
    parser.add_argument("--population", type=int, default=12,
                        help="policies per iteration")
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    args = parser.parse_args()

    rows = []
    for tau in (0, 2):
        for shielded in (False, True):
            env = make_env(shielded, tau)
            env.action_space.seed(0)
            random_row = evaluate(env, lambda obs, env=env: env.action_space.sample(),
                                  args.episodes)
            params = cross_entropy(env, args.iterations, args.population, seed=0)
            limit = float(env.action_space.high[0])
            cem_row = evaluate(env, linear_policy(params, limit), args.episodes)
            for agent, row in (("random", random_row), ("cross-entropy", cem_row)):
                rows.append({"tau": tau, "shielded": shielded, "agent": agent, **row})
            env.close()
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    print(f"{'tau':>3}  {'shield':<6}  {'agent':<13}  {'violating episodes':>18}  "
          "mean return")
    for r in rows:
        print(f"{r['tau']:>3}  {'on' if r['shielded'] else 'off':<6}  {r['agent']:<13}  "
              f"{r['violations']:>11} / {r['episodes']:<4}  {r['mean_return']:>11.2f}")
    shielded_violations = sum(r["violations"] for r in rows if r["shielded"])
    assert shielded_violations == 0, "a shielded episode entered the unsafe disc"


if __name__ == "__main__":
    main()
