"""Back-ends that solve the shield's projection problem (eq. 21)."""

from .base import Projection, ProjectionSolver
from .scalar import ScalarExactSolver

__all__ = ["Projection", "ProjectionSolver", "ScalarExactSolver"]
