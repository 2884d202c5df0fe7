import numpy as np

import delayshield as ds
from delayshield.systems import unicycle

system = unicycle.make_system()
cbf = unicycle.make_barrier(system)

# [modes]
tau = 2
controllers = {
    "compensated": ds.SafeController(system, cbf, unicycle.nominal, delay=tau),
    "uncompensated": ds.SafeController(system, cbf, unicycle.nominal, delay=tau,
                                       mode="uncompensated"),
    "augmented": ds.AugmentedController(system, cbf, unicycle.nominal, delay=tau),
    "no_shield": ds.UnshieldedController(system, cbf, unicycle.nominal, delay=tau),
}
for mode, controller in controllers.items():
    traj = ds.simulate(system, controller, unicycle.X0, steps=600, delay=tau)
    print(f"{mode:13} {traj.stop_reason:19} steps={traj.steps:3} min_h={traj.min_h:+.3f} "
          f"first_unsafe={traj.first_unsafe_step}")
# compensated   completed           steps=600 min_h=+0.000 first_unsafe=None
# uncompensated no_permissive_input steps=176 min_h=-0.359 first_unsafe=100
# augmented     completed           steps=600 min_h=+0.000 first_unsafe=None
# no_shield     completed           steps=600 min_h=-1.000 first_unsafe=94
# [/modes]

# [step2]
controller = ds.SafeController(system, cbf, unicycle.nominal, delay=3)
initial = controller.reset(unicycle.X0)       # u(-3), u(-2), u(-1), oldest first
print(initial.ravel().round(3))               # [-12.5    -6.25   -2.394]
x_tau = np.concatenate([unicycle.X0, initial.ravel()])
print(ds.in_induced_safe_set(cbf, x_tau))     # True: [x(0), u(-3..-1)] is in C_hat_tau
# [/step2]

# [independent]
reference = ds.simulate(system, ds.SafeController(system, cbf, unicycle.nominal, delay=0),
                        unicycle.X0, steps=600, delay=0)
for tau in (1, 2, 3):
    controller = ds.SafeController(system, cbf, unicycle.nominal, delay=tau)
    traj = ds.simulate(system, controller, unicycle.X0, steps=600, delay=tau)
    print(tau, np.array_equal(traj.states, reference.states))   # True, three times
# [/independent]

# [mismatch]
controller = ds.SafeController(system, cbf, unicycle.nominal, delay=1)
traj = ds.simulate(system, controller, unicycle.X0, steps=600, delay=2)   # plant: tau = 2
print(traj.stop_reason, traj.first_unsafe_step)                  # no_permissive_input 104
# [/mismatch]

# [pieces]
predictor = ds.Predictor(system, tau=2)
predictor.reset([[0.0], [0.0]])               # u(t-2), u(t-1)
print(predictor.predict([0.0, 0.0, 0.0]))     # [0.1 0.  0. ]: two steps straight ahead
predictor.push([20.0])                        # u(t) was sent: the oldest input leaves
print(predictor.buffer.ravel())               # [ 0. 20.]

aug = ds.augment(system, 2)     # F_tau of eq. 9, state [x, y, theta, v1, v2]
lifted = ds.HighOrderCBF(aug, aug.lift(unicycle.h), alphas=[0.5] * 4)
print(aug.n_x, lifted.relative_degree)        # 5 4: r + tau (Prop. 1)
# [/pieces]
