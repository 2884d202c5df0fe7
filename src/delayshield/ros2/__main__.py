"""``python -m delayshield.ros2 shield|robot|nominal [--duration S] --ros-args ...``: one node.

The shield runs ``--duration`` seconds of instants after it has started (then writes its
record and exits); the robot and the nominal run until SIGINT or SIGTERM; every node stops
after ``--timeout`` seconds at the latest.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from typing import Any


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m delayshield.ros2",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("role", choices=("shield", "robot", "nominal"))
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="shield only: seconds of instants after the start")
    parser.add_argument("--timeout", type=float, default=3600.0, metavar="S",
                        help="stop after S seconds whatever happens (default 3600)")
    args, ros_args = parser.parse_known_args(argv)

    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from .spin import spin_until_stopped

    rclpy.init(args=[sys.argv[0], *ros_args],
               signal_handler_options=SignalHandlerOptions.NO)
    deadline = time.monotonic() + args.timeout
    node: Any
    try:
        if args.role == "shield":
            from .node import ShieldNode

            shield = node = ShieldNode()
            instants = (None if args.duration is None
                        else max(1, round(args.duration / shield.settings.period)))

            def done() -> bool:
                return time.monotonic() > deadline or (
                    instants is not None and shield.logic.counts.ticks >= instants)
        else:
            from .demo_nodes import NominalNode, RobotNode

            node = RobotNode() if args.role == "robot" else NominalNode()

            def done() -> bool:
                return time.monotonic() > deadline

        try:
            spin_until_stopped([node], until=done)
        finally:
            node.write_record()
            node.destroy_node()
    finally:
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
