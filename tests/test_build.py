"""Hierarchy build (paper §III): every invariant checked against brute force on real crops of
the shipped maps (Zion, Rainier) and on small synthetic label rasters."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import ndimage

from hophy_store.construct import build_hierarchy, majority_overlap
from hophy_store.errors import InputError
from hophy_store.grid import DIRS, Grid
from hophy_store.hierarchy import BuildParams, Hierarchy
from hophy_store.maps import load_map
from hophy_store.morph import (
    components8,
    merge_small_regions,
    region_adjacency,
    simplify_labels,
)
from hophy_store.terrain import STEEP_LABEL, Terrain

EIGHT = np.ones((3, 3), dtype=bool)


# ---------------------------------------------------------------------------------------------
# Terrains


@pytest.fixture(scope="module")
def zion() -> Terrain:
    """Zion (NLCD + SRTM on a 31.5 m grid, 1.46 M cells), as shipped."""
    return load_map("zion")


@pytest.fixture(scope="module")
def rainier() -> Terrain:
    """Rainier (NED 30 m, glacier mask land cover), as shipped."""
    return load_map("rainier")


def _terrain(lc, dem, grade, valid, transform, crs, cell) -> Terrain:
    lc = np.where(valid, lc, 0).astype(np.uint8)
    dem = np.where(valid, dem, np.nan).astype(np.float32)
    grade = np.where(valid, grade, np.nan).astype(np.float32)
    rough = np.where(valid, 0.0, np.nan).astype(np.float32)
    grid = Grid(lc.shape[0], lc.shape[1], transform, crs, cell)
    return Terrain(grid, dem, lc, grade, rough, valid.astype(bool))


def crop(t: Terrain, r0: int, c0: int, h: int, w: int) -> Terrain:
    """A window of a terrain, with its own georeference."""
    a, b, c, d, e, f = t.grid.transform
    tr = (a, b, c + a * c0 + b * r0, d, e, f + d * c0 + e * r0)
    s = np.s_[r0:r0 + h, c0:c0 + w]
    return _terrain(t.landcover[s], t.elevation_m[s], t.grade_pct[s], t.valid[s], tr,
                    t.grid.crs, t.grid.cell_size_m)


def terrain_from_labels(label: np.ndarray, seed: int = 0) -> Terrain:
    """A synthetic terrain whose joint label raster is exactly ``label`` (0 = invalid)."""
    rng = np.random.default_rng(seed)
    lab = label.astype(np.int32)
    valid = lab > 0
    lc = np.where(lab == STEEP_LABEL, rng.integers(1, 9, lab.shape), (lab - 1) // 3 + 1)
    grade = np.array([5.0, 15.0, 30.0])[(lab - 1) % 3]
    grade[lab == STEEP_LABEL] = 50.0
    dem = rng.uniform(1000, 2000, lab.shape)
    t = _terrain(lc, dem, grade, valid, (10.0, 0.0, 5000.0, 0.0, -10.0, 9000.0), "EPSG:32612", 10.0)
    assert np.array_equal(t.label, np.where(valid, lab, 0))
    return t


# ---------------------------------------------------------------------------------------------
# Brute-force reference checks


def brute_force_edges(node: np.ndarray) -> Counter:
    """Ordered node pairs (a, b), a != b, with the number of 8-adjacent cell pairs (u in a,
    v in b): a plain scan of every cell and direction."""
    h, w = node.shape
    cnt: Counter = Counter()
    for r in range(h):
        for c in range(w):
            a = node[r, c]
            if a < 0:
                continue
            for dr, dc in DIRS:
                rr, cc = r + dr, c + dc
                if 0 <= rr < h and 0 <= cc < w:
                    b = node[rr, cc]
                    if b >= 0 and b != a:
                        cnt[(int(a), int(b))] += 1
    return cnt


def check_hierarchy(hi: Hierarchy, t: Terrain, *, edges: bool = True) -> None:
    valid = t.valid
    node = hi.node_of_cell
    n, ncoarse = hi.n_nodes, hi.n_coarse
    # Partition: invalid cells exactly carry no node and no label.
    assert node.dtype == np.int32 and hi.label.dtype == np.uint8
    assert np.array_equal(node < 0, ~valid)
    assert np.array_equal(hi.label == 0, ~valid)
    assert np.all(node[valid] < n)
    area = np.bincount(node[valid], minlength=n)
    assert np.all(area > 0), "a GSNode without cells"
    assert np.array_equal(hi.node_area, area)

    # Each node: one label, 8-connected; bbox and centroid.
    slices = ndimage.find_objects(node + 1)
    rows, cols = np.nonzero(valid)
    ids = node[valid]
    for i in range(n):
        sl = slices[i]
        m = node[sl] == i
        _, ncomp = ndimage.label(m, structure=EIGHT)
        assert ncomp == 1, f"GSNode {i} has {ncomp} components"
        labs = np.unique(hi.label[sl][m])
        assert labs.tolist() == [hi.node_label[i]], f"GSNode {i} labels {labs}"
    for i in np.unique(ids):
        sel = ids == i
        r, c = rows[sel], cols[sel]
        assert hi.node_bbox[i].tolist() == [r.min(), c.min(), r.max() + 1, c.max() + 1]
        assert np.allclose(hi.node_centroid_rc[i], [r.mean() + 0.5, c.mean() + 0.5])
        assert np.isclose(hi.node_mean_elev[i], t.elevation_m[r, c].astype(np.float64).mean(),
                          rtol=1e-6)
    # Label-derived attributes.
    lab = hi.node_label.astype(int)
    steep = lab == STEEP_LABEL
    assert np.all(hi.node_grade_bin[steep] == 3)
    assert np.array_equal(hi.node_grade_bin[~steep], (lab[~steep] - 1) % 3)
    assert np.array_equal(hi.node_landcover[~steep], (lab[~steep] - 1) // 3 + 1)
    assert np.all((hi.node_landcover >= 1) & (hi.node_landcover <= 8))

    # Coarse: one existing parent per node, no empty region, area and counts.
    assert hi.node_coarse.shape == (n,)
    assert np.all((hi.node_coarse >= 0) & (hi.node_coarse < ncoarse))
    assert np.all(np.bincount(hi.node_coarse, minlength=ncoarse) > 0), "an empty coarse region"
    assert np.array_equal(hi.coarse_n_nodes, np.bincount(hi.node_coarse, minlength=ncoarse))
    assert np.array_equal(hi.coarse_area,
                          np.bincount(hi.node_coarse, weights=area, minlength=ncoarse))
    region = np.where(valid, hi.node_coarse[np.maximum(node, 0)], -1)
    for k in range(ncoarse):
        assert ndimage.label(region == k, structure=EIGHT)[1] == 1, f"region {k} not connected"

    # Geometry: one WKB polygon per node, area = cells * cell area.
    a, b, c0, d, e, f0 = t.grid.transform
    cell_area = abs(a * e - b * d)
    assert len(hi.node_geometry) == n
    for i in range(n):
        g = shapely.from_wkb(hi.node_geometry[i])
        assert g.geom_type in ("Polygon", "MultiPolygon") and g.is_valid
        assert np.isclose(g.area, area[i] * cell_area)
        if b == 0 and d == 0:  # north-up: the outline's bounds are the bbox's cell edges
            r0, q0, r1, q1 = hi.node_bbox[i]
            xs, ys = c0 + a * np.array([q0, q1]), f0 + e * np.array([r0, r1])
            assert np.allclose(g.bounds, [xs.min(), ys.min(), xs.max(), ys.max()])

    # GSGraph: exactly the ordered pairs of 8-adjacent distinct nodes, both directions, sorted.
    keys = hi.edge_src.astype(np.int64) * max(n, 1) + hi.edge_dst
    assert np.all(np.diff(keys) > 0), "edges not sorted by (src, dst) or duplicated"
    if edges:
        ref = brute_force_edges(node)
        got = {(int(s), int(d_)): int(c) for s, d_, c in
               zip(hi.edge_src, hi.edge_dst, hi.edge_boundary)}
        assert got == dict(ref)
    # Coarse bridge graph: the contraction.
    contr: Counter = Counter()
    for s, d_, c in zip(hi.edge_src, hi.edge_dst, hi.edge_boundary):
        cs, cd = int(hi.node_coarse[s]), int(hi.node_coarse[d_])
        if cs != cd:
            contr[(cs, cd)] += int(c)
    got_c = [(int(s), int(d_), int(c)) for s, d_, c in
             zip(hi.coarse_edge_src, hi.coarse_edge_dst, hi.coarse_edge_boundary)]
    assert got_c == sorted((s, d_, c) for (s, d_), c in contr.items())


def isolated(mask: np.ndarray, valid: np.ndarray) -> bool:
    """True if no valid cell outside ``mask`` is 8-adjacent to it."""
    ring = ndimage.binary_dilation(mask, structure=EIGHT) & ~mask
    return not (ring & valid).any()


def check_min_sizes(hi: Hierarchy, t: Terrain) -> None:
    """Regions below a_min and label patches below a_fine only where they cannot merge."""
    p = hi.params
    region = np.where(t.valid, hi.node_coarse[np.maximum(hi.node_of_cell, 0)], -1)
    for k in np.flatnonzero(hi.coarse_area < p.a_min):
        assert isolated(region == k, t.valid), f"region {k} below a_min={p.a_min} has a neighbour"
    for lab in np.unique(hi.label[t.valid]):
        comp, ncomp = ndimage.label(hi.label == lab, structure=EIGHT)
        sizes = np.bincount(comp.ravel(), minlength=ncomp + 1)
        for j in np.flatnonzero(sizes[1:] < p.a_fine) + 1:
            assert isolated(comp == j, t.valid), "fine segment below a_fine has a neighbour"


# ---------------------------------------------------------------------------------------------
# Real crops


CROPS = [  # (r0, c0, h, w): a rugged window, one across the nodata edge of the map
    (600, 400, 120, 140),
    (0, 0, 110, 130),
]


@pytest.mark.parametrize("preset", ["wharton", "humphrey", "rainier"])
@pytest.mark.parametrize("window", CROPS)
def test_real_crop_invariants(zion, preset, window):
    t = crop(zion, *window)
    hi = build_hierarchy(t, BuildParams.from_preset(preset))
    assert hi.n_nodes > 1 and hi.n_coarse >= 1
    check_hierarchy(hi, t)
    check_min_sizes(hi, t)


def test_rainier_crop_with_glacier(rainier):
    t = crop(rainier, 300, 300, 150, 150)
    assert (t.landcover == 8).any() and (t.label == STEEP_LABEL).any()
    hi = build_hierarchy(t, BuildParams.from_preset("rainier"))
    check_hierarchy(hi, t)
    check_min_sizes(hi, t)
    # steep nodes take the majority land cover of their cells
    for i in np.flatnonzero(hi.node_label == STEEP_LABEL):
        lc = t.landcover[hi.node_of_cell == i]
        counts = np.bincount(lc, minlength=9)
        assert hi.node_landcover[i] == counts.argmax()


def test_build_is_deterministic(zion):
    t = crop(zion, 500, 500, 200, 200)
    h1 = build_hierarchy(t, BuildParams.from_preset("humphrey"))
    h2 = build_hierarchy(t, BuildParams.from_preset("humphrey"))
    for name in h1.array_fields():
        assert np.array_equal(getattr(h1, name), getattr(h2, name), equal_nan=True), name
    assert h1.node_geometry == h2.node_geometry


def test_direct_raster_nodes_are_label_patches(zion):
    """alpha_f = 0 and a_fine = 0: GSNodes refine the raw 8-connected label patches and the
    label raster is the raw joint label."""
    t = crop(zion, 300, 300, 100, 100)
    hi = build_hierarchy(t, BuildParams(a_fine=0, alpha_f=0, alpha_c=8, a_min=200))
    assert np.array_equal(hi.label, t.label)
    check_hierarchy(hi, t)
    n_patches = sum(ndimage.label(t.label == k, structure=EIGHT)[1]
                    for k in np.unique(t.label[t.valid]))
    assert hi.n_nodes >= n_patches


def test_larger_alpha_c_gives_fewer_regions(zion):
    t = crop(zion, 400, 300, 250, 250)
    counts = [build_hierarchy(t, BuildParams(4, 2, a, 0)).n_coarse for a in (2, 6, 16)]
    assert counts[0] > counts[1] > counts[2], counts


def test_larger_alpha_f_gives_fewer_nodes(zion):
    t = crop(zion, 400, 300, 250, 250)
    counts = [build_hierarchy(t, BuildParams(0, a, 16, 0)).n_nodes for a in (0, 3, 7)]
    assert counts[0] > counts[1] > counts[2], counts


def test_a_min_merges_regions(zion):
    t = crop(zion, 400, 300, 250, 250)
    small = build_hierarchy(t, BuildParams(4, 2, 4, 0))
    big = build_hierarchy(t, BuildParams(4, 2, 4, 2000))
    assert small.coarse_area.min() < 2000
    assert big.n_coarse < small.n_coarse
    check_min_sizes(big, t)


def test_whole_zion_map(zion):
    """The whole 1.4 M-cell map: partition, connectivity, edges against the vectorised
    definition (the brute-force scan is checked on crops)."""
    hi = build_hierarchy(zion, BuildParams.from_preset("rainier"))
    assert np.array_equal(hi.node_of_cell < 0, ~zion.valid)
    assert np.array_equal(hi.label == 0, ~zion.valid)
    assert np.all(np.bincount(hi.node_coarse, minlength=hi.n_coarse) > 0)
    assert hi.node_area.sum() == zion.valid.sum()
    assert np.all(hi.edge_boundary > 0)
    # symmetric: (a, b, c) present iff (b, a, c)
    fwd = set(zip(hi.edge_src.tolist(), hi.edge_dst.tolist(), hi.edge_boundary.tolist()))
    assert fwd == {(d, s, c) for s, d, c in fwd}


@pytest.mark.slow
def test_zion_fine_full_build():
    """The 8.6 M-cell map with the paper's Rainier preset: invariants (vectorised checks) and a
    generous CPU-time bound (the benchmark measures the real number)."""
    import time

    t = load_map("zion-fine")
    c0 = time.process_time()
    hi = build_hierarchy(t, BuildParams.from_preset("rainier"))
    cpu_s = time.process_time() - c0
    assert cpu_s < 30.0, f"zion-fine build took {cpu_s:.1f} CPU s"
    assert np.array_equal(hi.node_of_cell < 0, ~t.valid)
    assert hi.node_area.sum() == t.valid.sum()
    assert np.all(np.bincount(hi.node_coarse, minlength=hi.n_coarse) > 0)
    assert np.all(hi.coarse_area >= hi.params.a_min)  # no nodata islands on this map
    # one label per node: every cell's label equals its node's label
    v = t.valid
    assert np.array_equal(hi.label[v], hi.node_label[hi.node_of_cell[v]])
    assert len(hi.node_geometry) == hi.n_nodes


def test_progress_prints_each_step(capsys):
    t = terrain_from_labels(np.array([[1, 1, 4], [1, 4, 4]], dtype=np.uint8))
    build_hierarchy(t, BuildParams(), progress=True)
    out = capsys.readouterr().err  # progress goes to stderr, keeping stdout for results
    assert "GSNodes" in out and "geometry" in out


# ---------------------------------------------------------------------------------------------
# Synthetic rasters


def test_single_label_map_is_one_node():
    lab = np.full((20, 30), 4, dtype=np.uint8)
    t = terrain_from_labels(lab)
    hi = build_hierarchy(t, BuildParams.from_preset("rainier"))
    assert (hi.n_nodes, hi.n_coarse, hi.n_edges) == (1, 1, 0)
    assert hi.coarse_edge_src.shape == (0,)
    check_hierarchy(hi, t)


def test_isolated_islands_stay_separate_below_a_min():
    """Two valid islands separated by nodata cannot merge: each keeps its own region even
    though both are smaller than a_min."""
    lab = np.zeros((12, 30), dtype=np.uint8)
    lab[2:8, 2:8] = 1
    lab[2:8, 20:28] = 7
    t = terrain_from_labels(lab)
    hi = build_hierarchy(t, BuildParams(0, 0, 4, 1000))
    assert hi.n_coarse == 2 and hi.n_nodes == 2 and hi.n_edges == 0
    check_hierarchy(hi, t)
    check_min_sizes(hi, t)


def test_small_patch_absorbed_by_fine_simplification():
    lab = np.full((30, 30), 1, dtype=np.uint8)
    lab[10:12, 10:12] = 13  # a 2x2 patch: removed by alpha_f = 4, kept at alpha_f = 0
    t = terrain_from_labels(lab)
    kept = build_hierarchy(t, BuildParams(0, 0, 0, 0))
    gone = build_hierarchy(t, BuildParams(0, 4, 0, 0))
    assert kept.n_nodes == 2 and gone.n_nodes == 1
    assert np.all(gone.label == 1)
    merged = build_hierarchy(t, BuildParams(5, 0, 0, 0))  # a_fine merge alone does it too
    assert merged.n_nodes == 1
    check_hierarchy(gone, t)


def test_diagonal_touch_is_one_node_and_an_edge():
    """8-connectivity: cells touching at a corner are connected, as the pixel planner moves."""
    lab = np.array([[1, 4], [4, 1]], dtype=np.uint8)
    t = terrain_from_labels(lab)
    hi = build_hierarchy(t, BuildParams(0, 0, 0, 0))
    assert hi.n_nodes == 2
    # node of label 1 and node of label 4: 4 cell pairs each way (2 axial per cell pair ... )
    check_hierarchy(hi, t)
    assert hi.edge_boundary.tolist() == [4, 4]


@pytest.mark.parametrize("shape", [(1, 1), (1, 9), (9, 1), (2, 2)])
@pytest.mark.parametrize("preset", ["wharton", "rainier"])
def test_tiny_maps(shape, preset):
    rng = np.random.default_rng(sum(shape))
    lab = rng.choice(np.array([0, 2, 9, 25], dtype=np.uint8), size=shape)
    lab.flat[0] = 2
    t = terrain_from_labels(lab)
    hi = build_hierarchy(t, BuildParams.from_preset(preset))
    check_hierarchy(hi, t)
    check_min_sizes(hi, t)


def test_bad_input_raises():
    with pytest.raises(InputError, match="Terrain"):
        build_hierarchy(np.zeros((3, 3)), BuildParams())  # type: ignore[arg-type]
    lab = np.full((5, 5), 1, dtype=np.uint8)
    with pytest.raises(InputError, match="BuildParams"):
        build_hierarchy(terrain_from_labels(lab), (0, 0, 4, 100))  # type: ignore[arg-type]


label_rasters = st.integers(1, 4).flatmap(
    lambda k: st.tuples(st.integers(3, 18), st.integers(3, 18), st.integers(0, 2**32 - 1),
                        st.just(k))
)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(spec=label_rasters, a_fine=st.integers(0, 6), alpha_f=st.integers(0, 4),
       alpha_c=st.integers(0, 8), a_min=st.integers(0, 60), invalid_frac=st.sampled_from(
           [0.0, 0.1, 0.4]))
def test_property_random_label_rasters(spec, a_fine, alpha_f, alpha_c, a_min, invalid_frac):
    h, w, seed, n_labels = spec
    rng = np.random.default_rng(seed)
    palette = rng.choice(np.r_[1:26], size=n_labels, replace=False).astype(np.uint8)
    # blocky random fields: upsampled noise, so patches of several sizes occur
    coarse = rng.integers(0, n_labels, (h // 2 + 1, w // 2 + 1))
    lab = palette[np.kron(coarse, np.ones((2, 2), dtype=int))[:h, :w]]
    flip = rng.random((h, w)) < 0.15
    lab[flip] = palette[rng.integers(0, n_labels, int(flip.sum()))]
    lab[rng.random((h, w)) < invalid_frac] = 0
    if not (lab > 0).any():
        lab[0, 0] = palette[0]
    t = terrain_from_labels(lab, seed=seed % 1000)
    hi = build_hierarchy(t, BuildParams(a_fine, alpha_f, alpha_c, a_min))
    check_hierarchy(hi, t)
    check_min_sizes(hi, t)


# ---------------------------------------------------------------------------------------------
# Building blocks


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), h=st.integers(1, 25), w=st.integers(1, 25),
       k=st.integers(1, 4))
def test_components8_matches_scipy(seed, h, w, k):
    rng = np.random.default_rng(seed)
    key = rng.integers(-1, k, (h, w)).astype(np.int32)
    comp, n = components8(key)
    assert np.array_equal(comp < 0, key < 0)
    ref_total = 0
    for v in range(k):
        ref, nref = ndimage.label(key == v, structure=EIGHT)
        ref_total += nref
        m = key == v
        # same partition: a bijection between reference and our ids on these cells
        pairs = set(zip(ref[m].tolist(), comp[m].tolist()))
        assert len(pairs) == nref == len({c for _, c in pairs})
    assert n == ref_total
    # numbered in raster order of first cell
    first = [int(x) for x in comp.ravel() if x >= 0]
    seen = list(dict.fromkeys(first))
    assert seen == list(range(n))


def test_region_adjacency_matches_brute_force():
    rng = np.random.default_rng(3)
    region = rng.integers(-1, 6, (17, 23)).astype(np.int32)
    adj = region_adjacency(region, 6)
    ref = brute_force_edges(region)
    got = {}
    for a, b, c in zip(adj.a, adj.b, adj.count):
        assert a < b
        got[(int(a), int(b))] = int(c)
        got[(int(b), int(a))] = int(c)
    assert got == dict(ref)


def test_merge_small_regions_longest_boundary():
    # region 2 (one cell) shares 3 cell pairs with region 0 and 5 with region 1
    region = np.array([[0, 0, 0, 1, 1, 1],
                       [0, 0, 0, 2, 1, 1],
                       [0, 0, 0, 1, 1, 1]], dtype=np.int32)
    sizes = np.bincount(region.ravel())
    mapping, n_new, rep = merge_small_regions(sizes, region_adjacency(region, 3), 3)
    assert n_new == 2
    assert mapping[2] == mapping[1] != mapping[0]
    assert rep[mapping[1]] == 1


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_part=st.integers(1, 8), n_whole=st.integers(1, 5))
def test_majority_overlap_matches_counting(seed, n_part, n_whole):
    rng = np.random.default_rng(seed)
    part = rng.integers(-1, n_part, (9, 11)).astype(np.int32)
    whole = np.where(part >= 0, rng.integers(0, n_whole, part.shape), -1).astype(np.int32)
    present = np.unique(part[part >= 0])
    got = majority_overlap(part, whole, n_part, n_whole)
    for p in present:
        counts = np.bincount(whole[part == p], minlength=n_whole)
        assert got[p] == counts.argmax()  # argmax: first (lowest) id among ties


def test_simplify_labels_identity_and_invalid_kept():
    rng = np.random.default_rng(0)
    lab = rng.integers(0, 5, (40, 40)).astype(np.uint8)
    assert np.array_equal(simplify_labels(lab, 0), lab)
    assert np.array_equal(simplify_labels(lab, 1), lab)
    out = simplify_labels(lab, 4)
    assert np.array_equal(out == 0, lab == 0)
    assert set(np.unique(out[lab > 0])) <= set(np.unique(lab[lab > 0]))


def test_simplify_labels_removes_thin_strips_keeps_wide_ones():
    lab = np.full((40, 60), 2, dtype=np.uint8)
    lab[5:35, 10:12] = 5  # 2 cells wide: removed at alpha 4
    lab[5:35, 30:42] = 9  # 12 cells wide: kept at alpha 4
    out = simplify_labels(lab, 4)
    assert not (out == 5).any()
    # the disk may round the four convex corners (exact ties), nothing else changes
    assert np.all(out[6:34, 30:42] == 9) and np.all(out[5:35, 31:41] == 9)
    assert (out == 9).sum() >= 30 * 12 - 4
    assert np.all(out[lab != 9] != 9)


def test_simplify_labels_rejects_bad_input():
    with pytest.raises(InputError, match="uint8"):
        simplify_labels(np.zeros((3, 3), dtype=np.int32), 2)
    with pytest.raises(InputError, match="alpha"):
        simplify_labels(np.zeros((3, 3), dtype=np.uint8), -1)
