"""HOPHY planners: the in-memory hierarchical planner, search kernels and baselines."""
