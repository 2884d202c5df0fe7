"""Speed targets of the default controller step, against IPOPT and cbfpy on the same states.

Run: python bench/step_targets.py [--states N] [--steps N]

Prints (never asserts):

* the median of ``SafeController(...).step`` with default settings on the paper's unicycle
  (tau = 1), split into pass-through and shield-active steps, replayed on recorded
  closed-loop states (the predictor's buffer restored before each call);
* the same states filtered by a CasADi/IPOPT NLP (eq. 21), and, when ``cbfpy`` (JAX) is
  installed (``pip install cbfpy``; an optional benchmark dependency, not in ``dev``), by
  cbfpy's jitted CBF-QP on the continuous-time unicycle with the same barrier and gains;
* the ratios against the targets (<= 3 us pass-through, <= 8 us active; >= 250x and >= 100x
  IPOPT; >= 4x cbfpy);
* the first ``reset()`` with 20 discs (compiled backend, cache warm), target <= 50 ms.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import delayshield as ds
from delayshield.systems import unicycle

sys.path.insert(0, str(Path(__file__).parent))
from latency import Baselines


def record_states(n_states: int, steps: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(x, buffer) pairs along closed loops of the paper's controller from random starts."""
    system = unicycle.make_system()
    barrier = unicycle.make_barrier(system)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_states):
        x = np.array([rng.uniform(-6, -2), rng.uniform(-0.6, 0.6), rng.uniform(-0.3, 0.3)])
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


def median_us(samples: list[float]) -> float:
    return float(np.median(samples) * 1e6) if samples else float("nan")


def cbfpy_filter(alpha: float):
    """cbfpy's jitted CBF-QP for the continuous-time unicycle, or None without cbfpy."""
    try:
        import os

        os.environ.setdefault("JAX_ENABLE_X64", "True")
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
        import jax
        import jax.numpy as jnp
        from cbfpy import CBF, CBFConfig
    except ImportError:
        return None

    class Unicycle(CBFConfig):
        def __init__(self) -> None:
            super().__init__(n=3, m=1)

        def f(self, z, *args, **kwargs):
            return jnp.array([unicycle.V * jnp.cos(z[2]), unicycle.V * jnp.sin(z[2]), 0.0])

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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=40)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--ipopt-limit", type=int, default=2000)
    args = parser.parse_args()

    system = unicycle.make_system()
    barrier = unicycle.make_barrier(system)
    records = record_states(args.states, args.steps, seed=0)
    ctrl = ds.SafeController(system, barrier, unicycle.nominal, delay=1)
    ctrl.reset(unicycle.X0)
    print(f"backend={ctrl.backend} nominal={ctrl.nominal_mode} states={len(records)}")
    buf = ctrl.predictor.matrix
    timed: dict[str, list[float]] = {"pass": [], "active": []}
    replay = []
    clock = time.perf_counter
    for _ in range(3):  # three passes over the states; keep every sample
        for x, b in records:
            buf[...] = b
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
    picks = rng.permutation(len(replay))[: args.ipopt_limit]
    for i in picks:
        xhat, uh, modified = replay[i]
        t0 = clock()
        base.ipopt_solve(xhat, uh)
        ipopt["active" if modified else "pass"].append(clock() - t0)
    theirs = {k: median_us(v) for k, v in ipopt.items()}

    cbf = cbfpy_filter(0.5 / unicycle.T)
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

    print(f"{'case':<14}{'n':>8}{'delayshield':>14}{'IPOPT':>12}{'cbfpy':>10}"
          f"{'x IPOPT':>10}{'x cbfpy':>9}{'target':>22}")
    targets = {"pass": "<= 3 us, >=250x, >=4x", "active": "<= 8 us, >=100x, >=4x"}
    for k in ("pass", "active"):
        print(f"{k:<14}{len(timed[k]):>8}{ours[k]:>11.2f} us{theirs[k]:>9.0f} us"
              f"{cbfpy[k]:>7.1f} us{theirs[k] / ours[k]:>9.0f}x{cbfpy[k] / ours[k]:>8.1f}x"
              f"{targets[k]:>22}")
    if cbf is None:
        print("cbfpy not installed (pip install cbfpy): its column is nan")

    # first reset with 20 discs (cache warm: the second build of the same configuration)
    rng = np.random.default_rng(0)
    centres = list(zip(np.linspace(2.0, 40.0, 20), rng.uniform(-3.0, 3.0, 20), strict=True))

    def disc_h(cx: float, cy: float) -> object:
        return lambda s: (s[0] - cx) ** 2 + (s[1] - cy) ** 2 - 0.25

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


if __name__ == "__main__":
    main()
