"""The verified build cache: native code is loaded only after its provenance is checked.

Security model (after OpenSSH's ``StrictModes``, pip's hashed cache and Python's
``__pycache__`` validation):

* the cache folder (``$DELAYSHIELD_CACHE_DIR``, else ``$XDG_CACHE_HOME/delayshield`` or
  ``~/.cache/delayshield``) is created with mode 0700; it, and every library and manifest
  in it, must be owned by the current user and not writable by group or others, must not
  be a symbolic link, and every folder above it must be owned by root or the user and not
  writable by others unless sticky (``/tmp``). A cache that fails these checks is never
  loaded from: the package warns once and builds into a fresh private folder instead;
* a build is compiled in a private temporary folder inside the cache and renamed into place
  (atomic), under a per-build file lock; next to each library ``ds_<key>.json`` records the
  SHA-256 of the library and of its sources. A library whose bytes do not match its
  manifest, or that has no manifest, is rebuilt, not loaded;
* after loading, the library's ``ds_signature()`` (source hash, dimensions, delay, mode,
  barrier count) must equal the expected text before any other function is called; a
  mismatch means a rebuild into a fresh private folder.

The checks guard against other local users and against corruption (truncated, zeroed or
foreign files). They cannot guard against code running as the same user, which could
change the package itself.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import hashlib
import json
import os
import shutil
import stat
import subprocess
import tempfile
import threading
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import CompilerNotFoundError, NativeLibraryError
from .build import BASE_CFLAGS as CFLAGS
from .build import c_files, check_sanitizer_runtime, compile_flags
from .sources import signature_source, source_key

__all__ = ["CFLAGS", "NativeLibrary", "build_library", "cache_dir", "find_compiler",
           "load_library"]


def find_compiler() -> str | None:
    """The C compiler to use: ``$CC`` if set, else the first of ``cc``, ``gcc``, ``clang``."""
    env = os.environ.get("CC")
    if env:
        return shutil.which(env) or (env if Path(env).exists() else None)
    for name in ("cc", "gcc", "clang"):
        path = shutil.which(name)
        if path:
            return path
    return None


def cache_dir() -> Path:
    """Where compiled libraries are kept: ``$DELAYSHIELD_CACHE_DIR`` or ``~/.cache/delayshield``."""
    env = os.environ.get("DELAYSHIELD_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "delayshield"


class _Insecure(Exception):
    """A provenance check failed (owner, mode, file type)."""


def _check_private(st: os.stat_result, path: Path, kind: str) -> None:
    uid = os.geteuid()
    if st.st_uid != uid:
        raise _Insecure(f"{kind} {path} is owned by uid {st.st_uid}, not by the current user "
                        f"(uid {uid})")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise _Insecure(f"{kind} {path} is writable by group or others "
                        f"(mode {stat.S_IMODE(st.st_mode):o})")


def _check_ancestors(folder: Path) -> None:
    """Every folder above ``folder``: owned by root or the user, not writable by others
    unless sticky (as OpenSSH checks the path to ``authorized_keys``)."""
    uid = os.geteuid()
    for parent in folder.resolve().parents:
        st = parent.stat()
        if st.st_uid not in (0, uid):
            raise _Insecure(f"folder {parent} above the cache is owned by uid {st.st_uid}")
        if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH) and not st.st_mode & stat.S_ISVTX:
            raise _Insecure(f"folder {parent} above the cache is writable by group or others "
                            "and not sticky")


def _prepare_folder(folder: Path) -> None:
    """Create ``folder`` 0700 if missing and check that it is private.

    Raises ``_Insecure`` for provenance failures and ``OSError`` when it cannot be made.
    """
    try:
        st = folder.lstat()
    except FileNotFoundError:
        folder.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        with contextlib.suppress(FileExistsError):
            folder.mkdir(mode=0o700)
        st = folder.lstat()
    if stat.S_ISLNK(st.st_mode):
        raise _Insecure(f"cache folder {folder} is a symbolic link")
    if not stat.S_ISDIR(st.st_mode):
        raise NotADirectoryError(f"cache folder {folder} is not a folder")
    _check_private(st, folder, "cache folder")
    _check_ancestors(folder)


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class _Verdict:
    ok: bool
    reason: str


def _verify(lib: Path, manifest: Path, sources_sha: str) -> _Verdict:
    """Is ``lib`` the intact, private build of these sources? (Provenance failures raise.)"""
    try:
        st = lib.lstat()
    except FileNotFoundError:
        return _Verdict(False, "not built yet")
    if not stat.S_ISREG(st.st_mode):
        raise _Insecure(f"{lib} is not a regular file")
    _check_private(st, lib, "library")
    try:
        mst = manifest.lstat()
    except FileNotFoundError:
        return _Verdict(False, "its manifest is missing")
    if not stat.S_ISREG(mst.st_mode):
        raise _Insecure(f"manifest {manifest} is not a regular file")
    _check_private(mst, manifest, "manifest")
    try:
        record = json.loads(manifest.read_text())
        expected_lib, expected_src = record["library_sha256"], record["sources_sha256"]
    except (OSError, ValueError, KeyError, TypeError):
        return _Verdict(False, "its manifest is unreadable")
    if expected_src != sources_sha:
        return _Verdict(False, "its manifest records other sources")
    if _sha256(lib) != expected_lib:
        return _Verdict(False, "its bytes do not match the manifest")
    return _Verdict(True, "verified")


@contextlib.contextmanager
def _file_lock(path: Path) -> Iterator[None]:
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (temporary file in the same folder, rename)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=path.suffix)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _build(folder: Path, key: str, sources: dict[str, str], compiler: str,
           lib: Path, manifest: Path) -> None:
    with tempfile.TemporaryDirectory(dir=folder, prefix=".build-") as tmp:
        for name, text in sources.items():
            (Path(tmp) / name).write_text(text)
        out = Path(tmp) / "lib.so"
        flags = compile_flags()
        cmd = [compiler, *flags, "-o", str(out), *c_files(sources), "-lm"]
        try:
            proc = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True, check=False)
        except OSError as exc:
            raise NativeLibraryError(f"cannot run the C compiler {compiler!r}: {exc}") from None
        if proc.returncode != 0:
            raise NativeLibraryError(f"compiling the native code failed:\n{proc.stderr[-4000:]}")
        os.chmod(out, 0o600)
        digest = _sha256(out)
        os.replace(out, lib)
    _write_private(manifest, json.dumps({
        "library_sha256": digest, "sources_sha256": key, "compiler": compiler,
        "cflags": list(flags)}, indent=1) + "\n")


class NativeLibrary:
    """A loaded, verified native library (one per path and process).

    It holds no work memory of its own: every caller creates a capsule
    (:class:`~delayshield.native.caller.FilterCall`), so calls need no lock.

    Attributes
    ----------
    path : Path
        The library file.
    key : str
        SHA-256 of its sources and build command.
    signature : str
        What its ``ds_signature()`` returned (checked equal to the expected text).
    cdll : ctypes.PyDLL
        The one handle of the library: every call of its code goes through it (nothing
        opens it again by its path). ``ctypes.PyDLL`` keeps the interpreter lock during a
        call (the calls take microseconds).
    """

    def __init__(self, path: Path, key: str, signature: str, cdll: ctypes.CDLL) -> None:
        self.path = path
        self.key = key
        self.signature = signature
        self.cdll = cdll

    def function(self, name: str, argtypes: list[Any], restype: Any) -> Any:
        """The C function ``name`` with its ctypes signature set."""
        fn = getattr(self.cdll, name)
        fn.argtypes = argtypes
        fn.restype = restype
        return fn

    def __repr__(self) -> str:
        return f"NativeLibrary({str(self.path)!r})"


_LOADED: dict[tuple[str, str], NativeLibrary] = {}
_LOADED_GUARD = threading.Lock()
_WARNED: set[str] = set()
_FRESH: dict[str, Path] = {}


def _warn_once(message: str) -> None:
    if message not in _WARNED:
        _WARNED.add(message)
        warnings.warn(message, RuntimeWarning, stacklevel=4)


def _fresh_folder() -> Path:
    """A private folder for this process's builds when the cache cannot be trusted."""
    folder = _FRESH.get("dir")
    if folder is None or not folder.is_dir():
        folder = Path(tempfile.mkdtemp(prefix="delayshield-native-"))
        _FRESH["dir"] = folder
    return folder


def _open(path: Path, expected: str, key: str) -> NativeLibrary:
    try:
        cdll = ctypes.PyDLL(str(path))
    except OSError as exc:
        raise NativeLibraryError(f"cannot load the native library {path}: {exc}") from None
    try:
        sig = cdll.ds_signature
    except AttributeError:
        raise NativeLibraryError(f"{path} has no ds_signature(): not a delayshield build") from None
    sig.argtypes = []
    sig.restype = ctypes.c_char_p
    got = (sig() or b"").decode("utf-8", "replace")
    if got != expected:
        raise NativeLibraryError(f"{path} has the signature {got!r}, expected {expected!r}")
    return NativeLibrary(path, key, got, cdll)


def _prepared(sources: dict[str, str], signature: str,
              compiler: str | None) -> tuple[str, str, str, dict[str, str]]:
    cc = compiler or find_compiler()
    if cc is None:
        raise CompilerNotFoundError(
            "no C compiler found (looked for $CC, cc, gcc, clang); the compiled backend needs one")
    key = source_key(sources, (cc, *compile_flags()))
    expected = signature.format(key=key)
    return cc, key, expected, {**sources, "ds_signature.c": signature_source(expected)}


def build_library(sources: dict[str, str], signature: str, *,
                  compiler: str | None = None) -> Path:
    """Make sure a verified build of ``sources`` is in the cache; return its path.

    Nothing is loaded (for tools and tests that inspect the cache). Arguments and errors as
    :func:`load_library`; a cache that fails the provenance checks raises
    :class:`~delayshield.errors.NativeLibraryError` here instead of being worked around.
    """
    cc, key, _, full = _prepared(sources, signature, compiler)
    folder = cache_dir()
    try:
        _prepare_folder(folder)
        name = f"ds_{key[:32]}"
        lib, manifest = folder / f"{name}.so", folder / f"{name}.json"
        with _file_lock(folder / f"{name}.lock"):
            if not _verify(lib, manifest, key).ok:
                _build(folder, key, full, cc, lib, manifest)
        return lib
    except (_Insecure, OSError) as exc:
        raise NativeLibraryError(f"the native build cache {folder} cannot be used: {exc}") from None


def load_library(sources: dict[str, str], signature: str, *,
                 compiler: str | None = None) -> NativeLibrary:
    """Build (or find in the verified cache) and load the library of ``sources``.

    Parameters
    ----------
    sources : dict
        ``{filename: text}`` from :func:`~delayshield.native.sources.generate_sources`.
    signature : str
        The expected ``ds_signature()`` text, with the placeholder ``{key}`` for the source
        hash (filled in here).
    compiler : str, optional
        Path of the C compiler; default :func:`find_compiler`.

    Raises
    ------
    CompilerNotFoundError
        If no compiler is available.
    NativeLibraryError
        If the cache folder cannot be used (named in the message), the build fails, or the
        built library fails its checks.
    """
    cc, key, expected, full = _prepared(sources, signature, compiler)
    check_sanitizer_runtime()
    with _LOADED_GUARD:
        folder = cache_dir()
        cached = _LOADED.get((str(folder), key))
        if cached is not None:
            return cached
        try:
            _prepare_folder(folder)
            lib = _load_from(folder, key, full, cc, expected)
        except _Insecure as exc:
            _warn_once(f"delayshield: not loading native code from {folder}: {exc}; building "
                       "into a fresh private folder instead")
            lib = _load_from(_fresh_folder(), key, full, cc, expected)
        except NativeLibraryError as exc:
            if "signature" not in str(exc):
                raise
            _warn_once(f"delayshield: {exc}; rebuilding into a fresh private folder")
            lib = _load_from(_fresh_folder(), key, full, cc, expected)
        except OSError as exc:
            raise NativeLibraryError(
                f"the native build cache {folder} cannot be used ({exc}); set "
                "DELAYSHIELD_CACHE_DIR to a private, writable folder") from None
        _LOADED[(str(folder), key)] = lib
        return lib


def _load_from(folder: Path, key: str, sources: dict[str, str], cc: str,
               expected: str) -> NativeLibrary:
    name = f"ds_{key[:32]}"
    lib, manifest = folder / f"{name}.so", folder / f"{name}.json"
    with _file_lock(folder / f"{name}.lock"):
        verdict = _verify(lib, manifest, key)
        if not verdict.ok:
            _build(folder, key, sources, cc, lib, manifest)
            verdict = _verify(lib, manifest, key)
            if not verdict.ok:  # pragma: no cover - only if the folder changes under us
                raise NativeLibraryError(f"the freshly built {lib} fails its check: "
                                         f"{verdict.reason}")
        try:
            return _open(lib, expected, key)
        except NativeLibraryError:
            # a forged or foreign manifest: drop the entry so the next process rebuilds it
            for path in (lib, manifest):
                with contextlib.suppress(OSError):
                    path.unlink()
            raise
