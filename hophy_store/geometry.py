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
    multipolygon whose parts meet at that corner (valid in the OGC sense).
    """
    transform = Affine(*grid.transform)
    values: list[int] = []
    geoms: list[dict] = []
    for geom, value in rasterio.features.shapes(
        region, mask=region >= 0, connectivity=4, transform=transform
    ):
        values.append(int(value))
        geoms.append(geom)
    ids = np.asarray(values, dtype=np.int64)
    polys = np.asarray([_polygon(g["coordinates"]) for g in geoms], dtype=object)
    order = np.argsort(ids, kind="stable")
    ids, polys = ids[order], polys[order]
    out: list[bytes] = [b""] * n
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]]) if ids.size else np.array([], int)
    ends = np.r_[starts[1:], ids.size]
    singles = ends - starts == 1
    for s in starts[singles]:
        out[int(ids[s])] = shapely.to_wkb(polys[s])
    for s, e in zip(starts[~singles], ends[~singles]):
        out[int(ids[s])] = shapely.to_wkb(shapely.multipolygons(list(polys[s:e])))
    return out


def _polygon(rings: list) -> shapely.Polygon:
    return shapely.Polygon(rings[0], rings[1:])
