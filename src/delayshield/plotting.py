"""Matplotlib figures of closed-loop runs.

Figures are built with :class:`matplotlib.figure.Figure` directly (no ``pyplot``, no global
backend switch), so plotting works headless and never opens a window. Every function
returns the figure; :func:`save` writes it where the caller asks.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from .simulate import Trajectory

__all__ = ["plot_rate_curves", "plot_safety_heatmap", "plot_shield_activity", "plot_xy", "save"]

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


def _value(row: Mapping[str, Any], key: str) -> Any:
    if key in row:
        return row[key]
    return row["params"][key]


def plot_rate_curves(
    rows: Sequence[Mapping[str, Any]],
    x_key: str,
    y_key: str,
    *,
    group: str | None = None,
    title: str = "",
) -> Figure:
    """Curves of a study metric (``y_key``) against a parameter (``x_key``), one per mode.

    Keys are looked up in the row, then in its ``params``; ``group`` adds a second key to
    the curve labels (e.g. ``"margin"``).
    """
    fig = Figure(figsize=(6.5, 4.0), layout="constrained")
    ax = fig.add_subplot()
    curves: dict[str, list[tuple[float, float]]] = {}
    for r in rows:
        label = str(r["mode"]) if group is None else f"{r['mode']}, {group}={_value(r, group)}"
        curves.setdefault(label, []).append((float(_value(r, x_key)), float(_value(r, y_key))))
    for label, pts in curves.items():
        pts.sort()
        ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=label)
    ax.set_xlabel(x_key)
    ax.set_ylabel(y_key.replace("_", " "))
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    return fig


def plot_safety_heatmap(
    rollout_rows: Sequence[Mapping[str, Any]],
    *,
    tau: int,
    axes: tuple[int, int] = (1, 2),
    labels: tuple[str, str] = ("x0[1]", "x0[2]"),
    bins: int = 6,
    title: str = "",
    require_feasible: bool = False,
) -> Figure:
    """Fraction of safe rollouts over two initial-state components, one panel per mode.

    With ``require_feasible`` a rollout counts only if it was also never out of permissive
    inputs (safe *and* completed).
    """
    rows = [r for r in rollout_rows if int(r["tau"]) == tau]
    modes = sorted({str(r["mode"]) for r in rows})
    fig = Figure(figsize=(3.2 * max(len(modes), 1), 3.4), layout="constrained")
    if not rows:
        fig.add_subplot().set_title("no rollouts")
        return fig
    x0 = np.array([json.loads(r["x0"]) if isinstance(r["x0"], str) else r["x0"] for r in rows])
    a, b = x0[:, axes[0]], x0[:, axes[1]]
    edges_a = np.linspace(a.min(), a.max() + 1e-12, bins + 1)
    edges_b = np.linspace(b.min(), b.max() + 1e-12, bins + 1)
    image = None
    for k, mode in enumerate(modes):
        ax = fig.add_subplot(1, len(modes), k + 1)
        sel = np.array([str(r["mode"]) == mode for r in rows])
        safe = np.array([bool(r["safe"]) and (bool(r["feasible"]) or not require_feasible)
                         for r in rows])[sel]
        total, _, _ = np.histogram2d(a[sel], b[sel], bins=(edges_a, edges_b))
        good, _, _ = np.histogram2d(a[sel][safe], b[sel][safe], bins=(edges_a, edges_b))
        with np.errstate(invalid="ignore", divide="ignore"):
            frac = np.where(total > 0, good / total, np.nan)
        image = ax.imshow(frac.T, origin="lower", aspect="auto", vmin=0.0, vmax=1.0,
                          extent=(edges_a[0], edges_a[-1], edges_b[0], edges_b[-1]),
                          cmap="RdYlGn")
        ax.set_title(mode, fontsize=9)
        ax.set_xlabel(labels[0])
        if k == 0:
            ax.set_ylabel(labels[1])
    if image is not None:
        fig.colorbar(image, ax=fig.axes, shrink=0.8,
                     label="safe and feasible fraction" if require_feasible else "safe fraction")
    if title:
        fig.suptitle(title, fontsize=10)
    return fig
