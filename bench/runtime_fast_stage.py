"""Latency of the runtime's fast stage per step (printed, never asserted).

Run: python bench/runtime_fast_stage.py [--rollouts N] [--real-steps N]

The fast stage is what must finish within one period at every instant: collect the
proposals that arrived, predict ``xhat(k + tau_s)`` (eq. 18), pick the proposal, filter it
with the compiled shield, commit. The backup chain runs after the commit (it is needed from
the next slot on) and is timed separately. Target: p99 <= 50 us per step from Python.

Part 1 runs the paper's unicycle on the virtual clock (a nominal with jittery compute
times, tau_h = 2); part 2 times one bare compiled filter call back to back and after a
pause of 1 and 10 ms (on a virtual machine the first call after a pause can be 20x slower:
that is the machine, not the runtime); part 3 a short real-clock run (T = 10 ms, thread
executor), whose fast stage pays that wake-up cost at every instant.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from delayshield.runtime import LogNormal, Runtime, RuntimeConfig, SimulatedPlant
from delayshield.systems import unicycle

TARGET_P99_US = 50.0


def _report(name: str, us: np.ndarray) -> None:
    q = np.quantile(us, [0.5, 0.9, 0.99])
    print(f"  {name:<28} n={us.size:6d}  p50 {q[0]:6.1f}  p90 {q[1]:6.1f}  p99 {q[2]:6.1f}  "
          f"max {us.max():8.1f} us")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=5)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--real-steps", type=int, default=300)
    args = parser.parse_args()

    system = unicycle.make_system()
    barrier = unicycle.make_barrier(system)
    fast, chain, active = [], [], []
    cfg = RuntimeConfig(period=0.05, nominal_delay=2, workers=2, executor="simulated",
                        nominal_compute_time=LogNormal(0.05, 0.5))
    rt = Runtime(system, barrier, unicycle.nominal, cfg, fallback=unicycle.nominal)
    print(f"compiled filter: {rt.compiled is not None}")
    for seed in range(args.rollouts):
        rt.config = RuntimeConfig(**{**cfg.__dict__, "seed": seed})
        tel = rt.run(SimulatedPlant(system, unicycle.X0), args.steps)
        fast.append(tel.fast_latency[1:] * 1e6)  # the first step warms the caches
        chain.append(tel.chain_latency[1:] * 1e6)
        active.append(tel.fast_latency[1:][tel.shield_active[1:]] * 1e6)
    print("virtual clock, unicycle, tau_s = 1, tau_h = 2 (per step):")
    _report("fast stage (all steps)", np.concatenate(fast))
    _report("fast stage (shield active)", np.concatenate(active))
    _report("backup chain (after commit)", np.concatenate(chain))
    p99 = float(np.quantile(np.concatenate(fast), 0.99))
    print(f"  p99 / target ({TARGET_P99_US:.0f} us): {p99 / TARGET_P99_US:.2f}")

    # what the machine does to any short call after a pause of one period
    x, u = unicycle.X0.copy(), np.array([0.1])
    filt = rt.filter
    for label, pause in (("back to back", 0.0), ("after 1 ms", 1e-3), ("after 10 ms", 1e-2)):
        us = []
        for _ in range(300):
            if pause:
                time.sleep(pause)
            t = time.perf_counter()
            filt(x, u)
            us.append((time.perf_counter() - t) * 1e6)
        _report(f"one filter call, {label}", np.array(us))

    real = RuntimeConfig(period=0.01, nominal_delay=2, workers=2, executor="thread")
    tel = Runtime(system, barrier, unicycle.nominal, real).run(
        SimulatedPlant(system, unicycle.X0), args.real_steps)
    print(f"real clock, T = 10 ms, thread executor, {tel.steps} steps:")
    _report("fast stage", tel.fast_latency[1:] * 1e6)
    _report("wake-up lateness", tel.lateness * 1e6)
    s = tel.summary()
    print(f"  safe {s['safe']}, uncertified {s['uncertified_steps']}, deadline misses "
          f"{s['deadline_misses']}, fast overruns {s['fast_overruns']}")


if __name__ == "__main__":
    main()
