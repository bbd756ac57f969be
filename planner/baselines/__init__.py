"""Baseline planners, each a planner of its own over a ``Planner``'s directed costs.

- :class:`ClearPlanner` (``clear``): CLEAR-style flat semantic-geometric region graph,
  seed-to-seed straight segments, no pixel refinement (:mod:`.clear`);
- :class:`PRMPlanner` (``prm``): 2-stage PRM + A* — roadmap route, then exact pixel A* in a
  dilated corridor (:mod:`.prm`);
- :class:`RRTStarPlanner` (``rrtstar``, 3000 iterations) and :class:`RRTConnectPlanner`
  (``rrtconnect``, 10000): best of three seeded attempts (:mod:`.rrt`).

Each has ``prepare()`` (build its structure on the current costs; after a change set it
re-prepares), ``query(start, goal, *, crs="cell", seed=0) -> Path`` and ``clear()``
(:class:`.base.BaselinePlanner`).  Every returned path is an 8-connected cell path whose
``cost`` is the sum of the planner's directed move costs along it (straight segments are drawn
as raster lines and scored move by move).  Found paths carry status FEASIBLE (valid, figures
exact for those cells, not certified optimal); no path found is status NO_PATH.  The
registry of every method, and the runner that keeps one baseline of each kind per planner,
is :mod:`planner.methods`.

>>> from planner.baselines import PRMPlanner                   # doctest: +SKIP
>>> prm = PRMPlanner(planner)                                  # doctest: +SKIP
>>> prm.prepare(); prm.query((10, 12), (300, 280)).cost        # doctest: +SKIP
"""

from __future__ import annotations

from .base import BaselinePlanner
from .clear import ClearConfig, ClearGraph, ClearPlanner
from .common import FreeCells
from .prm import PRMConfig, PRMPlanner, PRMRoadmap
from .rrt import (RRT_CONNECT, RRT_STAR, RRTConfig, RRTConnectPlanner, RRTPlanner,
                  RRTStarPlanner)

__all__ = ["BaselinePlanner", "ClearPlanner", "PRMPlanner", "RRTPlanner", "RRTStarPlanner",
           "RRTConnectPlanner", "FreeCells", "ClearConfig", "ClearGraph", "PRMConfig",
           "PRMRoadmap", "RRTConfig", "RRT_STAR", "RRT_CONNECT"]
