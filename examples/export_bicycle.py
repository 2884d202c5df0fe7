"""Export the bicycle's shielded step (two inputs, three obstacles) as standalone C.

The bicycle's barriers are general in its inputs (acceleration, steering angle), so the
shield's solver is the sequential exact projection (DAQP, vendored) and its best effort
the lexicographic search; export_c writes all of it, with static memory and no malloc, to
./shield_bicycle_c/. If a C compiler is present, the script builds a small program that
replays the states of a closed loop recorded with the Python backend through ds_step and
checks that every input is the same, bit for bit, and that every shield-active step was
answered natively (status 1).

Run: python examples/export_bicycle.py
"""

import subprocess
from pathlib import Path

import numpy as np

import delayshield as ds
from delayshield.native import find_compiler
from delayshield.systems import bicycle

sc = bicycle.make_scenario()
tau = 2
# the traced nominal (a casadi.Function) on both paths, so that both call the same libm
nominal = ds.SafeController(sc.system, sc.barriers, sc.nominal, delay=tau, backend="python",
                            trace_nominal=True).nominal_function
controller = ds.SafeController(sc.system, sc.barriers, nominal, delay=tau, backend="python")
print("structure:", controller.shield.structure.kind, "solver:", controller.shield.solver.name)
out = Path("shield_bicycle_c")
files = controller.export_c(out)
print("wrote", len(files), "files to", out)

traj = ds.simulate(sc.system, controller, sc.x0, 150, tau)  # the Python reference run
n = traj.steps
cc = find_compiler()
if cc is None:
    print("no C compiler found: skipping the build")
else:
    (out / "main.c").write_text(
        '#include <stdio.h>\n#include "ds_shield.h"\n'
        "static ds_capsule shield;          /* all of the shield's memory, static */\n"
        "int main(void) {\n"
        "  double x[4], buf[4], out[2 * 2 + 4 + 3 + 1];  /* u, u_H, x_hat, psi (3), min */\n"
        "  int t, k;\n"
        "  if (ds_init(&shield) != DS_OK) return 1;\n"
        '  for (k = 0; k < 4; ++k) if (scanf("%lf", &buf[k]) != 1) return 2;\n'
        f"  for (t = 0; t < {n}; ++t) {{\n"
        '    for (k = 0; k < 4; ++k) if (scanf("%lf", &x[k]) != 1) return 2;\n'
        "    int status = ds_step(&shield, x, buf, out);\n"
        '    printf("%d %.17g %.17g\\n", status, out[0], out[1]);\n'
        "  }\n  ds_deinit(&shield);\n  return 0;\n}\n")
    c_files = sorted(p.name for p in files if p.suffix == ".c")
    subprocess.run([cc, "-std=c99", "-O2", "-Wall", "-Werror", "-DDS_NO_MALLOC", "-o", "demo",
                    "main.c", *c_files, "-lm"], cwd=out, check=True)
    feed = " ".join(repr(float(v)) for v in traj.initial_inputs.ravel()) + "\n"
    feed += "\n".join(" ".join(repr(float(v)) for v in s) for s in traj.states[:n])
    rows = [line.split() for line in subprocess.run(
        ["./demo"], cwd=out, input=feed, capture_output=True, text=True,
        check=True).stdout.splitlines()]
    status = np.array([int(r[0]) for r in rows])
    u_c = np.array([[float(r[1]), float(r[2])] for r in rows])
    same = bool(np.array_equal(u_c, traj.inputs[:n]))
    print(f"C: {n} steps, {int((status == 1).sum())} shield-active (status 1), "
          f"{int((status == 0).sum())} passed through; inputs equal to Python's bit for bit: "
          f"{same}")
    assert same and np.array_equal(status == 1, traj.shield_active)
