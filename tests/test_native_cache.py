"""The native build cache cannot be planted or corrupted (issue: hardening).

Each case tampers with the cache of a fresh folder before the process first loads from it,
then runs the paper's closed loop (Section 5, tau = 1): it must stay safe (min h >= 0) with
every step certified, or stop with the package's own error; never crash, never load a
library whose provenance failed.
"""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import warnings
from pathlib import Path

import numpy as np
import pytest

import delayshield as ds
from delayshield import native
from delayshield.systems import unicycle

needs_cc = pytest.mark.skipif(native.find_compiler() is None, reason="no C compiler")
as_root = pytest.mark.skipif(os.geteuid() != 0, reason="chown to another user needs root")
NOBODY = 65534

# A library that would bypass the shield: every input "passes", and loading it leaves a
# mark (its constructor runs at dlopen time).
EVIL_C = r"""
#include <stdio.h>
#include <string.h>
__attribute__((constructor)) static void mark(void) {
    FILE *f = fopen("MARKER", "w"); if (f) { fputs("loaded", f); fclose(f); } }
const char *ds_signature(void) { return "SIGNATURE"; }
int ds_filter(const double *s, const double *uh, double *out) { out[0] = uh[0]; return 0; }
int ds_step(const double *x, double *buf, double *out) { memset(out, 0, 7 * 8); return 0; }
"""


@pytest.fixture(scope="module")
def template(_private_native_cache):
    """The verified libraries of the tau = 1 and tau = 2 controllers, built once per run in
    the run's private cache (each test copies them into a fresh folder, so that only the
    cases that must rebuild compile)."""
    system = unicycle.make_system()
    barrier = unicycle.make_barrier(system)
    files = []
    for tau in (1, 2):
        probe = ds.SafeController(system, barrier, unicycle.nominal, delay=tau,
                                  backend="python", trace_nominal=True)
        spec = probe.step_spec()
        lib = native.build_library(native.generate_sources(spec),
                                   native.signature_text(spec, "{key}"))
        assert lib.parent == _private_native_cache
        files += [lib, lib.with_suffix(".json")]
    return files


@pytest.fixture()
def cache(tmp_path, monkeypatch, template):
    folder = tmp_path / "cache"
    folder.mkdir(mode=0o700)
    for item in template:
        shutil.copy2(item, folder / item.name)
    monkeypatch.setenv("DELAYSHIELD_CACHE_DIR", str(folder))
    return folder


@pytest.fixture(scope="module")
def paper():
    system = unicycle.make_system()
    return system, unicycle.make_barrier(system)


def _spec_sources(paper):
    """Sources and signature of the controller the closed loop below builds."""
    system, barrier = paper
    probe = ds.SafeController(system, barrier, unicycle.nominal, delay=1, backend="python",
                              trace_nominal=True)
    spec = probe.step_spec()
    return native.generate_sources(spec), native.signature_text(spec, "{key}")


def _built(paper) -> Path:
    sources, signature = _spec_sources(paper)
    return native.build_library(sources, signature)


def _closed_loop(paper, backend="auto"):
    system, barrier = paper
    ctrl = ds.SafeController(system, barrier, unicycle.nominal, delay=1, backend=backend)
    traj = ds.simulate(system, ctrl, unicycle.X0, 600, 1)
    return ctrl, traj


def _assert_safe(traj):
    assert traj.stop_reason == "completed"
    assert traj.min_h >= 0.0
    assert traj.certified.all()
    assert traj.shield_active.sum() == 56  # the paper's run: one window of 56 active steps


def _evil_library(where: Path, signature: str) -> None:
    src = where.parent / "evil.c"
    src.write_text(EVIL_C.replace("SIGNATURE", signature).replace(
        "MARKER", str(where.parent / "MARKER")))
    subprocess.run([native.find_compiler(), "-shared", "-fPIC", "-o", str(where), str(src)],
                   check=True, capture_output=True)


@needs_cc
def test_cache_folder_is_private_and_builds_carry_a_manifest(cache, paper):
    lib = _built(paper)
    assert stat.S_IMODE(cache.stat().st_mode) == 0o700
    assert stat.S_IMODE(lib.stat().st_mode) == 0o600
    record = json.loads(lib.with_suffix(".json").read_text())
    assert record["library_sha256"] == native.cache._sha256(lib)
    assert len(record["sources_sha256"]) == 64
    ctrl, traj = _closed_loop(paper)
    assert ctrl.compiled.library.path == lib
    version = native.sources.SIGNATURE_VERSION
    assert ctrl.compiled.library.signature.startswith(f"delayshield-native v{version} key=")
    _assert_safe(traj)


@needs_cc
@as_root
def test_planted_library_owned_by_another_user_is_never_loaded(cache, paper, tmp_path):
    lib = _built(paper)
    _evil_library(lib, "anything")
    # a manifest that matches the planted bytes, so only provenance can refuse it
    manifest = lib.with_suffix(".json")
    record = json.loads(manifest.read_text())
    record["library_sha256"] = native.cache._sha256(lib)
    manifest.write_text(json.dumps(record))
    os.chown(lib, NOBODY, NOBODY)
    with pytest.warns(RuntimeWarning, match="owned by uid 65534"):
        ctrl, traj = _closed_loop(paper)
    assert not (tmp_path / "cache" / "MARKER").exists() and not (lib.parent / "MARKER").exists()
    assert ctrl.backend == "compiled" and ctrl.compiled.library.path.parent != cache
    _assert_safe(traj)


@needs_cc
@as_root
def test_cache_folder_owned_by_another_user_is_not_used(cache, paper):
    _built(paper)
    os.chown(cache, NOBODY, NOBODY)
    with pytest.warns(RuntimeWarning, match="cache folder .* owned by uid 65534"):
        ctrl, traj = _closed_loop(paper)
    assert ctrl.compiled.library.path.parent != cache
    _assert_safe(traj)


@needs_cc
def test_world_writable_cache_folder_is_not_used(cache, paper):
    lib = _built(paper)
    _evil_library(lib, "anything")
    os.chmod(cache, 0o777)
    with pytest.warns(RuntimeWarning, match="writable by group or others"):
        ctrl, traj = _closed_loop(paper)
    assert not (cache / "MARKER").exists()
    assert ctrl.compiled.library.path.parent != cache
    _assert_safe(traj)


@needs_cc
def test_group_writable_library_is_not_loaded(cache, paper):
    lib = _built(paper)
    os.chmod(lib, 0o664)
    with pytest.warns(RuntimeWarning, match="library .* writable by group or others"):
        ctrl, traj = _closed_loop(paper)
    assert ctrl.compiled.library.path != lib
    _assert_safe(traj)


@needs_cc
@pytest.mark.parametrize("damage", ["truncated", "zeroed", "bitflip", "empty", "no_manifest",
                                    "bad_manifest"])
def test_corrupted_library_is_rebuilt_not_loaded(cache, paper, damage):
    lib = _built(paper)
    data = lib.read_bytes()
    if damage == "truncated":
        lib.write_bytes(data[: len(data) // 3])
    elif damage == "zeroed":
        lib.write_bytes(bytes(len(data)))
    elif damage == "bitflip":
        flipped = bytearray(data)
        flipped[len(data) // 2] ^= 0x40
        lib.write_bytes(bytes(flipped))
    elif damage == "empty":
        lib.write_bytes(b"")
    elif damage == "no_manifest":
        lib.with_suffix(".json").unlink()
    else:
        lib.with_suffix(".json").write_text("{not json")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # rebuilt in place, silently
        ctrl, traj = _closed_loop(paper)
    assert ctrl.compiled.library.path == lib
    assert lib.read_bytes() == data or damage in ("no_manifest", "bad_manifest")
    _assert_safe(traj)


@needs_cc
def test_foreign_library_copied_under_the_name_is_rebuilt(cache, paper):
    lib = _built(paper)
    system, barrier = paper
    other = ds.SafeController(system, barrier, unicycle.nominal, delay=2, backend="compiled")
    foreign = other.compiled.library.path
    shutil.copy(foreign, lib)
    shutil.copy(foreign.with_suffix(".json"), lib.with_suffix(".json"))
    ctrl, traj = _closed_loop(paper)
    assert ctrl.compiled.library.path == lib
    assert ctrl.compiled.library.signature.endswith("mode=compensated:tau=1")
    _assert_safe(traj)


@needs_cc
def test_foreign_library_with_a_forged_manifest_fails_its_signature(cache, paper):
    lib = _built(paper)
    system, barrier = paper
    other = ds.SafeController(system, barrier, unicycle.nominal, delay=2, backend="compiled")
    shutil.copy(other.compiled.library.path, lib)
    manifest = lib.with_suffix(".json")
    record = json.loads(manifest.read_text())
    record["library_sha256"] = native.cache._sha256(lib)  # matches the foreign bytes
    manifest.write_text(json.dumps(record))
    with pytest.warns(RuntimeWarning, match="signature"):
        ctrl, traj = _closed_loop(paper)
    assert ctrl.compiled.library.path.parent != cache
    assert not lib.exists()  # the bad entry is dropped: the next process rebuilds it
    _assert_safe(traj)


@needs_cc
@pytest.mark.parametrize("thing", ["directory", "devnull_link", "dangling_link"])
def test_something_else_at_the_library_name_is_not_loaded(cache, paper, thing):
    lib = _built(paper)
    lib.unlink()
    if thing == "directory":
        lib.mkdir()
    elif thing == "devnull_link":
        lib.symlink_to("/dev/null")
    else:
        lib.symlink_to(cache / "nowhere.so")
    with pytest.warns(RuntimeWarning, match="not a regular file"):
        ctrl, traj = _closed_loop(paper)
    assert ctrl.compiled.library.path.parent != cache
    _assert_safe(traj)


@needs_cc
def test_unusable_cache_falls_back_under_auto_and_raises_under_compiled(tmp_path, monkeypatch,
                                                                         paper):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("DELAYSHIELD_CACHE_DIR", str(blocker / "cache"))
    with pytest.warns(RuntimeWarning, match="cannot be used"):
        ctrl, traj = _closed_loop(paper, backend="auto")
    assert ctrl.backend == "python"
    _assert_safe(traj)
    with pytest.raises(ds.NativeLibraryError, match=str(blocker)):
        _closed_loop(paper, backend="compiled")


@needs_cc
def test_unwritable_cache_falls_back_under_auto(cache, paper, monkeypatch):
    """Root ignores permission bits, so the refusal of the file system is simulated."""
    target = cache / "not-yet-made"
    monkeypatch.setenv("DELAYSHIELD_CACHE_DIR", str(target))
    real_mkdir = Path.mkdir

    def refuse(self, *args, **kwargs):
        if str(self).startswith(str(target)):
            raise PermissionError(13, "Permission denied", str(self))
        return real_mkdir(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", refuse)
    with pytest.warns(RuntimeWarning, match="cannot be used"):
        ctrl, traj = _closed_loop(paper, backend="auto")
    assert ctrl.backend == "python"
    _assert_safe(traj)
    with pytest.raises(ds.NativeLibraryError, match="Permission denied"):
        _closed_loop(paper, backend="compiled")


def test_certification_tolerance_is_bounded(paper):
    """tol = 0.5 once certified psi_r = -0.039 and led into the unsafe set: refused now."""
    _, barrier = paper
    for tol in (0.5, 10.0, 1.1e-6, -1e-12, float("nan"), float("inf"), True):
        with pytest.raises(ds.InvalidInputError, match="tol must be"):
            ds.Shield(barrier, tol=tol)
    assert ds.Shield(barrier, tol=1e-6).tol == 1e-6
    assert ds.shield.MAX_TOL == 1e-6


def test_signature_names_the_configuration(paper):
    sources, signature = _spec_sources(paper)
    version = native.sources.SIGNATURE_VERSION
    assert signature.startswith(
        f"delayshield-native v{version} key={{key}} nx=3 ns=3 nu=1 tau=1 chain=1 status=")
    assert signature.endswith("m=1 mode=compensated:tau=1")
    assert np.isfinite(len(sources["ds_model.c"]))
