"""delayshield.systems.mpc: the IPOPT MPC nominal of the unicycle, alone and shielded."""

from __future__ import annotations

import pickle
import warnings

import casadi as ca
import numpy as np
import pytest

import delayshield as ds
from delayshield.errors import InvalidInputError, NonFiniteError
from delayshield.systems import unicycle
from delayshield.systems.mpc import DEFAULT_U_MAX, UnicycleMPC, make_mpc

N = 10  # a short horizon keeps the file fast


@pytest.fixture(scope="module")
def closed_loop():
    """200 steps of the plain loop x(t+1) = f(x(t), MPC(x(t))) from the paper's x0."""
    system = unicycle.make_system()
    mpc = make_mpc(N)
    x = unicycle.X0.copy()
    states, inputs = [x], []
    for _ in range(200):
        u = mpc(x)
        inputs.append(u)
        x = system.step(x, u)
        states.append(x)
    return np.array(states), np.array(inputs), mpc


def test_mpc_tracks_the_x_axis(closed_loop):
    states, _, mpc = closed_loop
    assert mpc.last_stats["success"]
    settled = np.flatnonzero(np.abs(states[:, 1]) >= 0.05).max() + 1
    assert settled <= 40  # |y| < 0.05 from step ~23 (1.2 s) on, and stays there
    assert np.abs(states[-1, 1]) < 1e-6 and np.abs(states[-1, 2]) < 1e-6
    assert np.all(np.diff(states[:, 0]) > 0)  # moving forward along the axis


def test_unshielded_mpc_drives_through_the_obstacle(closed_loop):
    """It is obstacle-unaware: on the x-axis it crosses the unit disc (h < 0) near the
    origin; the shield is what keeps the state safe."""
    states, _, _ = closed_loop
    h = states[:, 0] ** 2 + states[:, 1] ** 2 - 1.0
    assert h.min() < -0.99
    assert np.abs(states[h.argmin(), :2]).max() < 0.05


def test_input_bounds_are_respected(closed_loop):
    _, inputs, _ = closed_loop
    assert inputs.shape == (200, 1)
    assert np.all(np.abs(inputs) <= DEFAULT_U_MAX + 1e-9)
    tight = UnicycleMPC(N, u_max=2.0)
    system = unicycle.make_system()
    x = unicycle.X0.copy()
    for _ in range(10):
        u = tight(x)
        assert abs(u[0]) <= 2.0 + 1e-7
        x = system.step(x, u)
    assert tight(unicycle.X0)[0] == pytest.approx(-2.0, abs=1e-6)  # the bound is active


def test_first_call_is_deterministic_and_reset_restores_it():
    a, b = UnicycleMPC(N), UnicycleMPC(N)
    ua = a(unicycle.X0)
    assert ua.shape == (1,) and ua.dtype == np.float64
    assert np.array_equal(ua, b(unicycle.X0))
    a(np.array([-5.0, 0.2, -0.3]))  # moves the warm start
    a.reset()
    assert np.array_equal(a(unicycle.X0), ua)


def test_pickle_round_trip_gives_the_same_input():
    mpc = UnicycleMPC(N, q_y=2.0, u_max=15.0)
    clone = pickle.loads(pickle.dumps(mpc))
    assert clone.parameters() == mpc.parameters()
    x = np.array([-4.0, 0.3, 0.1])
    assert np.array_equal(clone(x), mpc(x))
    used = pickle.loads(pickle.dumps(mpc))  # after calls: parameters only, a cold start
    assert np.array_equal(used(x), UnicycleMPC(N, q_y=2.0, u_max=15.0)(x))


def test_as_function_is_the_cold_start_solve():
    mpc = UnicycleMPC(N)
    fn = mpc.as_function()
    assert fn.name() == "unicycle_mpc" and fn.n_in() == 1 and fn.numel_out(0) == 1
    for x in (unicycle.X0, np.array([-3.0, -0.4, 0.2])):
        mpc.reset()
        assert float(fn(x)) == pytest.approx(mpc(x)[0], abs=1e-9)


def test_solver_failure_returns_the_last_iterate():
    mpc = UnicycleMPC(N, max_iter=1)
    u = mpc(unicycle.X0)
    assert not mpc.last_stats["success"]
    assert mpc.last_stats["return_status"] == "Maximum_Iterations_Exceeded"
    assert np.isfinite(u).all() and u.shape == (1,)


class _FailingSolver:
    """Stands in for an IPOPT instance that fails with a NaN iterate."""

    def __init__(self):
        self.calls = 0

    def __call__(self, **args):
        self.calls += 1
        return {"x": np.full(args["x0"].shape, np.nan), "lam_g": None, "lam_x": None}

    def stats(self):
        return {"success": False, "return_status": "Restoration_Failed", "iter_count": 3}


def test_non_finite_failure_raises_nonfinite_error(monkeypatch):
    mpc = UnicycleMPC(N)
    mpc(unicycle.X0)
    warm, cold = _FailingSolver(), _FailingSolver()
    monkeypatch.setattr(mpc, "_warm_solver", warm)
    monkeypatch.setattr(mpc, "_cold_solver", cold)
    with pytest.raises(NonFiniteError, match=r"Restoration_Failed.*not finite"):
        mpc(unicycle.X0)
    assert warm.calls == cold.calls == 1  # the warm start failed, then the cold one
    assert mpc._plan is None and not mpc.last_stats["success"]
    monkeypatch.undo()
    assert mpc(unicycle.X0)[0] == UnicycleMPC(N)(unicycle.X0)[0]  # a cold start again
    assert not mpc.last_stats["warm"]


def test_a_failed_warm_start_is_solved_again_cold(monkeypatch):
    mpc = UnicycleMPC(N)
    x1 = np.array([-5.0, 0.4, -0.1])
    mpc(unicycle.X0)
    mpc(x1)
    assert mpc.last_stats["warm"] and mpc.last_stats["success"]
    warm = _FailingSolver()
    monkeypatch.setattr(mpc, "_warm_solver", warm)
    u = mpc(x1)
    assert warm.calls == 1 and not mpc.last_stats["warm"] and mpc.last_stats["success"]
    assert np.array_equal(u, UnicycleMPC(N)(x1))


def test_warm_start_matches_the_cold_solution():
    mpc, x = UnicycleMPC(N), np.array([-5.0, 0.4, -0.1])
    mpc(unicycle.X0)
    warm = mpc(x)
    assert mpc.last_stats["warm"]
    assert warm[0] == pytest.approx(UnicycleMPC(N)(x)[0], abs=1e-6)


@pytest.mark.parametrize("kwargs", [
    {"horizon": 0}, {"horizon": 2.0}, {"T": 0.0}, {"V": -1.0}, {"q_y": -1.0}, {"r": 0.0},
    {"u_max": 0.0}, {"u_max": np.nan}, {"max_iter": 0}, {"tol": np.inf}, {"T": True},
])
def test_bad_parameters_are_refused(kwargs):
    with pytest.raises(InvalidInputError):
        UnicycleMPC(**kwargs)


def test_bad_states_are_refused():
    mpc = UnicycleMPC(N)
    with pytest.raises(InvalidInputError):
        mpc([0.0, 1.0])
    with pytest.raises(InvalidInputError):
        mpc([np.nan, 0.0, 0.0])


def test_unbounded_input():
    mpc = UnicycleMPC(N, u_max=np.inf)
    assert np.isfinite(mpc(unicycle.X0)).all()


# --------------------------------------------------------------------------- shielded
def test_safe_controller_with_the_ipopt_function_notes_it_runs_in_python(
        unicycle_system, unicycle_barrier):
    fn = UnicycleMPC(N).as_function()
    note = ("nominal 'unicycle_mpc' calls IPOPT (not code-generable): it runs in Python "
            "between the compiled prediction and shield")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ctrl = ds.SafeController(unicycle_system, unicycle_barrier, fn, delay=1)
    assert [str(w.message) for w in caught] == [note]
    assert caught[0].category is RuntimeWarning
    assert caught[0].filename == __file__  # points at the caller
    with pytest.warns(RuntimeWarning, match="calls IPOPT"):
        ds.SafeController(unicycle_system, unicycle_barrier, fn, delay=1)
    assert ctrl.nominal_mode == "python"
    traj = ds.simulate(unicycle_system, ctrl, unicycle.X0, 20, 1)
    assert traj.is_safe and traj.stop_reason == "completed"
    assert ctrl.nominal_mode == "python"
    assert np.isfinite(traj.states).all()


def test_python_backend_gives_no_note(unicycle_system, unicycle_barrier):
    fn = UnicycleMPC(N).as_function()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ctrl = ds.SafeController(unicycle_system, unicycle_barrier, fn, delay=1,
                                 backend="python")
    assert ctrl.nominal_mode == "python"


def test_a_callback_nominal_is_named_in_the_note(unicycle_system, unicycle_barrier):
    class Gain(ca.Callback):
        def __init__(self):
            ca.Callback.__init__(self)
            self.construct("gain", {})

        def get_n_in(self):
            return 1

        def get_n_out(self):
            return 1

        def get_sparsity_in(self, i):
            return ca.Sparsity.dense(3, 1)

        def get_sparsity_out(self, i):
            return ca.Sparsity.dense(1, 1)

        def eval(self, arg):
            return [-25.0 * arg[0][1] - 10.0 * arg[0][2]]

    gain = Gain()
    x = ca.MX.sym("x", 3)
    fn = ca.Function("policy", [x], [gain(x)])
    with pytest.warns(RuntimeWarning, match="^nominal 'policy' calls a callback "):
        ctrl = ds.SafeController(unicycle_system, unicycle_barrier, fn, delay=1)
    assert ctrl.nominal_mode == "python"
    assert ctrl.reset(unicycle.X0).round(3).tolist() == [[-12.5]]


@pytest.mark.parametrize("kind", ["unicycle", "tracking"])
def test_one_mpc_called_from_threads_at_once_does_not_crash(kind):
    """The runtime's thread executor calls one nominal from several workers: the calls of
    one MPC are serialized (a CasADi solver called from two threads at once crashed with a
    SIGSEGV), each returning what a fresh MPC returns at that state."""
    import threading

    from delayshield.systems import double_integrator as di
    from delayshield.systems.mpc import TrackingMPC

    if kind == "unicycle":
        def make():
            return UnicycleMPC(N)
        states = [np.array([-2.0, 0.1 * k, 0.05 * k]) for k in range(4)]
    else:
        def make():
            return TrackingMPC(di.make_system(), [4.0, 0.0, 0.0, 0.0], Q=[1, 1, 0.1, 0.1],
                               R=0.1, horizon=N)
        states = [di.X0 + 0.1 * k for k in range(4)]
    cold = [make()(x) for x in states]
    shared, got, errors = make(), [[] for _ in states], []

    def work(k):
        try:
            for _ in range(8):
                got[k].append(shared(states[k]))
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(len(states))]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors
    for k in range(len(states)):  # warm or cold, each call solves the problem at its state
        for u in got[k]:
            np.testing.assert_allclose(u, cold[k], atol=1e-5)
