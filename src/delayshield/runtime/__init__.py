"""Real time: a slow nominal stage, a fast certified shield stage, timestamped actuation.

The nominal controller (an MPC, a neural policy) may take several periods, jitter and
overrun; the shield runs at every sampling instant on an exactly predicted state and
commits certified inputs to the actuator's slots; nothing is applied on arrival. The same
:class:`Runtime` runs on a :class:`VirtualClock` (deterministic, simulated compute times)
and on a :class:`RealClock`. See the docs page "Running for real".
"""

from .actuator import ActuatorBuffer, Release
from .clock import Clock, RealClock, VirtualClock
from .core import RUNTIME_MODES, Runtime, RuntimeConfig
from .fast import Commit, FastStage, PaperStage, Proposal
from .latency import LatencyProfile, measure_latency, suggest_delay
from .plant import GymPlant, Plant, SignalPlant, SimulatedPlant, read_measured_state
from .stages import EXECUTORS, NominalOutcome
from .telemetry import ComputationRecord, StepRecord, Telemetry, TelemetryRecorder
from .timing import (
    ComputeTime,
    Fixed,
    LogNormal,
    Never,
    Overrunning,
    Pareto,
    Uniform,
    parse_compute_time,
)

__all__ = [
    "EXECUTORS",
    "RUNTIME_MODES",
    "ActuatorBuffer",
    "Clock",
    "Commit",
    "ComputationRecord",
    "ComputeTime",
    "FastStage",
    "Fixed",
    "GymPlant",
    "LatencyProfile",
    "LogNormal",
    "Never",
    "NominalOutcome",
    "Overrunning",
    "PaperStage",
    "Pareto",
    "Plant",
    "Proposal",
    "RealClock",
    "Release",
    "Runtime",
    "RuntimeConfig",
    "SignalPlant",
    "SimulatedPlant",
    "StepRecord",
    "Telemetry",
    "TelemetryRecorder",
    "Uniform",
    "VirtualClock",
    "measure_latency",
    "parse_compute_time",
    "read_measured_state",
    "suggest_delay",
]
