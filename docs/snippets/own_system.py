from collections import deque

import numpy as np
from scipy.integrate import solve_ivp

import delayshield as ds

# [system]
g, length, damping = 9.81, 1.0, 0.2


def pendulum(x, u):
    """dx/dt for x = (angle, angular velocity) and u = torque / (m l^2)."""
    theta, omega = x[0], x[1]
    return [omega, -g / length * np.sin(theta) - damping * omega + u[0]]


system = ds.DiscreteSystem.from_continuous(pendulum, n_x=2, n_u=1, dt=0.05, method="rk4",
                                           input_bounds=(-15.0, 15.0), name="pendulum")
print(system)
# DiscreteSystem(name='pendulum', n_x=2, n_u=1, input_bounds=([-15.0], [15.0]))
# [/system]

# [barriers]
limit = 0.8
upper = ds.HighOrderCBF(system, lambda x: limit - x[0], alphas=[0.3], name="theta <= 0.8")
lower = ds.HighOrderCBF(system, lambda x: x[0] + limit, alphas=[0.3],
                        name="theta >= -0.8")
print(upper.relative_degree)   # 1: with the input held over the period, it acts at once
# [/barriers]


# [nominal]
def nominal(x):
    # computed-torque PD law towards 1.2 rad, beyond the limit: the shield has to stop it
    return np.array([g / length * np.sin(x[0]) + 20.0 * (1.2 - x[0]) - 6.0 * x[1]])
# [/nominal]


# [controller]
tau = 2
controller = ds.SafeController(system, [upper, lower], nominal, delay=tau)
# [/controller]

# [simulate]
traj = ds.simulate(system, controller, x0=[0.0, 0.0], steps=200, delay=tau)
print(traj.stop_reason, traj.is_safe)     # completed True
print(round(traj.states[:, 0].max(), 9))  # 0.8
print(traj.shield_windows())              # [(3, 200)]: active from step 3 on
print(traj.summary()["shield_active_steps"])  # 197
# [/simulate]


# [loop]
def plant_step(x, u):
    """The 'real' pendulum: an adaptive ODE solver over one period, input held."""
    sol = solve_ivp(lambda t, z: pendulum(z, u), (0.0, 0.05), x, rtol=1e-10, atol=1e-12)
    return sol.y[:, -1]


x = np.array([0.0, 0.0])
pipeline = deque(controller.reset(x))      # Step 2: u(-2), u(-1), oldest first
worst = np.inf
for _ in range(200):
    decision = controller.step(x)          # Steps 3-5 on the measured x(t)
    pipeline.append(decision.u)            # u(t) leaves the controller ...
    x = plant_step(x, pipeline.popleft())  # ... while the plant applies u(t - tau)
    worst = min(worst, limit - x[0], x[0] + limit)
print(worst > 0)                           # True (about 1e-7: RK4 vs the ODE solver)
# [/loop]
