"""Export the compiled shield step as C for embedding, and check it against Python.

Writes the C sources (the CasADi-generated model, the configuration, the runtime and the
public header ds_shield.h) to ./shield_c/, then (if a C compiler is present) builds a tiny
program that keeps the shield's memory in a static capsule (no malloc), calls ds_step() and
compares its answer with SafeController.step on the same state.

Run: python examples/export_firmware.py
"""

import subprocess
from pathlib import Path

import numpy as np

import delayshield as ds
from delayshield.native import find_compiler
from delayshield.systems import unicycle

system = unicycle.make_system()
barrier = unicycle.make_barrier(system)
# trace_nominal=True puts H(y, theta) = -25 y - 10 theta into the generated code too
controller = ds.SafeController(system, barrier, unicycle.nominal, delay=1, trace_nominal=True)
out = Path("shield_c")
files = controller.export_c(out)
print("wrote", ", ".join(p.name for p in files))

cc = find_compiler()
if cc is None:
    print("no C compiler found: skipping the build")
else:
    (out / "main.c").write_text(
        '#include <stdio.h>\n#include "ds_shield.h"\n'
        "static ds_capsule shield;          /* all of the shield's memory, static */\n"
        "int main(void) {\n"
        "  double x[3] = {-1.2, 0.0, 0.0};  /* measured state */\n"
        "  double buf[1] = {0.0};           /* u(t-1), already sent */\n"
        "  double out[7];                   /* u, u_H, x_hat (3), psi, min psi */\n"
        "  if (ds_init(&shield) != DS_OK) return 1;\n"
        "  int status = ds_step(&shield, x, buf, out);\n"
        '  printf("%d %.17g\\n", status, out[0]);\n'
        "  ds_deinit(&shield);\n"
        "  return 0;\n}\n")
    c_files = sorted(p.name for p in files if p.suffix == ".c")
    subprocess.run([cc, "-std=c99", "-O2", "-Wall", "-Werror", "-DDS_NO_MALLOC", "-o", "demo",
                    "main.c", *c_files, "-lm"],
                   cwd=out, check=True)
    status, u_c = subprocess.run(["./demo"], cwd=out, capture_output=True, text=True,
                                 check=True).stdout.split()
    controller.reset(unicycle.X0)
    controller.predictor.reset([[0.0]])
    step = controller.step(np.array([-1.2, 0.0, 0.0]))
    print(f"C: status {status}, u = {float(u_c):.12f}; Python: u = {step.u[0]:.12f}")
    assert abs(float(u_c) - step.u[0]) < 1e-12
