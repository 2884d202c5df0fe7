"""The first release's names that broke in 0.2.0, served again with a DeprecationWarning
for one release (they go in 0.4.0); CHANGELOG.md lists them with their replacements."""

from __future__ import annotations

import numpy as np
import pytest

import delayshield as ds
from delayshield.systems import unicycle


@pytest.fixture(scope="module")
def plant():
    system = unicycle.make_system()
    return system, unicycle.make_barrier(system)


def test_safe_controller_mode_no_shield_is_the_unshielded_controller(plant):
    system, barrier = plant
    with pytest.warns(DeprecationWarning, match=r"mode='no_shield'\) is deprecated.*"
                                                r"UnshieldedController"):
        old = ds.SafeController(system, barrier, unicycle.nominal, 1, "no_shield")
    new = ds.UnshieldedController(system, barrier, unicycle.nominal, 1)
    assert type(old) is ds.UnshieldedController
    a = ds.simulate(system, old, unicycle.X0, 120, 1)
    b = ds.simulate(system, new, unicycle.X0, 120, 1)
    np.testing.assert_array_equal(a.states, b.states)


def test_safe_controller_mode_augmented_is_the_augmented_controller(plant):
    system, barrier = plant
    with pytest.warns(DeprecationWarning, match="AugmentedController"):
        old = ds.SafeController(system, barrier, unicycle.nominal, delay=2, mode="augmented",
                                backend="python")
    assert type(old) is ds.AugmentedController and old.delay == 2
    # the current modes are unaffected, and no warning for them
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert type(ds.SafeController(system, barrier, unicycle.nominal, 1,
                                      "uncompensated")) is ds.SafeController
    with pytest.raises(ds.InvalidInputError, match="mode must be one of"):
        ds.SafeController(system, barrier, unicycle.nominal, 1, "other")


def test_shield_wrapper_controller_serves_backend_shield_and_filter():
    gym = pytest.importorskip("gymnasium")
    import delayshield.gym as dsg

    env = dsg.ShieldWrapper(gym.make(dsg.ENV_ID), backend="python")
    with pytest.warns(DeprecationWarning, match=r"ShieldWrapper\.controller is deprecated"):
        view = env.controller
    assert view.backend == env.backend == "python" and view.shield is env.shield
    x, u = np.array([-1.2, 0.0, 0.0]), np.array([0.0])
    assert view.filter(x, u).u.tolist() == env.shield.filter(x, u).u.tolist()


def test_codegen_module_forwards_to_native(plant, tmp_path):
    from delayshield import codegen, native

    system, barrier = plant
    ctrl = ds.SafeController(system, barrier, unicycle.nominal, 1, backend="python")
    with pytest.warns(DeprecationWarning, match="controller.export_c"):
        files = codegen.export_c(ctrl, tmp_path)
    assert sorted(p.name for p in files) == sorted(p.name for p in ctrl.export_c(tmp_path))
    with pytest.warns(DeprecationWarning, match="native.generate_sources"):
        sources = codegen.generate_sources(ctrl)
    assert sources == native.generate_sources(ctrl.step_spec())
    with pytest.warns(DeprecationWarning, match="native.find_compiler"):
        assert codegen.find_compiler() == native.find_compiler()
    assert codegen.CompilerNotFoundError is ds.CompilerNotFoundError


def test_the_changelog_lists_every_shim_and_breaking_change_with_its_replacement():
    from pathlib import Path

    text = (Path(__file__).resolve().parent.parent / "CHANGELOG.md").read_text()
    assert text.startswith("# Changelog") and "keepachangelog.com" in text
    for heading in ("## [Unreleased] (0.3.0)", "## [0.2.0] - 2026-12-16",
                    "## [0.1.0] - 2026-12-12", "### Deprecated"):
        assert heading in text
    for old, new in [('mode="no_shield"', "UnshieldedController"),
                     ('mode="augmented"', "AugmentedController"),
                     ("ShieldWrapper.controller", ".backend"),
                     ("delayshield.codegen", "delayshield.native"),
                     ("relative_degree(..., tol=)", "rel_tol="),
                     ('action_space="physical", dtype=np.float64', "Box(-1, 1, (1,), float32)")]:
        assert old in text and new in text, old
