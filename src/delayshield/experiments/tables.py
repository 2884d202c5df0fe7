"""Sweep tables: the rollout rows (CSV, appended and fsynced), their validation on resume,
the per-configuration aggregates and their JSON and Markdown forms.

What a rollout row says (one closed-loop run of ``steps`` steps, the *horizon*):

* ``safe``: ``h(x(t)) >= -1e-9`` at every state the run reached (a run that stopped early
  or never moved can be safe: safety alone is not a success);
* ``feasible``: it never ran out of permissive inputs (``stop_reason`` is not
  ``no_permissive_input``; a run that could not start is not feasible);
* ``completed``: it ran the full horizon (no infeasibility or divergence stop);
* ``task_met``: the scenario's task (``task_met`` of :class:`~delayshield.systems.Scenario`) holds
  at its last state (always True for a scenario without a task);
* ``success``: ``safe and completed and task_met``, the measure the studies' figures use;
* ``shield_active_fraction`` = ``projected_fraction + clipped_fraction``: the fraction of
  steps where the shield changed ``u_H``, for safety (``projected``) or only to clip it to
  the input bounds (``clipped``, see :func:`~delayshield.simulate.clipped_to_bounds`);
* ``tracking_cost``: the scenario's cost summed over the states the run reached (runs of
  different lengths are *not* comparable by it); ``horizon_cost``: the same over the full
  horizon, a stopped run being charged its largest stage cost for every missing step
  (:func:`~delayshield.systems.horizon_cost`); ``cost_per_step = horizon_cost /
  (steps + 1)``. A run that never started has NaN costs and is left out of the cost
  means (it counts as not completed and not successful).
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import InvalidInputError
from .config import Configuration
from .rollouts import MODES

__all__ = ["ROW_FIELDS", "RowWriter", "aggregate", "has_rows", "markdown_table", "read_rows",
           "strict_json"]

ROW_FIELDS = (
    "config_id", "rollout", "mode", "tau", "alphas", "T", "mismatch", "disturbance",
    "delay_mismatch", "margin", "delay_gain", "x0", "steps", "stop_reason", "safe",
    "feasible", "completed", "task_met", "success", "min_h", "shield_active_fraction",
    "projected_fraction", "clipped_fraction", "tracking_cost", "horizon_cost",
    "cost_per_step", "converge_time",
)
"""The columns of ``rollouts.csv``, in order."""


class _BadRow(ValueError):
    pass


def _int(text: str, name: str, *, minimum: int = 0) -> int:
    try:
        value = int(text)
    except ValueError:
        raise _BadRow(f"{name}: expected an integer, got {text!r}") from None
    if value < minimum:
        raise _BadRow(f"{name}: expected an integer >= {minimum}, got {value}")
    return value


def _float(text: str, name: str, *, missing_ok: bool = False) -> float:
    if missing_ok and text in ("", "None"):
        return float("nan")
    try:
        return float(text)
    except ValueError:
        raise _BadRow(f"{name}: expected a number, got {text!r}") from None


def _bool(text: str, name: str) -> bool:
    if text not in ("True", "False"):
        raise _BadRow(f"{name}: expected True or False, got {text!r}")
    return text == "True"


def _floats_json(text: str, name: str) -> list[float]:
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        value = None
    if not isinstance(value, list) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        raise _BadRow(f"{name}: expected a JSON list of numbers, got {text!r}")
    return [float(v) for v in value]


def _parse_row(raw: Sequence[str], configs: Mapping[int, Configuration],
               x0s: NDArray[np.float64]) -> dict[str, Any]:
    if len(raw) != len(ROW_FIELDS):
        raise _BadRow(f"expected {len(ROW_FIELDS)} fields, got {len(raw)}")
    f = dict(zip(ROW_FIELDS, raw, strict=True))
    config_id = _int(f["config_id"], "config_id")
    if config_id not in configs:
        raise _BadRow(f"config_id {config_id} is not a configuration of this sweep "
                      f"(0..{len(configs) - 1})")
    cfg = configs[config_id]
    rollout = _int(f["rollout"], "rollout")
    if rollout >= len(x0s):
        raise _BadRow(f"rollout {rollout} is not an initial state of this sweep "
                      f"(0..{len(x0s) - 1})")
    if f["mode"] not in MODES:
        raise _BadRow(f"mode: unknown mode {f['mode']!r}; expected one of {MODES}")
    row: dict[str, Any] = {
        "config_id": config_id, "rollout": rollout, "mode": f["mode"],
        "tau": _int(f["tau"], "tau"), "alphas": f["alphas"], "T": _float(f["T"], "T"),
        "mismatch": _float(f["mismatch"], "mismatch"),
        "disturbance": _float(f["disturbance"], "disturbance"),
        "delay_mismatch": _int(f["delay_mismatch"], "delay_mismatch"),
        "margin": _float(f["margin"], "margin"),
        "delay_gain": None if f["delay_gain"] in ("", "None") else
        _float(f["delay_gain"], "delay_gain"), "x0": f["x0"],
        "steps": _int(f["steps"], "steps"), "stop_reason": f["stop_reason"],
        "safe": _bool(f["safe"], "safe"), "feasible": _bool(f["feasible"], "feasible"),
        "completed": _bool(f["completed"], "completed"),
        "task_met": _bool(f["task_met"], "task_met"),
        "success": _bool(f["success"], "success"),
        "min_h": _float(f["min_h"], "min_h", missing_ok=True),
        **{key: _float(f[key], key, missing_ok=True) for key in (
            "shield_active_fraction", "projected_fraction", "clipped_fraction",
            "tracking_cost", "horizon_cost", "cost_per_step")},
        "converge_time": None if f["converge_time"] in ("", "None") else
        _int(f["converge_time"], "converge_time"),
    }
    if not row["stop_reason"]:
        raise _BadRow("stop_reason: empty")
    if row["success"] != (row["safe"] and row["completed"] and row["task_met"]):
        raise _BadRow(f"success = {row['success']} is not safe and completed and task_met")
    if row["completed"] != (row["stop_reason"] == "completed"):
        raise _BadRow(f"completed = {row['completed']} disagrees with stop_reason "
                      f"{row['stop_reason']!r}")
    # the row must be the one this sweep would have computed: same settings, same x(0)
    expected = {"mode": cfg.mode, "tau": cfg.tau, "T": cfg.T, "mismatch": cfg.mismatch,
                "disturbance": cfg.disturbance, "delay_mismatch": cfg.delay_mismatch,
                "margin": cfg.margin, "delay_gain": cfg.delay_gain}
    for key, value in expected.items():
        if row[key] != value:
            raise _BadRow(f"{key} = {row[key]!r} does not match configuration {config_id} "
                          f"({key} = {value!r})")
    if _floats_json(f["alphas"], "alphas") != list(cfg.alphas):
        raise _BadRow(f"alphas = {f['alphas']} does not match configuration {config_id} "
                      f"({list(cfg.alphas)})")
    if _floats_json(f["x0"], "x0") != [float(v) for v in x0s[rollout]]:
        raise _BadRow(f"x0 = {f['x0']} is not initial state {rollout} of this sweep")
    return row


def read_rows(path: str | Path, configurations: Sequence[Configuration],
              x0s: NDArray[np.float64]) -> list[dict[str, Any]]:
    """The rows of a (possibly interrupted) ``rollouts.csv``, validated against the sweep.

    Every row must have the fields of :data:`ROW_FIELDS`, parse, name a configuration and an
    initial state of this sweep and agree with them; no rollout may appear twice. A torn
    last line (a write interrupted mid-line) is dropped, and removed from the file once the
    rest has been validated.

    Parameters
    ----------
    path : path
        The CSV file (a missing file has no rows).
    configurations : sequence of Configuration
        The sweep's configurations (``config_id`` is the position).
    x0s : (n, n_x) ndarray
        The sweep's initial states (``rollout`` is the row index).

    Raises
    ------
    InvalidInputError
        For a malformed, foreign or duplicated row; the message names the file and the
        line number(s).
    """
    path = Path(path)
    if not path.exists():
        return []
    text = path.read_text()
    torn = bool(text) and not text.endswith("\n")
    if torn:
        text = text[: text.rfind("\n") + 1]
    lines = text.splitlines()
    if not lines:  # nothing, or a torn header: the writer starts the file afresh
        if torn:
            path.write_text("")
        return []
    reader = csv.reader(lines)
    header = next(reader)
    if tuple(header) != ROW_FIELDS and set(header) < set(ROW_FIELDS):
        missing = [f for f in ROW_FIELDS if f not in header]
        raise InvalidInputError(
            f"cannot resume: {path} was written by an older delayshield without the columns "
            f"{', '.join(missing)}; its rows cannot be validated, so run the sweep into a new "
            "folder (or delete the file to start afresh)")
    if tuple(header) != ROW_FIELDS:
        raise InvalidInputError(f"cannot resume: {path} line 1: expected the header "
                                f"{','.join(ROW_FIELDS)}, got {','.join(header)}")
    configs = {c.config_id: c for c in configurations}
    rows: list[dict[str, Any]] = []
    seen: dict[tuple[int, int], int] = {}
    for raw in reader:
        line = reader.line_num
        try:
            row = _parse_row(raw, configs, x0s)
        except _BadRow as exc:
            raise InvalidInputError(f"cannot resume: {path} line {line}: {exc}") from None
        key = (row["config_id"], row["rollout"])
        if key in seen:
            raise InvalidInputError(
                f"cannot resume: {path} lines {seen[key]} and {line} both hold rollout "
                f"{key[1]} of configuration {key[0]}")
        seen[key] = line
        rows.append(row)
    if torn:
        path.write_text(text)
    return rows


def has_rows(path: str | Path) -> bool:
    """Whether ``path`` exists and holds at least one line after the header."""
    path = Path(path)
    if not path.exists():
        return False
    with path.open() as f:
        return sum(1 for _ in zip(range(2), f, strict=False)) > 1


class RowWriter:
    """Appends rows to a CSV file (header first if new), fsynced after every batch."""

    def __init__(self, path: str | Path, *, truncate: bool = False) -> None:
        path = Path(path)
        new = truncate or not path.exists() or path.stat().st_size == 0
        self._file = path.open("w" if truncate else "a", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=ROW_FIELDS)
        if new:
            self._writer.writeheader()
            self._flush()

    def _flush(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())

    def write(self, rows: Iterable[Mapping[str, Any]]) -> None:
        """Append ``rows`` (mappings with the keys of :data:`ROW_FIELDS`) and fsync."""
        for row in rows:
            self._writer.writerow({k: row[k] for k in ROW_FIELDS})
        self._flush()

    def close(self) -> None:
        """Close the file."""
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
        conv = [r["converge_time"] for r in group if r["converge_time"] is not None]

        def rate(key: str, rows: Sequence[Mapping[str, Any]] = group) -> float:
            return float(np.mean([bool(r[key]) for r in rows]))

        def mean(key: str, rows: Sequence[Mapping[str, Any]] = group) -> float:
            values = [r[key] for r in rows if math.isfinite(r[key])]
            return float(np.mean(values)) if values else float("nan")

        out.append({
            "config_id": cfg.config_id, "mode": cfg.mode, "tau": cfg.tau, "params": cfg.params(),
            "rollouts": len(group),
            "safety_rate": rate("safe"), "feasibility_rate": rate("feasible"),
            "completion_rate": rate("completed"), "success_rate": rate("success"),
            "shield_active_fraction": mean("shield_active_fraction"),
            "projected_fraction": mean("projected_fraction"),
            "clipped_fraction": mean("clipped_fraction"),
            "min_h": float(np.min([r["min_h"] for r in group])),
            "tracking_cost": mean("tracking_cost"), "horizon_cost": mean("horizon_cost"),
            "cost_per_step": mean("cost_per_step"),
            "converged_rate": len(conv) / len(group),
            "converge_time": float(np.mean(conv)) if conv else None,
        })
    return out


def strict_json(value: Any) -> Any:
    """``value`` with NaN and infinities replaced by ``None`` (strict JSON has neither).

    Examples
    --------
    >>> strict_json({"a": [1.0, float("nan")], "b": float("inf")})
    {'a': [1.0, None], 'b': None}
    """
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    return value


def markdown_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The aggregates as a Markdown table (parameters shown only where they vary)."""
    head = ("| mode | tau | params | rollouts | safety | feasibility | completion | success | "
            "projected | clipped | min h | cost per step |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|---|\n")
    keys = [k for k in (rows[0]["params"] if rows else {})
            if len({json.dumps(r["params"].get(k), default=str) for r in rows}) > 1]
    lines = []
    for r in rows:
        params = ", ".join(f"{k}={r['params'][k]}" for k in keys) or "-"
        lines.append(f"| {r['mode']} | {r['tau']} | {params} | {r['rollouts']} | "
                     f"{r['safety_rate']:.3f} | {r['feasibility_rate']:.3f} | "
                     f"{r['completion_rate']:.3f} | {r['success_rate']:.3f} | "
                     f"{r['projected_fraction']:.3f} | {r['clipped_fraction']:.3f} | "
                     f"{r['min_h']:.3g} | {r['cost_per_step']:.4g} |")
    return head + "\n".join(lines) + "\n"
