"""Matplotlib figures of closed-loop runs.

Figures are built with :class:`matplotlib.figure.Figure` directly (no ``pyplot``, no global
backend switch), so plotting works headless and never opens a window. Every function
returns the figure; :func:`save` writes it where the caller asks. :func:`animate_trajectories`
writes an animated GIF of one or more runs (Matplotlib animation, Pillow writer).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from numbers import Integral, Real
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from matplotlib.animation import FuncAnimation, PillowWriter
from matplotlib.artist import Artist
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch
from numpy.typing import NDArray
from PIL import Image

from .errors import InvalidInputError
from .simulate import Trajectory

if TYPE_CHECKING:
    from .runtime.telemetry import Telemetry

__all__ = ["animate_trajectories", "plot_rate_curves", "plot_safety_heatmap",
           "plot_shield_activity", "plot_timeline", "plot_xy", "save"]

Disc = tuple[float, float, float]


def _zoom_inset(ax: Any, zoom: tuple[float, float, float, float],
                bounds: tuple[float, float, float, float]) -> Any:
    """An equal-aspect inset of ``ax`` at ``bounds`` showing ``zoom = (x0, x1, y0, y1)``."""
    from matplotlib.ticker import MaxNLocator

    inset = ax.inset_axes(bounds)
    inset.set_xlim(zoom[0], zoom[1])
    inset.set_ylim(zoom[2], zoom[3])
    inset.set_aspect("equal", adjustable="box")
    # tick labels on the top and right: the inset's lower edge sits just above the paths,
    # whose labels would otherwise lie on them; few ticks, so that labels never touch
    inset.tick_params(labelsize=7, labeltop=True, labelbottom=False, labelright=True,
                      labelleft=False, top=True, right=True)
    inset.xaxis.set_major_locator(MaxNLocator(5))
    inset.yaxis.set_major_locator(MaxNLocator(5))
    return inset


def plot_xy(
    trajectories: Sequence[tuple[str, Trajectory]],
    *,
    unsafe_discs: Sequence[Disc] = ((0.0, 0.0, 1.0),),
    title: str = "",
    mark_stop: bool = True,
    zoom: tuple[float, float, float, float] | None = None,
    moving_discs: Sequence[tuple[int, int, float]] = (),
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
    moving_discs : sequence of (i_cx, i_cy, radius)
        Discs that move with an exogenous signal (state components of the centre,
        ``Scenario.moving_obstacles``): the centre's path in the
        first trajectory (dashed) and the disc where that run came closest to it.
    """
    fig = Figure(figsize=(7.5, 5.0), layout="constrained")
    ax = fig.add_subplot()
    axes = [ax]
    if zoom is not None:
        axes.append(_zoom_inset(ax, zoom, (0.5, 0.56, 0.42, 0.36)))
    for axis in axes:
        for cx, cy, radius in unsafe_discs:
            axis.add_patch(Circle((cx, cy), radius, facecolor="tab:red", alpha=0.12,
                                  edgecolor="none"))
            axis.add_patch(Circle((cx, cy), radius, fill=False, edgecolor="tab:red",
                                  linestyle=":", linewidth=1.5))
    if moving_discs and trajectories:
        states = trajectories[0][1].states
        for i_cx, i_cy, radius in moving_discs:
            centre = states[:, [i_cx, i_cy]]
            ax.plot(centre[:, 0], centre[:, 1], "--", color="tab:red", linewidth=0.8,
                    alpha=0.6)
            k = int(np.argmin(np.hypot(*(states[:, :2] - centre).T)))
            ax.add_patch(Circle(tuple(centre[k]), radius, facecolor="tab:red", alpha=0.12,
                                edgecolor="tab:red", linestyle=":"))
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
    traj: Trajectory, *, state_index: int = 2, state_label: str = "theta (rad)",
    title: str = ""
) -> Figure:
    """One state component and ``SH(t)`` over time (the paper's Fig. 3).

    ``SH(t) = 1`` when the candidate ``u_H(t)`` was permissive and injected, ``-1`` when
    the shield replaced it. The state is read on the left axis (labelled
    ``state_label``), ``SH`` on the right one, whose two ticks say what the values mean.
    """
    fig = Figure(figsize=(7.0, 3.6), layout="constrained")
    ax = fig.add_subplot()
    t = np.arange(traj.states.shape[0])
    (state_line,) = ax.plot(t, traj.states[:, state_index], color="tab:blue",
                            label=state_label)
    ax.set_ylabel(state_label, color="tab:blue")
    sh_ax = ax.twinx()
    sh = np.where(traj.shield_active, -1.0, 1.0)
    (sh_line,) = sh_ax.step(np.arange(sh.size), sh, where="post", color="tab:red",
                            label="SH: +1 u_H injected, -1 replaced by the shield")
    sh_ax.set_ylim(-1.4, 1.4)
    sh_ax.set_yticks([-1.0, 1.0], ["-1\nreplaced", "+1\ninjected"], fontsize=8)
    sh_ax.set_ylabel("SH (shield)", color="tab:red")
    ax.set_xlabel("t (steps)")
    ax.grid(True, alpha=0.3)
    ax.legend(handles=[state_line, sh_line], loc="lower right", fontsize=8)
    if title:
        ax.set_title(title)
    return fig


def save(fig: Figure, path: str | Path, dpi: int = 150) -> Path:
    """Write ``fig`` to ``path`` (format from the suffix) and return the path."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(target, dpi=dpi)
    return target


_MISS_STATUSES = ("late", "unfinished", "failed")


def plot_timeline(telemetry: Telemetry, path: str | Path, *, title: str | None = None) -> Path:
    """Write the timeline of a real-time run (:class:`~delayshield.runtime.Telemetry`).

    Four stacked panels over time (seconds from the start):

    (a) the nominal's compute time per computation, at its start time, against its
        deadline ``tau_h T`` (dashed); the computations that missed their slot (late,
        failed, or still running when their slot's fast stage ran: drawn at the time they
        had run by the end) in red;
    (b) the fast stage's latency per step (microseconds, log scale) against the period:
        the duration that timed its commit (``Telemetry.fast_duration``;
        the measured one in grey when they differ: a simulated fast compute time, or paper
        mode's inline nominal); the commits refused as too late (fast-stage overruns) in
        red;
    (c) the shield's activity: steps where it modified the proposal shaded, and rows of
        marks for the steps that filtered a fallback (no fresh proposal), the fast-stage
        overruns, the slots that released a certified backup and those that held an
        uncertified value;
    (d) ``h`` (the minimum over the barriers) of the measured states, with the ``0`` line
        and the minimum marked, on a symmetric log scale (linear near 0) when ``h`` spans
        far more than its approach to the boundary.

    A computation is late when it arrives after its slot's fast stage, ``tau_h T`` after its
    start *instant*; it starts after that instant (the fast stage runs first; a worker still
    busy with another call may start it later still), so it can be late with a compute
    time under the line: a segment then shows its arrival counted from the start instant.

    Parameters
    ----------
    telemetry : Telemetry
        What :meth:`Runtime.run <delayshield.runtime.core.Runtime.run>` returned.
    path : str or Path
        Where to write the figure (format from the suffix, e.g. ``.png``).
    title : str, optional
        Default: the run's mode, clock, executor, ``tau_s``, ``tau_h`` and period.

    Returns
    -------
    Path
        ``path``.
    """
    tel = telemetry
    T = float(tel.period)
    n = tel.steps
    t_steps = np.asarray(tel.time, dtype=float)
    t_end = n * T
    fig = Figure(figsize=(8.0, 8.6), layout="constrained")
    ax_nom, ax_fast, ax_act, ax_h = fig.subplots(
        4, 1, sharex=True, gridspec_kw={"height_ratios": [1.2, 1.0, 0.8, 1.0]})

    # (a) nominal compute times
    started = np.asarray(tel.nominal_started, dtype=float)
    finished = np.asarray(tel.nominal_finished, dtype=float)
    status = np.asarray(tel.nominal_status).astype(str)
    slot_passed = np.asarray(tel.nominal_slot) - tel.tau_s < n
    ran = np.where(np.isfinite(finished), finished, t_end) - started
    miss = np.isin(status, _MISS_STATUSES) & ((status != "unfinished") | slot_passed)
    ok = ~miss & np.isfinite(finished)
    deadline = tel.tau_h * T
    ax_nom.plot(started[ok], ran[ok], ".", color="tab:blue", markersize=4,
                label=f"in time ({int(ok.sum())})")
    labels = {"late": "late (after its slot's fast stage)",
              "failed": "failed", "unfinished": "unfinished"}
    for kind, marker in (("late", "v"), ("failed", "x"), ("unfinished", "^")):
        sel = miss & (status == kind)
        if sel.any():
            ax_nom.plot(started[sel], ran[sel], marker, color="tab:red", markersize=5,
                        linestyle="none", label=f"{labels[kind]} ({int(sel.sum())})")
    # The deadline counts from the computation's start instant k T; one that started later
    # (the fast stage runs first; a busy worker may start it later still) can be late with
    # a compute time under the line: a segment up to its arrival, counted from k T.
    instant = np.asarray(tel.nominal_start_instant, dtype=float) * T
    arrival = np.where(np.isfinite(finished), finished, t_end) - instant
    waited = miss & (status == "late") & (ran < deadline) & (arrival > ran)
    if waited.any():
        ax_nom.vlines(started[waited], ran[waited], arrival[waited], color="tab:red",
                      linewidth=0.8, alpha=0.6,
                      label=f"arrival from instant k T ({int(waited.sum())} late under "
                            "the line: started after k T)")
    ax_nom.axhline(deadline, color="0.3", linestyle="--", linewidth=1.0,
                   label=f"deadline tau_h T = {deadline:g} s from k T")
    top = max(deadline, float(ran.max()) if ran.size else 0.0,
              float(arrival[waited].max()) if waited.any() else 0.0)
    ax_nom.set_ylim(0.0, 1.45 * top)  # room for the legend above the points
    ax_nom.set_ylabel("nominal compute (s)")
    ax_nom.set_title("(a) nominal computations", fontsize=9, loc="left")
    ax_nom.legend(fontsize=7, loc="upper right", ncols=2)

    # (b) fast-stage latency
    measured_us = np.maximum(np.asarray(tel.fast_latency, dtype=float), 1e-9) * 1e6
    fast_us = np.maximum(np.asarray(tel.fast_duration, dtype=float), 1e-9) * 1e6
    overrun = np.asarray(tel.fast_overrun, dtype=bool)
    simulated = not np.allclose(fast_us, measured_us)
    if simulated:  # a simulated fast compute time (or paper mode's inline nominal) timed it
        ax_fast.plot(t_steps, measured_us, color="0.6", linewidth=0.6, label="measured")
    ax_fast.plot(t_steps, fast_us, color="tab:green", linewidth=0.8,
                 label="duration (timed the commit)" if simulated else "fast stage")
    if overrun.any():
        ax_fast.plot(t_steps[overrun], fast_us[overrun], "o", color="tab:red", markersize=4,
                     label=f"overrun ({int(overrun.sum())})")
    ax_fast.axhline(T * 1e6, color="0.3", linestyle="--", linewidth=1.0,
                    label=f"period T = {T * 1e3:g} ms")
    if n:
        ax_fast.set_yscale("log")
        ax_fast.set_ylim(top=T * 1e6 * 30)  # room for the legend above the period
    ax_fast.set_ylabel("fast latency (µs)")
    ax_fast.set_title("(b) fast stage: predict, filter, backup chain", fontsize=9, loc="left")
    ax_fast.legend(fontsize=7, loc="upper right", ncols=3)

    # (c) shield activity and events
    active = np.asarray(tel.shield_active, dtype=bool)
    source = np.asarray(tel.proposal_source).astype(str)
    released = np.asarray(tel.applied_source).astype(str)
    if n:
        ax_act.fill_between(np.append(t_steps, t_end), 0, 5,
                            where=np.append(active, active[-1:]), step="post",
                            color=_SHIELD_COLOR, alpha=0.3, linewidth=0,
                            label=f"shield active ({int(active.sum())})")
    rows = (("fallback", (source != "fresh") & (source != "inline"), "tab:purple"),
            ("fast overrun", overrun, "tab:red"),
            ("backup release", released == "backup", "tab:blue"),
            ("held release", released == "held", "black"))
    for level, (name, mask, color) in enumerate(rows):
        if mask.any():
            ax_act.plot(t_steps[mask], np.full(int(mask.sum()), level + 0.5), "|",
                        color=color, markersize=7, markeredgewidth=1.2,
                        label=f"{name} ({int(mask.sum())})")
    ax_act.set_yticks([i + 0.5 for i in range(len(rows))], [r[0] for r in rows], fontsize=7)
    ax_act.set_ylim(0, len(rows) + 1)  # the top row holds the legend
    ax_act.set_title("(c) shield activity and fallbacks", fontsize=9, loc="left")
    ax_act.legend(fontsize=7, loc="upper right", ncols=3)

    # (d) h
    h = np.asarray(tel.h, dtype=float)
    ax_h.plot(np.arange(h.size) * T, h, color="tab:blue", linewidth=1.2, label="min_i h_i(x)")
    ax_h.axhline(0.0, color="tab:red", linestyle=":", linewidth=1.2)
    if h.size and np.isfinite(h).any():
        # symmetric log: h far from the boundary (hundreds) no longer flattens the part
        # that matters, its approach to 0; linear within +-linthresh of 0
        span = float(np.nanmax(np.abs(h)))
        linthresh = max(1e-3 * span, 2.0 * abs(float(np.nanmin(h))), 1e-12)
        if span > 20 * linthresh:
            ax_h.set_yscale("symlog", linthresh=linthresh)
        k_min = int(np.nanargmin(h))
        ax_h.plot(k_min * T, h[k_min], "o", color="tab:red", markersize=4,
                  label=f"min h = {h[k_min]:.3g} at t = {k_min * T:.3g} s")
        ax_h.legend(fontsize=7, loc="upper right")
    ax_h.set_ylabel("h (symlog)" if ax_h.get_yscale() == "symlog" else "h")
    ax_h.set_xlabel("time (s)")
    ax_h.set_title(f"(d) barrier, min h = {h.min():.3g}" if h.size else "(d) barrier",
                   fontsize=9, loc="left")
    for ax in (ax_nom, ax_fast, ax_act, ax_h):
        ax.grid(True, alpha=0.3)
    ax_h.set_xlim(0.0, max(t_end, T))
    fig.suptitle(title if title is not None else
                 f"{tel.mode} runtime, {tel.clock} clock, {tel.executor} executor: "
                 f"tau_s = {tel.tau_s}, tau_h = {tel.tau_h}, T = {T:g} s", fontsize=10)
    return save(fig, path, dpi=120)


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
    the curve labels (e.g. ``"margin"``). Curves that coincide stay visible: each has its
    own marker, line style and a smaller marker than the one before, so equal points show
    as nested markers. Integer parameters get integer ticks; a long title wraps.
    """
    import textwrap

    from matplotlib.ticker import MaxNLocator

    fig = Figure(figsize=(6.5, 4.0), layout="constrained")
    ax = fig.add_subplot()
    curves: dict[str, list[tuple[float, float]]] = {}
    integer_x = True
    for r in rows:
        label = str(r["mode"]) if group is None else f"{r['mode']}, {group}={_value(r, group)}"
        x = _value(r, x_key)
        integer_x &= isinstance(x, (int, np.integer)) and not isinstance(x, bool)
        curves.setdefault(label, []).append((float(x), float(_value(r, y_key))))
    markers, styles = "osD^vP*X", ("-", "--", "-.", ":")
    for i, (label, pts) in enumerate(curves.items()):
        pts.sort()
        ax.plot([p[0] for p in pts], [p[1] for p in pts], marker=markers[i % len(markers)],
                linestyle=styles[i % len(styles)], markersize=max(3.0, 10.0 - 1.5 * i),
                markerfacecolor="none" if i % 2 else None, label=label)
    if integer_x and rows:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel(x_key)
    ax.set_ylabel(y_key.replace("_", " "))
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(textwrap.fill(title, 70), fontsize=10)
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
    key: str | None = None,
) -> Figure:
    """Fraction of safe rollouts over two initial-state components, one panel per mode.

    With ``require_feasible`` a rollout counts only if it was also never out of permissive
    inputs (safe *and* feasible). With ``key`` (e.g. ``"success"``: safe, completed and
    task met) a rollout counts when its row's ``key`` is true; it overrides the other rule.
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
        safe = np.array([bool(r[key]) if key is not None else
                         bool(r["safe"]) and (bool(r["feasible"]) or not require_feasible)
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
        label = (f"{key.replace('_', ' ')} fraction" if key is not None else
                 "safe and feasible fraction" if require_feasible else "safe fraction")
        fig.colorbar(image, ax=fig.axes, shrink=0.8, label=label)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


_RUN_COLORS = ("tab:blue", "tab:green", "tab:purple", "tab:brown", "tab:olive", "tab:cyan",
               "tab:pink", "tab:gray")
_SHIELD_COLOR = "tab:orange"
_MAX_FPS = 50  # GIF delays are stored in units of 10 ms; viewers stretch 10 ms to 100 ms


def _frame_times(length: int, max_frames: int) -> NDArray[np.int_]:
    """``min(length, max_frames)`` distinct increasing time indices in ``[0, length)``.

    The first and the last time are included (a single frame shows the last time).
    """
    n = min(length, max_frames)
    if n == 1:
        return np.array([length - 1], dtype=int)
    # spacing >= 1, so the rounded indices are distinct
    return np.round(np.linspace(0.0, length - 1.0, n)).astype(int)


def _runs_to_animate(
    trajectories: Mapping[str, Trajectory] | Sequence[tuple[str, Trajectory]] | Trajectory,
) -> list[tuple[str, Trajectory]]:
    if isinstance(trajectories, Trajectory):
        runs = [("trajectory", trajectories)]
    elif isinstance(trajectories, Mapping):
        runs = [(str(label), traj) for label, traj in trajectories.items()]
    elif isinstance(trajectories, Sequence) and not isinstance(trajectories, str | bytes):
        runs = []
        for item in trajectories:
            if not (isinstance(item, tuple) and len(item) == 2):
                raise InvalidInputError(
                    f"trajectories must be (label, Trajectory) pairs, got {item!r:.60}")
            runs.append((str(item[0]), item[1]))
    else:
        raise InvalidInputError(
            "trajectories must be a Trajectory, a mapping label -> Trajectory or a sequence of "
            f"(label, Trajectory) pairs, got {type(trajectories).__name__}")
    if not runs:
        raise InvalidInputError("no trajectories to animate")
    for label, traj in runs:
        if not isinstance(traj, Trajectory):
            raise InvalidInputError(
                f"trajectory {label!r} must be a Trajectory, got {type(traj).__name__}")
        if traj.states.ndim != 2 or traj.states.shape[1] < 2:
            raise InvalidInputError(
                f"trajectory {label!r} needs states with at least 2 components (x, y), got "
                f"shape {traj.states.shape}")
    return runs


def _halo(traj: Trajectory, shown: NDArray[np.float64]) -> tuple[NDArray[np.float64],
                                                                   NDArray[np.float64]]:
    """Polyline through the path segments of the shield's windows, NaN between windows.

    Returns the points ``(m, 2)`` and the time of each point (nondecreasing), so that the
    part drawn up to time ``t`` is a prefix.
    """
    points: list[NDArray[np.float64]] = []
    times: list[NDArray[np.float64]] = []
    for a, b in traj.shield_windows():
        b = min(b, shown.shape[0] - 1)  # a diverged run shows fewer states
        points += [shown[a : b + 1], np.full((1, 2), np.nan)]
        times += [np.arange(a, b + 1, dtype=float), np.array([b + 0.5])]
    if not points:
        return np.empty((0, 2)), np.empty(0)
    return np.vstack(points), np.concatenate(times)


def _check_positive(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, Real):
        raise InvalidInputError(f"{name} must be a number, got {type(value).__name__}")
    out = float(value)
    if not (out > 0.0 and math.isfinite(out)):
        raise InvalidInputError(f"{name} must be positive and finite, got {value!r}")
    return out


def animate_trajectories(
    trajectories: Mapping[str, Trajectory] | Sequence[tuple[str, Trajectory]] | Trajectory,
    path: str | Path,
    *,
    unsafe_discs: Sequence[Disc] = ((0.0, 0.0, 1.0),),
    heading_index: int | None = None,
    dt: float | None = None,
    fps: int = 20,
    max_frames: int = 150,
    title: str = "",
    zoom: tuple[float, float, float, float] | None = None,
    dpi: int = 80,
) -> Path:
    """Write an animated GIF of closed-loop runs in the ``x``-``y`` plane.

    Each frame shows the unsafe discs (filled), every run's path so far (state components 0
    and 1) with the steps where the shield modified ``u_H(t)`` highlighted in orange, the
    robot as a marker (filled orange while the shield is active; with ``heading_index`` an
    arrow gives the heading), a time label with each run's ``h(x(t))``, and below the plane a
    timeline of the shield's activity per run with a moving cursor. Runs that end early
    (``stop_reason != "completed"``) freeze at their last finite state, drawn as a cross.

    Parameters
    ----------
    trajectories : Trajectory, mapping label -> Trajectory, or sequence of (label, Trajectory)
        The runs, drawn in the same animation with different colours and a legend.
    path : str or Path
        Output file; must end in ``.gif``. Parent folders are created.
    unsafe_discs : sequence of (cx, cy, radius)
        The unsafe set, drawn as filled red discs.
    heading_index : int, optional
        State component holding the heading angle (2 for the unicycle and the bicycle);
        ``None`` (e.g. for the double integrator, whose component 2 is ``v_x``) draws
        the position only.
    dt : float, optional
        Sampling period; when given the time label also shows ``t * dt`` in seconds.
    fps : int
        Frames per second of the GIF, from 1 to 100.
    max_frames : int
        At most this many frames (``>= 1``). The times ``0 .. K`` (``K``: steps of the
        longest run) are subsampled evenly to ``min(K + 1, max_frames)`` frames, the first
        and the last included (a single frame shows the last time).
    title : str
        Title above the plane.
    zoom : (x_min, x_max, y_min, y_max), optional
        Add an inset (lower right) magnifying this region (e.g. around the obstacle),
        animated too.
    dpi : int
        Resolution; the figure is 8 x 6 inches (640 x 480 pixels at the default 80).

    Returns
    -------
    Path
        The written file.

    Raises
    ------
    InvalidInputError
        Bad ``fps``, ``max_frames``, ``dpi``, ``dt``, ``heading_index``, ``unsafe_discs``,
        ``zoom`` or ``path``, or no trajectory.

    Notes
    -----
    A step ``t`` is highlighted when ``Trajectory.shield_active[t]`` is set, i.e. at the
    step where the controller computed the modified input (as in the paper's ``SH(t)``),
    not at the step ``t + tau`` where the plant applies it.

    The static part of the figure is rendered once; each frame redraws only the moving
    artists on it (blitting), so a 150-frame GIF takes a few seconds.

    Examples
    --------
    >>> import tempfile
    >>> from delayshield import SafeController, simulate
    >>> from delayshield.systems import unicycle
    >>> system = unicycle.make_system()
    >>> barrier = unicycle.make_barrier(system)
    >>> ctrl = SafeController(system, barrier, unicycle.nominal, delay=1)
    >>> traj = simulate(system, ctrl, unicycle.X0, steps=40, delay=1)
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     gif = animate_trajectories({"compensated": traj}, f"{folder}/run.gif",
    ...                                heading_index=2, max_frames=5)
    ...     gif.stat().st_size > 0
    True
    """
    runs = _runs_to_animate(trajectories)
    if isinstance(fps, bool) or not isinstance(fps, Integral) or not 1 <= fps <= _MAX_FPS:
        raise InvalidInputError(f"fps must be an integer from 1 to {_MAX_FPS}, got {fps!r}")
    if isinstance(max_frames, bool) or not isinstance(max_frames, Integral) or max_frames < 1:
        raise InvalidInputError(f"max_frames must be an integer >= 1, got {max_frames!r}")
    if isinstance(dpi, bool) or not isinstance(dpi, Integral) or dpi < 1:
        raise InvalidInputError(f"dpi must be an integer >= 1, got {dpi!r}")
    if dt is not None:
        dt = _check_positive(dt, "dt")
    if heading_index is not None:
        if isinstance(heading_index, bool) or not isinstance(heading_index, Integral):
            raise InvalidInputError(f"heading_index must be an integer or None, got "
                                    f"{heading_index!r}")
        for label, traj in runs:
            if not 0 <= heading_index < traj.states.shape[1]:
                raise InvalidInputError(
                    f"heading_index {heading_index} is not a state component of {label!r} "
                    f"(n_x = {traj.states.shape[1]})")
    discs: list[Disc] = []
    for disc in unsafe_discs:
        try:
            cx, cy, radius = (float(v) for v in disc)
        except (TypeError, ValueError):
            raise InvalidInputError(f"unsafe discs are (cx, cy, radius), got {disc!r}") from None
        if not (math.isfinite(cx) and math.isfinite(cy) and math.isfinite(radius)
                and radius >= 0):
            raise InvalidInputError(f"unsafe disc {disc!r} must be finite with radius >= 0")
        discs.append((cx, cy, radius))
    if zoom is not None:
        try:
            x0, x1, y0, y1 = (float(v) for v in zoom)
        except (TypeError, ValueError):
            raise InvalidInputError(f"zoom is (x_min, x_max, y_min, y_max), got {zoom!r}") from None
        if not (math.isfinite(x0 + x1 + y0 + y1) and x0 < x1 and y0 < y1):
            raise InvalidInputError(f"zoom {zoom!r} must be finite with x_min < x_max, "
                                    "y_min < y_max")
        zoom = (x0, x1, y0, y1)
    target = Path(path)
    if target.suffix.lower() != ".gif":
        raise InvalidInputError(f"path must end in .gif, got {str(path)!r}")

    # per run: the positions drawn (up to the last finite state) and that state's index
    cols = [0, 1] if heading_index is None else [0, 1, heading_index]
    shown: list[NDArray[np.float64]] = []
    last: list[int] = []
    for label, traj in runs:
        bad = np.flatnonzero(~np.all(np.isfinite(traj.states[:, cols]), axis=1))
        # a diverged run is drawn up to the state before its first non-finite one
        stop = traj.states.shape[0] - 1 if bad.size == 0 else int(bad[0]) - 1
        if stop < 0:
            raise InvalidInputError(f"trajectory {label!r} does not start at a finite state")
        last.append(stop)
        shown.append(np.asarray(traj.states[: stop + 1, :2], dtype=float))
    colors = [_RUN_COLORS[i % len(_RUN_COLORS)] for i in range(len(runs))]
    length = max(traj.states.shape[0] for _, traj in runs)
    times = _frame_times(length, int(max_frames))

    # fixed view: every run's path and every disc, padded
    lo, hi = np.vstack(shown).min(axis=0), np.vstack(shown).max(axis=0)
    for cx, cy, radius in discs:
        lo = np.minimum(lo, [cx - radius, cy - radius])
        hi = np.maximum(hi, [cx + radius, cy + radius])
    pad = 0.08 * max(float(np.max(hi - lo)), 1.0)
    lo, hi = lo - pad, hi + pad

    fig = Figure(figsize=(8.0, 6.0), dpi=dpi, layout="constrained")
    ax, ax_sh = fig.subplots(2, 1, height_ratios=(4, 1))
    planes = [ax]
    inset = None
    if zoom is not None:
        # upper right: the runs of the shipped scenarios end on or below the x-axis
        inset = _zoom_inset(ax, zoom, (0.56, 0.6, 0.42, 0.38))
        planes.append(inset)
    for plane in planes:
        for cx, cy, radius in discs:
            plane.add_patch(Circle((cx, cy), radius, facecolor="tab:red", alpha=0.25,
                                   edgecolor="tab:red", linewidth=1.2, zorder=1))
        for pts, color in zip(shown, colors, strict=True):
            plane.plot(pts[0, 0], pts[0, 1], "o", color=color, markersize=3, zorder=3)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.grid(True, alpha=0.3)
    if title:
        ax.set_title(title, fontsize=10)

    # moving artists of run k in plane p: sprites[p][k] = (halo, path, marker, arrow or None)
    halos = [_halo(traj, pts) for (_, traj), pts in zip(runs, shown, strict=True)]
    sprites: list[list[tuple[Any, Any, Any, Any]]] = []
    for plane in planes:
        row = []
        for pts, color in zip(shown, colors, strict=True):
            (halo,) = plane.plot([], [], color=_SHIELD_COLOR, linewidth=6, alpha=0.55,
                                 solid_capstyle="round", zorder=2)
            (line,) = plane.plot([], [], color=color, linewidth=1.6, zorder=3)
            (marker,) = plane.plot([], [], "o", color=color, markeredgecolor=color,
                                   markersize=9, markeredgewidth=2, zorder=5)
            arrow = None
            if heading_index is not None:
                arrow = plane.quiver([pts[0, 0]], [pts[0, 1]], [0.0], [0.0], color=color,
                                     angles="xy", scale_units="xy", scale=1.0, width=0.004,
                                     zorder=4)
            row.append((halo, line, marker, arrow))
        sprites.append(row)
    arrow_length = [0.05 * float(np.max(hi - lo))]
    if zoom is not None:
        arrow_length.append(0.08 * max(zoom[1] - zoom[0], zoom[3] - zoom[2]))
    if inset is not None:
        ax.indicate_inset_zoom(inset, edgecolor="0.4")

    handles: list[Any] = [Line2D([], [], color=c, marker="o", linewidth=1.6, label=label)
                          for (label, _), c in zip(runs, colors, strict=True)]
    handles += [Line2D([], [], color=_SHIELD_COLOR, linewidth=6, alpha=0.55,
                       label="shield modified u_H"),
                Patch(facecolor="tab:red", alpha=0.25, edgecolor="tab:red", label="unsafe set")]
    legend = ax.legend(handles=handles, loc="lower left", fontsize=8, framealpha=0.85)
    label_text = ax.text(0.015, 0.98, "", transform=ax.transAxes, va="top", ha="left",
                         fontsize=8, family="monospace", zorder=6,
                         bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "0.8"})

    # timeline of the shield's activity, first run on top
    n = len(runs)
    for i, ((_, traj), color) in enumerate(zip(runs, colors, strict=True)):
        row_y = n - 1 - i
        ax_sh.plot([0, traj.steps], [row_y, row_y], color=color, linewidth=1.2)
        windows = traj.shield_windows()
        if windows:
            ax_sh.broken_barh([(a, b - a) for a, b in windows], (row_y - 0.3, 0.6),
                              facecolors=_SHIELD_COLOR)
        if traj.stop_reason != "completed":
            ax_sh.plot([traj.steps], [row_y], "x", color=color, markersize=7,
                       markeredgewidth=2)
    cursor = ax_sh.axvline(0.0, color="black", linewidth=1.0)
    ax_sh.set_xlim(0, max(length - 1, 1))
    ax_sh.set_ylim(-0.6, n - 0.4)
    ax_sh.set_yticks(range(n), [label[:16] for label, _ in reversed(runs)], fontsize=8)
    ax_sh.set_xlabel("t (steps)")
    ax_sh.set_title("shield active (orange)", fontsize=8)
    ax_sh.grid(True, axis="x", alpha=0.3)
    width = max(len(label) for label, _ in runs)

    def draw(t: int) -> list[Any]:
        lines = [f"t = {t}" + (f"  ({t * dt:.2f} s)" if dt is not None else "")]
        for k, (label, traj) in enumerate(runs):
            i = min(t, last[k])
            pts = shown[k]
            halo_pts, halo_t = halos[k]
            m = int(np.searchsorted(halo_t, i, side="right"))
            active = i < traj.steps and bool(traj.shield_active[i])
            stopped = t >= last[k] and traj.stop_reason != "completed"
            for p, row in enumerate(sprites):
                halo, line, marker, arrow = row[k]
                halo.set_data(halo_pts[:m, 0], halo_pts[:m, 1])
                line.set_data(pts[: i + 1, 0], pts[: i + 1, 1])
                marker.set_data([pts[i, 0]], [pts[i, 1]])
                marker.set_marker("X" if stopped else "o")
                marker.set_markerfacecolor(_SHIELD_COLOR if active else colors[k])
                if arrow is not None:
                    heading = float(traj.states[i, cols[2]])
                    arrow.set_offsets([[pts[i, 0], pts[i, 1]]])
                    arrow.set_UVC([arrow_length[p] * math.cos(heading)],
                                  [arrow_length[p] * math.sin(heading)])
            state = (f"stopped at t={traj.stop_step} ({traj.stop_reason})" if stopped
                     else "shield active" if active else "")
            lines.append(f"{label:<{width}}  h={float(traj.h[i]):+.3e}  {state}".rstrip())
        label_text.set_text("\n".join(lines))
        cursor.set_xdata([t, t])
        return [a for row in sprites for run in row for a in run if a is not None]

    # Lay the figure out once (with the last frame's label), then freeze it so that frames
    # do not jitter. The view is the padded bounding box widened to the axes' shape, so
    # that an equal aspect fills the axes without the limits moving.
    # (Twice: the widened limits change the tick labels, hence the layout.)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    draw(int(times[-1]))
    for _ in range(2):
        fig.draw_without_rendering()
        box = ax.get_position()
        box_ratio = (box.height * fig.get_figheight()) / (box.width * fig.get_figwidth())
        span, centre = hi - lo, (lo + hi) / 2.0
        if span[1] / span[0] < box_ratio:
            span[1] = span[0] * box_ratio
        else:
            span[0] = span[1] / box_ratio
        ax.set_xlim(centre[0] - span[0] / 2.0, centre[0] + span[0] / 2.0)
        ax.set_ylim(centre[1] - span[1] / 2.0, centre[1] + span[1] / 2.0)
    fig.set_layout_engine("none")
    ax.set_aspect("equal", adjustable="box")

    # per frame: the main plane's moving artists, then what must stay on top of them
    moving = [a for run in sprites[0] for a in run if a is not None]
    hidden = [a for row in sprites for run in row for a in run if a is not None]
    layers: list[Any] = [*sorted(moving, key=lambda a: a.get_zorder()), _Pixels(legend)]
    if inset is not None:  # the inset's static pixels back on top, then its moving artists
        layers += [_Pixels(inset), *sorted((a for run in sprites[1] for a in run if a is not None),
                                  key=lambda a: a.get_zorder())]
    layers += [label_text, cursor]
    animation = FuncAnimation(fig, draw, frames=[int(t) for t in times], blit=False,
                              repeat=False, cache_frame_data=False)
    target.parent.mkdir(parents=True, exist_ok=True)
    writer = _BlittingPillowWriter(layers, hidden=[*hidden, label_text, cursor], fps=int(fps))
    # Matplotlib's writer still saves the frames collected so far when drawing fails or is
    # interrupted: write to a temporary name and move the file only when it is complete.
    partial = target.with_name(f".{target.stem}.partial{target.suffix}")
    try:
        animation.save(partial, writer=writer, dpi=dpi)
        os.replace(partial, target)
    finally:
        partial.unlink(missing_ok=True)
    return target


class _Pixels(NamedTuple):
    """In the layers of :class:`_BlittingPillowWriter`: the static pixels of ``artist``."""

    artist: Artist


class _BlittingPillowWriter(PillowWriter):
    """A :class:`~matplotlib.animation.PillowWriter` that renders the static part once.

    The figure is drawn once with Agg with the ``hidden`` artists made invisible; each frame
    restores that background and draws ``layers`` on it in order (blitting, as for an
    interactive animation), which is several times faster than a full ``savefig`` per frame.
    A :class:`_Pixels` in ``layers`` stands for the static pixels of its artist (its window
    extent in the background, e.g. the legend or an inset), restored at that point of the
    order.
    The figure keeps its own canvas (a non-drawing base canvas), so the ``draw_idle`` of
    :class:`FuncAnimation` between frames costs nothing. All frames share one 256-colour
    palette, that of the first frame, which shows every colour of the legend (a per-frame
    adaptive palette would cost more than the drawing); each frame is quantised as it
    arrives, so memory grows by one byte per pixel and frame.
    """

    def __init__(self, layers: Sequence[Any], *, hidden: Sequence[Any], fps: int) -> None:
        super().__init__(fps=fps)
        self._layers = list(layers)
        self._hidden = list(hidden)
        self._canvas: FigureCanvasAgg | None = None
        self._background: Any = None
        self._regions: dict[int, Any] = {}
        self._palette: Image.Image | None = None
        self._frames: list[Image.Image] = []

    def grab_frame(self, **savefig_kwargs: Any) -> None:
        if self._canvas is None:
            own = self.fig.canvas
            self._canvas = FigureCanvasAgg(self.fig)  # sets fig.canvas: put it back
            self.fig.set_canvas(own)
            for artist in self._hidden:
                artist.set_visible(False)
            self._canvas.draw()
            for artist in self._hidden:
                artist.set_visible(True)
            self._background = self._canvas.copy_from_bbox(self.fig.bbox)
            renderer = self._canvas.get_renderer()
            for k, artist in enumerate(self._layers):
                if isinstance(artist, _Pixels):
                    # the artist's own box: a tight box would add the inset's tick labels
                    # and hide the moving artists of the main plane below them
                    bbox = artist.artist.get_window_extent(renderer)
                    if bbox is not None:
                        self._regions[k] = self._canvas.copy_from_bbox(bbox)
        canvas = self._canvas
        canvas.restore_region(self._background)
        renderer = canvas.get_renderer()
        for k, artist in enumerate(self._layers):
            if isinstance(artist, _Pixels):
                if k in self._regions:
                    canvas.restore_region(self._regions[k])
            else:
                artist.draw(renderer)
        rgb = Image.fromarray(np.asarray(canvas.buffer_rgba())).convert("RGB")
        if self._palette is None:
            self._palette = rgb.quantize(colors=256, method=Image.Quantize.MEDIANCUT,
                                         dither=Image.Dither.NONE)
        self._frames.append(rgb.quantize(palette=self._palette, dither=Image.Dither.NONE))

    def finish(self) -> None:
        if not self._frames:
            return
        frames = self._frames
        frames[0].save(self.outfile, format="GIF", save_all=True, append_images=frames[1:],
                       duration=round(1000 / self.fps), loop=0)
