"""Exact directed pixel search: validated Python layer over :mod:`planner.kernels.search`.

``astar`` answers one start-goal query on per-direction costs (``(8, H*W)`` or ``(8, H, W)``
float32, ``+inf`` infeasible; see :mod:`planner.costs`) with the exact optimum, optionally
restricted to a cell mask (a corridor) and sped up by landmark lower bounds
(:class:`Landmarks`, "ALT").  Expected outcomes are a status on the result, not exceptions:

>>> import numpy as np
>>> costs = np.ones((8, 3, 3), dtype=np.float32)
>>> r = astar(costs, (3, 3), (0, 0), (2, 2), cell_size_m=1.0, lower_bound=(1.0, 0.0))
>>> r.status, r.cost, r.cells.tolist()
('EXACT', 2.0, [[0, 0], [1, 1], [2, 2]])
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from hophy_store.errors import InputError
from hophy_store.grid import DIRS

from .kernels import search as K

__all__ = [
    "Landmarks",
    "SearchResult",
    "SearchWorkspace",
    "astar",
    "border_landmark_cells",
    "landmark_cells",
    "DEFAULT_LANDMARKS",
    "dijkstra",
    "incoming_layout",
    "valid_cells",
]

Status = Literal["EXACT", "NO_PATH", "TIMEOUT", "INVALID_START", "INVALID_GOAL"]

#: Expansions per kernel call when a time limit is set (a few ms of work).
_TIME_CHUNK = 16384


@dataclass(frozen=True, eq=False)
class SearchResult:
    """Outcome of one query.

    ``cost`` is the float64 sum of the move costs along ``cells`` (+inf unless EXACT);
    ``cells`` is ``(n, 2)`` int64 ``(row, col)`` from start to goal (empty unless EXACT);
    ``expansions`` counts expanded cells; ``ms`` is wall time inside :func:`astar`.
    """

    status: Status
    cost: float
    cells: np.ndarray
    expansions: int
    ms: float
    reopened: int = 0
    #: With a mask: the smallest f over moves leaving the mask from expanded cells (a lower
    #: bound on every path that leaves it; +inf when the search never reached its edge).
    exit_bound: float = float("inf")

    @property
    def feasible(self) -> bool:
        return self.status == "EXACT"


class SearchWorkspace:
    """Per-grid scratch arrays reused across queries (about 22 bytes per cell).

    A query touches only the cells it reaches; a generation counter tells current entries
    from stale ones, so nothing is cleared between queries.  Not thread-safe: use one per
    thread (:func:`astar` keeps one per thread and grid size by default).
    """

    def __init__(self, n_cells: int) -> None:
        if n_cells >= 2**32:
            raise InputError(f"grid of {n_cells} cells is too large: at most 2**32 - 1 cells")
        self.n_cells = int(n_cells)
        self.stamp = np.zeros(n_cells, dtype=np.int32)
        self.gh = np.empty(2 * n_cells, dtype=np.float64)  # g and h interleaved per cell
        self.parent = np.empty(n_cells, dtype=np.int8)
        self.heap = np.empty(1 << 16, dtype=np.uint64)
        self.state = np.zeros(K.ST_LEN, dtype=np.int64)
        self._gen = 0

    def next_generation(self) -> int:
        """A fresh generation number; clears the stamps once every ~10**9 queries."""
        self._gen += 1
        if self._gen >= 2**30 - 1:
            self.stamp[:] = 0
            self._gen = 1
        return self._gen


_local = threading.local()


def _workspace(n_cells: int) -> SearchWorkspace:
    ws = getattr(_local, "ws", None)
    if ws is None or ws.n_cells != n_cells:
        ws = SearchWorkspace(n_cells)
        _local.ws = ws
    return ws


# ----------------------------------------------------------------------------- validation


def _check_shape(shape: tuple[int, int]) -> tuple[int, int]:
    try:
        h, w = (int(x) for x in shape)
    except (TypeError, ValueError):
        raise InputError(f"shape must be (height, width), got {shape!r}") from None
    if h < 1 or w < 1:
        raise InputError(f"shape must be positive, got {shape!r}")
    return h, w


def incoming_layout(out_cm: np.ndarray, shape: tuple[int, int], *,
                    parallel: bool = True) -> np.ndarray:
    """``in_cm``, float32 ``(H*W, 8)``: ``in_cm[v, k]`` the cost of the move into ``v`` in
    direction ``k`` (from ``v - DIRS[k]``; +inf when that cell is off the grid), made from the
    cell-major ``out_cm`` (:func:`planner.bidirectional.cell_major_costs`), on both cores
    unless ``parallel`` is False (in a background thread or a forked child, where numba's
    thread pool is not to be used): the second layout :meth:`Landmarks.from_layouts` reads,
    for its searches toward a cell."""
    from .kernels.bidir import fill_incoming

    h, w = _check_shape(shape)
    check_cell_major(out_cm, h * w, "out_cm")
    in_cm = np.empty((h * w, 8), dtype=np.float32)
    fill_incoming(out_cm, h, w, 0, h, 0, w, in_cm, parallel)
    return in_cm


def check_cell_major(a: object, n: int, name: str) -> None:
    """Raise InputError unless ``a`` is a cell-major layout of ``n`` cells: a C-contiguous
    float32 ``(n, 8)`` array."""
    if (not isinstance(a, np.ndarray) or a.dtype != np.float32 or a.shape != (n, 8)
            or not a.flags.c_contiguous):
        got = f"{a.dtype} {a.shape}" if isinstance(a, np.ndarray) else type(a).__name__
        raise InputError(f"{name} must be a C-contiguous float32 ({n}, 8) array from "
                         f"cell_major_costs(), got {got}")


def check_active_landmarks(k: object) -> None:
    """Raise InputError unless ``k`` is a usable count of active landmarks (an int >= 1)."""
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise InputError(f"active landmarks (active_landmarks) must be an integer >= 1, "
                         f"got {k!r}")


def _flat_costs(costs: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The (8, H*W) float32 view of ``costs``, direction-major (C-contiguous) or the transposed
    view of a cell-major ``(H*W, 8)`` array (a planner's live costs); raises InputError
    otherwise."""
    h, w = shape
    if not isinstance(costs, np.ndarray):
        raise InputError(f"costs must be a numpy array, got {type(costs).__name__}")
    if costs.dtype != np.float32:
        raise InputError(
            f"costs must be float32, got {costs.dtype}; convert once with costs.astype(np.float32)"
        )
    if costs.shape not in ((8, h * w), (8, h, w)):
        raise InputError(f"costs must have shape (8, {h * w}) or (8, {h}, {w}), got {costs.shape}")
    flat = costs.reshape(8, h * w)
    if not (flat.flags.c_contiguous or flat.T.flags.c_contiguous) or \
            not np.may_share_memory(flat, costs):
        raise InputError("costs must be C-contiguous or the transposed view of a C-contiguous "
                         "(H*W, 8) array; convert once with np.ascontiguousarray(costs)")
    return flat


def _flat_mask(mask: np.ndarray | None, n: int) -> np.ndarray:
    if mask is None:
        return np.empty(0, dtype=np.uint8)
    mask = np.asarray(mask)
    if mask.size != n:
        raise InputError(f"mask must have one entry per cell ({n}), got shape {mask.shape}")
    if mask.dtype not in (np.bool_, np.uint8):
        raise InputError(f"mask must be bool or uint8, got {mask.dtype}")
    mask = np.ascontiguousarray(mask).reshape(n)  # no copy for the usual contiguous mask
    return mask.view(np.uint8) if mask.dtype == np.bool_ else mask


def _cell_index(rc: tuple[int, int], shape: tuple[int, int], what: str) -> int:
    try:
        r, c = (int(x) for x in rc)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be a (row, col) pair of integers, got {rc!r}") from None
    h, w = shape
    if not (0 <= r < h and 0 <= c < w):
        raise InputError(f"{what} {(r, c)} is outside the grid of {h} x {w} cells")
    return r * w + c


def _lower_bound(lower_bound: tuple[float, float], cell_size_m: float) -> np.ndarray:
    per_move, per_m = (float(x) for x in lower_bound)
    if not (cell_size_m > 0 and np.isfinite(cell_size_m)):
        raise InputError(f"cell_size_m must be positive and finite, got {cell_size_m!r}")
    if not (per_move >= 0 and per_m >= 0 and np.isfinite(per_move) and np.isfinite(per_m)):
        raise InputError(f"lower_bound (per_move, per_m) must be finite and >= 0, got {lower_bound!r}")
    return np.array([per_move, per_m * float(cell_size_m)], dtype=np.float64)


def _has_out_move(costs: np.ndarray, v: int, shape: tuple[int, int]) -> bool:
    h, w = shape
    r, c = divmod(v, w)
    for k, (dr, dc) in enumerate(DIRS):
        if 0 <= r + dr < h and 0 <= c + dc < w and np.isfinite(costs[k, v]):
            return True
    return False


def _has_in_move(costs: np.ndarray, v: int, shape: tuple[int, int]) -> bool:
    h, w = shape
    r, c = divmod(v, w)
    for k, (dr, dc) in enumerate(DIRS):
        ur, uc = r - dr, c - dc
        if 0 <= ur < h and 0 <= uc < w and np.isfinite(costs[k, ur * w + uc]):
            return True
    return False


def _check_budgets(max_expansions: int | None, time_limit_s: float | None) -> int | None:
    """``max_expansions`` as an int (None: no budget); raises InputError for bad budgets."""
    budget = None if max_expansions is None else int(max_expansions)
    if budget is not None and budget < 0:
        raise InputError(f"max_expansions must be >= 0, got {max_expansions!r}")
    if time_limit_s is not None and not time_limit_s > 0:
        raise InputError(f"time_limit_s must be > 0, got {time_limit_s!r}")
    return budget


_NO_QUANT = np.ones((2, 1, 0, 2), dtype=np.float64)
#: A table of no landmarks: the kernels' types as with tables, and no entry read.
_NO_TABLE = np.empty((1, 0, K.QCELLS), dtype=np.uint16)


# ----------------------------------------------------------------------------- A*


def astar(
    costs: np.ndarray,
    shape: tuple[int, int],
    start_rc: tuple[int, int],
    goal_rc: tuple[int, int],
    *,
    cell_size_m: float,
    lower_bound: tuple[float, float],
    mask: np.ndarray | None = None,
    landmarks: Landmarks | None = None,
    active_landmarks: int | None = None,
    max_expansions: int | None = None,
    time_limit_s: float | None = None,
    workspace: SearchWorkspace | None = None,
) -> SearchResult:
    """Exact shortest directed 8-connected path from ``start_rc`` to ``goal_rc``.

    ``lower_bound = (per_move, per_m)`` (``CostModel.lower_bound``) must bound every move's
    cost from below as ``per_move + per_m * length_m``; the heuristic is
    ``per_move * chebyshev + per_m * cell_size_m * octile`` (cells), max'ed with the landmark
    bounds when ``landmarks`` is given (tables built on these costs or on lower ones): with
    ``active_landmarks = k``, of the ``k`` that bound ``d(start, goal)`` best
    (:func:`planner.kernels.search.active_landmarks`), otherwise of all.
    ``mask`` (bool/uint8, ``(H, W)`` or ``(H*W,)``): only cells where it is true are entered.
    Budgets (``max_expansions``, ``time_limit_s``) end the search with status TIMEOUT.

    Statuses: EXACT (optimal path found), NO_PATH, TIMEOUT, INVALID_START (start has no
    feasible move out or is masked out), INVALID_GOAL (likewise for moves in).
    Raises InputError for malformed arrays or endpoints outside the grid.
    """
    t0 = time.perf_counter()
    shape = _check_shape(shape)
    h, w = shape
    n = h * w
    flat = _flat_costs(costs, shape)
    s = _cell_index(start_rc, shape, "start")
    t = _cell_index(goal_rc, shape, "goal")
    h_params = _lower_bound(lower_bound, cell_size_m)
    m = _flat_mask(mask, n)
    if landmarks is not None:
        if not isinstance(landmarks, Landmarks):
            raise InputError(f"landmarks must be a Landmarks object, got {type(landmarks).__name__}")
        if landmarks.shape != shape:
            raise InputError(f"landmarks were built for a {landmarks.shape} grid, not {shape}")
        fwd, rev, quant = landmarks.fwd_cells, landmarks.rev_cells, landmarks.quant
    else:
        fwd = rev = _NO_TABLE
        quant = _NO_QUANT
    if active_landmarks is not None:
        check_active_landmarks(active_landmarks)
    budget = _check_budgets(max_expansions, time_limit_s)

    exit_best = np.full(1, np.inf)

    def done(status: Status, cost: float = np.inf, path: np.ndarray | None = None, exp: int = 0,
             reopened: int = 0) -> SearchResult:
        cells = np.empty((0, 2), dtype=np.int64) if path is None else np.stack(divmod(path, w), axis=1)
        return SearchResult(status, float(cost), cells, int(exp), (time.perf_counter() - t0) * 1e3,
                            int(reopened), float(exit_best[0]))

    if not _has_out_move(flat, s, shape) or (m.size and not m[s]):
        return done("INVALID_START")
    if not _has_in_move(flat, t, shape) or (m.size and not m[t]):
        return done("INVALID_GOAL")
    if s == t:
        return done("EXACT", 0.0, np.array([s], dtype=np.int64))

    ws = workspace if workspace is not None else _workspace(n)
    if ws.n_cells != n:
        raise InputError(f"workspace is for {ws.n_cells} cells, the grid has {n}")
    act = K.active_landmarks(fwd, rev, quant, w, s, t,
                             fwd.shape[1] if active_landmarks is None else active_landmarks)
    gen = ws.next_generation()
    ws.heap = K.astar_init(s, t, w, h_params, fwd, rev, quant, act, ws.stamp, ws.gh, ws.parent,
                           ws.heap, ws.state, gen)
    remaining = budget if budget is not None else np.iinfo(np.int64).max // 2
    deadline = None if time_limit_s is None else t0 + float(time_limit_s)
    status = int(ws.state[K.ST_STATUS])
    while status == K.RUNNING:
        chunk = remaining if deadline is None else min(remaining, _TIME_CHUNK)
        before = int(ws.state[K.ST_EXPANSIONS])
        status, ws.heap = K.astar_run(flat, h, w, t, m, h_params, fwd, rev, quant, act,
                                      ws.stamp, ws.gh, ws.parent, ws.heap, ws.state, gen, chunk,
                                      exit_best)
        remaining -= int(ws.state[K.ST_EXPANSIONS]) - before
        out_of_time = deadline is not None and time.perf_counter() >= deadline
        if status == K.RUNNING and (remaining <= 0 or out_of_time):
            break
    exp = int(ws.state[K.ST_EXPANSIONS])
    reopened = int(ws.state[K.ST_REOPENED])
    if status == K.FOUND:
        path = K.trace_path(t, w, ws.parent)
        return done("EXACT", ws.gh[2 * t], path, exp, reopened)
    if status == K.NO_PATH:
        return done("NO_PATH", exp=exp, reopened=reopened)
    return done("TIMEOUT", exp=exp, reopened=reopened)


def dijkstra(
    costs: np.ndarray,
    shape: tuple[int, int],
    sources_rc: np.ndarray,
    *,
    reverse: bool = False,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """Exact one-to-all distances (float64 ``(H, W)``, +inf unreachable).

    ``reverse=False``: distance from the nearest source to each cell; ``reverse=True``:
    distance from each cell to the nearest source (Dijkstra on the reversed graph).
    ``sources_rc`` is one ``(row, col)`` or an ``(n, 2)`` array.
    """
    shape = _check_shape(shape)
    flat = _flat_costs(costs, shape)
    src = np.asarray(sources_rc, dtype=np.int64).reshape(-1, 2)
    idx = np.array([_cell_index(rc, shape, "source") for rc in src], dtype=np.int64)
    m = _flat_mask(mask, shape[0] * shape[1])
    layout = K.search_layout(flat, shape[0], shape[1], bool(reverse))
    return K.dijkstra(layout, shape[0], shape[1], idx, m, bool(reverse)).reshape(shape)


# ----------------------------------------------------------------------------- landmarks


def _guarded_layout(layout: np.ndarray, shape: tuple[int, int], reverse: bool) -> np.ndarray:
    """``layout`` with every move that would leave the grid (``reverse``: start off it) at
    +inf, as the one-to-all search requires; a copy only when one was finite."""
    h, w = shape
    grid = layout.reshape(h, w, 8)
    edges = []
    for k, (dr, dc) in enumerate(DIRS):
        if reverse:
            dr, dc = -dr, -dc
        rows = [0] if dr < 0 else [h - 1] if dr > 0 else []
        cols = [0] if dc < 0 else [w - 1] if dc > 0 else []
        edges += [np.s_[r, :, k] for r in rows] + [np.s_[:, c, k] for c in cols]
    if not any(np.isfinite(grid[e]).any() for e in edges):
        return layout
    grid = grid.copy()
    for e in edges:
        grid[e] = np.inf
    return grid.reshape(h * w, 8)


def _valid_in_layouts(layouts: tuple[np.ndarray, np.ndarray],
                      shape: tuple[int, int]) -> np.ndarray:
    """:func:`valid_cells` read from the two cell-major layouts (moves off the grid are
    already +inf there), a million cells at a time."""
    out_cm, in_cm = layouts
    n = out_cm.shape[0]
    valid = np.empty(n, dtype=bool)
    step = 1 << 20
    for i in range(0, n, step):
        j = min(i + step, n)
        valid[i:j] = np.isfinite(out_cm[i:j]).any(axis=1) & np.isfinite(in_cm[i:j]).any(axis=1)
    return valid.reshape(shape)


def valid_cells(costs: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bool (H, W): cells with at least one feasible move out and one feasible move in."""
    shape = _check_shape(shape)
    h, w = shape
    c3 = _flat_costs(costs, shape).reshape(8, h, w)
    out_ok = np.zeros(shape, dtype=bool)
    in_ok = np.zeros(shape, dtype=bool)
    for k, (dr, dc) in enumerate(DIRS):
        fin = np.isfinite(c3[k])
        # source rows/cols whose move in direction k stays on the grid
        rs = slice(max(0, -dr), h - max(0, dr))
        cs = slice(max(0, -dc), w - max(0, dc))
        rt = slice(max(0, dr), h - max(0, -dr))
        ct = slice(max(0, dc), w - max(0, -dc))
        ok = fin[rs, cs]
        out_ok[rs, cs] |= ok
        in_ok[rt, ct] |= ok
    return out_ok & in_ok


def _border_targets(shape: tuple[int, int], n: int) -> list[tuple[float, float]]:
    """Border points: corners, edge midpoints, quarter points, eighth points, ..."""
    h, w = shape
    perimeter_pts: list[tuple[float, float]] = []
    seen: set[tuple[float, float]] = set()
    denom = 1
    while len(perimeter_pts) < n and denom <= 4096:
        for i in range(denom + 1):
            f = i / denom
            for p in ((0.0, f * (w - 1)), (h - 1.0, (1 - f) * (w - 1)),
                      (f * (h - 1), w - 1.0), ((1 - f) * (h - 1), 0.0)):
                key = (round(p[0], 6), round(p[1], 6))
                if key not in seen:
                    seen.add(key)
                    perimeter_pts.append(p)
        denom *= 2
    return perimeter_pts[:n]


def border_landmark_cells(valid: np.ndarray, n: int) -> np.ndarray:
    """Up to ``n`` distinct flat cell indices: the valid cells nearest to border points
    (corners first, then edge midpoints, quarter points, ...).  ``valid`` is bool (H, W)."""
    valid = np.ascontiguousarray(valid, dtype=np.bool_)
    if not valid.any():
        raise InputError("no valid cell to place landmarks on: every cell lacks a feasible move")
    chosen: list[int] = []
    for tr, tc in _border_targets(valid.shape, 4 * n + 8):
        if len(chosen) >= n:
            break
        cell = int(K.nearest_valid(valid, tr, tc))
        if cell not in chosen:
            chosen.append(cell)
    return np.array(chosen, dtype=np.int64)


def _interior_targets(shape: tuple[int, int], n: int) -> list[tuple[float, float]]:
    """``n`` points of an ``a x a`` lattice over the map (cell centres of an even split),
    ``a = ceil(sqrt(n))``, spread evenly over the lattice when ``n < a * a``."""
    h, w = shape
    a = int(np.ceil(np.sqrt(n)))
    pts = [((i + 0.5) / a * (h - 1), (j + 0.5) / a * (w - 1)) for i in range(a) for j in range(a)]
    pick = np.unique(np.linspace(0, len(pts) - 1, n).round().astype(int))
    return [pts[k] for k in pick]


def landmark_cells(valid: np.ndarray, n: int) -> np.ndarray:
    """Up to ``n`` distinct flat cell indices: half near the border
    (:func:`border_landmark_cells`) and, from 8 landmarks on, half at the valid cells nearest
    to an interior lattice (``placement="mixed"``).  16 + 16 expand fewer cells than 16 on the
    border, but 32 on the border expand fewer than 16 + 16 (on zion-fine 4-46 % fewer in all
    on 6 of 7 seeded pair sets, 7-44 % fewer at the 95th percentile of every set;
    ``benchmarks/bench_placement.py``), so the tables are placed on the border by default."""
    n_in = n // 2 if n >= 8 else 0
    chosen = [int(c) for c in border_landmark_cells(valid, n - n_in)]
    if n_in:
        valid = np.ascontiguousarray(valid, dtype=np.bool_)
        for tr, tc in _interior_targets(valid.shape, n_in):
            cell = int(K.nearest_valid(valid, tr, tc))
            if cell not in chosen:
                chosen.append(cell)
    return np.array(chosen, dtype=np.int64)


def n_qblocks(shape: tuple[int, int]) -> int:
    """How many quantization blocks of landmark tables cover a grid of ``shape``."""
    q = K.QBLOCK
    return ((shape[0] + q - 1) // q) * ((shape[1] + q - 1) // q)


def table_shape(shape: tuple[int, int], n_landmarks: int) -> tuple[int, int, int]:
    """The shape of one direction's landmark table on a grid of ``shape``: ``(blocks,
    landmarks, QCELLS)``, each block's entries of one landmark together
    (:func:`planner.kernels.search.qslot`)."""
    return (n_qblocks(shape), int(n_landmarks), K.QCELLS)


def cell_slots(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """``(blocks, slots)``: each cell's block and its slot in the block's runs, in cell
    order, so that ``table[blocks, :, slots]`` is the table cell by cell ``(H*W, L)``."""
    return K.cell_slots(int(shape[0]), int(shape[1]))


#: Landmarks per agent unless told otherwise.
DEFAULT_LANDMARKS = 32
#: Format of :meth:`Landmarks.save` files (3: uint16 tables quantized per block of cells and
#: laid out by block; 2 held them one row of all landmarks per cell).
NPZ_FORMAT = 3


@dataclass(frozen=True, eq=False)
class Landmarks:
    """Landmark distance tables for ALT lower bounds on one grid.

    ``cells`` (L,) flat indices; ``fwd_cells`` holds d(landmark l, v) and ``rev_cells``
    d(v, landmark l), quantized: uint16 counts of a quantum above a base, both per block of
    ``QBLOCK x QBLOCK`` cells and landmark (``quant[0]`` forward, ``quant[1]`` reverse, each
    ``(blocks, L, 2)`` of ``(base, step)``), rounded down, and ``Q_UNREACHED`` for +inf (see
    :mod:`planner.kernels.search`).  Laid out by block, ``(blocks, L, QCELLS)``
    (:func:`table_shape`): cell ``v``'s entry for landmark ``l`` is ``[b, l, i]`` with ``b`` its
    block and ``i`` its slot (:func:`cell_slots`), so a landmark's entries for 32 neighbouring
    cells share a cache line.  4 bytes per cell per landmark (slots off the grid in the last
    blocks included), plus 32 bytes per block per landmark.  ``fwd``/``rev`` give the
    distances' lower ends cell by cell,
    :meth:`distance_range` both ends.  Tables built on some costs stay valid lower bounds for
    any costs that are pointwise greater or equal (rain, blockage), and for any mask.
    ``meta`` records ``finite_max``, the largest finite distance, and ``quantum_max``, the
    largest step (the bidirectional search's margin).
    """

    shape: tuple[int, int]
    cells: np.ndarray
    fwd_cells: np.ndarray
    rev_cells: np.ndarray
    quant: np.ndarray
    build_s: float = 0.0
    meta: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        L = self.cells.shape[0]
        want = table_shape(self.shape, L)
        for name in ("fwd_cells", "rev_cells"):
            tab = getattr(self, name)
            if tab.dtype != np.uint16 or tab.shape != want or not tab.flags.c_contiguous:
                raise InputError(f"Landmarks.{name} must be C-contiguous uint16 {want} "
                                 f"(blocks, landmarks, cells per block), got {tab.dtype} "
                                 f"{tab.shape}")
        nb = n_qblocks(self.shape)
        qt = self.quant
        if qt.dtype != np.float64 or qt.shape != (2, nb, L, 2) or not qt.flags.c_contiguous \
                or not (qt[..., 1] > 0).all():
            raise InputError(f"Landmarks.quant must be C-contiguous float64 (2, {nb}, {L}, 2) "
                             f"with positive steps, got {qt.dtype} {qt.shape}")
        for key in ("finite_max", "quantum_max"):
            if key not in self.meta:
                raise InputError(f"Landmarks.meta must record {key!r} (set when the tables "
                                 "are built)")

    def distance_range(self, reverse: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """float64 ``(L, H*W)`` lower and upper ends of the distances from (``reverse``: to)
        each landmark; +inf where unreachable.  Materialises the whole table (for checks)."""
        blocks, slots = cell_slots(self.shape)
        tab = (self.rev_cells if reverse else self.fwd_cells)[blocks, :, slots]  # (H*W, L)
        qt = self.quant[1 if reverse else 0][blocks]  # (H*W, L, 2)
        base, step = qt[..., 0].T, qt[..., 1].T
        q = tab.T.astype(np.float64)
        unreached = tab.T == K.Q_UNREACHED
        lo, hi = base + q * step, base + (q + 1.0) * step
        lo[unreached] = np.inf
        hi[unreached] = np.inf
        return lo, hi

    @property
    def fwd(self) -> np.ndarray:
        """``(L, H*W)`` float64: ``fwd[l, v]``, the lower end of d(landmark l, v)."""
        return self.distance_range()[0]

    @property
    def rev(self) -> np.ndarray:
        """``(L, H*W)`` float64: ``rev[l, v]``, the lower end of d(v, landmark l)."""
        return self.distance_range(reverse=True)[0]

    def finite_max(self) -> float:
        """The largest finite distance in the tables (recorded when they were built)."""
        return float(self.meta["finite_max"])

    def quantum_max(self) -> float:
        """The largest quantization step of the tables (recorded when they were built)."""
        return float(self.meta["quantum_max"])

    @property
    def n_landmarks(self) -> int:
        return int(self.cells.shape[0])

    @property
    def nbytes(self) -> int:
        return int(self.fwd_cells.nbytes + self.rev_cells.nbytes + self.quant.nbytes)

    @classmethod
    def build(
        cls,
        costs: np.ndarray,
        shape: tuple[int, int],
        n: int = DEFAULT_LANDMARKS,
        *,
        cells: np.ndarray | None = None,
        placement: str = "border",
        mask: np.ndarray | None = None,
        threads: int = 2,
        progress: bool = True,
        meta: dict[str, str] | None = None,
        background: bool = False,
    ) -> Landmarks:
        """Run ``2 * n`` one-to-all Dijkstras (forward and reverse) from ``n`` landmarks.

        ``placement`` is ``"border"`` (:func:`border_landmark_cells`, the default) or
        ``"mixed"`` (:func:`landmark_cells`: half on the border, half inside); ``cells``
        overrides it (flat indices).  With ``mask``, distances are those
        of the masked subgraph, so the tables bound only queries inside that mask (or a
        smaller one).  ``threads`` Dijkstras run at once
        (the kernel releases the GIL, and reads the costs cell-major: 64 bytes per cell for
        the two directions); memory is the tables (4 bytes per cell per landmark)
        plus ~9 bytes per cell per thread.  ``progress`` shows a tqdm bar on stderr.
        ``background`` runs the Dijkstras' threads at the lowest CPU priority
        (:func:`yield_to_queries`; call it in the calling thread too, when it does one).
        """
        t0 = time.perf_counter()
        shape = _check_shape(shape)
        h, w = shape
        flat = _flat_costs(costs, shape)
        layouts = (K.search_layout(flat, h, w, False), K.search_layout(flat, h, w, True))
        return cls.from_layouts(layouts, shape, n, cells=cells, placement=placement, mask=mask,
                                threads=threads, progress=progress, meta=meta,
                                background=background, started=t0)

    @classmethod
    def from_layouts(
        cls,
        layouts: tuple[np.ndarray, np.ndarray],
        shape: tuple[int, int],
        n: int = DEFAULT_LANDMARKS,
        *,
        cells: np.ndarray | None = None,
        placement: str = "border",
        mask: np.ndarray | None = None,
        threads: int = 2,
        progress: bool = True,
        meta: dict[str, str] | None = None,
        background: bool = False,
        started: float | None = None,
        out: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
        head: Landmarks | None = None,
    ) -> Landmarks:
        """:meth:`build` on costs already in the two cell-major layouts a one-to-all search
        reads (``(out_cm, in_cm)``, float32 ``(H*W, 8)``, as
        :func:`planner.bidirectional.cell_major_layouts` makes them, or a planner's
        ``costs.search_costs()`` and :func:`incoming_layout` of it): no layout is made.  ``out`` is
        ``(fwd, rev, quant)`` to write the tables into (uint16 :func:`table_shape` twice and
        float64 ``(2, blocks, L, 2)``, C-contiguous) instead of new arrays.

        ``head``: tables already computed on these same costs.  Their landmarks come first,
        their columns copied, and only ``cells`` are searched for (without ``cells``: those
        of ``n`` placed landmarks, ``n`` counting head's, that head does not hold): the
        result equals tables built at once at ``head.cells`` then those cells."""
        t0 = time.perf_counter() if started is None else started
        shape = _check_shape(shape)
        h, w = shape
        nc = h * w
        for lay in layouts:
            if not isinstance(lay, np.ndarray) or lay.dtype != np.float32 \
                    or lay.shape != (nc, 8) or not lay.flags.c_contiguous:
                raise InputError(f"layouts must be two C-contiguous float32 ({nc}, 8) arrays, "
                                 "the moves out of and into each cell")
        layouts = (_guarded_layout(layouts[0], shape, False),
                   _guarded_layout(layouts[1], shape, True))
        m = _flat_mask(mask, nc)
        if head is not None and (not isinstance(head, Landmarks) or head.shape != shape):
            raise InputError(f"head must be Landmarks on this grid {shape}, got "
                             f"{getattr(head, 'shape', type(head).__name__)}")
        if cells is None:
            cells = place_landmarks(layouts, shape, n, placement, m, beyond=head)
        cells = np.asarray(cells, dtype=np.int64).ravel()
        if cells.size == 0 or cells.min() < 0 or cells.max() >= nc:
            raise InputError(f"landmark cells must be flat indices in [0, {nc}), got {cells!r}")
        k = 0
        if head is not None:
            k = head.n_landmarks
            cells = np.concatenate([head.cells, cells])
        L = cells.size
        if out is None:
            fwd = np.empty(table_shape(shape, L), dtype=np.uint16)
            rev = np.empty(table_shape(shape, L), dtype=np.uint16)
            quant = np.ones((2, n_qblocks(shape), L, 2), dtype=np.float64)
        else:
            fwd, rev, quant = _checked_out(out, shape, L)
        dmax = np.zeros((2, L), dtype=np.float64)
        step = np.zeros((2, L), dtype=np.float64)
        if head is not None:  # columns of their own per landmark: copied, not searched again
            fwd[:, :k] = head.fwd_cells
            rev[:, :k] = head.rev_cells
            quant[:, :, :k] = head.quant
            dmax[:, :k] = float(head.meta["finite_max"])
            step[:, :k] = float(head.meta["quantum_max"])
        jobs = [(l, rv) for l in range(k, L) for rv in (False, True)]
        ranges = [K.finite_cost_range(lay) if k < L else (0.0, 0.0) for lay in layouts]

        def run(job: tuple[int, bool]) -> None:
            l, rv = job
            lo, hi = ranges[int(rv)]
            dist = K.dijkstra_in_range(layouts[int(rv)], h, w, cells[l : l + 1], m, rv, lo, hi)
            dmax[int(rv), l], step[int(rv), l] = K.store_column(rev if rv else fwd, l, dist, w,
                                                                quant, int(rv))

        _run_jobs(run, jobs, threads, progress, "landmark tables", background)
        meta = {**(meta or {}), "finite_max": repr(float(dmax.max())),
                "quantum_max": repr(float(step.max()))}
        return cls(shape, cells, fwd, rev, quant, time.perf_counter() - t0, meta)

    def save(self, path: str | Path) -> None:
        """Write an uncompressed ``.npz`` (tables as stored, 4 bytes per cell per landmark)."""
        meta_keys = np.array(list(self.meta.keys()), dtype=str)
        meta_vals = np.array(list(self.meta.values()), dtype=str)
        np.savez(path, format=np.array(NPZ_FORMAT), shape=np.array(self.shape, dtype=np.int64),
                 cells=self.cells, fwd_cells=self.fwd_cells, rev_cells=self.rev_cells,
                 quant=self.quant, build_s=np.array(self.build_s), meta_keys=meta_keys,
                 meta_vals=meta_vals)

    @classmethod
    def load(cls, path: str | Path, shape: tuple[int, int] | None = None) -> Landmarks:
        """Read tables written by :meth:`save`; ``shape`` (optional) must match."""
        try:
            z = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot read landmark tables from {path}: {exc}") from exc
        with z:
            if "format" not in z or int(z["format"]) != NPZ_FORMAT:
                raise InputError(f"{path} is not a HOPHY landmark file of format {NPZ_FORMAT} "
                                 "(quantized tables); rebuild it with Landmarks.build(...).save")
            got = tuple(int(x) for x in z["shape"])
            if shape is not None and got != tuple(shape):
                raise InputError(f"{path} holds tables for a {got} grid, expected {tuple(shape)}")
            meta = dict(zip(z["meta_keys"].tolist(), z["meta_vals"].tolist(), strict=True))
            return cls(got, z["cells"], z["fwd_cells"], z["rev_cells"], z["quant"],
                       float(z["build_s"]), meta)


def place_landmarks(layouts: tuple[np.ndarray, np.ndarray], shape: tuple[int, int], n: int,
                    placement: str = "border", mask: np.ndarray | None = None,
                    beyond: Landmarks | None = None) -> np.ndarray:
    """The flat cells of ``n`` landmarks on the cells a move leaves or enters in ``layouts``
    (within ``mask``): ``"border"`` (:func:`border_landmark_cells`) or ``"mixed"``
    (:func:`landmark_cells`).  ``beyond``: tables already computed; the cells are
    those of the ``n`` placed (``n`` counting its landmarks) that it does not hold, and
    ``InputError`` when there are none."""
    if beyond is not None:
        placed = place_landmarks(layouts, shape, n, placement, mask)
        cells = placed[~np.isin(placed, beyond.cells)][:max(n - beyond.n_landmarks, 0)]
        if cells.size == 0:
            raise InputError(f"{n} placed landmarks add none to the "
                             f"{beyond.n_landmarks} already computed: ask for more")
        return cells
    if placement not in ("mixed", "border"):
        raise InputError(f"placement must be 'mixed' or 'border', got {placement!r}")
    if n < 1:
        raise InputError(f"need at least one landmark, got n={n}")
    valid = _valid_in_layouts(layouts, shape)
    m = _flat_mask(mask if mask is not None and np.size(mask) else None, shape[0] * shape[1])
    if m.size:
        valid &= m.reshape(shape).astype(bool)
    place = landmark_cells if placement == "mixed" else border_landmark_cells
    return np.asarray(place(valid, n), dtype=np.int64)


def _checked_out(out: tuple[np.ndarray, np.ndarray, np.ndarray], shape: tuple[int, int],
                 L: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``from_layouts``'s ``out`` arrays, checked; ``quant`` set to its neutral ones."""
    tab = table_shape(shape, L)
    want = ((tab, np.uint16), (tab, np.uint16), ((2, n_qblocks(shape), L, 2), np.float64))
    if len(out) != 3 or any(not isinstance(a, np.ndarray) or a.shape != shp or a.dtype != dt
                            or not a.flags.c_contiguous or not a.flags.writeable
                            for a, (shp, dt) in zip(out, want)):
        raise InputError(f"out must be writable C-contiguous (fwd, rev, quant) arrays of "
                         f"shapes {[w[0] for w in want]} and dtypes uint16, uint16, float64")
    out[2].fill(1.0)
    return out[0], out[1], out[2]


def yield_to_queries() -> None:
    """Give the calling thread the lowest CPU priority (Linux: nice 19 and the idle
    scheduling class for this thread alone: it runs only on a core nothing else wants, and a
    query waking up takes the core at once), so that queries and change sets running beside
    it keep the cores and background work takes the idle time; a no-op where threads cannot
    be reniced."""
    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid, 19)
    except (AttributeError, OSError):
        pass
    try:
        os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError):
        pass


def _run_jobs(fn: Callable, jobs: list, threads: int, progress: bool, what: str,
              background: bool = False) -> None:
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc=what, unit="dijkstra")
    try:
        if threads <= 1:
            for j in jobs:
                fn(j)
                if bar is not None:
                    bar.update(1)
        else:
            with ThreadPoolExecutor(max_workers=threads,
                                    initializer=yield_to_queries if background else None) as pool:
                for _ in pool.map(fn, jobs):
                    if bar is not None:
                        bar.update(1)
    finally:
        if bar is not None:
            bar.close()
