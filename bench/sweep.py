"""Shielded closed-loop steps per second for the unicycle study, one process.

Run: python bench/sweep.py [--rollouts N] [--loop-rollouts M]

Compares the vectorised batch rollouts (best of --repeats runs; one native call per time step
for all rollouts, experiments/batch.py) with the per-rollout loop (one simulate() call per
rollout), on the
configurations of the delay study (unicycle, 600 steps, initial states left of the
obstacle). Prints steps/s (wall clock) and steps per CPU-second (the target of issue 19:
compensated >= 2M, uncompensated within 2x of it) for each and the ratio; checks that both
give the same rows on the rollouts they share. Figures are printed, never asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

from delayshield.experiments.sweep import SweepConfig, run_rollouts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=2000)
    parser.add_argument("--loop-rollouts", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3,
                        help="vectorised runs per configuration; the fastest is reported")
    args = parser.parse_args()
    cfg = SweepConfig(name="bench", scenario="unicycle", steps=600, rollouts=args.rollouts,
                      low=(-6.0, -1.0, -0.5), high=(-3.0, 1.0, 0.5),
                      mode=("compensated", "uncompensated"), tau=(1, 3))
    x0 = cfg.initial_states()
    ids = list(range(args.rollouts))
    print(f"unicycle, 600 steps, {args.rollouts} rollouts vectorised, {args.loop_rollouts} "
          "in the per-rollout loop (one process)")
    for conf in cfg.configurations():
        run_rollouts(conf, x0[:2], ids[:2], 0)  # build and compile once (cached)
        t_batch = cpu_batch = float("inf")
        for _ in range(args.repeats):  # best of N: the machine is shared and noisy
            t0, c0 = time.perf_counter(), time.process_time()
            batch = run_rollouts(conf, x0, ids, 0, vectorise=True)
            t_batch = min(t_batch, time.perf_counter() - t0)
            cpu_batch = min(cpu_batch, time.process_time() - c0)
        steps_batch = sum(r["steps"] for r in batch)
        n_loop = args.loop_rollouts
        t0 = time.perf_counter()
        loop = run_rollouts(conf, x0[:n_loop], ids[:n_loop], 0, vectorise=False)
        t_loop = time.perf_counter() - t0
        steps_loop = sum(r["steps"] for r in loop)
        same = all(json.dumps(a, default=str) == json.dumps(b, default=str)
                   for a, b in zip(batch[:n_loop], loop, strict=True))
        active = sum(r["shield_active_fraction"] * r["steps"] for r in batch) / steps_batch
        rate_b, rate_l = steps_batch / t_batch, steps_loop / t_loop
        print(f"  {conf.mode:<13} tau={conf.tau}: vectorised {rate_b:12,.0f} steps/s, "
              f"{steps_batch / cpu_batch:12,.0f} steps per CPU-second "
              f"({steps_batch} steps, {t_batch:.2f} s, shield active {active:.1%}); "
              f"loop {rate_l:10,.0f} steps/s; ratio {rate_b / rate_l:5.1f}x; "
              f"same rows: {same}")


if __name__ == "__main__":
    main()
