"""Your plant, your MPC, the runtime: the end-to-end example of "Running for real".

A cart on a rail (position, velocity; the input is the acceleration, |u| <= 2) must stay
left of a wall at x = 1 while an MPC written with CasADi's Opti drives it to x = 1.5,
beyond the wall (the MPC knows nothing of the wall: the shield does). The MPC is slow
(IPOPT, milliseconds per solve), so it runs in a worker process and the shield runs at
every instant on the exactly predicted state.

Run: python realtime_own_plant.py [--clock real|virtual] [--steps N]

``--clock real`` (default) runs on the wall clock with the process executor; the test
suite runs it with ``--clock virtual`` (simulated time, the measured time of each solve).
"""

import argparse

import casadi as ca
import numpy as np

import delayshield as ds
from delayshield.runtime import Runtime, RuntimeConfig
from delayshield.runtime.latency import measure_latency, suggest_delay

T = 0.05  # sampling period (s)


# [model]
def f(x, u):
    """The model x(t + 1) = f(x(t), u(t)): forward Euler (the position feels u one step
    later, so the wall barrier has relative degree 2: two alphas)."""
    return [x[0] + T * x[1], x[1] + T * u[0]]


system = ds.DiscreteSystem(f, n_x=2, n_u=1, input_bounds=(-2.0, 2.0), name="cart")
barrier = ds.HighOrderCBF(system, lambda x: 1.0 - x[0], [0.05, 0.2], name="wall")
# [/model]


# [plant]
class CartOnRail:
    """The plant the runtime drives (the :class:`~delayshield.runtime.Plant` protocol).

    On hardware ``read_state`` samples the sensors at the instant and ``apply`` writes the
    actuator, which holds the value until the next instant. This one simulates the cart,
    with a little friction the model does not have.
    """

    def __init__(self, x0):
        self.x = np.array(x0, dtype=float)

    def read_state(self):
        return self.x.copy()                        # x(k), sampled now

    def apply(self, u):
        a = float(u[0]) - 0.02 * self.x[1]           # held until instant k + 1
        self.x = np.array([self.x[0] + T * self.x[1], self.x[1] + T * a])
# [/plant]


# [mpc]
class CartMPC:
    """An Opti MPC to ``target``: min sum (x0 - target)^2 + 0.1 v^2 + 0.01 u^2, |u| <= 2.

    ``casadi.Opti`` objects do not pickle, and the process executor sends the nominal to
    its workers: ``__getstate__`` sends the parameters and ``__setstate__`` builds the
    problem again in the worker (once per worker, not per call).
    """

    def __init__(self, horizon=20, target=1.5):
        self.horizon, self.target = horizon, target
        opti = ca.Opti()
        X, U = opti.variable(2, horizon + 1), opti.variable(1, horizon)
        x0 = opti.parameter(2)
        opti.subject_to(X[:, 0] == x0)
        cost = 0
        for k in range(horizon):
            opti.subject_to(X[:, k + 1] == ca.vertcat(*f(X[:, k], U[:, k])))
            cost += ((X[0, k + 1] - target) ** 2 + 0.1 * X[1, k + 1] ** 2
                     + 0.01 * U[0, k] ** 2)
        opti.subject_to(opti.bounded(-2.0, U, 2.0))
        opti.minimize(cost)
        opti.solver("ipopt", {"print_time": False},
                    {"print_level": 0, "sb": "yes", "warm_start_init_point": "yes"})
        self._opti, self._U, self._x0 = opti, U, x0

    def __call__(self, x):
        self._opti.set_value(self._x0, x)
        sol = self._opti.solve()
        self._opti.set_initial(self._U, sol.value(self._U))   # warm start the next call
        return np.atleast_1d(sol.value(self._U))[:1]

    def __getstate__(self):
        return {"horizon": self.horizon, "target": self.target}

    def __setstate__(self, state):
        self.__init__(**state)
# [/mpc]


def latency_states(mpc, count=40):
    """x0 and the states of a model run under the MPC (it warm-starts along it)."""
    x = np.zeros(2)
    states = [x]
    for _ in range(count - 1):
        x = system.step(x, np.clip(mpc(x), -2.0, 2.0))
        states.append(x)
    return states


# [run]
def main(clock="real", steps=100):
    mpc = CartMPC()
    profile = measure_latency(mpc, latency_states(CartMPC()))
    # tau_h covers the 0.999 quantile plus a slack: the computation starts after its
    # instant's fast stage and must arrive before its slot's (here 10 % of the period)
    tau_h = suggest_delay(profile, T, 0.999, margin=0.1 * T)
    print(f"MPC latency p50 {1e3 * profile.p50:.2f} ms, "
          f"p99.9 {1e3 * profile.p999:.2f} ms: tau_h = {tau_h}")
    executor = "process" if clock == "real" else "simulated"
    config = RuntimeConfig(period=T, shield_delay=1, nominal_delay=tau_h,
                           executor=executor)
    runtime = Runtime(system, barrier, mpc, config)
    telemetry = runtime.run(CartOnRail([0.0, 0.0]), steps)
    s = telemetry.summary()
    print(f"{clock} clock: safe={s['safe']}, max x = {telemetry.states[:, 0].max():.4f} "
          f"(wall at 1), deadline misses {s['deadline_misses']}, uncertified steps "
          f"{s['uncertified_steps']}, shield active on {s['shield_active_steps']} steps")
    return telemetry


if __name__ == "__main__":  # the process executor starts its workers with 'spawn'
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clock", choices=("real", "virtual"), default="real")
    parser.add_argument("--steps", type=int, default=100)
    args = parser.parse_args()
    main(args.clock, args.steps)
# [/run]
