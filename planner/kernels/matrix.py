"""One-to-many exact directed search for travel matrices (numba, ``cache=True``, ``nogil``).

Same graph as :mod:`planner.kernels.search`, but costs are *cell-major* and *guarded*:
``costs[i, k]`` (float32, shape ``(H*W, 8)``, made by :func:`planner.kernels.search.search_layout`) is the cost of the
move from cell ``i = r * W + c`` in direction ``k`` (N, NE, E, SE, S, SW, W, NW), ``+inf``
where infeasible **and for every move that would leave the grid**.  An expansion then reads
one cache line of costs and finds its neighbours as ``i + offset[k]`` with no division or
bounds test.

:func:`dijkstra_targets` runs Dijkstra from one source until ``need`` of its targets are
settled (every target, or only the nearest ones), in a reusable :class:`workspace
<agents.mission.matrix.MatrixWorkspace>`: ``dist`` (float64), ``parent`` (int8, the
direction of the move entering a cell) and a list of the cells touched, so the next search
resets only those.  A cell is closed by negating its distance (``dist < 0``: settled at
``-dist``), which folds the closed flag into the distance test: an improvement must beat
``|dist|``.

The queue is Dial's bucket queue of ``width`` (the smallest move cost): no cell of a bucket
can improve another of the same bucket, so a target is final when it is expanded and the
search may stop right there.  A wider bucket (extreme cost ranges) makes the search label
correcting: improved cells are reopened, and the search then stops only when no queued entry
can still improve a target (``(cur - 1) * width`` above the largest target distance).
Buckets are flat int32 stacks (no linked entries).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from hophy_store.grid import DIR_DC as _DC
from hophy_store.grid import DIR_DR as _DR

from .search import _neighbour

#: added to every stored distance (see :func:`dijkstra_targets`)
BIAS = 1.0


@njit(cache=True, nogil=True)
def reset_workspace(dist: np.ndarray, touched: np.ndarray, n_touched: int) -> None:
    """Set ``dist`` back to ``+inf`` on the cells a previous search touched."""
    for i in range(n_touched):
        dist[touched[i]] = np.inf


@njit(cache=True, nogil=True)
def dijkstra_targets(
    costs: np.ndarray,
    w: int,
    source: int,
    targets: np.ndarray,
    need: int,
    width: float,
    lo: float,
    max_cost: float,
    dist: np.ndarray,
    parent: np.ndarray,
    is_target: np.ndarray,
    touched: np.ndarray,
) -> tuple[int, int, int, float]:
    """Dijkstra from ``source`` until ``need`` distinct targets are settled (``need`` >= the
    number of distinct targets: all of them).

    ``costs`` guarded cell-major (:func:`~planner.kernels.search.search_layout`); ``dist`` all ``+inf`` on entry (see
    :func:`reset_workspace`), ``is_target`` all zeros (restored on return); ``touched`` int32
    receives the cells whose ``dist`` was written.  After the call a cell ``v`` with
    ``dist[v] < 0`` is settled at distance ``-dist[v] - BIAS`` and ``parent[v]`` is the
    direction of the move entering it (-1 at the source); every target with ``dist >= 0`` is
    unsettled and at least ``radius`` away (``+inf`` when every target was settled).  ``lo`` is the smallest move cost (Dial's order when
    ``width <= lo``).

    Returns ``(expansions, n_touched, settled targets, radius)``.
    """
    n_buckets = 1
    while n_buckets < max_cost / width + 2:
        n_buckets *= 2
    bmask = n_buckets - 1
    inv_width = 1.0 / width
    dial = width <= lo
    off = np.empty(8, dtype=np.int64)
    for k in range(8):
        off[k] = _DR[k] * w + _DC[k]
    n_targets = 0
    for t in targets:
        if is_target[t] == 0:
            is_target[t] = 1
            n_targets += 1
    if need > n_targets or not dial:
        need = n_targets
    cap = 1024
    stacks = np.empty((n_buckets, cap), dtype=np.int32)
    top = np.zeros(n_buckets, dtype=np.int64)
    # distances are stored plus BIAS so that every stored value is > 0 and negation can
    # mark a closed cell even at the source or after zero-cost moves
    cur = np.int64(BIAS * inv_width)
    stacks[cur & bmask, 0] = source
    top[cur & bmask] = 1
    queued = 1
    dist[source] = BIAS
    parent[source] = -1
    touched[0] = source
    n_touched = 1
    settled = 0
    expansions = 0
    radius = np.inf
    while queued > 0:
        slot = cur & bmask
        n_slot = top[slot]
        if n_slot == 0:
            cur += 1
            # targets are checked once per bucket, not per expansion: no target array in
            # the hot loop
            settled = _count_settled(targets, dist)
            if dial and settled >= need:
                radius = (cur - 1) * width - BIAS
                break
            if not dial and settled == n_targets:
                far = 0.0
                for t in targets:
                    if -dist[t] > far:
                        far = -dist[t]
                if (cur - 1) * width > far:
                    break
            continue
        top[slot] -= 1
        u = stacks[slot, top[slot]]
        queued -= 1
        du = dist[u]
        if du < 0.0:
            continue  # stale entry: expanded since it was queued
        dist[u] = -du
        expansions += 1
        for k in range(8):
            c = costs[u, k]
            if not (c < np.inf):
                continue
            v = u + off[k]
            dv = du + np.float64(c)
            dold = dist[v]
            if dold == np.inf:
                touched[n_touched] = v
                n_touched += 1
            elif not (dv < abs(dold)):
                continue
            dist[v] = dv
            parent[v] = k
            b = np.int64(dv * inv_width)
            if b < cur:
                b = cur
            s = b & bmask
            if top[s] >= stacks.shape[1]:
                bigger = np.empty((n_buckets, 2 * stacks.shape[1]), dtype=np.int32)
                for q in range(n_buckets):
                    bigger[q, :top[q]] = stacks[q, :top[q]]
                stacks = bigger
            stacks[s, top[s]] = v
            top[s] += 1
            queued += 1
    settled = _count_settled(targets, dist)
    for t in targets:
        is_target[t] = 0
    if settled >= n_targets:
        radius = np.inf
    return expansions, n_touched, settled, radius


@njit(cache=True, nogil=True)
def _count_settled(targets: np.ndarray, dist: np.ndarray) -> int:
    """Distinct settled targets (``is_target`` must not be needed: duplicates counted once
    by checking earlier occurrences)."""
    n = 0
    for i in range(targets.shape[0]):
        t = targets[i]
        if dist[t] < 0.0:
            dup = False
            for j in range(i):
                if targets[j] == t:
                    dup = True
                    break
            if not dup:
                n += 1
    return n


@njit(cache=True, nogil=True)
def trace_targets(source: int, targets: np.ndarray, w: int, dist: np.ndarray,
                  parent: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shortest paths source -> each target from a :func:`dijkstra_targets` workspace.

    Returns ``(indptr, cells)``: path ``j`` is ``cells[indptr[j]:indptr[j + 1]]`` (flat
    indices, source first, target last); a target not settled gets an empty path.
    """
    n = targets.shape[0]
    indptr = np.zeros(n + 1, dtype=np.int64)
    for j in range(n):
        t = targets[j]
        m = 0
        if _settled(t, source, dist):
            m = 1
            v = t
            while v != source:
                k = parent[v]
                v = v - (_DR[k] * w + _DC[k])
                m += 1
        indptr[j + 1] = indptr[j] + m
    cells = np.empty(indptr[n], dtype=np.int64)
    for j in range(n):
        m = indptr[j + 1] - indptr[j]
        if m == 0:
            continue
        v = targets[j]
        i = indptr[j + 1] - 1
        cells[i] = v
        while v != source:
            k = parent[v]
            v = v - (_DR[k] * w + _DC[k])
            i -= 1
            cells[i] = v
    return indptr, cells


@njit(cache=True, nogil=True)
def _settled(v: int, source: int, dist: np.ndarray) -> bool:
    return dist[v] < 0.0


@njit(cache=True, nogil=True)
def path_moves(cells: np.ndarray, indptr: np.ndarray, w: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Moves of concatenated paths: ``(rows, cols, dirs, move_indptr)`` where path ``j``'s
    moves are ``move_indptr[j]:move_indptr[j + 1]`` (one fewer than its cells)."""
    n = indptr.shape[0] - 1
    mptr = np.zeros(n + 1, dtype=np.int64)
    for j in range(n):
        m = indptr[j + 1] - indptr[j]
        mptr[j + 1] = mptr[j] + (m - 1 if m > 1 else 0)
    total = mptr[n]
    rows = np.empty(total, dtype=np.int64)
    cols = np.empty(total, dtype=np.int64)
    dirs = np.empty(total, dtype=np.int64)
    for j in range(n):
        o = mptr[j]
        for i in range(indptr[j], indptr[j + 1] - 1):
            u = cells[i]
            v = cells[i + 1]
            ur = u // w
            uc = u % w
            dr = v // w - ur
            dc = v % w - uc
            kk = -1
            for k in range(8):
                if _DR[k] == dr and _DC[k] == dc:
                    kk = k
            rows[o] = ur
            cols[o] = uc
            dirs[o] = kk
            o += 1
    return rows, cols, dirs, mptr


@njit(cache=True, nogil=True)
def coarse_costs(costs: np.ndarray, h: int, w: int, k: int, off: int) -> np.ndarray:
    """Cell-major ``(Hc*Wc, 8)`` float32 costs of a ``k``-times coarser grid.

    ``costs`` is the fine direction-major ``(8, H*W)`` array.  Coarse cell ``(R, C)`` stands
    for its anchor fine cell ``(R*k + off, C*k + off)``; a coarse move in direction ``d`` is
    the straight run of ``k`` fine moves in ``d`` from one anchor to the next, and costs their
    sum (``+inf`` if any is infeasible).  ``Hc = h // k``, ``Wc = w // k``.
    """
    hc = h // k
    wc = w // k
    out = np.full((hc * wc, 8), np.inf, dtype=np.float32)
    for R in range(hc):
        for C in range(wc):
            ar = R * k + off
            ac = C * k + off
            for d in range(8):
                R2 = R + _DR[d]
                C2 = C + _DC[d]
                if R2 < 0 or R2 >= hc or C2 < 0 or C2 >= wc:
                    continue
                total = 0.0
                r = ar
                c = ac
                for _s in range(k):
                    x = costs[d, r * w + c]
                    if not (x < np.inf):
                        total = np.inf
                        break
                    total += np.float64(x)
                    r += _DR[d]
                    c += _DC[d]
                out[R * wc + C, d] = np.float32(total)
    return out


@njit(cache=True, nogil=True)
def expand_coarse(cells: np.ndarray, indptr: np.ndarray, wc: int, w: int, k: int, off: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Fine flat-index paths of coarse paths (``cells``/``indptr`` over the coarse grid of
    :func:`coarse_costs`): anchor to anchor, ``k`` fine cells per coarse move."""
    n = indptr.shape[0] - 1
    optr = np.zeros(n + 1, dtype=np.int64)
    for j in range(n):
        m = indptr[j + 1] - indptr[j]
        optr[j + 1] = optr[j] + (1 + (m - 1) * k if m > 0 else 0)
    out = np.empty(optr[n], dtype=np.int64)
    for j in range(n):
        if indptr[j + 1] == indptr[j]:
            continue
        o = optr[j]
        u = cells[indptr[j]]
        r = (u // wc) * k + off
        c = (u % wc) * k + off
        out[o] = r * w + c
        o += 1
        for i in range(indptr[j], indptr[j + 1] - 1):
            a = cells[i]
            b = cells[i + 1]
            dr = b // wc - a // wc
            dc = b % wc - a % wc
            for _s in range(k):
                r += dr
                c += dc
                out[o] = r * w + c
                o += 1
    return optr, out


@njit(cache=True, nogil=True)
def reachable(costs: np.ndarray, h: int, w: int, seed: int, reverse: bool) -> np.ndarray:
    """Bool ``(H*W,)``: cells reachable from ``seed`` by feasible moves (``reverse``: cells
    that can reach it).  ``costs`` direction-major ``(8, H*W)``; breadth-first, no costs."""
    seen = np.zeros(h * w, dtype=np.bool_)
    stack = np.empty(h * w, dtype=np.int64)
    top = 0
    seen[seed] = True
    stack[0] = seed
    top = 1
    while top > 0:
        top -= 1
        u = stack[top]
        ur = u // w
        uc = u % w
        for k in range(8):
            v = _neighbour(ur, uc, k, h, w, reverse)
            if v < 0 or seen[v]:
                continue
            c = costs[k, v] if reverse else costs[k, u]
            if c < np.inf:
                seen[v] = True
                stack[top] = v
                top += 1
    return seen
