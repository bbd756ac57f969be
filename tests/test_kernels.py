"""Search and corridor kernels against independent references (scipy, brute force)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra as scipy_dijkstra

from hophy_store.grid import DIRS
from planner.kernels import corridor as C
from planner.kernels import search as K


def directed_csr(costs: np.ndarray, mask: np.ndarray | None = None) -> csr_matrix:
    """The directed move graph of ``costs`` (8, H, W) as a scipy CSR matrix (float64)."""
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
    costs = rng.uniform(0.35, 3.0, (8, h, w)).astype(np.float32)
    costs[rng.random((8, h, w)) < p_inf] = np.inf
    wall = rng.integers(1, w - 1)
    costs[:, :, wall] = np.where(rng.random(h) < 0.8, np.inf, costs[:, :, wall])
    return costs


NO_MASK = np.empty(0, dtype=np.uint8)


# ----------------------------------------------------------------------------- heap


def test_heap_sorts_like_numpy():
    rng = np.random.default_rng(1)
    keys = rng.integers(0, 2**63, 5000, dtype=np.int64).astype(np.uint64)
    heap = np.empty(4, dtype=np.uint64)  # forces several reallocations
    for i, k in enumerate(keys):
        heap = K._heap_push(heap, i, k)
    out = [K._heap_pop(heap, n) for n in range(len(keys), 0, -1)]
    np.testing.assert_array_equal(np.array(out, dtype=np.uint64), np.sort(keys))


def test_key_rounds_down_and_orders():
    buf = np.zeros(1, dtype=np.float32)
    bits = buf.view(np.uint32)
    rng = np.random.default_rng(2)
    fs = np.sort(rng.uniform(0, 1e4, 2000))
    keys = [K._key(f, 7, buf, bits) for f in fs]
    assert all(a <= b for a, b in zip(keys, keys[1:], strict=False))
    for f, key in zip(fs, keys, strict=True):
        v = K._key_value(key, buf, bits)
        assert v <= f and f - v <= 2 * np.spacing(np.float32(f))
        assert int(key) & 0xFFFFFFFF == 7


# ----------------------------------------------------------------------------- Dijkstra


def _buckets(layout, h, w, src, mask, reverse):
    lo, hi = K.finite_cost_range(layout)
    return K._dijkstra_buckets(layout, h, w, src, mask, reverse, lo, hi)


def assert_one_to_all_like_scipy(kernel, costs: np.ndarray, src: int, reverse: bool) -> None:
    """``kernel`` (a one-to-all search on a search layout) from ``src`` equals scipy's
    Dijkstra on the same directed graph (reversed for ``reverse``)."""
    _, h, w = costs.shape
    layout = K.search_layout(costs.reshape(8, -1), h, w, reverse)
    got = kernel(layout, h, w, np.array([src]), NO_MASK, reverse)
    g = directed_csr(costs)
    ref = scipy_dijkstra(g.T.tocsr() if reverse else g, indices=src)
    np.testing.assert_array_equal(np.isinf(got), np.isinf(ref))
    fin = np.isfinite(ref)
    np.testing.assert_allclose(got[fin], ref[fin], rtol=1e-12)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("reverse", [False, True])
@pytest.mark.parametrize("kernel", [K.dijkstra, K._dijkstra_heap, _buckets])
def test_dijkstra_matches_scipy(seed, reverse, kernel):
    rng = np.random.default_rng(seed)
    h, w = 23, 31
    costs = random_costs(rng, h, w)
    assert_one_to_all_like_scipy(kernel, costs, int(rng.integers(0, h * w)), reverse)


def test_dijkstra_masked_and_multi_source():
    rng = np.random.default_rng(5)
    h, w = 20, 20
    costs = random_costs(rng, h, w, 0.05)
    mask = rng.random((h, w)) < 0.7
    srcs = np.flatnonzero(mask.ravel())[:3]
    got = K.dijkstra(K.search_layout(costs.reshape(8, -1), h, w, False), h, w, srcs,
                     mask.ravel().view(np.uint8), False)
    ref = scipy_dijkstra(directed_csr(costs, mask), indices=srcs, min_only=True)
    np.testing.assert_array_equal(np.isinf(got), np.isinf(ref))
    fin = np.isfinite(ref)
    np.testing.assert_allclose(got[fin], ref[fin], rtol=1e-12)
    assert np.all(np.isinf(got[~mask.ravel()]))


def test_dijkstra_wide_cost_range_uses_the_heap_and_stays_exact():
    rng = np.random.default_rng(8)
    h, w = 30, 30
    costs = random_costs(rng, h, w)
    costs[0, :5, :5] = 1e-4  # max / min far above MAX_BUCKETS
    lo, hi = K.finite_cost_range(costs.reshape(8, -1))
    assert hi / lo > K.MAX_BUCKETS
    got = K.dijkstra(K.search_layout(costs.reshape(8, -1), h, w, False), h, w, np.array([0]),
                     NO_MASK, False)
    ref = scipy_dijkstra(directed_csr(costs), indices=0)
    np.testing.assert_allclose(got, ref, rtol=1e-12)


@pytest.mark.parametrize("reverse", [False, True])
def test_dijkstra_buckets_grow_past_their_first_size(reverse):
    """A 600 x 600 grid where every move costs about the same, diagonals too: a bucket then
    holds a whole square ring of cells (8 r of them at r moves), far more than a bucket's
    first allocation, and the distances stay exact."""
    rng = np.random.default_rng(11)
    h, w = 600, 600
    costs = rng.uniform(1.0, 1.001, (8, h, w)).astype(np.float32)
    costs[:, 200:400, 450] = np.inf  # a wall to go around
    assert_one_to_all_like_scipy(_buckets, costs, (h // 2) * w + w // 2, reverse)


def _unit_below_one_bucket() -> float:
    """A float32 cost ``c`` whose float64 ``c * (1 / c)`` rounds below 1: with ``c`` the
    bucket width, a move of cost ``c`` from a distance on a bucket's edge can round into the
    bucket it leaves."""
    for x in np.linspace(0.05, 3.0, 4000):
        c = float(np.float32(x))
        if c * (1.0 / c) < 1.0:
            return c
    raise AssertionError("no such float32 cost in the range scanned")


@pytest.mark.parametrize("reverse", [False, True])
def test_dijkstra_buckets_exact_when_rounding_keeps_a_move_in_its_bucket(reverse):
    """Every cost one or two widths, the width a float whose reciprocal rounds down: many
    moves then land, by rounding, in the bucket being drained (drained again before the
    next), and entries left behind in later buckets are stale.  The distances must still be
    exact."""
    unit = _unit_below_one_bucket()
    rng = np.random.default_rng(12)
    h, w = 40, 50
    costs = (np.float32(unit) * rng.integers(1, 3, (8, h, w))).astype(np.float32)
    costs[rng.random((8, h, w)) < 0.05] = np.inf
    src = (h // 2) * w + w // 3
    layout = K.search_layout(costs.reshape(8, -1), h, w, reverse)
    ref = scipy_dijkstra(directed_csr(costs).T.tocsr() if reverse else directed_csr(costs),
                         indices=src)
    inv = 1.0 / float(np.float32(unit))
    kept = 0  # moves out of a cell at its exact distance that round into its own bucket
    for k in range(8):
        u = np.flatnonzero(np.isfinite(layout[:, k]) & np.isfinite(ref))
        dv = ref[u] + layout[u, k].astype(np.float64)
        kept += int(np.sum(np.floor(dv * inv) <= np.floor(ref[u] * inv)))
    assert kept > 0, "the case does not exercise moves kept in their bucket"
    assert_one_to_all_like_scipy(_buckets, costs, src, reverse)


def test_dijkstra_refuses_a_layout_with_moves_off_the_grid():
    h, w = 6, 7
    costs = np.ones((8, h, w), dtype=np.float32)
    unguarded = np.ascontiguousarray(costs.reshape(8, -1).T)  # (H*W, 8), every move finite
    with pytest.raises(ValueError, match="search_layout"):
        K.dijkstra(unguarded, h, w, np.array([0]), NO_MASK, False)


def test_dijkstra_exact_with_near_ties():
    """Costs a few float32 ulps apart: the float32 heap keys cannot order them, the
    float64 distances (with reopening) must still be exact."""
    rng = np.random.default_rng(6)
    h, w = 60, 60
    base = np.float32(10.0)
    steps = rng.integers(0, 4, (8, h, w)).astype(np.float32)
    costs = (base + steps * np.spacing(base)).astype(np.float32)
    got = K.dijkstra(K.search_layout(costs.reshape(8, -1), h, w, False), h, w, np.array([0]),
                     NO_MASK, False)
    ref = scipy_dijkstra(directed_csr(costs), indices=0)
    np.testing.assert_allclose(got, ref, rtol=1e-13)


# ----------------------------------------------------------------------------- paths


def test_trace_path_and_path_cost():
    w = 5
    parent = np.full(25, -1, dtype=np.int8)
    # 0 -> 6 (SE, k=3) -> 7 (E, k=2) -> 2 (N, k=0)
    parent[6], parent[7], parent[2] = 3, 2, 0
    path = K.trace_path(2, w, parent)
    np.testing.assert_array_equal(path, [0, 6, 7, 2])
    costs = np.arange(8 * 25, dtype=np.float32).reshape(8, 25)
    assert K.path_cost(costs, w, path) == costs[3, 0] + costs[2, 6] + costs[0, 7]
    assert K.path_cost(costs, w, np.array([0, 2])) == np.inf  # not a move


# ----------------------------------------------------------------------------- corridors


def _dist_to_polyline(shape, route):
    rr, cc = np.mgrid[: shape[0], : shape[1]].astype(np.float64)
    best = np.full(shape, np.inf)
    pts = route.astype(np.float64)
    for (r0, c0), (r1, c1) in zip(pts[:-1], pts[1:], strict=True):
        dr, dc = r1 - r0, c1 - c0
        L2 = dr * dr + dc * dc
        t = np.zeros(shape) if L2 == 0 else np.clip(((rr - r0) * dr + (cc - c0) * dc) / L2, 0, 1)
        best = np.minimum(best, np.hypot(rr - (r0 + t * dr), cc - (c0 + t * dc)))
    return best


@pytest.mark.parametrize("radius", [1, 3, 8, 25])
def test_polyline_corridor_within_one_cell_of_exact(radius):
    shape = (60, 70)
    route = np.array([[5, 5], [20, 40], [50, 45], [50, 60]])
    bbox, sub = C.polyline_corridor(route, radius, shape)
    mask = C.full_mask(bbox, sub, shape)
    d = _dist_to_polyline(shape, route)
    assert mask[d <= radius - 0.5].all()
    assert not mask[d > radius + (2 if radius >= 4 else 1)].any()
    assert mask[route[:, 0], route[:, 1]].all()


def test_polyline_corridor_of_a_pixel_route():
    """A wiggly route with one vertex per cell (as A* returns): simplified, same guarantee."""
    rng = np.random.default_rng(0)
    shape = (120, 200)
    steps = np.stack([rng.integers(-1, 2, 300), np.ones(300, dtype=np.int64)], axis=1)[:190]
    route = np.cumsum(np.vstack([[60, 5], steps]), axis=0)
    radius = 12
    bbox, sub = C.polyline_corridor(route, radius, shape)
    mask = C.full_mask(bbox, sub, shape)
    d = _dist_to_polyline(shape, route)
    assert mask[d <= radius - 0.5].all()
    assert not mask[d > radius + 2].any()


def test_polyline_corridor_single_point_and_edges():
    shape = (10, 10)
    bbox, sub = C.polyline_corridor(np.array([[0, 0], [0, 0]]), 2, shape)
    assert bbox == (0, 0, 3, 3)
    mask = C.full_mask(bbox, sub, shape)
    rr, cc = np.mgrid[:10, :10]
    np.testing.assert_array_equal(mask, rr**2 + cc**2 <= 4)


def test_cells_corridor_is_exact_euclidean():
    rng = np.random.default_rng(3)
    shape = (40, 50)
    cells = np.stack([rng.integers(0, 40, 6), rng.integers(0, 50, 6)], axis=1)
    bbox, sub = C.cells_corridor(cells, 5.5, shape)
    mask = C.full_mask(bbox, sub, shape)
    rr, cc = np.mgrid[:40, :50]
    d2 = np.min([(rr - r) ** 2 + (cc - c) ** 2 for r, c in cells], axis=0)
    np.testing.assert_array_equal(mask, d2 <= 5.5**2)


def test_node_corridor_matches_brute_force():
    rng = np.random.default_rng(4)
    shape = (30, 40)
    node_of_cell = (rng.integers(0, 12, (6, 8)).repeat(5, 0).repeat(5, 1)).astype(np.int32)
    node_of_cell[0, :] = -1
    ids = np.array([2, 7])
    bbox, sub = C.node_corridor(node_of_cell, ids, 3.0)
    mask = C.full_mask(bbox, sub, shape)
    member = np.isin(node_of_cell, ids)
    rr, cc = np.mgrid[:30, :40]
    mr, mc = np.nonzero(member)
    d2 = np.min((rr[..., None] - mr) ** 2 + (cc[..., None] - mc) ** 2, axis=-1)
    np.testing.assert_array_equal(mask, d2 <= 9)
    empty_bbox, empty = C.node_corridor(node_of_cell, np.array([99]), 3.0)
    assert empty_bbox == (0, 0, 0, 0) and empty.size == 0


def _tiles_near_reference(cells, h, w, t, ntx, nty):
    r, c = np.divmod(cells, w)
    ref = np.zeros(ntx * nty, dtype=bool)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            rr = np.clip(r + dr, 0, h - 1)
            cc = np.clip(c + dc, 0, w - 1)
            ref[(rr // t) * ntx + cc // t] = True
    return ref


@pytest.mark.parametrize("seed", range(4))
def test_mark_tiles_near_matches_a_dilation(seed):
    """Tiles within one cell of the cells, against a brute-force 3 x 3 dilation; sorted runs
    (the fast path along rows), shuffled ids and tiles of one cell."""
    from planner.kernels.layers import mark_tiles_near

    rng = np.random.default_rng(seed)
    for _ in range(60):
        h, w, t = (int(rng.integers(1, 40)), int(rng.integers(1, 40)), int(rng.integers(1, 9)))
        ntx, nty = (w + t - 1) // t, (h + t - 1) // t
        cells = np.sort(rng.choice(h * w, int(rng.integers(0, h * w + 1)), replace=False))
        for ids in (cells, rng.permutation(cells)):
            hit = np.zeros(ntx * nty, dtype=bool)
            mark_tiles_near(ids.astype(np.int64), h, w, t, ntx, hit)
            assert np.array_equal(hit, _tiles_near_reference(ids, h, w, t, ntx, nty))


@pytest.mark.parametrize("seed", range(3))
def test_node_tile_index_matches_a_dilation(seed):
    """Each node's tiles are the tiles a 3 x 3 dilation of its cells reaches (brute force per
    node), on random label grids with cells outside every node (-1)."""
    from scipy.ndimage import binary_dilation

    from planner.costbank import node_tile_index

    rng = np.random.default_rng(seed)
    for _ in range(20):
        h, w, t = (int(rng.integers(1, 50)), int(rng.integers(1, 50)), int(rng.integers(1, 12)))
        labels = rng.integers(-1, int(rng.integers(1, 12)), size=(h, w)).astype(np.int32)
        ptr, tiles = node_tile_index(labels, t)
        ntx = (w + t - 1) // t
        for v in range(int(labels.max()) + 1):
            near = binary_dilation(labels == v, structure=np.ones((3, 3), bool))
            rr, cc = np.nonzero(near)
            want = np.unique((rr // t) * ntx + cc // t)
            assert np.array_equal(np.sort(tiles[ptr[v]:ptr[v + 1]]), want), (h, w, t, v)
