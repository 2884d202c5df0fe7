"""Is ``h`` a discrete-time HOCBF on a region? Sampled checks of eqs. 5-7, and of the alphas.

The shield's guarantee (Prop. 2) holds "as long as a permissive control input exists": a
function ``h`` with its alphas is a discrete-time HOCBF only if ``K(x) = {u | psi_r(x, u) >=
0}`` (eq. 7) is non-empty for every ``x`` in ``C_hat`` (eq. 5) under the input bounds.
:func:`check_barrier` samples a state box, keeps the samples in ``C_hat`` and maximises
``psi_r`` over the input box at each of them:

* one input: a dense grid of the input interval, then a bounded scalar refinement around
  the best grid points (a permissive window narrower than the grid spacing can be missed:
  "empty" means "no permissive input found");
* several inputs: sampled inputs (box corners, centre, uniform samples), then, where none is
  permissive, the shield's own search (:class:`~delayshield.shield.Shield` with
  ``on_infeasible="best_effort"``, whose ``feasible`` flag decides).

It is a sampled check, not a proof: a fraction of 0 on the samples does not exclude small
regions without permissive inputs.

It also reports the continuous-time rates equivalent to the linear alphas
(:meth:`~delayshield.classk.Linear.rate`, the inverse of
:meth:`~delayshield.classk.Linear.from_rate`) and warns when ``rate * T`` exceeds
:data:`AGGRESSIVE_RATE_T`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize_scalar

from ._casadi_lock import CASADI_LOCK
from ._tracing import as_nonnegative_int
from .barrier import HighOrderCBF
from .classk import Linear, Tanh
from .errors import InvalidInputError, UnattainableMarginWarning
from .robust import as_box, input_box
from .shield import Shield
from .system import DiscreteSystem, require_same_model
from .validation import as_seed

__all__ = ["AGGRESSIVE_RATE_T", "BarrierCheck", "alpha_rates", "check_barrier",
           "check_margin", "largest_attainable_psi"]

FloatArray = NDArray[np.float64]

AGGRESSIVE_RATE_T = 1.0
"""``rate * T`` above which an alpha counts as aggressive: ``a > 1 - 1/e = 0.632``, the level
may shrink by more than a factor ``e`` per sampling period, faster than the sampling resolves
(``a = 1``, an infinite rate, lets it reach the boundary in one step)."""

_CHUNK = 1 << 18


@dataclass(frozen=True, kw_only=True)
class BarrierCheck:
    """Result of :func:`check_barrier`.

    Attributes
    ----------
    samples : int
        Number of sampled states.
    in_c_hat : int
        How many lie in ``C_hat`` (eq. 5) of every barrier.
    empty : int
        How many of those have no permissive input (eq. 7) found in the input box.
    empty_fraction : float
        ``empty / in_c_hat`` (``nan`` if no sample is in ``C_hat``).
    states : (in_c_hat, n_x) ndarray
        The samples in ``C_hat``.
    max_psi : (in_c_hat,) ndarray
        The largest ``min_i psi_r^i(x, u)`` found over the input box at each of them (for
        several inputs a lower bound of the maximum).
    best_inputs : (in_c_hat, n_u) ndarray
        Where it was found.
    worst_states : (k, n_x) ndarray
        The ``k`` samples of ``C_hat`` with the lowest ``max_psi``, lowest first.
    worst_psi : (k,) ndarray
        Their ``max_psi``.
    margin : float
        Permissive meant ``psi_r >= margin``.
    method : str
        ``"grid"`` (one input) or ``"shield"`` (several inputs).
    alpha_rates : tuple of tuple of float
        Per barrier, the continuous-time rate ``-ln(1 - a) / T`` of each alpha (the slope at
        0 for :class:`~delayshield.classk.Tanh`; ``nan`` for other alphas); empty when no
        ``T`` was given.
    warnings : tuple of str
        Aggressive alphas (``rate * T > AGGRESSIVE_RATE_T``) and empty permissive sets.
    """

    samples: int
    in_c_hat: int
    empty: int
    empty_fraction: float
    states: FloatArray
    max_psi: FloatArray
    best_inputs: FloatArray
    worst_states: FloatArray
    worst_psi: FloatArray
    margin: float
    method: str
    alpha_rates: tuple[tuple[float, ...], ...]
    warnings: tuple[str, ...]


def alpha_rates(barrier: HighOrderCBF, T: float) -> tuple[float, ...]:
    """The continuous-time rates of a barrier's alphas at sampling period ``T``.

    ``Linear(a)`` and ``Tanh(a, s)`` (slope ``a`` at 0) give ``-ln(1 - a) / T``
    (:meth:`~delayshield.classk.Linear.rate`); other alphas ``nan``.

    Examples
    --------
    >>> from delayshield.systems import unicycle
    >>> from delayshield.validity import alpha_rates
    >>> cbf = unicycle.make_barrier(unicycle.make_system())
    >>> [round(r, 4) for r in alpha_rates(cbf, 0.05)]     # ln(2) / 0.05
    [13.8629, 13.8629]
    """
    if not isinstance(barrier, HighOrderCBF):
        raise InvalidInputError(f"barrier must be a HighOrderCBF, got {type(barrier).__name__}")
    rates = []
    for alpha in barrier.alphas:
        if isinstance(alpha, (Linear, Tanh)):
            rates.append(Linear(alpha.a).rate(T))
        else:
            Linear(0.5).rate(T)  # validates T
            rates.append(math.nan)
    return tuple(rates)


def _evaluate(fn: ca.Function, xs: FloatArray, us: FloatArray) -> FloatArray:
    """``fn`` on the columns of ``xs.T``, ``us.T`` in chunks; NaN counts as ``-inf``."""
    out = np.empty(xs.shape[0])
    for start in range(0, xs.shape[0], _CHUNK):
        k = min(_CHUNK, xs.shape[0] - start)
        vals = np.asarray(fn.map(k)(xs[start:start + k].T, us[start:start + k].T), dtype=float)
        out[start:start + k] = vals.reshape(-1)
    out[np.isnan(out)] = -math.inf
    return out


def _checked_barriers(system: Any, barrier: Any) -> list[HighOrderCBF]:
    """``barrier`` as a non-empty list of barriers on ``system``'s model."""
    if not isinstance(system, DiscreteSystem):
        raise InvalidInputError(f"system must be a DiscreteSystem, got {type(system).__name__}")
    items = [barrier] if isinstance(barrier, HighOrderCBF) else list(barrier)
    if not items or not all(isinstance(b, HighOrderCBF) for b in items):
        raise InvalidInputError(
            f"barrier must be a HighOrderCBF or a non-empty sequence of them, got {barrier!r}")
    for b in items:
        require_same_model(system, b.system, f"barrier {b.name!r}")
    return items


def _c_hat_samples(system: DiscreteSystem, items: Sequence[HighOrderCBF], region: Any,
                   samples: int, rng: np.random.Generator) -> FloatArray:
    """``samples`` uniform states of ``region``, those in ``C_hat`` (eq. 5) of every barrier."""
    n_x, n_u = system.n_x, system.n_u
    xlo, xhi = as_box(region, n_x, "region")
    xs = rng.uniform(xlo, xhi, size=(samples, n_x))
    x, u = system.x_sym, system.u_sym
    zero_u = ca.DM.zeros(n_u)
    lowest = ca.mmin(ca.vertcat(*[b.psi_functions[j](x, zero_u) for b in items
                                  for j in range(b.relative_degree)]))
    levels = ca.Function("c_hat_min_level", [x, u], [lowest])
    return xs[_evaluate(levels, xs, np.zeros((samples, n_u))) >= 0.0]


def _psi_r_min(system: DiscreteSystem, items: Sequence[HighOrderCBF]) -> ca.Function:
    """``min_i psi_r^i(x, u)`` as one function."""
    x, u = system.x_sym, system.u_sym
    return ca.Function("psi_r_min", [x, u], [ca.mmin(ca.vertcat(
        *[b.psi_r_function(x, u) for b in items]))])


def _corners(ulo: FloatArray, uhi: FloatArray) -> FloatArray:
    """The ``2^n_u`` corners of the input box (none above 10 inputs)."""
    n_u = ulo.size
    if n_u > 10:
        return np.empty((0, n_u))
    return np.where(((np.arange(2**n_u)[:, None] >> np.arange(n_u)) & 1) == 1, uhi, ulo)


def check_barrier(
    system: DiscreteSystem,
    barrier: HighOrderCBF | Sequence[HighOrderCBF],
    region: Any,
    *,
    samples: int = 2000,
    seed: int = 0,
    input_region: Any = None,
    margin: float = 0.0,
    T: float | None = None,
    grid_points: int = 2001,
    input_samples: int = 256,
    worst: int = 5,
    solver: str = "auto",
) -> BarrierCheck:
    """Sample how often the permissive set ``K(x)`` (eq. 7) is empty in ``C_hat`` (eq. 5).

    Parameters
    ----------
    system : DiscreteSystem
        The model the barriers are built on.
    barrier : HighOrderCBF or sequence of HighOrderCBF
        With several barriers, ``C_hat`` is the intersection and ``K(x)`` asks
        ``psi_r^i >= margin`` for all of them.
    region : (low, high)
        State box sampled uniformly, scalars or ``(n_x,)`` arrays.
    samples : int
        Number of sampled states.
    seed : int
        Sampler seed.
    input_region : (low, high), optional
        Input box; default the system's input bounds (required when they are unbounded;
        with several inputs it must equal them, since the shield searches those).
    margin : float
        Count ``psi_r >= margin`` as permissive (the shield's robust margin).
    T : float, optional
        Sampling period, to report the alphas' continuous-time rates and warn about
        aggressive ones.
    grid_points : int
        Grid size over the input interval (one input).
    input_samples : int
        Uniform input samples per state before the shield's search (several inputs).
    worst : int
        How many worst states to report.
    solver : str
        The shield's back-end for several inputs (``"auto"`` means multi-start SQP).

    Returns
    -------
    BarrierCheck

    Raises
    ------
    InvalidInputError
        Malformed arguments, barriers on another system, or unbounded inputs without
        ``input_region``.
    SizeLimitError
        ``samples`` or ``grid_points`` above the limits of :data:`delayshield.limits.LIMITS`
        (override: :func:`delayshield.limits.allow_large`).

    Examples
    --------
    >>> import numpy as np
    >>> from delayshield.systems import pendulum
    >>> from delayshield.validity import check_barrier
    >>> system = pendulum.make_system()
    >>> check = check_barrier(system, pendulum.make_barrier(system),
    ...                       ([-0.4, -4.0], [0.4, 4.0]), samples=500, T=pendulum.T)
    >>> check.empty > 0, bool(np.all(np.abs(check.worst_states[:, 1]) > 2.0))
    (True, True)
    """
    with CASADI_LOCK:
        items = _checked_barriers(system, barrier)
        if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not (
                math.isfinite(margin) and margin >= 0):
            raise InvalidInputError(f"margin must be a finite number >= 0, got {margin!r}")
        samples = as_nonnegative_int(
            samples, "samples", allow_zero=False, limit="samples",
            estimate=lambda n: f"{8.0 * n * system.n_x / 1e9:.1f} GB of sampled states and "
                               "psi_r evaluated on each times its input grid")
        grid_points = as_nonnegative_int(
            grid_points, "grid_points", allow_zero=False, limit="grid_points",
            estimate=lambda n: f"{n} evaluations of psi_r per sampled state")
        if grid_points < 3:
            raise InvalidInputError(f"grid_points must be >= 3, got {grid_points}")
        input_samples = as_nonnegative_int(input_samples, "input_samples")
        worst = as_nonnegative_int(worst, "worst")
        n_u = system.n_u
        as_box(region, system.n_x, "region")  # checked before anything runs
        ulo, uhi = input_box(system, input_region)
        if input_region is not None and n_u > 1 and not (
                np.array_equal(ulo, system.lower_bounds)
                and np.array_equal(uhi, system.upper_bounds)):
            raise InvalidInputError(
                "with several inputs the shield searches the system's input bounds; build "
                "the system with input_bounds equal to input_region")
        rates: tuple[tuple[float, ...], ...] = ()
        notes: list[str] = []
        if T is not None:
            rates = tuple(alpha_rates(b, T) for b in items)
            for b, rs in zip(items, rates, strict=True):
                for j, rate in enumerate(rs, start=1):
                    if math.isfinite(rate) and rate * T <= AGGRESSIVE_RATE_T:
                        continue
                    if math.isnan(rate):
                        continue
                    notes.append(
                        f"{b.name}: alpha_{j} has gain {b.alphas[j - 1].a:g}, a continuous-time "  # type: ignore[attr-defined]
                        f"rate of {rate:.4g}/s at T = {T:g} (rate*T = {rate * T:.3g} > "
                        f"{AGGRESSIVE_RATE_T:g}): faster than the sampling resolves; "
                        f"Linear.from_rate({min(rate, AGGRESSIVE_RATE_T / T):.4g}, {T:g}) gives "
                        f"a = {-math.expm1(-min(rate * T, AGGRESSIVE_RATE_T)):.4g}")

        rng = np.random.default_rng(as_seed(seed))
        states = _c_hat_samples(system, items, region, samples, rng)
        m = states.shape[0]
        psi_min = _psi_r_min(system, items)

        best_psi = np.full(m, -math.inf)
        best_u = np.zeros((m, n_u))
        if n_u == 1:
            method = "grid"
            grid = np.linspace(ulo[0], uhi[0], grid_points)
            per = max(1, _CHUNK // grid_points)
            for start in range(0, m, per):
                block = states[start:start + per]
                k = block.shape[0]
                vals = _evaluate(psi_min, np.repeat(block, grid_points, axis=0),
                                 np.tile(grid, k)[:, None]).reshape(k, grid_points)
                idx = np.argmax(vals, axis=1)
                best_psi[start:start + k] = vals[np.arange(k), idx]
                best_u[start:start + k, 0] = grid[idx]
                for i in np.flatnonzero(best_psi[start:start + k] < margin).tolist():
                    row = vals[i]
                    # refine around the three best local maxima of the grid
                    interior = np.flatnonzero(
                        (row >= np.roll(row, 1)) & (row >= np.roll(row, -1)))
                    candidates = np.union1d(interior, [idx[i]])
                    candidates = candidates[np.argsort(row[candidates])[::-1][:3]]
                    xi = block[i]
                    for c in candidates:
                        a, b_ = grid[max(c - 1, 0)], grid[min(c + 1, grid_points - 1)]
                        res = minimize_scalar(
                            lambda v, xi=xi: -_scalar(psi_min, xi, v), bounds=(a, b_),
                            method="bounded", options={"xatol": 1e-12})
                        value = -float(res.fun)
                        if value > best_psi[start + i]:
                            best_psi[start + i], best_u[start + i, 0] = value, float(res.x)
        else:
            method = "shield"
            shield = Shield(items, on_infeasible="best_effort", margin=float(margin),
                            solver=solver)
            corners = _corners(ulo, uhi)
            for i, xi in enumerate(states):
                cand = np.vstack([corners, ((ulo + uhi) / 2)[None, :],
                                  rng.uniform(ulo, uhi, size=(input_samples, n_u))])
                vals = _evaluate(psi_min, np.repeat(xi[None, :], cand.shape[0], axis=0), cand)
                top = int(np.argmax(vals))
                best_psi[i], best_u[i] = vals[top], cand[top]
                if best_psi[i] < margin:
                    shield.reset()
                    result = shield.filter(xi, cand[top])
                    psi = -math.inf if math.isnan(result.psi) else float(result.psi)
                    if result.feasible or psi > best_psi[i]:
                        best_psi[i], best_u[i] = max(psi, best_psi[i]), result.u
                    if result.feasible:
                        best_psi[i] = max(best_psi[i], margin)
        empty_mask = best_psi < margin
        empty = int(empty_mask.sum())
        order = np.argsort(best_psi, kind="stable")[:worst]
        if empty:
            notes.append(f"{empty} of {m} sampled states of C_hat ({empty / m:.1%}) have no "
                         f"permissive input in the input box")
        return BarrierCheck(
            samples=samples, in_c_hat=m, empty=empty,
            empty_fraction=empty / m if m else math.nan, states=states, max_psi=best_psi,
            best_inputs=best_u, worst_states=states[order], worst_psi=best_psi[order],
            margin=float(margin), method=method, alpha_rates=rates, warnings=tuple(notes),
        )


def _scalar(fn: ca.Function, x: FloatArray, u: float) -> float:
    value = float(fn(x, u))
    return -math.inf if math.isnan(value) else value


def largest_attainable_psi(
    system: DiscreteSystem,
    barrier: HighOrderCBF | Sequence[HighOrderCBF],
    region: Any,
    *,
    samples: int = 256,
    seed: int = 0,
    input_region: Any = None,
    input_samples: int = 201,
) -> float:
    """The largest ``min_i psi_r^i(x, u)`` found on sampled states of ``C_hat`` in ``region``.

    A margin above it (``Shield(margin=...)``, a robust margin) leaves every sampled state
    without a permissive input: nothing can be certified there. States are drawn uniformly
    from ``region`` and kept when in ``C_hat`` (eq. 5); inputs are a grid of
    ``input_samples`` points over the input interval (one input) or the box's corners, its
    centre and ``input_samples`` uniform samples (several). The value is a lower bound of
    the true maximum (a sampled search), cheap enough to run wherever a margin is set.

    Parameters
    ----------
    system, barrier, region, samples, seed, input_region
        As for :func:`check_barrier`.
    input_samples : int
        Inputs tried per state.

    Returns
    -------
    float
        ``-inf`` when no sample lies in ``C_hat``.

    Examples
    --------
    >>> from delayshield.systems import pendulum
    >>> from delayshield.validity import largest_attainable_psi
    >>> system = pendulum.make_system()
    >>> best = largest_attainable_psi(system, pendulum.make_barrier(system),
    ...                               ([-0.4, -4.0], [0.4, 4.0]))
    >>> 0.02 < best < 0.03
    True
    """
    with CASADI_LOCK:
        items = _checked_barriers(system, barrier)
        samples = as_nonnegative_int(samples, "samples", allow_zero=False, limit="samples")
        input_samples = as_nonnegative_int(input_samples, "input_samples", allow_zero=False,
                                           limit="grid_points")
        ulo, uhi = input_box(system, input_region)
        rng = np.random.default_rng(as_seed(seed))
        states = _c_hat_samples(system, items, region, samples, rng)
        if states.shape[0] == 0:
            return -math.inf
        if system.n_u == 1:
            cand = np.linspace(ulo[0], uhi[0], input_samples)[:, None]
        else:
            cand = np.vstack([_corners(ulo, uhi), ((ulo + uhi) / 2)[None, :],
                              rng.uniform(ulo, uhi, size=(input_samples, system.n_u))])
        m, k = states.shape[0], cand.shape[0]
        vals = _evaluate(_psi_r_min(system, items), np.repeat(states, k, axis=0),
                         np.tile(cand, (m, 1)))
        vals = vals[np.isfinite(vals)]
        return float(vals.max()) if vals.size else -math.inf


def check_margin(
    system: DiscreteSystem,
    barrier: HighOrderCBF | Sequence[HighOrderCBF],
    margin: float,
    region: Any,
    *,
    what: str = "the margin",
    stacklevel: int = 2,
    **kwargs: Any,
) -> float:
    """Warn when ``margin`` exceeds :func:`largest_attainable_psi` on ``region``; return it.

    :class:`~delayshield.errors.UnattainableMarginWarning` says that no sampled state of
    ``C_hat`` has an input with ``psi_r >= margin``: a shield with that margin certifies
    nothing there (``"raise"`` stops at once, ``"best_effort"`` runs uncertified).

    Examples
    --------
    >>> import warnings
    >>> from delayshield.systems import pendulum
    >>> from delayshield.validity import check_margin
    >>> system = pendulum.make_system()
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     warnings.simplefilter("always")
    ...     best = check_margin(system, pendulum.make_barrier(system), 0.1,
    ...                         ([-0.4, -4.0], [0.4, 4.0]))
    >>> print(caught[0].message)  # doctest: +ELLIPSIS
    the margin 0.1 exceeds the largest psi_r attainable on 256 sampled ... (0.02515): ...
    """
    with CASADI_LOCK:
        best = largest_attainable_psi(system, barrier, region, **kwargs)
        if margin > best:
            samples = kwargs.get("samples", 256)
            warnings.warn(
                f"{what} {margin:.4g} exceeds the largest psi_r attainable on {samples} sampled "
                f"states of C_hat in the region ({best:.4g}): no sampled state has a permissive "
                "input, so the shield can certify nothing there (on_infeasible='raise' stops, "
                "'best_effort' runs uncertified); shrink the margin (a smaller model error, "
                "delay or region) or relax the barrier", UnattainableMarginWarning,
                stacklevel=stacklevel)
        return best
