"""Polygon outlines of raster regions, as WKB in the store CRS."""

from __future__ import annotations

import numpy as np
import rasterio.features
import shapely
from affine import Affine

from .grid import Grid


def region_polygons_wkb(region: np.ndarray, n: int, grid: Grid) -> list[bytes]:
    """One WKB polygon (or multipolygon) per region id ``0..n-1`` of an int32 region raster
    (-1 = no region), in map coordinates of ``grid`` (its CRS, through ``grid.transform``).

    The outlines follow cell edges.  They are traced with 4-connectivity in one pass over the
    raster (GDAL polygonize), so a region whose cells touch only at a corner becomes a
    multipolygon whose parts meet at that corner (valid in the OGC sense).  A region id with
    no cell gets an empty polygon.
    """
    values: list[int] = []
    rings: list[list] = []
    ring_counts: list[int] = []
    for geom, value in rasterio.features.shapes(
        region, mask=region >= 0, connectivity=4, transform=Affine(*grid.transform)
    ):
        values.append(int(value))
        coords = geom["coordinates"]
        rings.extend(coords)
        ring_counts.append(len(coords))
    polys = _polygons_from_rings(rings, np.asarray(ring_counts, dtype=np.int64))
    return _group_by_id(np.asarray(values, dtype=np.int64), polys, n)


def _polygons_from_rings(rings: list[list], ring_counts: np.ndarray) -> np.ndarray:
    """Shapely polygons from GeoJSON rings in one vectorised call (ring ``i`` of polygon ``j``
    in order; ``ring_counts[j]`` rings per polygon, the first one the shell)."""
    if not rings:
        return np.empty(0, dtype=object)
    ring_len = np.fromiter((len(r) for r in rings), dtype=np.int64, count=len(rings))
    coords = np.fromiter(
        (v for ring in rings for xy in ring for v in xy), dtype=np.float64,
        count=2 * int(ring_len.sum()),
    ).reshape(-1, 2)
    ring_offsets = np.concatenate([[0], np.cumsum(ring_len)])
    poly_offsets = np.concatenate([[0], np.cumsum(ring_counts)])
    return shapely.from_ragged_array(
        shapely.GeometryType.POLYGON, coords, (ring_offsets, poly_offsets)
    )


def _group_by_id(ids: np.ndarray, polys: np.ndarray, n: int) -> list[bytes]:
    order = np.argsort(ids, kind="stable")
    ids, polys = ids[order], polys[order]
    geoms = np.full(n, shapely.Polygon(), dtype=object)
    if ids.size:
        starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
        ends = np.r_[starts[1:], ids.size]
        single = ends - starts == 1
        geoms[ids[starts[single]]] = polys[starts[single]]
        for s, e in zip(starts[~single], ends[~single]):
            geoms[ids[s]] = shapely.multipolygons(polys[s:e])
    return list(shapely.to_wkb(geoms))
