"""Per-step latency of SafeController.step on the paper's unicycle (printed, never asserted).

Run: python bench/step_latency.py [--steps N]

Replays the compensated closed loop (tau = 1) and times every controller step, split into
pass-through steps (u_H permissive) and shield-active steps (eq. 21 solved).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import delayshield as ds
from delayshield.systems import unicycle


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    system = unicycle.make_system()
    barrier = unicycle.make_barrier(system)
    passthrough: list[float] = []
    active: list[float] = []
    for _ in range(args.repeats):
        ctrl = ds.SafeController(system, barrier, unicycle.nominal, delay=1)
        x = unicycle.X0.copy()
        pending = ctrl.reset(x)[0]
        for _ in range(args.steps):
            t0 = time.perf_counter()
            step = ctrl.step(x)
            dt = time.perf_counter() - t0
            (active if step.modified else passthrough).append(dt)
            x = system.step(x, pending)
            pending = step.u
    for name, samples in (("pass-through", passthrough), ("shield active", active)):
        us = np.array(samples) * 1e6
        print(f"{name:>14}: n={us.size:6d}  median={np.median(us):9.1f} us  "
              f"p99={np.percentile(us, 99):9.1f} us")
    print(f"sampling period T = {unicycle.T * 1e3:.0f} ms; median active step is "
          f"{np.median(active) / unicycle.T * 100:.3f} % of it")


if __name__ == "__main__":
    main()
