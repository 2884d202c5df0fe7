"""The shipped studies: ``delay``, ``alphas``, ``robustness``, ``mismatch`` and ``jitter``
(``delayshield study NAME``).

Each study runs one or more sweeps (:mod:`delayshield.experiments.sweep`; ``jitter`` runs
its own loops in this process, see :func:`jitter_study`) and writes
``study.json`` (``{"study": NAME, "rows": [ROW, ...]}``, one ROW per configuration with
``mode``, ``tau``, ``params``, ``rollouts``, ``safety_rate``, ``feasibility_rate``,
``completion_rate``, ``success_rate``, ``shield_active_fraction``, ``projected_fraction``,
``clipped_fraction``, ``min_h``, ``tracking_cost``, ``horizon_cost``, ``cost_per_step``; see
:mod:`~delayshield.experiments.tables` for their definitions), ``study.md`` (the same as a
table) and its figures, all in the output folder; the sweeps' raw rows stay in sub-folders
so that an interrupted study resumes.

The figures and heat maps show the *success* rate (safe, ran the full horizon and met the
scenario's task), not the safety rate: a run that stops or never reaches the obstacle is
safe without doing its job.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..baselines import AugmentedController
from ..errors import InvalidInputError
from .config import SweepConfig
from .executors import output_lock
from .sweep import run_sweep
from .tables import markdown_table, strict_json

__all__ = ["MARGIN_RULES", "MISMATCH_CASES", "SCENARIO_REFUSALS", "SCENARIO_STUDIES", "STUDIES",
           "STUDY_OPTIONS", "StudyResult",
           "case_margins", "feasible_region_fraction", "jitter_compute_time", "jitter_study",
           "mismatch_study", "on_arrival_rollout", "run_study", "scenario_refusal",
           "worst_case_rollout"]

ROW_KEYS = ("mode", "tau", "params", "rollouts", "safety_rate", "feasibility_rate",
            "completion_rate", "success_rate", "shield_active_fraction", "projected_fraction",
            "clipped_fraction", "min_h", "tracking_cost", "horizon_cost", "cost_per_step")

# Initial states left of the obstacle (x, y, theta), as in the paper's example.
_LOW, _HIGH = [-6.0, -1.0, -0.5], [-3.0, 1.0, 0.5]


@dataclass(frozen=True, kw_only=True)
class StudyResult:
    """A finished study: its rows and the files written."""

    name: str
    rows: list[dict[str, Any]]
    files: dict[str, Path]


def _scenario_options(opts: dict[str, Any], steps: int) -> dict[str, Any]:
    """The sweep keywords of a study's scenario: the unicycle of the paper (``steps`` and
    its initial-state box), or ``opts["scenario"]`` with its own steps and the box
    ``opts["low"]..opts["high"]`` (default: its ``x0``)."""
    if opts.get("scenario") is None:
        return {"scenario": "unicycle", "steps": steps, "low": tuple(_LOW),
                "high": tuple(_HIGH)}
    return {"scenario": opts["scenario"], "steps": None,
            "low": tuple(opts["low"]) if opts.get("low") is not None else None,
            "high": tuple(opts["high"]) if opts.get("high") is not None else None}


def _title(cfg: SweepConfig) -> str:
    return "" if cfg.scenario == "unicycle" else f" ({cfg.scenario.rsplit('/', 1)[-1]})"


def _row(aggregate: dict[str, Any], **extra_params: Any) -> dict[str, Any]:
    row = {k: aggregate[k] for k in ROW_KEYS}
    row["params"] = {**aggregate["params"], **extra_params}
    return row


def _sweep(cfg: SweepConfig, out: Path, opts: dict[str, Any]) -> Any:
    folder = out / "sweeps" / cfg.name
    resume = opts.get("resume", False) or (folder / "rollouts.csv").exists()
    return run_sweep(cfg, folder, resume=resume, workers=opts.get("workers"),
                     scheduler=opts.get("scheduler"), progress=opts.get("progress", False))


def _curve(rows: Sequence[dict[str, Any]], x_key: str, y_key: str, *, path: Path,
           **options: Any) -> Path:
    """Save one :func:`~delayshield.plotting.plot_rate_curves` figure to ``path``."""
    from ..plotting import plot_rate_curves, save

    return save(plot_rate_curves(rows, x_key, y_key, **options), path)


def _finish(name: str, rows: list[dict[str, Any]], out: Path, figures: dict[str, Path], *,
            table: Callable[[Sequence[dict[str, Any]]], str] = markdown_table) -> StudyResult:
    study = {"study": name, "rows": rows}
    (out / "study.json").write_text(json.dumps(strict_json(study), indent=2) + "\n")
    (out / "study.md").write_text(f"# Study `{name}`\n\n" + table(rows))
    return StudyResult(name=name, rows=rows,
                       files={"json": out / "study.json", "md": out / "study.md", **figures})


# ------------------------------------------------------------------------------ delay
DELAY_TAUS = tuple(range(9))
"""The delay study's grid, ``tau = 0..8``."""
DELAY_MODES = ("compensated", "uncompensated", "augmented", "augmented_identity", "no_shield")


def delay_study(out: Path, rollouts: int | None, opts: dict[str, Any]) -> StudyResult:
    """Unicycle, tau = 0..8: compensated, uncompensated, both augmented variants, no_shield."""
    from ..plotting import plot_safety_heatmap, save

    cfg = SweepConfig(name="delay", rollouts=rollouts or 200, seed=0, mode=DELAY_MODES,
                      tau=tuple(opts.get("taus", DELAY_TAUS)), **_scenario_options(opts, 600))
    res = _sweep(cfg, out, opts)
    rows = [_row(a) for a in res.aggregates]
    tag = _title(cfg)
    figures = {
        "success": _curve(rows, "tau", "success_rate",
            title=f"delay study{tag}: success rate (safe, completed, task met) vs tau",
            path=out / "success_vs_tau.png"),
        "safety": _curve(rows, "tau", "safety_rate",
            title=f"delay study{tag}: safety rate vs tau (includes runs that stop or never "
                  "reach the obstacle)",
            path=out / "safety_vs_tau.png"),
        "completion": _curve(rows, "tau", "completion_rate",
            title=f"delay study{tag}: completion rate vs tau",
            path=out / "completion_vs_tau.png"),
    }
    axes: tuple[int, int] | None = (1, 2)
    labels = ("y(0)", "theta(0)")
    if cfg.scenario != "unicycle":  # the two widest sides of the initial-state box, if any
        widths = (np.asarray(cfg.high, dtype=float) - np.asarray(cfg.low, dtype=float)
                  if cfg.low is not None and cfg.high is not None else np.zeros(0))
        wide = sorted(int(i) for i in np.argsort(-widths, kind="stable")[:2] if widths[i] > 0)
        axes = (wide[0], wide[1]) if len(wide) == 2 else None
        labels = (f"x{wide[0]}(0)", f"x{wide[1]}(0)") if axes is not None else labels
    if axes is not None:
        figures["heatmap"] = save(
            plot_safety_heatmap(res.rows, tau=max(cfg.tau), axes=axes, labels=labels,
                                key="success", title=f"delay study{tag}: success fraction "
                                                     f"over x(0), tau={max(cfg.tau)}"),
            out / "success_heatmap.png")
    return _finish("delay", rows, out, figures)


# ------------------------------------------------------------------------------ alphas
def _relative_degree(spec: str) -> int:
    """The relative degree of a scenario's (first) barrier: how many alphas it takes."""
    from ..systems import resolve_scenario

    return int(resolve_scenario(spec)().barriers[0].relative_degree)


def feasible_region_fraction(
    mode: str, alpha: float, tau: int, samples: int = 400, seed: int = 0,
    delay_gain: float | None = None, *, scenario: str | None = None,
    low: Sequence[float] | None = None, high: Sequence[float] | None = None,
) -> float:
    """Fraction of sampled augmented states where the method has a permissive input.

    States ``x_tau = [x, v_1..v_tau]`` are drawn uniformly: for the unicycle (default)
    position in ``[-2.5, 2.5]^2``, heading in ``[-pi, pi]``, inputs in ``[-10, 10]``; for
    another ``scenario`` (a spec), ``x`` in the box ``low..high`` and the in-flight inputs
    in its input bounds (``[-10, 10]`` where unbounded), with ``alpha`` for every one of
    its barrier's alphas (``nan`` without a box). The proposed method counts those in
    ``C_hat_tau`` (eq. 15) with a permissive input at the predicted state; the augmented
    methods (``"augmented"``, with ``delay_gain`` if given, ``"augmented_identity"``) those
    in the augmented ``C_hat`` with a permissive input for its HOCBF of degree ``r + tau``.
    A smaller fraction means a more conservative method.
    """
    from ..delay import in_induced_safe_set
    from ..shield import Shield
    from ..systems import resolve_scenario, unicycle
    from .rollouts import build_controller

    rng = np.random.default_rng([seed, int(alpha * 1000), tau])
    if scenario is None or scenario == "unicycle":
        sc = unicycle.make_scenario(alphas=(alpha, alpha))
        states = np.column_stack([rng.uniform(-2.5, 2.5, (samples, 2)),
                                  rng.uniform(-np.pi, np.pi, samples)])
        lo_u, hi_u = np.full(1, -10.0), np.full(1, 10.0)
    else:
        if low is None or high is None:
            return math.nan
        r = _relative_degree(scenario)
        sc = resolve_scenario(scenario)(alphas=(alpha,) * r)
        states = rng.uniform(np.asarray(low, dtype=float), np.asarray(high, dtype=float),
                             (samples, len(low)))
        lo_u = np.where(np.isfinite(sc.system.lower_bounds), sc.system.lower_bounds, -10.0)
        hi_u = np.where(np.isfinite(sc.system.upper_bounds), sc.system.upper_bounds, 10.0)
    system, barrier = sc.system, sc.barriers[0]
    n_x, n_u = system.n_x, system.n_u
    xs = np.column_stack([states] + [rng.uniform(lo_u, hi_u, (samples, n_u))
                                     for _ in range(tau)])
    ok = 0
    if mode == "compensated":
        shield = Shield(barrier, on_infeasible="best_effort")
        for x_tau in xs:
            if not in_induced_safe_set(barrier, x_tau):
                continue
            z = x_tau[:n_x]
            for k in range(tau):
                z = system.step(z, x_tau[n_x + k * n_u:n_x + (k + 1) * n_u])
            ok += shield.filter(z, np.zeros(n_u)).feasible
    else:
        ctrl = build_controller(sc, mode, tau, backend="python",
                                on_infeasible="best_effort", delay_gain=delay_gain)
        assert isinstance(ctrl, AugmentedController)
        aug_shield = ctrl.augmented_shield
        aug_barrier = aug_shield.barriers[0]
        for x_tau in xs:
            if aug_barrier.in_safe_set(x_tau):
                ok += aug_shield.filter(x_tau, np.zeros(n_u)).feasible
    return ok / samples


TUNED_DELAY_GAINS = (0.1, 0.3, 0.5, 0.7, 1.0)
"""The grid of delay-level gains the alphas study tunes the augmented baseline over."""


def _tuned(candidates: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The best candidate by success rate, then lower cost per step, then larger gain."""
    def score(a: dict[str, Any]) -> tuple[float, float, float]:
        cost = a["cost_per_step"]
        return (a["success_rate"], -cost if np.isfinite(cost) else -np.inf,
                a["params"]["delay_gain"])
    return max(candidates, key=score)


def alphas_study(out: Path, rollouts: int | None, opts: dict[str, Any]) -> StudyResult:
    """Proposed (2 alphas) vs augmented (2 + tau alphas) over a grid of alphas, tau = 2.

    The augmented method runs with its default alphas (``"augmented"``: ``tau`` more copies
    of the last one), with identity alphas on its ``tau`` delay levels
    (``"augmented_identity"``, which coincides with the proposed method) and tuned
    (``"augmented_tuned"``): for each alpha, ``Linear(g)`` on the delay levels for every
    ``g`` of :data:`TUNED_DELAY_GAINS`, the best ``g`` by success rate (then cost per step)
    reported; its row's params hold the chosen ``delay_gain`` and the success rate of every
    ``g`` (``tuning``). A tuned row is selected on the same rollouts it reports (in-sample).
    """
    gains = tuple(opts.get("gains", (0.1, 0.3, 0.5, 0.7, 1.0)))
    tune = tuple(opts.get("delay_gains", TUNED_DELAY_GAINS))
    tau = 2
    where = _scenario_options(opts, 600)
    r = 2 if where["scenario"] == "unicycle" else _relative_degree(where["scenario"])
    common: dict[str, Any] = dict(rollouts=rollouts or 100, seed=1, tau=(tau,),
                                  alphas=tuple((a,) * r for a in gains), **where)
    box = {"scenario": where["scenario"], "low": where["low"], "high": where["high"]}
    res = _sweep(SweepConfig(name="alphas", mode=("compensated", "augmented",
                                                  "augmented_identity"), **common), out, opts)
    tuning = _sweep(SweepConfig(name="alphas-tuning", mode=("augmented",), delay_gain=tune,
                                **common), out, opts)
    samples = opts.get("region_samples", 400)
    rows = []
    for agg in res.aggregates:
        a = agg["params"]["alphas"][0]
        n_alphas = r if agg["mode"] == "compensated" else r + tau
        region = feasible_region_fraction(agg["mode"], a, tau, samples=samples, **box)
        rows.append(_row(agg, alpha=a, n_alphas=n_alphas, feasible_region_fraction=region))
    for a in gains:
        candidates = [t for t in tuning.aggregates if t["params"]["alphas"][0] == a]
        best = dict(_tuned(candidates))
        best["mode"] = "augmented_tuned"
        g = best["params"]["delay_gain"]
        region = feasible_region_fraction("augmented", a, tau, samples=samples, delay_gain=g,
                                          **box)
        rows.append(_row(best, alpha=a, n_alphas=r + tau, feasible_region_fraction=region,
                         tuning={str(c["params"]["delay_gain"]): c["success_rate"]
                                 for c in candidates}))
    tag = _title(SweepConfig(name="alphas", mode=("compensated",), **common))
    figures = {
        "success": _curve(rows, "alpha", "success_rate",
            title=f"alphas study{tag}: success rate vs alpha (tau=2)",
            path=out / "success_vs_alpha.png"),
        "region": _curve(rows, "alpha", "feasible_region_fraction",
            title=f"alphas study{tag}: states with a permissive input",
            path=out / "feasible_region_vs_alpha.png"),
        "cost": _curve(rows, "alpha", "cost_per_step",
            title=f"alphas study{tag}: cost per step (stopped runs charged to the horizon)",
            path=out / "cost_vs_alpha.png"),
    }
    return _finish("alphas", rows, out, figures)


# ------------------------------------------------------------------------------ robustness
ROBUST_MARGIN = 0.005


def robustness_study(out: Path, rollouts: int | None, opts: dict[str, Any]) -> StudyResult:
    """Model mismatch in V, bounded disturbance, delay mismatch; with and without a margin."""
    n = rollouts or 100
    common: dict[str, Any] = dict(rollouts=n, seed=2, mode=("compensated",), tau=(1,),
                                  margin=(0.0, ROBUST_MARGIN), **_scenario_options(opts, 600))
    sweeps = {
        "mismatch": SweepConfig(name="robust-mismatch", mismatch=(0.8, 0.95, 1.0, 1.05, 1.2),
                                **common),
        "disturbance": SweepConfig(name="robust-disturbance",
                                   disturbance=(0.0, 0.0005, 0.001, 0.002), **common),
        "delay_mismatch": SweepConfig(name="robust-delay", delay_mismatch=(0, 1), **common),
    }
    rows = []
    figures = {}
    for factor, cfg in sweeps.items():
        res = _sweep(cfg, out, opts)
        part = [_row(a, factor=factor) for a in res.aggregates]
        rows.extend(part)
        figures[factor] = _curve(part, factor, "success_rate", group="margin",
            title=f"robustness{_title(cfg)}: success rate vs {factor} (tau=1)",
            path=out / f"success_vs_{factor}.png")
    return _finish("robustness", rows, out, figures)


# ------------------------------------------------------------------------------ mismatch
MISMATCH_CASES: dict[str, dict[str, Any]] = {
    "unicycle": {"mismatch": 1.1, "low": (-6.0, -1.0, -0.5), "high": (-3.0, 1.0, 0.5),
                 "region": ((-7.0, -2.0, -np.pi), (3.0, 2.0, np.pi)),
                 "inputs": ((-30.0,), (30.0,)), "what": "plant speed V x 1.1"},
    "cruise": {"mismatch": 0.8, "low": (18.0, 45.0), "high": (22.0, 60.0),
               "region": ((10.0, 0.0), (25.0, 80.0)), "inputs": None,
               "what": "actuator gain x 0.8"},
    "pendulum": {"mismatch": 0.99, "low": (-0.1, -0.2), "high": (0.1, 0.2),
                 "region": ((-0.5, -2.0), (0.5, 2.0)), "inputs": None,
                 "what": "torque gain x 0.99"},
}
"""The cases of the ``mismatch`` study: the plant's parameter error, initial states, and
the region (states, inputs) where the model error ``w`` and the Lipschitz constants are
estimated."""

MARGIN_RULES = ("none", "constant", "horizon")
"""``none``: no margin; ``constant``: the delay-free robust margin
(:func:`~delayshield.robust.robust_margin` with ``tau = 0``) at every delay; ``horizon``: the
horizon-aware margin for the controller's own ``tau``."""


def case_margins(name: str, taus: Sequence[int], samples: int = 3000,
                 seed: int = 0) -> tuple[float, dict[str, dict[int, float]]]:
    """``w`` from logged transitions of the case's plant, and each rule's margin per tau.

    ``w`` is :func:`~delayshield.robust.estimate_model_error` on ``samples`` transitions of
    the mismatched plant at uniform states and inputs of the case's region (what a user
    would log): the per-component bounds ``w_components`` (the box the margins are proven
    for) and, returned, their largest entry; the margins are
    :func:`~delayshield.robust.robust_margin` (proven, ``method="interval"``) over the same
    region.
    """
    from ..robust import estimate_model_error, robust_margin
    from ..systems import resolve_scenario

    case = MISMATCH_CASES[name]
    sc = resolve_scenario(name)(mismatch=case["mismatch"])
    low, high = (np.array(v, dtype=float) for v in case["region"])
    if case["inputs"] is None:
        u_low, u_high = sc.system.lower_bounds, sc.system.upper_bounds
    else:
        u_low, u_high = (np.array(v, dtype=float) for v in case["inputs"])
    rng = np.random.default_rng(seed)
    xs = rng.uniform(low, high, (samples, low.size))
    us = rng.uniform(u_low, u_high, (samples, u_low.size))
    plant = sc.plant_system
    nxt = np.array([plant.step(x, u) for x, u in zip(xs, us, strict=True)])
    est = estimate_model_error(sc.system, (xs, us, nxt), warn=False)
    w = est.w

    def margin(tau: int) -> float:
        return float(robust_margin(sc.system, list(sc.barriers), est.w_components, tau,
                                   (low, high), input_region=(u_low, u_high)).delta)

    delay_free = margin(0)
    margins = {"none": {t: 0.0 for t in taus}, "constant": {t: delay_free for t in taus},
               "horizon": {t: margin(t) for t in taus}}
    return float(w), margins


def mismatch_study(out: Path, rollouts: int | None, opts: dict[str, Any]) -> StudyResult:
    """Model error over the prediction horizon: tau x model error x margin rule, 3 systems.

    For the unicycle (speed +10 %), cruise control (actuator gain 0.8) and the pendulum
    (torque gain 0.99): the compensated controller with no margin, the delay-free robust
    margin, and the horizon-aware margin of :func:`~delayshield.robust.robust_margin`, for
    every tau in ``taus`` (default 0..8).
    """
    n = rollouts or 20
    taus = tuple(opts.get("taus", tuple(range(9))))
    cases = tuple(opts.get("cases", tuple(MISMATCH_CASES)))
    unknown = sorted(set(cases) - set(MISMATCH_CASES))
    if unknown:
        raise InvalidInputError(f"mismatch study: unknown case(s) {unknown}; choose from "
                                f"{sorted(MISMATCH_CASES)}")
    rows: list[dict[str, Any]] = []
    figures: dict[str, Path] = {}
    for name in cases:
        case = MISMATCH_CASES[name]
        w, margins = case_margins(name, taus)
        part: list[dict[str, Any]] = []
        for rule in MARGIN_RULES:
            for tau in taus:
                delta = margins[rule][tau]
                cfg = SweepConfig(name=f"mismatch-{name}-{rule}-tau{tau}", scenario=name,
                                  rollouts=n, seed=3, low=case["low"], high=case["high"],
                                  mode=("compensated",), tau=(tau,),
                                  mismatch=(case["mismatch"],), margin=(delta,))
                res = _sweep(cfg, out, opts)
                part.extend(_row(a, case=name, rule=rule, w=w, model_error=case["what"])
                            for a in res.aggregates)
        rows.extend(part)
        figures[name] = _curve(part, "tau", "safety_rate", group="rule",
                               title=f"mismatch: {name} ({case['what']}, w = {w:.3g})",
                               path=out / f"safety_vs_tau_{name}.png")
    return _finish("mismatch", rows, out, figures)


# ------------------------------------------------------------------------------ jitter
JITTER_PROBABILITIES = (0.02, 0.05, 0.1, 0.2, 0.5)
"""The jitter study's overrun probabilities ``p``."""
JITTER_TAIL_INDICES = (3.0, 1.5)
"""Tail indices ``a`` of the overruns' Pareto extra time (1.5: the heavier tail)."""
JITTER_SPEED_FACTORS = (1.0, 1.1, 0.9)
"""Plant speed factors ``V`` (the controllers' model has ``V = 1``; 1.0 is the exact model)."""
JITTER_MODES = ("on_arrival", "on_arrival_causal", "worst_case", "runtime",
                "worst_case_margin", "runtime_margin")
"""The jitter study's modes (see :func:`jitter_study`)."""
JITTER_ROW_KEYS = (*ROW_KEYS, "deadline_miss_rate", "uncertified_rate", "fallback_rate")
"""The keys of a jitter study row."""
JITTER_T = 0.05
"""The unicycle's sampling period in the jitter study."""
JITTER_WORST_CASE_QUANTILE = 0.999
"""The quantile of the compute time taken as the worst case of ``worst_case``."""
JITTER_NOMINAL_QUANTILE = 0.9
"""The quantile of the compute time that sets the runtime's nominal delay ``tau_h``."""
JITTER_QUANTILE_SAMPLES = 20000
"""Samples of the compute-time distribution the quantiles are estimated from."""
_JITTER_SEED = 4
_UNSAFE_TOL = 1e-9  # the sweeps' tolerance on h


def jitter_compute_time(p: float, a: float, T: float = JITTER_T) -> Any:
    """The jitter study's nominal compute time: ``0.8 T``, plus with probability ``p`` an
    overrun of ``Pareto(minimum=0, scale=T, tail_index=a)`` seconds.

    Returns
    -------
    Overrunning
    """
    from ..runtime import Fixed, Overrunning, Pareto

    return Overrunning(Fixed(0.8 * T), p, Pareto(0.0, T, a))


def periods(seconds: float, T: float) -> int:
    """Whole periods a computation of ``seconds`` occupies, ``max(1, ceil(seconds / T))``.

    A relative tolerance of ``1e-9`` absorbs rounding (``0.1 / 0.05`` is two periods).

    Examples
    --------
    >>> periods(0.04, 0.05), periods(0.05, 0.05), periods(0.051, 0.05), periods(0.0, 0.05)
    (1, 1, 2, 1)
    """
    if not math.isfinite(seconds):
        raise InvalidInputError(f"a compute time must be finite, got {seconds!r}")
    return max(1, math.ceil(seconds / T - 1e-9))


def compute_time_quantile(compute_time: Any, q: float,
                          samples: int = JITTER_QUANTILE_SAMPLES, seed: int = 0) -> float:
    """The ``q`` quantile of ``compute_time``, estimated from ``samples`` seeded draws."""
    rng = np.random.default_rng([seed, 65537])
    draws = np.array([compute_time.sample(rng) for _ in range(samples)])
    return float(np.quantile(draws, q))


def _seed(*keys: int) -> int:
    return int(np.random.SeedSequence([_JITTER_SEED, *keys]).generate_state(1)[0])


@dataclass(frozen=True, kw_only=True)
class _LoopResult:
    """A rollout of a baseline loop: plant states, shield flags per computed input."""

    states: NDArray[np.float64]
    inputs: NDArray[np.float64]
    nominal_inputs: NDArray[np.float64]
    applied: NDArray[np.float64]
    shield_active: NDArray[np.bool_]
    late: NDArray[np.bool_]
    on_time: NDArray[np.bool_]
    compute_periods: NDArray[np.int64]
    stop_reason: str


def _release_loop(plant: Any, controller: Any, x0: Any, steps: int, compute_time: Any,
                  rng: np.random.Generator, T: float, release: str,
                  causal: bool = False) -> _LoopResult:
    """The paper's controller with random compute times: shared loop of the baselines.

    At every instant ``k`` the controller computes ``u_k`` from ``x(k)`` (its predictor
    assumes its earlier inputs are applied exactly ``tau = controller.delay`` later), and
    its compute time ``c_k`` is drawn from ``compute_time`` with ``rng``: the input is ready
    ``d_k = periods(c_k, T)`` slots later. ``release="on_arrival"``: the actuator applies
    ``u_k`` in slot ``k + d_k`` (the latest computed one when several arrive in a slot; it
    holds the last value when none does); ``u_k`` is late when ``d_k > tau``.
    ``release="timestamped"``: ``u_k`` is applied in slot ``k + tau`` when ``d_k <= tau``;
    otherwise it is late and that slot holds the previous value. Slots ``0 .. tau - 1``
    hold Step 2's initial inputs. With ``causal``, before computing at ``k`` the controller's
    predictor records the input the actuator applies in slot ``k`` (known then: it arrived
    from an earlier computation, or the held value) in place of its own output for that
    slot (:meth:`~delayshield.delay.Predictor.replace`). The loop stops on
    :class:`ShieldInfeasible`
    (``"no_permissive_input"``, or ``"diverged"`` with a non-finite state) and
    :class:`NonFiniteError` (``"diverged"``), before the plant moves, as
    :func:`~delayshield.simulate.simulate` does.
    """
    from .._fast import FastFunction
    from .._tracing import as_vector
    from ..errors import NonFiniteError, ShieldInfeasible
    from ..runtime import ActuatorBuffer

    n_x, n_u = plant.n_x, plant.n_u
    f = FastFunction(plant.function)  # plant.step without its per-call checks
    x = as_vector(x0, n_x, "x0")
    initial = np.asarray(controller.reset(x), dtype=float).reshape(-1, n_u)
    tau = int(controller.delay)
    if tau < 1 or initial.shape[0] != tau:
        raise InvalidInputError("the baseline loops need a controller with delay >= 1")
    # timestamped: the runtime's actuator (a late commit is refused, the slot holds);
    # on arrival: slot -> (instant the input was computed at, input), Step 2's first
    actuator = ActuatorBuffer(n_u)
    actuator.load_initial(initial, certified=True)
    arrivals: dict[int, tuple[int, NDArray[np.float64]]] = {
        i: (i - tau, initial[i].copy()) for i in range(tau)}
    states = np.empty((steps + 1, n_x))
    inputs, nominal, applied = (np.empty((steps, n_u)) for _ in range(3))
    active, late, on_time = (np.zeros(steps, dtype=bool) for _ in range(3))
    d_of = np.zeros(steps, dtype=np.int64)
    states[0] = x
    u_last = initial[0].copy()
    reason, n = "completed", 0
    for k in range(steps):
        if causal:  # the slot-k input is decided by earlier computations: record it
            ready = arrivals.get(k)
            controller.predictor.replace(-1, u_last if ready is None else ready[1])
        try:
            decision = controller.step(x)
        except ShieldInfeasible as exc:
            finite = exc.state is None or bool(np.all(np.isfinite(exc.state)))
            reason = "no_permissive_input" if finite else "diverged"
            break
        except NonFiniteError:
            reason = "diverged"
            break
        u = np.asarray(decision.u, dtype=float).reshape(n_u).copy()
        d = periods(compute_time.sample(rng), T)
        d_of[k], late[k] = d, d > tau
        if release == "on_arrival":
            slot = k + d
            if slot not in arrivals or arrivals[slot][0] < k:
                arrivals[slot] = (k, u)
            got = arrivals.pop(k, None)
            if got is not None:
                u_last = got[1]
            on_time[k] = got is not None and got[0] == k - tau  # computed for this slot
        else:  # ready d slots after its instant, due in slot k + tau (times in periods)
            actuator.commit(k + tau, u, certified=bool(decision.certified), at=k + d,
                            deadline=k + tau)
            rel = actuator.release(k)
            u_last = rel.u
            on_time[k] = rel.source != "held"
        x = f(x, u_last)[0].copy()
        inputs[k], nominal[k], applied[k] = u, decision.u_nominal, u_last
        active[k] = bool(decision.modified)
        states[k + 1] = x
        n = k + 1
        if not np.all(np.isfinite(x)):
            reason = "diverged"
            break
    return _LoopResult(states=states[:n + 1], inputs=inputs[:n], nominal_inputs=nominal[:n],
                       applied=applied[:n], shield_active=active[:n], late=late[:n],
                       on_time=on_time[:n],
                       compute_periods=d_of[:n], stop_reason=reason)


def on_arrival_rollout(plant: Any, controller: Any, x0: Any, steps: int, compute_time: Any,
                        rng: np.random.Generator, T: float = JITTER_T, *,
                        causal: bool = False) -> _LoopResult:
    """The paper's controller (``tau = 1``) whose inputs are applied when they arrive.

    At every sampling instant ``k`` the controller (``controller.delay == 1``, e.g.
    ``SafeController(system, barrier, nominal, delay=1)``) computes ``u_k`` from ``x(k)``;
    the computation takes ``c_k`` seconds (drawn from ``compute_time`` with ``rng``), so
    ``u_k`` *arrives* ``d_k = max(1, ceil(c_k / T))`` slots later and the actuator applies
    it in slot ``k + d_k``, whenever that is. If several inputs arrive in one slot it
    applies the one computed latest; if none arrives, it holds the last value. An input is
    late (a deadline miss) when ``d_k > 1``.

    The controller is idealised **in the baseline's favour**: a new computation starts at
    every instant even while earlier ones are still in flight (pipelined, as many workers as
    needed), and its predictor uses every earlier input as if it had been applied exactly
    one period after its computation, i.e. as if the in-flight inputs were known and on
    time. When ``u_k`` is late the plant does not follow that prediction: the input was
    certified at ``xhat(k + 1)`` but applied at another state, so its certificate says
    nothing about the state it meets (no shield output is uncertified, yet safety is not
    guaranteed).

    With ``causal=True`` the predictor is causal instead: at ``k`` it rolls ``x(k)`` forward
    with the input the actuator *applies* in slot ``k`` (it is known then: it arrived from
    an earlier computation, or the last value is held), not with the controller's own
    ``u_{k-1}``; the certificate of ``u_k`` is then about the right prediction whenever
    ``u_k`` itself arrives on time, which makes the baseline stronger (the jitter study's
    ``on_arrival_causal``).

    With a compute time of at most one period (``Fixed(0.8 T)``) every input arrives after
    exactly one period and this is the paper's loop, ``simulate(plant, controller, x0,
    steps, delay=1)``, state for state (causal or not).

    Parameters
    ----------
    plant : DiscreteSystem
        The true dynamics (they may differ from the controller's model).
    controller : SafeController
        Reset here with ``x0`` (Step 2 gives the input of slot 0).
    x0 : (n_x,) array_like
    steps : int
    compute_time : ComputeTime
        E.g. :func:`jitter_compute_time`.
    rng : numpy.random.Generator
        Draws one compute time per instant.
    T : float
        The sampling period.

    Returns
    -------
    _LoopResult
        ``states`` (plant time), ``inputs``/``nominal_inputs``/``shield_active``/``late``/
        ``compute_periods`` per computed input, ``applied`` per slot, ``stop_reason``.
    """
    if int(controller.delay) != 1:
        raise InvalidInputError(f"on_arrival assumes tau = 1, the controller has delay "
                                f"{controller.delay}")
    return _release_loop(plant, controller, x0, steps, compute_time, rng, T, "on_arrival",
                         causal=causal)


def worst_case_rollout(plant: Any, controller: Any, x0: Any, steps: int, compute_time: Any,
                        rng: np.random.Generator, T: float = JITTER_T) -> _LoopResult:
    """The paper's controller with ``tau = controller.delay`` and timestamped release.

    As :func:`on_arrival_rollout` (same pipelined controller, same compute-time draws),
    but the input computed at ``k`` is released exactly in slot ``k + tau``; a computation
    that took more than ``tau`` periods misses that slot, which then holds the previous
    value (a deadline miss; the controller's predictor, which assumed it applied, is then
    wrong). With compute times of at most ``tau`` periods this is
    ``simulate(plant, controller, x0, steps, delay=tau)``.
    """
    return _release_loop(plant, controller, x0, steps, compute_time, rng, T, "timestamped")


class _RecordingPlant:
    """A simulated plant (as :class:`~delayshield.runtime.SimulatedPlant`, without a
    disturbance) that keeps every state it reaches, so that a run that raises still has its
    trajectory."""

    def __init__(self, system: Any, x0: Any) -> None:
        from .._fast import FastFunction
        from .._tracing import as_vector

        self._f = FastFunction(system.function)
        self._x = as_vector(x0, system.n_x, "x0")
        self.states = [self._x.copy()]

    def read_state(self) -> NDArray[np.float64]:
        return self._x.copy()

    def apply(self, u: NDArray[np.float64]) -> None:
        self._x = self._f(self._x, u)[0].copy()
        self.states.append(self._x.copy())


def _h_min(barriers: Sequence[Any]) -> Any:
    """``min_i h_i(x)`` as a :class:`~delayshield._fast.FastFunction` (cached per barriers)."""
    from .._fast import FastFunction
    from ..barrier import min_h_function

    key = tuple(map(id, barriers))
    if key not in _H_MIN:
        _H_MIN.clear()
        _H_MIN[key] = (tuple(barriers), FastFunction(min_h_function(barriers)))
    return _H_MIN[key][1]


_H_MIN: dict[tuple[int, ...], tuple[tuple[Any, ...], Any]] = {}


def _jitter_record(sc: Any, steps: int, states: NDArray[np.float64] | None,
                   active: NDArray[np.bool_], clipped: NDArray[np.bool_], reason: str,
                   deadline_miss_rate: float, uncertified_rate: float,
                   fallback_rate: float) -> dict[str, Any]:
    """One rollout's measures, as the sweeps define them (:mod:`.tables`)."""
    from ..systems import horizon_cost

    assert states is not None
    h_min = _h_min(sc.barriers)
    h = np.array([h_min.scalar(x) if np.all(np.isfinite(x)) else np.nan for x in states])
    if reason.startswith("not_started"):
        return {"safe": bool(h[0] >= -_UNSAFE_TOL), "feasible": False, "completed": False,
                "task_met": False, "success": False, "min_h": float(h[0]),
                "shield_active_fraction": 0.0, "projected_fraction": 0.0,
                "clipped_fraction": 0.0, "tracking_cost": float("nan"),
                "horizon_cost": float("nan"), "cost_per_step": float("nan"),
                "deadline_miss_rate": float("nan"), "uncertified_rate": float("nan"),
                "fallback_rate": float("nan")}
    safe = not bool(np.any(h[np.isfinite(h)] < -_UNSAFE_TOL))
    completed = reason == "completed"
    task = bool(sc.task_met(states)) if sc.task_met is not None else True
    total, per_step = horizon_cost(sc.stage_cost(states), steps)
    n = active.size
    return {
        "safe": safe, "feasible": reason != "no_permissive_input", "completed": completed,
        "task_met": task, "success": safe and completed and task,
        "min_h": float(np.nanmin(h)),
        "shield_active_fraction": float(np.mean(active)) if n else 0.0,
        "projected_fraction": float(np.mean(active & ~clipped)) if n else 0.0,
        "clipped_fraction": float(np.mean(clipped)) if n else 0.0,
        "tracking_cost": float(sc.tracking_cost(states)), "horizon_cost": total,
        "cost_per_step": per_step, "deadline_miss_rate": deadline_miss_rate,
        "uncertified_rate": uncertified_rate, "fallback_rate": fallback_rate,
    }


def _baseline_record(sc: Any, steps: int, res: _LoopResult) -> dict[str, Any]:
    from ..simulate import clipped_to_bounds

    clipped = res.shield_active & clipped_to_bounds(res.inputs, res.nominal_inputs, sc.system)
    miss = float(np.mean(res.late)) if res.late.size else 0.0
    fallback = 1.0 - float(np.mean(res.on_time)) if res.on_time.size else 0.0
    return _jitter_record(sc, steps, res.states, res.shield_active, clipped, res.stop_reason,
                          miss, 0.0, fallback)


def _baseline_or_refusal(sc: Any, steps: int, x0: NDArray[np.float64], controller: Any,
                         compute_time: Any, seed: int, loop: Any) -> dict[str, Any]:
    """A baseline rollout; a controller whose Step 2 has no permissive input (a margin too
    large for the state) never starts: infeasible, not completed."""
    from ..errors import ShieldInfeasible

    try:
        res = loop(sc.plant_system, controller, x0, steps, compute_time,
                   np.random.default_rng(seed))
    except ShieldInfeasible:
        no_flags = np.zeros(0, dtype=bool)
        return _jitter_record(sc, steps, np.asarray(x0, dtype=float)[None], no_flags,
                              no_flags, "not_started:ShieldInfeasible", 0.0, 0.0, 0.0)
    return _baseline_record(sc, steps, res)


def _runtime_record(sc: Any, steps: int, x0: NDArray[np.float64], tau_h: int,
                    compute_time: Any, seed: int, compiled: Any) -> dict[str, Any]:
    """One rollout of the two-stage runtime (``tau_s = 1``, ``tau_h`` workers)."""
    from ..errors import DegradedRunWarning, DelayShieldError, NonFiniteError, ShieldInfeasible
    from ..runtime import Fixed, Runtime, RuntimeConfig
    from ..simulate import clipped_to_bounds

    cfg = RuntimeConfig(period=JITTER_T, shield_delay=1, nominal_delay=tau_h,
                        executor="simulated", workers=tau_h, nominal_compute_time=compute_time,
                        fast_compute_time=Fixed(0.0), seed=seed)
    compiled.shield.reset()
    runtime = Runtime(sc.system, sc.barriers, sc.nominal, cfg, shield=compiled)
    plant = _RecordingPlant(sc.plant_system, x0)
    no_flags = np.zeros(0, dtype=bool)
    try:
        with warnings.catch_warnings():  # the study reports its rates; no warning per run
            warnings.simplefilter("ignore", DegradedRunWarning)
            tel = runtime.run(plant, steps)
    except DelayShieldError as exc:
        states = np.array(plant.states)
        if len(states) == 1:  # Step 2 failed or x(0) outside C_hat: the run never started
            return _jitter_record(sc, steps, states, no_flags, no_flags,
                                  f"not_started:{type(exc).__name__}", 0.0, 0.0, 0.0)
        finite = bool(np.all(np.isfinite(states[-1])))
        if isinstance(exc, ShieldInfeasible) and finite:
            reason = "no_permissive_input"
        elif isinstance(exc, (ShieldInfeasible, NonFiniteError)):
            reason = "diverged"
        else:
            raise
        # the telemetry is lost with the exception: shield flags and rates unknown
        return {**_jitter_record(sc, steps, states, no_flags, no_flags, reason, float("nan"),
                                 float("nan"), float("nan")),
                "shield_active_fraction": float("nan"), "projected_fraction": float("nan"),
                "clipped_fraction": float("nan")}
    summary = tel.summary()
    clipped = tel.shield_active & clipped_to_bounds(tel.u_committed, tel.u_nominal, sc.system)
    return _jitter_record(sc, steps, tel.states, tel.shield_active, clipped, "completed",
                          float(summary["deadline_miss_rate"]),
                          summary["uncertified_steps"] / max(tel.steps, 1),
                          summary["fallback_steps"] / max(tel.steps, 1))


def _jitter_aggregate(mode: str, tau: int, params: dict[str, Any],
                      records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """A study row from the rollouts of one (mode, p, a, V), as
    :func:`~delayshield.experiments.tables.aggregate` does it."""
    def rate(key: str) -> float:
        return float(np.mean([bool(r[key]) for r in records]))

    def mean(key: str) -> float:
        values = [r[key] for r in records if math.isfinite(r[key])]
        return float(np.mean(values)) if values else float("nan")

    row: dict[str, Any] = {"mode": mode, "tau": tau, "params": params,
                           "rollouts": len(records)}
    for key, flag in (("safety_rate", "safe"), ("feasibility_rate", "feasible"),
                      ("completion_rate", "completed"), ("success_rate", "success")):
        row[key] = rate(flag)
    for key in ("shield_active_fraction", "projected_fraction", "clipped_fraction"):
        row[key] = mean(key)
    row["min_h"] = float(np.min([r["min_h"] for r in records]))
    for key in ("tracking_cost", "horizon_cost", "cost_per_step", "deadline_miss_rate",
                "uncertified_rate", "fallback_rate"):
        row[key] = mean(key)
    return {k: row[k] for k in JITTER_ROW_KEYS}


def jitter_markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """The jitter study's rows as a Markdown table (with deadline misses, uncertified)."""
    head = ("| mode | tau | p | a | V | rollouts | safety | feasibility | completion | "
            "success | min h | cost per step | deadline miss | uncertified | fallback |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    for r in rows:
        p = r["params"]
        lines.append(f"| {r['mode']} | {r['tau']} | {p['overrun_probability']} | "
                     f"{p['tail_index']} | {p['speed_factor']} | {r['rollouts']} | "
                     f"{r['safety_rate']:.3f} | {r['feasibility_rate']:.3f} | "
                     f"{r['completion_rate']:.3f} | {r['success_rate']:.3f} | "
                     f"{r['min_h']:.3g} | {r['cost_per_step']:.4g} | "
                     f"{r['deadline_miss_rate']:.4f} | {r['uncertified_rate']:.4f} | "
                     f"{r['fallback_rate']:.4f} |")
    return head + "\n".join(lines) + "\n"


def _jitter_figure(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """Success and safety rate vs ``p`` per mode and tail index, exact model."""
    from matplotlib.figure import Figure

    from ..plotting import save

    fig = Figure(figsize=(11.0, 4.2), layout="constrained")
    exact = [r for r in rows if r["params"]["speed_factor"] == 1.0]
    for i, key in enumerate(("success_rate", "safety_rate")):
        ax = fig.add_subplot(1, 2, i + 1)
        curves: dict[str, list[tuple[float, float]]] = {}
        for r in exact:
            label = f"{r['mode']}, a={r['params']['tail_index']:g}"
            curves.setdefault(label, []).append((r["params"]["overrun_probability"], r[key]))
        marks = {"on_arrival": ("o", 9), "on_arrival_causal": ("P", 7.5),
                 "worst_case": ("s", 6.5), "runtime": ("^", 4),
                 "worst_case_margin": ("D", 5), "runtime_margin": ("v", 3)}
        order = sorted(curves.items(),
                       key=lambda c: (-marks.get(c[0].split(",")[0], ("o", 5))[1], c[0]))
        for label, pts in order:  # larger markers first, the smaller ones on top
            pts.sort()
            marker, size = marks.get(label.split(",")[0], ("o", 5))
            style = "--" if label.endswith("a=3") else "-"
            ax.plot([q[0] for q in pts], [q[1] for q in pts], marker + style, ms=size,
                    label=label)  # overlapping curves stay visible: markers shrink by mode
        ps = sorted({r["params"]["overrun_probability"] for r in exact})
        ax.set_xscale("log")
        ax.set_xticks(ps, [f"{q:g}" for q in ps])
        ax.minorticks_off()
        ax.set_xlabel("overrun probability p")
        ax.set_ylabel(key.replace("_", " "))
        ax.set_ylim(-0.05, 1.05)
        ax.grid(True, alpha=0.3)
        ax.set_title(f"jitter study, exact model (V = 1): {key.replace('_', ' ')}")
        if curves:
            ax.legend(fontsize=7)
    return save(fig, path)


def jitter_study(out: Path, rollouts: int | None, opts: dict[str, Any]) -> StudyResult:
    """Random compute times with heavy-tailed overruns: on arrival, worst case, runtime.

    On the unicycle (``T = 0.05``, 600 steps, initial states drawn from the delay study's
    box), the nominal's compute time is ``0.8 T`` plus, with probability ``p``, a
    ``Pareto(0, T, a)`` overrun (:func:`jitter_compute_time`), for every ``p`` of
    ``probabilities`` (``JITTER_PROBABILITIES``), ``a`` of ``tail_indices``
    (``JITTER_TAIL_INDICES``) and plant speed factor ``V`` of ``speed_factors``
    (``JITTER_SPEED_FACTORS``; the controllers' model has ``V = 1``). Modes:

    * ``on_arrival``: the paper's controller with ``tau = 1``, each input applied when it
      arrives (:func:`on_arrival_rollout`; pipelined and idealised in its favour);
    * ``on_arrival_causal``: the same with a causal predictor, which rolls the state
      forward with the input actually applied in the next slot instead of the controller's
      own last output (``causal=True``), the stronger baseline;
    * ``worst_case``: the paper's controller with ``tau = tau_wc``, the
      ``JITTER_WORST_CASE_QUANTILE`` quantile of the compute time in periods, and
      timestamped release (:func:`worst_case_rollout`); computations beyond it miss their
      slot, which holds the previous value;
    * ``runtime``: the two-stage :class:`~delayshield.runtime.Runtime` with
      ``shield_delay = 1``, ``nominal_delay = tau_h = max(1, ceil(q_0.9 / T))`` and
      ``tau_h`` workers, on the virtual clock with the same compute times (fast stage: 0 s);
    * ``worst_case_margin``, ``runtime_margin``: the same with the shield's margin set to
      the horizon-aware robust margin for a 10 % speed error
      (:func:`case_margins`, rule ``"horizon"``) over each one's own prediction horizon:
      ``tau_wc`` for the worst-case controller, ``tau_s = 1`` for the runtime (the row's
      ``params["margin"]``). A worst-case controller whose Step 2 has no permissive input
      under its margin never starts (infeasible).

    A row's ``tau`` is the slot, counted from the instant ``k`` of the measurement, the
    nominal's input is meant for: 1, ``tau_wc``, ``1 + tau_h``. Rows have
    ``JITTER_ROW_KEYS``: those of the other studies plus ``deadline_miss_rate`` (the
    fraction of computations that missed their slot: baselines, one computation per
    instant, late beyond ``tau``; runtime, ``Telemetry.summary()["deadline_miss_rate"]``,
    per computation started, and a long overrun blocks its worker, so fewer start),
    ``uncertified_rate`` (applied inputs not certified at a predicted state, per step; 0
    for the baselines by construction, although ``on_arrival`` applies certified inputs at
    states they were not certified at) and ``fallback_rate`` (the fraction of slots that did
    not get an on-time input computed for them: held or late in the baselines, a held
    proposal filtered by the fast stage in the runtime). Options: ``probabilities``,
    ``tail_indices``,
    ``speed_factors``, ``steps`` (default 600), ``modes`` (default ``JITTER_MODES``).
    Compute-time draws are seeded by ``(p, a, rollout)``: the modes and speed factors of a
    cell see the same jitter.
    """
    from ..controller import SafeController
    from ..shield import Shield
    from ..systems import unicycle

    n = rollouts or 10
    probabilities = tuple(float(p) for p in opts.get("probabilities", JITTER_PROBABILITIES))
    tails = tuple(float(a) for a in opts.get("tail_indices", JITTER_TAIL_INDICES))
    speeds = tuple(float(v) for v in opts.get("speed_factors", JITTER_SPEED_FACTORS))
    modes = tuple(opts.get("modes", JITTER_MODES))
    steps = int(opts.get("steps", 600))
    unknown = sorted(set(modes) - set(JITTER_MODES))
    if unknown or not modes:
        raise InvalidInputError(f"jitter study: unknown mode(s) {unknown}; choose from "
                                f"{JITTER_MODES}")
    if steps < 1:
        raise InvalidInputError(f"jitter study: steps must be >= 1, got {steps}")
    rng = np.random.default_rng([_JITTER_SEED, 7919])
    x0s = rng.uniform(_LOW, _HIGH, size=(n, 3))
    scenarios = {v: unicycle.make_scenario(T=JITTER_T, mismatch=v) for v in speeds}
    model = scenarios[speeds[0]]
    controllers: dict[tuple[int, float], Any] = {}

    def controller(tau: int, margin: float = 0.0) -> Any:
        if (tau, margin) not in controllers:
            controllers[tau, margin] = SafeController(
                model.system, model.barriers, model.nominal, delay=tau,
                shield=Shield(list(model.barriers), margin=margin))
        return controllers[tau, margin]

    compiled = (Shield(list(model.barriers)).compile() if "runtime" in modes else None)
    total = len(modes) * len(probabilities) * len(tails) * len(speeds) * n
    bar = None
    if opts.get("progress"):
        from .executors import progress_bar
        bar = progress_bar(total, "jitter")
    cells = {}  # (p, a) -> compute time, tau_wc, tau_h
    for a in tails:
        for p in probabilities:
            ct = jitter_compute_time(p, a)
            cells[p, a] = (ct, periods(compute_time_quantile(ct, JITTER_WORST_CASE_QUANTILE),
                                       JITTER_T),
                           periods(compute_time_quantile(ct, JITTER_NOMINAL_QUANTILE), JITTER_T))
    # the "_margin" modes: the horizon-aware robust margin for a +-10 % speed error over
    # each controller's own prediction horizon (tau_wc for worst_case, tau_s = 1 for the
    # runtime), as the mismatch study computes it
    margin_of: dict[int, float] = {}
    if any(m.endswith("_margin") for m in modes):
        horizons = sorted({1} | {cells[c][1] for c in cells})
        _, rules = case_margins("unicycle", horizons)
        margin_of = rules["horizon"]
    margin_compiled: Any = None
    if "runtime_margin" in modes:
        margin_compiled = Shield(list(model.barriers), margin=margin_of[1]).compile()
    rows: list[dict[str, Any]] = []
    try:
        for mode in modes:
            base = mode.removesuffix("_margin")
            for ia, a in enumerate(tails):
                for ip, p in enumerate(probabilities):
                    ct, tau_wc, tau_h = cells[p, a]
                    tau = {"on_arrival": 1, "on_arrival_causal": 1, "worst_case": tau_wc,
                           "runtime": 1 + tau_h}[base]
                    margin = (margin_of[1 if base == "runtime" else tau]
                              if mode.endswith("_margin") else 0.0)
                    for v in speeds:
                        sc = scenarios[v]
                        records = []
                        for r, x0 in enumerate(x0s):
                            seed = _seed(ip, ia, r)
                            if base == "runtime":
                                rec = _runtime_record(
                                    sc, steps, x0, tau_h, ct, seed,
                                    margin_compiled if margin else compiled)
                            else:
                                loop = {"on_arrival": on_arrival_rollout,
                                        "on_arrival_causal": partial(on_arrival_rollout,
                                                                     causal=True),
                                        "worst_case": worst_case_rollout}[base]
                                rec = _baseline_or_refusal(
                                    sc, steps, x0, controller(tau, margin), ct, seed, loop)
                            records.append(rec)
                            if bar is not None:
                                bar.update(1)
                        params = {"overrun_probability": p, "tail_index": a, "speed_factor": v,
                                  "margin": margin}
                        rows.append(_jitter_aggregate(mode, tau, params, records))
    finally:
        if bar is not None:
            bar.close()
    figures = {"rates": _jitter_figure(rows, out / "rates_vs_overrun_probability.png")}
    return _finish("jitter", rows, out, figures, table=jitter_markdown_table)


STUDIES: dict[str, Callable[[Path, int | None, dict[str, Any]], StudyResult]] = {
    "delay": delay_study,
    "alphas": alphas_study,
    "robustness": robustness_study,
    "mismatch": mismatch_study,
    "jitter": jitter_study,
}
"""The shipped studies by name (``delayshield study NAME``)."""

SCENARIO_STUDIES = ("delay", "alphas", "robustness")
"""The studies that also run on another scenario, with the options ``scenario`` (a spec, see
:func:`~delayshield.systems.resolve_scenario`; its own steps) and ``low``, ``high`` (the box
of initial states, default the scenario's ``x0``). The others need a specific design, see
:data:`SCENARIO_REFUSALS`."""

SCENARIO_REFUSALS: dict[str, str] = {
    "mismatch": "its design is a list of cases, each a scenario with the model errors of its "
                "own (option cases=); a scenario of yours enters as a case",
    "jitter": "its design needs the unicycle: the plant's speed is the mismatch varied, at "
              "the study's own period",
}
"""Why a study does not take a scenario (the message :func:`run_study` and the CLI give)."""

_SCENARIO_OPTIONS = frozenset({"scenario", "low", "high"})

def scenario_refusal(name: str) -> str:
    """The error for a scenario given to study ``name``, naming the study and the reason."""
    return (f"study {name!r} does not run on another scenario: "
            f"{SCENARIO_REFUSALS.get(name, 'it has its own')}; --scenario is for the studies "
            f"{', '.join(SCENARIO_STUDIES)}")


STUDY_OPTIONS: dict[str, frozenset[str]] = {
    "delay": frozenset({"taus"}) | _SCENARIO_OPTIONS,
    "alphas": frozenset({"gains", "delay_gains", "region_samples"}) | _SCENARIO_OPTIONS,
    "robustness": _SCENARIO_OPTIONS,
    "mismatch": frozenset({"taus", "cases"}),
    "jitter": frozenset({"probabilities", "tail_indices", "speed_factors", "steps", "modes"}),
}
"""The extra keyword options each study accepts (:func:`run_study` refuses others)."""


def run_study(
    name: str,
    out_dir: str | Path,
    *,
    rollouts: int | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
    progress: bool = False,
    **options: Any,
) -> StudyResult:
    """Run a shipped study (a key of :data:`STUDIES`) into ``out_dir``.

    Parameters
    ----------
    name : str
        A key of :data:`STUDIES`.
    out_dir : path
        Output folder (locked for the length of the study, see
        :func:`~delayshield.experiments.executors.output_lock`); the sweeps run in
        ``out_dir/sweeps/NAME``.
    rollouts : int, optional
        Initial states per configuration (default: the study's).
    workers, scheduler, resume, progress
        As for :func:`~delayshield.experiments.sweep.run_sweep`.
    **options
        The study's own options (:data:`STUDY_OPTIONS`): ``scenario``, ``low`` and ``high``
        for the studies of :data:`SCENARIO_STUDIES`; ``taus`` for ``delay``; ``gains``,
        ``delay_gains`` (the tuning grid) and ``region_samples`` for ``alphas``; ``taus``
        and ``cases`` for ``mismatch``; ``probabilities``, ``tail_indices``,
        ``speed_factors``, ``steps`` and ``modes`` for ``jitter``.

    Raises
    ------
    InvalidInputError
        For an unknown study, an option the study does not know (named in the message) or
        a bad ``rollouts``.
    SweepLockedError
        If another process works in ``out_dir``.
    """
    if name not in STUDIES:
        raise InvalidInputError(f"unknown study {name!r}; choose from {sorted(STUDIES)}")
    if name in SCENARIO_REFUSALS and _SCENARIO_OPTIONS & set(options):
        raise InvalidInputError(scenario_refusal(name))
    unknown = sorted(set(options) - STUDY_OPTIONS[name])
    if unknown:
        allowed = ", ".join(sorted(STUDY_OPTIONS[name])) or "none"
        raise InvalidInputError(
            f"study {name!r} does not know the option(s) {', '.join(unknown)} "
            f"(its options: {allowed})")
    if rollouts is not None and (isinstance(rollouts, bool) or not isinstance(rollouts, int)
                                 or rollouts < 1):
        raise InvalidInputError(f"rollouts must be a positive integer, got {rollouts!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    opts = {"workers": workers, "scheduler": scheduler, "resume": resume,
            "progress": progress, **options}
    with output_lock(out):
        return STUDIES[name](out, rollouts, opts)
