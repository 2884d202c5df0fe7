"""Models from data: delayshield.identify (least squares, validation, error -> margin)."""

from __future__ import annotations

import warnings

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import delayshield as ds
from delayshield.identify import (
    IdentificationWarning,
    collect_transitions,
    identify,
    transitions_from_trajectories,
)
from delayshield.robust import ModelErrorEstimate, estimate_model_error, robust_margin
from delayshield.systems import pendulum

A = np.array([[1.0, 0.1, 0.0], [0.0, 0.95, 0.1], [0.02, 0.0, 0.9]])
B = np.array([[0.0, 0.01], [0.1, 0.0], [0.0, 0.2]])
C = np.array([0.01, -0.02, 0.03])


def _linear_data(n=400, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 3))
    U = rng.uniform(-1.0, 1.0, size=(n, 2))
    Xn = X @ A.T + U @ B.T + C
    if noise:
        Xn = Xn + rng.uniform(-noise, noise, size=Xn.shape)
    return X, U, Xn


# --------------------------------------------------------------------------- recovery
@pytest.mark.parametrize("increment", [True, False])
def test_recovers_a_linear_model_exactly_from_noise_free_data(increment):
    model = identify(_linear_data(), increment=increment)
    assert np.abs(model.A - A).max() < 1e-10
    assert np.abs(model.B - B).max() < 1e-10
    assert np.abs(model.c - C).max() < 1e-10
    assert model.feature_names == ("x[0]", "x[1]", "x[2]", "u[0]", "u[1]", "1")
    assert model.rank == 6 and model.condition_number < 10
    assert model.training.n == 300 and model.validation.n == 100
    assert model.training.rms.max() < 1e-12 and model.validation.max_abs.max() < 1e-12
    assert model.error_source == "validation" and model.w < 1e-12
    # a real traced model: Jacobians by CasADi AD are the identified matrices
    a_lin, b_lin = model.system.linearize(np.zeros(3), np.zeros(2))
    assert np.abs(a_lin - A).max() < 1e-10 and np.abs(b_lin - B).max() < 1e-10
    assert isinstance(model.system.next_state_expr, ca.SX)


def test_noisy_data_recovers_the_model_to_a_stated_tolerance():
    """Uniform noise of +-0.01 on x_next, 4000 transitions: the weights' standard error is
    about 0.0058 / sqrt(3000) ~ 1e-4 per unit feature, so 1e-3 is 10 standard errors."""
    noise = 0.01
    model = identify(_linear_data(n=4000, noise=noise, seed=1))
    assert np.abs(model.A - A).max() < 1e-3
    assert np.abs(model.B - B).max() < 2e-3   # u in [-1, 1]: a smaller excitation
    assert np.abs(model.c - C).max() < 1e-3
    # residuals are the noise: rms noise / sqrt(3) = 0.00577, max just under 0.01
    np.testing.assert_allclose(model.training.rms, noise / np.sqrt(3), rtol=0.05)
    assert 0.009 < model.w < 0.0115           # the noise plus the estimation error
    assert model.w_components.shape == (3,)
    assert model.validation.r_squared.min() > 0.99


def test_nonlinear_features_recover_the_pendulum_exactly():
    plant = pendulum.make_system()
    rng = np.random.default_rng(2)
    X = rng.uniform([-0.5, -3.0], [0.5, 3.0], size=(300, 2))
    U = rng.uniform(-15.0, 15.0, size=(300, 1))
    Xn = np.array([plant.step(x, u) for x, u in zip(X, U, strict=True)])
    T, g, b = pendulum.T, pendulum.GRAVITY, pendulum.DAMPING

    def phi(x, u):              # numpy math, traced to CasADi
        return [x[1], np.sin(x[0]), u[0]]

    model = identify((X, U, Xn), phi, input_bounds=(-15.0, 15.0), name="pendulum-id")
    expected = np.array([[T, 0.0, 0.0], [-T * b, T * g, T]])
    assert np.abs(model.weights - expected).max() < 1e-10
    assert model.A is None and model.feature_names == ("phi[0]", "phi[1]", "phi[2]")
    assert model.w < 1e-12
    # casadi math and a list of callables give the same model
    other = identify((X, U, Xn), [lambda x, u: x[1], lambda x, u: ca.sin(x[0]),
                                  lambda x, u: u[0]])
    np.testing.assert_allclose(other.weights, model.weights, atol=1e-12)
    x, u = np.array([0.3, -1.0]), np.array([2.0])
    np.testing.assert_allclose(model.system.step(x, u), plant.step(x, u), atol=1e-12)


def test_transitions_as_a_list_of_tuples_and_from_trajectories():
    X, U, Xn = _linear_data(n=60)
    as_tuples = identify([(x, u, xn) for x, u, xn in zip(X, U, Xn, strict=True)],
                         validation=0.0,
                         warn=False)
    assert np.abs(as_tuples.A - A).max() < 1e-10 and as_tuples.error_source == "training"
    # one trajectory of the true system
    rng = np.random.default_rng(3)
    states = [rng.normal(size=3)]
    inputs = rng.uniform(-1, 1, size=(50, 2))
    for u in inputs:
        states.append(A @ states[-1] + B @ u + C)
    Xt, Ut, Xnt = transitions_from_trajectories(np.array(states), inputs)
    assert Xt.shape == (50, 3) and Ut.shape == (50, 2)
    np.testing.assert_array_equal(Xnt[:-1], Xt[1:])
    fit = identify((Xt, Ut, Xnt))
    assert np.abs(fit.B - B).max() < 1e-8
    # several trajectories of different lengths
    Xs, _, _ = transitions_from_trajectories([np.array(states[:11]), np.array(states[:6])],
                                             [inputs[:10], inputs[:5]])
    assert Xs.shape == (15, 3)


def test_explicit_validation_set_and_ridge():
    train, val = _linear_data(n=200, seed=4), _linear_data(n=100, noise=0.02, seed=5)
    model = identify(train, validation=val)
    assert model.training.n == 200 and model.validation.n == 100
    assert 0.015 < model.w < 0.0201          # the validation noise, not the (zero) fit
    assert model.training.max_norm < 1e-12
    ridge = identify(train, regularization=10.0, validation=val, warn=False)
    plain = np.linalg.norm(model.weights - np.hstack([np.zeros((3, 5)), C[:, None]]))
    assert np.linalg.norm(ridge.weights) < np.linalg.norm(model.weights)
    assert plain > 0 and ridge.regularization == 10.0
    # ridge on increments shrinks towards "x does not change", i.e. A towards I
    assert np.abs(ridge.A - np.eye(3)).max() < np.abs(A - np.eye(3)).max()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_x=st.integers(1, 4), n_u=st.integers(1, 3))
def test_random_linear_systems_are_recovered(seed, n_x, n_u):
    rng = np.random.default_rng(seed)
    a, b, c = (rng.normal(size=(n_x, n_x)), rng.normal(size=(n_x, n_u)),
               rng.normal(size=n_x))
    n = 4 * (n_x + n_u + 1) + 8
    X, U = rng.normal(size=(n, n_x)), rng.normal(size=(n, n_u))
    model = identify((X, U, X @ a.T + U @ b.T + c), validation=0.2)
    scale = 1.0 + max(np.abs(a).max(), np.abs(b).max(), np.abs(c).max())
    assert np.abs(model.A - a).max() < 1e-8 * scale
    assert np.abs(model.B - b).max() < 1e-8 * scale
    assert np.abs(model.c - c).max() < 1e-8 * scale


# --------------------------------------------------------------------------- error estimate
def _pendulum_data(n, seed, box=((-0.5, -3.0), (0.5, 3.0))):
    plant = pendulum.make_system()
    rng = np.random.default_rng(seed)
    X = rng.uniform(*box, size=(n, 2))
    U = rng.uniform(-15.0, 15.0, size=(n, 1))
    Xn = np.array([plant.step(x, u) for x, u in zip(X, U, strict=True)])
    return X, U, Xn


def test_error_estimate_bounds_held_out_residuals():
    """An affine model of the nonlinear pendulum: w from the validation part bounds the
    residuals of fresh data from the same region (a sample maximum: checked, not proved)."""
    model = identify(_pendulum_data(3000, seed=6), input_bounds=(-15.0, 15.0))
    assert isinstance(model.error, ModelErrorEstimate)
    assert model.error.n_fit + model.error.n_holdout == 750
    assert model.w == pytest.approx(max(model.error.w, model.error.holdout_w))
    assert model.w >= model.validation.max_norm - 1e-15
    fresh = model.model_error(_pendulum_data(3000, seed=7), holdout=0.0)
    assert fresh.w <= model.w * 1.05
    assert fresh.w > 0.5 * model.w           # and not wildly pessimistic
    # the same numbers as the robust module computes from the system
    direct = estimate_model_error(model.system, _pendulum_data(3000, seed=7), holdout=0.0)
    assert direct.w == fresh.w
    # the training residual alone is smaller than the held-out one here
    assert model.training.rms.max() > 0


# the angle does not depend on the torque within one step: theta+ = theta + T omega
KINEMATICS = [[True, True, False, True], [True, True, True, True]]


def test_a_tiny_fitted_input_weight_changes_the_relative_degree_and_a_mask_fixes_it():
    data = _pendulum_data(500, seed=10)
    free = identify(data, input_bounds=(-15.0, 15.0))
    assert 0 < abs(free.B[0, 0]) < 1e-12           # round-off, yet structurally nonzero
    with pytest.raises(ds.RelativeDegreeError, match="relative degree 1"):
        pendulum.make_barrier(free.system)
    masked = identify(data, mask=KINEMATICS, input_bounds=(-15.0, 15.0))
    assert masked.B[0, 0] == 0.0 and masked.weights[0, 2] == 0.0
    assert pendulum.make_barrier(masked.system).relative_degree == 2
    # the fit of the unmasked entries is unchanged (row 1 is free in both)
    np.testing.assert_allclose(masked.weights[1], free.weights[1], atol=1e-12)
    with pytest.raises(ds.InvalidInputError, match=r"mask must be a \(2, 4\)"):
        identify(data, mask=[[True, False]])


def test_error_estimate_feeds_robust_margin():
    model = identify(_pendulum_data(2000, seed=8), mask=KINEMATICS,
                     input_bounds=(-15.0, 15.0))
    barrier = pendulum.make_barrier(model.system)
    region = ([-0.5, -3.0], [0.5, 3.0])
    plain = model.robust_margin(barrier, 2, region, scaled=False)
    direct = robust_margin(model.system, barrier, model.w, 2, region)
    assert plain.delta == direct.delta > 0
    assert model.robust_margin(barrier, 2, region, w=2 * model.w).delta > plain.delta
    # the default also tries norms scaled by the components' errors and keeps the smallest
    m = model.robust_margin(barrier, 2, region)
    assert 0 < m.delta < plain.delta and m.prediction.scale is not None
    again = robust_margin(model.system, barrier, model.w_components, 2, region,
                          scale=m.prediction.scale)
    assert again.delta == m.delta


# --------------------------------------------------------------------------- closed loop
def test_identified_model_shields_the_true_plant_with_the_margin():
    """An affine model of the pendulum fitted on a wide box (|theta| <= 0.8) and validated
    on the box the loop lives in, delay 2: without a margin the nominal (aiming at 0.6)
    takes the nonlinear plant past |theta| = 0.4; with the identified margin it stays in."""
    plant = pendulum.make_system()
    region = ([-0.45, -3.0], [0.45, 3.0])
    model = identify(_pendulum_data(2000, seed=9, box=((-0.8, -4.0), (0.8, 4.0))),
                     mask=KINEMATICS, validation=_pendulum_data(1000, seed=10, box=region),
                     input_bounds=(-15.0, 15.0))
    assert model.system.lower_bounds[0] == -15.0
    barrier = pendulum.make_barrier(model.system, alphas=(0.5, 0.5))
    assert barrier.relative_degree == 2
    tau = 2
    margin = model.robust_margin(barrier, tau, region)   # per-component box: 0.00097
    plain = model.robust_margin(barrier, tau, region, scaled=False)   # max norm: 0.013
    assert 0.005 < model.w < 0.01
    assert 0.0008 < margin.delta < 0.0012 and 0.01 < plain.delta < 0.016
    results = {}
    for label, delta in (("none", 0.0), ("robust", margin.delta), ("plain", plain.delta)):
        ctrl = ds.SafeController(model.system, barrier, pendulum.nominal, delay=tau,
                                 shield=ds.Shield(barrier, margin=delta), backend="python")
        traj = ds.simulate(plant, ctrl, pendulum.X0, steps=150, delay=tau)
        assert traj.stop_reason == "completed"
        results[label] = np.abs(traj.states[:, 0]).max()
    assert results["none"] > pendulum.THETA_MAX         # the model error shows
    assert results["robust"] <= pendulum.THETA_MAX       # the margin absorbs it (0.3996)
    assert results["plain"] < results["robust"] - 0.05    # more conservative (0.333)
    unshielded = ds.UnshieldedController(model.system, barrier, pendulum.nominal, delay=tau)
    free = ds.simulate(plant, unshielded, pendulum.X0, steps=150, delay=tau)
    assert np.abs(free.states[:, 0]).max() > 0.55


def test_collect_transitions_from_a_gymnasium_env():
    gym = pytest.importorskip("gymnasium")
    import delayshield.gym as dsg

    env = gym.make(dsg.ENV_ID)
    X, U, Xn = collect_transitions(env, episodes=2, max_steps=30, seed=0)
    assert X.shape == (60, 3) and U.shape == (60, 1)
    np.testing.assert_array_equal(Xn[:29], X[1:30])
    again = collect_transitions(gym.make(dsg.ENV_ID), episodes=2, max_steps=30, seed=0)
    np.testing.assert_array_equal(again[1], U)                     # deterministic
    model = identify((X, U, Xn), features=lambda x, u: [np.cos(x[2]), np.sin(x[2]), u[0]])
    assert model.w < 1e-6                                           # the unicycle's features
    with pytest.raises(ds.InvalidInputError, match="policy"):
        collect_transitions(env, policy=3)


# --------------------------------------------------------------------------- errors
def test_underdetermined_fit_is_refused():
    X, U, Xn = _linear_data(n=7)
    with pytest.raises(ds.InvalidInputError, match="underdetermined fit: 5 training"):
        identify((X, U, Xn))                       # 2 of 7 held out, 6 features
    with pytest.raises(ds.InvalidInputError, match="underdetermined fit: 4 training"):
        identify((X[:4], U[:4], Xn[:4]), validation=0.0)
    model = identify((X[:4], U[:4], Xn[:4]), validation=0.0, regularization=1e-3, warn=False)
    assert model.weights.shape == (3, 6)


@pytest.mark.parametrize("where, index", [(0, 5), (1, 0), (2, 17)])
def test_non_finite_transitions_are_refused_naming_the_index(where, index):
    data = [a.copy() for a in _linear_data(n=40)]
    data[where][index, 0] = np.nan if where != 1 else np.inf
    label = ("x", "u", "x_next")[where]
    with pytest.raises(ds.InvalidInputError,
                       match=rf"transition {index} has a non-finite {label}\b"):
        identify(tuple(data))


def test_non_finite_features_are_refused():
    X, U, Xn = _linear_data(n=40)
    X[3, 0] = -1.0
    with pytest.raises(ds.InvalidInputError, match="features are not finite"):
        identify((np.abs(X) * np.sign(X), U, Xn), [lambda x, u: np.log(x[0] + 0.0 * u[0]),
                                                   lambda x, u: 1.0], validation=0.0)


@pytest.mark.parametrize("transitions, match", [
    ((np.zeros((5, 2)), np.zeros((5, 1)), np.zeros((4, 2))), "shapes"),
    ((np.zeros((5, 2)), np.zeros((6, 1)), np.zeros((5, 2))), "shapes"),
    ([(np.zeros(2), np.zeros(1))], r"must be a tuple \(x, u, x_next\)"),
    ([(np.zeros(2), np.zeros(1), np.zeros(3))], "consistent shapes|shapes"),
    ([], "empty"),
    ("abc", "must be a tuple"),
    (3.0, "must be a tuple"),
])
def test_malformed_transitions_are_refused(transitions, match):
    with pytest.raises(ds.InvalidInputError, match=match):
        identify(transitions)


def test_dimensions_are_checked():
    X, U, Xn = _linear_data(n=40)
    with pytest.raises(ds.InvalidInputError, match="n_x=2"):
        identify((X, U, Xn), n_x=2)
    assert identify((X, U, Xn), n_x=3, n_u=2).system.n_u == 2


@pytest.mark.parametrize("kwargs, match", [
    ({"regularization": -1.0}, "regularization"),
    ({"regularization": float("nan")}, "regularization"),
    ({"validation": 1.0}, "validation"),
    ({"error_holdout": -0.1}, "error_holdout"),
    ({"norm": 3}, "norm"),
    ({"increment": 1}, "increment"),
    ({"features": "quadratic"}, "features"),
    ({"features": [1, 2]}, "features"),
])
def test_bad_arguments_are_refused(kwargs, match):
    with pytest.raises(ds.InvalidInputError, match=match):
        identify(_linear_data(n=40), **kwargs)


def test_untraceable_features_raise_tracing_error():
    import math

    with pytest.raises(ds.TracingError):
        identify(_linear_data(n=40), lambda x, u: [math.cos(x[0]), u[0]])


def test_rank_deficient_and_training_only_fits_warn():
    X, U, Xn = _linear_data(n=40)
    U[:, 1] = 0.0                                           # u[1] never excited
    with pytest.warns(IdentificationWarning, match=r"rank-deficient.*u\[1\]"):
        model = identify((X, U, Xn))
    assert model.rank == 5 and model.condition_number == np.inf
    with pytest.warns(IdentificationWarning, match="training residuals"):
        identify(_linear_data(n=40), validation=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        identify(_linear_data(n=40))                        # a clean fit is silent


def test_identified_model_is_frozen_and_exported():
    model = identify(_linear_data(n=40))
    with pytest.raises(AttributeError):
        model.w = 1.0  # type: ignore[misc]
    assert ds.identify is identify and ds.IdentifiedModel is type(model)
    assert "IdentifiedModel(" in repr(model) and model.n_features == 6


# --------------------------------------------------------------------------- periodic, exclude
def _pendulum_v1_data(episodes=12, steps=200, seed=0):
    """Gymnasium's Pendulum-v1 written out (no gymnasium): ``g = 10, m = l = 1, dt = 0.05``,
    ``thdot`` clipped at +-8 after the update, the torque at +-2, observation
    ``(cos th, sin th, thdot)`` in float32; the state the user logs is
    ``(atan2(sin, cos), thdot)``, an angle wrapped into (-pi, pi]. Half the episodes use
    random torques, half pump energy (``2 sign(thdot)``), so the clip is reached."""
    rng = np.random.default_rng(seed)
    X, U, Xn = [], [], []

    def observe(th, thdot):
        obs = np.array([np.cos(th), np.sin(th), thdot], dtype=np.float32)
        return np.array([np.arctan2(obs[1], obs[0]), obs[2]], dtype=float)

    for ep in range(episodes):
        th, thdot = rng.uniform(-np.pi, np.pi), rng.uniform(-1.0, 1.0)
        x = observe(th, thdot)
        for _ in range(steps):
            a = np.float32(rng.uniform(-2, 2) if ep % 2 == 0 else 2.0 * np.sign(thdot or 1.0))
            u = float(np.clip(a, -2.0, 2.0))
            thdot = float(np.clip(thdot + (15.0 * np.sin(th) + 3.0 * u) * 0.05, -8.0, 8.0))
            th = th + thdot * 0.05
            x_next = observe(th, thdot)
            X.append(x)
            U.append([float(a)])
            Xn.append(x_next)
            x = x_next
    return np.array(X), np.array(U), np.array(Xn)


def test_pendulum_v1_from_raw_observations_reaches_w_below_0_02_without_hand_filtering():
    """Issue 22: the raw observations gave w = 5.78 (wraps), 0.514 with the wraps filtered
    by hand (the |thdot| <= 8 clip); ``periodic`` and ``exclude="auto"`` give the exact
    model up to float32 rounding."""
    data = _pendulum_v1_data()
    # the wraps are in the data, and the clip
    assert (np.abs(np.diff(np.c_[data[0][:, 0], data[2][:, 0]], axis=1)) > np.pi).sum() > 20
    assert (np.abs(data[2][:, 1]) == 8.0).sum() > 20
    with pytest.warns(IdentificationWarning, match="pass exclude='auto'"):
        raw = identify(data)                          # what the user got
    assert raw.w > 1.0
    with pytest.warns(IdentificationWarning, match="saturation"):
        wrapped = identify(data, periodic=[0])        # the wraps handled, not the clip
    assert 0.05 < wrapped.w < 2.0 and wrapped.excluded.n > 0 and not wrapped.excluded.applied
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = identify(data, periodic=[0], exclude="auto", input_bounds=(-2.0, 2.0))
    assert model.w <= 0.02 and model.w < 1e-5        # float32 rounding only
    assert model.feature_names == ("sin(x[0])", "cos(x[0])", "x[1]", "u[0]", "1")
    assert model.A is None and model.periodic == ((0, 2 * np.pi),)
    # Pendulum-v1's semi-implicit Euler: thdot += dt (15 sin th + 3 u), th += dt thdot_next
    np.testing.assert_allclose(model.weights, [[0.0375, 0, 0.05, 0.0075, 0],
                                               [0.75, 0, 0, 0.15, 0]], atol=2e-5)
    # what was excluded, and why: only clipped transitions, every one of them
    counts = dict(model.excluded.counts)
    assert set(counts) == {"saturation"} and model.excluded.applied
    clipped = np.flatnonzero(np.abs(data[2][:, 1]) == 8.0)
    np.testing.assert_array_equal(model.excluded.indices, clipped)
    assert "x_next[1] = 8 is the largest value" in "\n".join(model.excluded.reasons)
    region = model.w_holds_on
    assert region.source == "validation" and region.excluded == clipped.size
    assert region.n == round(0.25 * (data[0].shape[0] - clipped.size))
    assert region.state_high[1] <= 8.0 and region.contains([3.0, 1.0], [0.5])
    assert not region.contains([0.0, 9.0])
    text = model.report()
    assert "w holds on" in text and "saturation:" in text and "x[0] (period 6.28319)" in text
    # the model predicts a continuous angle across the wrap
    step = model.system.step([np.pi - 0.01, 4.0], [0.0])
    assert step[0] > np.pi


def test_jumps_are_excluded_and_a_smooth_model_error_is_not():
    """A contact (velocity reversed at a wall) is a jump; the cubic error of an affine
    model of a pendulum is smooth and is kept (the gap test does not cut a tail)."""
    rng = np.random.default_rng(7)
    X = rng.uniform([-1.0, -2.0], [1.0, 2.0], size=(2000, 2))
    U = rng.uniform(-1, 1, size=(2000, 1))
    Xn = np.c_[X[:, 0] + 0.05 * X[:, 1], X[:, 1] + 0.05 * (-9.81 * np.sin(X[:, 0]) + U[:, 0])]
    smooth = identify((X, U, Xn), exclude="auto")
    assert smooth.excluded.n == 0 and smooth.w > 1e-3       # the tail of sin - linear stays
    wall = X[:, 0] + 0.05 * X[:, 1] > 0.9                    # bounce: position kept, v reversed
    Xw = Xn.copy()
    Xw[wall, 1] = -0.8 * Xw[wall, 1]
    with pytest.warns(IdentificationWarning, match="jump: "):
        flagged = identify((X, U, Xw))
    assert flagged.w > 1.0 and not flagged.excluded.applied
    model = identify((X, U, Xw), exclude="auto")
    # every bounce but the slowest (|v| of a few cm/s: within the model error) is out
    jumps = model.excluded.indices
    assert dict(model.excluded.counts) == {"jump": jumps.size}
    assert set(jumps) <= set(np.flatnonzero(wall)) and jumps.size > 0.9 * wall.sum()
    # what is left of the bounces is within 10 times the bulk's 90th percentile (0.012)
    assert model.w < 0.15 < flagged.w / 20
    tight = identify((X, U, Xw), exclude="auto", jump_factor=3.0)
    assert tight.w < 2 * smooth.w and tight.excluded.n > model.excluded.n
    # a user's own mask, and an explicit validation set checked the same way
    own = identify((X, U, Xw), exclude=[wall, "jump"], validation=(X[:500], U[:500], Xw[:500]))
    assert dict(own.excluded.counts) == {"user": int(wall.sum())}
    n_val = own.validation_excluded.n
    assert dict(own.validation_excluded.counts) == {"jump": n_val} and n_val > 0
    assert set(own.validation_excluded.indices) <= set(np.flatnonzero(wall[:500]))
    assert own.w_holds_on.excluded == n_val


def test_inputs_outside_the_bounds_are_excluded_with_the_reason():
    X, U, Xn = _linear_data(n=400)
    U2 = U.copy()
    U2[:5, 0] = 3.0                                        # logged 3, the plant clipped to 1
    model = identify((X, U2, Xn), exclude=["input_bounds"], input_bounds=(-1.0, 1.0))
    np.testing.assert_array_equal(model.excluded.indices, np.arange(5))
    assert model.excluded.reasons[0].startswith("transition 0: input_bounds: u[0] = 3")
    assert model.w < 1e-10


def test_non_periodic_features_warn_and_bad_periodic_or_exclude_are_refused():
    data = _pendulum_v1_data(episodes=2, steps=100)
    with pytest.warns(IdentificationWarning, match=r"features phi0 are not periodic in x\[0\]"):
        identify(data, [lambda x, u: x[0], lambda x, u: x[1], lambda x, u: u[0]],
                 periodic={0: 2 * np.pi}, exclude="auto")
    for bad, match in [(5, "not a state index"), ({0: -1.0}, "positive number"),
                       ("x", "not a state index")]:
        with pytest.raises(ds.InvalidInputError, match=match):
            identify(data, periodic=bad)
    with pytest.raises(ds.InvalidInputError, match="unknown criterion 'clip'"):
        identify(data, exclude="clip")
    with pytest.raises(ds.InvalidInputError, match="boolean array of shape"):
        identify(data, exclude=np.ones(3, dtype=bool))
    with pytest.raises(ds.InvalidInputError, match="jump_factor"):
        identify(data, jump_factor=1.0)
