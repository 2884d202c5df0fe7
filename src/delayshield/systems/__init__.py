"""Ready-made models. ``unicycle`` is the paper's Section 5 example."""

from . import unicycle

__all__ = ["unicycle"]
