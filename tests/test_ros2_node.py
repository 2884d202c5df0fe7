"""The ROS 2 nodes over real middleware (extra ``ros2``; skipped without rclpy).

CI runs this file inside a network namespace with only ``lo`` up
(``unshare -n``, ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``) under ``timeout -k``. The
assertions are liveness only (messages arrive at all) and the claims that do not depend on
timing: whatever the machine's load, every release flagged certified was certified at the
predicted state, and the command's exit code tells the truth about the summary.
"""

from __future__ import annotations

import json
import random

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("nav_msgs")
pytest.importorskip("diagnostic_msgs")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from delayshield.ros2 import NominalNode, RobotNode, ShieldNode  # noqa: E402
from delayshield.ros2.spin import spin_until_stopped  # noqa: E402

ODOM = {"state_interface": "odometry", "state_map": "position.x,position.y,orientation.yaw"}
TWIST = {"command_interface": "twist_stamped", "input_map": "angular.z"}


@pytest.fixture
def context(monkeypatch):
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("ROS_DOMAIN_ID", str(random.randint(1, 100)))
    ctx = rclpy.Context()
    rclpy.init(context=ctx, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def _params(**kw):
    return [Parameter(k, value=v) for k, v in kw.items()]


def test_shield_robot_and_planner_in_one_process_commands_arrive_and_are_certified(context):
    shield = ShieldNode(context=context, parameter_overrides=_params(
        scenario="unicycle", proposal_interface="array", **ODOM, **TWIST))
    robot = RobotNode(context=context, parameter_overrides=_params(
        scenario="unicycle", **ODOM, **TWIST))
    planner = NominalNode(context=context, parameter_overrides=_params(
        scenario="unicycle", nominal="paper"))
    listener = rclpy.create_node("listener", context=context)
    statuses = []  # the diagnostics after the start (before it, only "started": false)
    listener.create_subscription(
        DiagnosticArray, "/diagnostics",
        lambda m: statuses.extend(s for s in m.status
                                  if any(kv.key == "certified" for kv in s.values)), 10)
    nodes = [shield, robot, planner, listener]
    try:
        spin_until_stopped(nodes, context=context, duration=60.0,
                           until=lambda: robot.counts["commands_received"] >= 20
                           and planner.counts["proposals_published"] >= 5 and statuses)
        assert robot.counts["commands_received"] >= 20  # liveness
        assert shield.logic.started and shield.logic.counts.states >= 1
        ticks = list(shield.logic.ticks)
        committed = [t.commit for t in ticks if t.commit is not None]
        assert committed
        for c in committed:  # certified means psi_r >= margin - tol at the predicted state
            if c.certified:
                psi = min(b.psi(b.relative_degree, c.x_predicted, c.u)
                          for b in shield.barriers)
                assert psi >= -1e-9
        # what the robot applied is what the shield released, slot by slot
        released = {t.instant: t.release.u for t in ticks}
        for row in robot.rows:
            if row["received"] and row["slot"] in released:
                np.testing.assert_array_equal(row["u"], released[row["slot"]])
        keys = {kv.key for kv in statuses[0].values}
        assert {"certified", "shield_active", "fallback", "min_psi", "state_age",
                "latency", "slot"} <= keys
        record = shield.record()
        json.dumps(record)  # JSON-ready
        assert record["ticks"] and record["summary"]["instants"] == len(ticks)
    finally:
        for node in nodes:
            node.destroy_node()


def test_a_bad_parameter_is_refused_with_its_name(context):
    with pytest.raises(ValueError, match="state_interface"):
        ShieldNode(context=context, parameter_overrides=_params(
            scenario="unicycle", state_interface="lidar"))
    with pytest.raises(ValueError, match="state_map"):
        ShieldNode(context=context, parameter_overrides=_params(
            scenario="unicycle", state_interface="odometry", state_map="position.x"))


def test_the_demo_command_end_to_end(tmp_path, monkeypatch):
    """``delayshield ros2 unicycle`` (three processes): the files, the summary's ROS fields,
    and an exit code that matches the summary."""
    from delayshield.cli import main

    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    out = tmp_path / "demo"
    code = main(["ros2", "unicycle", "--duration", "3", "--out", str(out), "--json",
                 "--state-map", ODOM["state_map"], "--input-map", "angular.z",
                 "--domain-id", str(random.randint(1, 100))])
    summary = json.loads((out / "summary.json").read_text())
    for name in ("summary.json", "telemetry.csv", "telemetry.json", "timeline.png",
                 "shield.json", "robot.json", "nominal.json"):
        assert (out / name).is_file(), name
    assert summary["steps"] > 0 and summary["messages"]["command"]["received"] > 0
    assert summary["state_age"]["p99"] is not None
    assert code == (0 if summary["safe"] and summary["uncertified_steps"] == 0 else 1)
