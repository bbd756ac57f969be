"""HOPHY planners: the in-memory hierarchical planner, search kernels and baselines."""

from .costs import CellInputs, CostModel, MoveTerms
from .path import Path
from .planner import METHODS, Planner, PlannerConfig

__all__ = ["CellInputs", "CostModel", "MoveTerms", "Path", "Planner", "PlannerConfig", "METHODS"]
