"""Endpoint parsing and coordinate conversion between cells, the store CRS and lon/lat."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from hophy_store.errors import InputError
from hophy_store.grid import Grid, from_lonlat, to_lonlat

__all__ = ["CRS_CHOICES", "Cell", "parse_pair", "parse_point", "to_lonlat", "from_lonlat"]

CRS_CHOICES = ("cell", "map", "lonlat")


class Cell(NamedTuple):
    """A grid cell by ``row`` (from the top) and ``col`` (from the left).

    Python takes cells as ``(row, col)``, as numpy and rasterio index rasters; a ``Cell``
    names the two.  The command line writes cells as ``X,Y``, column first, like any other
    coordinate pair: ``--start 20,30`` is ``Cell(row=30, col=20)``.
    """

    row: int
    col: int

    @classmethod
    def from_xy(cls, x: float, y: float, what: str = "cell") -> "Cell":
        """The cell at column ``x`` and row ``y`` (integers)."""
        if x != int(x) or y != int(y):
            raise InputError(f"{what} ({x:g}, {y:g}): cell coordinates must be integers")
        return cls(int(y), int(x))

    @classmethod
    def parse_xy(cls, text: str, what: str = "cell") -> "Cell":
        """The cell of ``"X,Y"`` text (column,row), as the command line writes it."""
        return cls.from_xy(*parse_pair(text, what), what=what)


def parse_pair(value: Any, what: str) -> tuple[float, float]:
    """Two finite numbers from ``"a,b"`` text or a pair (tuple, list, array)."""
    if isinstance(value, str):
        parts = value.replace(";", ",").split(",")
        if len(parts) != 2:
            raise InputError(f"{what} {value!r} must be two numbers 'X,Y'")
        try:
            a, b = float(parts[0]), float(parts[1])
        except ValueError:
            raise InputError(f"{what} {value!r} must be two numbers 'X,Y'") from None
    else:
        try:
            arr = np.asarray(value, dtype=np.float64).ravel()
        except (TypeError, ValueError):
            raise InputError(f"{what} {value!r} must be a pair of numbers") from None
        if arr.shape != (2,):
            raise InputError(f"{what} {value!r} must be a pair of numbers, got {arr.size} values")
        a, b = float(arr[0]), float(arr[1])
    if not (np.isfinite(a) and np.isfinite(b)):
        raise InputError(f"{what} {value!r} has a non-finite coordinate")
    return a, b


def parse_point(value: Any, crs: str, grid: Grid, *, what: str = "point") -> tuple[int, int]:
    """Cell ``(row, col)`` of a point given as ``(row, col)`` (``crs="cell"``), ``(x, y)`` in the
    store CRS (``"map"``) or ``(lon, lat)`` (``"lonlat"``).  The cell may lie outside the grid."""
    if crs not in CRS_CHOICES:
        raise InputError(f"unknown crs {crs!r}; choose one of {list(CRS_CHOICES)}")
    a, b = parse_pair(value, what)
    if crs == "cell":
        if a != int(a) or b != int(b):
            raise InputError(f"{what} {value!r}: cell coordinates must be integers (row, col)")
        return int(a), int(b)
    if crs == "lonlat":
        if not (-180.0 <= a <= 180.0 and -90.0 <= b <= 90.0):
            raise InputError(f"{what} {value!r} is not a lon,lat pair (lon in [-180,180], "
                             "lat in [-90,90])")
        xy = from_lonlat(grid.crs, np.array([[a, b]]))
        a, b = float(xy[0, 0]), float(xy[0, 1])
    r, c = grid.map_to_cell(np.array([a]), np.array([b]))
    return int(r[0]), int(c[0])




_pair = parse_pair  # the former private name
