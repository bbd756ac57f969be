"""Mission planning for a heterogeneous team (heterogeneous min-max multiple TSP).

``allocate(planners, agents, tasks_rc, ...)`` builds ordered travel matrices per agent type
from exact cost-optimal paths, allocates and orders the tasks with an elitist GA (plus local
search), and returns a :class:`MissionPlan` with routes, makespan and energy.
"""

from .ga import GAConfig, GAResult, solve_ga
from .matrix import TravelMatrices, travel_matrices
from .plan import (MissionAgent, MissionPlan, allocate, makespan_from_matrices, mission_matrices,
                   problem_arrays, random_tasks, replan_remaining)

__all__ = ["GAConfig", "GAResult", "MissionAgent", "MissionPlan", "TravelMatrices", "allocate",
           "makespan_from_matrices", "mission_matrices", "problem_arrays", "random_tasks",
           "replan_remaining", "solve_ga", "travel_matrices"]
