"""Exact bidirectional ALT search, the two directions on two threads (numba, ``nogil``).

The forward search grows from the start over outgoing moves, the backward search from the
goal over incoming moves; both order their queues by the *average* landmark potential
``p(v) = (h_t(v) - h_s(v)) / 2`` (``h_t``: lower bound on ``d(v, goal)``, ``h_s``: on
``d(start, v)``), forward key ``g_f + p``, backward key ``g_b - p``.  ``mu`` is the cheapest
``g_f(v) + g_b(v)`` seen so far, i.e. the best start-goal path found.

Why the answer is exact although the quantized tables make ``p`` consistent only up to one
quantum: for any two cells ``x``, ``y`` the tables give ``p(x) - p(y) <= d(x, y) + slack`` with
``slack = m * mu + 2 (1 + m) (u D + Q)`` (``m`` the ALT safety margin, ``u`` the float
rounding of the distances the tables were built from, ``D`` their largest finite distance,
``Q`` the largest quantum of the tables; see :func:`_slack`), directly and not edge by edge.
The same holds when the cells are bounded by the landmarks of two table sets at once (the
as-built tables and a few landmarks on the current costs, each set built on these costs or on
pointwise lower ones): the largest of bounds each consistent up to its set's quantum is
consistent up to the larger quantum, so ``D`` and ``Q`` are the larger of the two sets'.
Both searches are label-correcting (a cell whose ``g`` improves is queued again), so while a
path ``P`` cheaper than ``mu`` exists, the forward side holds a queued cell ``x`` of ``P`` with
``g_f(x)`` at most its prefix along ``P`` and the backward side such a cell ``y``, with ``x``
before ``y`` on ``P`` (otherwise they met on ``P`` and ``mu`` would not exceed its cost).
Then ``key_f(x) + key_b(y) <= cost(P) + slack``.  So stopping once
``top_f + top_b >= mu + 2 * slack`` proves that no path is cheaper than ``mu``; one ``slack``
covers the rounding, the other lets each side read the other's queue top late (a published
top minus ``slack`` stays below every later key, by the same inequality).

Threads share only: ``mu`` of each side and the published queue tops (one writer each, on
separate cache lines; a stale read only delays stopping), a stop flag, and each side's
labels, read by the other when it labels a cell to detect meetings, and each side's marks of
the blocks of cells it has labelled in (one int32 per 16 x 16 block, small enough to stay in
cache).  A side marks the block, writes the label, fences, then reads the other side's mark
of that block and, if set, its label of the cell: of two sides labelling the same cell at
once at least one sees the other's mark and label (the store-buffer pattern: if one side
misses the other's mark, the other's load came after this side's stores were visible).  Most
labels are written far from the other side's search, where its arrays are not in cache; the
marks spare those reads.
Labels of cells not labelled in this query are +inf (reset from the touched lists after each
query), so nothing stale from an earlier query can be read, whatever order the two loads
happen in, and a +inf label is also how a side knows a cell is new to it (its bounds are then
computed and kept beside the label).  No cell is marked closed: a queue entry is stale when
its key is not the key of the cell's current label, and a cell whose label improves is queued
again (the searches are label-correcting).

Both sides read one cell-major layout, ``out_cm[u, k]`` the cost of the move from ``u`` in
direction ``k``: a forward expansion of ``u`` reads its own 32-byte row, a backward one reads
the move into ``u`` from each neighbour ``v`` in that neighbour's row (``out_cm[v, k]``, ``v =
u - d_k``), the rows whose labels it reads anyway.  A second, incoming layout would make the
backward side read one row too, but it costs 32 bytes per cell and must be refreshed wherever
costs change before the next search: on zion-fine, warm, the two ways answered alike (medians
14.2-19.2 ms one layout, 16.1-18.4 ms two, five interleaved runs), and after a medium rain
over half the map the first query spent about 180 ms of its 194 refreshing the incoming
layout (10 ms in all with one layout).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .cuts import cut_bounds
from .intrinsics import fence, prefetch
from .search import (_DC, _DR, _LOW32, ALT_MARGIN, BIG, QBLOCK, _base_h, _heap_pop, _heap_push,
                     _key, _key_value, entry_hi, entry_lo, qblock, qslot, trace_path)

#: Slots of the shared float64 array, one cache line (8 doubles) apart.
SH_MU_F = 0
SH_MU_B = 8
SH_TOP_F = 16
SH_TOP_B = 24
SH_DONE = 32  # set by a side that concluded, or by the caller to cancel
SH_RESULT = 40  # 1 once a side proved mu optimal (or exhausted its side: no cheaper path)
SH_LEN = 48

#: Iterations between reads of the other side's shared values.
SYNC_EVERY = 32

#: Relative rounding of the distances the tables were built from (the float64 Dijkstra's own
#: error), with room; the quantum of the tables is added on top (:func:`_slack`).
TABLE_ROUND = 2.0**-23



@njit(cache=True, inline="always")
def _bounds_clamped(v, w, sr, sc, tr, tc, per_move, per_cell, sets, rows):
    """The bounds of :func:`_bounds` on entries clamped to ``BIG`` (``rows`` are the
    endpoints' rows, already clamped), over the active landmarks of every table set; with
    every operand finite no NaN can occur.  Inlined into the search loop: as a call (with
    fast-math flags, for a vectorised loop over all landmarks) it cost 13-17 % of the search's
    time over a few active landmarks, passing eight arrays per call (zion-fine, 21 pairs,
    interleaved runs, best of 5)."""
    vr = v // w
    vc = v % w
    ht = _base_h(vr, vc, tr, tc, per_move, per_cell)
    hs = _base_h(vr, vc, sr, sc, per_move, per_cell)
    lo = 1.0 - ALT_MARGIN
    hi = 1.0 + ALT_MARGIN
    b = qblock(vr, vc, w)
    slot = qslot(vr, vc)
    fs, rs, ft, rt = rows
    for j in range(len(sets)):  # a tuple's length is known when compiling: unrolled
        fwd, rev, quant, act = sets[j]
        for i in range(act.shape[0]):
            l = act[i]
            qf = fwd[b, l, slot]
            qr = rev[b, l, slot]
            f_lo = min(entry_lo(qf, quant, 0, b, l), BIG)
            f_hi = min(entry_hi(qf, quant, 0, b, l), BIG)
            r_lo = min(entry_lo(qr, quant, 1, b, l), BIG)
            r_hi = min(entry_hi(qr, quant, 1, b, l), BIG)
            ht = max(ht, ft[j, l] * lo - f_hi * hi)  # d(L,t) - d(L,v)
            ht = max(ht, r_lo * lo - rt[j, l] * hi)  # d(v,L) - d(t,L)
            hs = max(hs, f_lo * lo - fs[j, l] * hi)  # d(L,v) - d(L,s)
            hs = max(hs, rs[j, l] * lo - r_hi * hi)  # d(s,L) - d(v,L)
    return ht, hs


@njit(cache=True, inline="always")
def _bounds(v, w, sr, sc, tr, tc, per_move, per_cell, sets, rows, cut):
    """(lower bound on d(v, t), lower bound on d(s, v)): the octile bound and the bounds of
    the active landmarks of each table set (``sets``, a tuple of ``(fwd, rev, quant, act)``:
    one set, or the as-built tables and a few landmarks on the current costs; ``rows`` their
    endpoints' rows, :func:`_endpoint_rows`), +inf when the tables prove the pair
    unreachable.  ``fs`` and ``rt`` are the endpoints' rows as upper ends, ``rs`` and ``ft``
    as lower ends (each bound adds a lower end and subtracts an upper one).

    Clamping +inf entries to ``BIG`` keeps every case right: a reachable entry against a
    clamped one gives about ``+BIG`` exactly when the infinite bound is sound (e.g. L reaches
    v but not t, so v cannot reach t) and a large negative number (no bound) otherwise; two
    clamped entries give ``-2 m BIG`` < 0 (no bound), where IEEE arithmetic gave NaN.

    ``cut`` is None or ``(cut_i, seg, ct, cs, scratch)`` (:mod:`planner.kernels.cuts`): a
    cell across the cut from an endpoint is bounded through the cut too, with the active
    landmarks of the first set."""
    ht, hs = _bounds_clamped(v, w, sr, sc, tr, tc, per_move, per_cell, sets, rows)
    if cut is not None:  # None compiles to the search without cuts, not a branch per cell
        cut_i, seg, ct, cs, scratch = cut
        fwd, rev, quant, act = sets[0]
        ht, hs = cut_bounds(v, v // w, v % w, w, ht, hs, per_move, per_cell, cut_i, seg, ct,
                            cs, fwd, rev, quant, act, scratch)
    if ht >= 0.5 * BIG:
        ht = np.inf
    if hs >= 0.5 * BIG:
        hs = np.inf
    return ht, hs


@njit(cache=True, inline="always")
def _row(table, v, w, quant, d, upper):
    """A table row (direction ``d``) as float64 distances (lower or ``upper`` ends), +inf
    clamped to ``BIG``."""
    out = np.empty(table.shape[1], dtype=np.float64)
    b = qblock(v // w, v % w, w)
    slot = qslot(v // w, v % w)
    for l in range(out.shape[0]):
        q = table[b, l, slot]
        x = entry_hi(q, quant, d, b, l) if upper else entry_lo(q, quant, d, b, l)
        out[l] = min(x, BIG)
    return out


@njit(cache=True, inline="always")
def _slack(mu, dmax, quantum):
    """Bound on ``p(x) - p(y) - d(x, y)`` for cells of any path cheaper than ``mu``, with room
    for the float64 arithmetic of labels and keys."""
    return (ALT_MARGIN * mu + 2.0 * (1.0 + ALT_MARGIN) * (TABLE_ROUND * dmax + quantum)
            + 1e-9 * mu + 1e-12)


@njit(cache=True, inline="always")
def _endpoint_rows(sets, w, s, t):
    """The start's and the goal's rows of every table set, clamped: ``(fs, rs, ft, rt)``,
    each ``(sets, widest set)`` float64; ``fs``, ``rt`` as upper ends, ``rs``, ``ft`` as lower
    ends."""
    n_l = 0
    for j in range(len(sets)):
        n_l = max(n_l, sets[j][0].shape[1])
    fs = np.zeros((len(sets), n_l))
    rs = np.zeros((len(sets), n_l))
    ft = np.zeros((len(sets), n_l))
    rt = np.zeros((len(sets), n_l))
    for j in range(len(sets)):
        fwd, rev, quant, act = sets[j]
        fs[j, : fwd.shape[1]] = _row(fwd, s, w, quant, 0, True)
        rs[j, : fwd.shape[1]] = _row(rev, s, w, quant, 1, False)
        ft[j, : fwd.shape[1]] = _row(fwd, t, w, quant, 0, False)
        rt[j, : fwd.shape[1]] = _row(rev, t, w, quant, 1, True)
    return fs, rs, ft, rt


@njit(cache=True, inline="always")
def _side_potential(side, ht, hs):
    """The key offset of a cell for one side: ``p`` forward, ``-p`` backward, with
    ``p = (ht - hs) / 2``; +inf when a bound proves the cell off every start-goal path."""
    if not (ht < np.inf and hs < np.inf):
        return np.inf
    return 0.5 * (ht - hs) if side == 0 else 0.5 * (hs - ht)


@njit(cache=True)
def bounds_at(cells, s, t, w, params, sets):
    """The search's landmark bounds ``(h_t, h_s)`` at ``cells`` (no cut), +inf where the
    tables prove a cell off every start-goal path."""
    rows = _endpoint_rows(sets, w, s, t)
    ht = np.empty(cells.shape[0])
    hs = np.empty(cells.shape[0])
    for j in range(cells.shape[0]):
        ht[j], hs[j] = _bounds(cells[j], w, s // w, s % w, t // w, t % w, params[0], params[1],
                               sets, rows, None)
    return ht, hs


@njit(cache=True)
def bidir_init(side, src, s, t, w, params, sets, cut, gp, parent, heap, sh, gen, blocks):
    """Queue ``src`` (``s`` forward, ``t`` backward) for one side; False when the tables prove
    the other endpoint unreachable from it.  ``sets`` as for :func:`_bounds`.  Returns
    ``(heap, reachable)``."""
    buf32 = np.zeros(1, dtype=np.float32)
    bits = buf32.view(np.uint32)
    rows = _endpoint_rows(sets, w, s, t)
    ht, hs = _bounds(src, w, s // w, s % w, t // w, t % w, params[0], params[1], sets, rows,
                     cut)
    q = _side_potential(side, ht, hs)
    blocks[qblock(src // w, src % w, w)] = gen
    gp[2 * src] = 0.0
    gp[2 * src + 1] = q
    parent[src] = -1
    reachable = q < np.inf
    k = q if (reachable and q > 0.0) else 0.0
    heap = _heap_push(heap, 0, _key(k, src, buf32, bits))
    sh[SH_TOP_F + 8 * side] = _key_value(heap[0], buf32, bits)
    return heap, reachable


@njit(cache=True, nogil=True)
def bidir_run(side, cm, h, w, s, t, params, sets, cut, gp, parent, other_gp, heap, touched,
              sh, meet, gen, max_exp, blocks, other_blocks):
    """Run one side until the pair is decided, the other side decided it, or ``max_exp``
    expansions.  ``params = [per_move, per_cell, largest finite table distance, largest
    table quantum]`` (over every table set); cells are bounded with the active landmarks of
    ``sets`` (see :func:`_bounds`; both sides the same: see
    :func:`planner.kernels.search.active_landmarks`).  ``blocks[b] == gen`` marks the quantization blocks in
    which this side has labelled a cell in this query (``other_blocks`` the other side's):
    a meeting is looked for only in a block both sides have entered, so the other side's
    labels are read only where they can be set.
    Returns ``(heap, touched, n_touched, expansions)``; ``meet[side]`` is the cell where this
    side's best ``mu`` (``sh[SH_MU_F + 8 * side]``) was found."""
    buf32 = np.zeros(1, dtype=np.float32)
    bits = buf32.view(np.uint32)
    rows = _endpoint_rows(sets, w, s, t)
    sr = s // w
    sc = s % w
    tr = t // w
    tc = t % w
    per_move = params[0]
    per_cell = params[1]
    dmax = params[2]
    quantum = params[3]
    sgn = 1 if side == 0 else -1
    size = 1
    touched[0] = s if side == 0 else t
    n_touched = 1
    mu_own = np.inf
    other_top = 0.0
    limit = np.inf  # own top at or above this decides the pair
    tick = 0
    exp = 0
    upd = np.empty(8, dtype=np.int64)
    upd_b = np.empty(8, dtype=np.int64)
    nbw = (w + QBLOCK - 1) // QBLOCK
    last = h * w - 1
    while True:
        if size == 0:  # this side is exhausted: mu is the optimum (+inf: no path)
            sh[SH_RESULT] = 1.0
            sh[SH_DONE] = 1.0
            break
        top = _key_value(heap[0], buf32, bits)
        if tick == 0:
            if sh[SH_DONE] != 0.0:
                break
            if exp >= max_exp:
                sh[SH_DONE] = 1.0
                break
            sh[SH_TOP_F + 8 * side] = top
            other_top = sh[SH_TOP_B - 8 * side]
            mu = min(sh[SH_MU_F], sh[SH_MU_B], mu_own)
            limit = mu + 2.0 * _slack(mu, dmax, quantum) - other_top
            tick = SYNC_EVERY
        tick -= 1
        if top >= limit:
            sh[SH_RESULT] = 1.0
            sh[SH_DONE] = 1.0
            break
        # kept written out (not search._pop_cell): shared 1.16x in 1 of 4 gardiner runs
        # (bench_kernel_variants.py), zion A/B p95 0.88 written-out/shared, within noise
        key = _heap_pop(heap, size)
        size -= 1
        u = np.int64(key & _LOW32)
        if size > 0:  # the next cell to expand, most likely: fetch its row and neighbours
            nx = np.int64(heap[0] & _LOW32)
            up = max(nx - w - 1, 0)
            dn = min(nx + w - 1, last)
            prefetch(cm, nx)
            if side == 1:
                prefetch(cm, up)
                prefetch(cm, dn)
            prefetch(gp, 2 * up)
            prefetch(gp, 2 * dn)
            # no table lines: a line holds one landmark's entries for 32 neighbouring
            # cells, which the cells labelled just before share (not measured alone)
        ku = gp[2 * u] + gp[2 * u + 1]
        if _key(ku if ku > 0.0 else 0.0, u, buf32, bits) != key:
            continue  # queued again since with a lower key: this entry is stale
        exp += 1
        gu = gp[2 * u]
        ur = u // w
        uc = u % w
        n_up = 0
        for k in range(8):
            vr = ur + sgn * _DR[k]
            vc = uc + sgn * _DC[k]
            if vr < 0 or vr >= h or vc < 0 or vc >= w:
                continue
            v = vr * w + vc
            c = cm[u, k] if side == 0 else cm[v, k]  # backward: the move v -> u
            if not (c < np.inf):
                continue
            gv = gu + np.float64(c)
            gold = gp[2 * v]
            if gold == np.inf:  # not labelled in this query: bound it
                ht, hs = _bounds(v, w, sr, sc, tr, tc, per_move, per_cell, sets, rows,
                                 cut)
                q = _side_potential(side, ht, hs)
                gp[2 * v + 1] = q
                if q == np.inf:
                    continue  # off every start-goal path (bounded again if reached again)
                if n_touched >= touched.shape[0]:
                    bigger = np.empty(2 * touched.shape[0], dtype=np.int64)
                    bigger[:n_touched] = touched[:n_touched]
                    touched = bigger
                touched[n_touched] = v
                n_touched += 1
            elif gv >= gold:
                continue
            else:
                q = gp[2 * v + 1]
            bv = (vr // QBLOCK) * nbw + vc // QBLOCK
            if blocks[bv] != gen:
                blocks[bv] = gen  # before the label: see the meeting check below
            gp[2 * v] = gv
            parent[v] = k
            kv = gv + q
            if not kv > 0.0:
                kv = 0.0  # only by float noise: keys are >= g / 2 >= 0 (the pop's check
                # recomputes the key the same way)
            heap = _heap_push(heap, size, _key(kv, v, buf32, bits))
            size += 1
            upd[n_up] = v
            upd_b[n_up] = bv
            n_up += 1
        if n_up > 0:
            fence()
            for i in range(n_up):
                if other_blocks[upd_b[i]] != gen:
                    continue  # the other side has labelled nothing in this block
                v = upd[i]
                go = other_gp[2 * v]  # +inf where the other side has not labelled v
                if go < np.inf:
                    cand = gp[2 * v] + go
                    if cand < mu_own:
                        mu_own = cand
                        meet[side] = v
                        sh[SH_MU_F + 8 * side] = cand
                        lim = cand + 2.0 * _slack(cand, dmax, quantum) - other_top
                        if lim < limit:
                            limit = lim
    return heap, touched, n_touched, exp


@njit(cache=True)
def bidir_reset(gp, touched, n):
    """Back to +inf labels for the cells a query touched."""
    for i in range(n):
        gp[2 * touched[i]] = np.inf


@njit(cache=True)
def bidir_trace(meet, w, parent_f, parent_b):
    """Flat cells start..meet..goal: the forward parents back to the start, then the backward
    ones on to the goal (a backward parent ``k`` means the path goes on by move ``k``)."""
    head = trace_path(meet, w, parent_f)
    m = 0
    v = meet
    while parent_b[v] >= 0:
        v = v + (_DR[parent_b[v]] * w + _DC[parent_b[v]])
        m += 1
    out = np.empty(head.shape[0] + m, dtype=np.int64)
    out[: head.shape[0]] = head
    v = meet
    for i in range(head.shape[0], head.shape[0] + m):
        v = v + (_DR[parent_b[v]] * w + _DC[parent_b[v]])
        out[i] = v
    return out


#: Below this many cells a layout is filled on one thread (and a small grid's process never
#: starts numba's thread pool, which a process that forks later must not have started).
PARALLEL_FILL_CELLS = 1 << 20


def fill_outgoing(costs, h, w, out_cm):
    """``out_cm[u, k] = costs[k, u]`` for every cell (``costs`` ``(8, H*W)``): the
    cell-major layout :func:`bidir_run` reads.  Large grids use both cores."""
    big = h * w >= PARALLEL_FILL_CELLS
    (_fill_out_parallel if big else _fill_out_serial)(costs, h, w, out_cm)


def fill_incoming(out_cm, h, w, r0, r1, c0, c1, in_cm, parallel=True):
    """Write ``in_cm`` from ``out_cm`` for the cells of rows ``r0:r1`` and columns ``c0:c1``
    and the one-cell ring around them (their incoming moves start inside the box).  A large
    box uses both cores unless ``parallel`` is False: in a forked child, where numba's OpenMP
    thread pool cannot run, or on a background thread beside searches that use it.  Moves
    that would start off the grid get +inf (a one-to-all search toward a cell reads them
    without checking the grid's edge)."""
    big = parallel and (r1 - r0) * (c1 - c0) >= PARALLEL_FILL_CELLS
    (_fill_in_parallel if big else _fill_in_serial)(out_cm, h, w, r0, r1, c0, c1, in_cm)


@njit(cache=True, inline="always")
def _fill_in_row(out_cm, h, w, r, c0, c1, in_cm):
    base = r * w
    for k in range(8):
        ur = r - _DR[k]
        dc = _DC[k]
        for c in range(max(c0 - 1, 0), min(c1 + 1, w)):
            uc = c - dc
            if ur < 0 or ur >= h or uc < 0 or uc >= w:
                in_cm[base + c, k] = np.inf
            else:
                in_cm[base + c, k] = out_cm[ur * w + uc, k]


@njit(cache=True, inline="always")
def _fill_out_row(costs, w, r, out_cm):
    base = r * w
    for k in range(8):
        for c in range(w):
            out_cm[base + c, k] = costs[k, base + c]


@njit(cache=True, nogil=True, parallel=True)
def _fill_out_parallel(costs, h, w, out_cm):
    for r in prange(h):
        _fill_out_row(costs, w, r, out_cm)


@njit(cache=True, nogil=True)
def _fill_out_serial(costs, h, w, out_cm):
    for r in range(h):
        _fill_out_row(costs, w, r, out_cm)


@njit(cache=True, nogil=True, parallel=True)
def _fill_in_parallel(out_cm, h, w, r0, r1, c0, c1, in_cm):
    for r in prange(max(r0 - 1, 0), min(r1 + 1, h)):
        _fill_in_row(out_cm, h, w, r, c0, c1, in_cm)


@njit(cache=True, nogil=True)
def _fill_in_serial(out_cm, h, w, r0, r1, c0, c1, in_cm):
    for r in range(max(r0 - 1, 0), min(r1 + 1, h)):
        _fill_in_row(out_cm, h, w, r, c0, c1, in_cm)
