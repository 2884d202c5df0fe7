import numpy as np

import delayshield as ds

T = 0.1
system = ds.DiscreteSystem(lambda x, u: [x[0] + T * x[1], x[1] + T * u[0]],
                           n_x=2, n_u=1, input_bounds=(-1.0, 1.0))   # braking at most 1


def nominal(x):
    return np.array([-2 * (x[0] - 3) - 2.5 * x[1]])


for a in (0.1, 0.3, 1.0):
    wall = ds.HighOrderCBF(system, lambda x: 2.0 - x[0], alphas=[a, a])
    controller = ds.SafeController(system, wall, nominal, delay=2)
    traj = ds.simulate(system, controller, x0=[0.0, 1.0], steps=150, delay=2)
    print(a, traj.stop_reason, traj.stop_step, round(traj.states[:, 0].max(), 3))
# 0.1 completed None 2.0
# 0.3 no_permissive_input 6 0.75
# 1.0 no_permissive_input 11 1.56
