"""Contextual update operators Ω = (τ, {e_i}, φ_V, φ_E), applied to the store as change sets.

τ is the operator's ``kind`` (cost | feasibility | relabel); the support U(Ω) = ∩ e_i is
selected by SQL over ``memberships`` and the indexed single-valued columns (land cover, grade
bin, the agent bitmask); φ_V / φ_E are computed in memory on the support rows and their
incident directed edges (an in-memory CSR mirror of ``gsnode_edges``).  ``Updater.apply``
then writes, in one DuckDB transaction, the state (``UPDATE … FROM`` registered Arrow
tables), the ``changelog`` row and the change rows: an outbox, all or nothing.

Operators: :class:`Rain`, :class:`Block`, :class:`Clear`, :class:`SetAgentFeasibility`,
:class:`Relabel`, :class:`Inverse`.  Every one accepts ``within``: extra hyperedge keys
(``"landcover=forest"``, ``"grade_bin=1"``, ``"agent=jackal"`` or any ``hyperedges.key``)
intersected into its support.

Decisions: a no-op update still takes a seq (an empty change set), so the changelog records
every accepted operator and subscribers see contiguous numbers.  Weather and blockage
hyperedges are created once per area (keyed by a digest of its cells) and kept as history;
they are not state, so inverses do not remove them.  Edge feasibility is always
``feasible[src] and feasible[dst]``.  ``Block`` only closes nodes, ``Clear`` only opens them.
One ``Updater`` per store file is the only writer of context state (its mirrors assume so).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, ClassVar, Iterable, Sequence

import duckdb
import numpy as np
import pyarrow as pa

from .changes import (AGENT_PREFIX, CELL_IDS, EDGE_IDS, KINDS, NODE_IDS, ChangeSet, ChangeTable,
                      cell_changes, cell_runs, concat, edge_changes, expand_runs,
                      node_changes)
from .agentspec import AgentSpec
from .errors import InputError, NotFoundError, StoreError
from .grid import Grid
from .store import Store
from .terrain import CLASS_CODE, HOPHY_CLASSES, STEEP_LABEL, grade_bin
from .weather import WEATHER_CODE, check_level, friction_factor

__all__ = ["Area", "Operator", "Rain", "Block", "Clear", "SetAgentFeasibility", "Relabel",
           "Inverse", "Updater", "define_hyperedge"]

LONLAT = "EPSG:4326"


# -- areas ----------------------------------------------------------------------------------------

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
            path = Path(value)
            if not path.is_file():
                raise InputError(f"area file {path} does not exist; pass a GeoJSON file in lon/lat")
            try:
                value = json.loads(path.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise InputError(f"area file {path} is not GeoJSON: {exc}") from None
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
        return _full_mask(grid.shape, *self.cell_window(grid))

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


def _cells_digest(cells: np.ndarray, n_cells: int) -> str:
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


def _full_mask(shape: tuple[int, int], win: tuple[int, int, int, int],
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


def _parse_area(area: Any) -> Area | None:
    return None if area is None else Area.parse(area)


def _parse_nodes(nodes: Any) -> tuple[int, ...] | None:
    if nodes is None:
        return None
    arr = np.asarray(nodes)
    if arr.ndim != 1 or (arr.size and not np.issubdtype(arr.dtype, np.integer)):
        raise InputError(f"nodes must be a 1-D sequence of GSNode ids (integers), got {arr!r:.80}")
    if arr.size and arr.min() < 0:
        raise InputError(f"GSNode ids must be >= 0, got {int(arr.min())}")
    return tuple(int(v) for v in np.unique(arr))


def _parse_within(within: Iterable[str]) -> tuple[str, ...]:
    if isinstance(within, str):
        within = (within,)
    out = tuple(within)
    for key in out:
        if not isinstance(key, str) or "=" not in key:
            raise InputError(f"within keys look like 'landcover=forest', 'grade_bin=1' or "
                             f"'agent=jackal', got {key!r}")
    return out


# -- operators ------------------------------------------------------------------------------------

class Operator:
    """Base of the update operators (frozen dataclasses).  ``kind`` is τ."""

    operator: ClassVar[str] = ""

    @property
    def kind(self) -> str:
        raise NotImplementedError

    def params(self) -> dict[str, Any]:
        raise NotImplementedError

    def _plan(self, ctx: "_Context") -> "_Rows":
        raise NotImplementedError


@dataclass
class _Rows:
    nodes: list[ChangeTable] = field(default_factory=list)
    edges: list[ChangeTable] = field(default_factory=list)
    cells: list[ChangeTable] = field(default_factory=list)
    agent_bits: dict[str, int] = field(default_factory=dict)


def _common_params(area: Area | None, within: tuple[str, ...]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if area is not None:
        out["area"] = area.to_params()
    if within:
        out["within"] = list(within)
    return out


@dataclass(frozen=True)
class Rain(Operator):
    """Rain of ``level`` ("light" | "medium") over ``area`` (None: the whole map).

    Support: the weather hyperedge of the GSNodes touching the area ∩ each land-cover class;
    each node's friction factor becomes ``1 - reduction[class][level]`` (``weather.py``).
    """

    level: str
    area: Any = None
    within: tuple[str, ...] = ()
    operator: ClassVar[str] = "rain"

    def __post_init__(self) -> None:
        check_level(self.level)
        object.__setattr__(self, "area", _parse_area(self.area))
        object.__setattr__(self, "within", _parse_within(self.within))

    @property
    def kind(self) -> str:
        return "cost"

    def params(self) -> dict[str, Any]:
        return {"level": self.level, **_common_params(self.area, self.within)}

    def _plan(self, ctx: "_Context") -> "_Rows":
        filters = ctx.within_filters(self.within)
        if self.area is None:
            ctx.whole_map_hyperedge("weather")  # ∩ all nodes is the identity: not a filter
        else:
            filters.append(("hyperedge", ctx.area_hyperedge("weather", ctx.area_cells(self.area))))
        rows = ctx.support(("landcover", "friction_factor", "weather"), filters)
        code = WEATHER_CODE[self.level]
        ids = rows["node_id"]
        new_f = friction_factor(rows["landcover"], code)
        return _Rows(nodes=[_changed(ids, "friction_factor", rows["friction_factor"], new_f),
                            _changed(ids, "weather", rows["weather"], np.full(ids.shape, code))])


@dataclass(frozen=True)
class Block(Operator):
    """Block the valid cells of ``area``; GSNodes with ≥ ``min_cells`` blocked cells and a
    blocked fraction ≥ ``min_fraction`` become infeasible, with their incident directed edges."""

    area: Any
    min_cells: int = 4
    min_fraction: float = 0.08
    operator: ClassVar[str] = "block"

    def __post_init__(self) -> None:
        if self.area is None:
            raise InputError("Block needs an area (a polygon or GeoJSON); to block a whole map "
                             "there is nothing left to plan on")
        object.__setattr__(self, "area", _parse_area(self.area))
        _check_thresholds(self.min_cells, self.min_fraction)

    @property
    def kind(self) -> str:
        return "feasibility"

    def params(self) -> dict[str, Any]:
        return {"min_cells": int(self.min_cells), "min_fraction": float(self.min_fraction),
                **_common_params(self.area, ())}

    def _plan(self, ctx: "_Context") -> "_Rows":
        m = ctx.mirror
        cells = ctx.area_cells(self.area)
        he = ctx.area_hyperedge("blockage", cells)
        new_cells = cells[~m.cell_blocked[cells]]
        rows = ctx.support(("area_cells", "blocked_cells", "feasible"), [("hyperedge", he)])
        ids = rows["node_id"]
        add = _count_per_node(m.node_of_cell[new_cells], ids)
        count = rows["blocked_cells"] + add
        closed = _meets(count, rows["area_cells"], self.min_cells, self.min_fraction)
        feas = rows["feasible"] & ~closed
        return _Rows(nodes=[_changed(ids, "blocked_cells", rows["blocked_cells"], count),
                            _changed(ids, "feasible", rows["feasible"], feas)],
                     edges=[ctx.edge_rows(ids, feas)],
                     cells=[cell_changes(new_cells, "blocked", np.zeros(new_cells.size),
                                         np.ones(new_cells.size))])


def _check_thresholds(min_cells: int, min_fraction: float) -> None:
    if isinstance(min_cells, bool) or not isinstance(min_cells, (int, np.integer)) or min_cells < 1:
        raise InputError(f"min_cells must be an integer >= 1, got {min_cells!r} (paper: 4)")
    if not isinstance(min_fraction, (int, float)) or not (0.0 < float(min_fraction) <= 1.0):
        raise InputError(f"min_fraction must be in (0, 1], got {min_fraction!r} (paper: 0.08)")


def _meets(count: np.ndarray, area: np.ndarray, min_cells: int, min_fraction: float) -> np.ndarray:
    return (count >= min_cells) & (count >= min_fraction * area)


def _count_per_node(node_of_cells: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """How many of ``node_of_cells`` (node ids, -1: none) fall on each node of ``ids``
    (sorted)."""
    out = np.zeros(ids.shape, dtype=np.int64)
    if node_of_cells.size and ids.size and node_of_cells.min() >= 0:
        counts = np.bincount(node_of_cells, minlength=int(ids.max()) + 1)
        return counts[ids].astype(np.int64)
    if node_of_cells.size:
        u, c = np.unique(node_of_cells, return_counts=True)
        pos = np.searchsorted(ids, u)
        ok = (pos < ids.size) & (ids[np.minimum(pos, ids.size - 1)] == u) if ids.size else pos < 0
        out[pos[ok]] = c[ok]
    return out


_CLEAR_WHAT = ("all", "rain", "block")


@dataclass(frozen=True)
class Clear(Operator):
    """Back to the dry (``what="rain"``), unblocked (``"block"``) or both (``"all"``) state in
    ``area`` (None: everywhere).  Nodes whose blocked cells drop below the thresholds (or to
    zero) become feasible again; a clear never closes a node."""

    what: str = "all"
    area: Any = None
    min_cells: int = 4
    min_fraction: float = 0.08
    operator: ClassVar[str] = "clear"

    def __post_init__(self) -> None:
        if self.what not in _CLEAR_WHAT:
            raise InputError(f"Clear(what={self.what!r}): choose one of {list(_CLEAR_WHAT)}")
        object.__setattr__(self, "area", _parse_area(self.area))
        _check_thresholds(self.min_cells, self.min_fraction)

    @property
    def kind(self) -> str:
        # feasibility applies before cost: a clear of both is a feasibility change first
        return "cost" if self.what == "rain" else "feasibility"

    def params(self) -> dict[str, Any]:
        return {"what": self.what, "min_cells": int(self.min_cells),
                "min_fraction": float(self.min_fraction), **_common_params(self.area, ())}

    def _plan(self, ctx: "_Context") -> "_Rows":
        out = _Rows()
        touched = None if self.area is None else ctx.mirror.touched_nodes(ctx.area_cells(self.area))
        if self.what in ("all", "block"):
            self._clear_block(ctx, touched, out)
        if self.what in ("all", "rain"):
            filters: list[tuple] = [("wet", None)]
            if touched is not None:
                filters.append(("nodes", touched))
            rows = ctx.support(("friction_factor", "weather"), filters)
            ids = rows["node_id"]
            out.nodes += [_changed(ids, "friction_factor", rows["friction_factor"],
                                   np.ones(ids.shape)),
                          _changed(ids, "weather", rows["weather"], np.zeros(ids.shape))]
        return out

    def _clear_block(self, ctx: "_Context", touched: np.ndarray | None, out: _Rows) -> None:
        m = ctx.mirror
        blocked = np.flatnonzero(m.cell_blocked)
        if self.area is not None:
            blocked = blocked[ctx.area_mask(self.area).reshape(-1)[blocked]]
        out.cells.append(cell_changes(blocked, "blocked", np.ones(blocked.size),
                                      np.zeros(blocked.size)))
        if touched is None:
            rows = ctx.support(("area_cells", "blocked_cells", "feasible"), [("dirty", None)])
        else:
            rows = ctx.support(("area_cells", "blocked_cells", "feasible"),
                               [("nodes", m.touched_nodes(blocked))])
        ids = rows["node_id"]
        count = rows["blocked_cells"] - _count_per_node(m.node_of_cell[blocked], ids)
        if touched is None:
            feas = np.ones(ids.shape, dtype=bool)
        else:
            feas = rows["feasible"] | ~_meets(count, rows["area_cells"], self.min_cells,
                                              self.min_fraction)
        out.nodes += [_changed(ids, "blocked_cells", rows["blocked_cells"], count),
                      _changed(ids, "feasible", rows["feasible"], feas)]
        out.edges.append(ctx.edge_rows(ids, feas, everywhere=touched is None))


@dataclass(frozen=True)
class SetAgentFeasibility(Operator):
    """Close (``feasible=False``) or reopen (``True``) GSNodes for one agent: the given
    ``nodes``, the nodes touching ``area``, or — with neither — every node in ``within``.

    The agent's bit in ``agent_mask`` and its agent hyperedge follow.  Every search for that
    agent then treats the cells of a closed node as impassable; other agents are unaffected.
    Reopening restores the as-built set and never goes past it: a node of a class the agent
    may not enter (water for a wheeled agent) stays out.  The change set's
    ``params["agent_cells"]`` counts the cells that became impassable or passable.
    """

    agent: str
    feasible: bool
    nodes: Any = None
    area: Any = None
    within: tuple[str, ...] = ()
    operator: ClassVar[str] = "agent"

    def __post_init__(self) -> None:
        if not isinstance(self.agent, str) or not self.agent:
            raise InputError(f"agent must be an agent name, got {self.agent!r}")
        if not isinstance(self.feasible, (bool, np.bool_)):
            raise InputError(f"feasible must be True or False, got {self.feasible!r}")
        _init_selection(self)
        if self.nodes is None and self.area is None and not self.within:
            raise InputError("SetAgentFeasibility needs nodes=…, area=… or within=(…) to say "
                             "where the agent's feasibility changes")

    @property
    def kind(self) -> str:
        return "feasibility"

    def params(self) -> dict[str, Any]:
        return {"agent": self.agent, "feasible": bool(self.feasible),
                **_selection_params(self)}

    def _plan(self, ctx: "_Context") -> "_Rows":
        bit = ctx.mirror.agent_bit(self.agent)
        spec = ctx.mirror.agent_spec(self.agent)
        rows = ctx.support(("agent_mask", "landcover"), ctx.selection_filters(self))
        ids = rows["node_id"]
        old = ((rows["agent_mask"] >> np.uint64(bit)) & np.uint64(1)).astype(np.float64)
        if self.feasible:  # reopen, never past the as-built set (a class the agent may enter)
            new = np.isin(rows["landcover"], spec.allowed_codes).astype(np.float64)
        else:
            new = np.zeros(ids.shape)
        return _Rows(nodes=[_changed(ids, AGENT_PREFIX + self.agent, old, new)],
                     agent_bits={self.agent: bit})


@dataclass(frozen=True)
class Relabel(Operator):
    """Give the GSNodes in the selection (``nodes``, touching ``area``, ∩ ``within``) the land
    cover ``landcover`` (a class name or code).

    The node's label follows (``3(l-1) + b + 1``, 25 stays for > 35 % grade; the grade bin is
    the terrain's and does not change), so do all its valid cells' land cover and label in
    ``layers``, its land-cover hyperedge membership, its agents' feasibility bits (recomputed
    from the agent specs) and, under rain, its friction factor.
    """

    landcover: str | int
    nodes: Any = None
    area: Any = None
    within: tuple[str, ...] = ()
    operator: ClassVar[str] = "relabel"

    def __post_init__(self) -> None:
        code = self.landcover
        if isinstance(code, str):
            if code not in CLASS_CODE:
                raise InputError(f"land cover {code!r} is not a HOPHY class; use one of "
                                 f"{list(HOPHY_CLASSES)}")
            code = CLASS_CODE[code]
        if isinstance(code, bool) or not isinstance(code, (int, np.integer)) or not (
                1 <= int(code) <= len(HOPHY_CLASSES)):
            raise InputError(f"land cover code must be 1..{len(HOPHY_CLASSES)}, got {code!r}")
        object.__setattr__(self, "landcover", HOPHY_CLASSES[int(code) - 1])
        _init_selection(self)
        if self.nodes is None and self.area is None and not self.within:
            raise InputError("Relabel needs nodes=…, area=… or within=(…) to say what to relabel")

    @property
    def kind(self) -> str:
        return "relabel"

    def params(self) -> dict[str, Any]:
        return {"landcover": self.landcover, **_selection_params(self)}

    def _plan(self, ctx: "_Context") -> "_Rows":
        m = ctx.mirror
        code = CLASS_CODE[str(self.landcover)]
        rows = ctx.support(("landcover", "label", "grade_bin", "weather", "friction_factor",
                            "agent_mask"), ctx.selection_filters(self))
        ids = rows["node_id"]
        gb = rows["grade_bin"].astype(np.int64)
        new_label = _joint(code, gb)
        new_f = np.where(rows["weather"] > 0, friction_factor(code, rows["weather"]),
                         rows["friction_factor"])
        out = _Rows(nodes=[_changed(ids, "landcover", rows["landcover"], np.full(ids.shape, code)),
                           _changed(ids, "label", rows["label"], new_label),
                           _changed(ids, "friction_factor", rows["friction_factor"], new_f)])
        for name, bit, spec in m.agents:
            # the new class decides, except that a node closed for the agent stays closed
            old = ((rows["agent_mask"] >> np.uint64(bit)) & np.uint64(1)).astype(np.float64)
            was_open_class = np.isin(rows["landcover"], spec.allowed_codes)
            closed = was_open_class & (old == 0)
            new = np.full(ids.shape, float(code in spec.allowed_codes))
            new[closed] = 0.0
            out.nodes.append(_changed(ids, AGENT_PREFIX + name, old, new))
            out.agent_bits[name] = bit
        cells = m.cells_of(ids)
        cells = cells[m.cell_valid[cells]]
        out.cells += [
            _changed_cells(cells, "landcover", m.cell_landcover[cells], np.full(cells.shape, code)),
            _changed_cells(cells, "label", m.cell_label[cells],
                           _joint(code, m.cell_grade_bin[cells].astype(np.int64)))]
        return out


def _joint(code: int, gb: np.ndarray) -> np.ndarray:
    return np.where(gb == 3, STEEP_LABEL, 3 * (code - 1) + gb + 1).astype(np.float64)


def _init_selection(op: Any) -> None:
    object.__setattr__(op, "nodes", _parse_nodes(op.nodes))
    object.__setattr__(op, "area", _parse_area(op.area))
    object.__setattr__(op, "within", _parse_within(op.within))


def _selection_params(op: Any) -> dict[str, Any]:
    out = _common_params(op.area, op.within)
    if op.nodes is not None:
        out["nodes"] = list(op.nodes)
    return out


@dataclass(frozen=True, eq=False)
class Inverse(Operator):
    """Undo a committed change set: every row goes back to its old value.

    The current store values must equal the change set's new values (apply inverses newest
    first), else ``InputError``.
    """

    change_set: ChangeSet
    operator: ClassVar[str] = "inverse"

    def __post_init__(self) -> None:
        if not isinstance(self.change_set, ChangeSet):
            raise InputError(f"Inverse needs a ChangeSet, got {type(self.change_set).__name__}")

    @property
    def kind(self) -> str:
        return self.change_set.kind

    def params(self) -> dict[str, Any]:
        return {"inverse_of": int(self.change_set.seq), "operator": self.change_set.operator}

    def _plan(self, ctx: "_Context") -> "_Rows":
        inv = self.change_set.inverse()
        bits = {k: int(v) for k, v in self.change_set.params.get("agent_bits", {}).items()}
        for name in {a[len(AGENT_PREFIX):] for a in inv.nodes.attribute
                     if a.startswith(AGENT_PREFIX)}:
            bits.setdefault(name, ctx.mirror.agent_bit(name))
        cur = ctx.current_node_values(inv.nodes, bits)
        _require_equal(cur, inv.nodes.old, inv.nodes, self.change_set.seq, "node")
        cur_e = ctx.mirror.edge_values(inv.edges)
        _require_equal(cur_e, inv.edges.old, inv.edges, self.change_set.seq, "edge")
        cur_c = ctx.mirror.cell_values(inv.cells)
        _require_equal(cur_c, inv.cells.old, inv.cells, self.change_set.seq, "cell")
        return _Rows(nodes=[inv.nodes], edges=[inv.edges], cells=[inv.cells], agent_bits=bits)


def _require_equal(cur: np.ndarray, expect: np.ndarray, t: ChangeTable, seq: int, what: str) -> None:
    bad = np.flatnonzero(cur != expect)
    if bad.size:
        i = int(bad[0])
        ident = {k: int(v[i]) for k, v in t.ids.items()}
        raise InputError(f"cannot invert change set {seq}: {what} {ident} {t.attribute[i]} is "
                         f"{cur[i]:g}, not the change's new value {expect[i]:g}; invert later "
                         "change sets first (newest first)")


def _changed(ids: np.ndarray, attribute: str, old: np.ndarray, new: np.ndarray) -> ChangeTable:
    old = np.asarray(old, dtype=np.float64)
    new = np.asarray(new, dtype=np.float64)
    sel = old != new
    return node_changes(ids[sel], attribute, old[sel], new[sel])


def _changed_cells(ids: np.ndarray, attribute: str, old: np.ndarray, new: np.ndarray) -> ChangeTable:
    old = np.asarray(old, dtype=np.float64)
    new = np.asarray(new, dtype=np.float64)
    sel = old != new
    return cell_changes(ids[sel], attribute, old[sel], new[sel])


# -- the in-memory mirror ------------------------------------------------------------------------

class _Mirror:
    """What the updater keeps in memory: cell → node map, node → cells CSR, the directed edge
    CSR (out and in) with edge feasibility, node feasibility, blocked and label rasters."""

    def __init__(self, store: Store) -> None:
        con = store._require_open()
        self.grid = store.grid
        cells = con.sql("SELECT gsnode_id, valid, landcover, label, grade_pct FROM layers "
                        "ORDER BY cell_id").to_arrow_table()
        self.node_of_cell = cells["gsnode_id"].to_numpy().astype(np.int32)
        self.cell_valid = cells["valid"].to_numpy(zero_copy_only=False).astype(bool)
        self.cell_landcover = cells["landcover"].to_numpy().astype(np.uint8)
        self.cell_label = cells["label"].to_numpy().astype(np.uint8)
        gp = cells["grade_pct"].to_numpy(zero_copy_only=False).astype(np.float32)
        self.cell_grade_bin = grade_bin(np.nan_to_num(gp, nan=0.0))
        nodes = con.sql("SELECT node_id, feasible FROM gsnodes ORDER BY node_id").to_arrow_table()
        self.n_nodes = nodes.num_rows
        if self.n_nodes and nodes["node_id"][self.n_nodes - 1].as_py() != self.n_nodes - 1:
            raise StoreError(f"gsnodes of {store.path} are not numbered 0..N-1")
        self.node_feasible = nodes["feasible"].to_numpy(zero_copy_only=False).astype(bool)
        self._node_cells(self.node_of_cell)
        edges = con.sql("SELECT src, dst, feasible FROM gsnode_edges ORDER BY src, dst"
                        ).to_arrow_table()
        self.edge_src = edges["src"].to_numpy().astype(np.int32)
        self.edge_dst = edges["dst"].to_numpy().astype(np.int32)
        self.edge_feasible = edges["feasible"].to_numpy(zero_copy_only=False).astype(bool)
        self.edge_key = self.edge_src.astype(np.int64) * self.n_nodes + self.edge_dst
        self.out_ptr = _ptr(self.edge_src, self.n_nodes)
        self.in_order = np.argsort(self.edge_dst, kind="stable").astype(np.int64)
        self.in_ptr = _ptr(self.edge_dst[self.in_order], self.n_nodes)
        self.cell_blocked = np.zeros(self.node_of_cell.size, dtype=bool)
        self.cell_blocked[store.blocked_cell_ids()] = True
        self.agents = [(a.name, store.agent_bit(a.name), a) for a in store.agents()]
        self.reload_hyperedges(con)

    def _node_cells(self, node_of_cell: np.ndarray) -> None:
        valid = np.flatnonzero(node_of_cell >= 0)
        order = np.argsort(node_of_cell[valid], kind="stable")
        self.cell_order = valid[order].astype(np.int64)
        self.cell_ptr = _ptr(node_of_cell[self.cell_order], self.n_nodes)

    def reload_hyperedges(self, con: duckdb.DuckDBPyConnection) -> None:
        rows = con.execute("SELECT hyperedge_id, type, key FROM hyperedges").fetchall()
        self.hyperedge_ids = {str(k): int(i) for i, _, k in rows}

    def agent_bit(self, name: str) -> int:
        return self._agent(name)[1]

    def agent_spec(self, name: str) -> AgentSpec:
        return self._agent(name)[2]

    def _agent(self, name: str) -> tuple[str, int, AgentSpec]:
        for entry in self.agents:
            if entry[0] == name:
                return entry
        raise NotFoundError(f"agent {name!r} is not in this store; known agents: "
                            f"{[a[0] for a in self.agents]}")

    def passable_cells(self, nodes: np.ndarray) -> int:
        """Cells of ``nodes`` that are not blocked (what opening or closing them changes)."""
        cells = self.cells_of(nodes)
        return int(cells.size - np.count_nonzero(self.cell_blocked[cells]))

    def touched_nodes(self, cells: np.ndarray) -> np.ndarray:
        n = self.node_of_cell[cells]
        return np.unique(n[n >= 0]).astype(np.int32)

    def cells_of(self, nodes: np.ndarray) -> np.ndarray:
        return _gather(self.cell_ptr, self.cell_order, nodes)

    def incident_edges(self, nodes: np.ndarray) -> np.ndarray:
        """Sorted unique edge indices with ``src`` or ``dst`` in ``nodes`` (CSR, no scan)."""
        out_e = _gather(self.out_ptr, np.arange(self.edge_src.size, dtype=np.int64), nodes)
        in_e = _gather(self.in_ptr, self.in_order, nodes)
        return np.unique(np.concatenate([out_e, in_e]))

    def edge_index(self, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
        key = src.astype(np.int64) * self.n_nodes + dst
        pos = np.searchsorted(self.edge_key, key)
        if pos.size and (pos.max() >= self.edge_key.size or
                         not np.array_equal(self.edge_key[pos], key)):
            raise InputError("change set names GSNode edges that are not in this store; it was "
                             "made for another map")
        return pos

    def edge_values(self, t: ChangeTable) -> np.ndarray:
        idx = self.edge_index(t.ids["src"], t.ids["dst"])
        return self.edge_feasible[idx].astype(np.float64)

    def cell_values(self, t: ChangeTable) -> np.ndarray:
        ids = t.ids["cell_id"]
        if ids.size and (ids.min() < 0 or ids.max() >= self.node_of_cell.size):
            raise InputError("change set names cells outside this map; it was made for another map")
        out = np.empty(ids.shape, dtype=np.float64)
        for attr, arr in (("blocked", self.cell_blocked), ("landcover", self.cell_landcover),
                          ("label", self.cell_label)):
            sel = t.where(attr)
            out[sel] = arr[ids[sel]]
        return out

    def commit(self, cs: ChangeSet) -> None:
        """Bring the mirror to the state after ``cs`` (called after its commit)."""
        n = cs.nodes
        sel = n.where("feasible")
        self.node_feasible[n.ids["node_id"][sel]] = n.new[sel] != 0
        e = cs.edges
        if len(e):
            self.edge_feasible[self.edge_index(e.ids["src"], e.ids["dst"])] = e.new != 0
        for attr, arr in (("blocked", self.cell_blocked), ("landcover", self.cell_landcover),
                          ("label", self.cell_label)):
            cs.cells.assign_cells(attr, arr)


def _ptr(sorted_keys: np.ndarray, n: int) -> np.ndarray:
    return np.searchsorted(sorted_keys, np.arange(n + 1)).astype(np.int64)


def _gather(ptr: np.ndarray, values: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    nodes = np.asarray(nodes, dtype=np.int64)
    if nodes.size == 0:
        return np.zeros(0, dtype=np.int64)
    starts, ends = ptr[nodes], ptr[nodes + 1]
    lens = ends - starts
    total = int(lens.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    offs = np.repeat(starts - np.cumsum(lens) + lens, lens) + np.arange(total)
    return values[offs]


# -- the transaction context -------------------------------------------------------------------------

_STATE_COLUMNS = ("landcover", "grade_bin", "agent_mask", "weather", "feasible", "blocked_cells",
                  "area_cells", "friction_factor", "label")


class _Context:
    """Reads and bookkeeping inside one update transaction."""

    def __init__(self, con: duckdb.DuckDBPyConnection, updater: "Updater", seq: int) -> None:
        self.con = con
        self.updater = updater
        self.mirror = updater._mirror
        self.seq = seq
        self._registered: list[str] = []
        self._masks: dict[int, np.ndarray] = {}
        self._windows: dict[int, tuple[tuple[int, int, int, int], np.ndarray]] = {}
        self.new_hyperedges = False

    # areas
    def area_mask(self, area: Area) -> np.ndarray:
        key = id(area)
        if key not in self._masks:
            self._masks[key] = _full_mask(self.mirror.grid.shape, *self._area_window(area))
        return self._masks[key]

    def _area_window(self, area: Area) -> tuple[tuple[int, int, int, int], np.ndarray]:
        key = id(area)
        if key not in self._windows:
            self._windows[key] = area.cell_window(self.mirror.grid)
        return self._windows[key]

    def area_cells(self, area: Area | None) -> np.ndarray:
        """Valid cell ids (int64, ascending) in the area, or every valid cell."""
        valid = self.mirror.cell_valid
        if area is None:
            return np.flatnonzero(valid)
        (r0, c0, r1, c1), inside = self._area_window(area)
        w = self.mirror.grid.width
        inside = inside & valid.reshape(-1, w)[r0:r1, c0:c1]
        # flat window index + each window row's offset onto the grid (no 2-D index arrays)
        ww = c1 - c0
        rows = np.arange(r1 - r0, dtype=np.int64)
        offset = (r0 + rows) * w + c0 - rows * ww
        cells = (np.flatnonzero(inside)
                 + np.repeat(offset, np.count_nonzero(inside, axis=1)))
        if cells.size == 0:
            raise InputError("area covers only invalid (nodata) cells of the map; move it onto "
                             "the terrain")
        return cells

    def area_hyperedge(self, type_: str, cells: np.ndarray) -> int:
        """Id of the ``type_`` hyperedge of the nodes touching ``cells``; created if new."""
        key = f"{type_}:area={_cells_digest(cells, self.mirror.node_of_cell.size)[:16]}"
        he = self.mirror.hyperedge_ids.get(key)
        if he is not None:
            return he
        nodes = self.mirror.touched_nodes(cells)
        he = _insert_hyperedge(self.con, self, type_, key, nodes,
                               {"cells": int(cells.size), "nodes": int(nodes.size)}, self.seq)
        self.new_hyperedges = True
        self.mirror.hyperedge_ids[key] = he
        return he

    def whole_map_hyperedge(self, type_: str) -> int:
        """Id of the ``type_`` hyperedge holding every GSNode; created if new."""
        key = f"{type_}:area=all"
        he = self.mirror.hyperedge_ids.get(key)
        if he is None:
            he = _insert_hyperedge(self.con, self, type_, key,
                                   np.arange(self.mirror.n_nodes, dtype=np.int32),
                                   {"nodes": int(self.mirror.n_nodes)}, self.seq)
            self.new_hyperedges = True
            self.mirror.hyperedge_ids[key] = he
        return he

    # support
    def within_filters(self, within: tuple[str, ...]) -> list[tuple]:
        out: list[tuple] = []
        for key in within:
            name, _, value = key.partition("=")
            if name == "landcover" and value in CLASS_CODE:
                out.append(("landcover", CLASS_CODE[value]))
            elif name == "grade_bin" and value in ("0", "1", "2", "3"):
                out.append(("grade_bin", int(value)))
            elif name == "agent":
                out.append(("agent", self.mirror.agent_bit(value)))
            elif key in self.mirror.hyperedge_ids:
                out.append(("hyperedge", self.mirror.hyperedge_ids[key]))
            else:
                raise NotFoundError(f"no hyperedge with key {key!r}; see SELECT key FROM "
                                    "hyperedges (e.g. 'landcover=forest', 'grade_bin=1', "
                                    "'agent=jackal')")
        return out

    def selection_filters(self, op: Any) -> list[tuple]:
        out = self.within_filters(op.within)
        if op.nodes is not None:
            nodes = np.asarray(op.nodes, dtype=np.int32)
            if nodes.size and nodes.max() >= self.mirror.n_nodes:
                raise InputError(f"GSNode id {int(nodes.max())} is out of range; this store has "
                                 f"nodes 0..{self.mirror.n_nodes - 1}")
            out.append(("nodes", nodes))
        if op.area is not None:
            out.append(("nodes", self.mirror.touched_nodes(self.area_cells(op.area))))
        return out

    def support(self, columns: Sequence[str], filters: list[tuple]) -> dict[str, np.ndarray]:
        """Rows (node_id ascending) of the nodes in ∩ filters, with ``columns``."""
        if self.updater.dispatch == "scan":
            return self._support_scan(columns, filters)
        where, params = [], []
        for kind, value in filters:
            if kind == "hyperedge":
                where.append("node_id IN (SELECT node_id FROM memberships WHERE hyperedge_id = ?)")
                params.append(int(value))
            elif kind == "landcover":
                where.append("landcover = ?")
                params.append(int(value))
            elif kind == "grade_bin":
                where.append("grade_bin = ?")
                params.append(int(value))
            elif kind == "agent":
                where.append("(agent_mask >> ?) & 1 = 1")
                params.append(int(value))
            elif kind == "nodes":
                name = self.register({"node_id": np.asarray(value, dtype=np.int32)})
                where.append(f"node_id IN (SELECT node_id FROM {name})")
            elif kind == "wet":
                where.append("weather <> 'dry'")
            elif kind == "dirty":
                where.append("(blocked_cells > 0 OR NOT feasible)")
            else:
                raise AssertionError(kind)
        cols = ", ".join(("node_id", *(_SELECT_AS.get(c, c) for c in columns)))
        sql = f"SELECT {cols} FROM gsnodes"
        if where:
            sql += " WHERE " + " AND ".join(where)
        # rows come back in storage order, node order unless a relabel moved some: sorting
        # here when needed is cheaper than an ORDER BY on every update
        rows = _rows_to_arrays(self.con.execute(sql, params).fetchnumpy(), columns)
        ids = rows["node_id"]
        if ids.size > 1 and not (ids[1:] > ids[:-1]).all():
            order = np.argsort(ids, kind="stable")
            rows = {k: v[order] for k, v in rows.items()}
        return rows

    def _support_scan(self, columns: Sequence[str], filters: list[tuple]) -> dict[str, np.ndarray]:
        """Ablation: read every GSNode and test each against every filter."""
        res = self.con.execute(f"SELECT node_id, {', '.join(_STATE_COLUMNS)} FROM gsnodes "
                               "ORDER BY node_id").fetchnumpy()
        rows = _rows_to_arrays(res, _STATE_COLUMNS)
        keep = np.ones(rows["node_id"].shape, dtype=bool)
        members = None
        for kind, value in filters:
            if kind == "hyperedge":
                if members is None:
                    members = self.con.execute(
                        "SELECT hyperedge_id, node_id FROM memberships").fetchnumpy()
                sel = members["node_id"][members["hyperedge_id"] == value]
                keep &= np.isin(rows["node_id"], sel)
            elif kind in ("landcover", "grade_bin"):
                keep &= rows[kind] == value
            elif kind == "agent":
                keep &= ((rows["agent_mask"] >> np.uint64(value)) & np.uint64(1)) == 1
            elif kind == "nodes":
                keep &= np.isin(rows["node_id"], value)
            elif kind == "wet":
                keep &= rows["weather"] != 0
            elif kind == "dirty":
                keep &= (rows["blocked_cells"] > 0) | ~rows["feasible"]
        return {k: rows[k][keep] for k in ("node_id", *columns)}

    def current_node_values(self, t: ChangeTable, bits: dict[str, int]) -> np.ndarray:
        ids = np.unique(t.ids["node_id"])
        out = np.empty(len(t), dtype=np.float64)
        if ids.size == 0:
            return out
        if ids.max() >= self.mirror.n_nodes:
            raise InputError("change set names GSNodes that are not in this store")
        rows = self.support(_STATE_COLUMNS, [("nodes", ids)])
        pos = np.searchsorted(rows["node_id"], t.ids["node_id"])
        for a, sel in t.groups():
            if a.startswith(AGENT_PREFIX):
                mask = rows["agent_mask"][pos[sel]]
                out[sel] = (mask >> np.uint64(bits[a[len(AGENT_PREFIX):]])) & np.uint64(1)
            else:
                out[sel] = rows[a][pos[sel]]
        return out

    def edge_rows(self, ids: np.ndarray, feas: np.ndarray, *, everywhere: bool = False
                  ) -> ChangeTable:
        """Edge feasibility rows after nodes ``ids`` take feasibility ``feas``."""
        m = self.mirror
        node_feas = m.node_feasible.copy()
        node_feas[ids] = feas
        changed = ids[feas != m.node_feasible[ids]]
        e = np.arange(m.edge_src.size) if everywhere else m.incident_edges(changed)
        new = node_feas[m.edge_src[e]] & node_feas[m.edge_dst[e]]
        old = m.edge_feasible[e]
        sel = new != old
        e = e[sel]
        return edge_changes(m.edge_src[e], m.edge_dst[e], "feasible", old[sel], new[sel])

    # registration
    def register(self, columns: dict[str, Any]) -> str:
        name = f"_hophy_u{len(self._registered)}"
        self.con.register(name, pa.table(columns))
        self._registered.append(name)
        return name

    def unregister_all(self) -> None:
        for name in self._registered:
            try:
                self.con.unregister(name)
            except duckdb.Error:
                pass
        self._registered.clear()


#: Columns selected as an expression: the weather name as its code (no string arrays).
_SELECT_AS = {"weather": "CASE weather WHEN 'light' THEN 1 WHEN 'medium' THEN 2 ELSE 0 END "
                         "AS weather"}


def _rows_to_arrays(res: dict[str, Any], columns: Iterable[str]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {"node_id": np.asarray(res["node_id"]).astype(np.int32)}
    for c in columns:
        v = np.asarray(res[c])
        if c == "weather" and v.dtype.kind in "OUS":  # names (the scan reads the column)
            v = np.select([v == "light", v == "medium"], [1, 2], 0).astype(np.int64)
        elif c == "feasible":
            v = v.astype(bool)
        elif c == "agent_mask":
            v = v.astype(np.uint64)
        elif c == "friction_factor":
            v = v.astype(np.float64)
        else:
            v = v.astype(np.int64)
        out[c] = v
    return out


def _insert_hyperedge(con: duckdb.DuckDBPyConnection, ctx: _Context | None, type_: str, key: str,
                      nodes: np.ndarray, params: dict[str, Any], seq: int) -> int:
    he = int(con.execute("SELECT coalesce(max(hyperedge_id), -1) + 1 FROM hyperedges"
                         ).fetchall()[0][0])
    con.execute("INSERT INTO hyperedges VALUES (?, ?, ?, ?, ?)",
                [he, type_, key, json.dumps(params, sort_keys=True), seq])
    if nodes.size == 0:
        return he
    cols = {"hyperedge_id": np.full(nodes.size, he, dtype=np.int32),
            "node_id": np.asarray(nodes, dtype=np.int32)}
    if ctx is not None:
        name = ctx.register(cols)
        con.execute(f"INSERT INTO memberships SELECT hyperedge_id, node_id FROM {name}")
        return he
    con.register("_hophy_he", pa.table(cols))
    try:
        con.execute("INSERT INTO memberships SELECT hyperedge_id, node_id FROM _hophy_he")
    finally:
        con.unregister("_hophy_he")
    return he


# -- writing a change set --------------------------------------------------------------------------

_NODE_COLUMN_SQL = {
    "friction_factor": "friction_factor = c.v",
    "weather": "weather = c.v",
    "feasible": "feasible = c.v",
    "blocked_cells": "blocked_cells = c.v",
    "landcover": "landcover = c.v",
    "label": "label = c.v",
    "grade_bin": "grade_bin = c.v",
}
_WEATHER_NAMES = np.array(["dry", "light", "medium"], dtype=object)


def _node_value_column(attr: str, new: np.ndarray, missing: np.ndarray | None = None) -> Any:
    """The Arrow column holding ``new`` values of ``attr`` (null where ``missing``)."""
    if attr == "weather":
        codes = pa.array(new.astype(np.int32), mask=missing)
        return pa.DictionaryArray.from_arrays(codes, pa.array(list(_WEATHER_NAMES),
                                                              type=pa.string()))
    if attr == "feasible":
        values: np.ndarray = new != 0
    elif attr in ("blocked_cells",):
        values = new.astype(np.int32)
    elif attr in ("landcover", "label", "grade_bin"):
        values = new.astype(np.uint8)
    else:
        values = new
    return values if missing is None else pa.array(values, mask=missing)


#: Node columns no index covers: written together in one wide ``UPDATE``.
_UNINDEXED_NODE_COLUMNS = ("friction_factor", "weather", "feasible", "blocked_cells", "label")


def _write_state(ctx: _Context, cs: ChangeSet, bits: dict[str, int]) -> None:
    """Persist the rows' new values: one ``UPDATE … FROM`` for the unindexed node columns
    (nulls keep a column's value), one per indexed column, plus edges, blocked cells, layer
    labels and the land-cover / agent hyperedge memberships."""
    con, n = ctx.con, cs.nodes
    groups = n.groups()
    agent_attrs = [a for a, _ in groups if a.startswith(AGENT_PREFIX)]
    plain = [(a, sel) for a, sel in groups if a in _UNINDEXED_NODE_COLUMNS]
    if len(plain) > 1:
        _write_wide(ctx, n, plain)
    for a, sel in groups:
        if a.startswith(AGENT_PREFIX) or (len(plain) > 1 and a in _UNINDEXED_NODE_COLUMNS):
            continue
        name = ctx.register({"node_id": n.ids["node_id"][sel],
                             "v": _node_value_column(a, n.new[sel])})
        con.execute(f"UPDATE gsnodes SET {_NODE_COLUMN_SQL[a]} FROM {name} c "
                    "WHERE gsnodes.node_id = c.node_id")
    if agent_attrs:
        _write_agent_bits(ctx, n, agent_attrs, bits)
    _write_landcover_memberships(ctx, n)
    e = cs.edges
    if len(e):
        name = ctx.register({"src": e.ids["src"], "dst": e.ids["dst"], "v": e.new != 0})
        con.execute(f"UPDATE gsnode_edges SET feasible = c.v FROM {name} c "
                    "WHERE gsnode_edges.src = c.src AND gsnode_edges.dst = c.dst")
    _write_cells(ctx, cs)


def _write_wide(ctx: _Context, n: ChangeTable, plain: list[tuple[str, np.ndarray]]) -> None:
    """One ``UPDATE`` for several attributes: a row per node touched, a nullable column per
    attribute (null: that node's value stays)."""
    ids = _distinct(np.concatenate([n.ids["node_id"][sel] for _, sel in plain]))
    cols: dict[str, Any] = {"node_id": ids}
    sets = []
    for a, sel in plain:
        pos = np.searchsorted(ids, n.ids["node_id"][sel])
        missing = np.ones(ids.size, dtype=bool)
        missing[pos] = False
        full = np.zeros(ids.size, dtype=np.float64)
        full[pos] = n.new[sel]
        cols[a] = _node_value_column(a, full, missing)
        sets.append(f"{a} = coalesce(c.{a}, gsnodes.{a})")
    name = ctx.register(cols)
    ctx.con.execute(f"UPDATE gsnodes SET {', '.join(sets)} FROM {name} c "
                    "WHERE gsnodes.node_id = c.node_id")


def _distinct(ids: np.ndarray) -> np.ndarray:
    """Sorted distinct node ids (a mark over their span: node ids are dense)."""
    if ids.size == 0:
        return ids
    lo = int(ids.min())
    mark = np.zeros(int(ids.max()) - lo + 1, dtype=bool)
    mark[ids - lo] = True
    return (np.flatnonzero(mark) + lo).astype(ids.dtype)


def _write_agent_bits(ctx: _Context, n: ChangeTable, attrs: list[str], bits: dict[str, int]) -> None:
    sel = n.where_any(attrs)
    ids = n.ids["node_id"][sel]
    bit = np.array([bits[a[len(AGENT_PREFIX):]] for a in n.attribute[sel]], dtype=np.uint64)
    flag = np.uint64(1) << bit
    on = n.new[sel] != 0
    u, inv = np.unique(ids, return_inverse=True)
    clear = np.zeros(u.size, dtype=np.uint64)
    setb = np.zeros(u.size, dtype=np.uint64)
    np.bitwise_or.at(clear, inv, flag)
    np.bitwise_or.at(setb, inv[on], flag[on])
    name = ctx.register({"node_id": u.astype(np.int32), "keep": ~clear, "setb": setb})
    ctx.con.execute(f"UPDATE gsnodes SET agent_mask = (agent_mask & c.keep) | c.setb FROM {name} c "
                    "WHERE gsnodes.node_id = c.node_id")
    # agents added after the build may have no hyperedge: their bit is the only record
    he_of = {a: ctx.mirror.hyperedge_ids.get("agent=" + a[len(AGENT_PREFIX):], -1) for a in attrs}
    he = np.array([he_of[a] for a in n.attribute[sel]], dtype=np.int32)
    ok = he >= 0
    _move_memberships(ctx, ids[ok], he[ok], on[ok], delete_in=None)


def _write_landcover_memberships(ctx: _Context, n: ChangeTable) -> None:
    sel = n.where("landcover")
    if not sel.any():
        return
    ids = n.ids["node_id"][sel]
    codes = n.new[sel].astype(np.int64)
    he = np.empty(ids.size, dtype=np.int32)
    for code in np.unique(codes):
        key = f"landcover={HOPHY_CLASSES[code - 1]}"
        hid = ctx.mirror.hyperedge_ids.get(key)
        if hid is None:
            hid = _insert_hyperedge(ctx.con, ctx, "terrain", key, np.zeros(0, np.int32),
                                    {"landcover": int(code), "name": HOPHY_CLASSES[code - 1]},
                                    ctx.seq)
            ctx.mirror.hyperedge_ids[key] = hid
            ctx.new_hyperedges = True
        he[codes == code] = hid
    lc_he = [v for k, v in ctx.mirror.hyperedge_ids.items() if k.startswith("landcover=")]
    _move_memberships(ctx, ids, he, np.ones(ids.size, dtype=bool), delete_in=lc_he)


def _move_memberships(ctx: _Context, ids: np.ndarray, he: np.ndarray, on: np.ndarray,
                      delete_in: list[int] | None) -> None:
    """Delete (node, hyperedge) rows — or all of a node's rows in ``delete_in`` — then insert
    the rows with ``on``."""
    if ids.size == 0:
        return
    con = ctx.con
    if delete_in is None:
        name = ctx.register({"hyperedge_id": he, "node_id": ids.astype(np.int32)})
        con.execute(f"DELETE FROM memberships m USING {name} c WHERE m.hyperedge_id = "
                    "c.hyperedge_id AND m.node_id = c.node_id")
    else:
        name = ctx.register({"node_id": ids.astype(np.int32)})
        con.execute(f"DELETE FROM memberships WHERE node_id IN (SELECT node_id FROM {name}) AND "
                    f"hyperedge_id IN ({', '.join(str(int(h)) for h in delete_in)})")
    if on.any():
        name = ctx.register({"hyperedge_id": he[on], "node_id": ids[on].astype(np.int32)})
        con.execute(f"INSERT INTO memberships SELECT hyperedge_id, node_id FROM {name}")


def _write_cells(ctx: _Context, cs: ChangeSet) -> None:
    con, c = ctx.con, cs.cells
    if len(c) and any(a == "blocked" for a, _ in c.groups()):
        lo, hi, new = c.runs_of("blocked")
        on = new != 0
        if (~on).any():
            off, _ = expand_runs(lo[~on], hi[~on])
            _unblock_runs(ctx, np.sort(off, kind="stable"))  # linear when already ascending
        if on.any():
            name = ctx.register({"cell_lo": lo[on], "cell_hi": hi[on]})
            con.execute(f"INSERT INTO blocked_runs SELECT cell_lo, cell_hi, ? FROM {name}",
                        [cs.seq])
    for attr in ("landcover", "label"):
        sel = c.where(attr)
        if sel.any():
            name = ctx.register({"cell_id": c.ids["cell_id"][sel],
                                 "v": c.new[sel].astype(np.uint8)})
            con.execute(f"UPDATE layers SET {attr} = c.v FROM {name} c "
                        "WHERE layers.cell_id = c.cell_id")


def _unblock_runs(ctx: _Context, off: np.ndarray) -> None:
    """Remove the sorted cell ids ``off`` from ``blocked_runs``: the runs they cut are
    replaced by what is left of them, each keeping its seq."""
    con = ctx.con
    runs = con.sql("SELECT cell_lo, cell_hi, seq FROM blocked_runs ORDER BY cell_lo"
                   ).to_arrow_table()
    lo, hi = runs["cell_lo"].to_numpy(), runs["cell_hi"].to_numpy()
    hit = np.searchsorted(off, hi) > np.searchsorted(off, lo)  # some off cell in [lo, hi)
    if not hit.any():
        return
    cells, run = expand_runs(lo[hit], hi[hit])
    keep = off[np.minimum(np.searchsorted(off, cells), off.size - 1)] != cells
    nlo, nhi, nseq = cell_runs(cells[keep], runs["seq"].to_numpy()[hit][run[keep]])
    name = ctx.register({"cell_lo": lo[hit]})
    con.execute(f"DELETE FROM blocked_runs WHERE cell_lo IN (SELECT cell_lo FROM {name})")
    if nlo.size:
        name = ctx.register({"cell_lo": nlo, "cell_hi": nhi, "seq": nseq})
        con.execute(f"INSERT INTO blocked_runs SELECT cell_lo, cell_hi, seq FROM {name}")


def _write_log(ctx: _Context, cs: ChangeSet, applied: datetime) -> None:
    con = ctx.con
    for table, t in (("change_node_groups", cs.nodes), ("change_edge_groups", cs.edges)):
        if len(t) == 0:
            continue
        groups = t.to_groups()
        name = ctx.register(groups)
        con.execute(f"INSERT INTO {table} SELECT ?, attribute, old, new, "
                    f"{', '.join(groups.column_names[3:])} FROM {name}", [cs.seq])
    if len(cs.cells):
        name = ctx.register(cs.cells.to_runs())
        con.execute(f"INSERT INTO change_cell_runs SELECT ?, cell_lo, cell_hi, attribute, old, new"
                    f" FROM {name}", [cs.seq])
    con.execute("INSERT INTO changelog VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [cs.seq, applied, cs.operator, cs.kind, json.dumps(cs.params, sort_keys=True),
                 *cs.counts(), cs.elapsed_ms])


def _iso(ts: datetime) -> str:
    return ts.replace(tzinfo=timezone.utc).isoformat(timespec="microseconds")


# -- the updater ----------------------------------------------------------------------------------

_DISPATCH = ("indexed", "scan")


class Updater:
    """Applies operators to a store opened with ``write=True``; the only writer of its state.

    ``dispatch="scan"`` selects supports by reading every GSNode instead of the indexed SQL
    intersection (the ablation baseline; same change sets).  ``before_commit(con, change_set)``
    runs inside the transaction after every row is written; an exception there rolls the whole
    update back.
    """

    def __init__(self, store: Store, *, dispatch: str = "indexed",
                 before_commit: Callable[[duckdb.DuckDBPyConnection, ChangeSet], None] | None = None,
                 ) -> None:
        if not store.writable:
            raise InputError(f"store {store.path} is open read-only; open it with "
                             "open_store(path, write=True) to apply updates")
        if dispatch not in _DISPATCH:
            raise InputError(f"dispatch must be one of {list(_DISPATCH)}, got {dispatch!r}")
        self.store = store
        self.dispatch = dispatch
        self.before_commit = before_commit
        with store._lock:
            self._mirror = _Mirror(store)
            self._seq = store.seq()

    def apply(self, op: Operator) -> ChangeSet:
        """Apply ``op`` in one transaction and return its committed change set."""
        if not isinstance(op, Operator):
            raise InputError(f"apply needs an update operator (Rain, Block, Clear, …), got "
                             f"{type(op).__name__}")
        t0 = time.perf_counter()
        applied = datetime.now(timezone.utc).replace(tzinfo=None)
        params = json.loads(json.dumps(op.params(), sort_keys=True))
        ctx = None
        try:
            with self.store._lock, self.store.transaction() as con:
                self.store._single_threaded()
                seq = self._seq + 1  # the only writer: no SELECT max(seq) per update
                ctx = _Context(con, self, seq)
                rows = op._plan(ctx)
                if rows.agent_bits:
                    params["agent_bits"] = dict(sorted(rows.agent_bits.items()))
                agent_cells = _agent_cell_counts(self._mirror, rows.nodes)
                if agent_cells:
                    params["agent_cells"] = agent_cells
                cs = ChangeSet(seq, op.operator, op.kind, params, _iso(applied),
                               concat(rows.nodes, NODE_IDS), concat(rows.edges, EDGE_IDS),
                               concat(rows.cells, CELL_IDS)).canonical()
                _write_state(ctx, cs, rows.agent_bits)
                cs = _with_elapsed(cs, 1000.0 * (time.perf_counter() - t0))
                _write_log(ctx, cs, applied)
                if self.before_commit is not None:
                    self.before_commit(con, cs)
                ctx.unregister_all()
        except BaseException as exc:
            if ctx is not None and ctx.new_hyperedges:
                self._mirror.reload_hyperedges(self.store._require_open())
            if isinstance(exc, duckdb.ConstraintException):
                self._check_seq()
            raise
        finally:
            if ctx is not None:
                ctx.unregister_all()
        self._seq = cs.seq
        self._mirror.commit(cs)
        return cs

    def _check_seq(self) -> None:
        """Raise ``StoreError`` when the changelog moved on without this updater."""
        head = self.store.seq()
        if head != self._seq:
            raise StoreError(f"store {self.store.path} has changelog seq {head}, but this "
                             f"updater last wrote {self._seq}: another updater wrote to it. "
                             "Keep one Updater per store (create a new one to continue)")

    def apply_many(self, ops: Sequence[Operator]) -> list[ChangeSet]:
        """Apply several operators, feasibility before cost before relabel (stable order)."""
        order = sorted(range(len(ops)), key=lambda i: KINDS.index(ops[i].kind))
        return [self.apply(ops[i]) for i in order]

    def apply_inverse(self, change_set: ChangeSet) -> ChangeSet:
        """Undo ``change_set`` (see :class:`Inverse`)."""
        return self.apply(Inverse(change_set))

    def changes_since(self, seq: int) -> list[ChangeSet]:
        """Committed change sets with sequence number > ``seq`` (the build, seq 0, excluded)."""
        return changes_since(self.store, seq)

    def define_hyperedge(self, type_: str, key: str, node_ids: Sequence[int],
                         params: dict[str, Any] | None = None) -> int:
        """Add a hyperedge (e.g. a region) usable in ``within``; returns its id."""
        hid = define_hyperedge(self.store, type_, key, node_ids, params)
        self._mirror.reload_hyperedges(self.store._require_open())
        return hid


def _agent_cell_counts(mirror: _Mirror, tables: Sequence[ChangeTable]
                       ) -> dict[str, dict[str, int]]:
    """Per agent whose feasibility rows change: the unblocked cells of the nodes it loses
    (``impassable``) and of those it regains (``passable``)."""
    out: dict[str, dict[str, int]] = {}
    for t in tables:
        for a, sel in t.groups():
            if not a.startswith(AGENT_PREFIX):
                continue
            ids = t.ids["node_id"][sel].astype(np.int64)
            closing = t.new[sel] == 0
            d = out.setdefault(a[len(AGENT_PREFIX):], {"impassable": 0, "passable": 0})
            d["impassable"] += mirror.passable_cells(ids[closing])
            d["passable"] += mirror.passable_cells(ids[~closing])
    return dict(sorted(out.items()))


def _with_elapsed(cs: ChangeSet, ms: float) -> ChangeSet:
    return ChangeSet(cs.seq, cs.operator, cs.kind, cs.params, cs.applied_at, cs.nodes, cs.edges,
                     cs.cells, elapsed_ms=float(ms))


def define_hyperedge(store: Store, type_: str, key: str, node_ids: Sequence[int],
                     params: dict[str, Any] | None = None) -> int:
    """Insert a hyperedge and its memberships in one transaction; returns its id.

    Raises ``InputError`` when the key exists or a node id is out of range.
    """
    if not isinstance(type_, str) or not type_ or not isinstance(key, str) or "=" not in key:
        raise InputError(f"hyperedge type must be a name and key look like 'name=value', got "
                         f"{type_!r}, {key!r}")
    nodes = np.unique(np.asarray(node_ids, dtype=np.int64))
    with store.transaction() as con:
        n = int(con.execute("SELECT count(*) FROM gsnodes").fetchall()[0][0])
        if nodes.size and (nodes.min() < 0 or nodes.max() >= n):
            raise InputError(f"hyperedge nodes must be GSNode ids 0..{n - 1}")
        if con.execute("SELECT count(*) FROM hyperedges WHERE key = ?", [key]).fetchall()[0][0]:
            raise InputError(f"a hyperedge with key {key!r} exists; choose another key")
        seq = int(con.execute("SELECT coalesce(max(seq), 0) FROM changelog").fetchall()[0][0])
        return _insert_hyperedge(con, None, type_, key, nodes.astype(np.int32), params or {}, seq)


def changes_since(store: Store, seq: int) -> list[ChangeSet]:
    """Change sets with sequence number > ``seq`` read back from the store, oldest first."""
    if isinstance(seq, bool) or not isinstance(seq, (int, np.integer)) or seq < 0:
        raise InputError(f"seq must be an integer >= 0, got {seq!r}")
    con = store._require_open()
    with store._lock:
        log = con.execute("SELECT seq, applied_at, operator, kind, params, elapsed_ms FROM changelog"
                          " WHERE seq > ? AND seq > 0 ORDER BY seq", [int(seq)]).fetchall()
        tabs = {}
        for table, lists in (("change_node_groups", "node_ids"),
                             ("change_edge_groups", "src_ids, dst_ids"),
                             ("change_cell_runs", "cell_lo, cell_hi")):
            tabs[table] = con.sql(
                f"SELECT seq, {lists}, attribute, old_value AS old, new_value AS new FROM {table}"
                f" WHERE seq > {int(seq)}").to_arrow_table()
    split = {"change_nodes": _split_by_seq(tabs["change_node_groups"],
                                           lambda t: ChangeTable.from_groups(t, NODE_IDS)),
             "change_edges": _split_by_seq(tabs["change_edge_groups"],
                                           lambda t: ChangeTable.from_groups(t, EDGE_IDS)),
             "change_cells": _split_by_seq(tabs["change_cell_runs"], ChangeTable.from_runs)}
    out = []
    for s, applied, operator, kind, params, elapsed in log:
        parts = [split[t].get(int(s), ChangeTable.empty(ids)) for t, ids in
                 (("change_nodes", NODE_IDS), ("change_edges", EDGE_IDS),
                  ("change_cells", CELL_IDS))]
        out.append(ChangeSet(int(s), operator, kind, json.loads(params), _iso(applied), *parts,
                             elapsed_ms=float(elapsed)).canonical())
    return out


def _split_by_seq(tab: pa.Table, decode: Callable[[pa.Table], ChangeTable]
                  ) -> dict[int, ChangeTable]:
    """The rows of a change table read back from the store, decoded per seq."""
    if tab.num_rows == 0:
        return {}
    order = np.argsort(tab["seq"].to_numpy(), kind="stable")
    tab = tab.take(pa.array(order))
    seqs = tab["seq"].to_numpy()
    heads = np.concatenate([[0], np.flatnonzero(np.diff(seqs)) + 1, [seqs.size]])
    return {int(seqs[a]): decode(tab.slice(a, b - a)) for a, b in zip(heads[:-1], heads[1:])}

