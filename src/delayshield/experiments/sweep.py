"""Parameter sweeps: grids and Monte Carlo over initial states and closed-loop settings.

A sweep is a cartesian grid of *configurations* times a set of *initial states*; each
(configuration, initial state) pair is one *rollout*, whose result is one row of
``rollouts.csv``, appended as soon as it is known, so an interrupted sweep resumes where it
stopped (``resume=True``) and loses nothing. Aggregates per configuration go to
``aggregates.json`` and ``aggregates.md``. This module runs a sweep (:func:`run_sweep`); the
pieces live in

* :mod:`~delayshield.experiments.config`: the TOML schema and its validation
  (:class:`SweepConfig`, :class:`Configuration`);
* :mod:`~delayshield.experiments.rollouts`: the rollouts of one configuration
  (:func:`run_rollouts`, :data:`~delayshield.experiments.config.MODES`, :func:`build_controller`);
* :mod:`~delayshield.experiments.tables`: the CSV rows, their validation on resume and the
  aggregates;
* :mod:`~delayshield.experiments.executors`: where rollouts run (this process, local
  processes, Dask) and the lock on the output folder.

Rollouts run in local processes by default, in this process with ``workers=0``, or on a
Dask distributed cluster (``scheduler="local:N"`` or a scheduler address; extra ``dist``).
Every rollout's randomness (disturbance) is seeded by ``(seed, rollout)``, so results do not
depend on where or in which order rollouts run, and configurations that differ only in mode
or margin see the same noise realisations (paired comparisons).

The names of the pieces are re-exported here (``from delayshield.experiments.sweep import
SweepConfig, run_rollouts, aggregate, ...``).
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ..errors import InvalidInputError, SweepConfigError
from ..validation import as_int
from .config import Configuration, SweepConfig
from .executors import Task, check_scheduler, execute, output_lock, progress_bar
from .rollouts import MODES, build_controller, run_rollouts
from .tables import (
    ROW_FIELDS,
    RowWriter,
    aggregate,
    has_rows,
    markdown_table,
    read_rows,
    strict_json,
)

__all__ = [
    "MODES",
    "ROW_FIELDS",
    "Configuration",
    "SweepConfig",
    "SweepConfigError",
    "SweepResult",
    "aggregate",
    "build_controller",
    "markdown_table",
    "run_rollouts",
    "run_sweep",
    "strict_json",
]


@dataclass(frozen=True, kw_only=True)
class SweepResult:
    """Where a sweep wrote its files and what it found."""

    out_dir: Path
    rows: list[dict[str, Any]]
    aggregates: list[dict[str, Any]]
    configurations: list[Configuration]
    skipped: int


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
        ``aggregates.md`` and the lock file ``.delayshield.lock``.
    resume : bool
        Keep the rows already in ``rollouts.csv`` and run only the missing rollouts. Without
        it an existing ``rollouts.csv`` with rows is an error (nothing is overwritten
        silently); one that holds only its header is started afresh.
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

    Raises
    ------
    SweepLockedError
        If another sweep is running in ``out_dir`` (the message names its pid).
    InvalidInputError
        If ``rollouts.csv`` exists without ``resume``, if a resumed folder holds another
        configuration, or if a row of ``rollouts.csv`` is malformed, foreign to this sweep
        or duplicated (the message names the file and the line).
    """
    for name, value, minimum in (("chunk_size", chunk_size, 1), ("max_rollouts", max_rollouts, 0),
                                 ("workers", workers, 0)):
        if value is not None:
            as_int(value, name, minimum=minimum,
                   limit="workers" if name == "workers" else None)
    check_scheduler(scheduler)  # before the lock and any work
    configs = config.configurations()
    x0s = config.initial_states()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with output_lock(out):
        return _run_locked(config, out, configs, x0s, resume=resume, workers=workers,
                           scheduler=scheduler, progress=progress, chunk_size=chunk_size,
                           max_rollouts=max_rollouts)


def _run_locked(config: SweepConfig, out: Path, configs: list[Configuration], x0s: Any, *,
                resume: bool, workers: int | None, scheduler: str | None, progress: bool,
                chunk_size: int, max_rollouts: int | None) -> SweepResult:
    csv_path, meta_path = out / "rollouts.csv", out / "sweep.json"
    fingerprint = config.fingerprint()
    if not resume and has_rows(csv_path):
        raise InvalidInputError(
            f"{csv_path} exists: pass resume=True (--resume) to continue it, or use a new folder"
        )
    if resume and csv_path.exists() and not meta_path.exists():
        raise InvalidInputError(
            f"cannot resume: {csv_path} exists but {meta_path.name} is missing, so its "
            "configuration cannot be checked"
        )
    if resume and meta_path.exists():
        try:
            meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError as exc:
            raise InvalidInputError(f"cannot resume: {meta_path} is not JSON: {exc}") from None
        found = meta.get("fingerprint") if isinstance(meta, dict) else None
        if found != fingerprint:
            raise InvalidInputError(
                f"cannot resume: {out} holds a sweep with another configuration "
                f"({found} != {fingerprint})"
            )
    done_rows = read_rows(csv_path, configs, x0s) if resume else []
    meta_path.write_text(json.dumps({"name": config.name, "fingerprint": fingerprint,
                                     "config": asdict(config)}, indent=2, default=str) + "\n")
    done = {(r["config_id"], r["rollout"]) for r in done_rows}
    tasks: list[Task] = []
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
    writer = RowWriter(csv_path, truncate=not resume)
    bar = progress_bar(total, config.name) if progress else None
    new_rows: list[dict[str, Any]] = []
    try:
        for rows in execute(tasks, x0s, config.seed, workers, scheduler):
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
