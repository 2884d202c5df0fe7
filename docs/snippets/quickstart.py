import numpy as np

import delayshield as ds

T = 0.1
system = ds.DiscreteSystem(lambda x, u: [x[0] + T * x[1], x[1] + T * u[0]],
                           n_x=2, n_u=1, input_bounds=(-4.0, 4.0))
barrier = ds.HighOrderCBF(system, lambda x: 2.0 - x[0],
                          alphas=[ds.Linear(0.3), ds.Linear(0.3)])
def nominal(x):
    return np.array([-2 * (x[0] - 3) - 2.5 * x[1]])


controller = ds.SafeController(system, barrier, nominal, delay=2)
traj = ds.simulate(system, controller, x0=[0.0, 0.0], steps=150, delay=2)
print(traj.is_safe, round(traj.states[:, 0].max(), 6))   # True 2.0 (the wall is at 2)
