"""Several inputs, input bounds, several barriers, infeasibility policies, robust margin."""

import numpy as np
import pytest

import delayshield as ds
from delayshield.systems import bicycle, double_integrator, unicycle


@pytest.fixture(scope="module")
def bike():
    return bicycle.make_scenario()


@pytest.fixture(scope="module")
def bounded_unicycle():
    def f(s, u):
        return [s[0] + 0.05 * np.cos(s[2]), s[1] + 0.05 * np.sin(s[2]), s[2] + 0.05 * u[0]]

    system = ds.DiscreteSystem(f, 3, 1, input_bounds=(-20.0, 20.0), name="bounded unicycle")
    return system, unicycle.make_barrier(system)


def _near_obstacle_states(rng, n):
    """Unicycle states at radius 1-1.6 heading roughly at the unit disc."""
    out = []
    for _ in range(n):
        r, a = rng.uniform(1.0, 1.6), rng.uniform(-np.pi, np.pi)
        out.append(np.array([r * np.cos(a), r * np.sin(a), a + np.pi + rng.uniform(-1.2, 1.2)]))
    return out


def test_scenarios_have_relative_degree_two(bike):
    assert [b.relative_degree for b in bike.barriers] == [2, 2, 2]
    di = double_integrator.make_scenario()
    assert [b.relative_degree for b in di.barriers] == [2]
    assert bike.system.n_u == 2 and bike.system.has_input_bounds
    np.testing.assert_array_equal(bike.system.lower_bounds, [-3.0, -0.6])


@pytest.mark.parametrize("solver", ["multistart", "multistart-ipopt"])
def test_multistart_nlp_agrees_with_exact_scalar_solver(bounded_unicycle, solver):
    """The exact scalar solver and the multi-start NLP give the same nearest input."""
    _, barrier = bounded_unicycle
    exact = ds.Shield(barrier, solver="scalar")
    nlp = ds.Shield(barrier, solver=solver)
    rng = np.random.default_rng(5)
    compared = 0
    for x in _near_obstacle_states(rng, 300):
        if not barrier.in_safe_set(x):
            continue
        u_h = np.array([rng.uniform(-20.0, 20.0)])
        r0 = exact.filter(x, u_h)
        if not r0.modified:
            continue
        r1 = nlp.filter(x, u_h)
        assert r1.certified and r1.modified
        assert abs(r1.u[0] - r0.u[0]) < 1e-6, (x, u_h, r0.u, r1.u)
        compared += 1
    assert compared >= 20


def test_every_returned_input_satisfies_all_barriers_or_is_flagged(bike):
    """Random states and random u_H on the 3-obstacle bicycle: certified means verified."""
    shield = ds.Shield(bike.barriers, on_infeasible="best_effort")
    rng = np.random.default_rng(11)
    lb, ub = bike.system.lower_bounds, bike.system.upper_bounds
    certified = flagged = 0
    for _ in range(150):
        x = np.array([rng.uniform(-4.0, 5.0), rng.uniform(-2.5, 2.5), rng.uniform(-np.pi, np.pi),
                      rng.uniform(0.0, 2.0)])
        u_h = rng.uniform(lb - 1.0, ub + 1.0)
        res = shield.filter(x, u_h)
        psi = np.array([b.psi(2, x, res.u) for b in bike.barriers])
        np.testing.assert_allclose(res.psi_values, psi, atol=1e-12)
        assert res.psi == pytest.approx(psi.min(), abs=1e-12)
        assert np.all(res.u >= lb) and np.all(res.u <= ub)
        if res.certified:
            certified += 1
            assert res.feasible and psi.min() >= -1e-9
            if not res.modified:
                np.testing.assert_array_equal(res.u, u_h)
        else:
            flagged += 1
            assert not res.feasible and psi.min() < 0.0
    assert certified > 100
    assert certified + flagged == 150


def test_shielded_random_policy_on_the_bicycle_never_violates(bike):
    """A uniform random policy over the input box, tau = 2, from random safe states heading
    at an obstacle: zero safety violations."""
    rng = np.random.default_rng(7)
    runs = active = 0
    while runs < 12:
        cx, cy, rad = bicycle.OBSTACLES[rng.integers(3)]
        ang, d = rng.uniform(-np.pi, np.pi), rad + rng.uniform(0.4, 1.5)
        x0 = np.array([cx + d * np.cos(ang), cy + d * np.sin(ang),
                       ang + np.pi + rng.uniform(-0.4, 0.4), rng.uniform(0.3, 1.2)])
        if not all(b.in_safe_set(x0) for b in bike.barriers):
            continue
        policy_rng = np.random.default_rng(runs)

        def policy(x, policy_rng=policy_rng):
            return policy_rng.uniform([-3.0, -0.6], [3.0, 0.6])

        ctrl = ds.SafeController(bike.system, bike.barriers, policy, delay=2)
        try:
            traj = ds.simulate(bike.system, ctrl, x0, 150, 2)
        except ds.ShieldInfeasible:
            continue  # no chained-permissive initial inputs from this state (Step 2)
        runs += 1
        active += int(traj.shield_active.sum())
        assert traj.first_unsafe_step is None and traj.min_h >= -1e-9
        assert traj.stop_reason == "completed"
        assert bool(np.all(traj.certified))
        for b, (cx_, cy_, r_) in zip(bike.barriers, bicycle.OBSTACLES, strict=True):
            d2 = (traj.states[:, 0] - cx_) ** 2 + (traj.states[:, 1] - cy_) ** 2
            assert np.all(d2 - r_**2 >= -1e-9), b.name
    assert active > 100  # the shield really had to act


def test_bicycle_scenario_closed_loop_reaches_goal_safely(bike):
    for tau in (0, 2):
        ctrl = ds.SafeController(bike.system, bike.barriers, bike.nominal, delay=tau)
        traj = ds.simulate(bike.system, ctrl, bike.x0, bike.steps, tau)
        assert traj.is_safe and traj.stop_reason == "completed"
        assert np.linalg.norm(traj.states[-1, :2] - bicycle.GOAL) < 0.6
        assert traj.shield_active.sum() > 10


def test_double_integrator_scenario_is_safe():
    sc = double_integrator.make_scenario()
    ctrl = ds.SafeController(sc.system, sc.barriers, sc.nominal, delay=2)
    traj = ds.simulate(sc.system, ctrl, sc.x0, sc.steps, 2)
    assert traj.is_safe
    assert np.linalg.norm(traj.states[-1, :2] - double_integrator.GOAL) < 1e-2
    assert np.all(np.abs(traj.inputs) <= double_integrator.A_MAX + 1e-12)


def _infeasible_bicycle_state():
    # heading straight at obstacle 1 at full speed, just outside it: braking cannot help
    return np.array([-3.42, 0.0, 0.0, 1.5])


def test_policy_raise_carries_state_best_input_and_psi_values(bike):
    shield = ds.Shield(bike.barriers)
    x = _infeasible_bicycle_state()
    with pytest.raises(ds.ShieldInfeasible) as info:
        shield.filter(x, [0.0, 0.0])
    err = info.value
    np.testing.assert_array_equal(err.state, x)
    assert err.best_input.shape == (2,) and err.psi_values.shape == (3,)
    assert err.psi == pytest.approx(err.psi_values.min()) and err.psi < 0.0
    np.testing.assert_allclose(err.psi_values, shield.psi_values(x, err.best_input))
    assert "no permissive input" in str(err)


def test_policy_best_effort_maximises_the_smallest_psi(bike):
    shield = ds.Shield(bike.barriers, on_infeasible="best_effort")
    x = _infeasible_bicycle_state()
    res = shield.filter(x, [0.0, 0.0])
    assert not res.certified and not res.feasible and res.modified
    # the best effort is at least as good as every point of a grid over the input box
    lb, ub = bike.system.lower_bounds, bike.system.upper_bounds
    grid = [np.array([a, d]) for a in np.linspace(lb[0], ub[0], 41)
            for d in np.linspace(lb[1], ub[1], 41)]
    best_grid = max(shield.psi(x, u) for u in grid)
    assert res.psi >= best_grid - 1e-6
    assert res.psi < 0.0


@pytest.mark.parametrize("delta", [0.0, 0.005, 0.02])
def test_robust_margin_is_enforced_with_several_barriers(bike, delta):
    shield = ds.Shield(bike.barriers, margin=delta, on_infeasible="best_effort")
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(60):
        x = np.array([rng.uniform(-4.0, 5.0), rng.uniform(-2.5, 2.5), rng.uniform(-np.pi, np.pi),
                      rng.uniform(0.0, 1.0)])
        res = shield.filter(x, rng.uniform([-3.0, -0.6], [3.0, 0.6]))
        if res.certified:
            assert res.psi >= delta - 1e-9
            checked += 1
    assert checked > 30


def test_margin_makes_the_closed_loop_more_conservative():
    sc = double_integrator.make_scenario()
    mins = []
    for delta in (0.0, 0.01):
        shield = ds.Shield(sc.barriers, margin=delta)
        ctrl = ds.SafeController(sc.system, sc.barriers, sc.nominal, delay=2, shield=shield)
        mins.append(ds.simulate(sc.system, ctrl, sc.x0, sc.steps, 2).min_h)
    assert mins[1] > mins[0] + 1e-3


def test_solver_choice_and_errors(bike, bounded_unicycle):
    assert isinstance(ds.Shield(bike.barriers).solver, ds.solvers.SequentialProjectionSolver)
    assert isinstance(ds.Shield(bike.barriers, solver="multistart").solver,
                      ds.solvers.MultiStartSolver)
    assert ds.Shield(bike.barriers, solver="ipopt").solver.name == "ipopt"
    assert ds.Shield(bike.barriers, solver="sqpmethod").solver.name == "sqpmethod"
    _, barrier = bounded_unicycle
    assert isinstance(ds.Shield(barrier).solver, ds.solvers.ClosedFormScalarSolver)
    assert isinstance(ds.Shield(barrier, solver="scalar").solver, ds.solvers.ScalarExactSolver)
    with pytest.raises(ds.InvalidInputError, match="n_u == 1"):
        ds.Shield(bike.barriers, solver="scalar")
    with pytest.raises(ds.InvalidInputError, match="solver"):
        ds.Shield(bike.barriers, solver="cvxpy")
    with pytest.raises(ds.InvalidInputError, match="same system"):
        ds.Shield([bike.barriers[0], barrier])
    with pytest.raises(ds.InvalidInputError, match="non-empty"):
        ds.Shield([barrier, "h"])


def test_a_shield_without_barriers_is_a_certified_pass_through(bounded_unicycle):
    """``Shield([])`` (no barrier in range, as CBFKit allows): u_H passes, certified, with a
    warning; with a system, projected onto its input box (the nearest input, exactly)."""
    import pickle

    from delayshield.shield import PassThroughWarning

    with pytest.warns(PassThroughWarning, match="passes every input through"):
        empty = ds.Shield([])
    r = empty.filter([1.0, 2.0, 0.0], [123.0])
    assert r.u.tolist() == [123.0] and r.certified and r.feasible and not r.modified
    assert r.psi == np.inf and r.psi_values.size == 0 and empty.psi([0.0], [0.0]) == np.inf
    system, _ = bounded_unicycle
    with pytest.warns(PassThroughWarning, match="projected onto the input bounds"):
        boxed = ds.Shield([], system=system)
    high = float(system.upper_bounds[0])
    r = boxed.filter([0.0, 0.0, 0.0], [high + 5.0])
    assert r.u.tolist() == [high] and r.modified and r.certified
    assert boxed.filter([0.0, 0.0, 0.0], [0.5]).u.tolist() == [0.5]
    with pytest.raises(ds.InvalidInputError, match=r"n_u|shape|size"):
        boxed.filter([0.0, 0.0, 0.0], [0.5, 1.0])
    with pytest.raises(ds.InvalidInputError, match="finite"):
        empty.filter([np.nan], [0.0])
    with pytest.raises(ds.InvalidInputError, match="nothing to compile"):
        empty.compile()
    with pytest.raises(ds.InvalidInputError, match="only for a shield without barriers"):
        ds.Shield(bounded_unicycle[1], system=system)
    again = pickle.loads(pickle.dumps(boxed))
    assert again.filter([0.0, 0.0, 0.0], [high + 1]).u.tolist() == [high]
    batch = boxed.filter_batch(np.zeros((2, 3)), [[0.5], [high + 2.0]])
    assert batch.u.ravel().tolist() == [0.5, high] and batch.modified.tolist() == [False, True]
    assert batch.certified.all() and batch.psi_values.shape == (2, 0)


@pytest.mark.parametrize("solver", ["sqpmethod", "ipopt"])
def test_single_local_nlp_is_certified_or_raises(bike, solver):
    """A local solver may miss the nearest input but never returns an uncertified one."""
    shield = ds.Shield(bike.barriers, solver=solver)
    rng = np.random.default_rng(4)
    for _ in range(40):
        x = np.array([rng.uniform(-4.0, 5.0), rng.uniform(-2.5, 2.5), rng.uniform(-np.pi, np.pi),
                      rng.uniform(0.0, 1.0)])
        try:
            res = shield.filter(x, rng.uniform([-3.0, -0.6], [3.0, 0.6]))
        except ds.ShieldInfeasible:
            continue
        assert res.certified and res.psi >= -1e-9
