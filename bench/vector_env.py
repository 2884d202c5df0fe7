"""Shielding N environments at once: batched native calls per step (printed, never asserted).

Run: python bench/vector_env.py [--steps N] [--sizes 1 8 64] [--delays 0 3]

For N sub-environments of ``delayshield/UnicycleObstacle-v0`` in a ``SyncVectorEnv`` (with
a delay ``tau > 0`` each applies its actions ``tau`` steps late: ``DelayedActionWrapper``),
driven by an agent that steers at the disc (the shield acts in most steps), it times

* ``ShieldVectorWrapper``: per step one batched filter call at the N (predicted) states
  and, with a delay, one batched prediction ``xhat(t + tau)`` (``ds_filter_batch`` and
  ``ds_predict_batch`` of one native library);
* N ``ShieldWrapper`` (``delay=tau``): a ``SyncVectorEnv`` of individually shielded
  environments, one filter and one prediction call per environment and step;
* the bare vector env (no shield; with its delayed layers).

It prints the machine's load (``uptime``), env steps per second (N env steps per vector
step; the best of ``--repeat`` runs, as the machine is shared), the ratio of the two
shielded forms, and the fraction of shield-active env steps. Episodes are 400 steps, so a
measurement of ``--steps`` < 400 has no episode start after the first.
"""

from __future__ import annotations

import argparse
import functools
import os
import subprocess
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np

import delayshield.gym as dsg


def steer(obs: np.ndarray) -> np.ndarray:
    heading = np.arctan2(-obs[:, 1], -obs[:, 0])
    err = np.angle(np.exp(1j * (heading - obs[:, 2])))
    return np.clip(4.0 * err / np.pi, -1, 1).astype(np.float32).reshape(-1, 1)


def rate(envs: gym.vector.VectorEnv, steps: int) -> tuple[float, float]:
    """(env steps per second, fraction of shield-active env steps)."""
    obs, _ = envs.reset(seed=0, options={"x0": [-1.3, 0.05, 0.0]})   # next to the disc
    n, active = envs.num_envs, 0
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(steps):
        noise = rng.uniform(-0.2, 0.2, (n, 1)).astype(np.float32)
        obs, _, _, _, infos = envs.step(np.clip(steer(obs) + noise, -1, 1))
        if "shield_active" in infos:
            active += int(np.asarray(infos["shield_active"]).sum())
    seconds = time.perf_counter() - t0
    envs.close()
    return n * steps / seconds, active / (n * steps)


def delayed(tau: int) -> list[Callable[[gym.Env], gym.Env]]:
    """The sub-environments' wrappers: actions applied tau steps late."""
    return [lambda e: dsg.DelayedActionWrapper(e, tau)] if tau else []


def single(tau: int) -> gym.Env:
    """One shielded environment (applying its actions tau steps late)."""
    env = gym.make(dsg.ENV_ID)
    env = dsg.DelayedActionWrapper(env, tau) if tau else env
    return dsg.ShieldWrapper(env, delay=tau)


def load() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, check=True
                              ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "load average: {:.2f}, {:.2f}, {:.2f}".format(*os.getloadavg())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=60, help="vector steps per measurement")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 8, 64])
    parser.add_argument("--delays", type=int, nargs="+", default=[0, 3],
                        help="computation delays tau (steps)")
    parser.add_argument("--repeat", type=int, default=3, help="runs per figure (best kept)")
    args = parser.parse_args()
    print(f"uptime: {load()}")
    probe = dsg.ShieldVectorWrapper(gym.make_vec(dsg.ENV_ID, num_envs=1))
    print(f"backend: {probe.backend} (native batch calls: {probe.native is not None})")
    rate(gym.make_vec(dsg.ENV_ID, num_envs=2), 5)  # warm-up (imports, first calls)
    for tau in args.delays:
        # build (or load) this delay's libraries before timing
        rate(dsg.ShieldVectorWrapper(gym.make_vec(dsg.ENV_ID, num_envs=1,
                                                  wrappers=delayed(tau)), delay=tau), 2)
        rate(gym.vector.SyncVectorEnv([functools.partial(single, tau)]), 2)
        print(f"\ntau = {tau}")
        print(f"{'N':>4}  {'bare env/s':>11}  {'vector wrapper env/s':>20}  "
              f"{'N ShieldWrappers env/s':>22}  {'ratio':>5}  {'active':>6}")
        for n in args.sizes:
            steps = args.steps

            def best(make: Callable[[], gym.vector.VectorEnv],
                     steps: int = steps) -> tuple[float, float]:
                runs = [rate(make(), steps) for _ in range(args.repeat)]
                return max(r[0] for r in runs), runs[0][1]

            bare, _ = best(lambda n=n, tau=tau: gym.make_vec(dsg.ENV_ID, num_envs=n,
                                                            wrappers=delayed(tau)))
            batched, active = best(lambda n=n, tau=tau: dsg.ShieldVectorWrapper(
                gym.make_vec(dsg.ENV_ID, num_envs=n, wrappers=delayed(tau)), delay=tau))
            each, _ = best(lambda n=n, tau=tau: gym.vector.SyncVectorEnv(
                [functools.partial(single, tau)] * n))
            print(f"{n:>4}  {bare:>11.0f}  {batched:>20.0f}  {each:>22.0f}  "
                  f"{batched / each:>5.2f}  {100 * active:>5.1f}%")
    print(f"\nuptime: {load()}")


if __name__ == "__main__":
    main()
