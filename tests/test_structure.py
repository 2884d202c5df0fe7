"""The structure of psi_r in u (solvers/structure.py): classes proved from the graph."""

import math

import casadi as ca
import numpy as np
import pytest

import delayshield as ds
from delayshield.solvers.structure import analyse_barrier, combine_structures
from delayshield.systems import bicycle, double_integrator, unicycle


def _structure(barrier):
    s = barrier.system
    return analyse_barrier(barrier.name, barrier.psi_exprs[-1], s.x_sym, s.u_sym)


def _coef(structure, x):
    return np.asarray(structure.coefficients(x), dtype=float).reshape(-1)


@pytest.mark.parametrize("T, V, alphas", [(0.05, 1.0, (0.5, 0.5)), (0.1, 2.0, (0.2, 0.7)),
                                         (0.01, 0.5, (1.0, 1.0))])
def test_unicycle_psi2_is_trig_affine_with_the_papers_terms(T, V, alphas):
    """psi_2 = A + B cos(Tu) + C sin(Tu) with c = T; for V = 1, A is the paper's c and
    sqrt(B^2 + C^2) its amplitude 2T sqrt(w' + 1) (eq. 24)."""
    system = unicycle.make_system(T=T, V=V)
    barrier = unicycle.make_barrier(system, alphas)
    st = _structure(barrier)
    assert st.kind == "trig-affine" and st.frequency == T and not st.convex
    rng = np.random.default_rng(1)
    for _ in range(20):
        x = rng.normal(size=3) * [2.0, 2.0, 3.0]
        a, b, c = _coef(st, x)
        for u in rng.uniform(-3 * math.pi / T, 3 * math.pi / T, size=5):
            ref = barrier.psi(2, x, [u])
            assert a + b * math.cos(T * u) + c * math.sin(T * u) == pytest.approx(
                ref, rel=1e-12, abs=1e-12)
        if V == 1.0:
            c_paper, amp, _ = unicycle.paper_psi2_terms(x, *alphas, T=T)
            assert a == pytest.approx(c_paper, rel=1e-12, abs=1e-14)
            assert math.sqrt(b * b + c * c) == pytest.approx(amp, rel=1e-12)


def test_double_integrator_disc_is_quadratic_with_hessian_t4():
    """p(t+2) = p + 2T v + T^2 a: the u^2 coefficient of psi_2 is T^4 per axis."""
    sc = double_integrator.make_scenario()
    st = _structure(sc.barriers[0])
    assert st.kind == "quadratic" and not st.convex  # |p - c|^2 - r^2 is convex in u
    x = np.array([-1.5, 0.3, 0.4, -0.2])
    a, g1, g2, *q = _coef(st, x)
    np.testing.assert_allclose(np.reshape(q, (2, 2)), 0.1**4 * np.eye(2), rtol=1e-12)
    b = sc.barriers[0]
    for u in ([0.3, -1.2], [2.0, 2.0], [-1.7, 0.4]):
        uu = np.array(u)
        assert a + g1 * uu[0] + g2 * uu[1] + uu @ np.reshape(q, (2, 2)) @ uu == pytest.approx(
            b.psi(2, x, uu), rel=1e-12, abs=1e-14)


def test_half_space_on_a_linear_system_is_affine_and_convex():
    T = 0.1
    lin = ds.DiscreteSystem(lambda x, u: [x[0] + T * x[1], x[1] + T * u[0]], 2, 1)
    wall = ds.HighOrderCBF(lin, lambda x: 1.0 - x[0], [0.5, 0.5], name="wall")
    st = _structure(wall)
    assert st.kind == "affine" and st.convex
    x = np.array([0.2, 0.7])
    a, g = _coef(st, x)
    assert g == pytest.approx(-T * T, rel=1e-14)  # x_0(t+2) = x_0 + 2T x_1 + T^2 u
    assert a == pytest.approx(wall.psi(2, x, [0.0]), rel=1e-14)
    cap = ds.HighOrderCBF(lin, lambda x: 1.0 - x[0] ** 2, [0.5, 0.5], name="cap")
    st = _structure(cap)
    assert st.kind == "quadratic" and st.convex  # concave in u: an interval


def test_heading_input_with_cos_squared_plus_sin_squared_is_trig_affine():
    """(x + T cos u)^2 + (y + T sin u)^2: the squares combine to T^2 (proved, not sampled)."""
    T = 0.2
    sys_ = ds.DiscreteSystem(lambda x, u: [x[0] + T * ca.cos(u[0]), x[1] + T * ca.sin(u[0])],
                             2, 1)
    disc = ds.HighOrderCBF(sys_, lambda x: x[0] ** 2 + x[1] ** 2 - 1.0, [0.3])
    st = _structure(disc)
    assert st.kind == "trig-affine" and st.frequency == 1.0
    a, b, c = _coef(st, np.array([1.5, -0.5]))
    # psi_1 = (a - 1)(x^2 + y^2 - 1) + ... : A = 0.3 w + T^2 with w = 1.5, B = 2 T x, C = 2 T y
    assert a == pytest.approx(0.3 * 1.5 + T * T, rel=1e-14)
    assert (b, c) == pytest.approx((2 * T * 1.5, 2 * T * -0.5), rel=1e-14)


@pytest.mark.parametrize("f, h", [
    # cos^2 without its sin^2: a second harmonic
    (lambda x, u: [x[0] + 0.2 * ca.cos(u[0]), x[1]], lambda x: x[0] ** 2 - 1.0),
    # two frequencies
    (lambda x, u: [x[0] + 0.2 * ca.cos(u[0]) + 0.1 * ca.sin(2 * u[0]), x[1]],
     lambda x: x[0] - 1.0),
    # a frequency that depends on the state
    (lambda x, u: [x[0] + 0.2 * ca.cos(x[1] * u[0]), x[1]], lambda x: x[0] - 1.0),
    # not trigonometric at all
    (lambda x, u: [x[0] + 0.2 * ca.exp(u[0]), x[1]], lambda x: x[0] - 1.0),
])
def test_other_dependences_are_general(f, h):
    sys_ = ds.DiscreteSystem(f, 2, 1)
    st = _structure(ds.HighOrderCBF(sys_, h, [0.3]))
    assert st.kind == "general" and st.coefficients is None


def test_bicycle_is_general_and_the_shield_reports_its_structure():
    sc = bicycle.make_scenario()
    shield = ds.Shield(sc.barriers)
    s = shield.structure
    assert [b.kind for b in s.barriers] == ["general"] * 3
    assert (s.kind, s.n_u, s.closed_form, s.nearest) == ("general", 2, False, "local")
    uni = unicycle.make_system()
    s = ds.Shield(unicycle.make_barrier(uni)).structure
    assert (s.kind, s.closed_form, s.nearest) == ("trig-affine", True, "global")


def test_combined_class_is_the_most_general():
    T = 0.1
    lin = ds.DiscreteSystem(lambda x, u: [x[0] + T * x[1], x[1] + T * u[0]], 2, 1)
    affine = _structure(ds.HighOrderCBF(lin, lambda x: 1.0 - x[0], [0.5, 0.5]))
    quad = _structure(ds.HighOrderCBF(lin, lambda x: x[0] ** 2 - 0.25, [0.5, 0.5]))
    both = combine_structures((affine, quad), 1)
    assert (both.kind, both.closed_form, both.convex, both.nearest) == (
        "quadratic", True, False, "global")
    two = combine_structures((affine, affine), 2)
    assert (two.kind, two.convex, two.nearest) == ("affine", True, "global")
    nonconvex = combine_structures((affine, quad), 2)
    assert nonconvex.nearest == "local"
