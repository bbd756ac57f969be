"""Baseline planners, all scored on the planner's own directed transition costs.

- ``clear``: CLEAR-style flat semantic-geometric region graph, seed-to-seed straight segments,
  no pixel refinement (:mod:`.clear`);
- ``prm``: 2-stage PRM + A* — roadmap route, then exact pixel A* in a dilated corridor
  (:mod:`.prm`);
- ``rrtstar`` (3000 iterations) and ``rrtconnect`` (10000): best of three seeded attempts
  (:mod:`.rrt`).

Every returned path is an 8-connected cell path whose ``cost`` is the sum of the planner's
directed move costs along it (straight segments are drawn as raster lines and scored move by
move).  Found paths carry status EXACT (valid, figures exact for those cells; not optimal);
no path found is status NO_PATH.  The pixel oracle is ``Planner.query(method="astar")``.

>>> from planner.baselines import plan                        # doctest: +SKIP
>>> plan(planner, "prm", (10, 12), (300, 280)).cost            # doctest: +SKIP
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

from hophy_store.errors import InputError

from . import common as C
from .clear import ClearConfig, ClearGraph
from .prm import PRMConfig, PRMRoadmap
from .rrt import RRT_CONNECT, RRT_STAR, RRTConfig, plan_rrt

if TYPE_CHECKING:
    from ..path import Path
    from ..planner import Planner

__all__ = ["METHODS", "plan", "prepare", "reweight", "ClearConfig", "ClearGraph", "PRMConfig",
           "PRMRoadmap", "RRTConfig", "RRT_STAR", "RRT_CONNECT"]

METHODS = ("clear", "prm", "rrtstar", "rrtconnect")
#: Methods that build a map-wide structure before their first query.
PREPARED = ("clear", "prm")


def _check_method(method: str) -> None:
    if method not in METHODS:
        raise InputError(f"unknown baseline method {method!r}; choose one of {list(METHODS)}")


def prepare(planner: "Planner", method: str, config: Any = None) -> float:
    """Build ``method``'s map-wide structure for ``planner`` (CLEAR regions, PRM roadmap) and
    keep it with the planner; returns the seconds it took (0 for the RRT family, which builds
    per query).  ``config`` (ClearConfig / PRMConfig) replaces an existing structure."""
    _check_method(method)
    st = C.state(planner)
    if method not in PREPARED:
        C.free_cells(planner)
        return 0.0
    if method in st and config is None:
        return 0.0
    t0 = time.perf_counter()
    st[method] = ClearGraph(planner, config) if method == "clear" else PRMRoadmap(planner, config)
    return time.perf_counter() - t0


def reweight(planner: "Planner") -> dict[str, float]:
    """Re-score the prepared structures on the planner's current costs (after
    ``planner.apply``); returns seconds per method.  Queries also do this lazily."""
    st = C.state(planner)
    return {m: st[m].reweight(planner) for m in PREPARED if m in st}


def plan(planner: "Planner", method: str, start_rc: Any, goal_rc: Any, *, seed: int = 0
         ) -> "Path":
    """Plan from ``start_rc`` to ``goal_rc`` (``(row, col)`` cells) with a baseline.

    Returns a ``planner.Path``: EXACT with the cell path and its figures, NO_PATH when the
    baseline found none, INVALID_START / INVALID_GOAL for unusable endpoints.  ``query_ms``
    covers the query only; a structure built on first use is reported as
    ``stats["prepare_ms"]``.  RRT variants are deterministic for a ``seed``.
    Raises InputError for an unknown method or malformed endpoints.
    """
    _check_method(method)
    prep_s = prepare(planner, method)
    t0 = time.perf_counter()
    s, g, bad = C.check_endpoints(planner, start_rc, goal_rc, method)
    if bad is not None:
        return bad
    if s == g:
        path = C.path_from_cells(planner, [s], method, t0, {})
    elif method == "rrtstar":
        path = plan_rrt(planner, s, g, t0, RRT_STAR, seed)
    elif method == "rrtconnect":
        path = plan_rrt(planner, s, g, t0, RRT_CONNECT, seed)
    else:
        path = C.state(planner)[method].plan(planner, s, g, t0)
    if prep_s:
        path.stats["prepare_ms"] = 1000.0 * prep_s
    return path
