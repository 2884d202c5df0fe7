"""Discrete-time high-order control barrier functions (paper, Section 2, eqs. 3-7)."""

from __future__ import annotations

import contextlib
import math
import numbers
import warnings
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import casadi as ca
import numpy as np

from ._casadi_lock import CASADI_LOCK, casadi_guarded
from ._pickling import SymbolicState
from ._tracing import FloatArray, as_nonnegative_int, as_vector, takes_positional, trace
from .classk import ClassKFunction, ClassKProof, Linear, Tanh, as_class_k, prove_below_identity
from .errors import ClassKWarning, InvalidInputError, RelativeDegreeError
from .interval import IntervalFunction, UnsupportedOperationError, instruction_operands
from .system import DiscreteSystem

__all__ = ["EffectiveDegreeWarning", "HighOrderCBF", "min_h_function", "relative_degree"]


class EffectiveDegreeWarning(UserWarning):
    """A barrier built with a relative degree above the structural one: its lower levels
    depend on the input, and the guarantee needs the robust margin that absorbs it."""


def _sample_points(
    system: DiscreteSystem, n: int, seed: int, sample_states: Any | None
) -> tuple[FloatArray, FloatArray]:
    """States and inputs at which structural dependencies are confirmed numerically
    (read-only arrays; the default ones are drawn once per dimensions, bounds and seed)."""
    lb, ub = system.lower_bounds, system.upper_bounds
    key = (system.n_x, system.n_u, lb.tobytes(), ub.tobytes(), n, seed)
    if sample_states is None and key in _SAMPLES:
        return _SAMPLES[key]
    rng = np.random.default_rng(seed)
    if sample_states is not None:
        xs = np.atleast_2d(np.asarray(sample_states, dtype=float))
        if xs.shape[1] != system.n_x:
            raise InvalidInputError(
                f"sample_states must have shape (k, {system.n_x}), got {np.shape(sample_states)}"
            )
        n = xs.shape[0]
    else:
        scales = np.repeat([0.5, 2.0, 5.0], -(-n // 3))[:n, None]
        xs = rng.standard_normal((n, system.n_x)) * scales
    us = rng.standard_normal((n, system.n_u)) * 2.0
    finite = np.isfinite(lb) & np.isfinite(ub)
    us[:, finite] = rng.uniform(lb[finite], ub[finite], size=(n, int(finite.sum())))
    us = np.clip(us, lb, ub)
    if sample_states is None:
        xs.flags.writeable = us.flags.writeable = False
        _SAMPLES[key] = (xs, us)
    return xs, us


_SAMPLES: dict[tuple[Any, ...], tuple[FloatArray, FloatArray]] = {}


def _validate_rel_tol(rel_tol: Any) -> float:
    if isinstance(rel_tol, bool) or not isinstance(rel_tol, numbers.Real) or not (
        0.0 <= float(rel_tol) < 1.0
    ):
        raise InvalidInputError(
            f"rel_tol must be a real number in [0, 1), got {rel_tol!r}: it is the smallest "
            "ratio |d/du h(...)| / (rounding-error bound of its computation / eps) that "
            "counts as a dependency (default 1e-12)"
        )
    return float(rel_tol)


_CHUNK = 256


class _Partials:
    """``d op / d a`` (and ``d op / d b``) of one CasADi operation, elementwise on
    ``_CHUNK`` points per evaluation (CasADi's own derivative rules, evaluated through a
    ``FunctionBuffer`` on NumPy memory: no conversions)."""

    def __init__(self, op: int, arity: int) -> None:
        args = [ca.SX.sym(f"a{i}", _CHUNK) for i in range(arity)]
        out = ca.SX.unary(op, args[0]) if arity == 1 else ca.SX.binary(op, args[0], args[1])
        ones = ca.DM.ones(_CHUNK)
        # the Jacobian of an elementwise operation is diagonal: J 1 is its diagonal
        fn = ca.Function(f"d_op{op}", args, [ca.jtimes(out, a, ones) for a in args])
        self._inputs = [np.ones(_CHUNK) for _ in range(arity)]
        self._outputs = [np.zeros(_CHUNK) for _ in range(arity)]
        buffer: Any
        buffer, self._trigger = fn.buffer()
        self._keep = (fn, buffer)
        for i, arr in enumerate(self._inputs):
            buffer.set_arg(i, arr.data)
        for i, arr in enumerate(self._outputs):
            buffer.set_res(i, arr.data)

    def __call__(self, rows: list[FloatArray]) -> list[FloatArray]:
        size = rows[0].size
        result = [np.empty(size) for _ in rows]
        for start in range(0, size, _CHUNK):
            stop = min(start + _CHUNK, size)
            for dst, src in zip(self._inputs, rows, strict=True):
                dst[: stop - start] = src[start:stop]
                dst[stop - start:] = 1.0
            self._trigger()
            for dst, src in zip(result, self._outputs, strict=True):
                dst[start:stop] = src[: stop - start]
        return result


_PARTIALS: dict[tuple[int, int], _Partials] = {}


def _partials(op: int, arity: int) -> _Partials:
    """The cached :class:`_Partials` of one operation."""
    key = (op, arity)
    if key not in _PARTIALS:
        _PARTIALS[key] = _Partials(op, arity)
    return _PARTIALS[key]


def _error_bounds(fn: ca.Function, xs: FloatArray,
                  us: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Values of ``fn(x, u)`` (one SX output) and a running bound of their rounding error
    at the sample points: two ``(n, nnz)`` arrays.

    Follows ``fn``'s algorithm instruction by instruction (Wilkinson's running error
    analysis, first order): each value ``v`` carries ``m`` with ``|error(v)| <= eps * m``;
    inputs and constants are exact (``m = 0``), and an operation ``v = op(a, b)`` has
    ``m = |d op/d a| m_a + |d op/d b| m_b + |v|`` (its own rounding). A derivative that is
    zero identically but built from cancelling terms (``2 sin u cos u - 2 cos u sin u``)
    then shows a value tiny against its bound, whatever the units of ``x`` and ``u``.

    Evaluated numerically: every intermediate value in one call of ``fn``'s instructions,
    the local partials by CasADi's derivative rules per kind of operation (vectorised), the
    bound in NumPy.
    """
    n = xs.shape[0]
    inputs = [np.ascontiguousarray(xs.T), np.ascontiguousarray(us.T)]
    steps = fn.n_instructions()
    every = ca.Function("steps", fn.sx_in(), [fn.instructions_sx()])
    values = np.array(every.map(n)(*inputs), dtype=float).reshape(steps, n)
    ops = [fn.instruction_id(k) for k in range(steps)]
    operands = instruction_operands(fn)  # the instructions whose results each one reads
    for k, op in enumerate(ops):
        if op == ca.OP_INPUT:
            i_in = fn.instruction_input(k)
            values[k] = inputs[i_in[0]][i_in[1]]
    partials: dict[int, list[FloatArray]] = {}
    by_op: dict[tuple[int, int], list[int]] = {}
    for k, op in enumerate(ops):
        if op not in (ca.OP_INPUT, ca.OP_CONST, ca.OP_OUTPUT):
            by_op.setdefault((op, len(operands[k])), []).append(k)
    for (op, arity), ks in by_op.items():
        rows = [values[[operands[k][j] for k in ks]].reshape(-1) for j in range(arity)]
        d = [dj.reshape(len(ks), n) for dj in _partials(op, arity)(rows)]
        for i, k in enumerate(ks):
            partials[k] = [dj[i] for dj in d]
    nnz = fn.sparsity_out(0).nnz()
    out_v, out_m = np.zeros((nnz, n)), np.zeros((nnz, n))
    bound = np.zeros((steps, n))
    exact = {k for k, op in enumerate(ops) if op in (ca.OP_INPUT, ca.OP_CONST)}
    with np.errstate(invalid="ignore", over="ignore"):
        for k, op in enumerate(ops):
            if k in exact:
                continue
            if op == ca.OP_OUTPUT:
                nz = fn.instruction_output(k)[1]
                out_v[nz], out_m[nz] = values[operands[k][0]], bound[operands[k][0]]
                continue
            m = np.abs(values[k])
            for j, i in enumerate(operands[k]):
                if i in exact or (op == ca.OP_CONSTPOW and j == 1):
                    continue  # an exact argument (m = 0) adds nothing, even at infinite slope
                m += np.where(bound[i] == 0, 0.0, np.abs(partials[k][j]) * bound[i])
            bound[k] = m
    return out_v.T, out_m.T


def _depends_numerically(jac: ca.Function, xs: FloatArray, us: FloatArray,
                         rel_tol: float, j: int) -> bool:
    """Some ``|d/du h(fbar^j(f(x, u)))| > rel_tol * bound`` at a sample point."""
    jvals, bvals = _error_bounds(jac, xs, us)
    finite = np.isfinite(jvals).all(axis=1)
    if not finite.any():
        raise RelativeDegreeError(
            "could not confirm the relative degree numerically: d/du h(fbar^"
            f"{j}(f(x, u))) is not finite at any sample point; pass sample_states "
            "inside the domain of f and h"
        )
    jvals, bvals = np.abs(jvals[finite]), bvals[finite]
    bvals = np.where(np.isfinite(bvals), bvals, jvals)  # an unknown bound: trust the value
    return bool(np.any((jvals > 0) & (jvals > rel_tol * bvals)))


@casadi_guarded
def relative_degree(
    system: DiscreteSystem,
    h_expr: ca.SX,
    *,
    max_degree: int | None = None,
    n_samples: int = 48,
    seed: int = 0,
    sample_states: Any | None = None,
    rel_tol: float = 1e-12,
) -> int:
    """Relative degree of ``h`` with respect to ``system`` (paper, Section 2, conditions 1-2).

    ``r`` is the smallest ``r >= 1`` with ``d/du [h(fbar^{r-1}(f(x, u)))] != 0`` while the
    same derivative vanishes identically for every smaller index. Each candidate is
    tested structurally (CasADi's sparsity-based ``depends_on``), then confirmed:

    * exactly when the Jacobian ``d/du h(fbar^j(f(x, u)))`` is a constant expression (a
      linear or affine model): it counts if any entry is nonzero, however small (a chain of
      integrators at ``T = 1e-3`` has ``T^n``);
    * otherwise numerically on sample points, relative to a running bound of the rounding
      error of the Jacobian's own computation, so that expressions such as
      ``sin(u)**2 + cos(u)**2`` that depend on ``u`` only formally (their derivative is
      rounding noise of cancelling terms) do not count. The test is scale-free: rescaling
      ``x``, ``u`` or ``h`` does not change the answer.

    Parameters
    ----------
    system : DiscreteSystem
    h_expr : casadi.SX
        ``h`` as an expression of ``system.x_sym``.
    max_degree : int, optional
        Largest degree searched; default ``system.n_x`` (the bound for linear systems)
        plus 2.
    n_samples, seed, sample_states
        Where the numeric confirmation evaluates the Jacobian.
    rel_tol : float
        In ``[0, 1)``. A non-constant Jacobian entry counts as nonzero where
        ``|entry| > rel_tol * bound``, with ``eps * bound`` the first-order bound of its
        rounding error (``eps = 2.2e-16``). The rounding noise of a formal dependency stays
        below ``eps * bound``, so the default ``1e-12`` keeps a safety factor of about 4500
        over it; a genuine dependency has ``|entry|`` close to ``bound`` unless about
        ``-log10(rel_tol)`` digits cancel in it. ``0`` counts every nonzero value.

    Raises
    ------
    InvalidInputError
        Malformed arguments (``rel_tol`` outside ``[0, 1)``, ...).
    RelativeDegreeError
        If no finite relative degree up to ``max_degree`` exists.

    Examples
    --------
    >>> from delayshield import DiscreteSystem, relative_degree
    >>> T = 1e-3  # four integrators: d/du x_1(t + 4) = T^4 = 1e-12
    >>> chain = DiscreteSystem(lambda x, u: [x[0] + T * x[1], x[1] + T * x[2],
    ...                                      x[2] + T * x[3], x[3] + T * u[0]], 4, 1)
    >>> relative_degree(chain, chain.x_sym[0])
    4
    """
    if not isinstance(system, DiscreteSystem):
        raise InvalidInputError(f"system must be a DiscreteSystem, got {type(system).__name__}")
    if not isinstance(h_expr, ca.SX) or h_expr.numel() != 1:
        raise InvalidInputError("h_expr must be a scalar casadi.SX expression of system.x_sym")
    if isinstance(n_samples, bool) or not isinstance(n_samples, numbers.Integral) or (
        n_samples < 1
    ):
        raise InvalidInputError(f"n_samples must be a positive integer, got {n_samples!r}")
    rel_tol = _validate_rel_tol(rel_tol)
    x, u = system.x_sym, system.u_sym
    limit = system.n_x + 2 if max_degree is None else as_nonnegative_int(max_degree, "max_degree")
    h_fun = ca.Function("h", [x], [h_expr])
    zero_u = ca.SX.zeros(system.n_u)
    xs, us = _sample_points(system, n_samples, seed, sample_states)
    z = system.symbolic(x, u)
    for j in range(limit):
        expr = h_fun(z)
        if ca.depends_on(expr, u):
            jac = ca.jacobian(expr, u)
            if not ca.depends_on(jac, ca.vertcat(x, u)):
                # a constant Jacobian (linear in u): decided exactly, at any scale
                if np.any(np.asarray(ca.evalf(jac), dtype=float) != 0.0):
                    return j + 1
            else:
                if _depends_numerically(ca.Function("dh_du", [x, u], [jac]), xs, us,
                                        rel_tol, j):
                    return j + 1
        z = system.symbolic(z, zero_u)
    raise RelativeDegreeError(
        f"h has no finite relative degree <= {limit} with respect to {system.name}: "
        "h(fbar^j(f(x, u))) does not depend on u for any j < "
        f"{limit} (no input chain reaches h)"
    )


_structural_degree = relative_degree


def _psi_recursion(system: DiscreteSystem, h_expr: ca.SX, h_function: ca.Function,
                   alphas: Sequence[ClassKFunction]) -> tuple[list[ca.SX], list[ca.SX]]:
    """``[psi_0(x, u), ..., psi_r(x, u)]`` of eq. 3 and the levels ``psi_j(x, 0)``, j < r.

    Written as in eq. 3, each order calls the previous one twice, so the graph doubles with
    every order (393k instructions in ``psi_r`` for a chain of 16 integrators). Every
    ``psi_i(fbar^k(z), 0)`` is a value at one of the predicted states
    ``z in {x, f(x, u)}``, ``k`` steps of ``f(., 0)`` on, so each is built once and shared:
    ``O(r^2)`` nodes (then one CSE pass). The operations are those of the recursion as
    written, so the values are the same bit for bit wherever every intermediate is finite
    (CasADi folds ``a - a`` to 0 on a shared node, where an overflowing ``a`` would have
    given NaN).
    """
    x, u = system.x_sym, system.u_sym
    zero_u = ca.DM.zeros(system.n_u)
    roots = (x, system.symbolic(x, u))
    states: dict[tuple[int, int], ca.SX] = {}
    values: dict[tuple[int, int, int], ca.SX] = {}
    gains: dict[tuple[int, int, int], ca.SX] = {}

    def state(b: int, k: int) -> ca.SX:  # fbar^k(roots[b])
        if k == 0:
            return roots[b]
        if (b, k) not in states:
            states[b, k] = system.function(state(b, k - 1), zero_u)
        return states[b, k]

    def gain(i: int, b: int, k: int) -> ca.SX:  # alpha_i(psi_{i-1}(fbar^k(root), 0))
        if (i, b, k) not in gains:
            gains[i, b, k] = alphas[i - 1](value(i - 1, b, k))
        return gains[i, b, k]

    def value(i: int, b: int, k: int) -> ca.SX:  # psi_i(fbar^k(root), 0)
        if (i, b, k) not in values:
            if i == 0:
                values[i, b, k] = h_expr if (b, k) == (0, 0) else h_function(state(b, k))
            else:
                values[i, b, k] = (value(i - 1, b, k + 1) - value(i - 1, b, k)
                                   + gain(i, b, k))
        return values[i, b, k]

    r = len(alphas)
    psi = [value(j - 1, 1, 0) - value(j - 1, 0, 0) + gain(j, 0, 0) for j in range(1, r + 1)]
    # one CSE pass merges what the memo cannot see: equal subexpressions of different
    # predicted states (f(x, u) and f(x, 0) agree in every component u does not enter)
    shared = ca.cse([*psi, *(value(j, 0, 0) for j in range(r))])
    return [h_expr, *shared[:r]], shared[r:]


class HighOrderCBF(SymbolicState):
    """Discrete-time high-order control barrier function (paper, eqs. 3-7).

    Builds ``psi_0 = h`` and, for ``j = 1..r`` (eq. 3),
    ``psi_j(x, u) = psi_{j-1}(f(x, u), 0) - psi_{j-1}(x, 0) + alpha_j(psi_{j-1}(x, 0))``,
    the sets ``C_j = {x | psi_j(x, 0) >= 0}`` (eq. 4), ``C_hat`` = their intersection for
    ``j < r`` (eq. 5) and the permissive inputs ``K(x) = {u | psi_r(x, u) >= 0}`` (eq. 7).

    Parameters
    ----------
    system : DiscreteSystem
        The plant (or an augmented system from :func:`~delayshield.delay.augment`).
    h : callable
        ``h(x) -> float`` defining the safe set ``C = {h >= 0}`` (eq. 2), traced once.
        On a system with an exogenous signal
        (:meth:`~delayshield.system.DiscreteSystem.with_signal`), ``h(x, p)`` (two
        positional parameters without defaults) receives the plant state and the signal;
        ``h(z)`` receives the full state ``z = [x, p]``.
    alphas : sequence
        ``r`` extended class-K functions (:class:`~delayshield.classk.Linear`,
        :class:`~delayshield.classk.Tanh`, :class:`~delayshield.classk.Custom`, a float ``a``
        meaning ``Linear(a)``, or a callable), one per order.
    max_relative_degree : int, optional
        Search bound for the relative degree (default ``n_x + 2``).
    sample_states : (k, n_x) array_like, optional
        Points for the numeric confirmation of the relative degree.
    rel_tol : float
        Tolerance of that confirmation, in ``[0, 1)``: a derivative counts as nonzero above
        ``rel_tol`` times the bound of its own rounding error (see
        :func:`relative_degree`); scale-free, so the sampling period and the units of the
        state and input do not matter.
    relative_degree : int, optional
        An *effective* relative degree ``r`` at or above the structural one (default: the
        structural one). With ``from_continuous(method="rk4")`` or an exact zero-order hold
        a position barrier has relative degree 1 through a ``T^2 u / 2`` term, and a shield
        of degree 1 commands huge inputs; ``relative_degree=2`` builds eq. 3 with two
        alphas anyway. The levels below the top then depend (a little) on ``u``: the plant
        can lose up to ``gamma_j = sup [psi_j(f(x, 0), 0) - psi_j(f(x, u), 0)]`` per step at
        level ``j``, which the induction of Prop. 2 does not allow for. It is *sound* only
        with the shield margin of :func:`~delayshield.robust.robust_margin`, which bounds
        ``gamma_j`` over the input box and absorbs it like a disturbance (``w = 0`` for an
        exact model): an :class:`EffectiveDegreeWarning` says so.
    name : str, optional
        Label for messages.
    priority : int
        Importance of this barrier when no input satisfies every barrier of a shield
        (larger is more important, default 0): the ``best_effort`` answer keeps the
        barriers of the highest priority first (:mod:`delayshield.solvers.priority`).
        It does not change a shield's answer while a permissive input exists.

    Attributes
    ----------
    relative_degree : int
        ``r``: the paper's conditions 1-2, or the effective degree asked for.
    structural_relative_degree : int
        The relative degree of conditions 1-2.
    alphas : tuple of ClassKFunction
    psi_functions : tuple of casadi.Function
        ``psi_functions[j](x, u)`` for ``j = 0..r``.

    Raises
    ------
    RelativeDegreeError
        ``h`` has no finite relative degree, or ``len(alphas) != r``.
    NotClassKError
        An alpha is not an extended class-K function with ``alpha(l) <= l``.

    Examples
    --------
    >>> from delayshield.systems import unicycle
    >>> system = unicycle.make_system()
    >>> cbf = unicycle.make_barrier(system)
    >>> cbf.relative_degree
    2
    >>> bool(cbf.in_safe_set(unicycle.X0))
    True
    """

    def __init__(
        self,
        system: DiscreteSystem,
        h: Callable[..., Any],
        alphas: Sequence[ClassKFunction | float | Callable[[Any], Any]],
        *,
        max_relative_degree: int | None = None,
        sample_states: Any | None = None,
        rel_tol: float = 1e-12,
        relative_degree: int | None = None,
        name: str | None = None,
        priority: int = 0,
    ) -> None:
        with CASADI_LOCK:
            if not isinstance(system, DiscreteSystem):
                raise InvalidInputError(
                    f"system must be a DiscreteSystem, got {type(system).__name__}"
                )
            if isinstance(priority, bool) or not isinstance(priority, (int, np.integer)):
                raise InvalidInputError(f"priority must be an integer, got {priority!r}")
            self.priority = int(priority)
            rel_tol = _validate_rel_tol(rel_tol)
            self.system = system
            self.name = name or "h"
            x, u = system.x_sym, system.u_sym
            if isinstance(h, ca.Function):
                if h.n_in() != 1 or h.numel_in(0) != system.n_x or h.numel_out(0) != 1:
                    raise InvalidInputError(
                        f"h as a casadi.Function must map ({system.n_x},) to a scalar, got "
                        f"{h.n_in()} input(s) of size {h.numel_in(0)} and output size "
                        f"{h.numel_out(0)}"
                    )
                h_expr = h(x)
            elif system.n_p and takes_positional(h, 2):
                h_expr = trace(h, [x[: system.n_plant], x[system.n_plant:]], 1, "h(x, p)")
            else:
                h_expr = trace(h, [x], 1, "h(x)")
            self.h_expr: ca.SX = h_expr
            self.h_function = ca.Function("h", [x], [h_expr], ["x"], ["h"])
            structural = _structural_degree(
                system, h_expr, max_degree=max_relative_degree, sample_states=sample_states,
                rel_tol=rel_tol,
            )
            self.structural_relative_degree = structural
            if relative_degree is None:
                self.relative_degree = structural
            else:
                chosen = as_nonnegative_int(relative_degree, "relative_degree", allow_zero=False)
                if chosen < structural:
                    raise RelativeDegreeError(
                        f"relative_degree={chosen} is below h's structural relative degree "
                        f"{structural} with respect to {system.name}: psi_{chosen} would not "
                        "depend on u")
                if chosen > structural + system.n_x + 2:
                    raise RelativeDegreeError(
                        f"relative_degree={chosen} is far above the structural {structural} "
                        f"(at most n_x + 2 more, {structural + system.n_x + 2})")
                self.relative_degree = chosen
                if chosen > structural:
                    warnings.warn(
                        f"{name or 'h'}: relative_degree={chosen} above the structural "
                        f"{structural}: psi_1..psi_{chosen - 1} depend on u, which the plain "
                        "guarantee does not cover; shield with Shield(..., margin=robust_margin("
                        "system, barrier, w, tau, region).delta), which absorbs that dependence "
                        "(w = 0 for an exact model)", EffectiveDegreeWarning, stacklevel=2)
            given: Any = alphas
            if isinstance(given, (ClassKFunction, numbers.Real)) or callable(given):
                given = [given]
            if given is None or isinstance(given, (str, bytes)) or not isinstance(given, Iterable):
                raise InvalidInputError(
                    f"alphas must be a sequence of class-K functions or gains, got {alphas!r}"
                )
            alphas = list(given)
            r = self.relative_degree
            if len(alphas) != r:
                raise RelativeDegreeError(
                    f"h has relative degree {r} with respect to {system.name}, so exactly {r} "
                    f"class-K function{'s' if r != 1 else ''} (alphas) are needed; got "
                    f"{len(alphas)}"
                )
            self.alphas: tuple[ClassKFunction, ...] = tuple(
                as_class_k(a, j + 1) for j, a in enumerate(alphas)
            )
            for a in self.alphas:
                a.validate()
            psi_exprs, levels = _psi_recursion(system, h_expr, self.h_function, self.alphas)
            self.class_k_proofs: tuple[ClassKProof, ...] = _class_k_proofs(
                self.alphas, levels, x, self.name)
            """Per alpha, how ``alpha_j(l) <= l`` is established on the values its level
            ``psi_{j-1}(x, 0)`` can take over the whole state space
            (:func:`~delayshield.classk.prove_below_identity`): ``"exact"`` (``Linear``,
            ``Tanh``), ``"proven"`` (interval arithmetic) or ``"sampled"`` (only
            :func:`~delayshield.classk.check_class_k`'s samples; a
            :class:`~delayshield.errors.ClassKWarning` says so)."""
            self.psi_exprs: tuple[ca.SX, ...] = tuple(psi_exprs)
            self.psi_functions: tuple[ca.Function, ...] = tuple(
                ca.Function(f"psi_{j}", [x, u], [expr], ["x", "u"], ["psi"])
                for j, expr in enumerate(psi_exprs))
            self._levels = ca.Function("c_hat_levels", [x], [ca.vertcat(*levels)], ["x"], ["psi"])

    # ------------------------------------------------------------------ evaluation
    @property
    def class_k_status(self) -> str:
        """``"exact"``, ``"proven"`` or ``"sampled"``: the weakest of :attr:`class_k_proofs`
        (whether Prop. 2's ``alpha_j(l) <= l`` is proven for every level)."""
        statuses = {p.status for p in self.class_k_proofs}
        return next(s for s in ("sampled", "proven", "exact") if s in statuses or s == "exact")

    @property
    def psi_r_function(self) -> ca.Function:
        """``psi_r(x, u)`` as a CasADi function (the permissive test of eq. 7)."""
        return self.psi_functions[-1]

    def h(self, x: Any, p: Any = None) -> float:
        """``h(x)`` (``h(x, p)`` with the measured signal ``p`` on a system with a signal)."""
        return float(self.h_function(self.system.state_of(x, p)))

    def psi(self, j: int, x: Any, u: Any = None, p: Any = None) -> float:
        """``psi_j(x, u)`` of eq. 3 (``u`` defaults to zero; it matters only for ``j = r``).

        Raises
        ------
        InvalidInputError
            If ``j`` is not in ``0..r`` or ``x``/``u`` have the wrong shape or are not finite.
        """
        r = self.relative_degree
        if isinstance(j, bool) or not isinstance(j, (int, np.integer)) or not 0 <= j <= r:
            raise InvalidInputError(f"j must be an integer in 0..{r}, got {j!r}")
        xv = self.system.state_of(x, p)
        uv = np.zeros(self.system.n_u) if u is None else as_vector(u, self.system.n_u, "u")
        return float(self.psi_functions[int(j)](xv, uv))

    def levels(self, x: Any, p: Any = None) -> FloatArray:
        """``[psi_0(x, 0), ..., psi_{r-1}(x, 0)]``: membership margins of ``C_0..C_{r-1}``."""
        return np.asarray(self._levels(self.system.state_of(x, p)), dtype=float).reshape(-1)

    def in_set(self, j: int, x: Any, tol: float = 0.0) -> bool:
        """``x in C_j`` (eq. 4), i.e. ``psi_j(x, 0) >= -tol``, for ``j < r``."""
        r = self.relative_degree
        if isinstance(j, bool) or not isinstance(j, (int, np.integer)) or not 0 <= j < r:
            raise InvalidInputError(f"C_j is defined for integer j in 0..{r - 1}, got {j!r}")
        return bool(self.levels(x)[j] >= -tol)

    def in_safe_set(self, x: Any, tol: float = 0.0, p: Any = None) -> bool:
        """``x in C_hat`` (eq. 5): ``psi_j(x, 0) >= -tol`` for every ``j < r``."""
        return bool(np.all(self.levels(x, p) >= -tol))

    def is_permissive(self, x: Any, u: Any, tol: float = 0.0, p: Any = None) -> bool:
        """``u in K_psi_r(x)`` (eq. 7): ``psi_r(x, u) >= -tol``."""
        return self.psi(self.relative_degree, x, u, p) >= -tol

    def __repr__(self) -> str:
        return (
            f"HighOrderCBF(name={self.name!r}, system={self.system.name!r}, "
            f"relative_degree={self.relative_degree}, alphas={list(self.alphas)})"
        )


_PROOFS: dict[tuple[Any, float], ClassKProof] = {}
"""Proofs of recent (alpha, level bound) pairs: barriers share their alphas."""


def _level_sup(level: ca.SX, x: ca.SX) -> float:
    """An upper bound of a level over the whole state space (interval arithmetic on
    ``(-inf, inf)^n``; ``inf`` when unbounded or without an interval extension)."""
    try:
        fn = IntervalFunction(ca.Function("level", [x], [level]))
        with np.errstate(all="ignore"):
            _, (hi,) = fn([np.full((1, x.numel()), -np.inf)], [np.full((1, x.numel()), np.inf)])
    except UnsupportedOperationError:
        return math.inf
    top = float(hi[0, 0, 0])
    return math.inf if math.isnan(top) else top


def _class_k_proofs(alphas: Sequence[ClassKFunction], levels: Sequence[ca.SX], x: ca.SX,
                    name: str) -> tuple[ClassKProof, ...]:
    """``alpha_{j+1}(l) <= l`` for the levels ``l`` of ``psi_j(x, 0)``: proven or sampled
    (warned)."""
    out = []
    for j, alpha in enumerate(alphas):
        if isinstance(alpha, (Linear, Tanh)):
            out.append(prove_below_identity(alpha))
            continue
        top = _level_sup(levels[j], x)
        try:
            proof = _PROOFS.get((alpha, top))
        except TypeError:  # unhashable parameters
            proof = None
        if proof is None:
            proof = prove_below_identity(alpha, top)
            with contextlib.suppress(TypeError):
                if len(_PROOFS) >= 256:
                    _PROOFS.pop(next(iter(_PROOFS)))
                _PROOFS[(alpha, top)] = proof
        if proof.status == "sampled":
            sampled = getattr(alpha, "sample_range", 100.0)
            what = ("violates alpha(l) <= l" if proof.counterexample is not None
                    else f"meets alpha(l) <= l on samples of |l| <= {sampled:g} only")
            warnings.warn(
                f"{name}: alpha_{j + 1} = {alpha!r} {what}: {proof.reason}. Its level "
                f"psi_{j}(x, 0) may reach {top:.6g}, and Prop. 2's invariance is proven only "
                f"while it stays below {proof.proven_upto:.6g} (use Linear or Tanh, or an "
                "alpha whose gap l - alpha(l) interval arithmetic can bound; robust_margin "
                "bounds the gap over its region)", ClassKWarning, stacklevel=3)
        out.append(proof)
    return tuple(out)


@casadi_guarded
def min_h_function(barriers: Sequence[HighOrderCBF]) -> ca.Function:
    """``x -> min_i h_i(x)`` over barriers of one system, as a ``casadi.Function``.

    Examples
    --------
    >>> from delayshield.systems import unicycle
    >>> system = unicycle.make_system()
    >>> float(min_h_function([unicycle.make_barrier(system)])([2.0, 0.0, 0.0]))
    3.0
    """
    barriers = list(barriers)
    if not barriers:
        raise InvalidInputError("min_h_function needs at least one barrier")
    xs = ca.SX.sym("x", barriers[0].system.n_x)
    return ca.Function("h_min", [xs], [ca.mmin(ca.vertcat(*[b.h_function(xs)
                                                           for b in barriers]))])
