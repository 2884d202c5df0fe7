"""The verified build cache: native code is loaded only after its provenance is checked.

Threat model: other local users (and corrupted files). A safety filter is only as
trustworthy as the binary it runs, so the package must never load a library that another
user could have written or swapped in, even for an instant. Code running as the same user
is out of scope: it could as well change the package itself.

* **The path** (``$DELAYSHIELD_CACHE_DIR``, else ``$XDG_CACHE_HOME/delayshield`` or
  ``~/.cache/delayshield``) is walked component by component as written, never through
  its resolved form: each folder is opened with ``O_NOFOLLOW | O_DIRECTORY`` relative to
  the descriptor of the one above and checked on that descriptor (``fstat``). Every folder
  on the way must be owned by root or the current user and not writable by group or
  others unless sticky (``/tmp``); the cache folder itself must be owned by the user, not
  writable by group or others, and must not be a symbolic link (it is created 0700 where
  missing, as are missing folders above it). A symbolic link on the way is followed only
  if it is owned by root or by the user (``/var/run -> /run``, a home folder moved to
  another disc), and the path it names is checked the same way, component by component;
  a link owned by another user (who could repoint it at any time) makes the path
  unusable, as does a folder of another user or a writable one. An unusable path is never
  loaded from: the package warns once and builds into a fresh private folder
  (``tempfile.mkdtemp``, checked the same way).
* **Everything after the walk goes through the folder's descriptor**, never through the
  path again (``openat``-style calls with ``dir_fd``): the lock file, the build (a private
  sub-folder whose descriptor is the compiler's working directory, renamed into place
  atomically under a per-build file lock), the manifests and the libraries. Swapping a
  link or a folder on the path after the walk changes nothing for this process.
* **A library is loaded from the descriptor that was checked**: it is opened with
  ``O_NOFOLLOW``; owner, mode and file type are checked on that descriptor (``fstat``);
  its SHA-256 is computed from bytes read from that descriptor and compared with its
  manifest (``ds_<key>.json``, read through a descriptor checked the same way, recording
  the key, the library's and the sources' SHA-256); and ``dlopen`` opens that same file
  through ``/proc/self/fd/N``. Nothing can be swapped in between: the descriptor names the
  inode that was hashed, and only its owner (the user) can write to it. A library whose
  bytes do not match its manifest, or that has no manifest, is rebuilt, not loaded.
* **After loading**, the library's ``ds_signature()`` (key, dimensions, delay, mode,
  barrier count) must equal the expected text before any other function is called; a
  mismatch drops the entry and rebuilds into a fresh private folder.

The key of a build (:func:`~delayshield.native.sources.spec_key`) is computed from the
serialised symbolic functions, the settings, the package's native code, the compiler and
its flags *before* any C is generated: a warm cache generates nothing (``sources`` is a
factory called only on a miss).

The design follows OpenSSH's ``StrictModes`` (every component of the path), pip's hashed
cache (manifests) and the ``openat``/``O_NOFOLLOW`` discipline of privileged programs
(check the object you hold, not a name). Linux only (``/proc/self/fd``, ``fcntl``).
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import hashlib
import json
import os
import secrets
import shutil
import stat
import subprocess
import tempfile
import threading
import warnings
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .._casadi_lock import CASADI_LOCK
from ..errors import CompilerNotFoundError, NativeLibraryError
from .build import BASE_CFLAGS as CFLAGS
from .build import c_files, check_sanitizer_runtime, compile_flags, compiler_env
from .sources import signature_source, source_key

__all__ = ["CFLAGS", "NativeLibrary", "SourceFactory", "build_library", "cache_dir",
           "find_compiler", "load_library"]

SourceFactory = Mapping[str, str] | Callable[[], Mapping[str, str]]
"""The C sources of a build, ``{filename: text}``, or a function that generates them (called
only when the cache has no verified build for the key)."""

# O_PATH: a folder on the way may be searchable but not readable (0711); the descriptor
# is only used as the anchor of *at() calls and for fstat
_DIR_FLAGS = getattr(os, "O_PATH", os.O_RDONLY) | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC
_LIST_FLAGS = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC
_READ_FLAGS = os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK
_NEW_FLAGS = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
_MAX_LINKS = 40  # as the kernel's ELOOP limit
_MAX_MANIFEST = 1 << 20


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
    """A provenance check failed (owner, mode, file type, a component of the path)."""


def _check_private(st: os.stat_result, path: Any, kind: str) -> None:
    uid = os.geteuid()
    if st.st_uid != uid:
        raise _Insecure(f"{kind} {path} is owned by uid {st.st_uid}, not by the current user "
                        f"(uid {uid})")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise _Insecure(f"{kind} {path} is writable by group or others "
                        f"(mode {stat.S_IMODE(st.st_mode):o})")


def _check_on_path(st: os.stat_result, shown: str) -> None:
    """A folder above the cache: owned by root or the user, not writable by group or
    others unless sticky (as OpenSSH checks the path to ``authorized_keys``)."""
    if st.st_uid not in (0, os.geteuid()):
        raise _Insecure(f"folder {shown} on the cache path is owned by uid {st.st_uid} "
                        "(another user)")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH) and not st.st_mode & stat.S_ISVTX:
        raise _Insecure(f"folder {shown} on the cache path is writable by group or others "
                        f"and not sticky (mode {stat.S_IMODE(st.st_mode):o})")


def _open_folder(path: Path, *, create: bool) -> int:
    """Open the folder ``path`` as written, one checked component at a time; return a
    descriptor of the (private) folder.

    Raises ``_Insecure`` when a component fails its check and ``OSError`` when the folder
    cannot be made or opened.
    """
    text = os.fspath(path)
    if not os.path.isabs(text):
        text = os.path.join(os.getcwd(), text)
    parts = deque(p for p in text.split("/") if p not in ("", "."))
    if not parts:
        raise _Insecure("the cache folder cannot be the root folder")
    uid = os.geteuid()
    fd = os.open("/", _DIR_FLAGS)
    shown = ""
    links = 0
    try:
        _check_on_path(os.fstat(fd), "/")
        while parts:
            name = parts.popleft()
            last = not parts
            here = f"{shown}/{name}"
            if name != "..":
                try:
                    st = os.stat(name, dir_fd=fd, follow_symlinks=False)
                except FileNotFoundError:
                    if not create:
                        raise
                    with contextlib.suppress(FileExistsError):
                        os.mkdir(name, 0o700, dir_fd=fd)
                    st = os.stat(name, dir_fd=fd, follow_symlinks=False)
                if stat.S_ISLNK(st.st_mode):
                    if last:
                        raise _Insecure(f"cache folder {path} is a symbolic link")
                    if st.st_uid not in (0, uid):
                        raise _Insecure(
                            f"symbolic link {here} on the cache path is owned by uid "
                            f"{st.st_uid} (another user, who could point it elsewhere)")
                    links += 1
                    if links > _MAX_LINKS:
                        raise _Insecure(f"too many symbolic links on the cache path {path}")
                    target = os.readlink(name, dir_fd=fd)
                    parts.extendleft(reversed([p for p in target.split("/")
                                               if p not in ("", ".")]))
                    if target.startswith("/"):
                        os.close(fd)
                        fd = os.open("/", _DIR_FLAGS)
                        shown = ""
                        _check_on_path(os.fstat(fd), "/")
                    continue
                if not stat.S_ISDIR(st.st_mode):
                    raise NotADirectoryError(errno.ENOTDIR, "not a folder", here)
            try:
                new = os.open(name, _DIR_FLAGS, dir_fd=fd)
            except OSError as exc:
                if exc.errno in (errno.ELOOP, errno.ENOTDIR):
                    raise _Insecure(f"{here} on the cache path changed while it was being "
                                    "checked") from None
                raise
            os.close(fd)
            fd = new
            shown = here if name != ".." else (shown.rsplit("/", 1)[0] or "")
            st = os.fstat(fd)
            if last:
                _check_private(st, path, "cache folder")
            else:
                _check_on_path(st, shown or "/")
        return fd
    except BaseException:
        os.close(fd)
        raise


@contextlib.contextmanager
def _folder(path: Path, *, create: bool = True) -> Iterator[int]:
    fd = _open_folder(path, create=create)
    try:
        yield fd
    finally:
        os.close(fd)


def _sha256_fd(fd: int) -> str:
    digest = hashlib.sha256()
    offset = 0
    while True:
        block = os.pread(fd, 1 << 20, offset)
        if not block:
            return digest.hexdigest()
        digest.update(block)
        offset += len(block)


def _sha256(path: Path) -> str:
    """SHA-256 of a file (for tools and tests; the cache itself hashes descriptors)."""
    fd = os.open(path, _READ_FLAGS)
    try:
        return _sha256_fd(fd)
    finally:
        os.close(fd)


def _open_checked(dfd: int, name: str, shown: Path, kind: str) -> int | None:
    """A descriptor of the regular, private file ``name`` in the folder ``dfd``, or None if
    there is none. Never follows a link; the checks are made on the descriptor."""
    try:
        fd = os.open(name, _READ_FLAGS, dir_fd=dfd)
    except FileNotFoundError:
        return None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise _Insecure(f"{kind} {shown} is not a regular file (a symbolic link)") from None
        raise _Insecure(f"{kind} {shown} cannot be opened: {exc.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise _Insecure(f"{kind} {shown} is not a regular file")
        _check_private(st, shown, kind)
    except BaseException:
        os.close(fd)
        raise
    return fd


@dataclass(frozen=True)
class _Verdict:
    ok: bool
    reason: str
    fd: int | None = None
    record: dict[str, Any] | None = None


def _verify(dfd: int, folder: Path, name: str, build_key: str) -> _Verdict:
    """Is ``name.so`` the intact, private build of ``build_key``? On success the verdict
    holds the descriptor that was hashed (the caller loads and closes it). Provenance
    failures raise ``_Insecure``."""
    lib = folder / f"{name}.so"
    fd = _open_checked(dfd, f"{name}.so", lib, "library")
    if fd is None:
        return _Verdict(False, "not built yet")
    keep = False
    try:
        mfd = _open_checked(dfd, f"{name}.json", folder / f"{name}.json", "manifest")
        if mfd is None:
            return _Verdict(False, "its manifest is missing")
        try:
            raw = os.pread(mfd, _MAX_MANIFEST, 0)
        finally:
            os.close(mfd)
        try:
            record = json.loads(raw.decode("utf-8"))
            expected_lib, expected_key = record["library_sha256"], record["key"]
        except (ValueError, KeyError, TypeError, UnicodeDecodeError):
            return _Verdict(False, "its manifest is unreadable")
        if expected_key != build_key:
            return _Verdict(False, "its manifest records another build")
        if _sha256_fd(fd) != expected_lib:
            return _Verdict(False, "its bytes do not match the manifest")
        keep = True
        return _Verdict(True, "verified", fd, record)
    finally:
        if not keep:
            os.close(fd)


@contextlib.contextmanager
def _file_lock(dfd: int, name: str) -> Iterator[None]:
    fd = os.open(name, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600,
                 dir_fd=dfd)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _write_new(dfd: int, name: str, data: bytes) -> None:
    fd = os.open(name, _NEW_FLAGS, 0o600, dir_fd=dfd)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_private(dfd: int, name: str, data: bytes) -> None:
    """Write ``name`` in the folder ``dfd`` atomically (a new file, then a rename)."""
    tmp = f".tmp-{secrets.token_hex(8)}-{name}"
    try:
        _write_new(dfd, tmp, data)
        os.rename(tmp, name, src_dir_fd=dfd, dst_dir_fd=dfd)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp, dir_fd=dfd)
        raise


def _compiler_identity(cc: str) -> str:
    """The compiler as the key sees it: its resolved path, size and modification time (as
    ccache checks it), so that an upgraded compiler makes new builds."""
    real = os.path.realpath(cc)
    try:
        st = os.stat(real)
    except OSError:
        return real
    return f"{real}:{st.st_size}:{st.st_mtime_ns}"


def _build(dfd: int, folder: Path, name: str, record: dict[str, Any],
           sources: dict[str, str], cc: str) -> None:
    """Compile ``sources`` in a private sub-folder of ``dfd`` and rename the library and its
    manifest into place. The compiler works in that sub-folder through its descriptor."""
    sub = f".build-{secrets.token_hex(8)}"
    os.mkdir(sub, 0o700, dir_fd=dfd)
    try:
        bfd = os.open(sub, _LIST_FLAGS, dir_fd=dfd)
        try:
            _check_private(os.fstat(bfd), folder / sub, "build folder")
            for fname, text in sources.items():
                _write_new(bfd, fname, text.encode())
            cmd = [cc, *record["cflags"], "-o", "lib.so", *c_files(sources), "-lm"]
            try:
                proc = subprocess.run(cmd, cwd=f"/proc/self/fd/{bfd}", pass_fds=(bfd,),
                                      capture_output=True, text=True, check=False,
                                      env=compiler_env())
            except OSError as exc:
                raise NativeLibraryError(
                    f"cannot run the C compiler {cc!r}: {exc}") from None
            if proc.returncode != 0:
                raise NativeLibraryError(
                    f"compiling the native code failed:\n{proc.stderr[-4000:]}")
            out = _open_checked(bfd, "lib.so", folder / sub / "lib.so", "library")
            if out is None:
                raise NativeLibraryError(f"the C compiler {cc!r} wrote no library")
            try:
                os.fchmod(out, 0o600)
                digest = _sha256_fd(out)
            finally:
                os.close(out)
            os.rename("lib.so", f"{name}.so", src_dir_fd=bfd, dst_dir_fd=dfd)
        finally:
            with contextlib.suppress(OSError):
                for entry in os.listdir(bfd):
                    os.unlink(entry, dir_fd=bfd)
            os.close(bfd)
    finally:
        with contextlib.suppress(OSError):
            os.rmdir(sub, dir_fd=dfd)
    _write_private(dfd, f"{name}.json", (json.dumps(
        {**record, "library_sha256": digest}, indent=1) + "\n").encode())


class NativeLibrary:
    """A loaded, verified native library (one per build and process).

    It holds no work memory of its own: every caller creates a capsule
    (:class:`~delayshield.native.caller.FilterCall`), so calls need no lock.

    Attributes
    ----------
    path : Path
        The library file (for messages and tools: it was loaded from its checked
        descriptor, never from this path).
    key : str
        The build's key (the spec's key, the compiler and its flags).
    signature : str
        What its ``ds_signature()`` returned (checked equal to the expected text).
    cdll : ctypes.PyDLL
        The one handle of the library: every call of its code goes through it (nothing
        opens it again by its path; it was loaded from its checked descriptor).
        ``ctypes.PyDLL`` keeps the interpreter lock during a call (the calls take
        microseconds).
    manifest : dict
        The manifest the library was verified against (key, hashes, size of the sources,
        compiler and flags).
    sources : dict or None
        The C sources, when this process generated them (a cache miss); None when a
        verified build was found (nothing was generated).
    """

    def __init__(self, path: Path, key: str, signature: str, cdll: ctypes.CDLL,
                 manifest: dict[str, Any] | None = None,
                 sources: dict[str, str] | None = None) -> None:
        self.path = path
        self.key = key
        self.signature = signature
        self.cdll = cdll
        self.manifest = manifest or {}
        self.sources = sources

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
_FRESH: dict[str, Any] = {}
_FD_NAMES: dict[int, int] = {}


def _warn_once(message: str) -> None:
    if message not in _WARNED:
        _WARNED.add(message)
        warnings.warn(message, RuntimeWarning, stacklevel=4)


def _fresh_folder() -> Path:
    """A private folder for this process's builds when the cache cannot be trusted."""
    folder = _FRESH.get("dir")
    if folder is not None:
        try:
            with _folder(folder, create=False):
                return Path(folder)
        except (OSError, _Insecure):
            pass
    folder = Path(tempfile.mkdtemp(prefix="delayshield-native-"))
    _FRESH["dir"] = folder
    return folder


def _dlopen(fd: int, shown: Path) -> ctypes.CDLL:
    """``dlopen`` the file open as ``fd`` through ``/proc/self/fd``.

    The dynamic loader treats a name it has loaded before as that library, so a descriptor
    number used for an earlier load is spelled differently (the ``k``-th time with the bits
    of ``k`` as ``./`` and ``../fd/`` components: ``/proc/self/fd/../fd/./N``): each load
    names exactly the descriptor that was checked.
    """
    uses = _FD_NAMES.get(fd, 0)
    _FD_NAMES[fd] = uses + 1
    spelled = "".join("../fd/" if bit == "1" else "./" for bit in f"{uses:b}") if uses else ""
    name = f"/proc/self/fd/{spelled}{fd}"
    if not os.path.exists(name):
        raise NativeLibraryError(
            f"cannot load {shown} from its checked descriptor: /proc/self/fd is not "
            "available (is /proc mounted?)")
    try:
        return ctypes.PyDLL(name)
    except OSError as exc:
        raise NativeLibraryError(f"cannot load the native library {shown}: {exc}") from None


def _open(fd: int, path: Path, expected: str, key: str, manifest: dict[str, Any],
          sources: dict[str, str] | None) -> NativeLibrary:
    cdll = _dlopen(fd, path)
    try:
        sig = cdll.ds_signature
    except AttributeError:
        raise NativeLibraryError(f"{path} has no ds_signature(): not a delayshield build") from None
    sig.argtypes = []
    sig.restype = ctypes.c_char_p
    got = (sig() or b"").decode("utf-8", "replace")
    if got != expected:
        raise NativeLibraryError(f"{path} has the signature {got!r}, expected {expected!r}")
    return NativeLibrary(path, key, got, cdll, manifest, sources)


@dataclass
class _Job:
    """One build request: the key, the expected signature and the sources (generated at most
    once, and only on a miss)."""

    key: str
    build_key: str
    expected: str
    cc: str
    flags: tuple[str, ...]
    factory: SourceFactory
    generated: dict[str, str] | None = None

    @property
    def name(self) -> str:
        return f"ds_{self.build_key[:32]}"

    def sources(self) -> dict[str, str]:
        if self.generated is None:
            made = self.factory() if callable(self.factory) else self.factory
            bad = [k for k in made if not k or "/" in k or k.startswith(".") or "\0" in k]
            if bad:
                raise NativeLibraryError(f"source file names must be plain names, got {bad}")
            self.generated = {k: v for k, v in made.items() if k != "ds_signature.c"}
        return self.generated

    def record(self) -> tuple[dict[str, Any], dict[str, str]]:
        """The manifest (without the library's hash) and the files to compile."""
        src = self.sources()
        full = {**src, "ds_signature.c": signature_source(self.expected)}
        return {"key": self.build_key, "spec_key": self.key, "sources_sha256": source_key(src),
                "sources_bytes": sum(len(t.encode()) for t in src.values()),
                "compiler": self.cc, "cflags": list(self.flags)}, full


def _job(key: str, sources: SourceFactory, signature: str, compiler: str | None) -> _Job:
    cc = compiler or find_compiler()
    if cc is None:
        raise CompilerNotFoundError(
            "no C compiler found (looked for $CC, cc, gcc, clang); the compiled backend needs one")
    if not (isinstance(key, str) and len(key) == 64 and all(c in "0123456789abcdef" for c in key)):
        raise NativeLibraryError(f"the build key must be a SHA-256 in hex, got {key!r}")
    flags = compile_flags()
    digest = hashlib.sha256()
    for part in ("delayshield-build", key, _compiler_identity(cc), *flags):
        digest.update(part.encode() + b"\0")
    build_key = digest.hexdigest()
    return _Job(key, build_key, signature.format(key=build_key), cc, flags, sources)


def _ensure_built(dfd: int, folder: Path, job: _Job) -> _Verdict:
    """Verify the build of ``job`` in the folder ``dfd``, building it on a miss (under the
    build's lock). Returns the verdict with the checked descriptor."""
    with _file_lock(dfd, f"{job.name}.lock"):
        verdict = _verify(dfd, folder, job.name, job.build_key)
        if not verdict.ok:
            record, full = job.record()
            _build(dfd, folder, job.name, record, full, job.cc)
            verdict = _verify(dfd, folder, job.name, job.build_key)
            if not verdict.ok:  # pragma: no cover - only if the folder changes under us
                raise NativeLibraryError(f"the freshly built {folder / job.name}.so fails "
                                         f"its check: {verdict.reason}")
        return verdict


def build_library(key: str, sources: SourceFactory, signature: str, *,
                  compiler: str | None = None) -> Path:
    """Make sure a verified build of ``key`` is in the cache; return its path.

    Nothing is loaded (for tools and tests that inspect the cache). Arguments and errors as
    :func:`load_library`; a cache that fails the provenance checks raises
    :class:`~delayshield.errors.NativeLibraryError` here instead of being worked around.
    """
    with CASADI_LOCK:
        job = _job(key, sources, signature, compiler)
        folder = cache_dir()
        try:
            with _folder(folder) as dfd:
                verdict = _ensure_built(dfd, folder, job)
                assert verdict.fd is not None
                os.close(verdict.fd)
                return folder / f"{job.name}.so"
        except (_Insecure, OSError) as exc:
            raise NativeLibraryError(
                f"the native build cache {folder} cannot be used: {exc}") from None


def load_library(key: str, sources: SourceFactory, signature: str, *,
                 compiler: str | None = None) -> NativeLibrary:
    """Find in the verified cache (or build) and load the library of ``key``.

    Parameters
    ----------
    key : str
        SHA-256 (hex) of everything the sources are generated from
        (:func:`~delayshield.native.sources.spec_key`); the compiler and its flags are
        added here.
    sources : dict or callable
        ``{filename: text}`` from :func:`~delayshield.native.sources.generate_sources`, or
        a function returning it: called only when no verified build of ``key`` exists, so
        that a warm cache generates no code.
    signature : str
        The expected ``ds_signature()`` text, with the placeholder ``{key}`` for the build
        key (filled in here).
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
    with CASADI_LOCK:
        job = _job(key, sources, signature, compiler)
        check_sanitizer_runtime()
        with _LOADED_GUARD:
            folder = cache_dir()
            cached = _LOADED.get((str(folder), job.build_key))
            if cached is not None:
                return cached
            try:
                lib = _load_from(folder, job)
            except _Insecure as exc:
                _warn_once(f"delayshield: not loading native code from {folder}: {exc}; building "
                           "into a fresh private folder instead")
                lib = _load_fresh(job)
            except NativeLibraryError as exc:
                if "signature" not in str(exc):
                    raise
                _warn_once(f"delayshield: {exc}; rebuilding into a fresh private folder")
                lib = _load_fresh(job)
            except OSError as exc:
                raise NativeLibraryError(
                    f"the native build cache {folder} cannot be used ({exc}); set "
                    "DELAYSHIELD_CACHE_DIR to a private, writable folder") from None
            _LOADED[(str(folder), job.build_key)] = lib
            return lib


def _load_fresh(job: _Job) -> NativeLibrary:
    try:
        return _load_from(_fresh_folder(), job)
    except (_Insecure, OSError) as exc:
        raise NativeLibraryError(f"no private folder for native builds: {exc}") from None


def _load_from(folder: Path, job: _Job) -> NativeLibrary:
    with _folder(folder) as dfd:
        verdict = _ensure_built(dfd, folder, job)
        assert verdict.fd is not None and verdict.record is not None
        lib = folder / f"{job.name}.so"
        try:
            return _open(verdict.fd, lib, job.expected, job.build_key, verdict.record,
                         job.generated)
        except NativeLibraryError:
            # a forged or foreign manifest: drop the entry so the next process rebuilds it
            for entry in (f"{job.name}.so", f"{job.name}.json"):
                with contextlib.suppress(OSError):
                    os.unlink(entry, dir_fd=dfd)
            raise
        finally:
            os.close(verdict.fd)
