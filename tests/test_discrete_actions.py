"""Shields over finite action sets (``Shield(actions=...)``, the ``finite`` back-end)."""

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import delayshield as ds
from delayshield.systems import bicycle, unicycle

TURN_RATES = np.linspace(-60.0, 60.0, 25)


@pytest.fixture(scope="module")
def paper():
    system = unicycle.make_system()
    return system, unicycle.make_barrier(system)


@pytest.fixture(scope="module")
def discrete(paper):
    return ds.Shield(paper[1], actions=TURN_RATES)


def _brute_force(shield, x, u_h):
    """Nearest permissive candidate by a plain loop over scalar evaluations."""
    best, best_d = None, math.inf
    for k, a in enumerate(shield.actions):
        if shield.psi(x, a) >= shield.margin:
            d = float(np.linalg.norm(a - u_h))
            if d < best_d:
                best, best_d = k, d
    return best


def test_vectorised_values_equal_scalar_evaluations(discrete):
    x = np.array([-1.3, 0.2, 0.1])
    values = discrete.solver.values(x)
    assert values.shape == (25,)
    np.testing.assert_allclose(values, [discrete.psi(x, a) for a in TURN_RATES], rtol=0,
                               atol=1e-15)


def test_permissive_candidate_passes_through(discrete):
    r = discrete.filter_action(unicycle.X0, 12)  # turn rate 0, far from the disc
    assert (r.action_index, r.modified, r.certified, r.feasible) == (12, False, True, True)
    assert r.u.tolist() == [0.0]
    assert r.psi == pytest.approx(discrete.psi(unicycle.X0, [0.0]), abs=0)


def test_nearest_permissive_candidate_near_the_disc(discrete):
    x = np.array([-1.2, 0.0, 0.0])  # heading straight at the disc
    r = discrete.filter_action(x, 12)
    assert r.modified and r.certified
    # psi_2 = c + A sin(...) with the candidates +-5 ... checked independently:
    assert discrete.psi(x, [0.0]) < 0
    assert r.action_index == _brute_force(discrete, x, np.array([0.0]))
    assert r.psi >= 0 and r.psi == pytest.approx(discrete.psi(x, r.u), abs=0)
    # ties (+5 and -5 are equally near) go to the smaller index: the negative turn rate
    assert r.u[0] == -abs(r.u[0])


def test_continuous_nominal_is_snapped_to_nearest_permissive_candidate(discrete):
    r = discrete.filter(unicycle.X0, [7.4])
    assert r.modified and r.u.tolist() == [5.0] and r.action_index == 13


states = st.tuples(
    st.floats(1.02, 3.0), st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi),
    st.floats(-80.0, 80.0),
)


@settings(max_examples=150, deadline=None)
@given(states)
def test_answer_is_the_nearest_permissive_candidate(discrete, sample):
    radius, angle, heading, u_h = sample
    x = np.array([radius * math.cos(angle), radius * math.sin(angle), heading])
    expected = _brute_force(discrete, x, np.array([u_h]))
    if expected is None:
        with pytest.raises(ds.ShieldInfeasible):
            discrete.filter(x, [u_h])
        return
    r = discrete.filter(x, [u_h])
    assert r.certified and r.psi >= 0
    # same distance as the brute force (the index may differ only on an exact tie)
    assert abs(r.u[0] - u_h) == abs(discrete.actions[expected, 0] - u_h)
    assert r.action_index is not None and discrete.actions[r.action_index, 0] == r.u[0]


def test_infeasible_raise_and_best_effort(paper):
    _, barrier = paper
    x = np.array([-1.05, 0.0, 0.0])  # at the disc, heading into it
    actions = [-1.0, 0.0, 1.0]  # too gentle to turn away
    raising = ds.Shield(barrier, actions=actions)
    values = raising.solver.values(x)
    assert values.max() < 0
    with pytest.raises(ds.ShieldInfeasible) as info:
        raising.filter_action(x, 1)
    best = int(np.argmax(values))
    assert info.value.best_input.tolist() == [actions[best]]
    assert info.value.psi == pytest.approx(values[best], abs=0)
    lenient = ds.Shield(barrier, actions=actions, on_infeasible="best_effort")
    r = lenient.filter_action(x, 1)
    assert not r.certified and not r.feasible and r.action_index == best


def test_nan_in_a_barrier_is_not_permissive(paper):
    system, barrier = paper
    # sqrt of a negative number is NaN for the candidates that make its argument negative
    nan_barrier = ds.HighOrderCBF(system, lambda s: np.sqrt(s[0] + 10.0) - 1.0,
                                  alphas=[0.5, 0.5])
    shield = ds.Shield([barrier, nan_barrier], actions=TURN_RATES)
    x = np.array([-10.03, 3.0, math.pi])  # moving to x < -10: psi of the sqrt is NaN
    values = shield.solver.values(x)
    assert np.isneginf(values).all()
    with pytest.raises(ds.ShieldInfeasible):
        shield.filter_action(x, 12)


def test_two_inputs_grid_of_actions():
    scenario = bicycle.make_scenario()
    accel = np.linspace(-3.0, 3.0, 7)
    steer = np.linspace(-0.6, 0.6, 7)
    grid = np.array([[a, s] for a in accel for s in steer])
    shield = ds.Shield(scenario.barriers, actions=grid)
    rng = np.random.default_rng(2)
    checked = 0
    for _ in range(200):
        x = scenario.x0 + rng.normal(scale=[1.0, 1.0, 0.5, 0.5])
        if not all(b.in_safe_set(x) for b in scenario.barriers):
            continue
        u_h = rng.uniform([-3, -0.6], [3, 0.6])
        expected = _brute_force(shield, x, u_h)
        if expected is None:
            continue
        r = shield.filter(x, u_h)
        assert r.certified and min(b.psi(b.relative_degree, x, r.u) for b in scenario.barriers) >= 0
        assert np.linalg.norm(r.u - u_h) == np.linalg.norm(grid[expected] - u_h)
        checked += 1
    assert checked > 50


def test_closed_loop_with_discrete_turn_rates_is_safe(paper, discrete):
    system, barrier = paper
    controller = ds.SafeController(system, barrier, unicycle.nominal, delay=1, shield=discrete)
    assert controller.backend == "python"
    traj = ds.simulate(system, controller, x0=unicycle.X0, steps=600, delay=1)
    assert traj.is_safe and traj.stop_reason == "completed"
    assert set(np.unique(traj.inputs)) <= set(TURN_RATES)
    assert traj.summary()["min_h"] > 0
    assert abs(traj.states[-1, 1]) < 0.05  # it still reaches the x-axis


def test_compiled_backend_falls_back_with_a_warning(paper, discrete):
    system, barrier = paper
    with pytest.warns(RuntimeWarning, match="finite action set"):
        c = ds.SafeController(system, barrier, unicycle.nominal, delay=1, shield=discrete,
                              backend="compiled")
    assert c.backend == "python"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ds.SafeController(system, barrier, unicycle.nominal, delay=1, shield=discrete)


def test_augmented_mode_keeps_the_action_set(paper, discrete):
    system, barrier = paper
    c = ds.AugmentedController(system, barrier, unicycle.nominal, delay=1, shield=discrete)
    assert c.augmented_shield is not None
    np.testing.assert_array_equal(c.augmented_shield.actions, discrete.actions)
    c.reset(unicycle.X0)
    step = c.step(unicycle.X0)
    assert step.u[0] in TURN_RATES


@pytest.mark.parametrize(
    "actions, match",
    [([], "non-empty"), ([[1.0, 2.0]], r"\(N, 1\)"), ([0.0, np.nan], "finite"),
     ("abc", "array")],
)
def test_bad_action_sets_raise(paper, actions, match):
    with pytest.raises(ds.InvalidInputError, match=match):
        ds.Shield(paper[1], actions=actions)


def test_actions_outside_bounds_and_solver_mismatch_raise():
    system = ds.DiscreteSystem(lambda x, u: [x[0] + 0.1 * u[0]], 1, 1, input_bounds=(-1, 1))
    barrier = ds.HighOrderCBF(system, lambda x: 1.0 - x[0], alphas=[0.5])
    with pytest.raises(ds.InvalidInputError, match="outside the input bounds"):
        ds.Shield(barrier, actions=[-1.0, 0.0, 2.0])
    with pytest.raises(ds.InvalidInputError, match="finite"):
        ds.Shield(barrier, actions=[0.0], solver="scalar")
    with pytest.raises(ds.InvalidInputError, match="actions"):
        ds.Shield(barrier, solver="finite")
    with pytest.raises(ds.InvalidInputError, match="filter_action"):
        ds.Shield(barrier).filter_action([0.0], 0)
    shield = ds.Shield(barrier, actions=[-1.0, 0.0, 1.0])
    for bad in (3, -1, 1.0, True):
        with pytest.raises(ds.InvalidInputError, match="index"):
            shield.filter_action([0.0], bad)
    # the wall at x = 1 with alpha 0.5: from x = 0.95 only u <= 0.25 is permissive
    r = shield.filter_action([0.95], 2)
    assert r.u.tolist() == [0.0] and r.action_index == 1


def test_candidates_just_below_the_margin_are_not_certified():
    """No tolerance for exact candidates: psi = -5e-10 is not permissive (tol is 1e-9)."""
    system = ds.DiscreteSystem(lambda x, u: [x[0] + 0.1 * u[0]], 1, 1)
    wall = ds.HighOrderCBF(system, lambda x: 1.0 - x[0], alphas=[0.3])  # psi = 0.3 - 0.1 u
    shield = ds.Shield(wall, actions=[3.0 + 5e-9, 10.0])
    assert -1e-9 < shield.psi([0.0], [3.0 + 5e-9]) < 0
    with pytest.raises(ds.ShieldInfeasible):
        shield.filter_action([0.0], 1)
    lenient = ds.Shield(wall, actions=[3.0 + 5e-9, 10.0], on_infeasible="best_effort")
    r = lenient.filter_action([0.0], 1)
    assert (r.action_index, r.certified, r.feasible) == (0, False, False)
    # the continuous shield keeps its root-refinement tolerance
    assert ds.Shield(wall).filter([0.0], [10.0]).certified


def test_finite_solver_as_a_projection_back_end(discrete):
    """FiniteInputSolver.solve implements the ProjectionSolver interface (eq. 21)."""
    solver = discrete.solver
    x = np.array([-1.2, 0.0, 0.0])
    k, scores = solver.select(x, np.array([0.0]))
    projection = solver.solve(x, np.array([0.0]))
    assert projection.found and projection.evaluations == 25
    assert projection.u.tolist() == TURN_RATES[k : k + 1].tolist() == [-5.0]
    assert projection.psi == scores[k] >= 0 > scores[12]  # u = 0 itself is not permissive
    infeasible = ds.Shield(discrete.barrier, actions=[-1.0, 0.0, 1.0]).solver
    far = infeasible.solve(np.array([-1.05, 0.0, 0.0]), np.array([0.0]))
    assert not far.found and far.psi < 0
