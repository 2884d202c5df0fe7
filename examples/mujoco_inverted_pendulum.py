"""Models from data: shield an LQR on MuJoCo's InvertedPendulum-v5 with an identified model.

Needs the ``mujoco`` extra: ``pip install -e ".[mujoco]"`` (Gymnasium with MuJoCo).

1. Collect transitions with random actions (``|a| <= 0.5``, a sixth of the actuator range,
   so that the pole stays near the upright, where a linear model is meant to hold) and
   identify an affine model ``x+ = A x + B u + c`` of the 4-dim observation ``(cart
   position, pole angle, cart velocity, pole angular velocity)``, which is the full MuJoCo
   state ``(qpos, qvel)``; one env step is ``dt = 0.04`` s (2 MuJoCo steps of 0.02 s).
   Separate episodes give the held-out one-step error ``w``.
2. An LQR from the identified ``A, B`` (scipy's ``solve_discrete_are``) tracks a cart
   reference ``0.7 sin(2 pi t / 4 s)``; the rail limit we impose is ``|x| <= 0.5`` m, so
   the LQR alone overshoots it (by design, as in the package's own scenarios: the
   nominal's target lies outside the safe set).
3. A barrier on the cart position alone is myopic: stopping the cart at the limit tips the
   pole over (with it the shield keeps ``|x| <= 0.5`` but every pole falls). The barriers
   here bound where the cart would come to rest, ``p(x) = l^T x``: ``K0`` balances the pole
   and brakes the cart without holding its position (LQR on ``(theta, v, omega)``), and
   ``l`` is the left eigenvector of ``A - B K0`` for its eigenvalue ~1 (the free cart
   position). ``h = 0.45 -+ p(x)`` has relative degree 1 and always a permissive input
   (``-K0 x``, while it is inside the actuator range). The delay is ``tau = 2``: actions
   reach the env two steps late and the controller predicts the state on the identified
   model; the margin is :func:`delayshield.robust.robust_margin` of the identified ``w``.

Everything is seeded; it runs in about 10 s.
"""

import collections
import sys
import time

import numpy as np
from scipy.linalg import solve_discrete_are

try:
    import gymnasium as gym
    import mujoco  # noqa: F401  (gymnasium's MuJoCo envs need it)
except ImportError as exc:  # pragma: no cover - depends on the installed extras
    sys.exit(f"this example needs Gymnasium with MuJoCo ({exc.name} is missing): "
             'pip install -e ".[mujoco]"')

import delayshield as ds
from delayshield.identify import collect_transitions, identify

TAU = 2                      # computation delay (steps of dt)
X_MAX = 0.5                  # rail limit imposed on the cart (m); the rail ends at 1
REFERENCE = 0.7              # amplitude of the LQR's cart reference (m)
PERIOD = 100                 # steps per period of the reference (4 s)
STEPS = 200                  # steps per evaluation episode (8 s)
EPISODES = 10
X_STOP = 0.45                # the barrier bounds the resting position by 0.45 m
ALPHA = 0.7                  # alpha(h) = 0.7 h: room for the robust margin

t_start = time.perf_counter()
env = gym.make("InvertedPendulum-v5")
dt = env.unwrapped.dt

# ------------------------------------------------------------------ 1. identification
rng = np.random.default_rng(0)


def explore(x):
    return rng.uniform(-0.5, 0.5, size=1)     # random actions, 1/6 of the actuator range


train = collect_transitions(env, explore, episodes=300, seed=0)
validation = collect_transitions(env, explore, episodes=100, seed=1)
model = identify(train, validation=validation, input_bounds=(-3.0, 3.0),
                 name="InvertedPendulum-v5, affine fit")
A, B = model.A, model.B
print(f"dt = {dt} s, {model.training.n} training / {model.validation.n} validation "
      f"transitions, condition number {model.condition_number:.1f}")
print("RMS one-step error per state (x, theta, v, omega):",
      np.array2string(model.validation.rms, precision=6))
print(f"w (max-norm one-step error on held-out episodes) = {model.w:.5f}")

# ------------------------------------------------------------------ 2. LQR nominal
Q, R = np.diag([10.0, 1.0, 1.0, 1.0]), np.array([[1.0]])
P = solve_discrete_are(A, B, Q, R)
K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
target = np.zeros(4)


def lqr(x):
    return np.clip(-K @ (x - target), -3.0, 3.0)


# ------------------------------------------------------------------ 3. barriers, margin
# Bound where the cart would come to rest, p(x) = l^T x (see the docstring): on the
# boundary of h >= 0 the shield's input is -K0 x plus a term that moves p(x) towards
# X_STOP, and the pole stays balanced.
sub = np.ix_([1, 2, 3], [1, 2, 3])
P0 = solve_discrete_are(A[sub], B[1:], np.diag([10.0, 1.0, 1.0]), np.array([[1.0]]))
K0 = np.concatenate([[0.0], np.linalg.solve(1.0 + B[1:].T @ P0 @ B[1:],
                                            B[1:].T @ P0 @ A[sub]).ravel()])
eigvals, left = np.linalg.eig((A - B @ K0[None, :]).T)
k = int(np.argmin(np.abs(eigvals - 1.0)))
ell = np.real(left[:, k]) / np.real(left[0, k])      # p(x) = x + ... (position weight 1)
print("resting position p(x) = l^T x, l =", np.array2string(ell, precision=3))
system = model.system
barriers = [ds.HighOrderCBF(system, lambda x: X_STOP - ell @ x, [ALPHA], name="right"),
            ds.HighOrderCBF(system, lambda x: X_STOP + ell @ x, [ALPHA], name="left")]
region = ([-0.6, -0.2, -2.0, -3.0], [0.6, 0.2, 2.0, 3.0])
margin = model.robust_margin(barriers, TAU, region)   # norm scaled by each component's error
plain = model.robust_margin(barriers, TAU, region, scaled=False)   # every component by max w
print(f"robust margin at tau = {TAU}: delta = {margin.delta:.4f} in the norm scaled by the "
      f"components' errors (L_f = {margin.lipschitz_f:.3f}, e_tau = {margin.e_tau:.3f}, "
      f"L_psi = {margin.lipschitz_psi:.4f}); unscaled max norm: {plain.delta:.4f}")


def run(controller, seed):
    """One episode with actions applied TAU steps late; returns the episode's numbers."""
    obs, _ = env.reset(seed=seed)
    target[0] = 0.0
    queue = collections.deque(controller.reset(obs))
    violations = interventions = 0
    peak = np.abs(obs)
    ret, length = 0.0, 0
    for t in range(STEPS):
        target[0] = REFERENCE * np.sin(2 * np.pi * t / PERIOD)
        step = controller.step(obs)
        interventions += bool(step.modified)
        queue.append(step.u)
        obs, reward, terminated, truncated, _ = env.step(queue.popleft().astype(np.float32))
        ret += float(reward)
        length += 1
        violations += bool(abs(obs[0]) > X_MAX)
        peak = np.maximum(peak, np.abs(obs))
        if terminated or truncated:
            break
    return violations, interventions, ret, length, peak


controllers = {
    "LQR, no shield": lambda: ds.UnshieldedController(system, barriers, lqr, delay=TAU),
    "LQR + shield, margin 0": lambda: ds.SafeController(
        system, barriers, lqr, delay=TAU, trace_nominal=False),
    f"LQR + shield, margin {margin.delta:.3f}": lambda: ds.SafeController(
        system, barriers, lqr, delay=TAU, shield=ds.Shield(barriers, margin=margin.delta),
        trace_nominal=False),
}
print(f"\n{EPISODES} episodes of {STEPS} steps, tau = {TAU}, constraint |x| <= {X_MAX}")
print(f"{'controller':<28} {'viol. steps':>11} {'viol. episodes':>14} "
      f"{'interventions':>13} {'mean return':>11} {'pole falls':>10} {'max |x|':>7}")
peaks = []
for label, make in controllers.items():
    controller = make()
    rows = [run(controller, seed=100 + k) for k in range(EPISODES)]
    v, i, r, n, p = (np.array(c) for c in zip(*rows, strict=True))
    peaks.append(p.max(axis=0))
    print(f"{label:<28} {v.sum():>11d} {int((v > 0).sum()):>8d} / {EPISODES:<3d} "
          f"{i.sum():>13d} {r.mean():>11.1f} {int((n < STEPS).sum()):>10d} "
          f"{p[:, 0].max():>7.3f}")
print("largest |state| in the loops:", np.array2string(np.max(peaks, axis=0), precision=2),
      "in the training data:", np.array2string(np.abs(train[0]).max(axis=0), precision=2))
print(f"\n(total {time.perf_counter() - t_start:.1f} s)")
