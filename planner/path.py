"""The result of a path query."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

#: Query outcomes.  EXACT: a path was found (its cost is exact for the corridor searched);
#: NO_PATH: no path exists on the whole grid; TIMEOUT: the time limit ran out first.
STATUSES = ("EXACT", "NO_PATH", "TIMEOUT", "INVALID_START", "INVALID_GOAL")


@dataclass(frozen=True, eq=False)
class Path:
    """A planned route and its figures.

    ``cells`` are ``(row, col)`` on the store grid, ``xy`` the cell centres in the store CRS,
    ``lonlat`` the same in WGS 84.  ``cost`` is the sum of the directed transition costs
    along ``cells``; ``length_m``, ``time_s`` and ``energy`` come from the same moves.
    """

    status: str
    cost: float = float("inf")
    length_m: float = 0.0
    time_s: float = 0.0
    energy: float = 0.0
    risk: float = 0.0
    cells: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    crs: str = ""
    query_ms: float = 0.0
    expansions: int = 0
    method: str = "hophy"
    agent: str = ""
    message: str = ""
    stats: dict[str, Any] = field(default_factory=dict)

    @cached_property
    def lonlat(self) -> np.ndarray:
        """(n, 2) lon/lat of the path cells (computed on first use)."""
        if not self.crs:
            return np.zeros((0, 2))
        from .coords import to_lonlat

        return to_lonlat(self.crs, self.xy)

    @property
    def feasible(self) -> bool:
        return self.status == "EXACT"

    def to_dict(self, *, with_path: bool = True) -> dict[str, Any]:
        d: dict[str, Any] = {
            "status": self.status,
            "feasible": self.feasible,
            "cost": float(self.cost) if self.feasible else None,
            "length_m": float(self.length_m),
            "time_s": float(self.time_s),
            "energy": float(self.energy),
            "query_ms": round(float(self.query_ms), 3),
            "expansions": int(self.expansions),
            "method": self.method,
            "agent": self.agent,
        }
        if self.message:
            d["message"] = self.message
        if self.stats:
            d["stats"] = self.stats
        if with_path:
            d["path_cells"] = self.cells.astype(int).tolist()
        return d

    def to_geojson(self) -> dict[str, Any]:
        """A GeoJSON Feature: LineString in lon/lat with the figures as properties."""
        props = self.to_dict(with_path=False)
        return {
            "type": "Feature",
            "geometry": {"type": "LineString",
                         "coordinates": [[round(float(x), 8), round(float(y), 8)]
                                         for x, y in self.lonlat]},
            "properties": props,
        }
