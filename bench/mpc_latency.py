"""Latency of the unicycle's IPOPT MPC nominal and the delay it needs (printed, never asserted).

Run: python bench/mpc_latency.py [--horizon 30] [--period 0.005 --period 0.05] [--states 200]

Records ``--states`` states of the shielded closed loop (SafeController, tau = 1, the MPC as
nominal) from the paper's x0, then times the MPC on them with
:func:`delayshield.runtime.latency.measure_latency`: warm-started along the trajectory (as in
closed loop) and cold (reset before every call). For each period it prints
``suggest_delay`` at the 0.999 quantile and at the maximum.
"""

from __future__ import annotations

import argparse

import numpy as np

import delayshield as ds
from delayshield.runtime.latency import LatencyProfile, measure_latency, suggest_delay
from delayshield.systems import unicycle
from delayshield.systems.mpc import UnicycleMPC


def trajectory(mpc: UnicycleMPC, steps: int, T: float) -> np.ndarray:
    """States x(0..steps-1) of the shielded loop with ``mpc`` as nominal (tau = 1)."""
    system = unicycle.make_system(T=T)
    ctrl = ds.SafeController(system, unicycle.make_barrier(system), mpc, delay=1,
                             trace_nominal=False)
    traj = ds.simulate(system, ctrl, unicycle.X0, steps, 1)
    mpc.reset()
    return traj.states[:steps]


def report(label: str, profile: LatencyProfile, periods: list[float]) -> None:
    ms = {k: 1e3 * getattr(profile, k) for k in ("p50", "p90", "p99", "p999", "max", "mean")}
    print(f"{label}: n = {profile.n}, errors = {profile.errors}, "
          + ", ".join(f"{k} {v:.2f} ms" for k, v in ms.items()))
    for period in periods:
        print(f"    T = {period:g} s: tau_h = {suggest_delay(profile, period)} (q 0.999), "
              f"{suggest_delay(profile, period, quantile=1.0)} (max)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizon", type=int, default=30, help="MPC horizon N")
    parser.add_argument("--period", type=float, action="append",
                        help="sampling period(s) for suggest_delay (default 0.005 and 0.05)")
    parser.add_argument("--states", type=int, default=200, help="states timed")
    parser.add_argument("--T", type=float, default=unicycle.T, help="the MPC model's period")
    args = parser.parse_args()
    periods = args.period or [0.005, 0.05]

    mpc = UnicycleMPC(args.horizon, T=args.T)
    states = trajectory(mpc, args.states, args.T)
    print(f"UnicycleMPC(horizon={args.horizon}, T={args.T:g}) on {len(states)} states of the "
          "shielded closed loop")
    iterations: list[int] = []

    def warm(x: np.ndarray) -> None:
        mpc(x)
        iterations.append(mpc.last_stats["iter_count"] if mpc.last_stats else -1)

    def cold(x: np.ndarray) -> None:
        mpc.reset()
        warm(x)

    for label, fn in (("warm-started", warm), ("cold start  ", cold)):
        mpc.reset()
        profile = measure_latency(fn, states, warmup=2)
        its = np.array(iterations[2:])  # without the warm-up calls
        iterations.clear()
        report(label, profile, periods)
        print(f"    IPOPT iterations: median {np.median(its):g}, max {its.max()}")


if __name__ == "__main__":
    main()
