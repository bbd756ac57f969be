"""One-to-many exact directed search for travel matrices (numba, ``cache=True``, ``nogil``).

Same graph as :mod:`planner.kernels.search`, but costs are *cell-major*: ``costs[i, k]`` (float32,
shape ``(H*W, 8)``, ``np.ascontiguousarray(planner_costs.T)``) is the cost of the move from cell
``i = r * W + c`` in direction ``k`` (N, NE, E, SE, S, SW, W, NW), ``+inf`` where infeasible;
moves leaving the grid are never taken.  One expansion then reads one cache line of costs
instead of eight (about 20 % faster than the direction-major layout on a one-to-all search).

:func:`dijkstra_targets` runs Dijkstra from one source and stops as soon as no target can
still improve, leaving distances and entering directions (parents) in a reusable workspace
so the caller can trace the shortest path to every target.  The queue is a Dial bucket queue
of ``width`` (the smallest move cost gives Dial's exact order; a wider bucket only makes the
search label-correcting: cells whose distance improves are reopened, so it stays exact).

Stop rule: every queued entry has a distance of at least ``cur * width`` (its bucket), and a
path through it can only be longer, so once ``(cur - 1) * width`` exceeds the largest target
distance nothing can improve any target (one bucket of margin for float rounding).
"""

from __future__ import annotations

import numpy as np
from numba import njit

_DR = np.array([-1, -1, 0, 1, 1, 1, 0, -1], dtype=np.int64)
_DC = np.array([0, 1, 1, 1, 0, -1, -1, -1], dtype=np.int64)


@njit(cache=True, nogil=True)
def dijkstra_targets(
    costs: np.ndarray,
    h: int,
    w: int,
    source: int,
    targets: np.ndarray,
    mask: np.ndarray,
    width: float,
    max_cost: float,
    stamp: np.ndarray,
    dist: np.ndarray,
    parent: np.ndarray,
    is_target: np.ndarray,
    gen: int,
) -> int:
    """Distances from ``source`` until every target in ``targets`` is final; returns the
    number of cell expansions.

    Workspace (one per thread, sized to the grid): ``stamp`` int32, ``dist`` float64,
    ``parent`` int8, ``is_target`` uint8 (all zeros on entry, restored on return).  After the
    call, ``stamp[v] >= 2 * gen`` marks cells whose ``dist[v]`` / ``parent[v]`` belong to
    this search; ``parent[v]`` is the direction of the move entering ``v`` (-1 at the source).
    A target never reached keeps ``stamp[t] < 2 * gen`` (unreachable: distance +inf).
    ``mask`` (uint8, empty = no mask): only cells where it is non-zero are entered.
    """
    n_buckets = 1
    while n_buckets < max_cost / width + 2:
        n_buckets *= 2
    bmask = n_buckets - 1
    inv_width = 1.0 / width
    open_tag = 2 * gen
    closed_tag = 2 * gen + 1
    use_mask = mask.shape[0] > 0
    n_targets = 0
    for t in targets:
        if is_target[t] == 0:
            is_target[t] = 1
            n_targets += 1
    reached = 0
    head = np.full(n_buckets, -1, dtype=np.int64)
    ent_node = np.empty(1 << 16, dtype=np.int64)
    ent_next = np.empty(1 << 16, dtype=np.int64)
    free = -1
    n_ent = 1
    ent_node[0] = source
    ent_next[0] = -1
    head[0] = 0
    queued = 1
    stamp[source] = open_tag
    dist[source] = 0.0
    parent[source] = -1
    if is_target[source]:
        reached += 1
    expansions = 0
    cur = 0
    while queued > 0:
        slot = cur & bmask
        e = head[slot]
        if e < 0:
            cur += 1
            if reached == n_targets:
                far = 0.0
                for t in targets:
                    if dist[t] > far:
                        far = dist[t]
                if (cur - 1) * width > far:
                    break
            continue
        head[slot] = ent_next[e]
        u = ent_node[e]
        ent_next[e] = free
        free = e
        queued -= 1
        if stamp[u] == closed_tag:
            continue
        stamp[u] = closed_tag
        expansions += 1
        du = dist[u]
        ur = u // w
        uc = u % w
        for k in range(8):
            vr = ur + _DR[k]
            vc = uc + _DC[k]
            if vr < 0 or vr >= h or vc < 0 or vc >= w:
                continue
            c = costs[u, k]
            if not (c < np.inf):
                continue
            v = vr * w + vc
            if use_mask and mask[v] == 0:
                continue
            dv = du + np.float64(c)
            sv = stamp[v]
            if sv >= open_tag:
                if dv >= dist[v]:
                    continue
            elif is_target[v]:
                reached += 1
            stamp[v] = open_tag  # first touch, or reopen after an improvement
            dist[v] = dv
            parent[v] = k
            b = np.int64(dv * inv_width)
            if b < cur:
                b = cur
            if free >= 0:
                e = free
                free = ent_next[e]
            else:
                if n_ent >= ent_node.shape[0]:
                    bigger = np.empty(2 * n_ent, dtype=np.int64)
                    bigger[:n_ent] = ent_node[:n_ent]
                    ent_node = bigger
                    bigger = np.empty(2 * n_ent, dtype=np.int64)
                    bigger[:n_ent] = ent_next[:n_ent]
                    ent_next = bigger
                e = n_ent
                n_ent += 1
            ent_node[e] = v
            ent_next[e] = head[b & bmask]
            head[b & bmask] = e
            queued += 1
    for t in targets:
        is_target[t] = 0
    return expansions


@njit(cache=True, nogil=True)
def trace_targets(
    source: int, targets: np.ndarray, w: int, stamp: np.ndarray, parent: np.ndarray, gen: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Shortest paths source -> each target from a :func:`dijkstra_targets` workspace.

    Returns ``(indptr, cells)``: path ``j`` is ``cells[indptr[j]:indptr[j + 1]]`` (flat
    indices, source first, target last); an unreached target gets an empty path.
    """
    n = targets.shape[0]
    indptr = np.zeros(n + 1, dtype=np.int64)
    open_tag = 2 * gen
    for j in range(n):
        t = targets[j]
        m = 0
        if stamp[t] >= open_tag:
            m = 1
            v = t
            while parent[v] >= 0:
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
        while parent[v] >= 0:
            k = parent[v]
            v = v - (_DR[k] * w + _DC[k])
            i -= 1
            cells[i] = v
    return indptr, cells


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
            if reverse:
                vr = ur - _DR[k]
                vc = uc - _DC[k]
            else:
                vr = ur + _DR[k]
                vc = uc + _DC[k]
            if vr < 0 or vr >= h or vc < 0 or vc >= w:
                continue
            v = vr * w + vc
            if seen[v]:
                continue
            c = costs[k, v] if reverse else costs[k, u]
            if c < np.inf:
                seen[v] = True
                stack[top] = v
                top += 1
    return seen
