"""A ready-to-run closed-loop setting: model, barriers, nominal controller, start state."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..barrier import HighOrderCBF
from ..system import DiscreteSystem

__all__ = ["Scenario", "disc_barrier", "disc_barriers", "settle_time"]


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
    steps : int
        Default number of closed-loop steps.
    plant : DiscreteSystem or None
        The simulated plant when it differs from the controller's model (model mismatch);
        ``None`` means the model itself.
    tracking_cost : callable
        ``cost(states) -> float``, the scenario's performance measure of a run.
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
    heading_index: int | None = None
    zoom: tuple[float, float, float, float] | None = None
    activity_index: int = 0
    activity_label: str = "x_0"

    @property
    def plant_system(self) -> DiscreteSystem:
        """The plant to simulate (``plant`` or, without mismatch, ``system``)."""
        return self.plant if self.plant is not None else self.system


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
