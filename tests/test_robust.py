"""Model error over the prediction horizon (eq. 18) and the robust shield margin."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import delayshield as ds
from delayshield.robust import (
    ModelErrorWarning,
    error_recursion,
    estimate_model_error,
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


@pytest.mark.parametrize("norm, expected", [(np.inf, 1.5), (1, 1.2),
                                            (2, float(np.linalg.norm(A, 2)))])
@pytest.mark.parametrize("tau", [0, 1, 3, 5])
def test_linear_system_lipschitz_is_the_norm_of_a_and_e_tau_the_closed_form(
        linear_system, norm, expected, tau):
    w = 0.01
    bound = prediction_error_bound(linear_system, w, tau, (-10.0, 10.0), norm=norm,
                                   safety_factor=1.0, samples=64)
    assert bound.lipschitz_f == pytest.approx(expected, rel=1e-12)
    assert bound.e_tau == pytest.approx(w * (expected**tau - 1) / (expected - 1), rel=1e-12)
    assert bound.errors[0] == 0.0 and bound.estimated
    assert bound.tau == tau and bound.norm == float(norm)


def test_safety_factor_scales_the_sampled_maximum(linear_system):
    bound = prediction_error_bound(linear_system, 0.01, 2, (-1.0, 1.0))
    assert bound.sampled_max == pytest.approx(1.5)
    assert bound.lipschitz_f == pytest.approx(1.1 * 1.5)
    assert bound.e_tau == pytest.approx(0.01 * (1 + 1.65))


def test_given_lipschitz_constant_is_used_as_is(linear_system):
    bound = prediction_error_bound(linear_system, 0.02, 4, (-1.0, 1.0), lipschitz_f=1.0)
    assert bound.e_tau == pytest.approx(4 * 0.02)   # tau w for L = 1
    assert not bound.estimated and bound.sampled_max is None


def test_per_component_w_is_converted_to_the_norm(linear_system):
    w = [0.01, 0.03]
    inf = prediction_error_bound(linear_system, w, 1, (-1.0, 1.0), safety_factor=1.0)
    two = prediction_error_bound(linear_system, w, 1, (-1.0, 1.0), norm=2, safety_factor=1.0)
    assert inf.w == pytest.approx(0.03) and inf.e_tau == pytest.approx(0.03)
    assert two.w == pytest.approx(math.hypot(0.01, 0.03))


def test_scalar_system_with_known_lipschitz_constant():
    """x+ = x + T sin(x) + u: df/dx = 1 + T cos(x), largest (1 + T) at x = 0 (box centre)."""
    T = 0.2
    system = ds.DiscreteSystem(lambda x, u: [x[0] + T * np.sin(x[0]) + u[0]], n_x=1, n_u=1,
                               input_bounds=(-1.0, 1.0))
    bound = prediction_error_bound(system, 0.1, 3, (-1.0, 1.0), safety_factor=1.0)
    assert bound.lipschitz_f == pytest.approx(1 + T, rel=1e-12)
    assert bound.worst_state[0] == pytest.approx(0.0)
    L = 1 + T
    assert bound.e_tau == pytest.approx(0.1 * (L**3 - 1) / (L - 1), rel=1e-12)


def test_unicycle_lipschitz_constant_is_one_plus_tv():
    """Jacobian of eq. 22: [[1, 0, -TV sin], [0, 1, TV cos], [0, 0, 1]].

    Max norm: max row sum 1 + TV max(|sin|, |cos|), largest 1 + TV (theta = 0, +-pi/2, +-pi).
    2-norm: the same for every theta, (TV + sqrt(T^2 V^2 + 4)) / 2 <= 1 + TV.
    """
    T, V = unicycle.T, 2.0
    system = unicycle.make_system(T=T, V=V)
    box = ([-3.0, -3.0, -np.pi], [3.0, 3.0, np.pi])
    inputs = (-10.0, 10.0)
    inf = prediction_error_bound(system, 1e-3, 2, box, input_region=inputs,
                                 safety_factor=1.0, samples=256)
    assert inf.lipschitz_f == pytest.approx(1 + T * V, rel=1e-12)
    two = prediction_error_bound(system, 1e-3, 2, box, input_region=inputs, norm=2,
                                 safety_factor=1.0, samples=256)
    tv = T * V
    assert two.lipschitz_f == pytest.approx((tv + math.sqrt(tv**2 + 4)) / 2, rel=1e-12)
    assert two.lipschitz_f <= 1 + tv


def test_unbounded_inputs_need_an_input_region():
    system = unicycle.make_system()
    with pytest.raises(ds.InvalidInputError, match="input_region"):
        prediction_error_bound(system, 0.01, 1, ([-1, -1, -1], [1, 1, 1]))


@pytest.mark.parametrize("kwargs", [dict(w=-0.1), dict(w=float("nan")), dict(tau=-1),
                                    dict(tau=1.5), dict(norm=3), dict(safety_factor=0.5),
                                    dict(region=(1.0, -1.0)), dict(w=[0.1, 0.2, 0.3])])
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
    """h = D - t_h v, psi_1 = T (v_l - v) - t_h T u + a (D - t_h v) (+ the u-free part).

    grad_x psi_1 = (-T - a t_h, a): 1-norm T + a t_h + a = 0.66; grad h = (-t_h, 1): 2.8;
    ||df/dx||_inf = 1 + T = 1.1, e_3 = w (1 + 1.1 + 1.21).
    """
    system = cruise.make_system()
    (barrier,) = cruise.make_barriers(system)
    w, a, th, T = 0.02, cruise.ALPHAS[0], cruise.HEADWAY, cruise.T
    m = robust_margin(system, barrier, w, 3, CRUISE_REGION, safety_factor=1.0)
    e3 = w * (1 + 1.1 + 1.21)
    assert m.e_tau == pytest.approx(e3, rel=1e-12)
    assert m.lipschitz_f == pytest.approx(1 + T, rel=1e-12)
    assert m.lipschitz_psi == pytest.approx(T + a * th + a, rel=1e-12)
    assert m.details[0].lipschitz_lower == pytest.approx(1 + th, rel=1e-12)
    assert m.prediction_term == pytest.approx((T + a * th + a) * e3, rel=1e-12)
    assert m.step_term == pytest.approx((1 + th) * w, rel=1e-12)
    assert m.delta == pytest.approx(m.prediction_term + m.step_term, rel=1e-15)
    only = robust_margin(system, barrier, w, 3, CRUISE_REGION, safety_factor=1.0,
                         include_step=False)
    assert only.delta == pytest.approx((T + a * th + a) * e3, rel=1e-12)
    assert robust_margin(system, barrier, w, 0, CRUISE_REGION,
                         include_step=False).delta == 0.0


def test_several_barriers_take_the_largest_margin():
    system = cruise.make_system()
    near = cruise.make_barrier(system, headway=1.0)
    far = cruise.make_barrier(system, headway=3.0)
    m = robust_margin(system, [near, far], 0.02, 2, CRUISE_REGION, safety_factor=1.0)
    assert len(m.details) == 2
    assert m.delta == max(d.delta for d in m.details) == m.details[1].delta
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
                             shield=ds.Shield(list(barriers), margin=delta))
    return ds.simulate(system, ctrl, scenario.x0, steps=scenario.steps, delay=tau,
                       disturbance=disturbance)


def test_robust_margin_keeps_the_perturbed_cruise_safe_at_tau_3():
    """A constant model error (+w on the speed, -w on the gap each step) at tau = 3.

    With margin 0 the headway rule is violated (min h = -0.484, about 24 w); with
    robust_margin's delta it holds. The prediction-only margin (include_step=False) does
    not suffice: the error of the step in which the input acts needs the step term.
    """
    w, tau = 0.02, 3
    push = np.array([w, -w])
    scenario = cruise.make_scenario()
    m = robust_margin(scenario.system, scenario.barriers, w, tau, CRUISE_REGION)
    unsafe = _cruise_run(0.0, tau, lambda t, x: push)
    assert unsafe.stop_reason == "completed"
    assert unsafe.min_h == pytest.approx(-0.484, abs=1e-9)
    safe = _cruise_run(m.delta, tau, lambda t, x: push)
    assert safe.stop_reason == "completed" and safe.is_safe and safe.min_h > 0.05
    only = robust_margin(scenario.system, scenario.barriers, w, tau, CRUISE_REGION,
                         include_step=False)
    assert _cruise_run(only.delta, tau, lambda t, x: push).min_h < -0.1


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
    assert b.lipschitz_f == pytest.approx(expected, rel=1e-12)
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


def test_scaled_margin_is_smaller_when_errors_differ_by_orders_of_magnitude():
    """Cruise control: the gap's error is 100 times the speed's; bounding both by the largest
    (max norm) overstates the speed's error, which the headway rule weighs by t_h = 1.8 and
    which feeds the gap; the norm scaled by the components does not. (The other way round,
    a large speed error driving a gap with a tiny one, scaling makes it worse: 0.63 against
    0.05; no scale is best for every system, IdentifiedModel.robust_margin tries several.)"""
    system = cruise.make_system()
    (barrier,) = cruise.make_barriers(system)
    w = np.array([0.0001, 0.01])
    box = ([0.0, 0.0], [30.0, 100.0])
    plain = robust_margin(system, barrier, w, 3, box, safety_factor=1.0)
    scaled = robust_margin(system, barrier, w, 3, box, safety_factor=1.0, scale=w)
    assert plain.delta == pytest.approx(0.049846, abs=1e-6)
    assert scaled.delta == pytest.approx(0.016324, abs=1e-6)
    assert scaled.prediction.w == pytest.approx(1.0)


@pytest.mark.parametrize("scale", [0.0, -1.0, [1.0, np.nan], [1.0, 2.0, 3.0], "big"])
def test_malformed_scales_are_refused(linear_system, scale):
    with pytest.raises(ds.InvalidInputError, match="scale"):
        prediction_error_bound(linear_system, 0.01, 2, (-1.0, 1.0), scale=scale)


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
