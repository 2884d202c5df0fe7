"""Exact solvers of eq. 21 for the structured classes of :mod:`~delayshield.solvers.structure`.

* :class:`ClosedFormScalarSolver` (one input, every barrier affine, quadratic or
  trig-affine in ``u``): each barrier's permissive set ``{u | psi_r^i(x, u) >= delta}`` is a
  union of intervals computed in closed form from the barrier's coefficient functions;
  the sets are intersected with each other and with the input bounds and the point nearest
  to ``u_H`` is taken (ties: the smaller input). The boundary point is then moved (one
  Newton step on the generated function, then steps doubling from an ulp) to the side
  where the true ``psi_r`` (the generated function, not the closed form) is ``>= delta``,
  and certified by the shield. Refused (the exact grid search of
  :class:`~delayshield.solvers.scalar.ScalarExactSolver` answers instead) when a
  coefficient is not finite, a barrier's set has more than :data:`MAX_INTERVALS` pieces
  in the searched range, or no candidate survives the nudge.
* :class:`AffineProjectionSolver` (several inputs, every barrier affine in ``u``): the
  Euclidean projection of ``u_H`` onto the polytope ``{u | a_i(x) + g_i(x)^T u >= delta}``
  intersected with the box, a small strictly convex QP solved exactly by a dual active-set
  method (DAQP, through CasADi's ``conic`` interface; the compiled library runs the same
  method from DAQP's vendored C sources). The answer is then *polished*: recomputed from
  the optimal active set by one fixed formula (:func:`polish`), the same operations in
  Python and C, so both paths return the same bits whenever they identify the same active
  set (always, except for degenerate ties between constraints).

The operations of the closed forms are written for bit-identical results with their C
twins (``native/c/ds_closed.c``): Python floats and the ``math`` module (the C library's
functions), the same order of operations, no NumPy ufuncs.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from .._fast import FastFunction
from ..errors import InvalidInputError
from ..native.spec import NativeSolverSpec, ScalarSearchSpec
from .base import Projection
from .scalar import ScalarExactSolver
from .structure import ShieldStructure

__all__ = ["MAX_INTERVALS", "AffineProjectionSolver", "ClosedFormScalarSolver",
           "PolytopeProjector", "SequentialProjectionSolver",
           "affine_set", "intersect", "nearest_in", "polish", "quadratic_set", "trig_set"]

FloatArray = NDArray[np.float64]
Intervals = list[tuple[float, float]]

MAX_INTERVALS = 64
"""Most pieces a permissive set (or an intersection) may have in the searched range."""
TWO_PI = 6.283185307179586
KIND_CODES = {"affine": 0, "quadratic": 1, "trig-affine": 2}
"""How the compiled configuration names each class of barrier."""
_EXACT_INTEGERS = 2.0 ** 52  # floats below it in magnitude step by at most 1


# --------------------------------------------------------------------------- closed forms
def _merged(pieces: Intervals) -> Intervals:
    """Sorted pieces with touching or overlapping neighbours merged."""
    out: Intervals = []
    for lo, hi in pieces:
        if out and lo <= out[-1][1]:
            if hi > out[-1][1]:
                out[-1] = (out[-1][0], hi)
        else:
            out.append((lo, hi))
    return out


def affine_set(e: float, g: float, lo: float, hi: float) -> Intervals:
    """``{u in [lo, hi] | e + g u >= 0}``."""
    if g > 0.0:
        t = -e / g
        return [(t if t > lo else lo, hi)] if t <= hi else []
    if g < 0.0:
        t = -e / g
        return [(lo, t if t < hi else hi)] if t >= lo else []
    return [(lo, hi)] if e >= 0.0 else []


def quadratic_set(e: float, g: float, q: float, lo: float, hi: float) -> Intervals:
    """``{u in [lo, hi] | e + g u + q u^2 >= 0}`` (roots by the stable formula)."""
    if q == 0.0:
        return affine_set(e, g, lo, hi)
    disc = g * g - 4.0 * q * e
    if q > 0.0 and disc <= 0.0:
        return [(lo, hi)]
    if q < 0.0 and disc < 0.0:
        return []
    t = -0.5 * (g + math.copysign(math.sqrt(disc), g))
    r1 = t / q
    r2 = e / t if t != 0.0 else r1
    if r2 < r1:
        r1, r2 = r2, r1
    if q < 0.0:  # between the roots
        a = r1 if r1 > lo else lo
        b = r2 if r2 < hi else hi
        return [(a, b)] if a <= b else []
    out: Intervals = []  # outside the roots
    if r1 >= lo:
        out.append((lo, r1 if r1 < hi else hi))
    if r2 <= hi:
        out.append((r2 if r2 > lo else lo, hi))
    return _merged(out)


def trig_set(e: float, b: float, c: float, freq: float, lo: float,
             hi: float) -> Intervals | None:
    """``{u in [lo, hi] | e + b cos(freq u) + c sin(freq u) >= 0}``; None if it has more
    than :data:`MAX_INTERVALS` pieces there.

    With ``R = sqrt(b^2 + c^2)`` and ``phi = atan2(c, b)`` the condition reads
    ``cos(freq u - phi) >= -e / R``: ``freq u - phi`` within ``acos(-e / R)`` of a multiple
    of ``2 pi``.
    """
    r = math.sqrt(b * b + c * c)
    if r == 0.0:
        return [(lo, hi)] if e >= 0.0 else []
    k = -e / r
    if k > 1.0:
        return []
    if k <= -1.0:
        return [(lo, hi)]
    w = math.acos(k)
    phi = math.atan2(c, b)
    lo_turns = (freq * lo - phi - w) / TWO_PI
    hi_turns = (freq * hi - phi + w) / TWO_PI
    # refused (the grid search answers) unless every period index is an exact integer,
    # as in the C twin (beyond 2^52, or with infinite bounds, its loop could not count)
    if not (abs(lo_turns) < _EXACT_INTEGERS and abs(hi_turns) < _EXACT_INTEGERS):
        return None
    n_lo = math.floor(lo_turns)
    n_hi = math.ceil(hi_turns)
    if n_hi - n_lo + 1 > MAX_INTERVALS:
        return None
    out: Intervals = []
    n = n_lo
    while n <= n_hi:
        a = (phi - w + TWO_PI * n) / freq
        z = (phi + w + TWO_PI * n) / freq
        if a < lo:
            a = lo
        if z > hi:
            z = hi
        if a <= z:
            out.append((a, z))
        n += 1
    return _merged(out)


def intersect(s: Intervals, t: Intervals) -> Intervals:
    """Intersection of two sorted lists of disjoint closed intervals."""
    out: Intervals = []
    i = j = 0
    while i < len(s) and j < len(t):
        lo = s[i][0] if s[i][0] > t[j][0] else t[j][0]
        hi = s[i][1] if s[i][1] < t[j][1] else t[j][1]
        if lo <= hi:
            out.append((lo, hi))
        if s[i][1] < t[j][1]:
            i += 1
        else:
            j += 1
    return out


def nearest_in(pieces: Intervals, u_h: float, skip: Sequence[bool]) -> int:
    """Index of the piece holding the point nearest to ``u_h`` (ties: the smaller point),
    among those not marked in ``skip``; -1 if none."""
    best, best_d = -1, math.inf
    for k, (lo, hi) in enumerate(pieces):
        if skip[k]:
            continue
        p = lo if u_h < lo else (hi if u_h > hi else u_h)
        d = abs(p - u_h)
        if d < best_d:
            best, best_d = k, d
    return best


# --------------------------------------------------------------------------- one input
class ClosedFormScalarSolver:
    """Globally nearest permissive input for one input from closed-form permissive sets.

    Parameters
    ----------
    structure : ShieldStructure
        The shield's structure; ``structure.closed_form`` must be True.
    grid : ScalarExactSolver
        The exact grid search on the same barriers and settings: the answer whenever the
        closed form is refused, and the best-effort search when no input is permissive.
    """

    name = "closed-form"

    def __init__(self, structure: ShieldStructure, grid: ScalarExactSolver) -> None:
        if not structure.closed_form:
            raise InvalidInputError(
                "solver 'closed-form' needs one input and every barrier affine, quadratic "
                f"or trig-affine in u; this shield's class is {structure.kind!r}")
        self.structure = structure
        self.grid = grid
        self.margin = grid.margin
        self.lower, self.upper = grid.lower, grid.upper
        parts = []
        layout: list[tuple[int, int, float]] = []
        offset = 0
        x = ca.SX.sym("x", 0)
        for b in structure.barriers:
            assert b.coefficients is not None
            if x.numel() == 0:
                x = ca.SX.sym("x", b.coefficients.numel_in(0))
            parts.append(b.coefficients(x))
            layout.append((KIND_CODES[b.kind], offset,
                           float(b.frequency) if b.frequency is not None else 0.0))
            offset += b.coefficients.numel_out(0)
        self.coefficients = ca.Function("psi_coefficients", [x], [ca.vertcat(*parts)],
                                        ["x"], ["coefficients"])
        """The coefficients of every barrier, stacked, as a function of ``x`` (see ``layout``)."""
        self.layout: tuple[tuple[int, int, float], ...] = tuple(layout)
        """One ``(class code, offset, frequency)`` triple per barrier (codes: ``KIND_CODES``)."""
        self._fast = FastFunction(self.coefficients)
        self._coef: FloatArray = np.zeros(offset)
        self.refused = 0
        """Active steps answered by the grid search instead (diagnostics)."""

    @property
    def grid_points(self) -> int:
        """The grid search's grid size (the fallback)."""
        return self.grid.grid_points

    @property
    def search_radius(self) -> float:
        """Half-width of the searched range on an unbounded side."""
        return self.grid.search_radius

    # the grid search's hooks
    def warm_up(self) -> None:
        """Build the grid search's vectorised function (used when refused)."""
        self.grid.warm_up()

    def interval(self, u_nominal: float) -> tuple[float, float]:
        """The searched interval (the grid search's)."""
        return self.grid.interval(u_nominal)

    def native_search(self) -> ScalarSearchSpec:
        """The grid search the compiled closed form falls back to (the same as here)."""
        return self.grid.native_search()

    def native_solver(self) -> NativeSolverSpec:
        """This solver for the compiled filter (``native/c/ds_closed.c``, the same
        operations)."""
        return NativeSolverSpec(kind="closed_form", coefficients=self.coefficients,
                                layout=self.layout, search_radius=self.grid.search_radius)

    def permissive_set(self, x: FloatArray, u_nominal: float) -> Intervals | None:
        """``K(x)`` within the searched interval as sorted disjoint intervals (None: refused)."""
        lo, hi = self.interval(u_nominal)
        coef = self._fast(x)[0]
        self._coef = coef
        margin = self.margin
        pieces: Intervals = [(lo, hi)]
        for code, k, freq in self.layout:
            if code == 0:
                a, g = float(coef[k]), float(coef[k + 1])
                if not (math.isfinite(a) and math.isfinite(g)):
                    return None
                own = affine_set(a - margin, g, lo, hi)
            elif code == 1:
                a, g, q = float(coef[k]), float(coef[k + 1]), float(coef[k + 2])
                if not (math.isfinite(a) and math.isfinite(g) and math.isfinite(q)):
                    return None
                own = quadratic_set(a - margin, g, q, lo, hi)
            else:
                a, b, c = float(coef[k]), float(coef[k + 1]), float(coef[k + 2])
                if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
                    return None
                found = trig_set(a - margin, b, c, freq, lo, hi)
                if found is None:
                    return None
                own = found
            pieces = intersect(pieces, own)
            if not pieces:
                return pieces
            if len(pieces) > MAX_INTERVALS:
                return None
        return pieces

    def slope_at(self, coef: FloatArray, p: float) -> float:
        """``d psi / d u`` at ``p`` of the barrier whose closed form is smallest there (the
        one that bounds the permissive set at ``p``; ties: the first), from the
        coefficients ``coef`` (the same operations in C: ``ds_cf_slope``)."""
        best, slope = math.inf, math.nan
        for code, k, freq in self.layout:
            if code == 0:
                a, g = float(coef[k]), float(coef[k + 1])
                v, s = a + g * p, g
            elif code == 1:
                a, g, q = float(coef[k]), float(coef[k + 1]), float(coef[k + 2])
                v, s = a + g * p + q * p * p, g + 2.0 * q * p
            else:
                a, b, c = float(coef[k]), float(coef[k + 1]), float(coef[k + 2])
                fp = freq * p
                cs, sn = math.cos(fp), math.sin(fp)
                v, s = a + b * cs + c * sn, freq * (c * cs - b * sn)
            if v < best:
                best, slope = v, s
        return slope

    def _nudge(self, x: FloatArray, p: float, lo: float, hi: float) -> float | None:
        """``p`` (an end of the piece ``[lo, hi]``, or ``u_H`` inside it) moved towards the
        middle of the piece until the generated ``g = min_i psi_r^i - delta >= 0`` (None:
        never); the same in C (``ds_cf_nudge``).

        The closed-form end is off the root of the generated function by its round-off
        (often a few hundred ulps), so one Newton step on the generated ``g`` with the
        closed form's slope (:meth:`slope_at`) comes first: taken when it moves towards
        the middle, by at most ``1e-6 (1 + |p|)``, and lands permissive; otherwise the
        search doubles its step (from half the Newton step, or from one ulp of ``p``)
        towards the middle, as the grid search's nudge does.
        """
        mid = lo + 0.5 * (hi - lo)
        g = self.grid._g
        gp = g(x, p)
        if gp >= 0.0:
            return p
        direction = 1.0 if mid > p else -1.0
        start, step = p, math.ulp(p)
        slope = self.slope_at(self._coef, p)
        if math.isfinite(slope) and slope != 0.0:
            q = p - gp / slope
            if ((q - p) * direction > 0.0 and (q - mid) * direction < 0.0
                    and abs(q - p) <= 1e-6 * (1.0 + abs(p))):
                if g(x, q) >= 0.0:
                    return q
                start, step = q, max(math.ulp(q), 0.5 * abs(q - p))
        for _ in range(64):
            candidate = start + direction * step
            if (candidate - mid) * direction >= 0.0:
                break
            if g(x, candidate) >= 0.0:
                return candidate
            step *= 2.0
        if g(x, mid) < 0.0:
            return None  # the nudge gave up (or the piece is a point that fails)
        return mid

    def solve(self, x: FloatArray, u_nominal: FloatArray) -> Projection:
        """The nearest permissive input (closed form), or the grid search's answer."""
        u_h = float(np.asarray(u_nominal).reshape(-1)[0])
        pieces = self.permissive_set(x, u_h)
        if pieces:
            skip = [False] * len(pieces)
            for _ in range(len(pieces)):
                k = nearest_in(pieces, u_h, skip)
                if k < 0:
                    break
                lo, hi = pieces[k]
                p = lo if u_h < lo else (hi if u_h > hi else u_h)
                u = self._nudge(x, p, lo, hi)
                if u is not None:
                    return Projection(u=np.array([u]), psi=self.grid._g(x, u) + self.margin,
                                      found=True, evaluations=1)
                skip[k] = True
        # refused, or K(x) empty in closed form: the grid search decides (and finds the
        # best effort)
        self.refused += 1
        return self.grid.solve(x, u_nominal)


# --------------------------------------------------------------------------- several inputs
def polish(g_rows: FloatArray, e: FloatArray, active: Sequence[int], u_h: FloatArray,
           lower: FloatArray, upper: FloatArray, fixed: Sequence[int]) -> FloatArray | None:
    """The projection of ``u_h`` onto ``{u | g_k^T u + e_k = 0, k in active; u_j = bound_j,
    j in fixed}``, by one fixed sequence of operations (mirrored in C).

    ``fixed`` lists bound indices: ``j`` for ``u_j = lower_j``, ``n + j`` for
    ``u_j = upper_j``. The free inputs solve ``u_F = u_h,F + G_F^T y`` with the Gram system
    ``(G_F G_F^T) y = -(e + G_fixed u_fixed + G_F u_h,F)`` (Cholesky, no pivoting); None
    when a pivot falls below ``1e-12`` times its diagonal entry (dependent active rows).
    """
    n = u_h.shape[0]
    u = [float(v) for v in u_h]
    free = [True] * n
    for j in fixed:
        if j < n:
            u[j] = float(lower[j])
            free[j] = False
        else:
            u[j - n] = float(upper[j - n])
            free[j - n] = False
    m = len(active)
    if m == 0:
        return np.array(u)
    rhs = [0.0] * m
    for r, k in enumerate(active):
        acc = float(e[k])
        for j in range(n):
            acc += float(g_rows[k, j]) * u[j]
        rhs[r] = -acc
    gram = [[0.0] * m for _ in range(m)]
    for r in range(m):
        for s in range(r + 1):
            acc = 0.0
            for j in range(n):
                if free[j]:
                    acc += float(g_rows[active[r], j]) * float(g_rows[active[s], j])
            gram[r][s] = acc
    # Cholesky gram = L L^T (lower), in place
    for r in range(m):
        for s in range(r + 1):
            acc = gram[r][s]
            for t in range(s):
                acc -= gram[r][t] * gram[s][t]
            if r == s:
                if not acc > 1e-12 * gram[r][r]:  # (nearly) dependent active rows
                    return None
                gram[r][r] = math.sqrt(acc)
            else:
                gram[r][s] = acc / gram[s][s]
    y = [0.0] * m
    for r in range(m):  # L z = rhs
        acc = rhs[r]
        for t in range(r):
            acc -= gram[r][t] * y[t]
        y[r] = acc / gram[r][r]
    for r in range(m - 1, -1, -1):  # L^T y = z
        acc = y[r]
        for t in range(r + 1, m):
            acc -= gram[t][r] * y[t]
        y[r] = acc / gram[r][r]
    for j in range(n):
        if free[j]:
            acc = u[j]
            for r in range(m):
                acc += float(g_rows[active[r], j]) * y[r]
            u[j] = acc
    return np.array(u)


class PolytopeProjector:
    """The exact projection of ``u_H`` onto ``{u | e_i + g_i^T u >= 0} `` and the input box
    (:meth:`project`): DAQP's dual active-set method through CasADi's ``conic``, the answer
    polished (:func:`polish`); the twin of ``ds_ldp_project`` (``native/c/ds_ldp.c``).

    Parameters
    ----------
    n_u, m : int
        Inputs and rows.
    lower, upper : (n_u,) array_like
        Input bounds (``±inf`` allowed).
    """

    def __init__(self, n_u: int, m: int, lower: Any, upper: Any) -> None:
        self.n_u = n_u
        self.m = m
        self.lower = np.broadcast_to(np.asarray(lower, dtype=float), (n_u,)).copy()
        self.upper = np.broadcast_to(np.asarray(upper, dtype=float), (n_u,)).copy()
        plugin = "daqp" if ca.has_conic("daqp") else "qrqp"
        self.plugin = plugin
        h = ca.DM.ones(n_u, n_u)  # dense patterns: FastFunction passes dense buffers
        a = ca.DM.ones(m, n_u)
        opts: dict[str, Any] = {"error_on_fail": False}
        if plugin == "daqp":  # the settings of the C twin (ds_ldp.c)
            opts["daqp"] = {"primal_tol": 1e-12, "dual_tol": 1e-12, "zero_tol": 1e-11,
                            "pivot_tol": 1e-6, "progress_tol": 1e-14, "cycle_tol": 10,
                            "iter_limit": 1000}
        if plugin == "qrqp":
            opts.update({"print_iter": False, "print_header": False, "print_info": False})
        self._qp = ca.conic("shield_qp", plugin, {"h": h.sparsity(), "a": a.sparsity()}, opts)
        self._qp_fast = FastFunction(self._qp)
        self._h = np.eye(n_u)
        self._inf = np.full(m, np.inf)
        self._zeros_u = np.zeros(n_u)
        self._zeros_m = np.zeros(m)
        self._empty = np.zeros(0)

    def project(self, g_rows: FloatArray, e: FloatArray,
                u_nominal: FloatArray) -> FloatArray | None:
        """The projection of ``u_nominal`` onto ``{u | e + G u >= 0}`` and the box, polished
        and clipped (None: the polytope and the box do not meet, or a coefficient is not
        finite); the twin of ``ds_ldp_project`` (``native/c/ds_ldp.c``)."""
        if not (np.isfinite(g_rows).all() and np.isfinite(e).all()):
            return None
        # min 1/2 |u|^2 - u_h^T u  s.t.  -e <= G u, lower <= u <= upper
        out = self._qp_fast(self._h, -u_nominal, g_rows, -e, self._inf, self.lower,
                            self.upper, u_nominal.clip(self.lower, self.upper),
                            self._zeros_u, self._zeros_m, self._empty, self._empty)
        u_qp, lam_a, lam_x = out[0].copy(), out[2].copy(), out[3].copy()
        if not np.isfinite(u_qp).all():
            return None
        active = [i for i in range(self.m) if lam_a[i] != 0.0]
        fixed = [j if lam_x[j] < 0.0 else self.n_u + j
                 for j in range(self.n_u) if lam_x[j] != 0.0]
        u = polish(g_rows, e, active, u_nominal, self.lower, self.upper, fixed)
        if u is None:
            u = u_qp
        u = u.clip(self.lower, self.upper)
        # an infeasible QP ends with a point that violates the constraints by far more
        # than round-off (the residual, summed in index order as in C)
        for i in range(self.m):
            res, scale = float(e[i]), 1.0 + abs(float(e[i]))
            for j in range(self.n_u):
                res += float(g_rows[i, j]) * float(u[j])
                scale += abs(float(g_rows[i, j])) * abs(float(u[j]))
            if not res >= -1e-9 * scale:
                return None
        return u


class AffineProjectionSolver(PolytopeProjector):
    """Exact Euclidean projection of ``u_H`` onto ``K(x)`` for several inputs, every barrier
    affine in ``u`` (a strictly convex QP, solved by DAQP's dual active-set method).

    Parameters
    ----------
    structure : ShieldStructure
        The shield's structure; every barrier affine.
    lower, upper : (n_u,) array_like
        Input bounds (``±inf`` allowed).
    margin : float
        Required ``psi_r^i >= margin``.
    """

    name = "qp"

    def __init__(self, structure: ShieldStructure, lower: Any, upper: Any, *,
                 margin: float = 0.0) -> None:
        if structure.kind != "affine":
            raise InvalidInputError(
                "solver 'qp' (the exact QP) needs every barrier affine in u; this shield's "
                f"class is {structure.kind!r}")
        super().__init__(structure.n_u, len(structure.barriers), lower, upper)
        self.structure = structure
        self.margin = float(margin)
        first = structure.barriers[0].coefficients
        assert first is not None
        x = ca.SX.sym("x", first.numel_in(0))
        parts = []
        for b in structure.barriers:
            assert b.coefficients is not None
            parts.append(b.coefficients(x))
        self.coefficients = ca.Function("psi_coefficients", [x], [ca.vertcat(*parts)],
                                        ["x"], ["coefficients"])
        """``x -> [a_1, g_1, ..., a_m, g_m]`` (``psi_r^i = a_i + g_i^T u``)."""
        self._fast = FastFunction(self.coefficients)
        self.refused = 0

    def native_functions(self) -> tuple[ca.Function, ...]:
        """The coefficient function, compiled into the shield's library."""
        return (self.coefficients,)

    def native_solver(self) -> NativeSolverSpec:
        """The projection for the compiled filter (``native/c/ds_qp.c``: the vendored DAQP
        on a static workspace, the same polish)."""
        return NativeSolverSpec(kind="qp", coefficients=self.coefficients)

    def rows(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``(G, e)`` with ``psi_r^i(x, u) - margin = e_i + G[i] @ u``."""
        coef = self._fast(x)[0].reshape(self.m, self.n_u + 1)
        return coef[:, 1:].copy(), coef[:, 0] - self.margin

    def solve(self, x: FloatArray, u_nominal: FloatArray) -> Projection:
        """The exact projection; not found when the polytope and the box do not meet."""
        g_rows, e = self.rows(x)
        u = self.project(g_rows, e, u_nominal)
        if u is None:
            if not (np.isfinite(g_rows).all() and np.isfinite(e).all()):
                self.refused += 1
            return self._not_found(u_nominal)
        return Projection(u=u, psi=float(np.min(e + g_rows @ u)) + self.margin, found=True,
                          evaluations=1)

    def _not_found(self, u_nominal: FloatArray) -> Projection:
        """The polytope and the box do not meet: the best effort starts from clip(u_H)."""
        return Projection(u=u_nominal.clip(self.lower, self.upper), psi=-math.inf,
                          found=False, evaluations=1)


class SequentialProjectionSolver(PolytopeProjector):
    """Eq. 21 for several inputs and any barriers: sequential projection, from several
    starts (locally nearest).

    From a start ``u_0`` (clipped to the box), each iteration projects ``u_H`` exactly onto
    the linearisation of every barrier at the current point intersected with the box,

        ``u_{k+1} = argmin |u - u_H|  s.t.  psi_r^i(x, u_k) + J_i(x, u_k) (u - u_k) >= delta,
        lower <= u <= upper``

    (an SQP step with the objective's own Hessian; each step is the polished exact QP of
    :class:`PolytopeProjector`). A fixed point is a KKT point of eq. 21. The iterations stop
    when no input moves by more than ``1e-12 (1 + max |u_k|)`` or after ``max_iter``; the
    answer counts when every ``psi_r^i >= delta - accept_tol``. Starts: ``u_H`` clipped;
    only if that finds nothing, the box corners (at most ``max_corners``) and the box
    centre; the nearest answer is kept. Deterministic and stateless, and the same
    operations as its C twin (``native/c/ds_projection.c``).

    Parameters
    ----------
    constraints : casadi.Function
        ``(x, u) -> [psi_r^1, ..., psi_r^m]``.
    lower, upper : (n_u,) array_like
    margin : float
    search_radius : float
        Half-width of the start box on unbounded sides.
    max_corners : int
    max_iter : int
    accept_tol : float
    """

    name = "projection"

    def __init__(self, constraints: ca.Function, lower: Any, upper: Any, *,
                 margin: float = 0.0, search_radius: float = 100.0, max_corners: int = 4,
                 max_iter: int = 50, accept_tol: float = 1e-10) -> None:
        n_x, n_u = constraints.size1_in(0), constraints.size1_in(1)
        m = constraints.size1_out(0)
        super().__init__(n_u, m, lower, upper)
        self.constraints = constraints
        self.margin = float(margin)
        self.search_radius = float(search_radius)
        self.max_corners = int(max_corners)
        self.max_iter = int(max_iter)
        self.accept_tol = float(accept_tol)
        x, u = ca.SX.sym("x", n_x), ca.SX.sym("u", n_u)
        g = constraints(x, u)
        self.linearization = ca.Function(
            "shield_linearization", [x, u], [ca.densify(g), ca.densify(ca.jacobian(g, u))],
            ["x", "u"], ["psi", "jac"])
        """``(x, u) -> (psi, d psi / d u)`` (the Jacobian dense, column-major)."""
        self._lin = FastFunction(self.linearization)
        self._g = FastFunction(constraints)
        self.iterations = 0
        """Iterations of the last solve, all starts (diagnostics)."""

    def native_functions(self) -> tuple[ca.Function, ...]:
        """The linearisation, compiled into the shield's library."""
        return (self.linearization,)

    def native_solver(self) -> NativeSolverSpec:
        """This solver for the compiled filter (``native/c/ds_projection.c``)."""
        return NativeSolverSpec(kind="projection", coefficients=self.linearization,
                                max_corners=self.max_corners, accept_tol=self.accept_tol,
                                max_iter=self.max_iter, search_radius=self.search_radius)

    def _clip(self, u: FloatArray) -> FloatArray:
        return np.array([min(max(float(v), float(lo)), float(hi)) for v, lo, hi in
                         zip(u, self.lower, self.upper, strict=True)])

    def local(self, x: FloatArray, u_nominal: FloatArray,
              start: FloatArray) -> tuple[FloatArray, float, bool]:
        """``(u, min psi, found)`` of the iterations from ``start``."""
        n, m, margin = self.n_u, self.m, self.margin
        u = self._clip(start)
        for _ in range(self.max_iter):
            self.iterations += 1
            psi, jac = self._lin(x, u)
            jr = jac.reshape(n, m).T  # (m, n)
            e = np.empty(m)
            for i in range(m):
                acc = float(psi[i]) - margin
                for j in range(n):
                    acc -= float(jr[i, j]) * float(u[j])
                e[i] = acc
            new = self.project(jr.copy(), e, u_nominal)
            if new is None:
                return u, -math.inf, False
            step = 0.0
            size = 0.0
            for j in range(n):
                step = max(step, abs(float(new[j]) - float(u[j])))
                size = max(size, abs(float(u[j])))
            u = new
            if step <= 1e-12 * (1.0 + size):
                break
        g = self._g(x, u)[0].copy()
        found = bool(np.all(g >= margin - self.accept_tol))
        return u, float(np.min(g)), found

    def starts(self, u_nominal: FloatArray) -> list[FloatArray]:
        """The further starts (after ``u_H``): corners, centre (deduplicated)."""
        lo, hi = self.lower, self.upper
        finite = bool(np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)))
        box_lo = np.where(np.isfinite(lo), lo, u_nominal - self.search_radius)
        box_hi = np.where(np.isfinite(hi), hi, u_nominal + self.search_radius)
        points = [self._clip(u_nominal)]
        if finite:
            points.extend(np.asarray(c, dtype=float) for c in itertools.islice(
                itertools.product(*zip(lo, hi, strict=True)), self.max_corners))
        points.append(0.5 * (box_lo + box_hi))
        unique: list[FloatArray] = []
        seen: set[bytes] = set()
        for p in points:
            if p.tobytes() not in seen:
                seen.add(p.tobytes())
                unique.append(p)
        return unique[1:]

    def solve(self, x: FloatArray, u_nominal: FloatArray) -> Projection:
        """The nearest local answer (from ``u_H``; other starts only if it finds none)."""
        self.iterations = 0
        u, psi, found = self.local(x, u_nominal, u_nominal)
        if found:
            return Projection(u=u, psi=psi, found=True, evaluations=self.iterations)
        best: FloatArray | None = None
        best_dist = math.inf
        most_u, most_psi = u, psi
        for start in self.starts(u_nominal):
            u, psi, found = self.local(x, u_nominal, start)
            if found:
                dist = 0.0
                for a, b in zip(u.tolist(), u_nominal.tolist(), strict=True):
                    dist += (a - b) * (a - b)
                if best is None or dist < best_dist:
                    best, best_dist = u, dist
            if psi > most_psi:
                most_u, most_psi = u, psi
        if best is not None:
            return Projection(u=best, psi=float(np.min(self._g(x, best)[0])), found=True,
                              evaluations=self.iterations)
        return Projection(u=most_u, psi=most_psi, found=False, evaluations=self.iterations)
