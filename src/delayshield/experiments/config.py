"""The sweep file: schema, validation, expansion into configurations, fingerprint.

A sweep is a cartesian grid of *configurations* (controller mode, delay ``tau``, alphas,
sampling period ``T``, model mismatch, disturbance bound, delay mismatch, robust margin)
times a set of *initial states* (uniform Monte Carlo or a grid). Config file (TOML)::

    [sweep]
    name = "delay"
    scenario = "unicycle"        # a key of delayshield.systems.SCENARIOS, or your own
                                 # "MODULE:FUNCTION" / "FILE.py:FUNCTION" (a relative FILE
                                 # is relative to this file's folder)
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
    delay_gain = [0.5, 1.0]      # mode "augmented" only: Linear(g) on its tau delay levels

A scenario of your own (:func:`delayshield.systems.resolve_scenario`) is called with the
keywords the grid sets: ``T`` when ``grid.T`` is given, ``alphas`` when ``grid.alphas`` is,
``mismatch`` when ``grid.mismatch`` is not ``[1.0]``; a function without such a parameter is
refused, naming the key. Keywords the grid does not set are left out for a function that does
not take them (its defaults apply). The spec is stored with a file's path made absolute, so
that worker processes resolve it wherever they run.

Every value is checked when the configuration is built, before any file is written: types
(counts must be integers, ``1e9`` is a float and refused), finiteness (TOML allows ``nan``
and ``inf``), ranges, and the size limits of :mod:`delayshield.limits` (``steps``, the
number of rollouts of the grid, the points of a state grid, the delays). Each error names
the offending key.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import numbers
import tomllib
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import DelayShieldError, SweepConfigError
from ..limits import check_size
from ..systems import Scenario
from ..systems._resolve import (
    ScenarioFactory,
    ScenarioFileNotFoundError,
    ScenarioSpecError,
    normalize_scenario_spec,
    resolve_scenario,
)

__all__ = ["MODES", "STEPS_PER_SECOND", "Configuration", "SweepConfig", "SweepConfigError",
           "cost_estimate"]

MODES = ("compensated", "uncompensated", "augmented", "augmented_identity", "no_shield")
"""The controller modes a sweep can run (see :func:`.rollouts.build_controller`)."""

_SWEEP_KEYS = {"name", "scenario", "steps", "rollouts", "seed"}
_STATE_KEYS = {"kind", "low", "high", "base", "axes"}
_GRID_KEYS = {"mode", "tau", "alphas", "T", "mismatch", "disturbance", "delay_mismatch",
              "margin", "delay_gain"}

STEPS_PER_SECOND = 1e6
"""Rough throughput of vectorised rollouts on one core, for the cost estimates."""
_ROW_BYTES = 1_000  # one result row, parsed, in memory (the CSV line is about 300 bytes)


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
    delay_gain: float | None = None

    def params(self) -> dict[str, Any]:
        """The swept parameters other than mode and tau (for study rows)."""
        return {"alphas": list(self.alphas), "T": self.T, "mismatch": self.mismatch,
                "disturbance": self.disturbance, "delay_mismatch": self.delay_mismatch,
                "margin": self.margin, "delay_gain": self.delay_gain}


# ---------------------------------------------------------------------------- checks
def _require(cond: bool, key: str, message: str) -> None:
    if not cond:
        raise SweepConfigError(f"sweep config: {key}: {message}")


def _is_int(v: Any) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _int(v: Any, key: str, *, minimum: int) -> int:
    """An integer ``>= minimum``; a float (``1e9``, ``2.0``) is refused by name."""
    if isinstance(v, float) and v.is_integer():
        raise SweepConfigError(
            f"sweep config: {key}: expected an integer, got the float {v!r} (write "
            f"{int(v)} without a decimal point or exponent)")
    _require(_is_int(v), key, f"expected an integer, got {v!r}")
    _require(int(v) >= minimum, key, f"expected an integer >= {minimum}, got {v!r}")
    return int(v)


def _real(v: Any, key: str, *, low: float = -math.inf, high: float = math.inf,
          open_low: bool = False) -> float:
    """A finite number in ``[low, high]`` (``(low, high]`` with ``open_low``)."""
    _require(_is_number(v), key, f"expected a number, got {v!r}")
    x = float(v)
    _require(math.isfinite(x), key, f"expected a finite number, got {v!r}")
    ok = (x > low if open_low else x >= low) and x <= high
    if not ok:
        lo = "(" if open_low else "["
        hi = "]" if math.isfinite(high) else ")"
        raise SweepConfigError(
            f"sweep config: {key}: expected a value in {lo}{low:g}, {high:g}{hi}, got {v!r}")
    return x


def _listify(value: Any) -> list[Any]:
    return value if isinstance(value, list) else [value]


def _plural(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 2 * 3600:
        return f"{seconds / 60:.0f} min"
    if seconds < 2 * 86400:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.0f} days"


def _size(n_bytes: float) -> str:
    for unit, scale in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n_bytes >= scale:
            return f"{n_bytes / scale:.1f} {unit}"
    return f"{n_bytes / 1e3:.0f} kB"


def cost_estimate(rollouts: int, steps: int) -> str:
    """A rough cost of ``rollouts`` rollouts of ``steps`` steps (time and result memory)."""
    seconds = rollouts * steps / STEPS_PER_SECOND
    return (f"about {_duration(seconds)} at ~{STEPS_PER_SECOND:.0e} steps/s and "
            f"{_size(rollouts * _ROW_BYTES)} of result rows")


def _scenario_factory(spec: str) -> ScenarioFactory:
    """The factory of ``sweep.scenario``; errors name the key (a missing file stays an
    ``OSError``, exit code 4)."""
    try:
        return resolve_scenario(spec)
    except ScenarioFileNotFoundError as exc:
        raise ScenarioFileNotFoundError(f"sweep config: sweep.scenario: {exc}") from exc
    except ScenarioSpecError as exc:
        raise SweepConfigError(f"sweep config: sweep.scenario: {exc}") from exc


def _build(factory: ScenarioFactory, key: str, **kwargs: Any) -> Scenario:
    try:
        return factory(**kwargs)
    except ScenarioSpecError as exc:
        raise SweepConfigError(f"sweep config: {key}: {exc}") from exc


# ---------------------------------------------------------------------------- schema
@dataclass(frozen=True, kw_only=True)
class SweepConfig:
    """A validated sweep: grid of configurations times initial states.

    Build it with :meth:`from_toml` / :meth:`from_dict` (which name the bad key on error) or
    directly with keywords; both are validated the same way.

    Raises
    ------
    SweepConfigError
        For a malformed or out-of-range value (the message names the key).
    SizeLimitError
        For a sweep above the size limits of :mod:`delayshield.limits` (outside
        :func:`~delayshield.limits.allow_large`).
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
    delay_gain: tuple[float, ...] = ()
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _require(isinstance(self.name, str), "sweep.name", f"expected a string, got "
                 f"{self.name!r}")
        _require(isinstance(self.scenario, str), "sweep.scenario",
                 f"expected a string, got {self.scenario!r}")
        try:
            spec = normalize_scenario_spec(self.scenario)
        except ScenarioSpecError as exc:
            raise SweepConfigError(f"sweep config: sweep.scenario: {exc}") from None
        object.__setattr__(self, "scenario", spec)  # a file's path absolute, for workers
        factory = _scenario_factory(spec)
        if self.steps is not None:
            _int(self.steps, "sweep.steps", minimum=1)
        _int(self.rollouts, "sweep.rollouts", minimum=1)
        _int(self.seed, "sweep.seed", minimum=0)
        _require(self.state_kind in ("uniform", "grid"), "initial_states.kind",
                 f"expected 'uniform' or 'grid', got {self.state_kind!r}")
        for key in ("mode", "tau", "mismatch", "disturbance", "delay_mismatch", "margin"):
            _require(len(getattr(self, key)) > 0, f"grid.{key}", "must not be empty")
        for m in self.mode:
            _require(m in MODES, "grid.mode", f"unknown mode {m!r}; choose from {MODES}")
        for key in ("tau", "delay_mismatch"):
            for t in getattr(self, key):
                _int(t, f"grid.{key}", minimum=0)
                check_size("delay", int(t), what=f"grid.{key}")
        check_size("delay", max(self.tau) + max(self.delay_mismatch),
                   what="grid.tau + grid.delay_mismatch (the plant's delay)")
        if any(d > 0 for d in self.delay_mismatch):
            _require(all(t > 0 for t in self.tau), "grid.delay_mismatch",
                     "a plant delay longer than the controller's needs tau >= 1 (the "
                     "controller has no initial inputs to fill the plant's buffer at tau = 0)")
        for period in self.T:
            _real(period, "grid.T", low=0.0, open_low=True)
        for key in ("disturbance", "margin"):
            for v in getattr(self, key):
                _real(v, f"grid.{key}", low=0.0)
        for v in self.mismatch:
            _real(v, "grid.mismatch", low=0.0, open_low=True)
        for v in self.delay_gain:
            _real(v, "grid.delay_gain", low=0.0, high=1.0, open_low=True)
        if self.delay_gain:
            _require(set(self.mode) == {"augmented"}, "grid.delay_gain",
                     f"applies to mode 'augmented' only, got modes {list(self.mode)}")
        for key in ("low", "high", "base"):
            value = getattr(self, key)
            if value is not None:
                for v in value:
                    _real(v, f"initial_states.{key}")
        for k, ax in enumerate(self.axes):
            akey = f"initial_states.axes[{k}]"
            _require(len(ax) == 4, akey, f"expected [index, low, high, count], got {ax!r}")
            _int(ax[0], f"{akey} index", minimum=0)
            _real(ax[1], f"{akey} low")
            _real(ax[2], f"{akey} high")
            _int(ax[3], f"{akey} count", minimum=1)
        if self.state_kind == "grid":
            _require(len(self.axes) > 0, "initial_states.axes", "a grid needs at least one axis")
            check_size("grid_points", self.n_initial_states,
                       what="initial_states.axes (points of the state grid)")
        for key, keyword, varied in (("grid.T", "T", bool(self.T)),
                                     ("grid.alphas", "alphas", bool(self.alphas)),
                                     ("grid.mismatch", "mismatch", self.mismatch != (1.0,))):
            _require(not varied or factory.accepts(keyword), key,
                     f"the scenario function {factory.spec} does not accept the keyword "
                     f"{keyword!r} this key sets; add a parameter {keyword}=... to it or "
                     "remove the key")
        default = _build(factory, "sweep.scenario")
        degree = default.barriers[0].relative_degree
        for a in self.alphas:
            _require(len(a) == degree and all(_is_number(v) and 0.0 < v <= 1.0 for v in a),
                     "grid.alphas",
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
        for k, (idx, _lo, _hi, _count) in enumerate(self.axes):
            _require(idx < n_x, f"initial_states.axes[{k}] index",
                     f"index {idx} must be in 0..{n_x - 1}")
        steps = self.steps if self.steps is not None else default.steps
        per_rollout = steps * 8 * (3 * n_x + 4 * default.system.n_u + 4)
        check_size("steps", steps, what="sweep.steps",
                   estimate=f"{_duration(steps / STEPS_PER_SECOND)} and "
                            f"{_size(per_rollout)} per rollout")
        total = self.n_configurations * self.n_initial_states
        check_size("rollouts", total,
                   what=f"sweep: grid x rollouts ({_plural(self.n_configurations, 'configuration')}"
                        f" x {_plural(self.n_initial_states, 'initial state')})",
                   estimate=cost_estimate(total, steps))

    # ------------------------------------------------------------------ sizes
    @property
    def n_configurations(self) -> int:
        """The number of configurations of the grid (without building them)."""
        return math.prod(max(1, len(getattr(self, key))) for key in
                         ("mode", "tau", "alphas", "T", "mismatch", "disturbance",
                          "delay_mismatch", "margin", "delay_gain"))

    @property
    def n_initial_states(self) -> int:
        """The number of initial states per configuration (``rollouts``, or the grid's points)."""
        if self.state_kind == "grid":
            return math.prod(int(ax[3]) for ax in self.axes)
        return int(self.rollouts)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_toml(cls, path: str | Path) -> SweepConfig:
        """Read and validate a TOML sweep file.

        A relative ``FILE.py:FUNCTION`` in ``sweep.scenario`` is relative to the folder of
        the sweep file.

        Raises
        ------
        OSError
            If the file cannot be read (the command line's exit code 4).
        SweepConfigError
            If it is not UTF-8 text, not valid TOML or a value is malformed (exit code 3).
        """
        try:
            text = Path(path).read_text(encoding="utf-8")
        except UnicodeDecodeError as exc:
            raise SweepConfigError(f"sweep config: {path} is not UTF-8 text: {exc}") from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise SweepConfigError(f"sweep config: {path} is not valid TOML: {exc}") from None
        return cls.from_dict(data, base_dir=Path(path).resolve().parent)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *,
                  base_dir: str | Path | None = None) -> SweepConfig:
        """Validate a parsed configuration (the TOML structure) and build the sweep.

        ``base_dir`` is the folder a relative ``FILE.py:FUNCTION`` scenario is relative to
        (default: the current directory).
        """
        try:
            return cls._from_dict(data, base_dir)
        except SweepConfigError:
            raise
        except (TypeError, ValueError, AttributeError, KeyError) as exc:
            if isinstance(exc, DelayShieldError):  # e.g. SizeLimitError
                raise
            raise SweepConfigError(f"sweep config: malformed value ({exc})") from None

    @classmethod
    def _from_dict(cls, data: Mapping[str, Any], base_dir: str | Path | None) -> SweepConfig:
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
        if "scenario" in kw:
            try:
                kw["scenario"] = normalize_scenario_spec(kw["scenario"], base_dir)
            except ScenarioSpecError as exc:
                raise SweepConfigError(f"sweep config: sweep.scenario: {exc}") from None
        for key, minimum in (("steps", 1), ("rollouts", 1), ("seed", 0)):
            if key in sweep:
                kw[key] = _int(sweep[key], f"sweep.{key}", minimum=minimum)
        if "kind" in states:
            kw["state_kind"] = states["kind"]
        for key in ("low", "high", "base"):
            if key in states:
                items = _listify(states[key])
                _require(len(items) > 0, f"initial_states.{key}", "must not be empty")
                kw[key] = tuple(_real(v, f"initial_states.{key}") for v in items)
        if "axes" in states:
            axes = []
            _require(isinstance(states["axes"], list), "initial_states.axes",
                     "expected a list of [index, low, high, count]")
            for k, ax in enumerate(states["axes"]):
                akey = f"initial_states.axes[{k}]"
                _require(isinstance(ax, list) and len(ax) == 4, akey,
                         f"expected [index, low, high, count] entries, got {ax!r}")
                axes.append((_int(ax[0], f"{akey} index", minimum=0),
                             _real(ax[1], f"{akey} low"), _real(ax[2], f"{akey} high"),
                             _int(ax[3], f"{akey} count", minimum=1)))
            kw["axes"] = tuple(axes)
        if "mode" in grid:
            modes = _listify(grid["mode"])
            _require(all(isinstance(m, str) for m in modes), "grid.mode", "expected strings")
            kw["mode"] = tuple(modes)
        for key in ("tau", "delay_mismatch"):
            if key in grid:
                kw[key] = tuple(_int(v, f"grid.{key}", minimum=0) for v in _listify(grid[key]))
        for key in ("T", "mismatch", "disturbance", "margin", "delay_gain"):
            if key in grid:
                kw[key] = tuple(_real(v, f"grid.{key}") for v in _listify(grid[key]))
        if "alphas" in grid:
            vals = grid["alphas"]
            _require(isinstance(vals, list) and len(vals) > 0, "grid.alphas",
                     "expected a list of lists")
            if all(_is_number(v) for v in vals):
                vals = [vals]
            entries = []
            for v in vals:
                items = _listify(v)
                _require(len(items) > 0, "grid.alphas", "must not be empty")
                entries.append(tuple(_real(a, "grid.alphas") for a in items))
            kw["alphas"] = tuple(entries)
        return cls(**kw)

    # ------------------------------------------------------------------ expansion
    def configurations(self) -> list[Configuration]:
        """The grid, in a fixed order (``config_id`` is the position)."""
        default = _build(_scenario_factory(self.scenario), "sweep.scenario")
        alpha_grid = self.alphas or (tuple(default.alphas or ()),)
        periods = self.T or (float(default.T or 0.0),)
        steps = self.steps if self.steps is not None else default.steps
        out = []
        gains: tuple[float | None, ...] = self.delay_gain or (None,)
        combos = itertools.product(self.mode, self.tau, alpha_grid, periods, self.mismatch,
                                   self.disturbance, self.delay_mismatch, self.margin, gains)
        for k, (mode, tau, alphas, t, mis, dist, dmis, margin, gain) in enumerate(combos):
            out.append(Configuration(config_id=k, scenario=self.scenario, mode=mode, tau=tau,
                                     alphas=alphas, T=t, mismatch=mis, disturbance=dist,
                                     delay_mismatch=dmis, margin=margin, steps=steps,
                                     delay_gain=gain))
        return out

    def initial_states(self) -> NDArray[np.float64]:
        """``(n_initial_states, n_x)`` initial states (uniform: seeded; grid: cartesian)."""
        x0 = _build(_scenario_factory(self.scenario), "sweep.scenario").x0
        n_x = x0.size
        if self.state_kind == "uniform":
            low = np.asarray(self.low if self.low is not None else x0, dtype=float)
            high = np.asarray(self.high if self.high is not None else x0, dtype=float)
            rng = np.random.default_rng([self.seed, 7919])
            return rng.uniform(low, high, size=(self.rollouts, n_x))
        base = np.asarray(self.base if self.base is not None else x0, dtype=float)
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
