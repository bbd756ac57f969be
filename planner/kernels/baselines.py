"""Hot loops of the baseline planners (numba, ``cache=True``): straight raster segments scored
cell by cell on the shared directed costs, shortest paths on small directed graphs, RRT* and
RRT-Connect.

Costs are the planner's ``(8, H*W)`` float32 array (``costs[k, r*W + c]`` = cost of the move
from ``(r, c)`` in direction ``k`` of ``hophy_store.grid.DIRS``; ``+inf`` infeasible).  A
segment from ``a`` to ``b`` is the Bresenham line drawn from ``a``: every step is one of the 8
moves, so its cost is the sum of the directed move costs along it, ``+inf`` when any move is
infeasible.  The same drawing (always from the segment's first end) is used to check, to score
and to emit a path, so a reported cost is exactly the sum along the emitted cells.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from hophy_store.grid import DIR_OF_STEP as _DIR_OF_STEP

from .graph import pred_chain
from .heap import heap_pop as _pop
from .heap import heap_push as _push


# ----------------------------------------------------------------------------- segments


@njit(cache=True, inline="always")
def _line_step(err: int, dr: int, dc: int, sr: int, sc: int) -> tuple[int, int, int, int]:
    """One step of a Bresenham line with ``|dr|, |dc|`` and signs ``sr, sc``: the updated
    error term, the row and column move (each -1, 0 or 1) and that move's direction index."""
    e2 = 2 * err
    mr = 0
    mc = 0
    if e2 > -dr:
        err -= dr
        mc = sc
    if e2 < dc:
        err += dc
        mr = sr
    return err, mr, mc, _DIR_OF_STEP[(mr + 1) * 3 + (mc + 1)]


@njit(cache=True)
def segment_cost(costs: np.ndarray, w: int, r0: int, c0: int, r1: int, c1: int) -> float:
    """Sum of the directed move costs along the Bresenham line from (r0, c0) to (r1, c1)
    (float64; 0 for a point, +inf as soon as one move is infeasible)."""
    dr = abs(r1 - r0)
    dc = abs(c1 - c0)
    sr = 1 if r1 > r0 else -1
    sc = 1 if c1 > c0 else -1
    err = dc - dr
    r = r0
    c = c0
    total = 0.0
    while r != r1 or c != c1:
        err, mr, mc, k = _line_step(err, dr, dc, sr, sc)
        v = costs[k, r * w + c]
        if not v < np.inf:
            return np.inf
        total += v
        r += mr
        c += mc
    return total


@njit(cache=True)
def segment_guide_cost(costs: np.ndarray, w: int, free: np.ndarray, r0: int, c0: int, r1: int,
                       c1: int, penalty: float) -> float:
    """A guide cost of the Bresenham line: +inf if it crosses a cell that is not ``free``
    (uint8 per flat cell), else the directed move costs with each infeasible move charged
    ``penalty`` instead."""
    dr = abs(r1 - r0)
    dc = abs(c1 - c0)
    sr = 1 if r1 > r0 else -1
    sc = 1 if c1 > c0 else -1
    err = dc - dr
    r = r0
    c = c0
    if free[r * w + c] == 0:
        return np.inf
    total = 0.0
    while r != r1 or c != c1:
        err, mr, mc, k = _line_step(err, dr, dc, sr, sc)
        v = costs[k, r * w + c]
        total += v if v < np.inf else penalty
        r += mr
        c += mc
        if free[r * w + c] == 0:
            return np.inf
    return total


@njit(cache=True, parallel=True)
def segments_guide_cost(costs: np.ndarray, w: int, free: np.ndarray, src_rc: np.ndarray,
                        dst_rc: np.ndarray, penalty: float) -> np.ndarray:
    """:func:`segment_guide_cost` of ``src_rc[i] -> dst_rc[i]`` for every i (float64)."""
    m = src_rc.shape[0]
    out = np.empty(m, dtype=np.float64)
    for i in prange(m):
        out[i] = segment_guide_cost(costs, w, free, src_rc[i, 0], src_rc[i, 1], dst_rc[i, 0],
                                    dst_rc[i, 1], penalty)
    return out


@njit(cache=True)
def segments_guide_cost_serial(costs: np.ndarray, w: int, free: np.ndarray, src_rc: np.ndarray,
                               dst_rc: np.ndarray, penalty: float) -> np.ndarray:
    """:func:`segments_guide_cost` on one thread (for a handful of segments)."""
    m = src_rc.shape[0]
    out = np.empty(m, dtype=np.float64)
    for i in range(m):
        out[i] = segment_guide_cost(costs, w, free, src_rc[i, 0], src_rc[i, 1], dst_rc[i, 0],
                                    dst_rc[i, 1], penalty)
    return out


@njit(cache=True)
def segment_cells(r0: int, c0: int, r1: int, c1: int) -> np.ndarray:
    """``(n, 2)`` int64 cells of the Bresenham line from (r0, c0) to (r1, c1), both ends
    included; consecutive cells are 8-neighbours."""
    dr = abs(r1 - r0)
    dc = abs(c1 - c0)
    n = max(dr, dc) + 1
    out = np.empty((n, 2), dtype=np.int64)
    sr = 1 if r1 > r0 else -1
    sc = 1 if c1 > c0 else -1
    err = dc - dr
    r = r0
    c = c0
    out[0, 0] = r
    out[0, 1] = c
    i = 1
    while r != r1 or c != c1:
        err, mr, mc, _k = _line_step(err, dr, dc, sr, sc)
        r += mr
        c += mc
        out[i, 0] = r
        out[i, 1] = c
        i += 1
    return out[:i]


@njit(cache=True)
def chain_cells(waypoints: np.ndarray) -> np.ndarray:
    """Cells of the polyline through ``waypoints`` ((m, 2) int64), each leg drawn from its
    first end; shared ends appear once."""
    m = waypoints.shape[0]
    total = 1
    for i in range(m - 1):
        total += max(abs(waypoints[i + 1, 0] - waypoints[i, 0]),
                     abs(waypoints[i + 1, 1] - waypoints[i, 1]))
    out = np.empty((total, 2), dtype=np.int64)
    out[0, 0] = waypoints[0, 0]
    out[0, 1] = waypoints[0, 1]
    j = 1
    for i in range(m - 1):
        seg = segment_cells(waypoints[i, 0], waypoints[i, 1], waypoints[i + 1, 0],
                            waypoints[i + 1, 1])
        for t in range(1, seg.shape[0]):
            out[j, 0] = seg[t, 0]
            out[j, 1] = seg[t, 1]
            j += 1
    return out[:j]


@njit(cache=True, parallel=True)
def segments_cost(costs: np.ndarray, w: int, src_rc: np.ndarray, dst_rc: np.ndarray
                  ) -> np.ndarray:
    """Costs (float64 (m,)) of the segments ``src_rc[i] -> dst_rc[i]`` ((m, 2) int64)."""
    m = src_rc.shape[0]
    out = np.empty(m, dtype=np.float64)
    for i in prange(m):
        out[i] = segment_cost(costs, w, src_rc[i, 0], src_rc[i, 1], dst_rc[i, 0], dst_rc[i, 1])
    return out


@njit(cache=True)
def segments_cost_serial(costs: np.ndarray, w: int, src_rc: np.ndarray, dst_rc: np.ndarray
                         ) -> np.ndarray:
    """:func:`segments_cost` on one thread (no pool start-up: for a handful of segments)."""
    m = src_rc.shape[0]
    out = np.empty(m, dtype=np.float64)
    for i in range(m):
        out[i] = segment_cost(costs, w, src_rc[i, 0], src_rc[i, 1], dst_rc[i, 0], dst_rc[i, 1])
    return out


# ----------------------------------------------------------------------------- graph search


@njit(cache=True)
def graph_route(indptr: np.ndarray, indices: np.ndarray, weights: np.ndarray,
                src_nodes: np.ndarray, src_cost: np.ndarray, dst_nodes: np.ndarray,
                dst_cost: np.ndarray) -> tuple[float, np.ndarray]:
    """Cheapest route on a directed CSR graph from a virtual start to a virtual goal.

    The start reaches ``src_nodes[i]`` at ``src_cost[i]``; ``dst_nodes[j]`` reaches the goal at
    ``dst_cost[j]`` (both +inf = no link).  Dijkstra from the start, stopped once no queued
    node can improve the best goal total.  Returns (total cost, node route from the first
    roadmap node to the last), or (+inf, empty) when the goal is unreachable.
    """
    n = indptr.shape[0] - 1
    dist = np.full(n, np.inf)
    pred = np.full(n, -1, dtype=np.int64)
    closed = np.zeros(n, dtype=np.bool_)
    to_goal = np.full(n, np.inf)
    for j in range(dst_nodes.shape[0]):
        if dst_cost[j] < to_goal[dst_nodes[j]]:
            to_goal[dst_nodes[j]] = dst_cost[j]
    cap = indices.shape[0] + src_nodes.shape[0] + 1
    keys = np.empty(cap, dtype=np.float64)
    vals = np.empty(cap, dtype=np.int64)
    size = 0
    for i in range(src_nodes.shape[0]):
        s = src_nodes[i]
        if src_cost[i] < dist[s]:
            dist[s] = src_cost[i]
            size = _push(keys, vals, size, src_cost[i], s)
    best = np.inf
    best_node = -1
    while size > 0:
        if keys[0] >= best:
            break
        u = vals[0]
        size = _pop(keys, vals, size)
        if closed[u]:
            continue
        closed[u] = True
        du = dist[u]
        if du + to_goal[u] < best:
            best = du + to_goal[u]
            best_node = u
        for e in range(indptr[u], indptr[u + 1]):
            v = indices[e]
            nd = du + weights[e]
            if nd < dist[v]:
                dist[v] = nd
                pred[v] = u
                size = _push(keys, vals, size, nd, v)
    if best_node < 0:
        return np.inf, np.empty(0, dtype=np.int64)
    return best, pred_chain(pred, best_node)


# ----------------------------------------------------------------------------- RRT family


@njit(cache=True)
def _sample(free: np.ndarray, w: int, goal_r: int, goal_c: int, goal_bias: float
            ) -> tuple[int, int]:
    if np.random.random() < goal_bias:
        return goal_r, goal_c
    v = free[np.random.randint(0, free.shape[0])]
    return v // w, v % w


@njit(cache=True)
def _nearest(rr: np.ndarray, cc: np.ndarray, n: int, r: int, c: int) -> int:
    best = -1
    bd = np.inf
    for i in range(n):
        d = float((rr[i] - r) ** 2 + (cc[i] - c) ** 2)
        if d < bd:
            bd = d
            best = i
    return best


@njit(cache=True)
def _steer(r0: int, c0: int, r1: int, c1: int, step: float) -> tuple[int, int]:
    d = np.sqrt(float((r1 - r0) ** 2 + (c1 - c0) ** 2))
    if d <= step:
        return r1, c1
    f = step / d
    return int(round(r0 + (r1 - r0) * f)), int(round(c0 + (c1 - c0) * f))


@njit(cache=True)
def _advance(costs: np.ndarray, w: int, r0: int, c0: int, r1: int, c1: int, forward: bool
             ) -> tuple[int, int]:
    """The last cell of the Bresenham line (r0, c0) -> (r1, c1) reached before its first
    infeasible move (``forward``: moves along the line; else the reverse moves, for a tree
    travelled toward its root).  Returns (r0, c0) when the first move is infeasible."""
    dr = abs(r1 - r0)
    dc = abs(c1 - c0)
    sr = 1 if r1 > r0 else -1
    sc = 1 if c1 > c0 else -1
    err = dc - dr
    r = r0
    c = c0
    while r != r1 or c != c1:
        err, mr, mc, k = _line_step(err, dr, dc, sr, sc)
        if forward:
            v = costs[k, r * w + c]
        else:
            v = costs[(k + 4) % 8, (r + mr) * w + (c + mc)]
        if not v < np.inf:
            break
        r += mr
        c += mc
    return r, c


@njit(cache=True)
def _reach(costs: np.ndarray, w: int, r0: int, c0: int, qr: int, qc: int, step: float,
           forward: bool) -> tuple[int, int, float]:
    """Steer from (r0, c0) toward (qr, qc) by at most ``step`` cells, stopping before the
    first infeasible move; returns the new cell and the cost of the tree edge to it (drawn
    from its first end in the direction of travel), +inf when no progress is possible."""
    tr, tc = _steer(r0, c0, qr, qc, step)
    nr, nc = _advance(costs, w, r0, c0, tr, tc, forward)
    if nr == r0 and nc == c0:
        return nr, nc, np.inf
    if forward:
        return nr, nc, segment_cost(costs, w, r0, c0, nr, nc)
    return nr, nc, segment_cost(costs, w, nr, nc, r0, c0)


@njit(cache=True)
def _unlink(first: np.ndarray, nxt: np.ndarray, parent: int, child: int) -> None:
    if first[parent] == child:
        first[parent] = nxt[child]
        return
    x = first[parent]
    while x >= 0:
        if nxt[x] == child:
            nxt[x] = nxt[child]
            return
        x = nxt[x]


@njit(cache=True)
def _shift_subtree(first: np.ndarray, nxt: np.ndarray, cost: np.ndarray, root: int,
                   delta: float, stack: np.ndarray) -> None:
    """Add ``delta`` to the cost-to-come of every descendant of ``root`` (not root itself)."""
    top = 0
    x = first[root]
    while x >= 0:
        stack[top] = x
        top += 1
        x = nxt[x]
    while top > 0:
        top -= 1
        u = stack[top]
        cost[u] += delta
        x = first[u]
        while x >= 0:
            stack[top] = x
            top += 1
            x = nxt[x]


@njit(cache=True)
def rrt_star(costs: np.ndarray, w: int, free: np.ndarray, sr: int, sc: int, gr: int, gc: int,
             iterations: int, step: float, goal_bias: float, gamma: float, seed: int
             ) -> tuple[float, np.ndarray, int]:
    """RRT* on the raster: ``iterations`` samples from the cells ``free`` (flat ids) with goal
    bias, steering by up to ``step`` cells (stopped before the first infeasible move),
    choose-parent and rewiring within
    ``min(gamma * sqrt(ln n / n), 2 * step)`` cells; every edge is a segment scored on the
    directed costs (parent -> child).  Goal links are tried from every node within ``step``.

    Returns (best cost, waypoints (m, 2) start..goal, tree size); (+inf, empty, size) when no
    node links to the goal.  Deterministic for a seed.
    """
    np.random.seed(seed)
    cap = iterations + 2
    rr = np.empty(cap, dtype=np.int64)
    cc = np.empty(cap, dtype=np.int64)
    par = np.full(cap, -1, dtype=np.int64)
    cost = np.full(cap, np.inf)
    first = np.full(cap, -1, dtype=np.int64)
    nxt = np.full(cap, -1, dtype=np.int64)
    goal_link = np.full(cap, np.inf)
    stack = np.empty(cap, dtype=np.int64)
    near = np.empty(cap, dtype=np.int64)
    rr[0] = sr
    cc[0] = sc
    cost[0] = 0.0
    n = 1
    if (sr - gr) ** 2 + (sc - gc) ** 2 <= step * step:
        goal_link[0] = segment_cost(costs, w, sr, sc, gr, gc)
    for _ in range(iterations):
        qr, qc = _sample(free, w, gr, gc, goal_bias)
        i_near = _nearest(rr, cc, n, qr, qc)
        nr, nc, c_link = _reach(costs, w, rr[i_near], cc[i_near], qr, qc, step, True)
        if not c_link < np.inf:
            continue
        radius = min(gamma * np.sqrt(np.log(n + 1.0) / (n + 1.0)), 2.0 * step)
        rad2 = radius * radius
        k = 0
        for i in range(n):
            if float((rr[i] - nr) ** 2 + (cc[i] - nc) ** 2) <= rad2:
                near[k] = i
                k += 1
        best_p = i_near
        best_c = cost[i_near] + c_link
        for j in range(k):
            p = near[j]
            if p == i_near or cost[p] >= best_c:
                continue
            cl = segment_cost(costs, w, rr[p], cc[p], nr, nc)
            if cost[p] + cl < best_c:
                best_c = cost[p] + cl
                best_p = p
        v = n
        n += 1
        rr[v] = nr
        cc[v] = nc
        par[v] = best_p
        cost[v] = best_c
        nxt[v] = first[best_p]
        first[best_p] = v
        # rewire: reach neighbours more cheaply through the new node
        for j in range(k):
            x = near[j]
            if x == best_p:
                continue
            cl = segment_cost(costs, w, nr, nc, rr[x], cc[x])
            if best_c + cl < cost[x]:
                delta = best_c + cl - cost[x]
                _unlink(first, nxt, par[x], x)
                par[x] = v
                nxt[x] = first[v]
                first[v] = x
                cost[x] = best_c + cl
                _shift_subtree(first, nxt, cost, x, delta, stack)
        if (nr - gr) ** 2 + (nc - gc) ** 2 <= step * step:
            goal_link[v] = segment_cost(costs, w, nr, nc, gr, gc)
    best = np.inf
    last = -1
    for i in range(n):
        if goal_link[i] < np.inf and cost[i] + goal_link[i] < best:
            best = cost[i] + goal_link[i]
            last = i
    if last < 0:
        return np.inf, np.empty((0, 2), dtype=np.int64), n
    m = 1
    x = last
    while x >= 0:
        m += 1
        x = par[x]
    out = np.empty((m, 2), dtype=np.int64)
    out[m - 1, 0] = gr
    out[m - 1, 1] = gc
    x = last
    for i in range(m - 2, -1, -1):
        out[i, 0] = rr[x]
        out[i, 1] = cc[x]
        x = par[x]
    # a goal node inside the tree repeats the goal: drop the zero-length last leg
    if m >= 2 and out[m - 2, 0] == gr and out[m - 2, 1] == gc:
        return best, out[: m - 1], n
    return best, out, n


@njit(cache=True)
def _extend(costs: np.ndarray, w: int, rr: np.ndarray, cc: np.ndarray, par: np.ndarray,
            n: int, i: int, qr: int, qc: int, step: float, forward: bool) -> int:
    """One RRT extension of a tree from its node ``i`` toward (qr, qc), stopped before the
    first infeasible move: index of the new node (``n``), or -1 if no progress is possible.
    ``forward``: edges run parent -> child (start tree), else child -> parent (goal tree,
    travelled toward its root)."""
    nr, nc, c = _reach(costs, w, rr[i], cc[i], qr, qc, step, forward)
    if not c < np.inf:
        return -1
    rr[n] = nr
    cc[n] = nc
    par[n] = i
    return n


@njit(cache=True)
def _branch(rr: np.ndarray, cc: np.ndarray, par: np.ndarray, leaf: int) -> np.ndarray:
    m = 0
    x = leaf
    while x >= 0:
        m += 1
        x = par[x]
    out = np.empty((m, 2), dtype=np.int64)
    x = leaf
    for i in range(m):
        out[i, 0] = rr[x]
        out[i, 1] = cc[x]
        x = par[x]
    return out  # leaf first, root last


@njit(cache=True)
def rrt_connect(costs: np.ndarray, w: int, free: np.ndarray, sr: int, sc: int, gr: int,
                gc: int, iterations: int, step: float, goal_bias: float, seed: int
                ) -> tuple[np.ndarray, int]:
    """RRT-Connect: a start tree (edges parent -> child) and a goal tree (edges child ->
    parent, in the direction of travel) grown alternately; each iteration extends one tree
    toward a sample, then greedily connects the other tree to the new node.  Edges are
    segments scored on the directed costs.  Returns (waypoints start..goal, nodes in both
    trees), empty waypoints when the trees never met.  Deterministic for a seed.
    """
    np.random.seed(seed)
    cap = 2 * iterations + 2
    ar = np.empty(cap, dtype=np.int64)
    ac = np.empty(cap, dtype=np.int64)
    ap = np.full(cap, -1, dtype=np.int64)
    br = np.empty(cap, dtype=np.int64)
    bc = np.empty(cap, dtype=np.int64)
    bp = np.full(cap, -1, dtype=np.int64)
    ar[0] = sr
    ac[0] = sc
    br[0] = gr
    bc[0] = gc
    na = 1
    nb = 1
    start_side = True  # tree "a" is the start tree
    for _ in range(iterations):
        if start_side:
            qr, qc = _sample(free, w, gr, gc, goal_bias)
        else:
            qr, qc = _sample(free, w, sr, sc, goal_bias)
        v = _extend(costs, w, ar, ac, ap, na, _nearest(ar, ac, na, qr, qc), qr, qc, step,
                    start_side)
        if v >= 0:
            na += 1
            tr = ar[v]
            tc = ac[v]
            # connect: step the other tree toward the new node, each step from the last one,
            # until it arrives or is stopped
            last = _nearest(br, bc, nb, tr, tc)
            while nb < cap:
                u = _extend(costs, w, br, bc, bp, nb, last, tr, tc, step, not start_side)
                if u < 0:
                    break
                nb += 1
                last = u
                if br[u] == tr and bc[u] == tc:
                    a_branch = _branch(ar, ac, ap, v)
                    b_branch = _branch(br, bc, bp, u)
                    if start_side:
                        s_part = a_branch[::-1]
                        g_part = b_branch
                    else:
                        s_part = b_branch[::-1]
                        g_part = a_branch
                    # the meeting cell ends s_part and starts g_part: keep it once
                    out = np.empty((s_part.shape[0] + g_part.shape[0] - 1, 2), dtype=np.int64)
                    out[: s_part.shape[0]] = s_part
                    out[s_part.shape[0]:] = g_part[1:]
                    return out, na + nb
                if na + nb >= cap:
                    break
        # swap the roles of the trees
        ar, br = br, ar
        ac, bc = bc, ac
        ap, bp = bp, ap
        na, nb = nb, na
        start_side = not start_side
        if na >= cap - 1 or nb >= cap - 1:
            break
    return np.empty((0, 2), dtype=np.int64), na + nb


# ----------------------------------------------------------------------------- regions


@njit(cache=True)
def geodesic_voronoi(costs: np.ndarray, h: int, w: int, seeds: np.ndarray) -> np.ndarray:
    """int64 (H*W,) region label: the seed (index into ``seeds``, flat ids) nearest by
    travelled length over feasible moves (axial 1, diagonal sqrt 2); -1 if none reaches it."""
    n = h * w
    dist = np.full(n, np.inf)
    label = np.full(n, -1, dtype=np.int64)
    keys = np.empty(n + seeds.shape[0] + 16, dtype=np.float64)
    vals = np.empty(n + seeds.shape[0] + 16, dtype=np.int64)
    size = 0
    dr = np.array([-1, -1, 0, 1, 1, 1, 0, -1], dtype=np.int64)
    dc = np.array([0, 1, 1, 1, 0, -1, -1, -1], dtype=np.int64)
    for i in range(seeds.shape[0]):
        s = seeds[i]
        dist[s] = 0.0
        label[s] = i
        size = _push(keys, vals, size, 0.0, s)
    closed = np.zeros(n, dtype=np.bool_)
    while size > 0:
        u = vals[0]
        size = _pop(keys, vals, size)
        if closed[u]:
            continue
        closed[u] = True
        if size + 8 > keys.shape[0]:
            keys2 = np.empty(2 * keys.shape[0], dtype=np.float64)
            vals2 = np.empty(2 * keys.shape[0], dtype=np.int64)
            keys2[:size] = keys[:size]
            vals2[:size] = vals[:size]
            keys = keys2
            vals = vals2
        r = u // w
        c = u % w
        for k in range(8):
            rr = r + dr[k]
            cc = c + dc[k]
            if rr < 0 or rr >= h or cc < 0 or cc >= w:
                continue
            if not costs[k, u] < np.inf:
                continue
            v = rr * w + cc
            nd = dist[u] + (1.0 if (k % 2) == 0 else 1.4142135623730951)
            if nd < dist[v]:
                dist[v] = nd
                label[v] = label[u]
                size = _push(keys, vals, size, nd, v)
    return label


@njit(cache=True)
def region_pairs(costs: np.ndarray, h: int, w: int, label: np.ndarray) -> np.ndarray:
    """int64 keys ``a * n + b`` (with repeats) of region pairs joined by a feasible move
    from a cell of region ``a`` to one of region ``b`` (n = max label + 1)."""
    n = 0
    for i in range(label.shape[0]):
        if label[i] + 1 > n:
            n = label[i] + 1
    dr = np.array([-1, -1, 0, 1, 1, 1, 0, -1], dtype=np.int64)
    dc = np.array([0, 1, 1, 1, 0, -1, -1, -1], dtype=np.int64)
    out = np.empty(8 * h * w, dtype=np.int64)
    m = 0
    for u in range(h * w):
        a = label[u]
        if a < 0:
            continue
        r = u // w
        c = u % w
        for k in range(8):
            rr = r + dr[k]
            cc = c + dc[k]
            if rr < 0 or rr >= h or cc < 0 or cc >= w or not costs[k, u] < np.inf:
                continue
            b = label[rr * w + cc]
            if b >= 0 and b != a:
                out[m] = a * n + b
                m += 1
    return out[:m]
