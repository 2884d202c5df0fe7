"""Validated interval enclosures of traced CasADi functions, vectorised over many boxes.

CasADi has no interval type, so :class:`IntervalFunction` replays the instruction list of
an ``SX`` function (the algorithm CasADi itself would run) on pairs of arrays ``(lo, hi)``,
one entry per box. Every operation returns an interval that contains the exact real result
for every real argument in its input intervals (the *inclusion property*), so the outputs
enclose the range of the real-valued function over each box. Composition keeps inclusion:
the enclosure may be wider than the range (the dependency effect of interval arithmetic),
never narrower; subdividing the box shrinks the over-estimate.

Outward rounding
----------------
* ``+ - * /``, ``sqrt`` and squares are correctly rounded in IEEE 754 double precision
  (round to nearest): the exact result lies within half an ulp of the computed one, so one
  step of ``numpy.nextafter`` away from the interval widens it enough.
* Elementary functions (``sin``, ``exp``, ``log``, ``tanh``, ``pow``, ...) come from the
  platform's maths library, which IEEE 754 does not require to be correctly rounded. Their
  results are widened by a relative ``2**-44`` (about 80 ulps) and one further ulp, far
  beyond the few ulps that glibc and NumPy document for these functions; the test suite
  checks every supported operation against ball arithmetic (python-flint's arb, directed
  rounding) at random points and boxes.
* Periodic functions place their extrema with a slack of ``1e-9`` periods, so an extremum
  is included whenever it might lie in the box (never excluded by the rounding of pi), and
  arguments beyond ``1e6`` in magnitude get the whole range ``[-1, 1]``.
* Constants are the doubles of the traced graph (the model *is* that function); inputs are
  taken exactly as given.

Continuity
----------
Mean-value arguments (``|g(x) - g(y)| <= sup |g'| |x - y|``) need a function that is
continuous along segments; a graph with jumps (``floor``, comparisons, ``if_else``,
``sign``) is reported by ``IntervalFunction.discontinuous_ops``. Derivatives of
continuous, piecewise smooth functions (``fabs``, ``fmin``, ``fmax``) contain such operations
and are fine: their enclosure contains the one-sided derivatives, which bound the function's
variation. Their *second* derivatives are not: CasADi differentiates ``sign`` and the
comparisons to 0, so a Hessian of such a graph says nothing about how its gradient jumps
(a mean-value form of the gradient needs a gradient graph without jumps). CasADi's
derivative of ``fmax`` is a ratio of comparisons whose enclosure at the kink is the whole
line; :func:`minmax_as_abs` rewrites ``fmin``/``fmax`` through ``fabs``, the same real
function, whose derivative ``sign`` encloses to ``[-1, 1]`` there.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ._casadi_lock import casadi_guarded
from .errors import InvalidInputError

__all__ = ["Infimum", "IntervalFunction", "UnsupportedOperationError", "box_split",
           "infimum_1d", "instruction_operands", "minmax_as_abs", "replay"]

FloatArray = NDArray[np.float64]

_INF = math.inf
_REL = 2.0 ** -44
"""Relative widening of elementary-function results (about 80 ulps)."""
_SLACK = 1e-9
"""Slack, in periods, when placing the extrema of periodic functions."""
_BIG = 1e6
"""Arguments of periodic functions beyond this magnitude get the whole range."""

_OPS = {getattr(ca, n): n[3:].lower() for n in dir(ca) if n.startswith("OP_")}
_DISCONTINUOUS = frozenset(
    getattr(ca, f"OP_{n}") for n in ("FLOOR", "CEIL", "SIGN", "LT", "LE", "EQ", "NE",
                                      "NOT", "AND", "OR", "IF_ELSE_ZERO", "FMOD",
                                      "REMAINDER", "COPYSIGN"))


class UnsupportedOperationError(InvalidInputError):
    """A CasADi operation has no interval extension here (the message names it)."""


# ---------------------------------------------------------------------------- rounding
def _dn(x: FloatArray) -> FloatArray:
    """One ulp towards -inf (for correctly rounded operations)."""
    return np.nextafter(x, -_INF)


def _up(x: FloatArray) -> FloatArray:
    return np.nextafter(x, _INF)


def _dn_lib(x: FloatArray) -> FloatArray:
    """Widened downwards for a maths-library result (relative 2^-44 plus one ulp)."""
    return np.nextafter(x - np.abs(x) * _REL, -_INF)


def _up_lib(x: FloatArray) -> FloatArray:
    return np.nextafter(x + np.abs(x) * _REL, _INF)


def _clean(lo: FloatArray, hi: FloatArray) -> tuple[FloatArray, FloatArray]:
    """NaN bounds (``inf - inf``, ...) become unbounded: always a valid enclosure."""
    bad = np.isnan(lo) | np.isnan(hi)
    if bad.any():
        lo = np.where(bad, -_INF, lo)
        hi = np.where(bad, _INF, hi)
    return lo, hi


def _lib(fn: Any, lo: FloatArray, hi: FloatArray) -> tuple[FloatArray, FloatArray]:
    """A nondecreasing maths-library function on ``[lo, hi]``."""
    with np.errstate(all="ignore"):
        return _dn_lib(fn(lo)), _up_lib(fn(hi))


def _mul(al: FloatArray, ah: FloatArray, bl: FloatArray,
         bh: FloatArray) -> tuple[FloatArray, FloatArray]:
    with np.errstate(all="ignore"):
        p = np.stack([al * bl, al * bh, ah * bl, ah * bh])
    p = np.where(np.isnan(p), 0.0, p)  # 0 * inf: the product of 0 and any real is 0
    return _dn(p.min(axis=0)), _up(p.max(axis=0))


def _div(al: FloatArray, ah: FloatArray, bl: FloatArray,
         bh: FloatArray) -> tuple[FloatArray, FloatArray]:
    with np.errstate(all="ignore"):
        q = np.stack([al / bl, al / bh, ah / bl, ah / bh])
    q = np.where(np.isnan(q), 0.0, q)
    straddle = (bl <= 0.0) & (bh >= 0.0)
    lo = np.where(straddle, -_INF, _dn(q.min(axis=0)))
    hi = np.where(straddle, _INF, _up(q.max(axis=0)))
    return lo, hi


def _sq(lo: FloatArray, hi: FloatArray) -> tuple[FloatArray, FloatArray]:
    with np.errstate(all="ignore"):
        a, b = lo * lo, hi * hi
    mn = np.where((lo <= 0.0) & (hi >= 0.0), 0.0, np.minimum(a, b))
    return np.maximum(_dn(mn), 0.0), _up(np.maximum(a, b))


def _fabs(lo: FloatArray, hi: FloatArray) -> tuple[FloatArray, FloatArray]:
    mn = np.where((lo <= 0.0) & (hi >= 0.0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
    return mn, np.maximum(np.abs(lo), np.abs(hi))


def _periodic_has(lo: FloatArray, hi: FloatArray, phase: float,
                  period: float) -> NDArray[np.bool_]:
    """Whether some ``phase + k period`` might lie in ``[lo, hi]`` (with slack)."""
    with np.errstate(all="ignore"):
        k_lo = np.ceil((lo - phase) / period - _SLACK)
        k_hi = np.floor((hi - phase) / period + _SLACK)
    return ~(k_lo > k_hi)  # NaN (an unbounded argument) counts as "might"


def _sin_like(lo: FloatArray, hi: FloatArray, fn: Any, max_at: float,
              min_at: float) -> tuple[FloatArray, FloatArray]:
    """``sin`` (maxima at pi/2, minima at -pi/2) or ``cos`` (0 and pi), period 2 pi."""
    two_pi = 2.0 * math.pi
    with np.errstate(all="ignore"):
        a, b = fn(lo), fn(hi)
    rlo, rhi = _dn_lib(np.minimum(a, b)), _up_lib(np.maximum(a, b))
    wide = ~((hi - lo) < two_pi) | ~(np.abs(lo) < _BIG) | ~(np.abs(hi) < _BIG)
    rhi = np.where(wide | _periodic_has(lo, hi, max_at, two_pi), 1.0, rhi)
    rlo = np.where(wide | _periodic_has(lo, hi, min_at, two_pi), -1.0, rlo)
    return np.maximum(rlo, -1.0), np.minimum(rhi, 1.0)


def _tan(lo: FloatArray, hi: FloatArray) -> tuple[FloatArray, FloatArray]:
    pole = (_periodic_has(lo, hi, math.pi / 2, math.pi) | ~((hi - lo) < math.pi)
            | ~(np.abs(lo) < _BIG) | ~(np.abs(hi) < _BIG))
    rlo, rhi = _lib(np.tan, lo, hi)
    return np.where(pole, -_INF, rlo), np.where(pole, _INF, rhi)


def _even(fn: Any, lo: FloatArray, hi: FloatArray) -> tuple[FloatArray, FloatArray]:
    """An even function increasing on ``[0, inf)`` (``cosh``)."""
    mn, mx = _fabs(lo, hi)
    with np.errstate(all="ignore"):
        return _dn_lib(fn(mn)), _up_lib(fn(mx))


def _clip_domain(lo: FloatArray, hi: FloatArray, low: float,
                 high: float) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """``[lo, hi]`` intersected with the domain ``[low, high]``; empty intersections flagged.

    Outside its domain the real function is undefined (the model yields NaN there); the
    enclosure covers the function where it is defined, and an empty intersection
    gives an unbounded result."""
    empty = ~(hi >= low) | ~(lo <= high)
    return np.maximum(lo, low), np.minimum(hi, high), empty


def _unbounded_where(mask: NDArray[np.bool_], lo: FloatArray,
                     hi: FloatArray) -> tuple[FloatArray, FloatArray]:
    if mask.any():
        lo, hi = np.where(mask, -_INF, lo), np.where(mask, _INF, hi)
    return lo, hi


def _pow_const(lo: FloatArray, hi: FloatArray, c: float) -> tuple[FloatArray, FloatArray]:
    if c == 0.0:
        one = np.ones_like(lo)
        return one, one
    if c == int(c) and abs(c) < 2**53:
        n = int(c)
        with np.errstate(all="ignore"):
            if n > 0 and n % 2 == 1:  # odd: increasing
                return _lib(lambda v: np.power(v, c), lo, hi)
            if n > 0:  # even: |x|^n
                mn, mx = _fabs(lo, hi)
                return np.maximum(_dn_lib(np.power(mn, c)), 0.0), _up_lib(np.power(mx, c))
            # negative integer: 1 / x^|n|
            plo, phi = _pow_const(lo, hi, float(-n))
            one = np.ones_like(lo)
            return _div(one, one, plo, phi)
    plo, phi, empty = _clip_domain(lo, hi, 0.0, _INF)
    with np.errstate(all="ignore"):
        if c > 0:
            rlo, rhi = np.maximum(_dn_lib(np.power(plo, c)), 0.0), _up_lib(np.power(phi, c))
        else:
            rlo, rhi = np.maximum(_dn_lib(np.power(phi, c)), 0.0), _up_lib(np.power(plo, c))
    return _unbounded_where(empty, rlo, rhi)


def _pow(al: FloatArray, ah: FloatArray, bl: FloatArray,
         bh: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``x^y`` for a general exponent: ``exp(y log x)`` on ``x > 0``.

    A base that may be negative gets the whole line: ``pow`` is defined there for integer
    exponents (``(-2)^3 = -8``, which the model evaluates), and its sign alternates."""
    if np.all(bl == bh) and np.all(bl == bl[0]):
        return _pow_const(al, ah, float(bl[0]))
    plo, phi, empty = _clip_domain(al, ah, 0.0, _INF)
    llo, lhi = _lib(np.log, plo, phi)
    mlo, mhi = _mul(llo, lhi, bl, bh)
    rlo, rhi = _lib(np.exp, mlo, mhi)
    return _unbounded_where(empty | ~(al >= 0.0), np.maximum(rlo, 0.0), rhi)


def _atan2(yl: FloatArray, yh: FloatArray, xl: FloatArray,
           xh: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Corners give the range unless the box meets the branch cut (x <= 0, y = 0)."""
    with np.errstate(all="ignore"):
        c = np.stack([np.arctan2(yl, xl), np.arctan2(yl, xh), np.arctan2(yh, xl),
                      np.arctan2(yh, xh)])
    cut = (xl <= 0.0) & (yl <= 0.0) & (yh >= 0.0)
    lo = np.where(cut, -math.pi, _dn_lib(c.min(axis=0)))
    hi = np.where(cut, math.pi, _up_lib(c.max(axis=0)))
    return np.maximum(_dn(lo), -4.0), np.minimum(_up(hi), 4.0)


def _hypot(al: FloatArray, ah: FloatArray, bl: FloatArray,
           bh: FloatArray) -> tuple[FloatArray, FloatArray]:
    amn, amx = _fabs(al, ah)
    bmn, bmx = _fabs(bl, bh)
    with np.errstate(all="ignore"):
        return np.maximum(_dn_lib(np.hypot(amn, bmn)), 0.0), _up_lib(np.hypot(amx, bmx))


def _truth(lo: FloatArray, hi: FloatArray) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """``(surely nonzero, surely zero)``."""
    return (lo > 0.0) | (hi < 0.0), (lo == 0.0) & (hi == 0.0)


def _bool(sure_true: NDArray[np.bool_],
          sure_false: NDArray[np.bool_]) -> tuple[FloatArray, FloatArray]:
    lo = np.where(sure_true, 1.0, 0.0)
    hi = np.where(sure_false, 0.0, 1.0)
    return lo, hi


def _unary(op: int, lo: FloatArray, hi: FloatArray) -> tuple[FloatArray, FloatArray]:
    name = _OPS.get(op, str(op))
    if op == ca.OP_NEG:
        return -hi, -lo
    if op == ca.OP_TWICE:
        return 2.0 * lo, 2.0 * hi  # exact (barring overflow to inf, itself an enclosure)
    if op == ca.OP_SQ:
        return _sq(lo, hi)
    if op == ca.OP_INV:
        one = np.ones_like(lo)
        return _div(one, one, lo, hi)
    if op == ca.OP_SQRT:
        plo, phi, empty = _clip_domain(lo, hi, 0.0, _INF)
        with np.errstate(all="ignore"):
            rlo, rhi = np.maximum(_dn(np.sqrt(plo)), 0.0), _up(np.sqrt(phi))
        return _unbounded_where(empty, rlo, rhi)
    if op == ca.OP_FABS:
        return _fabs(lo, hi)
    if op == ca.OP_SIN:
        return _sin_like(lo, hi, np.sin, math.pi / 2, -math.pi / 2)
    if op == ca.OP_COS:
        return _sin_like(lo, hi, np.cos, 0.0, math.pi)
    if op == ca.OP_TAN:
        return _tan(lo, hi)
    if op == ca.OP_EXP:
        rlo, rhi = _lib(np.exp, lo, hi)
        return np.maximum(rlo, 0.0), rhi
    if op == ca.OP_EXPM1:
        rlo, rhi = _lib(np.expm1, lo, hi)
        return np.maximum(rlo, -1.0), rhi
    if op in (ca.OP_LOG, ca.OP_LOG1P):
        low = 0.0 if op == ca.OP_LOG else -1.0
        plo, phi, empty = _clip_domain(lo, hi, low, _INF)
        rlo, rhi = _lib(np.log if op == ca.OP_LOG else np.log1p, plo, phi)
        return _unbounded_where(empty, rlo, rhi)
    if op in (ca.OP_ASIN, ca.OP_ACOS, ca.OP_ATANH):
        lim = (-1.0, 1.0)
        plo, phi, empty = _clip_domain(lo, hi, *lim)
        if op == ca.OP_ACOS:  # decreasing
            rlo, rhi = _lib(np.arccos, phi, plo)
            rlo, rhi = np.maximum(rlo, 0.0), np.minimum(rhi, 3.2)
        elif op == ca.OP_ASIN:
            rlo, rhi = _lib(np.arcsin, plo, phi)
            rlo, rhi = np.maximum(rlo, -1.6), np.minimum(rhi, 1.6)
        else:
            rlo, rhi = _lib(np.arctanh, plo, phi)
        return _unbounded_where(empty, rlo, rhi)
    if op == ca.OP_ACOSH:
        plo, phi, empty = _clip_domain(lo, hi, 1.0, _INF)
        rlo, rhi = _lib(np.arccosh, plo, phi)
        return _unbounded_where(empty, np.maximum(rlo, 0.0), rhi)
    if op in (ca.OP_ATAN, ca.OP_TANH, ca.OP_SINH, ca.OP_ASINH, ca.OP_ERF):
        fn = {ca.OP_ATAN: np.arctan, ca.OP_TANH: np.tanh, ca.OP_SINH: np.sinh,
              ca.OP_ASINH: np.arcsinh, ca.OP_ERF: _erf}[op]
        rlo, rhi = _lib(fn, lo, hi)
        bound = {ca.OP_ATAN: 1.6, ca.OP_TANH: 1.0, ca.OP_ERF: 1.0}.get(op, _INF)
        return np.maximum(rlo, -bound), np.minimum(rhi, bound)
    if op == ca.OP_COSH:
        rlo, rhi = _even(np.cosh, lo, hi)
        return np.maximum(rlo, 1.0), rhi
    if op in (ca.OP_FLOOR, ca.OP_CEIL, ca.OP_SIGN):
        fn = {ca.OP_FLOOR: np.floor, ca.OP_CEIL: np.ceil, ca.OP_SIGN: np.sign}[op]
        return fn(lo), fn(hi)  # exact, nondecreasing
    if op == ca.OP_NOT:
        sure_true, sure_false = _truth(lo, hi)
        return _bool(sure_false, sure_true)
    if op == ca.OP_ASSIGN:
        return lo, hi
    raise UnsupportedOperationError(
        f"the interval method has no extension of CasADi's operation {name!r}; use "
        "method='sampled' (an estimate) or pass constants you have proved")


def _erf(v: FloatArray) -> FloatArray:
    from scipy.special import erf

    return np.asarray(erf(v), dtype=float)


def _binary(op: int, al: FloatArray, ah: FloatArray, bl: FloatArray,
            bh: FloatArray) -> tuple[FloatArray, FloatArray]:
    name = _OPS.get(op, str(op))
    if op == ca.OP_ADD:
        with np.errstate(all="ignore"):
            return _dn(al + bl), _up(ah + bh)
    if op == ca.OP_SUB:
        with np.errstate(all="ignore"):
            return _dn(al - bh), _up(ah - bl)
    if op == ca.OP_MUL:
        return _mul(al, ah, bl, bh)
    if op == ca.OP_DIV:
        return _div(al, ah, bl, bh)
    if op == ca.OP_CONSTPOW:
        if not (np.all(bl == bh) and np.all(bl == bl[0])):
            raise UnsupportedOperationError("constpow with a non-constant exponent")
        return _pow_const(al, ah, float(bl[0]))
    if op == ca.OP_POW:
        return _pow(al, ah, bl, bh)
    if op == ca.OP_FMIN:
        return np.minimum(al, bl), np.minimum(ah, bh)
    if op == ca.OP_FMAX:
        return np.maximum(al, bl), np.maximum(ah, bh)
    if op == ca.OP_ATAN2:
        return _atan2(al, ah, bl, bh)
    if op == ca.OP_HYPOT:
        return _hypot(al, ah, bl, bh)
    if op in (ca.OP_LT, ca.OP_LE):
        strict = op == ca.OP_LT
        sure_true = (ah < bl) if strict else (ah <= bl)
        sure_false = (al >= bh) if strict else (al > bh)
        return _bool(sure_true, sure_false)
    if op in (ca.OP_EQ, ca.OP_NE):
        same = (al == ah) & (bl == bh) & (al == bl)
        apart = (ah < bl) | (bh < al)
        return _bool(same, apart) if op == ca.OP_EQ else _bool(apart, same)
    if op in (ca.OP_AND, ca.OP_OR):
        at, af = _truth(al, ah)
        bt, bf = _truth(bl, bh)
        if op == ca.OP_AND:
            return _bool(at & bt, af | bf)
        return _bool(at | bt, af & bf)
    if op == ca.OP_IF_ELSE_ZERO:  # if_else_zero(c, x): x if c != 0 else 0
        c_true, c_false = _truth(al, ah)
        lo = np.where(c_true, bl, np.where(c_false, 0.0, np.minimum(bl, 0.0)))
        hi = np.where(c_true, bh, np.where(c_false, 0.0, np.maximum(bh, 0.0)))
        return lo, hi
    raise UnsupportedOperationError(
        f"the interval method has no extension of CasADi's operation {name!r}; use "
        "method='sampled' (an estimate) or pass constants you have proved")


# ---------------------------------------------------------------------------- function
class IntervalFunction:
    """The interval extension of a CasADi ``SX`` function, over many boxes at once.

    Parameters
    ----------
    fn : casadi.Function
        An ``SX`` function (``Function(name, [x, u], [exprs])``), dense vector inputs.

    Attributes
    ----------
    discontinuous_ops : frozenset of str
        The operations of the graph that may jump (``floor``, comparisons, ``if_else``,
        ...): mean-value bounds of the function need none; its derivatives may have them.

    Raises
    ------
    UnsupportedOperationError
        An operation without an interval extension (a call to an external function, ...).

    Examples
    --------
    >>> import casadi as ca, numpy as np
    >>> from delayshield.interval import IntervalFunction
    >>> x = ca.SX.sym("x")
    >>> f = IntervalFunction(ca.Function("f", [x], [ca.sin(x) * x]))
    >>> (lo,), (hi,) = f([np.array([[0.0]])], [np.array([[np.pi]])])
    >>> bool(lo[0, 0] <= 0.0 and hi[0, 0] >= 1.8197)   # max of x sin x on [0, pi]
    True
    """

    @casadi_guarded
    def __init__(self, fn: ca.Function) -> None:
        if not isinstance(fn, ca.Function):
            raise InvalidInputError(f"fn must be a casadi.Function, got {type(fn).__name__}")
        if not fn.is_a("SXFunction"):
            try:
                fn = fn.expand()
            except RuntimeError as exc:
                raise UnsupportedOperationError(
                    f"{fn.name()} cannot be expanded to an SX graph ({exc}); the interval "
                    "method needs the traced expression") from None
        self.function = fn
        self.n_in = fn.n_in()
        self.n_out = fn.n_out()
        self.sizes_in = tuple(fn.numel_in(i) for i in range(self.n_in))
        self.sparsity_out = tuple(fn.sparsity_out(i) for i in range(self.n_out))
        prog: list[tuple[int, tuple[int, ...], tuple[int, ...], float]] = []
        found: set[str] = set()
        for k in range(fn.n_instructions()):
            op = fn.instruction_id(k)
            const = float(fn.instruction_constant(k)) if op == ca.OP_CONST else 0.0
            prog.append((op, tuple(fn.instruction_input(k)), tuple(fn.instruction_output(k)),
                         const))
            if op in _DISCONTINUOUS:
                found.add(_OPS[op])
            if op not in (ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST):
                self._probe(op, len(prog[-1][1]))
        self._prog = prog
        self._n_work = fn.sz_w()
        self.discontinuous_ops = frozenset(found)

    @staticmethod
    def _probe(op: int, arity: int) -> None:
        one = np.ones(1)
        if arity == 1:
            _unary(op, one, one)
        elif arity == 2:
            _binary(op, one, one, one, one)
        else:
            raise UnsupportedOperationError(
                f"the interval method has no extension of CasADi's operation "
                f"{_OPS.get(op, op)!r} with {arity} arguments")

    def __call__(self, lo: Sequence[Any], hi: Sequence[Any]
                 ) -> tuple[list[FloatArray], list[FloatArray]]:
        """Enclosures of every output over ``N`` boxes.

        Parameters
        ----------
        lo, hi : sequence of (N, n_in_i) array_like
            Lower and upper corners of the boxes, one array per function input.

        Returns
        -------
        lo, hi : list of (N, rows, cols) ndarray
            Per output, dense (structural zeros are exact zeros).
        """
        if len(lo) != self.n_in or len(hi) != self.n_in:
            raise InvalidInputError(f"expected {self.n_in} inputs, got {len(lo)}, {len(hi)}")
        los = [np.asarray(a, dtype=float).reshape(-1, s) for a, s in zip(lo, self.sizes_in,
                                                                          strict=True)]
        his = [np.asarray(a, dtype=float).reshape(-1, s) for a, s in zip(hi, self.sizes_in,
                                                                          strict=True)]
        n = los[0].shape[0] if los else 1
        for a, b in zip(los, his, strict=True):
            if a.shape[0] != n or b.shape != a.shape:
                raise InvalidInputError("every input needs the same number of boxes")
            if np.any(a > b):
                raise InvalidInputError("a box needs lo <= hi")
        wl = [np.zeros(n)] * self._n_work
        wh = [np.zeros(n)] * self._n_work
        out_lo = [np.zeros((n, sp.nnz())) for sp in self.sparsity_out]
        out_hi = [np.zeros((n, sp.nnz())) for sp in self.sparsity_out]
        for op, i_in, i_out, const in self._prog:
            if op == ca.OP_INPUT:
                wl[i_out[0]] = los[i_in[0]][:, i_in[1]]
                wh[i_out[0]] = his[i_in[0]][:, i_in[1]]
            elif op == ca.OP_CONST:
                wl[i_out[0]] = np.full(n, const)
                wh[i_out[0]] = wl[i_out[0]]
            elif op == ca.OP_OUTPUT:
                out_lo[i_out[0]][:, i_out[1]] = wl[i_in[0]]
                out_hi[i_out[0]][:, i_out[1]] = wh[i_in[0]]
            elif len(i_in) == 1:
                wl[i_out[0]], wh[i_out[0]] = _clean(*_unary(op, wl[i_in[0]], wh[i_in[0]]))
            else:
                wl[i_out[0]], wh[i_out[0]] = _clean(*_binary(
                    op, wl[i_in[0]], wh[i_in[0]], wl[i_in[1]], wh[i_in[1]]))
        return ([self._dense(a, i) for i, a in enumerate(out_lo)],
                [self._dense(a, i) for i, a in enumerate(out_hi)])

    def _dense(self, nz: FloatArray, i: int) -> FloatArray:
        sp = self.sparsity_out[i]
        out = np.zeros((nz.shape[0], sp.size1(), sp.size2()))
        rows, cols = sp.get_triplet()
        out[:, rows, cols] = nz
        return out


def box_split(lo: FloatArray, hi: FloatArray,
              axis: NDArray[np.intp]) -> tuple[FloatArray, FloatArray]:
    """Both halves of every box ``[lo_i, hi_i]``, cut across its own ``axis[i]``.

    Returns ``(lo, hi)`` of ``2 N`` boxes: the lower halves first, then the upper ones.
    """
    rows = np.arange(lo.shape[0])
    mid = 0.5 * (lo[rows, axis] + hi[rows, axis])
    left_hi = hi.copy()
    left_hi[rows, axis] = mid
    right_lo = lo.copy()
    right_lo[rows, axis] = mid
    return np.vstack([lo, right_lo]), np.vstack([left_hi, hi])


@casadi_guarded
def minmax_as_abs(fn: ca.Function) -> ca.Function:
    """``fn`` with every ``fmin``/``fmax`` written through ``fabs``: the same real function.

    ``max(a, b) = (a + b + |a - b|) / 2`` and ``min(a, b) = (a + b - |a - b|) / 2`` hold over
    the reals, so enclosures of the rewritten graph enclose ``fn``; its derivatives differ
    at the kinks only, where the rewritten one (``sign(a - b)``, enclosed by ``[-1, 1]``)
    stays bounded and CasADi's derivative of ``fmax`` (a ratio of comparisons) does not.

    Parameters
    ----------
    fn : casadi.Function
        An ``SX`` function (or one that expands to it).

    Returns
    -------
    casadi.Function
        Same inputs and outputs.

    Examples
    --------
    >>> import casadi as ca
    >>> from delayshield.interval import minmax_as_abs
    >>> x = ca.SX.sym("x")
    >>> g = minmax_as_abs(ca.Function("g", [x], [ca.fmax(x, 0)]))
    >>> float(g(-2.0)), float(g(3.0))
    (0.0, 3.0)
    """
    if not fn.is_a("SXFunction"):
        fn = fn.expand()
    ins = [ca.SX.sym(f"in{i}", fn.sparsity_in(i)) for i in range(fn.n_in())]

    def through_fabs(op: int, vals: list[ca.SX]) -> ca.SX | None:
        if op not in (ca.OP_FMIN, ca.OP_FMAX):
            return None
        a, b = vals
        gap = ca.fabs(a - b)
        return 0.5 * (a + b + (gap if op == ca.OP_FMAX else -gap))

    outs = replay(fn, ins, operation=through_fabs)
    return ca.Function(f"{fn.name()}_abs", ins, outs)


def instruction_operands(fn: ca.Function) -> list[tuple[int, ...]]:
    """For each instruction ``k`` of the SX function ``fn``: the instructions whose results
    it reads, in argument order (empty for inputs and constants; an output instruction
    reads the one it writes out).

    Examples
    --------
    >>> import casadi as ca
    >>> from delayshield.interval import instruction_operands
    >>> x = ca.SX.sym("x")
    >>> fn = ca.Function("f", [x], [ca.sin(x) * x])
    >>> [ca.Function.instruction_id(fn, k) for k in range(fn.n_instructions())] == [
    ...     ca.OP_INPUT, ca.OP_SIN, ca.OP_MUL, ca.OP_OUTPUT]
    True
    >>> instruction_operands(fn)
    [(), (0,), (1, 0), (2,)]
    """
    writer: dict[int, int] = {}  # work-vector slot -> the instruction that last wrote it
    out: list[tuple[int, ...]] = []
    for k in range(fn.n_instructions()):
        op = fn.instruction_id(k)
        if op in (ca.OP_INPUT, ca.OP_CONST):
            out.append(())
        else:
            out.append(tuple(writer[i] for i in fn.instruction_input(k)))
        if op != ca.OP_OUTPUT:
            writer[fn.instruction_output(k)[0]] = k
    return out


def replay(fn: ca.Function, ins: Sequence[ca.SX], *,
           constant: Callable[[int], ca.SX] | None = None,
           operation: Callable[[int, list[ca.SX]], ca.SX | None] | None = None
           ) -> list[ca.SX]:
    """Rebuild the outputs of the SX function ``fn`` instruction by instruction on ``ins``.

    The one replay of CasADi's instruction list (:func:`minmax_as_abs`, the structural
    analysis of :mod:`delayshield.solvers.structure`); without hooks it rebuilds ``fn``'s
    own expressions, operation for operation.

    Parameters
    ----------
    fn : casadi.Function
        An ``SX`` function.
    ins : sequence of casadi.SX
        One symbol (or expression) per input of ``fn``, of its sparsity.
    constant : callable, optional
        ``constant(k)``: the value of constant instruction ``k`` (default its double).
    operation : callable, optional
        ``operation(op, operands)``: a replacement for an operation (``None`` keeps it);
        it may raise to stop the replay.

    Returns
    -------
    list of casadi.SX
        The outputs, with ``fn``'s sparsity.

    Raises
    ------
    UnsupportedOperationError
        An operation with more than two arguments (a call node).
    """
    operands = instruction_operands(fn)
    values: list[ca.SX] = []
    outs = [ca.SX.zeros(fn.sparsity_out(i)) for i in range(fn.n_out())]
    for k in range(fn.n_instructions()):
        op = fn.instruction_id(k)
        value = ca.SX(0.0)
        if op == ca.OP_INPUT:
            i_in = fn.instruction_input(k)
            value = ins[i_in[0]].nz[i_in[1]]
        elif op == ca.OP_CONST:
            value = constant(k) if constant is not None else ca.SX(fn.instruction_constant(k))
        elif op == ca.OP_OUTPUT:
            i_out = fn.instruction_output(k)
            outs[i_out[0]].nz[i_out[1]] = values[operands[k][0]]
        else:
            vals = [values[i] for i in operands[k]]
            if len(vals) not in (1, 2):
                raise UnsupportedOperationError(
                    f"replay: CasADi's operation {_OPS.get(op, op)!r} with {len(vals)} "
                    "arguments")
            new = operation(op, vals) if operation is not None else None
            if new is None:
                new = (ca.SX.unary(op, vals[0]) if len(vals) == 1
                       else ca.SX.binary(op, vals[0], vals[1]))
            value = new
        values.append(value)
    return outs


@dataclass(frozen=True)
class Infimum:
    """Result of :func:`infimum_1d`: ``lower <= min g <= upper``, ``upper`` attained at or
    above ``g(at)`` (``g(at) <= upper``, so ``upper < 0`` proves ``g(at) < 0``)."""

    lower: float
    upper: float
    at: float


def infimum_1d(fn: IntervalFunction, lo: float, hi: float, *, edges: Any = None,
               rel_tol: float = 1e-9, max_boxes: int = 20000,
               rounds: int = 80) -> Infimum:
    """Bounds of ``min_{lo <= l <= hi} g(l)`` for a scalar function of one variable, by branch
    and bound on its interval extension.

    The interval ``[lo, hi]`` is cut at ``edges`` (default 256 equal pieces); every round
    encloses ``g`` on each piece (a lower bound of the minimum: the smallest) and at each
    piece's midpoint (an upper bound: the smallest upper end of those point enclosures),
    discards the pieces whose lower bound exceeds that upper bound (they cannot hold the
    minimum) and bisects the others, until the two bounds meet to ``rel_tol`` (relative,
    at least absolute), ``max_boxes`` pieces or ``rounds`` rounds. Every round's bounds
    are valid.

    Parameters
    ----------
    fn : IntervalFunction
        A function of one scalar input with one scalar output.
    lo, hi : float
        Finite, ``lo <= hi``.
    edges : array_like, optional
        Increasing cut points from ``lo`` to ``hi`` (e.g. geometric for a range over many
        orders of magnitude).

    Returns
    -------
    Infimum
        ``lower`` is ``-inf`` when some enclosure is unbounded.

    Examples
    --------
    >>> import casadi as ca
    >>> from delayshield.interval import IntervalFunction, infimum_1d
    >>> l = ca.SX.sym("l")
    >>> g = IntervalFunction(ca.Function("g", [l], [(l - 1) ** 2 - 2]))
    >>> res = infimum_1d(g, -3.0, 3.0)
    >>> -2.0 - 1e-8 <= res.lower <= -2.0 <= res.upper <= -2.0 + 1e-8
    True
    """
    if edges is None:
        cuts = np.linspace(lo, hi, 257)
    else:
        cuts = np.asarray(edges, dtype=float)
    blo, bhi = cuts[:-1, None].copy(), cuts[1:, None].copy()
    blo[0, 0], bhi[-1, 0] = lo, hi
    best, upper, at = -_INF, _INF, 0.5 * (lo + hi)
    for _ in range(rounds):  # branch and bound: pieces whose lower bound is below a known value
        (vl,), _ = fn([blo], [bhi])
        low = vl[:, 0, 0]
        mid = 0.5 * (blo + bhi)
        (_,), (vm,) = fn([mid], [mid])
        ups = vm[:, 0, 0]
        i = int(np.argmin(ups))
        known = float(ups[i])  # >= the minimum
        if known < upper:
            upper, at = known, float(mid[i, 0])
        best = float(low.min())
        if not math.isfinite(best):
            break
        if known - best <= rel_tol * max(1.0, abs(known)):
            break
        keep = low <= known  # the others cannot hold the minimum
        if 2 * int(keep.sum()) > max_boxes:
            break
        blo, bhi, mid = blo[keep], bhi[keep], mid[keep]
        blo, bhi = np.vstack([blo, mid]), np.vstack([mid, bhi])
    return Infimum(lower=best, upper=upper, at=at)
