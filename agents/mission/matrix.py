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
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Sequence

import numpy as np

from hophy_store.arrays import lengths_ptr
from hophy_store.errors import InputError
from planner.kernels import matrix as KM
from planner.kernels import search as KS

__all__ = ["TravelMatrices", "travel_matrices", "refine_pairs", "MatrixWorkspace"]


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
    #: (P, P) bool: the entry is the figure of a cost-optimal route (or an exact "no path");
    #: None: every computed entry is
    exact: np.ndarray | None = field(default=None, repr=False)
    #: (P, P) int32: for an inexact entry made of two legs, the point in between (else -1)
    via: np.ndarray | None = field(default=None, repr=False)

    @property
    def n_points(self) -> int:
        return int(self.points_rc.shape[0])

    def is_exact(self, i: int, j: int) -> bool:
        """True when entry ``(i, j)`` is the figure of a cost-optimal route."""
        return self.exact is None or bool(self.exact[int(i), int(j)])

    def route(self, i: int, j: int) -> np.ndarray:
        """``(n, 2)`` int64 cells of the route from point ``i`` to point ``j`` (empty: none)."""
        i, j = int(i), int(j)
        if self.via is not None and self.via[i, j] >= 0:
            k = int(self.via[i, j])
            a, b = self.route(i, k), self.route(k, j)
            return np.concatenate([a, b[1:]]) if len(a) and len(b) else np.zeros((0, 2), np.int64)
        k = i * self.n_points + j
        flat = self.route_cells[self.route_indptr[k]:self.route_indptr[k + 1]].astype(np.int64)
        return np.stack(np.divmod(flat, self.width), axis=1)

    def infeasible_pairs(self) -> list[tuple[int, int]]:
        """Computed ordered pairs ``(i, j)``, ``i != j``, with no path (``+inf``)."""
        bad = np.isinf(self.time_s)
        np.fill_diagonal(bad, False)
        return [(int(i), int(j)) for i, j in np.argwhere(bad)]


class MatrixWorkspace:
    """Scratch arrays of one search thread (about 17 bytes per cell), reused across sources:
    only the cells the previous search touched are reset."""

    def __init__(self, n_cells: int) -> None:
        self.dist = np.full(n_cells, np.inf, dtype=np.float64)
        self.parent = np.empty(n_cells, dtype=np.int8)
        self.is_target = np.zeros(n_cells, dtype=np.uint8)
        self.touched = np.empty(n_cells, dtype=np.int32)
        self.n_touched = 0

    def reset(self) -> None:
        """Forget the previous search (``dist`` back to ``+inf`` where it wrote)."""
        KM.reset_workspace(self.dist, self.touched, self.n_touched)
        self.n_touched = 0


def _rows_cols(points_rc: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    pts = np.asarray(points_rc, dtype=np.int64).reshape(-1, 2)
    h, w = shape
    out = (pts[:, 0] < 0) | (pts[:, 0] >= h) | (pts[:, 1] < 0) | (pts[:, 1] >= w)
    if out.any():
        i = int(np.flatnonzero(out)[0])
        raise InputError(f"point {i} at cell {tuple(pts[i])} is outside the {h} x {w} grid")
    return pts[:, 0] * w + pts[:, 1]


def travel_matrices(planner: Any, points_rc: np.ndarray, sources: np.ndarray, targets: np.ndarray,
                    *, n_depots: int, threads: int = 2, coarsen: int = 1, nearest: int = 0,
                    progress: Callable[[int], None] | None = None) -> TravelMatrices:
    """Matrices of ``planner``'s agent from each point in ``sources`` to each in ``targets``
    (indices into ``points_rc``); everything else is NaN.

    ``planner`` is a :class:`planner.Planner` (its current context: rain and blockages
    count).  ``threads`` searches run at once (the kernels release the GIL); ``progress(n)``
    is called after each finished source.  ``coarsen = 1``: exact cost-optimal routes.
    ``coarsen = k > 1``: the fast approximation of :func:`_coarse_results` (real, feasible
    routes whose cost is at or above the optimum; every entry inexact).  ``nearest = K > 0``
    (with ``coarsen = 1``): each search stops once the ``K`` nearest of its targets are
    settled; those entries (and every target as near) are exact, the others are the cheapest
    chain of exact legs through other points (:func:`_close_chains`: a real route, cost at or
    above the optimum, marked inexact).  Raises ``InputError`` for points off the grid or a
    negative ``nearest``.
    """
    t0 = time.perf_counter()
    grid = planner.grid
    flat_pts = _rows_cols(points_rc, grid.shape)
    sources = np.asarray(sources, dtype=np.int64).ravel()
    targets = np.asarray(targets, dtype=np.int64).ravel()
    if coarsen < 1:
        raise InputError(f"coarsen must be >= 1, got {coarsen}")
    if nearest < 0:
        raise InputError(f"nearest must be >= 0 (0: every target), got {nearest}")
    planner.costs.ensure_all()
    if coarsen == 1:
        results = _exact_results(planner, flat_pts, sources, targets, threads, progress, nearest)
    else:
        results = _coarse_results(planner, flat_pts, sources, targets, coarsen, threads, progress)
    bounded = coarsen == 1 and nearest > 0
    entries = [(int(i), targets, *results[int(flat_pts[i])][:2],
                results[int(flat_pts[i])][3] if bounded else None) for i in sources]
    exp = sum(r[2] for r in results.values())
    m = _assemble(planner, points_rc, n_depots, entries, exp, t0, exact=coarsen == 1)
    if not bounded:
        return m
    m = _close_chains(m)
    open_pairs = [(int(i), int(j)) for i, j in np.argwhere(np.isnan(m.cost) & ~m.exact)
                  if i in set(sources.tolist()) and j in set(targets.tolist())]
    if open_pairs:  # no chain of exact legs: search those exactly (to every such target)
        m = refine_pairs(planner, m, open_pairs, threads=threads)
    return replace(m, seconds=time.perf_counter() - t0)


def _close_chains(m: TravelMatrices) -> TravelMatrices:
    """Fill the unknown (NaN, inexact) entries of computed rows with the cheapest chain of
    known entries (Floyd-Warshall on cost), summing time, energy and length along the chain;
    ``via`` records the split point.  Entries without any chain stay NaN."""
    P = m.n_points
    cost = np.where(np.isnan(m.cost), np.inf, m.cost)
    via = np.full((P, P), -1, dtype=np.int64)
    for k in range(P):
        cand = cost[:, k:k + 1] + cost[k:k + 1, :]
        better = cand < cost
        if better.any():
            cost = np.where(better, cand, cost)
            via[better] = k
    pending = np.isnan(m.cost) & ~m.exact & np.isfinite(cost)
    out = {k: getattr(m, k).copy() for k in ("cost", "time_s", "energy", "length_m")}
    known = ~np.isnan(m.cost)
    memo: dict[tuple[int, int], tuple[float, float, float, float]] = {}

    def figures(i: int, j: int) -> tuple[float, float, float, float]:
        if known[i, j]:
            return tuple(float(out[k][i, j]) for k in ("cost", "time_s", "energy", "length_m"))
        if (i, j) not in memo:
            v = int(via[i, j])
            a, b = figures(i, v), figures(v, j)
            memo[(i, j)] = tuple(x + y for x, y in zip(a, b))
        return memo[(i, j)]

    for i, j in np.argwhere(pending):
        for k, x in zip(("cost", "time_s", "energy", "length_m"), figures(int(i), int(j))):
            out[k][i, j] = x
    # a chain's legs may themselves be chains; keep the split of each filled entry only
    v_out = np.where(pending, via, -1).astype(np.int32)
    return replace(m, via=v_out, **out)


def refine_pairs(planner: Any, m: TravelMatrices, pairs: Sequence[tuple[int, int]], *,
                 threads: int = 2) -> TravelMatrices:
    """``m`` with the entries and routes of ``pairs`` replaced by exact cost-optimal ones
    (pairs already exact are skipped).

    One exact search per distinct source, stopping at that source's own targets (cheap for the
    short legs of a planned route).  Used to make the legs of a plan exact after optimising
    over approximate matrices.
    """
    t0 = time.perf_counter()
    flat_pts = _rows_cols(m.points_rc, planner.grid.shape)
    by_src: dict[int, list[int]] = {}
    for i, j in pairs:
        if not m.is_exact(i, j):
            by_src.setdefault(int(i), []).append(int(j))
    if not by_src:
        return m
    targets = {i: np.asarray(sorted(set(tj)), dtype=np.int64) for i, tj in by_src.items()}
    # distinct source points may share a cell: one search per cell, to all its targets
    cell_tg: dict[int, set[int]] = {}
    for i, tg in targets.items():
        cell_tg.setdefault(int(flat_pts[i]), set()).update(int(j) for j in tg)
    order = {c: np.asarray(sorted(tg), dtype=np.int64) for c, tg in cell_tg.items()}
    res = _run_jobs(search_costs(planner), planner.grid.shape,
                    [(c, flat_pts[tg]) for c, tg in order.items()], threads, None)
    entries = []
    for i, tg in targets.items():
        c = int(flat_pts[i])
        indptr, cells, _, _ = res[c]
        pos = np.searchsorted(order[c], tg)
        sub_ptr = lengths_ptr(indptr[pos + 1] - indptr[pos])
        sub = np.concatenate([cells[indptr[p]:indptr[p + 1]] for p in pos])
        entries.append((i, tg, sub_ptr, sub, None))
    exp = sum(r[2] for r in res.values())
    fresh = _assemble(planner, m.points_rc, m.n_depots, entries, exp, t0, exact=True)
    return _merge(m, fresh, [(i, int(j)) for i, tgt, _, _, _ in entries for j in tgt])


def _merge(m: TravelMatrices, fresh: TravelMatrices, pairs: list[tuple[int, int]]
           ) -> TravelMatrices:
    P = m.n_points
    out = {k: getattr(m, k).copy() for k in ("cost", "time_s", "energy", "length_m")}
    exact = (np.ones((P, P), dtype=bool) if m.exact is None else m.exact.copy())
    via = None if m.via is None else m.via.copy()
    use_fresh = np.zeros(P * P, dtype=bool)
    for i, j in pairs:
        use_fresh[i * P + j] = True
        exact[i, j] = True
        if via is not None:
            via[i, j] = -1
        for k in out:
            out[k][i, j] = getattr(fresh, k)[i, j]
    lens = np.where(use_fresh, np.diff(fresh.route_indptr), np.diff(m.route_indptr))
    indptr = lengths_ptr(lens)
    cells = np.empty(int(indptr[-1]), dtype=m.route_cells.dtype)
    for key in np.flatnonzero(lens):
        src = fresh if use_fresh[key] else m
        cells[indptr[key]:indptr[key + 1]] = src.route_cells[
            src.route_indptr[key]:src.route_indptr[key + 1]]
    return TravelMatrices(agent_type=m.agent_type, points_rc=m.points_rc, n_depots=m.n_depots,
                          route_indptr=indptr, route_cells=cells, width=m.width,
                          seconds=m.seconds + fresh.seconds,
                          expansions=m.expansions + fresh.expansions, exact=exact, via=via, **out)


def _width(costs: np.ndarray) -> tuple[float, float, float]:
    """``(bucket width, smallest, largest)`` finite move cost of direction-major costs."""
    lo, hi = KS.finite_cost_range(costs)
    if not np.isfinite(lo):
        raise InputError("the agent has no feasible move on this map")
    # exact for any width (the search reopens); Dial's width unless the cost range is extreme
    return max(float(lo), float(hi) / KS.MAX_BUCKETS), float(lo), float(hi)


def search_costs(planner: Any) -> np.ndarray:
    """The planner's current costs as the guarded cell-major array the matrix kernels read
    (:func:`planner.kernels.search.search_layout`)."""
    planner.costs.ensure_all()
    h, w = planner.grid.shape
    return KS.search_layout(planner.costs.costs, h, w, False)


#: one search result: traced paths to the search's targets, expansions, settled target cells
_Result = tuple[np.ndarray, np.ndarray, int, np.ndarray]


def _run_sources(costs_cm: np.ndarray, shape: tuple[int, int], src_cells: np.ndarray,
                 target_cells: np.ndarray, threads: int,
                 progress: Callable[[int], None] | None, nearest: int = 0,
                 ) -> dict[int, _Result]:
    """One :func:`dijkstra_targets` per distinct source cell to the same targets:
    cell -> ``(indptr, cells, expansions, settled)`` of the traced paths to every target."""
    jobs = [(int(c), target_cells) for c in np.unique(src_cells)]
    return _run_jobs(costs_cm, shape, jobs, threads, progress, nearest)


def _run_jobs(costs_cm: np.ndarray, shape: tuple[int, int],
              jobs: list[tuple[int, np.ndarray]], threads: int,
              progress: Callable[[int], None] | None, nearest: int = 0,
              ) -> dict[int, _Result]:
    """Searches ``(source cell, its target cells)``, ``threads`` at once, one workspace per
    thread: source cell -> ``(indptr, cells, expansions, settled)``.  ``nearest > 0``: each
    search stops once that many of its targets are settled (the nearest ones); unsettled
    targets get empty paths and ``settled`` False."""
    h, w = shape
    width, lo, hi = _width(costs_cm.T)
    local = threading.local()
    results: dict[int, _Result] = {}
    workspaces: list[MatrixWorkspace] = []
    lock = threading.Lock()

    def run(job: tuple[int, np.ndarray]) -> None:
        src_cell, target_cells = job
        ws = getattr(local, "ws", None)
        if ws is None:
            ws = local.ws = MatrixWorkspace(h * w)
            with lock:
                workspaces.append(ws)
        ws.reset()
        need = int(nearest) if nearest > 0 else len(target_cells)
        exp, ws.n_touched, _, _ = KM.dijkstra_targets(
            costs_cm, w, src_cell, target_cells, need, width, lo, hi, ws.dist, ws.parent,
            ws.is_target, ws.touched)
        indptr, cells = KM.trace_targets(src_cell, target_cells, w, ws.dist, ws.parent)
        results[src_cell] = (indptr, cells, int(exp), ws.dist[target_cells] < 0.0)
        if progress is not None:
            progress(1)

    if threads <= 1 or len(jobs) <= 1:
        for job in jobs:
            run(job)
    else:
        with ThreadPoolExecutor(max_workers=threads) as pool:
            list(pool.map(run, jobs))
    return results


def _exact_results(planner: Any, flat_pts: np.ndarray, sources: np.ndarray, targets: np.ndarray,
                   threads: int, progress: Callable[[int], None] | None, nearest: int = 0
                   ) -> dict[int, _Result]:
    """Exact cost-optimal routes: one one-to-many search per distinct source cell (to its
    ``nearest`` nearest targets only, when > 0)."""
    return _run_sources(search_costs(planner), planner.grid.shape, flat_pts[sources],
                        flat_pts[targets], threads, progress, nearest)


def _connector(planner: Any, a: tuple[int, int], b: tuple[int, int]) -> np.ndarray | None:
    if a == b:
        return np.array([a[0] * planner.grid.width + a[1]], dtype=np.int64)
    q = planner.query(a, b, method="astar")
    if not q.feasible:
        return None
    return q.cells[:, 0] * planner.grid.width + q.cells[:, 1]


def _anchor_for(planner: Any, rc: tuple[int, int], k: int, off: int, ccost: np.ndarray,
                hc: int, wc: int, radius: int = 3):
    """Nearest coarse cell with usable moves whose anchor connects both ways to ``rc``:
    ``(coarse index, path rc -> anchor, path anchor -> rc)`` or None."""
    R0, C0 = min(rc[0] // k, hc - 1), min(rc[1] // k, wc - 1)
    cand = [(max(abs(dr), abs(dc)), dr * dr + dc * dc, R0 + dr, C0 + dc)
            for dr in range(-radius, radius + 1) for dc in range(-radius, radius + 1)
            if 0 <= R0 + dr < hc and 0 <= C0 + dc < wc]
    for _, _, R, C in sorted(cand):
        ci = R * wc + C
        if not np.isfinite(ccost[ci]).any():
            continue
        anchor = (R * k + off, C * k + off)
        out = _connector(planner, rc, anchor)
        back = _connector(planner, anchor, rc) if out is not None else None
        if out is not None and back is not None:
            return ci, out, back
    return None


def _coarse_results(planner: Any, flat_pts: np.ndarray, sources: np.ndarray,
                    targets: np.ndarray, k: int, threads: int,
                    progress: Callable[[int], None] | None
                    ) -> dict[int, _Result]:
    """Fast approximate routes on a ``k``-times coarser grid.

    Every point is joined to the anchor of a nearby coarse cell by exact short paths (both
    ways); anchors are joined by one-to-many searches on the coarse grid, whose moves are
    straight runs of ``k`` fine moves (:func:`planner.kernels.matrix.coarse_costs`).  A route
    is point -> anchor -> coarse path expanded to fine cells -> anchor -> point: a real,
    feasible fine path, so its figures are exact for that route; its cost is at or above the
    optimum.
    """
    grid = planner.grid
    h, w = grid.shape
    off = k // 2
    hc, wc = h // k, w // k
    ccost = KM.coarse_costs(planner.costs.costs, h, w, k, off)
    used = np.unique(np.concatenate([flat_pts[sources], flat_pts[targets]]))
    anchors: dict[int, Any] = {}
    for cell in used:
        rc = (int(cell) // w, int(cell) % w)
        anchors[int(cell)] = _anchor_for(planner, rc, k, off, ccost, hc, wc)
    src_cells = np.unique(flat_pts[sources])
    tgt_cells = flat_pts[targets]
    tgt_anchor = np.array([anchors[int(c)][0] if anchors[int(c)] is not None else -1
                           for c in tgt_cells], dtype=np.int64)
    src_anchor = {int(c): anchors[int(c)][0] for c in src_cells if anchors[int(c)] is not None}
    reach = tgt_anchor >= 0
    coarse = _run_sources(ccost, (hc, wc), np.array(sorted(set(src_anchor.values())), np.int64),
                          tgt_anchor[reach], threads, progress) if src_anchor and reach.any() else {}
    results: dict[int, tuple[np.ndarray, np.ndarray, int]] = {}
    for c in src_cells:
        c = int(c)
        parts: list[np.ndarray] = []
        lens = np.zeros(len(tgt_cells), dtype=np.int64)
        exp = 0
        if c in src_anchor:
            indptr_c, cells_c, exp, _ = coarse[src_anchor[c]]
            optr, fine = KM.expand_coarse(cells_c, indptr_c, wc, w, k, off)
            out_path = anchors[c][1]
            for n, j in enumerate(np.flatnonzero(reach)):
                t = int(tgt_cells[j])
                if t == c:
                    route = np.array([c], dtype=np.int64)
                elif optr[n + 1] == optr[n]:
                    continue
                else:
                    route = np.concatenate([out_path, fine[optr[n] + 1:optr[n + 1]],
                                            anchors[t][2][1:]])
                parts.append(route)
                lens[j] = len(route)
        else:
            for j in np.flatnonzero(tgt_cells == c):
                parts.append(np.array([c], dtype=np.int64))
                lens[j] = 1
        # parts were appended in target order (unreached targets skipped)
        indptr = lengths_ptr(lens)
        cells = np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)
        results[c] = (indptr, cells, exp, lens > 0)
    return results


def _assemble(planner: Any, points_rc: np.ndarray, n_depots: int,
              entries: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]],
              expansions: int, t0: float, *, exact: bool) -> TravelMatrices:
    """Matrices from traced routes ``(source index, target indices, indptr, cells, known)``:
    one batched ``move_terms`` call for all routes.  An empty route is ``+inf`` (no path)
    where ``known`` is None or True, NaN (not known yet) where it is False.  ``exact``: the
    routes are cost-optimal."""
    w = planner.grid.width
    P = int(np.asarray(points_rc).reshape(-1, 2).shape[0])
    cost = np.full((P, P), np.nan)
    tim, energy, length = cost.copy(), cost.copy(), cost.copy()
    seg_cells: list[np.ndarray] = []
    seg_keys: list[np.ndarray] = []
    seg_len: list[np.ndarray] = []
    seg_known: list[np.ndarray] = []
    for i, targets, indptr, cells, known in entries:
        seg_cells.append(cells)
        seg_len.append(np.diff(indptr))
        seg_keys.append(int(i) * P + np.asarray(targets, dtype=np.int64))
        seg_known.append(np.ones(len(targets), dtype=bool) if known is None else known)
    all_cells = np.concatenate(seg_cells) if seg_cells else np.zeros(0, np.int64)
    lens = np.concatenate(seg_len) if seg_len else np.zeros(0, np.int64)
    keys = np.concatenate(seg_keys) if seg_keys else np.zeros(0, np.int64)
    known = np.concatenate(seg_known) if seg_known else np.zeros(0, bool)
    indptr = lengths_ptr(lens)
    rows, cols, dirs, mptr = KM.path_moves(all_cells, indptr, w)
    terms = planner.model.move_terms(planner.inputs, planner.agent, rows, cols, dirs)

    def seg_sum(x: np.ndarray) -> np.ndarray:
        cs = np.concatenate([[0.0], np.cumsum(np.asarray(x, dtype=np.float64))])
        return cs[mptr[1:]] - cs[mptr[:-1]]

    ki, kj = np.divmod(keys, P)
    ok = lens > 0
    missing = np.where(known, np.inf, np.nan)
    move_cost = planner.costs.costs[dirs, rows * w + cols]
    cost[ki, kj] = np.where(ok, seg_sum(move_cost), missing)
    tim[ki, kj] = np.where(ok, seg_sum(terms.time_s), missing)
    energy[ki, kj] = np.where(ok, seg_sum(terms.energy), missing)
    length[ki, kj] = np.where(ok, seg_sum(terms.length_m), missing)
    is_exact = np.zeros((P, P), dtype=bool)
    is_exact[ki, kj] = known & exact
    # flat route store over all P*P pairs (empty for pairs not computed)
    per_pair = np.zeros(P * P, dtype=np.int64)
    per_pair[keys] = lens
    r_indptr = lengths_ptr(per_pair)
    r_cells = np.empty(int(r_indptr[-1]),
                       dtype=np.int32 if planner.grid.n_cells < 2**31 else np.int64)
    for n, k in enumerate(keys):
        r_cells[r_indptr[k]:r_indptr[k + 1]] = all_cells[indptr[n]:indptr[n + 1]]
    return TravelMatrices(agent_type=planner.agent.name,
                          points_rc=np.asarray(points_rc, dtype=np.int64).reshape(-1, 2),
                          n_depots=int(n_depots), cost=cost, time_s=tim, energy=energy,
                          length_m=length, route_indptr=r_indptr, route_cells=r_cells, width=w,
                          seconds=time.perf_counter() - t0, expansions=int(expansions),
                          exact=is_exact)
