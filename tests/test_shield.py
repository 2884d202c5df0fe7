"""The shield (paper, Step 5, eqs. 20-21) with the exact scalar solver."""

from __future__ import annotations

import numpy as np
import pytest

from delayshield import (
    DiscreteSystem,
    InvalidInputError,
    Shield,
    ShieldInfeasible,
)
from delayshield.systems import unicycle

T = unicycle.T
PERIOD = 2 * np.pi / T

_BATCHES: dict = {}


def _psi_r_on_grid(barrier, x, grid):
    """psi_r(x, u) for every u of a 1-D grid, in one vectorised CasADi call."""
    fun = barrier.psi_r_function
    key = (id(fun), grid.size)
    if key not in _BATCHES:
        _BATCHES[key] = (fun, fun.map(grid.size))
    batch = _BATCHES[key][1]
    return np.asarray(batch(np.asarray(x, dtype=float), grid[None, :]), dtype=float).reshape(-1)


def _nearest_on_grid(barrier, x, u_h, level=0.0, half_width=100.0, n=200001, ring=2000):
    """``min |u - u_h|`` over the ``u`` of ``linspace(u_h - half_width, u_h + half_width, n)``
    with ``psi_r(x, u) >= level`` (None if there is none): the brute-force answer.

    The grid is searched outwards from its centre ``u_h`` in rings of ``ring`` points per
    side; every point of a later ring is farther from ``u_h`` than every point of an earlier
    one, so the first ring with a permissive point holds the global minimum. The result is
    the same number as evaluating the whole grid, at a fraction of the cost.
    """
    grid = np.linspace(u_h - half_width, u_h + half_width, n)
    c = (n - 1) // 2
    assert (n - 1) % 2 == 0 and c % ring == 0
    for k in range(c // ring):
        if k == 0:
            idx = np.arange(c - ring, c + ring + 1)
        else:
            idx = np.concatenate([np.arange(c - (k + 1) * ring, c - k * ring),
                                  np.arange(c + k * ring + 1, c + (k + 1) * ring + 1)])
        pts = grid[idx]
        ok = _psi_r_on_grid(barrier, x, pts) >= level
        if ok.any():
            return float(np.min(np.abs(pts[ok] - u_h)))
    return None


def _near_obstacle_state(rng, r_lo=1.0, r_hi=2.0):
    r, ang = rng.uniform(r_lo, r_hi), rng.uniform(-np.pi, np.pi)
    return np.array([r * np.cos(ang), r * np.sin(ang), rng.uniform(-np.pi, np.pi)])


@pytest.fixture(scope="module")
def shield(unicycle_barrier):
    return Shield(unicycle_barrier)


@pytest.fixture(scope="module")
def bounded_barrier():
    def f(s, u):
        return [s[0] + T * np.cos(s[2]), s[1] + T * np.sin(s[2]), s[2] + T * u[0]]

    system = DiscreteSystem(f, n_x=3, n_u=1, input_bounds=(-2, 2), name="bounded unicycle")
    return unicycle.make_barrier(system)


# --------------------------------------------------------------------------- pass-through
def test_pass_through_when_permissive(shield, unicycle_barrier):
    x = unicycle.X0
    u_h = unicycle.nominal(x)
    res = shield.filter(x, u_h)
    assert not res.modified and res.certified and res.feasible
    np.testing.assert_array_equal(res.u, u_h)
    np.testing.assert_array_equal(res.u_nominal, u_h)
    assert res.psi == unicycle_barrier.psi(2, x, u_h)
    assert res.psi > 0


def test_pass_through_everywhere_far_away(shield):
    rng = np.random.default_rng(30)
    for u_h in rng.uniform(-1e3, 1e3, size=20):
        res = shield.filter([5.0, 5.0, 0.3], [u_h])
        assert not res.modified
        assert res.u[0] == u_h


def test_pass_through_near_the_obstacle(shield, unicycle_barrier):
    # (-1.3, 0.1, 0) heading at the disc: going straight is still permissive here
    x = np.array([-1.3, 0.1, 0.0])
    assert unicycle_barrier.is_permissive(x, [0.0])
    res = shield.filter(x, [0.0])
    assert not res.modified
    assert res.u[0] == 0.0
    assert res.psi == pytest.approx(0.0525, abs=1e-12)


def test_modified_when_not_permissive(shield, unicycle_barrier):
    x = np.array([-1.2, 0.0, 0.0])
    assert unicycle_barrier.psi(2, x, [0.0]) < 0
    res = shield.filter(x, [0.0])
    assert res.modified and res.certified and res.feasible
    assert res.u[0] != 0.0
    assert res.psi >= -1e-9
    assert res.psi == unicycle_barrier.psi(2, x, res.u)
    assert unicycle_barrier.is_permissive(x, res.u, tol=1e-9)
    # it lies on the boundary of K(x): psi_r is (numerically) zero there
    assert abs(res.psi) < 1e-9
    # here phi = -pi/2, so psi_2 = c - A cos(T u): the boundary is at |u| = arccos(c / A) / T
    # (turning left or right is equally close by symmetry)
    c, amp, phi = unicycle.paper_psi2_terms(x)
    assert phi == pytest.approx(-np.pi / 2)
    assert abs(res.u[0]) == pytest.approx(np.arccos(c / amp) / T, abs=1e-8)


def test_shield_returns_globally_nearest_permissive_input(shield, unicycle_barrier):
    rng = np.random.default_rng(31)
    checked = 0
    while checked < 25:
        x = _near_obstacle_state(rng)
        u_h = rng.uniform(-60.0, 60.0)
        c, amp, _ = unicycle.paper_psi2_terms(x)
        if c + amp < 1e-4 or unicycle_barrier.is_permissive(x, [u_h]):
            continue
        brute = _nearest_on_grid(unicycle_barrier, x, u_h)  # 0.001 steps over u_h +- 100
        assert brute is not None
        res = shield.filter(x, [u_h])
        assert res.modified and res.certified and res.feasible
        assert unicycle_barrier.is_permissive(x, res.u)
        assert abs(res.u[0] - u_h) <= brute + 1e-6, (x, u_h, res.u, brute)
        # and it really is a boundary point, not something much closer than the grid allows
        assert abs(res.u[0] - u_h) >= brute - 200.0 / 200000 - 1e-9
        checked += 1


def test_nearest_picks_the_closer_of_two_windows(shield, unicycle_barrier):
    # u_H just right of the non-permissive gap: the nearest permissive input is on the right.
    x = np.array([-1.2, 0.0, 0.0])
    res0 = shield.filter(x, [0.0])
    edge = abs(res0.u[0])
    for u_h, sign in ((0.3 * edge, 1.0), (-0.3 * edge, -1.0), (0.9 * edge, 1.0)):
        res = shield.filter(x, [u_h])
        assert np.sign(res.u[0]) == sign
        assert res.u[0] == pytest.approx(sign * edge, abs=1e-8)


# --------------------------------------------------------------------------- bounds
def test_input_bounds_are_respected(bounded_barrier):
    sh = Shield(bounded_barrier, on_infeasible="best_effort")
    rng = np.random.default_rng(32)
    grid = np.linspace(-2.0, 2.0, 40001)
    n_modified = 0
    for _ in range(40):
        x = _near_obstacle_state(rng, 1.1, 2.0)
        u_h = rng.uniform(-20.0, 20.0)
        res = sh.filter(x, [u_h])
        assert -2.0 <= res.u[0] <= 2.0
        ok = _psi_r_on_grid(bounded_barrier, x, grid) >= 0.0
        if not res.feasible:
            assert not ok.any()
            continue
        assert res.certified and res.psi >= -1e-9
        assert bounded_barrier.is_permissive(x, res.u, tol=1e-9)
        if -2.0 <= u_h <= 2.0 and bounded_barrier.is_permissive(x, [u_h]):
            assert not res.modified and res.u[0] == u_h
        else:
            n_modified += 1
            assert res.modified
            brute = float(np.min(np.abs(grid[ok] - u_h)))
            assert abs(res.u[0] - u_h) <= brute + 1e-6
    assert n_modified >= 10


def test_out_of_bounds_nominal_is_clipped_when_bound_is_permissive(bounded_barrier):
    sh = Shield(bounded_barrier)
    res = sh.filter([5.0, 5.0, 0.0], [10.0])
    assert res.modified and res.certified
    assert res.u[0] == 2.0
    res = sh.filter([5.0, 5.0, 0.0], [-7.5])
    assert res.u[0] == -2.0


def test_bounds_can_make_the_shield_infeasible(bounded_barrier, unicycle_barrier):
    # At (-1.2, 0, 0) one needs |u| ~ 4.2 to stay safe: unbounded it works, with |u| <= 2 not.
    x = np.array([-1.2, 0.0, 0.0])
    assert Shield(unicycle_barrier).filter(x, [0.0]).certified
    with pytest.raises(ShieldInfeasible) as info:
        Shield(bounded_barrier).filter(x, [0.0])
    err = info.value
    assert -2.0 <= err.best_input[0] <= 2.0
    brute = _psi_r_on_grid(bounded_barrier, x, np.linspace(-2, 2, 40001)).max()
    assert err.psi == pytest.approx(brute, abs=1e-6)
    assert err.psi < 0


# --------------------------------------------------------------------------- infeasible
INFEASIBLE_STATES = [
    np.array([-0.5, 0.0, 0.0]),  # inside the disc, heading to its centre
    np.array([0.3, -0.6, 2.0]),
    np.array([-0.2, 0.4, -1.2]),
]


@pytest.mark.parametrize("x", INFEASIBLE_STATES)
def test_empty_k_raises(unicycle_barrier, x):
    c, amp, _ = unicycle.paper_psi2_terms(x)
    assert c + amp < 0
    brute = _psi_r_on_grid(unicycle_barrier, x, np.linspace(0.0, PERIOD, 20001)).max()
    with pytest.raises(ShieldInfeasible) as info:
        Shield(unicycle_barrier, on_infeasible="raise").filter(x, [1.0])
    err = info.value
    assert isinstance(err, RuntimeError)
    np.testing.assert_array_equal(err.state, x)
    assert err.best_input is not None and err.best_input.shape == (1,)
    assert np.isfinite(err.best_input).all()
    assert err.psi is not None and err.psi < 0
    assert err.psi == pytest.approx(brute, abs=1e-6)
    assert err.psi == pytest.approx(unicycle_barrier.psi(2, x, err.best_input), abs=1e-12)


@pytest.mark.parametrize("x", INFEASIBLE_STATES)
@pytest.mark.parametrize("u_h", [-37.0, 0.0, 12.5])
def test_empty_k_best_effort(unicycle_barrier, x, u_h):
    brute = _psi_r_on_grid(unicycle_barrier, x, np.linspace(0.0, PERIOD, 20001)).max()
    c, amp, _ = unicycle.paper_psi2_terms(x)
    assert brute == pytest.approx(c + amp, abs=1e-7)
    res = Shield(unicycle_barrier, on_infeasible="best_effort").filter(x, [u_h])
    assert not res.certified and not res.feasible
    assert res.modified
    assert res.u_nominal[0] == u_h
    assert res.psi == pytest.approx(brute, abs=1e-6)
    assert res.psi == pytest.approx(unicycle_barrier.psi(2, x, res.u), abs=1e-12)
    assert res.psi < 0


# --------------------------------------------------------------------------- options
@pytest.mark.parametrize("policy", ["ignore", "RAISE", "", None, 1])
def test_invalid_policy_raises(unicycle_barrier, policy):
    with pytest.raises(InvalidInputError, match="on_infeasible"):
        Shield(unicycle_barrier, on_infeasible=policy)


@pytest.mark.parametrize("margin", [-0.1, -1e-12, np.nan, np.inf, "0.1", None])
def test_invalid_margin_raises(unicycle_barrier, margin):
    with pytest.raises(InvalidInputError, match="margin"):
        Shield(unicycle_barrier, margin=margin)


@pytest.mark.parametrize("tol", [-1.0, np.nan, np.inf])
def test_invalid_tol_raises(unicycle_barrier, tol):
    with pytest.raises(InvalidInputError, match="tol"):
        Shield(unicycle_barrier, tol=tol)


def test_invalid_solver_and_barrier_raise(unicycle_barrier):
    with pytest.raises(InvalidInputError, match="solver"):
        Shield(unicycle_barrier, solver="qp")
    with pytest.raises(InvalidInputError, match="solver"):
        Shield(unicycle_barrier, solver=object())
    with pytest.raises(InvalidInputError, match="barrier"):
        Shield("not a barrier")
    with pytest.raises(InvalidInputError):
        Shield(unicycle_barrier, grid_points=2)
    with pytest.raises(InvalidInputError):
        Shield(unicycle_barrier, search_radius=0.0)


@pytest.mark.parametrize(
    "x, u, name",
    [([1.0, 2.0], [0.0], "x"), ([1.0, 2.0, np.nan], [0.0], "x"),
     ([2.0, 0.0, 0.0], [np.inf], "u_nominal"), ([2.0, 0.0, 0.0], [1.0, 2.0], "u_nominal")],
)
def test_filter_bad_arguments_raise(shield, x, u, name):
    with pytest.raises(InvalidInputError, match=rf"^{name}\b"):
        shield.filter(x, u)


@pytest.mark.parametrize("margin", [0.01, 0.03])
def test_margin_is_enforced(unicycle_barrier, margin):
    sh = Shield(unicycle_barrier, margin=margin)
    rng = np.random.default_rng(33)
    n_modified = 0
    checked = 0
    while checked < 40:
        # close to the disc and heading roughly at it
        r, ang = rng.uniform(1.05, 1.6), rng.uniform(-np.pi, np.pi)
        theta = ang + np.pi + rng.uniform(-np.pi / 2, np.pi / 2)
        x = np.array([r * np.cos(ang), r * np.sin(ang), theta])
        c, amp, _ = unicycle.paper_psi2_terms(x)
        if c + amp < margin + 1e-4:
            continue
        u_h = rng.uniform(-5.0, 5.0)
        res = sh.filter(x, [u_h])
        assert res.certified and res.feasible
        assert res.psi >= margin
        assert unicycle_barrier.psi(2, x, res.u) >= margin
        psi_h = unicycle_barrier.psi(2, x, [u_h])
        assert res.modified == (psi_h < margin)
        if res.modified:
            n_modified += 1
            brute = _nearest_on_grid(unicycle_barrier, x, u_h, level=margin)
            assert brute is not None
            assert abs(res.u[0] - u_h) <= brute + 1e-6
        checked += 1
    assert n_modified >= 5


def test_margin_modifies_inputs_that_are_only_barely_permissive(unicycle_barrier):
    x = np.array([-1.3, 0.1, 0.0])
    psi0 = unicycle_barrier.psi(2, x, [0.0])
    assert 0 < psi0 < 0.06
    assert not Shield(unicycle_barrier).filter(x, [0.0]).modified
    res = Shield(unicycle_barrier, margin=0.06).filter(x, [0.0])
    assert res.modified and res.psi >= 0.06


def test_margin_larger_than_max_psi_is_infeasible(unicycle_barrier):
    x = np.array([-1.2, 0.0, 0.0])
    c, amp, _ = unicycle.paper_psi2_terms(x)
    with pytest.raises(ShieldInfeasible):
        Shield(unicycle_barrier, margin=c + amp + 0.01).filter(x, [0.0])
    res = Shield(unicycle_barrier, margin=c + amp + 0.01, on_infeasible="best_effort").filter(
        x, [0.0]
    )
    assert not res.certified and res.psi == pytest.approx(c + amp, abs=1e-6)


def test_custom_solver_object_is_used_and_rechecked(unicycle_barrier):
    from delayshield.solvers import Projection

    class LyingSolver:
        name = "liar"

        def solve(self, x, u_nominal):
            return Projection(u=np.array([0.0]), psi=1.0, found=True)

    x = np.array([-1.2, 0.0, 0.0])  # u = 0 is not permissive here
    with pytest.raises(ShieldInfeasible):
        Shield(unicycle_barrier, solver=LyingSolver()).filter(x, [0.5])
    res = Shield(unicycle_barrier, solver=LyingSolver(), on_infeasible="best_effort").filter(
        x, [0.5]
    )
    assert not res.certified
    assert res.psi == pytest.approx(unicycle_barrier.psi(2, x, [0.0]), abs=1e-12)


# --------------------------------------------------------------------------- certify / refuse
def test_certify_is_the_one_rule(unicycle_barrier):
    """margin exactly for an input taken as it is, margin - tol for a refined answer;
    bounds, non-finite inputs and NaN values never certify."""
    shield = Shield(unicycle_barrier, margin=0.01, tol=1e-9)
    x = np.array([-1.2, 0.0, 0.0])
    res = shield.filter(x, [0.0])
    cert = shield.certify(x, res.u)
    assert cert.certified and cert.threshold == 0.01 - 1e-9 and cert.psi == res.psi
    np.testing.assert_array_equal(cert.psi_values, res.psi_values)
    # an input just inside the tolerance: certified as a refined answer only
    lo, hi = res.u[0], 0.0  # permissive, not permissive (u_H)
    for _ in range(200):  # bisect for psi = margin - tol / 2
        mid = 0.5 * (lo + hi)
        if shield.psi(x, [mid]) >= 0.01 - 0.5e-9:
            lo = mid
        else:
            hi = mid
    almost = shield.certify(x, [lo])
    assert 0.01 - 1e-9 <= almost.psi < 0.01
    assert almost.certified and not shield.certify(x, [lo], refined=False).certified
    assert not shield.certify(x, [np.inf]).certified
    assert shield.certify(x, [np.nan]).psi == -np.inf
    bounded = Shield(unicycle_barrier.__class__(
        DiscreteSystem(lambda s, u: [s[0] + T * np.cos(s[2]), s[1] + T * np.sin(s[2]),
                                     s[2] + T * u[0]], 3, 1, input_bounds=(-1, 1)),
        unicycle.h, unicycle.ALPHAS))
    far = np.array([5.0, 5.0, 0.0])
    out = bounded.certify(far, [2.0])
    assert out.psi > 0 and not out.within_bounds and not out.certified
    with pytest.raises(InvalidInputError):
        shield.certify(x, [0.0, 1.0])


def test_refuse_applies_the_policy_with_one_message(unicycle_barrier):
    x, uh, best = np.array([-1.2, 0.0, 0.0]), np.array([0.0]), np.array([3.0])
    values = np.array([-0.5])
    with pytest.raises(ShieldInfeasible, match=r"no permissive input .* best input \[3.0\]") as e:
        Shield(unicycle_barrier).refuse(x, uh, best, values)
    assert e.value.psi == -0.5 and e.value.best_input.tolist() == [3.0]
    res = Shield(unicycle_barrier, on_infeasible="best_effort").refuse(x, uh, best, values)
    assert (res.certified, res.feasible, res.modified, res.psi) == (False, False, True, -0.5)


# -- the batched filter (one native call for N states) ---------------------------------
needs_cc = pytest.mark.skipif(__import__("delayshield").native.find_compiler() is None,
                              reason="no C compiler")


def _unicycle_rows(n, seed=0):
    """States around and inside the unit circle (deep inside: no permissive input), u_H."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(0.5, 1.6, n)
    a = rng.uniform(-np.pi, np.pi, n)
    states = np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(-np.pi, np.pi, n)])
    return states, rng.uniform(-30.0, 30.0, (n, 1))


def _assert_row_equals(batch, k, single):
    assert np.array_equal(batch.u[k], single.u)
    assert np.array_equal(batch.u_nominal[k], single.u_nominal)
    assert np.array_equal(batch.psi_values[k], single.psi_values)
    assert batch.psi[k] == single.psi
    assert (batch.modified[k], batch.certified[k], batch.feasible[k]) == (
        single.modified, single.certified, single.feasible)


@needs_cc
def test_filter_batch_rows_equal_filter_bit_for_bit(unicycle_barrier):
    """One native call for 256 states: every row is what CompiledFilter.filter answers."""
    shield = Shield(unicycle_barrier, on_infeasible="best_effort")
    fast = shield.compile()
    states, inputs = _unicycle_rows(256)
    batch = fast.filter_batch(states, inputs)
    assert len(batch) == 256 and batch.u.shape == (256, 1) and batch.psi_values.shape == (256, 1)
    for k in range(256):
        _assert_row_equals(batch, k, fast.filter(states[k], inputs[k]))
    # every branch was exercised: pass-through, projection, no permissive input
    assert batch.modified.any() and (~batch.modified).any() and (~batch.feasible).any()
    assert np.all(batch.psi[batch.certified] >= -shield.tol)
    with pytest.raises(ValueError):
        batch.u[0, 0] = 1.0  # read-only
    assert shield.filter_batch(states[:3], inputs[:3, 0]).u.shape == (3, 1)  # Python loop


@needs_cc
def test_filter_batch_several_inputs_rows_equal_filter(unicycle_barrier):
    """Two inputs: native pass-through, Python projection rows, the same answers per row."""
    from delayshield.systems import double_integrator as di

    sc = di.make_scenario()
    shield = Shield(sc.barriers, on_infeasible="best_effort")
    fast = shield.compile()
    rng = np.random.default_rng(1)
    states = np.column_stack([rng.uniform(-1, 5, (24, 2)), rng.uniform(-2, 2, (24, 2))])
    inputs = rng.uniform(-3, 3, (24, 2))
    memory = shield.solver_state()
    batch = fast.filter_batch(states, inputs)
    shield.set_solver_state(memory)  # the same solver memory, the same solves in order
    for k in range(24):
        _assert_row_equals(batch, k, fast.filter(states[k], inputs[k]))
    assert batch.modified.any() and (~batch.modified).any()


@needs_cc
def test_filter_batch_raise_names_the_first_infeasible_row(unicycle_barrier):
    states, inputs = _unicycle_rows(64, seed=2)
    best = Shield(unicycle_barrier, on_infeasible="best_effort").compile().filter_batch(
        states, inputs)
    first = int(np.flatnonzero(~best.feasible)[0])
    fast = Shield(unicycle_barrier).compile()
    with pytest.raises(ShieldInfeasible, match=f"^row {first} of 64: no permissive input"):
        fast.filter_batch(states, inputs)
    ok = best.feasible
    assert fast.filter_batch(states[ok], inputs[ok]).certified.all()
    assert len(fast.filter_batch(np.zeros((0, 3)), np.zeros((0, 1)))) == 0
    bad = states.copy()
    bad[5, 1] = np.nan
    with pytest.raises(InvalidInputError, match=r"states\[5\] must be finite"):
        fast.filter_batch(bad, inputs)
    with pytest.raises(InvalidInputError, match="same number of rows"):
        fast.filter_batch(states, inputs[:3])
    with pytest.raises(InvalidInputError, match=r"shape \(N, 3\)"):
        fast.filter_batch(states[:, :2], inputs)
