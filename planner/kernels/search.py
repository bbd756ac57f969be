"""Exact directed 8-connected search on per-direction cost arrays (numba, ``cache=True``).

Graph: cell ``i = r * W + c``; ``costs[k, i]`` (float32, shape ``(8, H*W)``) is the cost of the
move from ``i`` in direction ``k`` (``hophy_store.grid.DIRS`` order N, NE, E, SE, S, SW, W, NW),
``+inf`` where infeasible.  Moves leaving the grid are never taken, whatever their cost says.

Priority queue: a 4-ary heap of ``uint64`` keys, ``float32 bits of f`` in the high word and the
cell index in the low word, so one integer comparison orders the queue.  Rounding ``f`` to
float32 (downwards) makes the order slightly coarse, so the searches here are written to stay
exact anyway:

- distances ``g`` are accumulated in float64 and a cell whose ``g`` improves after it was
  closed is reopened (label-correcting; rare, only within one float32 ulp of ``f``);
- A* stops only when the smallest key still queued is ``>= g(goal)``.  Keys are rounded down,
  so every queued entry then has a true ``f >= g(goal)`` and no better path can remain.

This is exact for any admissible heuristic, which matters because the landmark (ALT) bounds
read quantized tables and are consistent only up to one quantum.

Landmark tables are uint16 entries quantized per block of ``QBLOCK x QBLOCK`` cells, laid
out by block ``(blocks, L, QCELLS)``: the entries of one block and one landmark lie together,
in 4 x 8 patches of cells, so that one 64-byte cache line holds a landmark's entries for 32
neighbouring cells (:func:`qslot`).  A search labels cells in a wavefront, so the cells it
bounds one after another share lines, where one row of all landmarks per cell was a line of
its own per cell, whatever few landmarks a query reads (BENCHMARKS.md, session 25: on
zion-fine 35 % fewer table pages touched, searches 4-8 % faster).  An entry holds
``q = floor((d - base) / step)`` for the distance
``d`` to or from landmark ``l``, where ``base`` and ``step`` belong to the cell's block and the
landmark (``quant[direction, block, l] = (base, step)``: the smallest finite distance in the
block and its range over ``QMAX``), and ``Q_UNREACHED`` where ``d`` is infinite.  So
``base + q step <= d <= base + (q + 1) step``: a bound takes the lower end of the entry it adds
and the upper end of the one it subtracts, and stays admissible.  Distances vary little inside
a block, so the quantum is small (zion-fine: at most 0.026, median 0.0004, against distances
up to 6,839) and the tables take half the bytes of float32 ones.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from hophy_store.grid import DIR_DC as _DC
from hophy_store.grid import DIR_DR as _DR

from .intrinsics import prefetch

#: Run status codes returned by :func:`astar_run`.
RUNNING = 0
FOUND = 1
NO_PATH = 2

#: Indices into the int64 state array of an A* run.
ST_HEAP_SIZE = 0
ST_EXPANSIONS = 1
ST_REOPENED = 2
ST_STATUS = 3
ST_LEN = 4

#: Relative safety margin on landmark bounds: covers the float64 rounding of a dequantized
#: entry (``q * s``) and of the distances the tables were built from, with room to spare.
ALT_MARGIN = 2.0**-21

#: Table entries are clamped to this before the bidirectional search and its cuts combine
#: them, so that no NaN can arise (``inf - inf``); a bound at or above ``BIG / 2`` means
#: "provably unreachable".
BIG = 1e30

#: Largest quantum count of a finite table entry, and the entry of an unreachable cell.
QMAX = 65534
Q_UNREACHED = 65535
#: Side of the square blocks of cells that share a landmark table's quantization.
QBLOCK = 16
#: Cells per block: a table holds each block's entries of one landmark as a run this long.
QCELLS = QBLOCK * QBLOCK
#: Rows and columns of the patches of cells whose entries share a 64-byte line.
QPATCH_R = 4
QPATCH_C = 8

_LOW32 = np.uint64(0xFFFFFFFF)


# ----------------------------------------------------------------------------- heap


@njit(cache=True, inline="always")
def _key(f: float, node: int, buf32: np.ndarray, bits: np.ndarray) -> np.uint64:
    """Heap key: float32(f) rounded down (f >= 0), then the node index."""
    buf32[0] = np.float32(f)
    b = bits[0]
    if np.float64(buf32[0]) > f and b > 0:
        b -= 1  # next float32 below: positive floats order like their bit patterns
    return (np.uint64(b) << np.uint64(32)) | np.uint64(node)


@njit(cache=True, inline="always")
def _key_value(key: np.uint64, buf32: np.ndarray, bits: np.ndarray) -> float:
    """The (rounded-down) f a key carries."""
    bits[0] = np.uint32(key >> np.uint64(32))
    return np.float64(buf32[0])


@njit(cache=True)
def _heap_push(heap: np.ndarray, size: int, key: np.uint64) -> np.ndarray:
    """Push ``key`` on a 4-ary min-heap; returns the heap array (reallocated when full).
    Caller bumps ``size``.  Four children per node halve the depth of a binary heap, and the
    four siblings share a cache line, so pops touch fewer lines."""
    if size >= heap.shape[0]:
        bigger = np.empty(heap.shape[0] * 2, dtype=np.uint64)
        bigger[:size] = heap[:size]
        heap = bigger
    i = size
    while i > 0:
        parent = (i - 1) >> 2
        pk = heap[parent]
        if pk <= key:
            break
        heap[i] = pk
        i = parent
    heap[i] = key
    return heap


@njit(cache=True)
def _heap_pop(heap: np.ndarray, size: int) -> np.uint64:
    """Remove and return the smallest key of a heap of ``size`` >= 1 (caller decrements)."""
    top = heap[0]
    last = heap[size - 1]
    n = size - 1
    i = 0
    while True:
        first = 4 * i + 1
        if first >= n:
            break
        best = first
        best_key = heap[first]
        for j in range(first + 1, min(first + 4, n)):
            if heap[j] < best_key:
                best_key = heap[j]
                best = j
        if best_key >= last:
            break
        heap[i] = best_key
        i = best
    if n > 0:
        heap[i] = last
    return top


@njit(cache=True, inline="always")
def _pop_cell(heap: np.ndarray, size: int) -> tuple[np.uint64, np.int64]:
    """:func:`_heap_pop` of a heap of ``size`` >= 1 keys: ``(key, cell)`` (caller decrements)."""
    key = _heap_pop(heap, size)
    return key, np.int64(key & _LOW32)


@njit(cache=True, inline="always")
def _neighbour(ur: int, uc: int, k: int, h: int, w: int, reverse: bool) -> int:
    """Flat index of the cell one move of direction ``k`` from (ur, uc) (``reverse``: the cell
    that move comes from), or -1 off the grid."""
    if reverse:
        vr = ur - _DR[k]
        vc = uc - _DC[k]
    else:
        vr = ur + _DR[k]
        vc = uc + _DC[k]
    if vr < 0 or vr >= h or vc < 0 or vc >= w:
        return -1
    return vr * w + vc


# ----------------------------------------------------------------------------- heuristic


@njit(cache=True, inline="always")
def _base_h(r: int, c: int, goal_r: int, goal_c: int, per_move: float, per_cell: float) -> float:
    """per_move * chebyshev + per_cell * octile, in cells (consistent for 8-moves)."""
    dr = abs(r - goal_r)
    dc = abs(c - goal_c)
    lo = min(dr, dc)
    hi = max(dr, dc)
    return per_move * hi + per_cell * ((hi - lo) + np.sqrt(2.0) * lo)


@njit(cache=True, inline="always")
def qblock(r: int, c: int, w: int) -> int:
    """The quantization block of cell ``(r, c)`` on a grid ``w`` cells wide."""
    return (r // QBLOCK) * ((w + QBLOCK - 1) // QBLOCK) + c // QBLOCK


@njit(cache=True, inline="always")
def qslot(r: int, c: int) -> int:
    """Where cell ``(r, c)`` sits in its block's run of ``QCELLS`` entries of one landmark:
    the block's ``QPATCH_R x QPATCH_C`` patches one after another, row by row, and the cells
    of a patch row by row."""
    rr = r % QBLOCK
    cc = c % QBLOCK
    patch = (rr // QPATCH_R) * (QBLOCK // QPATCH_C) + cc // QPATCH_C
    return patch * (QPATCH_R * QPATCH_C) + (rr % QPATCH_R) * QPATCH_C + cc % QPATCH_C


@njit(cache=True, inline="always")
def entry_lo(q, quant: np.ndarray, d: int, b: int, l: int) -> float:
    """The lower end ``base + q step`` of a table entry's distance range (direction ``d``,
    block ``b``, landmark ``l``); +inf when unreachable."""
    if q == Q_UNREACHED:
        return np.inf
    return quant[d, b, l, 0] + np.float64(q) * quant[d, b, l, 1]


@njit(cache=True, inline="always")
def entry_hi(q, quant: np.ndarray, d: int, b: int, l: int) -> float:
    """The upper end ``base + (q + 1) step`` of a table entry's distance range; +inf when
    unreachable."""
    if q == Q_UNREACHED:
        return np.inf
    return quant[d, b, l, 0] + (np.float64(q) + 1.0) * quant[d, b, l, 1]


@njit(cache=True)
def table_row(table: np.ndarray, v: int, w: int, quant: np.ndarray, d: int,
              upper: bool) -> np.ndarray:
    """Row ``v`` of a quantized table (direction ``d``: 0 forward, 1 reverse) as float64
    distances: each entry's lower end, or its upper end with ``upper``; +inf where
    unreachable."""
    n_l = table.shape[1]
    b = qblock(v // w, v % w, w)
    i = qslot(v // w, v % w)
    out = np.empty(n_l, dtype=np.float64)
    for l in range(n_l):
        q = table[b, l, i]
        out[l] = entry_hi(q, quant, d, b, l) if upper else entry_lo(q, quant, d, b, l)
    return out


@njit(cache=True, inline="always")
def _alt_h(v: int, w: int, fwd: np.ndarray, rev: np.ndarray, quant: np.ndarray,
           act: np.ndarray, ft_lo: np.ndarray, rt_hi: np.ndarray) -> float:
    """Landmark lower bound on d(v, t) from the landmarks in ``act`` (column indices); tables
    quantized by block ``(blocks, L, QCELLS)``.

    ``fwd[b, l, i]`` holds d(L, v) and ``rev[b, l, i]`` d(v, L) (quantized by ``quant``; ``b``
    the block of ``v``, ``i`` its :func:`qslot`);
    ``ft_lo`` is the goal's forward row (lower ends), ``rt_hi`` its reverse row (upper ends).
    Each bound is ``a (1 - m) - b (1 + m)`` with the lower end ``a`` of the distance it adds,
    the upper end ``b`` of the one it subtracts and the safety margin ``m``, written so that
    unreachable entries (+inf) fall out of the arithmetic: ``inf - finite`` is +inf (v provably
    cannot reach t), ``finite - inf`` is -inf (no bound) and ``inf - inf`` is NaN, which no
    comparison keeps (no bound).
    """
    lo = 1.0 - ALT_MARGIN
    hi = 1.0 + ALT_MARGIN
    best = 0.0
    b = qblock(v // w, v % w, w)
    j = qslot(v // w, v % w)
    for i in range(act.shape[0]):
        l = act[i]
        x = ft_lo[l] * lo - entry_hi(fwd[b, l, j], quant, 0, b, l) * hi  # d(L,t) - d(L,v)
        y = entry_lo(rev[b, l, j], quant, 1, b, l) * lo - rt_hi[l] * hi  # d(v,L) - d(t,L)
        if x > best:
            best = x
        if y > best:
            best = y
    return best


@njit(cache=True)
def active_landmarks(fwd: np.ndarray, rev: np.ndarray, quant: np.ndarray, w: int, s: int,
                     t: int, k: int) -> np.ndarray:
    """The ``k`` landmarks whose tables give the largest lower bounds on ``d(s, t)``, as
    column indices in increasing order (all of them when ``k`` is at least their number).

    A search may bound every cell with only these: each landmark's bound is admissible and
    consistent up to the tables' quantum on its own, so any subset keeps a search exact, and
    the landmarks that bound the whole trip best bound its cells about as well as all of them
    (Goldberg and Harrelson's active landmarks), for a fraction of the work per cell.  A
    landmark that proves ``t`` unreachable from ``s`` ranks first; one whose entries are both
    unreachable gives no bound and ranks last."""
    n_l = fwd.shape[1]
    if k >= n_l:
        return np.arange(n_l)
    neg_score = -landmark_scores(fwd, rev, quant, w, s, t)
    order = np.argsort(neg_score, kind="mergesort")  # ties: the lower column first
    return np.sort(order[:k])


@njit(cache=True)
def landmark_scores(fwd: np.ndarray, rev: np.ndarray, quant: np.ndarray, w: int, s: int,
                    t: int) -> np.ndarray:
    """Each landmark's lower bound on ``d(s, t)`` (+inf: it proves ``t`` unreachable;
    -inf: no bound), what :func:`active_landmarks` ranks them by."""
    n_l = fwd.shape[1]
    fs = table_row(fwd, s, w, quant, 0, True)
    ft = table_row(fwd, t, w, quant, 0, False)
    rs = table_row(rev, s, w, quant, 1, False)
    rt = table_row(rev, t, w, quant, 1, True)
    score = np.empty(n_l)
    for l in range(n_l):
        a = ft[l] - fs[l]  # d(L,t) - d(L,s)
        b = rs[l] - rt[l]  # d(s,L) - d(t,L)
        a = a if a == a else -np.inf  # inf - inf: no bound
        b = b if b == b else -np.inf
        score[l] = max(a, b)
    return score


#: Public names for the bounds, for other kernels that combine them (e.g. certificates).
base_h = _base_h
alt_h = _alt_h


# ----------------------------------------------------------------------------- A*


@njit(cache=True)
def astar_init(
    start: int,
    goal: int,
    w: int,
    h_params: np.ndarray,
    fwd: np.ndarray,
    rev: np.ndarray,
    quant: np.ndarray,
    act: np.ndarray,
    stamp: np.ndarray,
    gh: np.ndarray,
    parent: np.ndarray,
    heap: np.ndarray,
    state: np.ndarray,
    gen: int,
) -> np.ndarray:
    """Start an A* run: touch ``start``, queue it, reset ``state``.  Returns the heap."""
    buf32 = np.zeros(1, dtype=np.float32)
    bits = buf32.view(np.uint32)
    for j in range(ST_LEN):
        state[j] = 0
    ft_lo = table_row(fwd, goal, w, quant, 0, False)
    rt_hi = table_row(rev, goal, w, quant, 1, True)
    hs = _base_h(start // w, start % w, goal // w, goal % w, h_params[0], h_params[1])
    if fwd.shape[1] > 0:
        hs = max(hs, _alt_h(start, w, fwd, rev, quant, act, ft_lo, rt_hi))
    stamp[start] = 2 * gen
    gh[2 * start] = 0.0
    gh[2 * start + 1] = hs
    parent[start] = -1
    if hs == np.inf:
        state[ST_STATUS] = NO_PATH
        return heap
    heap = _heap_push(heap, 0, _key(hs, start, buf32, bits))
    state[ST_HEAP_SIZE] = 1
    return heap


@njit(cache=True, nogil=True)
def astar_run(
    costs: np.ndarray,
    h: int,
    w: int,
    goal: int,
    mask: np.ndarray,
    h_params: np.ndarray,
    fwd: np.ndarray,
    rev: np.ndarray,
    quant: np.ndarray,
    act: np.ndarray,
    stamp: np.ndarray,
    gh: np.ndarray,
    parent: np.ndarray,
    heap: np.ndarray,
    state: np.ndarray,
    gen: int,
    budget: int,
    exit_best: np.ndarray,
) -> tuple[int, np.ndarray]:
    """Continue an A* run for at most ``budget`` more expansions.

    ``exit_best[0]`` is lowered to the smallest ``g(u) + w(u, v) + h(v)`` over moves from
    expanded cells ``u`` onto cells ``v`` the mask excludes: a lower bound on any path that
    leaves the mask, so a masked optimum no larger than it is optimal on the whole grid.

    ``mask`` is a uint8 flat array (length H*W; only nonzero cells may be entered) or an
    empty array for no mask.  ``fwd``/``rev`` are cell-major ``(N, L)`` quantized landmark
    tables with their ``quant`` ``(2, blocks, L, 2)``, ``L = 0`` for none; ``act`` the
    columns that bound the cells (:func:`active_landmarks`).  ``h_params = [per_move, per_cell]``.
    Returns ``(status, heap)``: RUNNING (budget spent), FOUND or NO_PATH.
    """
    buf32 = np.zeros(1, dtype=np.float32)
    bits = buf32.view(np.uint32)
    if state[ST_STATUS] != RUNNING:
        return state[ST_STATUS], heap
    use_mask = mask.shape[0] > 0
    use_alt = fwd.shape[1] > 0
    goal_r = goal // w
    goal_c = goal % w
    per_move = h_params[0]
    per_cell = h_params[1]
    ft_lo = table_row(fwd, goal, w, quant, 0, False)
    rt_hi = table_row(rev, goal, w, quant, 1, True)
    open_tag = 2 * gen
    closed_tag = 2 * gen + 1
    size = state[ST_HEAP_SIZE]
    expansions = state[ST_EXPANSIONS]
    reopened = state[ST_REOPENED]
    stop_at = expansions + budget
    status = RUNNING
    while True:
        if size == 0:
            status = FOUND if stamp[goal] >= open_tag and gh[2 * goal] < np.inf else NO_PATH
            break
        if stamp[goal] >= open_tag and _key_value(heap[0], buf32, bits) >= gh[2 * goal]:
            status = FOUND
            break
        key, u = _pop_cell(heap, size)
        size -= 1
        if stamp[u] == closed_tag:
            continue
        if u == goal:
            stamp[u] = closed_tag
            continue
        if expansions >= stop_at:
            heap = _heap_push(heap, size, key)  # put it back: the run may be resumed
            size += 1
            break
        stamp[u] = closed_tag
        expansions += 1
        gu = gh[2 * u]
        ur = u // w
        uc = u % w
        for k in range(8):
            c = costs[k, u]
            if not (c < np.inf):
                continue
            vr = ur + _DR[k]
            vc = uc + _DC[k]
            if vr < 0 or vr >= h or vc < 0 or vc >= w:
                continue
            v = vr * w + vc
            if use_mask and mask[v] == 0:
                fe = gu + np.float64(c)
                if fe < exit_best[0]:
                    he = _base_h(vr, vc, goal_r, goal_c, per_move, per_cell)
                    if use_alt:
                        he = max(he, _alt_h(v, w, fwd, rev, quant, act, ft_lo, rt_hi))
                    if fe + he < exit_best[0]:
                        exit_best[0] = fe + he
                continue
            gv = gu + np.float64(c)
            sv = stamp[v]
            if sv < open_tag:
                hv = _base_h(vr, vc, goal_r, goal_c, per_move, per_cell)
                if use_alt:
                    hv = max(hv, _alt_h(v, w, fwd, rev, quant, act, ft_lo, rt_hi))
                stamp[v] = open_tag
                gh[2 * v + 1] = hv
                gh[2 * v] = np.inf
            elif gv >= gh[2 * v]:
                continue
            elif sv == closed_tag:
                stamp[v] = open_tag
                reopened += 1
            hv = gh[2 * v + 1]
            if hv == np.inf:
                continue
            if gv >= gh[2 * v]:
                continue
            gh[2 * v] = gv
            parent[v] = k
            heap = _heap_push(heap, size, _key(gv + hv, v, buf32, bits))
            size += 1
    state[ST_HEAP_SIZE] = size
    state[ST_EXPANSIONS] = expansions
    state[ST_REOPENED] = reopened
    state[ST_STATUS] = status
    return status, heap


@njit(cache=True)
def trace_path(goal: int, w: int, parent: np.ndarray) -> np.ndarray:
    """Flat cell indices start..goal, following the entering directions in ``parent``."""
    n = 1
    v = goal
    while parent[v] >= 0:
        k = parent[v]
        v = v - (_DR[k] * w + _DC[k])
        n += 1
    out = np.empty(n, dtype=np.int64)
    v = goal
    i = n - 1
    out[i] = v
    while parent[v] >= 0:
        k = parent[v]
        v = v - (_DR[k] * w + _DC[k])
        i -= 1
        out[i] = v
    return out


@njit(cache=True)
def path_cost(costs: np.ndarray, w: int, path: np.ndarray) -> float:
    """Sum in float64 of the move costs along a flat-index path (+inf on a non-move)."""
    total = 0.0
    for i in range(path.shape[0] - 1):
        u = path[i]
        v = path[i + 1]
        dr = v // w - u // w
        dc = v % w - u % w
        found = -1
        for k in range(8):
            if _DR[k] == dr and _DC[k] == dc:
                found = k
        if found < 0:
            return np.inf
        total += np.float64(costs[found, u])
    return total


# ----------------------------------------------------------------------------- landmark placement


@njit(cache=True, nogil=True)
def nearest_valid(valid: np.ndarray, tr: float, tc: float) -> int:
    """Flat index of the True cell of the bool ``(H, W)`` array ``valid`` nearest to the point
    ``(tr, tc)`` (row, column; squared Euclidean distance in cells), the smallest flat index
    among equally near ones, as ``np.argmin`` over ``np.nonzero(valid)`` picks it; -1 when
    no cell is True.  Reads squares of doubling half-side around the point, not the grid:
    a cell outside a square of half-side ``R`` is farther than ``R``."""
    h, w = valid.shape
    half = 8.0
    while True:
        r0 = max(int(np.floor(tr - half)), 0)
        r1 = min(int(np.ceil(tr + half)), h - 1)
        c0 = max(int(np.floor(tc - half)), 0)
        c1 = min(int(np.ceil(tc + half)), w - 1)
        best = -1
        bd = np.inf
        for r in range(r0, r1 + 1):  # row-major: the first of equals is the smallest index
            dr = r - tr
            dr2 = dr * dr
            if dr2 > bd:
                continue
            for c in range(c0, c1 + 1):
                if valid[r, c]:
                    dc = c - tc
                    d2 = dr2 + dc * dc
                    if d2 < bd:
                        bd = d2
                        best = r * w + c
        whole = r0 == 0 and c0 == 0 and r1 == h - 1 and c1 == w - 1
        if (best >= 0 and bd <= half * half) or whole:
            return best
        half *= 2.0


# ----------------------------------------------------------------------------- Dijkstra


#: Most buckets a bucket-queue Dijkstra may use (max cost / min cost); beyond, a heap.
MAX_BUCKETS = 1 << 14
#: How many entries ahead the bucket-queue Dijkstra prefetches (4-16 equally good on zion-fine).
PREFETCH_AHEAD = 8


@njit(cache=True, nogil=True)
def finite_cost_range(costs: np.ndarray) -> tuple[float, float]:
    """(smallest, largest) finite cost; (+inf, 0) when there is none."""
    lo = np.inf
    hi = 0.0
    for k in range(costs.shape[0]):
        for i in range(costs.shape[1]):
            c = np.float64(costs[k, i])
            if c < np.inf:
                if c < lo:
                    lo = c
                if c > hi:
                    hi = c
    return lo, hi


@njit(cache=True, nogil=True)
def search_layout(costs: np.ndarray, h: int, w: int, reverse: bool) -> np.ndarray:
    """The guarded cell-major ``(H*W, 8)`` costs a one-to-all search reads: ``[u, k]`` is the
    cost of the move from ``u`` in direction ``k`` (``reverse``: of the move into ``u`` in
    direction ``k``, from ``u - DIRS[k]``), +inf where that move would leave the grid.  One
    32-byte row per expansion instead of eight scattered reads of ``costs`` (``(8, H*W)``)."""
    n = h * w
    out = np.empty((n, 8), dtype=np.float32)
    for u in range(n):
        ur = u // w
        uc = u - ur * w
        for k in range(8):
            v = _neighbour(ur, uc, k, h, w, reverse)
            if v < 0:
                out[u, k] = np.inf
            else:
                out[u, k] = costs[k, v] if reverse else costs[k, u]
    return out


@njit(cache=True, nogil=True)
def dijkstra(
    layout: np.ndarray, h: int, w: int, sources: np.ndarray, mask: np.ndarray, reverse: bool
) -> np.ndarray:
    """One-to-all distances (float64, +inf unreachable) from the cells in ``sources``, on the
    :func:`search_layout` of the direction (``layout[u, k]`` the move the search takes from
    ``u`` in direction ``k``).

    ``reverse=False``: ``d[v] = d(sources, v)`` along forward moves.  ``reverse=True``:
    ``d[v] = d(v, sources)``, i.e. Dijkstra on the reversed graph, where the move into ``v``
    in direction ``k`` comes from ``u = v - DIRS[k]``.
    ``mask`` as in :func:`astar_run` (sources are used even if masked out).

    With a positive smallest cost ``m`` and ``max / m <= MAX_BUCKETS`` this is Dial's bucket
    queue with bucket width ``m`` (no cell in a bucket can improve another of the same
    bucket, so the order is exact); otherwise a 4-ary heap.  Both reopen a cell whose
    distance improves, so float rounding at bucket edges cannot make them inexact.
    """
    lo, hi = finite_cost_range(layout)
    return dijkstra_in_range(layout, h, w, sources, mask, reverse, lo, hi)


@njit(cache=True, nogil=True)
def dijkstra_in_range(
    layout: np.ndarray, h: int, w: int, sources: np.ndarray, mask: np.ndarray, reverse: bool,
    lo: float, hi: float,
) -> np.ndarray:
    """:func:`dijkstra` given ``(lo, hi) = finite_cost_range(layout)``, for many searches on
    one layout: on zion-fine the scan takes about 70 ms, an eighth of a search."""
    if lo > 0.0 and lo < np.inf and hi / lo < MAX_BUCKETS - 2:
        return _dijkstra_buckets(layout, h, w, sources, mask, reverse, lo, hi)
    return _dijkstra_heap(layout, h, w, sources, mask, reverse)


@njit(cache=True, nogil=True)
def _move_offsets(w: int, reverse: bool) -> np.ndarray:
    """Flat-index offset of the cell one move of each direction away (``reverse``: of the
    cell the move comes from)."""
    off = np.empty(8, dtype=np.int64)
    for k in range(8):
        o = _DR[k] * w + _DC[k]
        off[k] = -o if reverse else o
    return off


@njit(cache=True, nogil=True)
def _layout_guarded(layout: np.ndarray, h: int, w: int, reverse: bool) -> bool:
    """Whether every move of ``layout`` that would leave the grid is +inf (what
    :func:`search_layout` writes), checked on the border cells only."""
    for r in range(h):
        for c in (0, w - 1):
            for k in range(8):
                if _neighbour(r, c, k, h, w, reverse) < 0 and layout[r * w + c, k] < np.inf:
                    return False
    for c in range(w):
        for r in (0, h - 1):
            for k in range(8):
                if _neighbour(r, c, k, h, w, reverse) < 0 and layout[r * w + c, k] < np.inf:
                    return False
    return True


@njit(cache=True, nogil=True)
def _dijkstra_buckets(
    layout: np.ndarray, h: int, w: int, sources: np.ndarray, mask: np.ndarray, reverse: bool,
    width: float, max_cost: float,
) -> np.ndarray:
    """Dial's algorithm: circular buckets of ``width``, each a growable array of
    ``(cell, distance when queued)`` entries drained front to back.

    An entry whose distance is above the cell's current one is stale and skipped, so no
    closed flags are kept, and a cell whose distance improves after it was expanded is simply
    queued again (label-correcting: the result is the fixpoint, exact whatever the rounding
    at bucket edges).  Neighbours are found by flat offsets without row/column arithmetic:
    the guarded layout is +inf wherever a move would leave the grid (checked on the border;
    a layout that is not guarded raises).  As the entries of a bucket are known before they
    are expanded, the costs and labels of the cell ``PREFETCH_AHEAD`` entries on are
    prefetched.  On zion-fine one one-to-all search takes 0.64 s against 1.77 s with singly
    linked bucket lists and no prefetch (one thread, medians of 6 interleaved runs)."""
    if not _layout_guarded(layout, h, w, reverse):
        raise ValueError("layout has a finite move off the grid: build it with search_layout")
    n = h * w
    n_buckets = 1
    while n_buckets < max_cost / width + 2:
        n_buckets *= 2
    bmask = n_buckets - 1
    inv_width = 1.0 / width
    off = _move_offsets(w, reverse)
    dist = np.full(n, np.inf)
    use_mask = mask.shape[0] > 0
    first = 1024
    size = np.zeros(n_buckets, dtype=np.int64)
    b_cell = [np.empty(first, dtype=np.int64) for _ in range(n_buckets)]
    b_dist = [np.empty(first, dtype=np.float64) for _ in range(n_buckets)]
    spare_cell = np.empty(first, dtype=np.int64)
    spare_dist = np.empty(first, dtype=np.float64)
    queued = 0
    for s in sources:
        if dist[s] > 0.0:
            dist[s] = 0.0
            _bucket_append(b_cell, b_dist, size, 0, s, 0.0)
            queued += 1
    cur = 0  # absolute bucket number being drained
    while queued > 0:
        slot = cur & bmask
        m = size[slot]
        if m == 0:
            cur += 1
            continue
        # drain the bucket; entries queued into it meanwhile go to the spare arrays, and the
        # bucket is drained again before moving on
        cells = b_cell[slot]
        dists = b_dist[slot]
        b_cell[slot] = spare_cell
        b_dist[slot] = spare_dist
        size[slot] = 0
        queued -= m
        for j in range(m):
            if j + PREFETCH_AHEAD < m:  # the bucket says which cells come next: fetch their
                x = cells[j + PREFETCH_AHEAD]  # costs and the labels above, at, below them
                prefetch(layout, x)
                prefetch(dist, max(x - w, 0))
                prefetch(dist, x)
                prefetch(dist, min(x + w, n - 1))
            u = cells[j]
            du = dists[j]
            if du > dist[u]:
                continue  # stale: the cell was queued again with a smaller distance
            for k in range(8):
                c = layout[u, k]
                if not (c < np.inf):
                    continue
                v = u + off[k]
                if use_mask and mask[v] == 0:
                    continue
                dv = du + np.float64(c)
                if dv < dist[v]:
                    dist[v] = dv
                    b = np.int64(dv * inv_width)
                    if b < cur:
                        b = cur
                    # written out, not _bucket_append: inlined here it measured up to 20 % slower
                    sl = b & bmask
                    sz = size[sl]
                    if sz == b_cell[sl].shape[0]:
                        b_cell[sl] = _grown(b_cell[sl], sz)
                        b_dist[sl] = _grown(b_dist[sl], sz)
                    b_cell[sl][sz] = v
                    b_dist[sl][sz] = dv
                    size[sl] = sz + 1
                    queued += 1
        spare_cell = cells
        spare_dist = dists
    return dist


@njit(cache=True, nogil=True)
def _bucket_append(b_cell, b_dist, size: np.ndarray, sl: int, v: int, d: float) -> None:
    """Append ``(v, d)`` to bucket slot ``sl``, doubling its arrays when full."""
    sz = size[sl]
    if sz == b_cell[sl].shape[0]:
        b_cell[sl] = _grown(b_cell[sl], sz)
        b_dist[sl] = _grown(b_dist[sl], sz)
    b_cell[sl][sz] = v
    b_dist[sl][sz] = d
    size[sl] = sz + 1


@njit(cache=True, nogil=True)
def _grown(a: np.ndarray, n: int) -> np.ndarray:
    """A copy of ``a[:n]`` in an array twice as long."""
    out = np.empty(2 * max(n, 1), dtype=a.dtype)
    out[:n] = a[:n]
    return out


@njit(cache=True, nogil=True)
def _dijkstra_heap(
    layout: np.ndarray, h: int, w: int, sources: np.ndarray, mask: np.ndarray, reverse: bool
) -> np.ndarray:
    """Dijkstra with the uint64-key 4-ary heap (any non-negative costs)."""
    n = h * w
    buf32 = np.zeros(1, dtype=np.float32)
    bits = buf32.view(np.uint32)
    dist = np.full(n, np.inf)
    closed = np.zeros(n, dtype=np.uint8)
    use_mask = mask.shape[0] > 0
    heap = np.empty(1 << 16, dtype=np.uint64)
    size = 0
    for s in sources:
        if dist[s] > 0.0:
            dist[s] = 0.0
            heap = _heap_push(heap, size, _key(0.0, s, buf32, bits))
            size += 1
    # kept written out: shared _pop_cell/_neighbour 1.04-1.06x slower on gardiner (benchmarks/bench_kernel_variants.py, 2026-12-23)
    while size > 0:
        key = _heap_pop(heap, size)
        size -= 1
        u = np.int64(key & _LOW32)
        if closed[u]:
            continue
        closed[u] = 1
        du = dist[u]
        ur = u // w
        uc = u % w
        for k in range(8):
            if reverse:
                vr = ur - _DR[k]
                vc = uc - _DC[k]
            else:
                vr = ur + _DR[k]
                vc = uc + _DC[k]
            if vr < 0 or vr >= h or vc < 0 or vc >= w:
                continue
            v = vr * w + vc
            if use_mask and mask[v] == 0:
                continue
            c = layout[u, k]
            if not (c < np.inf):
                continue
            dv = du + np.float64(c)
            if dv < dist[v]:
                dist[v] = dv
                closed[v] = 0  # reopen: only within float32 rounding of the key order
                heap = _heap_push(heap, size, _key(dv, v, buf32, bits))
                size += 1
    return dist


@njit(cache=True, nogil=True)
def store_column(table: np.ndarray, col: int, dist: np.ndarray, w: int, quant: np.ndarray,
                 d: int) -> tuple[float, float]:
    """Quantize the float64 distances ``dist`` (one per cell of a grid ``w`` wide) into
    landmark ``col`` of a uint16 table ``(blocks, L, QCELLS)``, writing each block's ``(base,
    step)`` to ``quant[d, :, col]``; the slots of a block's run that lie off the grid get
    ``Q_UNREACHED``.  Returns the largest finite distance and the largest step of a block
    with a finite distance (0.0 when none)."""
    n = dist.shape[0]
    h = n // w
    nb = quant.shape[1]
    nbw = (w + QBLOCK - 1) // QBLOCK
    bmin = np.full(nb, np.inf)
    bmax = np.full(nb, -np.inf)
    dmax = 0.0
    # by row and each row's run of a block's cells, not i // w and i % w per cell (the
    # divisions were most of the time), the block's entries read once per run
    for r in range(h):
        row = r * w
        brow = (r // QBLOCK) * nbw
        for bc in range(nbw):
            b = brow + bc
            lo = bmin[b]
            hi = bmax[b]
            for i in range(row + bc * QBLOCK, row + min(bc * QBLOCK + QBLOCK, w)):
                x = dist[i]
                lo = min(lo, x)  # +inf (unreachable) leaves both as they are
                hi = max(hi, x if x < np.inf else -np.inf)
            bmin[b] = lo
            bmax[b] = hi
            if hi > dmax:
                dmax = hi
    step_max = 0.0
    for b in range(nb):
        if bmin[b] < np.inf:
            quant[d, b, col, 0] = bmin[b]
            # a block of equal distances still gets a (tiny) positive step
            step = max((bmax[b] - bmin[b]) / QMAX, 2.0**-30 * max(bmin[b], 1.0))
            quant[d, b, col, 1] = step
            step_max = max(step_max, step)
        else:  # nothing finite: every entry is Q_UNREACHED, the step is never read
            quant[d, b, col, 0] = 0.0
            quant[d, b, col, 1] = 1.0
    for r in range(h):
        row = r * w
        brow = (r // QBLOCK) * nbw
        for bc in range(nbw):
            b = brow + bc
            base = quant[d, b, col, 0]
            step = quant[d, b, col, 1]
            for i in range(row + bc * QBLOCK, row + min(bc * QBLOCK + QBLOCK, w)):
                x = dist[i]
                slot = qslot(r, i - row)
                if not x < np.inf:
                    table[b, col, slot] = Q_UNREACHED
                    continue
                q = np.floor((x - base) / step)
                # base + q step <= x <= base + (q + 1) step exactly as entry_lo / entry_hi
                # compute them, whatever the rounding of the division
                while q > 0.0 and base + q * step > x:
                    q -= 1.0
                while q < QMAX and base + (q + 1.0) * step < x:
                    q += 1.0
                table[b, col, slot] = np.uint16(max(min(q, QMAX), 0.0))
    _pad_column(table, col, h, w)
    return dmax, step_max


@njit(cache=True, nogil=True, inline="always")
def _pad_column(table: np.ndarray, col: int, h: int, w: int) -> None:
    """``Q_UNREACHED`` in the slots of landmark ``col``'s runs that lie off the grid (blocks
    along the grid's last rows and columns when its sides are not multiples of QBLOCK)."""
    nbw = (w + QBLOCK - 1) // QBLOCK
    nbh = (h + QBLOCK - 1) // QBLOCK
    if h % QBLOCK == 0 and w % QBLOCK == 0:
        return
    for br in range(nbh):
        for bc in range(nbw):
            if (br + 1) * QBLOCK <= h and (bc + 1) * QBLOCK <= w:
                continue
            b = br * nbw + bc
            for rr in range(QBLOCK):
                for cc in range(QBLOCK):
                    r = br * QBLOCK + rr
                    c = bc * QBLOCK + cc
                    if r >= h or c >= w:
                        table[b, col, qslot(r, c)] = Q_UNREACHED


@njit(cache=True)
def cell_slots(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Each cell's block (:func:`qblock`) and slot (:func:`qslot`), in cell order."""
    blocks = np.empty(h * w, dtype=np.int64)
    slots = np.empty(h * w, dtype=np.int64)
    for r in range(h):
        for c in range(w):
            blocks[r * w + c] = qblock(r, c, w)
            slots[r * w + c] = qslot(r, c)
    return blocks, slots


@njit(cache=True, nogil=True)
def tables_by_block(rows: np.ndarray, w: int, out: np.ndarray) -> None:
    """Write a table held one row of all landmarks per cell (``rows``, uint16 ``(H*W, L)``,
    the layout of table format 2) into ``out`` laid out by block ``(blocks, L, QCELLS)``,
    the slots off the grid ``Q_UNREACHED``: the same entries, so the same quantization."""
    n, n_l = rows.shape
    h = n // w
    nbw = (w + QBLOCK - 1) // QBLOCK
    for r in range(h):
        brow = (r // QBLOCK) * nbw
        for c in range(w):
            b = brow + c // QBLOCK
            slot = qslot(r, c)
            v = r * w + c
            for l in range(n_l):
                out[b, l, slot] = rows[v, l]
    for l in range(n_l):
        _pad_column(out, l, h, w)
