"""A ready-to-run closed-loop setting: model, barriers, nominal controller, start state."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..barrier import HighOrderCBF
from ..classk import ClassKFunction
from ..system import DiscreteSystem

__all__ = ["Scenario", "alpha_gain", "disc_barrier", "disc_barriers", "horizon_cost", "settle_time"]


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """Everything ``delayshield run NAME`` needs.

    Attributes
    ----------
    name : str
    system : DiscreteSystem
    barriers : tuple of HighOrderCBF
        Enforced together by one shield.
    nominal : callable
        ``H(x) -> u``; written with numpy functions so it can also be traced.
    x0 : (n_x,) ndarray
    obstacles : tuple of (cx, cy, radius)
        Unsafe discs in the position plane (state components 0 and 1), for figures.
    moving_obstacles : tuple of (i_cx, i_cy, radius)
        Discs that move with an exogenous signal: the state components of each centre
        (in ``z = [x, p]``) and the radius, for figures.
    steps : int
        Default number of closed-loop steps.
    plant : DiscreteSystem or None
        The simulated plant when it differs from the controller's model (model mismatch);
        ``None`` means the model itself.
    tracking_cost : callable
        ``cost(states) -> float``, the scenario's performance measure of a run (the sum of
        ``stage_cost`` over the states of the run; runs of different lengths are not
        comparable by it, see ``stage_cost``).
    stage_cost : callable or None
        ``stage_cost(states) -> (k+1,) ndarray``, the cost of each state; the studies'
        ``cost_per_step`` charges a run that stopped early for the rest of the horizon with
        it (see :func:`horizon_cost`).
    task_met : callable or None
        ``task_met(states) -> bool``: the run did what the nominal controller is for
        (unicycle: past the obstacle and back on the x-axis; bicycle, double integrator:
        at the goal) at its last state. A study counts a rollout as a *success* only when
        it is safe, ran the full horizon and met its task; ``None``: no task (success is
        then safe and completed).
    converged_at : callable
        ``converged_at(states) -> int or None``: first step after which the run stays at
        its target.
    T : float or None
        The sampling period the scenario was built with.
    alphas : tuple of float or None
        The gains of the barriers' linear alphas.

    The drawing hints (read by ``delayshield run`` and the figures; no code branches on a
    scenario's name):

    heading_index : int or None
        The state component that is the heading (a direction arrow in animations), or
        ``None`` when there is none.
    zoom : (x_min, x_max, y_min, y_max) or None
        A region of the position plane that animations magnify in an inset.
    activity_index : int
        The state component plotted above the shield's activity (``shield_activity.png``).
    activity_label : str
        Its label.
    make_mpc : callable or None
        ``make_mpc(horizon) -> H``: an obstacle-unaware model-predictive nominal controller
        for this scenario (picklable, IPOPT; :mod:`delayshield.systems.mpc`), the slow
        nominal of ``delayshield realtime NAME --nominal mpc``; ``None``: none.
    """

    name: str
    system: DiscreteSystem
    barriers: tuple[HighOrderCBF, ...]
    nominal: Callable[[NDArray[np.float64]], NDArray[np.float64]]
    x0: NDArray[np.float64]
    obstacles: tuple[tuple[float, float, float], ...]
    steps: int
    plant: DiscreteSystem | None = None
    T: float | None = None
    alphas: tuple[float, ...] | None = None
    tracking_cost: Callable[[NDArray[np.float64]], float] | None = None
    converged_at: Callable[[NDArray[np.float64]], int | None] | None = None
    stage_cost: Callable[[NDArray[np.float64]], NDArray[np.float64]] | None = None
    task_met: Callable[[NDArray[np.float64]], bool] | None = None
    heading_index: int | None = None
    zoom: tuple[float, float, float, float] | None = None
    activity_index: int = 0
    activity_label: str = "x_0"
    make_mpc: Callable[[int], Callable[[NDArray[np.float64]], NDArray[np.float64]]] | None = None
    moving_obstacles: tuple[tuple[int, int, float], ...] = ()

    @property
    def plant_system(self) -> DiscreteSystem:
        """The plant to simulate (``plant`` or, without mismatch, ``system``)."""
        return self.plant if self.plant is not None else self.system


def horizon_cost(stage: NDArray[np.float64], horizon: int) -> tuple[float, float]:
    """The cost of a run over the full horizon, and per step: ``(total, total / (horizon + 1))``.

    ``stage`` holds the cost of each state ``x(0..k)`` of a run of ``k`` steps out of
    ``horizon``. A run that stopped early (no permissive input, divergence) is charged for
    each of its ``horizon - k`` missing steps the *largest* stage cost it reached (its worst
    finite state), so that stopping can never look cheaper than running on: with the
    plain sum, a run that stops after a few steps has a small cost only because it is
    short. A non-finite stage cost (a diverged state) counts as a missing step too, and is
    left out of the maximum. A run with no finite stage cost has cost NaN.

    Examples
    --------
    >>> horizon_cost(np.array([4.0, 1.0, 2.0]), horizon=2)   # completed: plain sum
    (7.0, 2.3333333333333335)
    >>> horizon_cost(np.array([4.0, 1.0]), horizon=3)        # stopped after 1 of 3 steps
    (13.0, 3.25)
    """
    stage = np.asarray(stage, dtype=float).reshape(-1)
    finite = stage[np.isfinite(stage)]
    if finite.size == 0:
        return float("nan"), float("nan")
    missing = max(horizon + 1 - finite.size, 0)
    total = float(np.sum(finite) + missing * np.max(finite))
    return total, total / (horizon + 1)


def settle_time(error: NDArray[np.float64], tol: float) -> int | None:
    """First index from which ``|error| <= tol`` holds to the end (``None`` if never)."""
    bad = np.flatnonzero(np.abs(error) > tol)
    if bad.size == 0:
        return 0
    first = int(bad[-1]) + 1
    return first if first < error.shape[0] else None


def disc_barrier(
    system: DiscreteSystem, cx: float, cy: float, radius: float, alphas: tuple[float, ...]
) -> HighOrderCBF:
    """``h = (p_x - cx)^2 + (p_y - cy)^2 - radius^2`` on state components 0 and 1."""

    def h(s: Any) -> Any:
        return (s[0] - cx) ** 2 + (s[1] - cy) ** 2 - radius**2

    return HighOrderCBF(system, h, alphas, name=f"disc({cx:g}, {cy:g}, r={radius:g})")


def disc_barriers(
    system: DiscreteSystem,
    obstacles: tuple[tuple[float, float, float], ...],
    alphas: tuple[float, ...],
) -> tuple[HighOrderCBF, ...]:
    """One :func:`disc_barrier` per ``(cx, cy, radius)``."""
    return tuple(disc_barrier(system, cx, cy, r, alphas) for cx, cy, r in obstacles)


def alpha_gain(alpha: float | ClassKFunction) -> float:
    """The slope at zero of an alpha given as a gain or a ``Linear``/``Tanh`` function
    (what :attr:`Scenario.alphas` records); NaN for a custom function."""
    if isinstance(alpha, ClassKFunction):
        return float(getattr(alpha, "a", float("nan")))
    return float(alpha)
