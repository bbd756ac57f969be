"""2-stage PRM + A* (after Zheng et al. 2024): a probabilistic roadmap, then pixel refinement.

Stage 1: a roadmap of seeded uniform samples on free cells, each joined to its ``k`` nearest
samples by straight raster segments checked and scored cell by cell in both directions: a
segment through a cell the agent cannot occupy is no edge; along the others each move costs its
directed cost, an infeasible move ``infeasible_factor`` x the median move cost (stage 1 is a
guide: on steep maps almost every straight segment crosses some infeasible move, and a roadmap
of strictly feasible segments falls apart).  A query links the start to its ``k`` nearest
samples, those of the goal to the goal, and takes the roadmap's shortest path.  Stage 2: the
roadmap path is dilated into a corridor of ``corridor_radius`` cells and exact directed pixel
A* (:func:`planner.search.astar`, octile bound) runs inside it; no feasible path inside the
corridor is a failure (NO_PATH), as in the two-stage method.

:class:`PRMPlanner` is the baseline (prepare / query / clear); :class:`PRMRoadmap` the roadmap
it prepares (re-scored, samples kept, when the planner's context changes).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from hophy_store.errors import InputError
from hophy_store.grid import step_dirs

from ..kernels import baselines as K
from ..kernels.corridor import polyline_corridor
from ..path import Path, Status
from ..search import astar
from . import common as C
from .base import BaselinePlanner

if TYPE_CHECKING:
    from ..planner import Planner

METHOD = "prm"


@dataclass(frozen=True)
class PRMConfig:
    """``samples`` roadmap nodes (0: one per ``cells_per_sample`` free cells, between 500 and
    ``max_samples``), ``k`` nearest neighbours per node, ``corridor_radius`` cells for the
    refinement.  Defaults: measured on gardiner and zion, denser roadmaps connect more pairs
    (straight edges across terrain with scattered infeasible moves fail often) up to about
    one node per 16 free cells."""

    samples: int = 0
    cells_per_sample: int = 16
    max_samples: int = 100_000
    k: int = 15
    corridor_radius: int = 24
    infeasible_factor: float = 20.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.samples < 0 or self.cells_per_sample < 1:
            raise InputError(f"samples must be >= 0 and cells_per_sample >= 1, got "
                             f"{self.samples}, {self.cells_per_sample}")
        if self.k < 1:
            raise InputError(f"k must be >= 1, got {self.k}")
        if self.corridor_radius < 1:
            raise InputError(f"corridor_radius must be >= 1 cell, got {self.corridor_radius}")
        if not self.infeasible_factor > 0:
            raise InputError(f"infeasible_factor must be > 0, got {self.infeasible_factor}")

    def n_samples(self, n_free: int) -> int:
        if self.samples:
            return min(self.samples, n_free)
        return int(min(n_free, np.clip(n_free // self.cells_per_sample, 500, self.max_samples)))


class PRMRoadmap:
    """The roadmap of one planner's map (sampled on the cells ``free`` lists, by default the
    planner's current free cells); :meth:`reweight` after the costs change."""

    def __init__(self, planner: "Planner", config: PRMConfig | None = None,
                 free: C.FreeCells | None = None) -> None:
        from scipy.spatial import cKDTree  # here: importing scipy.spatial takes ~0.1 s

        t0 = time.perf_counter()
        self.config = cfg = config or PRMConfig()
        self.shape = planner.grid.shape
        self.width = planner.grid.width
        self._free_cells = free if free is not None else C.FreeCells(planner)
        free = self._free_cells.get()
        if free.size == 0:
            raise InputError("no free cell to sample a roadmap on: the agent can enter no cell")
        rng = np.random.default_rng(cfg.seed)
        n = cfg.n_samples(int(free.size))
        pick = np.unique(rng.integers(0, free.size, size=2 * n))
        pick = rng.permutation(pick)[:n]
        self.nodes = C.rc_array(np.sort(free[pick]), self.width)
        self.tree = cKDTree(self.nodes)
        k = min(cfg.k + 1, len(self.nodes))
        _, nb = self.tree.query(self.nodes, k=k)
        nb = np.asarray(nb).reshape(len(self.nodes), k)
        src = np.repeat(np.arange(len(self.nodes)), k - 1)
        dst = nb[:, 1:].ravel()
        # symmetric k-NN graph, both directions scored separately (costs are directed)
        a = np.minimum(src, dst)
        b = np.maximum(src, dst)
        u = np.unique(a * len(self.nodes) + b)
        a, b = np.divmod(u, len(self.nodes))
        self._edge_src = np.concatenate([a, b]).astype(np.int64)
        self._edge_dst = np.concatenate([b, a]).astype(np.int64)
        self._mask = np.zeros(planner.grid.n_cells, dtype=bool)
        self._mask_bbox: tuple[int, int, int, int] | None = None
        self.reweight(planner)
        self.build_s = time.perf_counter() - t0

    @property
    def n_nodes(self) -> int:
        return int(len(self.nodes))

    def reweight(self, planner: "Planner") -> float:
        """Re-score every roadmap edge on the planner's current costs; returns seconds."""
        t0 = time.perf_counter()
        costs = C.full_costs(planner)
        self._free = np.zeros(planner.grid.n_cells, dtype=np.uint8)
        self._free[self._free_cells.get()] = 1
        finite = costs[np.isfinite(costs)]
        step = max(1, finite.size // 200_000)
        self.penalty = float(self.config.infeasible_factor * np.median(finite[::step]))
        w = self._guide(costs, self.nodes[self._edge_src], self.nodes[self._edge_dst])
        ok = np.isfinite(w)
        self.indptr, self.indices, self.weights = C.csr(
            len(self.nodes), self._edge_src[ok], self._edge_dst[ok], w[ok])
        self.n_edges = int(ok.sum())
        return time.perf_counter() - t0

    def _guide(self, costs: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
        src = np.ascontiguousarray(src, dtype=np.int64)
        dst = np.ascontiguousarray(dst, dtype=np.int64)
        if len(src) < C._PARALLEL_MIN:
            return K.segments_guide_cost_serial(costs, self.width, self._free, src, dst,
                                                self.penalty)
        return K.segments_guide_cost(costs, self.width, self._free, src, dst, self.penalty)

    def _links(self, costs: np.ndarray, rc: tuple[int, int], out: bool
               ) -> tuple[np.ndarray, np.ndarray]:
        k = min(self.config.k, len(self.nodes))
        _, nb = self.tree.query(np.asarray(rc, dtype=np.float64), k=k)
        nb = np.atleast_1d(np.asarray(nb, dtype=np.int64))
        here = np.tile(np.asarray(rc, dtype=np.int64), (len(nb), 1))
        if out:
            return nb, self._guide(costs, here, self.nodes[nb])
        return nb, self._guide(costs, self.nodes[nb], here)

    def roadmap_route(self, planner: "Planner", s: tuple[int, int], g: tuple[int, int]
                      ) -> tuple[float, np.ndarray]:
        """Stage 1: (guide cost, waypoints start..goal) on the roadmap as last weighted
        (callers re-weight it after the planner's costs changed); (+inf, empty) if none."""
        costs = C.full_costs(planner)
        src, src_cost = self._links(costs, s, out=True)
        dst, dst_cost = self._links(costs, g, out=False)
        total, route = K.graph_route(self.indptr, self.indices, self.weights, src, src_cost,
                                     dst, dst_cost)
        direct = float(self._guide(costs, np.array([s]), np.array([g]))[0])
        if not (np.isfinite(total) or np.isfinite(direct)):
            return np.inf, np.zeros((0, 2), dtype=np.int64)
        if direct <= total:
            return direct, np.array([s, g], dtype=np.int64)
        return total, np.concatenate([[s], self.nodes[route], [g]]).astype(np.int64)

    def _corridor(self, waypoints: np.ndarray) -> tuple[np.ndarray, int]:
        """Write the corridor around ``waypoints`` into the reusable full-grid mask; returns
        (mask, corridor cells)."""
        m2 = self._mask.reshape(self.shape)
        if self._mask_bbox is not None:
            a0, b0, a1, b1 = self._mask_bbox
            m2[a0:a1, b0:b1] = False
        bbox, sub = polyline_corridor(waypoints, self.config.corridor_radius, self.shape)
        r0, c0, r1, c1 = bbox
        m2[r0:r1, c0:c1] = sub
        # the drawn segments are inside the pen; keep their cells in for certain
        cells = C.waypoint_cells(waypoints)
        m2[cells[:, 0], cells[:, 1]] = True
        self._last_cells = cells
        self._mask_bbox = bbox
        return self._mask, int(m2[r0:r1, c0:c1].sum())

    def plan(self, planner: "Planner", s: tuple[int, int], g: tuple[int, int], t0: float
             ) -> Path:
        road_cost, wp = self.roadmap_route(planner, s, g)
        stats = {"roadmap_nodes": self.n_nodes, "roadmap_edges": self.n_edges}
        if len(wp) == 0:
            return C.no_path(planner, METHOD, t0, "no route on the probabilistic roadmap (a "
                             "pixel path may still exist)", stats)
        stats.update(roadmap_cost=float(road_cost), waypoints=int(len(wp)))
        mask, n_corridor = self._corridor(wp)
        res = astar(C.full_costs(planner), self.shape, s, g,
                    cell_size_m=planner.grid.cell_size_m, lower_bound=planner.lower_bound,
                    mask=mask)
        stats["corridor_cells"] = n_corridor
        roadmap_true = _true_cost(C.full_costs(planner), self.width, self._last_cells)
        stats["roadmap_feasible"] = bool(np.isfinite(roadmap_true))
        stats["roadmap_true_cost"] = roadmap_true if np.isfinite(roadmap_true) else None
        if res.status != Status.EXACT:
            stats["refine_status"] = res.status
            return C.no_path(planner, METHOD, t0, "no feasible path inside the corridor around "
                             "the roadmap route (a pixel path may still exist)", stats,
                             res.expansions)
        return C.path_from_cells(planner, res.cells, METHOD, t0, stats, res.expansions)


class PRMPlanner(BaselinePlanner):
    """PRM + A* as a planner of its own: ``prepare`` samples and scores the roadmap (re-scores
    its edges after a context change), ``query`` routes on it and refines in a corridor,
    ``clear`` drops it."""

    method = METHOD
    config_type = PRMConfig

    def __init__(self, planner: "Planner", config: PRMConfig | None = None, *,
                 free: C.FreeCells | None = None) -> None:
        super().__init__(planner, config, free=free)
        self.roadmap: PRMRoadmap | None = None

    def _build(self) -> None:
        self.roadmap = PRMRoadmap(self.planner, self.config, self.free)

    def _refresh(self) -> None:
        assert self.roadmap is not None
        self.roadmap.reweight(self.planner)

    def _drop(self) -> None:
        self.roadmap = None

    def _plan(self, s: tuple[int, int], g: tuple[int, int], t0: float, seed: int) -> Path:
        assert self.roadmap is not None
        return self.roadmap.plan(self.planner, s, g, t0)


def _true_cost(costs: np.ndarray, width: int, cells: np.ndarray) -> float:
    """Sum of the directed move costs along ``cells`` (+inf if one is infeasible)."""
    if len(cells) < 2:
        return 0.0
    d = np.diff(cells, axis=0)
    k = step_dirs(d)
    return float(costs[k, cells[:-1, 0] * width + cells[:-1, 1]].astype(np.float64).sum())

