"""Shared fixtures: the paper's Section 5 unicycle and its HOCBF (a_1 = a_2 = 0.5)."""

from __future__ import annotations

import pytest

from delayshield.systems import unicycle


@pytest.fixture(scope="session")
def unicycle_system():
    """The unicycle of eq. 22 with T = 0.05, V = 1 and an unbounded input."""
    return unicycle.make_system()


@pytest.fixture(scope="session")
def unicycle_barrier(unicycle_system):
    """``h = x^2 + y^2 - 1`` with the paper's alphas ``alpha_j(l) = 0.5 l``."""
    return unicycle.make_barrier(unicycle_system, unicycle.ALPHAS)


@pytest.fixture(scope="session")
def unicycle_symbolic_nominal(unicycle_system):
    """The paper's H as a ``casadi.Function`` (it can run inside the native fast stage)."""
    import casadi as ca

    from delayshield._tracing import trace

    x = unicycle_system.x_sym
    return ca.Function("H", [x], [trace(unicycle.nominal, [x], 1, "H")])


@pytest.fixture(scope="session")
def unicycle_planner(unicycle_system):
    """A nominal that returns plans: H along its own model roll-out for 3 slots."""
    import numpy as np

    def planner(x):
        z, plan = x.copy(), []
        for _ in range(3):
            u = unicycle.nominal(z)
            plan.append(u)
            z = unicycle_system.step(z, u)
        return np.array(plan)

    return planner


@pytest.fixture(scope="session", autouse=True)
def _private_native_cache(tmp_path_factory):
    """Compiled libraries of the test run go to a fresh folder, not the user's cache.

    Under pytest-xdist the workers share one folder in the run's common base folder, so a
    library is compiled once per run, not once per worker (builds are atomic and serialised
    by a per-build file lock, see :mod:`delayshield.native.cache`).
    """
    import os

    if os.environ.get("PYTEST_XDIST_WORKER"):
        folder = tmp_path_factory.getbasetemp().parent / "native-cache"
        folder.mkdir(mode=0o700, exist_ok=True)
    else:
        folder = tmp_path_factory.mktemp("native-cache")
    old = os.environ.get("DELAYSHIELD_CACHE_DIR")
    os.environ["DELAYSHIELD_CACHE_DIR"] = str(folder)
    yield folder
    if old is None:
        os.environ.pop("DELAYSHIELD_CACHE_DIR", None)
    else:
        os.environ["DELAYSHIELD_CACHE_DIR"] = old
