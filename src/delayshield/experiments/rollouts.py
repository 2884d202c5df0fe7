"""Rollouts of one sweep configuration: controller construction, disturbances, result rows.

:func:`build_controller` is the one place of the experiments layer that maps a mode name
to the construction of a controller; the sweep schema, the rollouts and the studies use it.
:data:`~delayshield.experiments.config.MODES` (the names) is defined with the schema
(:mod:`.config`) and re-exported here, so the import goes one way: ``rollouts -> config``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from ..errors import DelayShieldError, InvalidInputError
from .config import MODES, Configuration  # one direction: the schema knows no rollouts

if TYPE_CHECKING:  # pragma: no cover
    from ..controller import ShieldedController
    from ..systems import Scenario

__all__ = ["MODES", "build_controller", "disturbance", "run_rollouts"]


def build_controller(scenario: Scenario, mode: str, tau: int, *, margin: float = 0.0,
                     solver: str = "auto", on_infeasible: str = "raise",
                     backend: str = "auto",
                     trace_nominal: bool | str = "auto",
                     delay_gain: float | None = None) -> ShieldedController:
    """The controller of ``mode`` for ``scenario`` with delay ``tau``.

    Parameters
    ----------
    scenario : Scenario
        Its model, barriers and nominal controller are used.
    mode : str
        One of :data:`~delayshield.experiments.config.MODES`: ``"compensated"`` (the
        paper's) and ``"uncompensated"``
        (:class:`~delayshield.controller.SafeController`), ``"augmented"`` (the existing
        method with ``r + tau`` alphas, :class:`~delayshield.baselines.AugmentedController`,
        default alphas: the barrier's ``r`` alphas then ``tau`` copies of its last one),
        ``"augmented_identity"`` (the existing method with identity class-K functions
        ``alpha(l) = l`` on its ``tau`` delay levels, then the barrier's alphas; it
        coincides with ``"compensated"``) or ``"no_shield"``
        (:class:`~delayshield.baselines.UnshieldedController`).
    tau : int
        The controller's delay.
    margin : float
        Robust margin of the shield.
    solver : str
        Back-end of the shield's projection (:data:`delayshield.shield.SOLVER_NAMES`).
    on_infeasible : str
        The shield's policy when no permissive input exists (``"raise"`` or
        ``"best_effort"``).
    backend : str
        ``"auto"``, ``"python"`` or ``"compiled"`` (see
        :class:`~delayshield.controller.SafeController`).
    trace_nominal : bool or "auto"
        Trace the nominal controller into the compiled step (see
        :class:`~delayshield.controller.SafeController`).
    delay_gain : float, optional
        Mode ``"augmented"`` only: use ``Linear(delay_gain)`` on the ``tau`` delay levels,
        followed by the barrier's alphas (``delay_alpha`` of
        :class:`~delayshield.baselines.AugmentedController`), instead of the default
        alphas; ``1.0`` is ``"augmented_identity"``. The alphas study tunes it.

    Raises
    ------
    InvalidInputError
        For an unknown ``mode``, or ``delay_gain`` with another mode.
    """
    from ..baselines import AugmentedController, UnshieldedController
    from ..classk import Linear
    from ..controller import SafeController
    from ..shield import Shield

    if mode not in MODES:
        raise InvalidInputError(f"unknown mode {mode!r}; choose from {MODES}")
    if delay_gain is not None and mode != "augmented":
        raise InvalidInputError(f"delay_gain applies to mode 'augmented' only, not {mode!r}")
    shield = Shield(scenario.barriers, solver=solver, margin=margin,
                    on_infeasible=on_infeasible)  # type: ignore[arg-type]
    args = (scenario.system, scenario.barriers, scenario.nominal, tau)
    if mode == "no_shield":
        return UnshieldedController(*args, shield=shield)
    options: dict[str, Any] = {"shield": shield, "backend": backend,
                               "trace_nominal": trace_nominal}
    if mode == "augmented":
        return AugmentedController(*args, **options, delay_alpha=delay_gain)
    if mode == "augmented_identity":
        identity = AugmentedController(*args, **options, delay_alpha=Linear(1.0))
        identity.mode = mode
        return identity
    return SafeController(*args, mode=mode, **options)  # type: ignore[arg-type]


def disturbance(bound: float, seed: int, rollout: int,
                n_x: int) -> Callable[[int, NDArray[np.float64]], NDArray[np.float64]] | None:
    """Uniform disturbance in ``[-bound, bound]^n_x`` per step (``None`` for ``bound <= 0``).

    Seeded by ``(seed, rollout)`` only: every configuration sees the same noise pattern for
    a given initial state (scaled by its bound), so modes and margins are compared on paired
    realisations.
    """
    if bound <= 0:
        return None
    rng = np.random.default_rng([seed, rollout, 104729])

    def w(t: int, x: NDArray[np.float64]) -> NDArray[np.float64]:
        return bound * rng.uniform(-1.0, 1.0, size=n_x)

    return w


def _json_floats(values: Any) -> str:
    """``json.dumps([float(v) for v in values])`` (faster for finite values: the same text,
    since JSON writes a finite float as its ``repr``)."""
    items = [float(v) for v in values]
    if all(math.isfinite(v) for v in items):
        return "[" + ", ".join([repr(v) for v in items]) + "]"
    return json.dumps(items)


def run_rollouts(
    config: Configuration,
    x0s: Any,
    rollout_ids: Sequence[int],
    seed: int,
    vectorise: bool = True,
) -> list[dict[str, Any]]:
    """Simulate the given initial states under one configuration; one row per rollout.

    With ``vectorise`` (default) the rollouts run in lockstep through
    :func:`~delayshield.experiments.batch.simulate_batch` when the controller allows it
    (compiled backend, symbolic nominal, mode compensated/uncompensated); otherwise, and
    as the reference, one :func:`~delayshield.simulate.simulate` call per rollout. Both give
    the same rows. A top-level function (picklable) so that processes and Dask workers can
    run it.

    Parameters
    ----------
    config : Configuration
    x0s : (len(rollout_ids), n_x) array_like
        The initial states, one per rollout id.
    rollout_ids : sequence of int
        The rollouts' ids (they seed the disturbances).
    seed : int
        The sweep's seed.
    vectorise : bool
        Use the vectorised batch when possible.

    Returns
    -------
    list of dict
        One row (the keys of :data:`~delayshield.experiments.tables.ROW_FIELDS`) per rollout.
    """
    from ..simulate import simulate
    from ..systems import horizon_cost, resolve_scenario
    from .batch import batch_supported, simulate_batch

    # a user's function may leave out a keyword the sweep does not vary (SweepConfig checks)
    factory = resolve_scenario(config.scenario)
    sc = factory(**factory.supported(T=config.T, alphas=config.alphas,
                                     mismatch=config.mismatch))
    plant = sc.plant_system
    ctrl = build_controller(sc, config.mode, config.tau, margin=config.margin,
                            delay_gain=config.delay_gain)
    x0s = np.asarray(x0s, dtype=float).reshape(len(rollout_ids), -1)
    plant_delay = config.tau + config.delay_mismatch
    disturbances = [disturbance(config.disturbance, seed, int(rid), x0.size)
                    for x0, rid in zip(x0s, rollout_ids, strict=True)]

    alphas = json.dumps(list(config.alphas))

    def base_row(x0: NDArray[np.float64], rid: int) -> dict[str, Any]:
        return {
            "config_id": config.config_id, "rollout": int(rid), "mode": config.mode,
            "tau": config.tau, "alphas": alphas, "T": config.T,
            "mismatch": config.mismatch, "disturbance": config.disturbance,
            "delay_mismatch": config.delay_mismatch, "margin": config.margin,
            "delay_gain": config.delay_gain, "x0": _json_floats(x0),
        }

    def not_started(x0: NDArray[np.float64], error: str) -> dict[str, Any]:
        # no chained-permissive initial inputs, or x0 outside C_hat: the run never starts
        h0 = float(min(b.h(x0) for b in sc.barriers))
        return {"steps": 0, "stop_reason": f"not_started:{error}", "safe": h0 >= -1e-9,
                "feasible": False, "completed": False, "task_met": False, "success": False,
                "min_h": h0, "shield_active_fraction": 0.0, "projected_fraction": 0.0,
                "clipped_fraction": 0.0, "tracking_cost": float("nan"),
                "horizon_cost": float("nan"), "cost_per_step": float("nan"),
                "converge_time": None}

    def finished(states: NDArray[np.float64], h: NDArray[np.float64],
                 active: NDArray[np.bool_], clipped: NDArray[np.bool_],
                 reason: str) -> dict[str, Any]:
        safe = not bool((h < -1e-9).any())
        completed = reason == "completed"
        task = bool(sc.task_met(states)) if sc.task_met is not None else True
        total, per_step = (horizon_cost(sc.stage_cost(states), config.steps)
                           if sc.stage_cost is not None else (float("nan"), float("nan")))
        n = active.size
        # fractions as counts / n: the same floats as np.mean of the boolean arrays (exact
        # integer sums, one correctly rounded division), several times faster per row
        return {
            "steps": int(n), "stop_reason": reason, "safe": safe,
            "feasible": reason != "no_permissive_input", "completed": completed,
            "task_met": task, "success": safe and completed and task,
            "min_h": float(h.min()),
            "shield_active_fraction": np.count_nonzero(active) / n if n else 0.0,
            "projected_fraction": np.count_nonzero(active & ~clipped) / n if n else 0.0,
            "clipped_fraction": np.count_nonzero(clipped) / n if n else 0.0,
            "tracking_cost": sc.tracking_cost(states) if sc.tracking_cost else float("nan"),
            "horizon_cost": total, "cost_per_step": per_step,
            "converge_time": sc.converged_at(states) if sc.converged_at else None,
        }

    rows = []
    if vectorise and batch_supported(ctrl):
        out = simulate_batch(plant, ctrl, x0s, config.steps, plant_delay, disturbances)
        for k, (x0, rid) in enumerate(zip(x0s, rollout_ids, strict=True)):
            row = base_row(x0, rid)
            if not out.started[k]:
                row.update(not_started(x0, out.errors[k] or "DelayShieldError"))
            else:
                row.update(finished(out.states[k], out.h[k], out.shield_active[k],
                                    out.clipped[k], out.stop_reason[k]))
            rows.append(row)
        return rows
    for k, (x0, rid) in enumerate(zip(x0s, rollout_ids, strict=True)):
        row = base_row(x0, rid)
        try:
            traj = simulate(plant, ctrl, x0, config.steps, plant_delay,
                            disturbance=disturbances[k], on_unsafe_start="stop")
        except DelayShieldError as exc:  # Step 2 found no chained-permissive inputs
            row.update(not_started(x0, type(exc).__name__))
            rows.append(row)
            continue
        if traj.stop_reason == "unsafe_initial_state":  # as the batch names it
            row.update(not_started(x0, "UnsafeInitialStateError"))
            rows.append(row)
            continue
        row.update(finished(traj.states, traj.h, traj.shield_active, traj.clipped,
                            traj.stop_reason))
        rows.append(row)
    return rows
