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

import sys
import time
from dataclasses import dataclass

import numba
import numpy as np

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
            print(f"[build {time.perf_counter() - self.t0:7.2f} s] {what}", file=sys.stderr, flush=True)


def build_hierarchy(terrain: Terrain, params: BuildParams, *, progress: bool = False) -> Hierarchy:
    """Build the GSNode / Coarse Region hierarchy of ``terrain`` with ``params``.

    Every valid cell belongs to exactly one GSNode, every GSNode (an 8-connected set of cells
    of one joint label) to exactly one Coarse Region, and no region is empty.  Invalid cells
    (not ``terrain.valid``, or without a land-cover class) get label 0 and node -1 and belong
    to nothing.  ``progress`` prints the time of each step.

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
    fine_label, segments, n_seg = fine_labels(raw, params.alpha_f, params.a_fine)
    log.step(f"fine labels, {n_seg} fine segments")
    region = coarse_regions(raw, segments, n_seg, params.alpha_c, params.a_min)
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


def fine_labels(label: np.ndarray, alpha_f: int, a_fine: int) -> tuple[np.ndarray, np.ndarray, int]:
    """``M_f`` and its fine segments.

    The label raster is simplified at ``alpha_f``; its 8-connected patches are the fine
    segments, and every segment below ``a_fine`` cells merges into the neighbour it shares the
    longest boundary with, taking its label.  Returns the final label raster (0 invalid), the
    segment id raster (int32, -1 invalid) and the number of segments.
    """
    m_f = simplify_labels(label, alpha_f)
    seg, n_seg = components8(_label_key(m_f))
    if a_fine <= 1:
        return m_f, seg, n_seg
    sizes = _sizes(seg, n_seg)
    if not (sizes < a_fine).any():
        return m_f, seg, n_seg
    mapping, n_groups, rep = merge_small_regions(sizes, region_adjacency(seg, n_seg), a_fine)
    seg_label = _value_per_region(seg, m_f, n_seg)
    group_label = np.append(seg_label[rep], np.uint8(0))  # index -1 -> invalid
    groups = _relabel(seg, mapping)
    return group_label[groups], groups, n_groups


def coarse_regions(
    label: np.ndarray, segments: np.ndarray, n_seg: int, alpha_c: int, a_min: int
) -> np.ndarray:
    """Coarse Region id per cell (int32, -1 invalid), ids ``0..C-1``, every region 8-connected
    and made of whole fine segments."""
    m_c = simplify_labels(label, alpha_c)
    poly, n_poly = components8(_label_key(m_c))
    poly, n_poly = _merge_regions(poly, n_poly, a_min)
    seg_poly = majority_overlap(segments, poly, n_seg, n_poly)
    assigned = _relabel(segments, seg_poly)
    pieces, n_pieces = components8(assigned)
    region, _ = _merge_regions(pieces, n_pieces, a_min)
    return region


def _merge_regions(region: np.ndarray, n: int, min_cells: int) -> tuple[np.ndarray, int]:
    sizes = _sizes(region, n)
    if min_cells <= 1 or not (sizes < min_cells).any():
        return region, n
    mapping, n_new, _ = merge_small_regions(sizes, region_adjacency(region, n), min_cells)
    return _relabel(region, mapping), n_new


def _sizes(region: np.ndarray, n: int) -> np.ndarray:
    """Cells per region id (ids ``0..n-1``, -1 ignored)."""
    return np.bincount(region.ravel() + 1, minlength=n + 1)[1:]


def _relabel(region: np.ndarray, mapping: np.ndarray) -> np.ndarray:
    """``mapping[region]`` per cell, keeping -1 on invalid cells."""
    lut = np.append(mapping.astype(np.int32), np.int32(-1))  # region -1 reads the last entry
    return lut[region]


def _value_per_region(region: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """The value of ``values`` at each region's cells (constant per region by construction)."""
    out = np.zeros(n, dtype=values.dtype)
    valid = region >= 0
    out[region[valid]] = values[valid]
    return out


def majority_overlap(part: np.ndarray, whole: np.ndarray, n_part: int, n_whole: int) -> np.ndarray:
    """For each id of ``part`` the id of ``whole`` that covers most of its cells (ties: the
    lowest id).  Both rasters share the valid mask (-1 elsewhere); every part id has a cell."""
    first, mixed = _first_whole_kernel(part, whole, n_part)
    out = first.astype(np.int32)
    if mixed.any():
        # Only parts that straddle several wholes need counting (few, at polygon borders).
        sel = (part >= 0) & mixed[np.maximum(part, 0)]
        p = part[sel].astype(np.int64)
        w = whole[sel].astype(np.int64)
        keys, counts = np.unique(p * n_whole + w, return_counts=True)
        kp, kw = keys // n_whole, keys % n_whole
        order = np.lexsort((kw, -counts, kp))  # per part: most cells first, then lowest id
        kp, kw = kp[order], kw[order]
        lead = np.ones(kp.shape[0], dtype=bool)
        lead[1:] = kp[1:] != kp[:-1]
        out[kp[lead]] = kw[lead]
    return out


@numba.njit(cache=True)
def _first_whole_kernel(part, whole, n_part):  # type: ignore[no-untyped-def]
    """Per part id: the whole id at its first cell, and whether any cell has another."""
    first = np.full(n_part, -1, dtype=np.int64)
    mixed = np.zeros(n_part, dtype=np.bool_)
    h, w = part.shape
    for r in range(h):
        for c in range(w):
            p = part[r, c]
            if p < 0:
                continue
            if first[p] < 0:
                first[p] = whole[r, c]
            elif whole[r, c] != first[p]:
                mixed[p] = True
    return first, mixed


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
    first, area, sums, elev_n, bbox, lc_counts = _node_stats_kernel(
        node_of_cell, terrain.elevation_m, terrain.landcover, n_nodes
    )
    fr, fc = np.divmod(first, node_of_cell.shape[1])
    node_label = label[fr, fc].astype(np.uint8)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_elev = (sums[:, 2] / elev_n).astype(np.float32)
    centroid = sums[:, :2] / area[:, None]

    steep = node_label == STEEP_LABEL
    lab = node_label.astype(np.int32)
    landcover = ((lab - 1) // 3 + 1).astype(np.uint8)
    grade_bin = ((lab - 1) % 3).astype(np.uint8)
    grade_bin[steep] = 3
    lc_counts[:, 0] = 0  # code 0 = no class: never the answer while a class exists
    landcover[steep] = lc_counts[steep].argmax(axis=1).astype(np.uint8)
    return {
        "coarse": region[fr, fc].astype(np.int32),
        "label": node_label,
        "landcover": landcover,
        "grade_bin": grade_bin,
        "area": area.astype(np.int32),
        "mean_elev": mean_elev,
        "centroid_rc": centroid,
        "bbox": bbox,
    }


@numba.njit(cache=True)
def _node_stats_kernel(node, elev, landcover, n):  # type: ignore[no-untyped-def]
    """One pass over the cells: first cell (flat index), area, sums of row/col centres and
    finite elevations, finite-elevation count, bbox and land-cover counts per node."""
    h, w = node.shape
    first = np.full(n, -1, dtype=np.int64)
    area = np.zeros(n, dtype=np.int64)
    sums = np.zeros((n, 3), dtype=np.float64)
    elev_n = np.zeros(n, dtype=np.int64)
    bbox = np.empty((n, 4), dtype=np.int32)
    lc_counts = np.zeros((n, 9), dtype=np.int64)
    for r in range(h):
        for c in range(w):
            i = node[r, c]
            if i < 0:
                continue
            if area[i] == 0:
                first[i] = r * w + c
                bbox[i, 0] = r
                bbox[i, 1] = c
                bbox[i, 2] = r + 1
                bbox[i, 3] = c + 1
            else:
                bbox[i, 1] = min(bbox[i, 1], c)
                bbox[i, 2] = r + 1
                bbox[i, 3] = max(bbox[i, 3], c + 1)
            area[i] += 1
            sums[i, 0] += r + 0.5
            sums[i, 1] += c + 0.5
            e = elev[r, c]
            if np.isfinite(e):
                sums[i, 2] += e
                elev_n[i] += 1
            lc = landcover[r, c]
            if lc < 9:
                lc_counts[i, lc] += 1
    return first, area, sums, elev_n, bbox, lc_counts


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
