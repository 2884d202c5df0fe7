"""Model error over the prediction horizon (eq. 18) and the robust shield margin."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import delayshield as ds
from delayshield.experiments.adversary import Adversary, adversarial_rollout, adversaries
from delayshield.interval import UnsupportedOperationError
from delayshield.robust import (
    ModelErrorWarning,
    error_recursion,
    error_tube,
    estimate_model_error,
    lipschitz_bound,
    lipschitz_estimate,
    prediction_error_bound,
    robust_margin,
)
from delayshield.systems import cruise, unicycle

A = np.array([[1.2, 0.3], [0.0, 0.9]])
B = np.array([[0.0], [0.1]])


@pytest.fixture(scope="module")
def linear_system():
    """x+ = A x + B u with ||A||_inf = 1.5, ||A||_1 = 1.2, ||A||_2 = sigma_max(A)."""
    return ds.DiscreteSystem(lambda x, u: A @ x + B @ u, n_x=2, n_u=1,
                             input_bounds=(-1.0, 1.0), name="linear")


@pytest.mark.parametrize("method", ["interval", "sampled"])
@pytest.mark.parametrize("norm, expected", [(np.inf, 1.5), (1, 1.2),
                                            (2, float(np.linalg.norm(A, 2)))])
@pytest.mark.parametrize("tau", [0, 1, 3, 5])
def test_linear_system_lipschitz_is_the_norm_of_a_and_e_tau_the_closed_form(
        linear_system, norm, expected, tau, method):
    """For x+ = A x + B u the Jacobian is A everywhere: both methods give ||A|| (the
    interval bound of the 2-norm is the norm of |A|, equal to ||A||_2 for this A >= 0)."""
    w = 0.01
    bound = prediction_error_bound(linear_system, w, tau, (-10.0, 10.0), norm=norm,
                                   safety_factor=1.0, samples=64, method=method)
    assert bound.lipschitz_f == pytest.approx(expected, rel=1e-11)
    assert bound.lipschitz_f >= expected * (1 - 1e-15) or method == "sampled"
    assert bound.e_tau == pytest.approx(w * (expected**tau - 1) / (expected - 1), rel=1e-11)
    assert bound.errors[0] == 0.0 and bound.estimated is (method == "sampled")
    assert bound.tau == tau and bound.norm == float(norm) and bound.method == method


def test_safety_factor_scales_the_sampled_maximum(linear_system):
    bound = prediction_error_bound(linear_system, 0.01, 2, (-1.0, 1.0), method="sampled")
    assert bound.sampled_max == pytest.approx(1.5)
    assert bound.lipschitz_f == pytest.approx(1.1 * 1.5)
    assert bound.e_tau == pytest.approx(0.01 * (1 + 1.65))


def test_given_lipschitz_constant_is_used_as_is(linear_system):
    bound = prediction_error_bound(linear_system, 0.02, 4, (-1.0, 1.0), lipschitz_f=1.0)
    assert bound.e_tau == pytest.approx(4 * 0.02)   # tau w for L = 1
    assert not bound.estimated and bound.sampled_max is None and bound.method == "given"


def test_per_component_w_is_converted_to_the_norm(linear_system):
    w = [0.01, 0.03]
    inf = prediction_error_bound(linear_system, w, 1, (-1.0, 1.0))
    two = prediction_error_bound(linear_system, w, 1, (-1.0, 1.0), norm=2)
    assert inf.w == pytest.approx(0.03) and inf.e_tau == pytest.approx(0.03)
    assert two.w == pytest.approx(math.hypot(0.01, 0.03))


def test_scalar_system_with_known_lipschitz_constant():
    """x+ = x + T sin(x) + u: df/dx = 1 + T cos(x), largest (1 + T) at x = 0 (box centre)."""
    T = 0.2
    system = ds.DiscreteSystem(lambda x, u: [x[0] + T * np.sin(x[0]) + u[0]], n_x=1, n_u=1,
                               input_bounds=(-1.0, 1.0))
    sampled = prediction_error_bound(system, 0.1, 3, (-1.0, 1.0), safety_factor=1.0,
                                     method="sampled")
    assert sampled.lipschitz_f == pytest.approx(1 + T, rel=1e-12)
    assert sampled.worst_state[0] == pytest.approx(0.0)
    proven = prediction_error_bound(system, 0.1, 3, (-1.0, 1.0))
    assert 1 + T <= proven.lipschitz_f <= (1 + T) * (1 + 1e-9)
    L = 1 + T
    assert sampled.e_tau == pytest.approx(0.1 * (L**3 - 1) / (L - 1), rel=1e-12)


def test_unicycle_lipschitz_constant_is_one_plus_tv():
    """Jacobian of eq. 22: [[1, 0, -TV sin], [0, 1, TV cos], [0, 0, 1]].

    Max norm: max row sum 1 + TV max(|sin|, |cos|), largest 1 + TV (theta = 0, +-pi/2, +-pi).
    2-norm: the same for every theta, (TV + sqrt(T^2 V^2 + 4)) / 2 <= 1 + TV (sampled); the
    interval bound, the 2-norm of the entrywise magnitude, is at most sqrt(2) TV above.
    """
    T, V = unicycle.T, 2.0
    system = unicycle.make_system(T=T, V=V)
    box = ([-3.0, -3.0, -np.pi], [3.0, 3.0, np.pi])
    inputs = (-10.0, 10.0)
    inf = prediction_error_bound(system, 1e-3, 2, box, input_region=inputs,
                                 safety_factor=1.0, samples=256, method="sampled")
    assert inf.lipschitz_f == pytest.approx(1 + T * V, rel=1e-12)
    proven = prediction_error_bound(system, 1e-3, 2, box, input_region=inputs)
    assert 1 + T * V <= proven.lipschitz_f <= (1 + T * V) * (1 + 1e-9)
    two = prediction_error_bound(system, 1e-3, 2, box, input_region=inputs, norm=2,
                                 safety_factor=1.0, samples=256, method="sampled")
    tv = T * V
    assert two.lipschitz_f == pytest.approx((tv + math.sqrt(tv**2 + 4)) / 2, rel=1e-12)
    assert two.lipschitz_f <= 1 + tv


def test_steep_model_is_underestimated_by_sampling_and_bounded_by_intervals():
    """f = x + (2000 / k) tanh(k (x - c)) + u: df/dx = 1 + 2000 sech^2(k (x - c)) peaks at
    2001 in a window of width ~1/k that 4096 uniform samples straddle: the sampled estimate
    (even times 1.1) falls short; the interval bound covers the supremum, within 1e-9."""
    k, c = 4000.0, 0.123456789
    system = ds.DiscreteSystem(
        lambda x, u: [x[0] + 2000.0 / k * np.tanh(k * (x[0] - c)) + u[0]], n_x=1, n_u=1,
        input_bounds=(-1.0, 1.0))
    x, u = system.x_sym, system.u_sym
    sampled, _, _ = lipschitz_estimate(system.next_state_expr, x, u, (-1.0, 1.0),
                                       (-1.0, 1.0))
    assert 1.1 * sampled < 2001.0
    proven = lipschitz_bound(system.next_state_expr, x, u, (-1.0, 1.0), (-1.0, 1.0))
    assert 2001.0 <= proven <= 2001.0 * (1 + 1e-9)
    est = prediction_error_bound(system, 1e-3, 1, (-1.0, 1.0), method="sampled")
    assert est.estimated and est.lipschitz_f < 2001.0
    assert prediction_error_bound(system, 1e-3, 1, (-1.0, 1.0)).lipschitz_f >= 2001.0


def test_unbounded_inputs_need_an_input_region():
    system = unicycle.make_system()
    with pytest.raises(ds.InvalidInputError, match="input_region"):
        prediction_error_bound(system, 0.01, 1, ([-1, -1, -1], [1, 1, 1]))


@pytest.mark.parametrize("kwargs", [dict(w=-0.1), dict(w=float("nan")), dict(tau=-1),
                                    dict(tau=1.5), dict(norm=3), dict(safety_factor=0.5),
                                    dict(region=(1.0, -1.0)), dict(w=[0.1, 0.2, 0.3]),
                                    dict(method="guess")])
def test_invalid_arguments_are_refused(linear_system, kwargs):
    args = dict(w=0.01, tau=2, region=(-1.0, 1.0)) | kwargs
    with pytest.raises(ds.InvalidInputError):
        prediction_error_bound(linear_system, args.pop("w"), args.pop("tau"),
                               args.pop("region"), **args)


@settings(max_examples=60, deadline=None)
@given(L=st.floats(0.0, 3.0).filter(lambda v: abs(v - 1.0) > 1e-3),
       w=st.floats(0.0, 1.0), tau=st.integers(0, 12))
def test_recursion_matches_the_closed_form(L, w, tau):
    e = error_recursion(L, w, tau)
    assert e[-1] == pytest.approx(w * (L**tau - 1) / (L - 1), rel=1e-9, abs=1e-15)
    assert np.all(np.diff(e) >= 0)


@settings(max_examples=30, deadline=None)
@given(w=st.floats(0.0, 1.0), tau=st.integers(0, 12))
def test_recursion_is_tau_w_for_l_one(w, tau):
    assert error_recursion(1.0, w, tau)[-1] == pytest.approx(tau * w, rel=1e-12, abs=1e-15)


# --------------------------------------------------------------------------- margin
CRUISE_REGION = ([0.0, 0.0], [30.0, 100.0])


def test_cruise_margin_closed_form():
    """h = D - t_h v (r = 1), f linear with A = [[1, 0], [-T, 1]]; psi_1 = T (v_l - v) - t_h T u
    + a (D - t_h v), grad_x psi_1 = g = (-T - a t_h, a).

    c_1 = beta_0 = t_h w_v + w_D (grad h = (-t_h, 1)); the tube is exact, E_tau = sum_i A^i W,
    and Delta_tau = sum_{i < tau} |g A^i| . w with g A^i = (-T - a t_h - i T a, a):
    Delta_3 = sum_i ((T + a t_h + i T a) w_v + a w_D)."""
    system = cruise.make_system()
    (barrier,) = cruise.make_barriers(system)
    a, th, T = cruise.ALPHAS[0], cruise.HEADWAY, cruise.T
    for w in ([0.02, 0.02], [0.01, 0.0], [0.0, 0.03]):
        wv, wd = w
        m = robust_margin(system, barrier, w, 3, CRUISE_REGION)
        beta0 = th * wv + wd
        delta3 = sum((T + a * th + i * T * a) * wv + a * wd for i in range(3))
        assert m.step_term == pytest.approx(beta0, rel=1e-12, abs=1e-15)
        assert m.prediction_term == pytest.approx(delta3, rel=1e-12, abs=1e-15)
        assert m.required_psi >= beta0 + delta3
        assert m.required_psi == pytest.approx(beta0 + delta3, rel=1e-11, abs=1e-15)
        # the shield's float margin absorbs its certification tolerance (psi >= margin - tol)
        assert m.tol == 1e-9 and m.delta - m.tol >= m.required_psi
        assert m.delta - m.tol == pytest.approx(beta0 + delta3, rel=1e-11, abs=1e-15)
        np.testing.assert_allclose(m.details[0].thresholds, [0.0, beta0], rtol=1e-12,
                                   atol=1e-15)
        assert m.method == "interval" and not m.estimated
        # the tube's radius at tau: v: 3 w_v; D: 3 w_D + T (0 + 1 + 2) w_v
        np.testing.assert_allclose(m.tube.radii[-1], [3 * wv, 3 * wd + 3 * T * wv],
                                   rtol=1e-12, atol=1e-15)
    only = robust_margin(system, barrier, 0.02, 3, CRUISE_REGION, include_step=False)
    assert only.required_psi == pytest.approx(
        sum((T + a * th + i * T * a) * 0.02 + a * 0.02 for i in range(3)), rel=1e-11)
    assert robust_margin(system, barrier, 0.02, 0, CRUISE_REGION,
                         include_step=False).required_psi == 0.0
    exact = robust_margin(system, barrier, 0.0, 4, CRUISE_REGION)
    # an exact model needs psi_r >= 0: the shield's tol is absorbed all the same
    assert exact.required_psi == 0.0 and exact.delta == 1e-9
    assert exact.delta - exact.tol >= 0.0


@pytest.mark.parametrize("tol", [0.0, 1e-12, 1e-9, 3e-7, 1e-6])
def test_the_margin_absorbs_the_shields_certification_tolerance(tol):
    """Review R1: a shield certifies a refined root at psi_r >= margin - tol, the theorem
    needs psi_r >= required_psi. delta is the smallest double with delta - tol >=
    required_psi in floating point (the shield's own subtraction), for every tol."""
    system = cruise.make_system()
    (barrier,) = cruise.make_barriers(system)
    m = robust_margin(system, barrier, [0.01, 0.0], 3, CRUISE_REGION, tol=tol)
    assert m.tol == tol and m.delta - tol >= m.required_psi
    assert np.nextafter(m.delta, 0.0) - tol < m.required_psi or tol == 0.0
    assert m.delta == (m.required_psi if tol == 0.0 else m.margin_for(tol))
    shield = ds.Shield(barrier, margin=m.delta, tol=tol)
    assert shield._accept >= m.required_psi  # the threshold Shield.certify applies
    with pytest.raises(ds.InvalidInputError, match="tol"):
        robust_margin(system, barrier, 0.01, 1, CRUISE_REGION, tol=2e-6)


def test_error_tube_of_a_linear_model_is_the_exact_sum_of_its_powers():
    """E_tau = sum_k A^k W: the generators are A^k diag(w) (up to the outward rounding)."""
    system = ds.DiscreteSystem(lambda x, u: A @ x + B @ u, n_x=2, n_u=1,
                               input_bounds=(-1.0, 1.0))
    w = np.array([0.01, 0.002])
    tube = error_tube(system, w, 3, (-5.0, 5.0))
    assert np.all(tube.jacobian_radius <= 1e-15)
    gens = tube.generators[3]
    expected = np.hstack([np.linalg.matrix_power(A, k) @ np.diag(w) for k in (2, 1, 0)])
    np.testing.assert_allclose(gens, expected, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(tube.radii[3], np.abs(expected).sum(axis=1), rtol=1e-12)


# --------------------------------------------------------------------------- the wall
WALL_T, WALL_A = 0.1, 0.1


@pytest.fixture(scope="module")
def wall():
    """The issue's double integrator against a wall: p+ = p + T v, v+ = v + T a, |a| <= 2,
    h = 1 - p, alphas 0.1; a nominal that always pushes into the wall."""
    T = WALL_T
    system = ds.DiscreteSystem(lambda x, u: [x[0] + T * x[1], x[1] + T * u[0]], 2, 1,
                               input_bounds=(-2.0, 2.0), name="wall")
    barrier = ds.HighOrderCBF(system, lambda x: 1 - x[0], [WALL_A, WALL_A], name="wall")
    return system, barrier


def _wall_run(wall, delta, tau, disturbance, steps=600, x0=(0.0, 0.0)):
    system, barrier = wall
    ctrl = ds.SafeController(system, barrier, lambda x: np.array([2.0]), delay=tau,
                             shield=ds.Shield(barrier, margin=delta), backend="python")
    return ds.simulate(system, ctrl, list(x0), steps=steps, delay=tau,
                       disturbance=disturbance)


def _wall_fixed_point(delta, w, tau):
    """h* of the shielded loop under the constant push d = (w, w), in closed form.

    psi_2 = a1 a2 (1 - p) - (a1 + a2) T v - T^2 u, so at rest on the margin the plant's
    psi_2 is delta minus the prediction term Delta_tau = w sum_{k<tau} (a1 a2 (1 + k T) +
    (a1 + a2) T); level 1 loses beta_1 = (a1 + T) w per step, h loses beta_0 = w:
    l_1* = (delta - Delta_tau - beta_1) / a2 and h* = (l_1* - beta_0) / a1."""
    a1 = a2 = WALL_A
    T = WALL_T
    pred = w * sum(a1 * a2 * (1 + k * T) + (a1 + a2) * T for k in range(tau))
    level1 = (delta - pred - (a1 + T) * w) / a2
    return (level1 - w) / a1, pred


@pytest.mark.parametrize("w", [0.002, 0.01])
def test_the_old_margin_lets_the_wall_example_settle_below_zero(wall, w):
    """Regression record of the unsound margin (before issue 21): delta = 1.1 L_1 w with L_1
    = a1 + T the Lipschitz constant of psi_1 protected psi_1 only; h settled at -0.016
    (w = 0.002, margin 0.00044; 0.00060 needed) and -0.080 (w = 0.01), the closed form."""
    old = 1.1 * (WALL_A + WALL_T) * w
    traj = _wall_run(wall, old, 0, lambda t, x: np.array([w, w]))
    expected, _ = _wall_fixed_point(old, w, 0)
    assert expected == pytest.approx({0.002: -0.016, 0.01: -0.080}[w], rel=1e-9)
    assert traj.h[-1] == pytest.approx(expected, abs=1e-9)
    assert traj.min_h == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize("w", [0.002, 0.01, 0.05])
@pytest.mark.parametrize("tau", [0, 1, 3])
def test_the_sound_margin_is_the_closed_form_and_keeps_the_wall_safe(wall, w, tau):
    """c = (0, beta_0, a2 beta_0 + beta_1), delta = c_2 + Delta_tau: the constant push then
    settles exactly on the boundary (h* = 0, the closed form), never below it."""
    system, barrier = wall
    m = robust_margin(system, barrier, w, tau, ([-5.0, -3.0], [1.5, 3.0]))
    d = m.details[0]
    np.testing.assert_allclose(d.thresholds, [0.0, w, WALL_A * w + (WALL_A + WALL_T) * w],
                               rtol=1e-12)
    hstar, pred = _wall_fixed_point(m.required_psi, w, tau)
    assert d.prediction_term == pytest.approx(pred, rel=1e-12, abs=1e-18)
    assert hstar == pytest.approx(0.0, abs=1e-9) and hstar >= -1e-15
    # the shield's roots land on psi_r = delta = required_psi + tol: h* = tol / (a1 a2)
    landed, _ = _wall_fixed_point(m.delta, w, tau)
    assert landed == pytest.approx(m.tol / WALL_A**2, rel=1e-3)
    traj = _wall_run(wall, m.delta, tau, lambda t, x: np.array([w, w]))
    assert traj.stop_reason == "completed" and bool(np.all(traj.certified))
    assert traj.min_h >= -1e-12
    assert traj.h[-1] == pytest.approx(landed, abs=1e-9)


@pytest.mark.parametrize("tau", [2])
def test_no_adversary_breaks_the_sound_margin_on_the_wall(wall, tau):
    """Every constant vertex push and the greedy adversaries (greedy[0] picks the d of W
    that minimises h at every step; greedy[1], greedy[2] the lower levels) leave h >= 0;
    a margin 10 % smaller is broken by one of them."""
    system, barrier = wall
    w = 0.01
    m = robust_margin(system, barrier, w, tau, ([-5.0, -3.0], [1.5, 3.0]))
    advs = adversaries(system, [barrier], w)
    assert {a.name for a in advs} >= {"greedy[0]", "greedy[1]", "greedy[2]", "constant[3]"}
    for delta, safe in ((m.delta, True), (0.9 * m.delta, False)):
        ctrl = ds.SafeController(system, barrier, lambda x: np.array([2.0]), delay=tau,
                                 backend="python", shield=ds.Shield(barrier, margin=delta))
        lowest = min(adversarial_rollout(system, ctrl, [0.0, 0.0], 400, adv, [barrier]).min_h
                     for adv in advs)
        assert (lowest >= -1e-12) is safe, (delta, lowest)


def test_localisation_and_the_sampled_estimate(unicycle_system, unicycle_barrier):
    """On the unicycle (a speed error of 10 %) the localised bound is several times smaller
    than the global one (sound both); the sampled method is flagged as an estimate."""
    w = np.array([0.005, 0.005, 0.0])
    box = ((-7.0, -2.0, -np.pi), (3.0, 2.0, np.pi))
    inputs = ((-30.0,), (30.0,))
    local = robust_margin(unicycle_system, unicycle_barrier, w, 1, box, input_region=inputs,
                          max_boxes=4000)
    wide = robust_margin(unicycle_system, unicycle_barrier, w, 1, box, input_region=inputs,
                         localize=False, max_boxes=4000)
    est = robust_margin(unicycle_system, unicycle_barrier, w, 1, box, input_region=inputs,
                        method="sampled", samples=2000)
    assert 3 * local.delta < wide.delta
    assert est.estimated and est.method == "sampled" and not local.estimated
    # h = x^2 + y^2 - 1 near its boundary: |dh/dx| + |dh/dy| <= 2 sqrt(2) (1 + beta_0)
    beta0 = local.details[0].level_terms[0]
    assert 2 * math.sqrt(2) * 0.005 <= beta0 <= 2 * math.sqrt(2) * 0.005 * 1.03
    assert 0.5 * local.delta < est.delta < 1.5 * local.delta


def test_several_barriers_take_the_largest_margin():
    system = cruise.make_system()
    near = cruise.make_barrier(system, headway=1.0)
    far = cruise.make_barrier(system, headway=3.0)
    m = robust_margin(system, [near, far], 0.02, 2, CRUISE_REGION)
    assert len(m.details) == 2
    assert m.required_psi == max(d.delta for d in m.details) == m.details[1].delta
    assert m.details[0].delta < m.details[1].delta


def test_barrier_of_another_system_is_refused():
    """Models are compared by their traced functions (issue 18): another sampling period is
    refused, the same model rebuilt is accepted."""
    system = cruise.make_system()
    other = cruise.make_system(T=0.2)
    with pytest.raises(ds.InvalidInputError, match="given system"):
        robust_margin(system, cruise.make_barrier(other), 0.01, 1, CRUISE_REGION)
    rebuilt = robust_margin(system, cruise.make_barrier(cruise.make_system()), 0.01, 1,
                            CRUISE_REGION)
    assert rebuilt.delta >= 0 and rebuilt.attainable_psi > rebuilt.delta


def _cruise_run(delta: float, tau: int, disturbance):
    scenario = cruise.make_scenario()
    system, barriers = scenario.system, scenario.barriers
    ctrl = ds.SafeController(system, list(barriers), scenario.nominal, delay=tau,
                             shield=ds.Shield(list(barriers), margin=delta), backend="python")
    return ds.simulate(system, ctrl, scenario.x0, steps=scenario.steps, delay=tau,
                       disturbance=disturbance)


def test_robust_margin_keeps_the_perturbed_cruise_safe_at_tau_3():
    """A constant model error (+w on the speed, -w on the gap each step) at tau = 3, the worst
    vertex of W for every level: with margin 0 the headway rule is violated (min h =
    -0.484, about 24 w); with robust_margin's delta h settles exactly at 0, the closed
    form h* = (delta - Delta_3 - beta_0) / a. The prediction-only margin
    (include_step=False) leaves h* = -beta_0 / a = -0.28."""
    w, tau = 0.02, 3
    push = np.array([w, -w])
    scenario = cruise.make_scenario()
    m = robust_margin(scenario.system, scenario.barriers, w, tau, CRUISE_REGION)
    unsafe = _cruise_run(0.0, tau, lambda t, x: push)
    assert unsafe.stop_reason == "completed"
    assert unsafe.min_h == pytest.approx(-0.484, abs=1e-9)
    safe = _cruise_run(m.delta, tau, lambda t, x: push)
    assert safe.stop_reason == "completed" and safe.min_h >= -1e-9
    assert safe.h[-1] == pytest.approx(0.0, abs=1e-6)
    only = robust_margin(scenario.system, scenario.barriers, w, tau, CRUISE_REGION,
                         include_step=False)
    beta0 = (cruise.HEADWAY + 1) * w
    assert _cruise_run(only.delta, tau, lambda t, x: push).h[-1] == pytest.approx(
        -beta0 / cruise.ALPHAS[0], abs=1e-6)


def test_robust_margin_with_uniform_noise():
    w, tau = 0.02, 3
    scenario = cruise.make_scenario()
    m = robust_margin(scenario.system, scenario.barriers, w, tau, CRUISE_REGION)
    for delta, safe in ((0.0, False), (m.delta, True)):
        rng = np.random.default_rng(0)
        traj = _cruise_run(delta, tau, lambda t, x, rng=rng: rng.uniform(-w, w, 2))
        assert traj.is_safe is safe


# --------------------------------------------------------------------------- data
def _transitions(system, w, n, seed):
    rng = np.random.default_rng(seed)
    xs = rng.uniform([0.0, 0.0], [30.0, 100.0], size=(n, 2))
    us = rng.uniform(-6.0, 2.0, size=(n, 1))
    xn = np.array([system.step(x, u) for x, u in zip(xs, us, strict=True)])
    return xs, us, xn + rng.uniform(-w, w, size=xn.shape)


def test_estimate_model_error_recovers_a_uniform_bound():
    system = cruise.make_system()
    w = 0.05
    est = estimate_model_error(system, _transitions(system, w, 3000, 0))
    assert est.w == pytest.approx(w, rel=0.02) and est.w <= w
    assert np.allclose(est.w_components, w, rtol=0.02)
    assert est.n_fit == 2400 and est.n_holdout == 600
    assert est.holdout_w <= w and not est.underestimates


def test_holdout_check_flags_an_underestimate():
    system = cruise.make_system()
    xs, us, xn = _transitions(system, 0.05, 1000, 1)
    clean = estimate_model_error(system, (xs, us, xn))
    xn = xn.copy()
    xn[clean.holdout_indices[0], 1] += 0.5          # an outlier only the check sees
    with pytest.warns(ModelErrorWarning, match="underestimates"):
        est = estimate_model_error(system, (xs, us, xn))
    assert est.underestimates and est.holdout_w > 0.45   # 0.5 plus noise in [-0.05, 0.05]
    assert est.w == pytest.approx(clean.w)


def test_model_with_a_bias_is_seen_in_the_residuals():
    """A plant with actuator gain 0.8 against the model: residual = T (0.8 - 1) u on v."""
    model, plant = cruise.make_system(), cruise.make_system(gain=0.8)
    rng = np.random.default_rng(2)
    xs = rng.uniform([0.0, 0.0], [30.0, 100.0], size=(500, 2))
    us = rng.uniform(-6.0, 2.0, size=(500, 1))
    xn = np.array([plant.step(x, u) for x, u in zip(xs, us, strict=True)])
    est = estimate_model_error(model, (xs, us, xn), holdout=0.0)
    assert np.allclose(est.residuals[:, 0], -0.2 * cruise.T * us[:, 0])
    assert est.w == pytest.approx(0.2 * cruise.T * 6.0, rel=0.02)
    assert est.w_components[1] == pytest.approx(0.0, abs=1e-12)
    assert math.isnan(est.holdout_w) and not est.underestimates


@pytest.mark.parametrize("transitions", [
    (np.zeros((5, 2)), np.zeros((5, 1)), np.zeros((4, 2))),
    (np.zeros((5, 3)), np.zeros((5, 1)), np.zeros((5, 3))),
    (np.full((5, 2), np.nan), np.zeros((5, 1)), np.zeros((5, 2))),
    "data",
])
def test_malformed_transitions_are_refused(transitions):
    with pytest.raises(ds.InvalidInputError):
        estimate_model_error(cruise.make_system(), transitions)


def test_holdout_must_leave_data_to_fit():
    data = (np.zeros((1, 2)), np.zeros((1, 1)), np.zeros((1, 2)))
    with pytest.raises(ds.InvalidInputError):
        estimate_model_error(cruise.make_system(), data, holdout=0.9)
    with pytest.raises(ds.InvalidInputError):
        estimate_model_error(cruise.make_system(), data, holdout=1.0)


# --------------------------------------------------------------------------- scaled norms
def test_a_unit_scale_changes_nothing(linear_system):
    a = prediction_error_bound(linear_system, 0.01, 3, (-10.0, 10.0), samples=64)
    b = prediction_error_bound(linear_system, 0.01, 3, (-10.0, 10.0), samples=64,
                               scale=[1.0, 1.0])
    assert a.e_tau == b.e_tau and a.lipschitz_f == b.lipschitz_f


@pytest.mark.parametrize("scale, expected", [((1.0, 10.0), 1.2 + 3.0), ((10.0, 1.0), 1.23),
                                             ((2.0, 2.0), 1.5)])
def test_scaled_lipschitz_is_the_norm_of_s_inverse_a_s(linear_system, scale, expected):
    """||S^-1 A S||_inf for A = [[1.2, 0.3], [0, 0.9]]: row 0 is 1.2 + 0.3 s_1 / s_0."""
    b = prediction_error_bound(linear_system, [0.001, 0.01], 2, (-10.0, 10.0),
                               safety_factor=1.0, samples=64, scale=scale)
    assert expected <= b.lipschitz_f == pytest.approx(expected, rel=1e-11)
    assert b.w == pytest.approx(max(0.001 / scale[0], 0.01 / scale[1]), rel=1e-12)
    np.testing.assert_array_equal(b.scale, scale)


@settings(max_examples=25, deadline=None)
@given(st.floats(0.05, 20.0), st.integers(1, 5), st.integers(0, 2**31 - 1))
def test_scaled_bound_holds_for_disturbed_linear_rollouts(ratio, tau, seed):
    """Per-component errors |w_i| <= (1e-3, 1e-3 * ratio): the scaled prediction error
    max_i |e_i| / s_i stays below e_tau for random rollouts (any positive scale is valid)."""
    system = ds.DiscreteSystem(lambda x, u: A @ x + B @ u, n_x=2, n_u=1,
                               input_bounds=(-1.0, 1.0))
    w = np.array([1e-3, 1e-3 * ratio])
    scale = np.array([1.0, ratio])
    bound = prediction_error_bound(system, w, tau, (-10.0, 10.0), samples=16,
                                   safety_factor=1.0, scale=scale)
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, 2)
    xhat = x.copy()
    for _ in range(tau):
        u = rng.uniform(-1, 1, 1)
        x = A @ x + B @ u + rng.uniform(-1, 1, 2) * w
        xhat = A @ xhat + B @ u
    assert np.max(np.abs(x - xhat) / scale) <= bound.e_tau * (1 + 1e-12)


def test_the_disturbance_box_is_per_component():
    """Cruise control with a gap error 100 times the speed's: the margin uses each
    component's own bound (a vector w is the box itself, ``scale`` only reads a scalar w
    as the box w * scale), far below the margin of the max norm (every component bounded
    by the largest)."""
    system = cruise.make_system()
    (barrier,) = cruise.make_barriers(system)
    w = np.array([0.0001, 0.01])
    box = ([0.0, 0.0], [30.0, 100.0])
    per = robust_margin(system, barrier, w, 3, box)
    plain = robust_margin(system, barrier, 0.01, 3, box)
    scaled = robust_margin(system, barrier, 0.01, 3, box, scale=w / 0.01)
    assert per.delta == pytest.approx(scaled.delta, rel=1e-12)
    np.testing.assert_allclose(per.w, w) and np.testing.assert_allclose(scaled.w, w)
    assert 2.5 * per.delta < plain.delta
    assert robust_margin(system, barrier, w, 3, box, scale=[7.0, 3.0]).delta == per.delta


@pytest.mark.parametrize("scale", [0.0, -1.0, [1.0, np.nan], [1.0, 2.0, 3.0], "big"])
def test_malformed_scales_are_refused(linear_system, scale):
    with pytest.raises(ds.InvalidInputError, match="scale"):
        prediction_error_bound(linear_system, 0.01, 2, (-1.0, 1.0), scale=scale)


# --------------------------------------------------------------------------- effective degree
def _point_robot(method, bound):
    """cbfpy's point robot along one axis (a double integrator, force = acceleration),
    dt = 0.05, PD nominal towards p = 2 beyond the wall p <= 1."""
    return ds.DiscreteSystem.from_continuous(
        lambda x, u: [x[1], u[0]], 2, 1, dt=0.05, method=method,
        input_bounds=None if bound is None else (-bound, bound))


def _point_robot_run(system, barrier, delta, tau=1, disturbance=None):
    ctrl = ds.SafeController(system, barrier, lambda x: np.array([2.0 - x[0] - x[1]]),
                             delay=tau, shield=ds.Shield(barrier, margin=delta),
                             backend="python")
    traj = ds.simulate(system, ctrl, [-2.0, 0.0], 300, tau, disturbance=disturbance)
    return traj, float(np.sum(traj.applied_inputs**2) * 0.05)


def test_an_effective_relative_degree_is_absorbed_by_the_margin():
    """RK4 (exact here) gives p+ = p + T v + T^2 u / 2: h = 1 - p has relative degree 1. The
    degree-1 shield brakes late and hard (unbounded force: cost 6x Euler's; |u| <= 10: no
    permissive input on the way). relative_degree=2 keeps eq. 3's two levels; psi_1 then
    leaks gamma_0 = T^2 U / 2 to the input, and robust_margin's thresholds absorb it:
    c = (0, gamma_0, a_2 gamma_0) for an exact model (w = 0), the closed form; with it the
    loop is safe and costs what the Euler model's degree-2 shield costs."""
    euler = _point_robot("euler", 10.0)
    _, euler_cost = _point_robot_run(euler, ds.HighOrderCBF(euler, lambda x: 1 - x[0],
                                                            [0.2, 0.2]), 0.0)
    free = _point_robot("rk4", None)
    one = ds.HighOrderCBF(free, lambda x: 1 - x[0], [0.5])
    assert one.relative_degree == one.structural_relative_degree == 1
    traj, cost = _point_robot_run(free, one, 0.0)
    assert traj.is_safe and cost > 5 * euler_cost and np.abs(traj.applied_inputs).max() > 30
    rk4 = _point_robot("rk4", 10.0)
    traj, _ = _point_robot_run(rk4, ds.HighOrderCBF(rk4, lambda x: 1 - x[0], [0.5]), 0.0)
    assert traj.stop_reason == "no_permissive_input"
    with pytest.warns(ds.EffectiveDegreeWarning, match="robust_margin"):
        two = ds.HighOrderCBF(rk4, lambda x: 1 - x[0], [0.2, 0.2], relative_degree=2)
    assert two.relative_degree == 2 and two.structural_relative_degree == 1
    m = robust_margin(rk4, two, 0.0, 1, ([-3.0, -4.0], [1.5, 4.0]))
    gamma0 = 0.05**2 / 2 * 10.0
    np.testing.assert_allclose(m.details[0].input_terms, [gamma0, 0.0], rtol=1e-9)
    np.testing.assert_allclose(m.details[0].thresholds, [0.0, gamma0, 0.2 * gamma0],
                               rtol=1e-9)
    traj, cost = _point_robot_run(rk4, two, m.delta)
    assert traj.stop_reason == "completed" and traj.min_h >= -1e-12
    assert cost == pytest.approx(euler_cost, rel=0.1)
    # with a disturbance too: the box w adds its beta terms, pushes towards the wall
    w = 0.001
    m = robust_margin(rk4, two, w, 1, ([-3.0, -4.0], [1.5, 4.0]))
    assert m.details[0].thresholds[1] == pytest.approx(gamma0 + w, rel=1e-9)
    traj, _ = _point_robot_run(rk4, two, m.delta, disturbance=lambda t, x: np.array([w, w]))
    assert traj.stop_reason == "completed" and traj.min_h >= -1e-12


def test_robust_margin_above_the_attainable_psi_warns_at_once():
    """Issue 18 (the Pendulum-v1 case): the margin is judged where it is computed."""
    from delayshield.errors import UnattainableMarginWarning
    from delayshield.systems import pendulum

    system = pendulum.make_system()
    barrier = pendulum.make_barrier(system)
    box = ([-0.4, -4.0], [0.4, 4.0])
    with pytest.warns(UnattainableMarginWarning, match="robust_margin: the margin delta"):
        big = robust_margin(system, barrier, 0.1, 2, box)
    assert big.delta > big.attainable_psi > 0
    small = robust_margin(system, barrier, 1e-3, 2, box)
    assert small.delta < small.attainable_psi == big.attainable_psi


# --------------------------------------------------------------------------- kinks (review R1)
_KINK_W = 0.01
_KINK_AT = 1.0 - 5 * _KINK_W  # h = 5 w at the kink: slope 1 inside, 10 beyond


@pytest.mark.parametrize("form", [
    lambda x: 1 - x[0] - 9 * np.maximum(x[0] - _KINK_AT, 0.0),
    lambda x: np.minimum(1 - x[0], 1 - _KINK_AT - 10 * (x[0] - _KINK_AT)),
    lambda x: 1 - x[0] - 4.5 * (x[0] - _KINK_AT + np.abs(x[0] - _KINK_AT)),
], ids=["fmax", "fmin", "fabs"])
def test_a_kink_near_the_boundary_is_not_smoothed_away(form):
    """h = 1 - x with slope 10 beyond the kink at h = 5 w (x+ = x + T u, r = 1). A drop of w
    from the level h = b stays in C only for b >= w + 0.9 * 5 w = 5.5 w. The gradient of a
    kinked graph contains sign or comparisons, whose CasADi derivative is 0: the mean-value
    form grad(centre) +- |Hessian| r then claimed the centre's slope over the whole box and
    gave beta_0 = 0.019, and the loop under the constant push d = +w ended at h = -0.16,
    every input certified. The Hessian refines only gradients that cannot jump now."""
    T, w = 0.1, _KINK_W
    system = ds.DiscreteSystem(lambda x, u: [x[0] + T * u[0]], 1, 1, input_bounds=(-1.0, 1.0))
    barrier = ds.HighOrderCBF(system, form, [0.5])
    m = robust_margin(system, barrier, w, 0, ([-2.0], [2.0]))
    assert m.details[0].level_terms[0] >= 5.5 * w
    shield = ds.Shield(barrier, margin=m.delta)
    h = barrier.psi_functions[0]
    x, lowest = np.zeros(1), math.inf
    for _ in range(200):
        result = shield.filter(x, np.array([1.0]))
        assert result.certified
        x = system.step(x, result.u) + w
        lowest = min(lowest, float(h(x, 0.0)))
    assert lowest >= -1e-9


def test_a_model_that_may_jump_is_refused_by_the_interval_method():
    """The mean-value bounds need a continuous function: np.where (if_else) may jump."""
    system = ds.DiscreteSystem(
        lambda x, u: [x[0] + 0.1 * u[0] + np.where(x[0] > 0.5, 0.1, 0.0)], 1, 1,
        input_bounds=(-1.0, 1.0))
    barrier = ds.HighOrderCBF(system, lambda x: 1 - x[0], [0.5])
    with pytest.raises(UnsupportedOperationError, match="may jump"):
        robust_margin(system, barrier, 0.01, 1, ([-2.0], [2.0]))
    est = robust_margin(system, barrier, 0.01, 1, ([-2.0], [2.0]), method="sampled",
                        samples=64)
    assert est.estimated


def test_cruise_braking_gets_a_proven_margin_through_its_kink():
    """The worst-case lead predictor max(v_l - T b_max, 0) is a kink in the model: the
    derivative of fmax enclosed to the whole line, and robust_margin refused the scenario
    ("not finite"). Through fabs it is bounded: beta_0 = sum_i sup |dh/dx_i| w_i =
    (t_r + (v_max + w) / B + 1) w (gap and speed errors w, the supremum over the region
    grown by W, v <= 25 + w)."""
    from delayshield.systems import cruise_braking

    system = cruise_braking.make_system()
    barrier = cruise_braking.make_barrier(system)
    w = [0.01, 0.01, 0.0, 0.0]
    m = robust_margin(system, barrier, w, 1, ([0, 0, 0, 0], [25, 100, 500, 15]),
                      max_boxes=2000)
    beta0 = (cruise_braking.REACTION_TIME + 25.01 / cruise_braking.BRAKE + 1) * 0.01
    assert m.details[0].level_terms[0] == pytest.approx(beta0, rel=1e-6)
    assert m.delta > m.step_term > 0 and math.isfinite(m.delta)


# ---------------------------------------------------- the theorem's hypotheses (review R1)
def test_a_region_short_of_the_boundary_proves_nothing_and_covers_says_so(wall):
    """The theorem assumes the plant stays in the region; nothing in the loop checks it.
    A region that stops at p = 0.5, short of the wall at p = 1, has no level set of h near
    0 in it: the localised bounds find nothing to bound (c_1 = 0), and under the constant
    push every input is certified while h falls to -0.1. RobustMargin.covers tells the
    states apart from those of the region where the margin is a theorem."""
    system, barrier = wall
    w = 0.01
    short = robust_margin(system, barrier, w, 1, ([-5.0, -3.0], [0.5, 3.0]))
    assert short.details[0].thresholds[1] == 0.0 and not short.estimated
    traj = _wall_run(wall, short.delta, 1, lambda t, x: np.array([w, w]), 300)
    assert traj.stop_reason == "completed" and traj.min_h < -0.09
    assert not short.covers(traj.states)
    push = Adversary("push", lambda t, x, v, y: np.array([w, w]))
    ctrl = ds.SafeController(system, barrier, lambda x: np.array([2.0]), delay=1,
                             shield=ds.Shield(barrier, margin=short.delta), backend="python")
    run = adversarial_rollout(system, ctrl, [0.0, 0.0], 300, push, [barrier],
                              region=short.region)
    assert run.min_h < -0.09 and run.left_region is not None
    assert not short.covers(run.states[run.left_region])
    assert short.covers(run.states[:run.left_region])
    full = robust_margin(system, barrier, w, 1, ([-5.0, -3.0], [1.5, 3.0]))
    traj = _wall_run(wall, full.delta, 1, lambda t, x: np.array([w, w]), 300)
    assert full.covers(traj.states, traj.applied_inputs) and traj.min_h >= -1e-9
    np.testing.assert_array_equal(full.region[1], [1.5, 3.0])
    np.testing.assert_array_equal(full.input_region[0], [-2.0])


@pytest.mark.parametrize("localize", [True, False])
def test_a_start_in_c_hat_but_not_in_the_tightened_set_dips_as_the_deficit_recursion_says(
        wall, localize):
    """x0 = (1, 0): h = psi_1 = 0, in C_hat (the controller accepts it, not recovering) but
    not in C_hat(c) (c_1 = w). Under the push (w, w) the deficits below the thresholds
    obey m(t+1) = M m(t) exactly (linear model, global = localised bounds), so h reaches
    -max_t (M^t (0, c_1))_0 = -0.0387 = -3.9 c_1: not "up to the thresholds' size".
    (Exactly: the shield's roots land on psi_2 = delta = required_psi + tol, whose fixed
    point (h*, l_1*) is tol / a^2 and tol / a above (0, c_1); the deficits are measured from
    it.)"""
    system, barrier = wall
    w = 0.01
    m = robust_margin(system, barrier, w, 0, ([-5.0, -3.0], [1.5, 3.0]), localize=localize)
    d = m.details[0]
    c1 = d.thresholds[1]
    x0 = np.array([1.0, 0.0])
    assert barrier.in_safe_set(x0) and not m.in_tightened_set(x0)
    assert m.in_tightened_set([1.0 - 1e-3, (0.1e-3 - c1) / 0.1 - 1e-9])
    M = np.array([[0.9, 1.0], [0.0, 0.9]])
    level1 = (m.delta - d.level_terms[1]) / WALL_A  # the fixed point of the landed margin
    hstar = (level1 - d.level_terms[0]) / WALL_A
    assert level1 == pytest.approx(c1, abs=2e-8) and hstar == pytest.approx(0.0, abs=2e-7)
    deficit, lowest = np.array([hstar, level1]), math.inf
    for _ in range(400):
        lowest, deficit = min(lowest, hstar - deficit[0]), M @ deficit
    traj = _wall_run(wall, m.delta, 0, lambda t, x: np.array([w, w]), 400, x0)
    assert traj.min_h == pytest.approx(lowest, rel=1e-9)
    assert traj.min_h < -3.8 * c1


def test_an_alpha_above_the_identity_beyond_its_samples_is_bounded_over_the_region():
    """Custom alphas are checked (alpha(l) <= l) on samples of |l| <= 100 only. This one
    passes and exceeds l beyond l = 900 (l - alpha(l) = -60 at l = 1500). robust_margin took
    inf (l - alpha(l)) >= 0 for granted: delta = w, and from h = 1000 the shield certified
    an input to h = -10. It now bounds l - alpha(l) over the levels of the region by
    interval arithmetic: c_1 = 60 + w, and the step stays safe (review R1). The barrier
    itself now proves alpha(l) <= l over its level's range and warns here (ClassKWarning:
    h = -x is unbounded; tests/test_classk.py)."""
    system = ds.DiscreteSystem(lambda x, u: [x[0] + u[0]], 1, 1,
                               input_bounds=(-2000.0, 2000.0))
    alpha = ds.Custom(lambda v: 0.5 * v + 0.6 * np.maximum(v - 150.0, 0.0))
    with pytest.warns(ds.ClassKWarning, match="violates"):
        barrier = ds.HighOrderCBF(system, lambda x: -x[0], [alpha])
    w = 0.01
    m = robust_margin(system, barrier, w, 0, ([-1500.0], [100.0]))
    assert m.details[0].thresholds[1] == pytest.approx(60.0 + w, rel=1e-8)
    assert m.details[0].thresholds[1] >= 60.0 + w
    result = ds.Shield(barrier, margin=m.delta).filter(np.array([-1000.0]), np.array([1500.0]))
    assert result.certified and -(system.step([-1000.0], result.u)[0] + w) >= 0.0


def test_a_custom_alpha_with_a_nondecreasing_gap_gets_the_closed_form_threshold(wall):
    """l - alpha(l) nondecreasing: inf_{l >= c} (l - alpha(l)) = c - alpha(c), so c_2 =
    alpha(c_1) + beta_1 as for Linear (it was c_1 + beta_1 for every non-linear alpha)."""
    system, _ = wall
    alpha = ds.Custom(lambda v: 0.05 * v + 0.05 * np.tanh(v))
    barrier = ds.HighOrderCBF(system, lambda x: 1 - x[0], [0.1, alpha])
    m = robust_margin(system, barrier, 0.01, 0, ([-5.0, -3.0], [1.5, 3.0]))
    c1, beta1 = m.details[0].thresholds[1], m.details[0].level_terms[1]
    expected = float(alpha(c1)) + beta1
    assert expected <= m.details[0].thresholds[2] <= expected + 1e-9
