"""The fast stage as one object: its rules, driven by hand, and recorded runs replayed.

Every test runs on a virtual clock. The replay tests record a :class:`Runtime` run's fast
stage inputs (:class:`~delayshield.runtime.trace.TraceRecorder`) and feed them to a fresh
stage: the releases and commits must equal the run's telemetry bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest

from delayshield import Shield
from delayshield.errors import InvalidInputError, ShieldInfeasible
from delayshield.runtime import (
    FastStage,
    Fixed,
    LogNormal,
    Overrunning,
    PaperStage,
    Runtime,
    RuntimeConfig,
    SimulatedPlant,
    VirtualClock,
)
from delayshield.runtime.trace import FastTrace, ReplayResult, TraceRecorder, replay
from delayshield.systems import unicycle

# the recorded runs are degraded on purpose (overruns, held proposals): the warning is known
pytestmark = pytest.mark.filterwarnings("ignore::delayshield.errors.DegradedRunWarning")
T = 0.05



def recorded(system, barrier, config, steps=120, nominal=unicycle.nominal, x0=unicycle.X0,
             **kw):
    rt = Runtime(system, barrier, nominal, config, **kw)
    rec = TraceRecorder()
    try:
        tel = rt.run(SimulatedPlant(system, x0), steps, trace=rec)
    except ShieldInfeasible as exc:
        tel = exc.telemetry
    return rt, tel, rec.trace()


def assert_replay_equals(result: ReplayResult, tel):
    assert result.differences(tel) == []


def stage_for(system, barrier, **kw):
    kw.setdefault("period", T)
    kw.setdefault("clock", VirtualClock())
    return FastStage(system, Shield(barrier), **kw)


# ------------------------------------------------------------------------------ replay

@pytest.mark.parametrize("case", ["plans", "fallback_overruns", "jitter_held", "step2_tau3"])
def test_a_recorded_run_replays_bit_for_bit(unicycle_system, unicycle_barrier,
                                            unicycle_planner, case):
    kw = {}
    if case == "plans":  # plans cover the slots between computations
        cfg = RuntimeConfig(period=T, executor="simulated", nominal_delay=3,
                            nominal_compute_time=Fixed(0.14), fast_compute_time=Fixed(0.0))
        kw["nominal"] = unicycle_planner
    elif case == "fallback_overruns":  # refused commits release chained backups
        cfg = RuntimeConfig(period=T, executor="simulated", nominal_delay=2, backup_chain=3,
                            nominal_compute_time=LogNormal(0.06, 0.5), seed=5,
                            fast_compute_time=Overrunning(Fixed(1e-4), 0.15, Fixed(0.06)))
        kw["fallback"] = unicycle.nominal
    elif case == "jitter_held":  # no fallback: the last proposal is held
        cfg = RuntimeConfig(period=T, executor="simulated", nominal_delay=1, workers=2,
                            nominal_compute_time=LogNormal(0.04, 0.8), seed=11,
                            fast_compute_time=Fixed(1e-4))
    else:
        cfg = RuntimeConfig(period=T, executor="simulated", shield_delay=3, nominal_delay=2,
                            workers=2, backup_chain=2, nominal_compute_time=Fixed(0.09),
                            fast_compute_time=Fixed(0.0))
    rt, tel, trace = recorded(unicycle_system, unicycle_barrier, cfg, **kw)
    assert trace.steps == tel.steps
    assert_replay_equals(replay(rt.make_fast_stage(), trace), tel)
    if case == "fallback_overruns":
        assert tel.fast_overrun.sum() > 10 and (tel.applied_source == "backup").sum() > 10
    if case == "jitter_held":
        assert (tel.proposal_source == "held").sum() > 10


def test_paper_mode_replays(unicycle_system, unicycle_barrier):
    cfg = RuntimeConfig.paper(T, 2, executor="simulated", nominal_compute_time=Fixed(0.0),
                              fast_compute_time=Fixed(0.0))
    rt, tel, trace = recorded(unicycle_system, unicycle_barrier, cfg)
    stage = rt.make_fast_stage()
    assert isinstance(stage, PaperStage) and trace.offer_slot.size == 0
    assert_replay_equals(replay(stage, trace), tel)


def test_best_effort_run_replays():
    system = unicycle.make_system(max_turn_rate=1.0)
    barrier = unicycle.make_barrier(system)
    cfg = RuntimeConfig(period=T, executor="simulated", nominal_compute_time=Fixed(0.04),
                        fast_compute_time=Fixed(0.0))
    rt, tel, trace = recorded(system, barrier, cfg, steps=100, x0=[-2.0, 0.0, 0.0],
                              shield=Shield(barrier, on_infeasible="best_effort"))
    assert (~tel.certified).sum() > 0
    assert_replay_equals(replay(rt.make_fast_stage(), trace), tel)


def test_trace_files_round_trip(tmp_path, unicycle_system, unicycle_barrier,
                                unicycle_planner):
    cfg = RuntimeConfig(period=T, executor="simulated", nominal_delay=3,
                        nominal_compute_time=Fixed(0.14), fast_compute_time=Fixed(1e-4))
    rt, tel, trace = recorded(unicycle_system, unicycle_barrier, cfg, steps=40,
                              nominal=unicycle_planner)
    again = FastTrace.load(trace.save(tmp_path / "trace.npz"))
    assert_replay_equals(replay(rt.make_fast_stage(), again), tel)
    text = trace.to_text().splitlines()
    assert text[0].split() == ["3", "1", "1", "1", "40", str(trace.offer_slot.size)]
    assert float.fromhex(text[1].split()[0]) == T
    # each step: "offers now duration x..." then per offer "slot start rows" and its rows
    i, states = 3 + trace.initial_inputs.shape[0] + 1, []
    for _ in range(40):
        head = text[i].split()
        states.append([float.fromhex(v) for v in head[3:]])
        i += 1
        for _ in range(int(head[0])):
            i += 1 + int(text[i].split()[2])
    assert i == len(text)
    np.testing.assert_array_equal(states, trace.states)


# ------------------------------------------------------------------------ driven by hand

def test_offers_freshest_start_wins_past_slots_are_dropped(unicycle_system, unicycle_barrier):
    stage = stage_for(unicycle_system, unicycle_barrier, backup_chain=0)
    stage.reset(unicycle.X0, nominal=unicycle.nominal)
    stage.start()
    stage.offer(3, [[0.1], [0.2]], start=0)  # slots 3, 4
    stage.offer(4, [0.3], start=1)  # a later computation for slot 4: it wins
    stage.offer(3, [0.9], start=-1)  # an older one for slot 3: ignored
    assert stage.proposal_for(3).u.tolist() == [0.1]
    assert stage.proposal_for(4).u.tolist() == [0.3] and stage.proposal_for(4).start == 1
    for k in range(2):
        stage.release(k)
        c = stage.step(k, unicycle.X0)
        assert c.source == "held" and c.age == c.slot - 1  # held: slot 4's offer (start 1)
    stage.offer(2, [0.5], start=5)  # slot 2 is committed: ignored, but the newest
    assert stage.proposal_for(2) is None  # computation's first entry is the held one
    stage.release(2)
    c = stage.step(2, unicycle.X0)
    assert (c.slot, c.source, c.age, c.u_nominal.tolist()) == (3, "fresh", 3, [0.1])
    stage.release(3)
    c = stage.step(3, unicycle.X0)
    assert (c.slot, c.source, c.age, c.u_nominal.tolist()) == (4, "fresh", 3, [0.3])
    stage.release(4)
    c = stage.step(4, unicycle.X0)
    assert (c.source, c.u_nominal.tolist(), c.age) == ("held", [0.5], 0)


def test_a_plan_entry_is_a_plan_source(unicycle_system, unicycle_barrier):
    stage = stage_for(unicycle_system, unicycle_barrier)
    stage.reset(unicycle.X0, nominal=unicycle.nominal)
    stage.start()
    stage.offer(1, [[0.1], [0.2], [0.3]], start=0)
    sources = []
    for k in range(4):
        stage.release(k)
        sources.append(stage.step(k, unicycle.X0).source)
    assert sources == ["fresh", "plan", "plan", "held"]


def test_step_takes_a_proposal_and_must_follow_release(unicycle_system, unicycle_barrier):
    stage = stage_for(unicycle_system, unicycle_barrier)
    stage.reset(unicycle.X0, nominal=unicycle.nominal)
    with pytest.raises(InvalidInputError, match="start"):
        stage.step(0, unicycle.X0)
    stage.start()
    with pytest.raises(InvalidInputError, match="release"):
        stage.step(0, unicycle.X0)
    rel = stage.release(0)
    assert rel.source == "initial" and rel.certified
    c = stage.step(0, unicycle.X0, [0.25])
    assert (c.slot, c.source, c.age, c.accepted, c.certified) == (1, "fresh", 1, True, True)
    assert c.chain == 1 and stage.planned(2).shape == (1,)
    with pytest.raises(InvalidInputError):
        stage.offer(2, [np.nan], start=0)


def test_a_late_commit_is_refused_and_its_slot_releases_the_backup(unicycle_system,
                                                                   unicycle_barrier):
    clock = VirtualClock()
    stage = stage_for(unicycle_system, unicycle_barrier, clock=clock,
                      compute_time=Fixed(0.07), fallback=unicycle.nominal, backup_chain=2)
    stage.reset(unicycle.X0)
    t0 = stage.start()
    clock.sleep_until(t0)
    stage.release(0)
    c = stage.step(0, unicycle.X0)
    assert not c.accepted and c.at == pytest.approx(0.07) and c.chain == 0
    clock.sleep_until(t0 + T)
    rel = stage.release(1)
    assert rel.source == "backup" and rel.certified  # Step 2 chained it


def test_paper_stage_takes_no_offers(unicycle_system, unicycle_barrier):
    stage = PaperStage(unicycle_system, Shield(unicycle_barrier), nominal=unicycle.nominal,
                       period=T, shield_delay=2, clock=VirtualClock())
    stage.reset(unicycle.X0)
    with pytest.raises(InvalidInputError, match="inline"):
        stage.offer(3, [0.0], start=0)
    stage.start()
    stage.release(0)
    c = stage.step(0, unicycle.X0)
    assert (c.slot, c.source, c.age) == (2, "inline", 0)


def test_infeasible_commit_raises_and_commits_nothing():
    system = unicycle.make_system(max_turn_rate=1.0)
    barrier = unicycle.make_barrier(system)
    stage = stage_for(system, barrier, backup_chain=0)
    plant = SimulatedPlant(system, [-2.0, 0.0, 0.0])  # heading at the disc, turning slowly
    stage.reset(plant.read_state(), nominal=lambda z: np.array([0.0]))
    stage.start()
    with pytest.raises(ShieldInfeasible):
        for k in range(100):
            x = plant.read_state()
            plant.apply(stage.release(k).u)
            stage.step(k, x, [0.0])
    assert 0 < k < 99
    rel = stage.release(k + 1)  # nothing was committed to slot k + 1
    assert rel.source == "held" and not rel.certified
