import numpy as np

import delayshield as ds
from delayshield.identify import identify
from delayshield.systems import pendulum

# [fit]
plant = pendulum.make_system()                     # stands in for a plant without a model
rng = np.random.default_rng(0)
X = rng.uniform([-0.8, -4.0], [0.8, 4.0], size=(2000, 2))
U = rng.uniform(-15.0, 15.0, size=(2000, 1))
X_next = np.array([plant.step(x, u) for x, u in zip(X, U, strict=True)])

# theta(t+1) = theta + T omega does not depend on u: fix that weight at zero
mask = [[True, True, False, True],                 # features x[0], x[1], u[0], 1
        [True, True, True, True]]
model = identify((X, U, X_next), mask=mask, input_bounds=(-15.0, 15.0), name="affine")
print(np.round(model.A, 4).tolist(), np.round(model.B, 4).ravel().tolist())
print(f"validation RMS {np.round(model.validation.rms, 5).tolist()}, w = {model.w:.4f}")
# [[1.0, 0.05], [0.4599, 0.995]] [0.0, 0.05]
# validation RMS [0.0, 0.00608], w = 0.0162

exact = identify((X, U, X_next), [lambda x, u: x[1], lambda x, u: np.sin(x[0]),
                                  lambda x, u: u[0]])
print((np.round(exact.weights, 6) + 0.0).tolist(), f"w = {exact.w:.1e}")
# [[0.05, 0.0, 0.0], [-0.005, 0.4905, 0.05]] w = 8.9e-16
# [/fit]

# [margin]
region = ([-0.45, -3.0], [0.45, 3.0])              # where the loop will stay
Xv = rng.uniform(*region, size=(1000, 2))
Uv = rng.uniform(-15.0, 15.0, size=(1000, 1))
validation = (Xv, Uv, np.array([plant.step(x, u) for x, u in zip(Xv, Uv, strict=True)]))
model = identify((X, U, X_next), mask=mask, validation=validation,
                 input_bounds=(-15.0, 15.0))
barrier = pendulum.make_barrier(model.system, alphas=(0.5, 0.5))   # |theta| <= 0.4
tau = 2
margin = model.robust_margin(barrier, tau, region)
print(f"w = {model.w:.4f}, delta = {margin.delta:.4f}")
for delta in (0.0, margin.delta):
    ctrl = ds.SafeController(model.system, barrier, pendulum.nominal, delay=tau,
                             shield=ds.Shield(barrier, margin=delta))
    traj = ds.simulate(plant, ctrl, pendulum.X0, steps=150, delay=tau)   # the true plant
    print(f"margin {delta:.4f}: max |theta| = {np.abs(traj.states[:, 0]).max():.4f}")
# w = 0.0078, delta = 0.0236
# margin 0.0000: max |theta| = 0.4045
# margin 0.0236: max |theta| = 0.2599
# [/margin]
