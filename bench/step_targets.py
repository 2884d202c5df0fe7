"""Speed targets of the default controller step, against IPOPT and cbfpy on the same states.

Run: python bench/step_targets.py [--states N] [--steps N]

Prints (never asserts):

* the median of ``SafeController(...).step`` with default settings on the paper's unicycle
  (tau = 1), split into pass-through and shield-active steps, replayed on recorded
  closed-loop states (the predictor's buffer restored before each call);
* the same states filtered by a CasADi/IPOPT NLP (eq. 21), and, when ``cbfpy`` (JAX) and
  ``elastiqp`` are installed (``pip install cbfpy elastiqp``; optional benchmark
  dependencies, not in ``dev``), by cbfpy's jitted CBF-QP with the ElastiQP backend on the
  continuous-time unicycle with the same barrier and gains;
* the ratios against the targets of issue 19 (<= 2.5 us pass-through, <= 3 us active;
  >= 400x IPOPT and >= 8x cbfpy on the active steps);
* several inputs (bicycle with three obstacles, double integrator, a 4-input linear system
  with half-space barriers): the default step's active steps against IPOPT on the same
  states (targets <= 15 us, >= 100x IPOPT), with the solver the shield chose;
* the first ``reset()`` with 20 discs (compiled backend, cache warm), target <= 50 ms.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

# cbfpy's recommended CPU settings (its best reasonable configuration); they must be set
# before NumPy and JAX are imported, and do not affect delayshield's single-threaded path
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("JAX_ENABLE_X64", "True")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import numpy as np

import delayshield as ds
from delayshield.systems import unicycle

sys.path.insert(0, str(Path(__file__).parent))
from latency import Baselines


def record_states(n_states: int, steps: int, seed: int,
                  paper: bool = False) -> list[tuple[np.ndarray, np.ndarray]]:
    """(x, buffer) pairs along closed loops of the paper's controller: from random starts,
    or (``paper``) the paper's example from ``X0`` (600 steps)."""
    system = unicycle.make_system()
    barrier = unicycle.make_barrier(system)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(1 if paper else n_states):
        x = unicycle.X0.copy() if paper else np.array(
            [rng.uniform(-6, -2), rng.uniform(-0.6, 0.6), rng.uniform(-0.3, 0.3)])
        if paper:
            steps = 600
        ctrl = ds.SafeController(system, barrier, unicycle.nominal, delay=1)
        try:
            pending = list(ctrl.reset(x))
        except ds.DelayShieldError:
            continue
        for _ in range(steps):
            out.append((x.copy(), ctrl.predictor.matrix.copy()))
            step = ctrl.step(x)
            pending.append(step.u)
            x = system.step(x, pending.pop(0))
    return out


def disc_h(cx: float, cy: float):
    """``h(x) = |p - c|^2 - 0.5^2`` for a disc of radius 0.5 at ``(cx, cy)``."""
    return lambda s: (s[0] - cx) ** 2 + (s[1] - cy) ** 2 - 0.25


def median_us(samples: list[float]) -> float:
    return float(np.median(samples) * 1e6) if samples else float("nan")


def cbfpy_filter(alpha: float):
    """cbfpy's jitted CBF-QP (ElastiQP backend) for the continuous-time unicycle, or None
    without cbfpy and elastiqp."""
    try:
        import elastiqp  # noqa: F401  (the backend must be importable)
        import jax
        import jax.numpy as jnp
        from cbfpy import CBF, CBFConfig
    except ImportError:
        return None

    class Unicycle(CBFConfig):
        def __init__(self) -> None:
            # ElastiQP is cbfpy's fastest CPU backend; it always relaxes the QP and wants a
            # tolerance <= 1e-5 (its own recommendation)
            super().__init__(n=3, m=1, backend="elastiqp", relax_qp=True, solver_tol=1e-6)

        def f(self, z, *args, **kwargs):
            return jnp.array([jnp.cos(z[2]), jnp.sin(z[2]), 0.0])  # V = 1

        def g(self, z, *args, **kwargs):
            return jnp.array([[0.0], [0.0], [1.0]])

        def h_2(self, z, *args, **kwargs):
            return jnp.array([z[0] ** 2 + z[1] ** 2 - 1.0])

        def alpha(self, h, *args, **kwargs):
            return alpha * h

        def alpha_2(self, h, *args, **kwargs):
            return alpha * h

    cbf = CBF.from_config(Unicycle())
    fn = jax.jit(cbf.safety_filter)

    def run(xhat: np.ndarray, uh: np.ndarray) -> np.ndarray:
        return np.asarray(fn(xhat, uh).block_until_ready())

    return run


def compare(label: str, records: list[tuple[np.ndarray, np.ndarray]], passes: int,
            ipopt_limit: int, cbf) -> None:
    """Time the default step, IPOPT and cbfpy on the same recorded states; print a table."""
    system = unicycle.make_system()
    barrier = unicycle.make_barrier(system)
    ctrl = ds.SafeController(system, barrier, unicycle.nominal, delay=1)
    ctrl.reset(unicycle.X0)
    print(f"{label}: backend={ctrl.backend} nominal={ctrl.nominal_mode} "
          f"states={len(records)}")
    pred = ctrl.predictor  # its buffer is the controller's fast-stage slots (written through)
    timed: dict[str, list[float]] = {"pass": [], "active": []}
    replay = []
    clock = time.perf_counter
    for _ in range(passes):  # several passes over the states; keep every sample
        for x, b in records:
            pred.reset(b.T)
            t0 = clock()
            step = ctrl.step(x)
            dt = clock() - t0
            timed["active" if step.modified else "pass"].append(dt)
            if len(replay) < len(records):
                replay.append((step.x_predicted.copy(), step.u_nominal.copy(), step.modified))
    ours = {k: median_us(v) for k, v in timed.items()}
    base = Baselines(ctrl.shield)
    ipopt: dict[str, list[float]] = {"pass": [], "active": []}
    rng = np.random.default_rng(1)
    picks = rng.permutation(len(replay))[:ipopt_limit]
    for i in picks:
        xhat, uh, modified = replay[i]
        t0 = clock()
        base.ipopt_solve(xhat, uh)
        ipopt["active" if modified else "pass"].append(clock() - t0)
    theirs = {k: median_us(v) for k, v in ipopt.items()}
    cbfpy = {"pass": float("nan"), "active": float("nan")}
    if cbf is not None:
        cbf(*replay[0][:2])  # compile
        samples: dict[str, list[float]] = {"pass": [], "active": []}
        for i in picks:
            xhat, uh, modified = replay[i]
            t0 = clock()
            cbf(xhat, uh)
            samples["active" if modified else "pass"].append(clock() - t0)
        cbfpy = {k: median_us(v) for k, v in samples.items()}
    if cbf is not None:
        interleaved(ctrl, records, replay, cbf)
    print(f"  {'case':<10}{'n':>8}{'delayshield':>14}{'IPOPT':>12}{'cbfpy':>10}"
          f"{'x IPOPT':>10}{'x cbfpy':>9}{'target':>24}")
    targets = {"pass": "<= 2.5 us", "active": "<= 3 us, >=400x, >=8x"}
    for k in ("pass", "active"):
        print(f"  {k:<10}{len(timed[k]):>8}{ours[k]:>11.2f} us{theirs[k]:>9.0f} us"
              f"{cbfpy[k]:>7.1f} us{theirs[k] / ours[k]:>9.0f}x{cbfpy[k] / ours[k]:>8.1f}x"
              f"{targets[k]:>24}")


def interleaved(ctrl, records, replay, cbf, rounds: int = 7) -> None:
    """The cbfpy ratio on the active steps, robust to a shared machine's load: ``rounds``
    rounds, each our step over the active states then cbfpy on them (at most 300), the
    ratio of the two medians per round; prints their median and range."""
    pred = ctrl.predictor  # its buffer is the controller's fast-stage slots (written through)
    active = [(x, b, r) for (x, b), r in zip(records, replay, strict=False) if r[2]]
    if not active:
        return
    clock = time.perf_counter
    ratios, ours_all, theirs_all = [], [], []
    repeat = max(1, 1000 // len(active))
    for _ in range(rounds):
        ours = []
        for _ in range(repeat):
            for x, b, _r in active:
                pred.reset(b.T)
                t0 = clock()
                ctrl.step(x)
                ours.append(clock() - t0)
        theirs = []
        for _x, _b, (xhat, uh, _m) in active[:300]:
            t0 = clock()
            cbf(xhat, uh)
            theirs.append(clock() - t0)
        o, c = median_us(ours), median_us(theirs)
        ours_all.append(o)
        theirs_all.append(c)
        ratios.append(c / o)
    print(f"  interleaved ({rounds} rounds, {len(active)} active states): ours "
          f"{np.median(ours_all):.2f} us, cbfpy {np.median(theirs_all):.1f} us, ratio "
          f"{np.median(ratios):.1f}x (rounds {min(ratios):.1f}-{max(ratios):.1f}x)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=40)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--ipopt-limit", type=int, default=2000)
    args = parser.parse_args()

    system = unicycle.make_system()
    cbf = cbfpy_filter(0.5 / unicycle.T)
    if cbf is None:
        print("cbfpy/elastiqp not installed (pip install cbfpy elastiqp): its column is nan")
    for label, records, passes in (
            ("the paper's example (X0, 600 steps)", record_states(0, 0, 0, paper=True), 30),
            (f"{args.states} random starts x {args.steps} steps",
             record_states(args.states, args.steps, seed=0), 3)):
        compare(label, records, passes, args.ipopt_limit, cbf)

    multi_input(args.ipopt_limit)

    clock = time.perf_counter
    # first reset with 20 discs (cache warm: the second build of the same configuration)
    rng = np.random.default_rng(0)
    centres = list(zip(np.linspace(2.0, 40.0, 20), rng.uniform(-3.0, 3.0, 20), strict=True))
    discs = [ds.HighOrderCBF(system, disc_h(cx, cy), alphas=[0.5, 0.5], name=f"disc {k}")
             for k, (cx, cy) in enumerate(centres)]
    for label in ("first build in this process", "same configuration again"):
        t0 = clock()
        many = ds.SafeController(system, discs, unicycle.nominal, delay=1)
        built = clock() - t0
        t0 = clock()
        many.reset(unicycle.X0)
        first = clock() - t0
        print(f"20 discs ({label}): construction {built * 1e3:.0f} ms, first "
              f"reset {first * 1e3:.1f} ms (target <= 50 ms), backend={many.backend}")


def four_input_system() -> tuple[ds.DiscreteSystem, list[ds.HighOrderCBF], object, np.ndarray]:
    """A 4-input linear system (three decoupled axes, one of them a double integrator with
    two inputs) with half-space barriers: every psi_r affine in u (the exact QP)."""
    T = 0.1

    def f(x, u):
        return [x[0] + T * x[1], x[1] + T * u[0], x[2] + T * x[3], x[3] + T * u[1],
                x[4] + T * (u[2] + u[3]), x[5] + T * (u[2] - u[3])]

    system = ds.DiscreteSystem(f, 6, 4, input_bounds=(-2.0, 2.0), name="4-input linear")
    barriers = [ds.HighOrderCBF(system, lambda x: 1.0 - x[0] - 0.5 * x[2], [0.3, 0.3]),
                ds.HighOrderCBF(system, lambda x: 1.0 + x[2], [0.3, 0.3]),
                ds.HighOrderCBF(system, lambda x: 1.5 - x[4] - x[5], [0.5])]

    def nominal(x):  # drive every axis to +1.5 (through the walls)
        return np.clip([1.5 - x[0] - x[1], 1.5 - x[2] - x[3], 2.0, 0.5], -2.0, 2.0)

    return system, barriers, nominal, np.zeros(6)


def multi_input(ipopt_limit: int) -> None:
    """Several inputs: the default step on the active steps of a closed loop vs IPOPT."""
    from delayshield.systems import bicycle, double_integrator

    cases = []
    for sc in (bicycle.make_scenario(), double_integrator.make_scenario()):
        cases.append((sc.name, sc.system, list(sc.barriers), sc.nominal, sc.x0, sc.steps))
    system, barriers, nominal, x0 = four_input_system()
    cases.append(("4-input linear", system, barriers, nominal, x0, 150))
    clock = time.perf_counter
    print(f"  {'several inputs':<18}{'solver':>12}{'n':>6}{'active':>11}{'IPOPT':>11}"
          f"{'x IPOPT':>9}{'target':>22}")
    tau = 2
    for name, system, barriers, nominal, x0, steps in cases:
        ctrl = ds.SafeController(system, barriers, nominal, delay=tau)
        traj = ds.simulate(system, ctrl, x0, steps, tau)
        # replay the recorded states with the predictor's buffer restored before each call
        ctrl.reset(x0)
        pred = ctrl.predictor  # its buffer is the controller's fast-stage slots (written through)
        inputs = np.vstack([traj.initial_inputs, traj.inputs])
        active: list[float] = []
        replay = []
        for _ in range(5):
            for t in range(traj.steps):
                pred.reset(inputs[t: t + tau])
                t0 = clock()
                step = ctrl.step(traj.states[t])
                dt = clock() - t0
                if step.modified:
                    active.append(dt)
                    if len(replay) < traj.steps:
                        replay.append((step.x_predicted.copy(), step.u_nominal.copy()))
        base = Baselines(ctrl.shield)
        ipopt = []
        for xhat, uh in replay[:ipopt_limit]:
            t0 = clock()
            base.ipopt_solve(xhat, uh)
            ipopt.append(clock() - t0)
        ours, theirs = median_us(active), median_us(ipopt)
        print(f"  {name:<18}{ctrl.shield.solver.name:>12}{len(active):>6}{ours:>8.2f} us"
              f"{theirs:>8.0f} us{theirs / ours:>8.0f}x{'<= 15 us, >=100x':>22}"
              f"  backend={ctrl.backend}")


if __name__ == "__main__":
    main()
