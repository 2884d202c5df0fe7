"""ROS 2: the shield as the safety filter between a planner and a robot (extra ``ros2``).

:class:`ShieldNode` sits where Nav2's collision monitor sits, between the controller and the
base, and is its certified, delay-compensated version: it subscribes to the measured state,
the nominal proposals (stamped with the slot they are for) and the exogenous signals, runs
the runtime's fast stage in its timer callback and publishes, at every period, the certified
command of the slot (stamped with it) and a diagnostic status. See the docs page "ROS 2".

The logic (:class:`ShieldLogic`, driving the runtime's
:class:`~delayshield.runtime.FastStage`) and the message maps
(:mod:`delayshield.ros2.codec`) do not import ROS; the nodes (:class:`ShieldNode`,
:class:`RobotNode`, :class:`NominalNode`) need ``pip install "delayshield[ros2]"``.
"""

from __future__ import annotations

from typing import Any

from .logic import TICK_STATUSES, ShieldLogic, ShieldSettings, Tick

__all__ = ["TICK_STATUSES", "NominalNode", "RobotNode", "ShieldLogic", "ShieldNode",
           "ShieldSettings", "Tick"]

_NODES = {"ShieldNode": "node", "RobotNode": "demo_nodes", "NominalNode": "demo_nodes"}


def __getattr__(name: str) -> Any:
    """The nodes are imported on first use (they need rclpy, the ``ros2`` extra)."""
    if name in _NODES:
        from importlib import import_module

        from ._rclpy import require_rclpy

        require_rclpy()
        return getattr(import_module(f"{__name__}.{_NODES[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
