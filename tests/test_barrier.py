"""HighOrderCBF (paper, eqs. 3-7), relative degree (Section 2) and the Section 5 closed forms."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from delayshield import (
    Custom,
    DiscreteSystem,
    HighOrderCBF,
    InvalidInputError,
    Linear,
    RelativeDegreeError,
    Tanh,
    augment,
    relative_degree,
)
from delayshield.systems import unicycle

T = unicycle.T
ALPHA_PAIRS = [(0.5, 0.5), (0.2, 0.9), (1.0, 1.0), (0.7, 0.3)]
PERIOD = 2 * np.pi / T  # psi_2 is 2 pi / T periodic in u


@pytest.fixture(scope="module")
def barriers(unicycle_system):
    return {pair: unicycle.make_barrier(unicycle_system, pair) for pair in ALPHA_PAIRS}


_BATCHES: dict = {}


def _psi_r_on_grid(barrier, x, grid):
    """psi_r(x, u) for every u in a 1-D grid, in one vectorised CasADi call."""
    key = (id(barrier.psi_r_function), grid.size)
    if key not in _BATCHES:
        _BATCHES[key] = (barrier.psi_r_function, barrier.psi_r_function.map(grid.size))
    batch = _BATCHES[key][1]
    return np.asarray(batch(np.asarray(x, dtype=float), grid[None, :]), dtype=float).reshape(-1)


def _random_state(rng, r_lo, r_hi):
    r, ang = rng.uniform(r_lo, r_hi), rng.uniform(-np.pi, np.pi)
    return np.array([r * np.cos(ang), r * np.sin(ang), rng.uniform(-np.pi, np.pi)])


def _y_next(s):
    return s[1] + T * np.sin(s[2])


# --------------------------------------------------------------------------- (a) closed forms
@pytest.mark.parametrize("pair", ALPHA_PAIRS)
def test_generic_psi_matches_paper_closed_forms(barriers, pair):
    a1, a2 = pair
    barrier = barriers[pair]
    rng = np.random.default_rng(10)
    checked = 0
    while checked < 200:
        s = np.array([rng.uniform(-6, 6), rng.uniform(-6, 6), rng.uniform(-np.pi, np.pi)])
        if _y_next(s) <= 0:
            continue
        u = rng.uniform(-80.0, 80.0)
        assert barrier.psi(0, s, [u]) == pytest.approx(unicycle.h(s), abs=1e-12)
        assert barrier.psi(1, s, [u]) == pytest.approx(unicycle.paper_psi1(s, a1), abs=1e-10)
        assert barrier.psi(2, s, [u]) == pytest.approx(
            unicycle.paper_psi2(s, u, a1, a2), abs=1e-10
        )
        checked += 1


def test_psi1_does_not_depend_on_u(unicycle_barrier):
    s = np.array([-2.0, 0.7, 0.4])
    values = [unicycle_barrier.psi(1, s, [u]) for u in (-30.0, 0.0, 7.0, 55.0)]
    assert max(values) - min(values) == 0.0
    assert unicycle_barrier.psi(1, s) == values[0]
    # but psi_2 does
    assert unicycle_barrier.psi(2, s, [0.0]) != pytest.approx(unicycle_barrier.psi(2, s, [7.0]))


@pytest.mark.parametrize(
    "alphas",
    [
        (Custom(lambda level: 0.5 * level + 0.1 * np.arctan(level)), Linear(0.3)),
        (Tanh(0.8, 20.0), Custom(lambda level: 0.4 * level + 0.05 * np.tanh(level))),
        (0.6, lambda level: 0.25 * level),
    ],
)
def test_psi_recursion_eq3_with_nonlinear_alphas(unicycle_system, alphas):
    barrier = unicycle.make_barrier(unicycle_system, alphas)
    al1, al2 = barrier.alphas
    f, h = unicycle_system.step, unicycle.h

    def psi1(z, v):
        return h(f(z, [v])) - h(z) + float(al1(h(z)))

    rng = np.random.default_rng(11)
    for _ in range(40):
        s = _random_state(rng, 0.5, 6.0)
        u = rng.uniform(-50.0, 50.0)
        expected = psi1(f(s, [u]), 0.0) - psi1(s, 0.0) + float(al2(psi1(s, 0.0)))
        assert barrier.psi(1, s, [u]) == pytest.approx(psi1(s, u), abs=1e-10)
        assert barrier.psi(2, s, [u]) == pytest.approx(expected, abs=1e-10)


# --------------------------------------------------------------------------- (b) erratum
@pytest.mark.parametrize("pair", ALPHA_PAIRS)
def test_printed_eq24_breaks_when_next_y_is_negative(barriers, pair):
    a1, a2 = pair
    barrier = barriers[pair]
    rng = np.random.default_rng(12)
    worst_printed, worst_fixed, checked = 0.0, 0.0, 0
    while checked < 200:
        s = np.array([rng.uniform(-6, 6), rng.uniform(-6, 6), rng.uniform(-np.pi, np.pi)])
        if _y_next(s) >= -1e-3:
            continue
        u = rng.uniform(-80.0, 80.0)
        generic = barrier.psi(2, s, [u])
        c, amp, phi = unicycle.paper_psi2_terms(s, a1, a2)
        fixed = c + amp * np.sin(T * u + s[2] + np.pi - phi)
        worst_printed = max(worst_printed, abs(generic - unicycle.paper_psi2(s, u, a1, a2)))
        worst_fixed = max(worst_fixed, abs(generic - fixed))
        checked += 1
    assert worst_printed > 0.1  # as printed, (24) is wrong by a lot
    assert worst_fixed < 1e-10  # phase pi - phi repairs it


def test_printed_eq24_breaks_at_a_specific_state(unicycle_barrier):
    # below the x-axis, heading away from it: y + T sin(theta) = -2.05 < 0
    s = np.array([1.5, -2.0, -np.pi / 2])
    u = 10.0
    generic = unicycle_barrier.psi(2, s, [u])
    printed = unicycle.paper_psi2(s, u)
    c, amp, phi = unicycle.paper_psi2_terms(s)
    assert abs(generic - printed) > 0.05
    assert generic == pytest.approx(c + amp * np.sin(T * u + s[2] + np.pi - phi), abs=1e-12)


# --------------------------------------------------------------------------- (c) emptiness of K
@pytest.mark.parametrize("pair", ALPHA_PAIRS)
def test_k_empty_iff_c_plus_a_negative(barriers, pair):
    a1, a2 = pair
    barrier = barriers[pair]
    rng = np.random.default_rng(13)
    grid = np.linspace(0.0, PERIOD, 10001)
    n_empty = n_nonempty = 0
    for k in range(60):
        s = _random_state(rng, 1.0, 2.0) if k % 2 else _random_state(rng, 0.3, 3.0)
        c, amp, _ = unicycle.paper_psi2_terms(s, a1, a2)
        if abs(c + amp) < 1e-6:
            continue
        values = _psi_r_on_grid(barrier, s, grid)
        brute_max = float(values.max())
        assert brute_max == pytest.approx(c + amp, abs=1e-7)
        empty = not np.any(values >= 0.0)
        assert empty == (c + amp < 0), (s, c, amp, brute_max)
        n_empty += empty
        n_nonempty += not empty
    assert n_empty >= 3 and n_nonempty >= 3


def test_paper_emptiness_condition_disagrees_with_brute_force(unicycle_barrier):
    # Far from the disc c > A > 0, so |c| > A holds ("K empty" per the paper), yet every
    # input is permissive.
    s = np.array([5.0, 5.0, 0.0])
    c, amp, _ = unicycle.paper_psi2_terms(s)
    assert c > amp > 0
    assert abs(c) > amp
    grid = np.linspace(0.0, PERIOD, 20001)
    values = _psi_r_on_grid(unicycle_barrier, s, grid)
    assert values.min() == pytest.approx(c - amp, abs=1e-7)
    assert values.min() > 0  # K(x) is all of R, not empty
    for u in (-1e3, -7.0, 0.0, 3.3, 1e3):
        assert unicycle_barrier.is_permissive(s, [u])


def test_sign_of_c_plus_a_decides_emptiness_at_known_states(unicycle_barrier):
    # inside the disc c + A < 0 (K empty); close to it, heading at it, c + A > 0
    s_inside = np.array([-0.5, 0.0, 0.0])
    c, amp, _ = unicycle.paper_psi2_terms(s_inside)
    assert c + amp < 0
    grid = np.linspace(0.0, PERIOD, 20001)
    assert _psi_r_on_grid(unicycle_barrier, s_inside, grid).max() < 0
    s_near = np.array([-1.2, 0.0, 0.0])
    c, amp, _ = unicycle.paper_psi2_terms(s_near)
    assert c + amp > 0
    assert _psi_r_on_grid(unicycle_barrier, s_near, grid).max() > 0


# --------------------------------------------------------------------------- (d) relative degree
def test_unicycle_relative_degree(unicycle_system, unicycle_barrier):
    assert unicycle_barrier.relative_degree == 2
    assert relative_degree(unicycle_system, unicycle_barrier.h_expr) == 2
    assert len(unicycle_barrier.psi_functions) == 3
    assert len(unicycle_barrier.alphas) == 2


@pytest.mark.parametrize("tau", [0, 1, 2, 3, 4])
def test_relative_degree_of_augmented_system_is_r_plus_tau(unicycle_system, tau):
    aug = augment(unicycle_system, tau)
    barrier = HighOrderCBF(aug, aug.lift(unicycle.h), [0.5] * (2 + tau))
    assert barrier.relative_degree == 2 + tau
    with pytest.raises(RelativeDegreeError, match=str(2 + tau)):
        HighOrderCBF(aug, aug.lift(unicycle.h), [0.5] * 2 if tau else [0.5])


def test_augmented_barrier_at_tau_zero_equals_plant_barrier(unicycle_system, unicycle_barrier):
    aug = augment(unicycle_system, 0)
    barrier = HighOrderCBF(aug, aug.lift(unicycle.h), [0.5, 0.5])
    rng = np.random.default_rng(14)
    for _ in range(20):
        s, u = _random_state(rng, 0.5, 5.0), [rng.uniform(-40, 40)]
        assert barrier.psi(2, s, u) == pytest.approx(unicycle_barrier.psi(2, s, u), abs=1e-13)


def test_h_independent_of_inputs_raises():
    # x1 never sees u
    sys_ = DiscreteSystem(lambda x, u: [x[0] + u[0], 0.9 * x[1] + 0.1 * x[1] ** 2], 2, 1)
    with pytest.raises(RelativeDegreeError, match="no finite relative degree"):
        HighOrderCBF(sys_, lambda x: x[1], [0.5])
    with pytest.raises(RelativeDegreeError):
        relative_degree(sys_, sys_.x_sym[1])
    # and h = x0 is fine, degree 1
    assert HighOrderCBF(sys_, lambda x: x[0], [0.5]).relative_degree == 1


def test_constant_h_raises():
    sys_ = DiscreteSystem(lambda x, u: [x[0] + u[0]], 1, 1)
    with pytest.raises(RelativeDegreeError):
        HighOrderCBF(sys_, lambda x: 1.0 + 0 * x[0], [0.5])


def test_relative_degree_of_integrator_chain():
    # x0+ = x0 + x1, x1+ = x1 + x2, x2+ = x2 + u: h = x0 has degree 3
    sys_ = DiscreteSystem(lambda x, u: [x[0] + x[1], x[1] + x[2], x[2] + u[0]], 3, 1)
    assert relative_degree(sys_, sys_.x_sym[0]) == 3
    assert relative_degree(sys_, sys_.x_sym[1]) == 2
    assert relative_degree(sys_, sys_.x_sym[2]) == 1
    with pytest.raises(RelativeDegreeError):
        relative_degree(sys_, sys_.x_sym[0], max_degree=2)


def test_relative_degree_with_two_inputs():
    # u0 reaches x0 directly, u1 only through x1: h = x0 has degree 1, h = x2 degree 2
    sys_ = DiscreteSystem(
        lambda x, u: [x[0] + 0.1 * u[0], x[1] + 0.1 * u[1], x[2] + 0.1 * x[1] ** 3], 3, 2
    )
    assert relative_degree(sys_, sys_.x_sym[0]) == 1
    assert relative_degree(sys_, sys_.x_sym[1]) == 1
    assert relative_degree(sys_, sys_.x_sym[2]) == 2
    barrier = HighOrderCBF(sys_, lambda x: x[2] - 1.0, [0.5, 0.5])
    assert barrier.relative_degree == 2
    # only the second input enters psi_2 of h = x2
    x = np.array([0.0, 1.0, 2.0])
    assert barrier.psi(2, x, [5.0, 0.0]) == barrier.psi(2, x, [-5.0, 0.0])
    assert barrier.psi(2, x, [0.0, 5.0]) > barrier.psi(2, x, [0.0, 0.0])
    # a formal dependency on u0 next to a real one on u1 in the same step
    sys2 = DiscreteSystem(
        lambda x, u: [x[0] + ca.sin(u[0]) ** 2 + ca.cos(u[0]) ** 2 + x[1], x[1] + u[1]], 2, 2
    )
    assert relative_degree(sys2, sys2.x_sym[0]) == 2


@pytest.mark.parametrize("n_alphas", [1, 3, 4])
def test_wrong_number_of_alphas_names_r(unicycle_system, n_alphas):
    with pytest.raises(RelativeDegreeError, match=r"relative degree 2.*exactly 2") as info:
        HighOrderCBF(unicycle_system, unicycle.h, [0.5] * n_alphas)
    assert f"got {n_alphas}" in str(info.value)


def test_formal_only_dependency_is_skipped():
    # x0+ depends on u only through sin(u)^2 + cos(u)^2 = 1, so h = x0 has degree 2 (via x1).
    sys_ = DiscreteSystem(
        lambda x, u: [x[0] + x[1] + ca.sin(u[0]) ** 2 + ca.cos(u[0]) ** 2, x[1] + u[0]], 2, 1
    )
    assert relative_degree(sys_, sys_.x_sym[0]) == 2
    barrier = HighOrderCBF(sys_, lambda x: x[0], [0.5, 0.5])
    assert barrier.relative_degree == 2
    # psi_2(x, u) = x0 + 2 x1 + u + const terms: check one value
    x, u = np.array([0.3, -0.4]), 1.7
    psi1 = (x[0] + x[1] + 1.0) - x[0] + 0.5 * x[0]
    x_next = np.array([x[0] + x[1] + 1.0, x[1] + u])
    psi1_next = (x_next[0] + x_next[1] + 1.0) - x_next[0] + 0.5 * x_next[0]
    assert barrier.psi(2, x, [u]) == pytest.approx(psi1_next - psi1 + 0.5 * psi1, abs=1e-12)


def test_formal_dependency_with_vanishing_gain():
    # x+ = x + 0 * u keeps u structurally (CasADi may simplify it away); degree comes from x1.
    sys_ = DiscreteSystem(lambda x, u: [x[0] + x[1] + 0.0 * u[0], x[1] + u[0]], 2, 1)
    assert relative_degree(sys_, sys_.x_sym[0]) == 2


# --------------------------------------------------------------------------- sets
def test_set_membership_on_known_states(unicycle_barrier):
    b = unicycle_barrier
    # the paper's initial state: far from the disc
    assert b.in_safe_set(unicycle.X0)
    assert b.in_set(0, unicycle.X0) and b.in_set(1, unicycle.X0)
    np.testing.assert_allclose(
        b.levels(unicycle.X0), [unicycle.h(unicycle.X0), unicycle.paper_psi1(unicycle.X0)],
        atol=1e-12,
    )
    # inside the disc: not in C_0
    inside = np.array([0.5, 0.0, 0.0])
    assert not b.in_set(0, inside)
    assert not b.in_safe_set(inside)
    # on the circle heading straight in: in C_0 (h = 0) but psi_1 = 2T(-1) + T^2 < 0
    boundary = np.array([-1.0, 0.0, 0.0])
    assert b.h(boundary) == 0.0
    assert b.in_set(0, boundary)
    assert b.levels(boundary)[1] == pytest.approx(-2 * T + T**2, abs=1e-14)
    assert not b.in_set(1, boundary)
    assert not b.in_safe_set(boundary)
    assert b.in_set(1, boundary, tol=0.1) and b.in_safe_set(boundary, tol=0.1)
    # on the circle heading tangentially: psi_1 = T^2 > 0
    tangent = np.array([-1.0, 0.0, np.pi / 2])
    assert b.in_safe_set(tangent)
    assert b.levels(tangent)[1] == pytest.approx(T**2, abs=1e-14)


def test_is_permissive_on_known_states(unicycle_barrier):
    b = unicycle_barrier
    far = np.array([5.0, 5.0, 0.0])
    assert all(b.is_permissive(far, [u]) for u in (-100.0, 0.0, 100.0))
    inside = np.array([-0.5, 0.0, 0.0])
    assert not any(b.is_permissive(inside, [u]) for u in np.linspace(-70, 70, 57))
    # (-1.2, 0, 0) heading at the disc: going straight is not permissive, a hard turn is
    s = np.array([-1.2, 0.0, 0.0])
    assert b.psi(2, s, [0.0]) < 0
    assert not b.is_permissive(s, [0.0])
    assert b.is_permissive(s, [0.0], tol=-b.psi(2, s, [0.0]) + 1e-12)
    assert b.is_permissive(s, [10.0]) and b.is_permissive(s, [-10.0])


@pytest.mark.parametrize("j", [-1, 3, 1.0, 1.5, True, "1", None])
def test_psi_with_bad_j_raises(unicycle_barrier, j):
    with pytest.raises(InvalidInputError, match="j must be"):
        unicycle_barrier.psi(j, [2.0, 0.0, 0.0])


@pytest.mark.parametrize("j", [-1, 2])
def test_in_set_with_bad_j_raises(unicycle_barrier, j):
    with pytest.raises(InvalidInputError):
        unicycle_barrier.in_set(j, [2.0, 0.0, 0.0])


@pytest.mark.parametrize(
    "x, u, name",
    [([1.0, 2.0], None, "x"), ([1.0, np.nan, 0.0], None, "x"), ([2.0, 0.0, 0.0], [np.inf], "u"),
     ([2.0, 0.0, 0.0], [1.0, 2.0], "u")],
)
def test_psi_with_bad_arguments_raises(unicycle_barrier, x, u, name):
    with pytest.raises(InvalidInputError, match=rf"^{name}\b"):
        unicycle_barrier.psi(2, x, u)


def test_bad_system_raises():
    with pytest.raises(InvalidInputError):
        HighOrderCBF("unicycle", unicycle.h, [0.5, 0.5])


def test_bad_alpha_raises(unicycle_system):
    from delayshield import NotClassKError

    with pytest.raises(NotClassKError):
        HighOrderCBF(unicycle_system, unicycle.h, [0.5, 1.5])
    with pytest.raises(NotClassKError):
        HighOrderCBF(unicycle_system, unicycle.h, [0.5, lambda level: 2 * level])
    with pytest.raises(NotClassKError):
        HighOrderCBF(unicycle_system, unicycle.h, [0.5, "a"])


def test_a_relative_degree_below_the_structural_one_is_refused():
    import delayshield as ds

    system = ds.DiscreteSystem.from_continuous(lambda x, u: [x[1], u[0]], 2, 1, dt=0.05)
    with pytest.raises(ds.InvalidInputError, match="positive integer"):
        ds.HighOrderCBF(system, lambda x: x[1], [0.5, 0.5], relative_degree=0)
    euler = ds.DiscreteSystem(lambda x, u: [x[0] + 0.1 * x[1], x[1] + 0.1 * u[0]], 2, 1)
    with pytest.raises(ds.RelativeDegreeError, match="below h's structural"):
        ds.HighOrderCBF(euler, lambda x: 1 - x[0], [0.5], relative_degree=1)
    same = ds.HighOrderCBF(euler, lambda x: 1 - x[0], [0.5, 0.5], relative_degree=2)
    assert same.relative_degree == same.structural_relative_degree == 2


def _chain(n, period=0.1):
    """``n`` integrators ``x_i(t+1) = x_i + T x_{i+1}``, the last driven by ``u``."""
    return DiscreteSystem(lambda x, u: [x[i] + period * x[i + 1] for i in range(n - 1)]
                          + [x[n - 1] + period * u[0]], n, 1)


def _naive_psi(system, h_expr, alphas):
    """eq. 3 exactly as written: each order calls the previous one twice (no sharing)."""
    x, u = system.x_sym, system.u_sym
    zero_u, fxu = ca.DM.zeros(system.n_u), system.symbolic(x, u)
    funs = [ca.Function("psi_0", [x, u], [h_expr])]
    for alpha in alphas:
        prev = funs[-1]
        at_x = prev(x, zero_u)
        funs.append(ca.Function("psi", [x, u], [prev(fxu, zero_u) - at_x + alpha(at_x)]))
    return funs


def test_psi_recursion_shares_subexpressions():
    """A chain of 16 integrators (r = 16): the naive recursion has 393k instructions in
    psi_r (the graph doubles per order); shared, it stays O(r^2)."""
    system = _chain(16)
    cbf = HighOrderCBF(system, lambda x: 10.0 - x[0], [0.5] * 16)
    assert cbf.relative_degree == 16
    assert cbf.psi_r_function.n_instructions() < 2000


@pytest.mark.parametrize("case", ["chain6", "unicycle"])
def test_shared_psi_equals_the_recursion_as_written_bit_for_bit(case, unicycle_system):
    if case == "chain6":
        system = _chain(6)
        cbf = HighOrderCBF(system, lambda x: 10.0 - x[0] ** 2 + 0.1 * ca.sin(x[0]),
                           [0.5] * 5 + [0.3])
    else:
        system = unicycle_system
        cbf = unicycle.make_barrier(system)
    naive = _naive_psi(system, cbf.h_expr, cbf.alphas)
    rng = np.random.default_rng(3)
    xs, us = rng.standard_normal((system.n_x, 400)) * 3, rng.standard_normal((1, 400)) * 10
    for j, (ours, ref) in enumerate(zip(cbf.psi_functions, naive, strict=True)):
        assert ours.n_instructions() <= ref.n_instructions()
        np.testing.assert_array_equal(np.asarray(ours.map(400)(xs, us)),
                                      np.asarray(ref.map(400)(xs, us)), err_msg=f"psi_{j}")
