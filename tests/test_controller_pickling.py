"""Controllers pickle and deep-copy mid-run and step on identically (the compiled step is
loaded again through the verified cache, never pickled as a pointer)."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

import delayshield as ds
from delayshield import native
from delayshield.systems import SCENARIOS

needs_cc = pytest.mark.skipif(native.find_compiler() is None, reason="no C compiler")


def _advance(ctrl, sc, x, buffer, steps):
    out = []
    for _ in range(steps):
        step = ctrl.step(x)
        out.append(step.u.copy())
        buffer.append(step.u)
        x = sc.system.step(x, buffer.pop(0))
    return x, out


@pytest.mark.parametrize("backend", ["python", pytest.param("auto", marks=needs_cc)])
@pytest.mark.parametrize("cls", [ds.SafeController, ds.AugmentedController])
@pytest.mark.parametrize("name", ["unicycle", "moving_obstacles"])
def test_a_controller_pickled_mid_run_steps_on_identically(name, cls, backend):
    sc = SCENARIOS[name]()
    ctrl = cls(sc.system, sc.barriers, sc.nominal, 2, backend=backend)
    x = sc.x0.copy()
    buffer = list(ctrl.reset(x))
    x, _ = _advance(ctrl, sc, x, buffer, 40)      # mid-run: inputs in flight
    twins = [pickle.loads(pickle.dumps(ctrl)), copy.deepcopy(ctrl)]
    assert all(t.backend == ctrl.backend for t in twins)
    _, ref = _advance(ctrl, sc, x.copy(), list(buffer), 80)
    for twin in twins:
        _, out = _advance(twin, sc, x.copy(), list(buffer), 80)
        np.testing.assert_array_equal(np.array(out), np.array(ref))
    assert sum(np.any(a != sc.nominal(x)) for a in ref) > 0


@needs_cc
def test_the_unpickled_compiled_step_is_a_fresh_library_handle():
    sc = SCENARIOS["unicycle"]()
    ctrl = ds.SafeController(sc.system, sc.barriers, sc.nominal, 1)
    blob = pickle.dumps(ctrl)
    twin, again = pickle.loads(blob), pickle.loads(blob)
    assert twin.compiled is not None and twin.compiled is not ctrl.compiled
    # the rebuilt expressions generate their own sources (one build), found in the verified
    # cache by the next unpickling
    assert twin.compiled.library.path.parent == ctrl.compiled.library.path.parent
    assert again.compiled.library.path == twin.compiled.library.path
