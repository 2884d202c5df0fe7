"""Cost of the Gymnasium wrappers and of finite action sets (printed, never asserted).

Run: python bench/gym_overhead.py [--steps N]

1. Steps per second of ``delayshield/UnicycleObstacle-v0`` through ``gym.make`` alone, with
   ``DelayedActionWrapper(tau=2)``, and with ``ShieldWrapper`` (tau = 0 and 2, Box and
   Discrete actions; a float32 RescaleAction inside the shield with a penalty;
   PredictionWrapper), driven by an agent that steers at the disc, so the shield acts often.
2. One finite-set shield call (``Shield(actions=...)``: psi_r of all N candidates in one
   vectorised CasADi call) against N separate psi_r evaluations, for N = 9 ... 1001.
"""

from __future__ import annotations

import argparse
import math
import time

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import RescaleAction

import delayshield as ds
import delayshield.gym as dsg
from delayshield.systems import unicycle

LIMIT = math.pi / 0.05


def physical(**kwargs):
    """The env with the turn rate as its action (float64 unless asked), as measured before
    the normalised float32 default."""
    return gym.make(dsg.ENV_ID, **{"action_space": "physical", "dtype": np.float64, **kwargs})


def steer_at_disc(obs: np.ndarray) -> np.ndarray:
    bearing = math.atan2(-obs[1], -obs[0])
    error = math.atan2(math.sin(bearing - obs[2]), math.cos(bearing - obs[2]))
    return np.array([np.clip(4.0 * error, -math.pi / 0.05, math.pi / 0.05)])


def rate(env: gym.Env, steps: int, discrete: np.ndarray | None = None) -> tuple[float, float]:
    """(steps per second, fraction of shield-active steps) over ``steps`` steps."""
    obs, _ = env.reset(seed=0)
    active = 0
    t0 = time.perf_counter()
    for _ in range(steps):
        action = steer_at_disc(obs).astype(env.action_space.dtype) if discrete is None else None
        if discrete is not None:
            action = int(np.argmin(np.abs(discrete - steer_at_disc(obs)[0])))
        obs, _, terminated, truncated, info = env.step(action)
        active += bool(info.get("shield_active", False))
        if terminated or truncated:
            obs, _ = env.reset()
    return steps / (time.perf_counter() - t0), active / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    args = parser.parse_args()

    print(f"1. environment steps per second ({args.steps} steps each, best of 3)")
    turn_rates = dsg.UnicycleObstacleEnv(n_actions=25, dtype=np.float64).action_inputs[:, 0]
    cases = {
        "gym.make only": lambda: physical(),
        "DelayedActionWrapper(tau=2)": lambda: dsg.DelayedActionWrapper(physical(), 2),
        "ShieldWrapper, tau=0": lambda: dsg.ShieldWrapper(physical()),
        "ShieldWrapper, tau=2": lambda: dsg.ShieldWrapper(
            dsg.DelayedActionWrapper(physical(), 2), delay=2),
        "ShieldWrapper(RescaleAction), f32, tau=2": lambda: dsg.ShieldWrapper(
            RescaleAction(dsg.DelayedActionWrapper(physical(dtype=np.float32), 2),
                          np.float32(-LIMIT), np.float32(LIMIT)), delay=2,
            penalty=dsg.InterventionPenalty(0.1)),
        "PredictionWrapper, tau=2": lambda: dsg.PredictionWrapper(
            dsg.DelayedActionWrapper(physical(), 2)),
        "ShieldWrapper, tau=2, Discrete(25)": lambda: dsg.ShieldWrapper(
            dsg.DelayedActionWrapper(physical(n_actions=25), 2, initial_action=12),
            delay=2),
    }
    base = None
    for name, make in cases.items():
        discrete = turn_rates if "Discrete" in name else None
        results = [rate(make(), args.steps, discrete) for _ in range(3)]
        best, active = max(r[0] for r in results), results[0][1]
        base = base or best
        print(f"   {name:<42} {best:>9,.0f} steps/s  {1e6 / best:6.1f} us/step  "
              f"x{base / best:4.1f} of gym.make  shield active {100 * active:4.1f} %")

    print("2. finite-set shield: one vectorised call vs N scalar evaluations (median)")
    system = unicycle.make_system()
    barrier = unicycle.make_barrier(system)
    x = np.array([-1.2, 0.0, 0.0])  # heading at the disc: u_H = 0 is not permissive
    for n in (9, 25, 101, 1001):
        shield = ds.Shield(barrier, actions=np.linspace(-60, 60, n))
        loop_shield = ds.Shield(barrier)
        vec, loop = [], []
        for _ in range(200):
            t0 = time.perf_counter()
            shield.filter(x, [0.0])
            vec.append(time.perf_counter() - t0)
        for _ in range(max(3, 2000 // n)):
            t0 = time.perf_counter()
            vals = [loop_shield.psi(x, [a]) for a in shield.actions[:, 0]]
            int(np.argmax(vals))
            loop.append(time.perf_counter() - t0)
        v, lp = float(np.median(vec)) * 1e6, float(np.median(loop)) * 1e6
        print(f"   N = {n:>4}: filter {v:8.1f} us   loop of psi_r {lp:9.1f} us   x{lp / v:5.1f}")


if __name__ == "__main__":
    main()
