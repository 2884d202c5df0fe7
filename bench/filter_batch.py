"""The batched compiled filter against N single calls (printed, never asserted).

Run: python bench/filter_batch.py [--repeats R]

For N = 1, 8, 64, 512 states of the paper's unicycle (outside the unit circle, as a vector
env of shielded agents sees them, random candidates: pass-through and projected rows,
``on_infeasible="best_effort"``) it prints the median time of

* ``CompiledFilter.filter_batch(states, inputs)``: one native call for the N rows, plus the
  validation of the arrays and the result object;
* N calls of ``CompiledFilter.filter`` (what a vector env of N shielded envs does without it);
* the raw ``ds_filter_batch`` call alone (ctypes, preallocated arrays);

per row and as the ratio single/batch; the same for a two-input double integrator where the
native call answers the pass-through rows and the Python shield solves the others. Report
the machine load (``uptime``) with the figures.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

import delayshield as ds
from delayshield.systems import double_integrator, unicycle


def unicycle_rows(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    r = rng.uniform(1.0, 2.5, n)
    a = rng.uniform(-np.pi, np.pi, n)
    states = np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(-np.pi, np.pi, n)])
    return states, rng.uniform(-30.0, 30.0, (n, 1))


def integrator_rows(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    states = np.column_stack([rng.uniform(-1, 5, (n, 2)), rng.uniform(-2, 2, (n, 2))])
    return states, rng.uniform(-3, 3, (n, 2))


def median_time(repeats: int, fn, *args) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(*args)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def singles(fast: ds.CompiledFilter, states: np.ndarray, inputs: np.ndarray) -> None:
    for k in range(states.shape[0]):
        fast.filter(states[k], inputs[k])


def bench(name: str, fast: ds.CompiledFilter, rows, repeats: int) -> None:
    print(f"{name}:")
    print(f"  {'N':>5} {'batch us/row':>13} {'single us/row':>14} {'raw C us/row':>13} "
          f"{'single/batch':>13} {'active rows':>12}")
    for n in (1, 8, 64, 512):
        states, inputs = rows(n, n)
        reps = max(10, repeats // n)
        res = fast.filter_batch(states, inputs)
        t_batch = median_time(reps, fast.filter_batch, states, inputs)
        t_single = median_time(reps, singles, fast, states, inputs)
        out = np.zeros((n, fast.call.out_filter_size))
        status = np.zeros(n, dtype=np.int32)
        t_raw = median_time(reps, fast.call.filter_batch, states, inputs, out, status)
        print(f"  {n:5d} {1e6 * t_batch / n:13.3f} {1e6 * t_single / n:14.3f} "
              f"{1e6 * t_raw / n:13.3f} {t_single / t_batch:13.2f} "
              f"{int(res.modified.sum()):5d}/{n:<5d}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2000,
                        help="calls per figure for N = 1 (fewer for larger N)")
    args = parser.parse_args()
    print(f"load average: {os.getloadavg()}")
    system = unicycle.make_system()
    uni = ds.Shield(unicycle.make_barrier(system, unicycle.ALPHAS),
                    on_infeasible="best_effort").compile()
    bench("unicycle (1 input, native exact search)", uni, unicycle_rows, args.repeats)
    sc = double_integrator.make_scenario()
    di = ds.Shield(sc.barriers, on_infeasible="best_effort").compile()
    bench("double integrator (2 inputs, native pass-through, Python projection)", di,
          integrator_rows, max(30, args.repeats // 20))


if __name__ == "__main__":
    main()
