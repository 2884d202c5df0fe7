"""Closed-loop runs with and without delay compensation.

* :func:`run_scenario` / :func:`write_scenario_run`: a ready-made scenario of
  :data:`delayshield.systems.SCENARIOS` or your own (``delayshield run SCENARIO``);
* :func:`reproduce` / :func:`write_reproduction`: the paper's Section 5 (Figs. 2-4), the
  unicycle with a computation delay (``delayshield reproduce``).

Both run the same pair of closed loops (:func:`run_pair`): the proposed controller
(``"compensated"``: predictor, nominal controller and shield on ``xhat(t + tau)``) and
``"uncompensated"`` (nominal controller and shield on the measured state).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._tracing import as_nonnegative_int
from ..limits import check_size
from ..simulate import Trajectory, simulate
from ..systems import Scenario, resolve_scenario, unicycle
from .rollouts import build_controller

__all__ = ["Reproduction", "ScenarioRun", "reproduce", "run_pair", "run_scenario",
           "write_reproduction", "write_scenario_run"]


def _check_sizes(steps: int, tau: int) -> None:
    check_size("steps", steps, what="steps",
               estimate=f"about {max(steps / 20_000, 1.0):.0f} s per run at ~2e4 steps/s")
    check_size("delay", tau, what="tau")


def run_pair(scenario: Scenario, tau: int, steps: int, *, solver: str = "auto",
             margin: float = 0.0) -> tuple[Trajectory, Trajectory]:
    """The ``(compensated, uncompensated)`` closed loops of ``scenario`` on its model.

    Parameters
    ----------
    scenario : Scenario
    tau : int
        Computation delay (plant and controller).
    steps : int
    solver, margin
        Passed to :class:`~delayshield.Shield`.

    Raises
    ------
    SizeLimitError
        For ``steps`` or ``tau`` above the limits of :mod:`delayshield.limits`.
    Exception
        What stopped a run (see :func:`~delayshield.simulate.simulate`), with the runs so
        far attached as ``runs`` (``{"compensated": Trajectory, ...}``, the stopped one up
        to its last step) and the mode that stopped as ``mode``.
    """
    tau = as_nonnegative_int(tau, "tau")
    steps = as_nonnegative_int(steps, "steps")
    _check_sizes(steps, tau)
    runs: dict[str, Trajectory | None] = {}
    for mode in ("compensated", "uncompensated"):
        controller = build_controller(scenario, mode, tau, solver=solver, margin=margin)
        try:
            runs[mode] = simulate(scenario.system, controller, scenario.x0, steps, tau)
        except BaseException as exc:  # the runs so far go with it (the CLI writes them)
            runs[mode] = getattr(exc, "trajectory", None)
            try:
                exc.runs, exc.mode = runs, mode  # type: ignore[attr-defined]
            except AttributeError:  # pragma: no cover - an exception without a __dict__
                pass
            raise
    comp, unc = runs["compensated"], runs["uncompensated"]
    assert comp is not None and unc is not None
    return comp, unc


@dataclass(frozen=True, kw_only=True)
class _Pair:
    compensated: Trajectory
    uncompensated: Trajectory
    tau: int

    def summary(self) -> dict[str, Any]:
        """``{"compensated": RUN, "uncompensated": RUN}``.

        ``RUN`` is :meth:`~delayshield.simulate.Trajectory.summary` of that run.
        """
        return {"compensated": self.compensated.summary(),
                "uncompensated": self.uncompensated.summary()}


@dataclass(frozen=True, kw_only=True)
class ScenarioRun(_Pair):
    """The compensated and uncompensated runs of one scenario.

    Attributes
    ----------
    scenario : Scenario
    tau : int
    compensated, uncompensated : Trajectory
    """

    scenario: Scenario


@dataclass(frozen=True, kw_only=True)
class Reproduction(_Pair):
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
    scenario : Scenario or None
        The paper's example as a scenario (its drawing hints serve the figures).
    """

    steps: int
    T: float
    V: float
    alphas: tuple[float, ...]
    scenario: Scenario | None = None


# ------------------------------------------------------------------------------ scenarios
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
        A scenario spec (a key of :data:`delayshield.systems.SCENARIOS`,
        ``"MODULE:FUNCTION"`` or ``"FILE.py:FUNCTION"``, see
        :func:`~delayshield.systems.resolve_scenario`; the function is called without
        arguments) or a scenario object.
    tau : int
        Computation delay (plant and controller).
    steps : int, optional
        Defaults to the scenario's own.
    solver, margin
        Passed to :class:`~delayshield.Shield`.

    Raises
    ------
    InvalidInputError
        For a bad ``tau``/``steps``, or a spec that cannot be resolved
        (:class:`~delayshield.systems.ScenarioSpecError`, a subclass).
    ScenarioFileNotFoundError
        For a ``FILE.py:FUNCTION`` whose file does not exist.
    SizeLimitError
        For ``steps`` or ``tau`` above the limits of :mod:`delayshield.limits`.
    """
    if isinstance(name, str):
        scenario = resolve_scenario(name)()
    else:
        scenario = name
    tau = as_nonnegative_int(tau, "tau")
    n = scenario.steps if steps is None else as_nonnegative_int(steps, "steps")
    comp, unc = run_pair(scenario, tau, n, solver=solver, margin=margin)
    return ScenarioRun(scenario=scenario, tau=tau, compensated=comp, uncompensated=unc)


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
    :func:`~delayshield.plotting.animate_trajectories`). The scenario's drawing hints decide
    the heading arrow (``heading_index``), the inset (``zoom``) and the state shown above
    the shield's activity (``activity_index``, ``activity_label``).

    Returns the written paths by name (the GIF under ``"animation"``).
    """
    from ..plotting import plot_shield_activity, plot_xy, save

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sc = result.scenario
    paths = {
        "trajectory": save(
            plot_xy([("compensated (proposed)", result.compensated),
                     ("uncompensated", result.uncompensated)],
                    unsafe_discs=sc.obstacles, moving_discs=sc.moving_obstacles,
                    title=f"{sc.name}: tau={result.tau}"),
            out / "trajectory.png"),
        "shield": save(plot_shield_activity(result.compensated, state_index=sc.activity_index,
                                            state_label=sc.activity_label,
                                            title=f"{sc.name}: shield activity, tau={result.tau}"),
                       out / "shield_activity.png"),
    }
    return _finish(result, paths, out, "trajectory.gif", sc, animate, animate_frames,
                   title=f"{sc.name}: tau={result.tau}")


def _finish(result: _Pair, paths: dict[str, Path], out: Path, gif: str, sc: Scenario,
            animate: bool, frames: int, *, title: str) -> dict[str, Path]:
    """Write ``summary.json``, then (the slowest output last) the optional animation."""
    from ..plotting import animate_trajectories

    summary_path = out / "summary.json"
    summary_path.write_text(json.dumps(result.summary(), indent=2) + "\n")
    if animate:
        paths["animation"] = animate_trajectories(
            {"compensated": result.compensated, "uncompensated": result.uncompensated},
            out / gif, unsafe_discs=sc.obstacles, heading_index=sc.heading_index, dt=sc.T,
            max_frames=frames, zoom=sc.zoom, title=title)
    paths["summary"] = summary_path
    return paths


# ------------------------------------------------------------------------------ the paper
def _paper_scenario(T: float, V: float, alphas: tuple[float, ...], x0: Any) -> Scenario:
    system = unicycle.make_system(T=T, V=V)
    start = unicycle.X0 if x0 is None else np.asarray(x0, dtype=float)
    return dataclasses.replace(unicycle.make_scenario(T=T, alphas=alphas), system=system,
                               barriers=(unicycle.make_barrier(system, alphas),),
                               x0=np.array(start, dtype=float))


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

    Raises
    ------
    SizeLimitError
        For ``steps`` or ``tau`` above the limits of :mod:`delayshield.limits`.
    """
    steps = as_nonnegative_int(steps, "steps")
    tau = as_nonnegative_int(tau, "tau")
    _check_sizes(steps, tau)
    scenario = _paper_scenario(T, V, tuple(alphas), x0)
    comp, unc = run_pair(scenario, tau, steps)
    return Reproduction(compensated=comp, uncompensated=unc, tau=tau, steps=steps, T=T, V=V,
                        alphas=tuple(float(a) for a in alphas), scenario=scenario)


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
    from ..plotting import plot_shield_activity, plot_xy, save

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sc = result.scenario or _paper_scenario(result.T, result.V, result.alphas, None)
    tag = f"tau={result.tau}, T={result.T:g}, a=({', '.join(f'{a:g}' for a in result.alphas)})"
    paths = {
        "fig2": save(plot_xy([("compensated (proposed)", result.compensated)],
                             title=f"Fig. 2: proposed safe controller, {tag}",
                             zoom=sc.zoom),
                     out / "fig2_trajectory.png"),
        "fig3": save(plot_shield_activity(result.compensated,
                                          title=f"Fig. 3: heading theta and shield flag SH, {tag}"),
                     out / "fig3_theta_sh.png"),
        "fig4": save(plot_xy([("uncompensated", result.uncompensated),
                              ("compensated", result.compensated)],
                             title=f"Fig. 4: without delay compensation, {tag}",
                             zoom=sc.zoom),
                     out / "fig4_uncompensated.png"),
    }
    return _finish(result, paths, out, "reproduction.gif", sc, animate, animate_frames,
                   title=f"unicycle, with and without delay compensation, {tag}")
