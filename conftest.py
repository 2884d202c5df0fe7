"""Doctest collection of the optional integrations only where their extras are installed.

The ``dev`` extra installs both, so CI collects everything; a user with only the core
dependencies can still run the suite (the integration tests skip themselves). The same goes
for pytest-xdist: without it the ``addopts`` options that ask for parallel workers are
accepted and ignored, and the suite runs in one process.
"""

import importlib.util

collect_ignore = []
if importlib.util.find_spec("gymnasium") is None:
    collect_ignore.append("src/delayshield/gym")
if importlib.util.find_spec("control") is None:
    collect_ignore.append("src/delayshield/control.py")
if importlib.util.find_spec("rclpy") is None:  # extra ros2: the nodes import rclpy
    collect_ignore += [f"src/delayshield/ros2/{name}.py" for name in
                       ("node", "demo_nodes", "spin", "__main__")]


def pytest_addoption(parser, pluginmanager):
    if not pluginmanager.has_plugin("xdist"):
        group = parser.getgroup("xdist (not installed)")
        group.addoption("--numprocesses", default=None,
                        help="ignored: pytest-xdist is not installed, the tests run serially")
        group.addoption("--dist", default="no",
                        help="ignored: pytest-xdist is not installed, the tests run serially")
