"""Best effort with barrier priorities: lexicographic, the most important barriers first.

When no input satisfies every barrier (``K(x)`` empty), the ``best_effort`` policy returns
an input anyway. With equal priorities it maximises the smallest ``psi_r^i`` of all
barriers. With priorities (``HighOrderCBF(..., priority=p)`` or
``Shield(..., priorities=[...])``, larger is more important) the barriers are grouped by
priority and the groups are treated one after the other, the most important first:

1. ``s_1 = max_u min_{i in G_1} psi_r^i(x, u)`` over the input box;
2. if ``s_1 >= delta`` the group is satisfiable: the next groups are solved subject to
   ``psi_r^i >= delta`` for ``i in G_1``; otherwise subject to ``psi_r^i >= s_1`` (the
   best it can do) and the search ends with the maximiser of ``s_1``;
3. and so on for ``G_2, G_3, ...``.

So a workspace boundary given a higher priority than an obstacle is kept whenever it can
be, and the obstacle's ``psi_r`` is then made as large as the boundary allows (rather
than all barriers giving way equally). The answer is never certified (some barrier is
violated), and the shield flags it so.

The maximisations are local for several inputs (the epigraph NLP with CasADi's
``sqpmethod``, from several starts) and use the grid of the scalar search plus a
golden-section refinement for one input.
"""

from __future__ import annotations

import itertools
import math

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from .._fast import FastFunction
from .nlp import _default_options
from .scalar import golden_max

__all__ = ["LexicographicBestEffort", "lexicographic_key", "priority_groups"]

FloatArray = NDArray[np.float64]


def priority_groups(priorities: tuple[int, ...]) -> list[list[int]]:
    """Barrier indices grouped by priority, the highest priority first."""
    levels = sorted(set(priorities), reverse=True)
    return [[i for i, p in enumerate(priorities) if p == level] for level in levels]


def _slack(s: float) -> float:
    """How far below a reached level the next stages may go (round-off of the solver)."""
    return 1e-9 * (1.0 + abs(s))


class LexicographicBestEffort:
    """The lexicographic best-effort search (see the module docstring).

    Parameters
    ----------
    constraints : casadi.Function
        ``(x, u) -> [psi_r^1, ..., psi_r^m]``.
    priorities : tuple of int
        One per barrier, larger is more important.
    lower, upper : (n_u,) ndarray
        Input bounds.
    margin : float
        ``delta``: a group counts as satisfied when its smallest ``psi_r`` reaches it.
    search_radius : float
        Half-width of the searched range on an unbounded side.
    grid_points : int
        Grid size for one input.
    """

    def __init__(self, constraints: ca.Function, priorities: tuple[int, ...],
                 lower: FloatArray, upper: FloatArray, *, margin: float = 0.0,
                 search_radius: float = 100.0, grid_points: int = 1001) -> None:
        self.constraints = constraints
        self.priorities = tuple(priorities)
        self.groups = priority_groups(self.priorities)
        self.m = len(self.priorities)
        self.n_x = constraints.size1_in(0)
        self.n_u = constraints.size1_in(1)
        self.lower = np.asarray(lower, dtype=float).copy()
        self.upper = np.asarray(upper, dtype=float).copy()
        self.margin = float(margin)
        self.search_radius = float(search_radius)
        self.grid_points = int(grid_points)
        self._g = FastFunction(constraints)
        self._grid_fn: FastFunction | None = None
        self._nlp: FastFunction | None = None
        self.nlp: ca.Function | None = None
        if self.n_u > 1:
            self.nlp = self._epigraph()
            self._nlp = FastFunction(self.nlp)

    # ------------------------------------------------------------------ shared
    def _epigraph(self) -> ca.Function:
        """``max s`` s.t. ``psi_r^i(x, u) - w_i s >= lbg_i``, bounds on ``u``: variables
        ``[u, s]``, parameters ``[x, w]``; the stage sets ``w`` and ``lbg``."""
        u = ca.SX.sym("u", self.n_u)
        s = ca.SX.sym("s")
        p = ca.SX.sym("p", self.n_x + self.m)
        x, w = p[: self.n_x], p[self.n_x:]
        g = self.constraints(x, u) - w * s
        return ca.nlpsol("shield_lexicographic", "sqpmethod",
                         {"x": ca.vertcat(u, s), "p": p, "f": -s, "g": g},
                         _default_options("sqpmethod"))

    def values(self, x: FloatArray, u: FloatArray) -> FloatArray:
        """``psi_r^i(x, u)`` (NaN -> -inf)."""
        v = self._g(x, u)[0].copy()
        v[np.isnan(v)] = -math.inf
        return v

    def _box(self, start: FloatArray) -> tuple[FloatArray, FloatArray]:
        lo = np.where(np.isfinite(self.lower), self.lower, start - self.search_radius)
        hi = np.where(np.isfinite(self.upper), self.upper, start + self.search_radius)
        return lo, hi

    def solve(self, x: FloatArray, start: FloatArray) -> FloatArray:
        """The lexicographic best-effort input (``start``: a first guess, e.g. ``u_H``)."""
        start = np.asarray(start, dtype=float).reshape(self.n_u)
        if not np.isfinite(start).all():
            start = np.zeros(self.n_u)
        if self.n_u == 1:
            return self._solve_scalar(x, start)
        return self._solve_nlp(x, start)

    # ------------------------------------------------------------------ several inputs
    def _starts(self, start: FloatArray) -> list[FloatArray]:
        lo, hi = self._box(start)
        points = [start.clip(self.lower, self.upper), 0.5 * (lo + hi)]
        points.extend(np.asarray(c, dtype=float) for c in itertools.islice(
            itertools.product(*zip(lo, hi, strict=True)), 4))
        return points

    def _solve_nlp(self, x: FloatArray, start: FloatArray) -> FloatArray:
        assert self._nlp is not None
        lbg = np.full(self.m, -math.inf)
        ubg = np.full(self.m, math.inf)
        p = np.concatenate([x, np.zeros(self.m)])
        big = 1e6
        lbx = np.concatenate([self.lower, [-big]])
        ubx = np.concatenate([self.upper, [big]])
        lam_x, lam_g = np.zeros(self.n_u + 1), np.zeros(self.m)
        best_u = start.clip(self.lower, self.upper)
        for group in self.groups:
            p[self.n_x:] = 0.0
            p[self.n_x + np.array(group)] = 1.0
            lbg[group] = 0.0
            stage_u, stage_s = None, -math.inf
            for u0 in [best_u, *self._starts(start)]:
                v0 = self.values(x, u0)
                if not self._keeps(v0, lbg, group):
                    s0 = -math.inf
                else:
                    s0 = float(np.min(v0[group]))
                if s0 > stage_s:
                    stage_u, stage_s = u0, s0
                s_init = s0 if math.isfinite(s0) else 0.0
                out = self._nlp(np.concatenate([u0, [s_init]]), p, lbx, ubx, lbg, ubg,
                                lam_x, lam_g)
                u = out[0][: self.n_u].clip(self.lower, self.upper)
                if not np.isfinite(u).all():
                    continue
                v = self.values(x, u)
                if self._keeps(v, lbg, group):
                    s = float(np.min(v[group]))
                    if s > stage_s:
                        stage_u, stage_s = u.copy(), s
            if stage_u is None:
                break
            best_u = stage_u
            if stage_s < self.margin:
                break  # this group cannot be satisfied: keep its best
            lbg[group] = self.margin  # satisfied: keep it so, go on with the next group
        return best_u

    def _keeps(self, v: FloatArray, lbg: FloatArray, group: list[int]) -> bool:
        """The higher groups' levels hold at ``v`` (the current group is free)."""
        mask = np.isfinite(lbg)
        mask[group] = False
        return bool(np.all(v[mask] >= lbg[mask] - _slack(float(np.max(np.abs(lbg[mask]),
                                                                      initial=0.0)))))

    # ------------------------------------------------------------------ one input
    def _solve_scalar(self, x: FloatArray, start: FloatArray) -> FloatArray:
        u_h = float(start[0])
        lo = float(self.lower[0]) if math.isfinite(self.lower[0]) else u_h - self.search_radius
        hi = float(self.upper[0]) if math.isfinite(self.upper[0]) else u_h + self.search_radius
        n = self.grid_points
        grid = linspace(lo, hi, n)
        if self._grid_fn is None:
            xs, us = ca.SX.sym("x", self.n_x), ca.SX.sym("u", 1, n)
            self._grid_fn = FastFunction(ca.Function(
                "psi_grid_all", [xs, us], [ca.cse(self.constraints.map(n)(xs, us))]))
        vals = np.asarray(self._grid_fn(x, grid)[0], dtype=float).reshape(n, self.m)
        vals = np.where(np.isnan(vals), -math.inf, vals)
        mask = np.ones(n, dtype=bool)
        levels: dict[int, float] = {}
        best = 0
        for group in self.groups:
            score = vals[:, group].min(axis=1)
            cand = np.where(mask, score, -math.inf)
            best = int(np.argmax(cand))
            if cand[best] >= self.margin:
                mask &= score >= self.margin
                for i in group:
                    levels[i] = self.margin
                continue
            # this group cannot be satisfied: refine its best grid cell, higher groups kept
            a, b = grid[max(best - 1, 0)], grid[min(best + 1, n - 1)]

            def phi(v: float, group: list[int] = group) -> float:
                vv = self.values(x, np.array([v]))
                if any(vv[i] < lev - _slack(lev) for i, lev in levels.items()):
                    return -math.inf
                return float(np.min(vv[group]))

            peak, g_peak = golden_max(phi, float(a), float(b))
            return np.array([peak if g_peak > cand[best] else float(grid[best])])
        return np.array([float(grid[best])])


def linspace(lo: float, hi: float, n: int) -> FloatArray:
    """``np.linspace(lo, hi, n)`` by its own formula (``i * step + lo``, the last point
    ``hi``; a step that underflows to zero: ``(i / (n - 1)) * (hi - lo) + lo``), written out
    so that the C twin (``ds_priority.c``) computes the same points."""
    delta = hi - lo
    div = n - 1
    step = delta / div
    idx = np.arange(n, dtype=float)
    grid = idx / div * delta + lo if step == 0.0 else idx * step + lo
    grid[-1] = hi
    return grid


def lexicographic_key(values: FloatArray, groups: list[list[int]], margin: float) -> tuple[
        float, ...]:
    """The saturated lexicographic score of ``psi_r^i`` values (larger is better; a NaN
    counts as ``-inf``)."""
    clean = np.where(np.isnan(values), -math.inf, values)
    return tuple(min(float(np.min(clean[g])), margin) for g in groups)

