"""Hierarchy construction (paper §III, Alg. 1): Terrain -> GSNodes, Coarse Regions, graphs.

Steps (see :func:`build_hierarchy`):

1. joint labels ``M`` (1..24, 25 above 35 % grade, 0 invalid);
2. ``M_f = MorphSimplify(M, alpha_f)``; its 8-connected patches are fine segments; segments
   below ``a_fine`` cells merge into the neighbour with the longest shared boundary and take
   its label.  The result is the output label raster;
3. ``M_c = MorphSimplify(M, alpha_c)``; its 8-connected patches are coarse polygons, merged
   below ``a_min`` cells into the neighbour with the longest shared boundary;
4. each fine segment goes to the coarse polygon it overlaps most; a polygon whose segments
   do not touch is split into its connected pieces, and pieces below ``a_min`` merge into a
   neighbour again, so every Coarse Region is 8-connected;
5. inside a region, connected cells of one label form one GSNode (8-connected, one label);
6. GSGraph edges (both directions) between 8-adjacent GSNodes, and the coarse bridge graph as
   its contraction.

A region below ``a_min`` survives only when it has no valid 8-neighbour at all (an island of
valid cells smaller than ``a_min``, surrounded by nodata or the map edge).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import find_objects
from scipy.sparse import csr_matrix

from .errors import InputError
from .geometry import region_polygons_wkb
from .hierarchy import BuildParams, Hierarchy
from .morph import (
    Adjacency,
    components8,
    merge_small_regions,
    region_adjacency,
    simplify_labels,
)
from .terrain import STEEP_LABEL, Terrain

#: Key multiplier separating (region, label) in one int32 key; labels are < 32.
_LABEL_SLOTS = 32


@dataclass
class _Progress:
    enabled: bool
    t0: float = 0.0

    def __post_init__(self) -> None:
        self.t0 = time.perf_counter()

    def step(self, what: str) -> None:
        if self.enabled:
            print(f"[build {time.perf_counter() - self.t0:7.2f} s] {what}", flush=True)


def build_hierarchy(terrain: Terrain, params: BuildParams, *, progress: bool = False) -> Hierarchy:
    """Build the GSNode / Coarse Region hierarchy of ``terrain`` with ``params``.

    Every valid cell belongs to exactly one GSNode, every GSNode (an 8-connected set of cells
    of one joint label) to exactly one Coarse Region, and no region is empty.  Invalid cells
    get label 0 and node -1.  ``progress`` prints the time of each step.

    Raises :class:`InputError` if ``terrain`` or ``params`` has the wrong type or the grid is
    too large for int32 cell ids.
    """
    if not isinstance(terrain, Terrain):
        raise InputError(f"build_hierarchy needs a Terrain, got {type(terrain).__name__}")
    if not isinstance(params, BuildParams):
        raise InputError(
            f"build_hierarchy needs BuildParams (e.g. BuildParams.from_preset('rainier')), "
            f"got {type(params).__name__}"
        )
    if terrain.grid.n_cells >= 2**31 // _LABEL_SLOTS:
        raise InputError(f"grid of {terrain.grid.n_cells} cells is too large; split the map")
    t_start = time.perf_counter()
    log = _Progress(progress)

    raw = terrain.label
    fine_label = fine_labels(raw, params.alpha_f, params.a_fine)
    log.step("fine labels")
    region = coarse_regions(raw, fine_label, params.alpha_c, params.a_min)
    log.step("coarse regions")
    node_of_cell, n_nodes = components8(_region_label_key(region, fine_label))
    log.step(f"{n_nodes} GSNodes")

    nodes = node_attributes(node_of_cell, n_nodes, region, fine_label, terrain)
    adj = region_adjacency(node_of_cell, n_nodes)
    edge_src, edge_dst, edge_boundary = directed_edges(adj)
    log.step(f"{edge_src.shape[0]} GSNode edges")
    coarse = coarse_attributes(nodes, edge_src, edge_dst, edge_boundary)
    geometry = region_polygons_wkb(node_of_cell, n_nodes, terrain.grid)
    log.step("geometry")

    return Hierarchy(
        params=params,
        label=fine_label,
        node_of_cell=node_of_cell,
        node_coarse=nodes["coarse"],
        node_label=nodes["label"],
        node_landcover=nodes["landcover"],
        node_grade_bin=nodes["grade_bin"],
        node_area=nodes["area"],
        node_mean_elev=nodes["mean_elev"],
        node_centroid_rc=nodes["centroid_rc"],
        node_bbox=nodes["bbox"],
        node_geometry=geometry,
        edge_src=edge_src,
        edge_dst=edge_dst,
        edge_boundary=edge_boundary,
        coarse_label=coarse["label"],
        coarse_area=coarse["area"],
        coarse_n_nodes=coarse["n_nodes"],
        coarse_centroid_rc=coarse["centroid_rc"],
        coarse_edge_src=coarse["edge_src"],
        coarse_edge_dst=coarse["edge_dst"],
        coarse_edge_boundary=coarse["edge_boundary"],
        build_seconds=time.perf_counter() - t_start,
    )


# ---------------------------------------------------------------------------------------------
# Steps 2-4: label rasters and regions


def fine_labels(label: np.ndarray, alpha_f: int, a_fine: int) -> np.ndarray:
    """``M_f``: the label raster simplified at ``alpha_f``, with every fine segment (8-connected
    patch) below ``a_fine`` cells relabelled to the neighbour it shares the longest boundary
    with.  Invalid cells (label 0) stay 0."""
    m_f = simplify_labels(label, alpha_f)
    if a_fine <= 1:
        return m_f
    seg, n_seg = components8(_label_key(m_f))
    sizes = np.bincount(seg[seg >= 0], minlength=n_seg)
    if not (sizes < a_fine).any():
        return m_f
    mapping, _, rep = merge_small_regions(sizes, region_adjacency(seg, n_seg), a_fine)
    seg_label = np.zeros(n_seg, dtype=np.uint8)
    seg_label[seg[seg >= 0]] = m_f[seg >= 0]
    new_label = seg_label[rep[mapping]]
    out = np.zeros_like(m_f)
    valid = seg >= 0
    out[valid] = new_label[seg[valid]]
    return out


def coarse_regions(
    label: np.ndarray, fine_label: np.ndarray, alpha_c: int, a_min: int
) -> np.ndarray:
    """Coarse Region id per cell (int32, -1 invalid), ids ``0..C-1``, every region 8-connected
    and made of whole fine segments."""
    m_c = simplify_labels(label, alpha_c)
    poly, n_poly = components8(_label_key(m_c))
    poly, n_poly = _merge_regions(poly, n_poly, a_min)

    seg, n_seg = components8(_label_key(fine_label))
    seg_poly = majority_overlap(seg, poly, n_seg, n_poly)
    assigned = np.full(seg.shape, -1, dtype=np.int32)
    valid = seg >= 0
    assigned[valid] = seg_poly[seg[valid]]

    pieces, n_pieces = components8(assigned)
    region, _ = _merge_regions(pieces, n_pieces, a_min)
    return region


def _merge_regions(region: np.ndarray, n: int, min_cells: int) -> tuple[np.ndarray, int]:
    valid = region >= 0
    sizes = np.bincount(region[valid], minlength=n)
    if min_cells <= 1 or not (sizes < min_cells).any():
        return region, n
    mapping, n_new, _ = merge_small_regions(sizes, region_adjacency(region, n), min_cells)
    out = np.full(region.shape, -1, dtype=np.int32)
    out[valid] = mapping.astype(np.int32)[region[valid]]
    return out, n_new


def majority_overlap(part: np.ndarray, whole: np.ndarray, n_part: int, n_whole: int) -> np.ndarray:
    """For each id of ``part`` the id of ``whole`` that covers most of its cells (ties: the
    lowest id).  Both rasters share the valid mask (-1 elsewhere)."""
    valid = part >= 0
    p = part[valid]
    w = whole[valid]
    counts = csr_matrix(
        (np.ones(p.shape[0], dtype=np.int32), (p, w)), shape=(n_part, n_whole)
    )
    counts.sum_duplicates()
    return np.asarray(counts.argmax(axis=1)).ravel().astype(np.int32)


def _label_key(label: np.ndarray) -> np.ndarray:
    key = label.astype(np.int32)
    key[label == 0] = -1
    return key


def _region_label_key(region: np.ndarray, label: np.ndarray) -> np.ndarray:
    key = region * _LABEL_SLOTS + label.astype(np.int32)
    key[region < 0] = -1
    return key


# ---------------------------------------------------------------------------------------------
# Steps 5-6: node attributes and graphs


def node_attributes(
    node_of_cell: np.ndarray,
    n_nodes: int,
    region: np.ndarray,
    label: np.ndarray,
    terrain: Terrain,
) -> dict[str, np.ndarray]:
    """Per-node coarse id, label, land cover, grade bin, area, mean elevation, centroid, bbox.

    Land cover and grade bin derive from the label; a steep node (label 25) carries no land
    cover in its label, so it takes the most common land-cover class of its cells.  The mean
    elevation is the area-weighted mean over the node's cells with a finite elevation (NaN if
    none).
    """
    valid = node_of_cell >= 0
    ids = node_of_cell[valid]
    rows, cols = np.nonzero(valid)

    coarse = np.empty(n_nodes, dtype=np.int32)
    coarse[ids] = region[valid]
    node_label = np.empty(n_nodes, dtype=np.uint8)
    node_label[ids] = label[valid]

    area = np.bincount(ids, minlength=n_nodes)
    elev = terrain.elevation_m[valid].astype(np.float64)
    finite = np.isfinite(elev)
    elev_sum = np.bincount(ids[finite], weights=elev[finite], minlength=n_nodes)
    elev_n = np.bincount(ids[finite], minlength=n_nodes)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_elev = (elev_sum / elev_n).astype(np.float32)

    centroid = np.empty((n_nodes, 2), dtype=np.float64)
    centroid[:, 0] = np.bincount(ids, weights=rows + 0.5, minlength=n_nodes) / area
    centroid[:, 1] = np.bincount(ids, weights=cols + 0.5, minlength=n_nodes) / area

    bbox = np.empty((n_nodes, 4), dtype=np.int32)
    for i, (sr, sc) in enumerate(find_objects(node_of_cell + 1, max_label=n_nodes)):
        bbox[i] = (sr.start, sc.start, sr.stop, sc.stop)

    steep = node_label == STEEP_LABEL
    landcover = ((node_label.astype(np.int32) - 1) // 3 + 1).astype(np.uint8)
    grade_bin = ((node_label.astype(np.int32) - 1) % 3).astype(np.uint8)
    grade_bin[steep] = 3
    if steep.any():
        landcover[steep] = _majority_landcover(ids, terrain.landcover[valid], steep)[steep]
    return {
        "coarse": coarse,
        "label": node_label,
        "landcover": landcover,
        "grade_bin": grade_bin,
        "area": area.astype(np.int32),
        "mean_elev": mean_elev,
        "centroid_rc": centroid,
        "bbox": bbox,
    }


def _majority_landcover(ids: np.ndarray, landcover: np.ndarray, which: np.ndarray) -> np.ndarray:
    """Most common land-cover code per node (only nodes flagged in ``which``; ties: lowest)."""
    sel = which[ids]
    n = which.shape[0]
    keys = ids[sel].astype(np.int64) * 9 + landcover[sel].astype(np.int64)
    counts = np.bincount(keys, minlength=n * 9).reshape(n, 9)
    counts[:, 0] = 0  # code 0 = no class: never the answer while a class exists
    return counts.argmax(axis=1).astype(np.uint8)


def directed_edges(adj: Adjacency) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Both directions of every undirected adjacency, sorted by (src, dst)."""
    src = np.concatenate([adj.a, adj.b])
    dst = np.concatenate([adj.b, adj.a])
    cnt = np.concatenate([adj.count, adj.count])
    order = np.lexsort((dst, src))
    return (
        src[order].astype(np.int32),
        dst[order].astype(np.int32),
        cnt[order].astype(np.int32),
    )


def coarse_attributes(
    nodes: dict[str, np.ndarray],
    edge_src: np.ndarray,
    edge_dst: np.ndarray,
    edge_boundary: np.ndarray,
) -> dict[str, np.ndarray]:
    """Coarse Region attributes and the coarse bridge graph (the GSGraph contracted onto
    regions: self loops dropped, boundaries summed).  ``coarse_label`` is the label covering
    most of the region's cells (ties: the lowest label)."""
    coarse = nodes["coarse"]
    area = nodes["area"].astype(np.int64)
    n_coarse = int(coarse.max()) + 1 if coarse.size else 0
    c_area = np.bincount(coarse, weights=area, minlength=n_coarse)
    c_nodes = np.bincount(coarse, minlength=n_coarse)
    centroid = np.empty((n_coarse, 2), dtype=np.float64)
    for k in range(2):
        centroid[:, k] = (
            np.bincount(coarse, weights=nodes["centroid_rc"][:, k] * area, minlength=n_coarse)
            / c_area
        )
    label_area = np.zeros((n_coarse, _LABEL_SLOTS), dtype=np.int64)
    np.add.at(label_area, (coarse, nodes["label"].astype(np.int64)), area)
    c_label = label_area.argmax(axis=1).astype(np.uint8)

    a = coarse[edge_src].astype(np.int64)
    b = coarse[edge_dst].astype(np.int64)
    keep = a != b
    keys = a[keep] * max(n_coarse, 1) + b[keep]
    uniq, inv = np.unique(keys, return_inverse=True)  # sorted keys = sorted by (src, dst)
    c_boundary = np.bincount(inv, weights=edge_boundary[keep], minlength=uniq.shape[0])
    return {
        "label": c_label,
        "area": c_area.astype(np.int32),
        "n_nodes": c_nodes.astype(np.int32),
        "centroid_rc": centroid,
        "edge_src": (uniq // max(n_coarse, 1)).astype(np.int32),
        "edge_dst": (uniq % max(n_coarse, 1)).astype(np.int32),
        "edge_boundary": c_boundary.astype(np.int32),
    }
