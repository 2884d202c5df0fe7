"""How the native sources are compiled: flags, the files to compile, the sanitizer build.

The flags are part of the cache key (:func:`~delayshield.native.sources.source_key` hashes
the build command) and the sanitizers are named in the library's signature, so a sanitized
and a plain build never share a cache entry, and a library is never loaded under the other
configuration.

Sanitizer build (for tests and CI, never for production): set
``DELAYSHIELD_SANITIZE=address,undefined`` (or one of them) and run Python with the
sanitizer runtime preloaded, because CPython itself is not instrumented::

    LD_PRELOAD="$(gcc -print-file-name=libasan.so) $(gcc -print-file-name=libubsan.so)" \\
    ASAN_OPTIONS=detect_leaks=0:abort_on_error=1 \\
    UBSAN_OPTIONS=halt_on_error=1:abort_on_error=1:print_stacktrace=1 \\
    DELAYSHIELD_SANITIZE=address,undefined python ...

Every generated library (CasADi's code and the runtime) is then compiled with
``-fsanitize=... -fno-omit-frame-pointer -fno-sanitize-recover=undefined -g``: any
out-of-bounds access, use after free or undefined behaviour in native code aborts the
process with a report instead of corrupting memory.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import NativeLibraryError

__all__ = [
    "BASE_CFLAGS",
    "MAX_CAPSULES",
    "SANITIZERS",
    "SANITIZE_ENV",
    "c_files",
    "check_sanitizer_runtime",
    "compile_flags",
    "sanitizers",
]

BASE_CFLAGS = ("-O2", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math", "-std=c99")
"""Flags of every build (``-ffp-contract=off -fno-fast-math``: the same floating-point
operations as the Python path, bit for bit)."""

MAX_CAPSULES = 1024
"""Memory slots of each generated function with memory (CasADi's ``nlpsol``) in a cached
build: how many capsules of one library can be alive at once (``CASADI_MAX_NUM_THREADS``)."""

SANITIZE_ENV = "DELAYSHIELD_SANITIZE"
SANITIZERS = ("address", "undefined")
"""The sanitizers ``DELAYSHIELD_SANITIZE`` may name (comma-separated)."""

_RUNTIME_LIBS = {"address": "libasan", "undefined": "libubsan"}


def sanitizers() -> tuple[str, ...]:
    """The sanitizers requested by ``$DELAYSHIELD_SANITIZE`` (sorted; empty when unset).

    Raises
    ------
    NativeLibraryError
        If it names a sanitizer other than ``address`` and ``undefined``.
    """
    raw = os.environ.get(SANITIZE_ENV, "").strip()
    if not raw:
        return ()
    names = sorted({part.strip() for part in raw.split(",") if part.strip()})
    unknown = [n for n in names if n not in SANITIZERS]
    if unknown:
        raise NativeLibraryError(
            f"{SANITIZE_ENV}={raw!r} names {unknown}; expected a comma-separated subset of "
            f"{list(SANITIZERS)}")
    return tuple(names)


def compile_flags() -> tuple[str, ...]:
    """The compiler flags of a cached build (before ``-o`` and the files)."""
    flags = [*BASE_CFLAGS, f"-DCASADI_MAX_NUM_THREADS={MAX_CAPSULES}"]
    san = sanitizers()
    if san:
        flags += [f"-fsanitize={','.join(san)}", "-fno-omit-frame-pointer", "-g"]
        if "undefined" in san:
            flags.append("-fno-sanitize-recover=undefined")
    return tuple(flags)


def c_files(sources: dict[str, str]) -> list[str]:
    """The translation units among ``sources`` (sorted, so the command is reproducible)."""
    return sorted(name for name in sources if name.endswith(".c"))


def check_sanitizer_runtime() -> None:
    """A sanitized library needs its runtime loaded first: refuse clearly if it is not.

    Raises
    ------
    NativeLibraryError
        If ``$DELAYSHIELD_SANITIZE`` asks for a sanitizer whose runtime is not mapped into
        this process (it must be in ``LD_PRELOAD``).
    """
    san = sanitizers()
    if not san:
        return
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:  # pragma: no cover - not Linux: let the loader report it
        return
    missing = [name for name in san if _RUNTIME_LIBS[name] not in maps]
    if missing:
        libs = " ".join(f"$(gcc -print-file-name={_RUNTIME_LIBS[n]}.so)" for n in san)
        raise NativeLibraryError(
            f"{SANITIZE_ENV} asks for {list(san)} but the runtime of {missing} is not loaded; "
            f'run Python with LD_PRELOAD="{libs}" (see delayshield.native.build)')
