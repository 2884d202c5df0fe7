"""The controller's inputs in flight live in its fast stage's slots: what reads and writes
them through ``controller.predictor`` must see the slots as they are at that moment."""

import numpy as np
import pytest

import delayshield as ds
from delayshield.systems import unicycle


@pytest.fixture(scope="module")
def system():
    return unicycle.make_system()


@pytest.fixture(scope="module")
def barrier(system):
    return unicycle.make_barrier(system)


@pytest.mark.parametrize("backend", ["python", "auto"])
def test_a_predictor_kept_across_steps_reads_and_writes_the_current_slots(system, barrier,
                                                                          backend):
    """``p = ctrl.predictor`` kept across steps (as before the fast stage, when it was an
    attribute) reads the inputs in flight of each step and writes through to them; it once
    kept the copy of the moment it was read, and a ``replace`` through it wrote that stale
    copy back into the slots."""
    ctrl = ds.SafeController(system, barrier, unicycle.nominal, 3, backend=backend)
    ctrl.reset(unicycle.X0)
    p = ctrl.predictor
    x = np.array(unicycle.X0)
    for _ in range(5):
        ctrl.step(x)
    np.testing.assert_array_equal(p.buffer, ctrl._inflight())
    np.testing.assert_array_equal(p.matrix, ctrl._inflight().T)
    np.testing.assert_array_equal(p.predict(x), ctrl.predictor.predict(x))
    before = ctrl._inflight().copy()
    p.replace(-1, [0.125])
    after = ctrl._inflight()
    np.testing.assert_array_equal(after[:-1], before[:-1])
    assert after[-1, 0] == 0.125
    p.push([0.25])
    np.testing.assert_array_equal(ctrl._inflight()[:, 0], [before[1, 0], 0.125, 0.25])
    with pytest.raises(ValueError):
        p.matrix[0, 0] = 1.0  # read-only
