"""Cost of exogenous signals: SafeController.step on moving_obstacles (printed, never asserted).

Run: python bench/signals_step.py [--obstacles 1 3 10] [--tau 3]

For each obstacle count ``n`` (model state 3 + 4 n, n barriers in one shield) it reports the
build time (tracing, relative degrees, compilation) and the per-step latency of the
compensated closed loop, split into pass-through and shield-active steps, with the plain
unicycle (one static disc) as the reference.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import delayshield as ds
from delayshield.systems import moving_obstacles, unicycle


def _loop(system, barriers, nominal, x0, steps, tau, plant):
    t0 = time.perf_counter()
    ctrl = ds.SafeController(system, barriers, nominal, delay=tau)
    build = time.perf_counter() - t0
    x = np.asarray(x0, dtype=float).copy()
    buffer = list(ctrl.reset(x))
    passthrough, active = [], []
    for _ in range(steps):
        t0 = time.perf_counter()
        step = ctrl.step(x)
        dt = time.perf_counter() - t0
        (active if step.modified else passthrough).append(dt)
        buffer.append(step.u)
        x = plant.step(x, buffer.pop(0))
    return ctrl.backend, build, np.array(passthrough) * 1e6, np.array(active) * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--obstacles", type=int, nargs="+", default=[1, 3, 10])
    parser.add_argument("--tau", type=int, default=3)
    parser.add_argument("--steps", type=int, default=400)
    args = parser.parse_args()

    rows = []
    system = unicycle.make_system()
    rows.append(("unicycle, static disc", system.n_x,
                 *_loop(system, [unicycle.make_barrier(system)], unicycle.nominal, unicycle.X0,
                        args.steps, args.tau, system)))
    for n in args.obstacles:
        sc = moving_obstacles.make_scenario(n_obstacles=n)
        rows.append((f"{n} moving obstacle(s)", sc.system.n_x,
                     *_loop(sc.system, sc.barriers, sc.nominal, sc.x0, args.steps, args.tau,
                            sc.plant_system)))
    print(f"tau = {args.tau}, {args.steps} steps each")
    print(f"{'case':>24} {'n_x':>4} {'backend':>9} {'build s':>8} {'pass p50':>9} "
          f"{'pass p99':>9} {'active p50':>11} {'active p99':>11}  (us)")
    for name, n_x, backend, build, passthrough, active in rows:
        def q(a, p):
            return f"{np.percentile(a, p):.1f}" if a.size else "-"
        print(f"{name:>24} {n_x:>4} {backend:>9} {build:8.2f} {q(passthrough, 50):>9} "
              f"{q(passthrough, 99):>9} {q(active, 50):>11} {q(active, 99):>11}")


if __name__ == "__main__":
    main()
