"""CLEAR-style flat semantic-geometric region graph (written from the paper's description).

Regions are seeded in flat areas (the flattest free cell of every ``spacing``-cell block) and
along land-cover boundaries (the boundary cell nearest each block's centre), and the free cells
are split among the seeds by a Voronoi partition (geodesic: nearest seed by travelled length
over feasible moves).  Adjacent regions (a feasible move from one into the other) are joined by
directed edges weighted by the cost along the straight raster segment between their seeds
(``+inf``, i.e. no edge, when that segment crosses an infeasible move).  A query links the start
to the seeds of its own and the adjacent regions (and those seeds to the goal), takes the
graph's shortest path and returns the seed sequence joined by straight segments, with no pixel
refinement: the cost and length deviation the flat abstraction has.

:class:`ClearPlanner` is the baseline (prepare / query / clear); :class:`ClearGraph` the region
graph it prepares (re-scored, seeds and regions kept, when the planner's context changes).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from hophy_store.errors import InputError

from ..kernels import baselines as K
from ..path import Path
from . import common as C
from .base import BaselinePlanner

if TYPE_CHECKING:
    from ..planner import Planner

METHOD = "clear"


@dataclass(frozen=True)
class ClearConfig:
    """``spacing_cells``: seed block size; ``flat_grade_pct``: cells at or below it count
    as flat (a block's seed prefers them)."""

    spacing_cells: int = 12
    flat_grade_pct: float = 10.0

    def __post_init__(self) -> None:
        if self.spacing_cells < 2:
            raise InputError(f"spacing_cells must be >= 2, got {self.spacing_cells}")
        if not self.flat_grade_pct >= 0:
            raise InputError(f"flat_grade_pct must be >= 0, got {self.flat_grade_pct}")


class ClearGraph:
    """The region graph of one planner's map (seeded on the cells ``free`` lists, by default
    the planner's current free cells); :meth:`reweight` after the costs change."""

    def __init__(self, planner: "Planner", config: ClearConfig | None = None,
                 free: C.FreeCells | None = None) -> None:
        t0 = time.perf_counter()
        self.config = config or ClearConfig()
        self.shape = planner.grid.shape
        self.width = planner.grid.width
        free_mask = np.zeros(planner.grid.n_cells, dtype=bool)
        free_mask[(free if free is not None else C.FreeCells(planner)).get()] = True
        terrain = planner.snapshot.terrain
        self.seeds = _seed_cells(free_mask.reshape(self.shape), terrain.grade_pct,
                                 terrain.landcover, self.config)
        if len(self.seeds) == 0:
            raise InputError("no free cell to seed CLEAR regions on: the agent can enter no cell")
        costs = C.full_costs(planner)
        self.region = _voronoi(costs, self.seeds, self.shape)
        a, b = _adjacent_regions(costs, self.region, len(self.seeds))
        # undirected adjacency (for linking endpoints to nearby seeds)
        und = np.unique(np.concatenate([a * len(self.seeds) + b, b * len(self.seeds) + a]))
        ua, ub = np.divmod(und, len(self.seeds))
        self.adj_ptr, self.adj_idx, _ = C.csr(len(self.seeds), ua, ub, np.zeros(ua.size))
        self._edge_src = a
        self._edge_dst = b
        self.build_s = time.perf_counter() - t0
        self.reweight(planner)
        self.build_s = time.perf_counter() - t0

    @property
    def n_regions(self) -> int:
        return int(len(self.seeds))

    def reweight(self, planner: "Planner") -> float:
        """Re-score every region edge on the planner's current costs; returns seconds."""
        t0 = time.perf_counter()
        costs = C.full_costs(planner)
        w = C.segments_cost(costs, self.width, self.seeds[self._edge_src],
                            self.seeds[self._edge_dst])
        ok = np.isfinite(w)
        self.indptr, self.indices, self.weights = C.csr(
            len(self.seeds), self._edge_src[ok], self._edge_dst[ok], w[ok])
        self.n_edges = int(ok.sum())
        return time.perf_counter() - t0

    def _near_seeds(self, rc: tuple[int, int]) -> np.ndarray:
        """Seeds of the cell's region and of the regions adjacent to it."""
        reg = int(self.region[rc])
        if reg < 0:
            return np.zeros(0, dtype=np.int64)
        nb = self.adj_idx[self.adj_ptr[reg]:self.adj_ptr[reg + 1]]
        return np.unique(np.concatenate([[reg], nb]))

    def plan(self, planner: "Planner", s: tuple[int, int], g: tuple[int, int], t0: float
             ) -> Path:
        """Route from ``s`` to ``g`` on the graph as last weighted (callers re-weight it
        after the planner's costs changed)."""
        costs = C.full_costs(planner)
        src = self._near_seeds(s)
        dst = self._near_seeds(g)
        src_cost = C.segments_cost(costs, self.width, np.tile(s, (len(src), 1)), self.seeds[src])
        dst_cost = C.segments_cost(costs, self.width, self.seeds[dst], np.tile(g, (len(dst), 1)))
        total, route = K.graph_route(self.indptr, self.indices, self.weights, src, src_cost,
                                     dst, dst_cost)
        direct = np.inf
        if len(np.intersect1d(src, dst)):  # endpoints in the same or adjacent regions
            direct = C.segment_cost(costs, self.width, s, g)
        stats = {"regions": self.n_regions, "region_edges": self.n_edges}
        if not (np.isfinite(total) or np.isfinite(direct)):
            return C.no_path(planner, METHOD, t0, "no route on the CLEAR region graph (a pixel "
                             "path may still exist)", stats)
        if direct <= total:
            wp = np.array([s, g], dtype=np.int64)
        else:
            wp = np.concatenate([[s], self.seeds[route], [g]]).astype(np.int64)
        stats["waypoints"] = int(len(wp))
        return C.path_from_cells(planner, C.waypoint_cells(wp), METHOD, t0, stats)


class ClearPlanner(BaselinePlanner):
    """CLEAR as a planner of its own: ``prepare`` builds the region graph (re-scores its
    edges after a context change), ``query`` routes on it, ``clear`` drops it."""

    method = METHOD
    config_type = ClearConfig

    def __init__(self, planner: "Planner", config: ClearConfig | None = None, *,
                 free: C.FreeCells | None = None) -> None:
        super().__init__(planner, config, free=free)
        self.graph: ClearGraph | None = None

    def _build(self) -> None:
        self.graph = ClearGraph(self.planner, self.config, self.free)

    def _refresh(self) -> None:
        assert self.graph is not None
        self.graph.reweight(self.planner)

    def _drop(self) -> None:
        self.graph = None

    def _plan(self, s: tuple[int, int], g: tuple[int, int], t0: float, seed: int) -> Path:
        assert self.graph is not None
        return self.graph.plan(self.planner, s, g, t0)


# ----------------------------------------------------------------------------- construction


def _blocks(a: np.ndarray, s: int, fill: float) -> np.ndarray:
    """(nby, nbx, s*s) view of ``a`` cut into ``s`` x ``s`` blocks (padded with ``fill``)."""
    h, w = a.shape
    nby, nbx = -(-h // s), -(-w // s)
    pad = np.full((nby * s, nbx * s), fill, dtype=np.float64)
    pad[:h, :w] = a
    return pad.reshape(nby, s, nbx, s).transpose(0, 2, 1, 3).reshape(nby, nbx, s * s)


def _block_argmin(score: np.ndarray, s: int, shape: tuple[int, int]) -> np.ndarray:
    """(n, 2) cells: per block, the cell of smallest finite ``score`` (blocks with none skipped)."""
    b = _blocks(score, s, np.inf)
    k = b.argmin(axis=2)
    best = np.take_along_axis(b, k[..., None], axis=2)[..., 0]
    by, bx = np.nonzero(np.isfinite(best))
    kk = k[by, bx]
    rows = by * s + kk // s
    cols = bx * s + kk % s
    return np.stack([rows, cols], axis=1).astype(np.int64)


def _seed_cells(free: np.ndarray, grade_pct: np.ndarray, landcover: np.ndarray,
                cfg: ClearConfig) -> np.ndarray:
    """Flat seeds (one per block: the flattest free cell, flat ones first) and land-cover
    boundary seeds (one per block: the boundary cell nearest the block centre)."""
    s = cfg.spacing_cells
    h, w = free.shape
    grade = np.where(np.isfinite(grade_pct), grade_pct, 1e6).astype(np.float64)
    flat_score = np.where(free, grade + np.where(grade <= cfg.flat_grade_pct, 0.0, 1e3), np.inf)
    flat = _block_argmin(flat_score, s, (h, w))
    lc = landcover.astype(np.int16)
    edge = np.zeros((h, w), dtype=bool)
    diff_v = (lc[1:, :] != lc[:-1, :]) & free[1:, :] & free[:-1, :]
    diff_h = (lc[:, 1:] != lc[:, :-1]) & free[:, 1:] & free[:, :-1]
    edge[1:, :] |= diff_v
    edge[:-1, :] |= diff_v
    edge[:, 1:] |= diff_h
    edge[:, :-1] |= diff_h
    centre = (s - 1) / 2.0
    d2 = ((np.arange(h) % s - centre) ** 2)[:, None] + ((np.arange(w) % s - centre) ** 2)[None, :]
    boundary = _block_argmin(np.where(edge, d2, np.inf), s, (h, w))
    seeds = np.concatenate([flat, boundary])
    flat_ids = np.unique(seeds[:, 0] * w + seeds[:, 1])
    return np.stack(np.divmod(flat_ids, w), axis=1).astype(np.int64)


def _voronoi(costs: np.ndarray, seeds: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """int64 (H, W) region of every cell: the seed nearest by travelled length over feasible
    moves (a geodesic Voronoi partition, so regions never straddle an obstacle); -1 where no
    seed reaches."""
    h, w = shape
    flat = np.ascontiguousarray(seeds[:, 0] * w + seeds[:, 1], dtype=np.int64)
    return K.geodesic_voronoi(costs, h, w, flat).reshape(shape)


def _adjacent_regions(costs: np.ndarray, region: np.ndarray, n: int
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Directed region pairs ``(a, b)`` with a feasible move from a cell of ``a`` into ``b``."""
    h, w = region.shape
    keys = np.unique(K.region_pairs(costs, h, w, np.ascontiguousarray(region.ravel())))
    a, b = np.divmod(keys, n)
    return a.astype(np.int64), b.astype(np.int64)
