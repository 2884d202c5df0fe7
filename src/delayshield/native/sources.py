"""C sources of a compiled artefact: CasADi-generated functions plus the handwritten runtime.

:func:`generate_sources` turns a :class:`~delayshield.native.spec.FilterSpec` or
:class:`~delayshield.native.spec.StepSpec` into ``{filename: text}``; :func:`export_c`
writes them to a folder for embedding (firmware). :func:`spec_key` names the build in the
cache before any C is generated (so a warm cache generates nothing); :func:`source_key`
hashes generated sources (recorded in the cache's manifest, and the key of
:func:`export_c`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import numbers
import os
import tempfile
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from ..errors import InvalidInputError
from .spec import FilterSpec, StepSpec

__all__ = ["SIGNATURE_VERSION", "export_c", "generate_sources", "keyed_sources", "signature_text",
           "source_key", "spec_key"]

SIGNATURE_VERSION = 2
"""Bumped whenever the runtime's interface (layouts, status codes) changes."""


def _c_double(v: float) -> str:
    if math.isinf(v):
        return "INFINITY" if v > 0 else "(-INFINITY)"
    if math.isnan(v):
        raise InvalidInputError("a compiled constant must not be NaN")
    return repr(float(v))


def _generate_model(funcs: list[ca.Function]) -> tuple[str, str]:
    """``ds_model.c`` and ``ds_model.h`` from CasADi's code generator."""
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator("ds_model.c", {"with_header": True})
        for fn in funcs:
            gen.add(fn)
        gen.generate(tmp + os.sep)
        return (Path(tmp) / "ds_model.c").read_text(), (Path(tmp) / "ds_model.h").read_text()


def _renamed(fn: ca.Function, name: str) -> ca.Function:
    """``fn`` under the C name ``name`` (a wrapper; CasADi names the generated symbol).

    An SX function is rebuilt with its common subexpressions shared (CasADi's ``cse``):
    a subexpression that appears several times (the predicted state in every barrier's
    ``psi_r``, ``psi_j`` at the same point in ``C_hat``'s levels) is generated once. CSE
    only merges identical computations; CasADi then folds ``a - a`` to 0 and ``a / a`` to 1
    for the merged node, so the values are the same bit for bit wherever every intermediate
    is finite (and the work sizes are those of the function that is generated). Other
    functions (MX: an NLP solver, a user's MX function) are wrapped as they are: expanding
    them to SX would change the order of the sums in matrix products, and so the rounding.
    """
    if fn.is_a("SXFunction"):
        sx_args = [ca.SX.sym(fn.name_in(i), fn.sparsity_in(i)) for i in range(fn.n_in())]
        return ca.Function(name, sx_args, fn.call(sx_args), {"cse": True})
    args = [ca.MX.sym(fn.name_in(i), fn.sparsity_in(i)) for i in range(fn.n_in())]
    return ca.Function(name, args, fn.call(args))


def _dims(spec: FilterSpec | StepSpec) -> dict[str, int | str]:
    flt = spec.filter if isinstance(spec, StepSpec) else spec
    step = spec if isinstance(spec, StepSpec) else None
    return {
        "ns": flt.n_s, "nu": flt.n_u, "m": flt.m,
        "nx": step.n_x if step else flt.n_s,
        "tau": step.horizon if step else 0,
        "chain": step.chain if step else 0,
        "mode": step.label if step else "filter",
    }


def signature_text(spec: FilterSpec | StepSpec, key: str) -> str:
    """The text ``ds_signature()`` of the library built from ``spec`` returns."""
    d = _dims(spec)
    return (f"delayshield-native v{SIGNATURE_VERSION} key={key} nx={d['nx']} ns={d['ns']} "
            f"nu={d['nu']} tau={d['tau']} chain={d['chain']} m={d['m']} mode={d['mode']}")


def source_key(sources: dict[str, str], build: tuple[str, ...] = ()) -> str:
    """SHA-256 (hex) of the sources (all files except the signature) and the build command."""
    digest = hashlib.sha256()
    for name in sorted(sources):
        if name == "ds_signature.c":
            continue
        digest.update(name.encode() + b"\0" + sources[name].encode() + b"\0")
    digest.update("\0".join(build).encode())
    return digest.hexdigest()


def _feed(digest: Any, value: Any) -> None:
    """Add ``value`` (a spec, a field of one) to ``digest``, unambiguously and the same in
    every process: functions by their serialisation, floats by ``repr`` (exact)."""
    if isinstance(value, ca.Function):
        text = value.serialize()
        digest.update(f"F{len(text)}:".encode() + text.encode())
    elif dataclasses.is_dataclass(value) and not isinstance(value, type):
        digest.update(f"D{type(value).__qualname__}(".encode())
        for field in dataclasses.fields(value):
            digest.update(field.name.encode() + b"=")
            _feed(digest, getattr(value, field.name))
        digest.update(b")")
    elif isinstance(value, (tuple, list)):
        digest.update(f"T{len(value)}(".encode())
        for item in value:
            _feed(digest, item)
        digest.update(b")")
    elif value is None or isinstance(value, (bool, str)):
        text = repr(value)
        digest.update(f"{type(value).__name__}{len(text)}:{text}".encode())
    elif isinstance(value, numbers.Integral):
        digest.update(f"int:{int(value)};".encode())
    elif isinstance(value, numbers.Real):
        digest.update(f"float:{float(value)!r};".encode())
    elif isinstance(value, np.ndarray) and value.dtype.kind in "biuf":
        data = np.ascontiguousarray(value)
        digest.update(f"A{data.dtype.str}{data.shape}:".encode() + data.tobytes())
    else:
        raise TypeError(f"cannot key a {type(value).__name__} of a native spec")


_CODE_DIGEST: list[str] = []


def _native_code_digest() -> str:
    """SHA-256 of the code that turns a spec into C: every file of this package (the
    generator, the runtime's C files, the status table) and CasADi's version and revision."""
    if not _CODE_DIGEST:
        digest = hashlib.sha256()
        digest.update(f"casadi {ca.CasadiMeta.version()} {ca.CasadiMeta.git_revision()}\0"
                      .encode())
        stack: list[tuple[str, Any]] = [("", resources.files("delayshield.native"))]
        files = []
        while stack:
            prefix, folder = stack.pop()
            for item in folder.iterdir():
                if item.is_dir():
                    if item.name != "__pycache__":
                        stack.append((f"{prefix}{item.name}/", item))
                elif item.name.endswith((".py", ".c", ".h")):
                    files.append((prefix + item.name, item))
        for name, item in sorted(files, key=lambda pair: pair[0]):
            data = item.read_bytes()
            digest.update(f"{name}\0{len(data)}\0".encode() + data)
        _CODE_DIGEST.append(digest.hexdigest())
    return _CODE_DIGEST[0]


def spec_key(spec: FilterSpec | StepSpec) -> str:
    """SHA-256 (hex) naming the C sources of ``spec``, computed without generating them.

    It covers everything :func:`generate_sources` reads: the spec's functions (CasADi
    serialisations), dimensions and settings, SIGNATURE_VERSION, the package's native code
    (generator and runtime files) and CasADi's version. The build cache adds the compiler
    and its flags (:func:`~delayshield.native.cache.load_library`). The serialisation is the
    same in every process for the same model (tested), so a warm cache generates nothing.

    Raises
    ------
    TypeError
        If the spec holds a value that has no stable serialisation (the caller then keys
        the build by its generated sources instead).
    """
    digest = hashlib.sha256()
    digest.update(f"delayshield-native-spec v{SIGNATURE_VERSION}\0".encode())
    digest.update(_native_code_digest().encode() + b"\0")
    _feed(digest, spec)
    return digest.hexdigest()


def keyed_sources(spec: FilterSpec | StepSpec) -> tuple[
        str, dict[str, str] | Callable[[], dict[str, str]]]:
    """The key of ``spec``'s build and its sources, generated only when called:
    ``(spec_key(spec), lambda: generate_sources(spec))``.

    A spec that cannot be keyed symbolically (a function without a serialisation) is keyed
    by its generated sources instead (then they are generated here).
    """
    try:
        return spec_key(spec), lambda: generate_sources(spec)
    except (TypeError, RuntimeError):
        made = generate_sources(spec)
        return source_key(made), made


def signature_source(text: str) -> str:
    """``ds_signature.c``: the function that returns ``text``."""
    escaped = text.replace("\\", "\\\\").replace('"', '\\"')
    return ("/* delayshield: signature of this build, checked after loading */\n"
            f'const char *ds_signature(void) {{ return "{escaped}"; }}\n')


def generate_sources(spec: FilterSpec | StepSpec) -> dict[str, str]:
    """C sources of the compiled filter or step: ``{filename: text}``.

    Files: ``ds_model.c``/``ds_model.h`` (CasADi-generated functions), ``ds_config.h``
    (dimensions, bounds, margin, tolerance, solver settings), ``ds_runtime.c`` (pass-through
    test, exact scalar solver, ``ds_filter``; with a step: ``ds_predict_state``, ``ds_push``,
    ``ds_step``, ``ds_reset`` and their batched forms) and ``ds_shield.h`` (the public C
    interface). :func:`export_c` writes them; the build cache adds ``ds_signature.c``.
    """
    step = spec if isinstance(spec, StepSpec) else None
    flt = step.filter if step is not None else spec
    assert isinstance(flt, FilterSpec)
    funcs = [_renamed(flt.psi, "ds_psi"), _renamed(flt.psi_min, "ds_psi_min")]
    block = 1
    scalar = flt.scalar
    if scalar is not None and scalar.block is not None and scalar.block_size > 1:
        block = scalar.block_size
        funcs.append(_renamed(scalar.block, "ds_psi_block"))
    funcs.extend(flt.extra)
    has_nominal = False
    if step is not None:
        x = ca.SX.sym("x", step.n_x)
        buf = ca.SX.sym("buf", flt.n_u, max(step.horizon, 1))
        z = x
        for k in range(step.horizon):
            z = step.model(z, buf[:, k])
        funcs.append(ca.Function("ds_predict", [x, buf], [z]))
        funcs.append(_renamed(step.model, "ds_f"))
        funcs.append(_renamed(step.h_min, "ds_h"))
        funcs.append(_renamed(step.levels_min, "ds_levels"))
        if step.nominal is not None:
            has_nominal = True
            funcs.append(_renamed(step.nominal, "ds_nominal"))
    model_c, model_h = _generate_model(funcs)
    sz = {name: max(getattr(fn, f"sz_{name}")() for fn in funcs)
          for name in ("arg", "res", "iw", "w")}
    d = _dims(spec)
    n_u = flt.n_u
    config = "\n".join([
        "/* delayshield: generated configuration */",
        "#ifndef DS_CONFIG_H", "#define DS_CONFIG_H", "#include <math.h>",
        f"#define DS_NX {d['nx']}", f"#define DS_NS {d['ns']}", f"#define DS_NU {n_u}",
        f"#define DS_TAU {d['tau']}", f"#define DS_CHAIN {d['chain']}", f"#define DS_M {flt.m}",
        f"#define DS_MARGIN {_c_double(flt.margin)}", f"#define DS_TOL {_c_double(flt.tol)}",
        f"#define DS_HAS_STEP {int(step is not None)}",
        f"#define DS_HAS_NOMINAL {int(has_nominal)}",
        f"#define DS_AUGMENTED {int(step is not None and step.shield_state == 'augmented')}",
        f"#define DS_SCALAR_SOLVER {int(scalar is not None)}",
        f"#define DS_GRID {scalar.grid_points if scalar is not None else 4}",
        f"#define DS_BLOCK {block}",
        f"#define DS_RADIUS {_c_double(scalar.search_radius if scalar is not None else 1.0)}",
        *(f"#define DS_SZ_{k.upper()} {v}" for k, v in sz.items()),
        f"static const double DS_LB[{n_u}] = {{{', '.join(_c_double(v) for v in flt.lower)}}};",
        f"static const double DS_UB[{n_u}] = {{{', '.join(_c_double(v) for v in flt.upper)}}};",
        "#endif", "",
    ])
    runtime = resources.files("delayshield.native").joinpath("runtime.c").read_text()
    api = "\n".join([
        "/* delayshield: native shield interface (see ds_runtime.c for layouts and status) */",
        "#ifndef DS_SHIELD_H", "#define DS_SHIELD_H",
        "const char *ds_signature(void);",
        "int ds_filter(const double *s, const double *uh, double *out);",
        *([
            "void ds_predict_state(const double *x, const double *buf, double *xhat);",
            "void ds_push(double *buf, const double *u);",
            "int ds_begin(const double *x, const double *buf, double *out);",
            "int ds_finish(const double *x, double *buf, double *out);",
            "int ds_reset(const double *x0, double *inputs);",
        ] if step is not None else []),
        *(["int ds_step(const double *x, double *buf, double *out);"] if has_nominal else []),
        "#endif", "",
    ])
    return {"ds_model.c": model_c, "ds_model.h": model_h, "ds_config.h": config,
            "ds_runtime.c": runtime, "ds_shield.h": api}


def export_c(spec: FilterSpec | StepSpec, path: str | Path) -> list[Path]:
    """Write the C sources of ``spec`` (plus ``ds_signature.c``) to the folder ``path``.

    Compile them with, e.g., ``cc -O2 -c ds_model.c ds_runtime.c ds_signature.c`` and call
    ``ds_step(x, buf, out)`` (symbolic nominal) or ``ds_filter(s, u_H, out)`` from your
    code; ``ds_shield.h`` declares them and ``ds_runtime.c`` documents the layouts.

    Returns
    -------
    list of Path
        The written files.

    Raises
    ------
    InvalidInputError
        If ``path`` exists and is not a folder.
    """
    target = Path(path)
    if str(path) == "":
        raise InvalidInputError("export_c needs a folder path, got ''")
    if target.exists() and not target.is_dir():
        raise InvalidInputError(f"export_c needs a folder, but {str(target)!r} is a file")
    target.mkdir(parents=True, exist_ok=True)
    sources = generate_sources(spec)
    key = source_key(sources)
    sources["ds_signature.c"] = signature_source(signature_text(spec, key))
    written = []
    for name, text in sources.items():
        p = target / name
        p.write_text(text)
        written.append(p)
    return written
