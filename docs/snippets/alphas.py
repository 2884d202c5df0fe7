import numpy as np

import delayshield as ds
from delayshield.systems import unicycle

# [kinds]
linear = ds.Linear(0.5)                         # alpha(l) = 0.5 l
saturating = ds.Tanh(0.5, scale=2.0)            # slope 0.5 at 0, |alpha| < 1
custom = ds.Custom(lambda level: 0.3 * level + 0.2 * np.arctan(level), name="arctan")
print(linear(2.0), round(float(saturating(2.0)), 4), round(float(custom(2.0)), 4))
# 1.0 0.7616 0.8214

# functions that are not valid alphas are refused
for make in (lambda: ds.Linear(1.5),                     # a > 1 breaks alpha(l) <= l
             lambda: ds.Custom(lambda v: 0.5 * v + 0.1),  # alpha(0) != 0
             lambda: ds.Custom(lambda v: v**2)):          # not increasing for v < 0
    try:
        make()
    except ds.NotClassKError as exc:
        print(type(exc).__name__)                 # NotClassKError (three times)
# [/kinds]

# [gains]
system = unicycle.make_system()
for a in (0.1, 0.3, 0.5, 1.0):
    cbf = unicycle.make_barrier(system, alphas=[a, a])
    controller = ds.SafeController(system, cbf, unicycle.nominal, delay=1)
    traj = ds.simulate(system, controller, unicycle.X0, steps=600, delay=1)
    first, last = traj.shield_windows()[0]
    cost = np.sum(traj.states[:, 1] ** 2)
    print(f"a={a}: min h={traj.min_h:.1e}, shield active t={first}..{last - 1}, "
          f"cost={cost:.1f}")
# a=0.1: min h=7.8e-03, shield active t=69..140, cost=40.0
# a=0.3: min h=7.2e-09, shield active t=86..143, cost=33.1
# a=0.5: min h=4.4e-16, shield active t=89..144, cost=33.0
# a=1.0: min h=0.0e+00, shield active t=91..145, cost=33.0
# [/gains]

# [saturation]
tight = unicycle.make_barrier(system, alphas=[ds.Tanh(0.5, 0.5), ds.Tanh(0.5, 0.5)])
print(tight.levels(unicycle.X0), tight.in_safe_set(unicycle.X0))
# [29.5    -0.2975] False
# [/saturation]
