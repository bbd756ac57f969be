"""Areas: the polygons update operators take, and the cells of the map they cover.

An :class:`Area` is a shapely Polygon/MultiPolygon in the store's CRS, or a GeoJSON polygon in
lon/lat (a dict or a file).  :meth:`Area.cell_window` rasterises it onto the store's grid: the
cells whose centre lies inside it (the cells it touches, for an area smaller than a cell).
:func:`cells_digest` names a set of cells; area hyperedges are keyed by it.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import InputError
from ..geojson import read_geojson_file
from ..grid import LONLAT, Grid

__all__ = ["LONLAT", "Area", "cells_digest", "full_mask", "parse_area"]


@dataclass(frozen=True, eq=False)
class Area:
    """A polygonal area: a shapely Polygon/MultiPolygon in ``crs`` (None: the store CRS)."""

    geometry: Any
    crs: str | None = None

    @classmethod
    def parse(cls, value: Any) -> "Area":
        """Accept an ``Area``, a shapely polygon (store CRS), a GeoJSON dict or a GeoJSON file
        path (both lon/lat, EPSG:4326)."""
        from shapely.geometry import shape
        from shapely.geometry.base import BaseGeometry

        if isinstance(value, Area):
            return value
        if isinstance(value, BaseGeometry):
            return cls(_check_polygon(value, "area"), None)
        if isinstance(value, (str, os.PathLike)):
            value = read_geojson_file(value, "area file", "a GeoJSON file in lon/lat")
        if isinstance(value, dict):
            geom = _geojson_geometry(value)
            try:
                g = shape(geom)
            except Exception as exc:  # shapely raises several types for bad GeoJSON
                raise InputError(f"area GeoJSON geometry is malformed: {exc}") from None
            g = _check_polygon(g, "GeoJSON area")
            x0, y0, x1, y1 = g.bounds
            if x0 < -180 or x1 > 180 or y0 < -90 or y1 > 90:
                raise InputError(f"GeoJSON area bounds {g.bounds} are not lon/lat degrees; pass "
                                 "a shapely polygon in the store CRS for projected coordinates")
            return cls(g, LONLAT)
        raise InputError(f"area must be a shapely Polygon/MultiPolygon, a GeoJSON dict or a "
                         f"GeoJSON file path, got {type(value).__name__}")

    def to_params(self) -> dict[str, Any]:
        from shapely.geometry import mapping

        return {"crs": self.crs or "store", "geometry": json.loads(json.dumps(mapping(self.geometry)))}

    def in_store_crs(self, grid: Grid) -> Any:
        if self.crs is None:
            return self.geometry
        from rasterio.warp import transform_geom
        from shapely.geometry import mapping, shape

        return shape(transform_geom(self.crs, grid.crs, mapping(self.geometry)))

    def cell_mask(self, grid: Grid) -> np.ndarray:
        """Bool (H, W): cells whose centre lies in the area (all touched cells for areas smaller
        than a cell).  Raises ``InputError`` when the area misses the map."""
        return full_mask(grid.shape, *self.cell_window(grid))

    def cell_window(self, grid: Grid) -> tuple[tuple[int, int, int, int], np.ndarray]:
        """``((r0, c0, r1, c1), inside)``: :meth:`cell_mask` on the window of the grid that
        holds the area (the mask is False outside it)."""
        import shapely

        geom = self.in_store_crs(grid)
        x0, y0, x1, y1 = grid.bounds()
        gx0, gy0, gx1, gy1 = geom.bounds
        if gx1 < x0 or gx0 > x1 or gy1 < y0 or gy0 > y1:
            raise InputError(f"area bounds {tuple(round(v, 1) for v in geom.bounds)} lie outside "
                             f"the map ({x0:.1f}, {y0:.1f}, {x1:.1f}, {y1:.1f}) in {grid.crs[:40]}; "
                             "check the coordinates and their CRS")
        # candidates: the polygons filled on the grid and grown by one cell, so every cell the
        # outline touches is among them; then the exact test on the centres of the candidates
        # near a ring (the others are inside or outside by a margin the fill cannot get wrong)
        win, cand, sure = _raster_candidates(geom, grid)
        if not cand.any():
            raise InputError("area covers no cell of the map; enlarge it or check its CRS")
        r0, c0 = win[0], win[1]
        check = cand & ~sure
        rows, cols = np.nonzero(check)
        x, y = grid.cell_to_map(rows + r0, cols + c0)
        exact = np.zeros_like(cand)
        exact[rows, cols] = shapely.contains_xy(geom, x, y)
        inside = sure | exact
        if not inside.any():  # smaller than a cell: the cells it touches
            rows, cols = np.nonzero(cand)
            x, y = grid.cell_to_map(rows + r0, cols + c0)
            a, _, _, _, e, _ = grid.transform
            hx, hy = abs(a) / 2.0, abs(e) / 2.0
            hit = shapely.intersects(geom, shapely.box(x - hx, y - hy, x + hx, y + hy))
            if not hit.any():
                raise InputError("area covers no cell of the map; enlarge it or check its CRS")
            inside[rows[hit], cols[hit]] = True
        return win, inside


def cells_digest(cells: np.ndarray, n_cells: int) -> str:
    """SHA-1 (hex) of the packed bit mask of ``cells`` over all ``n_cells`` cells, packing only
    the bytes the cells span (the zero bytes around them are hashed as such)."""
    if cells.size == 0:
        return hashlib.sha1(bytes((n_cells + 7) // 8)).hexdigest()
    lo = int(cells.min()) // 8
    hi = int(cells.max()) // 8 + 1
    bits = np.zeros(8 * (hi - lo), dtype=bool)
    bits[cells - 8 * lo] = True
    digest = hashlib.sha1(bytes(lo))
    digest.update(np.packbits(bits).tobytes())
    digest.update(bytes((n_cells + 7) // 8 - hi))
    return digest.hexdigest()


def full_mask(shape: tuple[int, int], win: tuple[int, int, int, int],
               inside: np.ndarray) -> np.ndarray:
    """A window's mask placed on a grid of ``shape`` (False outside the window)."""
    mask = np.zeros(shape, dtype=bool)
    mask[win[0]:win[2], win[1]:win[3]] = inside
    return mask


def _raster_candidates(geom: Any, grid: Grid) -> tuple[tuple[int, int, int, int], np.ndarray,
                                                      np.ndarray]:
    """``(window, candidates, sure)`` over the window ``(r0, c0, r1, c1)`` of the grid that
    holds the area plus a margin (cropped to the grid): ``candidates`` are the cells the
    polygons' outer rings fill or cross (OpenCV scan fill, sub-cell precision), grown by one
    cell; ``sure`` are filled cells more than two cells from every ring (outer or hole) and
    outside every hole, whose centres are inside the area whatever the fill's rounding."""
    import cv2

    h, w = grid.shape
    polys = list(getattr(geom, "geoms", [geom]))
    rings = [np.asarray(p.exterior.coords) for p in polys]
    rc = [np.stack(grid.map_to_rc(r[:, 0], r[:, 1]), axis=1) for r in rings]
    lo = np.floor(np.min([x.min(axis=0) for x in rc], axis=0)).astype(int) - 3
    hi = np.ceil(np.max([x.max(axis=0) for x in rc], axis=0)).astype(int) + 4
    # the canvas reaches 3 cells past the map's edges, so rings just off the map still mark
    # the cells near them; the result is cropped to the map at the end
    r0, c0 = max(int(lo[0]), -3), max(int(lo[1]), -3)
    r1, c1 = max(min(int(hi[0]), h + 3), r0), max(min(int(hi[1]), w + 3), c0)
    shape = (r1 - r0, c1 - c0)
    fill = np.zeros(shape, dtype=np.uint8)
    line = np.zeros(shape, dtype=np.uint8)
    holes = np.zeros(shape, dtype=np.uint8)
    scale = 16  # 4 fractional bits

    def pts(coords: np.ndarray) -> np.ndarray:
        r, c = grid.map_to_rc(coords[:, 0], coords[:, 1])
        # cell (i, j) spans [i, i+1) x [j, j+1): shift by half a cell so pixel centres align
        p = np.stack([c - 0.5 - c0, r - 0.5 - r0], axis=1) * scale
        return np.clip(p, -(2 ** 26), 2 ** 26).round().astype(np.int32).reshape(-1, 1, 2)

    if shape[0] > 0 and shape[1] > 0:
        for poly in polys:
            ext = pts(np.asarray(poly.exterior.coords))
            cv2.fillPoly(fill, [ext], 1, lineType=cv2.LINE_8, shift=4)
            cv2.polylines(line, [ext], True, 1, lineType=cv2.LINE_8, shift=4)
            for ring in poly.interiors:
                hole = pts(np.asarray(ring.coords))
                cv2.fillPoly(holes, [hole], 1, lineType=cv2.LINE_8, shift=4)
                cv2.polylines(line, [hole], True, 1, lineType=cv2.LINE_8, shift=4)
    cand = cv2.dilate(fill | line, np.ones((3, 3), np.uint8)).astype(bool)
    near = cv2.dilate(line, np.ones((5, 5), np.uint8)).astype(bool)
    sure = fill.astype(bool) & ~near & ~holes.astype(bool)
    wr0, wc0 = max(r0, 0), max(c0, 0)
    wr1, wc1 = max(min(r1, h), wr0), max(min(c1, w), wc0)
    crop = (slice(wr0 - r0, wr1 - r0), slice(wc0 - c0, wc1 - c0))
    return (wr0, wc0, wr1, wc1), cand[crop], sure[crop]


def _geojson_geometry(obj: dict) -> dict:
    kind = obj.get("type")
    if kind == "Feature":
        return _geojson_geometry(obj.get("geometry") or {})
    if kind == "FeatureCollection":
        feats = obj.get("features") or []
        if len(feats) != 1:
            raise InputError(f"area FeatureCollection must hold exactly one feature, got "
                             f"{len(feats)}; merge them into one MultiPolygon")
        return _geojson_geometry(feats[0])
    if kind in ("Polygon", "MultiPolygon"):
        return obj
    raise InputError(f"area GeoJSON must be a Polygon or MultiPolygon (or a Feature of one), "
                     f"got type {kind!r}")


def _check_polygon(g: Any, what: str) -> Any:
    if g.geom_type not in ("Polygon", "MultiPolygon"):
        raise InputError(f"{what} must be a Polygon or MultiPolygon, got {g.geom_type}")
    if g.is_empty:
        raise InputError(f"{what} is empty; give a polygon with an interior")
    if not g.is_valid:
        from shapely.validation import explain_validity

        raise InputError(f"{what} is not a valid polygon ({explain_validity(g)}); fix it, e.g. "
                         "with shapely.make_valid(area)")
    if g.area <= 0:
        raise InputError(f"{what} has zero area; give a polygon with an interior")
    return g


def parse_area(area: Any) -> Area | None:
    """``None`` stays ``None`` (no area: the whole map); anything else goes through
    :meth:`Area.parse`."""
    return None if area is None else Area.parse(area)
