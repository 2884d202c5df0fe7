"""Reproduction of the paper's Section 5 (Figs. 2-4): the unicycle with a computation delay."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._tracing import as_nonnegative_int
from ..controller import SafeController
from ..simulate import Trajectory, simulate
from ..systems import unicycle

__all__ = ["Reproduction", "reproduce", "write_reproduction"]

_ZOOM = (-2.0, 2.0, -1.6, 1.6)  # inset around the unit disc


@dataclass(frozen=True, kw_only=True)
class Reproduction:
    """The two runs of the paper's example.

    Attributes
    ----------
    compensated : Trajectory
        The proposed controller (predictor + ``H`` + shield on ``xhat(t + tau)``), Figs. 2-3.
    uncompensated : Trajectory
        ``H`` and the shield on the measured state ``x(t)``, Fig. 4.
    tau, steps : int
    T, V : float
    alphas : tuple of float
    """

    compensated: Trajectory
    uncompensated: Trajectory
    tau: int
    steps: int
    T: float
    V: float
    alphas: tuple[float, ...]

    def summary(self) -> dict[str, Any]:
        """``{"compensated": RUN, "uncompensated": RUN}``.

        ``RUN`` is :meth:`~delayshield.simulate.Trajectory.summary` of that run.
        """
        return {
            "compensated": self.compensated.summary(),
            "uncompensated": self.uncompensated.summary(),
        }


def reproduce(
    steps: int = 600,
    tau: int = unicycle.DELAY,
    *,
    T: float = unicycle.T,
    V: float = 1.0,
    alphas: tuple[float, ...] = unicycle.ALPHAS,
    x0: Any = None,
) -> Reproduction:
    """Run the paper's example with and without delay compensation.

    Parameters
    ----------
    steps : int
        Number of closed-loop steps (the paper plots about 600).
    tau : int
        Computation delay (the paper uses 1).
    T, V, alphas, x0
        Model and barrier parameters; defaults are the paper's.
    """
    steps = as_nonnegative_int(steps, "steps")
    tau = as_nonnegative_int(tau, "tau")
    system = unicycle.make_system(T=T, V=V)
    barrier = unicycle.make_barrier(system, alphas)
    start = unicycle.X0 if x0 is None else np.asarray(x0, dtype=float)
    runs = {}
    for mode in ("compensated", "uncompensated"):
        controller = SafeController(system, barrier, unicycle.nominal, delay=tau, mode=mode)
        runs[mode] = simulate(system, controller, start, steps, tau)
    return Reproduction(compensated=runs["compensated"], uncompensated=runs["uncompensated"],
                        tau=tau, steps=steps, T=T, V=V, alphas=tuple(float(a) for a in alphas))


def write_reproduction(
    result: Reproduction,
    out_dir: str | Path,
    *,
    animate: bool = False,
    animate_frames: int = 150,
) -> dict[str, Path]:
    """Write the figures and ``summary.json`` of the reproduction to ``out_dir``.

    Files: ``fig2_trajectory.png``, ``fig3_theta_sh.png``, ``fig4_uncompensated.png``,
    ``summary.json``; with ``animate`` also ``reproduction.gif``, both runs animated with
    the unsafe disc and the shield's activity (at most ``animate_frames`` frames, see
    :func:`~delayshield.plotting.animate_trajectories`).

    Returns the written paths by name (the GIF under ``"animation"``).
    """
    from ..plotting import animate_trajectories, plot_shield_activity, plot_xy, save

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tag = f"tau={result.tau}, T={result.T:g}, a=({', '.join(f'{a:g}' for a in result.alphas)})"
    paths = {
        "fig2": save(plot_xy([("compensated (proposed)", result.compensated)],
                             title=f"Fig. 2: proposed safe controller, {tag}",
                             zoom=_ZOOM),
                     out / "fig2_trajectory.png"),
        "fig3": save(plot_shield_activity(result.compensated,
                                          title=f"Fig. 3: theta and SH, {tag}"),
                     out / "fig3_theta_sh.png"),
        "fig4": save(plot_xy([("uncompensated", result.uncompensated),
                              ("compensated", result.compensated)],
                             title=f"Fig. 4: without delay compensation, {tag}",
                             zoom=_ZOOM),
                     out / "fig4_uncompensated.png"),
    }
    summary_path = out / "summary.json"
    summary_path.write_text(json.dumps(result.summary(), indent=2) + "\n")
    if animate:  # after the summary: the slowest output must not cost the others
        paths["animation"] = animate_trajectories(
            {"compensated": result.compensated, "uncompensated": result.uncompensated},
            out / "reproduction.gif", unsafe_discs=((0.0, 0.0, 1.0),), heading_index=2,
            dt=result.T, max_frames=animate_frames, zoom=_ZOOM,
            title=f"unicycle, with and without delay compensation, {tag}")
    paths["summary"] = summary_path
    return paths
