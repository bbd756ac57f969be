"""Map pictures on the real gardiner store: layers, colours, routes, change sets, CLI."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import to_rgb
from matplotlib.image import imread

from agents import render as R
from hophy_store.errors import InputError, NotFoundError
from hophy_store.store import open_store
from hophy_store.terrain import CLASS_CODE


@pytest.fixture(scope="module")
def layers(gardiner_store_path):
    with open_store(gardiner_store_path) as s:
        return R.map_layers(s)


@pytest.fixture(scope="module")
def blocked_store(gardiner_store_path, tmp_path_factory):
    """A copy of gardiner with one Block change set (seq 1); returns (path, change set)."""
    from shapely.geometry import box

    from hophy_store.updates import Block, Updater

    path = tmp_path_factory.mktemp("render") / "blocked.duckdb"
    shutil.copy(gardiner_store_path, path)
    with open_store(path, write=True) as s:
        g = s.grid
        x0, y0 = g.cell_to_map(np.array([200]), np.array([180]))
        x1, y1 = g.cell_to_map(np.array([180]), np.array([200]))
        cs = Updater(s).apply(Block(area=box(float(x0[0]), float(y0[0]), float(x1[0]),
                                             float(y1[0]))))
    return path, cs


def _png(path: Path) -> np.ndarray:
    img = imread(str(path))
    return (img[..., :3] * 255).round().astype(np.int32) if img.dtype != np.uint8 else img[..., :3]


def _px(report: R.RenderReport, grid, rows, cols) -> tuple[np.ndarray, np.ndarray]:
    x, y = grid.cell_to_map(np.asarray(rows), np.asarray(cols))
    px, py = report.map_to_px(x, y)
    return np.floor(px).astype(int), np.floor(py).astype(int)


def _rgb255(colour: str) -> np.ndarray:
    return np.array(to_rgb(colour)) * 255


# -- raster helpers against independent references ----------------------------------------------

def test_hillshade_planes_match_the_sun_geometry():
    cell = 10.0
    r, c = np.mgrid[0:20, 0:20].astype(np.float64)
    flat = R.hillshade(np.zeros((20, 20)), cell)
    assert np.allclose(flat, math.sin(math.radians(45)))
    # a 45° slope facing north-west (rising to the south-east) faces the sun exactly
    k = cell / math.sqrt(2)
    facing = R.hillshade((r + c) * k, cell)
    assert np.allclose(facing, 1.0, atol=1e-6)
    # the opposite slope has its normal 90° away from the sun
    away = R.hillshade(-(r + c) * k, cell)
    assert np.allclose(away, 0.0, atol=1e-6)


def test_hillshade_equals_a_cross_product_reference():
    rng = np.random.default_rng(3)
    z = np.cumsum(np.cumsum(rng.normal(size=(30, 40)), 0), 1)
    cell, az, alt = 7.0, 315.0, 45.0
    got = R.hillshade(z, cell, azimuth_deg=az, altitude_deg=alt)
    dr, dc = np.gradient(z, cell)
    # tangent vectors (east, north, up) along +col (east) and -row (north)
    te = np.stack([np.ones_like(z), np.zeros_like(z), dc], -1)
    tn = np.stack([np.zeros_like(z), np.ones_like(z), -dr], -1)
    n = np.cross(te, tn)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    a, e = math.radians(az), math.radians(alt)
    sun = np.array([math.sin(a) * math.cos(e), math.cos(a) * math.cos(e), math.sin(e)])
    assert np.allclose(got, np.clip(n @ sun, 0, 1), atol=1e-6)


def test_hillshade_keeps_nan_cells_and_fills_neighbours():
    z = np.arange(100, dtype=np.float32).reshape(10, 10)
    z[3:5, 3:5] = np.nan
    hs = R.hillshade(z, 1.0)
    assert np.isnan(hs[3:5, 3:5]).all() and np.isfinite(hs[~np.isnan(z)]).all()


def test_shade_colours_keep_flat_ground_exact():
    rgb = R.landcover_rgb(np.arange(9, dtype=np.uint8).reshape(3, 3))
    flat = np.full((3, 3), math.sin(math.radians(45)), dtype=np.float32)
    assert np.allclose(R.shade_colours(rgb, flat), rgb)
    lit = R.shade_colours(rgb, np.ones((3, 3), np.float32))
    dark = R.shade_colours(rgb, np.zeros((3, 3), np.float32))
    assert (lit >= rgb - 1e-6).all() and (dark <= rgb + 1e-6).all()


def _brute_boundary(ids: np.ndarray) -> tuple[np.ndarray, set]:
    h, w = ids.shape
    mask = np.zeros(ids.shape, bool)
    edges = set()
    for r in range(h):
        for c in range(w):
            for dr, dc in ((0, 1), (1, 0)):
                rr, cc = r + dr, c + dc
                if rr < h and cc < w and ids[r, c] != ids[rr, cc]:
                    mask[r, c] = mask[rr, cc] = True
                    # unit edge between the two cells in cell-edge coordinates
                    edges.add((c + 1, r, c + 1, r + 1) if dc else (c, r + 1, c + 1, r + 1))
    return mask, edges


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_boundaries_equal_brute_force(seed):
    rng = np.random.default_rng(seed)
    ids = rng.integers(-1, 3, size=(13, 17))
    ids[4:9, 5:12] = 7  # a block with long straight runs
    mask, edges = _brute_boundary(ids)
    assert np.array_equal(R.boundary_mask(ids), mask)
    seg = R.boundary_segments(ids)
    units = set()
    for (x0, y0), (x1, y1) in seg:
        assert x0 == x1 or y0 == y1
        if x0 == x1:
            units |= {(int(x0), int(y), int(x0), int(y) + 1) for y in range(int(y0), int(y1))}
        else:
            units |= {(int(x), int(y0), int(x) + 1, int(y0)) for x in range(int(x0), int(x1))}
    assert units == edges
    assert sum(abs(b - a).sum() for a, b in seg) == len(edges)  # no overlap


def test_block_mean_and_stride():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(10, 7)).astype(np.float32)
    a[0, 0] = np.nan
    got = R.block_mean(a, 3)
    assert got.shape == (4, 3)
    for i in range(4):
        for j in range(3):
            ref = np.nanmean(a[3 * i:3 * i + 3, 3 * j:3 * j + 3])
            assert got[i, j] == pytest.approx(ref, abs=1e-6)
    assert R.display_stride((3297, 2603)) == 3 and R.display_stride((367, 397)) == 1


# -- pictures of the real map --------------------------------------------------------------------

@pytest.mark.parametrize("layer", R.LAYERS)
def test_each_layer_renders(layers, tmp_path, layer):
    out = tmp_path / f"{layer}.png"
    rep = R.render_map(layers, out, layer=layer)
    img = _png(out)
    assert img.shape[:2] == (rep.height_px, rep.width_px)
    assert img.std() > 10
    left, top, right, bottom = rep.axes_px
    h, w = layers.grid.shape
    assert (right - left) / (bottom - top) == pytest.approx(w / h, rel=0.01)
    assert rep.stride == 1 and not rep.notes


def test_water_is_water_coloured_and_invalid_white(layers, tmp_path):
    out = tmp_path / "lc.png"
    rep = R.render_map(layers, out)
    img = _png(out)
    grid = layers.grid
    water = layers.landcover == CLASS_CODE["water_snow"]
    # interior water cells on flat ground (hillshade leaves the class colour unchanged there)
    inner = water.copy()
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            inner &= np.roll(np.roll(water, dr, 0), dc, 1)
    shade = R.hillshade(np.where(layers.valid, layers.elevation_m, np.nan), grid.cell_size_m)
    inner &= np.abs(shade - math.sin(math.radians(45))) < 0.02
    rows, cols = np.nonzero(inner)
    assert rows.size >= 20
    px, py = _px(rep, grid, rows, cols)
    got = img[py, px].astype(float)
    ref = _rgb255(R.LANDCOVER_COLOURS["water_snow"])
    assert np.median(np.abs(got - ref).max(axis=1)) <= 12
    # no herbaceous cell is drawn in the water colour
    herb = np.nonzero(layers.landcover == CLASS_CODE["herbaceous"])
    hx, hy = _px(rep, grid, herb[0][::50], herb[1][::50])
    assert (np.abs(img[hy, hx] - ref).max(axis=1) > 30).mean() > 0.99


def _route_feature(grid, cells: np.ndarray, method: str, cost: float) -> dict:
    from rasterio.warp import transform

    x, y = grid.cell_to_map(cells[:, 0], cells[:, 1])
    lon, lat = transform(grid.crs, "EPSG:4326", x.tolist(), y.tolist())
    return {"type": "Feature", "geometry": {"type": "LineString",
                                            "coordinates": [list(p) for p in zip(lon, lat)]},
            "properties": {"method": method, "cost": cost, "length_m": 10.0 * len(cells)}}


def _line(r0, c0, r1, c1, n=60) -> np.ndarray:
    return np.stack([np.linspace(r0, r1, n), np.linspace(c0, c1, n)], 1).round().astype(int)


def test_routes_are_drawn_in_their_method_colour(layers, tmp_path):
    grid = layers.grid
    a, b = _line(40, 40, 40, 350), _line(100, 60, 330, 300)
    doc = {"type": "FeatureCollection",
           "features": [_route_feature(grid, a, "astar", 12.5),
                        _route_feature(grid, b, "hophy", 20.0)]}
    paths = tmp_path / "routes.geojson"
    paths.write_text(json.dumps(doc))
    routes = R.load_routes(paths, grid)
    assert [r.label for r in routes] == ["astar", "hophy"]
    assert np.allclose(routes[0].rc, a + 0.5, atol=1e-6)  # lon/lat round trip to cell centres
    out = tmp_path / "routes.png"
    rep = R.render_map(layers, out, routes=routes)
    img = _png(out).astype(float)
    for cells, method in ((a, "astar"), (b, "hophy")):
        ref = _rgb255(R.METHOD_COLOURS[method])
        close = np.abs(img - ref).max(axis=2) <= 40
        px, py = _px(rep, grid, cells[5:-5, 0], cells[5:-5, 1])
        hits = [close[y - 2:y + 3, x - 2:x + 3].any() for x, y in zip(px, py)]
        assert np.mean(hits) > 0.95, method
        # the colour is along the route, not everywhere
        assert close.mean() < 0.02


def test_path_to_geojson_routes_load(layers):
    from planner.path import Path as PlanPath

    grid = layers.grid
    cells = _line(10, 10, 50, 90)
    x, y = grid.cell_to_map(cells[:, 0], cells[:, 1])
    p = PlanPath(status="EXACT", cost=3.0, length_m=99.0, cells=cells, xy=np.stack([x, y], 1),
                 crs=grid.crs, method="hophy", agent="jackal")
    f = p.to_geojson()
    f["properties"]["context"] = "after block"
    (route,) = R.routes_from_geojson({"type": "FeatureCollection", "features": [f]}, grid)
    assert route.label == "after block" and route.method == "hophy" and route.cost == 3.0
    assert np.allclose(route.rc, cells + 0.5, atol=1e-4)


def test_change_highlight_matches_the_change_set(blocked_store, tmp_path):
    path, cs = blocked_store
    with open_store(path) as s:
        hl = R.change_highlight(s, cs.seq)
        lay = R.map_layers(s)
    assert hl.operator == "block" and hl.seq == cs.seq == 1
    assert np.array_equal(hl.node_ids, np.unique(cs.nodes.ids["node_id"]))
    assert np.array_equal(hl.cell_ids, np.unique(cs.cells.ids["cell_id"]))
    assert len(hl.closed_node_ids) >= 1
    out = tmp_path / "changes.png"
    rep = R.render_map(lay, out, layer="gsnodes", highlight=hl)
    assert "block" in rep.title and "change set 1" in rep.title
    img = _png(out)
    rows, cols = np.divmod(hl.cell_ids, lay.grid.width)
    px, py = _px(rep, lay.grid, rows, cols)
    assert (img[py, px].max(axis=1) < 80).mean() > 0.9  # blocked cells drawn dark
    # a closed node's cells away from the block are tinted towards the highlight colour
    closed = np.isin(lay.node_of_cell, hl.closed_node_ids)
    closed.ravel()[hl.cell_ids] = False
    r2, c2 = np.nonzero(closed)
    base = tmp_path / "plain.png"
    R.render_map(lay, base, layer="gsnodes")
    qx, qy = _px(rep, lay.grid, r2, c2)
    hi, lo = img[qy, qx].astype(float), _png(base)[qy, qx].astype(float)
    violet = _rgb255(R.HIGHLIGHT_COLOUR)
    assert np.median(np.abs(hi - violet).sum(1)) < np.median(np.abs(lo - violet).sum(1)) - 60


def test_bad_inputs_raise_clear_errors(layers, gardiner_store_path, tmp_path):
    with pytest.raises(InputError, match="unknown layer 'roads'"):
        R.render_map(layers, tmp_path / "x.png", layer="roads")
    with pytest.raises(InputError, match="does not exist"):
        R.load_routes(tmp_path / "missing.geojson", layers.grid)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InputError, match="not JSON"):
        R.load_routes(tmp_path / "bad.json", layers.grid)
    far = {"type": "Feature", "properties": {"method": "hophy"},
           "geometry": {"type": "LineString", "coordinates": [[10.0, 50.0], [10.1, 50.1]]}}
    with pytest.raises(InputError, match="no route"):
        R.routes_from_geojson(far, layers.grid)
    with pytest.raises(InputError, match="not a LineString"):
        R.routes_from_geojson({"type": "Feature", "geometry": {"type": "Point",
                                                               "coordinates": [0, 0]}}, layers.grid)
    with open_store(gardiner_store_path) as s:
        with pytest.raises(NotFoundError, match="change set 7 is not in the changelog"):
            R.change_highlight(s, 7)
        with pytest.raises(InputError, match="seq 0 is the build"):
            R.change_highlight(s, 0)


def test_large_map_is_downsampled(layers, tmp_path):
    rep = R.render_map(layers, tmp_path / "small.png", layer="coarse", max_display_cells=150)
    assert rep.stride == 3 and rep.notes == ("downsampled 3x for display",)
    assert _png(tmp_path / "small.png").std() > 10


# -- CLI --------------------------------------------------------------------------------------------

def _hophy(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hophy.cli", *args], capture_output=True,
                          text=True, timeout=120)


def test_cli_help():
    res = _hophy("render", "--help")
    assert res.returncode == 0
    for opt in ("--out", "--paths", "--layer", "--changes"):
        assert opt in res.stdout


def test_cli_end_to_end(blocked_store, layers, tmp_path):
    path, _ = blocked_store
    grid = layers.grid
    doc = {"type": "FeatureCollection",
           "features": [_route_feature(grid, _line(20, 20, 300, 300), "hophy", 5.0)]}
    (tmp_path / "r.geojson").write_text(json.dumps(doc))
    out = tmp_path / "cli.png"
    res = _hophy("render", str(path), "--out", str(out), "--layer", "coarse", "--paths",
                 str(tmp_path / "r.geojson"), "--changes", "1", "--palette", "--json")
    assert res.returncode == 0, res.stderr
    rep = json.loads(res.stdout)
    assert rep["routes"] == 1 and rep["layer"] == "coarse"
    img = imread(str(out))
    assert img.shape[:2] == (rep["height_px"], rep["width_px"]) and img.std() > 0


@pytest.mark.parametrize("args, message", [
    (("--layer", "roads"), "unknown layer 'roads'"),
    (("--paths", "/nonexistent/routes.geojson"), "paths file /nonexistent/routes.geojson does not exist"),
    (("--changes", "42"), "change set 42 is not in the changelog"),
])
def test_cli_bad_input_is_one_line(gardiner_store_path, tmp_path, args, message):
    res = _hophy("render", str(gardiner_store_path), "--out", str(tmp_path / "x.png"), *args)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], res.stderr
    assert not (tmp_path / "x.png").exists()
