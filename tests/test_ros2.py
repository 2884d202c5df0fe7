"""The ROS 2 shield's logic without ROS: delayshield.ros2.logic, .fast, .codec (issue #20.4).

``ShieldLogic`` is what the node's timer callback calls; here a robot is simulated by hand
on the model, ticks run at exact times, and every claim of the node is checked on numbers:
the releases are certified, the state the commit was certified at is the true one, a stale
state commits nothing (the backup, then the held value, flagged), a late tick releases the
slots it missed, proposals and plans land in their slots.
"""

from __future__ import annotations

import math
from types import SimpleNamespace as NS

import numpy as np
import pytest

from delayshield import InvalidInputError, Shield, UnsafeInitialStateError
from delayshield.barrier import min_h_function
from delayshield.ros2 import ShieldLogic, ShieldSettings
from delayshield.ros2.codec import (
    ODOMETRY_FIELDS,
    decode_stamped_array,
    encode_stamped_array,
    fill_odometry,
    fill_twist,
    input_from_twist,
    parse_fields,
    state_from_odometry,
)
from delayshield.runtime import Fixed, VirtualClock
from delayshield.systems import moving_obstacles, unicycle

T = 0.05


def _logic(system, barriers, compute_time=None, **settings):
    return ShieldLogic.create(system, Shield(list(barriers)),
                              ShieldSettings(period=T, **settings), clock=VirtualClock(),
                              compute_time=compute_time)


@pytest.fixture
def uni(unicycle_system, unicycle_barrier):
    return _logic(unicycle_system, [unicycle_barrier])


def _closed_loop(logic, system, x0, steps, *, nominal=unicycle.nominal, stop_states_at=None,
                 state_lag=0.01):
    """The robot applies the command of each slot for one model step and reports the state
    at the start of the slot, ``state_lag`` after the release; the planner proposes, for the
    slot after the one just committed, the nominal at the state predicted there."""
    x = np.asarray(x0, dtype=float)
    true, ticks = {}, []
    logic.on_state(x, stamp=-0.02)
    for k in range(steps):
        tick = logic.tick(k * T)
        ticks.append(tick)
        true[tick.instant] = x.copy()
        if tick.commit is not None:
            c = tick.commit
            z = system.step(c.x_predicted, c.u)
            logic.on_proposal(c.slot + 1, nominal(z))
        if stop_states_at is None or k < stop_states_at:
            logic.on_state(x, stamp=k * T + state_lag)
        x = system.step(x, tick.release.u)
    true[steps] = x
    return ticks, true


def test_every_release_certified_and_the_commit_certified_at_the_true_state(
        uni, unicycle_system, unicycle_barrier):
    ticks, true = _closed_loop(uni, unicycle_system, unicycle.X0, 200)
    assert [t.status for t in ticks] == ["committed"] * 200
    assert all(t.release.certified for t in ticks)
    assert {t.release.source for t in ticks} == {"initial", "committed"}
    # eq. 18 over the released and committed inputs is exact on an exact model
    err = max(np.max(np.abs(t.commit.x_predicted - true[t.commit.slot])) for t in ticks)
    assert err < 1e-12
    h = min_h_function([unicycle_barrier])
    assert min(float(h(true[k])) for k in true) >= -1e-9
    assert sum(t.commit.modified for t in ticks) > 10  # the nominal heads into the disc
    # the state used is the one reported at the instant before, one period old
    assert all(t.state_instant == t.instant - 1 for t in ticks[1:])
    np.testing.assert_allclose([t.state_age for t in ticks[1:]], T - 0.01, atol=1e-12)
    # proposals: the first instant holds Step 2's input, every later one is fresh
    assert ticks[0].proposal_source == "held"
    assert {t.proposal_source for t in ticks[1:]} == {"fresh"}


def test_a_stale_state_commits_nothing_the_slot_releases_its_backup_then_the_held_value(
        uni, unicycle_system):
    ticks, _ = _closed_loop(uni, unicycle_system, unicycle.X0, 12, stop_states_at=5)
    # the last state is of instant 4; at instant 6 it is two periods old
    status = [t.status for t in ticks]
    assert status[:6] == ["committed"] * 6 and status[6:] == ["stale_state"] * 6
    assert all(t.commit is None and t.proposal_source == "none" for t in ticks[6:])
    sources = [t.release.source for t in ticks]
    # slot 7 was to be committed at instant 6: its backup was chained by the commit of 6
    assert sources[7] == "backup" and ticks[7].release.certified
    assert sources[8:] == ["held"] * 4 and not any(t.release.certified for t in ticks[8:])
    assert uni.counts.uncertified_releases == 4
    assert uni.summary()["tick_status"]["stale_state"] == 6


def test_a_state_older_than_max_state_age_is_not_used_but_within_it_is_brought_up(
        unicycle_system, unicycle_barrier):
    logic = _logic(unicycle_system, [unicycle_barrier], max_state_age=3 * T)
    ticks, true = _closed_loop(logic, unicycle_system, unicycle.X0, 10, stop_states_at=5)
    # states of instant 4 serve instants 5..7 (up to three periods old), then stale
    assert [t.status for t in ticks[5:8]] == ["committed"] * 3
    assert [t.state_instant for t in ticks[5:8]] == [4, 4, 4]
    assert [t.status for t in ticks[8:]] == ["stale_state"] * 2
    err = max(np.max(np.abs(t.commit.x_predicted - true[t.commit.slot])) for t in ticks[:8])
    assert err < 1e-12


def test_future_and_malformed_states_are_refused(uni):
    assert uni.on_state([0.0, np.nan, 0.0], 0.0) is False
    assert uni.on_state([0.0, 0.0], 0.0) is False
    assert uni.counts.states_rejected == 2
    assert uni.tick(0.0) is None and not uni.started  # nothing to start from
    assert uni.on_state(unicycle.X0, 0.0)
    assert uni.tick(0.0).status == "committed"
    assert uni.on_state(unicycle.X0, 0.3)  # stamped six periods ahead of instant 1
    assert uni.tick(T).status == "future_state"
    assert uni.on_state(unicycle.X0, 0.2) is False  # older than the latest


def test_a_tick_more_than_a_period_late_releases_the_missed_slots_without_publishing(uni):
    uni.on_state(unicycle.X0, 0.0)
    assert uni.tick(0.0).instant == 0
    late = uni.tick(3.2 * T)
    assert (late.instant, late.missed) == (3, 2)
    assert late.status == "stale_state"  # the state of instant 0 is three periods old
    assert late.release.source == "held" and not late.release.certified
    assert uni.counts.missed_releases == 2
    assert late.lateness == pytest.approx(0.2 * T)


def test_plans_fill_later_slots_and_a_later_arrival_replaces_an_earlier_one(uni):
    uni.on_state(unicycle.X0, 0.0)
    uni.tick(0.0)
    assert uni.on_proposal(0, [[0.1], [0.2], [0.3], [0.4]])  # rows for slots 0..3
    assert uni.on_proposal(3, [0.7])  # arrives later: replaces the plan's row for slot 3
    assert uni.on_proposal(None, [0.9])  # for the first slot still open: 2
    got = []
    for k in (1, 2, 3):
        uni.on_state(unicycle.X0, k * T - 0.01)
        got.append(uni.tick(k * T))
    assert uni.counts.proposal_rows_late == 2  # slots 0 and 1 had been committed
    assert [g.proposal_source for g in got] == ["fresh", "fresh", "held"]
    assert [float(g.commit.u_nominal[0]) for g in got] == [0.9, 0.7, 0.9]  # then held
    assert not uni.on_proposal(5, [[np.inf]]) and uni.counts.proposals_rejected == 1
    assert not uni.on_proposal(5, [[1.0, 2.0]]) and uni.counts.proposals_rejected == 2


def test_a_plan_row_used_for_a_later_slot_is_marked_plan(uni):
    uni.on_state(unicycle.X0, 0.0)
    uni.tick(0.0)
    uni.on_proposal(2, [[0.5], [0.25]])
    ticks = []
    for k in (1, 2):
        uni.on_state(unicycle.X0, k * T - 0.01)
        ticks.append(uni.tick(k * T))
    assert [t.proposal_source for t in ticks] == ["fresh", "plan"]
    # slots between the instant it arrived in (0) and the slot it was used for
    assert [t.proposal_age for t in ticks] == [2, 3]
    assert [float(t.commit.u_nominal[0]) for t in ticks] == [0.5, 0.25]


def test_a_commit_after_its_slot_release_time_is_refused_and_the_backup_released(
        unicycle_system, unicycle_barrier):
    logic = _logic(unicycle_system, [unicycle_barrier], compute_time=Fixed(2 * T))
    logic.on_state(unicycle.X0, 0.0)
    first = logic.tick(0.0)  # the fast stage takes two periods: slot 1 is past by then
    assert first.status == "overrun" and not first.commit.accepted
    nxt = logic.tick(T)  # slot 1 releases the backup Step 2 chained for it
    assert (nxt.release.source, nxt.release.certified) == ("backup", True)
    assert logic.tick(2 * T).release.source == "held"  # slot 2's commit was late too


def test_an_unsafe_start_raises_and_leaves_the_shield_unstarted(uni):
    uni.on_state([0.2, 0.0, 0.0], 0.0)  # inside the unit disc
    with pytest.raises(UnsafeInitialStateError):
        uni.tick(0.0)
    assert not uni.started
    uni.on_state(unicycle.X0, 0.01)
    assert uni.tick(0.02).instant == 0 and uni.started


def test_signals_arrive_on_their_own_and_a_stale_signal_commits_nothing():
    system = moving_obstacles.make_system(1, T=T)
    scenario = moving_obstacles.make_scenario(n_obstacles=1)
    logic = _logic(system, scenario.barriers)
    assert logic.n_state == system.n_plant == 3
    z = scenario.x0.copy()
    x, p = system.split_signal(z)
    logic.on_state(x, 0.0)
    assert logic.tick(0.0) is None  # no signal yet
    assert logic.on_signal(p, 0.0)
    true = {}
    for k in range(8):
        tick = logic.tick(k * T)
        true[k] = z.copy()
        z = system.step(z, tick.release.u)
        x, p = system.split_signal(z)
        logic.on_state(x, (k + 1) * T - 0.01)
        if k < 2:  # the signal is measured every other period only, then not at all
            logic.on_signal(p, (k + 1) * T - 0.01)
        assert tick.instant == k
    statuses = [t.status for t in logic.ticks]
    assert statuses[:4] == ["committed"] * 4 and statuses[4:] == ["stale_signal"] * 4
    # the signal of instant 2 was brought to instant 3 by its predictor (exact here: the
    # obstacle keeps its velocity), so slot 4 was certified at its true state
    np.testing.assert_allclose(logic.ticks[3].commit.x_predicted, true[4], atol=1e-12)
    assert logic.ticks[3].signal_age == pytest.approx(T + 0.01)
    assert logic.on_signal([0.0], 0.5) is False  # wrong size


def test_settings_are_validated():
    with pytest.raises(InvalidInputError, match="period"):
        ShieldSettings(period=0.0)
    with pytest.raises(InvalidInputError, match="shield_delay"):
        ShieldSettings(period=T, shield_delay=0)
    with pytest.raises(InvalidInputError, match="max_state_age"):
        ShieldSettings(period=T, max_state_age=-1.0)
    assert ShieldSettings(period=T).max_state_instants == 1
    assert ShieldSettings(period=T, max_state_age=2.5 * T).max_state_instants == 2


# --------------------------------------------------------------------------- codec
def _odometry():
    vec = lambda: NS(x=0.0, y=0.0, z=0.0)  # noqa: E731
    pose = NS(position=vec(), orientation=NS(x=0.0, y=0.0, z=0.0, w=1.0))
    return NS(pose=NS(pose=pose), twist=NS(twist=NS(linear=vec(), angular=vec())))


def test_odometry_map_round_trips_and_unwraps_the_heading():
    fields = parse_fields("position.x, position.y, orientation.yaw, linear.x",
                          ODOMETRY_FIELDS, 4, "state_map")
    msg = fill_odometry(_odometry(), [1.5, -2.0, 3.0, 0.7], fields)
    np.testing.assert_allclose(state_from_odometry(msg, fields), [1.5, -2.0, 3.0, 0.7],
                               atol=1e-12)
    # a heading of 3.5 rad comes back from the quaternion as 3.5 - 2 pi, unwrapped again
    msg = fill_odometry(_odometry(), [0.0, 0.0, 3.5, 0.0], fields)
    assert state_from_odometry(msg, fields)[2] == pytest.approx(3.5 - 2 * math.pi)
    assert state_from_odometry(msg, fields, previous=np.array([0, 0, 3.4, 0]))[2] == \
        pytest.approx(3.5)
    with pytest.raises(InvalidInputError, match="unknown field"):
        parse_fields("position.w", ODOMETRY_FIELDS, 1, "state_map")
    with pytest.raises(InvalidInputError, match="must name 3"):
        parse_fields("position.x", ODOMETRY_FIELDS, 3, "state_map")


def test_twist_map_and_constants():
    vec = lambda: NS(x=0.0, y=0.0, z=0.0)  # noqa: E731
    twist = fill_twist(NS(linear=vec(), angular=vec()), [0.3], ("angular.z",),
                       {"linear.x": 1.0})
    assert (twist.linear.x, twist.angular.z) == (1.0, 0.3)
    assert input_from_twist(twist, ("angular.z",)).tolist() == [0.3]


def test_stamped_arrays_refuse_what_they_cannot_read():
    dim = lambda label, size, stride: (label, size, stride)  # noqa: E731
    msg = encode_stamped_array(NS(layout=NS()), 12.5, [1.0, 2.0], dim)
    assert msg.layout.dim == [("input", 2, 2)]
    stamp, rows = decode_stamped_array(msg, 2)
    assert stamp == 12.5 and rows.tolist() == [[1.0, 2.0]]
    with pytest.raises(InvalidInputError, match="whole number"):
        decode_stamped_array(msg, 3)
    msg.layout.data_offset = 0
    with pytest.raises(InvalidInputError, match="data_offset = 1"):
        decode_stamped_array(msg, 2)
    msg.layout.data_offset, msg.data = 1, [1.0, np.nan, 0.0]
    with pytest.raises(InvalidInputError, match="finite"):
        decode_stamped_array(msg, 2)


def test_the_command_names_the_extra_when_ros_is_missing(tmp_path, capsys, monkeypatch):
    from delayshield.cli import main
    from delayshield.ros2 import _rclpy

    monkeypatch.setattr(_rclpy, "ROS_PACKAGES", ("delayshield_no_such_package_rclpy",))
    assert main(["ros2", "unicycle", "--duration", "1", "--out", str(tmp_path)]) == 3
    assert "delayshield[ros2]" in capsys.readouterr().err


@pytest.mark.skipif(__import__("delayshield").native.find_compiler() is None,
                    reason="no C compiler")
def test_the_native_fast_stage_gives_the_same_ticks_bit_for_bit(unicycle_system,
                                                                unicycle_barrier):
    """The node drives the runtime's fast stage in Python or as one native call per
    instant; the same closed loop gives the same commands and commits either way."""
    compiled = Shield([unicycle_barrier]).compile()
    runs = {}
    for kind in ("python", "native"):
        logic = ShieldLogic.create(unicycle_system, compiled, ShieldSettings(period=T),
                                   clock=VirtualClock(), fast_stage=kind)
        assert logic.fast.backend == kind
        ticks, _ = _closed_loop(logic, unicycle_system, unicycle.X0, 120, stop_states_at=100)
        runs[kind] = ticks
    a, b = runs["python"], runs["native"]
    assert [t.status for t in a] == [t.status for t in b]
    assert [t.release.source for t in a] == [t.release.source for t in b]
    np.testing.assert_array_equal([t.release.u for t in a], [t.release.u for t in b])
    np.testing.assert_array_equal([t.commit.x_predicted for t in a if t.commit],
                                  [t.commit.x_predicted for t in b if t.commit])
    assert [t.proposal_source for t in a] == [t.proposal_source for t in b]
