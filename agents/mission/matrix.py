"""Ordered task-to-task travel matrices per agent type, from exact cost-optimal paths.

For one agent type, every source point (its agents' depots and every task) gets one exact
one-to-many Dijkstra on the planner's directed costs that stops once every target (every task,
and the type's depots for a return leg) is final; the paths to the targets are traced from the
search tree, and their time, energy and length are summed from the cost model's per-move terms
in one batched call.  The route minimises the transition cost ``w`` (the planner's objective);
``time_s`` and ``energy`` are the figures of that route.

Point order (the same for every type, and in every file written): the depots, one per agent in
agent order (points may repeat), then the tasks in task order.  Entries are ``+inf`` for pairs
the type cannot travel, ``NaN`` where nothing was computed (rows and columns of other types'
depots).
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from hophy_store.errors import InputError
from planner.kernels import matrix as KM
from planner.kernels import search as KS

__all__ = ["TravelMatrices", "travel_matrices", "MatrixWorkspace"]


@dataclass(frozen=True, eq=False)
class TravelMatrices:
    """Ordered matrices of one agent type over ``points_rc`` (depots first, then tasks).

    ``cost[i, j]`` is the optimal transition cost from point ``i`` to point ``j`` (the
    planner's ``w`` summed along the route); ``time_s``, ``energy`` (J) and ``length_m`` are the
    figures of that same route.  ``+inf``: no path; ``NaN``: not computed.  ``route(i, j)``
    gives the route's cells.
    """

    agent_type: str
    points_rc: np.ndarray  # (P, 2) int64
    n_depots: int
    cost: np.ndarray  # (P, P) float64
    time_s: np.ndarray
    energy: np.ndarray
    length_m: np.ndarray
    route_indptr: np.ndarray = field(repr=False)  # (P*P + 1,) int64 into route_cells
    route_cells: np.ndarray = field(repr=False)  # flat cell indices, int32/int64
    width: int = 0
    seconds: float = 0.0
    expansions: int = 0

    @property
    def n_points(self) -> int:
        return int(self.points_rc.shape[0])

    def route(self, i: int, j: int) -> np.ndarray:
        """``(n, 2)`` int64 cells of the route from point ``i`` to point ``j`` (empty: none)."""
        k = int(i) * self.n_points + int(j)
        flat = self.route_cells[self.route_indptr[k]:self.route_indptr[k + 1]].astype(np.int64)
        return np.stack(np.divmod(flat, self.width), axis=1)

    def infeasible_pairs(self) -> list[tuple[int, int]]:
        """Computed ordered pairs ``(i, j)``, ``i != j``, with no path (``+inf``)."""
        bad = np.isinf(self.time_s)
        np.fill_diagonal(bad, False)
        return [(int(i), int(j)) for i, j in np.argwhere(bad)]


class MatrixWorkspace:
    """Scratch arrays of one search thread (about 14 bytes per cell), reused across sources."""

    def __init__(self, n_cells: int) -> None:
        self.stamp = np.zeros(n_cells, dtype=np.int32)
        self.dist = np.empty(n_cells, dtype=np.float64)
        self.parent = np.empty(n_cells, dtype=np.int8)
        self.is_target = np.zeros(n_cells, dtype=np.uint8)
        self.gen = 0

    def next_gen(self) -> int:
        self.gen += 1
        if self.gen >= 2**30 - 1:
            self.stamp[:] = 0
            self.gen = 1
        return self.gen


def _rows_cols(points_rc: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    pts = np.asarray(points_rc, dtype=np.int64).reshape(-1, 2)
    h, w = shape
    out = (pts[:, 0] < 0) | (pts[:, 0] >= h) | (pts[:, 1] < 0) | (pts[:, 1] >= w)
    if out.any():
        i = int(np.flatnonzero(out)[0])
        raise InputError(f"point {i} at cell {tuple(pts[i])} is outside the {h} x {w} grid")
    return pts[:, 0] * w + pts[:, 1]


def travel_matrices(planner: Any, points_rc: np.ndarray, sources: np.ndarray, targets: np.ndarray,
                    *, n_depots: int, threads: int = 2,
                    progress: Callable[[int], None] | None = None) -> TravelMatrices:
    """Matrices of ``planner``'s agent from each point in ``sources`` to each in ``targets``
    (indices into ``points_rc``); everything else is NaN.

    ``planner`` is a :class:`planner.Planner` (its current context: rain and blockages
    count).  ``threads`` searches run at once (the kernels release the GIL); ``progress(n)``
    is called after each finished source.  Raises ``InputError`` for points off the grid.
    """
    t0 = time.perf_counter()
    grid = planner.grid
    h, w = grid.shape
    flat_pts = _rows_cols(points_rc, grid.shape)
    sources = np.asarray(sources, dtype=np.int64).ravel()
    targets = np.asarray(targets, dtype=np.int64).ravel()
    P = flat_pts.size
    planner.costs.ensure_all()
    costs_cm = np.ascontiguousarray(planner.costs.costs.T)  # cell-major (H*W, 8)
    lo, hi = KS.finite_cost_range(planner.costs.costs)
    if not np.isfinite(lo):
        raise InputError(f"agent {planner.agent.name!r} has no feasible move on this map")
    # exact for any width (the search reopens); Dial's width unless the cost range is extreme
    width = max(float(lo), float(hi) / KS.MAX_BUCKETS)
    no_mask = np.empty(0, dtype=np.uint8)
    target_cells = flat_pts[targets]
    # one search per distinct source cell
    uniq_src, first = np.unique(flat_pts[sources], return_index=True)
    local = threading.local()
    results: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, int]] = {}

    def run(src_cell: int) -> None:
        ws = getattr(local, "ws", None)
        if ws is None:
            ws = local.ws = MatrixWorkspace(h * w)
        gen = ws.next_gen()
        exp = KM.dijkstra_targets(costs_cm, h, w, int(src_cell), target_cells, no_mask, width,
                                  float(hi), ws.stamp, ws.dist, ws.parent, ws.is_target, gen)
        indptr, cells = KM.trace_targets(int(src_cell), target_cells, w, ws.stamp, ws.parent, gen)
        reached = ws.stamp[target_cells] >= 2 * gen
        dist = np.where(reached, ws.dist[target_cells], np.inf)
        results[int(src_cell)] = (dist, indptr, cells, int(exp))

    def run_and_report(src_cell: int) -> None:
        run(src_cell)
        if progress is not None:
            progress(1)

    if threads <= 1 or uniq_src.size <= 1:
        for c in uniq_src:
            run_and_report(int(c))
    else:
        with ThreadPoolExecutor(max_workers=threads) as pool:
            list(pool.map(run_and_report, [int(c) for c in uniq_src]))
    del costs_cm
    return _assemble(planner, points_rc, n_depots, sources, targets, flat_pts, results, t0)


def _assemble(planner: Any, points_rc: np.ndarray, n_depots: int, sources: np.ndarray,
              targets: np.ndarray, flat_pts: np.ndarray,
              results: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, int]],
              t0: float) -> TravelMatrices:
    """Matrices from the per-source searches: one batched ``move_terms`` call for all routes."""
    w = planner.grid.width
    P = flat_pts.size
    cost = np.full((P, P), np.nan)
    tim, energy, length = cost.copy(), cost.copy(), cost.copy()
    seg_cells: list[np.ndarray] = []
    seg_keys: list[np.ndarray] = []
    seg_len: list[np.ndarray] = []
    order = []
    for i in sources:
        dist, indptr, cells, _ = results[int(flat_pts[i])]
        cost[i, targets] = dist
        seg_cells.append(cells)
        seg_len.append(np.diff(indptr))
        seg_keys.append(int(i) * P + targets)
        order.append(int(i))
    all_cells = np.concatenate(seg_cells) if seg_cells else np.zeros(0, np.int64)
    lens = np.concatenate(seg_len) if seg_len else np.zeros(0, np.int64)
    keys = np.concatenate(seg_keys) if seg_keys else np.zeros(0, np.int64)
    indptr = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
    rows, cols, dirs, mptr = KM.path_moves(all_cells, indptr, w)
    terms = planner.model.move_terms(planner.inputs, planner.agent, rows, cols, dirs)
    def seg_sum(x: np.ndarray) -> np.ndarray:
        cs = np.concatenate([[0.0], np.cumsum(np.asarray(x, dtype=np.float64))])
        return cs[mptr[1:]] - cs[mptr[:-1]]

    ki, kj = np.divmod(keys, P)
    ok = lens > 0
    tim[ki, kj] = np.where(ok, seg_sum(terms.time_s), np.inf)
    energy[ki, kj] = np.where(ok, seg_sum(terms.energy), np.inf)
    length[ki, kj] = np.where(ok, seg_sum(terms.length_m), np.inf)
    # flat route store over all P*P pairs (empty for pairs not computed)
    per_pair = np.zeros(P * P, dtype=np.int64)
    per_pair[keys] = lens
    r_indptr = np.concatenate([[0], np.cumsum(per_pair)]).astype(np.int64)
    r_cells = np.empty(int(r_indptr[-1]), dtype=np.int32 if planner.grid.n_cells < 2**31 else np.int64)
    for n, k in enumerate(keys):
        r_cells[r_indptr[k]:r_indptr[k + 1]] = all_cells[indptr[n]:indptr[n + 1]]
    exp = sum(results[c][3] for c in results)
    return TravelMatrices(agent_type=planner.agent.name,
                          points_rc=np.asarray(points_rc, dtype=np.int64).reshape(-1, 2),
                          n_depots=int(n_depots), cost=cost, time_s=tim, energy=energy,
                          length_m=length, route_indptr=r_indptr, route_cells=r_cells, width=w,
                          seconds=time.perf_counter() - t0, expansions=int(exp))
