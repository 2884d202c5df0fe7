"""A python-control model, an LQR nominal controller from control.dlqr, and a shield.

The paper's unicycle (eq. 22) is written as a python-control ``NonlinearIOSystem`` with
``dt = T``; :func:`delayshield.control.from_control` turns it into a ``DiscreteSystem``.
The LQR gain is designed with ``control.dlqr`` on the exact linearisation about driving
along the x-axis (lateral offset ``y`` and heading ``theta``; ``x`` is not controllable
and is left out). The LQR drives straight at the unit disc; the shield, compensating a
computation delay of 2 steps, steers it around.
"""

import control as ct
import numpy as np

import delayshield as ds
from delayshield.control import from_control, to_statespace

T, TAU = 0.05, 2


def update(t, x, u, params):
    v = params["V"]
    return np.array([x[0] + T * v * np.cos(x[2]), x[1] + T * v * np.sin(x[2]),
                     x[2] + T * u[0]])


plant = ct.nlsys(update, None, states=3, inputs=1, dt=T, params={"V": 1.0},
                 name="unicycle")
system = from_control(plant)

linear = to_statespace(system, [0.0, 0.0, 0.0], [0.0], dt=T)
lateral = np.ix_([1, 2], [1, 2])
K, _, poles = ct.dlqr(linear.A[lateral], linear.B[[1, 2], :], np.diag([10.0, 1.0]),
                      [[0.05]])
print("LQR gain on (y, theta):", np.round(K, 3).tolist(), "closed-loop poles:",
      np.round(np.abs(poles), 3).tolist())


def lqr(x):
    return -K @ x[1:3]


barrier = ds.HighOrderCBF(system, lambda x: x[0] ** 2 + x[1] ** 2 - 1.0,
                          alphas=[0.5, 0.5])
x0 = [-5.5, 0.5, 0.0]
controllers = {"no_shield": ds.UnshieldedController(system, barrier, lqr, delay=TAU),
               "compensated": ds.SafeController(system, barrier, lqr, delay=TAU)}
for mode, controller in controllers.items():
    traj = ds.simulate(system, controller, x0=x0, steps=400, delay=TAU)
    s = traj.summary()
    print(f"{mode:>12}: safe={traj.is_safe}, min h={s['min_h']:.4f}, shield active "
          f"{s['shield_active_steps']} steps, final y={traj.states[-1, 1]:+.4f}")
    if mode == "compensated":
        assert traj.is_safe
