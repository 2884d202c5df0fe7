"""Reproductions and studies built on the core library."""

from .reproduction import Reproduction, reproduce, write_reproduction
from .scenario_run import ScenarioRun, run_scenario, write_scenario_run

__all__ = ["Reproduction", "ScenarioRun", "reproduce", "run_scenario", "write_reproduction",
           "write_scenario_run"]
