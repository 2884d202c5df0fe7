"""Parameter sweeps: grids and Monte Carlo over initial states and closed-loop settings.

A sweep is a cartesian grid of *configurations* (controller mode, delay ``tau``, alphas,
sampling period ``T``, model mismatch, disturbance bound, delay mismatch, robust margin)
times a set of *initial states* (uniform Monte Carlo or a grid). Each (configuration,
initial state) pair is one *rollout*; its result is one row of ``rollouts.csv``, appended as
soon as it is known, so an interrupted sweep resumes where it stopped (``resume=True``) and
loses nothing. Aggregates per configuration go to ``aggregates.json`` and
``aggregates.md``.

Rollouts run in local processes by default, in this process with ``workers=0``, or on a
Dask distributed cluster (``scheduler="local:N"`` or a scheduler address; extra ``dist``).
Every rollout's randomness (disturbance) is seeded by ``(seed, rollout)``, so results do not
depend on where or in which order rollouts run, and configurations that differ only in mode
or margin see the same noise realisations (paired comparisons).

Config file (TOML)::

    [sweep]
    name = "delay"
    scenario = "unicycle"        # unicycle | bicycle | double_integrator
    steps = 600
    rollouts = 200               # initial states per configuration (uniform kind)
    seed = 0

    [initial_states]
    kind = "uniform"             # or "grid"
    low = [-6.0, -1.0, -0.5]     # uniform: box of initial states
    high = [-3.0, 1.0, 0.5]
    # grid: base = [...] and axes = [[index, low, high, count], ...]

    [grid]                       # every key optional; lists are swept
    mode = ["compensated", "uncompensated", "augmented", "no_shield"]
    tau = [0, 1, 2]
    alphas = [[0.5, 0.5]]        # default: the scenario's own (also for T and steps)
    T = [0.05]
    mismatch = [1.0]             # plant parameter factor (unicycle: speed V)
    disturbance = [0.0]          # bound of a uniform additive state disturbance per step
    delay_mismatch = [0]         # plant delay = tau + delay_mismatch
    margin = [0.0]               # robust margin delta
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import os
import tomllib
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import DelayShieldError, InvalidInputError, SweepConfigError

__all__ = [
    "MODES",
    "Configuration",
    "SweepConfig",
    "SweepResult",
    "aggregate",
    "run_rollouts",
    "run_sweep",
]

MODES = ("compensated", "uncompensated", "augmented", "no_shield")
ROW_FIELDS = (
    "config_id", "rollout", "mode", "tau", "alphas", "T", "mismatch", "disturbance",
    "delay_mismatch", "margin", "x0", "steps", "stop_reason", "safe", "feasible", "min_h",
    "shield_active_fraction", "tracking_cost", "converge_time",
)
_SWEEP_KEYS = {"name", "scenario", "steps", "rollouts", "seed"}
_STATE_KEYS = {"kind", "low", "high", "base", "axes"}
_GRID_KEYS = {"mode", "tau", "alphas", "T", "mismatch", "disturbance", "delay_mismatch",
              "margin"}


@dataclass(frozen=True, kw_only=True)
class Configuration:
    """One point of the sweep grid (every rollout of it shares these settings)."""

    config_id: int
    scenario: str
    mode: str
    tau: int
    alphas: tuple[float, ...]
    T: float
    mismatch: float
    disturbance: float
    delay_mismatch: int
    margin: float
    steps: int

    def params(self) -> dict[str, Any]:
        """The swept parameters other than mode and tau (for study rows)."""
        return {"alphas": list(self.alphas), "T": self.T, "mismatch": self.mismatch,
                "disturbance": self.disturbance, "delay_mismatch": self.delay_mismatch,
                "margin": self.margin}


def _require(cond: bool, key: str, message: str) -> None:
    if not cond:
        raise SweepConfigError(f"sweep config: {key}: {message}")


def _float_list(value: Any, key: str) -> list[float]:
    items = value if isinstance(value, list) else [value]
    _require(len(items) > 0, key, "must not be empty")
    out = []
    for v in items:
        _require(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
                 key, f"expected finite numbers, got {v!r}")
        out.append(float(v))
    return out


@dataclass(frozen=True, kw_only=True)
class SweepConfig:
    """A validated sweep: grid of configurations times initial states.

    Build it with :meth:`from_toml` / :meth:`from_dict` (which name the bad key on error) or
    directly with keywords.
    """

    name: str = "sweep"
    scenario: str = "unicycle"
    steps: int | None = None
    rollouts: int = 20
    seed: int = 0
    state_kind: str = "uniform"
    low: tuple[float, ...] | None = None
    high: tuple[float, ...] | None = None
    base: tuple[float, ...] | None = None
    axes: tuple[tuple[int, float, float, int], ...] = ()
    mode: tuple[str, ...] = ("compensated",)
    tau: tuple[int, ...] = (1,)
    alphas: tuple[tuple[float, ...], ...] = ()
    T: tuple[float, ...] = ()
    mismatch: tuple[float, ...] = (1.0,)
    disturbance: tuple[float, ...] = (0.0,)
    delay_mismatch: tuple[int, ...] = (0,)
    margin: tuple[float, ...] = (0.0,)
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from ..systems import SCENARIOS

        _require(isinstance(self.scenario, str) and self.scenario in SCENARIOS,
                 "sweep.scenario",
                 f"unknown scenario {self.scenario!r}; choose from {sorted(SCENARIOS)}")
        _require(self.steps is None or (isinstance(self.steps, int) and self.steps > 0),
                 "sweep.steps", f"expected a positive integer, got {self.steps!r}")
        _require(isinstance(self.rollouts, int) and self.rollouts > 0, "sweep.rollouts",
                 f"expected a positive integer, got {self.rollouts!r}")
        _require(isinstance(self.seed, int) and self.seed >= 0, "sweep.seed",
                 f"expected a non-negative integer, got {self.seed!r}")
        _require(self.state_kind in ("uniform", "grid"), "initial_states.kind",
                 f"expected 'uniform' or 'grid', got {self.state_kind!r}")
        for key in ("mode", "tau", "mismatch", "disturbance", "delay_mismatch", "margin"):
            _require(len(getattr(self, key)) > 0, f"grid.{key}", "must not be empty")
        for m in self.mode:
            _require(m in MODES, "grid.mode", f"unknown mode {m!r}; choose from {MODES}")
        for key in ("tau", "delay_mismatch"):
            for t in getattr(self, key):
                _require(isinstance(t, int) and not isinstance(t, bool) and t >= 0,
                         f"grid.{key}", f"expected non-negative integers, got {t!r}")
        if any(d > 0 for d in self.delay_mismatch):
            _require(all(t > 0 for t in self.tau), "grid.delay_mismatch",
                     "a plant delay longer than the controller's needs tau >= 1 (the "
                     "controller has no initial inputs to fill the plant's buffer at tau = 0)")
        for period in self.T:
            _require(period > 0, "grid.T", f"expected positive sampling periods, got {period!r}")
        for key in ("disturbance", "margin"):
            for v in getattr(self, key):
                _require(v >= 0, f"grid.{key}", f"expected values >= 0, got {v!r}")
        for v in self.mismatch:
            _require(v > 0, "grid.mismatch", f"expected positive factors, got {v!r}")
        default = SCENARIOS[self.scenario]()
        degree = default.barriers[0].relative_degree
        for a in self.alphas:
            _require(len(a) == degree and all(0.0 < v <= 1.0 for v in a), "grid.alphas",
                     f"scenario {self.scenario!r} needs {degree} gains in (0, 1] per entry, "
                     f"got {list(a)!r}")
        n_x = default.x0.size
        for key in ("low", "high", "base"):
            value = getattr(self, key)
            _require(value is None or len(value) == n_x, f"initial_states.{key}",
                     f"expected {n_x} numbers for scenario {self.scenario!r}, got {value!r}")
        if self.low is not None and self.high is not None:
            _require(all(lo <= hi for lo, hi in zip(self.low, self.high, strict=True)),
                     "initial_states.low/high", "need low <= high componentwise")
        for idx, _lo, _hi, count in self.axes:
            _require(0 <= idx < n_x and count > 0, "initial_states.axes",
                     f"index {idx} must be in 0..{n_x - 1} and count positive")
        if self.state_kind == "grid":
            _require(len(self.axes) > 0, "initial_states.axes", "a grid needs at least one axis")

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_toml(cls, path: str | Path) -> SweepConfig:
        """Read and validate a TOML sweep file."""
        try:
            data = tomllib.loads(Path(path).read_text())
        except OSError as exc:
            raise SweepConfigError(f"sweep config: cannot read {path}: {exc}") from None
        except tomllib.TOMLDecodeError as exc:
            raise SweepConfigError(f"sweep config: {path} is not valid TOML: {exc}") from None
        return cls.from_dict(data)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SweepConfig:
        """Validate a parsed configuration (the TOML structure) and build the sweep."""
        try:
            return cls._from_dict(data)
        except SweepConfigError:
            raise
        except (TypeError, ValueError, AttributeError, KeyError) as exc:
            raise SweepConfigError(f"sweep config: malformed value ({exc})") from None

    @classmethod
    def _from_dict(cls, data: Mapping[str, Any]) -> SweepConfig:
        _require(isinstance(data, Mapping), "(top level)", "expected tables")
        for section in ("sweep", "initial_states", "grid"):
            _require(isinstance(data.get(section, {}), Mapping), section,
                     "expected a table ([section])")
        unknown = set(data) - {"sweep", "initial_states", "grid"}
        _require(not unknown, ", ".join(sorted(unknown)), "unknown section (expected sweep, "
                 "initial_states, grid)")
        sweep = dict(data.get("sweep", {}))
        states = dict(data.get("initial_states", {}))
        grid = dict(data.get("grid", {}))
        for section, keys, allowed in (("sweep", sweep, _SWEEP_KEYS),
                                       ("initial_states", states, _STATE_KEYS),
                                       ("grid", grid, _GRID_KEYS)):
            bad = set(keys) - allowed
            _require(not bad, f"{section}.{sorted(bad)[0]}" if bad else section,
                     f"unknown key (allowed: {', '.join(sorted(allowed))})")
        kw: dict[str, Any] = {}
        for key in ("name", "scenario"):
            if key in sweep:
                _require(isinstance(sweep[key], str), f"sweep.{key}", "expected a string")
                kw[key] = sweep[key]
        for key in ("steps", "rollouts", "seed"):
            if key in sweep:
                _require(isinstance(sweep[key], int) and not isinstance(sweep[key], bool),
                         f"sweep.{key}", f"expected an integer, got {sweep[key]!r}")
                kw[key] = sweep[key]
        if "kind" in states:
            kw["state_kind"] = states["kind"]
        for key in ("low", "high", "base"):
            if key in states:
                kw[key] = tuple(_float_list(states[key], f"initial_states.{key}"))
        if "axes" in states:
            axes = []
            _require(isinstance(states["axes"], list), "initial_states.axes",
                     "expected a list of [index, low, high, count]")
            for ax in states["axes"]:
                _require(isinstance(ax, list) and len(ax) == 4 and isinstance(ax[0], int)
                         and isinstance(ax[3], int) and ax[3] > 0
                         and all(isinstance(v, (int, float)) for v in ax[1:3]),
                         "initial_states.axes",
                         f"expected [index, low, high, count] entries, got {ax!r}")
                axes.append((int(ax[0]), float(ax[1]), float(ax[2]), int(ax[3])))
            kw["axes"] = tuple(axes)
        if "mode" in grid:
            modes = grid["mode"] if isinstance(grid["mode"], list) else [grid["mode"]]
            _require(all(isinstance(m, str) for m in modes), "grid.mode", "expected strings")
            kw["mode"] = tuple(modes)
        for key in ("tau", "delay_mismatch"):
            if key in grid:
                vals = grid[key] if isinstance(grid[key], list) else [grid[key]]
                _require(all(isinstance(v, int) and not isinstance(v, bool) for v in vals),
                         f"grid.{key}", f"expected integers, got {vals!r}")
                kw[key] = tuple(vals)
        for key in ("T", "mismatch", "disturbance", "margin"):
            if key in grid:
                kw[key] = tuple(_float_list(grid[key], f"grid.{key}"))
        if "alphas" in grid:
            vals = grid["alphas"]
            _require(isinstance(vals, list) and len(vals) > 0, "grid.alphas",
                     "expected a list of lists")
            if all(isinstance(v, (int, float)) for v in vals):
                vals = [vals]
            kw["alphas"] = tuple(tuple(_float_list(v, "grid.alphas")) for v in vals)
        return cls(**kw)

    # ------------------------------------------------------------------ expansion
    def configurations(self) -> list[Configuration]:
        """The grid, in a fixed order (``config_id`` is the position)."""
        from ..systems import SCENARIOS

        default = SCENARIOS[self.scenario]()
        alpha_grid = self.alphas or (tuple(default.alphas or ()),)
        periods = self.T or (float(default.T or 0.0),)
        steps = self.steps if self.steps is not None else default.steps
        out = []
        combos = itertools.product(self.mode, self.tau, alpha_grid, periods, self.mismatch,
                                   self.disturbance, self.delay_mismatch, self.margin)
        for k, (mode, tau, alphas, t, mis, dist, dmis, margin) in enumerate(combos):
            out.append(Configuration(config_id=k, scenario=self.scenario, mode=mode, tau=tau,
                                     alphas=alphas, T=t, mismatch=mis, disturbance=dist,
                                     delay_mismatch=dmis, margin=margin, steps=steps))
        return out

    def initial_states(self) -> NDArray[np.float64]:
        """``(rollouts, n_x)`` initial states (uniform: seeded; grid: cartesian)."""
        from ..systems import SCENARIOS

        x0 = SCENARIOS[self.scenario]().x0
        n_x = x0.size
        if self.state_kind == "uniform":
            low = np.asarray(self.low if self.low is not None else x0, dtype=float)
            high = np.asarray(self.high if self.high is not None else x0, dtype=float)
            _require(low.shape == (n_x,) and high.shape == (n_x,), "initial_states.low/high",
                     f"expected {n_x} numbers each")
            _require(bool(np.all(low <= high)), "initial_states.low/high", "need low <= high")
            rng = np.random.default_rng([self.seed, 7919])
            return rng.uniform(low, high, size=(self.rollouts, n_x))
        base = np.asarray(self.base if self.base is not None else x0, dtype=float)
        _require(base.shape == (n_x,), "initial_states.base", f"expected {n_x} numbers")
        _require(len(self.axes) > 0, "initial_states.axes", "a grid needs at least one axis")
        for idx, *_ in self.axes:
            _require(0 <= idx < n_x, "initial_states.axes", f"index {idx} out of range")
        values = [np.linspace(lo, hi, n) for _, lo, hi, n in self.axes]
        points = []
        for combo in itertools.product(*values):
            x = base.copy()
            for (idx, *_), v in zip(self.axes, combo, strict=True):
                x[idx] = v
            points.append(x)
        return np.asarray(points)

    def fingerprint(self) -> str:
        """A hash of the configuration (a resumed sweep must match it)."""
        payload = json.dumps(asdict(self), sort_keys=True, default=str)
        return hashlib.sha256(payload.encode()).hexdigest()[:16]


# ---------------------------------------------------------------------------- rollouts
def _disturbance(bound: float, seed: int, rollout: int,
                 n_x: int) -> Callable[[int, NDArray[np.float64]], NDArray[np.float64]] | None:
    """Uniform disturbance in ``[-bound, bound]^n_x`` per step.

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
    the same rows. A top-level function (picklable) so that processes and Dask workers can run it.
    """
    from ..controller import SafeController
    from ..shield import Shield
    from ..simulate import simulate
    from ..systems import SCENARIOS
    from .batch import batch_supported, simulate_batch

    sc = SCENARIOS[config.scenario](T=config.T, alphas=config.alphas, mismatch=config.mismatch)
    shield = Shield(sc.barriers, margin=config.margin)
    plant = sc.plant_system
    ctrl = SafeController(sc.system, sc.barriers, sc.nominal, delay=config.tau,
                          mode=config.mode, shield=shield,  # type: ignore[arg-type]
                          trace_nominal=config.mode in ("compensated", "uncompensated"))
    x0s = np.asarray(x0s, dtype=float).reshape(len(rollout_ids), -1)
    plant_delay = config.tau + config.delay_mismatch
    disturbances = [_disturbance(config.disturbance, seed, int(rid), x0.size)
                    for x0, rid in zip(x0s, rollout_ids, strict=True)]

    def base_row(x0: NDArray[np.float64], rid: int) -> dict[str, Any]:
        return {
            "config_id": config.config_id, "rollout": int(rid), "mode": config.mode,
            "tau": config.tau, "alphas": json.dumps(list(config.alphas)), "T": config.T,
            "mismatch": config.mismatch, "disturbance": config.disturbance,
            "delay_mismatch": config.delay_mismatch, "margin": config.margin,
            "x0": json.dumps([float(v) for v in x0]),
        }

    def not_started(x0: NDArray[np.float64], error: str) -> dict[str, Any]:
        # no chained-permissive initial inputs, or x0 outside C_hat: the run never starts
        h0 = float(min(b.h(x0) for b in sc.barriers))
        return {"steps": 0, "stop_reason": f"not_started:{error}", "safe": h0 >= -1e-9,
                "feasible": False, "min_h": h0,
                "shield_active_fraction": 0.0, "tracking_cost": float("nan"),
                "converge_time": None}

    def finished(states: NDArray[np.float64], h: NDArray[np.float64],
                 active: NDArray[np.bool_], reason: str) -> dict[str, Any]:
        return {
            "steps": int(active.size), "stop_reason": reason,
            "safe": not bool(np.any(h < -1e-9)), "feasible": reason == "completed",
            "min_h": float(np.min(h)),
            "shield_active_fraction": float(np.mean(active)) if active.size else 0.0,
            "tracking_cost": sc.tracking_cost(states) if sc.tracking_cost else float("nan"),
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
                                    out.stop_reason[k]))
            rows.append(row)
        return rows
    for k, (x0, rid) in enumerate(zip(x0s, rollout_ids, strict=True)):
        row = base_row(x0, rid)
        try:
            traj = simulate(plant, ctrl, x0, config.steps, plant_delay,
                            disturbance=disturbances[k])
        except DelayShieldError as exc:
            row.update(not_started(x0, type(exc).__name__))
            rows.append(row)
            continue
        row.update(finished(traj.states, traj.h, traj.shield_active, traj.stop_reason))
        rows.append(row)
    return rows


# ---------------------------------------------------------------------------- storage
def _read_rows(path: Path) -> list[dict[str, Any]]:
    """Rows of a (possibly interrupted) CSV; a torn last line is dropped from the file."""
    if not path.exists():
        return []
    text = path.read_text()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
        path.write_text(text)
    rows = list(csv.DictReader(text.splitlines()))
    return [_parse_row(r) for r in rows]


def _parse_row(raw: Mapping[str, str]) -> dict[str, Any]:
    def num(v: str) -> float:
        return float(v) if v not in ("", "None") else float("nan")

    return {
        "config_id": int(raw["config_id"]), "rollout": int(raw["rollout"]), "mode": raw["mode"],
        "tau": int(raw["tau"]), "alphas": raw["alphas"], "T": float(raw["T"]),
        "mismatch": float(raw["mismatch"]), "disturbance": float(raw["disturbance"]),
        "delay_mismatch": int(raw["delay_mismatch"]), "margin": float(raw["margin"]),
        "x0": raw["x0"], "steps": int(raw["steps"]), "stop_reason": raw["stop_reason"],
        "safe": raw["safe"] == "True", "feasible": raw["feasible"] == "True",
        "min_h": num(raw["min_h"]), "shield_active_fraction": num(raw["shield_active_fraction"]),
        "tracking_cost": num(raw["tracking_cost"]),
        "converge_time": None if raw["converge_time"] in ("", "None") else
        int(raw["converge_time"]),
    }


class _RowWriter:
    def __init__(self, path: Path) -> None:
        new = not path.exists() or path.stat().st_size == 0
        self._file = path.open("a", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=ROW_FIELDS)
        if new:
            self._writer.writeheader()
            self._flush()

    def _flush(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())

    def write(self, rows: Iterable[Mapping[str, Any]]) -> None:
        for row in rows:
            self._writer.writerow({k: row[k] for k in ROW_FIELDS})
        self._flush()

    def close(self) -> None:
        self._file.close()


# ---------------------------------------------------------------------------- aggregation
def aggregate(rows: Iterable[Mapping[str, Any]],
              configs: Sequence[Configuration]) -> list[dict[str, Any]]:
    """Per-configuration summary (the study ROW format plus extras)."""
    by_id: dict[int, list[Mapping[str, Any]]] = {}
    for r in rows:
        by_id.setdefault(int(r["config_id"]), []).append(r)
    out = []
    for cfg in configs:
        group = by_id.get(cfg.config_id, [])
        if not group:
            continue
        costs = [r["tracking_cost"] for r in group if math.isfinite(r["tracking_cost"])]
        conv = [r["converge_time"] for r in group if r["converge_time"] is not None]
        out.append({
            "config_id": cfg.config_id, "mode": cfg.mode, "tau": cfg.tau, "params": cfg.params(),
            "rollouts": len(group),
            "safety_rate": float(np.mean([bool(r["safe"]) for r in group])),
            "feasibility_rate": float(np.mean([bool(r["feasible"]) for r in group])),
            "shield_active_fraction": float(np.mean([r["shield_active_fraction"] for r in group])),
            "min_h": float(np.min([r["min_h"] for r in group])),
            "tracking_cost": float(np.mean(costs)) if costs else float("nan"),
            "converged_rate": len(conv) / len(group),
            "converge_time": float(np.mean(conv)) if conv else None,
        })
    return out


def strict_json(value: Any) -> Any:
    """``value`` with NaN and infinities replaced by ``None`` (strict JSON has neither)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    return value


def markdown_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The aggregates as a Markdown table (parameters shown only where they vary)."""
    head = ("| mode | tau | params | rollouts | safety | feasibility | shield active | min h | "
            "tracking cost |\n|---|---|---|---|---|---|---|---|---|\n")
    keys = [k for k in (rows[0]["params"] if rows else {})
            if len({json.dumps(r["params"].get(k), default=str) for r in rows}) > 1]
    lines = []
    for r in rows:
        params = ", ".join(f"{k}={r['params'][k]}" for k in keys) or "-"
        lines.append(f"| {r['mode']} | {r['tau']} | {params} | {r['rollouts']} | "
                     f"{r['safety_rate']:.3f} | {r['feasibility_rate']:.3f} | "
                     f"{r['shield_active_fraction']:.3f} | {r['min_h']:.3g} | "
                     f"{r['tracking_cost']:.4g} |")
    return head + "\n".join(lines) + "\n"


@dataclass(frozen=True, kw_only=True)
class SweepResult:
    """Where a sweep wrote its files and what it found."""

    out_dir: Path
    rows: list[dict[str, Any]]
    aggregates: list[dict[str, Any]]
    configurations: list[Configuration]
    skipped: int


# ---------------------------------------------------------------------------- execution
def _chunks(items: Sequence[int], size: int) -> Iterator[list[int]]:
    for i in range(0, len(items), size):
        yield list(items[i : i + size])


def run_sweep(
    config: SweepConfig,
    out_dir: str | Path,
    *,
    resume: bool = False,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = False,
    chunk_size: int = 10,
    max_rollouts: int | None = None,
) -> SweepResult:
    """Run (or resume) a sweep; rows are appended to ``out_dir/rollouts.csv`` as they finish.

    Parameters
    ----------
    config : SweepConfig
    out_dir : path
        Output folder: ``rollouts.csv``, ``sweep.json`` (fingerprint), ``aggregates.json``,
        ``aggregates.md``.
    resume : bool
        Keep the rows already in ``rollouts.csv`` and run only the missing rollouts. Without
        it an existing ``rollouts.csv`` is an error (nothing is overwritten silently).
    workers : int, optional
        Local processes (default: the number of CPUs); ``0`` runs in this process.
    scheduler : str, optional
        ``"local:N"`` starts a Dask ``LocalCluster`` with ``N`` workers; any other string is
        the address of a running Dask scheduler. Needs the ``dist`` extra.
    progress : bool
        Show a progress bar (tqdm) on standard error.
    chunk_size : int
        Rollouts per task.
    max_rollouts : int, optional
        Stop after this many new rollouts (for tests and partial runs).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, meta_path = out / "rollouts.csv", out / "sweep.json"
    fingerprint = config.fingerprint()
    if csv_path.exists() and not resume:
        raise InvalidInputError(
            f"{csv_path} exists: pass resume=True (--resume) to continue it, or use a new folder"
        )
    if resume and csv_path.exists() and not meta_path.exists():
        raise InvalidInputError(
            f"cannot resume: {csv_path} exists but {meta_path.name} is missing, so its "
            "configuration cannot be checked"
        )
    if resume and meta_path.exists():
        meta = json.loads(meta_path.read_text())
        if meta.get("fingerprint") != fingerprint:
            raise InvalidInputError(
                f"cannot resume: {out} holds a sweep with another configuration "
                f"({meta.get('fingerprint')} != {fingerprint})"
            )
    meta_path.write_text(json.dumps({"name": config.name, "fingerprint": fingerprint,
                                     "config": asdict(config)}, indent=2, default=str) + "\n")
    configs = config.configurations()
    x0s = config.initial_states()
    done_rows = _read_rows(csv_path) if resume else []
    done = {(r["config_id"], r["rollout"]) for r in done_rows}
    tasks: list[tuple[Configuration, list[int]]] = []
    for cfg in configs:
        todo = [k for k in range(len(x0s)) if (cfg.config_id, k) not in done]
        tasks.extend((cfg, chunk) for chunk in _chunks(todo, chunk_size))
    if max_rollouts is not None:
        limited, budget = [], max_rollouts
        for cfg, chunk in tasks:
            if budget <= 0:
                break
            limited.append((cfg, chunk[:budget]))
            budget -= len(chunk[:budget])
        tasks = limited
    total = sum(len(c) for _, c in tasks)
    writer = _RowWriter(csv_path)
    bar = _progress_bar(total, config.name) if progress else None
    new_rows: list[dict[str, Any]] = []
    try:
        for rows in _execute(tasks, x0s, config.seed, workers, scheduler):
            writer.write(rows)
            new_rows.extend(rows)
            if bar is not None:
                bar.update(len(rows))
    finally:
        writer.close()
        if bar is not None:
            bar.close()
    all_rows = done_rows + new_rows
    all_rows.sort(key=lambda r: (r["config_id"], r["rollout"]))
    aggregates = aggregate(all_rows, configs)
    (out / "aggregates.json").write_text(json.dumps(strict_json(aggregates), indent=2) + "\n")
    (out / "aggregates.md").write_text(markdown_table(aggregates))
    return SweepResult(out_dir=out, rows=all_rows, aggregates=aggregates,
                       configurations=configs, skipped=len(done_rows))


def _progress_bar(total: int, name: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc=name, unit="rollout")


def _execute(
    tasks: list[tuple[Configuration, list[int]]],
    x0s: NDArray[np.float64],
    seed: int,
    workers: int | None,
    scheduler: str | None,
) -> Iterator[list[dict[str, Any]]]:
    if not tasks:
        return
    if scheduler is not None:
        yield from _execute_dask(tasks, x0s, seed, scheduler)
        return
    n = (os.cpu_count() or 1) if workers is None else workers
    if n == 0 or len(tasks) == 1:
        for cfg, chunk in tasks:
            yield run_rollouts(cfg, x0s[chunk], chunk, seed)
        return
    with ProcessPoolExecutor(max_workers=n) as pool:
        futures = [pool.submit(run_rollouts, cfg, x0s[chunk], chunk, seed)
                   for cfg, chunk in tasks]
        for fut in as_completed(futures):
            yield fut.result()


def _execute_dask(
    tasks: list[tuple[Configuration, list[int]]],
    x0s: NDArray[np.float64],
    seed: int,
    scheduler: str,
) -> Iterator[list[dict[str, Any]]]:
    try:
        from dask.distributed import Client, LocalCluster
        from dask.distributed import as_completed as dask_completed
    except ImportError:
        raise InvalidInputError(
            "scheduler= needs Dask distributed: pip install 'delayshield[dist]'"
        ) from None
    cluster = None
    if scheduler.startswith("local:"):
        try:
            n = int(scheduler.split(":", 1)[1])
            if n < 1:
                raise ValueError(n)
        except ValueError:
            raise InvalidInputError(
                f"scheduler 'local:N' needs an integer N >= 1, got {scheduler!r}"
            ) from None
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    else:
        client = Client(scheduler)
    try:
        futures = [client.submit(run_rollouts, cfg, x0s[chunk], chunk, seed, pure=False)
                   for cfg, chunk in tasks]
        for fut in dask_completed(futures):
            yield fut.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
