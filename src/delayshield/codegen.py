"""Deprecated: the first release's ``delayshield.codegen`` (removed in 0.2.0 unannounced).

The native code moved to :mod:`delayshield.native` (a plain spec in, verified native code
out). This module serves the first release's names for one more release, each with a
``DeprecationWarning``, and goes in 0.4.0:

* ``export_c(controller, path)``: :meth:`SafeController.export_c(path)
  <delayshield.controller.SafeController.export_c>`;
* ``generate_sources(controller)``:
  ``delayshield.native.generate_sources(controller.step_spec())``;
* ``find_compiler()``, ``cache_dir()``: :func:`delayshield.native.find_compiler`,
  :func:`delayshield.native.cache_dir`;
* ``CompilerNotFoundError``: :class:`delayshield.errors.CompilerNotFoundError`.

``NativeStep`` has no replacement with the same interface: the compiled step is built by
``SafeController(..., backend="compiled")`` and the compiled filter by
:meth:`Shield.compile() <delayshield.shield.Shield.compile>`.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

from ._casadi_lock import casadi_guarded
from .errors import CompilerNotFoundError

__all__ = ["CompilerNotFoundError", "cache_dir", "export_c", "find_compiler",
           "generate_sources"]


def _deprecated(old: str, new: str) -> None:
    warnings.warn(f"delayshield.codegen.{old} is deprecated and will be removed in 0.4.0: "
                  f"use {new}", DeprecationWarning, stacklevel=3)


@casadi_guarded
def export_c(controller: Any, path: str | Path) -> list[Path]:
    """Deprecated: ``controller.export_c(path)``."""
    _deprecated("export_c(controller, path)", "controller.export_c(path)")
    return list(controller.export_c(path))


@casadi_guarded
def generate_sources(controller: Any) -> dict[str, str]:
    """Deprecated: ``delayshield.native.generate_sources(controller.step_spec())``."""
    from .native import generate_sources as generate

    _deprecated("generate_sources(controller)",
                "delayshield.native.generate_sources(controller.step_spec())")
    return dict(generate(controller.step_spec()))


def find_compiler() -> str | None:
    """Deprecated: :func:`delayshield.native.find_compiler`."""
    from .native import find_compiler as find

    _deprecated("find_compiler()", "delayshield.native.find_compiler()")
    return find()


def cache_dir() -> Path:
    """Deprecated: :func:`delayshield.native.cache_dir`."""
    from .native import cache_dir as folder

    _deprecated("cache_dir()", "delayshield.native.cache_dir()")
    return Path(folder())
