"""Reproductions, scenario runs, sweeps and studies built on the core library.

Modules: :mod:`~delayshield.experiments.scenario_run` (``reproduce``, ``run``),
:mod:`~delayshield.experiments.config` (the sweep schema),
:mod:`~delayshield.experiments.rollouts` (rollouts of one configuration),
:mod:`~delayshield.experiments.tables` (rows, CSV, aggregates),
:mod:`~delayshield.experiments.executors` (where rollouts run, the output lock),
:mod:`~delayshield.experiments.sweep` (``run_sweep``),
:mod:`~delayshield.experiments.studies` (the shipped studies) and
:mod:`~delayshield.experiments.batch` (vectorised rollouts).
"""

from .scenario_run import (
    Reproduction,
    ScenarioRun,
    reproduce,
    run_scenario,
    write_reproduction,
    write_scenario_run,
)

__all__ = ["Reproduction", "ScenarioRun", "reproduce", "run_scenario", "write_reproduction",
           "write_scenario_run"]
