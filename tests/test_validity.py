"""Barrier validity: emptiness of K(x) (eq. 7) on C_hat (eq. 5), and Linear.from_rate."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import delayshield as ds
from delayshield.systems import double_integrator, pendulum, unicycle
from delayshield.validity import AGGRESSIVE_RATE_T, alpha_rates, check_barrier

GRID = 2001


@pytest.fixture(scope="module")
def unicycle_check():
    system = unicycle.make_system()
    barrier = unicycle.make_barrier(system)
    T = unicycle.T
    return check_barrier(system, barrier, ([-3.0, -3.0, -np.pi], [3.0, 3.0, np.pi]),
                         samples=800, input_region=(-np.pi / T, np.pi / T), T=T,
                         grid_points=GRID)


def test_unicycle_permissive_set_matches_the_closed_form(unicycle_check):
    """psi_2 = c + A sin(T u + theta + phi) (eq. 24; erratum: empty iff c + A < 0).

    With u over one full period of T u the maximum of psi_2 is c + A: the sampled maximum
    agrees to the grid's resolution A (pi / (GRID - 1))^2 / 2, and no state of C_hat
    has an empty K (c + A >= 0 there for a_1 = a_2 = 0.5, since c >= 0.25 w + T^2).
    """
    check = unicycle_check
    assert check.method == "grid" and check.samples == 800
    assert 0 < check.in_c_hat < 800
    terms = np.array([unicycle.paper_psi2_terms(x) for x in check.states])
    c, amplitude = terms[:, 0], terms[:, 1]
    resolution = amplitude * (np.pi / (GRID - 1)) ** 2 / 2
    assert np.all(check.max_psi <= c + amplitude + 1e-12)
    assert np.all(check.max_psi >= c + amplitude - resolution - 1e-12)
    closed_form_empty = int(np.sum(c + amplitude < 0))
    assert check.empty == closed_form_empty == 0
    assert check.empty_fraction == 0.0
    assert not check.warnings   # a = 0.5 is rate * T = ln 2 < 1


def test_unicycle_c_hat_membership_is_the_paper_psi1(unicycle_check):
    """The states kept are those with h >= 0 and psi_1 (eq. 23) >= 0."""
    for x in unicycle_check.states[:50]:
        assert x[0] ** 2 + x[1] ** 2 - 1 >= 0
        assert unicycle.paper_psi1(x) >= -1e-12


def test_unicycle_alpha_rates(unicycle_check):
    assert unicycle_check.alpha_rates == ((math.log(2) / unicycle.T,) * 2,)


@pytest.fixture(scope="module")
def pendulum_check():
    system = pendulum.make_system()
    return system, check_barrier(system, pendulum.make_barrier(system),
                                 ([-0.4, -4.0], [0.4, 4.0]), samples=600, T=pendulum.T)


def test_pendulum_barrier_fails_at_high_speed(pendulum_check):
    """With |u| <= 15 the pendulum cannot stop before |theta| = 0.4 from high speed."""
    _, check = pendulum_check
    assert 0.2 < check.empty_fraction < 0.7
    assert check.empty == int(np.sum(check.max_psi < 0))
    assert np.all(np.abs(check.worst_states[:, 1]) > 3.0)
    assert np.all(check.worst_psi < 0)
    empty_speed = np.abs(check.states[check.max_psi < 0, 1])
    ok_speed = np.abs(check.states[check.max_psi >= 0, 1])
    assert empty_speed.mean() > ok_speed.mean() + 1.0
    assert any("no permissive input" in w for w in check.warnings)


def test_pendulum_maximum_is_the_vertex_of_a_concave_quadratic(pendulum_check):
    """theta(t+2) is affine in u (Euler), h = theta_max^2 - theta^2: psi_2 is a concave
    quadratic in u, fitted exactly through u = -U, 0, U; its maximum over |u| <= U is at
    the clipped vertex."""
    system, check = pendulum_check
    barrier = pendulum.make_barrier(system)
    U = pendulum.U_MAX
    for x, value in zip(check.states[:60], check.max_psi[:60], strict=True):
        lo, mid, hi = (barrier.psi(2, x, [v]) for v in (-U, 0.0, U))
        a, b = (hi + lo - 2 * mid) / (2 * U**2), (hi - lo) / (2 * U)
        assert a < 0
        vertex = float(np.clip(-b / (2 * a), -U, U))
        assert value == pytest.approx(barrier.psi(2, x, [vertex]), abs=1e-9)


def test_margin_makes_more_states_empty(pendulum_check):
    system, check = pendulum_check
    robust = check_barrier(system, pendulum.make_barrier(system), ([-0.4, -4.0], [0.4, 4.0]),
                           samples=600, margin=0.05)
    assert robust.empty == int(np.sum(check.max_psi < 0.05)) > check.empty


def test_several_inputs_use_the_shield_and_find_no_false_empties():
    """Double integrator, disc barrier: every state the check calls empty has no input of a
    41 x 41 grid with psi_2 >= 0, and every grid-permissive state is reported non-empty."""
    system = double_integrator.make_system()
    barriers = double_integrator.make_barriers(system, alphas=(0.3, 0.3))
    region = ([-2.0, -2.0, -3.0, -3.0], [2.0, 2.0, 3.0, 3.0])
    check = check_barrier(system, barriers, region, samples=120, input_samples=32)
    assert check.method == "shield"
    assert check.in_c_hat > 20 and check.empty > 0
    grid = np.linspace(-2.0, 2.0, 41)
    inputs = np.array([[a, b] for a in grid for b in grid])
    psi_2 = barriers[0].psi_functions[2].map(inputs.shape[0])
    for x, value in zip(check.states, check.max_psi, strict=True):
        brute = float(np.max(np.asarray(psi_2(np.tile(x[:, None], inputs.shape[0]),
                                              inputs.T))))
        if brute >= 0:
            assert value >= 0
        assert value >= brute - 1e-9 or value >= 0


def test_aggressive_alpha_warns_with_a_from_rate_equivalent():
    system = unicycle.make_system()
    barrier = unicycle.make_barrier(system, alphas=(0.9, 0.5))
    check = check_barrier(system, barrier, ([-2.0, -2.0, -1.0], [2.0, 2.0, 1.0]), samples=50,
                          input_region=(-60.0, 60.0), T=0.05, grid_points=101)
    (note,) = check.warnings
    assert "alpha_1" in note and "Linear.from_rate(20, 0.05)" in note
    assert check.alpha_rates[0][0] == pytest.approx(-math.log(0.1) / 0.05)


def test_unbounded_inputs_need_an_input_region():
    system = unicycle.make_system()
    with pytest.raises(ds.InvalidInputError, match="input_region"):
        check_barrier(system, unicycle.make_barrier(system), ([-2, -2, -1], [2, 2, 1]))


# --------------------------------------------------------------------------- from_rate
def test_from_rate_numbers():
    assert ds.Linear.from_rate(10.0, 0.05).a == pytest.approx(1 - math.exp(-0.5), rel=1e-15)
    assert ds.Linear.from_rate(10.0, 0.05).a == pytest.approx(0.39346934028736658, rel=1e-15)
    assert ds.Linear.from_rate(math.log(2) / 0.05, 0.05).a == pytest.approx(0.5, rel=1e-14)
    assert ds.Linear(1.0).rate(0.1) == math.inf
    assert alpha_rates(unicycle.make_barrier(unicycle.make_system()), 0.1) == (
        pytest.approx(math.log(2) / 0.1),) * 2
    assert AGGRESSIVE_RATE_T == 1.0


@pytest.mark.parametrize("rate, T", [(0.0, 0.1), (-1.0, 0.1), (1.0, 0.0), (1.0, -0.1),
                                     (math.inf, 0.1), (math.nan, 0.1), (True, 0.1),
                                     ("1", 0.1), (1e-320, 1e-10)])
def test_from_rate_validates(rate, T):
    with pytest.raises(ds.InvalidInputError):
        ds.Linear.from_rate(rate, T)


@settings(max_examples=100, deadline=None)
@given(rate=st.floats(1e-3, 1e3), T=st.floats(1e-4, 1.0))
def test_from_rate_is_a_valid_gain_and_rate_inverts_it(rate, T):
    alpha = ds.Linear.from_rate(rate, T)
    assert 0.0 < alpha.a <= 1.0
    if alpha.a < 1.0 - 1e-9:
        assert alpha.rate(T) == pytest.approx(rate, rel=1e-6)
    # the discrete condition is the exact sample of h(t) = exp(-rate t) h(0)
    assert 1.0 - alpha.a == pytest.approx(math.exp(-rate * T), rel=1e-12, abs=1e-15)


def test_a_margin_above_the_attainable_psi_is_warned_about():
    """Issue 18: on Pendulum-v1 a robust margin of 0.0059 exceeded the largest attainable
    psi (0.003): every state had an empty permissive set and 1000 of 1000 steps ran
    uncertified, without a word. Here on the shipped pendulum: its largest attainable psi_r
    on C_hat of the box, a margin twice as large warned about, one below it not."""
    import warnings

    from delayshield.errors import UnattainableMarginWarning
    from delayshield.validity import check_margin, largest_attainable_psi

    system = pendulum.make_system()
    barrier = pendulum.make_barrier(system)
    box = ([-0.4, -4.0], [0.4, 4.0])
    best = largest_attainable_psi(system, barrier, box, samples=64)
    exact = check_barrier(system, barrier, box, samples=64).max_psi.max()
    assert best == pytest.approx(exact, rel=1e-3)  # the grid is close to the refined maximum
    with pytest.warns(UnattainableMarginWarning, match="no sampled state has a permissive"):
        assert check_margin(system, barrier, 2 * best, box, samples=64) == best
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnattainableMarginWarning)
        check_margin(system, barrier, 0.5 * best, box, samples=64)
