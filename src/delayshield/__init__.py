"""delayshield: shield-based safe control of nonlinear discrete-time systems under delay.

The public API is re-exported here; see the README for a tour.
"""

from . import systems
from ._casadi_lock import CASADI_LOCK as casadi_lock
from .barrier import EffectiveDegreeWarning, HighOrderCBF, relative_degree
from .baselines import AugmentedController, UnshieldedController
from .classk import ClassKFunction, Custom, Linear, Tanh, check_class_k
from .controller import ControlStep, InitialInputs, SafeController, initial_inputs
from .delay import AugmentedSystem, Predictor, augment, in_induced_safe_set
from .errors import (
    ClassKWarning,
    CompilerNotFoundError,
    DegradedRunWarning,
    DelayShieldError,
    InvalidInputError,
    InvalidTypeError,
    NativeLibraryError,
    NominalStageError,
    NominalTimeoutError,
    NonFiniteError,
    NotClassKError,
    OutsideRegionError,
    OutsideRegionWarning,
    RelativeDegreeError,
    ShieldInfeasible,
    SizeLimitError,
    SweepConfigError,
    SweepLockedError,
    TracingError,
    UnattainableMarginWarning,
    UnsafeInitialStateError,
)
from .identify import IdentifiedModel, identify
from .shield import CompiledFilter, PassThroughWarning, Shield, ShieldBatchResult, ShieldResult
from .signals import ExogenousSignal
from .simulate import Trajectory, simulate
from .system import DiscreteSystem

__version__ = "0.1.0"

__all__ = [
    "AugmentedController",
    "AugmentedSystem",
    "ClassKFunction",
    "ClassKWarning",
    "CompiledFilter",
    "CompilerNotFoundError",
    "ControlStep",
    "Custom",
    "DegradedRunWarning",
    "DelayShieldError",
    "DiscreteSystem",
    "EffectiveDegreeWarning",
    "ExogenousSignal",
    "HighOrderCBF",
    "IdentifiedModel",
    "InitialInputs",
    "InvalidInputError",
    "InvalidTypeError",
    "Linear",
    "NativeLibraryError",
    "NominalStageError",
    "NominalTimeoutError",
    "NonFiniteError",
    "NotClassKError",
    "OutsideRegionError",
    "OutsideRegionWarning",
    "PassThroughWarning",
    "Predictor",
    "RelativeDegreeError",
    "SafeController",
    "Shield",
    "ShieldBatchResult",
    "ShieldInfeasible",
    "ShieldResult",
    "SizeLimitError",
    "SweepConfigError",
    "SweepLockedError",
    "Tanh",
    "TracingError",
    "Trajectory",
    "UnattainableMarginWarning",
    "UnsafeInitialStateError",
    "UnshieldedController",
    "__version__",
    "augment",
    "casadi_lock",
    "check_class_k",
    "identify",
    "in_induced_safe_set",
    "initial_inputs",
    "relative_degree",
    "simulate",
    "systems",
]
