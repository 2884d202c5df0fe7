"""Exact solvers (solvers/exact.py): closed forms for one input, the exact QP for several;
"globally nearest" checked against brute force (dense sampling)."""

import math

import numpy as np

import delayshield as ds
from delayshield.solvers.exact import (
    affine_set,
    intersect,
    nearest_in,
    polish,
    quadratic_set,
    trig_set,
)
from delayshield.systems import unicycle

# --------------------------------------------------------------------------- interval algebra


def test_interval_sets_in_closed_form():
    assert affine_set(-1.0, 2.0, -5.0, 5.0) == [(0.5, 5.0)]
    assert affine_set(-1.0, -2.0, -5.0, 5.0) == [(-5.0, -0.5)]
    assert affine_set(1.0, 0.0, -5.0, 5.0) == [(-5.0, 5.0)]
    assert affine_set(-1.0, 0.0, -5.0, 5.0) == []
    # 1 - u^2 >= 0 and u^2 - 1 >= 0
    assert quadratic_set(1.0, 0.0, -1.0, -5.0, 5.0) == [(-1.0, 1.0)]
    assert quadratic_set(-1.0, 0.0, 1.0, -5.0, 5.0) == [(-5.0, -1.0), (1.0, 5.0)]
    assert quadratic_set(-1.0, 0.0, 1.0, -0.5, 0.5) == []
    assert quadratic_set(1.0, 0.0, 1.0, -5.0, 5.0) == [(-5.0, 5.0)]
    # (u - 2)(u - 3) >= 0 -> u <= 2 or u >= 3
    assert quadratic_set(6.0, -5.0, 1.0, 0.0, 10.0) == [(0.0, 2.0), (3.0, 10.0)]
    # cos(u) >= 0.5 on [-pi, 3 pi]: |u - 2 pi n| <= pi/3
    pieces = trig_set(-0.5, 1.0, 0.0, 1.0, -math.pi, 3 * math.pi)
    np.testing.assert_allclose(pieces, [(-math.pi / 3, math.pi / 3),
                                        (5 * math.pi / 3, 7 * math.pi / 3)], rtol=1e-15)
    assert trig_set(-2.0, 1.0, 0.0, 1.0, 0.0, 10.0) == []
    assert trig_set(2.0, 1.0, 0.0, 1.0, 0.0, 10.0) == [(0.0, 10.0)]
    assert trig_set(0.0, 1.0, 0.0, 1000.0, 0.0, 10.0) is None  # too many pieces
    assert intersect([(0.0, 2.0), (3.0, 5.0)], [(1.0, 4.0)]) == [(1.0, 2.0), (3.0, 4.0)]
    assert nearest_in([(0.0, 2.0), (3.0, 5.0)], 2.5, [False, False]) == 0  # tie: smaller
    assert nearest_in([(0.0, 2.0), (3.0, 5.0)], 2.6, [False, False]) == 1
    assert nearest_in([(0.0, 2.0), (3.0, 5.0)], 2.6, [False, True]) == 0


def test_polish_projects_onto_the_active_constraints():
    g = np.array([[1.0, 1.0], [1.0, -1.0]])
    e = np.array([-1.0, 0.0])  # u0 + u1 >= 1, u0 - u1 >= 0
    lo, hi = np.array([-5.0, -5.0]), np.array([5.0, 5.0])
    np.testing.assert_allclose(polish(g, e, [0], np.zeros(2), lo, hi, []), [0.5, 0.5])
    np.testing.assert_allclose(polish(g, e, [0, 1], np.array([0.0, 3.0]), lo, hi, []),
                               [0.5, 0.5])
    # u1 fixed at its lower bound -5: u0 = 1 - u1 = 6 on the first constraint
    np.testing.assert_allclose(polish(g, e, [0], np.array([0.0, -9.0]), lo, hi, [1]),
                               [6.0, -5.0])
    assert polish(g, e, [0, 0], np.zeros(2), lo, hi, []) is None  # singular Gram matrix


# --------------------------------------------------------------------------- one input
_MAPPED: dict = {}


def _brute_nearest(shield, x, u_h, lo, hi, n=100001):
    """min |u - u_H| over a dense grid of [lo, hi] with min psi >= margin (None if none)."""
    grid = np.linspace(lo, hi, n)
    key = (id(shield), n)
    if key not in _MAPPED:
        _MAPPED[key] = shield.min_constraint.map(n)
    fn = _MAPPED[key]
    vals = np.asarray(fn(x, grid[None, :]), dtype=float).reshape(-1)
    ok = vals >= shield.margin
    if not ok.any():
        return None
    return float(np.min(np.abs(grid[ok] - u_h))), (hi - lo) / (n - 1)


def _unicycle_states(rng, n):
    out = []
    for _ in range(n):
        r, a = rng.uniform(1.0, 1.3), rng.uniform(-np.pi, np.pi)
        out.append(np.array([r * np.cos(a), r * np.sin(a), a + np.pi + rng.uniform(-0.4, 0.4)]))
    return out


def test_closed_form_is_globally_nearest_against_brute_force_and_the_grid_search():
    system = unicycle.make_system(max_turn_rate=60.0)
    barriers = [unicycle.make_barrier(system),
                ds.HighOrderCBF(system, lambda s: (s[0] - 1.6) ** 2 + (s[1] - 0.4) ** 2 - 0.25,
                                [0.5, 0.5], name="second disc")]
    exact = ds.Shield(barriers, on_infeasible="best_effort")
    grid = ds.Shield(barriers, solver="scalar", on_infeasible="best_effort")
    assert isinstance(exact.solver, ds.solvers.ClosedFormScalarSolver)
    rng = np.random.default_rng(3)
    compared = 0
    for x in _unicycle_states(rng, 60):
        if not all(b.in_safe_set(x) for b in barriers):
            continue
        u_h = rng.uniform(-5.0, 5.0)
        res = exact.filter(x, [u_h])
        ref = grid.filter(x, [u_h])
        assert res.certified == ref.certified
        if not (res.modified and res.certified):
            continue
        assert res.psi >= -1e-9 and -60.0 <= res.u[0] <= 60.0
        assert abs(res.u[0] - ref.u[0]) <= 1e-9
        brute = _brute_nearest(exact, x, u_h, -60.0, 60.0, n=40001)
        assert brute is not None
        dist, spacing = brute
        assert abs(res.u[0] - u_h) <= dist + 1e-12  # never farther than any sample
        assert abs(res.u[0] - u_h) >= dist - spacing  # and a sample within one spacing
        compared += 1
        if compared == 20:
            break
    assert compared == 20
    assert exact.solver.refused < 5  # refusals are K(x) empty (the grid decides)


def test_the_nudge_takes_a_newton_step_on_the_generated_psi():
    """The closed-form end of a piece is off the generated psi_r's root by round-off; the
    nudge (one Newton step with the closed form's slope, then doubling steps) lands on the
    permissive side within 1e-9 of it. Where the end itself is not permissive it takes
    about 3 psi_r evaluations on these states (the doubling steps alone took 5.4)."""
    from delayshield.solvers.exact import nearest_in

    shield = ds.Shield(unicycle.make_barrier(unicycle.make_system()))
    solver, grid = shield.solver, shield.solver.grid
    rng = np.random.default_rng(5)
    evaluations = []
    for x in _unicycle_states(rng, 300):
        u_h = float(rng.uniform(-5.0, 5.0))
        pieces = solver.permissive_set(x, u_h)
        if not pieces:
            continue
        lo, hi = pieces[nearest_in(pieces, u_h, [False] * len(pieces))]
        p = min(max(u_h, lo), hi)
        if p == u_h:
            continue
        end_fails = grid._g(x, p) < 0.0
        before = grid._evaluations
        u = solver._nudge(x, p, lo, hi)
        if end_fails:
            evaluations.append(grid._evaluations - before)
        assert u is not None and lo <= u <= hi and abs(u - p) <= 1e-9 * (1.0 + abs(p))
        assert grid._g(x, u) >= 0.0
    assert len(evaluations) >= 40
    assert np.mean(evaluations) < 4.0


def test_closed_form_mixes_affine_quadratic_and_trig_barriers_with_bounds():
    """A 1-D double integrator: a wall (affine), a forbidden slab (quadratic, convex psi)
    and a speed cap (quadratic, concave psi), one input in [-3, 3]."""
    T = 0.1
    lin = ds.DiscreteSystem(lambda x, u: [x[0] + T * x[1], x[1] + T * u[0]], 2, 1,
                            input_bounds=(-3.0, 3.0))
    barriers = [ds.HighOrderCBF(lin, lambda x: 2.0 - x[0], [0.5, 0.5], name="wall"),
                ds.HighOrderCBF(lin, lambda x: (x[0] + 1.0) ** 2 - 0.04, [0.6, 0.6],
                                name="slab"),
                ds.HighOrderCBF(lin, lambda x: 4.0 - x[1] ** 2, [0.5], name="speed")]
    shield = ds.Shield(barriers, on_infeasible="best_effort")
    assert [b.kind for b in shield.structure.barriers] == ["affine", "quadratic", "quadratic"]
    assert isinstance(shield.solver, ds.solvers.ClosedFormScalarSolver)
    rng = np.random.default_rng(8)
    compared = 0
    for _ in range(300):
        x = np.array([rng.uniform(-3.0, 1.9), rng.uniform(-1.9, 1.9)])
        if not all(b.in_safe_set(x) for b in barriers):
            continue
        u_h = rng.uniform(-4.0, 4.0)
        res = shield.filter(x, [u_h])
        if not (res.modified and res.certified):
            continue
        brute = _brute_nearest(shield, x, u_h, -3.0, 3.0, n=20001)
        assert brute is not None
        dist, spacing = brute
        assert dist - spacing <= abs(res.u[0] - u_h) <= dist + 1e-12
        compared += 1
        if compared == 30:
            break
    assert compared == 30


# --------------------------------------------------------------------------- several inputs
def _linear_system(n_u=2):
    T = 0.1
    if n_u == 2:
        def f(x, u):
            return [x[0] + T * x[2], x[1] + T * x[3], x[2] + T * u[0], x[3] + T * u[1]]
        return ds.DiscreteSystem(f, 4, 2, input_bounds=(-2.0, 2.0), name="point robot")

    def f4(x, u):
        return [x[0] + T * x[1], x[1] + T * u[0], x[2] + T * x[3], x[3] + T * u[1],
                x[4] + T * u[2], x[5] + T * u[3]]
    return ds.DiscreteSystem(f4, 6, 4, input_bounds=(-2.0, 2.0), name="4-input")


def test_qp_is_the_globally_nearest_point_of_the_polytope_and_box():
    system = _linear_system(2)
    barriers = [ds.HighOrderCBF(system, lambda x: 1.0 - x[0] - 0.5 * x[1], [0.3, 0.3]),
                ds.HighOrderCBF(system, lambda x: 1.0 + x[1] - 0.2 * x[0], [0.3, 0.3]),
                ds.HighOrderCBF(system, lambda x: 1.5 + x[0], [0.4, 0.4])]
    shield = ds.Shield(barriers, on_infeasible="best_effort")
    assert shield.structure.kind == "affine" and shield.structure.nearest == "global"
    assert isinstance(shield.solver, ds.solvers.AffineProjectionSolver)
    rng = np.random.default_rng(2)
    axis = np.linspace(-2.0, 2.0, 201)
    uu = np.stack(np.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    batch = shield.constraints.map(uu.shape[0])
    compared = 0
    for _ in range(60):
        x = rng.normal(size=4) * [0.5, 0.5, 1.0, 1.0]
        u_h = rng.uniform(-3.0, 3.0, size=2)
        res = shield.filter(x, u_h)
        if not (res.modified and res.certified):
            continue
        vals = np.asarray(batch(x, uu.T), dtype=float).T
        ok = vals.min(axis=1) >= 0.0
        assert ok.any()
        dist = np.min(np.linalg.norm(uu[ok] - u_h, axis=1))
        got = np.linalg.norm(res.u - u_h)
        assert got <= dist + 1e-12 and got >= dist - 0.02 * math.sqrt(2)
        compared += 1
        if compared == 15:
            break
    assert compared == 15


def test_qp_with_four_inputs_satisfies_kkt_and_beats_multistart():
    system = _linear_system(4)
    barriers = [ds.HighOrderCBF(system, lambda x: 1.0 - x[0] - 0.5 * x[2], [0.3, 0.3]),
                ds.HighOrderCBF(system, lambda x: 1.0 + x[2], [0.3, 0.3]),
                ds.HighOrderCBF(system, lambda x: 2.0 - x[4] - x[5], [0.5])]
    shield = ds.Shield(barriers)
    local = ds.Shield(barriers, solver="multistart")
    rng = np.random.default_rng(1)
    compared = 0
    for _ in range(80):
        x = rng.normal(size=6) * [0.5, 1, 0.5, 1, 0.5, 1]
        u_h = rng.uniform(-3.0, 3.0, size=4)
        try:
            res = shield.filter(x, u_h)
        except ds.ShieldInfeasible:
            continue
        if not res.modified:
            continue
        ref = local.filter(x, u_h)
        assert np.linalg.norm(res.u - u_h) <= np.linalg.norm(ref.u - u_h) + 1e-12
        np.testing.assert_allclose(res.u, ref.u, atol=1e-8)
        compared += 1
    assert compared >= 30


def test_trig_set_refuses_ranges_where_the_period_index_cannot_count():
    # An unstable nominal (the paper's H at T = 0.3) sends u_H to 1e18 and beyond: the
    # period indices of cos(T u) then exceed 2^52, where a float counter would not move
    # (the C twin looped for ever). Both refuse, and the grid search answers instead.
    assert trig_set(-0.5, 1.0, 0.0, 0.05, 1e20, 1e20 + 100.0) is None
    assert trig_set(-0.5, 1.0, 0.0, 0.05, -math.inf, math.inf) is None
    assert trig_set(-0.5, 1.0, 0.0, 0.05, -10.0, 10.0) == [(-10.0, 10.0)]


def test_huge_nominal_inputs_get_the_same_answer_natively_and_in_python():
    system = unicycle.make_system()
    shield = ds.Shield(unicycle.make_barrier(system), on_infeasible="best_effort")
    compiled = shield.compile()
    for x, uh in [([-1.2, 0.0, 2e17], [1e19]), ([-1.2, 0.05, 3.0], [-4e18]),
                  ([-1.2, 0.0, 0.0], [1e300])]:
        py, c = shield.filter(x, uh), compiled.filter(x, uh)
        assert py.u.tobytes() == c.u.tobytes() and py.certified == c.certified
        assert c.certified == (c.psi >= shield.margin - shield.tol)
