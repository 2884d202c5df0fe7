"""Spinning nodes until a duration has passed or the process is told to stop.

rclpy's pattern: the executor owns the loop. A ``rclpy.executors.SingleThreadedExecutor``
spins in the calling thread (the events executor of this ROS version hung and ignored
SIGTERM), SIGINT and SIGTERM end the loop, and the executor is shut down before the caller
destroys its nodes (a spinning daemon thread at interpreter exit aborts the process).
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from rclpy.executors import SingleThreadedExecutor

__all__ = ["spin_until_stopped"]


def spin_until_stopped(nodes: Sequence[Any], *, duration: float | None = None,
                       until: Callable[[], bool] | None = None, context: Any = None,
                       poll: float = 0.02) -> float:
    """Spin ``nodes`` until ``duration`` seconds have passed, ``until()`` is true, or SIGINT or
    SIGTERM arrives (handlers installed only in the main thread). Returns the seconds spun."""
    stop = threading.Event()
    previous: dict[signal.Signals, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    executor = SingleThreadedExecutor(context=context)
    for node in nodes:
        executor.add_node(node)
    start = time.monotonic()
    try:
        while not stop.is_set():
            if duration is not None and time.monotonic() - start >= duration:
                break
            if until is not None and until():
                break
            executor.spin_once(timeout_sec=poll)
    finally:
        executor.shutdown()
        for node in nodes:
            executor.remove_node(node)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return time.monotonic() - start
