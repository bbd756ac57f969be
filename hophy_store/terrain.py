"""The co-registered cell layers a hierarchy is built from."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import InputError
from .grid import Grid

#: The 8 HOPHY land-cover classes; code = index + 1.  Code 0 means "no class" (invalid cell).
HOPHY_CLASSES: tuple[str, ...] = (
    "forest",
    "shrub",
    "herbaceous",
    "wetland",
    "cropland",
    "barren",
    "developed",
    "water_snow",
)
CLASS_CODE: dict[str, int] = {name: i + 1 for i, name in enumerate(HOPHY_CLASSES)}
WATER_SNOW: int = CLASS_CODE["water_snow"]

#: Grade bins: b = 0: [0, 10] %, 1: (10, 20] %, 2: (20, 35] %; 3 stands for > 35 % (label 25).
GRADE_BIN_EDGES_PCT: tuple[float, float, float] = (10.0, 20.0, 35.0)
STEEP_LABEL: int = 25


def grade_bin(grade_pct: np.ndarray) -> np.ndarray:
    """Grade bin per cell (uint8 0..3; 3 = steeper than 35 %)."""
    g = np.asarray(grade_pct)
    out = np.zeros(g.shape, dtype=np.uint8)
    out[g > GRADE_BIN_EDGES_PCT[0]] = 1
    out[g > GRADE_BIN_EDGES_PCT[1]] = 2
    out[g > GRADE_BIN_EDGES_PCT[2]] = 3
    return out


def joint_label(landcover: np.ndarray, grade_pct: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Joint label ``M = 3(l-1) + b + 1`` (1..24), 25 above 35 % grade, 0 on invalid cells."""
    lc = np.asarray(landcover).astype(np.int32)
    b = grade_bin(grade_pct).astype(np.int32)
    m = 3 * (lc - 1) + b + 1
    m[b == 3] = STEEP_LABEL
    m[~np.asarray(valid, dtype=bool) | (lc < 1)] = 0
    return m.astype(np.uint8)


@dataclass(frozen=True, eq=False)
class Terrain:
    """Cell layers on one metric grid.

    - ``elevation_m``: float32, NaN where invalid
    - ``landcover``: uint8 HOPHY class code 1..8, 0 where invalid
    - ``grade_pct``: float32 slope magnitude in percent (rise/run * 100), NaN where invalid
    - ``roughness``: float32 terrain roughness in metres (see ``ingest`` for the method),
      NaN where invalid
    - ``valid``: bool; invalid cells are never traversable
    - ``source``: provenance strings (file names, legend, resampling) stored with the map
    """

    grid: Grid
    elevation_m: np.ndarray
    landcover: np.ndarray
    grade_pct: np.ndarray
    roughness: np.ndarray
    valid: np.ndarray
    source: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        shape = self.grid.shape
        for name, dtype in (
            ("elevation_m", np.float32),
            ("landcover", np.uint8),
            ("grade_pct", np.float32),
            ("roughness", np.float32),
            ("valid", np.bool_),
        ):
            arr = getattr(self, name)
            if not isinstance(arr, np.ndarray) or arr.shape != shape or arr.dtype != dtype:
                got = (getattr(arr, "shape", None), getattr(arr, "dtype", None))
                raise InputError(f"Terrain.{name} must be {np.dtype(dtype)} {shape}, got {got}")
        if not self.valid.any():
            raise InputError("Terrain has no valid cell: every cell is nodata or unclassified")

    @property
    def label(self) -> np.ndarray:
        """Joint label raster (uint8, 0 invalid)."""
        return joint_label(self.landcover, self.grade_pct, self.valid)
