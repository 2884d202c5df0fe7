"""A ready-to-run closed-loop setting: model, barriers, nominal controller, start state."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..barrier import HighOrderCBF
from ..system import DiscreteSystem

__all__ = ["Scenario", "disc_barrier", "disc_barriers"]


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
    """

    name: str
    system: DiscreteSystem
    barriers: tuple[HighOrderCBF, ...]
    nominal: Callable[[NDArray[np.float64]], NDArray[np.float64]]
    x0: NDArray[np.float64]
    obstacles: tuple[tuple[float, float, float], ...]
    steps: int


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
