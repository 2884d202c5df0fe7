"""Closed-loop behaviour of the paper's Section 5 example (controller.py, simulate.py)."""

import warnings

import numpy as np
import pytest

import delayshield as ds
from delayshield.systems import unicycle


@pytest.fixture(scope="module")
def system():
    return unicycle.make_system()


@pytest.fixture(scope="module")
def barrier(system):
    return unicycle.make_barrier(system)


def run(system, barrier, tau, mode="compensated", steps=600):
    controller = ds.SafeController(system, barrier, unicycle.nominal, delay=tau, mode=mode)
    return ds.simulate(system, controller, unicycle.X0, steps, tau)


@pytest.fixture(scope="module")
def compensated(system, barrier):
    return {tau: run(system, barrier, tau) for tau in (0, 1, 2, 3)}


@pytest.mark.parametrize("tau", [1, 2, 3])
def test_compensated_run_is_safe_and_converges(compensated, tau):
    """Paper, Figs. 2-3: the proposed controller keeps h >= 0 and reaches the x-axis."""
    traj = compensated[tau]
    assert traj.stop_reason == "completed" and traj.stop_step is None
    assert traj.states.shape == (601, 3)
    assert traj.inputs.shape == traj.applied_inputs.shape == traj.nominal_inputs.shape == (600, 1)
    assert np.all(traj.h >= -1e-9)
    assert traj.first_unsafe_step is None and traj.is_safe
    assert traj.min_h < 1e-6  # it does touch the boundary while going round the disc
    assert abs(traj.states[-1, 1]) < 1e-3 and abs(traj.states[-1, 2]) < 1e-3
    assert traj.states[-1, 0] > 20.0  # it passed the obstacle
    assert bool(np.all(traj.certified))


@pytest.mark.parametrize("tau", [1, 2, 3])
def test_shield_active_in_one_window_around_the_obstacle(compensated, tau):
    traj = compensated[tau]
    windows = traj.shield_windows()
    assert len(windows) == 1
    start, end = windows[0]
    # the plant applies u(t) at t + tau: in plant time the window sits where the robot is
    # next to the disc
    near = np.linalg.norm(traj.states[start + tau : end + tau, :2], axis=1)
    assert np.all(near < 1.5)
    assert 30 < end - start < 80
    # before and after the window the nominal input is applied unchanged
    np.testing.assert_array_equal(traj.inputs[:start], traj.nominal_inputs[:start])
    np.testing.assert_array_equal(traj.inputs[end:], traj.nominal_inputs[end:])


def test_compensation_with_exact_model_reproduces_the_delay_free_loop(compensated):
    """Mita's method with a perfect model: the plant sees H(x(s)) shielded at x(s) for every
    s, whatever tau is, so the state trajectories for tau = 1, 2, 3 equal tau = 0."""
    ref = compensated[0].states
    for tau in (1, 2, 3):
        np.testing.assert_allclose(compensated[tau].states, ref, rtol=0, atol=1e-9)
        # the computed inputs are the delay-free inputs, tau steps early
        full = np.vstack([compensated[tau].initial_inputs, compensated[tau].inputs])
        np.testing.assert_allclose(full[: 600], compensated[0].inputs, atol=1e-9)


@pytest.mark.parametrize("tau", [1, 2, 3])
def test_augmented_state_stays_in_c_hat_tau(compensated, barrier, tau):
    """Prop. 2 along the closed loop: [x(t), u(t-tau), ..., u(t-1)] in C_hat_tau (eq. 15)."""
    traj = compensated[tau]
    applied = np.vstack([traj.initial_inputs, traj.inputs])
    for t in range(0, 600, 7):
        x_tau = np.concatenate([traj.states[t], applied[t : t + tau].ravel()])
        assert ds.in_induced_safe_set(barrier, x_tau, tol=1e-9), t


def test_uncompensated_tau1_leaves_the_safe_set_then_runs_out_of_inputs(system, barrier):
    """Paper, Fig. 4: without compensation the shield acts one step late.

    The paper reports that its run quits at t = 210 at (-0.69, 0.43, 0.51) with no permissive
    input. Our implementation (exact global shield, same model and parameters) enters the
    unsafe disc at t = 101 and finds no permissive input at t = 145, at about
    (-0.81, 0.00, 1.03); README.md reports this difference.
    """
    traj = run(system, barrier, 1, mode="uncompensated")
    assert traj.stop_reason == "no_permissive_input"
    assert 140 <= traj.stop_step <= 150
    assert traj.steps == traj.stop_step and traj.states.shape == (traj.stop_step + 1, 3)
    assert traj.first_unsafe_step is not None and 95 <= traj.first_unsafe_step <= 106
    assert traj.min_h < -0.3
    x, y, _ = traj.states[-1]
    assert x**2 + y**2 < 1.0  # it is inside the unsafe disc when it gives up
    assert not traj.is_safe


def test_uncompensated_tau0_equals_compensated_tau0(system, barrier, compensated):
    traj = run(system, barrier, 0, mode="uncompensated")
    np.testing.assert_array_equal(traj.states, compensated[0].states)


def test_nominal_alone_collides(system):
    """Without any shield the paper's H drives the robot into the disc (tau = 0)."""
    x = unicycle.X0.copy()
    hs = []
    for _ in range(300):
        x = system.step(x, unicycle.nominal(x))
        hs.append(unicycle.h(x))
    assert min(hs) < -0.5


def test_reset_step2_chain_is_permissive(system, barrier):
    ctrl = ds.SafeController(system, barrier, unicycle.nominal, delay=3)
    inputs = ctrl.reset(unicycle.X0)
    assert inputs.shape == (3, 1)
    x = unicycle.X0
    for u in inputs:
        assert barrier.psi(2, x, u) >= 0.0
        x = system.step(x, u)
    # far from the obstacle the chained nominal inputs pass unchanged: u(-3) = H(x(0))
    np.testing.assert_allclose(inputs[0], unicycle.nominal(unicycle.X0))
    np.testing.assert_allclose(ctrl.predictor.buffer, inputs)


def test_control_step_reports_prediction(system, barrier):
    ctrl = ds.SafeController(system, barrier, unicycle.nominal, delay=2)
    initial = ctrl.reset(unicycle.X0)
    step = ctrl.step(unicycle.X0)
    expected = system.step(system.step(unicycle.X0, initial[0]), initial[1])
    np.testing.assert_allclose(step.x_predicted, expected, atol=1e-15)
    np.testing.assert_allclose(step.u_nominal, unicycle.nominal(expected))
    assert step.modified is False and step.certified is True
    assert step.psi == pytest.approx(barrier.psi(2, expected, step.u), abs=1e-12)


def test_controller_errors(system, barrier):
    with pytest.raises(ds.InvalidInputError, match="mode"):
        ds.SafeController(system, barrier, unicycle.nominal, delay=1, mode="predictive")
    for bad in (-1, 1.5, "1", None):
        with pytest.raises(ds.InvalidInputError, match="delay"):
            ds.SafeController(system, barrier, unicycle.nominal, delay=bad)
    ctrl = ds.SafeController(system, barrier, unicycle.nominal, delay=1)
    with pytest.raises(ds.InvalidInputError, match="reset"):
        ctrl.step(unicycle.X0)
    with pytest.raises(ds.UnsafeInitialStateError, match="C_hat"):
        ctrl.reset([0.0, 0.5, 0.0])
    with pytest.raises(ds.InvalidInputError, match="x0"):
        ctrl.reset([np.nan, 0.5, 0.0])
    with pytest.raises(ds.InvalidInputError, match="x0"):
        ctrl.reset([1.0, 2.0])
    bad_nominal = ds.SafeController(system, barrier, lambda x: [np.inf], delay=1)
    with pytest.raises(ds.InvalidInputError, match="nominal"):
        bad_nominal.reset(unicycle.X0)
    with pytest.raises(ds.InvalidInputError, match="steps"):
        ds.simulate(system, ctrl, unicycle.X0, -5, 1)
    with pytest.raises(ds.InvalidInputError, match="delay"):
        ds.simulate(system, ctrl, unicycle.X0, 5, 0.5)


def test_delay_mismatch_pads_the_plant_buffer(system, barrier):
    """Plant delay 2 with a controller compensating 1 step: the run is well defined."""
    ctrl = ds.SafeController(system, barrier, unicycle.nominal, delay=1)
    traj = ds.simulate(system, ctrl, unicycle.X0, 50, delay=2)
    assert traj.initial_inputs.shape == (2, 1)
    np.testing.assert_array_equal(traj.initial_inputs[0], traj.initial_inputs[1])
    np.testing.assert_array_equal(traj.applied_inputs[2:], traj.inputs[:-2])


@pytest.mark.parametrize("tau", [1, 2])
def test_augmented_mode_is_the_existing_method_with_r_plus_tau_alphas(system, barrier, tau):
    """Baseline 'augmented': HOCBF of relative degree r + tau on F_tau (Prop. 1)."""
    ctrl = ds.AugmentedController(system, barrier, unicycle.nominal, delay=tau)
    aug_barrier = ctrl.augmented_shield.barriers[0]
    assert aug_barrier.relative_degree == 2 + tau
    assert len(aug_barrier.alphas) == 2 + tau
    traj = ds.simulate(system, ctrl, unicycle.X0, 600, tau)
    assert traj.is_safe
    assert abs(traj.states[-1, 1]) < 1e-3
    # each computed input is permissive for the augmented barrier at [x(t), buffer]
    applied = np.vstack([traj.initial_inputs, traj.inputs])
    for t in range(0, 600, 37):
        x_tau = np.concatenate([traj.states[t], applied[t : t + tau].ravel()])
        assert aug_barrier.psi(2 + tau, x_tau, traj.inputs[t]) >= -1e-9


def test_augmented_alphas_are_validated(system, barrier):
    with pytest.raises(ds.RelativeDegreeError, match="3 class-K"):
        ds.AugmentedController(system, barrier, unicycle.nominal, delay=1,
                          augmented_alphas=[0.5, 0.5])
    with pytest.raises(TypeError, match="augmented_alphas"):
        ds.SafeController(system, barrier, unicycle.nominal, delay=1,  # type: ignore[call-arg]
                          augmented_alphas=[0.5, 0.5, 0.5])
    with pytest.warns(DeprecationWarning, match="AugmentedController"):  # a shim for 0.3
        old = ds.SafeController(system, barrier, unicycle.nominal, delay=1, mode="augmented")
    assert isinstance(old, ds.AugmentedController)
    ctrl = ds.AugmentedController(system, barrier, unicycle.nominal, delay=1,
                             augmented_alphas=[0.3, 0.4, 0.5])
    assert [a.a for a in ctrl.augmented_shield.barriers[0].alphas] == [0.3, 0.4, 0.5]


def test_no_shield_mode_is_the_nominal_controller_with_prediction(system, barrier):
    ctrl = ds.UnshieldedController(system, barrier, unicycle.nominal, delay=2)
    traj = ds.simulate(system, ctrl, unicycle.X0, 300, 2)
    assert not traj.shield_active.any()
    np.testing.assert_array_equal(traj.inputs, traj.nominal_inputs)
    assert traj.first_unsafe_step is not None and traj.min_h < -0.9  # it drives through
    assert not traj.certified.all()
    # with an exact model it equals the delay-free nominal loop
    x = unicycle.X0.copy()
    for t in range(300):
        x = system.step(x, unicycle.nominal(x))
        np.testing.assert_allclose(traj.states[t + 1], x, atol=1e-9)


def test_nominal_that_blows_up_ends_the_run_as_diverged(system, barrier):
    calls = {"n": 0}

    def nominal(x):
        calls["n"] += 1
        return np.array([np.inf]) if calls["n"] > 20 else unicycle.nominal(x)

    for backend in ("python", "compiled"):
        calls["n"] = 0
        # a nominal with internal state: never traced
        ctrl = ds.SafeController(system, barrier, nominal, delay=1, backend=backend,
                                 trace_nominal=False)
        traj = ds.simulate(system, ctrl, unicycle.X0, 100, 1)
        assert traj.stop_reason == "diverged" and traj.stop_step == 20 - 1
        assert np.isfinite(traj.states).all()


def test_controllers_refuse_a_barrier_of_another_model():
    """Issue 18: a unicycle barrier built on a T = 0.1 model was accepted for a T = 0.05
    system (only the dimensions were compared): every step reported certified, min h
    -0.382. The controllers and the baselines now compare the traced models."""
    from delayshield.baselines import AugmentedController, UnshieldedController

    fast = unicycle.make_system(T=0.05)
    slow_barrier = unicycle.make_barrier(unicycle.make_system(T=0.1))
    for cls in (ds.SafeController, AugmentedController, UnshieldedController):
        with pytest.raises(ds.InvalidInputError, match="another model"):
            cls(fast, slow_barrier, unicycle.nominal, 1)


def test_controllers_accept_the_same_model_rebuilt_or_unpickled():
    import pickle

    from delayshield.baselines import AugmentedController

    system = unicycle.make_system()
    barrier = unicycle.make_barrier(unicycle.make_system())  # an equal model, rebuilt
    copied = pickle.loads(pickle.dumps(system))
    for sys_ in (system, copied):
        ctrl = ds.SafeController(sys_, barrier, unicycle.nominal, delay=1, backend="python")
        traj = ds.simulate(sys_, ctrl, unicycle.X0, 50, 1)
        assert traj.certified.all()
    aug = AugmentedController(system, barrier, unicycle.nominal, 2, backend="python")
    assert aug.filter_shield.barrier.relative_degree == 4


# ------------------------------------------------- the robust margin's hypotheses (review R1)
def _robust_wall(region_high_p, tau=0, **shield_kwargs):
    from delayshield.robust import robust_margin

    T = 0.1
    system = ds.DiscreteSystem(lambda x, u: [x[0] + T * x[1], x[1] + T * u[0]], 2, 1,
                               input_bounds=(-2.0, 2.0), name="wall")
    barrier = ds.HighOrderCBF(system, lambda x: 1 - x[0], [0.1, 0.1], name="wall")
    m = robust_margin(system, barrier, 0.01, tau, ([-5.0, -3.0], [region_high_p, 3.0]))
    # the robust margin itself, not its float: the shield keeps its hypotheses
    ctrl = ds.SafeController(system, barrier, lambda x: np.array([2.0]), delay=tau,
                             shield=ds.Shield(barrier, margin=m, **shield_kwargs),
                             backend="python")
    return system, ctrl


def test_a_start_outside_the_tightened_set_is_flagged_by_the_controller():
    """Review R1: the theorem of robust_margin starts in C_hat(c). From the wall's x0 = (1, 0)
    (h = psi_1 = 0: in C_hat, not in C_hat(c), c_1 = w) the constant push takes h to
    -3.9 c_1 (tests/test_robust.py). With Shield(margin=RobustMargin) the controller
    refuses that start by default and, with on_unsafe_start="recover", flags the run as
    recovering until the state is in C_hat(c)."""
    system, ctrl = _robust_wall(1.5)
    m = ctrl.robust_margin
    with pytest.raises(ds.UnsafeInitialStateError, match=r"tightened set C_hat\(c\)"):
        ctrl.reset([1.0, 0.0])
    ctrl.reset([1.0, 0.0], on_unsafe_start="recover")
    assert ctrl.recovering
    ctrl.reset([0.0, 0.0])  # deep inside C_hat(c)
    assert not ctrl.recovering and m.in_tightened_set([0.0, 0.0])
    traj = ds.simulate(system, ctrl, [1.0, 0.0], 400, 0, on_unsafe_start="recover",
                       disturbance=lambda t, x: np.array([0.01, 0.01]))
    assert traj.recovering[0] and traj.certified.all()
    assert traj.min_h < -3.8 * m.details[0].thresholds[1]  # what the flag warns about
    # the recursion brings the levels back to their thresholds from below: flagged until
    # they are there (to 1e-9), never back at the equilibrium's 1e-7 above h = 0
    back = traj.recovered_at
    assert back is not None and back > 0 and not traj.recovering[back:].any()
    assert m.in_tightened_set(traj.states[back], tol=1e-9)
    assert not m.in_tightened_set(traj.states[back - 1], tol=1e-9)


def test_leaving_the_margins_region_is_reported_by_the_loop():
    """Review R1: the theorem assumes the states, predictions and inputs stay in the region
    and input box; a region short of the wall (p <= 0.5) gives h = -0.1 with every input
    certified (tests/test_robust.py). The controller checks x(t), its prediction chain and
    the input against the region at every step: Trajectory.outside_region flags the steps
    from the first that leaves, with one OutsideRegionWarning per run."""
    system, ctrl = _robust_wall(0.5)
    with pytest.warns(ds.OutsideRegionWarning, match="no robust guarantee") as caught:
        traj = ds.simulate(system, ctrl, [0.0, 0.0], 300, 0,
                           disturbance=lambda t, x: np.array([0.01, 0.01]))
    assert len([w for w in caught if issubclass(w.category, ds.OutsideRegionWarning)]) == 1
    assert traj.outside_region.any() and traj.certified.all() and traj.min_h < -0.09
    first = traj.left_region_at
    m = ctrl.robust_margin
    # tau = 0: the step checks x(t) and the one-step prediction f(x(t), u(t))
    assert m.covers(traj.states[:first + 1])
    assert not m.covers(np.vstack([traj.states[first], system.step(traj.states[first],
                                                                   traj.inputs[first])]))
    assert not traj.outside_region[:first].any()
    assert traj.summary()["outside_region_steps"] == int(traj.outside_region.sum())
    # the policy: "flag" records only, "raise" stops the run there (the run so far kept)
    system, quiet = _robust_wall(0.5, on_outside_region="flag")
    with warnings.catch_warnings():
        warnings.simplefilter("error", ds.OutsideRegionWarning)
        again = ds.simulate(system, quiet, [0.0, 0.0], 300, 0,
                            disturbance=lambda t, x: np.array([0.01, 0.01]))
    np.testing.assert_array_equal(again.outside_region, traj.outside_region)
    system, strict = _robust_wall(0.5, on_outside_region="raise")
    with pytest.raises(ds.OutsideRegionError) as info:
        ds.simulate(system, strict, [0.0, 0.0], 300, 0,
                    disturbance=lambda t, x: np.array([0.01, 0.01]))
    assert info.value.trajectory.steps == first
    # the full region (p <= 1.5) is never left: nothing flagged, h >= 0
    system, full = _robust_wall(1.5)
    ok = ds.simulate(system, full, [0.0, 0.0], 300, 0,
                     disturbance=lambda t, x: np.array([0.01, 0.01]))
    assert not ok.outside_region.any() and ok.min_h >= -1e-12


def test_the_prediction_chain_is_checked_against_the_region():
    """tau = 2: the check covers xhat(t + 1), xhat(t + 2) (the first is the one-step
    prediction of the applied input), not only the measured state: the region's edge is
    reached by a prediction two steps before the plant gets there. The compiled step (one
    fused native call) is checked the same way."""
    system, ctrl = _robust_wall(0.5, tau=2, on_outside_region="flag")
    traj = ds.simulate(system, ctrl, [0.0, 0.0], 300, 2,
                       disturbance=lambda t, x: np.array([0.01, 0.01]))
    first = traj.left_region_at
    m = ctrl.robust_margin
    assert first is not None and m.covers(traj.states[:first + 1])
    assert not m.covers(traj.predicted_states[first])
    barrier = ctrl.barrier
    fused = ds.SafeController(system, barrier, lambda x: np.array([2.0 + 1e-3 * x[1]]),
                              delay=2, shield=ds.Shield(barrier, margin=m,
                                                        on_outside_region="flag"))
    python = ds.SafeController(system, barrier, lambda x: np.array([2.0 + 1e-3 * x[1]]),
                               delay=2, shield=ds.Shield(barrier, margin=m,
                                                         on_outside_region="flag"),
                               backend="python")
    runs = [ds.simulate(system, c, [0.0, 0.0], 300, 2,
                        disturbance=lambda t, x: np.array([0.01, 0.01])) for c in (fused,
                                                                                   python)]
    if fused.backend == "compiled":
        assert fused.nominal_mode == "fused"
    np.testing.assert_array_equal(runs[0].outside_region, runs[1].outside_region)
    assert runs[0].left_region_at == first


def test_a_robust_margin_is_refused_where_its_theorem_does_not_apply():
    """The theorem is about the compensated controller and the barriers the margin was
    computed for, for delays up to its tau; the shield enforces its input box."""
    from delayshield.baselines import AugmentedController, UnshieldedController
    from delayshield.robust import robust_margin

    system, ctrl = _robust_wall(1.5, tau=1)
    m, barrier = ctrl.robust_margin, ctrl.barrier
    shield = ctrl.shield
    assert shield.margin == m.delta and shield.margin - shield.tol >= m.required_psi
    for cls, kwargs in ((ds.SafeController, dict(mode="uncompensated")),
                        (AugmentedController, {}), (UnshieldedController, {})):
        with pytest.raises(ds.InvalidInputError, match="RobustMargin covers"):
            cls(system, barrier, lambda x: np.array([0.0]), 1, shield=shield, **kwargs)
    with pytest.raises(ds.InvalidInputError, match="up to tau = 1"):
        ds.SafeController(system, barrier, lambda x: np.array([0.0]), 2, shield=shield)
    other = ds.HighOrderCBF(system, lambda x: 1 - x[0], [0.1, 0.1], name="wall")
    with pytest.raises(ds.InvalidInputError, match="computed for"):
        ds.Shield(other, margin=m)
    # the shield applies the input box the constants were proven on, with the system's
    unbounded = ds.DiscreteSystem(lambda x, u: [x[0] + 0.1 * x[1], x[1] + 0.1 * u[0]], 2, 1)
    wall = ds.HighOrderCBF(unbounded, lambda x: 1 - x[0], [0.1, 0.1])
    boxed = robust_margin(unbounded, wall, 0.01, 0, ([-5.0, -3.0], [1.5, 3.0]),
                          input_region=(-3.0, 5.0))
    sh = ds.Shield(wall, margin=boxed)
    result = sh.filter([-5.0, 0.0], [9.0])  # far from the wall: only the box binds
    assert result.certified and result.u.tolist() == [5.0]
    assert not sh.certify([-5.0, 0.0], [5.5]).certified
    assert sh.input_bounds == ([-3.0], [5.0])
    try:
        native = sh.compile()
    except ds.CompilerNotFoundError:
        native = None
    if native is not None:  # the C filter applies the same box
        assert native.filter([-5.0, 0.0], [9.0]).u.tolist() == [5.0]
        assert native.filter([0.0, 0.0], [-9.0]).u.tolist() == [-3.0]
    # pickled with its margin (the checks come back with it)
    import pickle

    again = pickle.loads(pickle.dumps(sh))
    assert again.robust_margin is not None and again.margin == sh.margin
    assert again.filter([-5.0, 0.0], [9.0]).u.tolist() == [5.0]


def test_a_disturbance_outside_the_margins_box_is_observed_and_reported():
    """The disturbance is observable: d(t) = x(t + 1) - f(x(t), v(t)). The wall's margin
    assumes |d_i| <= 0.01: the exact push (0.01, 0.01) is inside (not flagged, h >= 0); a
    push of 0.03 on the speed is outside, flagged from the first step it shows in
    (ControlStep/Trajectory.model_error_exceeded) with one ModelErrorWarning per run."""
    from delayshield.robust import ModelErrorWarning

    for tau in (0, 2):
        system, ctrl = _robust_wall(1.5, tau=tau)
        inside = ds.simulate(system, ctrl, [0.0, 0.0], 200, tau,
                             disturbance=lambda t, x: np.array([0.01, 0.01]))
        assert not inside.model_error_exceeded.any() and inside.min_h >= -1e-12
        with pytest.warns(ModelErrorWarning, match="outside the disturbance box") as caught:
            outside = ds.simulate(system, ctrl, [0.0, 0.0], 200, tau,
                                  disturbance=lambda t, x: np.array([0.0, 0.03]))
        assert len([w for w in caught if w.category is ModelErrorWarning]) == 1
        assert not outside.model_error_exceeded[0] and outside.model_error_exceeded[1:].all()
        assert outside.summary()["model_error_exceeded_steps"] == 199


@pytest.mark.parametrize("backend", ["auto", "python"])
def test_the_region_check_sees_the_inputs_in_flight_of_each_step(backend):
    """The region check at step t gets the inputs in flight u(t - 2), u(t - 1) of that step
    (the fused native step once checked the copy taken when it was built: 59 of 60 steps
    stale). Recorded at the check and compared with the run's inputs."""
    system, ctrl = _robust_wall(0.5, tau=2, on_outside_region="flag")
    if backend == "auto":
        barrier = ctrl.barrier
        ctrl = ds.SafeController(system, barrier, lambda x: np.array([2.0 + 1e-3 * x[1]]),
                                 delay=2, shield=ds.Shield(barrier, margin=ctrl.robust_margin,
                                                           on_outside_region="flag"))
    seen = []
    check = ctrl._watch

    def spy(xv, inputs, step):
        seen.append(np.array(inputs, copy=True))
        return check(xv, inputs, step)

    ctrl._watch = spy  # the fused step binds it at reset
    traj = ds.simulate(system, ctrl, [0.0, 0.0], 60, 2,
                       disturbance=lambda t, x: np.array([0.01, 0.01]))
    if backend == "auto" and ctrl.backend == "compiled":
        assert ctrl.nominal_mode == "fused" and ctrl._fast is not None
    applied = np.vstack([traj.initial_inputs, traj.inputs])
    assert len(seen) == traj.steps == 60
    for t, inputs in enumerate(seen):
        np.testing.assert_array_equal(inputs, applied[t: t + 2].T)
