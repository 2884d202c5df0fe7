"""The native fuzz battery (issue 18): run it under AddressSanitizer and UBSan.

Selected by ``DELAYSHIELD_FUZZ=1`` (skipped otherwise: it compiles a library per random
system); ``bash tests/sanitizer/run.sh`` runs it, with ``tests/test_native_caller.py`` (the
reproducer of the two-input SIGSEGV), on sanitized builds (:mod:`delayshield.native.build`).
A sanitizer report or a signal aborts the process: the run fails.

Cases (seeded, so every run tries the same ones):

* random systems: ``n_u`` in 1-3 double integrators with random coupling and a small
  nonlinearity, 1-5 barriers (discs and half-planes on the position, relative degree 2;
  velocity limits, relative degree 1), ``tau`` in 0-3, ``on_infeasible`` raise and
  best_effort, nominals traced into the library, run in Python between native calls, or
  IPOPT problems (``casadi.nlpsol``, ``Opti.to_function``) built and called earlier in the
  same process; each: a closed loop (every step reported certified re-checked in Python)
  and a batched filter on random states (each row equal to ``filter``, bit for bit);
* several controllers sharing one library, stepped in lockstep and from threads (each the
  same as alone);
* a highway-style case: ``ShieldWrapper(on_infeasible="best_effort")`` around a Gymnasium
  env with two tracked cars (states of the model), a random policy.

Each case appends one line to ``$DELAYSHIELD_FUZZ_RECORD`` (if set): what was tried and what
came out.
"""

from __future__ import annotations

import json
import os
import threading

import casadi as ca
import numpy as np
import pytest

import delayshield as ds
from delayshield import native

pytestmark = [
    pytest.mark.skipif(not os.environ.get("DELAYSHIELD_FUZZ"),
                       reason="the native fuzz battery runs with DELAYSHIELD_FUZZ=1 "
                              "(tests/sanitizer/run.sh, CI's sanitizer step)"),
    pytest.mark.skipif(native.find_compiler() is None, reason="no C compiler"),
]

T = 0.1


def record(case: str, **outcome) -> None:
    build = ",".join(native.sanitizers()) or "plain"
    line = json.dumps({"case": case, "build": build, **outcome}, default=str)
    print(line)
    path = os.environ.get("DELAYSHIELD_FUZZ_RECORD")
    if path:
        with open(path, "a") as fh:
            fh.write(line + "\n")


# -- IPOPT nominals, built and called before any compiled controller ---------------------
@pytest.fixture(scope="module")
def ipopt_nominals():
    """``n_u -> nominal``: an nlpsol (1 and 3 inputs) and an Opti function (2 inputs),
    each tracking a PD law inside the bounds, called once here (IPOPT loaded and run)."""
    opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes"}
    out = {}
    for n_u in (1, 2, 3):
        n_x = 2 * n_u
        if n_u == 2:
            opti = ca.Opti()
            u, x = opti.variable(n_u), opti.parameter(n_x)
            target = -0.8 * x[:n_u] - 1.2 * x[n_u:]
            opti.minimize(ca.sumsqr(u - target) + 1e-3 * ca.sumsqr(u))
            opti.subject_to(opti.bounded(-2.0, u, 2.0))
            opti.solver("ipopt", opts)
            f = opti.to_function("opti_nominal", [x], [u])

            def nominal(xv, f=f):
                return np.asarray(f(xv), dtype=float).reshape(-1)
        else:
            u, x = ca.SX.sym("u", n_u), ca.SX.sym("x", n_x)
            target = -0.8 * x[:n_u] - 1.2 * x[n_u:]
            solver = ca.nlpsol("nlp_nominal", "ipopt",
                               {"x": u, "p": x, "f": ca.sumsqr(u - target)}, opts)

            def nominal(xv, solver=solver, n_u=n_u):
                sol = solver(x0=np.zeros(n_u), p=xv, lbx=-2.0, ubx=2.0)
                return np.asarray(sol["x"], dtype=float).reshape(-1)
        assert np.all(np.isfinite(nominal(np.ones(n_x))))
        out[n_u] = nominal
    return out


# -- random systems -----------------------------------------------------------------------
def _disc(c, r):
    def h(x):  # outside the disc |p - c| = r (relative degree 2)
        return sum((x[j] - c[j]) ** 2 for j in range(len(c))) - r**2
    return h


def _plane(a, b):
    def h(x):  # a . p <= b (relative degree 2)
        return b - sum(a[j] * x[j] for j in range(len(a)))
    return h


def _speed(j, vmax):
    def h(x):  # |v_j| <= vmax (relative degree 1)
        return vmax**2 - x[j] ** 2
    return h


COMBOS = [(n_u, policy, kind) for n_u in (1, 2, 3) for policy in ("raise", "best_effort")
          for kind in ("traced", "python", "ipopt")]
"""Every input count with every policy and every kind of nominal: one case each."""
CASES = len(COMBOS)


def random_case(seed: int):
    """A random system, barriers, delay and goal for combination ``seed`` (seeded)."""
    rng = np.random.default_rng(seed)
    n_u, policy, nominal_kind = COMBOS[seed % len(COMBOS)]
    m = 1 + seed % 5
    tau = seed % 4
    coupling = rng.uniform(-0.3, 0.3, (n_u, n_u))
    eps = float(rng.uniform(0.0, 0.2))
    bounded = n_u > 1 or seed % 4 != 0  # one input: bounded or not
    umax = float(rng.uniform(1.5, 3.0))

    def f(x, u):
        p, v = x[:n_u], x[n_u:]
        drive = [u[i] + sum(coupling[i, j] * p[j] for j in range(n_u)) + eps * np.sin(p[i])
                 for i in range(n_u)]
        return [*(p[i] + T * v[i] for i in range(n_u)), *(v[i] + T * drive[i]
                                                         for i in range(n_u))]

    bounds = ([-umax] * n_u, [umax] * n_u) if bounded else None
    system = ds.DiscreteSystem(f, n_x=2 * n_u, n_u=n_u, input_bounds=bounds,
                               name=f"fuzz{seed}")
    barriers = []
    goal_of_first = rng.uniform(-2.0, 2.0, n_u)
    for i in range(m):
        kind = rng.choice(["disc", "plane", "speed"], p=[0.5, 0.3, 0.2])
        if kind == "disc":
            c = rng.uniform(-2.0, 2.0, n_u) if i else goal_of_first
            r = float(rng.uniform(0.3, 0.8))
            h = _disc(c, r)
            alphas = [float(rng.uniform(0.2, 0.8)), float(rng.uniform(0.2, 0.8))]
        elif kind == "plane":
            a = rng.normal(size=n_u)
            a /= np.linalg.norm(a)
            b = float(rng.uniform(2.5, 4.0))
            h = _plane(a, b)
            alphas = [float(rng.uniform(0.2, 0.8)), float(rng.uniform(0.2, 0.8))]
        else:
            j = int(rng.integers(0, n_u))
            vmax = float(rng.uniform(1.5, 3.0))
            h = _speed(n_u + j, vmax)
            alphas = [float(rng.uniform(0.2, 0.8))]
        barriers.append(ds.HighOrderCBF(system, h, alphas=[ds.Linear(a) for a in alphas],
                                        name=f"{kind}{i}"))
    # the nominal drives at the first barrier's disc (or across its plane): the shield acts
    goal = goal_of_first
    return rng, system, barriers, tau, policy, nominal_kind, goal


def _pd(n_u, goal):
    """PD towards ``goal``, up to 4 (beyond the input bounds: clipping is exercised too)."""
    def nominal(x):
        return np.clip(-0.8 * (x[:n_u] - goal) - 1.2 * x[n_u:], -4.0, 4.0)
    return nominal


def _shifted(nominal, goal):
    """An IPOPT nominal (PD towards the origin) moved to ``goal``."""
    offset = np.concatenate([goal, np.zeros_like(goal)])

    def shifted(x):
        return nominal(np.asarray(x, dtype=float) - offset)
    return shifted


def _start(rng, system, barriers, n_u):
    for _ in range(200):
        x0 = np.concatenate([rng.uniform(-3.0, 3.0, n_u), rng.uniform(-0.5, 0.5, n_u)])
        if all(b.in_safe_set(x0) for b in barriers):
            return x0
    return None


def _certified_steps_hold(ctrl, traj) -> int:
    """Every certified step: psi_r >= margin - tol at the returned input (Python check)."""
    shield = ctrl.shield
    checked = 0
    for t in np.flatnonzero(traj.certified):
        x = traj.predicted_states[t]
        assert shield.psi(x, traj.inputs[t]) >= shield.margin - shield.tol, t
        assert shield.within_bounds(traj.inputs[t])
        checked += 1
    return checked


def _batch_equals_filter(fast, shield, states, inputs) -> dict:
    """filter_batch against filter row by row (the same solver memory before each pass);
    under ``raise``, on the rows that do not raise, after checking that the batch names the
    first row that does."""
    memory = shield.solver_state()
    feasible, first_raise = [], None
    for k in range(states.shape[0]):
        try:
            fast.filter(states[k], inputs[k])
            feasible.append(k)
        except ds.ShieldInfeasible:
            first_raise = k if first_raise is None else first_raise
    if first_raise is not None:
        shield.set_solver_state(memory)
        with pytest.raises(ds.ShieldInfeasible, match=f"^row {first_raise} of "):
            fast.filter_batch(states, inputs)
    rows = np.asarray(feasible, dtype=int)
    shield.set_solver_state(memory)
    batch = fast.filter_batch(states[rows], inputs[rows])
    shield.set_solver_state(memory)
    for i, k in enumerate(rows):
        single = fast.filter(states[k], inputs[k])
        assert np.array_equal(batch.u[i], single.u) and batch.psi[i] == single.psi, k
        assert np.array_equal(batch.psi_values[i], single.psi_values), k
        assert (batch.modified[i], batch.certified[i], batch.feasible[i]) == (
            single.modified, single.certified, single.feasible), k
    for i in np.flatnonzero(batch.certified):
        assert shield.psi(states[rows[i]], batch.u[i]) >= shield.margin - shield.tol
        assert shield.within_bounds(batch.u[i])
    return {"rows": int(states.shape[0]), "raised_at": first_raise,
            "certified": int(batch.certified.sum()), "modified": int(batch.modified.sum()),
            "infeasible": int((~batch.feasible).sum())}


@pytest.mark.parametrize("seed", range(CASES))
def test_random_system_closed_loop_and_batch(seed, ipopt_nominals):
    rng, system, barriers, tau, policy, kind, goal = random_case(seed)
    n_u = system.n_u
    nominal = (_shifted(ipopt_nominals[n_u], goal) if kind == "ipopt" else _pd(n_u, goal))
    shield = ds.Shield(barriers, on_infeasible=policy)
    ctrl = ds.SafeController(system, barriers, nominal, delay=tau, shield=shield,
                             backend="compiled", trace_nominal=kind == "traced")
    x0 = _start(rng, system, barriers, n_u)
    label = f"random {seed}: n_u={n_u} m={len(barriers)} tau={tau} {policy} nominal={kind}"
    if x0 is None:
        record(label, outcome="no start state in C_hat found (skipped)")
        pytest.skip("no start state in C_hat")
    traj = ds.simulate(system, ctrl, x0, steps=20 if kind != "ipopt" else 6, delay=tau)
    checked = _certified_steps_hold(ctrl, traj)
    # the batched filter on random states: each row as filter answers it
    states = np.concatenate([rng.uniform(-3.5, 3.5, (24, n_u)), rng.uniform(-2, 2, (24, n_u))],
                            axis=1)
    inputs = rng.uniform(-4.0, 4.0, (24, n_u))
    batch = _batch_equals_filter(ctrl.compiled_filter, shield, states, inputs)
    sanitize = ",".join(native.sanitizers()) or "none"
    assert f" sanitize={sanitize} " in ctrl.compiled.library.signature
    record(label, steps=int(traj.inputs.shape[0]), stop=traj.stop_reason,
           certified_steps=checked, uncertified_steps=int((~traj.certified).sum()),
           shield_active=int(traj.shield_active.sum()), min_h=round(float(np.min(traj.h)), 4),
           batch=batch, backend=ctrl.backend, nominal_mode=ctrl.nominal_mode,
           outcome="no report, no signal")
    assert ctrl.backend == "compiled"


# -- several controllers on one library ---------------------------------------------------
def test_controllers_sharing_a_library_are_independent(ipopt_nominals):
    """Four controllers of one spec (one library, four capsules): in lockstep, from threads
    and alone, each gives the same trajectory."""
    _, system, barriers, tau, _, _, goal = random_case(10)
    n_u = system.n_u

    def make():
        return ds.SafeController(system, barriers, _pd(n_u, goal), delay=tau,
                                 backend="compiled",
                                 trace_nominal=False,
                                 shield=ds.Shield(barriers, on_infeasible="best_effort"))

    rng = np.random.default_rng(7)
    starts = [x for x in (_start(rng, system, barriers, n_u) for _ in range(4))
              if x is not None]
    ctrls = [make() for _ in starts]
    assert len({id(c.compiled.library) for c in ctrls}) == 1
    assert len({c.compiled.capsule for c in ctrls}) == len(ctrls)
    alone = [ds.simulate(system, make(), x0, 20, tau) for x0 in starts]
    # lockstep: one step of each in turn
    for c, x0 in zip(ctrls, starts, strict=True):
        c.reset(x0)
    xs = [x0.copy() for x0 in starts]
    for t in range(20):
        for k, c in enumerate(ctrls):
            step = c.step(xs[k])
            np.testing.assert_array_equal(step.u, alone[k].inputs[t])
            xs[k] = alone[k].states[t + 1]
    # threads: each its own controller, all at once
    results = [None] * len(starts)

    def worker(k):
        results[k] = ds.simulate(system, make(), starts[k], 20, tau)

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(len(starts))]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    for k, traj in enumerate(results):
        np.testing.assert_array_equal(traj.states, alone[k].states)
    record("shared library: 4 controllers, lockstep + threads", controllers=len(ctrls),
           outcome="identical to alone, no report, no signal")


# -- the highway-style case ---------------------------------------------------------------
def test_highway_style_two_cars_best_effort_random_policy():
    gym = pytest.importorskip("gymnasium")
    from delayshield.gym import ShieldWrapper

    v1, v2 = 0.5, 1.5  # the tracked cars' speeds (same lane ahead, next lane behind)
    START_SPEED, A_MAX = 2.6, 0.6  # too fast to brake behind car 0: best effort is needed

    def f(x, u):
        return [x[0] + T * x[2], x[1] + T * x[3], x[2] + T * u[0], x[3] + T * u[1],
                x[4] + T * v1, x[5], x[6] + T * v2, x[7]]

    system = ds.DiscreteSystem(f, n_x=8, n_u=2, input_bounds=([-A_MAX] * 2, [A_MAX] * 2),
                               name="highway")
    cars = [ds.HighOrderCBF(system, (lambda x, i=i: (x[0] - x[4 + 2 * i]) ** 2
                                     + 4.0 * (x[1] - x[5 + 2 * i]) ** 2 - 1.0),
                            alphas=[ds.Linear(0.3), ds.Linear(0.3)], name=f"car{i}")
            for i in range(2)]

    class TwoCars(gym.Env):
        """Ego point mass between two tracked cars; the agent's action is its acceleration."""

        def __init__(self):
            self.action_space = gym.spaces.Box(-A_MAX, A_MAX, (2,), dtype=np.float64)
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (8,), dtype=np.float64)
            self.x = np.zeros(8)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.x = np.array([0.0, 0.0, START_SPEED, 0.0, 4.0, 0.0, -4.0, 1.0])
            return self.x.copy(), {}

        def step(self, action):
            self.x = np.asarray(system.step(self.x, action), dtype=float)
            return self.x.copy(), 0.0, False, False, {}

    env = ShieldWrapper(TwoCars(), cars, on_infeasible="best_effort", backend="compiled")
    assert env.backend == "compiled"
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    counts = {"steps": 0, "active": 0, "uncertified": 0}
    min_h = np.inf
    for _ in range(120):
        obs, _, _, _, info = env.step(env.action_space.sample())
        counts["steps"] += 1
        counts["active"] += bool(info["shield_active"])
        counts["uncertified"] += not info["certified"]
        if info["certified"]:
            assert env.shield.psi(info["x_predicted"], info["u"]) >= -env.shield.tol
        min_h = min(min_h, min(float(b.h(obs)) for b in cars))
    assert counts["active"] > 0 and counts["uncertified"] > 0  # best effort was exercised
    record("highway-style: 2 tracked cars, ShieldWrapper best_effort, random policy",
           **counts, min_h=min_h, outcome="no report, no signal")
