"""Code generation that scales (issue 19, item 3): construction time and generated C size.

Each case builds a compiled ``SafeController`` (model, barriers, controller) twice in fresh
processes: *cold* with an empty ``DELAYSHIELD_CACHE_DIR`` (code generation and the C
compiler run), then *warm* on the cache the cold run filled (the build is found by its key,
computed from the serialised functions before any C is generated, so nothing is generated
or compiled). Construction time is the wall-clock (and CPU) time of building the system,
the barriers and the controller in that process (imports excluded).

Cases:

* ``chain16``: a chain of 16 integrators ``x_i(t+1) = x_i + T x_{i+1}``, ``h = 10 - x_1``
  (relative degree 16), ``delay=1``;
* ``barriersN``: the paper's unicycle with ``N`` disc obstacles (relative degree 2 each),
  ``delay=1``.

Targets: chain of 16 integrators, generated C <= 2 MB, warm construction <= 2 s, cold
<= 30 s; 100 barriers, warm construction <= 0.5 s.

The machine is shared, so the warm figure is the fastest of ``--repeat`` runs, and the load
average is printed with the figures.

Usage::

    python bench/codegen_scaling.py                 # chain16, barriers100, barriers300
    python bench/codegen_scaling.py --cases chain16,barriers1000 --json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

TARGETS = {
    "chain16": {"c_bytes": 2_000_000, "warm_s": 2.0, "cold_s": 30.0},
    "barriers100": {"warm_s": 0.5},
}


def _build(case: str) -> dict[str, object]:
    """Build ``case`` in this process; return its figures."""
    import numpy as np

    import delayshield as ds
    from delayshield.systems import unicycle

    wall0, cpu0 = time.perf_counter(), time.process_time()
    if case.startswith("chain"):
        n = int(case.removeprefix("chain"))
        period = 0.1

        def f(x, u):
            return [x[i] + period * x[i + 1] for i in range(n - 1)] + [x[n - 1] + period * u[0]]

        system = ds.DiscreteSystem(f, n, 1, input_bounds=([-1.0], [1.0]), name=f"chain{n}")
        t_sys = time.perf_counter()
        barriers = [ds.HighOrderCBF(system, lambda x: 10.0 - x[0], [0.5] * n)]
        nominal = _chain_nominal
    elif case.startswith("barriers"):
        m = int(case.removeprefix("barriers"))
        system = unicycle.make_system()
        t_sys = time.perf_counter()
        rng = np.random.default_rng(0)
        centres = rng.uniform(-20.0, 20.0, size=(m, 2))
        barriers = [ds.HighOrderCBF(system, _disc(cx, cy), [0.5, 0.5], name=f"disc{i}")
                    for i, (cx, cy) in enumerate(centres)]
        nominal = unicycle.nominal
    else:
        raise SystemExit(f"unknown case {case!r}")
    t_bar = time.perf_counter()
    ctrl = ds.SafeController(system, barriers, nominal, delay=1, backend="compiled")
    wall1, cpu1 = time.perf_counter(), time.process_time()
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    if ctrl.compiled is None:
        raise SystemExit("the compiled backend is not available (no C compiler?)")
    lib = ctrl.compiled.library
    return {
        "case": case, "construction_s": wall1 - wall0, "cpu_s": cpu1 - cpu0,
        "compiler_cpu_s": children.ru_utime + children.ru_stime,
        "system_s": t_sys - wall0, "barriers_s": t_bar - t_sys, "controller_s": wall1 - t_bar,
        "generated": lib.sources is not None,
        "c_bytes": int(lib.manifest.get("sources_bytes", -1)),
        "psi_r_instructions": int(sum(b.psi_r_function.n_instructions() for b in barriers)),
    }


def _chain_nominal(x):
    return [1.0]


def _disc(cx: float, cy: float):
    def h(s):
        return (s[0] - cx) ** 2 + (s[1] - cy) ** 2 - 0.25
    return h


def _child(case: str, cache: str) -> dict[str, object]:
    env = {**os.environ, "DELAYSHIELD_CACHE_DIR": cache}
    proc = subprocess.run([sys.executable, __file__, "--child", case], env=env,
                          capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"{case} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", default="chain16,barriers100,barriers300",
                        help="comma-separated cases: chainN, barriersN (default: %(default)s)")
    parser.add_argument("--repeat", type=int, default=3,
                        help="warm runs per case; the fastest is reported (default: %(default)s)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(_build(args.child)))
        return 0
    load = os.getloadavg()
    rows = []
    for case in [c.strip() for c in args.cases.split(",") if c.strip()]:
        with tempfile.TemporaryDirectory(prefix="ds-bench-cache-") as cache:
            cold = _child(case, cache)
            warm = min((_child(case, cache) for _ in range(max(1, args.repeat))),
                       key=lambda run: run["construction_s"])
        rows.append({"case": case, "cold": cold, "warm": warm, "targets": TARGETS.get(case, {})})
    if args.json:
        print(json.dumps({"loadavg": load, "cpus": os.cpu_count(), "rows": rows}, indent=1))
        return 0
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} CPUs "
          "(wall-clock seconds; in brackets the CPU seconds of the process, and of the C "
          "compiler when it ran)")
    for row in rows:
        cold, warm, tgt = row["cold"], row["warm"], row["targets"]
        print(f"\n{row['case']}: psi_r {cold['psi_r_instructions']} instructions, generated C "
              f"{cold['c_bytes'] / 1e6:.3f} MB" + (
                  f" (target <= {tgt['c_bytes'] / 1e6:.0f} MB, ratio "
                  f"{cold['c_bytes'] / tgt['c_bytes']:.3f})" if "c_bytes" in tgt else ""))
        for label, run in (("cold", cold), ("warm", warm)):
            key = f"{label}_s"
            ratio = (f"  target <= {tgt[key]:g} s, ratio {run['construction_s'] / tgt[key]:.2f}"
                     if key in tgt else "")
            cc = f" + {run['compiler_cpu_s']:.2f} cc" if run["compiler_cpu_s"] else ""
            print(f"  {label}: {run['construction_s']:7.3f} s ({run['cpu_s']:.3f} CPU{cc})  "
                  f"system {run['system_s']:.3f}  barriers {run['barriers_s']:.3f}  "
                  f"controller {run['controller_s']:.3f}  generated code: "
                  f"{'yes' if run['generated'] else 'no'}{ratio}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
