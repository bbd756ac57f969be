"""Map pictures: hillshaded land cover, grade, GSNode and Coarse Region boundaries, routes of
several methods, and the GSNodes a change set touched (matplotlib, Agg backend, PNG).

The functions below take arrays (``MapLayers``, ``Route``, ``ChangeHighlight``) and write
figures; reading them from a store is kept in three small helpers (``map_layers``,
``load_routes``, ``change_highlight``) so the drawing code never touches DuckDB.

Colours are fixed, so pictures of different maps read the same way:

=============  =========  ==========================================
class          colour     note
=============  =========  ==========================================
forest         #2d6a31    dark green
shrub          #b89a5a    tan
herbaceous     #d8d98a    pale yellow-green
wetland        #6fb1b8    teal
cropland       #a8692b    brown
barren         #aaa59c    grey
developed      #c73a32    red
water_snow     #3f6bb0    blue
invalid        white      cells outside the map or without data
=============  =========  ==========================================

Hillshade (sun azimuth 315°, altitude 45°) modulates each colour so that *flat* ground shows
its class colour exactly; slopes facing the sun are lighter, slopes facing away darker.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from hophy_store.errors import InputError, NotFoundError
from hophy_store.grid import Grid, from_lonlat
from hophy_store.terrain import GRADE_BIN_EDGES_PCT, HOPHY_CLASSES

__all__ = [
    "LANDCOVER_COLOURS", "GRADE_COLOURS", "METHOD_COLOURS", "LAYERS", "MapLayers", "Route",
    "ChangeHighlight", "RenderReport", "map_layers", "load_routes", "routes_from_geojson",
    "change_highlight", "hillshade", "shade_colours", "landcover_rgb", "grade_rgb",
    "boundary_mask", "boundary_segments", "display_stride", "block_mean", "render_map",
    "layer_image",
]

#: One fixed colour per HOPHY class (code = index + 1), see the module docstring.
LANDCOVER_COLOURS: dict[str, str] = {
    "forest": "#2d6a31",
    "shrub": "#b89a5a",
    "herbaceous": "#d8d98a",
    "wetland": "#6fb1b8",
    "cropland": "#a8692b",
    "barren": "#aaa59c",
    "developed": "#c73a32",
    "water_snow": "#3f6bb0",
}
#: Grade bins of the hierarchy ([0,10], (10,20], (20,35], >35 %) and their colours.
GRADE_COLOURS: tuple[str, str, str, str] = ("#f7f4d0", "#f2c45a", "#e0702a", "#9e1a1a")
#: Route colours by method; other methods and contexts take ``_EXTRA_COLOURS`` in order.
METHOD_COLOURS: dict[str, str] = {
    "astar": "#111111",
    "hophy": "#ff1493",
    "clear": "#ff8c00",
    "prm": "#7b2ff7",
    "rrtstar": "#00b7c7",
    "rrtconnect": "#8b4513",
}
_EXTRA_COLOURS = ("#ffd700", "#00e5ff", "#1a1aff", "#00c853", "#ff6f00", "#aa00ff", "#795548")
HIGHLIGHT_COLOUR = "#7a00ff"
CHANGED_CELL_COLOUR = "#000000"
LAYERS: tuple[str, ...] = ("landcover", "grade", "gsnodes", "coarse")
#: Region tints for the coarse layer (pale, qualitative; ids cycle through them).
_REGION_TINTS = ("#8dd3c7", "#ffffb3", "#bebada", "#fb8072", "#80b1d3", "#fdb462", "#b3de69",
                 "#fccde5", "#bc80bd", "#ccebc5", "#ffed6f", "#d9d9d9")

SUN_AZIMUTH_DEG = 315.0
SUN_ALTITUDE_DEG = 45.0
#: Longest side of the displayed raster, in cells; larger maps are downsampled to it.
MAX_DISPLAY_CELLS = 1400


# -- data ---------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class MapLayers:
    """The cell rasters a picture needs (all ``grid.shape``).

    ``node_of_cell`` is the GSNode id per cell (-1 invalid), ``node_coarse`` the Coarse Region
    of each GSNode.
    """

    grid: Grid
    elevation_m: np.ndarray  # float32, NaN invalid
    landcover: np.ndarray  # uint8 1..8, 0 invalid
    grade_pct: np.ndarray  # float32, NaN invalid
    valid: np.ndarray  # bool
    node_of_cell: np.ndarray  # int32, -1 invalid
    node_coarse: np.ndarray  # int32 (N,)
    map_name: str = ""

    def __post_init__(self) -> None:
        for name in ("elevation_m", "landcover", "grade_pct", "valid", "node_of_cell"):
            arr = getattr(self, name)
            if getattr(arr, "shape", None) != self.grid.shape:
                raise InputError(f"MapLayers.{name} must have shape {self.grid.shape}, "
                                 f"got {getattr(arr, 'shape', None)}")

    def coarse_of_cell(self) -> np.ndarray:
        """Coarse Region id per cell (-1 invalid)."""
        ids = self.node_of_cell
        out = np.full(ids.shape, -1, dtype=np.int32)
        ok = ids >= 0
        out[ok] = self.node_coarse[ids[ok]]
        return out


@dataclass(frozen=True, eq=False)
class Route:
    """One route to draw: its group (``label``: the feature's context, else its method),
    figures from the GeoJSON properties, and its points in the store CRS (``xy``) and as
    fractional cells (``rc``, cell centres at +0.5)."""

    label: str
    method: str
    xy: np.ndarray  # float64 (n, 2)
    rc: np.ndarray  # float64 (n, 2)
    cost: float = float("nan")
    length_m: float = float("nan")
    agent: str = ""


@dataclass(frozen=True, eq=False)
class ChangeHighlight:
    """What one change set touched: its GSNodes, the ones it closed, and its changed cells."""

    seq: int
    operator: str
    kind: str
    node_ids: np.ndarray  # int32, distinct GSNodes with a change row
    closed_node_ids: np.ndarray  # int32, GSNodes whose feasibility became 0
    cell_ids: np.ndarray  # int64 flat cells with a change row (e.g. blocked cells)
    attributes: tuple[str, ...] = ()


@dataclass(frozen=True)
class RenderReport:
    """What ``render_map`` wrote.  ``axes_px`` is the map area in image pixels
    ``(left, top, right, bottom)`` (origin top-left) and ``extent`` the map coordinates it
    shows ``(xmin, xmax, ymin, ymax)``; ``map_to_px`` converts between them."""

    out: str
    layer: str
    width_px: int
    height_px: int
    stride: int
    axes_px: tuple[float, float, float, float]
    extent: tuple[float, float, float, float]
    n_routes: int
    seconds: float
    title: str = ""
    notes: tuple[str, ...] = field(default_factory=tuple)

    def map_to_px(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Image pixel (column, row) of map coordinates, as floats."""
        left, top, right, bottom = self.axes_px
        xmin, xmax, ymin, ymax = self.extent
        px = left + (np.asarray(x, dtype=float) - xmin) / (xmax - xmin) * (right - left)
        py = top + (ymax - np.asarray(y, dtype=float)) / (ymax - ymin) * (bottom - top)
        return px, py

    def to_dict(self) -> dict[str, Any]:
        return {"out": self.out, "layer": self.layer, "width_px": self.width_px,
                "height_px": self.height_px, "stride": self.stride, "routes": self.n_routes,
                "seconds": round(self.seconds, 3), "title": self.title, "notes": list(self.notes)}


# -- reading ------------------------------------------------------------------------------------

def map_layers(store: Any) -> MapLayers:
    """The picture's rasters from an open ``hophy_store.store.Store``."""
    terrain = store.load_terrain()
    h = store.load_hierarchy()
    return MapLayers(grid=terrain.grid, elevation_m=terrain.elevation_m,
                     landcover=terrain.landcover, grade_pct=terrain.grade_pct,
                     valid=terrain.valid, node_of_cell=h.node_of_cell,
                     node_coarse=h.node_coarse, map_name=store.map_name)


def load_routes(path: str | os.PathLike, grid: Grid) -> list[Route]:
    """Routes from a GeoJSON FeatureCollection of LineStrings in lon/lat (``hophy query
    --geojson``, ``hophy demo``'s ``routes.geojson``).  Raises ``InputError`` for a missing
    or malformed file, or routes that all lie outside the map."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"paths file {p} does not exist; write one with "
                         "`hophy query S ... --geojson FILE`")
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"paths file {p} is not JSON ({exc}); expected a GeoJSON "
                         "FeatureCollection of LineStrings") from None
    return routes_from_geojson(doc, grid, origin=str(p))


def routes_from_geojson(doc: Any, grid: Grid, *, origin: str = "GeoJSON") -> list[Route]:
    """Routes from a parsed GeoJSON FeatureCollection (or one Feature); see ``load_routes``."""
    features = _features(doc, origin)
    out = []
    for i, feat in enumerate(features):
        lonlat = _linestring(feat, i, origin)
        if len(lonlat) == 0:
            continue
        xy = from_lonlat(grid.crs, lonlat)
        row, col = grid.map_to_rc(xy[:, 0], xy[:, 1])
        props = feat.get("properties") or {}
        method = str(props.get("method") or "route")
        out.append(Route(label=str(props.get("context") or method), method=method, xy=xy,
                         rc=np.stack([row, col], axis=1), cost=_num(props.get("cost")),
                         length_m=_num(props.get("length_m")), agent=str(props.get("agent") or "")))
    if not out:
        raise InputError(f"{origin} has no LineString with coordinates to draw")
    inside = [r for r in out if _inside(r.rc, grid)]
    if not inside:
        raise InputError(f"no route in {origin} touches map {grid.height} x {grid.width} cells "
                         f"(bounds {tuple(round(b) for b in grid.bounds())} in {_crs_label(grid.crs)}); "
                         "is it the paths file of another store?")
    return out


def _features(doc: Any, origin: str) -> list[dict]:
    if isinstance(doc, dict) and doc.get("type") == "FeatureCollection":
        feats = doc.get("features")
        if isinstance(feats, list) and all(isinstance(f, dict) for f in feats):
            return feats
    if isinstance(doc, dict) and doc.get("type") == "Feature":
        return [doc]
    raise InputError(f"{origin} is not a GeoJSON FeatureCollection of LineString features")


def _linestring(feat: dict, i: int, origin: str) -> np.ndarray:
    geom = feat.get("geometry") or {}
    if geom.get("type") != "LineString":
        raise InputError(f"{origin}: feature {i} is a {geom.get('type')!r}, not a LineString")
    try:
        pts = np.asarray(geom.get("coordinates") or [], dtype=np.float64).reshape(-1, 2)
    except (TypeError, ValueError):
        raise InputError(f"{origin}: feature {i} has malformed coordinates; expected "
                         "[[lon, lat], ...]") from None
    if pts.size and (not np.isfinite(pts).all() or np.abs(pts[:, 1]).max() > 90
                     or np.abs(pts[:, 0]).max() > 360):
        raise InputError(f"{origin}: feature {i} coordinates are not lon/lat degrees")
    return pts


def _num(v: Any) -> float:
    try:
        return float(v) if v is not None else float("nan")
    except (TypeError, ValueError):
        return float("nan")


def _inside(rc: np.ndarray, grid: Grid) -> bool:
    r, c = rc[:, 0], rc[:, 1]
    return bool(((r >= 0) & (r < grid.height) & (c >= 0) & (c < grid.width)).any())


def change_highlight(store: Any, seq: int) -> ChangeHighlight:
    """The GSNodes and cells change set ``seq`` touched, from the store's change rows.

    Raises ``NotFoundError`` for a seq not in the changelog and ``InputError`` for seq 0
    (the build, which touches everything)."""
    seq = int(seq)
    log = store.sql("SELECT seq, operator, kind FROM changelog WHERE seq = ?", [seq])
    if log.num_rows == 0:
        last = store.seq()
        have = f"seqs 1..{last}" if last > 0 else "no change set yet (apply one with `hophy update`)"
        raise NotFoundError(f"change set {seq} is not in the changelog of {store.path}; "
                            f"it holds {have}")
    if seq == 0:
        raise InputError("seq 0 is the build, not a change set; give a seq of 1 or more "
                         "(see `hophy sql S \"SELECT seq, operator FROM changelog\"`)")
    big = 50_000_000
    nodes = store.sql("SELECT DISTINCT node_id FROM change_nodes WHERE seq = ? ORDER BY 1",
                      [seq], max_rows=big)
    closed = store.sql("SELECT DISTINCT node_id FROM change_nodes WHERE seq = ? AND "
                       "attribute = 'feasible' AND new_value = 0 ORDER BY 1", [seq], max_rows=big)
    cells = store.sql("SELECT DISTINCT cell_id FROM change_cells WHERE seq = ? ORDER BY 1",
                      [seq], max_rows=big)
    attrs = store.sql("SELECT DISTINCT attribute FROM change_nodes WHERE seq = ? ORDER BY 1",
                      [seq])
    return ChangeHighlight(
        seq=seq, operator=str(log["operator"][0]), kind=str(log["kind"][0]),
        node_ids=nodes["node_id"].to_numpy().astype(np.int32),
        closed_node_ids=closed["node_id"].to_numpy().astype(np.int32),
        cell_ids=cells["cell_id"].to_numpy().astype(np.int64),
        attributes=tuple(str(a) for a in attrs["attribute"].to_pylist()))


# -- raster helpers -----------------------------------------------------------------------------

def hillshade(elevation_m: np.ndarray, cell_size_m: float, *, azimuth_deg: float = SUN_AZIMUTH_DEG,
              altitude_deg: float = SUN_ALTITUDE_DEG) -> np.ndarray:
    """Lambertian hillshade in 0..1 (flat ground = sin(altitude)); NaN where elevation is NaN.

    Rows run south, columns east; the sun's azimuth is clockwise from north."""
    z = np.asarray(elevation_m, dtype=np.float64)
    nan = ~np.isfinite(z)
    if nan.all():
        return np.full(z.shape, np.nan, dtype=np.float32)
    if nan.any():
        z = _fill_nearest(z, nan)
    if min(z.shape) < 2:
        return np.where(nan, np.nan, math.sin(math.radians(altitude_deg))).astype(np.float32)
    dz_drow, dz_dcol = np.gradient(z, float(cell_size_m))
    dz_east, dz_north = dz_dcol, -dz_drow
    az, alt = math.radians(azimuth_deg), math.radians(altitude_deg)
    sun = (math.sin(az) * math.cos(alt), math.cos(az) * math.cos(alt), math.sin(alt))
    norm = np.sqrt(dz_east ** 2 + dz_north ** 2 + 1.0)
    shade = (-dz_east * sun[0] - dz_north * sun[1] + sun[2]) / norm
    shade = np.clip(shade, 0.0, 1.0).astype(np.float32)
    shade[nan] = np.nan
    return shade


def _fill_nearest(z: np.ndarray, missing: np.ndarray) -> np.ndarray:
    from scipy.ndimage import distance_transform_edt

    idx = distance_transform_edt(missing, return_distances=False, return_indices=True)
    return z[tuple(idx)]


def shade_colours(rgb: np.ndarray, shade: np.ndarray, *, altitude_deg: float = SUN_ALTITUDE_DEG,
                  strength: float = 0.65) -> np.ndarray:
    """Apply a hillshade to colours (float 0..1, (H, W, 3)): flat ground keeps its colour,
    lit slopes move towards white and shaded ones towards black by ``strength``."""
    flat = math.sin(math.radians(altitude_deg))
    s = np.nan_to_num(np.asarray(shade, dtype=np.float32), nan=flat)[..., None]
    dark = rgb * (1.0 + strength * np.minimum(s - flat, 0.0) / flat)
    light = (1.0 - rgb) * strength * np.maximum(s - flat, 0.0) / (1.0 - flat)
    return np.clip(dark + light, 0.0, 1.0).astype(np.float32)


def _hex_rgb(colours: Iterable[str]) -> np.ndarray:
    from matplotlib.colors import to_rgb

    return np.array([to_rgb(c) for c in colours], dtype=np.float32)


def landcover_rgb(landcover: np.ndarray) -> np.ndarray:
    """(H, W, 3) float colours of HOPHY class codes (0 / unknown codes: white)."""
    table = np.vstack([np.ones((1, 3), np.float32),
                       _hex_rgb(LANDCOVER_COLOURS[c] for c in HOPHY_CLASSES)])
    codes = np.asarray(landcover).astype(np.int64)
    codes = np.where((codes >= 0) & (codes < len(table)), codes, 0)
    return table[codes]


def grade_rgb(grade_pct: np.ndarray) -> np.ndarray:
    """(H, W, 3) colours of the grade bins (NaN: white)."""
    from hophy_store.terrain import grade_bin

    g = np.asarray(grade_pct, dtype=np.float32)
    table = _hex_rgb(GRADE_COLOURS)
    out = table[grade_bin(np.nan_to_num(g, nan=0.0))]
    out[~np.isfinite(g)] = 1.0
    return out


def boundary_mask(ids: np.ndarray) -> np.ndarray:
    """True on cells with a 4-neighbour of another id (both sides of every boundary)."""
    ids = np.asarray(ids)
    m = np.zeros(ids.shape, dtype=bool)
    dv = ids[1:, :] != ids[:-1, :]
    dh = ids[:, 1:] != ids[:, :-1]
    m[1:, :] |= dv
    m[:-1, :] |= dv
    m[:, 1:] |= dh
    m[:, :-1] |= dh
    return m


def boundary_segments(ids: np.ndarray) -> np.ndarray:
    """Line segments ``(n, 2, 2)``, each ``[[x0, y0], [x1, y1]]`` in cell-edge coordinates
    (x = column, y = row, cell corners at integers), along every edge between 4-neighbours
    of different id, merged into maximal straight runs."""
    ids = np.asarray(ids)
    dh = ids[:, 1:] != ids[:, :-1]  # vertical edge at x = c + 1 between rows r, r + 1
    dv = ids[1:, :] != ids[:-1, :]  # horizontal edge at y = r + 1 between cols c, c + 1
    vert = _runs(dh.T)  # runs along rows, per vertical line
    hori = _runs(dv)  # runs along columns, per horizontal line
    seg_v = np.stack([np.stack([vert[0] + 1, vert[1]], 1), np.stack([vert[0] + 1, vert[2]], 1)], 1)
    seg_h = np.stack([np.stack([hori[1], hori[0] + 1], 1), np.stack([hori[2], hori[0] + 1], 1)], 1)
    return np.concatenate([seg_v, seg_h]).astype(np.float64)


def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Runs of True along axis 1: (line index, start, end exclusive)."""
    p = np.zeros((mask.shape[0], mask.shape[1] + 2), dtype=np.int8)
    p[:, 1:-1] = mask
    d = np.diff(p, axis=1)
    line, start = np.nonzero(d == 1)
    _, end = np.nonzero(d == -1)
    return line, start, end


def display_stride(shape: tuple[int, int], max_cells: int = MAX_DISPLAY_CELLS) -> int:
    """Display downsampling factor: 1, or the smallest integer bringing the longer side to
    at most ``max_cells``."""
    return max(1, math.ceil(max(shape) / max(int(max_cells), 1)))


def block_mean(a: np.ndarray, s: int) -> np.ndarray:
    """Mean of ``s`` x ``s`` blocks ignoring NaN (edge blocks may be partial); NaN where a
    block has no finite value."""
    a = np.asarray(a, dtype=np.float32)
    if s == 1:
        return a
    h, w = a.shape
    H, W = -(-h // s), -(-w // s)
    p = np.full((H * s, W * s), np.nan, dtype=np.float32)
    p[:h, :w] = a
    blocks = p.reshape(H, s, W, s)
    ok = np.isfinite(blocks)
    n = ok.sum(axis=(1, 3))
    total = np.where(ok, blocks, 0.0).sum(axis=(1, 3), dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, total / np.maximum(n, 1), np.nan).astype(np.float32)


def stride_sample(a: np.ndarray, s: int) -> np.ndarray:
    """Every ``s``-th cell of ``a``, taken at the block centre (categorical layers)."""
    if s == 1:
        return a
    o = s // 2
    h, w = a.shape
    rows = np.minimum(np.arange(o, -(-h // s) * s, s), h - 1)
    cols = np.minimum(np.arange(o, -(-w // s) * s, s), w - 1)
    return a[np.ix_(rows, cols)]


# -- drawing ------------------------------------------------------------------------------------

_DPI = 110
_LEGEND_W_IN = 3.3


def _crs_label(crs: str) -> str:
    """Short CRS name: the EPSG code as given, else the name in the WKT (guessing an EPSG
    code from WKT is slow and can pick a look-alike datum)."""
    text = str(crs).strip()
    if text.upper().startswith("EPSG:") or len(text) <= 24:
        return text
    if '"' in text:
        return text.split('"')[1][:48]
    return text[:48]


def _route_colours(labels: Sequence[str]) -> dict[str, str]:
    out: dict[str, str] = {}
    extra = iter(_EXTRA_COLOURS * 4)
    for lab in labels:
        out[lab] = METHOD_COLOURS.get(lab) or next(extra)
    return out


def render_map(layers: MapLayers, out: str | os.PathLike, *, layer: str = "landcover",
               routes: Sequence[Route] = (), highlight: ChangeHighlight | None = None,
               title: str | None = None, max_display_cells: int = MAX_DISPLAY_CELLS,
               dpi: int = _DPI, palette: bool = False) -> RenderReport:
    """Draw one map picture and write it as PNG.

    ``layer``: landcover (hillshaded classes), grade (hillshaded grade bins), gsnodes
    (GSNode boundaries over the hillshade), coarse (Coarse Regions tinted, their boundaries
    thick).  ``routes`` are drawn in one colour per ``Route.label`` with a legend of cost and
    length; ``highlight`` outlines the GSNodes a change set touched.  Maps with a side longer
    than ``max_display_cells`` are downsampled for display (said in the title).  ``palette``
    writes a 256-colour PNG (several times smaller).  Raises ``InputError`` for an unknown
    layer or an unwritable output path.
    """
    # a bare Figure drawn by the Agg canvas: no pyplot, no display, the caller's backend untouched
    from matplotlib.figure import Figure

    if layer not in LAYERS:
        raise InputError(f"unknown layer {layer!r}; choose one of {', '.join(LAYERS)}")
    out = Path(out)
    if not out.parent.is_dir() and str(out.parent):
        raise InputError(f"folder {out.parent} for {out.name} does not exist; create it first")
    t0 = time.perf_counter()
    grid = layers.grid
    s = display_stride(grid.shape, max_display_cells)
    view = _View(grid, s)
    fig, ax, legend_ax = _figure(Figure, grid, dpi)
    handles: list[Any] = []
    base = _base_image(layers, layer, s, handles)
    ax.imshow(base, extent=view.image_extent, origin="upper", interpolation="nearest",
              zorder=1)
    if layer in ("gsnodes", "coarse"):
        _draw_boundaries(ax, view, stride_sample(layers.node_of_cell, s),
                         colour="#1a1a1a" if layer == "gsnodes" else "#3a3a3a",
                         width=0.35 if layer == "gsnodes" else 0.2,
                         alpha=0.9 if layer == "gsnodes" else 0.55, zorder=3)
    if layer == "coarse":
        _draw_boundaries(ax, view, stride_sample(layers.coarse_of_cell(), s), colour="#000000",
                         width=1.3, alpha=1.0, zorder=4)
    if highlight is not None:
        _draw_highlight(ax, view, layers, highlight, handles)
    _draw_routes(ax, routes, handles)
    _decorate(ax, view, grid)
    full_title = title or _title(layers, layer, highlight)
    sub = _subtitle(grid, s)
    fig.text(0.5, 1 - 0.18 / fig.get_size_inches()[1], full_title, ha="center", va="top",
             fontsize=12, weight="bold")
    fig.text(0.5, 1 - 0.48 / fig.get_size_inches()[1], sub, ha="center", va="top",
             fontsize=8.5, color="#333333")
    legend_title = {"landcover": "land cover", "grade": "grade", "gsnodes": "GSNodes",
                    "coarse": "Coarse Regions"}[layer]
    if handles:
        legend_ax.legend(handles=handles, loc="upper left", frameon=False, fontsize=8,
                         title=legend_title, title_fontsize=9, alignment="left",
                         borderaxespad=0.0, handlelength=2.2)
    _save(fig, out, dpi, palette)
    w_px, h_px = (int(round(v * dpi)) for v in fig.get_size_inches())
    bb = ax.get_position()
    axes_px = (bb.x0 * w_px, (1 - bb.y1) * h_px, bb.x1 * w_px, (1 - bb.y0) * h_px)
    notes = (f"downsampled {s}x for display",) if s > 1 else ()
    return RenderReport(out=str(out), layer=layer, width_px=w_px, height_px=h_px, stride=s,
                        axes_px=axes_px, extent=view.extent, n_routes=len(routes),
                        seconds=time.perf_counter() - t0, title=full_title, notes=notes)


def layer_image(layers: MapLayers, layer: str = "landcover", *,
                max_display_cells: int = MAX_DISPLAY_CELLS) -> tuple[np.ndarray, int]:
    """The base raster ``render_map`` draws for ``layer``, without axes, legend or lines:
    ``(rgba, stride)`` with ``rgba`` float32 ``(ceil(H / stride), ceil(W / stride), 4)`` in
    0..1 (alpha 0 on invalid cells), one pixel per ``stride`` x ``stride`` cells, row 0 north.
    Raises ``InputError`` for an unknown layer."""
    if layer not in LAYERS:
        raise InputError(f"unknown layer {layer!r}; choose one of {', '.join(LAYERS)}")
    s = display_stride(layers.grid.shape, max_display_cells)
    return _base_image(layers, layer, s, []), s


@dataclass(frozen=True)
class _View:
    """Map extent and the mapping of (downsampled) cell-edge coordinates to map coordinates."""

    grid: Grid
    s: int

    @property
    def extent(self) -> tuple[float, float, float, float]:
        xmin, ymin, xmax, ymax = self.grid.bounds()
        return (xmin, xmax, ymin, ymax)

    @property
    def image_extent(self) -> tuple[float, float, float, float]:
        h, w = self.grid.shape
        H, W = -(-h // self.s), -(-w // self.s)
        x0, y0 = self.edge_to_map(np.array([0.0]), np.array([0.0]))
        x1, y1 = self.edge_to_map(np.array([float(W)]), np.array([float(H)]))
        return (float(x0[0]), float(x1[0]), float(y1[0]), float(y0[0]))

    def edge_to_map(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a, b, c, d, e, f = self.grid.transform
        col, row = x * self.s, y * self.s
        return a * col + b * row + c, d * col + e * row + f


def _figure(Figure: Any, grid: Grid, dpi: int) -> tuple[Any, Any, Any]:
    h, w = grid.shape
    map_h = 7.0
    map_w = map_h * w / h
    if map_w > 9.0:
        map_w, map_h = 9.0, 9.0 * h / w
    left, right, bottom, top = 0.85, 0.25, 0.65, 0.85
    fig_w = left + map_w + 0.3 + _LEGEND_W_IN + right
    fig_h = bottom + max(map_h, 4.5) + top
    # whole pixels, so the PNG has exactly the size the report states
    fig_w, fig_h = round(fig_w * dpi) / dpi, round(fig_h * dpi) / dpi
    fig = Figure(figsize=(fig_w, fig_h), dpi=dpi, facecolor="white")
    y0 = bottom + (max(map_h, 4.5) - map_h)
    ax = fig.add_axes((left / fig_w, y0 / fig_h, map_w / fig_w, map_h / fig_h))
    ax.set_facecolor("white")
    lx = (left + map_w + 0.3) / fig_w
    legend_ax = fig.add_axes((lx, bottom / fig_h, _LEGEND_W_IN / fig_w, max(map_h, 4.5) / fig_h))
    legend_ax.axis("off")
    return fig, ax, legend_ax


def _base_image(layers: MapLayers, layer: str, s: int, handles: list[Any]) -> np.ndarray:
    """RGBA display raster of the layer (transparent where invalid)."""
    from matplotlib.patches import Patch

    grid = layers.grid
    elev = block_mean(np.where(layers.valid, layers.elevation_m, np.nan), s)
    shade = hillshade(elev, grid.cell_size_m * s)
    valid = stride_sample(layers.valid, s)
    lc = stride_sample(layers.landcover, s)
    present = np.unique(lc[valid])
    if layer == "landcover":
        rgb = shade_colours(landcover_rgb(lc), shade)
        handles += [Patch(facecolor=LANDCOVER_COLOURS[HOPHY_CLASSES[c - 1]], edgecolor="#555555",
                          linewidth=0.4, label=HOPHY_CLASSES[c - 1].replace("_", "/"))
                    for c in present if 1 <= c <= len(HOPHY_CLASSES)]
    elif layer == "grade":
        g = block_mean(np.where(layers.valid, layers.grade_pct, np.nan), s)
        rgb = shade_colours(grade_rgb(g), shade, strength=0.5)
        e = GRADE_BIN_EDGES_PCT
        labels = (f"0–{e[0]:g} %", f"{e[0]:g}–{e[1]:g} %", f"{e[1]:g}–{e[2]:g} %", f"> {e[2]:g} %")
        handles += [Patch(facecolor=c, edgecolor="#555555", linewidth=0.4, label=lab)
                    for c, lab in zip(GRADE_COLOURS, labels)]
    elif layer == "gsnodes":
        pale = 0.55 * landcover_rgb(lc) + 0.45
        rgb = shade_colours(pale, shade, strength=0.6)
        n = int(layers.node_coarse.shape[0])
        handles.append(_line_handle("#1a1a1a", 0.8, f"GSNode boundary ({n} GSNodes)"))
        handles += [Patch(facecolor=0.55 * _hex_rgb([LANDCOVER_COLOURS[HOPHY_CLASSES[c - 1]]])[0]
                          + 0.45, edgecolor="#555555", linewidth=0.4,
                          label=HOPHY_CLASSES[c - 1].replace("_", "/"))
                    for c in present if 1 <= c <= len(HOPHY_CLASSES)]
    else:
        coarse = stride_sample(layers.coarse_of_cell(), s)
        tints = _hex_rgb(_REGION_TINTS)
        rgb = tints[np.maximum(coarse, 0) % len(tints)]
        rgb = shade_colours(0.6 * rgb + 0.4, shade, strength=0.65)
        n_c = int(layers.node_coarse.max()) + 1 if layers.node_coarse.size else 0
        handles.append(_line_handle("#000000", 1.6, f"Coarse Region boundary ({n_c} regions)"))
        handles.append(_line_handle("#3a3a3a", 0.5,
                                    f"GSNode boundary ({layers.node_coarse.shape[0]} GSNodes)"))
    alpha = valid.astype(np.float32)[..., None]
    return np.concatenate([rgb, alpha], axis=2)


def _line_handle(colour: str, width: float, label: str) -> Any:
    from matplotlib.lines import Line2D

    return Line2D([], [], color=colour, linewidth=width, label=label)


def _draw_boundaries(ax: Any, view: _View, ids: np.ndarray, *, colour: str, width: float,
                     alpha: float, zorder: int) -> None:
    seg = boundary_segments(ids)
    if not len(seg):
        return
    x, y = view.edge_to_map(seg[..., 0], seg[..., 1])
    # one polyline broken by NaN: far faster to build and draw than a LineCollection
    nan = np.full((len(seg), 1), np.nan)
    ax.plot(np.hstack([x, nan]).ravel(), np.hstack([y, nan]).ravel(), color=colour,
            linewidth=width, alpha=alpha, zorder=zorder, solid_capstyle="projecting")


def _draw_highlight(ax: Any, view: _View, layers: MapLayers, hl: ChangeHighlight,
                    handles: list[Any]) -> None:
    from matplotlib.colors import to_rgb
    from matplotlib.patches import Patch

    s = view.s
    n_nodes = int(layers.node_coarse.shape[0])
    touched = np.zeros(n_nodes + 1, dtype=bool)
    touched[hl.node_ids[(hl.node_ids >= 0) & (hl.node_ids < n_nodes)]] = True
    closed = np.zeros(n_nodes + 1, dtype=bool)
    closed[hl.closed_node_ids[(hl.closed_node_ids >= 0) & (hl.closed_node_ids < n_nodes)]] = True
    ids = stride_sample(layers.node_of_cell, s)  # -1 indexes the extra False slot
    t_mask, c_mask = touched[ids], closed[ids]
    over = np.zeros(ids.shape + (4,), dtype=np.float32)
    over[..., :3] = to_rgb(HIGHLIGHT_COLOUR)
    over[..., 3] = np.where(c_mask, 0.5, np.where(t_mask, 0.2, 0.0))
    ax.imshow(over, extent=view.image_extent, origin="upper", interpolation="nearest", zorder=5)
    _draw_boundaries(ax, view, np.where(t_mask, ids, -1), colour=HIGHLIGHT_COLOUR, width=1.4,
                     alpha=1.0, zorder=6)
    cells = _cell_mask(hl.cell_ids, layers.grid.shape)
    if s > 1:
        cells = block_mean(cells.astype(np.float32), s) > 0
    if cells.any():  # the changed cells themselves go on top of the node outlines
        dots = np.zeros(cells.shape + (4,), dtype=np.float32)
        dots[cells] = (*to_rgb(CHANGED_CELL_COLOUR), 0.9)
        ax.imshow(dots, extent=view.image_extent, origin="upper", interpolation="nearest",
                  zorder=7)
    handles.append(Patch(facecolor=(*to_rgb(HIGHLIGHT_COLOUR), 0.2), edgecolor=HIGHLIGHT_COLOUR,
                         linewidth=1.4, label=f"GSNodes touched by seq {hl.seq} "
                                              f"({len(hl.node_ids)})"))
    if len(hl.closed_node_ids):
        handles.append(Patch(facecolor=(*to_rgb(HIGHLIGHT_COLOUR), 0.5),
                             edgecolor=HIGHLIGHT_COLOUR, linewidth=1.4,
                             label=f"GSNodes closed ({len(hl.closed_node_ids)})"))
    if len(hl.cell_ids):
        handles.append(Patch(facecolor=CHANGED_CELL_COLOUR,
                             label=f"cells changed ({len(hl.cell_ids)})"))


def _cell_mask(cell_ids: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    m = np.zeros(shape[0] * shape[1], dtype=bool)
    ok = (cell_ids >= 0) & (cell_ids < m.size)
    m[cell_ids[ok]] = True
    return m.reshape(shape)


def _draw_routes(ax: Any, routes: Sequence[Route], handles: list[Any]) -> None:
    import matplotlib.patheffects as pe
    from matplotlib.lines import Line2D

    if not routes:
        return
    labels = list(dict.fromkeys(r.label for r in routes))
    colours = _route_colours(labels)
    n = len(labels)
    for i, lab in enumerate(labels):
        group = [r for r in routes if r.label == lab]
        # earlier groups are drawn wider underneath, so identical routes stay visible
        width = 1.4 + min(1.1 * (n - 1 - i), 2.8)
        for r in group:
            ax.plot(r.xy[:, 0], r.xy[:, 1], color=colours[lab], linewidth=width,
                    solid_capstyle="round", zorder=10 + i,
                    path_effects=[pe.Stroke(linewidth=width + 1.2, foreground="white"), pe.Normal()]
                    if i == 0 else None)
            ax.plot(r.xy[0, 0], r.xy[0, 1], "o", ms=4.5, mfc="white", mec=colours[lab], mew=1.5,
                    zorder=20)
            ax.plot(r.xy[-1, 0], r.xy[-1, 1], "s", ms=4.5, mfc=colours[lab], mec="white", mew=1.0,
                    zorder=20)
        handles.append(Line2D([], [], color=colours[lab], linewidth=min(width, 4.0),
                              label=_route_label(lab, group)))
    handles.append(Line2D([], [], linestyle="none", marker="o", mfc="white", mec="#444444",
                          label="start"))
    handles.append(Line2D([], [], linestyle="none", marker="s", mfc="#444444", mec="white",
                          label="goal"))


def _route_label(label: str, group: Sequence[Route]) -> str:
    costs = np.array([r.cost for r in group], dtype=float)
    lengths = np.array([r.length_m for r in group], dtype=float)
    if len(group) == 1:
        parts = [label]
        if np.isfinite(costs[0]):
            parts.append(f"cost {costs[0]:.1f}")
        if np.isfinite(lengths[0]):
            parts.append(f"{lengths[0] / 1000:.2f} km")
        return ", ".join(parts)
    parts = [f"{label} ({len(group)} routes)"]
    if np.isfinite(costs).any():
        parts.append(f"mean cost {np.nanmean(costs):.1f}")
    if np.isfinite(lengths).any():
        parts.append(f"mean {np.nanmean(lengths) / 1000:.2f} km")
    return ",\n  ".join([parts[0], ", ".join(parts[1:])]) if len(parts) > 1 else parts[0]


def _decorate(ax: Any, view: _View, grid: Grid) -> None:
    from matplotlib.ticker import FuncFormatter

    xmin, xmax, ymin, ymax = view.extent
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal")
    km = FuncFormatter(lambda v, _p: f"{v / 1000:.1f}")
    ax.xaxis.set_major_formatter(km)
    ax.yaxis.set_major_formatter(km)
    ax.tick_params(labelsize=7.5)
    crs = _crs_label(grid.crs)
    ax.set_xlabel(f"easting (km, {crs})", fontsize=8.5)
    ax.set_ylabel(f"northing (km, {crs})", fontsize=8.5)
    _scale_bar(ax, xmin, xmax, ymin, ymax)
    _north_arrow(ax)


def _nice_length(target_m: float) -> float:
    exp = 10 ** math.floor(math.log10(max(target_m, 1e-9)))
    for m in (5, 2, 1):
        if m * exp <= target_m:
            return m * exp
    return exp


def _scale_bar(ax: Any, xmin: float, xmax: float, ymin: float, ymax: float) -> None:
    from matplotlib.patches import Rectangle

    w, h = xmax - xmin, ymax - ymin
    length = _nice_length(w / 5)
    x0, y0 = xmin + 0.04 * w, ymin + 0.04 * h
    bar_h = 0.012 * h
    ax.add_patch(Rectangle((x0 - 0.015 * w, y0 - 0.02 * h), length + 0.03 * w, 0.075 * h,
                           facecolor="white", edgecolor="none", alpha=0.8, zorder=30))
    half = length / 2
    ax.add_patch(Rectangle((x0, y0), half, bar_h, facecolor="black", edgecolor="black",
                           linewidth=0.6, zorder=31))
    ax.add_patch(Rectangle((x0 + half, y0), half, bar_h, facecolor="white", edgecolor="black",
                           linewidth=0.6, zorder=31))
    text = f"{length / 1000:g} km" if length >= 1000 else f"{length:g} m"
    ax.text(x0 + length / 2, y0 + bar_h * 1.6, text, ha="center", va="bottom", fontsize=8,
            zorder=32)


def _north_arrow(ax: Any) -> None:
    ax.annotate("N", xy=(0.95, 0.95), xytext=(0.95, 0.85), xycoords="axes fraction",
                ha="center", va="center", fontsize=10, weight="bold", zorder=32,
                arrowprops={"arrowstyle": "-|>", "color": "black", "lw": 1.5},
                bbox={"boxstyle": "circle,pad=0.2", "fc": "white", "ec": "none", "alpha": 0.8})


def _title(layers: MapLayers, layer: str, hl: ChangeHighlight | None) -> str:
    what = {"landcover": "land cover over hillshade", "grade": "grade over hillshade",
            "gsnodes": "GSNodes", "coarse": "Coarse Regions and GSNodes"}[layer]
    name = layers.map_name or "map"
    text = f"{name}: {what}"
    if hl is not None:
        attrs = f"; {', '.join(hl.attributes)}" if hl.attributes else ""
        text += f" — change set {hl.seq}: {hl.operator} ({hl.kind}{attrs})"
    return text


def _subtitle(grid: Grid, s: int) -> str:
    text = (f"{grid.height} × {grid.width} cells of {grid.cell_size_m:.1f} m, "
            f"{_crs_label(grid.crs)}; hillshade az {SUN_AZIMUTH_DEG:g}°, alt {SUN_ALTITUDE_DEG:g}°")
    if s > 1:
        text += (f"; shown at 1/{s} resolution for display (elevation and grade: block mean; "
                 "classes and ids: sampled)")
    return text


def _save(fig: Any, out: Path, dpi: int, palette: bool) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    try:
        if not palette:
            fig.savefig(out, dpi=dpi, format="png")
            return
        from PIL import Image

        canvas.draw()
        img = Image.fromarray(np.asarray(canvas.buffer_rgba())[..., :3])
        img.quantize(colors=256, method=Image.Quantize.MAXCOVERAGE, dither=Image.Dither.NONE
                     ).save(out, format="PNG", optimize=True)
    except OSError as exc:
        raise InputError(f"could not write {out}: {exc.strerror or exc}; check the folder "
                         "permissions and free space") from None
