"""Exact solver of eq. 21 for a single input: bracket every sign change, refine each root.

``psi_r`` is in general nonconvex in ``u`` (for the unicycle it is ``c + A sin(T u +
const)``, periodic with period ``2 pi / T``). A local solver started at ``u_H`` can converge
to the wrong branch or stall, so this back-end works globally on an interval:

1. evaluate ``g(u) = min_i psi_r^i(x, u) - margin`` on a uniform grid (plus the clipped
   ``u_H``) in one vectorised call;
2. every grid cell where ``g`` changes sign holds a boundary point of the permissive set;
   a sampled local maximum with ``g < 0`` is refined by golden-section search in case a
   narrow permissive window lies between grid points;
3. cells are visited in order of their distance from ``u_H``; each root is refined with
   Brent's method to machine precision and then moved, by at most a few ulps, to the
   side where ``g >= 0`` exactly; the search stops as soon as no unvisited cell can hold
   a closer point.

The permissive points it can miss are windows narrower than the grid spacing whose
maximum is not near a sampled local maximum; the shield never returns such a miss as
permissive, because it re-certifies every answer.

The same algorithm, step for step, is implemented in C for the compiled back-end
(``native/c/ds_scalar.c``); :func:`brent_root` and :func:`golden_max` are the shared definitions.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from .._casadi_lock import casadi_guarded
from .._fast import FastFunction
from ..errors import InvalidInputError
from ..native.spec import ScalarSearchSpec
from ..validation import as_int
from .base import Projection

__all__ = ["ScalarExactSolver", "brent_root", "golden_max", "scalar_grid"]

FloatArray = NDArray[np.float64]

ROOT_XTOL = 1e-15
ROOT_RTOL = 4 * np.finfo(float).eps
ROOT_MAXITER = 200
GOLDEN_RTOL = 1e-12
GOLDEN_MAXITER = 200
_INV_PHI = (math.sqrt(5.0) - 1.0) / 2.0


def brent_root(g: Callable[[float], float], xa: float, xb: float, fa: float, fb: float) -> float:
    """Brent's root bracketing method (the algorithm of SciPy's ``brentq``).

    ``g(xa)`` and ``g(xb)`` (given as ``fa``, ``fb``) must have opposite signs.
    Tolerance ``ROOT_XTOL + ROOT_RTOL * |x|``: machine precision.
    """
    xpre, xcur, fpre, fcur = xa, xb, fa, fb
    xblk = fblk = spre = scur = 0.0
    if fpre == 0.0:
        return xpre
    if fcur == 0.0:
        return xcur
    for _ in range(ROOT_MAXITER):
        if fpre != 0.0 and fcur != 0.0 and (fpre < 0.0) != (fcur < 0.0):
            xblk, fblk = xpre, fpre
            spre = scur = xcur - xpre
        if abs(fblk) < abs(fcur):
            xpre, xcur, xblk = xcur, xblk, xcur
            fpre, fcur, fblk = fcur, fblk, fcur
        delta = (ROOT_XTOL + ROOT_RTOL * abs(xcur)) / 2.0
        sbis = (xblk - xcur) / 2.0
        if fcur == 0.0 or abs(sbis) < delta:
            return xcur
        if abs(spre) > delta and abs(fcur) < abs(fpre):
            if xpre == xblk:
                stry = -fcur * (xcur - xpre) / (fcur - fpre)
            else:
                dpre = (fpre - fcur) / (xpre - xcur)
                dblk = (fblk - fcur) / (xblk - xcur)
                stry = -fcur * (fblk * dblk - fpre * dpre) / (dblk * dpre * (fblk - fpre))
            if 2.0 * abs(stry) < min(abs(spre), 3.0 * abs(sbis) - delta):
                spre, scur = scur, stry
            else:
                spre, scur = sbis, sbis
        else:
            spre, scur = sbis, sbis
        xpre, fpre = xcur, fcur
        xcur += scur if abs(scur) > delta else (delta if sbis > 0.0 else -delta)
        fcur = g(xcur)
    return xcur


def golden_max(g: Callable[[float], float], a: float, b: float) -> tuple[float, float]:
    """Golden-section search for a maximum of ``g`` on ``[a, b]``; returns ``(u, g(u))``."""
    c = b - _INV_PHI * (b - a)
    d = a + _INV_PHI * (b - a)
    gc, gd = g(c), g(d)
    for _ in range(GOLDEN_MAXITER):
        if b - a <= GOLDEN_RTOL * max(1.0, abs(a) + abs(b)):
            break
        if gc > gd:
            b, d, gd = d, c, gc
            c = b - _INV_PHI * (b - a)
            gc = g(c)
        else:
            a, c, gc = c, d, gd
            d = a + _INV_PHI * (b - a)
            gd = g(d)
    return (c, gc) if gc > gd else (d, gd)


def scalar_grid(lo: float, hi: float, n: int, u_clip: float) -> FloatArray:
    """``n - 1`` uniform points on ``[lo, hi]`` plus ``u_clip``, sorted (``n`` points)."""
    step = (hi - lo) / (n - 2)
    base = np.arange(n - 1, dtype=float) * step + lo
    base[-1] = hi
    k = int(np.searchsorted(base, u_clip, side="right"))
    return np.concatenate([base[:k], [u_clip], base[k:]])


_GRID_CACHE: dict[tuple[str, int], ca.Function] = {}


@casadi_guarded
def grid_function(psi_min: ca.Function, n: int) -> ca.Function:
    """``psi_min`` on ``n`` inputs at once, expanded to SX with common subexpressions shared.

    Terms that depend on ``x`` only are computed once per call, not once per grid point.
    Cached by the function's serialisation, so shields on the same barriers share it.
    """
    key = (psi_min.serialize(), n)
    fn = _GRID_CACHE.get(key)
    if fn is None:
        xs, us = ca.SX.sym("x", psi_min.numel_in(0)), ca.SX.sym("u", 1, n)
        u = ca.SX.sym("u")
        # the subexpressions of x alone are built once and shared by the n points (the
        # same function as cse(psi_min.map(n)), without building n copies to merge)
        at_u, symbols, of_x = ca.extract_parametric(ca.cse(psi_min(xs, u)), xs,
                                                    {"extract_trivial": True})
        rest = ca.Function("psi_rest", [u, ca.vertcat(ca.SX(0, 1), *symbols)], [at_u])
        shared = ca.vertcat(ca.SX(0, 1), *of_x)
        expr = ca.horzcat(*[rest(us[k], shared) for k in range(n)])
        fn = ca.Function("psi_grid", [xs, us], [expr])
        _GRID_CACHE[key] = fn
    return fn


def _closer(u: float, best: float, u_h: float) -> bool:
    """Is ``u`` a better answer than ``best``: nearer ``u_h``, or as near and smaller."""
    d, d_best = abs(u - u_h), abs(best - u_h)
    return d < d_best or (d == d_best and u < best)


def _distance(point: float, a: float, b: float) -> float:
    """Distance from ``point`` to the interval between ``a`` and ``b``."""
    lo, hi = (a, b) if a <= b else (b, a)
    if point < lo:
        return lo - point
    if point > hi:
        return point - hi
    return 0.0


class ScalarExactSolver:
    """Global nearest-permissive-input search for ``n_u == 1`` (eq. 21).

    Parameters
    ----------
    psi_min : casadi.Function
        ``min_i psi_r^i(x, u)`` with ``u`` of size 1.
    lower, upper : float
        Input bounds (may be infinite).
    margin : float
        Required ``psi >= margin``.
    search_radius : float
        On an unbounded side the search covers ``u_H ± search_radius``.
    grid_points : int
        Number of grid points (at least 4), including the clipped ``u_H``.
    """

    name = "scalar"

    @casadi_guarded
    def __init__(
        self,
        psi_min: ca.Function,
        lower: float,
        upper: float,
        *,
        margin: float = 0.0,
        search_radius: float = 100.0,
        grid_points: int = 1001,
    ) -> None:
        if psi_min.numel_in(1) != 1:
            raise InvalidInputError("ScalarExactSolver needs a system with exactly one input")
        if not (math.isfinite(search_radius) and search_radius > 0):
            raise InvalidInputError(f"search_radius must be positive, got {search_radius!r}")
        as_int(grid_points, "grid_points", minimum=4, limit="grid_points")
        if math.isnan(lower) or math.isnan(upper) or lower > upper or lower == math.inf or (
            upper == -math.inf
        ):
            raise InvalidInputError(f"bounds must satisfy lower <= upper, got ({lower}, {upper})")
        self.psi_min = psi_min
        self.lower = float(lower)
        self.upper = float(upper)
        self.margin = float(margin)
        self.search_radius = float(search_radius)
        self.grid_points = int(grid_points)
        self._point = FastFunction(psi_min)
        self._batch: FastFunction | None = None  # built on first use (takes ~0.1 s)
        self._evaluations = 0

    # ------------------------------------------------------------------ helpers
    def interval(self, u_nominal: float) -> tuple[float, float]:
        """The search interval for a given ``u_H``."""
        lo = self.lower if math.isfinite(self.lower) else u_nominal - self.search_radius
        hi = self.upper if math.isfinite(self.upper) else u_nominal + self.search_radius
        if not math.isfinite(self.lower) and math.isfinite(self.upper):
            lo = min(lo, self.upper - 2 * self.search_radius)
        if math.isfinite(self.lower) and not math.isfinite(self.upper):
            hi = max(hi, self.lower + 2 * self.search_radius)
        return lo, hi

    def native_search(self) -> ScalarSearchSpec:
        """The same search for the compiled filter: grid size, radius, an 8-point block."""
        block = 8 if self.grid_points >= 8 else 1
        return ScalarSearchSpec(
            grid_points=self.grid_points, search_radius=self.search_radius,
            block=grid_function(self.psi_min, block) if block > 1 else None, block_size=block)

    def warm_up(self) -> None:
        """Build the vectorised grid function now instead of at the first active step."""
        if self._batch is None:
            self._batch = FastFunction(grid_function(self.psi_min, self.grid_points))

    def _grid_values(self, x: FloatArray, grid: FloatArray) -> FloatArray:
        if self._batch is None:
            self.warm_up()
        assert self._batch is not None
        self._evaluations += grid.size
        values = self._batch(x, grid)[0] - self.margin
        values[np.isnan(values)] = -np.inf
        return values

    def _g(self, x: FloatArray, u: float) -> float:
        self._evaluations += 1
        value = self._point.scalar(x, u) - self.margin
        return -math.inf if math.isnan(value) else value

    def _to_permissive_side(self, x: FloatArray, root: float, safe_end: float) -> float:
        """Move ``root`` towards ``safe_end`` until ``g >= 0`` exactly (a few ulps at most)."""
        if self._g(x, root) >= 0.0:
            return root
        direction = 1.0 if safe_end > root else -1.0
        step = math.ulp(root)
        for _ in range(64):
            candidate = root + direction * step
            if (candidate - safe_end) * direction >= 0.0:
                break
            if self._g(x, candidate) >= 0.0:
                return candidate
            step *= 2.0
        return safe_end

    def _root(self, x: FloatArray, a: float, b: float, ga: float, gb: float) -> float:
        """The boundary point in ``[a, b]`` where ``g`` changes sign, on the permissive side."""
        safe_end = a if ga >= 0.0 else b
        if ga == 0.0 or gb == 0.0:
            return a if ga == 0.0 else b
        if not (math.isfinite(ga) and math.isfinite(gb)):
            return safe_end
        root = brent_root(lambda v: self._g(x, v), a, b, ga, gb)
        return self._to_permissive_side(x, root, safe_end)

    # ------------------------------------------------------------------ main entry
    def solve(self, x: FloatArray, u_nominal: FloatArray) -> Projection:
        """Globally nearest ``u`` in the interval with ``psi_min(x, u) >= margin``."""
        self._evaluations = 0
        u_h = float(np.asarray(u_nominal).reshape(-1)[0])
        lo, hi = self.interval(u_h)
        u_clip = min(max(u_h, lo), hi)
        grid = scalar_grid(lo, hi, self.grid_points, u_clip)
        values = self._grid_values(x, grid)
        ok = values >= 0.0

        cells: list[tuple[float, float, float, float, float]] = []  # (dist, a, b, ga, gb)
        for i in np.flatnonzero(ok[:-1] != ok[1:]):
            a, b = float(grid[i]), float(grid[i + 1])
            cells.append((_distance(u_h, a, b), a, b, float(values[i]), float(values[i + 1])))
        i_best = int(np.argmax(values))
        best_u, best_g = float(grid[i_best]), float(values[i_best])
        inner = values[1:-1]
        interior = np.flatnonzero(
            np.isfinite(inner) & (inner < 0.0) & (inner >= values[:-2]) & (inner >= values[2:])
        ) + 1
        for i in interior:
            a, b = float(grid[i - 1]), float(grid[i + 1])
            peak, g_peak = golden_max(lambda v: self._g(x, v), a, b)
            if g_peak > best_g:
                best_u, best_g = peak, g_peak
            if g_peak >= 0.0:
                cells.append((_distance(u_h, a, peak), a, peak, float(values[i - 1]), g_peak))
                cells.append((_distance(u_h, peak, b), peak, b, g_peak, float(values[i + 1])))

        # The nearest permissive grid point bounds the search (on a tie the smaller u: the
        # grid is sorted and argmin takes the first).
        best_found: float | None = None
        if ok.any():
            idx = np.flatnonzero(ok)
            best_found = float(grid[idx[int(np.argmin(np.abs(grid[idx] - u_h)))]])
        cells.sort(key=lambda c: c[0])
        for dist, a, b, ga, gb in cells:
            if best_found is not None and dist >= abs(best_found - u_h):
                break
            root = self._root(x, a, b, ga, gb)
            if self._g(x, root) >= 0.0 and (best_found is None or _closer(root, best_found, u_h)):
                best_found = root
        if best_found is not None:
            psi = self._g(x, best_found) + self.margin
            return Projection(u=np.array([best_found]), psi=psi, found=True,
                              evaluations=self._evaluations)
        return Projection(u=np.array([best_u]), psi=best_g + self.margin, found=False,
                          evaluations=self._evaluations)
