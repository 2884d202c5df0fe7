"""The process-wide CasADi construction lock (issue 18: building from several threads).

Controllers, shields and solvers built from several threads at once equal the same objects
built one after the other (every input of every step, bit for bit); construction runs
under :data:`delayshield.casadi_lock` and the per-step path does not take it.
"""

from __future__ import annotations

import os
import threading

import casadi as ca
import numpy as np
import pytest

import delayshield as ds
from delayshield import native
from delayshield._casadi_lock import CASADI_LOCK

T = 0.1
GOAL = np.array([1.0, 0.8])
IPOPT = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes"}


def _model():
    """A two-input double integrator with a little coupling, one disc to avoid."""
    def f(x, u):
        return [x[0] + T * x[2], x[1] + T * x[3],
                x[2] + T * (u[0] + 0.1 * np.sin(x[1])), x[3] + T * (u[1] - 0.1 * x[0])]

    system = ds.DiscreteSystem(f, n_x=4, n_u=2, input_bounds=([-2.0, -2.0], [2.0, 2.0]),
                               name="coupled")
    disc = ds.HighOrderCBF(system, lambda x: (x[0] - GOAL[0]) ** 2 + (x[1] - GOAL[1]) ** 2
                           - 0.25, alphas=[ds.Linear(0.4), ds.Linear(0.6)], name="disc")
    return system, [disc]


def _pd(x):
    return np.clip(-0.8 * (x[:2] - GOAL) - 1.2 * x[2:], -4.0, 4.0)


def _ipopt_nominal():
    """An IPOPT tracking of the PD law (an nlpsol of this thread's own)."""
    u, x = ca.SX.sym("u", 2), ca.SX.sym("x", 4)
    target = -0.8 * (x[:2] - GOAL) - 1.2 * x[2:]
    solver = ca.nlpsol("nominal", "ipopt", {"x": u, "p": x, "f": ca.sumsqr(u - target)}, IPOPT)

    def nominal(xv):
        return np.asarray(solver(x0=np.zeros(2), p=xv, lbx=-2.0, ubx=2.0)["x"],
                          dtype=float).reshape(-1)
    return nominal


STARTS = [np.array([-1.0, -0.6, 0.3, 0.2]), np.array([-0.8, 1.5, 0.2, -0.1]),
          np.array([2.2, -0.4, -0.1, 0.3]), np.array([-1.5, 0.5, 0.4, 0.0])]


def _run(k, shared, backend):
    """Build (from the shared model, or a model of its own) and simulate case ``k``."""
    system, barriers = shared if shared is not None else _model()
    if k % 2:
        with ds.casadi_lock:  # own CasADi construction alongside the package's
            nominal = _ipopt_nominal()
    else:
        nominal = _pd
    ctrl = ds.SafeController(system, barriers, nominal, delay=1 + k % 2, backend=backend,
                             trace_nominal=False,
                             shield=ds.Shield(barriers, on_infeasible="best_effort"))
    traj = ds.simulate(system, ctrl, STARTS[k], 15, ctrl.delay)
    assert traj.stop_reason == "completed"
    psi = ctrl.shield.psi(traj.predicted_states[-1], traj.inputs[-1])
    return traj.states, traj.inputs, psi, int(traj.shield_active.sum())


def _in_threads(work, n):
    results, errors = [None] * n, []

    def run(k):
        try:
            results[k] = work(k)
        except BaseException as exc:  # reported below, with the thread's case
            errors.append((k, exc))

    threads = [threading.Thread(target=run, args=(k,)) for k in range(n)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors, errors
    return results


@pytest.mark.parametrize("shared", [True, False], ids=["shared-model", "own-model"])
def test_controllers_built_from_threads_equal_sequential_builds(shared):
    model = _model() if shared else None
    alone = [_run(k, model, "python") for k in range(4)]
    together = _in_threads(lambda k: _run(k, model, "python"), 4)
    for (xs, us, psi, _), (xs_t, us_t, psi_t, _) in zip(alone, together, strict=True):
        np.testing.assert_array_equal(xs_t, xs)
        np.testing.assert_array_equal(us_t, us)
        assert psi_t == psi
    # the runs did something: all safe, and the shield acted on some inputs
    barrier = _model()[1][0]
    assert all(barrier.h(x) >= 0 for xs, *_ in alone for x in xs)
    assert sum(active for *_, active in alone) > 0


@pytest.mark.skipif(native.find_compiler() is None, reason="no C compiler")
def test_compiled_controllers_built_from_threads_equal_sequential_builds():
    model = _model()
    alone = [_run(k, model, "compiled") for k in (0, 2)]  # one library (delay 1), cached
    together = _in_threads(lambda i: _run(2 * i, model, "compiled"), 2)
    for (xs, us, *_), (xs_t, us_t, *_) in zip(alone, together, strict=True):
        np.testing.assert_array_equal(xs_t, xs)
        np.testing.assert_array_equal(us_t, us)


def test_construction_runs_under_the_lock():
    seen = []

    def h(x):
        seen.append(CASADI_LOCK._lock._is_owned())  # traced while the barrier is built
        return 1.0 - x[0] ** 2

    system = ds.DiscreteSystem(lambda x, u: [x[0] + T * u[0]], n_x=1, n_u=1, name="line")
    barrier = ds.HighOrderCBF(system, h, alphas=[0.5])
    assert seen and all(seen)
    assert not CASADI_LOCK._lock._is_owned()  # released after construction
    # re-entrant: a construction inside a held lock (as constructors nest) goes through
    with ds.casadi_lock, ds.casadi_lock:
        shield = ds.Shield(barrier)
    # psi_1(0, u) = 0.5 - (T u)^2: a nominal 10 is projected to sqrt(50)
    assert shield.filter([0.0], [10.0]).u[0] == pytest.approx(np.sqrt(50.0), abs=1e-6)


def test_a_construction_waits_for_the_lock_and_a_step_does_not():
    system, barriers = _model()
    ctrl = ds.SafeController(system, barriers, _pd, delay=1, backend="python")
    built, warm, stepped = threading.Event(), threading.Event(), []

    def build():
        ds.Shield(barriers)
        built.set()

    def run():
        x = STARTS[0]
        ctrl.reset(x)
        for _ in range(10):
            u = ctrl.step(x).u
            stepped.append(u)
            x = system.step(x, u)

    def step():
        run()  # the first calls of this thread allocate its memory (under the lock)
        warm.set()
        run()  # the same steps again: no lock taken

    stepper = threading.Thread(target=step)
    stepper.start()
    assert warm.wait(60)
    with ds.casadi_lock:
        builder = threading.Thread(target=build)
        builder.start()
        stepper.join(60)
        assert not stepper.is_alive()  # stepped while the lock is held
        assert not built.is_set()  # the construction waits for the lock
    builder.join(60)
    assert built.is_set()
    np.testing.assert_array_equal(stepped[10:], stepped[:10])


@pytest.mark.skipif(not hasattr(os, "fork"), reason="POSIX fork")
def test_a_forked_child_gets_a_free_lock():
    held, release = threading.Event(), threading.Event()

    def hold():
        with ds.casadi_lock:
            held.set()
            release.wait(60)

    holder = threading.Thread(target=hold)
    holder.start()
    assert held.wait(60)
    try:
        pid = os.fork()
        if pid == 0:  # the child: its copy of the lock must be free (its holder is gone)
            os._exit(0 if CASADI_LOCK.acquire(timeout=10) else 1)
        _, status = os.waitpid(pid, 0)
    finally:
        release.set()
        holder.join()
    assert os.waitstatus_to_exitcode(status) == 0


def test_warnings_of_guarded_constructors_point_at_the_caller():
    """The lock is taken inside the constructors (no wrapper frame): a warning's stacklevel
    still names the line that called them."""
    system = ds.DiscreteSystem(lambda x, u: [x[0] + T * x[1], x[1] + T * u[0]], n_x=2, n_u=1,
                               name="di")
    with pytest.warns(ds.PassThroughWarning) as passed:
        ds.Shield([])
    with pytest.warns(ds.EffectiveDegreeWarning) as degree:
        ds.HighOrderCBF(system, lambda x: 1.0 - x[0], alphas=[0.5, 0.5, 0.5],
                        relative_degree=3)
    assert {w.filename for w in (*passed, *degree)} == {__file__}
