"""Export the compiled shield step as C for embedding, and check it against Python.

Writes ds_model.c, ds_model.h, ds_config.h, ds_runtime.c, ds_shield.h and ds_signature.c
to ./shield_c/,
then (if a C compiler is present) builds a tiny program calling ds_step() and compares its
answer with SafeController.step on the same state.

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
controller = ds.SafeController(system, barrier, unicycle.nominal, delay=1,
                               trace_nominal=True)
out = Path("shield_c")
files = controller.export_c(out)
print("wrote", ", ".join(p.name for p in files))

cc = find_compiler()
if cc is None:
    print("no C compiler found: skipping the build")
else:
    (out / "main.c").write_text(
        '#include <stdio.h>\n#include "ds_shield.h"\n'
        "int main(void) {\n"
        "  double x[3] = {-1.2, 0.0, 0.0};  /* measured state */\n"
        "  double buf[1] = {0.0};           /* u(t-1), already sent */\n"
        "  double out[7];                   /* u, u_H, x_hat (3), psi, min psi */\n"
        "  int status = ds_step(x, buf, out);\n"
        '  printf("%d %.17g\\n", status, out[0]);\n'
        "  return 0;\n}\n")
    subprocess.run([cc, "-O2", "-o", "demo", "main.c", "ds_model.c", "ds_runtime.c",
                    "ds_signature.c", "-lm"],
                   cwd=out, check=True)
    status, u_c = subprocess.run(["./demo"], cwd=out, capture_output=True, text=True,
                                 check=True).stdout.split()
    controller.reset(unicycle.X0)
    controller.predictor.reset([[0.0]])
    step = controller.step(np.array([-1.2, 0.0, 0.0]))
    print(f"C: status {status}, u = {float(u_c):.12f}; Python: u = {step.u[0]:.12f}")
    assert abs(float(u_c) - step.u[0]) < 1e-12
