"""The shipped studies: ``delay``, ``alphas`` and ``robustness`` (``delayshield study NAME``).

Each study runs one or more sweeps (:mod:`delayshield.experiments.sweep`) and writes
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
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..baselines import AugmentedController
from ..errors import InvalidInputError
from .config import SweepConfig
from .executors import output_lock
from .sweep import run_sweep
from .tables import markdown_table, strict_json

__all__ = ["MARGIN_RULES", "MISMATCH_CASES", "STUDIES", "STUDY_OPTIONS", "StudyResult",
           "case_margins", "feasible_region_fraction", "mismatch_study", "run_study"]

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


def _finish(name: str, rows: list[dict[str, Any]], out: Path,
            figures: dict[str, Path]) -> StudyResult:
    study = {"study": name, "rows": rows}
    (out / "study.json").write_text(json.dumps(strict_json(study), indent=2) + "\n")
    (out / "study.md").write_text(f"# Study `{name}`\n\n" + markdown_table(rows))
    return StudyResult(name=name, rows=rows,
                       files={"json": out / "study.json", "md": out / "study.md", **figures})


# ------------------------------------------------------------------------------ delay
DELAY_TAUS = tuple(range(9))
"""The delay study's grid, ``tau = 0..8``."""
DELAY_MODES = ("compensated", "uncompensated", "augmented", "augmented_identity", "no_shield")


def delay_study(out: Path, rollouts: int | None, opts: dict[str, Any]) -> StudyResult:
    """Unicycle, tau = 0..8: compensated, uncompensated, both augmented variants, no_shield."""
    from ..plotting import plot_safety_heatmap, save

    cfg = SweepConfig(name="delay", scenario="unicycle", steps=600,
                      rollouts=rollouts or 200, seed=0, low=tuple(_LOW), high=tuple(_HIGH),
                      mode=DELAY_MODES, tau=tuple(opts.get("taus", DELAY_TAUS)))
    res = _sweep(cfg, out, opts)
    rows = [_row(a) for a in res.aggregates]
    figures = {
        "success": _curve(rows, "tau", "success_rate",
            title="delay study: success rate (safe, completed, task met) vs tau",
            path=out / "success_vs_tau.png"),
        "safety": _curve(rows, "tau", "safety_rate",
            title="delay study: safety rate vs tau (includes runs that stop or never "
                  "reach the obstacle)",
            path=out / "safety_vs_tau.png"),
        "completion": _curve(rows, "tau", "completion_rate",
            title="delay study: completion rate vs tau",
            path=out / "completion_vs_tau.png"),
        "heatmap": save(plot_safety_heatmap(res.rows, tau=max(cfg.tau), axes=(1, 2),
                                            labels=("y(0)", "theta(0)"), key="success",
                                            title="delay study: success fraction over "
                                                  f"x(0), tau={max(cfg.tau)}"),
                        out / "success_heatmap.png"),
    }
    return _finish("delay", rows, out, figures)


# ------------------------------------------------------------------------------ alphas
def feasible_region_fraction(
    mode: str, alpha: float, tau: int, samples: int = 400, seed: int = 0,
    delay_gain: float | None = None,
) -> float:
    """Fraction of sampled augmented states where the method has a permissive input.

    States ``x_tau = [x, v_1..v_tau]`` are drawn uniformly (position in ``[-2.5, 2.5]^2``,
    heading in ``[-pi, pi]``, inputs in ``[-10, 10]``). The proposed method counts those in
    ``C_hat_tau`` (eq. 15) with a permissive input at the predicted state; the augmented
    methods (``"augmented"``, with ``delay_gain`` if given, ``"augmented_identity"``) those
    in the augmented ``C_hat`` with a permissive input for its HOCBF of degree ``2 + tau``.
    A smaller fraction means a more conservative method.
    """
    from ..delay import in_induced_safe_set
    from ..shield import Shield
    from ..systems import unicycle
    from .rollouts import build_controller

    scenario = unicycle.make_scenario(alphas=(alpha, alpha))
    system, barrier = scenario.system, scenario.barriers[0]
    rng = np.random.default_rng([seed, int(alpha * 1000), tau])
    xs = np.column_stack([rng.uniform(-2.5, 2.5, (samples, 2)),
                          rng.uniform(-np.pi, np.pi, samples),
                          rng.uniform(-10.0, 10.0, (samples, tau))])
    ok = 0
    if mode == "compensated":
        shield = Shield(barrier, on_infeasible="best_effort")
        for x_tau in xs:
            if not in_induced_safe_set(barrier, x_tau):
                continue
            z = x_tau[:3]
            for v in x_tau[3:]:
                z = system.step(z, [v])
            ok += shield.filter(z, [0.0]).feasible
    else:
        ctrl = build_controller(scenario, mode, tau, backend="python",
                                on_infeasible="best_effort", delay_gain=delay_gain)
        assert isinstance(ctrl, AugmentedController)
        aug_shield = ctrl.augmented_shield
        aug_barrier = aug_shield.barriers[0]
        for x_tau in xs:
            if aug_barrier.in_safe_set(x_tau):
                ok += aug_shield.filter(x_tau, [0.0]).feasible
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
    common: dict[str, Any] = dict(scenario="unicycle", steps=600, rollouts=rollouts or 100,
                                  seed=1, low=tuple(_LOW), high=tuple(_HIGH), tau=(tau,),
                                  alphas=tuple((a, a) for a in gains))
    res = _sweep(SweepConfig(name="alphas", mode=("compensated", "augmented",
                                                  "augmented_identity"), **common), out, opts)
    tuning = _sweep(SweepConfig(name="alphas-tuning", mode=("augmented",), delay_gain=tune,
                                **common), out, opts)
    samples = opts.get("region_samples", 400)
    rows = []
    for agg in res.aggregates:
        a = agg["params"]["alphas"][0]
        n_alphas = 2 if agg["mode"] == "compensated" else 2 + tau
        region = feasible_region_fraction(agg["mode"], a, tau, samples=samples)
        rows.append(_row(agg, alpha=a, n_alphas=n_alphas, feasible_region_fraction=region))
    for a in gains:
        candidates = [t for t in tuning.aggregates if t["params"]["alphas"][0] == a]
        best = dict(_tuned(candidates))
        best["mode"] = "augmented_tuned"
        g = best["params"]["delay_gain"]
        region = feasible_region_fraction("augmented", a, tau, samples=samples, delay_gain=g)
        rows.append(_row(best, alpha=a, n_alphas=2 + tau, feasible_region_fraction=region,
                         tuning={str(c["params"]["delay_gain"]): c["success_rate"]
                                 for c in candidates}))
    figures = {
        "success": _curve(rows, "alpha", "success_rate",
            title="alphas study: success rate vs alpha (tau=2)",
            path=out / "success_vs_alpha.png"),
        "region": _curve(rows, "alpha", "feasible_region_fraction",
            title="alphas study: states with a permissive input",
            path=out / "feasible_region_vs_alpha.png"),
        "cost": _curve(rows, "alpha", "cost_per_step",
            title="alphas study: cost per step (stopped runs charged to the horizon)",
            path=out / "cost_vs_alpha.png"),
    }
    return _finish("alphas", rows, out, figures)


# ------------------------------------------------------------------------------ robustness
ROBUST_MARGIN = 0.005


def robustness_study(out: Path, rollouts: int | None, opts: dict[str, Any]) -> StudyResult:
    """Model mismatch in V, bounded disturbance, delay mismatch; with and without a margin."""
    n = rollouts or 100
    common: dict[str, Any] = dict(scenario="unicycle", steps=600, rollouts=n, seed=2,
                                  low=tuple(_LOW), high=tuple(_HIGH), mode=("compensated",),
                                  tau=(1,), margin=(0.0, ROBUST_MARGIN))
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
            title=f"robustness: success rate vs {factor} (tau=1)",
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
    would log); the margins are :func:`~delayshield.robust.robust_margin` over the same
    region.
    """
    from ..robust import estimate_model_error, robust_margin
    from ..systems import SCENARIOS

    case = MISMATCH_CASES[name]
    sc = SCENARIOS[name](mismatch=case["mismatch"])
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
    w = estimate_model_error(sc.system, (xs, us, nxt), warn=False).w

    def margin(tau: int) -> float:
        return float(robust_margin(sc.system, list(sc.barriers), w, tau, (low, high),
                                   input_region=(u_low, u_high)).delta)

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


STUDIES: dict[str, Callable[[Path, int | None, dict[str, Any]], StudyResult]] = {
    "delay": delay_study,
    "alphas": alphas_study,
    "robustness": robustness_study,
    "mismatch": mismatch_study,
}
"""The shipped studies by name (``delayshield study NAME``)."""

STUDY_OPTIONS: dict[str, frozenset[str]] = {
    "delay": frozenset({"taus"}),
    "alphas": frozenset({"gains", "delay_gains", "region_samples"}),
    "robustness": frozenset(),
    "mismatch": frozenset({"taus", "cases"}),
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
    """Run a shipped study (``delay``, ``alphas``, ``robustness``) into ``out_dir``.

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
        The study's own options (:data:`STUDY_OPTIONS`): ``taus`` for ``delay``; ``gains``,
        ``delay_gains`` (the tuning grid) and ``region_samples`` for ``alphas``.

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
