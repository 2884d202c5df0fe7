"""Matplotlib figures of closed-loop runs.

Figures are built with :class:`matplotlib.figure.Figure` directly (no ``pyplot``, no global
backend switch), so plotting works headless and never opens a window. Every function
returns the figure; :func:`save` writes it where the caller asks.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from .simulate import Trajectory

__all__ = ["plot_shield_activity", "plot_xy", "save"]

Disc = tuple[float, float, float]


def plot_xy(
    trajectories: Sequence[tuple[str, Trajectory]],
    *,
    unsafe_discs: Sequence[Disc] = ((0.0, 0.0, 1.0),),
    title: str = "",
    mark_stop: bool = True,
    zoom: tuple[float, float, float, float] | None = None,
) -> Figure:
    """Paths in the ``x``-``y`` plane (state components 0 and 1) with the unsafe discs.

    Parameters
    ----------
    trajectories : sequence of (label, Trajectory)
    unsafe_discs : sequence of (cx, cy, radius)
        Drawn as dotted red circles (the paper's Fig. 2 style), interiors shaded.
    title : str
    mark_stop : bool
        Mark the last state of runs that stopped early with a cross.
    zoom : (x_min, x_max, y_min, y_max), optional
        Add an inset magnifying this region (e.g. around the obstacle).
    """
    fig = Figure(figsize=(7.5, 5.0), layout="constrained")
    ax = fig.add_subplot()
    axes = [ax]
    if zoom is not None:
        inset = ax.inset_axes((0.55, 0.5, 0.43, 0.46))
        inset.set_xlim(zoom[0], zoom[1])
        inset.set_ylim(zoom[2], zoom[3])
        inset.set_aspect("equal", adjustable="box")
        inset.tick_params(labelsize=7)
        axes.append(inset)
    for axis in axes:
        for cx, cy, radius in unsafe_discs:
            axis.add_patch(Circle((cx, cy), radius, facecolor="tab:red", alpha=0.12,
                                  edgecolor="none"))
            axis.add_patch(Circle((cx, cy), radius, fill=False, edgecolor="tab:red",
                                  linestyle=":", linewidth=1.5))
    for label, traj in trajectories:
        (line,) = ax.plot(traj.states[:, 0], traj.states[:, 1], label=label, linewidth=1.6)
        color = line.get_color()
        ax.plot(traj.states[0, 0], traj.states[0, 1], "o", color=color, markersize=4)
        for axis in axes[1:]:
            axis.plot(traj.states[:, 0], traj.states[:, 1], color=color, linewidth=1.4)
        if mark_stop and traj.stop_reason != "completed":
            for axis in axes:
                axis.plot(traj.states[-1, 0], traj.states[-1, 1], "x", color=color,
                          markersize=9, markeredgewidth=2,
                          label=f"{label}: stopped ({traj.stop_reason}) at t={traj.stop_step}"
                          if axis is ax else None)
    if zoom is not None:
        ax.indicate_inset_zoom(axes[1], edgecolor="0.4")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)
    if title:
        ax.set_title(title)
    return fig


def plot_shield_activity(
    traj: Trajectory, *, state_index: int = 2, state_label: str = "theta", title: str = ""
) -> Figure:
    """One state component and ``SH(t)`` over time (the paper's Fig. 3).

    ``SH(t) = 1`` when the candidate ``u_H(t)`` was permissive and injected, ``-1`` when
    the shield replaced it.
    """
    fig = Figure(figsize=(7.0, 3.6), layout="constrained")
    ax = fig.add_subplot()
    t = np.arange(traj.states.shape[0])
    ax.plot(t, traj.states[:, state_index], color="tab:blue", label=state_label)
    sh = np.where(traj.shield_active, -1.0, 1.0)
    ax.step(np.arange(sh.size), sh, where="post", color="tab:red", label="SH")
    ax.set_xlabel("t (steps)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title)
    return fig


def save(fig: Figure, path: str | Path, dpi: int = 150) -> Path:
    """Write ``fig`` to ``path`` (format from the suffix) and return the path."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(target, dpi=dpi)
    return target
