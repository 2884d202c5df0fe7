"""Latency of the runtime's fast stage per step, and the native loop (printed, never asserted).

Run: python bench/runtime_fast_stage.py [--rollouts N] [--steps N] [--loop-seconds S]

The fast stage is what must finish within one period at every instant: collect the
proposals that arrived, predict ``xhat(k + tau_s)`` (eq. 18), pick the proposal, filter it
with the compiled shield, commit. The backup chain runs after the commit (it is needed from
the next slot on) and is timed separately.

1. The paper's unicycle on the virtual clock (a nominal with jittery compute times,
   tau_h = 2), the Python fast stage (the compiled filter called from Python) and the
   native one (one C call per instant): latency per step, pass-through and shield-active.
   Targets: native p50 <= 3 us and p99 <= 20 us pass-through; active within 1.5x of the
   bare native filter.
2. The bare native filter on the same active (xhat, u_H) pairs: ``CompiledFilter.filter``
   from Python, and the raw C call.
3. The native loop on the real clock at T = 1 ms for ``--loop-seconds`` (default 10 s): the
   fast stage in a C thread at absolute deadlines, the plant simulated with the model inside
   the thread, Python offering a proposal every 20 ms as a slow nominal would. Wake-up
   lateness, the fast stage's time to commit (measured in C), uncertified releases.
4. The same loop driven by ``Runtime.run`` with the Python plant adapter (2 s): the
   states then come from Python, whose wake-ups are late by up to milliseconds, so some
   instants see a stale state (no commit: the backup, or the held value flagged).
5. The Python driver on the real clock (T = 10 ms, thread executor), for comparison.

Every figure depends on the machine's load: ``uptime`` is printed at the start and the end.
"""

from __future__ import annotations

import argparse
import os
import time

import casadi as ca
import numpy as np

from delayshield import Shield
from delayshield._tracing import trace
from delayshield.runtime import LogNormal, RealClock, Runtime, RuntimeConfig, SimulatedPlant
from delayshield.runtime.native_loop import NativeLoop
from delayshield.runtime.native_stage import NativeFastStage
from delayshield.systems import unicycle


def _load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f}, {five:.2f}, {fifteen:.2f} on {os.cpu_count()} CPUs"


def _report(name: str, us: np.ndarray) -> tuple[float, float]:
    if us.size == 0:
        print(f"  {name:<34} n=     0")
        return float("nan"), float("nan")
    q = np.quantile(us, [0.5, 0.9, 0.99])
    print(f"  {name:<34} n={us.size:6d}  p50 {q[0]:7.2f}  p90 {q[1]:7.2f}  p99 {q[2]:7.2f}  "
          f"max {us.max():9.1f} us")
    return float(q[0]), float(q[2])


def virtual_clock(system, barrier, rollouts: int, steps: int):
    print("1. virtual clock, unicycle, tau_s = 1, tau_h = 2, 2 workers (per step):")
    cfg = RuntimeConfig(period=0.05, nominal_delay=2, workers=2, executor="simulated",
                        nominal_compute_time=LogNormal(0.05, 0.5))
    pairs = None
    out = {}
    for fast in ("python", "native"):
        rt = Runtime(system, barrier, unicycle.nominal,
                     RuntimeConfig(**{**cfg.__dict__, "fast_stage": fast}))
        lat, active, chain, xs, us = [], [], [], [], []
        for seed in range(rollouts):
            rt.config = RuntimeConfig(**{**rt.config.__dict__, "seed": seed})
            tel = rt.run(SimulatedPlant(system, unicycle.X0), steps)
            lat.append(tel.fast_latency[1:] * 1e6)  # the first step warms the caches
            active.append(tel.shield_active[1:])
            chain.append(tel.chain_latency[1:] * 1e6)
            xs.append(tel.x_predicted[1:][tel.shield_active[1:]])
            us.append(tel.u_nominal[1:][tel.shield_active[1:]])
        lat_all, act = np.concatenate(lat), np.concatenate(active)
        print(f" fast stage {fast} ({rt.fast_backend}):")
        out[fast] = (_report("pass-through", lat_all[~act]),
                     _report("shield active", lat_all[act]))
        _report("backup chain (after the commit)", np.concatenate(chain))
        pairs = rt.compiled, np.concatenate(xs), np.concatenate(us)
    return out, pairs


def bare_filter(pairs):
    compiled, xs, us = pairs
    print("2. the bare native filter on the same shield-active (xhat, u_H) pairs:")
    times = []
    for x, u in zip(xs, us, strict=True):
        t = time.perf_counter()
        compiled.filter(x, u)
        times.append((time.perf_counter() - t) * 1e6)
    py = _report("CompiledFilter.filter (Python)", np.array(times))
    call = compiled.call
    raw = []
    for x, u in zip(xs, us, strict=True):
        call.s[:] = x
        call.uh[:] = u
        t = time.perf_counter()
        call.cfunc(call.capsule, call.ptr_s, call.ptr_uh, call.ptr_out)
        raw.append((time.perf_counter() - t) * 1e6)
    c = _report("ds_filter (one ctypes call)", np.array(raw))
    return py, c


def native_loop(system, barrier, seconds: float, backup: ca.Function):
    T = 0.001
    steps = round(seconds / T)
    print(f"3. native loop, real clock, T = 1 ms, {steps} instants, the model plant in the "
          "thread, backup_chain = 10:")
    stage = NativeFastStage(system, Shield(barrier).compile(), period=T, backup_chain=10,
                            fallback=backup, clock=RealClock(), loop=True)
    init = stage.reset(unicycle.X0)
    recs = []
    with NativeLoop(stage, steps=steps, realtime=True) as loop:
        loop.load(init)
        loop.simulate_plant(unicycle.X0)
        loop.start()
        while True:  # a slow nominal: a proposal 20 periods ahead every 20 ms
            time.sleep(0.02)
            new = loop.read()
            recs += new
            if new and new[-1].commit is not None:
                c = new[-1].commit
                loop.offer(c.slot + 20, unicycle.nominal(c.x_predicted), start=c.instant)
            if not loop.info()["running"]:
                recs += loop.read()
                break
        info = loop.info()
    lat = np.array([r.lateness for r in recs]) * 1e6
    fast = np.array([r.commit.latency for r in recs if r.commit is not None]) * 1e6
    _report("wake-up lateness", lat)
    _report("fast stage (to the commit, in C)", fast)
    unc = sum(not r.release.certified for r in recs)
    stale = sum(r.stale for r in recs)
    overruns = sum(r.commit is not None and not r.commit.accepted for r in recs)
    sources = {s: sum(r.release.source == s for r in recs) for s in
               ("initial", "committed", "backup", "held")}
    print(f"  instants {len(recs)}, uncertified releases {unc}, stale states {stale}, late "
          f"commits {overruns}, releases {sources}; SCHED_FIFO {info['sched_fifo']}, "
          f"records dropped {info['dropped']}")


def runtime_native_loop(system, barrier, backup: ca.Function):
    print("4. Runtime.run(loop='native'), real clock, T = 1 ms, 2000 instants, the Python "
          "plant adapter:")
    cfg = RuntimeConfig(period=0.001, nominal_delay=20, executor="thread", loop="native",
                        backup_chain=10)
    rt = Runtime(system, barrier, unicycle.nominal, cfg, fallback=backup)
    tel = rt.run(SimulatedPlant(system, unicycle.X0), 2000)
    s = tel.summary()
    _report("wake-up lateness", tel.lateness * 1e6)
    _report("fast stage", tel.fast_latency[~tel.stale_state] * 1e6)
    _report("state age at the deadline", tel.state_age * 1e6)
    print(f"  safe {s['safe']}, uncertified releases {s['uncertified_steps']}, stale states "
          f"{s['stale_states']}, backup releases {s['backup_releases']}, held "
          f"{s['held_releases']}, realtime {s['realtime']}")


def python_real_clock(system, barrier, steps: int):
    print(f"5. Python driver, real clock, T = 10 ms, thread executor, {steps} instants:")
    real = RuntimeConfig(period=0.01, nominal_delay=2, workers=2, executor="thread")
    tel = Runtime(system, barrier, unicycle.nominal, real).run(
        SimulatedPlant(system, unicycle.X0), steps)
    _report("fast stage", tel.fast_latency[1:] * 1e6)
    _report("wake-up lateness", tel.lateness * 1e6)
    s = tel.summary()
    print(f"  safe {s['safe']}, uncertified {s['uncertified_steps']}, deadline misses "
          f"{s['deadline_misses']}, fast overruns {s['fast_overruns']}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=5)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--loop-seconds", type=float, default=10.0)
    parser.add_argument("--real-steps", type=int, default=300)
    args = parser.parse_args()
    print(f"start: {_load()}")
    system = unicycle.make_system()
    barrier = unicycle.make_barrier(system)
    x = system.x_sym
    backup = ca.Function("H", [x], [trace(unicycle.nominal, [x], 1, "H")])
    out, pairs = virtual_clock(system, barrier, args.rollouts, args.steps)
    _, c = bare_filter(pairs)
    (p50, p99), (a50, a99) = out["native"]
    print(f"  targets: native pass-through p50 {p50:.2f} us (<= 3), p99 {p99:.2f} us (<= 20); "
          f"active / bare filter: p50 {a50 / c[0]:.2f}x, p99 {a99 / c[1]:.2f}x (<= 1.5)")
    native_loop(system, barrier, args.loop_seconds, backup)
    runtime_native_loop(system, barrier, backup)
    python_real_clock(system, barrier, args.real_steps)
    print(f"end: {_load()}")


if __name__ == "__main__":
    main()
