"""planner.search: exact A*, masks, ALT landmarks, statuses, validation — against scipy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rasterio
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra as scipy_dijkstra

from hophy_store.errors import InputError
from hophy_store.grid import DIR_LEN, DIRS
from planner.kernels import search as K
from planner.kernels.corridor import full_mask, polyline_corridor
from planner.search import (
    Landmarks,
    SearchWorkspace,
    astar,
    border_landmark_cells,
    cell_slots,
    landmark_cells,
    dijkstra,
    n_qblocks,
    valid_cells,
)

ZION_DEM = str(Path(__file__).resolve().parents[1] / "data" / "raw" / "zion" / "srtm.tif")


def directed_csr(costs: np.ndarray, mask: np.ndarray | None = None) -> csr_matrix:
    """The directed move graph of ``costs`` (8, H, W) as scipy CSR (float64 weights)."""
    _, h, w = costs.shape
    r, c = np.mgrid[:h, :w]
    src, dst, val = [], [], []
    for k, (dr, dc) in enumerate(DIRS):
        r2, c2 = r + dr, c + dc
        ok = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w) & np.isfinite(costs[k])
        if mask is not None:
            ok &= mask & mask[np.clip(r2, 0, h - 1), np.clip(c2, 0, w - 1)]
        src.append((r * w + c)[ok])
        dst.append((r2 * w + c2)[ok])
        val.append(costs[k][ok].astype(np.float64))
    n = h * w
    return csr_matrix((np.concatenate(val), (np.concatenate(src), np.concatenate(dst))), shape=(n, n))


def random_costs(rng: np.random.Generator, h: int, w: int, p_inf: float = 0.15) -> np.ndarray:
    """Directed random costs >= 0.35 per axial cell, with infeasible moves, a leaky wall and a
    sealed box (a disconnected part)."""
    length = DIR_LEN[:, None, None].astype(np.float32)
    costs = (rng.uniform(0.35, 3.0, (8, h, w)).astype(np.float32) * length).astype(np.float32)
    costs[rng.random((8, h, w)) < p_inf] = np.inf
    wall = w // 2
    costs[:, :, wall] = np.where(rng.random(h) < 0.85, np.inf, costs[:, :, wall])
    box = np.zeros((h, w), dtype=bool)
    box[1:4, 1:4] = True
    costs[:, box] = np.inf  # nothing leaves the box ...
    costs[:, 2, 2] = 1.0  # ... except its centre, which cannot leave it either
    costs[[0, 1, 7], 1, :] = np.inf
    return costs


LB = dict(cell_size_m=1.0, lower_bound=(0.0, 0.35))


def assert_valid_path(costs: np.ndarray, res, start, goal, mask=None):
    """A chain of 8-neighbour moves of finite cost start..goal whose sum is the cost."""
    _, h, w = costs.shape
    cells = res.cells
    assert tuple(cells[0]) == tuple(start) and tuple(cells[-1]) == tuple(goal)
    steps = np.diff(cells, axis=0)
    total = 0.0
    for (r, c), (dr, dc) in zip(cells[:-1], steps, strict=True):
        k = [i for i, d in enumerate(DIRS.tolist()) if d == [dr, dc]]
        assert len(k) == 1, f"not an 8-neighbour move: {(dr, dc)}"
        cst = costs[k[0], r, c]
        assert np.isfinite(cst)
        total += float(cst)
    assert 0 <= cells[:, 0].min() and cells[:, 0].max() < h
    assert 0 <= cells[:, 1].min() and cells[:, 1].max() < w
    if mask is not None:
        assert mask[cells[:, 0], cells[:, 1]].all()
    assert total == pytest.approx(res.cost, rel=1e-12, abs=0)


def random_queries(rng, costs, n):
    h, w = costs.shape[1:]
    return [(tuple(rng.integers(0, [h, w])), tuple(rng.integers(0, [h, w]))) for _ in range(n)]


# ----------------------------------------------------------------------------- exactness


@pytest.mark.parametrize("seed", range(3))
def test_astar_equals_scipy_on_random_grids(seed):
    rng = np.random.default_rng(seed)
    h, w = 25, 34
    costs = random_costs(rng, h, w)
    g = directed_csr(costs)
    seen = set()
    for start, goal in random_queries(rng, costs, 40):
        ref = scipy_dijkstra(g, indices=start[0] * w + start[1])[goal[0] * w + goal[1]]
        res = astar(costs, (h, w), start, goal, **LB)
        seen.add(res.status)
        if res.status == "EXACT":
            assert res.cost == pytest.approx(ref, rel=1e-9)
            assert_valid_path(costs, res, start, goal)
        elif res.status == "NO_PATH":
            assert ref == np.inf
        else:
            assert res.status in ("INVALID_START", "INVALID_GOAL")
            assert ref == np.inf or start == goal
    assert "EXACT" in seen and "NO_PATH" in seen


@pytest.fixture(scope="module")
def dem_crop():
    """A 70 x 90 crop of the Zion SRTM DEM (~80 m cells) and a directed uphill cost."""
    with rasterio.open(ZION_DEM) as ds:
        z = ds.read(1, window=((150, 220), (180, 270))).astype(np.float64)
    cell_m = 80.0
    h, w = z.shape
    costs = np.full((8, h, w), np.inf, dtype=np.float32)
    for k, (dr, dc) in enumerate(DIRS):
        rs = slice(max(0, -dr), h - max(0, dr))
        cs = slice(max(0, -dc), w - max(0, dc))
        rt = slice(max(0, dr), h - max(0, -dr))
        ct = slice(max(0, dc), w - max(0, -dc))
        dz = z[rt, ct] - z[rs, cs]
        cost = DIR_LEN[k] * cell_m * 0.01 + 0.05 * np.maximum(dz, 0)  # uphill is dearer
        cost[np.abs(dz) / (DIR_LEN[k] * cell_m) > 0.6] = np.inf  # too steep either way
        costs[k, rs, cs] = cost
    return costs, dict(cell_size_m=cell_m, lower_bound=(0.0, 0.01))


def test_astar_equals_scipy_on_real_dem(dem_crop):
    costs, lb = dem_crop
    h, w = costs.shape[1:]
    assert np.isinf(costs).any() and not np.allclose(costs[0, 1:], costs[4, :-1])  # directed
    g = directed_csr(costs)
    rng = np.random.default_rng(11)
    n_exact = 0
    for start, goal in random_queries(rng, costs, 25):
        ref = scipy_dijkstra(g, indices=start[0] * w + start[1])[goal[0] * w + goal[1]]
        res = astar(costs, (h, w), start, goal, **lb)
        if np.isfinite(ref) and res.status == "EXACT":
            n_exact += 1
            assert res.cost == pytest.approx(ref, rel=1e-9)
            assert_valid_path(costs, res, start, goal)
            back = astar(costs, (h, w), goal, start, **lb)
            ref_back = scipy_dijkstra(g, indices=goal[0] * w + goal[1])[start[0] * w + start[1]]
            assert back.status == "EXACT" and back.cost == pytest.approx(ref_back, rel=1e-9)
        else:
            assert res.status != "EXACT" and ref == np.inf
    assert n_exact >= 20


def test_astar_exact_when_costs_tie_below_float32_resolution():
    """Costs differ by one float32 ulp of 10, far below the heap key's resolution at f ~ 1000:
    the reported cost must still be the float64 optimum."""
    rng = np.random.default_rng(7)
    h, w = 80, 80
    base = np.float32(10.0)
    costs = (base + rng.integers(0, 4, (8, h, w)) * np.spacing(base)).astype(np.float32)
    g = directed_csr(costs)
    ref = scipy_dijkstra(g, indices=0)
    for goal in [(79, 79), (0, 79), (40, 77), (79, 3)]:
        res = astar(costs, (h, w), (0, 0), goal, cell_size_m=1.0, lower_bound=(10.0, 0.0))
        assert res.cost == pytest.approx(ref[goal[0] * w + goal[1]], rel=1e-14)
        assert_valid_path(costs, res, (0, 0), goal)


def test_masked_astar_equals_scipy_on_masked_subgraph():
    rng = np.random.default_rng(3)
    h, w = 40, 50
    costs = random_costs(rng, h, w, 0.05)
    route = np.array([[5, 5], [20, 30], [35, 45]])
    bbox, sub = polyline_corridor(route, 4, (h, w))
    mask = full_mask(bbox, sub, (h, w))
    g = directed_csr(costs, mask)
    for start, goal in [((5, 5), (35, 45)), ((35, 45), (5, 5)), ((20, 30), (6, 8))]:
        ref = scipy_dijkstra(g, indices=start[0] * w + start[1])[goal[0] * w + goal[1]]
        for m in (mask, mask.ravel().view(np.uint8), np.repeat(mask, 2, axis=1)[:, ::2]):
            res = astar(costs, (h, w), start, goal, mask=m, **LB)
            if np.isfinite(ref):
                assert res.status == "EXACT" and res.cost == pytest.approx(ref, rel=1e-9)
                assert_valid_path(costs, res, start, goal, mask)
            else:
                assert res.status == "NO_PATH"
    res = astar(costs, (h, w), (0, 49), (35, 45), mask=mask, **LB)
    assert res.status == "INVALID_START"
    res = astar(costs, (h, w), (5, 5), (0, 49), mask=mask, **LB)
    assert res.status == "INVALID_GOAL"


def test_workspace_reuse_across_many_queries():
    rng = np.random.default_rng(9)
    h, w = 30, 30
    costs = random_costs(rng, h, w, 0.1)
    g = directed_csr(costs)
    ws = SearchWorkspace(h * w)
    dist = scipy_dijkstra(g)
    for start, goal in random_queries(rng, costs, 150):
        res = astar(costs, (h, w), start, goal, workspace=ws, **LB)
        ref = dist[start[0] * w + start[1], goal[0] * w + goal[1]]
        if res.status == "EXACT":
            assert res.cost == pytest.approx(ref, rel=1e-9)
        else:
            assert ref == np.inf or start == goal


# ----------------------------------------------------------------------------- statuses


def test_no_path_across_a_sealed_wall():
    costs = np.ones((8, 10, 10), dtype=np.float32)
    costs[[1, 2, 3], :, 4] = np.inf  # no move east out of column 4: a one-way wall
    res = astar(costs, (10, 10), (0, 0), (9, 9), cell_size_m=1.0, lower_bound=(1.0, 0.0))
    assert res.status == "NO_PATH" and res.cost == np.inf and res.cells.shape == (0, 2)
    assert not res.feasible and res.expansions == 50
    back = astar(costs, (10, 10), (9, 9), (0, 0), cell_size_m=1.0, lower_bound=(1.0, 0.0))
    assert back.status == "EXACT" and back.cost == 9.0  # westward moves pass: directed


def test_invalid_start_and_goal():
    costs = np.ones((8, 6, 6), dtype=np.float32)
    costs[:, 0, 0] = np.inf  # (0, 0) has no move out
    for k, (dr, dc) in enumerate(DIRS):  # (5, 5) has no move in
        r, c = 5 - dr, 5 - dc
        if 0 <= r < 6 and 0 <= c < 6:
            costs[k, r, c] = np.inf
    kw = dict(cell_size_m=1.0, lower_bound=(1.0, 0.0))
    assert astar(costs, (6, 6), (0, 0), (3, 3), **kw).status == "INVALID_START"
    assert astar(costs, (6, 6), (3, 3), (5, 5), **kw).status == "INVALID_GOAL"
    assert astar(costs, (6, 6), (5, 5), (3, 3), **kw).status == "EXACT"
    same = astar(costs, (6, 6), (2, 2), (2, 2), **kw)
    assert same.status == "EXACT" and same.cost == 0.0 and same.cells.tolist() == [[2, 2]]


def test_timeout_then_next_query_is_exact():
    rng = np.random.default_rng(4)
    h, w = 200, 200
    costs = random_costs(rng, h, w, 0.02)
    res = astar(costs, (h, w), (199, 0), (199, 199), max_expansions=5, **LB)
    assert res.status == "TIMEOUT" and res.expansions == 5 and res.cells.shape == (0, 2)
    res = astar(costs, (h, w), (199, 0), (199, 199), time_limit_s=1e-9, **LB)
    assert res.status == "TIMEOUT" and 0 < res.expansions < h * w
    full = astar(costs, (h, w), (199, 0), (199, 199), **LB)
    ref = scipy_dijkstra(directed_csr(costs), indices=199 * w)[199 * w + 199]
    assert full.status == "EXACT" and full.cost == pytest.approx(ref, rel=1e-9)
    assert astar(costs, (h, w), (199, 0), (199, 199), max_expansions=full.expansions,
                 **LB).status == "EXACT"


# ----------------------------------------------------------------------------- validation


def test_bad_inputs_raise_input_error():
    costs = np.ones((8, 4, 5), dtype=np.float32)
    kw = dict(cell_size_m=1.0, lower_bound=(1.0, 0.0))
    with pytest.raises(InputError, match="float32"):
        astar(costs.astype(np.float64), (4, 5), (0, 0), (1, 1), **kw)
    with pytest.raises(InputError, match="shape"):
        astar(costs, (5, 4), (0, 0), (1, 1), **kw)
    with pytest.raises(InputError, match="C-contiguous"):
        astar(np.ones((8, 5, 4), dtype=np.float32).transpose(0, 2, 1), (4, 5), (0, 0), (1, 1), **kw)
    with pytest.raises(InputError, match="outside the grid"):
        astar(costs, (4, 5), (4, 0), (1, 1), **kw)
    with pytest.raises(InputError, match="goal"):
        astar(costs, (4, 5), (0, 0), (1, -1), **kw)
    with pytest.raises(InputError, match="lower_bound"):
        astar(costs, (4, 5), (0, 0), (1, 1), cell_size_m=1.0, lower_bound=(-1.0, 0.0))
    with pytest.raises(InputError, match="mask"):
        astar(costs, (4, 5), (0, 0), (1, 1), mask=np.ones((4, 4), bool), **kw)
    with pytest.raises(InputError, match="landmarks were built"):
        lm = Landmarks.build(np.ones((8, 3, 3), np.float32), (3, 3), 2, progress=False)
        astar(costs, (4, 5), (0, 0), (1, 1), landmarks=lm, **kw)
    with pytest.raises(InputError, match="active_landmarks"):
        astar(costs, (4, 5), (0, 0), (1, 1), active_landmarks=0, **kw)
    assert issubclass(InputError, ValueError)


# ----------------------------------------------------------------------------- landmarks


def test_border_landmarks_corners_then_midpoints_on_valid_cells():
    valid = np.ones((9, 13), dtype=bool)
    cells = border_landmark_cells(valid, 8)
    rc = [divmod(int(c), 13) for c in cells]
    assert set(rc[:4]) == {(0, 0), (0, 12), (8, 12), (8, 0)}
    assert set(rc[4:8]) == {(0, 6), (4, 12), (8, 6), (4, 0)}
    valid[0, :] = False
    valid[:, 0] = False
    rc = [divmod(int(c), 13) for c in border_landmark_cells(valid, 4)]
    assert (1, 1) in rc and all(valid[r, c] for r, c in rc)


def test_mixed_landmarks_half_on_the_border_half_on_an_interior_lattice():
    valid = np.ones((40, 60), dtype=bool)
    valid[18:22, 28:32] = False  # the lattice point at the centre is not valid
    cells = landmark_cells(valid, 32)
    rc = np.array([divmod(int(c), 60) for c in cells])
    assert len(set(cells.tolist())) == 32 and all(valid[r, c] for r, c in rc)
    border = (rc[:, 0] == 0) | (rc[:, 0] == 39) | (rc[:, 1] == 0) | (rc[:, 1] == 59)
    assert border[:16].all() and not border[16:].any()
    assert np.array_equal(cells[:16], border_landmark_cells(valid, 16))
    # the interior ones spread over the 4 x 4 lattice: one per lattice block
    blocks = {(r * 4 // 40, c * 4 // 60) for r, c in rc[16:]}
    assert len(blocks) == 16
    assert np.array_equal(landmark_cells(valid, 6), border_landmark_cells(valid, 6))
    assert len(landmark_cells(valid, 9)) == 9



@settings(max_examples=60, deadline=None)
@given(h=st.integers(1, 40), w=st.integers(1, 40), density=st.floats(0.0, 1.0),
       seed=st.integers(0, 2**31 - 1), tr=st.floats(-5.0, 45.0), tc=st.floats(-5.0, 45.0))
def test_nearest_valid_cell_is_the_argmin_over_every_valid_cell(h, w, density, seed, tr, tc):
    """The windowed search picks what a scan of every valid cell picks, ties included (the
    smallest flat index), points off the grid and sparse grids included."""
    valid = np.random.default_rng(seed).random((h, w)) < density
    got = K.nearest_valid(valid, tr, tc)
    vr, vc = np.nonzero(valid)
    if vr.size == 0:
        assert got == -1
        return
    i = int(np.argmin((vr - tr) ** 2 + (vc - tc) ** 2))
    assert got == int(vr[i]) * w + int(vc[i])


def test_nearest_valid_cell_ties_and_far_cells():
    valid = np.zeros((30, 30), dtype=bool)
    valid[10, 14] = valid[10, 16] = True  # equally near (10, 15): the smaller index
    assert K.nearest_valid(valid, 10.0, 15.0) == 10 * 30 + 14
    valid[:] = False
    valid[29, 0] = True  # beyond the first squares searched
    assert K.nearest_valid(valid, 0.0, 29.0) == 29 * 30
    with pytest.raises(InputError, match="no valid cell"):
        border_landmark_cells(np.zeros((4, 4), dtype=bool), 2)

def test_tables_are_placed_around_the_border_by_default():
    """An even ring of border landmarks bounds long trips best (BENCHMARKS.md, session 19):
    the default placement, unless ``placement="mixed"`` asks for interior ones too."""
    costs = np.ones((8, 24, 30), dtype=np.float32)
    valid = valid_cells(costs, (24, 30))
    lm = Landmarks.build(costs, (24, 30), 16, progress=False)
    assert np.array_equal(lm.cells, border_landmark_cells(valid, 16))
    rc = np.array([divmod(int(c), 30) for c in lm.cells])
    assert ((rc[:, 0] == 0) | (rc[:, 0] == 23) | (rc[:, 1] == 0) | (rc[:, 1] == 29)).all()
    mixed = Landmarks.build(costs, (24, 30), 16, placement="mixed", progress=False)
    assert np.array_equal(mixed.cells, landmark_cells(valid, 16))


def test_landmark_placement_is_checked():
    costs = np.ones((8, 5, 5), dtype=np.float32)
    with pytest.raises(InputError, match="placement"):
        Landmarks.build(costs, (5, 5), 2, placement="random", progress=False)


def test_valid_cells():
    costs = np.ones((8, 5, 5), dtype=np.float32)
    costs[:, 2, 2] = np.inf
    v = valid_cells(costs, (5, 5))
    assert not v[2, 2] and v.sum() == 24
    assert not valid_cells(np.full((8, 1, 1), 1.0, np.float32), (1, 1)).any()  # no move on the grid


def test_landmark_tables_equal_scipy_and_bounds_are_admissible():
    rng = np.random.default_rng(21)
    h, w = 24, 30
    costs = random_costs(rng, h, w)
    lm = Landmarks.build(costs, (h, w), 6, progress=False, threads=2)
    g = directed_csr(costs)
    fwd_ref = scipy_dijkstra(g, indices=lm.cells)
    rev_ref = scipy_dijkstra(g.T.tocsr(), indices=lm.cells)
    assert lm.fwd.shape == (6, h * w)
    assert lm.fwd_cells.shape == (n_qblocks((h, w)), 6, K.QCELLS)
    assert lm.nbytes == 2 * lm.fwd_cells.size * 2 + lm.quant.nbytes
    assert lm.finite_max() == max(float(r[np.isfinite(r)].max()) for r in (fwd_ref, rev_ref))
    for reverse, ref in ((False, fwd_ref), (True, rev_ref)):
        lo, hi = lm.distance_range(reverse)
        # every quantized entry brackets scipy's distance, one quantum wide; +inf alike
        assert np.array_equal(np.isinf(lo), np.isinf(ref))
        assert np.array_equal(np.isinf(hi), np.isinf(ref))
        fin = np.isfinite(ref)
        assert np.all(lo[fin] <= ref[fin]) and np.all(ref[fin] <= hi[fin])
        # one quantum wide, and no wider than the largest step the tables record
        assert np.all(hi[fin] - lo[fin] <= lm.quantum_max() * (1 + 1e-9))
        assert lm.quantum_max() <= lm.finite_max() / K.QMAX
    # h(v) <= d(v, t) for every v and several t, with +inf only where t is unreachable
    dist = scipy_dijkstra(g)
    for t in rng.integers(0, h * w, 6):
        every = np.arange(lm.n_landmarks)
        ft = K.table_row(lm.fwd_cells, t, w, lm.quant, 0, False)
        rt = K.table_row(lm.rev_cells, t, w, lm.quant, 1, True)
        hv = np.array([K._alt_h(v, w, lm.fwd_cells, lm.rev_cells, lm.quant, every, ft, rt)
                       for v in range(h * w)])
        assert np.all(hv <= dist[:, t] + 1e-12)
        assert np.any((hv > 0) & np.isfinite(hv))


@pytest.mark.parametrize("shape", [(24, 30), (32, 48), (5, 70), (17, 16)])
def test_tables_are_laid_out_by_block_with_the_grid_edge_unreached(shape):
    """Every cell has its own slot of its block, the kernels and ``cell_slots`` agree on
    it, and the slots of the last blocks that lie off the grid hold Q_UNREACHED."""
    h, w = shape
    blocks, slots = cell_slots(shape)
    assert blocks.shape == slots.shape == (h * w,)
    assert len(set(zip(blocks.tolist(), slots.tolist()))) == h * w  # one slot per cell
    assert slots.min() >= 0 and slots.max() < K.QCELLS
    assert all(K.qslot(v // w, v % w) == slots[v] and K.qblock(v // w, v % w, w) == blocks[v]
               for v in range(0, h * w, 7))
    # a patch of 4 x 8 cells shares one 64-byte line of a landmark's entries
    assert len({(blocks[v], slots[v] // 32) for v in (r * w + c for r in range(4)
                                                     for c in range(8) if r < h)}) == 1
    rng = np.random.default_rng(3)
    lm = Landmarks.build(random_costs(rng, h, w), shape, 2, progress=False, threads=1)
    off = np.ones(lm.fwd_cells.shape, dtype=bool)
    off[blocks, :, slots] = False
    for tab in (lm.fwd_cells, lm.rev_cells):
        assert np.all(tab[off] == K.Q_UNREACHED)
    want = lm.distance_range()[0][:, 5]
    assert np.array_equal(K.table_row(lm.fwd_cells, 5, w, lm.quant, 0, False), want)


@pytest.mark.parametrize("active", [None, 2])
def test_alt_is_exact_and_expands_less(dem_crop, active):
    """With all 8 landmarks, and with the 2 that bound each query's trip best."""
    costs, lb = dem_crop
    h, w = costs.shape[1:]
    lm = Landmarks.build(costs, (h, w), 8, progress=False)
    g = directed_csr(costs)
    rng = np.random.default_rng(5)
    fewer = 0
    for start, goal in random_queries(rng, costs, 20):
        plain = astar(costs, (h, w), start, goal, **lb)
        alt = astar(costs, (h, w), start, goal, landmarks=lm, active_landmarks=active, **lb)
        ref = scipy_dijkstra(g, indices=start[0] * w + start[1])[goal[0] * w + goal[1]]
        assert alt.status == plain.status
        if alt.status == "EXACT":
            assert alt.cost == pytest.approx(ref, rel=1e-9)
            assert_valid_path(costs, alt, start, goal)
            fewer += alt.expansions < plain.expansions
    assert fewer >= 10


def test_stale_tables_from_lower_costs_stay_exact(dem_crop):
    costs, lb = dem_crop
    h, w = costs.shape[1:]
    lm = Landmarks.build(costs, (h, w), 8, progress=False)
    rng = np.random.default_rng(8)
    raised = (costs * rng.uniform(1.0, 1.5, costs.shape)).astype(np.float32)
    raised[:, 30:40, 20:60] = np.inf  # a blockage
    raised = np.maximum(raised, costs)
    g = directed_csr(raised)
    mask = np.ones((h, w), dtype=bool)
    mask[:, :5] = False
    gm = directed_csr(raised, mask)
    n_exact = 0
    for start, goal in random_queries(rng, costs, 25):
        ref = scipy_dijkstra(g, indices=start[0] * w + start[1])[goal[0] * w + goal[1]]
        res = astar(raised, (h, w), start, goal, landmarks=lm, **lb)
        if np.isfinite(ref) and start != goal:
            n_exact += 1
            assert res.status == "EXACT" and res.cost == pytest.approx(ref, rel=1e-9)
            assert_valid_path(raised, res, start, goal)
        refm = scipy_dijkstra(gm, indices=start[0] * w + start[1])[goal[0] * w + goal[1]]
        resm = astar(raised, (h, w), start, goal, landmarks=lm, mask=mask, **lb)
        if resm.status == "EXACT" and start != goal:
            assert resm.cost == pytest.approx(refm, rel=1e-9)
        elif start != goal:
            assert refm == np.inf or resm.status.startswith("INVALID")
    assert n_exact >= 15


def test_landmarks_save_load_roundtrip(tmp_path):
    rng = np.random.default_rng(2)
    costs = random_costs(rng, 12, 16)
    lm = Landmarks.build(costs, (12, 16), 4, progress=False, meta={"agent": "jackal"})
    path = tmp_path / "lm.npz"
    lm.save(path)
    back = Landmarks.load(path, (12, 16))
    np.testing.assert_array_equal(back.cells, lm.cells)
    np.testing.assert_array_equal(back.fwd_cells, lm.fwd_cells)
    np.testing.assert_array_equal(back.rev_cells, lm.rev_cells)
    np.testing.assert_array_equal(back.quant, lm.quant)
    assert back.meta == lm.meta and back.meta["agent"] == "jackal" and back.shape == (12, 16)
    finite = np.concatenate([lm.fwd.ravel(), lm.rev.ravel()])
    assert back.finite_max() == lm.finite_max() >= float(finite[np.isfinite(finite)].max())
    with pytest.raises(InputError, match="expected"):
        Landmarks.load(path, (16, 12))
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="cannot read"):
        Landmarks.load(tmp_path / "junk.npz")


def test_dijkstra_wrapper_forward_and_reverse():
    rng = np.random.default_rng(12)
    costs = random_costs(rng, 15, 18)
    g = directed_csr(costs)
    d = dijkstra(costs, (15, 18), (7, 9))
    np.testing.assert_allclose(d.ravel(), scipy_dijkstra(g, indices=7 * 18 + 9), rtol=1e-12)
    d = dijkstra(costs, (15, 18), (7, 9), reverse=True)
    np.testing.assert_allclose(d.ravel(), scipy_dijkstra(g.T.tocsr(), indices=7 * 18 + 9), rtol=1e-12)


# ----------------------------------------------------------------------------- properties


@st.composite
def small_grids(draw):
    h = draw(st.integers(1, 7))
    w = draw(st.integers(2, 7))
    seed = draw(st.integers(0, 2**32 - 1))
    p_inf = draw(st.sampled_from([0.0, 0.2, 0.5]))
    rng = np.random.default_rng(seed)
    costs = rng.choice(np.array([0.35, 0.5, 1.0, 2.0, 7.5], np.float32), (8, h, w))
    costs = (costs * DIR_LEN[:, None, None]).astype(np.float32)
    costs[rng.random((8, h, w)) < p_inf] = np.inf
    start = (draw(st.integers(0, h - 1)), draw(st.integers(0, w - 1)))
    goal = (draw(st.integers(0, h - 1)), draw(st.integers(0, w - 1)))
    use_mask = draw(st.booleans())
    mask = rng.random((h, w)) < 0.8 if use_mask else None
    return costs, start, goal, mask


@settings(max_examples=150, deadline=None)
@given(small_grids())
def test_property_astar_is_exact_and_paths_are_valid(case):
    costs, start, goal, mask = case
    h, w = costs.shape[1:]
    g = directed_csr(costs, mask)
    ref = scipy_dijkstra(g, indices=start[0] * w + start[1])[goal[0] * w + goal[1]]
    res = astar(costs, (h, w), start, goal, mask=mask, **LB)
    if res.status == "EXACT":
        assert res.cost == pytest.approx(ref, rel=1e-9, abs=1e-12)
        assert_valid_path(costs, res, start, goal, mask)
    elif start == goal:  # a trivial path, unless the cell is unusable
        assert res.status in ("INVALID_START", "INVALID_GOAL")
    else:
        assert ref == np.inf
        assert res.status in ("NO_PATH", "INVALID_START", "INVALID_GOAL")
    back = astar(costs, (h, w), goal, start, mask=mask, **LB)
    ref_back = scipy_dijkstra(g, indices=goal[0] * w + goal[1])[start[0] * w + start[1]]
    if start != goal:
        assert (back.status == "EXACT") == bool(np.isfinite(ref_back))


@settings(max_examples=40, deadline=None)
@given(small_grids(), st.integers(1, 6), st.floats(1.0, 2.0))
def test_property_alt_with_stale_tables_is_exact(case, n_landmarks, rise):
    costs, start, goal, mask = case
    h, w = costs.shape[1:]
    assume(valid_cells(costs, (h, w)).any())
    lm = Landmarks.build(costs, (h, w), n_landmarks, progress=False, threads=1)
    raised = (costs * np.float32(rise)).astype(np.float32)
    ref = scipy_dijkstra(directed_csr(raised, mask), indices=start[0] * w + start[1])[goal[0] * w + goal[1]]
    res = astar(raised, (h, w), start, goal, mask=mask, landmarks=lm, **LB)
    if res.status == "EXACT":
        assert res.cost == pytest.approx(ref, rel=1e-9, abs=1e-12)
    elif start != goal:
        assert ref == np.inf


def test_doctest_example():
    import doctest

    import planner.search

    assert doctest.testmod(planner.search).failed == 0
