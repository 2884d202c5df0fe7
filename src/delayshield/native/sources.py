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
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from .._casadi_lock import casadi_guarded
from ..errors import InvalidInputError
from . import status
from .build import sanitizers
from .fast_layout import config_header as fast_config_header
from .spec import FilterSpec, StepSpec

__all__ = ["CORE_HEADERS", "DAQP_FILES", "RUNTIME_PARTS", "SIGNATURE_VERSION", "SOLVERS",
           "RuntimePart", "export_c", "generate_sources", "keyed_sources", "runtime_sources",
           "signature_text", "solver_of", "source_key", "spec_key"]

SIGNATURE_VERSION = 3
"""Bumped whenever the runtime's interface (layouts, status codes, calling convention)
changes (3: every call takes a capsule)."""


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
        "mode": (step.label + (f";{step.fast.label}" if step.fast else "")) if step
        else "filter",
    }


def signature_text(spec: FilterSpec | StepSpec, key: str,
                   sanitize: tuple[str, ...] | None = None) -> str:
    """The text ``ds_signature()`` of the library built from ``spec`` returns.

    It names the source hash, the dimensions, the delay, the mode, the barrier count, the
    status table (:func:`~delayshield.native.status.table_hash`) and the sanitizers of the
    build (``sanitize``; default: those of ``$DELAYSHIELD_SANITIZE``, see
    :mod:`~delayshield.native.build`).
    """
    d = _dims(spec)
    san = ",".join(sanitizers() if sanitize is None else sanitize) or "none"
    return (f"delayshield-native v{SIGNATURE_VERSION} key={key} nx={d['nx']} ns={d['ns']} "
            f"nu={d['nu']} tau={d['tau']} chain={d['chain']} status={status.table_hash()} "
            f"sanitize={san} m={d['m']} mode={d['mode']}")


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


@dataclass(frozen=True)
class RuntimePart:
    """A handwritten part of the native runtime (package files in ``native/c/``).

    Attributes
    ----------
    name : str
        Its name; with ``memory``, also its field in the capsule (``c->parts.<name>``).
    sources : tuple of str
        Its C files (compiled into the library, written by :func:`export_c`).
    header : str or None
        Its header (its memory struct, its public functions), included by ``ds_parts.h`` and
        so by every file of the build.
    memory : str or None
        The C type of its memory in the capsule, e.g. ``"struct ds_scalar_mem"``.
    needed : callable
        ``needed(filter_spec, step_spec_or_None, solver_name) -> bool``: is it part of this
        build?
    """

    name: str
    sources: tuple[str, ...]
    header: str | None = None
    memory: str | None = None
    needed: Callable[[FilterSpec, StepSpec | None, str], bool] = lambda f, s, solver: True


def _one_input_priorities(flt: FilterSpec) -> bool:
    """One input, and a lexicographic best effort (barriers of different priorities)."""
    return flt.n_u == 1 and flt.scalar is not None and len(flt.scalar.priority_groups) > 1


SOLVERS = ("none", "scalar_grid", "closed_form", "qp", "projection", "multistart")
"""Native solvers a build can select (``DS_SOLVER`` in ``ds_config.h``: ``DS_SOLVER_NONE``,
``DS_SOLVER_SCALAR_GRID``, ...); exactly one part defines ``ds_solve`` for the selected one
(``"none"``: ``ds_filter.c``, which answers ``DS_FALLBACK``)."""

DAQP_FILES = ("daqp.c", "auxiliary.c", "factorization.c", "daqp.h", "auxiliary.h",
              "factorization.h", "types.h", "constants.h", "LICENSE")
"""The vendored DAQP sources (``native/vendor/daqp/``) of a build with the exact QP."""

CORE_HEADERS = ("ds_core.h", "ds_shield.h")
"""Headers of every build (the capsule and shared helpers; the public interface)."""

RUNTIME_PARTS: list[RuntimePart] = [
    RuntimePart("core", ("ds_core.c", "ds_filter.c")),
    RuntimePart("scalar", ("ds_scalar.c",), "ds_scalar.h", "struct ds_scalar_mem",
                lambda f, s, solver: solver in ("scalar_grid", "closed_form")),
    RuntimePart("closed", ("ds_closed.c",), "ds_closed.h", "struct ds_closed_mem",
                lambda f, s, solver: solver == "closed_form"),
    RuntimePart("ldp", ("ds_ldp.c",), "ds_ldp.h", "struct ds_ldp_mem",
                lambda f, s, solver: solver in ("qp", "projection")),
    RuntimePart("qp", ("ds_qp.c",), "ds_qp.h", "struct ds_qp_mem",
                lambda f, s, solver: solver == "qp"),
    RuntimePart("projection", ("ds_projection.c",), "ds_projection.h",
                "struct ds_projection_mem", lambda f, s, solver: solver == "projection"),
    RuntimePart("multistart", ("ds_multistart.c",), "ds_multistart.h",
                "struct ds_multistart_mem", lambda f, s, solver: solver == "multistart"),
    RuntimePart("lexicographic", ("ds_lexicographic.c",), "ds_lexicographic.h",
                "struct ds_lexicographic_mem",
                lambda f, s, solver: f.solver is not None and f.solver.best_effort is not None),
    RuntimePart("priority", ("ds_priority.c",), "ds_priority.h", "struct ds_priority_mem",
                lambda f, s, solver: _one_input_priorities(f)),
    RuntimePart("step", ("ds_step.c",), needed=lambda f, s, solver: s is not None),
    RuntimePart("vector", ("ds_vector.c", "ds_vector.h"),
                needed=lambda f, s, solver: s is not None and s.vector),
    RuntimePart("fast", ("ds_fast.c", "ds_fast_stage.h"), "ds_fast.h", "struct ds_fast_mem",
                lambda f, s, solver: s is not None and s.fast is not None),
    RuntimePart("loop", ("ds_loop.c", "ds_loop.h"),
                needed=lambda f, s, solver: s is not None and s.fast is not None
                and s.fast.loop),
]
"""The runtime parts, in build order. A new part (a solver, a fast stage) is one entry."""


def solver_of(flt: FilterSpec) -> str:
    """The native solver a :class:`FilterSpec` selects (one of :data:`SOLVERS`)."""
    if flt.solver is not None:
        return flt.solver.kind
    return "scalar_grid" if flt.scalar is not None else "none"


def _runtime_file(name: str) -> str:
    if name in DAQP_FILES:
        return resources.files("delayshield.native").joinpath(
            "vendor", "daqp", name).read_text()
    return resources.files("delayshield.native").joinpath("c", name).read_text()


def _c_list(values: Any, fmt: Callable[[Any], str] = str) -> str:
    items = list(values)
    return "{" + ", ".join(fmt(v) for v in items) + "}" if items else "{0}"


def _solver_config(flt: FilterSpec) -> list[str]:
    """``ds_config.h`` lines of a structured native solver (:class:`NativeSolverSpec`)."""
    sol = flt.solver
    if sol is None:
        return ["#define DS_PRIORITIZED 0"]
    groups = sol.groups or (tuple(range(flt.m)),)
    group_of = [0] * flt.m
    for k, members in enumerate(groups):
        for i in members:
            group_of[i] = k
    lines = [f"#define DS_N_GROUPS {len(groups)}",
             f"#define DS_PRIORITIZED {int(len(groups) > 1)}",
             f"#define DS_GROUP_OF_VALUES {_c_list(group_of)}",
             f"#define DS_SEARCH_RADIUS {_c_double(sol.search_radius)}",
             f"#define DS_HAS_BEST_EFFORT {int(sol.best_effort is not None)}"]
    if sol.coefficients is not None:
        lines.append(f"#define DS_NCOEF {sol.coefficients.numel_out(0)}")
    if sol.kind == "projection":
        lines += [f"#define DS_MS_CORNERS {sol.max_corners}",
                  f"#define DS_MS_ACCEPT_TOL {_c_double(sol.accept_tol)}",
                  f"#define DS_PJ_MAX_ITER {sol.max_iter}"]
    if sol.kind == "closed_form":
        lines += [f"#define DS_CF_KIND_VALUES {_c_list(k for k, _, _ in sol.layout)}",
                  f"#define DS_CF_OFFSET_VALUES {_c_list(o for _, o, _ in sol.layout)}",
                  f"#define DS_CF_FREQ_VALUES {_c_list((f for _, _, f in sol.layout), _c_double)}"]
    if sol.kind == "multistart":
        lines += [f"#define DS_MS_CORNERS {sol.max_corners}",
                  f"#define DS_MS_ACCEPT_TOL {_c_double(sol.accept_tol)}"]
    return lines


def _priority_config(flt: FilterSpec) -> list[str]:
    """``ds_config.h`` lines of the one-input lexicographic best effort (``ds_priority.c``)."""
    if not _one_input_priorities(flt):
        return ["#define DS_LEX1 0"]
    assert flt.scalar is not None
    groups = flt.scalar.priority_groups
    group_of = [0] * flt.m
    for k, members in enumerate(groups):
        for i in members:
            group_of[i] = k
    return ["#define DS_LEX1 1", f"#define DS_LEX1_GROUPS {len(groups)}",
            f"#define DS_LEX1_GROUP_OF_VALUES {_c_list(group_of)}",
            f"#define DS_LEX1_GRID {flt.scalar.priority_grid_points}",
            f"#define DS_LEX1_RADIUS {_c_double(flt.scalar.priority_search_radius)}"]


def _function_table(funcs: list[ca.Function]) -> tuple[str, str]:
    """``ds_functions.h`` (index and work sizes of every generated function) and
    ``ds_functions.c`` (the table ds_init and ds_call walk)."""
    names = [fn.name() for fn in funcs]
    sz = {k: max(1, *(int(getattr(fn, f"sz_{k}")()) for fn in funcs))
          for k in ("arg", "res", "iw", "w")}
    header = [
        "/* delayshield: the generated functions of this build (generated) */",
        "#ifndef DS_FUNCTIONS_H", "#define DS_FUNCTIONS_H",
        f"#define DS_N_FUNCTIONS {len(funcs)}",
        *(f"#define DS_FN_{name} {k}" for k, name in enumerate(names)),
        "/* work memory of the largest (checked against ds_model.h in ds_functions.c) */",
        *(f"#define DS_SZ_{k.upper()} {v}" for k, v in sz.items()),
        "#endif", "",
    ]
    entries = ",\n".join(
        f'    {{"{n}", {n}, {n}_checkout, {n}_release, {n}_incref, {n}_decref, '
        f"{fn.n_in()}, {fn.n_out()}}}" for n, fn in zip(names, funcs, strict=True))
    checks = "\n".join(f"DS_FITS({n});" for n in names)
    source = (
        "/* delayshield: the table of generated functions (generated) */\n"
        '#include "ds_core.h"\n\n'
        "/* compile-time check: the capsule's work memory fits every function */\n"
        "#define DS_FITS(n) typedef char ds_fits_##n[(n##_SZ_ARG <= DS_SZ_ARG && "
        "n##_SZ_RES <= DS_SZ_RES && n##_SZ_IW <= DS_SZ_IW && n##_SZ_W <= DS_SZ_W) ? 1 : -1]\n"
        f"{checks}\n\n"
        "const ds_function_entry ds_functions[DS_N_FUNCTIONS] = {\n"
        f"{entries}\n}};\n")
    return "\n".join(header), source


def _parts_header(parts: list[RuntimePart]) -> str:
    with_memory = [p for p in parts if p.memory is not None]
    fields = [f"    {p.memory} {p.name};" for p in with_memory] or [
        "    char unused; /* no part has memory: keeps the struct non-empty */"]
    return "\n".join([
        "/* delayshield: the runtime parts of this build and their memory (generated) */",
        "#ifndef DS_PARTS_H", "#define DS_PARTS_H",
        *(f'#include "{p.header}"' for p in parts if p.header),
        "struct ds_parts {", *fields, "};", "#endif", ""])


def _config_header(spec: FilterSpec | StepSpec, solver: str, has_nominal: bool,
                   block: int) -> str:
    """``ds_config.h``: dimensions, bounds, margin, tolerance, solver settings (macros only,
    so that every file of the build can include it)."""
    step = spec if isinstance(spec, StepSpec) else None
    flt = step.filter if step is not None else spec
    assert isinstance(flt, FilterSpec)
    scalar = flt.scalar
    d = _dims(spec)
    return "\n".join([
        "/* delayshield: generated configuration */",
        "#ifndef DS_CONFIG_H", "#define DS_CONFIG_H", "#include <math.h>",
        f"#define DS_NX {d['nx']}", f"#define DS_NS {d['ns']}", f"#define DS_NU {flt.n_u}",
        f"#define DS_TAU {d['tau']}", f"#define DS_CHAIN {d['chain']}", f"#define DS_M {flt.m}",
        f"#define DS_MARGIN {_c_double(flt.margin)}", f"#define DS_TOL {_c_double(flt.tol)}",
        f"#define DS_HAS_STEP {int(step is not None)}",
        f"#define DS_HAS_NOMINAL {int(has_nominal)}",
        f"#define DS_AUGMENTED {int(step is not None and step.shield_state == 'augmented')}",
        *(f"#define DS_SOLVER_{name.upper()} {k}" for k, name in enumerate(SOLVERS)),
        f"#define DS_SOLVER DS_SOLVER_{solver.upper()}",
        f"#define DS_GRID {scalar.grid_points if scalar is not None else 4}",
        f"#define DS_BLOCK {block}",
        f"#define DS_RADIUS {_c_double(scalar.search_radius if scalar is not None else 1.0)}",
        f"#define DS_LB_VALUES {{{', '.join(_c_double(v) for v in flt.lower)}}}",
        f"#define DS_UB_VALUES {{{', '.join(_c_double(v) for v in flt.upper)}}}",
        *_solver_config(flt),
        *_priority_config(flt),
        "#endif", "",
    ])


@casadi_guarded
def generate_sources(spec: FilterSpec | StepSpec) -> dict[str, str]:
    """C sources of the compiled filter or step: ``{filename: text}``.

    Files: ``ds_model.c``/``ds_model.h`` (CasADi-generated functions), ``ds_config.h``
    (dimensions, bounds, margin, tolerance, solver settings), ``ds_status.h`` (status codes,
    from :mod:`~delayshield.native.status`), ``ds_functions.h``/``ds_functions.c`` (the
    table of generated functions), ``ds_parts.h`` (the runtime parts' memory), the runtime
    (``ds_core.h``/``ds_core.c``: the capsule; ``ds_filter.c``; the solver part, e.g.
    ``ds_scalar.c``; with a step ``ds_step.c``) and ``ds_shield.h`` (the public C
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
    if flt.solver is not None:
        known = {fn.name() for fn in funcs}
        funcs.extend(fn for fn in flt.solver.functions() if fn.name() not in known)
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
    names = [fn.name() for fn in funcs]
    clash = sorted({n for n in names if names.count(n) > 1})
    if clash:
        raise InvalidInputError(f"two functions of one build share the C name(s) {clash}")
    model_c, model_h = _generate_model(funcs)
    return {"ds_model.c": model_c, "ds_model.h": model_h,
            **runtime_sources(spec, funcs, has_nominal, block)}


def runtime_sources(spec: FilterSpec | StepSpec, funcs: list[ca.Function], has_nominal: bool,
                    block: int) -> dict[str, str]:
    """The runtime files of a build (everything but ``ds_model.c``/``ds_model.h``)."""
    step = spec if isinstance(spec, StepSpec) else None
    flt = step.filter if step is not None else spec
    assert isinstance(flt, FilterSpec)
    solver = solver_of(flt)
    parts = [p for p in RUNTIME_PARTS if p.needed(flt, step, solver)]
    table_h, table_c = _function_table(funcs)
    files = {"ds_config.h": _config_header(spec, solver, has_nominal, block),
             "ds_status.h": status.c_header(), "ds_functions.h": table_h,
             "ds_functions.c": table_c, "ds_parts.h": _parts_header(parts)}
    for name in CORE_HEADERS:
        files[name] = _runtime_file(name)
    if step is not None and step.fast is not None:
        files["ds_fast_config.h"] = fast_config_header(step.fast, step.n_x, flt.n_u,
                                                       step.chain - step.fast.backup_chain)
    for part in parts:
        for file in (part.header, *part.sources):
            if file is not None:
                files[file] = _runtime_file(file)
    if solver in ("qp", "projection"):
        for file in DAQP_FILES:
            files["DAQP_LICENSE" if file == "LICENSE" else file] = _runtime_file(file)
    return files


def export_c(spec: FilterSpec | StepSpec, path: str | Path) -> list[Path]:
    """Write the C sources of ``spec`` (plus ``ds_signature.c``) to the folder ``path``.

    Compile every ``.c`` file with your code, e.g. ``cc -std=c99 -O2 -c *.c`` (add
    ``-DDS_NO_MALLOC`` for firmware without ``malloc``), and call the shield through a
    capsule that owns its memory (``ds_shield.h`` declares the interface and documents the
    layouts; ``ds_status.h`` the status codes)::

        static ds_capsule shield;               /* or ds_create(&ptr) / ds_free(ptr) */
        if (ds_init(&shield) != DS_OK) { ... }
        int status = ds_step(&shield, x, buf, out);   /* symbolic nominal */
        int status = ds_filter(&shield, s, u_h, out); /* the shield alone */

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
    sources["ds_signature.c"] = signature_source(signature_text(spec, key, sanitize=()))
    written = []
    for name, text in sources.items():
        p = target / name
        p.write_text(text)
        written.append(p)
    return written
