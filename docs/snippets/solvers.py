import tempfile

import numpy as np

import delayshield as ds
from delayshield.solvers import Projection
from delayshield.systems import unicycle

system = unicycle.make_system()
cbf = unicycle.make_barrier(system)

# [backends]
for x in ([-1.2, 0.05, 0.0], [-1.2, 0.0, 0.0]):       # near the disc, heading at it
    for solver in ("scalar", "sqpmethod", "ipopt", "multistart"):
        shield = ds.Shield(cbf, solver=solver)
        try:
            result = shield.filter(x, [0.0])            # candidate u_H = 0: straight on
            print(x[1], solver, result.u.round(4), result.modified, result.certified)
        except ds.ShieldInfeasible:
            print(x[1], solver, "found no permissive input")
# 0.05 scalar [2.8493] True True
# 0.05 sqpmethod [2.8493] True True
# 0.05 ipopt [2.8493] True True
# 0.05 multistart [2.8493] True True
# 0.0 scalar [-4.1779] True True
# 0.0 sqpmethod found no permissive input
# 0.0 ipopt found no permissive input
# 0.0 multistart [4.1779] True True
# [/backends]

# [infeasible]
inside = [-0.5, 0.0, 0.0]                               # deep inside the disc
try:
    ds.Shield(cbf).filter(inside, [0.0])
except ds.ShieldInfeasible as exc:
    # [-0.5  0.   0. ] [-62.83] -0.14
    print(exc.state, exc.best_input.round(2), round(exc.psi, 3))
result = ds.Shield(cbf, on_infeasible="best_effort").filter(inside, [0.0])
print(result.certified, result.feasible, round(result.psi, 3))     # False False -0.14
# [/infeasible]

# [margin]
plain = ds.Shield(cbf).filter([-1.2, 0.05, 0.0], [0.0])
robust = ds.Shield(cbf, margin=0.005).filter([-1.2, 0.05, 0.0], [0.0])
print(plain.u.round(3), robust.u.round(3), round(robust.psi, 6))   # [2.849] [6.133] 0.005
# [/margin]


# [custom]
class CandidateSolver:
    """Nearest permissive input among fixed candidate turn rates (a ProjectionSolver)."""

    name = "candidates"

    def __init__(self, barrier, candidates):
        self.barrier = barrier
        self.candidates = np.asarray(candidates, dtype=float)

    def solve(self, x, u_nominal):
        r = self.barrier.relative_degree
        psi = np.array([self.barrier.psi(r, x, [c]) for c in self.candidates])
        for k in np.argsort(np.abs(self.candidates - u_nominal[0]), kind="stable"):
            if psi[k] >= 0.0:
                return Projection(u=self.candidates[k : k + 1], psi=psi[k], found=True)
        k = int(np.argmax(psi))
        return Projection(u=self.candidates[k : k + 1], psi=psi[k], found=False)


shield = ds.Shield(cbf, solver=CandidateSolver(cbf, np.arange(-40.0, 41.0, 5.0)))
print(shield.filter([-1.2, 0.05, 0.0], [0.0]).u)        # [-5.]
# [/custom]

# [compiled]
controller = ds.SafeController(system, cbf, unicycle.nominal, delay=1)
print(controller.backend)            # compiled (python if no C compiler is found)
with tempfile.TemporaryDirectory() as folder:
    files = controller.export_c(folder)
    print(sorted(p.name for p in files))
# ['ds_config.h', 'ds_core.c', 'ds_core.h', 'ds_filter.c', 'ds_functions.c',
#  'ds_functions.h', 'ds_model.c', 'ds_model.h', 'ds_parts.h', 'ds_scalar.c',
#  'ds_scalar.h', 'ds_shield.h', 'ds_signature.c', 'ds_status.h', 'ds_step.c']
# [/compiled]
