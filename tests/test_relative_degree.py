"""Scale-free relative degree (issue #12 item 5): integrator chains at any sampling period."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from delayshield import DiscreteSystem, HighOrderCBF, InvalidInputError, relative_degree


def chain(n, T, last=None):
    """``x_i(t+1) = x_i + T x_{i+1}``, ``x_n(t+1) = x_n + T last(u)``: ``h = x_1`` has r = n."""
    last = last or (lambda u: u[0])

    def f(x, u):
        return [x[i] + T * x[i + 1] for i in range(n - 1)] + [x[n - 1] + T * last(u)]

    return DiscreteSystem(f, n_x=n, n_u=1)


def test_chain_of_ten_integrators_at_a_tenth_is_degree_ten():
    """d/du h(fbar^9(f(x, u))) = T^10 = 1e-10 sat at the old absolute threshold: r was 11."""
    system = chain(10, 0.1)
    assert relative_degree(system, system.x_sym[0]) == 10


def test_chain_of_four_integrators_at_a_millisecond_is_degree_four():
    """T^4 = 1e-12 fell below the old threshold at every j: 'no input chain reaches h'."""
    system = chain(4, 1e-3)
    assert relative_degree(system, system.x_sym[0]) == 4
    barrier = HighOrderCBF(system, lambda x: 1.0 - x[0], alphas=[0.5] * 4)
    assert barrier.relative_degree == 4


@pytest.mark.parametrize("T", [1e-3, 1e-1, 1.0])
@pytest.mark.parametrize("n", [1, 2, 3, 5, 8])
def test_integrator_chains_at_any_period(n, T):
    system = chain(n, T)
    for k in range(n):  # h = x_{k+1} is k steps closer to the input
        assert relative_degree(system, system.x_sym[k]) == n - k


@pytest.mark.parametrize("T", [1e-3, 1e-1, 1.0])
def test_nonlinear_chain_at_any_period(T):
    """A non-constant Jacobian T^n sech^2(u) goes through the numeric check: scale-free too."""
    system = chain(4, T, last=lambda u: ca.tanh(u[0]))
    assert relative_degree(system, system.x_sym[0]) == 4
    assert relative_degree(system, ca.sin(system.x_sym[0]) * 1e-6) == 4


def test_rescaled_input_gives_the_same_degree():
    for scale in (1e-9, 1.0, 1e9):
        system = chain(5, 1e-2, last=lambda u, s=scale: s * ca.sin(u[0]))
        assert relative_degree(system, system.x_sym[0]) == 5


def test_paper_unicycle_is_still_degree_two(unicycle_system, unicycle_barrier):
    assert unicycle_barrier.relative_degree == 2
    assert relative_degree(unicycle_system, unicycle_barrier.h_expr) == 2


def test_formal_dependency_is_skipped_at_any_scale():
    """(sin u + cos u)^2 - 2 sin u cos u = 1: its u-derivative is rounding noise only."""
    for scale in (1e-8, 1.0, 1e4):
        system = DiscreteSystem(
            lambda x, u, s=scale: [
                x[0] + x[1] + s * ((ca.sin(u[0]) + ca.cos(u[0])) ** 2
                                   - 2 * ca.sin(u[0]) * ca.cos(u[0])),
                x[1] + 1e-3 * u[0]],
            2, 1)
        assert relative_degree(system, system.x_sym[0]) == 2
        # the noise is relative: at 1e8 a genuine gain of 1 still shows through it
        loud = DiscreteSystem(
            lambda x, u, s=1e4 * scale: [
                x[0] + x[1] + s * ((ca.sin(u[0]) + ca.cos(u[0])) ** 2
                                   - 2 * ca.sin(u[0]) * ca.cos(u[0])),
                x[1] + u[0]],
            2, 1)
        assert relative_degree(loud, 1e-6 * loud.x_sym[0]) == 2


def test_rel_tol_sets_how_much_cancellation_a_dependency_may_have():
    """d/du [sin u + 1e-7 u - cos(u - pi/2)] = 1e-7 from terms of size |cos u|: seven
    digits cancel (CasADi does not see that sin u = cos(u - pi/2))."""
    system = DiscreteSystem(
        lambda x, u: [x[0] + x[1] + ca.sin(u[0]) + 1e-7 * u[0] - ca.cos(u[0] - np.pi / 2),
                      x[1] + u[0]], 2, 1)
    assert relative_degree(system, system.x_sym[0]) == 1
    assert relative_degree(system, system.x_sym[0], rel_tol=1e-4) == 2
    assert HighOrderCBF(system, lambda x: x[0], [0.5]).relative_degree == 1
    assert HighOrderCBF(system, lambda x: x[0], [0.5, 0.5], rel_tol=1e-4).relative_degree == 2


@pytest.mark.parametrize("bad", [-1e-3, 1.0, 2.0, float("nan"), float("inf"), True, "1e-9", None])
def test_rel_tol_is_validated(unicycle_system, bad):
    with pytest.raises(InvalidInputError, match="rel_tol"):
        HighOrderCBF(unicycle_system, lambda x: x[0] ** 2 + x[1] ** 2 - 1, [0.5, 0.5],
                     rel_tol=bad)
    with pytest.raises(InvalidInputError, match="rel_tol"):
        relative_degree(unicycle_system, unicycle_system.x_sym[0], rel_tol=bad)


def test_zero_rel_tol_counts_any_nonzero_derivative():
    system = chain(3, 1e-4)
    assert relative_degree(system, system.x_sym[0], rel_tol=0.0) == 3


def test_constant_jacobian_is_decided_exactly():
    """A linear model: d/du h is a constant; nonzero is nonzero, however small."""
    system = DiscreteSystem(lambda x, u: [x[0] + 1e-30 * u[0]], 1, 1)
    assert relative_degree(system, system.x_sym[0]) == 1
    samples = np.array([[1e12], [-3.0]])
    assert relative_degree(system, 1e20 * system.x_sym[0], sample_states=samples) == 1
