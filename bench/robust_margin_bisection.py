"""How conservative is the sound margin? Ratio to the smallest margin adversaries cannot break.

Run: python bench/robust_margin_bisection.py [--cases wall,cruise,unicycle,pendulum]
                                             [--starts 3] [--iterations 10] [--json PATH]

For each case and delay, :func:`delayshield.robust.robust_margin` gives the proven margin
``delta`` for the disturbance box ``W`` (``method="interval"``); then
:func:`delayshield.experiments.adversary.smallest_safe_margin` bisects the smallest margin
for which no adversary (every constant vertex push of ``W`` and the greedy ones that pick,
at every step, the vertex minimising a level at the next state) makes ``h < 0`` on the
model plus the adversary's disturbance, from ``--starts`` initial states. Printed per row:
the library's margin, the smallest safe one, their ratio (the target is <= 1.5), whether
the library's margin held (it must: the margin is a theorem) and the lowest ``h`` with it,
how many of those rollouts left the region (where the theorem stops applying: the
unicycle's runs all drive past ``x = 3`` after the obstacle),
the global (``localize=False``) and the sampled margins for comparison, and the seconds
spent. Figures are printed, never asserted.

Cases:

* ``wall``: the double integrator against a wall of issue 21 (``h = 1 - p``, alphas 0.1,
  ``|a| <= 2``, ``T = 0.1``), ``W = [-w, w]^2`` for ``w`` in 0.002 and 0.01, a nominal that
  pushes into the wall;
* ``cruise``, ``unicycle``, ``pendulum``: the ``mismatch`` study's cases, ``W`` the
  per-component bounds ``w_components`` estimated from 3000 transitions of the mismatched
  plant (actuator gain 0.8, speed x 1.1, torque gain 0.99), initial states from the study's
  box.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

import delayshield as ds
from delayshield.experiments.adversary import smallest_safe_margin
from delayshield.experiments.studies import MISMATCH_CASES
from delayshield.robust import estimate_model_error, robust_margin
from delayshield.systems import resolve_scenario

TAUS = {"wall": (0, 1, 3), "cruise": (1, 3), "unicycle": (1, 2, 4), "pendulum": (1, 2)}


def _wall(w: float):
    T = 0.1
    system = ds.DiscreteSystem(lambda x, u: [x[0] + T * x[1], x[1] + T * u[0]], 2, 1,
                               input_bounds=(-2.0, 2.0), name="wall")
    barrier = ds.HighOrderCBF(system, lambda x: 1 - x[0], [0.1, 0.1], name="wall")
    return dict(system=system, barriers=[barrier], nominal=lambda x: np.array([2.0]),
                w=np.array([w, w]), region=([-5.0, -3.0], [1.5, 3.0]), inputs=None,
                x0s=np.array([[0.0, 0.0], [-1.0, 0.5]]), steps=600, label=f"wall w={w:g}")


def _case(name: str, starts: int):
    case = MISMATCH_CASES[name]
    sc = resolve_scenario(name)(mismatch=case["mismatch"])
    low, high = (np.array(v, dtype=float) for v in case["region"])
    if case["inputs"] is None:
        inputs = (sc.system.lower_bounds, sc.system.upper_bounds)
    else:
        inputs = tuple(np.array(v, dtype=float) for v in case["inputs"])
    rng = np.random.default_rng(0)
    xs = rng.uniform(low, high, (3000, low.size))
    us = rng.uniform(inputs[0], inputs[1], (3000, inputs[0].size))
    nxt = np.array([sc.plant_system.step(x, u) for x, u in zip(xs, us, strict=True)])
    w = estimate_model_error(sc.system, (xs, us, nxt), warn=False).w_components
    x0s = np.random.default_rng(1).uniform(case["low"], case["high"], (starts, low.size))
    return dict(system=sc.system, barriers=list(sc.barriers), nominal=sc.nominal, w=w,
                region=(low, high), inputs=inputs, x0s=x0s, steps=sc.steps,
                label=f"{name} ({case['what']})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", default="wall,cruise,unicycle,pendulum")
    parser.add_argument("--starts", type=int, default=3, help="initial states per case")
    parser.add_argument("--iterations", type=int, default=10, help="bisection steps")
    parser.add_argument("--json", help="also write the rows to this file")
    args = parser.parse_args()
    print(f"load average: {os.getloadavg()[0]:.2f} (1 min), {os.cpu_count()} cores")
    head = ("| case | tau | library margin | smallest safe | ratio | held | min h with it | "
            "left region | global | sampled | s |")
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    rows = []
    for name in args.cases.split(","):
        setups = [_wall(0.002), _wall(0.01)] if name == "wall" else [_case(name, args.starts)]
        for s in setups:
            for tau in TAUS[name]:
                t0 = time.perf_counter()
                kw = dict(input_region=s["inputs"])
                m = robust_margin(s["system"], s["barriers"], s["w"], tau, s["region"], **kw)
                wide = robust_margin(s["system"], s["barriers"], s["w"], tau, s["region"],
                                     localize=False, **kw)
                est = robust_margin(s["system"], s["barriers"], s["w"], tau, s["region"],
                                    method="sampled", **kw)
                res = smallest_safe_margin(s["system"], s["barriers"], s["nominal"], s["x0s"],
                                           tau, s["w"], s["steps"], m.delta,
                                           iterations=args.iterations, region=s["region"])
                dt = time.perf_counter() - t0
                row = dict(case=s["label"], tau=tau, margin=m.delta, smallest=res.smallest,
                           ratio=res.ratio, held=res.upper_safe, min_h=res.upper_min_h,
                           infeasible=res.upper_infeasible, rollouts=res.rollouts,
                           left_region=res.upper_left_region,
                           worst=res.worst, global_margin=wide.delta, sampled=est.delta,
                           seconds=dt)
                rows.append(row)
                print(f"| {s['label']} | {tau} | {m.delta:.5g} | {res.smallest:.5g} | "
                      f"{res.ratio:.3f} | {res.upper_safe} | {res.upper_min_h:.3g} | "
                      f"{res.upper_left_region}/{res.rollouts} | {wide.delta:.4g} | "
                      f"{est.delta:.4g} | {dt:.0f} |", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2, default=float)


if __name__ == "__main__":
    main()
