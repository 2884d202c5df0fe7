"""The two-stage runtime on the virtual clock: certification, causality, timing faults.

Every test runs on :class:`~delayshield.runtime.VirtualClock` with simulated compute times,
so the runs are deterministic; the real clock has one short smoke test at the end.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from delayshield import SafeController, Shield, simulate
from delayshield.errors import (
    DegradedRunWarning,
    InvalidInputError,
    ShieldInfeasible,
    UnsafeInitialStateError,
)
from delayshield.runtime import (
    ActuatorBuffer,
    Fixed,
    GymPlant,
    LogNormal,
    Never,
    Overrunning,
    Pareto,
    RealClock,
    Runtime,
    RuntimeConfig,
    SimulatedPlant,
    Uniform,
    VirtualClock,
    parse_compute_time,
)
from delayshield.systems import unicycle

# the env's turn rate itself in float64 (the default is a normalised float32 Box)
PHYSICAL = {"action_space": "physical", "dtype": np.float64}

T = 0.05
STEPS = 600


def virtual(**kw):
    kw.setdefault("fast_compute_time", Fixed(0.0))
    return RuntimeConfig(period=T, executor="simulated", **kw)


def run(system, barrier, config, *, plant_system=None, steps=STEPS, x0=unicycle.X0,
        nominal=unicycle.nominal, **kw):
    rt = Runtime(system, barrier, nominal, config, **kw)
    return rt.run(SimulatedPlant(plant_system or system, x0), steps)


def assert_certified_at_true_states(tel, barrier, tol=1e-9):
    """Exact model: each committed input is permissive at the state the plant is really in
    when the input is applied, and every release is certified."""
    n = tel.steps
    assert tel.applied_certified.all()
    assert (tel.applied_source != "held").all()
    for k in range(n - tel.tau_s):
        j = k + tel.tau_s
        np.testing.assert_allclose(tel.x_predicted[k], tel.states[j], atol=1e-12)
        if tel.applied_source[j] == "committed":
            np.testing.assert_array_equal(tel.applied[j], tel.u_committed[k])
            psi = barrier.psi(barrier.relative_degree, tel.states[j], tel.applied[j])
            assert psi >= tel.margin - tol, (k, psi)


# ---------------------------------------------------------------------------- reference runs

@pytest.mark.parametrize("tau", [1, 2, 3])
def test_paper_mode_reproduces_the_paper_controller(unicycle_system, unicycle_barrier, tau):
    """tau_s = tau_h = tau, nominal inside the fast stage: the paper's loop, step for step."""
    cfg = RuntimeConfig.paper(T, tau, executor="simulated", nominal_compute_time=Fixed(0.0),
                              fast_compute_time=Fixed(0.0))
    tel = run(unicycle_system, unicycle_barrier, cfg)
    ref = simulate(unicycle_system, SafeController(unicycle_system, unicycle_barrier,
                                                   unicycle.nominal, delay=tau),
                   unicycle.X0, STEPS, tau)
    np.testing.assert_allclose(tel.states, ref.states, atol=1e-12)
    assert tel.summary()["shield_active_steps"] == int(np.sum(ref.shield_active)) == 56
    assert tel.tau_s == tel.tau_h == tau and (tel.proposal_source == "inline").all()


@pytest.mark.parametrize(("tau_h", "compute", "guess"), [
    (1, 0.04, False), (2, 0.09, False), (4, 0.19, True), (8, 0.39, True)])
def test_slow_nominal_every_commit_certified_at_the_true_state(
        unicycle_system, unicycle_barrier, tau_h, compute, guess):
    cfg = virtual(nominal_delay=tau_h, workers=tau_h, nominal_compute_time=Fixed(compute))
    tel = run(unicycle_system, unicycle_barrier, cfg,
              fallback=unicycle.nominal if guess else None)
    s = tel.summary()
    assert s["safe"] and s["uncertified_steps"] == 0 and s["deadline_misses"] == 0
    assert s["min_h"] >= 0.0 and s["shield_active_steps"] > 20  # it meets the obstacle
    # with a worker per period, a fresh proposal reaches every slot after the first tau_h
    assert s["fallback_steps"] == tau_h
    assert (tel.proposal_age[tau_h:] == 1 + tau_h).all()
    assert_certified_at_true_states(tel, unicycle_barrier)
    assert unicycle.make_scenario().task_met(tel.states)


def test_in_flight_inputs_unknown_degrade_performance_not_safety(
        unicycle_system, unicycle_barrier):
    """tau_h = 4 with the paper's high-gain H and no guess of the in-flight inputs (the
    slow stage's prediction holds the last committed input over them): the loop spins, it
    never completes the task, but it stays safe and certified."""
    cfg = virtual(nominal_delay=4, workers=4, nominal_compute_time=Fixed(0.19))
    tel = run(unicycle_system, unicycle_barrier, cfg)
    assert not unicycle.make_scenario().task_met(tel.states)
    assert tel.safe and tel.summary()["uncertified_steps"] == 0
    assert_certified_at_true_states(tel, unicycle_barrier)


def test_a_nominal_that_returns_plans(unicycle_system, unicycle_barrier):
    """One worker, tau_h = 3: each computation returns H along its model roll-out for the
    next 3 slots, so the plan's tail covers the slots between computations."""
    def planner(x):
        z, plan = x.copy(), []
        for _ in range(3):
            u = unicycle.nominal(z)
            plan.append(u)
            z = unicycle_system.step(z, u)
        return np.array(plan)

    cfg = virtual(nominal_delay=3, nominal_compute_time=Fixed(0.14))
    tel = run(unicycle_system, unicycle_barrier, cfg, nominal=planner)
    s = tel.summary()
    assert s["fallback_steps"] == 3  # only before the first plan arrives
    assert set(tel.proposal_source[3:]) == {"fresh", "plan"}
    assert np.sum(tel.proposal_source == "plan") == 2 * np.sum(tel.proposal_source == "fresh")
    assert s["safe"] and s["uncertified_steps"] == 0
    assert unicycle.make_scenario().task_met(tel.states)
    assert_certified_at_true_states(tel, unicycle_barrier)


def test_one_worker_slow_nominal_holds_between_proposals(unicycle_system, unicycle_barrier):
    cfg = virtual(nominal_delay=3, nominal_compute_time=Fixed(0.12))
    tel = run(unicycle_system, unicycle_barrier, cfg)
    s = tel.summary()
    # one computation per 3 instants (busy until its outcome is collected)
    assert s["nominal_computations"] == STEPS // 3
    assert s["fallback_steps"] == STEPS - (STEPS // 3 - 1)
    assert s["safe"] and s["uncertified_steps"] == 0
    assert_certified_at_true_states(tel, unicycle_barrier)


# ------------------------------------------------------------------------------ jitter, faults

@pytest.mark.parametrize("compute", [
    Uniform(0.01, 0.1),
    LogNormal(0.04, 0.6),
    Overrunning(Fixed(0.04), 0.2, Pareto(0.0, 0.05, 1.5)),
])
def test_jitter_and_overruns_stay_certified(unicycle_system, unicycle_barrier, compute):
    cfg = virtual(nominal_delay=1, workers=2, nominal_compute_time=compute, seed=7)
    tel = run(unicycle_system, unicycle_barrier, cfg)
    s = tel.summary()
    assert s["deadline_misses"] > 0 and s["fallback_steps"] > s["deadline_misses"] // 2
    assert s["safe"] and s["uncertified_steps"] == 0 and s["uncertified_commits"] == 0
    assert_certified_at_true_states(tel, unicycle_barrier)
    late = tel.nominal_status == "late"
    lat = tel.nominal_finished - tel.nominal_started
    # a proposal is late exactly when it finished after its slot's fast stage ran
    deadline = (tel.nominal_slot - tel.tau_s) * T
    np.testing.assert_array_equal(late, (tel.nominal_finished > deadline + 1e-12)
                                  & np.isfinite(lat))


def test_seeded_runs_are_reproducible(unicycle_system, unicycle_barrier):
    cfg = virtual(nominal_delay=1, nominal_compute_time=LogNormal(0.04, 0.8), seed=11)
    a = run(unicycle_system, unicycle_barrier, cfg, steps=200)
    b = run(unicycle_system, unicycle_barrier, cfg, steps=200)
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.nominal_finished, b.nominal_finished)


def test_nominal_that_never_answers(unicycle_system, unicycle_barrier):
    cfg = virtual(nominal_delay=2, nominal_compute_time=Never())
    tel = run(unicycle_system, unicycle_barrier, cfg, steps=300)
    s = tel.summary()
    assert s["nominal_computations"] == 1 and tel.nominal_status.tolist() == ["unfinished"]
    assert s["deadline_misses"] == 1 and s["fallback_steps"] == 300
    assert s["safe"] and s["uncertified_steps"] == 0
    assert_certified_at_true_states(tel, unicycle_barrier)


def test_nominal_never_answers_with_a_backup_policy(unicycle_system, unicycle_barrier):
    """The fast backup policy (here the paper's H itself) takes over."""
    cfg = virtual(nominal_delay=2, nominal_compute_time=Never())
    tel = run(unicycle_system, unicycle_barrier, cfg, fallback=unicycle.nominal)
    assert (tel.proposal_source == "backup_policy").all()
    assert tel.safe and unicycle.make_scenario().task_met(tel.states)


def test_nominal_that_raises_or_returns_garbage(unicycle_system, unicycle_barrier):
    calls = {"n": 0}

    def flaky(x):
        calls["n"] += 1
        if calls["n"] % 3 == 0:
            raise RuntimeError("solver diverged")
        if calls["n"] % 5 == 0:
            return np.array([np.nan])
        return unicycle.nominal(x)

    cfg = virtual(nominal_delay=1, workers=2, nominal_compute_time=Fixed(0.03))
    tel = run(unicycle_system, unicycle_barrier, cfg, nominal=flaky)
    s = tel.summary()
    assert s["nominal_failures"] > 100
    assert any("solver diverged" in e for e in s["nominal_errors"])
    assert any("finite" in e for e in s["nominal_errors"])
    assert s["safe"] and s["uncertified_steps"] == 0
    assert_certified_at_true_states(tel, unicycle_barrier)


# ------------------------------------------------------------------------ fast-stage overruns

def test_fast_stage_overruns_release_certified_backups(unicycle_system, unicycle_barrier):
    cfg = virtual(nominal_delay=1, nominal_compute_time=Fixed(0.04), backup_chain=3,
                  fast_compute_time=Overrunning(Fixed(1e-4), 0.15, Fixed(0.06)), seed=5)
    tel = run(unicycle_system, unicycle_barrier, cfg)
    s = tel.summary()
    assert s["fast_overruns"] > 40
    # every refused commit's slot released the backup chained for it, certified
    assert s["backup_releases"] == s["fast_overruns"] and s["held_releases"] == 0
    assert s["uncertified_steps"] == 0 and s["safe"]
    refused = np.flatnonzero(tel.fast_overrun) + tel.tau_s
    refused = refused[refused < tel.steps]
    assert (tel.applied_source[refused] == "backup").all()
    assert tel.applied_certified[refused].all()
    for j in refused:  # the backup is permissive at the state it is applied in
        assert unicycle_barrier.psi(2, tel.states[j], tel.applied[j]) >= -1e-9


def test_fast_stage_overruns_without_a_chain_are_flagged(unicycle_system, unicycle_barrier):
    cfg = virtual(nominal_delay=1, nominal_compute_time=Fixed(0.04), backup_chain=0,
                  fast_compute_time=Overrunning(Fixed(1e-4), 0.1, Fixed(0.06)), seed=5)
    tel = run(unicycle_system, unicycle_barrier, cfg)
    s = tel.summary()
    assert s["fast_overruns"] > 20 and s["backup_releases"] == 0
    assert s["held_releases"] == s["fast_overruns"] == s["uncertified_steps"]
    held = tel.applied_source == "held"
    assert not tel.applied_certified[held].any()  # never reported as certified


def test_loop_that_falls_behind(unicycle_system, unicycle_barrier):
    """A fast stage slower than the period: every commit is late; Step 2's backups run out,
    then the actuator holds, flagged."""
    cfg = virtual(nominal_delay=1, nominal_compute_time=Fixed(0.04), backup_chain=2,
                  fast_compute_time=Fixed(0.07))
    tel = run(unicycle_system, unicycle_barrier, cfg, steps=50)
    assert tel.fast_overrun.all()
    assert tel.applied_source[:1].tolist() == ["initial"]
    assert tel.applied_source[1:3].tolist() == ["backup", "backup"]
    assert (tel.applied_source[3:] == "held").all() and tel.summary()["uncertified_steps"] == 47
    assert tel.lateness[-1] == pytest.approx(49 * 0.02)


# ---------------------------------------------------------------------------- infeasibility

def _bounded():
    system = unicycle.make_system(max_turn_rate=1.0)
    return system, unicycle.make_barrier(system)


def test_infeasible_shield_raises():
    system, barrier = _bounded()
    cfg = virtual(nominal_compute_time=Fixed(0.04))
    with pytest.raises(ShieldInfeasible) as info:
        run(system, barrier, cfg, x0=[-2.0, 0.0, 0.0], steps=100)
    tel = info.value.telemetry  # the run up to the infeasible instant
    assert tel.stop_reason == "infeasible" and 0 < tel.steps < 100
    assert tel.states.shape == (tel.steps + 1, 3) and tel.certified.all()


def test_infeasible_best_effort_is_flagged():
    system, barrier = _bounded()
    cfg = virtual(nominal_compute_time=Fixed(0.04))
    tel = run(system, barrier, cfg, x0=[-2.0, 0.0, 0.0], steps=100,
              shield=Shield(barrier, on_infeasible="best_effort"))
    s = tel.summary()
    assert not s["safe"] and s["uncertified_commits"] > 0
    assert s["uncertified_steps"] == s["uncertified_commits"]
    bad = ~tel.certified
    assert (tel.psi[bad] < 0).all()  # flagged exactly where psi_r < margin


# ---------------------------------------------------------------------------------- Step 2

def test_step2_fills_the_first_slots(unicycle_system, unicycle_barrier):
    cfg = virtual(shield_delay=3, nominal_delay=2, workers=2, nominal_compute_time=Fixed(0.09))
    tel = run(unicycle_system, unicycle_barrier, cfg)
    assert tel.applied_source[:3].tolist() == ["initial"] * 3
    assert tel.safe and tel.summary()["uncertified_steps"] == 0
    assert_certified_at_true_states(tel, unicycle_barrier)
    # the initial inputs are chained-permissive: each is permissive at its true state
    for k in range(3):
        assert unicycle_barrier.psi(2, tel.states[k], tel.applied[k]) >= -1e-12


def test_unsafe_initial_state(unicycle_system, unicycle_barrier):
    with pytest.raises(UnsafeInitialStateError):
        run(unicycle_system, unicycle_barrier, virtual(nominal_compute_time=Fixed(0.01)),
            x0=[0.5, 0.0, 0.0], steps=5)


def test_the_runtime_recovers_from_outside_the_safe_set():
    """cbfpy's adaptive cruise control from h(z0) = -4.72 in the two-stage runtime
    (tau_s = 1, tau_h = 2): the fast stage's condition drives the state back,
    h(t) >= (1 - a)^t h(0) with a = 1 - exp(-T), every release certified, flagged as
    recovering until a measured state is in C_hat."""
    m, g, dt = 1650.0, 9.81, 0.1
    from delayshield import DiscreteSystem, HighOrderCBF, Linear

    def f(z, u):
        drag = 0.1 + 5.0 * z[0] + 0.25 * z[0] ** 2
        return [z[0] + dt * (u[0] - drag) / m, z[1], z[2] + dt * (z[1] - z[0])]

    system = DiscreteSystem(f, 3, 1, input_bounds=(-0.3 * m * g, 0.3 * m * g))
    a = Linear.from_rate(1.0, dt)
    barrier = HighOrderCBF(system, lambda z: z[2] - 1.8 * z[0] - (z[1] - z[0]) ** 2 /
                           (2 * 0.3 * g), [a])
    z0 = np.array([20.0, 14.0, 36.0 + 36.0 / (2 * 0.3 * 9.81) - 4.72])

    def nominal(z):
        return np.array([np.clip(m * (24.0 - z[0]), -0.3 * m * g, 0.3 * m * g)])

    cfg = RuntimeConfig(period=dt, executor="simulated", nominal_delay=2,
                        nominal_compute_time=Fixed(0.15), fast_compute_time=Fixed(0.0))
    rt = Runtime(system, barrier, nominal, cfg)
    with pytest.raises(UnsafeInitialStateError):
        rt.run(SimulatedPlant(system, z0), 10)
    tel = Runtime(system, barrier, nominal, cfg).run(SimulatedPlant(system, z0), 300,
                                                       on_unsafe_start="recover")
    assert tel.stop_reason == "completed" and tel.applied_certified.all()
    t = np.arange(tel.h.size)
    assert tel.h[0] == pytest.approx(-4.72)
    assert np.all(tel.h >= (1 - a.a) ** t * tel.h[0] - 1e-9)
    back = int(np.argmin(tel.recovering))
    assert back > 0 and tel.recovering[:back].all() and not tel.recovering[back:].any()
    assert np.all(tel.h[back:] >= -1e-9)
    with pytest.raises(InvalidInputError, match="on_unsafe_start"):
        rt.run(SimulatedPlant(system, z0), 10, on_unsafe_start="ignore")


# ---------------------------------------------------------------------------------- causality

def test_a_computation_sees_only_what_was_committed_when_it_started(
        unicycle_system, unicycle_barrier):
    """Change the nominal's m-th output: every computation that started before that output
    arrived gets exactly the same predicted state."""
    seen: dict[str, list[np.ndarray]] = {"a": [], "b": []}
    m = 40

    def nominal_for(key):
        def nominal(x):
            seen[key].append(x.copy())
            u = unicycle.nominal(x)
            return u + 3.0 if (key == "b" and len(seen[key]) == m) else u
        return nominal

    cfg = virtual(nominal_delay=3, workers=3, nominal_compute_time=Fixed(0.14))
    ta = run(unicycle_system, unicycle_barrier, cfg, nominal=nominal_for("a"), steps=120)
    run(unicycle_system, unicycle_barrier, cfg, nominal=nominal_for("b"), steps=120)
    # computation m - 1 (0-based) started at instant m - 1 and arrives at instant m - 1 + 3
    first_affected = m - 1 + 3
    assert ta.nominal_start_instant[m - 1] == m - 1
    starts = ta.nominal_start_instant
    for i, k in enumerate(starts):
        if k <= first_affected - 1:
            np.testing.assert_array_equal(seen["a"][i], seen["b"][i])
    assert not np.array_equal(seen["a"][first_affected + 1], seen["b"][first_affected + 1])


# ---------------------------------------------------------------------------- model mismatch

def test_mismatch_short_shield_horizon_beats_the_worst_case_delay(unicycle_system,
                                                                  unicycle_barrier):
    """Plant speed +10 %: the runtime predicts over tau_s = 1 step, the paper's controller
    set to the nominal's worst case over 5; the longer prediction errs more."""
    plant = unicycle.make_system(V=1.1)
    rt = run(unicycle_system, unicycle_barrier,
             virtual(nominal_delay=4, workers=4, nominal_compute_time=Fixed(0.19)),
             plant_system=plant, fallback=unicycle.nominal)
    paper = run(unicycle_system, unicycle_barrier,
                RuntimeConfig.paper(T, 5, executor="simulated",
                                    nominal_compute_time=Fixed(0.0),
                                    fast_compute_time=Fixed(0.0)), plant_system=plant)
    err_rt = np.abs(rt.x_predicted[:-1] - rt.states[1:-1]).max()
    err_paper = np.abs(paper.x_predicted[:-5] - paper.states[5:-1]).max()
    assert 0 < err_rt < err_paper / 3
    # both pass the obstacle (the comparison is not won by staying away)
    assert rt.summary()["shield_active_steps"] > 20 and paper.summary()["shield_active_steps"] > 20
    assert unicycle.make_scenario().task_met(rt.states)
    assert rt.summary()["min_h"] >= 0.0 > paper.summary()["min_h"]
    assert paper.summary()["min_h"] < 0  # the worst-case delay's long prediction violates
    assert rt.summary()["uncertified_steps"] == 0  # certified at the predicted states


def test_disturbed_plant(unicycle_system, unicycle_barrier):
    def push(k, x, u, rng):
        return rng.normal(0.0, 1e-3, 3)

    rt = Runtime(unicycle_system, unicycle_barrier, unicycle.nominal,
                 virtual(nominal_compute_time=Fixed(0.04)), shield=Shield(unicycle_barrier,
                                                                          margin=0.01))
    tel = rt.run(SimulatedPlant(unicycle_system, unicycle.X0, disturbance=push, seed=1), 600)
    assert tel.safe and tel.summary()["uncertified_steps"] == 0


# ---------------------------------------------------------------------- actuator, telemetry

def test_actuator_buffer_rules():
    buf = ActuatorBuffer(1)
    buf.load_initial([[0.1], [0.2]], certified=True, backups=[([0.3], True)])
    assert buf.planned(3).tolist() == [0.3]  # held from the backup of slot 2
    assert not buf.commit(2, [9.0], certified=True, at=1.0, deadline=0.5,
                          backups=[([9.0], True)])
    assert buf.planned(2).tolist() == [0.3]  # a refused commit and its chain are dropped
    assert buf.commit(3, [0.4], certified=True, at=0.0, deadline=0.5)
    with pytest.raises(InvalidInputError, match="already committed"):
        buf.commit(3, [0.5], certified=True, at=0.0, deadline=0.5)
    with pytest.raises(InvalidInputError, match="next"):
        buf.release(1)
    got = [buf.release(k) for k in range(5)]
    assert [r.source for r in got] == ["initial", "initial", "backup", "committed", "held"]
    assert [r.certified for r in got] == [True, True, True, True, False]
    with pytest.raises(InvalidInputError, match="already released"):
        buf.commit(2, [0.0], certified=True, at=0.0, deadline=1.0)
    with pytest.raises(InvalidInputError, match="finite"):
        buf.commit(9, [np.inf], certified=True, at=0.0, deadline=1.0)


def test_telemetry_exports(tmp_path, unicycle_system, unicycle_barrier):
    cfg = virtual(nominal_delay=1, nominal_compute_time=Overrunning(Fixed(0.04), 0.2,
                                                                     Fixed(0.05)), seed=2)
    tel = run(unicycle_system, unicycle_barrier, cfg, steps=100)
    data = json.loads(tel.to_json(tmp_path / "t.json").read_text())
    s = data["summary"]
    for key in ("steps", "safe", "min_h", "uncertified_steps", "deadline_misses",
                "fallback_steps", "fast_overruns", "shield_active_steps", "tau_h", "tau_s"):
        assert key in s
    for key in ("p50", "p99", "max"):
        assert s["nominal_latency"][key] > 0 and s["shield_latency"][key] > 0
    assert s["nominal_latency"]["max"] == pytest.approx(0.09)
    assert len(data["steps"]["psi"]) == 100 and len(data["steps"]["states"]) == 101
    assert data["nominal"]["status"].count("late") == s["deadline_misses"]
    rows = (tmp_path / "t.csv")
    tel.to_csv(rows)
    lines = rows.read_text().splitlines()
    assert len(lines) == 101 and lines[0].startswith("k,time,lateness,")
    assert "x_predicted_2" in lines[0]


def test_gym_plant():
    gym = pytest.importorskip("gymnasium")
    import delayshield.gym  # noqa: F401  (registers the envs)

    env = gym.make("delayshield/UnicycleObstacle-v0", **PHYSICAL)
    system = env.unwrapped.system
    barrier = env.unwrapped.barrier
    cfg = virtual(nominal_delay=1, nominal_compute_time=Fixed(0.04))
    tel = Runtime(system, barrier, unicycle.nominal, cfg).run(GymPlant(env, seed=0), 200)
    assert tel.steps == 200 and tel.safe
    plant_h = [info["h"] for info in GymPlant(env, seed=0).infos]
    assert plant_h[0] == pytest.approx(tel.h[0])


# -------------------------------------------------------------------------------- validation

@pytest.mark.parametrize("kw", [
    {"period": 0.0}, {"period": math.nan}, {"shield_delay": 0}, {"shield_delay": 1.5},
    {"shield_delay": True}, {"nominal_delay": 0}, {"backup_chain": -1}, {"workers": 0},
    {"mode": "fast"}, {"executor": "gpu"},
    {"executor": "thread", "nominal_compute_time": Fixed(0.01)},
])
def test_bad_config(kw):
    base = {"period": T, "executor": "simulated"}
    base.update(kw)
    with pytest.raises(InvalidInputError):
        RuntimeConfig(**base)


def test_clock_must_match_the_executor(unicycle_system, unicycle_barrier):
    with pytest.raises(InvalidInputError, match="virtual clock"):
        Runtime(unicycle_system, unicycle_barrier, unicycle.nominal,
                RuntimeConfig(period=T, executor="simulated"), clock=RealClock())
    with pytest.raises(InvalidInputError, match="virtual clock"):
        Runtime(unicycle_system, unicycle_barrier, unicycle.nominal,
                RuntimeConfig(period=T, executor="thread"), clock=VirtualClock())


@pytest.mark.parametrize(("text", "value"), [
    ("fixed:0.02", Fixed(0.02)), ("uniform:0.01,0.03", Uniform(0.01, 0.03)),
    ("lognormal:0.02,0.5", LogNormal(0.02, 0.5)), ("pareto:0.0,0.05,1.5", Pareto(0, 0.05, 1.5)),
    ("overrun:0.04,0.1,0.05", Overrunning(Fixed(0.04), 0.1, Fixed(0.05))), ("never", Never()),
])
def test_parse_compute_time(text, value):
    assert parse_compute_time(text) == value


@pytest.mark.parametrize("text", ["fixed:-1", "uniform:0.2,0.1", "weibull:1", "fixed:",
                                  "overrun:0.1,2,0.1", "pareto:0,1,0"])
def test_parse_compute_time_refuses(text):
    with pytest.raises(InvalidInputError):
        parse_compute_time(text)


# ------------------------------------------------------------------------- real clock (smoke)

def test_real_clock_thread_executor_smoke(unicycle_system, unicycle_barrier):
    """A short real-time run: no timing asserts, only safety and complete telemetry."""
    cfg = RuntimeConfig(period=0.02, nominal_delay=2, executor="thread")
    tel = Runtime(unicycle_system, unicycle_barrier, unicycle.nominal, cfg).run(
        SimulatedPlant(unicycle_system, unicycle.X0), 30)
    s = tel.summary()
    assert tel.steps == 30 and s["clock"] == "real" and s["safe"]
    # invariants only: how many computations finish and whether a commit is late depends
    # on the machine's load
    assert s["nominal_computations"] >= 1  # one starts at instant 0
    assert s["nominal_latency"]["count"] == np.isfinite(tel.nominal_finished).sum()
    assert np.isfinite(tel.fast_latency).all() and (tel.lateness >= 0).all()
    assert s["uncertified_steps"] == s["held_releases"]
    assert (tel.applied_certified == (tel.applied_source != "held")).all()


def test_real_clock_mpc_nominal_in_a_process():
    """The shipped IPOPT MPC as the slow stage, in a worker process, T = 50 ms, 40 steps
    from a state close enough to the disc for the shield to act. No timing asserts."""
    from delayshield.systems.mpc import UnicycleMPC

    system = unicycle.make_system()
    barrier = unicycle.make_barrier(system)
    cfg = RuntimeConfig(period=0.05, nominal_delay=2, executor="process")
    tel = Runtime(system, barrier, UnicycleMPC(horizon=20), cfg).run(
        SimulatedPlant(system, [-2.2, 0.15, 0.0]), 40)
    s = tel.summary()
    assert tel.steps == 40 and s["clock"] == "real" and s["executor"] == "process"
    assert s["safe"]
    assert s["uncertified_steps"] == s["held_releases"]  # 0 unless the machine stalls
    # invariants only (how many IPOPT solves finish in 2 s depends on the machine's load)
    assert s["nominal_failures"] == 0 and s["nominal_computations"] >= 1
    assert s["warmup_time"] > 0  # the worker solved once before instant 0
    finished = np.isfinite(tel.nominal_finished)
    assert finished.sum() == s["nominal_latency"]["count"]
    assert set(tel.proposal_source) <= {"fresh", "held", "plan"}
    for name in ("lateness", "fast_latency", "psi", "h"):
        assert np.isfinite(getattr(tel, name)).all()
    # what the actuator applied is certified, or flagged (a fast-stage overrun on a loaded
    # machine may exhaust the backup chain; then the held value is flagged uncertified)
    assert (tel.applied_certified == (tel.applied_source != "held")).all()
    for k in range(tel.steps - 1):
        np.testing.assert_allclose(tel.x_predicted[k], tel.states[k + 1], atol=1e-12)
        if tel.applied_certified[k + 1]:
            assert barrier.psi(2, tel.states[k + 1], tel.applied[k + 1]) >= -1e-9


def test_process_executor_sends_a_closure_by_value_and_refuses_what_cannot_pickle(
        unicycle_system, unicycle_barrier):
    """Issue 22: a lambda or closure nominal goes to the spawned workers by value
    (cloudpickle); a nominal holding a lock pickles in neither way and is refused."""
    import threading

    gain = 1.0
    rt = Runtime(unicycle_system, unicycle_barrier, lambda x: gain * unicycle.nominal(x),
                 RuntimeConfig(period=T, nominal_delay=2, executor="process"))
    tel = rt.run(SimulatedPlant(unicycle_system, unicycle.X0), 6)
    assert tel.steps == 6 and tel.summary()["nominal_failures"] == 0
    lock = threading.Lock()

    def locked(x):
        with lock:
            return unicycle.nominal(x)

    rt = Runtime(unicycle_system, unicycle_barrier, locked,
                 RuntimeConfig(period=T, executor="process"))
    with pytest.raises(InvalidInputError, match="cloudpickle"):
        rt.run(SimulatedPlant(unicycle_system, unicycle.X0), 5)


def test_process_executor_script_without_main_guard_fails_clearly(tmp_path):
    """Under 'spawn' a worker re-imports the script; without the main guard it would start
    the runtime again. The runtime reports it instead of restarting workers forever."""
    import subprocess
    import sys

    script = tmp_path / "noguard.py"
    script.write_text(
        "from delayshield.runtime import Runtime, RuntimeConfig, SimulatedPlant\n"
        "from delayshield.systems import unicycle\n"
        "system = unicycle.make_system()\n"
        "rt = Runtime(system, unicycle.make_barrier(system), unicycle.nominal,\n"
        "             RuntimeConfig(period=0.05, executor='process'))\n"
        "rt.run(SimulatedPlant(system, unicycle.X0), 5)\n")
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=240, cwd=tmp_path)
    assert proc.returncode != 0
    assert 'if __name__ == "__main__":' in proc.stderr


# ----------------------------------------------------------- nothing lost (issue 18, item 4)

class _FailingPlant(SimulatedPlant):
    """Raises ``error`` from ``apply`` (or, with ``nan``, measures NaN) at step ``at``."""

    def __init__(self, system, x0, at, error=None, nan=False):
        super().__init__(system, x0)
        self.at, self.error, self.nan = at, error, nan

    def read_state(self):
        x = super().read_state()
        if self.nan and self.k == self.at:
            x[0] = np.nan
        return x

    def apply(self, u):
        if self.error is not None and self.k == self.at:
            raise self.error
        super().apply(u)


def _quick(**kw):
    return virtual(nominal_delay=1, nominal_compute_time=Fixed(0.01), **kw)


def test_plant_raising_at_step_900_keeps_the_900_recorded_steps(unicycle_system,
                                                                 unicycle_barrier):
    """Issue 18: ``plant.apply`` raising at step 900 of 1000 lost all 900 recorded steps."""
    rt = Runtime(unicycle_system, unicycle_barrier, unicycle.nominal, _quick())
    plant = _FailingPlant(unicycle_system, unicycle.X0, 900, OSError("bus error"))
    with pytest.raises(OSError, match="bus error") as info:
        rt.run(plant, 1000)
    tel = info.value.telemetry
    assert tel.steps == 900 and tel.stop_reason == "plant_error"
    assert tel.stop_message == "OSError: bus error"
    # x(900) was measured before the failing apply: the record is whole up to it
    assert tel.states.shape == (901, 3) and np.isfinite(tel.states).all()
    np.testing.assert_array_equal(tel.states[-1], plant.read_state())
    assert tel.verdict().label == "aborted" and tel.summary()["verdict"] == "aborted"


def test_nan_measurement_stops_the_run_with_the_record(unicycle_system, unicycle_barrier):
    rt = Runtime(unicycle_system, unicycle_barrier, unicycle.nominal, _quick())
    with pytest.raises(InvalidInputError, match=r"plant state x\(37\)") as info:
        rt.run(_FailingPlant(unicycle_system, unicycle.X0, 37, nan=True), 100)
    tel = info.value.telemetry
    assert tel.steps == 37 and tel.stop_reason == "plant_error"
    assert np.isnan(tel.states[37]).all() and np.isfinite(tel.states[:37]).all()
    assert not tel.safe  # a state nobody measured is not claimed safe


def test_fallback_raising_stops_the_run_with_the_record(unicycle_system, unicycle_barrier):
    calls = {"n": 0}

    def fallback(x):
        calls["n"] += 1
        if calls["n"] > 60:
            raise ZeroDivisionError("fallback broke")
        return unicycle.nominal(x)

    cfg = virtual(nominal_delay=2, nominal_compute_time=Never(), backup_chain=0)
    rt = Runtime(unicycle_system, unicycle_barrier, unicycle.nominal, cfg, fallback=fallback)
    with pytest.raises(ZeroDivisionError) as info:
        rt.run(SimulatedPlant(unicycle_system, unicycle.X0), 200)
    tel = info.value.telemetry
    assert tel.stop_reason == "fallback_error" and 0 < tel.steps < 200
    assert (tel.proposal_source == "backup_policy").all()


def test_paper_mode_nominal_raising_stops_the_run_with_the_record(unicycle_system,
                                                                  unicycle_barrier):
    calls = {"n": 0}

    def nominal(x):
        calls["n"] += 1
        if calls["n"] == 50:
            raise RuntimeError("solver crashed")
        return unicycle.nominal(x)

    cfg = RuntimeConfig.paper(T, 2, executor="simulated", nominal_compute_time=Fixed(0.0),
                              fast_compute_time=Fixed(0.0))
    rt = Runtime(unicycle_system, unicycle_barrier, nominal, cfg)
    with pytest.raises(RuntimeError, match="solver crashed") as info:
        rt.run(SimulatedPlant(unicycle_system, unicycle.X0), 100)
    tel = info.value.telemetry
    # Step 2 called it once per initial slot and backup (tau_s + backup_chain = 3)
    assert tel.stop_reason == "nominal_error" and tel.steps == 50 - 3 - 1


def test_keyboard_interrupt_keeps_the_record(unicycle_system, unicycle_barrier):
    rt = Runtime(unicycle_system, unicycle_barrier, unicycle.nominal, _quick())
    with pytest.raises(KeyboardInterrupt) as info:
        rt.run(_FailingPlant(unicycle_system, unicycle.X0, 120, KeyboardInterrupt()), 300)
    tel = info.value.telemetry
    assert tel.steps == 120 and tel.stop_reason == "interrupted"
    assert tel.summary()["stop_message"] == "KeyboardInterrupt: "


def test_step2_nominal_raising_is_named(unicycle_system, unicycle_barrier):
    def broken(x):
        raise KeyError("weights")

    rt = Runtime(unicycle_system, unicycle_barrier, broken, _quick())
    with pytest.raises(InvalidInputError, match=r"Step 2: nominal\(x\) raised at .*KeyError"):
        rt.run(SimulatedPlant(unicycle_system, unicycle.X0), 10)


# ---------------------------------------------------------- nothing silent (issue 18, item 5)

def test_inline_nominal_that_never_returns_does_not_hang_the_run(unicycle_system,
                                                                 unicycle_barrier):
    """Issue 18: under the simulated executor a nominal that never returns hung the run. Its
    call is abandoned after nominal_time_limit, recorded failed, and not entered again while
    it is stuck; the loop goes on."""
    import threading

    release = threading.Event()
    calls = {"n": 0}

    def sticky(x):
        calls["n"] += 1
        if calls["n"] == 5:
            release.wait()  # "never" returns (until the test lets it go)
        return unicycle.nominal(x)

    cfg = virtual(nominal_delay=1, workers=1, nominal_compute_time=Fixed(0.01),
                  nominal_time_limit=0.5)
    rt = Runtime(unicycle_system, unicycle_barrier, sticky, cfg)
    try:
        tel = rt.run(SimulatedPlant(unicycle_system, unicycle.X0), 40)
    finally:
        release.set()
    assert tel.steps == 40 and tel.stop_reason == "completed"
    assert calls["n"] == 5  # never called again while the stuck call ran
    # calls 1-2: Step 2 (slot 0 and its backup); 3-4: the computations of instants 0, 1;
    # 5 (instant 2) sticks: it and every later one fail, the last is still unfinished
    assert tel.nominal_status[:2].tolist() == ["on_time"] * 2
    assert (tel.nominal_status[2:-1] == "failed").all()
    assert tel.nominal_status[-1] == "unfinished"
    assert "did not return within 0.5 s" in tel.nominal_errors[0]
    assert "has not returned yet" in tel.nominal_errors[1]
    assert tel.safe and tel.summary()["uncertified_steps"] == 0
    assert tel.verdict().degraded


def test_paper_mode_nominal_that_never_returns_does_not_hang_the_run(unicycle_system,
                                                                     unicycle_barrier):
    import threading

    release = threading.Event()
    calls = {"n": 0}

    def sticky(x):
        calls["n"] += 1
        if calls["n"] == 10:
            release.wait()
        return unicycle.nominal(x)

    cfg = RuntimeConfig.paper(T, 1, executor="simulated", nominal_compute_time=Fixed(0.0),
                              fast_compute_time=Fixed(0.0), nominal_time_limit=0.5)
    try:
        tel = Runtime(unicycle_system, unicycle_barrier, sticky, cfg).run(
            SimulatedPlant(unicycle_system, unicycle.X0), 30)
    finally:
        release.set()
    assert tel.steps == 30 and calls["n"] == 10
    # calls 1-2: Step 2; 3-9: instants 0-6; call 10 (instant 7) sticks, then held
    assert (tel.proposal_source[:7] == "inline").all()
    assert (tel.proposal_source[7:] == "held").all()
    assert "did not return" in tel.nominal_errors[0]


def test_thread_workers_are_warmed_up_on_the_first_state(unicycle_system, unicycle_barrier):
    """Issue 18: the first call of a nominal (a network's first inference: seconds) ran in
    the loop. It now runs before instant 0, on x(0), and its time is in the telemetry."""
    seen = []

    def nominal(x):
        seen.append(np.array(x))
        return unicycle.nominal(x)

    cfg = RuntimeConfig(period=0.02, nominal_delay=2, executor="thread")
    tel = Runtime(unicycle_system, unicycle_barrier, nominal, cfg, fallback=unicycle.nominal
                  ).run(SimulatedPlant(unicycle_system, unicycle.X0), 5)
    # with a fallback, Step 2 does not call the nominal: its first call is the warm-up on
    # x(0) (every computation is on a predicted state)
    np.testing.assert_array_equal(seen[0], unicycle.X0)
    assert tel.warmup_time >= 0 and tel.summary()["warmup_time"] == tel.warmup_time


def test_warmup_past_its_timeout_is_a_clear_error(unicycle_system, unicycle_barrier):
    import threading

    from delayshield.errors import NominalStageError

    release = threading.Event()

    def slow_first_call(x):
        release.wait()
        return unicycle.nominal(x)

    cfg = RuntimeConfig(period=0.02, executor="thread", warmup_timeout=0.05)
    rt = Runtime(unicycle_system, unicycle_barrier, slow_first_call, cfg,
                 fallback=unicycle.nominal)
    try:
        with pytest.raises(NominalStageError, match="warmup_timeout"):
            rt.run(SimulatedPlant(unicycle_system, unicycle.X0), 5)
    finally:
        release.set()


def test_spinning_unicycle_is_safe_but_flagged_degraded(unicycle_system, unicycle_barrier):
    """Issue 18: tau_h = 4 without a fallback, the heading reached -4.2e16 rad and the run
    said only "safe". It is safe (h depends on the position, and the unicycle circles
    clear of the disc), but the loop is unstable: the verdict says degraded, with the
    divergence as the reason, and the task is not met."""
    cfg = virtual(nominal_delay=4, workers=4, nominal_compute_time=Fixed(0.19))
    rt = Runtime(unicycle_system, unicycle_barrier, unicycle.nominal, cfg)
    with pytest.warns(ds_errors().DegradedRunWarning, match="diverged"):
        tel = rt.run(SimulatedPlant(unicycle_system, unicycle.X0), STEPS,
                     task=unicycle.make_scenario().task_met)
    v = tel.verdict()
    assert v.safe and v.certified and v.degraded and v.task_met is False
    assert v.label == "degraded"
    assert any("|x[2]|" in r and "diverged" in r for r in v.reasons)
    assert np.abs(tel.states[:, 2]).max() > 1e6 * (1 + np.abs(unicycle.X0).max())
    s = tel.summary()
    assert s["safe"] and s["degraded"] and s["verdict"] == "degraded" and not s["task_met"]


def test_a_working_run_is_ok(unicycle_system, unicycle_barrier):
    cfg = virtual(nominal_delay=1, workers=1, nominal_compute_time=Fixed(0.04))
    tel = run(unicycle_system, unicycle_barrier, cfg)
    assert tel.verdict().label == "ok" and tel.summary()["degraded_reasons"] == []


def test_nominal_that_never_delivers_is_degraded(unicycle_system, unicycle_barrier):
    cfg = virtual(nominal_delay=2, nominal_compute_time=Never())
    with pytest.warns(ds_errors().DegradedRunWarning, match="never delivered"):
        tel = run(unicycle_system, unicycle_barrier, cfg, steps=100)
    assert tel.safe and tel.verdict().degraded


def ds_errors():
    import delayshield.errors as errors

    return errors


def test_runtime_refuses_a_barrier_of_another_model():
    """Issue 18: with a barrier of the T = 0.1 unicycle and a T = 0.05 system the runtime
    reported every release certified and reached min h -0.166. It refuses it now, and
    takes the same model rebuilt."""
    fast = unicycle.make_system(T=0.05)
    cfg = _quick()
    with pytest.raises(InvalidInputError, match="another model"):
        Runtime(fast, unicycle.make_barrier(unicycle.make_system(T=0.1)), unicycle.nominal,
                cfg)
    with pytest.raises(InvalidInputError, match="another model"):
        Runtime(fast, unicycle.make_barrier(fast), unicycle.nominal, cfg,
                shield=Shield(unicycle.make_barrier(unicycle.make_system(T=0.1))))
    rebuilt = unicycle.make_barrier(unicycle.make_system(T=0.05))
    tel = Runtime(fast, rebuilt, unicycle.nominal, cfg, backend="python").run(
        SimulatedPlant(fast, unicycle.X0), 20)
    assert tel.applied_certified.all()


def test_raw_errors_of_issue_18_are_the_packages_own(unicycle_system):
    """``Fixed('abc')``, ``Fixed(None)``, ``parse_compute_time(None)``, ``seed='x'`` raised
    raw ValueError/TypeError/AttributeError; ``period=True`` was taken as 1 s."""
    from delayshield.errors import InvalidTypeError

    cases = [
        (lambda: Fixed("abc"), "Fixed.seconds must be a number, got 'abc'"),
        (lambda: Fixed(None), "Fixed.seconds must be a number, got None"),
        (lambda: parse_compute_time(None), "must be given as text"),
        (lambda: RuntimeConfig(period=0.05, seed="x"), "seed must be an integer, got 'x'"),
        (lambda: SimulatedPlant(unicycle_system, unicycle.X0, seed="x"), "seed must be an"),
        (lambda: RuntimeConfig(period=True), "period must be a number, got True"),
        (lambda: RuntimeConfig(period=0.05, workers="2"), "workers must be an integer"),
        (lambda: RuntimeConfig(period=0.05, executor="simulated",
                               nominal_compute_time=0.04), "sample(rng) method"),
    ]
    for make, message in cases:
        with pytest.raises(InvalidTypeError) as info:
            make()
        assert message in str(info.value)
    with pytest.raises(InvalidInputError, match="warmup_timeout must be a number >= 0"):
        RuntimeConfig(period=0.05, warmup_timeout=-1.0)
    # a log-normal whose exponent overflows a float: a computation that never ends
    rng = np.random.default_rng(3)
    samples = [LogNormal(0.01, 1000.0).sample(rng) for _ in range(200)]
    assert math.inf in samples and all(s >= 0 for s in samples)


def test_runtime_with_an_unattainable_margin_says_so():
    """Issue 18: a margin above every attainable psi_r ran uncertified under best_effort
    with no warning. The run now warns at Step 2 and its verdict names the margin."""
    from delayshield.errors import UnattainableMarginWarning
    from delayshield.systems import pendulum
    from delayshield.validity import largest_attainable_psi

    system = pendulum.make_system()
    barrier = pendulum.make_barrier(system)
    best = largest_attainable_psi(system, barrier, ([-0.4, -4.0], [0.4, 4.0]))
    shield = Shield(barrier, margin=2 * best, on_infeasible="best_effort")
    rt = Runtime(system, barrier, pendulum.nominal, _quick(), shield=shield,
                 backend="python")
    with pytest.warns(UnattainableMarginWarning, match="Step 2: no input reached the margin"):
        tel = rt.run(SimulatedPlant(system, pendulum.X0), 40)
    s = tel.summary()
    assert s["uncertified_commits"] == 40 and s["max_psi"] < s["margin"] == 2 * best
    assert any("the margin may exceed what is attainable" in r for r in s["degraded_reasons"])
    assert s["notes"] and s["verdict"] == "unsafe"  # uncertified releases


# ------------------------------------------------------- the robust margin's hypotheses (#21)
def _robust_wall_runtime(region_high_p, **shield_kwargs):
    """The wall (p+ = p + T v, v+ = v + T a, |a| <= 2, h = 1 - p, alphas 0.1), a nominal
    that pushes into it, the robust margin of w = 0.01 for the shield's delay tau_s = 1."""
    from delayshield import DiscreteSystem, HighOrderCBF
    from delayshield.robust import robust_margin

    T_w = 0.1
    system = DiscreteSystem(lambda x, u: [x[0] + T_w * x[1], x[1] + T_w * u[0]], 2, 1,
                            input_bounds=(-2.0, 2.0), name="wall")
    barrier = HighOrderCBF(system, lambda x: 1 - x[0], [0.1, 0.1], name="wall")
    m = robust_margin(system, barrier, 0.01, 1, ([-5.0, -3.0], [region_high_p, 3.0]))
    cfg = RuntimeConfig(period=T_w, executor="simulated", nominal_delay=1,
                        nominal_compute_time=Fixed(0.05), fast_compute_time=Fixed(0.0))
    rt = Runtime(system, barrier, lambda x: np.array([2.0]), cfg,
                 shield=Shield(barrier, margin=m, **shield_kwargs), backend="python")
    return system, rt, m


def _push(w):
    return lambda k, x, u, rng: np.array(w)


def test_the_runtime_checks_the_robust_margins_hypotheses():
    """Shield(margin=RobustMargin) in the two-stage runtime: the start is judged against
    C_hat(c); after the run the telemetry flags the instants whose state, prediction or
    input left the region (a region short of the wall: h reaches -0.1 with every release
    certified) and the slots whose observed disturbance left W; the verdict says so,
    degraded, not unsafe; on_outside_region="raise" raises with the telemetry attached."""
    from delayshield.errors import OutsideRegionError
    from delayshield.runtime import FastStage, VirtualClock

    system, rt, m = _robust_wall_runtime(1.5)
    with pytest.raises(UnsafeInitialStateError, match=r"tightened set C_hat\(c\)"):
        rt.run(SimulatedPlant(system, [1.0, 0.0]), 10)  # in C_hat, not in C_hat(c)
    stage = FastStage(system, rt.shield, period=0.1, fallback=lambda x: np.array([0.0]),
                      clock=VirtualClock())  # a fast stage driven by hand: the same rule
    with pytest.raises(UnsafeInitialStateError, match=r"tightened set C_hat\(c\)"):
        stage.reset([1.0, 0.0])
    assert stage.reset([1.0, 0.0], require_safe=False).certified
    tel = rt.run(SimulatedPlant(system, [1.0, 0.0], disturbance=_push([0.01, 0.01])), 150,
                 on_unsafe_start="recover")
    assert tel.recovering[0] and not tel.outside_region.any()
    assert not tel.model_error_exceeded.any()  # the push is W's corner, inside
    system, rt, m = _robust_wall_runtime(1.5)
    with pytest.warns(DegradedRunWarning, match="box W"):
        tel = rt.run(SimulatedPlant(system, [0.0, 0.0], disturbance=_push([0.0, 0.03])), 60)
    assert tel.model_error_exceeded.all() and "model_error_exceeded_steps" in tel.summary()
    system, rt, m = _robust_wall_runtime(0.5)
    with pytest.warns(DegradedRunWarning, match="left the region"):
        tel = rt.run(SimulatedPlant(system, [0.0, 0.0], disturbance=_push([0.01, 0.01])), 300)
    assert tel.safe is False and tel.applied_certified.all() and tel.h.min() < -0.09
    first = int(np.argmax(tel.outside_region))
    assert tel.outside_region[first:].all() and m.covers(tel.states[:first + 1])
    v = tel.verdict()
    assert any("region of the shield's robust margin at instant" in r for r in v.reasons)
    system, rt, m = _robust_wall_runtime(0.6)  # no disturbance: left the region, still safe
    with pytest.warns(DegradedRunWarning, match="left the region"):
        tel = rt.run(SimulatedPlant(system, [0.0, 0.0]), 300)
    assert tel.safe and tel.outside_region.any() and tel.verdict().label == "degraded"
    system, rt, m = _robust_wall_runtime(0.5, on_outside_region="raise")
    with pytest.raises(OutsideRegionError) as info:
        rt.run(SimulatedPlant(system, [0.0, 0.0], disturbance=_push([0.01, 0.01])), 300)
    assert info.value.telemetry.outside_region.any()
    with pytest.raises(InvalidInputError, match="up to tau = 1"):
        Runtime(system, rt.barriers, lambda x: np.array([2.0]),
                RuntimeConfig(period=0.1, executor="simulated", shield_delay=2,
                              nominal_delay=2), shield=rt.shield, backend="python")
