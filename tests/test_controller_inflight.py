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


@pytest.mark.parametrize("tau", [1, 2])
def test_a_shield_wrapper_step_whose_env_raises_leaves_the_inputs_in_flight(tau):
    """An env step that raises (here a layer between the shield and the delayed one)
    leaves the wrapper as it was: it once had committed the input to the fast stage's slot
    ``t + tau`` already, so the next predictions rolled forward an input never sent."""
    gym = pytest.importorskip("gymnasium")
    import delayshield.gym as dsg

    class Flaky(gym.Wrapper):
        fail = False

        def step(self, action):
            if self.fail:
                raise RuntimeError("the env's step failed")
            return self.env.step(action)

    def make():
        raw = dsg.UnicycleObstacleEnv(action_space="physical", dtype=np.float64)
        flaky = Flaky(dsg.DelayedActionWrapper(raw, tau))
        return dsg.ShieldWrapper(flaky, delay=tau), flaky

    env, flaky = make()
    ref, _ = make()
    obs, _ = env.reset(seed=0)
    ref_obs, _ = ref.reset(seed=0)
    for t in range(12):
        if t == 5:
            flaky.fail = True
            before = env.predictor.buffer
            with pytest.raises(RuntimeError):
                env.step(np.array([0.9]))
            flaky.fail = False
            np.testing.assert_array_equal(env.predictor.buffer, before)
        action = np.array([0.3 - 0.05 * t])
        obs, *_ = env.step(action)
        ref_obs, *_ = ref.step(action)
        np.testing.assert_array_equal(obs, ref_obs)
        np.testing.assert_array_equal(env.predictor.buffer, ref.predictor.buffer)


def test_fast_stage_undo_advance_restores_the_slots(system, barrier):
    """FastStage.undo_advance: the release and the commit of the last advance undone (the
    same instant can be stepped again, with the same result); only once."""
    from delayshield.errors import InvalidInputError
    from delayshield.runtime.clock import VirtualClock
    from delayshield.runtime.fast import FastStage
    from delayshield.runtime.timing import Fixed

    stage = FastStage(system, ds.Shield(barrier), period=1.0, shield_delay=2, backup_chain=0,
                      clock=VirtualClock(), compute_time=Fixed(0.0), plan_slots=1)
    stage.load_inputs([[0.1], [0.2]])
    x = np.array(unicycle.X0)
    stage.advance(x, np.array([0.3]))
    before = stage.inflight()
    _, first = stage.advance(x, np.array([0.4]))
    stage.undo_advance()
    np.testing.assert_array_equal(stage.inflight(), before)
    with pytest.raises(InvalidInputError):
        stage.undo_advance()
    _, again = stage.advance(x, np.array([0.4]))
    assert again.slot == first.slot and np.array_equal(again.u, first.u)
    np.testing.assert_array_equal(stage.inflight(), [[0.3], [0.4]])


@pytest.mark.parametrize("backend", ["python", "auto"])
def test_the_predictor_after_a_reset_that_raised_is_writable(system, barrier, backend):
    """After a reset that raised no stage holds the inputs in flight: ``ctrl.predictor`` is
    the plain predictor again, writable (its matrix was left read-only: a bare numpy
    ValueError on ``predictor.reset``)."""
    ctrl = ds.SafeController(system, barrier, unicycle.nominal, 2, backend=backend)
    ctrl.reset(unicycle.X0)
    ctrl.step(unicycle.X0)
    assert ctrl.predictor.buffer.shape == (2, 1)
    with pytest.raises(ds.UnsafeInitialStateError):
        ctrl.reset([0.0, 0.0, 0.0])
    ctrl.predictor.reset([[0.5], [0.25]])
    np.testing.assert_array_equal(ctrl.predictor.buffer, [[0.5], [0.25]])
    with pytest.raises(ds.InvalidInputError):
        ctrl.step(unicycle.X0)
