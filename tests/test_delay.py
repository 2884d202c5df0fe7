"""Computation delay: F_tau (eq. 9), Mita's predictor (eq. 18), C_hat_tau (eq. 15), Prop. 2."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from delayshield import (
    AugmentedSystem,
    DiscreteSystem,
    InvalidInputError,
    Predictor,
    Shield,
    ShieldInfeasible,
    augment,
    in_induced_safe_set,
)
from delayshield.systems import unicycle

T = unicycle.T


def _rollout(system, x, inputs):
    """Eq. 18 by hand: apply the inputs one after the other."""
    z = np.asarray(x, dtype=float)
    for v in inputs:
        z = system.step(z, v)
    return z


# --------------------------------------------------------------------------- augment / F_tau
@pytest.mark.parametrize("tau", [0, 1, 2, 3, 5])
def test_augment_shapes(unicycle_system, tau):
    aug = augment(unicycle_system, tau)
    assert isinstance(aug, AugmentedSystem)
    assert isinstance(aug, DiscreteSystem)
    assert (aug.n_x, aug.n_u, aug.tau) == (3 + tau, 1, tau)
    assert aug.base is unicycle_system
    assert aug.step(np.zeros(3 + tau), [0.0]).shape == (3 + tau,)
    assert f"tau={tau}" in aug.name


def test_augment_shapes_multi_input():
    sys_ = DiscreteSystem(lambda x, u: [x[0] + u[0], x[1] + u[1] * x[0]], 2, 2)
    aug = augment(sys_, 3)
    assert (aug.n_x, aug.n_u) == (8, 2)
    x_tau = np.arange(8.0)
    # x = (0, 1), v1 = (2, 3), v2 = (4, 5), v3 = (6, 7); u = (8, 9)
    np.testing.assert_array_equal(aug.step(x_tau, [8.0, 9.0]), [2, 1, 4, 5, 6, 7, 8, 9])
    x, vs = aug.split(x_tau)
    np.testing.assert_array_equal(x, [0.0, 1.0])
    np.testing.assert_array_equal(vs, [[2.0, 3.0], [4.0, 5.0], [6.0, 7.0]])
    np.testing.assert_array_equal(aug.join(x, vs), x_tau)


@pytest.mark.parametrize("tau", [0, 1, 2, 4])
def test_f_tau_step_is_eq9(unicycle_system, tau):
    aug = augment(unicycle_system, tau)
    rng = np.random.default_rng(20)
    for _ in range(20):
        x = rng.uniform(-5, 5, size=3)
        vs = rng.uniform(-30, 30, size=tau)
        u = rng.uniform(-30, 30)
        got = aug.step(np.concatenate([x, vs]), [u])
        if tau == 0:
            expected = unicycle_system.step(x, [u])
        else:
            expected = np.concatenate([unicycle_system.step(x, [vs[0]]), vs[1:], [u]])
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-14)


def test_f_tau_iterated_applies_delayed_inputs(unicycle_system):
    # Eq. 8: with tau = 2, the plant sees u(t - 2).
    tau = 2
    aug = augment(unicycle_system, tau)
    x0 = np.array([-3.0, 0.5, 0.2])
    initial = [1.0, -2.0]
    us = [3.0, 4.0, -5.0, 6.0]
    z = aug.join(x0, initial)
    for u in us:
        z = aug.step(z, [u])
    plant = _rollout(unicycle_system, x0, [[v] for v in initial + us[:2]])
    np.testing.assert_allclose(z[:3], plant, atol=1e-14)
    np.testing.assert_array_equal(z[3:], us[2:])


def test_augment_keeps_bounds():
    sys_ = DiscreteSystem(lambda x, u: [x[0] + u[0]], 1, 1, input_bounds=(-2, 3))
    aug = augment(sys_, 2)
    np.testing.assert_array_equal(aug.lower_bounds, [-2.0])
    np.testing.assert_array_equal(aug.upper_bounds, [3.0])


def test_lift_reads_the_plant_state(unicycle_system):
    aug = augment(unicycle_system, 2)
    h_tau = aug.lift(unicycle.h)
    assert h_tau(np.array([3.0, 4.0, 0.1, 9.0, -9.0])) == pytest.approx(24.0)


@pytest.mark.parametrize("tau", [-1, 1.5, 2.0, True, False, "2", None])
def test_augment_bad_tau_raises(unicycle_system, tau):
    with pytest.raises(InvalidInputError, match="tau"):
        augment(unicycle_system, tau)


def test_augment_bad_system_raises():
    with pytest.raises(InvalidInputError):
        augment(lambda x, u: x, 1)


def test_join_and_split_validate(unicycle_system):
    aug = augment(unicycle_system, 2)
    with pytest.raises(InvalidInputError):
        aug.join([0.0, 0.0, 0.0], [1.0])
    with pytest.raises(InvalidInputError):
        aug.split([0.0, 0.0, 0.0, 1.0])


# --------------------------------------------------------------------------- Predictor
@pytest.mark.parametrize("tau", [1, 2, 3, 6])
def test_predict_equals_manual_rollout(unicycle_system, tau):
    pred = Predictor(unicycle_system, tau)
    rng = np.random.default_rng(21)
    for _ in range(10):
        x = rng.uniform(-5, 5, size=3)
        inputs = rng.uniform(-30, 30, size=(tau, 1))
        expected = _rollout(unicycle_system, x, inputs)
        pred.reset(inputs)
        np.testing.assert_allclose(pred.predict(x), expected, rtol=0, atol=1e-13)
        # explicitly given inputs take precedence over the buffer
        other = rng.uniform(-30, 30, size=(tau, 1))
        np.testing.assert_allclose(
            pred.predict(x, other), _rollout(unicycle_system, x, other), atol=1e-13
        )
        # ...and do not change it
        np.testing.assert_array_equal(pred.buffer, inputs)


def test_predict_known_value(unicycle_system):
    pred = Predictor(unicycle_system, tau=1)
    pred.reset([[0.0]])
    np.testing.assert_allclose(pred.predict([0.0, 0.0, 0.0]), [0.05, 0.0, 0.0], atol=1e-15)
    pred.reset([[2.0]])
    np.testing.assert_allclose(pred.predict([1.0, 1.0, np.pi / 2]), [1.0, 1.05, np.pi / 2 + 0.1],
                               atol=1e-15)


def test_predictor_tau_zero_is_identity(unicycle_system):
    pred = Predictor(unicycle_system, 0)
    pred.reset([])
    x = np.array([1.0, 2.0, 3.0])
    np.testing.assert_array_equal(pred.predict(x), x)
    pred.push([5.0])
    np.testing.assert_array_equal(pred.predict(x), x)
    assert pred.buffer.shape == (0, 1)


def test_push_and_reset_semantics(unicycle_system):
    pred = Predictor(unicycle_system, 3)
    x = np.array([-2.0, 0.3, 0.1])
    with pytest.raises(InvalidInputError, match="reset"):
        pred.predict(x)
    pred.reset([[1.0], [2.0], [3.0]])
    np.testing.assert_array_equal(pred.buffer, [[1.0], [2.0], [3.0]])
    pred.push([4.0])  # the oldest input (1.0) leaves
    np.testing.assert_array_equal(pred.buffer, [[2.0], [3.0], [4.0]])
    pred.push(5.0)
    np.testing.assert_array_equal(pred.buffer, [[3.0], [4.0], [5.0]])
    np.testing.assert_allclose(
        pred.predict(x), _rollout(unicycle_system, x, [[3.0], [4.0], [5.0]]), atol=1e-13
    )
    # reset replaces everything
    pred.reset([[-1.0], [-1.0], [-1.0]])
    np.testing.assert_array_equal(pred.buffer, [[-1.0], [-1.0], [-1.0]])
    # buffer is a copy
    buf = pred.buffer
    buf[0, 0] = 99.0
    assert pred.buffer[0, 0] == -1.0


def test_predictor_tracks_the_delayed_plant(unicycle_system):
    """Driving F_tau and the predictor together: xhat(t + tau) is the plant state tau later."""
    tau = 2
    aug = augment(unicycle_system, tau)
    pred = Predictor(unicycle_system, tau)
    x0 = np.array([-4.0, 1.0, -0.3])
    pred.reset([[0.5], [-0.5]])
    z = aug.join(x0, [0.5, -0.5])
    rng = np.random.default_rng(22)
    history = []
    for _ in range(8):
        history.append(pred.predict(z[:3]))
        u = rng.uniform(-10, 10)
        pred.push([u])
        z = aug.step(z, [u])
    # xhat(t + tau) computed at t equals x(t + tau)
    zz = aug.join(x0, [0.5, -0.5])
    states = [zz[:3]]
    rng = np.random.default_rng(22)
    for _ in range(8):
        zz = aug.step(zz, [rng.uniform(-10, 10)])
        states.append(zz[:3])
    for t in range(8 - tau):
        np.testing.assert_allclose(history[t], states[t + tau], atol=1e-12)


@pytest.mark.parametrize(
    "inputs", [[[1.0]], [[1.0], [2.0], [3.0]], [[1.0], [np.nan]], [[1.0, 2.0], [3.0, 4.0]]]
)
def test_reset_validates(unicycle_system, inputs):
    pred = Predictor(unicycle_system, 2)
    with pytest.raises(InvalidInputError):
        pred.reset(inputs)


def test_predictor_validates(unicycle_system):
    with pytest.raises(InvalidInputError):
        Predictor(unicycle_system, -1)
    with pytest.raises(InvalidInputError):
        Predictor("system", 1)
    pred = Predictor(unicycle_system, 2)
    pred.reset([[0.0], [0.0]])
    with pytest.raises(InvalidInputError):
        pred.push([np.inf])
    with pytest.raises(InvalidInputError):
        pred.predict([0.0, 0.0, 0.0], [[0.0], [np.nan]])
    with pytest.raises(InvalidInputError):
        pred.predict([0.0, 0.0])


# --------------------------------------------------------------------------- C_hat_tau
def test_in_induced_safe_set_constructed_examples(unicycle_system, unicycle_barrier):
    b = unicycle_barrier
    far = np.array([5.0, 5.0, 0.0])  # every input is permissive here and one step later
    assert in_induced_safe_set(b, far)  # tau = 0: just C_hat
    assert in_induced_safe_set(b, np.concatenate([far, [100.0, -100.0]]))
    # x outside C_hat
    assert not in_induced_safe_set(b, [0.5, 0.0, 0.0, 1.0])
    assert not in_induced_safe_set(b, [-1.0, 0.0, 0.0])
    # (-1.2, 0, 0) heads at the disc: v1 = 0 is not permissive, v1 = 10 is
    s = np.array([-1.2, 0.0, 0.0])
    assert b.in_safe_set(s)
    assert not in_induced_safe_set(b, np.concatenate([s, [0.0]]))
    assert in_induced_safe_set(b, np.concatenate([s, [10.0]]))
    # going straight from (-1.6, 0, 0) is permissive for k steps, then not any more
    s = np.array([-1.6, 0.0, 0.0])
    z, k = s, 0
    while b.is_permissive(z, [0.0]):
        z = unicycle_system.step(z, [0.0])
        k += 1
    assert 1 <= k <= 10
    x1 = z  # the state reached by the k permissive straight steps
    chain_ok = np.concatenate([s, np.zeros(k)])
    chain_bad = np.concatenate([s, np.zeros(k + 1)])
    assert in_induced_safe_set(b, chain_ok)
    assert not in_induced_safe_set(b, chain_bad)
    # replacing the last, non-permissive input by a hard turn repairs the chain
    assert in_induced_safe_set(b, np.concatenate([s, np.zeros(k), [15.0]]))
    # with a tolerance as large as the violation it passes
    violation = -b.psi(2, x1, [0.0])
    assert violation > 0
    assert in_induced_safe_set(b, chain_bad, tol=violation + 1e-12)


def test_in_induced_safe_set_bad_length_raises(unicycle_system):
    sys2 = DiscreteSystem(lambda x, u: [x[0] + u[0], x[1] + u[1]], 2, 2)
    from delayshield import HighOrderCBF

    b2 = HighOrderCBF(sys2, lambda x: x[0] + x[1], [0.5])
    with pytest.raises(InvalidInputError, match="x_tau"):
        in_induced_safe_set(b2, [0.0, 0.0, 1.0])  # 2 + 1 is not 2 + tau * 2
    with pytest.raises(InvalidInputError, match="x_tau"):
        in_induced_safe_set(b2, [0.0])
    assert in_induced_safe_set(b2, [1.0, 1.0, 0.0, 0.0])


# --------------------------------------------------------------------------- Prop. 2
@pytest.fixture(scope="module")
def unicycle_shield(unicycle_barrier):
    return Shield(unicycle_barrier)


@st.composite
def plant_states(draw):
    """Unicycle states outside radius 1.05: anywhere in [-6, 6]^2, or close to the disc and
    heading roughly at it (where the shield actually has to act)."""
    if draw(st.booleans()):
        px, py = draw(st.floats(-6.0, 6.0)), draw(st.floats(-6.0, 6.0))
        assume(px**2 + py**2 > 1.05**2)
        theta = draw(st.floats(-np.pi, np.pi))
    else:
        r, ang = draw(st.floats(1.05, 1.6)), draw(st.floats(-np.pi, np.pi))
        px, py = r * np.cos(ang), r * np.sin(ang)
        heading = ang + np.pi + draw(st.floats(-np.pi / 2, np.pi / 2))
        theta = (heading + np.pi) % (2 * np.pi) - np.pi
    return np.array([px, py, theta])


def _check_prop2(system, barrier, shield, x, tau, candidates):
    """Build [x, v] in C_hat_tau with shielded inputs, apply a shielded u, check eq. 17.

    Returns None when the precondition fails, else whether any input was modified.
    """
    if not barrier.in_safe_set(x):
        return None
    aug = augment(system, tau)
    z, chain, modified = x, [], False
    try:
        for k in range(tau):
            res = shield.filter(z, [candidates[k]])
            modified |= res.modified
            chain.append(float(res.u[0]))
            z = system.step(z, res.u)
        x_tau = aug.join(x, chain)
        if not in_induced_safe_set(barrier, x_tau):
            return None
        np.testing.assert_allclose(z, Predictor(system, tau).predict(x, chain), atol=1e-12)
        # any permissive u at the predicted state x^tau ...
        result = shield.filter(z, [candidates[tau]])
    except ShieldInfeasible:
        return None
    modified |= result.modified
    assert result.certified
    assert barrier.is_permissive(z, result.u)
    # ... keeps the augmented state in C_hat_tau (eq. 17)
    x_tau_next = aug.step(x_tau, result.u)
    assert in_induced_safe_set(barrier, x_tau_next, tol=1e-9), (x, chain, result.u)
    # the plant state moved one step with v_1, and u entered the buffer last
    np.testing.assert_allclose(x_tau_next[:3], system.step(x, [chain[0]]), atol=1e-14)
    assert x_tau_next[-1] == result.u[0]
    return modified


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
@given(
    x=plant_states(),
    tau=st.integers(1, 3),
    candidates=st.lists(st.floats(-60.0, 60.0), min_size=4, max_size=4),
)
def test_prop2_invariance_of_induced_safe_set(
    unicycle_system, unicycle_barrier, unicycle_shield, x, tau, candidates
):
    outcome = _check_prop2(unicycle_system, unicycle_barrier, unicycle_shield, x, tau, candidates)
    assume(outcome is not None)


def test_prop2_is_exercised_where_the_shield_acts(
    unicycle_system, unicycle_barrier, unicycle_shield
):
    """The same property on seeded near-obstacle states; many chains need the shield."""
    rng = np.random.default_rng(23)
    checked = modified = 0
    for _ in range(80):
        r, ang = rng.uniform(1.05, 1.6), rng.uniform(-np.pi, np.pi)
        theta = ang + np.pi + rng.uniform(-np.pi / 2, np.pi / 2)
        x = np.array([r * np.cos(ang), r * np.sin(ang), theta])
        tau = int(rng.integers(1, 4))
        outcome = _check_prop2(unicycle_system, unicycle_barrier, unicycle_shield, x, tau,
                               rng.uniform(-20.0, 20.0, size=4))
        if outcome is not None:
            checked += 1
            modified += outcome
    assert checked >= 50
    assert modified >= 10


def test_replace_overwrites_a_buffered_input():
    """A causal predictor records the input actually applied in a slot (Predictor.replace)."""
    from delayshield import InvalidInputError, Predictor
    from delayshield.systems import unicycle

    p = Predictor(unicycle.make_system(), tau=2)
    p.reset([[1.0], [2.0]])
    p.replace(-1, [5.0])
    np.testing.assert_array_equal(p.buffer, [[1.0], [5.0]])
    p.replace(0, [3.0])
    np.testing.assert_array_equal(p.buffer, [[3.0], [5.0]])
    with pytest.raises(InvalidInputError, match="index"):
        p.replace(2, [0.0])
    with pytest.raises(InvalidInputError, match="tau = 0"):
        Predictor(unicycle.make_system(), tau=0).replace(-1, [0.0])
