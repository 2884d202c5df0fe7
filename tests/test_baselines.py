"""The existing method (augmented HOCBF of degree r + tau, Prop. 1) against the proposed one.

With identity class-K functions ``alpha(l) = l`` on its ``tau`` delay levels (placed first:
``augmented_alphas = [Linear(1)] * tau + [a_1, ..., a_r]``), the augmented barrier's levels
are ``psi_j(x_tau) = h(xhat(t + j))`` for ``j <= tau`` and ``psi_{tau + r}(x_tau, u) =
psi_r(xhat(t + tau), u)``: the existing method then *is* the proposed controller. The
paper's advantage is fewer design parameters (r instead of r + tau alphas); "more
conservative" holds only for non-identity alphas on the delay levels.
"""

from __future__ import annotations

import numpy as np
import pytest

import delayshield as ds
from delayshield.baselines import AugmentedController
from delayshield.experiments.rollouts import MODES, build_controller
from delayshield.systems import SCENARIOS


def _pair(name: str, tau: int):
    sc = SCENARIOS[name]()
    identity = build_controller(sc, "augmented_identity", tau)
    explicit = AugmentedController(sc.system, sc.barriers, sc.nominal, tau,
                                   augmented_alphas=[ds.Linear(1.0)] * tau
                                   + list(sc.barriers[0].alphas))
    comp = build_controller(sc, "compensated", tau)
    run = [ds.simulate(sc.system, c, sc.x0, sc.steps, tau) for c in (identity, explicit, comp)]
    return sc, run


@pytest.mark.parametrize("tau", [1, 2, 3, 8])
def test_identity_augmented_is_the_compensated_controller_bit_for_bit_unicycle(tau):
    _, (ident, explicit, comp) = _pair("unicycle", tau)
    assert comp.stop_reason == ident.stop_reason == "completed"
    for traj in (ident, explicit):
        assert np.array_equal(traj.states, comp.states)
        assert np.array_equal(traj.inputs, comp.inputs)
        assert np.array_equal(traj.nominal_inputs, comp.nominal_inputs)
        assert np.array_equal(traj.shield_active, comp.shield_active)
    assert int(comp.shield_active.sum()) == 56  # the paper's scenario, one window


@pytest.mark.parametrize("tau", [2, 3])
def test_identity_augmented_is_the_compensated_controller_double_integrator(tau):
    """Same trajectory and shield activity; the multi-start SQP sees differently rounded
    derivatives of the two (mathematically equal) constraints, so the states agree to
    round-off (measured: at most 3e-13) rather than bit for bit."""
    _, (ident, explicit, comp) = _pair("double_integrator", tau)
    assert comp.stop_reason == ident.stop_reason == explicit.stop_reason == "completed"
    for traj in (ident, explicit):
        assert np.array_equal(traj.shield_active, comp.shield_active)
        np.testing.assert_allclose(traj.states, comp.states, rtol=0, atol=1e-10)
        np.testing.assert_allclose(traj.inputs, comp.inputs, rtol=0, atol=1e-9)
    assert int(comp.shield_active.sum()) == 89 - tau  # tau of them shaped Step 2's inputs


@pytest.mark.parametrize("tau", [1, 3])
def test_identity_delay_levels_look_ahead_through_the_buffer(tau):
    """psi_j of the augmented barrier is h(xhat(t + j)) for j <= tau (the alphas of the
    delay levels come first) and psi_{tau + r} is psi_r at the predicted state."""
    sc = SCENARIOS["unicycle"]()
    ctrl = build_controller(sc, "augmented_identity", tau, backend="python")
    aug = ctrl.augmented_shield.barriers[0]
    plant = sc.barriers[0]
    assert aug.relative_degree == plant.relative_degree + tau == 2 + tau
    assert [a.a for a in aug.alphas] == [1.0] * tau + [0.5, 0.5]
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-np.pi, np.pi)])
        v = rng.uniform(-10, 10, tau)
        u = rng.uniform(-10, 10)
        x_tau = np.concatenate([x, v])
        z = x
        for j in range(tau):
            z = sc.system.step(z, [v[j]])
            assert aug.psi(j + 1, x_tau) == pytest.approx(plant.h(z), abs=1e-12)
        assert aug.psi(tau + 2, x_tau, [u]) == pytest.approx(plant.psi(2, z, [u]), abs=1e-12)


def test_default_augmented_alphas_are_more_conservative():
    """The default (the barrier's alphas, then tau copies of the last one) is a choice: at
    tau = 8 it runs out of permissive inputs from the paper's x(0), where the identity
    variant, like the proposed controller, completes."""
    sc = SCENARIOS["unicycle"]()
    default = build_controller(sc, "augmented", 8)
    assert [a.a for a in default.augmented_shield.barriers[0].alphas] == [0.5] * 10
    traj = ds.simulate(sc.system, default, sc.x0, sc.steps, 8)
    assert traj.stop_reason == "no_permissive_input" and traj.is_safe is False
    assert traj.min_h >= -1e-9  # safe while it ran
    tuned = build_controller(sc, "augmented", 8, delay_gain=0.5)
    assert [a.a for a in tuned.augmented_shield.barriers[0].alphas] == [0.5] * 10
    assert "augmented_identity" in MODES


def test_delay_alpha_and_augmented_alphas_are_exclusive():
    sc = SCENARIOS["unicycle"]()
    with pytest.raises(ds.InvalidInputError, match="not both"):
        AugmentedController(sc.system, sc.barriers, sc.nominal, 2, delay_alpha=1.0,
                            augmented_alphas=[0.5] * 4)
    with pytest.raises(ds.InvalidInputError, match="delay_gain"):
        build_controller(sc, "compensated", 2, delay_gain=0.5)
