"""The one place that checks for rclpy and the message packages and names the extra."""

from __future__ import annotations

import importlib.util

from ..errors import MissingExtraError

__all__ = ["ROS_PACKAGES", "require_rclpy"]

ROS_PACKAGES = ("rclpy", "std_msgs", "geometry_msgs", "nav_msgs", "diagnostic_msgs")


def require_rclpy() -> None:
    """Raise :class:`~delayshield.errors.MissingExtraError` unless rclpy and the message
    packages are installed."""
    missing = [m for m in ROS_PACKAGES if importlib.util.find_spec(m) is None]
    if missing:
        raise MissingExtraError(
            f"the ROS 2 nodes need {', '.join(missing)}: pip install 'delayshield[ros2]' "
            "(rclpy and the message packages from the package index; no ROS setup script)")
