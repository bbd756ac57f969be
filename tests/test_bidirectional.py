"""planner.bidirectional: exact two-thread bidirectional ALT — against scipy and forward A*."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.sparse.csgraph import dijkstra as scipy_dijkstra

from hophy_store.errors import InputError
from hophy_store.grid import DIR_LEN, DIRS
from planner.bidirectional import (BidirectionalSearch, bidirectional_astar, cell_major_costs,
                                   cell_major_layouts)
from planner.search import Landmarks, astar, incoming_layout, valid_cells
from test_search import (  # noqa: F401  (dem_crop is a fixture)
    LB,
    assert_valid_path,
    dem_crop,
    directed_csr,
    random_costs,
    random_queries,
)


def tables(costs: np.ndarray, n: int = 6) -> Landmarks:
    h, w = costs.shape[1:]
    return Landmarks.build(costs, (h, w), n, progress=False, threads=1)


def bidir(costs, start, goal, lm, search=None, **kw):
    h, w = costs.shape[1:]
    out_cm = cell_major_costs(costs, (h, w))
    return bidirectional_astar(out_cm, (h, w), start, goal, landmarks=lm, search=search,
                               **{**LB, **kw})


def test_cell_major_layouts_hold_outgoing_and_incoming_moves():
    rng = np.random.default_rng(0)
    h, w = 5, 7
    costs = random_costs(rng, h, w, 0.2)
    out_cm, in_cm = cell_major_layouts(costs, (h, w))
    assert np.array_equal(out_cm, costs.reshape(8, -1).T)
    for v in range(h * w):
        r, c = divmod(v, w)
        for k, (dr, dc) in enumerate(DIRS):
            ur, uc = r - dr, c - dc
            want = costs[k, ur, uc] if (0 <= ur < h and 0 <= uc < w) else np.inf
            assert in_cm[v, k] == want or (np.isinf(want) and np.isinf(in_cm[v, k]))


def test_valid_cells_read_from_the_layouts_equal_those_of_the_costs():
    """Landmarks.from_layouts places landmarks on the cells valid_cells finds, read from the
    layouts (infeasible moves, a wall and a sealed box included), and computes the tables
    Landmarks.build does."""
    from planner.search import _guarded_layout, _valid_in_layouts

    rng = np.random.default_rng(9)
    for p_inf in (0.2, 0.9):
        costs = random_costs(rng, 23, 31, p_inf)
        layouts = cell_major_layouts(costs, (23, 31))  # moves off the grid keep their costs
        guarded = (_guarded_layout(layouts[0], (23, 31), False),
                   _guarded_layout(layouts[1], (23, 31), True))
        assert guarded[0] is not layouts[0], "costs off the grid were set to +inf in a copy"
        np.testing.assert_array_equal(_valid_in_layouts(guarded, (23, 31)),
                                      valid_cells(costs, (23, 31)))
        a = Landmarks.build(costs, (23, 31), 3, progress=False, threads=1)
        b = Landmarks.from_layouts(layouts, (23, 31), 3, progress=False, threads=1)
        np.testing.assert_array_equal(a.cells, b.cells)
        np.testing.assert_array_equal(a.fwd_cells, b.fwd_cells)
        np.testing.assert_array_equal(a.rev_cells, b.rev_cells)


def test_incoming_layout_on_one_core_equals_both_and_what_the_costs_say(monkeypatch):
    """incoming_layout (both cores, or one as in a forked child) holds each move into a cell,
    +inf where it would start off the grid, read from cell_major_costs' rows."""
    import planner.kernels.bidir as KB

    rng = np.random.default_rng(3)
    h, w = 37, 41
    costs = random_costs(rng, h, w, 0.2)
    out_cm = cell_major_costs(costs, (h, w))
    one = incoming_layout(out_cm, (h, w), parallel=False)
    monkeypatch.setattr(KB, "PARALLEL_FILL_CELLS", 1)  # this small grid on both cores
    assert np.array_equal(cell_major_costs(costs, (h, w)), out_cm)
    both = incoming_layout(out_cm, (h, w))
    assert np.array_equal(both, one)
    for k, (dr, dc) in enumerate(DIRS):  # in[v, k] is the move v - d_k -> v
        want = np.full((h, w), np.inf, dtype=np.float32)
        want[max(dr, 0):h + min(dr, 0), max(dc, 0):w + min(dc, 0)] = \
            costs[k, max(-dr, 0):h + min(-dr, 0), max(-dc, 0):w + min(-dc, 0)]
        assert np.array_equal(both[:, k].reshape(h, w), want), k


@pytest.mark.parametrize("active", [1, 3, 8])
@pytest.mark.parametrize("seed", range(4))
def test_equals_scipy_on_random_grids_and_reuses_its_workspace(seed, active):
    """Random directed costs with infeasible moves, a leaky wall and a sealed box: every
    status occurs; the search object is reused across all queries (stale labels of earlier
    queries must never leak into later ones).  Bounding the cells with 1 or 3 of the 6
    landmarks, or with all, changes nothing in the answers."""
    rng = np.random.default_rng(seed)
    h, w = 25, 34
    costs = random_costs(rng, h, w)
    lm = tables(costs)
    dist = scipy_dijkstra(directed_csr(costs))
    ws = BidirectionalSearch(h * w, active)
    seen = set()
    try:
        for start, goal in random_queries(rng, costs, 80):
            ref = dist[start[0] * w + start[1], goal[0] * w + goal[1]]
            res = bidir(costs, start, goal, lm, search=ws)
            seen.add(res.status)
            if res.status == "EXACT":
                assert res.cost == pytest.approx(ref, rel=1e-9)
                assert_valid_path(costs, res, start, goal)
            elif res.status == "NO_PATH":
                assert ref == np.inf
            else:
                assert res.status in ("INVALID_START", "INVALID_GOAL")
                assert ref == np.inf or start == goal
    finally:
        ws.close()
    assert "EXACT" in seen and "NO_PATH" in seen


@pytest.mark.parametrize("seed", [5, 6])
def test_a_second_table_set_on_the_live_costs_keeps_answers_exact(seed):
    """Tables on costs up to 40 % lower (as-built tables after rain) and a second set of two
    landmarks on the live costs (a planner's context landmarks): the answers equal scipy's
    with every active count, whichever set the active landmarks come from, and the searches
    with both sets expand fewer cells in all than with the stale tables alone."""
    rng = np.random.default_rng(seed)
    h, w = 28, 33
    costs = random_costs(rng, h, w)
    lower = (costs * rng.uniform(0.6, 1.0, costs.shape)).astype(np.float32)
    stale = tables(lower, 6)
    live = tables(costs, 2)
    dist = scipy_dijkstra(directed_csr(costs))
    out_cm = cell_major_costs(costs, (h, w))
    exp_both = exp_alone = total = 0
    for active in (1, 3, 8):
        ws = BidirectionalSearch(h * w, active)
        try:
            for start, goal in random_queries(rng, costs, 50):
                ref = dist[start[0] * w + start[1], goal[0] * w + goal[1]]
                both = bidirectional_astar(out_cm, (h, w), start, goal, landmarks=stale,
                                           extra_landmarks=live, search=ws, **LB)
                alone = bidirectional_astar(out_cm, (h, w), start, goal,
                                            landmarks=stale, search=ws, **LB)
                assert both.status == alone.status
                if both.status == "EXACT":
                    assert both.cost == pytest.approx(ref, rel=1e-9)
                    assert alone.cost == pytest.approx(ref, rel=1e-9)
                    assert_valid_path(costs, both, start, goal)
                    total += 1
                    exp_both += both.expansions
                    exp_alone += alone.expansions
                elif both.status == "NO_PATH":
                    assert ref == np.inf
        finally:
            ws.close()
    assert total > 50 and exp_both < exp_alone
    with pytest.raises(InputError, match="built for a"):
        bidirectional_astar(out_cm, (h, w), (0, 0), (1, 1), landmarks=stale,
                            extra_landmarks=tables(random_costs(rng, 5, 5), 1), **LB)


def test_active_landmarks_of_two_sets_are_those_that_bound_the_trip_best():
    """The joint choice over two table sets: against a brute-force ranking of every landmark
    of both by its bound on d(s, t), from the tables' lower and upper ends as numpy reads
    them (ties: the first set, then the lower column)."""
    from planner.bidirectional import _table_sets

    rng = np.random.default_rng(4)
    h, w = 20, 24
    costs = random_costs(rng, h, w, 0.05)
    a, b = tables(costs, 5), tables((costs * 1.3).astype(np.float32), 3)

    def scores(lm, s, t):
        f_lo, f_hi = lm.distance_range()
        r_lo, r_hi = lm.distance_range(reverse=True)
        with np.errstate(invalid="ignore"):
            x, y = f_lo[:, t] - f_hi[:, s], r_lo[:, s] - r_hi[:, t]
        return np.maximum(np.where(np.isnan(x), -np.inf, x), np.where(np.isnan(y), -np.inf, y))

    for s, t in rng.integers(0, h * w, (20, 2)):
        score = np.concatenate([scores(a, s, t), scores(b, s, t)])
        for k in (1, 3, 8):
            sets = _table_sets(a, b, w, int(s), int(t), k)
            got = np.concatenate([sets[0][3], sets[1][3] + 5])
            want = np.sort(np.argsort(-score, kind="stable")[:k])
            np.testing.assert_array_equal(np.sort(got), want)


def test_active_landmarks_are_those_that_bound_the_trip_best():
    """Against a brute-force ranking of every landmark's bound on d(s, t), from the tables'
    lower and upper ends as numpy reads them (inf - inf: no bound)."""
    from planner.kernels import search as K

    rng = np.random.default_rng(3)
    h, w = 30, 40
    costs = random_costs(rng, h, w, 0.05)
    lm = tables(costs, 10)
    f_lo, f_hi = lm.distance_range()
    r_lo, r_hi = lm.distance_range(reverse=True)
    for s, t in rng.integers(0, h * w, (30, 2)):
        with np.errstate(invalid="ignore"):
            a, b = f_lo[:, t] - f_hi[:, s], r_lo[:, s] - r_hi[:, t]
        score = np.maximum(np.where(np.isnan(a), -np.inf, a), np.where(np.isnan(b), -np.inf, b))
        for k in (1, 4, 10, 12):
            got = K.active_landmarks(lm.fwd_cells, lm.rev_cells, lm.quant, w, int(s), int(t), k)
            want = np.sort(np.argsort(-score, kind="stable")[:k])
            np.testing.assert_array_equal(got, want)
    with pytest.raises(InputError, match="active landmarks"):
        BidirectionalSearch(100, 0)


def test_equals_forward_astar_on_real_dem_with_fresh_and_stale_tables(dem_crop):
    """Uphill-biased costs from the Zion DEM; tables built on these costs, and on costs 30 %
    lower on one half (stale but admissible, as after rain)."""
    costs, kw = dem_crop
    h, w = costs.shape[1:]
    lower = costs.copy()
    lower[:, :, : w // 2] *= np.float32(0.7)
    rng = np.random.default_rng(5)
    ws = BidirectionalSearch(h * w, 3)  # 3 of the 8 landmarks bound the cells
    n_exact = 0
    try:
        for lm in (tables(costs, 8), tables(lower, 8)):
            for start, goal in random_queries(rng, costs, 40):
                ref = astar(costs, (h, w), start, goal, landmarks=lm, **kw)
                out_cm = cell_major_costs(costs, (h, w))
                res = bidirectional_astar(out_cm, (h, w), start, goal, landmarks=lm,
                                          search=ws, **kw)
                assert res.status == ref.status
                if res.status == "EXACT":
                    n_exact += 1
                    assert res.cost == pytest.approx(ref.cost, rel=1e-12)
                    assert_valid_path(costs, res, start, goal)
    finally:
        ws.close()
    assert n_exact >= 40


def test_exact_when_costs_tie_below_float32_resolution():
    rng = np.random.default_rng(7)
    h, w = 80, 80
    base = np.float32(10.0)
    costs = (base + rng.integers(0, 4, (8, h, w)) * np.spacing(base)).astype(np.float32)
    ref = scipy_dijkstra(directed_csr(costs), indices=0)
    lm = tables(costs, 4)
    for goal in [(79, 79), (0, 79), (40, 77), (79, 3)]:
        res = bidir(costs, (0, 0), goal, lm, lower_bound=(10.0, 0.0))
        assert res.cost == pytest.approx(ref[goal[0] * w + goal[1]], rel=1e-14)
        assert_valid_path(costs, res, (0, 0), goal)


def test_statuses_and_budget():
    costs = np.ones((8, 10, 10), dtype=np.float32)
    costs[[1, 2, 3], :, 4] = np.inf  # a one-way wall: nothing moves east out of column 4
    lm = tables(costs, 4)
    kw = dict(lower_bound=(1.0, 0.0))
    assert bidir(costs, (0, 0), (9, 9), lm, **kw).status == "NO_PATH"
    back = bidir(costs, (9, 9), (0, 0), lm, **kw)
    assert back.status == "EXACT" and back.cost == 9.0
    same = bidir(costs, (2, 2), (2, 2), lm, **kw)
    assert same.status == "EXACT" and same.cost == 0.0 and same.cells.tolist() == [[2, 2]]
    dead = costs.copy()
    dead[:, 0, 0] = np.inf  # (0, 0) has no move out
    assert bidir(dead, (0, 0), (3, 3), lm, **kw).status == "INVALID_START"
    for k, (dr, dc) in enumerate(DIRS):  # (5, 5) has no move in
        dead[k, 5 - dr, 5 - dc] = np.inf
    assert bidir(dead, (3, 3), (5, 5), lm, **kw).status == "INVALID_GOAL"

    rng = np.random.default_rng(4)
    big = random_costs(rng, 200, 200, 0.02)
    lm_big = tables(big, 4)
    ws = BidirectionalSearch(200 * 200)
    try:
        res = bidir(big, (199, 0), (199, 199), lm_big, search=ws, max_expansions=10)
        assert res.status == "TIMEOUT" and res.cells.shape == (0, 2)
        full = bidir(big, (199, 0), (199, 199), lm_big, search=ws)
        ref = scipy_dijkstra(directed_csr(big), indices=199 * 200)[199 * 200 + 199]
        assert full.status == "EXACT" and full.cost == pytest.approx(ref, rel=1e-9)
    finally:
        ws.close()


def test_time_limit_stops_both_sides_then_the_next_query_is_exact():
    rng = np.random.default_rng(8)
    h, w = 400, 400
    costs = (rng.uniform(0.35, 3.0, (8, h, w)) * DIR_LEN[:, None, None]).astype(np.float32)
    lm = tables(costs, 2)
    ws = BidirectionalSearch(h * w)
    try:
        slow = bidir(costs, (399, 0), (0, 399), lm, search=ws, time_limit_s=1e-4)
        assert slow.status == "TIMEOUT" and slow.cells.shape == (0, 2)
        full = bidir(costs, (399, 0), (0, 399), lm, search=ws)
        ref = scipy_dijkstra(directed_csr(costs), indices=399 * w)[399]
        assert full.status == "EXACT" and full.cost == pytest.approx(ref, rel=1e-9)
        assert full.ms > 1.0  # long enough that the 0.1 ms limit above really cut it short
    finally:
        ws.close()


def test_bad_inputs_raise_input_error():
    costs = np.ones((8, 4, 5), dtype=np.float32)
    lm = tables(costs, 2)
    out_cm = cell_major_costs(costs, (4, 5))
    call = dict(cell_size_m=1.0, lower_bound=(1.0, 0.0), landmarks=lm)
    with pytest.raises(InputError, match="out_cm"):
        bidirectional_astar(out_cm.T.copy(), (4, 5), (0, 0), (3, 4), **call)
    with pytest.raises(InputError, match="out_cm"):
        bidirectional_astar(out_cm.astype(np.float64), (4, 5), (0, 0), (3, 4), **call)
    with pytest.raises(InputError, match="out_cm"):
        incoming_layout(out_cm[:-1], (4, 5))
    with pytest.raises(InputError, match="outside the grid"):
        bidirectional_astar(out_cm, (4, 5), (0, 0), (4, 0), **call)
    with pytest.raises(InputError, match="landmark tables"):
        bidirectional_astar(out_cm, (4, 5), (0, 0), (3, 4), cell_size_m=1.0,
                            lower_bound=(1.0, 0.0), landmarks=None)  # type: ignore[arg-type]
    other = tables(np.ones((8, 5, 4), dtype=np.float32), 2)
    with pytest.raises(InputError, match="built for a"):
        bidirectional_astar(out_cm, (4, 5), (0, 0), (3, 4), cell_size_m=1.0,
                            lower_bound=(1.0, 0.0), landmarks=other)
    with pytest.raises(InputError, match="float32"):
        cell_major_costs(costs.astype(np.float64), (4, 5))


@st.composite
def small_grids(draw):
    h = draw(st.integers(1, 8))
    w = draw(st.integers(2, 8))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    p_inf = draw(st.sampled_from([0.0, 0.2, 0.5]))
    costs = rng.choice(np.array([0.35, 0.5, 1.0, 2.0, 7.5], np.float32), (8, h, w))
    costs = (costs * DIR_LEN[:, None, None]).astype(np.float32)
    costs[rng.random((8, h, w)) < p_inf] = np.inf
    start = (draw(st.integers(0, h - 1)), draw(st.integers(0, w - 1)))
    goal = (draw(st.integers(0, h - 1)), draw(st.integers(0, w - 1)))
    return costs, start, goal


@settings(max_examples=120, deadline=None)
@given(small_grids(), st.integers(1, 5), st.floats(1.0, 2.0))
def test_property_exact_with_fresh_or_stale_tables(case, n_landmarks, rise):
    costs, start, goal = case
    h, w = costs.shape[1:]
    assume(valid_cells(costs, (h, w)).any())
    lm = tables(costs, n_landmarks)
    raised = (costs * np.float32(rise)).astype(np.float32)
    ref = scipy_dijkstra(directed_csr(raised), indices=start[0] * w + start[1])[goal[0] * w + goal[1]]
    res = bidir(raised, start, goal, lm)
    if res.status == "EXACT":
        assert res.cost == pytest.approx(ref, rel=1e-9, abs=1e-12)
        assert_valid_path(raised, res, start, goal)
    elif start != goal:
        assert ref == np.inf
        assert res.status in ("NO_PATH", "INVALID_START", "INVALID_GOAL")


def test_doctest_example():
    import doctest

    import planner.bidirectional

    assert doctest.testmod(planner.bidirectional).failed == 0


def test_a_workspace_used_in_a_forked_child_makes_its_own_and_stays_exact():
    """The labels live in pages a fork does not copy and the backward side's worker thread
    does not run in a child: a process forked after queries (as ``multiprocessing``'s fork
    start does) answers exactly with the same workspace, and so does the parent after."""
    import os

    rng = np.random.default_rng(11)
    h, w = 40, 50
    costs = random_costs(rng, h, w)
    lm = tables(costs)
    dist = scipy_dijkstra(directed_csr(costs))
    queries = [q for q in random_queries(rng, costs, 40) if q[0] != q[1]][:12]
    ws = BidirectionalSearch(h * w, 3)
    try:
        bidir(costs, *queries[0], lm, search=ws)  # labels and worker made in the parent
        read, write = os.pipe()
        pid = os.fork()
        if pid == 0:  # pragma: no cover - the child
            code = 1
            try:
                got = np.array([bidir(costs, s, g, lm, search=ws).cost for s, g in queries])
                os.write(write, got.tobytes())
                code = 0
            finally:
                os._exit(code)
        os.close(write)
        raw = b""
        while chunk := os.read(read, 1 << 16):
            raw += chunk
        os.close(read)
        _, status = os.waitpid(pid, 0)
        assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0
        child = np.frombuffer(raw, dtype=np.float64)
        want = np.array([dist[s[0] * w + s[1], g[0] * w + g[1]] for s, g in queries])
        assert child.shape == want.shape
        np.testing.assert_allclose(child, want, rtol=1e-9)
        mine = np.array([bidir(costs, s, g, lm, search=ws).cost for s, g in queries])
        np.testing.assert_allclose(mine, want, rtol=1e-9)
    finally:
        ws.close()
