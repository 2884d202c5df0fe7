"""CasADi NLP back-ends for eq. 21 with several inputs, box bounds and several barriers.

``min_u ||u - u_H||^2  s.t.  psi_r^i(x, u) >= margin (all i),  lb <= u <= ub``

* :class:`NLPSolver`: one local solve with CasADi's ``nlpsol`` (plugins ``"ipopt"`` or
  ``"sqpmethod"`` with the built-in ``qrqp`` QP solver), warm-started from the previous
  solution, parameterised by ``(x, u_H)`` so it is built once.
* :class:`MultiStartSolver`: the constraint set is nonconvex in general (several disjoint
  permissive regions); it runs the local solver from several starts (``u_H``, the last
  answer, box corners, random samples) and keeps the nearest feasible answer.

Both also offer :meth:`NLPSolver.maximize_margin`, the best-effort problem
``max_u min_i psi_r^i(x, u)`` (epigraph form) used when no permissive input exists.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from .._casadi_lock import casadi_guarded
from .._fast import FastFunction
from ..errors import InvalidInputError
from ..native.spec import NativeSolverSpec
from .base import Projection

__all__ = ["MultiStartSolver", "NLPSolver"]

FloatArray = NDArray[np.float64]

_PLUGINS = ("ipopt", "sqpmethod")


def _default_options(plugin: str) -> dict[str, Any]:
    if plugin == "ipopt":
        return {
            "print_time": False,
            "error_on_fail": False,
            "ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-10, "constr_viol_tol": 1e-10,
                      "max_iter": 200, "warm_start_init_point": "yes",
                      "bound_relax_factor": 0.0},
        }
    return {
        "print_time": False,
        "print_header": False,
        "print_iteration": False,
        "print_status": False,
        "error_on_fail": False,
        "max_iter": 30,
        # The Lagrangian Hessian is indefinite for nonconvex barriers; convexify each QP.
        "convexify_strategy": "eigen-clip",
        "tol_pr": 1e-10,
        "tol_du": 1e-10,
        "qpsol": "qrqp",
        "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False,
                          "error_on_fail": False},
    }


class NLPSolver:
    """Local solve of eq. 21 with CasADi ``nlpsol`` (``"ipopt"`` or ``"sqpmethod"``).

    Parameters
    ----------
    constraints : casadi.Function
        ``g(x, u) -> (m,)``, the ``psi_r^i`` of every barrier.
    lower, upper : (n_u,) array_like
        Input bounds (``±inf`` allowed).
    margin : float
        Required ``g_i >= margin``.
    plugin : {"ipopt", "sqpmethod"}
        The CasADi NLP plugin.
    options : dict, optional
        Options merged over the defaults (quiet, tight tolerances).
    warm_start : bool
        Start from the previous solution (and multipliers) when there is one.
    accept_tol : float
        A local solution counts as feasible when ``g_i >= margin - accept_tol`` (solvers end
        on the boundary up to round-off); keep it below the shield's ``tol``.
    """

    @casadi_guarded
    def __init__(
        self,
        constraints: ca.Function,
        lower: Any,
        upper: Any,
        *,
        margin: float = 0.0,
        plugin: str = "sqpmethod",
        options: dict[str, Any] | None = None,
        warm_start: bool = True,
        accept_tol: float = 1e-10,
    ) -> None:
        if plugin not in _PLUGINS:
            raise InvalidInputError(f"plugin must be one of {_PLUGINS}, got {plugin!r}")
        self.name = plugin
        self.plugin = plugin
        self.constraints = constraints
        self.n_x = constraints.size1_in(0)
        self.n_u = constraints.size1_in(1)
        self.lower = np.broadcast_to(np.asarray(lower, dtype=float), (self.n_u,)).copy()
        self.upper = np.broadcast_to(np.asarray(upper, dtype=float), (self.n_u,)).copy()
        self.margin = float(margin)
        self.warm_start = warm_start
        self.accept_tol = float(accept_tol)
        opts = _default_options(plugin)
        for key, value in (options or {}).items():
            if isinstance(value, dict) and isinstance(opts.get(key), dict):
                opts[key] = {**opts[key], **value}
            else:
                opts[key] = value
        u = ca.SX.sym("u", self.n_u)
        p = ca.SX.sym("p", self.n_x + self.n_u)
        x, u_h = p[: self.n_x], p[self.n_x :]
        g = constraints(x, u)
        self._solver = ca.nlpsol("shield_projection", plugin,
                                 {"x": u, "p": p, "f": ca.sumsqr(u - u_h), "g": g}, opts)
        # Best effort: max s  s.t.  g_i(x, u) - s >= 0, bounds on u  (variables [u, s]).
        s = ca.SX.sym("s")
        x_only = ca.SX.sym("x", self.n_x)
        self._margin_solver = ca.nlpsol(
            "shield_margin", plugin,
            {"x": ca.vertcat(u, s), "p": x_only, "f": -s, "g": constraints(x_only, u) - s}, opts)
        self.m = int(g.numel())
        self._last: dict[str, Any] | None = None
        # Buffered calls: inputs (x0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0), outputs
        # (x, f, g, lam_x, lam_g, lam_p); about 3x less call overhead than solver(**args).
        self._fast = FastFunction(self._solver)
        self._primed = False
        self._fast_g = FastFunction(constraints)
        self._fast_margin = FastFunction(self._margin_solver)
        self.native = False
        big = 1e6
        self._margin_lbx = np.concatenate([self.lower, [-big]])
        self._margin_ubx = np.concatenate([self.upper, [big]])
        self._margin_lam_x = np.zeros(self.n_u + 1)
        self._lbg = np.full(self.m, self.margin)
        self._ubg = np.full(self.m, np.inf)
        self._zero_lam_x = np.zeros(self.n_u)
        self._zero_lam_g = np.zeros(self.m)
        self._p = np.zeros(self.n_x + self.n_u)

    def native_functions(self) -> tuple[ca.Function, ...]:
        """The CasADi functions of this solver that code generation can compile."""
        return (self._solver, self._margin_solver) if self.plugin == "sqpmethod" else ()

    def attach_native(self, call: Any) -> None:
        """Use the compiled projection and best-effort solvers (same algorithm) of ``call``'s
        library: an object with ``native_function(fn) -> callable`` (a
        :class:`~delayshield.native.caller.FilterCall`), whose functions run on the
        caller's own native memory through the verified library handle."""
        if self.plugin != "sqpmethod":
            return
        self._fast = call.native_function(self._solver)
        self._primed = False
        self._fast_margin = call.native_function(self._margin_solver)
        self.native = True

    def reset(self) -> None:
        """Drop the warm start."""
        self._last = None

    def get_state(self) -> Any:
        """The warm-start memory."""
        return self._last

    def set_state(self, state: Any) -> None:
        """Restore a warm-start memory from :meth:`get_state`."""
        self._last = state

    def _g(self, x: FloatArray, u: FloatArray) -> FloatArray:
        return self._fast_g(x, u)[0].copy()

    def local(self, x: FloatArray, u_nominal: FloatArray, start: FloatArray) -> Projection:
        """One local solve from ``start``."""
        self._p[: self.n_x], self._p[self.n_x :] = x, u_nominal
        warm = self.warm_start and self._last is not None
        lam_x = self._last["lam_x"] if warm else self._zero_lam_x  # type: ignore[index]
        lam_g = self._last["lam_g"] if warm else self._zero_lam_g  # type: ignore[index]
        # bounds and constraint limits never change: copy them only on the first call
        constants = (self.lower, self.upper, self._lbg, self._ubg) if not self._primed else (
            None, None, None, None)
        self._primed = True
        start = start.clip(self.lower, self.upper)
        out = self._fast(start, self._p, *constants, lam_x, lam_g)
        raw = out[0]
        if not np.isfinite(raw).all():
            return Projection(u=start, psi=-math.inf, found=False, evaluations=1)
        u = raw.clip(self.lower, self.upper)
        # the solver's own g is at its x; re-evaluate only if clipping moved the point
        g = out[2].copy() if (u == raw).all() else self._g(x, u)
        # NLP solvers stop on the constraint boundary up to round-off (|g| ~ 1e-15); accept
        # what the shield certifies (psi_r >= margin - accept_tol).
        found = bool(np.all(g >= self.margin - self.accept_tol)) if g.size else True
        if found and self.warm_start:
            self._last = {"u": u, "lam_x": out[3].copy(), "lam_g": out[4].copy()}
        return Projection(u=u, psi=float(np.min(g)) if g.size else math.inf, found=found,
                          evaluations=1)

    def solve(self, x: FloatArray, u_nominal: FloatArray) -> Projection:
        """Local solve from the previous solution (warm start) or from ``u_H``."""
        start = self._last["u"] if (self.warm_start and self._last is not None) else u_nominal
        return self.local(x, u_nominal, np.asarray(start, dtype=float))

    def maximize_margin(self, x: FloatArray, start: FloatArray) -> Projection:
        """Best effort: the input maximising ``min_i psi_r^i(x, u)`` (local, from ``start``)."""
        u0 = np.clip(start, self.lower, self.upper)
        g0 = self._g(x, u0)
        s0 = float(np.min(g0)) if np.all(np.isfinite(g0)) else 0.0
        out = self._fast_margin(np.concatenate([u0, [s0]]), x, self._margin_lbx,
                                self._margin_ubx, self._zero_lam_g, self._ubg,
                                self._margin_lam_x, self._zero_lam_g)
        u = np.clip(out[0][: self.n_u], self.lower, self.upper)
        if not np.all(np.isfinite(u)):
            u = u0
        g = self._g(x, u)
        psi = float(np.min(g))
        if not (psi >= s0):  # never worse than the start
            u, psi = u0, s0
        return Projection(u=u, psi=psi, found=psi >= self.margin, evaluations=1)


class MultiStartSolver:
    """Nonconvex eq. 21: run a local solver from several starts, keep the nearest feasible.

    Starts: ``u_H`` (clipped to the box), optionally the previous answer, the box corners
    (at most ``max_corners``; only for finite bounds), the box centre and ``n_random``
    uniform samples of the box (or of ``u_H ± search_radius`` where unbounded). The default
    set (no previous answer, no random samples) is deterministic and stateless: the
    compiled filter runs the same starts in C (``native/c/ds_multistart.c``), bit for bit.

    Parameters
    ----------
    local : NLPSolver
    n_random : int
    max_corners : int
    search_radius : float
    seed : int
        Seed of the random starts (fixed, so runs are reproducible).
    use_previous : bool
        Also start from the previous answer (no native twin then).
    """

    @casadi_guarded
    def __init__(
        self,
        local: NLPSolver,
        *,
        n_random: int = 0,
        max_corners: int = 4,
        search_radius: float = 10.0,
        seed: int = 0,
        use_previous: bool = False,
    ) -> None:
        self.local_solver = local
        self.name = f"multistart({local.name})"
        self.use_previous = bool(use_previous)
        self.n_random = int(n_random)
        self.max_corners = int(max_corners)
        self.search_radius = float(search_radius)
        self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)
        self._previous: FloatArray | None = None
        self._corners: list[FloatArray] | None = None
        self._finite_box = False

    def native_functions(self) -> tuple[ca.Function, ...]:
        """The local solver's compilable functions."""
        return self.local_solver.native_functions()

    def native_solver(self) -> NativeSolverSpec | None:
        """The same multi-start loop for the compiled filter (deterministic starts and the
        SQP plugin only; None otherwise)."""
        local = self.local_solver
        if local.plugin != "sqpmethod" or self.n_random or self.use_previous or (
                local.warm_start):
            return None
        return NativeSolverSpec(kind="multistart", projection=local._solver,
                                max_corners=self.max_corners, accept_tol=local.accept_tol,
                                search_radius=self.search_radius)

    def attach_native(self, call: Any) -> None:
        """Let the local solver use its compiled functions."""
        self.local_solver.attach_native(call)

    def reset(self) -> None:
        """Forget the previous answer and restart the random starts from the seed."""
        self._rng = np.random.default_rng(self.seed)
        self._previous = None
        self.local_solver.reset()

    def get_state(self) -> Any:
        """The memory carried between solves (previous answer, random generator)."""
        return (self._previous, self._rng.bit_generator.state, self.local_solver.get_state())

    def set_state(self, state: Any) -> None:
        """Restore a memory from :meth:`get_state`."""
        previous, rng_state, local = state
        self._previous = previous
        self._rng.bit_generator.state = rng_state
        self.local_solver.set_state(local)

    @property
    def margin(self) -> float:
        return self.local_solver.margin

    def starts(self, u_nominal: FloatArray) -> list[FloatArray]:
        """The start points for one solve (deduplicated)."""
        lo, hi = self.local_solver.lower, self.local_solver.upper
        if self._corners is None:  # bounds never change: corners once
            finite = bool(np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)))
            corners = list(itertools.islice(itertools.product(*zip(lo, hi, strict=True)),
                                            self.max_corners)) if finite else []
            self._corners = [np.asarray(c, dtype=float) for c in corners]
            self._finite_box = finite
        if self._finite_box:
            box_lo, box_hi = lo, hi
        else:
            box_lo = np.where(np.isfinite(lo), lo, u_nominal - self.search_radius)
            box_hi = np.where(np.isfinite(hi), hi, u_nominal + self.search_radius)
        points: list[FloatArray] = [u_nominal.clip(lo, hi)]
        if self.use_previous and self._previous is not None:
            points.append(self._previous)
        points.extend(self._corners)
        points.append(0.5 * (box_lo + box_hi))
        points.extend(self._rng.uniform(box_lo, box_hi) for _ in range(self.n_random))
        unique: list[FloatArray] = []
        seen: set[bytes] = set()
        for p in points:
            key = p.tobytes()
            if key not in seen:
                seen.add(key)
                unique.append(p)
        return unique

    def solve(self, x: FloatArray, u_nominal: FloatArray) -> Projection:
        """Nearest feasible answer over all starts (or the best-margin one if none)."""
        best: Projection | None = None
        best_dist = math.inf
        most_margin: Projection | None = None
        evaluations = 0
        for start in self.starts(u_nominal):
            res = self.local_solver.local(x, u_nominal, start)
            evaluations += res.evaluations
            if res.found:
                dist = 0.0  # in index order, as the C twin sums it
                for a, b in zip(res.u.tolist(), u_nominal.tolist(), strict=True):
                    dist += (a - b) * (a - b)
                if best is None or dist < best_dist:
                    best, best_dist = res, dist
            if most_margin is None or res.psi > most_margin.psi:
                most_margin = res
        if best is not None:
            self._previous = best.u
            return Projection(u=best.u, psi=best.psi, found=True, evaluations=evaluations)
        assert most_margin is not None
        return Projection(u=most_margin.u, psi=most_margin.psi, found=False,
                          evaluations=evaluations)

    def maximize_margin(self, x: FloatArray, start: FloatArray) -> Projection:
        """Best effort: the largest ``min_i psi_r^i`` found by the epigraph problem.

        Started from ``start`` (clipped), the previous answer and the box centre.
        """
        lo, hi = self.local_solver.lower, self.local_solver.upper
        starts = [np.clip(start, lo, hi)]
        if self._previous is not None:
            starts.append(self._previous)
        if bool(np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            starts.append(0.5 * (lo + hi))
        best: Projection | None = None
        for s in starts:
            res = self.local_solver.maximize_margin(x, s)
            if best is None or res.psi > best.psi:
                best = res
        assert best is not None
        if best.found:
            self._previous = best.u
        return best
