"""HOPHY planners: the in-memory hierarchical planner, search kernels and baselines.

``Planner`` answers with HOPHY or the full-grid oracle; the baselines are planners of their
own (``planner.baselines``); ``planner.methods`` registers every method by name.  Query
outcomes are a :class:`Status`.
"""

from .costs import CellInputs, CostModel, MoveTerms
from .methods import METHODS, Method, MethodRunner, query_with
from .path import Path, Status
from .planner import Planner, PlannerConfig

__all__ = ["CellInputs", "CostModel", "MoveTerms", "Path", "Status", "Planner", "PlannerConfig",
           "METHODS", "Method", "MethodRunner", "query_with"]
