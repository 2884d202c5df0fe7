"""Closed-loop runs of a ready-made scenario (``delayshield run NAME``)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .._tracing import as_nonnegative_int
from ..controller import SafeController
from ..errors import InvalidInputError
from ..shield import Shield
from ..simulate import Trajectory, simulate
from ..systems import SCENARIOS, Scenario

__all__ = ["ScenarioRun", "run_scenario", "write_scenario_run"]

# the unicycle's path runs far past its disc: the animation magnifies the disc in an inset
_UNICYCLE_ZOOM = (-2.0, 2.0, -1.6, 1.6)


@dataclass(frozen=True, kw_only=True)
class ScenarioRun:
    """The compensated and uncompensated runs of one scenario."""

    scenario: Scenario
    tau: int
    compensated: Trajectory
    uncompensated: Trajectory

    def summary(self) -> dict[str, Any]:
        """``{"compensated": RUN, "uncompensated": RUN}`` as for the reproduction."""
        return {"compensated": self.compensated.summary(),
                "uncompensated": self.uncompensated.summary()}


def run_scenario(
    name: str | Scenario,
    tau: int,
    *,
    steps: int | None = None,
    solver: str = "auto",
    margin: float = 0.0,
) -> ScenarioRun:
    """Simulate a scenario with the proposed controller and without delay compensation.

    Parameters
    ----------
    name : str or Scenario
        A key of :data:`delayshield.systems.SCENARIOS` or a scenario object.
    tau : int
        Computation delay (plant and controller).
    steps : int, optional
        Defaults to the scenario's own.
    solver, margin
        Passed to :class:`~delayshield.Shield`.
    """
    if isinstance(name, str):
        if name not in SCENARIOS:
            raise InvalidInputError(f"unknown scenario {name!r}; choose from {sorted(SCENARIOS)}")
        scenario = SCENARIOS[name]()
    else:
        scenario = name
    tau = as_nonnegative_int(tau, "tau")
    n = scenario.steps if steps is None else as_nonnegative_int(steps, "steps")
    runs = {}
    for mode in ("compensated", "uncompensated"):
        shield = Shield(scenario.barriers, solver=solver, margin=margin)
        controller = SafeController(scenario.system, scenario.barriers, scenario.nominal,
                                    delay=tau, mode=mode, shield=shield)
        runs[mode] = simulate(scenario.system, controller, scenario.x0, n, tau)
    return ScenarioRun(scenario=scenario, tau=tau, compensated=runs["compensated"],
                       uncompensated=runs["uncompensated"])


def write_scenario_run(
    result: ScenarioRun,
    out_dir: str | Path,
    *,
    animate: bool = False,
    animate_frames: int = 150,
) -> dict[str, Path]:
    """Write ``trajectory.png``, ``shield_activity.png`` and ``summary.json``.

    With ``animate`` also ``trajectory.gif``: both runs animated with the obstacles and the
    shield's activity (at most ``animate_frames`` frames, see
    :func:`~delayshield.plotting.animate_trajectories`; a heading arrow for the unicycle and
    the bicycle, whose state component 2 is the heading; for the unicycle an inset
    magnifies its disc).

    Returns the written paths by name (the GIF under ``"animation"``).
    """
    from ..plotting import animate_trajectories, plot_shield_activity, plot_xy, save

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sc = result.scenario
    paths = {
        "trajectory": save(
            plot_xy([("compensated (proposed)", result.compensated),
                     ("uncompensated", result.uncompensated)],
                    unsafe_discs=sc.obstacles,
                    title=f"{sc.name}: tau={result.tau}"),
            out / "trajectory.png"),
        "shield": save(plot_shield_activity(result.compensated, state_index=2,
                                            state_label="heading" if sc.name != "double_integrator"
                                            else "v_x",
                                            title=f"{sc.name}: shield activity, tau={result.tau}"),
                       out / "shield_activity.png"),
    }
    path = out / "summary.json"
    path.write_text(json.dumps(result.summary(), indent=2) + "\n")
    if animate:  # after the summary: the slowest output must not cost the others
        paths["animation"] = animate_trajectories(
            {"compensated": result.compensated, "uncompensated": result.uncompensated},
            out / "trajectory.gif", unsafe_discs=sc.obstacles,
            heading_index=2 if sc.name in ("unicycle", "bicycle") else None,
            dt=sc.T, max_frames=animate_frames, title=f"{sc.name}: tau={result.tau}",
            zoom=_UNICYCLE_ZOOM if sc.name == "unicycle" else None)
    paths["summary"] = path
    return paths
