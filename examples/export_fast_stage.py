"""Export the runtime's fast stage as C and run it in a C control loop.

Writes the fast stage of a two-stage runtime for the paper's unicycle (tau_s = 1, one
certified backup chained per commit, the nominal H compiled in as the backup policy) to
./fast_stage_c/, then (if a C compiler is present) builds examples/fast_stage/loop.c
against it: a loop with static memory that releases one slot and steps the fast stage per
sampling instant while a "planner" proposes to drive straight at the obstacle. Every
released input is certified and the unicycle never enters the disc.

Run: python examples/export_fast_stage.py
"""

import subprocess
from pathlib import Path

import casadi as ca

from delayshield._tracing import trace
from delayshield.native import find_compiler
from delayshield.runtime import Runtime, RuntimeConfig
from delayshield.systems import unicycle

system = unicycle.make_system()
barrier = unicycle.make_barrier(system)
# the backup policy runs inside the C fast stage: it must be symbolic
backup = ca.Function("H", [system.x_sym], [trace(unicycle.nominal, [system.x_sym], 1, "H")])
runtime = Runtime(system, barrier, unicycle.nominal,
                  RuntimeConfig(period=0.05, nominal_delay=2, backup_chain=1),
                  fallback=backup)
out = Path("fast_stage_c")
files = runtime.export_c(out)
print("wrote", ", ".join(sorted(p.name for p in files)))

cc = find_compiler()
if cc is None:
    print("no C compiler found: skipping the build")
else:
    loop_c = Path(__file__).resolve().parent / "fast_stage" / "loop.c"
    c_files = sorted(p.name for p in files if p.suffix == ".c")
    subprocess.run([cc, "-std=c99", "-O2", "-Wall", "-Werror", "-DDS_NO_MALLOC", "-I.",
                    "-o", "loop", str(loop_c), *c_files, "-lm"], cwd=out, check=True)
    # 3 m in front of the disc, heading at it; the planner proposes u = 0 (straight on)
    lines = subprocess.run(["./loop", "120", "0.0", "-3.0", "0.0", "0.0"], cwd=out,
                           capture_output=True, text=True, check=True).stdout.splitlines()
    rows = [line.split() for line in lines[:-1]]
    h_min = min(float(r[4]) for r in rows)
    turned = sum(float(r[1]) != 0.0 for r in rows)
    print(f"C loop: {len(rows)} instants, the shield turned on {turned} of them, "
          f"min h = {h_min:.4f}, {lines[-1]}")
    assert h_min >= 0.0 and turned > 0 and lines[-1].endswith(": 0")
