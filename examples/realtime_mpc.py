"""Run an IPOPT MPC nominal for real: the two-stage runtime on the paper's unicycle.

The nominal is :class:`~delayshield.systems.mpc.UnicycleMPC` (horizon 30, obstacle-unaware),
a realistic *slow* controller: each solve takes milliseconds and jitters. The script

1. measures its latency on states along a model run (``measure_latency``) and turns the
   0.999 quantile plus a slack of 10 % of the period (the fast stages around the
   computation) into the nominal's delay ``tau_h`` (``suggest_delay``);
2. runs the runtime on the real clock at T = 50 ms, the MPC in a worker process (IPOPT
   holds the interpreter lock: a thread would stall the fast stage), the shield at every
   instant on the exactly predicted state (``tau_s = 1``);
3. prints the run's summary (safety, deadline misses, latencies) and, with ``--out``, writes
   its timeline figure.

Run: python examples/realtime_mpc.py [--steps 100] [--horizon 30] [--out timeline.png]
"""

import argparse

import numpy as np

from delayshield.runtime import Runtime, RuntimeConfig, SimulatedPlant
from delayshield.runtime.latency import measure_latency, suggest_delay
from delayshield.systems import unicycle
from delayshield.systems.mpc import UnicycleMPC

T = 0.05


def latency_states(system, mpc, count=50):
    """x0 and the states of a model run under the MPC (the solver warm-starts along it)."""
    x = unicycle.X0.copy()
    states = [x]
    for _ in range(count - 1):
        x = system.step(x, mpc(x))
        states.append(x)
    return np.array(states)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=100, help="sampling instants (default 100)")
    parser.add_argument("--horizon", type=int, default=30, help="MPC horizon (default 30)")
    parser.add_argument("--out", default=None, help="write the timeline figure to this path")
    args = parser.parse_args()

    system = unicycle.make_system(T=T)
    barrier = unicycle.make_barrier(system)

    profile = measure_latency(UnicycleMPC(args.horizon, T=T),
                              latency_states(system, UnicycleMPC(args.horizon, T=T)))
    tau_h = suggest_delay(profile, T, quantile=0.999, margin=0.1 * T)
    ms = {k: 1e3 * getattr(profile, k) for k in ("p50", "p90", "p99", "max")}
    print(f"MPC latency over {profile.n} calls (ms): "
          + ", ".join(f"{k} {v:.2f}" for k, v in ms.items()))
    print(f"suggested tau_h = {tau_h} period(s) of {T * 1e3:g} ms (0.999 quantile + 10 % slack)")

    config = RuntimeConfig(period=T, shield_delay=1, nominal_delay=tau_h, backup_chain=2,
                           executor="process")
    runtime = Runtime(system, barrier, UnicycleMPC(args.horizon, T=T), config)
    tel = runtime.run(SimulatedPlant(system, unicycle.X0), steps=args.steps)

    s = tel.summary()
    print(f"{s['steps']} steps on the real clock: safe={s['safe']}, min h={s['min_h']:+.3e}, "
          f"uncertified steps={s['uncertified_steps']}")
    print(f"nominal: {s['nominal_computations']} solves, deadline misses "
          f"{s['deadline_misses']}, latency p50/p99/max = "
          + "/".join(f"{1e3 * s['nominal_latency'][k]:.1f}" for k in ("p50", "p99", "max"))
          + " ms")
    print(f"fast stage: latency p99 {1e6 * s['shield_latency']['p99']:.0f} us, overruns "
          f"{s['fast_overruns']}, shield active on {s['shield_active_steps']} steps, "
          f"max wake-up lateness {1e3 * s['max_lateness']:.2f} ms")
    if args.out:
        from delayshield.plotting import plot_timeline

        print(f"wrote {plot_timeline(tel, args.out)}")


if __name__ == "__main__":
    main()
