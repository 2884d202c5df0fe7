"""Scenario specs: a registry name, ``module:function`` or ``path/to/file.py:function``.

Every command that takes a scenario (``delayshield run``, ``sweep``, ``study``, ``check``,
``realtime``, and the ``scenario`` key of a sweep file) resolves it here, with
:func:`resolve_scenario`. A *spec* is one of

* a key of :data:`delayshield.systems.SCENARIOS` (``"unicycle"``);
* ``MODULE:FUNCTION``: ``FUNCTION`` of an importable module (``"mypkg.scenarios:make"``);
  the module is imported as Python imports it, with the current directory searched too;
* ``FILE.py:FUNCTION``: ``FUNCTION`` of a Python file (``"my_scenarios.py:make"``,
  ``"./dir/file.py:make_fast"``), relative to ``base_dir`` (the command line: the current
  directory; a sweep file: the sweep file's directory).

The function returns a :class:`~delayshield.systems.Scenario`. Commands call it with the
keywords they vary, the registry factories' ``T``, ``alphas`` and ``mismatch``; a keyword
the function does not accept is left out when the command does not vary it (the function's
own defaults apply) and is an error, naming the keyword and the function, when it does.

Loading a file runs it (it is the user's own code), once per process, as a module whose name
encodes the file's absolute path (:data:`MODULE_PREFIX`), never a name such as
``my_scenarios`` that could shadow another module. That name can be imported in any process
once :mod:`delayshield.systems` is imported (a finder on :data:`sys.meta_path` maps it back to
the file), so functions of the file can be pickled to worker processes, and workers that get
the spec string resolve it themselves.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import inspect
import os
import sys
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any, Literal

from ..errors import InvalidInputError
from ._scenario import Scenario

__all__ = ["FACTORY_KEYWORDS", "MODULE_PREFIX", "ScenarioFactory", "ScenarioFileNotFoundError",
           "ScenarioSpecError", "normalize_scenario_spec", "parse_scenario_spec",
           "resolve_scenario"]

FACTORY_KEYWORDS = ("T", "alphas", "mismatch")
"""The keywords commands pass to a scenario function (those of the registry factories)."""

MODULE_PREFIX = "_delayshield_scenario_file_"
"""Module names of loaded scenario files: this prefix and the file's absolute path in hex."""

_TRACEBACK_FRAMES = 6  # frames of the user's code shown when it raises


class ScenarioSpecError(InvalidInputError):
    """A scenario spec that cannot be resolved: unknown name, malformed spec, a module that
    cannot be imported, a missing function, a function that raises, refuses a keyword or
    does not return a :class:`~delayshield.systems.Scenario` (exit code 3 on the command
    line; a malformed spec or unknown name on the command line is a usage error, 2)."""


class ScenarioFileNotFoundError(ScenarioSpecError, FileNotFoundError):
    """The file of a ``FILE.py:FUNCTION`` spec does not exist (exit code 4)."""


# ------------------------------------------------------------------------------ parsing
def _registry() -> dict[str, Callable[..., Scenario]]:
    from . import SCENARIOS

    return SCENARIOS


def _forms() -> str:
    return (f"a shipped scenario ({', '.join(_registry())}), MODULE:FUNCTION or "
            "FILE.py:FUNCTION")


def parse_scenario_spec(spec: str) -> tuple[Literal["registry", "module", "file"], str, str]:
    """Split a spec into ``(kind, target, function)`` without importing anything.

    ``kind`` is ``"registry"`` (``target`` the name, ``function`` empty), ``"module"``
    (``target`` the dotted module name) or ``"file"`` (``target`` the path as written). A
    target is a file when it ends in ``.py`` or contains a path separator.

    Raises
    ------
    ScenarioSpecError
        For an empty or malformed spec or an unknown registry name.

    Examples
    --------
    >>> parse_scenario_spec("unicycle")
    ('registry', 'unicycle', '')
    >>> parse_scenario_spec("mypkg.scenarios:make")
    ('module', 'mypkg.scenarios', 'make')
    >>> parse_scenario_spec("./dir/my_scenarios.py:make_fast")
    ('file', './dir/my_scenarios.py', 'make_fast')
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ScenarioSpecError(f"expected a scenario ({_forms()}), got {spec!r}")
    spec = spec.strip()
    if spec in _registry():
        return "registry", spec, ""
    if ":" not in spec:
        raise ScenarioSpecError(
            f"unknown scenario {spec!r}; choose from {', '.join(_registry())}, or give "
            "MODULE:FUNCTION or FILE.py:FUNCTION (a function returning a "
            "delayshield.systems.Scenario)")
    target, function = spec.rsplit(":", 1)
    if not function.isidentifier():
        raise ScenarioSpecError(
            f"scenario {spec!r}: expected a function name after the last ':', got "
            f"{function!r} (the form is MODULE:FUNCTION or FILE.py:FUNCTION)")
    if not target:
        raise ScenarioSpecError(f"scenario {spec!r}: a module or file is missing before ':'")
    separators = {"/", os.sep} | ({os.altsep} if os.altsep else set())
    if target.endswith(".py") or any(s in target for s in separators):
        return "file", target, function
    if not all(part.isidentifier() for part in target.split(".")):
        raise ScenarioSpecError(
            f"scenario {spec!r}: {target!r} is neither a module name (dotted identifiers) "
            "nor a Python file (ending in .py)")
    return "module", target, function


def normalize_scenario_spec(spec: str, base_dir: str | Path | None = None) -> str:
    """The spec with a file's path made absolute (relative to ``base_dir``, default the
    current directory); other specs unchanged. Worker processes resolve the result wherever
    they run.

    Raises
    ------
    ScenarioSpecError
        For an empty or malformed spec or an unknown registry name.
    """
    kind, target, function = parse_scenario_spec(spec)
    if kind != "file":
        return spec.strip()
    path = Path(target).expanduser()
    if not path.is_absolute():
        path = Path(base_dir if base_dir is not None else Path.cwd()) / path
    return f"{os.path.abspath(path)}:{function}"


# ------------------------------------------------------------------------------ loading
def _module_name(path: Path) -> str:
    return MODULE_PREFIX + os.fsencode(str(path)).hex()


class _ScenarioFileFinder(importlib.abc.MetaPathFinder):
    """Finds the modules named by :func:`_module_name` (the path is in the name)."""

    def find_spec(self, fullname: str, path: Sequence[str] | None = None,
                  target: ModuleType | None = None) -> importlib.machinery.ModuleSpec | None:
        if not fullname.startswith(MODULE_PREFIX):
            return None
        try:
            file = os.fsdecode(bytes.fromhex(fullname[len(MODULE_PREFIX):]))
        except ValueError:
            return None
        if not os.path.isfile(file):
            return None
        return importlib.util.spec_from_file_location(fullname, file)


def _install_finder() -> None:
    if not any(isinstance(f, _ScenarioFileFinder) for f in sys.meta_path):
        sys.meta_path.append(_ScenarioFileFinder())


_install_finder()


def _user_traceback(exc: BaseException, skip: str) -> str:
    """The frames of ``exc``'s traceback outside this module (the user's code), last ones."""
    frames = [f for f in traceback.extract_tb(exc.__traceback__)
              if os.path.abspath(f.filename) != os.path.abspath(skip)
              and "importlib" not in f.filename and not f.filename.startswith("<frozen")]
    lines = traceback.format_list(frames[-_TRACEBACK_FRAMES:])
    body = "".join(lines).rstrip()
    head = f"{type(exc).__name__}: {exc}"
    return f"{head}\n  traceback (most recent call last):\n{body}" if body else head


def _load_file(target: str, spec: str, base_dir: str | Path | None) -> ModuleType:
    path = Path(normalize_scenario_spec(spec, base_dir).rsplit(":", 1)[0])
    if not path.is_file():
        where = "" if Path(target).is_absolute() else \
            f" (relative to {Path(base_dir) if base_dir is not None else Path.cwd()})"
        what = "is a directory, not a file" if path.is_dir() else "does not exist"
        raise ScenarioFileNotFoundError(f"scenario {spec!r}: the file {path} {what}{where}")
    name = _module_name(path)
    if name in sys.modules:
        return sys.modules[name]
    try:
        return importlib.import_module(name)
    except Exception as exc:
        raise ScenarioSpecError(f"scenario {spec!r}: loading {path} raised "
                                f"{_user_traceback(exc, __file__)}") from exc


def _import_module(target: str, spec: str) -> ModuleType:
    try:
        return importlib.import_module(target)
    except ModuleNotFoundError as exc:
        top = target.split(".")[0]
        cwd = os.getcwd()
        if exc.name == top and cwd not in sys.path and (
                os.path.isfile(os.path.join(cwd, top + ".py"))
                or os.path.isdir(os.path.join(cwd, top))):
            sys.path.insert(0, cwd)  # as `python -m` would find it
            return _import_module(target, spec)
        raise ScenarioSpecError(
            f"scenario {spec!r}: cannot import module {target!r} (ModuleNotFoundError: {exc}); "
            "install it, add its folder to PYTHONPATH, or give the file as "
            "FILE.py:FUNCTION") from exc
    except Exception as exc:
        raise ScenarioSpecError(f"scenario {spec!r}: importing module {target!r} raised "
                                f"{_user_traceback(exc, __file__)}") from exc


# ------------------------------------------------------------------------------ factory
def _accepted(function: Callable[..., Any]) -> frozenset[str] | None:
    """The keyword names ``function`` accepts (``None``: any, ``**kwargs`` or unknown)."""
    try:
        params = inspect.signature(function).parameters.values()
    except (TypeError, ValueError):
        return None
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return None
    return frozenset(p.name for p in params if p.kind in (
        inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY))


def _short_repr(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class ScenarioFactory:
    """A resolved scenario spec: call it with keywords to build the
    :class:`~delayshield.systems.Scenario` (what :func:`resolve_scenario` returns).

    Calling it checks that the function accepts the keywords, turns an exception of the
    function into a :class:`ScenarioSpecError` with the traceback of the user's code, and
    checks that it returned a ``Scenario``. It pickles as its spec (a worker process resolves
    the spec again).

    Attributes
    ----------
    spec : str
        The normalised spec (a file's path absolute).
    function : callable
        The user's function (or the registry factory).
    """

    __slots__ = ("_label", "function", "spec")

    def __init__(self, spec: str, function: Callable[..., Any], label: str | None = None) -> None:
        self.spec = spec
        self.function = function
        self._label = label if label is not None else spec  # the spec as the user wrote it

    def __repr__(self) -> str:
        return f"ScenarioFactory({self.spec!r})"

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        return resolve_scenario, (self.spec,)

    def accepts(self, keyword: str) -> bool:
        """Whether the function takes ``keyword`` (by name or through ``**kwargs``)."""
        accepted = _accepted(self.function)
        return accepted is None or keyword in accepted

    def supported(self, **kwargs: Any) -> dict[str, Any]:
        """``kwargs`` without the keywords the function does not accept."""
        return {k: v for k, v in kwargs.items() if self.accepts(k)}

    def __call__(self, **kwargs: Any) -> Scenario:
        """Build the scenario: ``function(**kwargs)``, checked.

        Raises
        ------
        ScenarioSpecError
            If the function does not accept one of ``kwargs`` (named), raises (the message
            holds its exception and traceback) or returns something other than a
            ``Scenario``.
        """
        refused = [k for k in kwargs if not self.accepts(k)]
        if refused:
            accepted = _accepted(self.function) or frozenset()
            raise ScenarioSpecError(
                f"scenario {self._label!r}: the function {self._name()}() does not accept the "
                f"keyword {refused[0]!r}, which this command sets (its parameters: "
                f"{', '.join(sorted(accepted)) or 'none'}); add the parameter "
                f"{refused[0]}=... to {self._name()}()")
        try:
            result = self.function(**kwargs)
        except Exception as exc:
            raise ScenarioSpecError(
                f"scenario {self._label!r}: {self._name()}("
                f"{', '.join(f'{k}={_short_repr(v, 30)}' for k, v in kwargs.items())}) raised "
                f"{_user_traceback(exc, __file__)}") from exc
        if not isinstance(result, Scenario):
            raise ScenarioSpecError(
                f"scenario {self._label!r}: {self._name()}() returned "
                f"{type(result).__name__} ({_short_repr(result)}), not a "
                "delayshield.systems.Scenario")
        return result

    def _name(self) -> str:
        return str(getattr(self.function, "__name__", "function"))


def resolve_scenario(spec: str, *, base_dir: str | Path | None = None) -> ScenarioFactory:
    """The scenario factory a spec names: a registry name, ``MODULE:FUNCTION`` or
    ``FILE.py:FUNCTION``.

    Parameters
    ----------
    spec : str
        ``"unicycle"`` (a key of :data:`~delayshield.systems.SCENARIOS`),
        ``"mypkg.scenarios:make"`` or ``"my_scenarios.py:make"``.
    base_dir : path, optional
        The folder a relative file path is relative to (default: the current directory; a
        sweep file's scenario is relative to the sweep file's folder).

    Returns
    -------
    ScenarioFactory
        A callable: ``factory(T=..., alphas=..., mismatch=...)`` returns the
        :class:`~delayshield.systems.Scenario` (see :class:`ScenarioFactory`).

    Raises
    ------
    ScenarioSpecError
        For a malformed spec or unknown name, a module that cannot be imported (with the
        ``ImportError``), a file that raises when it is loaded (with its traceback), or a
        missing or non-callable function.
    ScenarioFileNotFoundError
        If the file does not exist (also a ``FileNotFoundError``).

    Examples
    --------
    >>> from delayshield.systems import resolve_scenario
    >>> resolve_scenario("double_integrator")(T=0.05).T
    0.05
    """
    kind, target, function = parse_scenario_spec(spec)
    if kind == "registry":
        return ScenarioFactory(target, _registry()[target])
    normal = normalize_scenario_spec(spec, base_dir)
    if kind == "file":
        module = _load_file(target, spec, base_dir)
        where = f"the file {normal.rsplit(':', 1)[0]}"
    else:
        module = _import_module(target, spec)
        where = f"the module {target}"
    if not hasattr(module, function):
        names = sorted(n for n, v in vars(module).items() if callable(v) and not
                       n.startswith("_") and getattr(v, "__module__", None) == module.__name__)
        raise ScenarioSpecError(
            f"scenario {spec!r}: {where} has no function {function!r} (its functions: "
            f"{', '.join(names) or 'none'})")
    value = getattr(module, function)
    if not callable(value):
        raise ScenarioSpecError(
            f"scenario {spec!r}: {function!r} in {where} is a {type(value).__name__}, not a "
            "function returning a Scenario")
    return ScenarioFactory(normal, value, label=spec.strip())
