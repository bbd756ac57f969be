"""RRT* and RRT-Connect on the raster, scored on the shared directed costs.

Samples are free cells (uniform, seeded, with a small goal bias); a tree grows toward a sample
by up to one step, stopping before the first infeasible move on the way; every tree edge is a
straight raster segment checked and scored move by move (``+inf`` = rejected).  Each query makes
``attempts`` independent runs (seeds derived from the query seed) and reports the cheapest
feasible one; the time is the sum over all attempts.  Paper settings: RRT* 3000 iterations,
RRT-Connect 10000, three attempts each.  The step grows with the map (1/50 of its diagonal,
5..20 cells), so on the largest maps a fixed iteration budget covers less of the map, which
is where the paper reports RRT* failing most.

:class:`RRTStarPlanner` and :class:`RRTConnectPlanner` are the baselines (prepare / query /
clear); what they prepare is the set of free cells they sample (re-read when the planner's
context changes); the trees are grown per query.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from hophy_store.errors import InputError

from ..kernels import baselines as K
from ..path import Path
from . import common as C
from .base import BaselinePlanner

if TYPE_CHECKING:
    from ..planner import Planner


@dataclass(frozen=True)
class RRTConfig:
    """``variant`` "star" | "connect"; ``step_cells`` 0 = auto (diagonal / 50, 5..20)."""

    variant: str = "star"
    iterations: int = 3000
    attempts: int = 3
    step_cells: float = 0.0
    goal_bias: float = 0.05

    def __post_init__(self) -> None:
        if self.variant not in ("star", "connect"):
            raise InputError(f"RRT variant must be 'star' or 'connect', got {self.variant!r}")
        if self.iterations < 1 or self.attempts < 1:
            raise InputError(f"iterations and attempts must be >= 1, got "
                             f"{self.iterations}, {self.attempts}")
        if self.step_cells < 0 or not 0.0 <= self.goal_bias < 1.0:
            raise InputError(f"step_cells must be >= 0 and goal_bias in [0, 1), got "
                             f"{self.step_cells}, {self.goal_bias}")

    @property
    def method(self) -> str:
        return "rrtstar" if self.variant == "star" else "rrtconnect"

    def step_for(self, shape: tuple[int, int]) -> float:
        if self.step_cells:
            return float(self.step_cells)
        return float(np.clip(np.hypot(*shape) / 50.0, 5.0, 20.0))


RRT_STAR = RRTConfig("star", 3000)
RRT_CONNECT = RRTConfig("connect", 10000)


def attempt_seed(seed: int, attempt: int) -> int:
    """The numba RNG seed of one attempt (distinct per query seed and attempt)."""
    return (int(seed) * 7919 + 104729 * (attempt + 1)) % (2**31 - 1)


def _run_once(costs: np.ndarray, width: int, free: np.ndarray, s: tuple[int, int],
              g: tuple[int, int], cfg: RRTConfig, step: float, gamma: float, seed: int
              ) -> tuple[np.ndarray, int]:
    if cfg.variant == "star":
        _, wp, nodes = K.rrt_star(costs, width, free, s[0], s[1], g[0], g[1], cfg.iterations,
                                  step, cfg.goal_bias, gamma, seed)
    else:
        wp, nodes = K.rrt_connect(costs, width, free, s[0], s[1], g[0], g[1], cfg.iterations,
                                  step, cfg.goal_bias, seed)
    return wp, int(nodes)


def plan_rrt(planner: "Planner", s: tuple[int, int], g: tuple[int, int], t0: float,
             cfg: RRTConfig, seed: int = 0, free: np.ndarray | None = None) -> Path:
    """Best of ``cfg.attempts`` runs; NO_PATH when none reached the goal.  ``free``: the
    sorted flat ids of the cells to sample (default: the planner's current free cells)."""
    costs = C.full_costs(planner)
    if free is None:
        free = C.FreeCells(planner).get()
    width = planner.grid.width
    step = cfg.step_for(planner.grid.shape)
    # RRT* rewiring radius constant for a 2-D free space of |free| cells
    gamma = 2.0 * np.sqrt(1.5 * free.size / np.pi)
    best_cost, best_wp = np.inf, None
    tries = []
    for a in range(cfg.attempts):
        wp, nodes = _run_once(costs, width, free, s, g, cfg, step, gamma, attempt_seed(seed, a))
        cost = float(np.sum(C.segments_cost(costs, width, wp[:-1], wp[1:]))) if len(wp) else np.inf
        tries.append({"feasible": bool(np.isfinite(cost)), "cost": cost if np.isfinite(cost)
                      else None, "tree_nodes": nodes})
        if cost < best_cost:
            best_cost, best_wp = cost, wp
    stats = {"attempts": tries, "iterations": cfg.iterations, "step_cells": step,
             "successes": int(sum(t["feasible"] for t in tries))}
    if best_wp is None:
        return C.no_path(planner, cfg.method, t0, f"no attempt of {cfg.method} reached the goal "
                         f"in {cfg.iterations} iterations (a path may still exist)", stats)
    stats["waypoints"] = int(len(best_wp))
    return C.path_from_cells(planner, C.waypoint_cells(best_wp), cfg.method, t0, stats)


class RRTPlanner(BaselinePlanner):
    """An RRT variant as a planner of its own (``config.variant``): ``prepare`` reads the
    free cells it samples, ``query`` grows ``config.attempts`` seeded trees and keeps the
    cheapest path, ``clear`` drops the cells."""

    config_type = RRTConfig
    #: The variant this class plans with.
    variant: ClassVar[str] = ""

    def __init__(self, planner: "Planner", config: RRTConfig | None = None, *,
                 free: C.FreeCells | None = None) -> None:
        super().__init__(planner, config, free=free)
        if self.config.variant != self.variant:
            raise InputError(f"{type(self).__name__} plans RRT variant {self.variant!r}, "
                             f"got a config for {self.config.variant!r}")
        self.cells: np.ndarray | None = None

    def _build(self) -> None:
        self.cells = self.free.get()

    def _drop(self) -> None:
        self.cells = None

    def _plan(self, s: tuple[int, int], g: tuple[int, int], t0: float, seed: int) -> Path:
        assert self.cells is not None
        return plan_rrt(self.planner, s, g, t0, self.config, seed, self.cells)


class RRTStarPlanner(RRTPlanner):
    """RRT* (paper settings: 3000 iterations, best of three attempts)."""

    method = RRT_STAR.method
    variant = RRT_STAR.variant

    @classmethod
    def default_config(cls) -> RRTConfig:
        return RRT_STAR


class RRTConnectPlanner(RRTPlanner):
    """RRT-Connect (paper settings: 10000 iterations, best of three attempts)."""

    method = RRT_CONNECT.method
    variant = RRT_CONNECT.variant

    @classmethod
    def default_config(cls) -> RRTConfig:
        return RRT_CONNECT
