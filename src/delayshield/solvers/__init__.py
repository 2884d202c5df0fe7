"""Back-ends that solve the shield's projection problem (eq. 21).

Every back-end implements :class:`~delayshield.solvers.base.ProjectionSolver`:
``solve(x, u_H) -> Projection``.
"""

from .base import Projection, ProjectionSolver
from .finite import FiniteInputSolver
from .nlp import MultiStartSolver, NLPSolver
from .scalar import ScalarExactSolver

__all__ = [
    "FiniteInputSolver",
    "MultiStartSolver",
    "NLPSolver",
    "Projection",
    "ProjectionSolver",
    "ScalarExactSolver",
]
