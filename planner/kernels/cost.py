"""Compiled traversal-cost inference: the 5 -> 10 -> 48 -> 3 tanh MLP over directed moves.

Typed arrays in, float32 out; no torch.  The caller (``agents.costmodel``) packs the weights
and the agent's constants:

- ``w1`` (10, 5) float32: first-layer weights on the normalised features; ``pre1`` (2, 10)
  float32: first-layer bias with the constant features (target speed, distance) folded in,
  row 0 for axial moves, row 1 for diagonal moves
- ``w2t`` (10, 48), ``b2`` (48,), ``w3`` (3, 48), ``b3`` (3,) float32
- ``xn`` (2, 3) float64: per varying feature (grade, roughness, friction) ``[lo, hi]`` of the
  training box; features are clipped to it and mapped to [-1, 1]
- ``yn`` (2, 3) float64: head de-standardisation ``[mean, std]`` of the log targets
- ``phys`` float64 vector, indices ``P_*`` below; ``base_mu`` (9,) float64 base friction by
  class code; ``allowed`` (9,) uint8 per class code

Cost of a move (r, c) -> (r + dr, c + dc): +inf when it leaves the map, when either cell is
invalid, the destination is blocked or of a class the agent may not enter, the signed grade
exceeds the agent's limit, or the traction rule fails (required over available traction > 1).
Otherwise ``w = W_COST cost + W_RISK risk + W_TIME time_s + W_STEP``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from hophy_store.grid import DIR_DC as DC
from hophy_store.grid import DIR_DR as DR

# phys vector layout
P_MAX_GRADE, P_CELL, P_ROLL, P_TRACT, P_ROUGH_REF = 0, 1, 2, 3, 4
P_CRR_MIN, P_CRR_SOFT, P_MU_FIRM, P_CRR_ROUGH = 5, 6, 7, 8
P_SPEED, P_W_COST, P_W_RISK, P_W_TIME, P_W_STEP, P_L0 = 9, 10, 11, 12, 13, 14
N_PHYS = 15

#: tanh(x) = x P(x^2) / Q(x^2): the Lambert continued fraction truncated at depth 10,
#: |error| <= 5.1e-7 on |x| <= TANH_CLAMP and 1 - tanh(TANH_CLAMP) beyond.
TANH_CLAMP = 7.6
_TP = np.array([13749310575.0, 1964187225.0, 64324260.0, 675675.0, 2145.0, 1.0]) / 13749310575.0
_TQ = np.array([13749310575.0, 6547290750.0, 413513100.0, 7567560.0, 45045.0, 66.0]) / 13749310575.0
# float32 constants keep the approximation in single precision (and vectorisable).
P0, P1, P2, P3, P4, P5 = (np.float32(v) for v in _TP)
Q0, Q1, Q2, Q3, Q4, Q5 = (np.float32(v) for v in _TQ)
_CLAMP32 = np.float32(TANH_CLAMP)

# Keep IEEE inf/nan semantics (inf marks infeasible moves); allow the rest.
_FM = {"nsz", "arcp", "contract", "afn", "reassoc"}


@njit(cache=True, fastmath=_FM, error_model="numpy", inline="always")
def tanh_rational(x: float) -> float:
    """tanh by a rational approximation (see ``TANH_CLAMP``); float32 in, float32 out."""
    x = min(max(x, -_CLAMP32), _CLAMP32)
    y = x * x
    p = P0 + y * (P1 + y * (P2 + y * (P3 + y * (P4 + y * P5))))
    q = Q0 + y * (Q1 + y * (Q2 + y * (Q3 + y * (Q4 + y * Q5))))
    return x * p / q


@njit(cache=True)
def tanh_rational_array(x: np.ndarray) -> np.ndarray:
    """Vector form of :func:`tanh_rational` (float64), for tests."""
    out = np.empty_like(x)
    for i in range(x.size):
        out.flat[i] = tanh_rational(x.flat[i])
    return out


@njit(cache=True, fastmath=_FM, error_model="numpy", inline="always")
def _norm(x: float, lo: float, hi: float) -> float:
    x = min(max(x, lo), hi)
    return 2.0 * (x - lo) / (hi - lo) - 1.0


#: Moves run through the MLP in batches of this many (keeps the hidden layer in L1/L2 cache).
CHUNK = 512


@njit(cache=True, fastmath=_FM, error_model="numpy", inline="always")
def _features(src, dst, diag, elev, lc, rough, valid, fric, blocked, phys, base_mu, allowed):
    """Feasibility and raw features of the move ``src -> dst`` (flat cells).

    Returns ``(ok, tan, roughness_m, friction)``; ``ok`` False means +inf.
    """
    if not valid[src] or not valid[dst] or blocked[dst] or allowed[lc[dst]] == 0:
        return False, 0.0, 0.0, 0.0
    dist = phys[P_CELL] * (1.4142135623730951 if diag else 1.0)
    tan = (np.float64(elev[dst]) - np.float64(elev[src])) / dist
    if abs(100.0 * tan) > phys[P_MAX_GRADE]:
        return False, 0.0, 0.0, 0.0
    r_m = 0.5 * (np.float64(rough[src]) + np.float64(rough[dst]))
    mu = 0.5 * (base_mu[lc[src]] * fric[src] + base_mu[lc[dst]] * fric[dst])
    # traction rule (agents.teacher): |tan + crr| <= mu * traction_factor
    rho = r_m / phys[P_ROUGH_REF]
    soft = max(0.0, phys[P_MU_FIRM] - mu)
    crr = phys[P_ROLL] * (phys[P_CRR_MIN] + phys[P_CRR_SOFT] * soft * soft)
    crr += phys[P_CRR_ROUGH] * rho / (1.0 + rho)
    if not (abs(tan + crr) <= mu * phys[P_TRACT]):
        return False, 0.0, 0.0, 0.0
    return True, tan, r_m, mu


@njit(cache=True, fastmath=_FM, error_model="numpy", inline="always")
def _store(j, diag, tan, r_m, mu, xn, fg, fr, fm, fd, ft):
    fg[j] = np.float32(_norm(100.0 * tan, xn[0, 0], xn[1, 0]))
    fr[j] = np.float32(_norm(r_m, xn[0, 1], xn[1, 1]))
    fm[j] = np.float32(_norm(mu, xn[0, 2], xn[1, 2]))
    fd[j] = np.float32(diag)
    ft[j] = tan


@njit(cache=True, fastmath=_FM, error_model="numpy")
def _mlp_batch(fg, fr, fm, fd, n, w1, pre1, w2t, b2, w3, b3, h1, tmp, y):
    """Head outputs ``y[0:3, :n]`` (standardised log targets) for ``n`` normalised moves.

    Every inner loop runs over moves, so it vectorises."""
    n1 = w1.shape[0]
    n2 = b2.shape[0]
    for i in range(n1):
        a0 = pre1[0, i]
        da = pre1[1, i] - pre1[0, i]
        wg = w1[i, 0]
        wr = w1[i, 1]
        wm = w1[i, 2]
        for s in range(n):
            h1[i, s] = tanh_rational(a0 + da * fd[s] + wg * fg[s] + wr * fr[s] + wm * fm[s])
    for s in range(n):
        y[0, s] = b3[0]
        y[1, s] = b3[1]
        y[2, s] = b3[2]
    for j in range(n2):
        bj = b2[j]
        for s in range(n):
            tmp[s] = bj
        for i in range(n1):
            wji = w2t[i, j]
            for s in range(n):
                tmp[s] += wji * h1[i, s]
        c0 = w3[0, j]
        c1 = w3[1, j]
        c2 = w3[2, j]
        for s in range(n):
            t = tanh_rational(tmp[s])
            y[0, s] += c0 * t
            y[1, s] += c1 * t
            y[2, s] += c2 * t


_LOG2E = 1.4426950408889634
_LN2_HI = 0.6931471803691238  # ln 2 split in two for an exact k * ln 2
_LN2_LO = 1.9082149292705877e-10
#: 2^k for k = -60..60 (exp arguments here stay far inside that range; they are clamped).
_POW2 = np.array([2.0**k for k in range(-60, 61)])
_INV_FACT = np.array([1.0 / math.factorial(i) for i in range(11)])
F2, F3, F4, F5, F6, F7, F8, F9, F10 = (float(v) for v in _INV_FACT[2:])


@njit(cache=True, fastmath=_FM, error_model="numpy", inline="always")
def exp_poly(x: float) -> float:
    """exp(x) for |x| <= 41, relative error < 1e-12: ``2^k e^r``, |r| <= ln2 / 2, Taylor to
    degree 10 (a branch-free form that vectorises, unlike the libm call)."""
    x = min(max(x, -41.0), 41.0)
    k = math.floor(x * _LOG2E + 0.5)
    r = (x - k * _LN2_HI) - k * _LN2_LO
    p = 1.0 + r * (1.0 + r * (F2 + r * (F3 + r * (F4 + r * (F5 + r * (F6 + r * (F7 + r * (F8 + r * (F9 + r * F10)))))))))
    return p * _POW2[np.int64(k) + 60]


@njit(cache=True, fastmath=_FM, error_model="numpy", inline="always")
def _terms(y0, y1, y2, diag, tan, phys, yn):
    """(w, cost, risk, time_s) of one move from its head outputs."""
    dist = phys[P_CELL] * (1.4142135623730951 + (1.0 - 1.4142135623730951) * (1.0 - diag))
    per = dist / phys[P_L0]
    cost = exp_poly(np.float64(y0) * yn[1, 0] + yn[0, 0]) * per
    risk = exp_poly(np.float64(y1) * yn[1, 1] + yn[0, 1]) * per
    ratio = min(exp_poly(np.float64(y2) * yn[1, 2] + yn[0, 2]), 1.0)
    time_s = dist * math.sqrt(1.0 + tan * tan) / (ratio * phys[P_SPEED])
    w = phys[P_W_COST] * cost + phys[P_W_RISK] * risk + phys[P_W_TIME] * time_s + phys[P_W_STEP]
    return w, cost, risk, time_s


@njit(cache=True, inline="always")
def _mlp_scratch(n_hidden):
    """The buffers of ``CHUNK`` moves the MLP kernels fill and evaluate: the four features
    (``fg, fr, fm, fd``), the tangent (``ft``), each move's output slot, the hidden layer,
    a scratch row and the three head outputs."""
    return (np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32),
            np.empty(CHUNK, np.float32), np.empty(CHUNK, np.float32),
            np.empty(CHUNK, np.float64), np.empty(CHUNK, np.int64),
            np.empty((n_hidden, CHUNK), np.float32), np.empty(CHUNK, np.float32),
            np.empty((3, CHUNK), np.float32))


@njit(cache=True, fastmath=_FM, error_model="numpy")
def _flush(n, slots, out, fg, fr, fm, fd, ft, w1, pre1, w2t, b2, w3, b3, yn, phys, h1, tmp, y):
    """Run the MLP on the ``n`` buffered moves and write their objective to ``out[slots]``."""
    _mlp_batch(fg, fr, fm, fd, n, w1, pre1, w2t, b2, w3, b3, h1, tmp, y)
    for s in range(n):  # vectorised: the head outputs become w in place (row 0)
        w, _, _, _ = _terms(y[0, s], y[1, s], y[2, s], np.float64(fd[s]), ft[s], phys, yn)
        y[0, s] = np.float32(w)
    for s in range(n):
        out[slots[s]] = y[0, s]


@njit(cache=True, fastmath=_FM, error_model="numpy", inline="always")
def _queue_move(n, slot, src, r, c, k, height, width, elev, lc, rough, valid, fric, blocked,
                phys, base_mu, allowed, xn, out, slots, fg, fr, fm, fd, ft):
    """Buffer the move from ``src`` = (r, c) in direction ``k`` as entry ``n`` for the MLP, to
    be written to ``out[slot]``; a move that leaves the grid or is infeasible gets +inf there
    at once.  Returns the new number of buffered moves."""
    nr = r + DR[k]
    nc = c + DC[k]
    if nr < 0 or nr >= height or nc < 0 or nc >= width:
        out[slot] = np.inf
        return n
    diag = k & 1
    ok, tan, r_m, mu = _features(src, nr * width + nc, diag, elev, lc, rough, valid, fric,
                                 blocked, phys, base_mu, allowed)
    if not ok:
        out[slot] = np.inf
        return n
    _store(n, diag, tan, r_m, mu, xn, fg, fr, fm, fd, ft)
    slots[n] = slot
    return n + 1


@njit(cache=True, parallel=True, fastmath=_FM, error_model="numpy")
def window_costs(
    r0, r1, c0, c1, width, elev, lc, rough, valid, fric, blocked,
    phys, base_mu, allowed, w1, pre1, w2t, b2, w3, b3, xn, yn,
):
    """Costs (8, r1 - r0, c1 - c0) float32 of leaving each window cell (flat layers)."""
    height = elev.shape[0] // width
    wh = r1 - r0
    ww = c1 - c0
    out = np.empty((8, wh, ww), dtype=np.float32)
    flat = out.reshape(8 * wh * ww)
    for rr in prange(wh):
        fg, fr, fm, fd, ft, slots, h1, tmp, y = _mlp_scratch(w1.shape[0])
        r = r0 + rr
        n = 0
        for cc in range(ww):
            c = c0 + cc
            src = r * width + c
            for k in range(8):
                n = _queue_move(n, (k * wh + rr) * ww + cc, src, r, c, k, height, width, elev, lc,
                                rough, valid, fric, blocked, phys, base_mu, allowed, xn, flat,
                                slots, fg, fr, fm, fd, ft)
                if n == CHUNK:
                    _flush(n, slots, flat, fg, fr, fm, fd, ft, w1, pre1, w2t, b2, w3, b3, yn, phys, h1, tmp, y)
                    n = 0
        if n > 0:
            _flush(n, slots, flat, fg, fr, fm, fd, ft, w1, pre1, w2t, b2, w3, b3, yn, phys, h1, tmp, y)
    return out


@njit(cache=True, parallel=True, fastmath=_FM, error_model="numpy")
def cell_costs(
    cells, width, elev, lc, rough, valid, fric, blocked,
    phys, base_mu, allowed, w1, pre1, w2t, b2, w3, b3, xn, yn,
):
    """Costs (8, n) float32 of leaving each flat cell index in ``cells``."""
    height = elev.shape[0] // width
    n_cells = cells.shape[0]
    out = np.empty((8, n_cells), dtype=np.float32)
    flat = out.reshape(8 * n_cells)
    per_block = CHUNK // 8
    n_blocks = (n_cells + per_block - 1) // per_block
    for b in prange(n_blocks):
        fg, fr, fm, fd, ft, slots, h1, tmp, y = _mlp_scratch(w1.shape[0])
        n = 0
        for i in range(b * per_block, min((b + 1) * per_block, n_cells)):
            src = cells[i]
            r = src // width
            c = src - r * width
            for k in range(8):
                n = _queue_move(n, k * n_cells + i, src, r, c, k, height, width, elev, lc, rough,
                                valid, fric, blocked, phys, base_mu, allowed, xn, flat, slots,
                                fg, fr, fm, fd, ft)
        if n > 0:
            _flush(n, slots, flat, fg, fr, fm, fd, ft, w1, pre1, w2t, b2, w3, b3, yn, phys, h1, tmp, y)
    return out


@njit(cache=True, parallel=True, fastmath=_FM, error_model="numpy")
def move_costs(
    cells, dirs, width, elev, lc, rough, valid, fric, blocked,
    phys, base_mu, allowed, w1, pre1, w2t, b2, w3, b3, xn, yn,
):
    """Costs (n,) float32 of the move from flat cell ``cells[i]`` in direction ``dirs[i]``:
    the numbers :func:`cell_costs` gives those moves, for callers that need a few moves of
    each cell (the moves across the edge of an area of rain).  Returns ``(costs, faults)``,
    ``faults`` what :func:`move_faults` counts on the moves' two cells, counted as they are
    read (the caller raises on any)."""
    height = elev.shape[0] // width
    n_moves = cells.shape[0]
    out = np.empty(n_moves, dtype=np.float32)
    n_blocks = (n_moves + CHUNK - 1) // CHUNK
    bad = np.zeros((n_blocks, 4), dtype=np.int64)
    for b in prange(n_blocks):
        fg, fr, fm, fd, ft, slots, h1, tmp, y = _mlp_scratch(w1.shape[0])
        n = 0
        for i in range(b * CHUNK, min((b + 1) * CHUNK, n_moves)):
            src = cells[i]
            r = src // width
            c = src - r * width
            k = dirs[i]
            nr = min(max(r + DR[k], 0), height - 1)
            nc = min(max(c + DC[k], 0), width - 1)
            _count_faults(src, elev, lc, rough, valid, fric, bad[b])
            _count_faults(nr * width + nc, elev, lc, rough, valid, fric, bad[b])
            n = _queue_move(n, i, src, r, c, k, height, width, elev, lc, rough, valid,
                            fric, blocked, phys, base_mu, allowed, xn, out, slots, fg, fr, fm,
                            fd, ft)
        if n > 0:
            _flush(n, slots, out, fg, fr, fm, fd, ft, w1, pre1, w2t, b2, w3, b3, yn, phys, h1, tmp, y)
    faults = np.zeros(4, dtype=np.int64)
    for b in range(n_blocks):
        faults += bad[b]
    return out, faults


@njit(cache=True, fastmath=_FM, error_model="numpy")
def move_terms(
    rows, cols, dirs, width, elev, lc, rough, valid, fric, blocked,
    phys, base_mu, allowed, w1, pre1, w2t, b2, w3, b3, xn, yn,
):
    """Per move (w, cost, risk, time_s) as a (4, n) float64 array; +inf where the move is
    infeasible or leaves the (local) grid.  The MLP runs on ``CHUNK`` moves at a time, as in
    the scoring kernels (one move at a time took most of a path's figures)."""
    height = elev.shape[0] // width
    n_moves = rows.shape[0]
    out = np.full((4, n_moves), np.inf, dtype=np.float64)
    fg, fr, fm, fd, ft, slots, h1, tmp, y = _mlp_scratch(w1.shape[0])
    n = 0
    for i in range(n_moves):
        r = rows[i]
        c = cols[i]
        k = dirs[i]
        nr = r + DR[k]
        nc = c + DC[k]
        if r < 0 or r >= height or c < 0 or c >= width or nr < 0 or nr >= height or nc < 0 or nc >= width:
            continue
        diag = k & 1
        ok, tan, r_m, mu = _features(r * width + c, nr * width + nc, diag, elev, lc, rough, valid,
                                     fric, blocked, phys, base_mu, allowed)
        if not ok:
            continue
        _store(n, diag, tan, r_m, mu, xn, fg, fr, fm, fd, ft)
        slots[n] = i
        n += 1
        if n == CHUNK:
            _flush_terms(n, slots, out, fg, fr, fm, fd, ft, w1, pre1, w2t, b2, w3, b3, yn, phys,
                         h1, tmp, y)
            n = 0
    if n > 0:
        _flush_terms(n, slots, out, fg, fr, fm, fd, ft, w1, pre1, w2t, b2, w3, b3, yn, phys, h1,
                     tmp, y)
    return out


@njit(cache=True, fastmath=_FM, error_model="numpy", inline="always")
def _flush_terms(n, slots, out, fg, fr, fm, fd, ft, w1, pre1, w2t, b2, w3, b3, yn, phys, h1, tmp,
                 y):
    """Run the MLP on the ``n`` buffered moves and write their terms to ``out[:, slots]``."""
    _mlp_batch(fg, fr, fm, fd, n, w1, pre1, w2t, b2, w3, b3, h1, tmp, y)
    for s in range(n):
        w, cost, risk, time_s = _terms(y[0, s], y[1, s], y[2, s], np.float64(fd[s]), ft[s], phys,
                                       yn)
        j = slots[s]
        out[0, j] = w
        out[1, j] = cost
        out[2, j] = risk
        out[3, j] = time_s


@njit(cache=True, inline="always")
def _count_faults(e, elev, lc, rough, valid, fric, bad):
    """Add cell ``e``'s faults to ``bad`` (see :func:`layer_faults`) if it is valid."""
    if not valid[e]:
        return
    if lc[e] < 1 or lc[e] > 8:
        bad[0] += 1
    if not np.isfinite(elev[e]):
        bad[1] += 1
    if not (rough[e] >= 0.0 and np.isfinite(rough[e])):
        bad[2] += 1
    if not (fric[e] >= 0.0 and np.isfinite(fric[e])):
        bad[3] += 1


@njit(cache=True)
def layer_faults(cells, width, elev, lc, rough, valid, fric):
    """Count the valid cells among ``cells`` and their eight neighbours (each as often as it
    is read) whose layers the kernels cannot use: ``[land cover outside 1..8, elevation not
    finite, roughness not finite and >= 0, friction not finite and >= 0]`` (int64)."""
    height = elev.shape[0] // width
    bad = np.zeros(4, dtype=np.int64)
    for i in range(cells.shape[0]):
        r = cells[i] // width
        c = cells[i] - r * width
        for dr in range(-1, 2):
            for dc in range(-1, 2):
                nr = r + dr
                nc = c + dc
                if nr < 0 or nr >= height or nc < 0 or nc >= width:
                    continue
                _count_faults(nr * width + nc, elev, lc, rough, valid, fric, bad)
    return bad


@njit(cache=True)
def move_faults(rows, cols, dirs, width, elev, lc, rough, valid, fric):
    """:func:`layer_faults` of the two end cells of each move that starts on the grid (the
    end clipped to the grid), the cells :func:`move_terms` reads."""
    height = elev.shape[0] // width
    bad = np.zeros(4, dtype=np.int64)
    for i in range(rows.shape[0]):
        r = rows[i]
        c = cols[i]
        if r < 0 or r >= height or c < 0 or c >= width:
            continue
        nr = min(max(r + DR[dirs[i]], 0), height - 1)
        nc = min(max(c + DC[dirs[i]], 0), width - 1)
        _count_faults(r * width + c, elev, lc, rough, valid, fric, bad)
        _count_faults(nr * width + nc, elev, lc, rough, valid, fric, bad)
    return bad
