import numpy as np

import delayshield as ds
from delayshield.robust import estimate_model_error, robust_margin
from delayshield.systems import cruise, pendulum
from delayshield.validity import check_barrier

# [margin]
scenario = cruise.make_scenario()                  # ACC, h = D - 1.8 v, tau = 3 below
system, barriers = scenario.system, list(scenario.barriers)
w, tau = 0.02, 3                                   # |x_plant(t+1) - f(x, u)|_i <= w
region = ([0.0, 0.0], [30.0, 100.0])               # box of (v, D) the loop stays in
m = robust_margin(system, barriers, w, tau, region)  # proven (method="interval")
print(f"thresholds c={m.details[0].thresholds.round(4).tolist()} "
      f"Delta_tau={m.prediction_term:.4f} delta={m.delta:.4f}")
# thresholds c=[0.0, 0.056] Delta_tau=0.0408 delta=0.0968

push = np.array([w, -w])                           # the plant drifts towards the lead
for margin in (0.0, m):                 # m: the RobustMargin itself, with its checks
    ctrl = ds.SafeController(system, barriers, scenario.nominal, delay=tau,
                             shield=ds.Shield(barriers, margin=margin))
    traj = ds.simulate(system, ctrl, scenario.x0, steps=300, delay=tau,
                       disturbance=lambda t, x: push)
    print(f"margin {ctrl.shield.margin:.4f}: safe={traj.is_safe}, min h={traj.min_h:.3f}")
print(f"checked: region left at {traj.left_region_at}, "  # the last run's (RobustMargin)
      f"d outside W at {int(traj.model_error_exceeded.sum())} steps, "
      f"inputs in {ctrl.shield.input_bounds}")
# margin 0.0000: safe=False, min h=-0.484
# margin 0.0968: safe=True, min h=0.000
# checked: region left at None, d outside W at 0 steps, inputs in ([-6.0], [2.0])
# [/margin]

# [estimate]
rng = np.random.default_rng(0)
X = rng.uniform([0.0, 0.0], [30.0, 100.0], size=(2000, 2))
U = rng.uniform(-6.0, 2.0, size=(2000, 1))
X_next = np.array([system.step(x, u) for x, u in zip(X, U, strict=True)])
X_next += rng.uniform(-w, w, size=X_next.shape)    # logged plant data
est = estimate_model_error(system, (X, U, X_next))
print(f"w={est.w:.5f} held-out={est.holdout_w:.5f} underestimates={est.underestimates}")
# w=0.02000 held-out=0.01998 underestimates=False
# [/estimate]

# [check]
plant = pendulum.make_system()                     # |torque| <= 15, |theta| <= 0.4
check = check_barrier(plant, pendulum.make_barrier(plant), ([-0.4, -4.0], [0.4, 4.0]),
                      samples=1000, T=pendulum.T)
print(f"{check.empty} of {check.in_c_hat} states of C_hat without a permissive input; "
      f"worst at omega={check.worst_states[0, 1]:.2f}")
print(ds.Linear.from_rate(10.0, 0.05))             # a = 1 - exp(-0.5)
# 302 of 692 states of C_hat without a permissive input; worst at omega=3.96
# Linear(a=0.3934693402873666)
# [/check]
