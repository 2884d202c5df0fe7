"""Shielding N environments at once: one batched filter call per step (printed, never asserted).

Run: python bench/vector_env.py [--steps N] [--sizes 1 8 64]

For N sub-environments of ``delayshield/UnicycleObstacle-v0`` in a ``SyncVectorEnv``, driven
by an agent that steers at the disc (the shield acts in most steps), it times

* ``ShieldVectorWrapper``: the N actions filtered by one ``filter_batch`` call per step
  (the compiled filter's native batch where the installed package has
  ``CompiledFilter.filter_batch``, else the loop behind the same function);
* N ``ShieldWrapper``: a ``SyncVectorEnv`` of individually shielded environments;
* the bare vector env (no shield).

It prints env steps per second (N env steps per vector step; the best of ``--repeat``
runs, as the machine is shared) and the ratio of the two shielded forms, and which batch
path was used.
"""

from __future__ import annotations

import argparse
import os
import time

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
    return n * steps / (time.perf_counter() - t0), active / (n * steps)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=60, help="vector steps per measurement")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 8, 64])
    parser.add_argument("--repeat", type=int, default=3, help="runs per figure (best kept)")
    args = parser.parse_args()
    print(f"load average: {os.getloadavg()[0]:.2f} (1 min)")
    probe = dsg.ShieldVectorWrapper(gym.make_vec(dsg.ENV_ID, num_envs=1))
    native = hasattr(probe.compiled_filter, "filter_batch")
    print(f"backend: {probe.backend}; batch path: "
          f"{'native filter_batch' if native else 'loop behind filter_batch (no native batch)'}")
    print(f"{'N':>4}  {'bare env/s':>11}  {'vector wrapper env/s':>20}  "
          f"{'N ShieldWrappers env/s':>22}  {'ratio':>5}  {'active':>6}")
    rate(gym.make_vec(dsg.ENV_ID, num_envs=2), 5)  # warm-up (imports, first calls)
    for n in args.sizes:
        steps = args.steps

        def best(make, steps=steps):
            runs = [rate(make(), steps) for _ in range(args.repeat)]
            return max(r[0] for r in runs), runs[0][1]

        bare, _ = best(lambda n=n: gym.make_vec(dsg.ENV_ID, num_envs=n))
        batched, active = best(
            lambda n=n: dsg.ShieldVectorWrapper(gym.make_vec(dsg.ENV_ID, num_envs=n)))
        each, _ = best(lambda n=n: gym.vector.SyncVectorEnv(
            [lambda: dsg.ShieldWrapper(gym.make(dsg.ENV_ID)) for _ in range(n)]))
        print(f"{n:>4}  {bare:>11.0f}  {batched:>20.0f}  {each:>22.0f}  "
              f"{batched / each:>5.2f}  {100 * active:>5.1f}%")


if __name__ == "__main__":
    main()
