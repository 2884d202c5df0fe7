"""Exact solver of eq. 21 for a single input: bracket every sign change, refine each root.

``psi_r`` is in general nonconvex in ``u`` (for the unicycle it is ``c + A sin(T u +
const)``, periodic with period ``2 pi / T``). A local solver started at ``u_H`` can converge
to the wrong branch or stall, so this back-end works globally on an interval:

1. evaluate ``g(u) = psi_r(x, u) - margin`` on a uniform grid in one vectorised call;
2. every grid cell where ``g`` changes sign holds a boundary point of the permissive set;
   a sampled local maximum with ``g < 0`` is refined by bounded maximisation in case a
   narrow permissive window lies between grid points;
3. cells are visited in order of their distance from ``u_H``; each root is refined with
   Brent's method to machine precision and then moved, by at most a few ulps, to the
   side where ``g >= 0`` exactly; the search stops as soon as no unvisited cell can hold
   a closer point.

The permissive points it can miss are windows narrower than the grid spacing whose
maximum is not near a sampled local maximum; the shield never returns such a miss as
permissive, because it re-certifies every answer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import brentq, minimize_scalar

from ..errors import InvalidInputError
from .base import Projection

__all__ = ["ScalarExactSolver"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, kw_only=True)
class _Interval:
    lo: float
    hi: float


class ScalarExactSolver:
    """Global nearest-permissive-input search for ``n_u == 1`` (eq. 21).

    Parameters
    ----------
    psi_r : casadi.Function
        ``psi_r(x, u)`` with ``u`` of size 1.
    lower, upper : float
        Input bounds (may be infinite).
    margin : float
        Required ``psi_r >= margin``.
    search_radius : float
        On an unbounded side the search covers ``u_H ± search_radius``.
    grid_points : int
        Number of grid points over the search interval (at least 3).
    """

    name = "scalar"

    def __init__(
        self,
        psi_r: ca.Function,
        lower: float,
        upper: float,
        *,
        margin: float = 0.0,
        search_radius: float = 100.0,
        grid_points: int = 2001,
    ) -> None:
        if psi_r.size1_in(1) * psi_r.size2_in(1) != 1:
            raise InvalidInputError("ScalarExactSolver needs a system with exactly one input")
        if not (math.isfinite(search_radius) and search_radius > 0):
            raise InvalidInputError(f"search_radius must be positive, got {search_radius!r}")
        if grid_points < 3:
            raise InvalidInputError(f"grid_points must be at least 3, got {grid_points}")
        self.psi_r = psi_r
        self.lower = float(lower)
        self.upper = float(upper)
        self.margin = float(margin)
        self.search_radius = float(search_radius)
        self.grid_points = int(grid_points)
        self._batch = psi_r.map(self.grid_points)
        self._evaluations = 0

    # ------------------------------------------------------------------ helpers
    def _interval(self, u_nominal: float) -> _Interval:
        lo = self.lower if math.isfinite(self.lower) else u_nominal - self.search_radius
        hi = self.upper if math.isfinite(self.upper) else u_nominal + self.search_radius
        if not math.isfinite(self.lower) and math.isfinite(self.upper):
            lo = min(lo, self.upper - 2 * self.search_radius)
        if math.isfinite(self.lower) and not math.isfinite(self.upper):
            hi = max(hi, self.lower + 2 * self.search_radius)
        return _Interval(lo=lo, hi=hi)

    def _g(self, x: FloatArray, u: float) -> float:
        self._evaluations += 1
        value = float(self.psi_r(x, u)) - self.margin
        return value if math.isfinite(value) else -math.inf

    def _to_permissive_side(self, x: FloatArray, root: float, safe_end: float) -> float:
        """Move ``root`` towards ``safe_end`` until ``g >= 0`` exactly (a few ulps at most)."""
        if self._g(x, root) >= 0.0:
            return root
        direction = 1.0 if safe_end > root else -1.0
        step = math.ulp(root) if root != 0.0 else 5e-324
        for _ in range(64):
            candidate = root + direction * step
            if (candidate - safe_end) * direction >= 0:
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
        root = brentq(lambda v: self._g(x, v), a, b, xtol=1e-15, rtol=4 * np.finfo(float).eps,
                      maxiter=200)
        return self._to_permissive_side(x, float(root), safe_end)

    # ------------------------------------------------------------------ main entry
    def solve(self, x: FloatArray, u_nominal: FloatArray) -> Projection:
        """Globally nearest ``u`` in the interval with ``psi_r(x, u) >= margin``."""
        self._evaluations = 0
        u_h = float(np.asarray(u_nominal).reshape(-1)[0])
        span = self._interval(u_h)
        u_clip = min(max(u_h, span.lo), span.hi)
        # The (clipped) nominal input is a grid point, so cells next to it are seen too.
        grid = np.sort(np.append(np.linspace(span.lo, span.hi, self.grid_points - 1), u_clip))
        values = np.asarray(self._batch(x, grid[None, :]), dtype=float).reshape(-1) - self.margin
        self._evaluations += self.grid_points
        values[~np.isfinite(values)] = -np.inf

        # Cells [grid[i], grid[i+1]] that contain a boundary point, plus refined local maxima.
        ok = values >= 0.0
        cells: list[tuple[float, float, float, float, float]] = []  # (dist, a, b, ga, gb)
        for i in np.flatnonzero(ok[:-1] != ok[1:]):
            a, b = float(grid[i]), float(grid[i + 1])
            cells.append((_distance(u_h, a, b), a, b, float(values[i]), float(values[i + 1])))
        best_u, best_g = float(grid[int(np.argmax(values))]), float(np.max(values))
        interior = np.flatnonzero(
            (values[1:-1] < 0.0) & (values[1:-1] >= values[:-2]) & (values[1:-1] >= values[2:])
        ) + 1
        for i in interior:
            a, b = float(grid[i - 1]), float(grid[i + 1])
            res = minimize_scalar(lambda v: -self._g(x, v), bounds=(a, b), method="bounded",
                                  options={"xatol": 1e-12})
            peak, g_peak = float(res.x), -float(res.fun)
            if g_peak > best_g:
                best_u, best_g = peak, g_peak
            if g_peak >= 0.0:
                cells.append((_distance(u_h, a, peak), a, peak, float(values[i - 1]), g_peak))
                cells.append((_distance(u_h, peak, b), peak, b, g_peak, float(values[i + 1])))

        # Permissive grid points are candidates (the nearest of them bounds the search).
        best_found: float | None = None
        if ok.any():
            idx = np.flatnonzero(ok)
            best_found = float(grid[idx[np.argmin(np.abs(grid[idx] - u_h))]])
        cells.sort(key=lambda c: c[0])
        for dist, a, b, ga, gb in cells:
            if best_found is not None and dist >= abs(best_found - u_h):
                break
            root = self._root(x, a, b, ga, gb)
            if self._g(x, root) >= 0.0 and (
                best_found is None or abs(root - u_h) < abs(best_found - u_h)
            ):
                best_found = root
        if best_found is not None:
            psi = self._g(x, best_found) + self.margin
            return Projection(u=np.array([best_found]), psi=psi, found=True,
                              evaluations=self._evaluations)
        return Projection(u=np.array([best_u]), psi=best_g + self.margin, found=False,
                          evaluations=self._evaluations)


def _distance(point: float, a: float, b: float) -> float:
    """Distance from ``point`` to the interval ``[min(a, b), max(a, b)]``."""
    lo, hi = min(a, b), max(a, b)
    if point < lo:
        return lo - point
    if point > hi:
        return point - hi
    return 0.0
