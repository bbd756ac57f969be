"""Exact bidirectional ALT on the whole grid, forward and backward on two threads.

:func:`bidirectional_astar` answers the same query as :func:`planner.search.astar` with
landmarks and no mask, with the same optimum, by growing a forward search from the start and
a backward search from the goal at once (:mod:`planner.kernels.bidir` explains the stopping
rule and why it stays exact with quantized tables).  On the shipped maps its two sides together
expand 20–45 % fewer cells than the one-directional search (median per pair), and they run in
parallel.

It reads the costs in one cell-major layout, the moves out of each cell
(:func:`cell_major_costs`); the backward side reads a move into a cell from the row of the
cell it starts in:

>>> import numpy as np
>>> from planner.search import Landmarks
>>> costs = np.ones((8, 4, 4), dtype=np.float32)
>>> lm = Landmarks.build(costs, (4, 4), n=2, progress=False)
>>> out_cm = cell_major_costs(costs, (4, 4))
>>> r = bidirectional_astar(out_cm, (4, 4), (0, 0), (3, 3), cell_size_m=1.0,
...                         lower_bound=(1.0, 0.0), landmarks=lm)
>>> r.status, r.cost, len(r.cells)
('EXACT', 3.0, 4)
"""

from __future__ import annotations

import logging
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from hophy_store.errors import InputError

from .cuts import Cut, check_cut, cut_arrays
from .forked import unforked_empty
from .kernels import bidir as KB
from .kernels import search as K
from .search import (Landmarks, SearchResult, _cell_index, _check_budgets, _check_shape,
                     _flat_costs, _has_in_move, _has_out_move, _lower_bound,
                     check_active_landmarks, check_cell_major, incoming_layout,
                     n_qblocks, table_shape)

logger = logging.getLogger(__name__)

#: Landmarks that bound the cells of one query by default: the 8 of 32 that bound its
#: start-goal distance best expand 6 % more cells than all 32 and answer sooner (zion-fine,
#: jackal, 21 pairs, warm: 2.33 M against 2.20 M expansions, median 18-24 ms against 32 ms,
#: p95 159-181 against 242 ms; 4 and 6 expanded 2.91 M and 2.51 M).
ACTIVE_LANDMARKS = 8

__all__ = ["BidirectionalSearch", "bidirectional_astar", "cell_major_costs",
           "cell_major_layouts", "warm_bidirectional"]


def cell_major_costs(costs: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``out_cm``, float32 ``(H*W, 8)``: ``out_cm[u, k]`` the cost of the move from ``u`` in
    direction ``k``, what :func:`bidirectional_astar` reads.  ``costs`` as for
    :func:`planner.search.astar`."""
    h, w = _check_shape(shape)
    flat = _flat_costs(costs, (h, w))
    out_cm = np.empty((h * w, 8), dtype=np.float32)
    KB.fill_outgoing(flat, h, w, out_cm)
    return out_cm


def cell_major_layouts(costs: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """``(out_cm, in_cm)``: :func:`cell_major_costs` and
    :func:`planner.search.incoming_layout` of it, the two layouts
    :meth:`planner.search.Landmarks.from_layouts` searches."""
    out_cm = cell_major_costs(costs, shape)
    return out_cm, incoming_layout(out_cm, shape)


class BidirectionalSearch:
    """Workspaces for both directions on one grid (about 34 bytes per cell) and the worker
    thread that runs the backward side.  Reuse one per grid; queries on one object are
    serialised by ``lock`` (a caller may try it without blocking and search otherwise).
    ``close`` stops the worker thread.  ``active`` is how many landmarks bound the cells of
    one query (those that bound its start-goal distance best,
    :func:`planner.kernels.search.active_landmarks`).  ``huge_pages``: the labels and
    parents on transparent huge pages (:func:`planner.forked.unforked_empty`; False only to
    measure what they save)."""

    def __init__(self, n_cells: int, active: int = ACTIVE_LANDMARKS, *,
                 huge_pages: bool = True) -> None:
        if n_cells >= 2**32:
            raise InputError(f"grid of {n_cells} cells is too large: at most 2**32 - 1 cells")
        check_active_landmarks(active)
        n = int(n_cells)
        self.n_cells = n
        self.active = active
        self.huge_pages = huge_pages
        self._pid = os.getpid()
        # the labels and parents are written at every query: in pages a forked child does
        # not share (so the parent copies none of them while a child lives)
        self.parent = [unforked_empty(n, np.int8, huge=huge_pages) for _ in range(2)]
        self.heap = [np.empty(1 << 16, dtype=np.uint64) for _ in range(2)]
        self.touched = [np.empty(1 << 16, dtype=np.int64) for _ in range(2)]
        # per side, the generation of the last query that labelled a cell in each block of
        # cells (made for the grid's shape on the first query)
        self.blocks: list[np.ndarray] = []
        self._gen = 0
        self._pool: ThreadPoolExecutor | None = None
        self.lock = threading.Lock()
        # the labels (16 bytes per cell per side, +inf) are written on the worker thread, so
        # that a workspace made ahead of the first query costs that query nothing
        self._gp: list[np.ndarray] | None = None
        self._gp_future = self._pool_get().submit(_infinite_labels, n, huge=huge_pages)

    @property
    def gp(self) -> list[np.ndarray]:
        """Each side's interleaved ``(g, parent potential)`` labels, ``2 * n`` float64, +inf
        for every cell not touched by a running query."""
        if self._gp is None:
            self._gp = self._gp_future.result()
        return self._gp

    def _own_process(self) -> None:
        """In a forked copy of the process that made this workspace, make it again: the
        labels and parents are not mapped there, and the worker thread does not run there."""
        if self._pid == os.getpid():
            return
        self._pid = os.getpid()
        self._pool = None
        self.parent = [unforked_empty(self.n_cells, np.int8, huge=self.huge_pages)
                       for _ in range(2)]
        self._gp = _infinite_labels(self.n_cells, warm=False, huge=self.huge_pages)
        self.blocks = []

    def _next_generation(self) -> int:
        self._gen += 1
        if self._gen >= 2**30 - 1:
            for st in self.blocks:
                st[:] = 0
            self._gen = 1
        return self._gen

    def _pool_get(self) -> ThreadPoolExecutor:
        if self._pool is None:
            self._pool = ThreadPoolExecutor(1, thread_name_prefix="hophy-backward")
        return self._pool

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def run(self, out_cm: np.ndarray, shape: tuple[int, int], s: int, t: int,
            h_params: np.ndarray, landmarks: Landmarks, max_expansions: int,
            time_limit_s: float | None, extra: Landmarks | None = None,
            cut: Cut | None = None
            ) -> tuple[str, float, np.ndarray | None, int]:
        """Kernel driver on validated inputs: ``(status, mu, flat path or None, expansions)``
        with status FOUND, NO_PATH or TIMEOUT.  ``extra`` is a second table set searched
        with beside ``landmarks`` (the active landmarks are chosen from both); ``cut`` a
        line cells are also bounded through (:mod:`planner.cuts`).  Call with ``lock``
        held."""
        self._own_process()
        h, w = shape
        sets = _table_sets(landmarks, extra, w, s, t, self.active)
        used = (landmarks,) if extra is None else (landmarks, extra)
        params = np.array([h_params[0], h_params[1], max(lm.finite_max() for lm in used),
                           max(lm.quantum_max() for lm in used)])
        nb = n_qblocks(shape)
        if not self.blocks or self.blocks[0].shape[0] != nb:
            self.blocks = [np.zeros(nb, dtype=np.int32) for _ in range(2)]
        gen = self._next_generation()
        sh = np.zeros(KB.SH_LEN)
        sh[KB.SH_MU_F] = sh[KB.SH_MU_B] = np.inf
        meet = np.full(2, -1, dtype=np.int64)
        sets, cuts = cut_arrays(out_cm, shape, s, t, params, sets, cut)
        reachable = True
        for side, src in ((0, s), (1, t)):
            self.heap[side], ok = KB.bidir_init(side, src, s, t, w, params, sets, cuts[side],
                                                self.gp[side], self.parent[side],
                                                self.heap[side], sh, gen, self.blocks[side])
            reachable = reachable and ok
        n_touched = [1, 1]
        try:
            if not reachable:
                return "NO_PATH", np.inf, None, 0
            per_side = max(1, max_expansions // 2)

            def side_args(side: int) -> tuple:
                return (side, out_cm, h, w, s, t, params, sets, cuts[side],
                        self.gp[side], self.parent[side], self.gp[1 - side],
                        self.heap[side], self.touched[side], sh, meet, gen, per_side,
                        self.blocks[side], self.blocks[1 - side])

            timer = None
            if time_limit_s is not None:
                timer = threading.Timer(time_limit_s, sh.__setitem__, (KB.SH_DONE, 1.0))
                timer.daemon = True
                timer.start()
            try:
                fut = self._pool_get().submit(KB.bidir_run, *side_args(1))
                try:
                    r0 = KB.bidir_run(*side_args(0))
                except BaseException:
                    sh[KB.SH_DONE] = 1.0  # stop the other side before giving up
                    raise
                finally:
                    r1 = fut.result()
            finally:
                if timer is not None:
                    timer.cancel()
            for side, r in ((0, r0), (1, r1)):
                self.heap[side], self.touched[side], n_touched[side] = r[0], r[1], int(r[2])
            expansions = int(r0[3]) + int(r1[3])
            if sh[KB.SH_RESULT] == 0.0:
                return "TIMEOUT", np.inf, None, expansions
            mu = min(sh[KB.SH_MU_F], sh[KB.SH_MU_B])
            if not mu < np.inf:
                return "NO_PATH", np.inf, None, expansions
            m = int(meet[0] if sh[KB.SH_MU_F] <= sh[KB.SH_MU_B] else meet[1])
            path = KB.bidir_trace(m, w, self.parent[0], self.parent[1])
            if path[0] != s or path[-1] != t:
                raise RuntimeError("bidirectional search left an inconsistent parent chain; "
                                   "this is a bug: please report it with the query")
            return "FOUND", float(mu), path, expansions
        finally:
            for side in (0, 1):
                self.touched[side][0] = s if side == 0 else t  # the source, even if unrun
                KB.bidir_reset(self.gp[side], self.touched[side], n_touched[side])


def _table_sets(landmarks: Landmarks, extra: Landmarks | None, w: int, s: int, t: int,
                k: int) -> tuple:
    """The kernels' ``sets``: each table set ``(fwd, rev, quant, active columns)``, with the
    ``k`` landmarks of all of them that bound ``d(s, t)`` best active (see
    :func:`planner.kernels.search.active_landmarks`).  One set compiles to the search of one."""
    fwd, rev, quant = landmarks.fwd_cells, landmarks.rev_cells, landmarks.quant
    if extra is None:
        return ((fwd, rev, quant, K.active_landmarks(fwd, rev, quant, w, s, t, k)),)
    fwd2, rev2, quant2 = extra.fwd_cells, extra.rev_cells, extra.quant
    score = np.concatenate([K.landmark_scores(fwd, rev, quant, w, s, t),
                            K.landmark_scores(fwd2, rev2, quant2, w, s, t)])
    best = np.sort(np.argsort(-score, kind="stable")[:k])
    n1 = fwd.shape[1]
    return ((fwd, rev, quant, best[best < n1]), (fwd2, rev2, quant2, best[best >= n1] - n1))


def _infinite_labels(n: int, warm: bool = True, huge: bool = True) -> list[np.ndarray]:
    labels = [unforked_empty(2 * n, np.float64, huge=huge) for _ in range(2)]
    for lab in labels:
        lab.fill(np.inf)
    if warm and n > 4096:  # a real grid: load its first query's kernels meanwhile
        try:
            warm_bidirectional(cut=False)
        except Exception:  # noqa: BLE001 - only a head start: the query loads them anyway
            logger.debug("warming the bidirectional kernels failed", exc_info=True)
        # the search with a cut, on a thread of its own: on an empty numba cache it
        # compiles for about 30 s, which the first query must not wait for
        threading.Thread(target=_warm_cut_search, name="hophy-warm-cut", daemon=True).start()
    return labels


def _warm_cut_search() -> None:
    try:
        warm_bidirectional(plain=False)
    except Exception:  # noqa: BLE001 - only a head start: the first cut query loads them
        logger.debug("warming the bidirectional kernels with a cut failed", exc_info=True)


def warm_bidirectional(*, plain: bool = True, cut: bool = True) -> None:
    """Search a 4 x 4 grid with one table set and with two (``plain``) and with a cut
    (``cut``), so that numba loads the search's kernels (from its on-disk cache: about 0.15
    s) now rather than in the first real query (or the first one after a change brings
    context landmarks or a blockage).  The arrays have the types a planner's searches pass,
    which is what numba's cache is keyed by."""
    shape = (4, 4)
    n = shape[0] * shape[1]

    def zero_tables() -> Landmarks:  # every bound 0: admissible, and nothing to build
        quant = np.zeros((2, n_qblocks(shape), 1, 2))
        quant[..., 1] = 1.0
        flat = np.zeros(table_shape(shape, 1), dtype=np.uint16)
        return Landmarks(shape, np.zeros(1, dtype=np.int64), flat, flat.copy(), quant,
                         meta={"finite_max": "16.0", "quantum_max": "1.0"})

    out_cm = np.ones((n, 8), dtype=np.float32)  # the kernels keep to the grid themselves
    runs = (((None, None), (zero_tables(), None)) if plain else ()) + (
        ((None, (0, 1)),) if cut else ())
    for extra, c in runs:
        bidirectional_astar(out_cm, shape, (0, 0), (3, 3), cell_size_m=1.0,
                            lower_bound=(0.0, 0.0), landmarks=zero_tables(),
                            extra_landmarks=extra, cut=c)


def bidirectional_astar(
    out_cm: np.ndarray,
    shape: tuple[int, int],
    start_rc: tuple[int, int],
    goal_rc: tuple[int, int],
    *,
    cell_size_m: float,
    lower_bound: tuple[float, float],
    landmarks: Landmarks,
    extra_landmarks: Landmarks | None = None,
    max_expansions: int | None = None,
    time_limit_s: float | None = None,
    search: BidirectionalSearch | None = None,
    locked: bool = False,
    cut: Cut | tuple[int, int] | None = None,
) -> SearchResult:
    """Exact shortest directed path on the whole grid, searched from both ends at once.

    ``out_cm`` from :func:`cell_major_costs` on the query's costs; ``landmarks``
    are required (built on these costs or on pointwise lower ones) and whole-grid;
    ``extra_landmarks``, a second set under the same conditions (e.g. a few landmarks on the
    current costs beside tables built on lower ones), bounds the cells beside them.  Statuses,
    ``lower_bound`` and budgets as for :func:`planner.search.astar`; ``expansions`` counts both
    sides.  ``search`` reuses workspaces (one is made per call otherwise); ``locked=True``
    says the caller already holds ``search.lock``.  ``cut``, a :class:`planner.cuts.Cut` or
    ``(0, row)`` / ``(1, column)``: a line of the grid that cells across it from an endpoint
    are also bounded through (:mod:`planner.cuts`; any line is exact, one that is mostly
    blocked where the tables do not know it is fast).
    """
    t0 = time.perf_counter()
    shape = _check_shape(shape)
    h, w = shape
    n = h * w
    check_cell_major(out_cm, n, "out_cm")
    if not isinstance(landmarks, Landmarks) or landmarks.n_landmarks == 0:
        raise InputError("bidirectional_astar needs landmark tables (planner.search.Landmarks); "
                         "use planner.search.astar without them")
    for lm in (landmarks, extra_landmarks):
        if lm is None:
            continue
        if not isinstance(lm, Landmarks):
            raise InputError(f"landmark tables must be planner.search.Landmarks, got "
                             f"{type(lm).__name__}")
        if lm.shape != shape:
            raise InputError(f"landmarks were built for a {lm.shape} grid, not {shape}")
    s = _cell_index(start_rc, shape, "start")
    t = _cell_index(goal_rc, shape, "goal")
    cut = check_cut(cut, shape)
    h_params = _lower_bound(lower_bound, cell_size_m)
    budget = _check_budgets(max_expansions, time_limit_s)
    if budget is None:
        budget = np.iinfo(np.int64).max // 4

    def done(status: str, cost: float = np.inf, path: np.ndarray | None = None,
             exp: int = 0) -> SearchResult:
        cells = (np.empty((0, 2), dtype=np.int64) if path is None
                 else np.stack(divmod(path, w), axis=1))
        return SearchResult(status, float(cost), cells, int(exp),  # type: ignore[arg-type]
                            (time.perf_counter() - t0) * 1e3)

    by_direction = out_cm.T  # the (8, H*W) view the endpoint checks read
    if not _has_out_move(by_direction, s, shape):
        return done("INVALID_START")
    if not _has_in_move(by_direction, t, shape):
        return done("INVALID_GOAL")
    if s == t:
        return done("EXACT", 0.0, np.array([s], dtype=np.int64))
    ws = search if search is not None else BidirectionalSearch(n)
    if ws.n_cells != n:
        raise InputError(f"search workspace is for {ws.n_cells} cells, the grid has {n}")
    try:
        if locked:
            status, _mu, path, exp = ws.run(out_cm, shape, s, t, h_params, landmarks,
                                            budget, time_limit_s, extra_landmarks, cut)
        else:
            with ws.lock:
                status, _mu, path, exp = ws.run(out_cm, shape, s, t, h_params,
                                                landmarks, budget, time_limit_s,
                                                extra_landmarks, cut)
    finally:
        if search is None:
            ws.close()
    if status == "FOUND":
        assert path is not None
        return done("EXACT", K.path_cost(by_direction, w, path), path, exp)
    return done(status, exp=exp)
