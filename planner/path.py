"""The result of a path query."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np


class Status(str, enum.Enum):
    """The outcome of a path query (a ``str``: compares equal to its name, dumps as it).

    - ``EXACT``: a path certified optimal on the planner's directed costs (HOPHY, the
      full-grid oracle);
    - ``FEASIBLE``: a valid path scored on the same costs, not certified optimal (the
      baselines);
    - ``NO_PATH``: no path found (HOPHY and the oracle: none exists for this agent and
      context; a baseline: its own search found none, one may still exist);
    - ``TIMEOUT``: the time limit ran out first;
    - ``INVALID_START`` / ``INVALID_GOAL``: the endpoint cannot be used (the message says why:
      outside the map, no data, a class the agent may not enter, blocked, a closed GSNode).
    """

    EXACT = "EXACT"
    FEASIBLE = "FEASIBLE"
    NO_PATH = "NO_PATH"
    TIMEOUT = "TIMEOUT"
    INVALID_START = "INVALID_START"
    INVALID_GOAL = "INVALID_GOAL"

    # print and format as the plain name, like the strings these statuses used to be
    __str__ = str.__str__
    __format__ = str.__format__

    @property
    def feasible(self) -> bool:
        """True when the query returned a path (EXACT or FEASIBLE)."""
        return self in _WITH_PATH

    @property
    def certified(self) -> bool:
        """True when the path is certified optimal (EXACT)."""
        return self is Status.EXACT


_WITH_PATH = frozenset((Status.EXACT, Status.FEASIBLE))


@dataclass(frozen=True, eq=False)
class Path:
    """A planned route and its figures.

    ``status`` is a :class:`Status` (a plain string is converted).  ``cells`` are
    ``(row, col)`` on the store grid, ``xy`` the cell centres in the store CRS, ``lonlat`` the
    same in WGS 84.  ``cost`` is the sum of the directed transition costs along ``cells``;
    ``length_m``, ``time_s`` and ``energy`` come from the same moves.
    """

    status: Status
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

    def __post_init__(self) -> None:
        if not isinstance(self.status, Status):
            object.__setattr__(self, "status", Status(self.status))

    @cached_property
    def lonlat(self) -> np.ndarray:
        """(n, 2) lon/lat of the path cells (computed on first use)."""
        if not self.crs:
            return np.zeros((0, 2))
        from .coords import to_lonlat

        return to_lonlat(self.crs, self.xy)

    @property
    def feasible(self) -> bool:
        """True when a path was found: EXACT (certified optimal) or FEASIBLE."""
        return self.status.feasible

    def to_dict(self, *, with_path: bool = True) -> dict[str, Any]:
        d: dict[str, Any] = {
            "status": self.status.value,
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
