"""Doctest collection of the optional integrations only where their extras are installed.

The ``dev`` extra installs both, so CI collects everything; a user with only the core
dependencies can still run the suite (the integration tests skip themselves).
"""

import importlib.util

collect_ignore = []
if importlib.util.find_spec("gymnasium") is None:
    collect_ignore.append("src/delayshield/gym")
if importlib.util.find_spec("control") is None:
    collect_ignore.append("src/delayshield/control.py")
