"""The native build cache cannot be planted or corrupted (issue: hardening).

Each case tampers with the cache of a fresh folder before the process first loads from it,
then runs the paper's closed loop (Section 5, tau = 1): it must stay safe (min h >= 0) with
every step certified, or stop with the package's own error; never crash, never load a
library whose provenance failed.
"""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import stat
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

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
int ds_evil = 1;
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
        lib = native.build_library(*native.keyed_sources(spec),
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
    return native.keyed_sources(spec), native.signature_text(spec, "{key}")


def _built(paper) -> Path:
    (key, sources), signature = _spec_sources(paper)
    return native.build_library(key, sources, signature)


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
    # the compensated controller's library holds its fast stage (issue 20)
    assert ctrl.compiled.library.signature.endswith(
        "mode=compensated:tau=1;fast:L=0,policy=nominal,infeasible=raise,bad_policy=raise")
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
    real_mkdir = os.mkdir

    def refuse(path, *args, **kwargs):
        if os.fspath(path) == target.name:  # made relative to the folder above (dir_fd)
            raise PermissionError(13, "Permission denied", os.fspath(path))
        return real_mkdir(path, *args, **kwargs)

    monkeypatch.setattr(os, "mkdir", refuse)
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
    (key, sources), signature = _spec_sources(paper)
    assert len(key) == 64 and callable(sources)
    version = native.sources.SIGNATURE_VERSION
    assert signature.startswith(
        f"delayshield-native v{version} key={{key}} nx=3 ns=3 nu=1 tau=1 chain=1 status=")
    assert signature.endswith(
        "m=1 mode=compensated:tau=1;fast:L=0,policy=nominal,infeasible=raise,bad_policy=raise")
    assert "ds_psi" in sources()["ds_model.c"]


# ---------------------------------------------------------------- the path, component by component
def _copy_template(folder: Path, template) -> Path:
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    for item in template:
        shutil.copy2(item, folder / item.name)
    return folder


def _controller(paper):
    system, barrier = paper
    return ds.SafeController(system, barrier, unicycle.nominal, delay=1, backend="compiled")


@needs_cc
@pytest.mark.parametrize("target", ["absolute", "relative"])
def test_a_symlink_of_the_user_on_the_path_is_followed(tmp_path, monkeypatch, template, paper,
                                                       target):
    """A link owned by the user (or root) is followed, and its target checked the same way."""
    disk = tmp_path / "disk"
    _copy_template(disk / "cache", template)
    (tmp_path / "home").mkdir()
    link = tmp_path / "home" / "moved"
    link.symlink_to(disk if target == "absolute" else Path("..") / "disk")
    monkeypatch.setenv("DELAYSHIELD_CACHE_DIR", str(link / "cache"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ctrl = _controller(paper)
    lib = ctrl.compiled.library
    assert lib.path.parent == link / "cache" and lib.sources is None  # found, not rebuilt


@needs_cc
@as_root
@pytest.mark.parametrize("theirs", ["link", "folder"])
def test_a_link_or_folder_of_another_user_on_the_path_makes_it_unusable(
        tmp_path, monkeypatch, template, paper, theirs):
    """Another user could repoint their link, or swap what is in their folder, at any time
    (the cache folder itself is still ours and private)."""
    disk = tmp_path / "disk"
    _copy_template(disk / "cache", template)
    via = tmp_path / theirs
    if theirs == "link":
        via.symlink_to(disk)
        os.lchown(via, NOBODY, NOBODY)
        kind = "symbolic link"
    else:
        disk.rename(via)
        os.chown(via, NOBODY, NOBODY)
        kind = "folder"
    monkeypatch.setenv("DELAYSHIELD_CACHE_DIR", str(via / "cache"))
    with pytest.warns(RuntimeWarning, match=rf"{kind} \S+/{theirs} on the cache path is owned "
                                            "by uid 65534"):
        ctrl = _controller(paper)
    for folder in (disk, via):
        assert not ctrl.compiled.library.path.is_relative_to(folder)


@needs_cc
def test_a_writable_folder_on_the_path_is_refused_unless_sticky(tmp_path, monkeypatch,
                                                                template, paper):
    shared = tmp_path / "shared"
    _copy_template(shared / "cache", template)
    monkeypatch.setenv("DELAYSHIELD_CACHE_DIR", str(shared / "cache"))
    os.chmod(shared, 0o777)
    with pytest.warns(RuntimeWarning, match=r"folder \S+/shared on the cache path is writable "
                                            "by group or others and not sticky"):
        ctrl = _controller(paper)
    assert not ctrl.compiled.library.path.is_relative_to(shared)
    os.chmod(shared, 0o1777)  # like /tmp: others cannot replace what is ours
    monkeypatch.setattr(native.cache, "_LOADED", {})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ctrl = _controller(paper)
    assert ctrl.compiled.library.path.parent == shared / "cache"


# ---------------------------------------------------------------- load what was checked
def _expected_signature(paper) -> str:
    (key, sources), signature = _spec_sources(paper)
    return native.cache._job(key, sources, signature, None).expected


@needs_cc
def test_the_library_is_loaded_from_the_descriptor_that_was_hashed(cache, paper, monkeypatch):
    """The name is swapped for a foreign library (with the expected signature) between the
    hash check and dlopen: the verified file is loaded all the same."""
    lib = _built(paper)
    foreign = cache / "foreign.so"
    _evil_library(foreign, _expected_signature(paper))
    real_dlopen = native.cache._dlopen
    swapped = []

    def swap_then_load(fd, shown):
        os.replace(foreign, lib)  # what a path-based dlopen would now load
        swapped.append(shown)
        return real_dlopen(fd, shown)

    monkeypatch.setattr(native.cache, "_dlopen", swap_then_load)
    ctrl, traj = _closed_loop(paper)
    assert swapped == [lib]
    assert not (cache / "MARKER").exists()
    with pytest.raises(AttributeError):
        ctrl.compiled.library.cdll.ds_evil  # noqa: B018 - only the foreign library has it
    _assert_safe(traj)


@needs_cc
def test_each_load_names_its_own_descriptor(tmp_path):
    """The dynamic loader treats a name it has loaded as that library: a descriptor number
    reused for another file must not give the first library back."""
    libs = []
    for tag in ("A", "B"):
        src = tmp_path / f"{tag}.c"
        src.write_text(f'const char *who(void) {{ return "{tag}"; }}\n')
        subprocess.run([native.find_compiler(), "-shared", "-fPIC", "-o",
                        str(tmp_path / f"{tag}.so"), str(src)], check=True)
        libs.append(tmp_path / f"{tag}.so")
    fd = os.open(libs[0], os.O_RDONLY)
    first = native.cache._dlopen(fd, libs[0])
    other = os.open(libs[1], os.O_RDONLY)
    os.dup2(other, fd)  # the same number now names B
    os.close(other)
    second = native.cache._dlopen(fd, libs[1])
    os.close(fd)
    for handle, tag in ((first, b"A"), (second, b"B")):
        handle.who.restype = ctypes.c_char_p
        assert handle.who() == tag


# ---------------------------------------------------------------- keyed before code generation
@needs_cc
def test_a_warm_cache_generates_no_code(cache, paper, monkeypatch):
    calls = []
    generate = native.sources.generate_sources
    monkeypatch.setattr(native.sources, "generate_sources",
                        lambda spec: calls.append(spec) or generate(spec))
    monkeypatch.setattr(native.cache, "_LOADED", {})  # as in a fresh process
    ctrl = _controller(paper)
    lib = ctrl.compiled.library
    assert calls == [] and lib.sources is None and lib.path.parent == cache
    assert lib.manifest["spec_key"] == native.spec_key(ctrl.step_spec())
    assert lib.manifest["sources_bytes"] > 10_000
    native.keyed_sources(ctrl.step_spec())[1]()  # the counter counts
    assert len(calls) == 1


@needs_cc
def test_sources_are_generated_once_on_a_miss_and_never_on_a_hit(tmp_path, monkeypatch):
    monkeypatch.setenv("DELAYSHIELD_CACHE_DIR", str(tmp_path / "cache"))
    made = []

    def sources():
        made.append(1)
        return {"ds_model.c": "int ds_model_unused;\n", "ds_runtime.c": "int ds_unused;\n"}

    key = "ab" * 32
    first = native.build_library(key, sources, "test {key}")
    again = native.build_library(key, sources, "test {key}")
    assert made == [1] and first == again
    record = json.loads(first.with_suffix(".json").read_text())
    assert record["spec_key"] == key and record["key"] != key  # + compiler and flags
    assert record["library_sha256"] == native.cache._sha256(first)
    assert native.build_library("cd" * 32, sources, "test {key}") != first
    assert made == [1, 1]


KEY_SCRIPT = """
import delayshield as ds
from delayshield import native
from delayshield.systems import bicycle, unicycle
system = unicycle.make_system()
ctrl = ds.SafeController(system, unicycle.make_barrier(system), unicycle.nominal, delay=1,
                         backend="python", trace_nominal=True)
sc = bicycle.make_scenario()
two = ds.SafeController(sc.system, sc.barriers, sc.nominal, delay=2, backend="python",
                        trace_nominal=True)
print(native.spec_key(ctrl.step_spec()), native.spec_key(two.step_spec()))
"""


def test_the_key_is_the_same_in_fresh_processes():
    """Serialised functions (SX, and the MX/NLP functions of a two-input shield) key the
    build identically in two fresh processes, whatever their hash seeds."""
    procs = [subprocess.Popen([sys.executable, "-c", KEY_SCRIPT], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True,
                              env={**os.environ, "PYTHONHASHSEED": seed}) for seed in ("1", "2")]
    outs = []
    for proc in procs:
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err[-2000:]
        outs.append(out.split())
    assert outs[0] == outs[1] and len(outs[0]) == 2 and outs[0][0] != outs[0][1]


def test_the_key_follows_the_model_and_the_settings(paper):
    """Another margin or another sampling period is another build; the same is the same."""
    system, barrier = paper
    slower = unicycle.make_system(T=0.1)
    keys = [native.spec_key(ds.Shield(b, margin=m).filter_spec())
            for b, m in ((barrier, 0.0), (barrier, 0.01), (unicycle.make_barrier(slower), 0.0),
                         (unicycle.make_barrier(system), 0.0))]
    assert len(set(keys[:3])) == 3 and keys[3] == keys[0]


# ---------------------------------------------------------------- an attacker flipping a link
ATTACKER = r"""
import os, sys, time
link, targets, stop = sys.argv[1], sys.argv[2:4], sys.argv[4]
assert os.getuid() != 0
flips, k, end, tmp = 0, 0, time.monotonic() + 600, sys.argv[1] + ".next"
while not (flips % 256 == 0 and os.path.exists(stop)) and time.monotonic() < end:
    k ^= 1
    if os.path.lexists(tmp):
        os.remove(tmp)
    os.symlink(targets[k], tmp)
    os.replace(tmp, link)  # atomic: the link always exists, pointing one way or the other
    flips += 1
print(flips)
"""
RACE_SECONDS = float(os.environ.get("DELAYSHIELD_RACE_SECONDS", "2"))
RACE_LOADS = int(os.environ.get("DELAYSHIELD_RACE_LOADS", "60"))
"""The victim's loads, spread over RACE_SECONDS while the attacker flips the link: the CI
step runs the issue's version (200 loads in 10 s, see .ci/run); the default suite a 2 s
version with 60 loads (each load is a forked child, about 20-50 ms)."""


def _load_in_child(key, sources, signature, expected) -> dict:
    """``load_library`` in a forked child; what it loaded and whether it warned."""
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        try:
            os.close(read)
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                lib = native.load_library(key, sources, signature)
            got = {"warned": any("owned by uid 65534" in str(w.message) for w in caught),
                   "foreign": lib.signature != expected or hasattr(lib.cdll, "ds_evil"),
                   "folder": str(lib.path.parent)}
        except BaseException as exc:
            got = {"error": repr(exc)}
        finally:
            os.write(write, json.dumps(got).encode())
            os._exit(0)
    os.close(write)
    with os.fdopen(read, "rb") as fh:
        data = fh.read()
    os.waitpid(pid, 0)
    return json.loads(data or b'{"error": "the child died"}')


def _python_for(uid: int) -> str | None:
    """An interpreter that uid can run (the venv's may live in a folder it cannot read)."""
    for exe in (sys.executable, shutil.which("python3"), "/usr/bin/python3"):
        try:
            if exe and subprocess.run([exe, "-c", "pass"], user=uid, group=uid, extra_groups=[],
                                      cwd="/", capture_output=True, check=False).returncode == 0:
                return exe
        except OSError:
            continue
    return None


@needs_cc
@pytest.mark.skipif(os.geteuid() != 0, reason="the attacker must run as another uid: starting "
                    "it as uid 65534 needs root, and no second uid is available otherwise")
def test_an_attacker_flipping_a_link_on_the_path_never_gets_a_library_loaded(
        tmp_path, monkeypatch, template, paper):
    """Issue 18: a cache path through another user's folder and link; the attacker flips the
    link between our real cache and its own (a library with the expected signature and a
    matching manifest) while we load (200 times in 10 s in CI). 0 foreign loads; every load
    warns about the path and uses a private folder. (A cache that checked the resolved path
    and then dlopened the path loaded the attacker's library here.)"""
    python = _python_for(NOBODY)
    if python is None:
        pytest.skip("no Python interpreter is runnable as uid 65534")
    lib_name = template[0].name  # the tau = 1 build
    (key, _), signature = _spec_sources(paper)
    expected = _expected_signature(paper)
    base = Path(tempfile.mkdtemp(prefix="ds-race-"))  # reachable by the attacker
    try:
        os.chmod(base, 0o755)
        real = base / "real"
        real.mkdir(mode=0o755)
        _copy_template(real / "cache", template)
        attacker = base / "attacker"
        evil = attacker / "evil" / "cache"
        evil.mkdir(parents=True)
        _evil_library(evil / lib_name, expected)  # its constructor writes evil/MARKER
        record = json.loads((real / "cache" / lib_name).with_suffix(".json").read_text())
        record["library_sha256"] = native.cache._sha256(evil / lib_name)
        (evil / lib_name).with_suffix(".json").write_text(json.dumps(record))
        link = attacker / "link"
        link.symlink_to(real)
        for path in (attacker, attacker / "evil", evil, *evil.iterdir(), link):
            os.lchown(path, NOBODY, NOBODY)
        monkeypatch.setenv("DELAYSHIELD_CACHE_DIR", str(link / "cache"))
        private = _copy_template(tmp_path / "private", template)
        monkeypatch.setattr(native.cache, "_FRESH", {"dir": private})
        monkeypatch.setattr(native.cache, "_LOADED", {})

        def never():
            raise AssertionError("the private folder has the build: nothing to generate")

        stop = base / "stop"
        proc = subprocess.Popen([python, "-c", ATTACKER, str(link), str(real), str(evil.parent),
                                 str(stop)], user=NOBODY, group=NOBODY, extra_groups=[], cwd=base,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        foreign = warned = resolved_to_attacker = 0
        folders = set()
        start = time.monotonic()
        try:
            for k in range(RACE_LOADS):
                time.sleep(max(0.0, start + k * RACE_SECONDS / RACE_LOADS - time.monotonic()))
                # each load in a fresh child: it walks the path and meets the loader's name
                # table for the first time, as a new process would
                got = _load_in_child(key, never, signature, expected)
                assert "error" not in got, got
                warned += got["warned"]
                foreign += got["foreign"]
                folders.add(Path(got["folder"]))
                resolved_to_attacker += os.path.realpath(link).startswith(str(attacker))
            time.sleep(max(0.0, start + RACE_SECONDS - time.monotonic()))  # the full length
        finally:
            stop.touch()
            out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err[-2000:]
        flips = int(out.strip())
        assert flips > 100 and resolved_to_attacker > 0  # the attack was live all along
        assert foreign == 0 and not (evil / "MARKER").exists()
        assert warned == RACE_LOADS and folders == {private}
    finally:
        shutil.rmtree(base, ignore_errors=True)
