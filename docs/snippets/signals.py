"""Exogenous signals: a point robot behind an obstacle that moves (docs/signals.rst).

Run: python docs/snippets/signals.py
"""

import numpy as np

import delayshield as ds

T = 0.1
BRAKE = 2.0  # the obstacle decelerates at most this hard (m/s^2)

# The obstacle's position and velocity p = [q, q_dot], measured every step. Two declared
# predictors for p over the delay and the barrier's horizon:
constant_velocity = ds.ExogenousSignal.constant_velocity(1, dt=T, name="obstacle")
worst_case = ds.ExogenousSignal.custom(
    lambda p: [p[0] + T * p[1], np.maximum(p[1] - T * BRAKE, 0.0)], 2, name="obstacle")


def f(x, u):  # a double integrator: position, velocity; the input is the acceleration
    return [x[0] + T * x[1], x[1] + T * u[0]]


def h(x, p):  # stay 0.5 m behind the obstacle
    return p[0] - x[0] - 0.5


def nominal(z):  # drive to x = 10 whatever is in the way
    return np.array([1.5 * (10.0 - z[0]) - 2.0 * z[1]])


# The true obstacle drives at 0.5 m/s from x = 3 and brakes at 2 m/s^2 to a stop at
# t = 6 s: a change the constant-velocity predictor does not foresee.
steps, tau = 150, 3
speed = np.array([0.5 if t < 60 else max(0.5 - BRAKE * T * (t - 60), 0.0)
                  for t in range(steps + 1)])
position = 3.0 + T * np.concatenate([[0.0], np.cumsum(speed[:-1])])
signal = np.column_stack([position, speed])

for name, predictor in [("constant velocity", constant_velocity),
                        ("worst case", worst_case)]:
    system = ds.DiscreteSystem.with_signal(f, n_x=2, n_u=1, signal=predictor,
                                           input_bounds=(-3.0, 3.0))
    barrier = ds.HighOrderCBF(system, h, alphas=[0.2, 0.2])  # relative degree 2
    controller = ds.SafeController(system, barrier, nominal, delay=tau)
    traj = ds.simulate(system, controller, [0.0, 0.0], steps, tau, signal=signal)
    print(f"{name:>17}: n_x = {system.n_x} (x: {system.n_plant}, p: {system.n_p}), "
          f"certified: {traj.certified.all()}, min h = {traj.min_h:+.3e}, "
          f"final gap = {signal[-1, 0] - traj.states[-1, 0]:.3f} m")

# In your own loop, each step takes the measured signal as p=:
step = controller.step(traj.states[-1, :2], p=signal[-1])
print("u =", step.u.round(4).tolist(), "certified:", step.certified)
