"""Exogenous signals p(t) in models and barriers (issue #13, item 1).

The model of ``z = [x, p]`` built by ``DiscreteSystem.with_signal`` is checked against
closed forms (the paper's eq. 23-24 for a parked obstacle, the relative-coordinates
``psi_1`` for a moving one), and the shipped scenarios ``moving_obstacles`` and
``cruise_braking`` are run closed loop with every step certified.
"""

from __future__ import annotations

import functools
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from delayshield import (
    DiscreteSystem,
    ExogenousSignal,
    HighOrderCBF,
    InvalidInputError,
    SafeController,
    Shield,
    TracingError,
    native,
    simulate,
)
from delayshield.runtime import Fixed, Runtime, RuntimeConfig, SimulatedPlant, VirtualClock
from delayshield.systems import SCENARIOS, cruise_braking, moving_obstacles, unicycle

T = 0.05
needs_cc = pytest.mark.skipif(native.find_compiler() is None, reason="no C compiler")


def _unicycle_with_obstacles(n: int) -> DiscreteSystem:
    return moving_obstacles.make_system(n, T=T)


# --------------------------------------------------------------------------- signals
def test_constant_velocity_predicts_positions_linearly():
    sig = ExogenousSignal.constant_velocity(2, dt=0.1)
    assert sig.n_p == 4 and sig.kind == "constant_velocity"
    np.testing.assert_allclose(sig.predict([1.0, 2.0, 3.0, -4.0], steps=5),
                               [2.5, 0.0, 3.0, -4.0], atol=1e-12)


def test_constant_signal_holds_and_custom_is_traced_with_numpy():
    np.testing.assert_array_equal(ExogenousSignal.constant(3).predict([1.0, 2.0, 3.0], 7),
                                  [1.0, 2.0, 3.0])
    brake = ExogenousSignal.custom(lambda p: [np.maximum(p[0] - 0.5, 0.0)], 1)
    assert brake.predict([1.2], 1).tolist() == pytest.approx([0.7])
    assert brake.predict([1.2], 3).tolist() == [0.0]


def test_stack_keeps_each_predictor_and_labels():
    sig = ExogenousSignal.stack(ExogenousSignal.constant(1, name="limit"),
                                ExogenousSignal.constant_velocity(1, 0.5, name="lead"))
    assert sig.labels == ("limit[0]", "lead.q0", "lead.v0")
    np.testing.assert_allclose(sig.predict([7.0, 0.0, 2.0], 2), [7.0, 2.0, 2.0])


@pytest.mark.parametrize("make", [
    lambda: ExogenousSignal.constant(0),
    lambda: ExogenousSignal.constant_velocity(2, dt=0.0),
    lambda: ExogenousSignal.constant_velocity(2, dt=float("nan")),
    lambda: ExogenousSignal.constant(2, labels=["a"]),
    lambda: ExogenousSignal.stack(),
])
def test_malformed_signals_are_refused(make):
    with pytest.raises(InvalidInputError):
        make()


def test_a_predictor_of_the_wrong_size_is_a_tracing_error():
    with pytest.raises(TracingError, match="g\\(p\\) must return 2"):
        ExogenousSignal.custom(lambda p: [p[0]], 2)


def test_signals_pickle():
    sig = ExogenousSignal.constant_velocity(2, 0.1, name="o")
    back = pickle.loads(pickle.dumps(sig))
    assert back.labels == sig.labels
    np.testing.assert_array_equal(back.predict([1, 2, 3, 4], 3), sig.predict([1, 2, 3, 4], 3))


# --------------------------------------------------------------------------- model of z
def test_with_signal_builds_the_model_of_z_and_passes_p_to_f():
    lead = ExogenousSignal.constant_velocity(1, dt=0.1, name="lead")
    sys = DiscreteSystem.with_signal(
        lambda x, u, p: [x[0] + 0.1 * u[0], x[1] + 0.1 * (p[1] - x[0])], 2, 1, lead)
    assert (sys.n_x, sys.n_p, sys.n_plant, sys.signal is lead) == (4, 2, 2, True)
    z1 = sys.step([10.0, 30.0], [2.0], p=[5.0, 14.0])
    np.testing.assert_allclose(z1, [10.2, 30.4, 6.4, 14.0], atol=1e-12)
    np.testing.assert_array_equal(sys.step(sys.join_signal([10.0, 30.0], [5.0, 14.0]), [2.0]), z1)
    x, p = sys.split_signal(z1)
    np.testing.assert_array_equal(np.concatenate([x, p]), z1)


def test_forgetting_p_names_the_signal():
    sys = _unicycle_with_obstacles(1)
    with pytest.raises(InvalidInputError, match="pass p="):
        sys.step([0.0, 0.0, 0.0], [0.0])
    with pytest.raises(InvalidInputError, match="no exogenous signal"):
        unicycle.make_system().join_signal([0.0, 0.0, 0.0], [1.0])
    with pytest.raises(InvalidInputError, match="p must be finite"):
        sys.step([0.0, 0.0, 0.0], [0.0], p=[0.0, np.nan, 0.0, 0.0])


def test_a_parked_obstacle_reproduces_the_papers_closed_forms():
    """Velocity 0, centre at the origin, R = 1: eqs. 23-24 of the paper (V = 1)."""
    sys = _unicycle_with_obstacles(1)
    cbf = moving_obstacles.make_barriers(sys, (0.5, 0.5), radius=1.0)[0]
    assert cbf.relative_degree == 2
    rng = np.random.default_rng(3)
    for _ in range(20):
        s = rng.uniform([-3, -3, -np.pi], [3, 3, np.pi])
        u = rng.uniform(-30, 30)
        p = [0.0, 0.0, 0.0, 0.0]
        assert cbf.psi(1, s, p=p) == pytest.approx(unicycle.paper_psi1(s), abs=1e-12)
        if s[1] + T * np.sin(s[2]) >= 0:  # where the paper's arcsin phase is right
            assert cbf.psi(2, s, [u], p=p) == pytest.approx(unicycle.paper_psi2(s, u), abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-3, 3), min_size=3, max_size=3),
       st.lists(st.floats(-3, 3), min_size=2, max_size=2),
       st.lists(st.floats(-1, 1), min_size=2, max_size=2))
def test_psi1_of_a_moving_obstacle_is_the_relative_closed_form(s, c, v):
    """psi_1 = a1 w + (w' - w) with w = |q - c|^2 - R^2 and q', c' one step ahead."""
    cbf = _moving_barrier()
    q = np.array(s[:2])
    c, v = np.array(c), np.array(v)
    w = np.sum((q - c) ** 2) - 0.25
    q1 = q + T * np.array([np.cos(s[2]), np.sin(s[2])])
    w1 = np.sum((q1 - c - T * v) ** 2) - 0.25
    assert cbf.psi(1, s, p=[*c, *v]) == pytest.approx(0.5 * w + w1 - w, abs=1e-10)


@functools.cache
def _moving_barrier() -> HighOrderCBF:
    """One obstacle's barrier (R = 0.5), built once for the property test's examples."""
    return moving_obstacles.make_barriers(_unicycle_with_obstacles(1))[0]


def test_h_of_z_and_h_of_x_p_agree():
    sys = _unicycle_with_obstacles(1)
    two = HighOrderCBF(sys, lambda x, p: (x[0] - p[0]) ** 2 + (x[1] - p[1]) ** 2 - 0.25,
                       (0.5, 0.5))
    one = HighOrderCBF(sys, lambda z: (z[0] - z[3]) ** 2 + (z[1] - z[4]) ** 2 - 0.25,
                       (0.5, 0.5))
    z = [0.3, -1.0, 0.2, 1.0, 0.5, 0.1, -0.2]
    assert two.h(z) == one.h(z) == pytest.approx(0.7 ** 2 + 1.5 ** 2 - 0.25)
    assert two.psi(2, z, [3.0]) == pytest.approx(one.psi(2, z, [3.0]), abs=1e-13)
    assert two.h(z[:3], p=z[3:]) == two.h(z)


def test_a_barrier_with_a_default_argument_is_not_given_p():
    sys = _unicycle_with_obstacles(1)
    cbf = HighOrderCBF(sys, lambda z, r=0.5: (z[0] - z[3]) ** 2 + (z[1] - z[4]) ** 2 - r ** 2,
                       (0.5, 0.5))
    assert cbf.h([0.0] * 7) == pytest.approx(-0.25)


def test_relative_degree_counts_the_input_path_not_the_signal():
    """h depends on the signal directly (relative degree 0 in p), on u after r steps."""
    limit = ExogenousSignal.constant(1, name="limit")
    sys = DiscreteSystem.with_signal(lambda x, u: [x[0] + 0.1 * x[1], x[1] + 0.1 * u[0]],
                                     2, 1, limit)
    cbf = HighOrderCBF(sys, lambda x, p: p[0] - x[0], (0.3, 0.3))
    assert cbf.relative_degree == 2


# --------------------------------------------------------------------------- shield
def test_shield_filter_with_p_equals_filter_of_z():
    sys = _unicycle_with_obstacles(2)
    shield = Shield(moving_obstacles.make_barriers(sys))
    x, p = [-1.6, 0.05, 0.0], moving_obstacles.initial_signal(2) * 0 + [-1.0, 0.0, 0, 0,
                                                                          3.0, 1.0, 0, 0]
    a = shield.filter(x, [0.0], p=p)
    b = shield.filter(np.concatenate([x, p]), [0.0])
    assert a.modified and a.certified
    assert a.u.tolist() == b.u.tolist()
    assert shield.psi(x, a.u, p=p) >= -1e-9


@needs_cc
def test_the_compiled_filter_takes_p():
    sys = _unicycle_with_obstacles(2)
    shield = Shield(moving_obstacles.make_barriers(sys))
    fast = shield.compile()
    x, p = [-1.6, 0.05, 0.0], [-1.0, 0.0, 0.2, 0.1, 3.0, 1.0, 0.0, -0.3]
    a, b = fast.filter(x, [0.0], p=p), shield.filter(x, [0.0], p=p)
    assert a.certified and a.modified
    assert a.u == pytest.approx(b.u, abs=1e-9)


# --------------------------------------------------------------------------- closed loops
@pytest.mark.parametrize("backend", ["python", pytest.param("compiled", marks=needs_cc)])
@pytest.mark.parametrize("tau", [1, 3])
def test_moving_obstacles_closed_loop_is_certified_at_every_step(tau, backend):
    sc = SCENARIOS["moving_obstacles"](n_obstacles=3)
    ctrl = SafeController(sc.system, sc.barriers, sc.nominal, delay=tau, backend=backend)
    traj = simulate(sc.plant_system, ctrl, sc.x0, sc.steps, tau)
    assert traj.stop_reason == "completed"
    assert traj.certified.all() and traj.shield_active.sum() > 20
    assert traj.min_h >= -1e-9
    assert sc.task_met(traj.states)
    # the model is exact (constant-velocity obstacles): prediction = the state tau later
    np.testing.assert_allclose(traj.predicted_states[: -tau], traj.states[tau:-1], atol=1e-9)
    # every applied input is permissive at the true state it meets
    for k in range(len(traj.applied_inputs)):
        for b in sc.barriers:
            assert b.psi(2, traj.states[k], traj.applied_inputs[k]) >= -1e-9
    # unshielded, the nominal runs into the first obstacle
    free = simulate(sc.plant_system, _Unshielded(sc), sc.x0, sc.steps, 0)
    assert free.min_h < -0.2


class _Unshielded:
    def __init__(self, sc):
        self.sc = sc
        self.safety_value = lambda z: min(b.h(z) for b in sc.barriers)

    def reset(self, x0):
        return np.zeros((0, 1))

    def step(self, x):
        from delayshield import ControlStep

        u = np.asarray(self.sc.nominal(x), dtype=float)
        return ControlStep(u, u, np.asarray(x, dtype=float), False, False, 0.0)


def test_step_with_p_equals_step_with_z():
    sc = SCENARIOS["moving_obstacles"](n_obstacles=2)
    a = SafeController(sc.system, sc.barriers, sc.nominal, delay=2, backend="python")
    b = SafeController(sc.system, sc.barriers, sc.nominal, delay=2, backend="python")
    x, p = sc.system.split_signal(sc.x0)
    buffer = list(a.reset(x, p))
    np.testing.assert_array_equal(buffer, b.reset(sc.x0))
    z = sc.x0.copy()
    for _ in range(100):
        sa = a.step(z[:3], p=z[3:])
        sb = b.step(z)
        assert sa.u.tolist() == sb.u.tolist()
        buffer.append(sa.u)
        z = sc.system.step(z, buffer.pop(0))


def test_simulate_takes_the_true_signal_from_a_table_or_a_callable():
    sc = SCENARIOS["moving_obstacles"](n_obstacles=1)
    steps = 120
    p0 = sc.x0[3:]
    # the obstacle stops at t = 40 although the model predicts constant velocity
    table = np.array([p0 + np.array([0.0, min(t, 40) * T * p0[3], 0.0,
                                        0.0 if t < 40 else -p0[3]])
                      for t in range(steps + 1)])
    ctrl = SafeController(sc.system, sc.barriers, sc.nominal, delay=1, backend="python")
    tr = simulate(sc.system, ctrl, sc.x0[:3], steps, 1, signal=table)
    np.testing.assert_array_equal(tr.states[:, 3:], table)
    ctrl2 = SafeController(sc.system, sc.barriers, sc.nominal, delay=1, backend="python")
    tr2 = simulate(sc.system, ctrl2, sc.x0, steps, 1, signal=lambda t: table[t])
    np.testing.assert_array_equal(tr.states, tr2.states)
    with pytest.raises(InvalidInputError, match="shape"):
        simulate(sc.system, ctrl, sc.x0, steps, 1, signal=table[:10])
    with pytest.raises(InvalidInputError, match="exogenous signal"):
        simulate(unicycle.make_system(), ctrl, sc.x0, steps, 1, signal=table)


# --------------------------------------------------------------------------- braking lead
@pytest.mark.parametrize("tau", [0, 1, 3, 8])
def test_braking_lead_worst_case_predictor_is_safe_for_every_delay(tau):
    sc = cruise_braking.make_scenario(predictor="worst_case")
    ctrl = SafeController(sc.system, sc.barriers, sc.nominal, delay=tau, backend="python")
    tr = simulate(sc.plant_system, ctrl, sc.x0, sc.steps, tau)
    assert tr.stop_reason == "completed" and tr.certified.all()
    assert tr.min_h >= -1e-9
    assert sc.task_met(tr.states)
    # the lead really braked: 14 -> 4 m/s
    assert tr.states[0, 3] == 14.0 and tr.states[-1, 3] == pytest.approx(4.0)


def test_braking_lead_constant_velocity_predictor_fails_under_delay():
    """Exact until the lead brakes; then psi_1 misses T * 4 m/s^2 * T per step of delay
    (the time-headway rule h = D - 1.8 v)."""
    sc = cruise_braking.make_scenario(predictor="constant_velocity", barrier="headway")
    mins = []
    for tau in (0, 1, 3):
        ctrl = SafeController(sc.system, sc.barriers, sc.nominal, delay=tau, backend="python")
        tr = simulate(sc.plant_system, ctrl, sc.x0, sc.steps, tau)
        mins.append(tr.min_h)
    assert mins[0] >= -1e-9
    assert mins[1] == pytest.approx(-0.199, abs=0.01)
    assert mins[2] == pytest.approx(-0.716, abs=0.02)


def _stopping_lead(t0: float, b: float, steps: int) -> np.ndarray:
    """The lead at 14 m/s braking at ``b`` to a stop from ``t0`` on: rows (s_l, v_l)."""
    T = cruise_braking.T
    s, v, rows = 0.0, cruise_braking.V_LEAD, [(0.0, cruise_braking.V_LEAD)]
    for k in range(steps):
        nxt = max(v - T * b, 0.0) if k * T >= t0 else v
        s, v = s + T * v, nxt
        rows.append((s, v))
    return np.array(rows)


def test_braking_distance_barrier_has_full_braking_permissive_in_closed_form():
    """With a = -B and the worst-case lead, h(x+) - h(x) = t_r T B - T^2 B / 2 + T^2 b / 2
    (v_l >= T b), >= t_r T B - T^2 B / 2 otherwise: psi_1(x, -B) - alpha h(x) is that,
    at every state, so full braking is permissive on all of C."""
    sc = cruise_braking.make_scenario()
    (b,) = sc.barriers
    T, B, bl = cruise_braking.T, cruise_braking.BRAKE, cruise_braking.LEAD_BRAKE_MAX
    tr = cruise_braking.REACTION_TIME
    rng = np.random.default_rng(3)
    z = rng.uniform([0.0, 0.0, 0.0, 0.0], [30.0, 120.0, 500.0, 20.0], size=(400, 4))
    a = cruise_braking.ALPHAS[0]
    for zi in z:
        gain = b.psi(1, zi, [-B]) - a * b.h(zi)
        if zi[3] >= T * bl:
            assert gain == pytest.approx(tr * T * B - T**2 * B / 2 + T**2 * bl / 2, abs=1e-9)
        assert gain >= tr * T * B - T**2 * B / 2 - 1e-9


@pytest.mark.parametrize("tau", [1, 3, 8])
def test_braking_distance_barrier_never_lacks_a_permissive_input(tau):
    """Leads braking at 6 m/s^2 (the worst case) to a stop from t0 = 0, 1, 4 s, and the
    scenario's lead: every run completes, certified, the ego stops at least D_0 behind; the
    time-headway rule has no permissive input when the lead stops within the first second."""
    sc = cruise_braking.make_scenario()
    ctrl = SafeController(sc.system, sc.barriers, sc.nominal, delay=tau, backend="python")
    for t0 in (0.0, 1.0, 4.0):
        tr = simulate(sc.plant_system, ctrl, sc.x0, sc.steps, tau,
                      signal=_stopping_lead(t0, cruise_braking.LEAD_BRAKE_MAX, sc.steps))
        assert tr.stop_reason == "completed" and tr.certified.all()
        assert tr.min_h >= -1e-9
        assert tr.states[:, 1].min() >= cruise_braking.STANDSTILL - 1e-6
    old = cruise_braking.make_scenario(barrier="headway")
    ctrl = SafeController(old.system, old.barriers, old.nominal, delay=tau, backend="python")
    tr = simulate(old.plant_system, ctrl, old.x0, old.steps, tau,
                  signal=_stopping_lead(0.0, cruise_braking.LEAD_BRAKE_MAX, old.steps))
    assert tr.stop_reason == "no_permissive_input"


def test_check_passes_for_the_braking_distance_rule_and_catches_the_headway_rule(capsys):
    from delayshield.cli import main
    from delayshield.validity import check_barrier

    assert main(["check", "cruise_braking", "--samples", "300"]) == 0
    assert "check passed: yes" in capsys.readouterr().out
    old = cruise_braking.make_scenario(barrier="headway")
    region = ([0.0, 0.0, 0.0, 0.0], [25.0, 60.0, 300.0, 15.0])
    found = check_barrier(old.system, old.barriers[0], region, samples=400, grid_points=201)
    assert found.empty > 0                      # a fast ego close behind a stopping lead
    worst = found.worst_states[0]
    assert worst[0] - worst[3] > 5.0
    new = cruise_braking.make_scenario()
    assert check_barrier(new.system, new.barriers[0], region, samples=400,
                         grid_points=201).empty == 0


def test_unknown_predictor_is_refused():
    with pytest.raises(InvalidInputError, match="predictor"):
        cruise_braking.make_scenario(predictor="psychic")


# --------------------------------------------------------------------------- runtime
def test_runtime_measures_the_signal_and_certifies_every_release():
    sc = SCENARIOS["moving_obstacles"](n_obstacles=3)
    cfg = RuntimeConfig(period=T, shield_delay=1, nominal_delay=3, executor="simulated",
                        nominal_compute_time=Fixed(0.12))
    rt = Runtime(sc.system, sc.barriers, sc.nominal, cfg, clock=VirtualClock(),
                 backend="python")
    tel = rt.run(SimulatedPlant(sc.plant_system, sc.x0), sc.steps)
    summary = tel.summary()
    assert summary["safe"] and summary["uncertified_steps"] == 0
    assert summary["shield_active_steps"] > 10
    assert sc.task_met(tel.states)


def test_simulated_plant_takes_a_true_signal():
    sc = SCENARIOS["moving_obstacles"](n_obstacles=1)
    plant = SimulatedPlant(sc.system, sc.x0, signal=lambda k: [0.0, 0.0, 0.0, float(k)])
    plant.apply([0.0])
    plant.apply([0.0])
    assert plant.read_state()[3:].tolist() == [0.0, 0.0, 0.0, 2.0]
    with pytest.raises(InvalidInputError, match="signal"):
        SimulatedPlant(unicycle.make_system(), [0, 0, 0], signal=lambda k: [0.0])


def test_the_docs_snippet_shows_the_worst_case_predictor_keeping_the_gap(capsys):
    """docs/snippets/signals.py: the obstacle brakes; constant velocity is certified for its
    model but violates h, the worst-case predictor keeps h >= 0 (docs/signals.rst)."""
    import re
    import runpy
    from pathlib import Path

    runpy.run_path(str(Path(__file__).parents[1] / "docs" / "snippets" / "signals.py"))
    out = capsys.readouterr().out
    cv, wc = (float(v) for v in re.findall(r"min h = ([-+0-9.e]+)", out))
    assert cv == pytest.approx(-0.227, abs=0.002)
    assert wc >= -1e-9
    assert out.count("certified: True") == 3


@pytest.mark.parametrize("method", ["euler", "rk4", "exact_zoh_linear"])
def test_from_continuous_holds_the_signal_over_the_period(method):
    """dv/dt = a, dD/dt = v_l - v with p = (s_l, v_l) held: exact for this affine field."""
    lead = ExogenousSignal.constant_velocity(1, dt=0.1, name="lead")
    sys = DiscreteSystem.from_continuous(lambda x, u, p: [u[0], p[1] - x[0]], 2, 1, 0.1,
                                         method=method, signal=lead)
    assert (sys.n_x, sys.n_p) == (4, 2)
    z1 = sys.step([10.0, 30.0], [2.0], p=[5.0, 14.0])
    gap = 30.0 + 0.1 * (14.0 - 10.0) - (0.0 if method == "euler" else 0.5 * 2.0 * 0.1 ** 2)
    np.testing.assert_allclose(z1, [10.2, gap, 6.4, 14.0], atol=1e-12)


def test_a_signal_system_its_barriers_and_shield_pickle():
    import copy

    sc = SCENARIOS["moving_obstacles"](n_obstacles=2)
    shield = Shield(sc.barriers)
    back = pickle.loads(pickle.dumps(shield))
    twin = copy.deepcopy(shield)
    assert back.system.n_p == 8 and back.system.signal.labels == sc.system.signal.labels
    x, p = sc.x0[:3], sc.x0[3:]
    for other in (back, twin):
        for u in ([0.0], [20.0], [-35.0]):
            a, b = shield.filter(x, u, p=p), other.filter(x, u, p=p)
            assert a.u.tolist() == b.u.tolist() and a.psi == b.psi
    np.testing.assert_array_equal(back.system.step(x, [1.0], p=p), sc.system.step(x, [1.0], p=p))


class _CrossingEnv:
    """A plain Gymnasium env a user might have: the unicycle among crossing obstacles, the
    observation [x, y, theta, obstacle centres and velocities] (no delayshield inside)."""

    def __new__(cls):
        gym = pytest.importorskip("gymnasium")

        class CrossingEnv(gym.Env):
            metadata: dict = {"render_modes": []}  # noqa: RUF012

            def __init__(self):
                self.sc = SCENARIOS["moving_obstacles"](n_obstacles=3)
                n = self.sc.system.n_x
                self.observation_space = gym.spaces.Box(-np.inf, np.inf, (n,), np.float64)
                self.action_space = gym.spaces.Box(-60.0, 60.0, (1,), np.float64)

            def reset(self, *, seed=None, options=None):
                super().reset(seed=seed)
                self.z = self.sc.x0.copy()
                self.z[1] += self.np_random.uniform(-0.2, 0.2)
                return self.z.copy(), {}

            def step(self, action):
                self.z = self.sc.system.step(self.z, np.asarray(action, dtype=float))
                h = min(b.h(self.z) for b in self.sc.barriers)
                return self.z.copy(), 1.0 - min(abs(self.z[1]), 1.0), False, False, {
                    "cost": float(h < 0)}

        return CrossingEnv()


def test_a_users_gymnasium_env_with_moving_obstacles_is_shielded_through_the_signal():
    """The practitioner's complaint (highway-env): obstacles could not enter a barrier. With
    the signal in the model, ShieldWrapper(DelayedActionWrapper(env)) shields them."""
    dsg = pytest.importorskip("delayshield.gym")
    counts = {}
    for shielded in (False, True):
        env = _CrossingEnv()
        sc = env.sc
        wrapped = dsg.DelayedActionWrapper(env, 2)
        if shielded:  # the model with the env's action bounds
            model = moving_obstacles.make_system(3, max_turn_rate=60.0)
            wrapped = dsg.ShieldWrapper(wrapped, moving_obstacles.make_barriers(model),
                                        delay=2, system=model)
        obs, _ = wrapped.reset(seed=0)
        violations = 0
        for _ in range(sc.steps):
            obs, _, _, _, info = wrapped.step(np.clip(sc.nominal(obs), -60.0, 60.0))
            violations += info["cost"] > 0
            if shielded:
                assert info["certified"]
        counts[shielded] = violations
        if shielded:
            assert info["episode_violations"] == 0 and info["episode_interventions"] > 10
    assert counts[False] > 10 and counts[True] == 0


def test_a_robust_margin_for_the_signal_error_is_safe_at_every_delay():
    """The constant-velocity lead with the robust margin of its one-step error (the lead
    brakes at up to 4 m/s^2: the box w = (0, 0, 2 T^2, 4 T) on z = [v, D, s_l, v_l]) and the
    time-headway rule: the tube is exact (a linear model) and Delta_tau = sum_{i < tau}
    (T + a T i) 4 T, psi_1's gradient being (., a, 0, T): 0.04, 0.144, 0.544 at tau = 1, 3,
    8, all safe and feasible (the norm-based margin of before was infeasible at tau = 8)."""
    from delayshield.robust import robust_margin

    sc = cruise_braking.make_scenario(predictor="constant_velocity", barrier="headway")
    T = cruise_braking.T
    a = cruise_braking.ALPHAS[0]
    w = np.array([0.0, 0.0, 0.5 * cruise_braking.LEAD_BRAKE * T ** 2,
                  cruise_braking.LEAD_BRAKE * T])
    region = ([0.0, 0.0, 0.0, 0.0], [25.0, 80.0, 400.0, 15.0])
    for tau in (1, 3, 8):
        m = robust_margin(sc.system, sc.barriers[0], w, tau, region)
        assert m.required_psi == pytest.approx(sum((T + a * T * i) * w[3] for i in range(tau)),
                                        rel=1e-9)
        ctrl = SafeController(sc.system, sc.barriers, sc.nominal, delay=tau,
                              shield=Shield(sc.barriers, margin=m.delta), backend="python")
        tr = simulate(sc.plant_system, ctrl, sc.x0, sc.steps, tau)
        assert tr.stop_reason == "completed" and tr.min_h >= -1e-9



def test_moving_obstacles_needs_at_least_one():
    """Issue 18: ``n_obstacles=0`` failed with a message about ``stack``."""
    from delayshield.errors import InvalidInputError, InvalidTypeError

    with pytest.raises(InvalidInputError, match="n_obstacles must be a positive integer"):
        moving_obstacles.make_scenario(n_obstacles=0)
    with pytest.raises(InvalidTypeError, match=r"n_obstacles must be an integer, got 2\.5"):
        moving_obstacles.make_system(n_obstacles=2.5)


# ------------------------------------------------------------------ signals from outside
class _SplitPlant:
    """A robot whose driver measures the other agents on their own: ``read_state()`` is the
    plant's x, ``read_signal()`` the obstacles' p (issue #20.5)."""

    def __init__(self, system, z0):
        self.inner = SimulatedPlant(system, z0)
        self.n = system.n_plant

    def read_state(self):
        return self.inner.read_state()[: self.n]

    def read_signal(self):
        return self.inner.read_state()[self.n:]

    def apply(self, u):
        self.inner.apply(u)


def test_runtime_reads_the_signal_from_the_plant_on_its_own_with_the_same_run():
    from delayshield.runtime import SignalPlant, read_measured_state

    sc = SCENARIOS["moving_obstacles"](n_obstacles=2)
    cfg = RuntimeConfig(period=T, shield_delay=1, nominal_delay=2, executor="simulated",
                        nominal_compute_time=Fixed(0.07), fast_compute_time=Fixed(1e-4))
    runs = []
    for plant in (SimulatedPlant(sc.plant_system, sc.x0), _SplitPlant(sc.plant_system, sc.x0)):
        rt = Runtime(sc.system, sc.barriers, sc.nominal, cfg, clock=VirtualClock(),
                     backend="python")
        runs.append(rt.run(plant, 120))
    assert isinstance(_SplitPlant(sc.system, sc.x0), SignalPlant)
    np.testing.assert_array_equal(runs[0].states, runs[1].states)
    np.testing.assert_array_equal(runs[0].u_committed, runs[1].u_committed)
    assert runs[1].summary()["uncertified_steps"] == 0
    # a signal of the wrong size is refused with its name
    bad = _SplitPlant(sc.system, sc.x0)
    bad.read_signal = lambda: np.zeros(3)
    with pytest.raises(InvalidInputError, match="signal"):
        read_measured_state(bad, sc.system, "x(0)")


def test_gym_plant_and_shield_wrapper_take_the_signal_on_its_own():
    """The env reports the obstacles in ``info`` (its observation is the robot alone): the
    wrapper given ``signal="obstacles"`` sends exactly what it sends when the observation
    carries ``z = [x, p]``; a GymPlant given ``signal=`` runs the same runtime."""
    gym = pytest.importorskip("gymnasium")
    dsg = pytest.importorskip("delayshield.gym")
    from delayshield.runtime import GymPlant

    class RobotOnly(gym.Wrapper):
        def __init__(self, env):
            super().__init__(env)
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)

        def reset(self, **kw):
            z, info = self.env.reset(**kw)
            return z[:3], {**info, "obstacles": z[3:]}

        def step(self, action):
            z, r, term, trunc, info = self.env.step(action)
            return z[:3], r, term, trunc, {**info, "obstacles": z[3:]}

    model = moving_obstacles.make_system(3, max_turn_rate=60.0)
    sent = []
    for split in (False, True):
        env = _CrossingEnv()
        inner = RobotOnly(env) if split else env
        wrapped = dsg.ShieldWrapper(dsg.DelayedActionWrapper(inner, 2),
                                    moving_obstacles.make_barriers(model), delay=2,
                                    system=model, signal="obstacles" if split else None)
        obs, _ = wrapped.reset(seed=3)
        us = []
        for _ in range(60):
            obs, _, _, _, info = wrapped.step(np.clip(env.sc.nominal(obs), -60.0, 60.0))
            us.append(info["u"])
        sent.append(np.array(us))
    np.testing.assert_array_equal(sent[0], sent[1])
    with pytest.raises(InvalidInputError, match="exogenous signal"):
        dsg.ShieldWrapper(dsg.DelayedActionWrapper(_CrossingEnv(), 1),
                          unicycle.make_barrier(unicycle.make_system(max_turn_rate=60.0)),
                          delay=1, signal="obstacles")
    wrapped = dsg.ShieldWrapper(dsg.DelayedActionWrapper(RobotOnly(_CrossingEnv()), 1),
                                moving_obstacles.make_barriers(model), delay=1, system=model,
                                signal="nowhere")
    with pytest.raises(InvalidInputError, match="nowhere"):
        wrapped.reset(seed=0)

    sc = SCENARIOS["moving_obstacles"](n_obstacles=3)
    cfg = RuntimeConfig(period=T, nominal_delay=1, executor="simulated",
                        nominal_compute_time=Fixed(0.02), fast_compute_time=Fixed(1e-4))
    tels = []
    for plant in (GymPlant(_CrossingEnv(), seed=1),
                  GymPlant(_CrossingEnv(), state=lambda o, e: o[:3],
                           signal=lambda o, e: o[3:], seed=1)):
        rt = Runtime(sc.system, sc.barriers, sc.nominal, cfg, clock=VirtualClock(),
                     backend="python")
        tels.append(rt.run(plant, 40))
    np.testing.assert_array_equal(tels[0].states, tels[1].states)
