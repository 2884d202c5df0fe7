"""What checking the robust margin's hypotheses costs per step.

Run: python bench/robust_monitor.py [--steps 250] [--repeats 20] [--json PATH]

The unicycle of the paper (``tau = 2``, its margin for a speed error of 10 %, region
``x in [-7, 7], y in [-3, 3]``, ``|u| <= 30``) under :class:`~delayshield.SafeController`,
once with the float margin (``Shield(margin=m.delta)``: nothing checked) and once with the
:class:`~delayshield.robust.RobustMargin` itself (``Shield(margin=m)``: every step evaluates
the state, the prediction chain and the input against the region and the disturbance
against ``W``, :class:`~delayshield.robust.RegionMonitor`), on the compiled fused step and
on the Python path. Printed: the median time per ``step`` call over ``--repeats`` runs of
``--steps`` steps (the default 250: the approach and the passage of the obstacle, inside the
region; further on the unicycle leaves it past ``x = 7`` and its lateral state decays to
subnormal numbers, whose arithmetic is slow on every path), and the added microseconds.
Figures are printed, never asserted; report the machine load (printed) with them.
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

import delayshield as ds
from delayshield.robust import robust_margin
from delayshield.systems import unicycle


def _per_step(ctrl: ds.SafeController, steps: int, repeats: int) -> float:
    """Median seconds per step call, the plant being the model (no disturbance)."""
    times = []
    for _ in range(repeats):
        x = np.array(unicycle.X0, dtype=float)
        ctrl.reset(x)
        buffer = [np.asarray(u, dtype=float) for u in ctrl.predictor.buffer]
        system = ctrl.system
        start = time.perf_counter()
        for _ in range(steps):
            step = ctrl.step(x)
            buffer.append(step.u)
            x = system.step(x, buffer.pop(0))
        times.append((time.perf_counter() - start) / steps)
    return float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=250)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--json", default=None, help="write the figures to this file")
    args = parser.parse_args()
    tau = 2
    system = unicycle.make_system()
    barrier = unicycle.make_barrier(system)
    w = np.array([0.005, 0.005, 0.0])
    m = robust_margin(system, barrier, w, tau, ((-7.0, -3.0, -np.pi), (7.0, 3.0, np.pi)),
                      input_region=((-30.0,), (30.0,)))
    rows = []
    print(f"load average: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print("| backend | float margin (us/step) | RobustMargin (us/step) | added (us) |")
    print("|---|---|---|---|")
    for backend in ("compiled", "python"):
        figures = {}
        for label, margin in (("float", m.delta), ("robust", m)):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ctrl = ds.SafeController(system, barrier, unicycle.nominal, delay=tau,
                                         shield=ds.Shield(barrier, margin=margin,
                                                          on_outside_region="flag"),
                                         backend=backend)
            figures[label] = _per_step(ctrl, args.steps, args.repeats)
            figures[f"{label}_backend"] = ctrl.backend
        row = dict(backend=figures["float_backend"], float_us=1e6 * figures["float"],
                   robust_us=1e6 * figures["robust"],
                   added_us=1e6 * (figures["robust"] - figures["float"]))
        rows.append(row)
        print(f"| {row['backend']} | {row['float_us']:.1f} | {row['robust_us']:.1f} | "
              f"{row['added_us']:.1f} |", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"load": os.getloadavg(), "rows": rows}, fh, indent=1)


if __name__ == "__main__":
    main()
