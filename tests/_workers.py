"""Nominals for the process-executor tests: module-level, so worker processes can unpickle
them (a worker imports this module by name; pytest puts ``tests/`` on ``sys.path``)."""

from __future__ import annotations

import os
import signal
from pathlib import Path

from delayshield.systems import unicycle


class KillsItsWorker:
    """The paper's nominal, except that on its ``at``-th call in a worker process it kills
    that process with SIGKILL (the warm-up is call 1). With ``once`` only the first worker
    to get there dies (a flag file in ``folder``)."""

    def __init__(self, folder: str, at: int = 3, once: bool = True) -> None:
        self.folder = folder
        self.at = at
        self.once = once
        self.calls = 0

    def __call__(self, x):
        self.calls += 1
        killed = Path(self.folder) / "killed"
        if self.calls == self.at and not (self.once and killed.exists()):
            killed.touch()
            os.kill(os.getpid(), signal.SIGKILL)
        return unicycle.nominal(x)
