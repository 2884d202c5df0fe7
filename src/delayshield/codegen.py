"""C code generation and the native (compiled) controller step.

The per-step computation of :class:`~delayshield.controller.SafeController` (predictor, eq. 18;
nominal controller when it is given symbolically; shield, eqs. 20-21) is emitted as C:
CasADi's code generator writes the model functions (``ds_predict``, ``ds_nominal``,
``ds_psi``, ``ds_psi_min``) and a small runtime (``_runtime.c``) implements the pass-through
test and the exact scalar solver on top of them, step for step like the Python solver.

:func:`export_c` writes these sources for embedding (e.g. in firmware);
:class:`NativeStep` compiles them once with the system C compiler into a shared library
(cached on disk by a hash of the sources) and calls it through ``ctypes`` with
preallocated buffers, so that one controller step is one native call.
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
import shutil
import subprocess
import tempfile
import threading
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from .errors import CompilerNotFoundError, DelayShieldError, InvalidInputError

if TYPE_CHECKING:
    from .controller import SafeController

__all__ = ["CompilerNotFoundError", "NativeStep", "export_c", "find_compiler", "generate_sources"]

CFLAGS = ("-O2", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math", "-std=c99")
STATUS_PASS, STATUS_MODIFIED, STATUS_FALLBACK, STATUS_INFEASIBLE, STATUS_BAD_NOMINAL = range(5)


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


def _c_double(v: float) -> str:
    if math.isinf(v):
        return "INFINITY" if v > 0 else "(-INFINITY)"
    return repr(float(v))


@dataclass(frozen=True, kw_only=True)
class _Layout:
    n_x: int
    n_u: int
    tau: int
    m: int
    has_nominal: bool
    scalar_solver: bool


def generate_sources(controller: SafeController) -> dict[str, str]:
    """C sources of the controller's native step: ``{filename: text}``.

    Files: ``ds_model.c``/``ds_model.h`` (CasADi-generated model functions),
    ``ds_config.h`` (dimensions, bounds, margin, solver settings), ``ds_runtime.c``
    (pass-through test, exact scalar solver, ``ds_filter``, ``ds_step``) and
    ``ds_shield.h`` (the public C interface).
    """
    from .solvers.scalar import ScalarExactSolver

    system, shield = controller.system, controller.shield
    tau = controller.delay if controller.mode == "compensated" else 0
    n_x, n_u = system.n_x, system.n_u
    x = ca.SX.sym("x", n_x)
    buf = ca.SX.sym("buf", n_u, max(tau, 1))
    z = x
    for k in range(tau):
        z = system.symbolic(z, buf[:, k])
    u = ca.SX.sym("u", n_u)
    funcs = [
        ca.Function("ds_predict", [x, buf], [z]),
        ca.Function("ds_psi", [x, u], [shield.constraints(x, u)]),
        ca.Function("ds_psi_min", [x, u], [shield.min_constraint(x, u)]),
    ]
    nominal_fn = controller.nominal_function
    if nominal_fn is not None:
        funcs.append(ca.Function("ds_nominal", [x], [nominal_fn(x)]))
    # for vectorised rollouts: the model's step and min_i h_i
    funcs.append(ca.Function("ds_f", [x, u], [system.symbolic(x, u)]))
    funcs.append(ca.Function("ds_h", [x], [ca.mmin(ca.vertcat(
        *[b.h_function(x) for b in controller.barriers]))]))
    solver = shield.solver
    scalar = isinstance(solver, ScalarExactSolver)
    block = 8 if isinstance(solver, ScalarExactSolver) and solver.grid_points >= 8 else 1
    if block > 1:
        from .solvers.scalar import _grid_function

        grid_fn = _grid_function(shield.min_constraint, block)
        xs, us = ca.SX.sym("x", n_x), ca.SX.sym("u", 1, block)
        funcs.append(ca.Function("ds_psi_block", [xs, us], [grid_fn(xs, us)]))
    local = _native_nlp(solver)
    if local is not None:
        funcs.extend(local.native_candidates())
    grid = solver.grid_points if isinstance(solver, ScalarExactSolver) else 4
    radius = solver.search_radius if isinstance(solver, ScalarExactSolver) else 1.0
    model_c, model_h = _generate_model(funcs)
    sz = {name: max(getattr(fn, f"sz_{name}")() for fn in funcs)
          for name in ("arg", "res", "iw", "w")}
    lb, ub = system.lower_bounds, system.upper_bounds
    layout = _Layout(n_x=n_x, n_u=n_u, tau=tau, m=len(shield.barriers),
                     has_nominal=nominal_fn is not None, scalar_solver=scalar)
    config = "\n".join([
        "/* delayshield: generated configuration */",
        "#ifndef DS_CONFIG_H", "#define DS_CONFIG_H", "#include <math.h>",
        f"#define DS_NX {layout.n_x}", f"#define DS_NU {layout.n_u}",
        f"#define DS_TAU {layout.tau}", f"#define DS_M {layout.m}",
        f"#define DS_MARGIN {_c_double(shield.margin)}", f"#define DS_TOL {_c_double(shield.tol)}",
        f"#define DS_HAS_NOMINAL {int(layout.has_nominal)}",
        f"#define DS_SCALAR_SOLVER {int(scalar)}",
        f"#define DS_GRID {grid}",
        f"#define DS_BLOCK {block}",
        f"#define DS_RADIUS {_c_double(radius)}",
        *(f"#define DS_SZ_{k.upper()} {v}" for k, v in sz.items()),
        f"static const double DS_LB[{n_u}] = {{{', '.join(_c_double(v) for v in lb)}}};",
        f"static const double DS_UB[{n_u}] = {{{', '.join(_c_double(v) for v in ub)}}};",
        "#endif", "",
    ])
    runtime = resources.files("delayshield").joinpath("_runtime.c").read_text()
    api = "\n".join([
        "/* delayshield: native shield interface (see ds_runtime.c for the status codes) */",
        "#ifndef DS_SHIELD_H", "#define DS_SHIELD_H",
        "int ds_filter(const double *x, const double *uh, double *out);",
        "void ds_predict_state(const double *x, const double *buf, double *xhat);",
        "void ds_push(double *buf, const double *u);",
        "int ds_step(const double *x, double *buf, double *out);" if layout.has_nominal else "",
        "#endif", "",
    ])
    return {"ds_model.c": model_c, "ds_model.h": model_h, "ds_config.h": config,
            "ds_runtime.c": runtime, "ds_shield.h": api}


def _native_nlp(solver: object) -> Any:
    """The SQP local solver behind a shield's back-end, if CasADi can generate C for it."""
    from .solvers.nlp import MultiStartSolver, NLPSolver

    local = solver.local_solver if isinstance(solver, MultiStartSolver) else solver
    if isinstance(local, NLPSolver) and local.plugin == "sqpmethod":
        return local
    return None


def _generate_model(funcs: list[ca.Function]) -> tuple[str, str]:
    """``ds_model.c`` and ``ds_model.h`` from CasADi's code generator."""
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator("ds_model.c", {"with_header": True})
        for fn in funcs:
            gen.add(fn)
        gen.generate(tmp + os.sep)
        return (Path(tmp) / "ds_model.c").read_text(), (Path(tmp) / "ds_model.h").read_text()


def export_c(controller: SafeController, path: str | Path) -> list[Path]:
    """Write the C sources of ``controller``'s step to the folder ``path``.

    Compile them with, e.g., ``cc -O2 -c ds_model.c ds_runtime.c`` and call
    ``ds_step(x, buf, out)`` (symbolic nominal) or ``ds_filter(x, u_H, out)`` from your
    code; ``ds_shield.h`` declares them and ``ds_runtime.c`` documents the layouts.

    Returns the written paths.
    """
    target = Path(path)
    if target.exists() and not target.is_dir():
        raise InvalidInputError(f"export_c needs a folder, but {str(target)!r} is a file")
    target.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in generate_sources(controller).items():
        p = target / name
        p.write_text(text)
        written.append(p)
    return written


def _compile(sources: dict[str, str], compiler: str) -> Path:
    digest = hashlib.sha256()
    for name in sorted(sources):
        digest.update(name.encode() + b"\0" + sources[name].encode() + b"\0")
    digest.update(" ".join((compiler, *CFLAGS)).encode())
    key = digest.hexdigest()[:24]
    folder = cache_dir()
    lib = folder / f"ds_{key}.so"
    if lib.exists():
        return lib
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        for name, text in sources.items():
            (Path(tmp) / name).write_text(text)
        out = Path(tmp) / "lib.so"
        cmd = [compiler, *CFLAGS, "-o", str(out), "ds_model.c", "ds_runtime.c", "-lm"]
        proc = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True)
        if proc.returncode != 0:
            raise DelayShieldError(f"compiling the native step failed:\n{proc.stderr[-4000:]}")
        os.replace(out, lib)
    return lib


_LIBRARY_LOCKS: dict[str, threading.Lock] = {}
_LOCKS_GUARD = threading.Lock()


def _library_lock(path: Path) -> threading.Lock:
    """One lock per loaded library: its work memory is static and shared by every
    controller with the same configuration (the process loads a library once)."""
    with _LOCKS_GUARD:
        return _LIBRARY_LOCKS.setdefault(str(path), threading.Lock())


class NativeStep:
    """The compiled controller step, called through ``ctypes`` with preallocated buffers.

    Controllers with the same configuration share one loaded library and its static work
    memory; each call holds that library's lock, so controllers may run in different
    threads (their native calls are serialised). One controller must not be stepped from
    two threads at once (its buffers are its own state).

    Parameters
    ----------
    controller : SafeController
        Supplies the model, barriers, shield settings, delay and mode.
    compiler : str, optional
        Path of the C compiler; default :func:`find_compiler`.

    Raises
    ------
    CompilerNotFoundError
        If no compiler is available.
    """

    def __init__(self, controller: SafeController, compiler: str | None = None) -> None:
        cc = compiler or find_compiler()
        if cc is None:
            raise CompilerNotFoundError(
                "no C compiler found (looked for $CC, cc, gcc, clang); the compiled backend "
                "needs one"
            )
        self.sources = generate_sources(controller)
        self.library_path = _compile(self.sources, cc)
        lib = ctypes.CDLL(str(self.library_path))
        self._lib = lib
        self._lock = _library_lock(self.library_path)
        system = controller.system
        self.n_x, self.n_u, self.m = system.n_x, system.n_u, len(controller.shield.barriers)
        self.has_nominal = controller.nominal_function is not None
        vp = ctypes.c_void_p
        lib.ds_filter.argtypes = [vp, vp, vp]
        lib.ds_filter.restype = ctypes.c_int
        lib.ds_predict_state.argtypes = [vp, vp, vp]
        lib.ds_predict_state.restype = None
        lib.ds_push.argtypes = [vp, vp]
        lib.ds_push.restype = None
        self.x = np.zeros(self.n_x)
        self.uh = np.zeros(self.n_u)
        self.xhat = np.zeros(self.n_x)
        self.filter_out = np.zeros(self.n_u + self.m)
        self.step_out = np.zeros(2 * self.n_u + self.n_x + self.m)
        self._filter = lib.ds_filter
        self._predict = lib.ds_predict_state
        self._push = lib.ds_push
        self._px, self._puh = self.x.ctypes.data, self.uh.ctypes.data
        self._pxhat = self.xhat.ctypes.data
        self._pfilter_out, self._pstep_out = self.filter_out.ctypes.data, self.step_out.ctypes.data
        # Several inputs: the SQP solves of the shield run from the same library.
        local = _native_nlp(controller.shield.solver)
        self.native_nlp = local is not None
        if local is not None:
            local.attach_native(*(ca.external(fn.name(), str(self.library_path))
                                  for fn in local.native_candidates()))
        lib.ds_f_batch.argtypes = [ctypes.c_int, vp, vp, vp]
        lib.ds_f_batch.restype = None
        lib.ds_h_batch.argtypes = [ctypes.c_int, vp, vp]
        lib.ds_h_batch.restype = None
        if self.has_nominal:
            lib.ds_step.argtypes = [vp, vp, vp]
            lib.ds_step.restype = ctypes.c_int
            self._step = lib.ds_step
            lib.ds_step_batch.argtypes = [ctypes.c_int, vp, vp, vp, vp, vp]
            lib.ds_step_batch.restype = None
            self._step_batch = lib.ds_step_batch
        tau = controller.delay if controller.mode == "compensated" else 0
        self.buffer_size = self.n_u * max(tau, 1)
        self.out_size = 2 * self.n_u + self.n_x + self.m

    def step(self, x: NDArray[np.float64], buf: NDArray[np.float64]) -> int:
        """``ds_step``: one whole controller step; results in ``step_out``.

        ``buf`` (``(n_u, tau)``, Fortran order) is updated in place on status 0 or 1.
        """
        with self._lock:
            self.x[:] = x
            return int(self._step(self._px, buf.ctypes.data, self._pstep_out))

    def step_batch(self, X: NDArray[np.float64], BUF: NDArray[np.float64],
                   OUT: NDArray[np.float64], status: NDArray[np.int32],
                   alive: NDArray[np.int32]) -> None:
        """``ds_step_batch``: one step of ``n`` rollouts in one native call.

        ``X`` ``(n, n_x)``, ``BUF`` ``(n, buffer_size)`` (updated in place), ``OUT``
        ``(n, out_size)``, ``status`` and ``alive`` ``(n,)`` int32; all C-contiguous.
        """
        with self._lock:
            self._step_batch(X.shape[0], X.ctypes.data, BUF.ctypes.data, OUT.ctypes.data,
                             status.ctypes.data, alive.ctypes.data)

    def model_step_batch(self, X: NDArray[np.float64], U: NDArray[np.float64],
                         out: NDArray[np.float64]) -> None:
        """``out[k] = f(X[k], U[k])`` with the controller's model, for ``(n, n_x)`` arrays."""
        with self._lock:
            self._lib.ds_f_batch(X.shape[0], X.ctypes.data, U.ctypes.data, out.ctypes.data)

    def h_batch(self, X: NDArray[np.float64], out: NDArray[np.float64]) -> None:
        """``out[k] = min_i h_i(X[k])`` for a C-contiguous ``(n, n_x)`` array."""
        with self._lock:
            self._lib.ds_h_batch(X.shape[0], X.ctypes.data, out.ctypes.data)

    def predict(self, x: NDArray[np.float64], buf: NDArray[np.float64]) -> NDArray[np.float64]:
        """``ds_predict_state``; returns a view of ``xhat``."""
        with self._lock:
            self.x[:] = x
            self._predict(self._px, buf.ctypes.data, self._pxhat)
            return self.xhat

    def filter(self, x: NDArray[np.float64], uh: NDArray[np.float64]) -> int:
        """``ds_filter``; results (``u``, then the ``psi`` values) in ``filter_out``."""
        with self._lock:
            self.x[:] = x
            self.uh[:] = uh
            return int(self._filter(self._px, self._puh, self._pfilter_out))

    def push(self, buf: NDArray[np.float64], u: NDArray[np.float64]) -> None:
        """``ds_push``: shift ``u`` into the buffer."""
        with self._lock:
            self.uh[:] = u
            self._push(buf.ctypes.data, self._puh)

    def raw_pointers(self) -> dict[str, Any]:
        """Addresses and functions for benchmarks that call the library directly."""
        return {"lib": self._lib, "x": self._px, "out": self._pstep_out}
