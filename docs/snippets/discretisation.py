import delayshield as ds


def double_integrator(x, u):
    return [x[1], u[0]]          # dp/dt = v, dv/dt = a


for method in ("euler", "rk4", "exact_zoh_linear"):
    system = ds.DiscreteSystem.from_continuous(double_integrator, n_x=2, n_u=1, dt=0.1,
                                               method=method)
    # h = 2 - p as a CasADi expression
    r = ds.relative_degree(system, 2.0 - system.x_sym[0])
    wall = ds.HighOrderCBF(system, lambda x: 2.0 - x[0], alphas=[0.3] * r)
    print(method, wall.relative_degree, system.step([0.0, 0.0], [1.0]).round(12))
# euler 2 [0.  0.1]
# rk4 1 [0.005 0.1  ]
# exact_zoh_linear 1 [0.005 0.1  ]
