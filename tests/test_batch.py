"""Vectorised rollouts (experiments/batch.py) against one simulate() per rollout."""

from __future__ import annotations

import numpy as np
import pytest

import delayshield as ds
from delayshield.experiments.batch import batch_supported, simulate_batch
from delayshield.systems import unicycle

needs_cc = pytest.mark.skipif(ds.native.find_compiler() is None, reason="no C compiler")


@pytest.fixture(scope="module")
def paper():
    system = unicycle.make_system()
    return system, unicycle.make_barrier(system)


def _x0s(n: int) -> np.ndarray:
    rng = np.random.default_rng(5)
    return np.column_stack([rng.uniform(-6, -3, n), rng.uniform(-0.8, 0.8, n),
                            rng.uniform(-0.4, 0.4, n)])


def _noise(seed: int, bound: float = 2e-3):
    rng = np.random.default_rng(seed)
    return lambda t, x: bound * rng.uniform(-1.0, 1.0, size=3)


@needs_cc
@pytest.mark.parametrize("tau", [1, 3])
def test_mixed_disturbances_give_each_rollout_its_own(paper, tau):
    """A rollout without a disturbance must not receive the previous rollout's (bug fixed)."""
    system, barrier = paper
    x0s = _x0s(6)
    pattern = [_noise(1), None, _noise(2), None, None, _noise(3)]
    ctrl = ds.SafeController(system, barrier, unicycle.nominal, delay=tau)
    assert batch_supported(ctrl)
    out = simulate_batch(system, ctrl, x0s, 300, tau, pattern)
    again = [_noise(1), None, _noise(2), None, None, _noise(3)]  # fresh generators
    for k, x0 in enumerate(x0s):
        ref_ctrl = ds.SafeController(system, barrier, unicycle.nominal, delay=tau)
        ref = ds.simulate(system, ref_ctrl, x0, 300, tau, disturbance=again[k])
        assert out.stop_reason[k] == ref.stop_reason
        np.testing.assert_array_equal(out.states[k], ref.states)
        np.testing.assert_array_equal(out.shield_active[k], ref.shield_active)


@needs_cc
def test_native_step2_for_all_rollouts_equals_reset(paper):
    system, barrier = paper
    ctrl = ds.SafeController(system, barrier, unicycle.nominal, delay=3)
    x0s = _x0s(5)
    out = simulate_batch(system, ctrl, x0s, 50, 3)
    for k, x0 in enumerate(x0s):
        ref = ds.simulate(system, ds.SafeController(system, barrier, unicycle.nominal,
                                                    delay=3, backend="python"), x0, 50, 3)
        np.testing.assert_allclose(out.states[k], ref.states, rtol=0, atol=1e-12)
    # a start outside C_hat does not start, like simulate's refusal
    bad = np.vstack([x0s[:1], [[0.0, 0.0, 0.0]]])
    out = simulate_batch(system, ctrl, bad, 20, 3)
    assert out.started == [True, False]


@needs_cc
def test_augmented_baseline_runs_vectorised(paper):
    system, barrier = paper
    ctrl = ds.AugmentedController(system, barrier, unicycle.nominal, delay=2)
    assert batch_supported(ctrl)
    x0s = _x0s(4)
    out = simulate_batch(system, ctrl, x0s, 200, 2)
    for k, x0 in enumerate(x0s):
        ref = ds.simulate(system, ds.AugmentedController(system, barrier, unicycle.nominal,
                                                         delay=2, backend="python"),
                          x0, 200, 2)
        assert out.stop_reason[k] == ref.stop_reason
        np.testing.assert_allclose(out.states[k], ref.states, rtol=0, atol=1e-12)


def test_custom_solver_is_told_the_margin(paper):
    _, barrier = paper

    class Told:
        name = "told"
        margin = None

        def configure(self, *, margin):
            self.margin = margin

        def solve(self, x, u_nominal):
            raise AssertionError("not called here")

    solver = Told()
    ds.Shield(barrier, solver=solver, margin=0.25)
    assert solver.margin == 0.25
