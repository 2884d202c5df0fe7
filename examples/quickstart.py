"""Quick start: shield a nominal controller of your own system under a 2-step computation delay.

A point robot on a line with position p and velocity v (double integrator, T = 0.1) must
stay left of a wall at p = 2 (h = 2 - p >= 0, relative degree 2), while its nominal
controller wants to drive it to p = 3. The computation of each input takes tau = 2 steps.

Run: python examples/quickstart.py
"""

import numpy as np

import delayshield as ds

T = 0.1


def f(x, u):
    # Euler discretisation, written with plain arithmetic (np.* / ca.* functions work too).
    # (With the exact zero-order hold, p(t+1) depends on u(t) directly and h would have
    # relative degree 1; delayshield computes that for you and asks for 1 alpha.)
    return [x[0] + T * x[1], x[1] + T * u[0]]


def h(x):
    return 2.0 - x[0]


def nominal(x):
    # PD controller towards p = 3 (ignores the wall)
    return np.array([-2.0 * (x[0] - 3.0) - 2.5 * x[1]])


def main() -> None:
    system = ds.DiscreteSystem(f, n_x=2, n_u=1, input_bounds=(-4.0, 4.0), name="double integrator")
    barrier = ds.HighOrderCBF(system, h, alphas=[ds.Linear(0.3), ds.Linear(0.3)])
    print("relative degree:", barrier.relative_degree)

    tau = 2
    controller = ds.SafeController(system, barrier, nominal, delay=tau)
    traj = ds.simulate(system, controller, x0=[0.0, 0.0], steps=150, delay=tau)
    top = traj.states[:, 0].max()
    print(f"stop reason: {traj.stop_reason}, max position: {top:.4f} (wall at 2)")
    print(f"min h: {traj.min_h:.3e}, shield active on {int(traj.shield_active.sum())} steps")

    # The same nominal controller without the shield crosses the wall:
    p = np.zeros(2)
    buffer = [nominal(p)] * tau
    worst = 0.0
    for _ in range(150):
        buffer.append(nominal(p))
        p = system.step(p, buffer.pop(0))
        worst = max(worst, p[0])
    print(f"without shield, max position: {worst:.4f}")
    assert traj.is_safe and worst > 2.0


if __name__ == "__main__":
    main()
