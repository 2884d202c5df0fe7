"""DiscreteSystem (paper, eq. 1) and its unicycle instance (eq. 22)."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from scipy.linalg import expm

from delayshield import DiscreteSystem, InvalidInputError, TracingError
from delayshield.systems import unicycle

T = unicycle.T


def _random_states(rng, k=50):
    xy = rng.uniform(-10.0, 10.0, size=(k, 2))
    theta = rng.uniform(-2 * np.pi, 2 * np.pi, size=(k, 1))
    return np.hstack([xy, theta])


def _unicycle_by_hand(s, u, dt=T, v=1.0):
    return np.array(
        [s[0] + dt * v * np.cos(s[2]), s[1] + dt * v * np.sin(s[2]), s[2] + dt * u]
    )


# --------------------------------------------------------------------------- step values
def test_unicycle_step_matches_eq22(unicycle_system):
    rng = np.random.default_rng(0)
    for s in _random_states(rng):
        u = rng.uniform(-50.0, 50.0)
        got = unicycle_system.step(s, [u])
        np.testing.assert_allclose(got, _unicycle_by_hand(s, u), rtol=0, atol=1e-13)
        assert got.shape == (3,)
        assert got.dtype == np.float64


def test_unicycle_step_known_value(unicycle_system):
    # (0, 0, 0) with u = 2: x moves by T, heading by T * u.
    np.testing.assert_allclose(unicycle_system.step([0.0, 0.0, 0.0], [2.0]), [0.05, 0.0, 0.1])
    # heading pi/2: the robot moves along +y
    got = unicycle_system.step([1.0, 2.0, np.pi / 2], 0.0)
    np.testing.assert_allclose(got, [1.0, 2.05, np.pi / 2], atol=1e-15)


def test_step_accepts_scalar_and_column_input(unicycle_system):
    s = np.array([0.3, -0.2, 0.7])
    a = unicycle_system.step(s, 1.5)
    b = unicycle_system.step(s.reshape(3, 1), np.array([[1.5]]))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(a, _unicycle_by_hand(s, 1.5), atol=1e-15)


def test_unicycle_with_other_period_and_speed():
    sys_ = unicycle.make_system(T=0.2, V=3.0)
    s = np.array([1.0, -1.0, 0.4])
    np.testing.assert_allclose(sys_.step(s, [-2.0]), _unicycle_by_hand(s, -2.0, 0.2, 3.0),
                               atol=1e-14)


# --------------------------------------------------------------------------- tracing
def _f_np(s, u):
    return [s[0] + T * np.cos(s[2]), s[1] + T * np.sin(s[2]), s[2] + T * u[0]]


def _f_ca(s, u):
    return [s[0] + T * ca.cos(s[2]), s[1] + T * ca.sin(s[2]), s[2] + T * u[0]]


def _f_np_array(s, u):
    return np.array([s[0] + T * np.cos(s[2]), s[1] + T * np.sin(s[2]), s[2] + T * u[0]])


def test_numpy_and_casadi_models_are_identical(unicycle_system):
    sys_np = DiscreteSystem(_f_np, n_x=3, n_u=1)
    sys_ca = DiscreteSystem(_f_ca, n_x=3, n_u=1)
    rng = np.random.default_rng(1)
    for s in _random_states(rng, 30):
        u = [rng.uniform(-20.0, 20.0)]
        a, b = sys_np.step(s, u), sys_ca.step(s, u)
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, unicycle_system.step(s, u))


def test_model_building_np_array_of_symbols():
    sys_arr = DiscreteSystem(_f_np_array, n_x=3, n_u=1)
    rng = np.random.default_rng(2)
    for s in _random_states(rng, 20):
        u = rng.uniform(-20.0, 20.0)
        np.testing.assert_allclose(sys_arr.step(s, [u]), _unicycle_by_hand(s, u), atol=1e-13)


def test_model_with_matrix_algebra():
    a = np.array([[1.0, 0.1], [0.0, 1.0]])
    b = np.array([0.0, 0.1])
    sys_lin = DiscreteSystem(lambda x, u: a @ x + b * u[0], n_x=2, n_u=1)
    np.testing.assert_allclose(sys_lin.step([1.0, 2.0], [3.0]), [1.2, 2.3], atol=1e-15)


def test_math_cos_model_raises_tracing_error():
    def f_math(s, u):
        return [s[0] + T * math.cos(s[2]), s[1] + T * math.sin(s[2]), s[2] + T * u[0]]

    with pytest.raises(TracingError):
        DiscreteSystem(f_math, n_x=3, n_u=1)


def test_python_if_on_state_raises_tracing_error():
    def f_if(s, u):
        if s[0] > 0:
            return [s[0], s[1] + u[0]]
        return [-s[0], s[1] + u[0]]

    with pytest.raises(TracingError):
        DiscreteSystem(f_if, n_x=2, n_u=1)


@pytest.mark.parametrize(
    "f",
    [
        lambda s, u: [s[0] + u[0], s[1]],  # too short
        lambda s, u: [s[0], s[1], s[2] + u[0], s[2]],  # too long
        lambda s, u: s[0] + u[0],  # a scalar
    ],
)
def test_wrong_output_length_raises(f):
    with pytest.raises(TracingError, match="3 value"):
        DiscreteSystem(f, n_x=3, n_u=1)


def test_casadi_function_model():
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 1)
    fun = ca.Function("f", [x, u], [ca.vertcat(*_f_ca(x, u))])
    sys_ = DiscreteSystem(fun, n_x=3, n_u=1)
    s = np.array([0.5, -2.0, 1.0])
    np.testing.assert_allclose(sys_.step(s, [3.0]), _unicycle_by_hand(s, 3.0), atol=1e-15)


def test_casadi_function_with_wrong_output_size_raises():
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 1)
    fun = ca.Function("f", [x, u], [x[:2] + u])
    with pytest.raises(InvalidInputError, match="3 values"):
        DiscreteSystem(fun, n_x=3, n_u=1)


def test_non_callable_model_raises():
    with pytest.raises(TracingError):
        DiscreteSystem("not a function", n_x=1, n_u=1)


@pytest.mark.parametrize("n_x, n_u", [(0, 1), (3, 0), (-1, 1), (2.0, 1), (3, True)])
def test_bad_dimensions_raise(n_x, n_u):
    with pytest.raises(InvalidInputError):
        DiscreteSystem(lambda x, u: [x[0] + u[0]], n_x=n_x, n_u=n_u)


# --------------------------------------------------------------------------- step validation
@pytest.mark.parametrize(
    "x, u, name",
    [
        ([1.0, 2.0], [0.0], "x"),
        ([1.0, 2.0, 3.0, 4.0], [0.0], "x"),
        ([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]], [0.0], "x"),
        ([1.0, np.nan, 0.0], [0.0], "x"),
        ([1.0, 2.0, np.inf], [0.0], "x"),
        ([1.0, 2.0, -np.inf], [0.0], "x"),
        (["a", "b", "c"], [0.0], "x"),
        ([1.0, 2.0, 3.0], [0.0, 1.0], "u"),
        ([1.0, 2.0, 3.0], [], "u"),
        ([1.0, 2.0, 3.0], [np.nan], "u"),
        ([1.0, 2.0, 3.0], np.inf, "u"),
        ([1.0, 2.0, 3.0], "fast", "u"),
    ],
)
def test_step_rejects_bad_arguments(unicycle_system, x, u, name):
    with pytest.raises(InvalidInputError, match=rf"^{name}\b") as info:
        unicycle_system.step(x, u)
    assert isinstance(info.value, ValueError)


# --------------------------------------------------------------------------- input bounds
def test_input_bounds_scalars_are_broadcast():
    sys_ = DiscreteSystem(lambda x, u: [x[0] + u[0], x[1] + u[1]], 2, 2, input_bounds=(-2, 3))
    lb, ub = sys_.input_bounds
    np.testing.assert_array_equal(lb, [-2.0, -2.0])
    np.testing.assert_array_equal(ub, [3.0, 3.0])
    assert sys_.has_input_bounds
    np.testing.assert_array_equal(sys_.clip([-5.0, 1.0]), [-2.0, 1.0])
    np.testing.assert_array_equal(sys_.clip([10.0, -1.5]), [3.0, -1.5])


def test_input_bounds_per_component_and_unbounded():
    sys_ = DiscreteSystem(
        lambda x, u: [x[0] + u[0], x[1] + u[1]], 2, 2, input_bounds=([-1, -np.inf], [1, np.inf])
    )
    lb, ub = sys_.input_bounds
    np.testing.assert_array_equal(lb, [-1.0, -np.inf])
    np.testing.assert_array_equal(ub, [1.0, np.inf])
    np.testing.assert_array_equal(sys_.clip([5.0, -1e9]), [1.0, -1e9])
    # the returned bounds are copies
    lb[0] = 100.0
    assert sys_.lower_bounds[0] == -1.0


def test_no_bounds_by_default(unicycle_system):
    assert not unicycle_system.has_input_bounds
    lb, ub = unicycle_system.input_bounds
    assert np.all(np.isneginf(lb)) and np.all(np.isposinf(ub))


def test_equal_bounds_are_allowed():
    sys_ = DiscreteSystem(lambda x, u: [x[0] + u[0]], 1, 1, input_bounds=(0.5, 0.5))
    np.testing.assert_array_equal(sys_.clip([3.0]), [0.5])


@pytest.mark.parametrize(
    "bounds",
    [
        (2.0, 1.0),
        ([0.0, 3.0], [1.0, 2.0]),
        (np.nan, 1.0),
        (0.0, np.nan),
        (1.0, 2.0, 3.0),
        5.0,
    ],
)
def test_bad_input_bounds_raise(bounds):
    with pytest.raises(InvalidInputError, match="input_bounds"):
        DiscreteSystem(lambda x, u: [x[0] + u[0], x[1] + u[1]], 2, 2, input_bounds=bounds)


# --------------------------------------------------------------------------- from_continuous
def test_from_continuous_euler_equals_eq22(unicycle_system):
    euler = DiscreteSystem.from_continuous(
        lambda s, u: [np.cos(s[2]), np.sin(s[2]), u[0]], n_x=3, n_u=1, dt=T, method="euler"
    )
    rng = np.random.default_rng(3)
    for s in _random_states(rng, 100):
        u = [rng.uniform(-50.0, 50.0)]
        # bit for bit: x + T (V cos theta) with V = 1 is the same float as x + T V cos theta
        np.testing.assert_array_equal(euler.step(s, u), unicycle_system.step(s, u))
    # and symbolically the same expression graph evaluates identically along a trajectory
    s_e = s_p = unicycle.X0.copy()
    for _ in range(600):
        s_e = euler.step(s_e, unicycle.nominal(s_e))
        s_p = unicycle_system.step(s_p, unicycle.nominal(s_p))
    np.testing.assert_array_equal(s_e, s_p)


def _zoh(a, b, dt):
    n, m = b.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n] = a
    block[:n, n:] = b
    e = expm(block * dt)
    return e[:n, :n], e[:n, n:]


@pytest.mark.parametrize("dt", [0.005, 0.01, 0.02])
def test_from_continuous_rk4_matches_zoh_for_linear_system(dt):
    a = np.array([[0.0, 1.0, 0.0], [-2.0, -0.5, 1.0], [0.3, 0.0, -1.0]])
    b = np.array([[0.0, 0.2], [1.0, 0.0], [0.5, -1.0]])
    rk4 = DiscreteSystem.from_continuous(lambda x, u: a @ x + b @ u, n_x=3, n_u=2, dt=dt)
    ad, bd = _zoh(a, b, dt)
    rng = np.random.default_rng(4)
    worst = 0.0
    for _ in range(50):
        x, u = rng.normal(size=3) * 3, rng.normal(size=2) * 3
        worst = max(worst, float(np.max(np.abs(rk4.step(x, u) - (ad @ x + bd @ u)))))
    assert worst < 1e-8
    # Euler is only first order: it is clearly worse than RK4 here.
    euler = DiscreteSystem.from_continuous(lambda x, u: a @ x + b @ u, 3, 2, dt, method="euler")
    x, u = np.ones(3), np.ones(2)
    assert np.max(np.abs(euler.step(x, u) - (ad @ x + bd @ u))) > 1e-6


def test_from_continuous_keeps_bounds_and_name():
    sys_ = DiscreteSystem.from_continuous(
        lambda x, u: [u[0]], 1, 1, 0.1, input_bounds=(-1, 1), name="integrator"
    )
    assert sys_.name == "integrator"
    np.testing.assert_array_equal(sys_.upper_bounds, [1.0])
    np.testing.assert_allclose(sys_.step([1.0], [2.0]), [1.2], atol=1e-15)


@pytest.mark.parametrize("method", ["rk45", "Euler", "", None])
def test_from_continuous_bad_method_raises(method):
    with pytest.raises(InvalidInputError, match="method"):
        DiscreteSystem.from_continuous(lambda x, u: [u[0]], 1, 1, 0.1, method=method)


@pytest.mark.parametrize("dt", [0.0, -0.1, np.nan, np.inf])
def test_from_continuous_bad_dt_raises(dt):
    with pytest.raises(InvalidInputError, match="dt"):
        DiscreteSystem.from_continuous(lambda x, u: [u[0]], 1, 1, dt)


def test_from_continuous_rk4_is_classical_runge_kutta():
    """CasADi's ``rk`` integrator is the textbook RK4 step (checked against a hand-written one)."""
    dt = 0.05

    def fc(s, u):
        return np.array([np.cos(s[2]), np.sin(s[2]), u[0] - 0.1 * s[2]])

    rk4 = DiscreteSystem.from_continuous(fc, 3, 1, dt=dt, method="rk4")
    rng = np.random.default_rng(5)
    for _ in range(50):
        s, u = rng.normal(size=3), rng.normal(size=1)
        k1 = fc(s, u)
        k2 = fc(s + dt / 2 * k1, u)
        k3 = fc(s + dt / 2 * k2, u)
        k4 = fc(s + dt * k3, u)
        np.testing.assert_allclose(rk4.step(s, u), s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4),
                                   rtol=0, atol=1e-15)


def test_from_continuous_substeps_converge_to_exact_zoh():
    a = np.array([[0.0, 1.0], [-4.0, -0.4]])
    b = np.array([[0.0], [1.0]])
    exact = DiscreteSystem.from_continuous(lambda x, u: a @ x + b @ u, 2, 1, 0.2,
                                           method="exact_zoh_linear")
    x, u = np.array([1.0, -0.5]), np.array([0.7])
    errors = []
    for n in (1, 2, 4, 8):
        euler = DiscreteSystem.from_continuous(lambda x, u: a @ x + b @ u, 2, 1, 0.2,
                                               method="euler", substeps=n)
        errors.append(float(np.max(np.abs(euler.step(x, u) - exact.step(x, u)))))
    # first order: halving the step roughly halves the error
    assert all(0.4 < errors[k + 1] / errors[k] < 0.6 for k in range(3))
    rk = DiscreteSystem.from_continuous(lambda x, u: a @ x + b @ u, 2, 1, 0.2, substeps=10)
    assert np.max(np.abs(rk.step(x, u) - exact.step(x, u))) < 1e-8


def test_exact_zoh_double_integrator_closed_form():
    dt = 0.1
    sys_ = DiscreteSystem.from_continuous(lambda x, u: [x[1], u[0]], 2, 1, dt,
                                          method="exact_zoh_linear")
    rng = np.random.default_rng(6)
    for _ in range(20):
        x, u = rng.normal(size=2), rng.normal(size=1)
        expected = [x[0] + dt * x[1] + dt**2 / 2 * u[0], x[1] + dt * u[0]]
        np.testing.assert_allclose(sys_.step(x, u), expected, rtol=0, atol=1e-15)


@pytest.mark.parametrize("dt", [0.01, 0.3])
def test_exact_zoh_matches_matrix_exponential_with_affine_term(dt):
    a = np.array([[0.0, 1.0, 0.0], [-2.0, -0.5, 1.0], [0.3, 0.0, -1.0]])
    b = np.array([[0.0, 0.2], [1.0, 0.0], [0.5, -1.0]])
    c = np.array([0.1, -9.81, 0.0])
    sys_ = DiscreteSystem.from_continuous(lambda x, u: a @ x + b @ u + c, 3, 2, dt,
                                          method="exact_zoh_linear")
    ad, bd = _zoh(a, b, dt)
    # the affine term enters like a constant input: c_d = (int_0^dt e^{A s} ds) c
    _, cd = _zoh(a, c.reshape(3, 1), dt)
    rng = np.random.default_rng(7)
    for _ in range(20):
        x, u = rng.normal(size=3), rng.normal(size=2)
        np.testing.assert_allclose(sys_.step(x, u), ad @ x + bd @ u + cd[:, 0],
                                   rtol=1e-13, atol=1e-13)


def test_exact_zoh_rejects_nonlinear_model():
    with pytest.raises(InvalidInputError, match="affine"):
        DiscreteSystem.from_continuous(lambda s, u: [np.cos(s[1]), u[0]], 2, 1, 0.1,
                                       method="exact_zoh_linear")
    with pytest.raises(InvalidInputError, match="affine"):
        DiscreteSystem.from_continuous(lambda s, u: [s[1] * u[0], u[0]], 2, 1, 0.1,
                                       method="exact_zoh_linear")
    # piecewise-constant terms have a zero Jacobian but are not affine either
    for fc in (lambda s, u: [ca.if_else(s[0] > 0, 0.1, -0.1) + u[0]],
               lambda s, u: [np.sign(s[0]) + u[0]], lambda s, u: [np.floor(s[0]) + u[0]]):
        with pytest.raises(InvalidInputError, match="affine"):
            DiscreteSystem.from_continuous(fc, 1, 1, 0.1, method="exact_zoh_linear")


@pytest.mark.parametrize("substeps", [0, -1, 1.5, True])
def test_from_continuous_bad_substeps_raise(substeps):
    with pytest.raises(InvalidInputError, match="substeps"):
        DiscreteSystem.from_continuous(lambda x, u: [u[0]], 1, 1, 0.1, substeps=substeps)


# ------------------------------------------------------ one model per loop (issue 18, item 3)

def test_fingerprint_is_the_model_not_the_object():
    """Equal for the same f rebuilt, a pickled copy and a deep copy; different for another
    sampling period with the same dimensions, and for other input bounds."""
    import copy
    import pickle

    from delayshield.systems import unicycle

    a = unicycle.make_system()
    assert len(a.fingerprint) == 64 and a.fingerprint == a.fingerprint
    for same in (unicycle.make_system(), pickle.loads(pickle.dumps(a)), copy.deepcopy(a)):
        assert same.fingerprint == a.fingerprint and a.same_model(same)
    for other in (unicycle.make_system(T=0.1), unicycle.make_system(max_turn_rate=1.0)):
        assert other.fingerprint != a.fingerprint and not a.same_model(other)
    assert not a.same_model("unicycle")


def test_fingerprint_of_signal_and_augmented_systems():
    from delayshield import ExogenousSignal, augment
    from delayshield.systems import unicycle

    def build(dt):
        obstacle = ExogenousSignal.constant_velocity(2, dt=dt)
        return DiscreteSystem.with_signal(lambda x, u: [x[0] + dt * u[0], x[1]], 2, 1,
                                          obstacle)

    assert build(0.1).fingerprint == build(0.1).fingerprint
    assert build(0.1).fingerprint != build(0.2).fingerprint  # the signal model differs
    system = unicycle.make_system()
    assert augment(system, 2).fingerprint == augment(unicycle.make_system(), 2).fingerprint
    assert augment(system, 2).fingerprint != augment(system, 3).fingerprint


def test_require_same_model_says_what_differs():
    from delayshield.system import require_same_model
    from delayshield.systems import double_integrator, unicycle

    system = unicycle.make_system()
    with pytest.raises(InvalidInputError, match="different f"):
        require_same_model(system, unicycle.make_system(T=0.1), "barrier 'b'")
    with pytest.raises(InvalidInputError, match="input bounds"):
        require_same_model(system, unicycle.make_system(max_turn_rate=2.0), "barrier 'b'")
    with pytest.raises(InvalidInputError, match="dimensions"):
        require_same_model(system, double_integrator.make_system(), "barrier 'b'")
