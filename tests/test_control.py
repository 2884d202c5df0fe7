"""python-control integration: from_control and to_statespace."""

import math

import numpy as np
import pytest

ct = pytest.importorskip("control")

import delayshield as ds  # noqa: E402
from delayshield.control import from_control, to_statespace  # noqa: E402
from delayshield.systems import unicycle  # noqa: E402

T = 0.05


def _update(t, x, u, params):
    v = params["V"]
    return np.array([x[0] + T * v * np.cos(x[2]), x[1] + T * v * np.sin(x[2]), x[2] + T * u[0]])


@pytest.fixture(scope="module")
def nl_unicycle():
    return ct.nlsys(_update, None, states=3, inputs=1, dt=T, params={"V": 1.0}, name="uni")


def test_nonlinear_iosystem_equals_eq22(nl_unicycle):
    system = from_control(nl_unicycle)
    assert (system.n_x, system.n_u, system.name) == (3, 1, "uni")
    paper = unicycle.make_system()
    rng = np.random.default_rng(0)
    for _ in range(50):
        x, u = rng.normal(size=3) * 3, rng.normal(size=1) * 20
        np.testing.assert_array_equal(system.step(x, u), paper.step(x, u))
        np.testing.assert_allclose(system.step(x, u), nl_unicycle.dynamics(0.0, x, u),
                                   rtol=0, atol=1e-15)
    # the barrier machinery works on the traced model: relative degree 2, as in the paper
    barrier = ds.HighOrderCBF(system, unicycle.h, alphas=[0.5, 0.5])
    assert barrier.relative_degree == 2


def test_params_override_and_bounds(nl_unicycle):
    fast = from_control(nl_unicycle, params={"V": 2.0}, input_bounds=(-10, 10), name="fast")
    np.testing.assert_allclose(fast.step([0.0, 0.0, 0.0], [0.0]), [2 * T, 0.0, 0.0], atol=1e-15)
    assert fast.name == "fast" and fast.upper_bounds.tolist() == [10.0]


def test_statespace_and_sampling_agree_with_exact_zoh():
    a = np.array([[0.0, 1.0], [-2.0, -0.3]])
    b = np.array([[0.0], [1.0]])
    dt = 0.1
    sampled = ct.sample_system(ct.ss(a, b, np.eye(2), 0), dt, method="zoh")
    via_control = from_control(sampled)
    exact = ds.DiscreteSystem.from_continuous(lambda x, u: a @ x + b @ u, 2, 1, dt,
                                              method="exact_zoh_linear")
    rng = np.random.default_rng(1)
    for _ in range(20):
        x, u = rng.normal(size=2), rng.normal(size=1)
        np.testing.assert_allclose(via_control.step(x, u), exact.step(x, u), rtol=0,
                                   atol=1e-14)
        np.testing.assert_allclose(via_control.step(x, u), sampled.A @ x + sampled.B @ u,
                                   rtol=0, atol=1e-15)


def test_statespace_with_unspecified_discrete_period():
    sys_ = ct.ss([[0.5]], [[1.0]], [[1.0]], 0, dt=True)
    assert from_control(sys_).step([2.0], [1.0]).tolist() == [2.0]


@pytest.mark.parametrize("dt", [0, None])
def test_continuous_time_systems_are_refused(dt):
    sys_ = ct.ss([[0.0]], [[1.0]], [[1.0]], 0, dt=dt)
    with pytest.raises(ds.InvalidInputError, match="discrete-time"):
        from_control(sys_)


def test_bad_arguments():
    with pytest.raises(ds.InvalidInputError, match="NonlinearIOSystem"):
        from_control(ct.tf([1], [1, 1], dt=0.1))
    with pytest.raises(ds.InvalidInputError, match="NonlinearIOSystem"):
        from_control("plant")
    with pytest.raises(ds.InvalidInputError, match="DiscreteSystem"):
        to_statespace("plant", [0.0], [0.0])
    system = ds.DiscreteSystem(lambda x, u: [x[0] + u[0]], 1, 1)
    for dt in (0, None, -1.0, "x", False, math.nan):
        with pytest.raises(ds.InvalidInputError, match="dt"):
            to_statespace(system, [0.0], [0.0], dt=dt)
    a = ct.nlsys(lambda t, x, u, p: np.array([x[0] + 0.1 * u[0]]), lambda t, x, u, p: x,
                 states=1, inputs=1, outputs=1, dt=0.1, name="a")
    b = ct.nlsys(lambda t, x, u, p: np.array([0.5 * x[0] + u[0]]), lambda t, x, u, p: x,
                 states=1, inputs=1, outputs=1, dt=0.1, name="b")
    with pytest.raises(ds.InvalidInputError, match="interconnected"):
        from_control(ct.series(a, b))
    traced_badly = ct.nlsys(lambda t, x, u, p: [math.cos(x[0]) + u[0]], None, states=1,
                            inputs=1, dt=0.1)
    with pytest.raises(ds.TracingError):
        from_control(traced_badly)


def test_to_statespace_is_the_exact_jacobian(nl_unicycle):
    system = from_control(nl_unicycle)
    x, u = np.array([1.0, -0.5, 0.3]), np.array([2.0])
    lin = to_statespace(system, x, u, dt=T)
    assert lin.dt == T
    expected_a = np.array([[1.0, 0.0, -T * math.sin(0.3)], [0.0, 1.0, T * math.cos(0.3)],
                           [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(lin.A, expected_a, rtol=0, atol=1e-16)
    np.testing.assert_allclose(lin.B, [[0.0], [0.0], [T]], rtol=0, atol=1e-16)
    # python-control's own (finite-difference) linearisation agrees to its accuracy
    fd = ct.linearize(nl_unicycle, x, u)
    np.testing.assert_allclose(fd.A, lin.A, atol=1e-6)


def test_dlqr_nominal_is_shielded():
    system = unicycle.make_system()
    lin = to_statespace(system, [0.0, 0.0, 0.0], [0.0], dt=T)
    idx = np.ix_([1, 2], [1, 2])
    gain, _, poles = ct.dlqr(lin.A[idx], lin.B[[1, 2], :], np.diag([10.0, 1.0]), [[0.05]])
    assert np.all(np.abs(poles) < 1)
    controller = ds.SafeController(system, unicycle.make_barrier(system),
                                   lambda x: -gain @ x[1:3], delay=2)
    traj = ds.simulate(system, controller, x0=unicycle.X0, steps=400, delay=2)
    assert traj.is_safe and traj.shield_active.sum() > 10
    assert abs(traj.states[-1, 1]) < 1e-3
