"""Back-ends that solve the shield's projection problem (eq. 21).

Every back-end implements :class:`~delayshield.solvers.base.ProjectionSolver`:
``solve(x, u_H) -> Projection``.
"""

from .base import Projection, ProjectionSolver
from .exact import AffineProjectionSolver, ClosedFormScalarSolver, SequentialProjectionSolver
from .finite import FiniteInputSolver
from .nlp import MultiStartSolver, NLPSolver
from .priority import LexicographicBestEffort
from .scalar import ScalarExactSolver
from .structure import BarrierStructure, ShieldStructure, analyse_barrier

__all__ = [
    "AffineProjectionSolver",
    "BarrierStructure",
    "ClosedFormScalarSolver",
    "FiniteInputSolver",
    "LexicographicBestEffort",
    "MultiStartSolver",
    "NLPSolver",
    "Projection",
    "ProjectionSolver",
    "ScalarExactSolver",
    "SequentialProjectionSolver",
    "ShieldStructure",
    "analyse_barrier",
]
