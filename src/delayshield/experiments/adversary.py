"""Adversarial disturbances against a shielded loop, and the smallest margin that resists them.

A robust margin (:func:`~delayshield.robust.robust_margin`) is proven for every disturbance
in a box ``W``; how conservative it is shows against disturbances *chosen against the
controller*, not random ones. The plant here is the model plus the adversary's choice,
``x(t+1) = f(x(t), v(t)) + d(t)``, ``d(t)`` in ``W``, with the compensated controller's
delay ``tau`` (the input computed at ``t`` is applied at ``t + tau``). Adversaries
(:func:`adversaries`):

* ``constant[i]``: the same vertex ``i`` of ``W`` at every step (the worst constant push
  is among them for a linear model);
* ``greedy[j]``: at every step, the vertex of ``W`` that minimises level ``j`` at the next
  state, ``min_i psi_j^i(f(x, v) + d, 0)`` over the barriers (``j = 0``: ``h`` itself, "pick
  ``d`` to minimise ``h``"); ``j = r`` minimises ``psi_r(f(x, v) + d, v)``, the condition
  the next input is certified against.

With more than six disturbed components the vertices are too many: the greedy adversaries
then take the vertex against the level's gradient at ``f(x, v)``, and the constant ones the
vertex against ``grad h`` at ``x(0)`` and its opposite.

:func:`smallest_safe_margin` bisects the shield margin for the smallest one with which
no adversary makes ``h < 0`` from any of the given initial states: the ratio of the
library's margin to it measures the margin's conservatism (``bench/robust_margin_bisection.py``).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from .._casadi_lock import casadi_guarded
from .._fast import FastFunction
from .._tracing import as_vector
from ..barrier import HighOrderCBF
from ..errors import InvalidInputError, NonFiniteError, ShieldInfeasible
from ..system import DiscreteSystem

__all__ = ["AdversarialRun", "Adversary", "MarginSearch", "adversarial_rollout",
           "adversaries", "smallest_safe_margin"]

FloatArray = NDArray[np.float64]
_MAX_VERTICES = 64


@dataclass(frozen=True)
class Adversary:
    """A disturbance strategy: ``choose(t, x, v, y) -> d`` with ``y = f(x, v)``.

    Attributes
    ----------
    name : str
    choose : callable
    """

    name: str
    choose: Callable[[int, FloatArray, FloatArray, FloatArray], FloatArray]


@dataclass(frozen=True, kw_only=True)
class AdversarialRun:
    """One rollout against an adversary.

    Attributes
    ----------
    adversary : str
    min_h : float
        ``min_t min_i h_i(x(t))`` over the states reached.
    steps : int
        Steps run.
    stop_reason : str
        ``"completed"``, ``"no_permissive_input"`` (the shield found no input with the
        margin, Step 2 included) or ``"diverged"``.
    states : (steps + 1, n_x) ndarray
    left_region : int or None
        The first step whose state, or the model's one-step prediction ``f(x, v)``, lies
        outside the ``region`` given to :func:`adversarial_rollout` (``None``: it never
        left, or no region was given). A margin proven for that region says nothing
        about the run from there on.
    """

    adversary: str
    min_h: float
    steps: int
    stop_reason: str
    states: FloatArray
    left_region: int | None = None


@dataclass(frozen=True, kw_only=True)
class MarginSearch:
    """Result of :func:`smallest_safe_margin`.

    Attributes
    ----------
    smallest : float
        The smallest safe margin found (within ``upper / 2**iterations``; 0 if no margin
        is needed).
    upper : float
        The margin the search started from (the library's).
    ratio : float
        ``upper / smallest`` (``inf`` when ``smallest`` is 0).
    upper_safe : bool
        No adversary made ``h < 0`` with ``upper`` (the soundness check).
    upper_min_h : float
        The lowest ``h`` over the rollouts with ``upper`` (all of them are run).
    upper_infeasible : int
        Rollouts with ``upper`` that stopped for lack of a permissive input.
    upper_left_region : int
        Rollouts with ``upper`` that left ``region`` (0 without one): past that point the
        margin's theorem does not apply, so "safe" there is an observation, not a check.
    rollouts : int
        Rollouts per margin tried (initial states x adversaries).
    worst : str
        The adversary that decided the bisection (the one that violated at the largest
        unsafe margin tried).
    unsafe_min_h : float
        The lowest ``h`` found at the largest unsafe margin tried (``nan`` if none was
        unsafe; the search stops at the first violation, so a lower one may exist).
    tried : tuple of (float, bool)
        Every margin tried and whether it was safe.
    """

    smallest: float
    upper: float
    ratio: float
    upper_safe: bool
    upper_min_h: float
    upper_infeasible: int
    rollouts: int
    worst: str
    unsafe_min_h: float
    tried: tuple[tuple[float, bool], ...]
    upper_left_region: int = 0


class _Constant:
    """``d`` at every step."""

    def __init__(self, d: FloatArray) -> None:
        self.d = d.copy()

    def __call__(self, t: int, x: FloatArray, v: FloatArray, y: FloatArray) -> FloatArray:
        return self.d


def _vertices(w: FloatArray) -> FloatArray:
    idx = np.flatnonzero(w > 0)
    m = idx.size
    bits = (np.arange(2**m)[:, None] >> np.arange(m)[None, :]) & 1
    out = np.zeros((2**m, w.size))
    out[:, idx] = np.where(bits == 1, w[idx], -w[idx])
    return out


@casadi_guarded
def adversaries(system: DiscreteSystem, barriers: Sequence[HighOrderCBF], w: Any,
                x0: Any | None = None) -> tuple[Adversary, ...]:
    """The constant and greedy adversaries of the module notes for the box ``|d_i| <= w_i``.

    Parameters
    ----------
    system : DiscreteSystem
        The model the barriers are built on.
    barriers : sequence of HighOrderCBF
    w : float or (n_x,) array_like
        Half-widths of the box (a number for every component).
    x0 : (n_x,) array_like, optional
        Where the gradient of ``h`` orients the constant pushes when there are too many
        vertices (required then).

    Returns
    -------
    tuple of Adversary
    """
    n_x, n_u = system.n_x, system.n_u
    wv = np.broadcast_to(np.asarray(w, dtype=float), (n_x,)).copy()
    if not (np.isfinite(wv).all() and np.all(wv >= 0)):
        raise InvalidInputError(f"w must be finite and >= 0, got {w!r}")
    items = list(barriers)
    r = max(b.relative_degree for b in items)
    x, u = system.x_sym, system.u_sym
    zero = ca.DM.zeros(n_u)
    levels = []
    for j in range(r + 1):
        per = [b.psi_functions[min(j, b.relative_degree)](
            x, u if j >= b.relative_degree else zero) for b in items]
        levels.append(ca.mmin(ca.vertcat(*per)))
    expr = ca.vertcat(*levels)
    few = 2 ** int(np.count_nonzero(wv)) <= _MAX_VERTICES
    out: list[Adversary] = []
    if not np.any(wv > 0):
        return (Adversary("none", _Constant(np.zeros(n_x))),)
    if few:
        verts = _vertices(wv)
        k = verts.shape[0]
        mapped = FastFunction(ca.Function("levels", [x, u], [expr]).map(k))
        for i, vert in enumerate(verts):
            out.append(Adversary(f"constant[{i}]", _Constant(vert)))
        for j in range(r + 1):
            def greedy(t: int, x_: FloatArray, v: FloatArray, y: FloatArray, j: int = j,
                       verts: FloatArray = verts) -> FloatArray:
                cand = y[None, :] + verts
                vals = mapped(cand.T, np.repeat(v[None, :], verts.shape[0], axis=0).T)[0]
                vals = np.asarray(vals).reshape(verts.shape[0], r + 1)[:, j]
                return verts[int(np.argmin(np.where(np.isnan(vals), -np.inf, vals)))]
            out.append(Adversary(f"greedy[{j}]", greedy))
        return tuple(out)
    if x0 is None:
        raise InvalidInputError("more than six disturbed components: pass x0 to orient the "
                                "constant pushes")
    grad = FastFunction(ca.Function("level_grads", [x, u], [ca.jacobian(expr, x)]))
    g0 = np.asarray(grad(as_vector(x0, n_x, "x0"), np.zeros(n_u))[0]).reshape(
        r + 1, n_x, order="F")[0]
    push = -wv * np.sign(g0)
    out += [Adversary("constant[-grad h]", _Constant(push)),
            Adversary("constant[+grad h]", _Constant(-push))]
    for j in range(r + 1):
        def by_gradient(t: int, x_: FloatArray, v: FloatArray, y: FloatArray,
                        j: int = j) -> FloatArray:
            g = np.asarray(grad(y, v)[0]).reshape(r + 1, n_x, order="F")[j]
            return -wv * np.sign(g)
        out.append(Adversary(f"greedy[{j}]", by_gradient))
    return tuple(out)


def adversarial_rollout(system: DiscreteSystem, controller: Any, x0: Any, steps: int,
                        adversary: Adversary, barriers: Sequence[HighOrderCBF],
                        region: Any | None = None) -> AdversarialRun:
    """Run ``controller`` (delay ``controller.delay``) on ``f + adversary`` for ``steps`` steps.

    As :func:`~delayshield.simulate.simulate`: ``controller.reset(x0)`` gives Step 2's
    inputs, at every ``t`` the controller computes ``u(t)`` from ``x(t)`` and the plant
    applies ``v(t) = u(t - tau)``; then ``x(t+1) = f(x(t), v(t)) + d(t)``. With ``region``
    (``(low, high)``, the box a margin is proven for) the run records the first step at
    which a state or a one-step prediction leaves it (``left_region``).
    """
    from ..barrier import min_h_function

    f = FastFunction(system.function)
    h = FastFunction(min_h_function(list(barriers)))
    x = as_vector(x0, system.n_x, "x0")
    states = [x.copy()]
    min_h = h.scalar(x)
    if region is not None:
        low, high = (np.broadcast_to(np.asarray(b, dtype=float), (system.n_x,))
                     for b in region)

    def outside(z: FloatArray) -> bool:
        return region is not None and bool(np.any(z < low) or np.any(z > high))

    left = 0 if outside(x) else None
    try:
        initial = np.asarray(controller.reset(x), dtype=float).reshape(-1, system.n_u)
    except ShieldInfeasible:
        return AdversarialRun(adversary=adversary.name, min_h=min_h, steps=0,
                              stop_reason="no_permissive_input", states=np.array(states),
                              left_region=left)
    tau = int(controller.delay)
    buffer: deque[FloatArray] = deque(initial[initial.shape[0] - tau:] if tau else [])
    reason, n = "completed", 0
    for t in range(steps):
        try:
            decision = controller.step(x)
        except ShieldInfeasible:
            reason = "no_permissive_input"
            break
        except NonFiniteError:
            reason = "diverged"
            break
        u = np.asarray(decision.u, dtype=float).reshape(system.n_u).copy()
        if tau:
            buffer.append(u)
            v = buffer.popleft()
        else:
            v = u
        y = np.asarray(f(x, v)[0], dtype=float).copy()
        x = y + adversary.choose(t, x, v, y)
        states.append(x.copy())
        n = t + 1
        if left is None and (outside(y) or outside(x)):
            left = n
        if not np.all(np.isfinite(x)):
            reason = "diverged"
            break
        min_h = min(min_h, h.scalar(x))
    return AdversarialRun(adversary=adversary.name, min_h=float(min_h), steps=n,
                          stop_reason=reason, states=np.array(states), left_region=left)


def smallest_safe_margin(
    system: DiscreteSystem,
    barriers: Sequence[HighOrderCBF],
    nominal: Callable[[FloatArray], Any],
    x0s: Any,
    tau: int,
    w: Any,
    steps: int,
    upper: float,
    *,
    iterations: int = 12,
    tol: float = 1e-9,
    adversary_set: Sequence[Adversary] | None = None,
    make_controller: Callable[[float], Any] | None = None,
    backend: Literal["auto", "python", "compiled"] = "auto",
    region: Any | None = None,
) -> MarginSearch:
    """Bisect the shield margin for the smallest one no adversary breaks.

    A margin is *safe* when, from every state of ``x0s`` and against every adversary,
    ``h >= -tol`` at every state reached (a run that stops for lack of a permissive input
    is not a violation). ``upper`` (the library's margin) is checked first; the search then
    bisects ``[0, upper]`` ``iterations`` times (assuming safety is monotone in the
    margin, which it is in the examples; the ratio is then exact to ``2**-iterations``).

    Parameters
    ----------
    system : DiscreteSystem
        The model (the plant is the model plus the adversary).
    barriers : sequence of HighOrderCBF
    nominal : callable
        The nominal controller.
    x0s : (k, n_x) array_like
        Initial states.
    tau : int
        The compensated controller's delay.
    w : float or (n_x,) array_like
        The disturbance box.
    steps : int
        Steps per rollout.
    upper : float
        The margin to test (and the top of the bisection).
    iterations : int
        Bisection steps.
    tol : float
        ``h >= -tol`` counts as safe.
    adversary_set : sequence of Adversary, optional
        Default :func:`adversaries` for ``w``.
    make_controller : callable, optional
        ``make_controller(margin) -> controller``; default a
        :class:`~delayshield.SafeController` with ``Shield(barriers, margin=margin)`` and
        ``backend``.
    backend : {"auto", "python", "compiled"}
        Of the default controller (a compiled step is built once per margin tried).
    region : (low, high), optional
        The state box the margin ``upper`` is proven for: the rollouts with ``upper`` that
        leave it are counted (``upper_left_region``).

    A margin is rejected at the first rollout that violates (the adversary that broke the
    previous margin is tried first), so only the safe margins cost every rollout.

    Returns
    -------
    MarginSearch
    """
    from ..controller import SafeController
    from ..shield import Shield

    items = list(barriers)
    starts = np.atleast_2d(np.asarray(x0s, dtype=float))
    advs = tuple(adversary_set) if adversary_set is not None else adversaries(
        system, items, w, starts[0])
    if make_controller is None:
        def make_controller(margin: float) -> Any:
            return SafeController(system, items, nominal, delay=tau, backend=backend,
                                  shield=Shield(items, margin=margin))

    order = list(range(len(advs)))

    left = [0]

    def trial(margin: float, exhaustive: bool = False) -> tuple[bool, float, int, str]:
        ctrl = make_controller(margin)
        lowest, infeasible, who = math.inf, 0, ""
        for x0 in starts:
            for i in list(order):
                run = adversarial_rollout(system, ctrl, x0, steps, advs[i], items,
                                          region=region if exhaustive else None)
                infeasible += run.stop_reason == "no_permissive_input"
                left[0] += run.left_region is not None
                if run.min_h < lowest:
                    lowest, who = run.min_h, advs[i].name
                if lowest < -tol and not exhaustive:
                    order.remove(i)
                    order.insert(0, i)  # the next margin meets this adversary first
                    return False, lowest, infeasible, who
        return lowest >= -tol, lowest, infeasible, who

    tried: list[tuple[float, bool]] = []
    ok, upper_min, upper_inf, _ = trial(upper, exhaustive=True)
    tried.append((upper, ok))
    worst, unsafe_min = "", math.nan
    safe0, low0, _, who0 = trial(0.0)
    tried.append((0.0, safe0))
    if safe0:
        smallest = 0.0
    else:
        worst, unsafe_min = who0, low0
        lo, hi = 0.0, upper
        if not ok:  # the library's margin is not safe: search above it
            hi = upper
            while True:
                hi *= 2.0
                good, low, _, who = trial(hi)
                tried.append((hi, good))
                if good or hi > 1e6 * max(upper, 1e-12):
                    break
                lo, worst, unsafe_min = hi, who, low
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            good, low, _, who = trial(mid)
            tried.append((mid, good))
            if good:
                hi = mid
            else:
                lo, worst, unsafe_min = mid, who, low
        smallest = hi
    return MarginSearch(
        smallest=smallest, upper=upper, ratio=upper / smallest if smallest > 0 else math.inf,
        upper_safe=ok, upper_min_h=upper_min, upper_infeasible=upper_inf,
        rollouts=starts.shape[0] * len(advs), worst=worst, unsafe_min_h=unsafe_min,
        tried=tuple(tried), upper_left_region=left[0])
