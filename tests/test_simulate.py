"""simulate() and Trajectory: time indices, projected vs clipped shield activity, a run that
cannot start, and the closed-loop states of certified runs in C_hat_tau."""

from __future__ import annotations

import numpy as np
import pytest

import delayshield as ds
from delayshield.simulate import clipped_to_bounds
from delayshield.systems import SCENARIOS, unicycle


@pytest.fixture(scope="module")
def paper():
    system = unicycle.make_system()
    return system, unicycle.make_barrier(system)


def test_arrays_are_indexed_by_computation_time_windows_by_plant_time(paper):
    """With an exact model the compensated states do not depend on tau; the shield's
    activity, indexed by computation time t (deciding for x(t + tau)), moves by -tau, and
    in plant time t + tau it does not move at all."""
    system, barrier = paper
    runs = {}
    for tau in (0, 2, 5):
        ctrl = ds.SafeController(system, barrier, unicycle.nominal, delay=tau)
        runs[tau] = ds.simulate(system, ctrl, unicycle.X0, 600, tau)
    ref = runs[0]
    assert ref.shield_windows() == ref.shield_windows(time="plant") == [(90, 146)]
    assert np.array_equal(ref.applied_shield_active, ref.shield_active)
    for tau, traj in runs.items():
        assert np.array_equal(traj.states, ref.states)
        assert traj.shield_windows() == [(90 - tau, 146 - tau)]
        assert traj.shield_windows(time="plant") == [(90, 146)]
        assert np.array_equal(traj.applied_shield_active, ref.shield_active)
        # inputs[t] is applied at t + tau: applied_inputs is the same series shifted
        assert np.array_equal(traj.applied_inputs[tau:], traj.inputs[: 600 - tau])
        assert np.array_equal(traj.applied_inputs, ref.applied_inputs)
    with pytest.raises(ds.InvalidInputError, match="time"):
        ref.shield_windows(time="wall")


def _wall(backend: str):
    """A double integrator with |u| <= 4 and a wall at p = 2, driven towards p = 1.9 by a
    PD law so strong that its output leaves the bounds far from the wall."""
    T = 0.1
    system = ds.DiscreteSystem(lambda x, u: [x[0] + T * x[1], x[1] + T * u[0]], n_x=2, n_u=1,
                               input_bounds=(-4.0, 4.0))
    barrier = ds.HighOrderCBF(system, lambda x: 2.0 - x[0], alphas=[0.1, 0.1])
    ctrl = ds.SafeController(system, barrier,
                             lambda x: np.array([-20 * (x[0] - 1.9) - 9 * x[1]]),
                             delay=1, backend=backend)
    return system, ds.simulate(system, ctrl, [-8.0, 0.0], 150, 1)


@pytest.mark.parametrize("backend", ["python", "auto"])
def test_clipping_to_the_bounds_is_not_counted_as_projection(backend):
    _, traj = _wall(backend)
    assert traj.is_safe
    assert np.array_equal(traj.clipped | traj.projected, traj.shield_active)
    assert not np.any(traj.clipped & traj.projected)
    n_clip, n_proj = int(traj.clipped.sum()), int(traj.projected.sum())
    # far from the wall u_H (198 at first) is only clipped to the bound 4; nearer the
    # wall the barrier decides the input
    assert (n_clip, n_proj) == (6, 55)
    assert np.all(np.abs(traj.inputs[traj.clipped, 0]) == 4.0)
    assert np.all(np.abs(traj.nominal_inputs[traj.clipped, 0]) > 4.0)
    assert np.all(np.abs(traj.inputs[traj.projected, 0]) < 4.0)
    first = int(np.argmax(traj.projected))
    assert np.all(traj.clipped[:first] == traj.shield_active[:first])  # clipping came first


def test_both_backends_agree_on_clipped_and_projected():
    _, a = _wall("python")
    _, b = _wall("auto")
    assert np.array_equal(a.clipped, b.clipped) and np.array_equal(a.projected, b.projected)


def test_clipped_to_bounds_rule():
    system = ds.DiscreteSystem(lambda x, u: [x[0] + u[0] + u[1]], 1, 2,
                               input_bounds=([-1.0, -2.0], [1.0, 2.0]))
    u = np.array([[1.0, 0.5], [0.5, 2.0], [1.0, 2.0], [0.0, 0.0]])
    uh = np.array([[5.0, 0.5], [0.5, 9.0], [3.0, 3.0], [0.0, 0.0]])
    assert clipped_to_bounds(u, uh, system).tolist() == [True, True, True, False]
    # the barrier moved the input off the clipped candidate: a projection
    assert clipped_to_bounds(np.array([[0.9, 0.5]]), np.array([[5.0, 0.5]]),
                             system).tolist() == [False]
    free = ds.DiscreteSystem(lambda x, u: [x[0] + u[0]], 1, 1)
    assert clipped_to_bounds(np.array([[1.0]]), np.array([[5.0]]), free).tolist() == [False]


def test_an_unsafe_initial_state_can_end_the_run_with_a_stop_reason(paper):
    system, barrier = paper
    ctrl = ds.SafeController(system, barrier, unicycle.nominal, delay=2)
    inside = [0.0, 0.5, 0.0]
    with pytest.raises(ds.UnsafeInitialStateError, match="C_hat"):
        ds.simulate(system, ctrl, inside, 50, 2)
    traj = ds.simulate(system, ctrl, inside, 50, 2, on_unsafe_start="stop")
    assert traj.stop_reason == "unsafe_initial_state" and traj.stop_step == 0
    assert traj.steps == 0 and traj.states.tolist() == [inside]
    assert traj.h.tolist() == [pytest.approx(-0.75)] and not traj.is_safe
    assert traj.shield_windows() == [] and traj.clipped.shape == (0,)
    with pytest.raises(ds.InvalidInputError, match="on_unsafe_start"):
        ds.simulate(system, ctrl, inside, 50, 2, on_unsafe_start="ignore")


def test_certified_closed_loop_states_are_in_c_hat_tau_by_default():
    """The shield certifies psi_r >= -1e-9 (round-off on the boundary), so the buffered
    inputs of a certified run may have psi_r slightly below zero: with tol = 0 many of the
    double integrator's closed-loop states are rejected, with the default (the shield's
    certification tolerance) none is."""
    sc = SCENARIOS["double_integrator"]()
    tau = 2
    ctrl = ds.SafeController(sc.system, sc.barriers, sc.nominal, tau)
    traj = ds.simulate(sc.system, ctrl, sc.x0, sc.steps, tau)
    assert traj.stop_reason == "completed" and traj.certified.all()
    inputs = np.vstack([traj.initial_inputs, traj.inputs])
    barrier = sc.barriers[0]
    x_taus = [np.concatenate([traj.states[t], inputs[t : t + tau].ravel()])
              for t in range(traj.steps)]
    strict = sum(not ds.in_induced_safe_set(barrier, x, tol=0.0) for x in x_taus)
    default = sum(not ds.in_induced_safe_set(barrier, x) for x in x_taus)
    assert strict > 20 and default == 0, (strict, default)
    assert ds.in_induced_safe_set.__defaults__ == (ds.Shield(barrier).tol,)


# --------------------------------------------------------------------------- recovery
def _cbfpy_acc(T=0.1):
    """cbfpy's adaptive cruise control (its ACC demo): z = (v_f, v_l, D), drag
    0.1 + 5 v + 0.25 v^2 on a 1650 kg car, wheel force within +-0.3 m g,
    h = D - 1.8 v_f - (v_l - v_f)^2 / (2 0.3 g) (relative degree 1), Euler at T."""
    m, g = 1650.0, 9.81

    def f(z, u):
        drag = 0.1 + 5.0 * z[0] + 0.25 * z[0] ** 2
        return [z[0] + T * (u[0] - drag) / m, z[1], z[2] + T * (z[1] - z[0])]

    system = ds.DiscreteSystem(f, 3, 1, input_bounds=(-0.3 * m * g, 0.3 * m * g), name="acc")
    a = ds.Linear.from_rate(1.0, T)
    barrier = ds.HighOrderCBF(
        system, lambda z: z[2] - 1.8 * z[0] - (z[1] - z[0]) ** 2 / (2 * 0.3 * g), [a],
        name="acc")
    nominal = lambda z: np.array([np.clip(m * 1.0 * (24.0 - z[0]), -0.3 * m * g,  # noqa: E731
                                          0.3 * m * g)])
    return system, barrier, nominal, a.a


@pytest.mark.parametrize("tau", [0, 2])
def test_cbfpy_adaptive_cruise_control_recovers_from_outside_the_safe_set(tau):
    """From h(z0) = -4.72 (cbfpy's start outside the safe set) the same condition drives
    the state back: psi_1 >= 0 gives h(t+1) >= (1 - a) h(t), so h(t) >= (1 - a)^t h(0)
    at every step, every input certified; flagged as recovering until h >= 0."""
    system, barrier, nominal, a = _cbfpy_acc()
    z0 = np.array([20.0, 14.0, 0.0])
    z0[2] = 1.8 * 20.0 + 36.0 / (2 * 0.3 * 9.81) - 4.72          # h(z0) = -4.72
    assert barrier.h(z0) == pytest.approx(-4.72)
    ctrl = ds.SafeController(system, barrier, nominal, delay=tau)
    with pytest.raises(ds.UnsafeInitialStateError):
        ctrl.reset(z0)
    traj = ds.simulate(system, ctrl, z0, 400, tau, on_unsafe_start="recover")
    assert traj.stop_reason == "completed" and traj.certified.all()
    t = np.arange(traj.h.size)
    assert np.all(traj.h >= (1 - a) ** t * traj.h[0] - 1e-9)
    back = traj.recovered_at
    assert back is not None and traj.recovering[:back].all() and not traj.recovering[back:].any()
    assert traj.h[back] >= -1e-9 and np.all(traj.h[back:] >= -1e-9)
    assert not ctrl.recovering


def test_cbfpy_point_robot_recovers_from_outside_its_obstacle_barrier():
    """cbfpy's point robot and moving obstacle (its demo's default start: robot at rest at
    the origin, obstacle at (1, 1, 1) moving at (-0.5, -0.6, -0.7)): h_1 = distance -
    2 s of closing speed - radii - padding = -0.95 at the start, relative degree 1 in the
    force (alpha 3 h in continuous time); it dodges and h_1(t) >= (1 - a)^t h_1(0)."""
    T = 0.01
    a = ds.Linear.from_rate(3.0, T)

    def f(z, u):
        return ([z[i] + T * z[3 + i] for i in range(3)]
                + [z[3 + i] + T * u[i] for i in range(3)]
                + [z[6 + i] + T * z[9 + i] for i in range(3)] + [z[9 + i] for i in range(3)])

    system = ds.DiscreteSystem(f, 12, 3, name="point robot")

    def h1(z):
        d = [z[6 + i] - z[i] for i in range(3)]
        dist = np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
        closing = -sum((z[9 + i] - z[3 + i]) * d[i] for i in range(3)) / dist
        return dist - 2.0 * closing - 0.6

    barrier = ds.HighOrderCBF(system, h1, [a], name="h_1")
    z0 = np.array([0, 0, 0, 0, 0, 0, 1, 1, 1, -0.5, -0.6, -0.7], dtype=float)
    assert barrier.h(z0) == pytest.approx(-0.946, abs=1e-3)
    ctrl = ds.SafeController(system, barrier, lambda z: -1.0 * z[0:3] - 1.0 * z[3:6], delay=1)
    traj = ds.simulate(system, ctrl, z0, 900, 1, on_unsafe_start="recover")
    assert traj.stop_reason == "completed" and traj.certified.all()
    t = np.arange(traj.h.size)
    assert np.all(traj.h >= (1 - a.a) ** t * traj.h[0] - 1e-9)
    assert traj.recovered_at is not None and traj.h[-1] >= 0


def test_recovery_of_a_relative_degree_two_barrier_follows_the_deficit_bound():
    """The wall (h = 1 - p, alphas 0.1) from p = 1.2 at rest: both levels start negative.
    Their deficits m_j = max(0, -psi_j) obey m(t+1) <= M m(t), M = [[1 - a1, 1], [0,
    1 - a2]]: h(t) >= -(M^t m(0))_0 at every step, and the loop returns to C_hat."""
    T, a1, a2 = 0.1, 0.1, 0.1
    system = ds.DiscreteSystem(lambda x, u: [x[0] + T * x[1], x[1] + T * u[0]], 2, 1,
                               input_bounds=(-2.0, 2.0))
    barrier = ds.HighOrderCBF(system, lambda x: 1 - x[0], [a1, a2])
    x0 = np.array([1.2, 0.0])
    m = np.maximum(0.0, -barrier.levels(x0))
    assert np.all(m > 0)
    ctrl = ds.SafeController(system, barrier, lambda x: np.array([2.0]), delay=1)
    traj = ds.simulate(system, ctrl, x0, 400, 1, on_unsafe_start="recover")
    assert traj.stop_reason == "completed" and traj.certified.all()
    M = np.array([[1 - a1, 1.0], [0.0, 1 - a2]])
    for t, x in enumerate(traj.states):
        deficit = np.linalg.matrix_power(M, t) @ m
        assert barrier.h(x) >= -deficit[0] - 1e-9
        assert np.all(barrier.levels(x) >= -deficit - 1e-9)
    assert traj.recovered_at is not None and traj.min_h < 0 and traj.h[-1] >= -1e-9


def test_the_deficit_bound_needs_the_structural_relative_degree():
    """Review R1: the recursion uses psi_j(x+, 0) = (1 - a) psi_j + psi_{j+1} below the top,
    false at an effective relative degree (its levels leak gamma_j to the input). cbfpy's
    point robot with RK4 (h = 1 - p, structural degree 1, built with 2) from p = 1.2: with
    margin 0, h falls below -(M^t m(0))_0; with robust_margin's global margin (which
    absorbs gamma_0) the deficits below its thresholds obey the recursion."""
    import warnings

    from delayshield.robust import robust_margin

    system = ds.DiscreteSystem.from_continuous(lambda x, u: [x[1], u[0]], 2, 1, dt=0.05,
                                               method="rk4", input_bounds=(-10.0, 10.0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ds.EffectiveDegreeWarning)
        barrier = ds.HighOrderCBF(system, lambda x: 1 - x[0], [0.2, 0.2], relative_degree=2)
    M = np.array([[0.8, 1.0], [0.0, 0.8]])
    x0 = np.array([1.2, 0.5])
    robust = robust_margin(system, barrier, 0.0, 0, ([-3.0, -4.0], [3.0, 4.0]), localize=False)
    below = []
    # margin 0: deficits below 0; the global margin: deficits below its thresholds c_j
    for delta, c in ((0.0, np.zeros(2)), (robust.delta, robust.details[0].thresholds[:2])):
        ctrl = ds.SafeController(system, barrier, lambda x: np.array([10.0]), delay=0,
                                 shield=ds.Shield(barrier, margin=delta), backend="python")
        traj = ds.simulate(system, ctrl, x0, 300, 0, on_unsafe_start="recover")
        assert traj.stop_reason == "completed" and traj.certified.all()
        m = np.maximum(0.0, c - barrier.levels(x0))
        gaps = []
        for x in traj.states:
            gaps.append(-m[0] - barrier.h(x))
            m = M @ m
        below.append(max(gaps))
    assert below[0] > 1e-3 and below[1] <= 1e-12


# ----------------------------------------------------------- nothing lost (issue 18, item 4)

def test_an_exception_in_the_loop_keeps_the_trajectory_so_far():
    """Issue 18: an exception during a run lost every step computed before it. simulate
    now re-raises it with the run so far attached (``exc.trajectory``)."""
    SafeController, simulate = ds.SafeController, ds.simulate
    system = unicycle.make_system()
    barrier = unicycle.make_barrier(system)
    calls = {"n": 0}

    def nominal(x):
        calls["n"] += 1
        if calls["n"] == 41:  # Step 2 made call 1: this is step 39's
            raise RuntimeError("policy crashed")
        return unicycle.nominal(x)

    ctrl = SafeController(system, barrier, nominal, delay=1, backend="python")
    with pytest.raises(RuntimeError, match="policy crashed") as info:
        simulate(system, ctrl, unicycle.X0, 100, 1)
    traj = info.value.trajectory
    assert traj.steps == 39 and traj.stop_reason == "controller_error" and traj.stop_step == 39
    assert traj.states.shape == (40, 3) and np.isfinite(traj.states).all()
    assert not traj.is_safe  # not completed

    def disturbance(t, x):
        if t == 25:
            raise KeyboardInterrupt
        return np.zeros(3)

    ctrl = SafeController(system, barrier, unicycle.nominal, delay=1, backend="python")
    with pytest.raises(KeyboardInterrupt) as info:
        simulate(system, ctrl, unicycle.X0, 100, 1, disturbance=disturbance)
    assert info.value.trajectory.steps == 25
    assert info.value.trajectory.stop_reason == "interrupted"

    def broken(t, x):
        if t == 10:
            raise ValueError("sensor model")
        return np.zeros(3)

    with pytest.raises(ValueError) as info:
        simulate(system, ctrl, unicycle.X0, 100, 1, disturbance=broken)
    assert info.value.trajectory.stop_reason == "plant_error"
    assert info.value.trajectory.steps == 10
