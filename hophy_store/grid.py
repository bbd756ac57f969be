"""The metric cell grid every layer lives on, and the 8-connected move set.

Cells are ``(row, col)``; the flat index of a cell is ``row * width + col``.  Directions are
numbered N, NE, E, SE, S, SW, W, NW (k = 0..7); this order is part of the public interface
(the cost export's band order, the planner's cost arrays).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError

#: The CRS of longitude/latitude in degrees (WGS84).
LONLAT: str = "EPSG:4326"

#: (dr, dc) per direction k: N, NE, E, SE, S, SW, W, NW.
DIRS: np.ndarray = np.array(
    [(-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1)], dtype=np.int64
)
DIR_NAMES: tuple[str, ...] = ("N", "NE", "E", "SE", "S", "SW", "W", "NW")
#: Length of each move in cells (1 axial, sqrt 2 diagonal).
DIR_LEN: np.ndarray = np.sqrt((DIRS**2).sum(axis=1)).astype(np.float64)
#: Index of the opposite direction.
DIR_OPPOSITE: np.ndarray = np.array([4, 5, 6, 7, 0, 1, 2, 3], dtype=np.int64)
#: Row and column offsets of the directions, each a contiguous int64 array (numba kernels
#: read them as module constants).
DIR_DR: np.ndarray = np.ascontiguousarray(DIRS[:, 0])
DIR_DC: np.ndarray = np.ascontiguousarray(DIRS[:, 1])
#: Direction k of a step (dr, dc) in -1..1, at index (dr + 1) * 3 + (dc + 1); -1 for (0, 0).
DIR_OF_STEP: np.ndarray = np.full(9, -1, dtype=np.int64)
DIR_OF_STEP[(DIRS[:, 0] + 1) * 3 + (DIRS[:, 1] + 1)] = np.arange(len(DIRS))


def step_dirs(steps: np.ndarray) -> np.ndarray:
    """Direction k (int64) of each row ``(dr, dc)`` of an ``(n, 2)`` array of 8-neighbour steps
    (-1 for a ``(0, 0)`` step; the caller checks that each part is in -1..1)."""
    steps = np.asarray(steps, dtype=np.int64)
    return DIR_OF_STEP[(steps[:, 0] + 1) * 3 + (steps[:, 1] + 1)]


@dataclass(frozen=True)
class Grid:
    """A north-up metric grid: ``height`` x ``width`` square cells of ``cell_size_m``.

    ``transform`` is the GDAL/rasterio affine ``(a, b, c, d, e, f)``:
    ``x = a*col + b*row + c``, ``y = d*col + e*row + f`` for the cell's upper-left corner.
    ``crs`` is any string rasterio understands (``"EPSG:32612"`` or WKT).
    """

    height: int
    width: int
    transform: tuple[float, float, float, float, float, float]
    crs: str
    cell_size_m: float

    def __post_init__(self) -> None:
        if self.height < 1 or self.width < 1:
            raise InputError(f"grid must have at least one cell, got {self.height} x {self.width}")
        if not (self.cell_size_m > 0):
            raise InputError(f"cell size must be positive, got {self.cell_size_m!r} m")
        if len(self.transform) != 6:
            raise InputError(f"transform needs 6 coefficients, got {self.transform!r}")

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    @property
    def n_cells(self) -> int:
        return self.height * self.width

    def cell_to_map(self, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map coordinates (store CRS) of cell centres."""
        a, b, c, d, e, f = self.transform
        cc = np.asarray(cols, dtype=np.float64) + 0.5
        rr = np.asarray(rows, dtype=np.float64) + 0.5
        return a * cc + b * rr + c, d * cc + e * rr + f

    def map_to_rc(self, xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fractional (row, col) of map coordinates (cell centres at +0.5)."""
        a, b, c, d, e, f = self.transform
        det = a * e - b * d
        x = np.asarray(xs, dtype=np.float64) - c
        y = np.asarray(ys, dtype=np.float64) - f
        return (-d * x + a * y) / det, (e * x - b * y) / det

    def map_to_cell(self, xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cell (row, col) containing each map coordinate; may lie outside the grid."""
        row, col = self.map_to_rc(xs, ys)
        return np.floor(row).astype(np.int64), np.floor(col).astype(np.int64)

    def contains(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        rows = np.asarray(rows)
        cols = np.asarray(cols)
        return (rows >= 0) & (rows < self.height) & (cols >= 0) & (cols < self.width)

    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) in the store CRS."""
        a, b, c, d, e, f = self.transform
        xs = [c, c + a * self.width, c + b * self.height, c + a * self.width + b * self.height]
        ys = [f, f + d * self.width, f + e * self.height, f + d * self.width + e * self.height]
        return (min(xs), min(ys), max(xs), max(ys))


def to_lonlat(crs: str, xy: np.ndarray) -> np.ndarray:
    """``(n, 2)`` lon/lat (degrees, float64) of ``(n, 2)`` coordinates in ``crs``."""
    return _transform_points(crs, LONLAT, xy)


def from_lonlat(crs: str, lonlat: np.ndarray) -> np.ndarray:
    """``(n, 2)`` coordinates in ``crs`` (float64) of ``(n, 2)`` lon/lat in degrees."""
    return _transform_points(LONLAT, crs, lonlat)


def _transform_points(src: str, dst: str, pts: np.ndarray) -> np.ndarray:
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 0:
        return np.zeros((0, 2))
    from rasterio.warp import transform  # rasterio loads GDAL: only when a point is moved

    a, b = transform(src, dst, pts[:, 0].tolist(), pts[:, 1].tolist())
    return np.stack([np.asarray(a), np.asarray(b)], axis=1)
