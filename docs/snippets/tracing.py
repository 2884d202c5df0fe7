import math

import casadi as ca
import numpy as np

import delayshield as ds

T = 0.05


# numpy and casadi math trace alike
def f_numpy(s, u):
    return [s[0] + T * np.cos(s[2]), s[1] + T * np.sin(s[2]), s[2] + T * u[0]]


def f_casadi(s, u):
    return [s[0] + T * ca.cos(s[2]), s[1] + T * ca.sin(s[2]), s[2] + T * u[0]]


a = ds.DiscreteSystem(f_numpy, n_x=3, n_u=1)
b = ds.DiscreteSystem(f_casadi, n_x=3, n_u=1)
print(np.allclose(a.step([0, 0, 0.3], [1.0]), b.step([0, 0, 0.3], [1.0])))   # True

# matrices: @ on the 1-D state works
A = np.array([[1.0, T], [0.0, 1.0]])
B = np.array([0.0, T])
linear = ds.DiscreteSystem(lambda x, u: A @ x + B * u[0], n_x=2, n_u=1)
print(linear.step([1.0, 2.0], [3.0]))                                        # [1.1  2.15]


# a branch on the state: np.where (or ca.if_else), never a Python `if`
def f_saturating(x, u):
    return [x[0] + T * np.where(x[0] > 1.0, 0.5 * u[0], u[0])]


sat = ds.DiscreteSystem(f_saturating, n_x=1, n_u=1)
print(sat.step([2.0], [1.0]), sat.step([0.0], [1.0]))   # [2.025] [0.05]

# math.cos cannot see a symbol: the trace detects it and refuses the model
try:
    ds.DiscreteSystem(lambda s, u: [s[0] + T * math.cos(s[2]), s[1], s[2] + T * u[0]],
                      n_x=3, n_u=1)
except ds.TracingError as exc:
    print(str(exc)[:46])   # f(x, u) produced a NaN constant while tracing

# the trace leaves CasADi's global numpy mode as it found it
print(ca.GlobalOptions.getNumpyMode())      # 0 (CasADi's default)
