"""Ingest: a DEM and a land-cover raster -> one co-registered metric :class:`Terrain`.

Steps (all in :func:`load_terrain`):

1. Read both rasters (band 1) with rasterio; nodata, NaN and +-inf elevations are no data.
2. Choose the target grid (``_plan_grid``): a projected metric CRS (the one given, the
   reference raster's own if it is metric, else the WGS84 UTM zone of the map centre,
   EPSG 326zz north / 327zz south), a square cell size (given, else the reference raster's
   converted to metres) and an extent (the reference raster's footprint, or where both
   rasters overlap, optionally cut by a lon/lat bbox).  A metric reference raster with no
   overrides is reused exactly: no resampling at all.
3. Warp with ``rasterio.warp.reproject``: bilinear for elevation, nearest for class codes.
4. Map class codes to the 8 HOPHY classes through a legend table (:mod:`hophy_store.legends`).
5. Derive ``grade_pct`` (Horn 3x3) and ``roughness`` (RMS residual to the local plane, m),
   see :func:`grade_pct_horn` and :func:`roughness_plane_rms`.
6. A cell is valid where it has both an elevation and a land-cover class.

Bad input raises :class:`RasterError` naming the file and the fix; nothing is written.
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import rasterio
import rasterio.errors
from affine import Affine
from rasterio.crs import CRS
from rasterio.warp import Resampling, reproject, transform_bounds

from .errors import InputError, RasterError
from .grid import LONLAT, Grid
from .legends import Legend, apply_legend, class_code, load_legend
from .limits import check_grid, max_grid_cells
from .terrain import HOPHY_CLASSES, Terrain

__all__ = [
    "load_terrain",
    "utm_epsg",
    "grade_pct_horn",
    "roughness_plane_rms",
    "MIN_OVERLAP_FRACTION",
    "MIN_VALID_SIDE",
    "ELEVATION_RANGE_M",
    "MAX_SOURCE_CELLS",
    "MAX_GRID_CELLS",
]

GridFrom = Literal["auto", "dem", "landcover"]

#: The two footprints must share at least this fraction of the smaller one (lon/lat boxes).
MIN_OVERLAP_FRACTION: float = 0.25
#: The result needs a grid of at least this many cells a side and this squared valid cells.
MIN_VALID_SIDE: int = 8
#: Elevations outside this range are taken as undeclared nodata (an error, not a guess).
ELEVATION_RANGE_M: tuple[float, float] = (-1000.0, 9000.0)
#: Largest source raster read (cells of band 1), checked from the header before any pixel is
#: read: 10,000 x 10,000.  A bigger file (or a header-only 60,000 x 60,000 one) is refused
#: instead of allocating gigabytes; crop or downsample it first.
MAX_SOURCE_CELLS: int = 100_000_000
#: Largest target grid this machine can build and serve, derived from the measured bytes per
#: cell in :mod:`hophy_store.limits` (at import, for ``$HOPHY_MEMORY_GB`` or the 24 GB
#: reference machine; :func:`hophy_store.limits.check_grid` re-reads the budget per call).
MAX_GRID_CELLS: int = max_grid_cells()
#: Largest relative difference between a reference grid's x and y pixel size it is reused with.
MAX_ANISOTROPY: float = 0.01
_EARTH_RADIUS_M: float = 6_371_008.8
_OUTSIDE: int = -1  # land-cover fill outside the source raster (codes are read as int32)
_GRADE_METHOD = (
    "Horn (1981) 3x3 weighted finite differences, 100*|grad z|; a missing neighbour (nodata "
    "or off-grid) is extrapolated on the plane through the centre with the axial slopes "
    "(central difference, else one-sided, else flat)"
)
_ROUGHNESS_METHOD = (
    "RMS residual (m) of the 3x3 window to its least-squares plane, same neighbour filling"
)
_BLOCK_ROWS: int = 256


# --------------------------------------------------------------------------- reading


@dataclass(frozen=True, eq=False)
class _Raster:
    """Band 1 of a raster file with its georeference."""

    path: Path
    role: str  # "DEM" or "land-cover"
    data: np.ndarray
    nodata: float | None
    crs: CRS
    transform: Affine
    sha256: str

    @property
    def shape(self) -> tuple[int, int]:
        return self.data.shape  # type: ignore[return-value]

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        h, w = self.shape
        x0, y0 = _apply(self.transform, 0, 0)
        x1, y1 = _apply(self.transform, w, h)
        return (min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1))

    def lonlat_bounds(self) -> tuple[float, float, float, float]:
        return transform_bounds(self.crs, LONLAT, *self.bounds, densify_pts=21)


def _apply(t: Affine, x: float, y: float) -> tuple[float, float]:
    """Affine ``t`` applied to the point (x, y) (spelled out: affine's operators changed)."""
    return t.a * x + t.b * y + t.c, t.d * x + t.e * y + t.f


def _shift(t: Affine, cols: int, rows: int) -> Affine:
    """The transform of the same grid starting ``cols``/``rows`` cells further in."""
    x, y = _apply(t, cols, rows)
    return Affine(t.a, t.b, x, t.d, t.e, y)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _read_raster(path_like: str | os.PathLike[str], role: str) -> _Raster:
    path = Path(path_like)
    if not path.is_file():
        raise RasterError(f"{role} file not found: {path}; check the path (or set HOPHY_DATA)")
    try:
        with warnings.catch_warnings():
            # A file without georeference warns on open; we raise our own error below.
            warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)
            with rasterio.open(path) as ds:
                _check_source_size(path, role, ds.height, ds.width)
                data = ds.read(1)
                crs, transform, nodata = ds.crs, ds.transform, ds.nodata
    except rasterio.errors.RasterioError as exc:
        raise RasterError(
            f"cannot read {role} {path} as a raster ({exc}); give a GeoTIFF or another "
            "GDAL-readable raster, and re-download or re-export it if it is truncated"
        ) from exc
    if crs is None:
        raise RasterError(
            f"{role} {path} has no CRS; assign one, e.g. `gdal_edit.py -a_srs EPSG:4326 {path.name}`"
        )
    if transform.is_identity or transform.b != 0 or transform.d != 0:
        raise RasterError(
            f"{role} {path} has no usable north-up geotransform ({tuple(transform)[:6]}); "
            "rewrite it north-up, e.g. with `gdalwarp`"
        )
    return _Raster(path, role, data, nodata, crs, transform, _sha256(path))


def _check_source_size(path: Path, role: str, height: int, width: int) -> None:
    if height * width > MAX_SOURCE_CELLS:
        raise RasterError(
            f"{role} {path} is {height} x {width} cells, over the limit of {MAX_SOURCE_CELLS:,} "
            "cells read at once; crop it to the area you need (`gdal_translate -projwin …`) or "
            "downsample it (`gdalwarp -tr …`)"
        )


def _check_grid_size(plan: "GridPlan") -> None:
    check_grid(plan.height, plan.width, plan.cell_size_m)


def _dem_as_float(dem: _Raster) -> tuple[np.ndarray, int]:
    """Elevation as float32 with NaN for no data, and the count of undeclared non-finite cells."""
    z = dem.data.astype(np.float32, copy=True)
    finite = np.isfinite(z)
    n_nonfinite = int(z.size - np.count_nonzero(finite))
    bad = ~finite
    if dem.nodata is not None and np.isfinite(dem.nodata):
        bad |= dem.data == dem.nodata
    z[bad] = np.nan
    if not (~bad).any():
        raise RasterError(
            f"DEM {dem.path} has no valid elevation: every cell is nodata or non-finite"
        )
    lo, hi = float(np.nanmin(z)), float(np.nanmax(z))
    if lo < ELEVATION_RANGE_M[0] or hi > ELEVATION_RANGE_M[1]:
        out = z[(z < ELEVATION_RANGE_M[0]) | (z > ELEVATION_RANGE_M[1])]
        raise RasterError(
            f"DEM {dem.path} has {out.size} elevations outside {ELEVATION_RANGE_M} m "
            f"(e.g. {float(out[0])}); if that is a nodata value, declare it "
            f"(`gdal_edit.py -a_nodata {float(out[0]):g} {dem.path.name}`); if the DEM is in "
            "feet or centimetres, convert it to metres"
        )
    return z, n_nonfinite


def _check_landcover_has_data(lc: _Raster) -> None:
    if lc.nodata is not None and np.all(lc.data == lc.nodata):
        raise RasterError(f"land-cover raster {lc.path} is all nodata ({lc.nodata:g})")


# --------------------------------------------------------------------------- target grid


def utm_epsg(lon: float, lat: float) -> int:
    """EPSG code of the WGS84 UTM zone holding (lon, lat): 326zz north, 327zz south."""
    if not (-180.0 <= lon <= 180.0 and -90.0 <= lat <= 90.0):
        raise InputError(f"({lon}, {lat}) is not a lon/lat position in degrees")
    zone = min(int((lon + 180.0) // 6.0) + 1, 60)
    return (32600 if lat >= 0 else 32700) + zone


@dataclass(frozen=True)
class GridPlan:
    """Target grid: CRS, north-up transform, shape, pixel size (m) and how it was chosen."""

    crs: CRS
    transform: Affine
    height: int
    width: int
    dx_m: float
    dy_m: float
    how: str

    @property
    def cell_size_m(self) -> float:
        return math.sqrt(self.dx_m * self.dy_m)

    def matches(self, r: _Raster) -> bool:
        """True if ``r`` is already on exactly this grid (no resampling needed)."""
        return (
            r.shape == (self.height, self.width)
            and r.crs == self.crs
            and r.transform.almost_equals(self.transform, precision=1e-9)
        )


def _is_metric(crs: CRS) -> bool:
    return bool(crs.is_projected) and crs.linear_units_factor[1] > 0 and crs.linear_units in (
        "metre",
        "meter",
        "m",
    )


def _box_intersection(
    a: tuple[float, float, float, float], b: tuple[float, float, float, float]
) -> tuple[float, float, float, float] | None:
    box = (max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3]))
    return box if box[0] < box[2] and box[1] < box[3] else None


def _lonlat_area(box: tuple[float, float, float, float]) -> float:
    lat = math.radians((box[1] + box[3]) / 2)
    return (box[2] - box[0]) * math.cos(lat) * (box[3] - box[1])


def _check_overlap(dem: _Raster, lc: _Raster) -> tuple[float, float, float, float]:
    """Lon/lat box where both rasters lie; RasterError if they overlap too little."""
    a, b = dem.lonlat_bounds(), lc.lonlat_bounds()
    inter = _box_intersection(a, b)
    where = f"DEM {dem.path} covers lon/lat {_fmt_box(a)}, land cover {lc.path} covers {_fmt_box(b)}"
    if inter is None:
        raise RasterError(f"the rasters do not overlap: {where}; give rasters of the same area")
    frac = _lonlat_area(inter) / min(_lonlat_area(a), _lonlat_area(b))
    if frac < MIN_OVERLAP_FRACTION:
        raise RasterError(
            f"the rasters overlap on only {100 * frac:.1f}% of the smaller one (need "
            f"{100 * MIN_OVERLAP_FRACTION:.0f}%): {where}; give rasters of the same area"
        )
    return inter


def _fmt_box(b: tuple[float, float, float, float]) -> str:
    return "(" + ", ".join(f"{v:.5f}" for v in b) + ")"


def _pixel_size_m(r: _Raster) -> tuple[float, float]:
    """The raster's pixel size in metres (geographic degrees converted at its centre)."""
    px, py = abs(r.transform.a), abs(r.transform.e)
    if r.crs.is_geographic:
        lat = math.radians((r.lonlat_bounds()[1] + r.lonlat_bounds()[3]) / 2)
        k = math.pi / 180.0 * _EARTH_RADIUS_M
        return px * k * math.cos(lat), py * k
    f = float(r.crs.linear_units_factor[1])
    return px * f, py * f


def _plan_grid(
    dem: _Raster,
    lc: _Raster | None,
    *,
    crs: str | None,
    cell_size_m: float | None,
    grid_from: GridFrom,
    bbox_lonlat: tuple[float, float, float, float] | None,
) -> GridPlan:
    """Choose the target grid (see the module docstring for the rules)."""
    ref = lc if (grid_from == "landcover" and lc is not None) else dem
    if grid_from == "landcover" and lc is None:
        raise InputError("grid_from='landcover' needs a land-cover raster")
    overlap_ll = _check_overlap(dem, lc) if lc is not None else None
    extent_ll = overlap_ll if grid_from == "auto" and overlap_ll else ref.lonlat_bounds()
    if bbox_lonlat is not None:
        extent_ll = _cut_bbox(extent_ll, bbox_lonlat)
    exact = crs is None and cell_size_m is None and _is_metric(ref.crs) and grid_from != "auto"
    if exact:
        return _exact_grid(ref, bbox_lonlat)
    target = _target_crs(crs, ref, extent_ll, grid_from)
    if cell_size_m is None:
        dx, dy = _pixel_size_m(dem)
        cs = round(math.sqrt(dx * dy), 3)
        how_cs = "the DEM's pixel size in metres (geometric mean of x and y)"
    else:
        if not (cell_size_m > 0 and math.isfinite(cell_size_m)):
            raise InputError(
                f"cell_size_m must be a positive number of metres, got {cell_size_m!r}"
            )
        cs, how_cs = float(cell_size_m), "given"
    if grid_from == "auto" or bbox_lonlat is not None:
        box = transform_bounds(LONLAT, target, *extent_ll, densify_pts=21)
    else:
        box = transform_bounds(ref.crs, target, *ref.bounds, densify_pts=21)
    x0, y0 = math.floor(box[0] / cs) * cs, math.floor(box[1] / cs) * cs
    x1, y1 = math.ceil(box[2] / cs) * cs, math.ceil(box[3] / cs) * cs
    width, height = int(round((x1 - x0) / cs)), int(round((y1 - y0) / cs))
    auto_overlap = grid_from == "auto" and lc is not None
    what = "both rasters' overlap" if auto_overlap else f"the {ref.role}'s footprint"
    how = f"{what}{' cut by bbox' if bbox_lonlat else ''}; cell {cs:g} m ({how_cs})"
    return GridPlan(target, Affine(cs, 0.0, x0, 0.0, -cs, y1), height, width, cs, cs, how)


def _cut_bbox(
    extent: tuple[float, float, float, float], bbox: tuple[float, float, float, float]
) -> tuple[float, float, float, float]:
    w, s, e, n = (float(v) for v in bbox)
    if not (-180 <= w < e <= 180 and -90 <= s < n <= 90):
        raise InputError(
            f"bbox_lonlat must be (west, south, east, north) in degrees with west < east and "
            f"south < north, got {bbox!r}"
        )
    cut = _box_intersection(extent, (w, s, e, n))
    if cut is None:
        raise RasterError(
            f"bbox_lonlat {_fmt_box((w, s, e, n))} does not overlap the rasters' area "
            f"{_fmt_box(extent)}; give a bbox inside it"
        )
    return cut


def _target_crs(
    crs: str | None, ref: _Raster, extent_ll: tuple[float, float, float, float], grid_from: GridFrom
) -> CRS:
    if crs is not None and str(crs).lower() != "auto":
        try:
            target = CRS.from_user_input(crs)
        except rasterio.errors.CRSError as exc:
            raise InputError(f"cannot understand crs={crs!r} ({exc}); give e.g. 'EPSG:32612'") from exc
        if not _is_metric(target):
            raise InputError(f"crs={crs!r} is not a projected CRS in metres; give e.g. a UTM zone")
        return target
    if crs is None and grid_from != "auto" and _is_metric(ref.crs):
        return ref.crs
    lon, lat = (extent_ll[0] + extent_ll[2]) / 2, (extent_ll[1] + extent_ll[3]) / 2
    return CRS.from_epsg(utm_epsg(lon, lat))


def _exact_grid(ref: _Raster, bbox_lonlat: tuple[float, float, float, float] | None) -> GridPlan:
    """The reference raster's own grid, optionally cut to the cells a lon/lat bbox touches."""
    dx, dy = abs(ref.transform.a), abs(ref.transform.e)
    if abs(dx - dy) / max(dx, dy) > MAX_ANISOTROPY:
        raise InputError(
            f"{ref.role} {ref.path} has non-square pixels ({dx:g} x {dy:g}); pass cell_size_m "
            "to resample onto square cells"
        )
    f = float(ref.crs.linear_units_factor[1])
    h, w = ref.shape
    r0, r1, c0, c1 = 0, h, 0, w
    if bbox_lonlat is not None:
        box = transform_bounds(LONLAT, ref.crs, *bbox_lonlat, densify_pts=21)
        inv = ~ref.transform
        cols, rows = zip(*(_apply(inv, x, y) for x in (box[0], box[2]) for y in (box[1], box[3])))
        c0, c1 = max(0, math.floor(min(cols))), min(w, math.ceil(max(cols)))
        r0, r1 = max(0, math.floor(min(rows))), min(h, math.ceil(max(rows)))
        if c0 >= c1 or r0 >= r1:
            raise RasterError(f"bbox_lonlat {bbox_lonlat} does not overlap {ref.path}")
    transform = _shift(ref.transform, c0, r0)
    how = f"the {ref.role}'s own grid{' cut by bbox' if bbox_lonlat else ''} (no resampling)"
    return GridPlan(ref.crs, transform, r1 - r0, c1 - c0, dx * f, dy * f, how)


def _crs_string(crs: CRS) -> str:
    """``EPSG:n`` when the CRS is exactly that code, else its WKT (never a loose match: the
    zion NLCD's "UTM zone 12 on GRS80" would loosely match a Mexican datum)."""
    return _crs_string_cached(crs.to_wkt())


@functools.lru_cache(maxsize=64)
def _crs_string_cached(wkt: str) -> str:
    # Identifying a CRS against the EPSG database costs ~0.3 s; do it once per CRS.
    code = CRS.from_wkt(wkt).to_epsg(confidence_threshold=100)
    return f"EPSG:{code}" if code else wkt


# --------------------------------------------------------------------------- warping


def _warp(
    src: np.ndarray,
    r: _Raster,
    plan: GridPlan,
    resampling: Resampling,
    dst_dtype: type,
    src_nodata: float | None,
    dst_nodata: float,
) -> np.ndarray:
    if plan.matches(r):
        return src.astype(dst_dtype, copy=False)
    if (
        r.crs == plan.crs
        and r.transform.a == plan.transform.a
        and r.transform.e == plan.transform.e
    ):
        window = _subgrid_offset(r, plan)
        if window is not None:  # the plan is a cut of r's own grid
            r0, c0 = window
            return src[r0 : r0 + plan.height, c0 : c0 + plan.width].astype(dst_dtype, copy=True)
    dst = np.full((plan.height, plan.width), dst_nodata, dtype=dst_dtype)
    reproject(
        source=src,
        destination=dst,
        src_transform=r.transform,
        src_crs=r.crs,
        src_nodata=src_nodata,
        dst_transform=plan.transform,
        dst_crs=plan.crs,
        dst_nodata=dst_nodata,
        resampling=resampling,
        num_threads=max(1, min(4, os.cpu_count() or 1)),
        warp_mem_limit=256,
    )
    return dst


def _subgrid_offset(r: _Raster, plan: GridPlan) -> tuple[int, int] | None:
    col, row = _apply(~r.transform, plan.transform.c, plan.transform.f)
    r0, c0 = int(round(row)), int(round(col))
    aligned = abs(row - r0) < 1e-6 and abs(col - c0) < 1e-6
    inside = r0 >= 0 and c0 >= 0 and r0 + plan.height <= r.shape[0] and c0 + plan.width <= r.shape[1]
    return (r0, c0) if aligned and inside else None


# --------------------------------------------------------------------------- derivatives

# Neighbour offsets (dr, dc) of the 3x3 window, centre excluded.
_NEIGHBOURS: tuple[tuple[int, int], ...] = (
    (-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1),
)
Window = dict[tuple[int, int], np.ndarray]


def grade_pct_horn(elev_m: np.ndarray, dx_m: float, dy_m: float) -> np.ndarray:
    """Slope magnitude in percent (100 * |grad z|) by Horn's 3x3 method; NaN where elevation is
    NaN.  ``dx_m``/``dy_m``: column / row spacing in metres.  A missing neighbour (NaN or off
    the grid) is extrapolated on the plane through the centre with the axial slopes, so the
    result is exact on planes everywhere, borders and holes included."""
    return _derivatives(elev_m, dx_m, dy_m)[0]


def roughness_plane_rms(elev_m: np.ndarray) -> np.ndarray:
    """Roughness in metres: RMS residual of each 3x3 window to its least-squares plane (0 on a
    plane; independent of cell size); NaN where elevation is NaN.  Missing neighbours are
    filled as in :func:`grade_pct_horn`."""
    return _derivatives(elev_m, 1.0, 1.0)[1]


def _derivatives(elev_m: np.ndarray, dx_m: float, dy_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(grade_pct, roughness_m) as float32.  Interior cells in row blocks with plain slicing;
    the few cells whose window touches a missing value are redone on gathered windows."""
    elev = np.asarray(elev_m)
    # float32 input is worked in float32 (half the memory traffic; offsets from the centre
    # keep the roughness sums well inside its precision); anything else in float64.
    work = np.float32 if elev.dtype == np.float32 else np.float64
    h, w = elev.shape
    zp = np.full((h + 2, w + 2), np.nan, dtype=work)
    zp[1:-1, 1:-1] = elev
    grade = np.empty((h, w), dtype=np.float32)
    rough = np.empty((h, w), dtype=np.float32)
    for r0 in range(0, h, _BLOCK_ROWS):
        r1 = min(h, r0 + _BLOCK_ROWS)
        centre = zp[r0 + 1 : r1 + 1, 1 : w + 1]
        win = {(dr, dc): zp[r0 + 1 + dr : r1 + 1 + dr, 1 + dc : w + 1 + dc] for dr, dc in _NEIGHBOURS}
        grade[r0:r1], rough[r0:r1] = _window_terms(centre, win, dx_m, dy_m)
    # NaN spreads from a missing neighbour: those cells (with an elevation) get filled windows.
    rows, cols = np.nonzero(np.isnan(grade) & np.isfinite(elev))
    if rows.size:
        centre = zp[rows + 1, cols + 1]
        raw = {(dr, dc): zp[rows + 1 + dr, cols + 1 + dc] for dr, dc in _NEIGHBOURS}
        grade[rows, cols], rough[rows, cols] = _window_terms(centre, _fill(centre, raw), dx_m, dy_m)
    return grade, rough


def _window_terms(
    centre: np.ndarray, n: Window, dx_m: float, dy_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Horn grade (%) and plane-residual RMS (m) from a centre and its 8 neighbours."""
    # Work on offsets from the centre: the weights of every sum below add up to zero, so the
    # results are unchanged, and float32 keeps full precision at 4000 m elevations.
    d = {k: v - centre for k, v in n.items()}
    ex = (d[(-1, 1)] + 2 * d[(0, 1)] + d[(1, 1)]) - (d[(-1, -1)] + 2 * d[(0, -1)] + d[(1, -1)])
    ey = (d[(1, -1)] + 2 * d[(1, 0)] + d[(1, 1)]) - (d[(-1, -1)] + 2 * d[(-1, 0)] + d[(-1, 1)])
    gx, gy = ex / (8 * dx_m), ey / (8 * dy_m)
    grade = 100.0 * np.sqrt(gx * gx + gy * gy)
    # Least-squares plane over the 9 cells at x, y in {-1, 0, 1}: sum x^2 = sum y^2 = 6, the
    # plane's x / y coefficients are sum(x d) / 6, sum(y d) / 6, its mean sum(d) / 9.
    s1 = np.zeros_like(centre)
    s2 = np.zeros_like(centre)
    for v in d.values():
        s1 += v
        s2 += v * v
    sx = (d[(-1, 1)] + d[(0, 1)] + d[(1, 1)]) - (d[(-1, -1)] + d[(0, -1)] + d[(1, -1)])
    sy = (d[(1, -1)] + d[(1, 0)] + d[(1, 1)]) - (d[(-1, -1)] + d[(-1, 0)] + d[(-1, 1)])
    rss = s2 - s1 * s1 / 9.0 - sx * sx / 6.0 - sy * sy / 6.0
    return grade, np.sqrt(np.maximum(rss, 0.0) / 9.0)


def _fill(centre: np.ndarray, raw: Window) -> Window:
    """Missing neighbours extrapolated on the plane through the centre whose slopes come from
    the axial neighbours (central difference if both exist, one-sided if one, flat if none)."""
    miss = {k: np.isnan(v) for k, v in raw.items()}
    slope_c = _axial_slope(centre, raw[(0, -1)], raw[(0, 1)], miss[(0, -1)], miss[(0, 1)])
    slope_r = _axial_slope(centre, raw[(-1, 0)], raw[(1, 0)], miss[(-1, 0)], miss[(1, 0)])
    return {
        (dr, dc): np.where(miss[(dr, dc)], centre + dr * slope_r + dc * slope_c, v)
        for (dr, dc), v in raw.items()
    }


def _axial_slope(
    c: np.ndarray, lo: np.ndarray, hi: np.ndarray, lo_miss: np.ndarray, hi_miss: np.ndarray
) -> np.ndarray:
    """Elevation change per cell along one axis from the neighbours at -1 and +1."""
    both = (hi - lo) / 2.0
    return np.where(lo_miss, np.where(hi_miss, 0.0, hi - c), np.where(hi_miss, c - lo, both))


# --------------------------------------------------------------------------- the entry point


def load_terrain(
    dem_path: str | os.PathLike[str],
    landcover_path: str | os.PathLike[str] | None = None,
    *,
    legend: str | os.PathLike[str] | Legend = "nlcd",
    default_class: str | None = None,
    crs: str | None = None,
    cell_size_m: float | None = None,
    grid_from: GridFrom = "auto",
    bbox_lonlat: tuple[float, float, float, float] | None = None,
) -> Terrain:
    """Co-register a DEM and a land-cover raster onto one metric grid as a :class:`Terrain`.

    - ``landcover_path=None``: DEM-only input; every cell with an elevation gets
      ``default_class`` (required then).
    - ``legend``: built-in legend name, legend CSV path or :class:`Legend`;
      ``default_class`` also fills codes the legend maps to ``default`` (e.g. ``rgi_glacier``).
    - ``crs``: target CRS (projected, metres); ``None``/``"auto"``: the reference raster's
      own CRS if it is metric, else the UTM zone of the map centre.
    - ``cell_size_m``: target cell size; ``None``: the reference grid's, else the DEM's in m.
    - ``grid_from``: ``"dem"`` / ``"landcover"``: that raster's footprint (and its exact grid
      if it is metric and neither ``crs`` nor ``cell_size_m`` is given); ``"auto"``: where the
      two rasters overlap.
    - ``bbox_lonlat``: ``(west, south, east, north)`` in degrees (WGS84) to cut the map to.

    Raises RasterError (missing/unreadable file, no CRS, rasters that overlap on less than
    :data:`MIN_OVERLAP_FRACTION` of the smaller footprint, unknown class codes, all nodata,
    fewer than 8x8 valid cells, implausible elevations, a source raster over
    :data:`MAX_SOURCE_CELLS`) and InputError for bad parameters (or a target grid over
    :data:`MAX_GRID_CELLS`, the measured memory limit of :mod:`hophy_store.limits`; the
    message names the memory it would need and a cell size that fits).
    """
    t0 = time.perf_counter()
    if grid_from not in ("auto", "dem", "landcover"):
        raise InputError(f"grid_from must be 'auto', 'dem' or 'landcover', got {grid_from!r}")
    if default_class is not None:
        class_code(default_class)
    dem = _read_raster(dem_path, "DEM")
    z_src, n_nonfinite = _dem_as_float(dem)
    lc = None if landcover_path is None else _read_raster(landcover_path, "land-cover raster")
    leg: Legend | None = None
    if lc is not None:
        leg = legend if isinstance(legend, Legend) else load_legend(legend)
        _check_landcover_has_data(lc)
    elif default_class is None:
        raise InputError(
            f"DEM-only input ({dem.path}) needs default_class= one of {list(HOPHY_CLASSES)}, "
            "or a land-cover raster"
        )
    plan = _plan_grid(
        dem, lc, crs=crs, cell_size_m=cell_size_m, grid_from=grid_from, bbox_lonlat=bbox_lonlat
    )
    _check_grid_size(plan)
    elev = _warp(z_src, dem, plan, Resampling.bilinear, np.float32, np.nan, np.nan)
    landcover = _landcover_on_grid(lc, leg, plan, elev, default_class)
    has_elev = np.isfinite(elev)
    valid = has_elev & (landcover > 0)
    _check_enough_cells(plan, valid, dem, lc)
    grade, rough = _derivatives(elev, plan.dx_m, plan.dy_m)
    landcover[~valid] = 0
    for layer in (elev, grade, rough):
        layer[~valid] = np.nan
    transform = tuple(plan.transform)[:6]
    grid = Grid(plan.height, plan.width, transform, _crs_string(plan.crs), plan.cell_size_m)
    seconds = time.perf_counter() - t0
    source = _provenance(dem, lc, leg, plan, default_class, bbox_lonlat, n_nonfinite, seconds)
    return Terrain(grid, elev, landcover, grade, rough, valid, source)


def _landcover_on_grid(
    lc: _Raster | None,
    leg: Legend | None,
    plan: GridPlan,
    elev: np.ndarray,
    default_class: str | None,
) -> np.ndarray:
    if lc is None or leg is None:
        out = np.zeros(elev.shape, dtype=np.uint8)
        out[np.isfinite(elev)] = class_code(default_class or "")
        return out
    src = lc.data
    codes_dtype = np.int32 if src.dtype.kind in "iub" else np.float64
    codes = _warp(src, lc, plan, Resampling.nearest, codes_dtype, lc.nodata, _OUTSIDE)
    nodata = [_OUTSIDE] + ([lc.nodata] if lc.nodata is not None else [])
    return apply_legend(codes, leg, nodata, default_class=default_class, source=str(lc.path))


def _check_enough_cells(plan: GridPlan, valid: np.ndarray, dem: _Raster, lc: _Raster | None) -> None:
    n = int(np.count_nonzero(valid))
    files = f"DEM {dem.path}" + (f" and land cover {lc.path}" if lc is not None else "")
    if n == 0:
        raise RasterError(
            f"no cell of the target grid ({plan.height} x {plan.width}) has both an elevation and "
            f"a land-cover class ({files}): the rasters are nodata where they overlap"
        )
    need = MIN_VALID_SIDE * MIN_VALID_SIDE
    if plan.height < MIN_VALID_SIDE or plan.width < MIN_VALID_SIDE or n < need:
        raise RasterError(
            f"the map is too small: {plan.height} x {plan.width} cells with {n} valid ({files}); "
            f"need at least {MIN_VALID_SIDE} x {MIN_VALID_SIDE} valid cells: enlarge the bbox or "
            "use a smaller cell_size_m"
        )


def _provenance(
    dem: _Raster,
    lc: _Raster | None,
    leg: Legend | None,
    plan: GridPlan,
    default_class: str | None,
    bbox_lonlat: tuple[float, float, float, float] | None,
    n_nonfinite: int,
    seconds: float,
) -> dict[str, str]:
    return {
        "dem_file": dem.path.name,
        "dem_sha256": dem.sha256,
        "dem_crs": _crs_string(dem.crs),
        "landcover_file": lc.path.name if lc else "",
        "landcover_sha256": lc.sha256 if lc else "",
        "landcover_crs": _crs_string(lc.crs) if lc else "",
        "legend": leg.name if leg else "",
        "legend_sha256": leg.sha256 if leg else "",
        "default_class": default_class or "",
        "crs": _crs_string(plan.crs),
        "grid": plan.how,
        "pixel_size_m": f"{plan.dx_m:.6f} x {plan.dy_m:.6f}",
        "resampling": "elevation: "
        + ("none" if plan.matches(dem) else "bilinear")
        + "; land cover: "
        + ("none" if lc is None or plan.matches(lc) else "nearest"),
        "bbox_lonlat": ",".join(f"{v:.6f}" for v in bbox_lonlat) if bbox_lonlat else "",
        "dem_nonfinite_as_nodata": str(n_nonfinite),
        "grade_method": _GRADE_METHOD,
        "roughness_method": _ROUGHNESS_METHOD,
        "ingest_seconds": f"{seconds:.3f}",
    }
