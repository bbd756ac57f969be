"""Reliability sweep: bad rasters, bad stores, bad queries and hostile bus requests.

Each case must end in a clear, typed error (or an expected status) and leave nothing
half-built or changed.  Real GeoTIFFs, real DuckDB files, real filesystems (a tmpfs and a
read-only bind mount when this machine allows mounting), real Zenoh sessions on loopback.
``RELIABILITY.md`` lists every case with its outcome and the test that checks it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import uuid
from pathlib import Path

import duckdb
import numpy as np
import pytest
import rasterio
from affine import Affine

from hophy_store.errors import InputError, NotFoundError, RasterError, StoreError
from hophy_store.ingest import MAX_GRID_CELLS, load_terrain

ROOT = Path(__file__).resolve().parents[1]
UTM12 = "EPSG:32612"
X0, Y0 = 320_000.0, 4_130_000.0  # southern Utah, UTM 12N


# -- helpers -------------------------------------------------------------------------------------

def write_tif(path: Path, data: np.ndarray, *, crs=UTM12, transform=None, nodata=None) -> Path:
    transform = transform or Affine(10.0, 0.0, X0, 0.0, -10.0, Y0)
    with rasterio.open(path, "w", driver="GTiff", height=data.shape[0], width=data.shape[1],
                       count=1, dtype=data.dtype, crs=crs, transform=transform,
                       nodata=nodata) as ds:
        ds.write(data, 1)
    return path


def plane(h: int, w: int, grade: float = 0.05) -> np.ndarray:
    c = np.arange(w, dtype=np.float32)[None, :] * 10.0
    return np.broadcast_to(1500.0 + grade * c, (h, w)).astype(np.float32).copy()


def hophy(*args: str, timeout: float = 120, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hophy.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})


def cli(*args: str) -> subprocess.CompletedProcess:
    """``hophy ARGS`` in this process (click's runner): same code path, no interpreter start."""
    from click.testing import CliRunner

    from hophy.cli import main

    r = CliRunner().invoke(main, list(args))
    if r.exception is not None and not isinstance(r.exception, SystemExit):
        raise r.exception
    return subprocess.CompletedProcess(args, r.exit_code, r.stdout, r.stderr)


def one_clear_line(proc: subprocess.CompletedProcess, needle: str) -> None:
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    assert needle in proc.stderr, proc.stderr
    assert proc.stderr.startswith("error: ") and proc.stderr.count("\n") == 1, proc.stderr


def _mount(*args: str) -> bool:
    try:
        return subprocess.run(["mount", *args], capture_output=True, timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def _umount(path: Path) -> None:
    subprocess.run(["umount", "-l", str(path)], capture_output=True, timeout=10)


# -- input: rasters ------------------------------------------------------------------------------

def test_huge_header_only_geotiff_is_refused_without_reading_it(tmp_path):
    """A 60,000 x 60,000 float32 GeoTIFF (14.4 GB of pixels) stored sparse in ~170 kB."""
    import resource

    p = tmp_path / "huge.tif"
    with rasterio.open(p, "w", driver="GTiff", height=60_000, width=60_000, count=1,
                       dtype="float32", crs=UTM12, transform=Affine(1, 0, X0, 0, -1, Y0),
                       tiled=True, blockxsize=512, blockysize=512, sparse_ok=True,
                       compress="deflate", nodata=-9999, BIGTIFF="YES"):
        pass
    assert p.stat().st_size < 2_000_000
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(RasterError, match=r"60000 x 60000 cells, over the limit.*crop it"):
        load_terrain(p, default_class="forest")
    grown_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
    assert grown_kb < 200_000, f"refusing must not allocate the raster ({grown_kb} kB)"
    # through the CLI: one line, no store
    r = cli("build", "--dem", str(p), "--default-class", "forest",
            "--store", str(tmp_path / "h.duckdb"), "--landmarks", "0")
    one_clear_line(r, "over the limit")
    assert not (tmp_path / "h.duckdb").exists()


def test_target_grid_over_the_limit_is_refused(tmp_path):
    dem = write_tif(tmp_path / "dem.tif", plane(100, 100))  # 1 km x 1 km
    cell = (1_000_000 / (MAX_GRID_CELLS * 1.5)) ** 0.5  # 1.5x the limit
    with pytest.raises(InputError, match="target grid would be .* over the limit"):
        load_terrain(dem, default_class="forest", cell_size_m=cell)


def test_one_by_one_rasters_are_too_small(tmp_path):
    dem1 = write_tif(tmp_path / "dem1.tif", np.array([[1500.0]], dtype=np.float32))
    with pytest.raises(RasterError, match="too small: 1 x 1 cells"):
        load_terrain(dem1, default_class="forest", grid_from="dem")
    # a 1x1 land-cover raster over a good DEM: the overlap is one 30 m pixel
    dem = write_tif(tmp_path / "dem.tif", plane(50, 50))
    lc1 = write_tif(tmp_path / "lc1.tif", np.array([[42]], dtype=np.uint8),
                    transform=Affine(30.0, 0, X0 + 200, 0, -30.0, Y0 - 200))
    with pytest.raises(RasterError, match="too small"):
        load_terrain(dem, lc1)


def test_partial_nan_and_inf_elevations_become_invalid_cells(tmp_path):
    """NaN, +inf and -inf cells are no data: invalid, never traversable, counted in the
    provenance; the rest of the map builds and plans normally."""
    from hophy_store.construct import build_hierarchy
    from hophy_store.hierarchy import BuildParams

    z = plane(40, 40)
    bad = [(5, 5), (20, 21), (30, 2)]
    for (r, c), v in zip(bad, (np.nan, np.inf, -np.inf)):
        z[r, c] = v
    t = load_terrain(write_tif(tmp_path / "holes.tif", z), default_class="herbaceous",
                     grid_from="dem")
    assert t.source["dem_nonfinite_as_nodata"] == "3"
    expect_invalid = np.zeros((40, 40), bool)
    expect_invalid[tuple(np.array(bad).T)] = True
    assert np.array_equal(~t.valid, expect_invalid)
    assert np.isfinite(t.grade_pct[t.valid]).all() and np.isfinite(t.roughness[t.valid]).all()
    # the plane's grade (5 %) survives next to the holes (the neighbours are extrapolated)
    assert np.allclose(t.grade_pct[t.valid], 5.0, atol=1e-3)
    h = build_hierarchy(t, BuildParams.from_preset("wharton"))
    assert (h.node_of_cell[expect_invalid] == -1).all()


def test_crs_far_apart_refused_and_same_place_other_crs_accepted(tmp_path):
    dem = write_tif(tmp_path / "dem.tif", plane(60, 60))
    # land cover in lon/lat over the Alps: thousands of km away
    far = write_tif(tmp_path / "alps.tif", np.full((60, 60), 42, np.uint8), crs="EPSG:4326",
                    transform=Affine(0.0003, 0, 10.0, 0, -0.0003, 46.5))
    with pytest.raises(RasterError, match="do not overlap.*alps.tif"):
        load_terrain(dem, far)
    # the same area as the DEM, described in Web Mercator: co-registered, not refused
    from rasterio.warp import transform_bounds

    w, s, e, n = transform_bounds(UTM12, "EPSG:3857", X0, Y0 - 600, X0 + 600, Y0)
    near = write_tif(tmp_path / "merc.tif", np.full((80, 80), 42, np.uint8), crs="EPSG:3857",
                     transform=Affine((e - w) / 80, 0, w, 0, -(n - s) / 80, n))
    t = load_terrain(dem, near, grid_from="dem")
    assert t.grid.crs == UTM12 and t.valid.mean() > 0.9


def test_float_landcover_with_fractional_codes_is_refused(tmp_path):
    dem = write_tif(tmp_path / "dem.tif", plane(30, 30))
    codes = np.full((30, 30), 42.0, dtype=np.float32)
    codes[3, 4] = 41.5
    lc = write_tif(tmp_path / "float.tif", codes, nodata=-1.0)
    with pytest.raises(InputError, match="float.tif"):
        load_terrain(dem, lc, grid_from="dem")


# -- input: store files --------------------------------------------------------------------------

def test_bad_store_files_through_the_cli_and_serve(tmp_path, catalog_store):
    from hophy_store.bus_config import free_tcp_endpoint
    from hophy_store.store import SCHEMA_VERSION

    newer = tmp_path / "newer.duckdb"
    shutil.copy(catalog_store, newer)
    con = duckdb.connect(str(newer))
    con.execute("UPDATE schema_version SET version = ?", [SCHEMA_VERSION + 1])
    con.close()
    text = tmp_path / "notes.duckdb"
    text.write_text("hello, I am a text file\n" * 100)
    cut = tmp_path / "cut.duckdb"
    cut.write_bytes(catalog_store.read_bytes()[: catalog_store.stat().st_size // 3])
    cases = [(newer, "newer than this library"), (text, "not a readable DuckDB store"),
             (cut, "is truncated")]
    for path, needle in cases:
        before = path.read_bytes()
        one_clear_line(cli("info", str(path)), needle)
        one_clear_line(cli("query", str(path), "--start", "20,30", "--goal", "30,40"), needle)
        one_clear_line(cli("serve", str(path), "--listen", free_tcp_endpoint()), needle)
        assert path.read_bytes() == before, f"{path.name} was modified by a refused open"
    # and once as a real process: one line on stderr, exit code 2, no traceback
    one_clear_line(hophy("serve", str(cut), "--listen", free_tcp_endpoint()), "is truncated")


def test_store_in_a_read_only_folder_fails_cleanly(tmp_path, gardiner_terrain,
                                                   gardiner_hierarchy, test_agents):
    """Root ignores file modes, so the read-only folder is a read-only bind mount (or, where
    mounting is not allowed, /proc, which no one can create files in)."""
    from hophy_store.store import create_store

    ro = tmp_path / "ro"
    ro.mkdir()
    (ro / "keep.txt").write_text("x")
    mounted = _mount("--bind", "-o", "ro", str(ro), str(ro))
    target_dir = ro if mounted else Path("/proc")
    name = f"hophy-{uuid.uuid4().hex[:8]}.duckdb"
    try:
        with pytest.raises(StoreError, match="could not write store|not writable"):
            create_store(target_dir / name, gardiner_terrain, gardiner_hierarchy, test_agents,
                         map_name="g")
        assert not (target_dir / name).exists()
        if mounted:
            assert sorted(p.name for p in ro.iterdir()) == ["keep.txt"]
    finally:
        if mounted:
            _umount(ro)


_FULL_DISK_BUILD = textwrap.dedent("""
    import resource, signal, sys
    from hophy_store.maps import load_map
    from hophy_store.construct import build_hierarchy
    from hophy_store.hierarchy import BuildParams
    from hophy_store.store import create_store
    from hophy_store.agentspec import AgentSpec
    from hophy_store.errors import StoreError
    t = load_map("gardiner")
    h = build_hierarchy(t, BuildParams.from_preset("wharton"))
    if sys.argv[2] == "rlimit":
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails (EFBIG)
        resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 20, 1 << 20))
    try:
        create_store(sys.argv[1], t, h, [AgentSpec("jackal")], map_name="g")
    except StoreError as exc:
        print("StoreError:", exc)
        sys.exit(3)
    print("written")
""")


@pytest.mark.parametrize("how", ["tmpfs", "rlimit"])
def test_full_disk_store_write_fails_cleanly_and_leaves_nothing(tmp_path, how):
    """A 2 MB tmpfs (the store needs ~10 MB), or a 1 MB RLIMIT_FSIZE: a clear StoreError and
    no file at the target nor a temporary one beside it."""
    folder = tmp_path / "small"
    folder.mkdir()
    if how == "tmpfs" and not _mount("-t", "tmpfs", "-o", "size=2m", "tmpfs", str(folder)):
        pytest.skip("cannot mount a tmpfs here (needs root and CAP_SYS_ADMIN)")
    try:
        r = subprocess.run([sys.executable, "-c", _FULL_DISK_BUILD, str(folder / "g.duckdb"),
                            how], cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert r.returncode == 3, (r.stdout, r.stderr)
        assert "could not write store" in r.stdout
        assert "disk space" in r.stdout or "No space" in r.stdout or "too large" in r.stdout, r.stdout
        assert list(folder.iterdir()) == []
    finally:
        if how == "tmpfs":
            _umount(folder)


def test_update_on_a_full_disk_rolls_back_and_the_store_stays_whole(tmp_path, catalog_store):
    """The WAL write of an update fails (RLIMIT_FSIZE): the update raises, nothing commits,
    and the file reopens at the old seq with the old state."""
    store = tmp_path / "g.duckdb"
    shutil.copy(catalog_store, store)
    script = textwrap.dedent("""
        import resource, signal, sys
        from hophy_store.store import open_store
        from hophy_store.updates import Rain, Updater
        with open_store(sys.argv[1], write=True) as s:
            up = Updater(s)
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))
            try:
                up.apply(Rain("medium"))
            except Exception as exc:
                print("refused:", type(exc).__name__, exc)
                sys.exit(3)
        print("applied")
    """)
    r = subprocess.run([sys.executable, "-c", script, str(store)], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 3, (r.stdout, r.stderr)
    from hophy_store.store import open_store

    with open_store(store) as s:
        assert s.seq() == 0
        ff = s.sql("SELECT min(friction_factor) AS a, max(friction_factor) AS b FROM gsnodes")
        assert ff.to_pylist() == [{"a": 1.0, "b": 1.0}]
        assert s.sql("SELECT count(*) AS n FROM change_nodes").to_pylist() == [{"n": 0}]


# -- queries -------------------------------------------------------------------------------------

def _store_poly(grid, r0: float, c0: float, r1: float, c1: float):
    """A shapely box in the store CRS over cell rows [r0, r1) and cols [c0, c1)."""
    from shapely.geometry import box

    a, _, x0, _, e, y0 = grid.transform
    return box(x0 + c0 * a, y0 + r1 * e, x0 + c1 * a, y0 + r0 * e)


@pytest.fixture(scope="module")
def ringed(tmp_path_factory, catalog_store, model):
    """A store with a closed blocked ring around a goal, and the planner at that state."""
    from hophy_store.store import open_store
    from hophy_store.updates import Area, Block, Updater
    from planner import Planner

    store = tmp_path_factory.mktemp("ring") / "g.duckdb"
    shutil.copy(catalog_store, store)
    free = Planner(str(store), model, "jackal", landmarks=None)
    ok = free.inputs.valid & np.isin(free.inputs.landcover, free.agent.allowed_codes)
    # a goal whose 21x21 neighbourhood is all enterable, so the inside of the ring is open
    from scipy.ndimage import minimum_filter

    inner = minimum_filter(ok.astype(np.uint8), size=21) == 1
    inner[:60] = inner[-60:] = False
    inner[:, :60] = inner[:, -60:] = False
    goal = tuple(int(v) for v in np.argwhere(inner)[len(np.argwhere(inner)) // 2])
    start = (20, 20) if ok[20, 20] else tuple(int(v) for v in np.argwhere(ok)[0])
    before = free.query(start, goal)
    assert before.status == "EXACT"
    gr, gc = goal
    outer = _store_poly(free.grid, gr - 25, gc - 25, gr + 26, gc + 26)
    hole = _store_poly(free.grid, gr - 18, gc - 18, gr + 19, gc + 19)
    with open_store(store, write=True) as s:
        Updater(s).apply(Block(Area(outer.difference(hole))))
    p = Planner(str(store), model, "jackal", landmarks=None)
    assert p.inputs.blocked.sum() > 1000
    return store, p, start, goal


def test_unreachable_goal_inside_a_blocked_ring_is_no_path(ringed):
    _store, p, start, goal = ringed
    for method in ("hophy", "astar"):
        r = p.query(start, goal, method=method)
        assert r.status == "NO_PATH" and not r.feasible, (method, r.status, r.message)
        assert "no path exists" in r.message
    # inside the ring everything still works: the goal is reachable from next to it
    near = (goal[0] + 5, goal[1] + 5)
    inside = p.query(near, goal)
    assert inside.status == "EXACT" and inside.feasible


def test_endpoints_on_blocked_cells(ringed):
    _store, p, start, goal = ringed
    on_ring = (goal[0] - 22, goal[1])
    assert p.inputs.blocked[on_ring]
    r = p.query(start, on_ring)
    assert r.status == "INVALID_GOAL" and "blocked" in r.message
    r = p.query(on_ring, start)
    assert r.status == "INVALID_START" and "blocked" in r.message


def test_endpoint_in_a_gsnode_made_infeasible_for_the_agent(tmp_path, catalog_store, model):
    """An agent-feasibility update closes the goal's GSNode: the node leaves the abstract
    search but stays an endpoint candidate; the answer equals the full-grid oracle."""
    from hophy_store.store import open_store
    from hophy_store.updates import SetAgentFeasibility, Updater
    from planner import Planner

    store = tmp_path / "g.duckdb"
    shutil.copy(catalog_store, store)
    p0 = Planner(str(store), model, "jackal", landmarks=None)
    start, goal = (40, 40), (300, 330)
    node = int(p0.snapshot.hierarchy.node_of_cell[goal])
    with open_store(store, write=True) as s:
        Updater(s).apply(SetAgentFeasibility("jackal", False, nodes=[node]))
    p = Planner(str(store), model, "jackal", landmarks=None)
    hop, ora = p.query(start, goal), p.query(start, goal, method="astar")
    assert hop.status == ora.status
    if ora.feasible:
        assert hop.cost == pytest.approx(ora.cost, rel=1e-9)


def test_time_limit_returns_timeout_then_the_next_query_is_exact(catalog_store, model):
    from planner import Planner

    p = Planner(str(catalog_store), model, "jackal", landmarks=None)
    ok = np.argwhere(p.inputs.valid & np.isin(p.inputs.landcover, p.agent.allowed_codes))
    s, g = tuple(map(int, ok[0])), tuple(map(int, ok[-1]))
    p.costs.ensure_all()  # the limit should hit the search, not the first cost evaluation
    for method in ("astar", "hophy"):
        r = p.query(s, g, method=method, time_limit_s=1e-4)
        assert r.status == "TIMEOUT" and not r.feasible and "time limit" in r.message, method
    full = p.query(s, g, method="astar")
    again = p.query(s, g)
    assert full.status == again.status == "EXACT"
    assert again.cost == pytest.approx(full.cost, rel=1e-9)


@pytest.mark.parametrize("bad", ["a,b", "1,", "", "1,2,3", "nan,1", "inf,2", "1e999,3", "1;2;3",
                                 [1, 2, 3], None, {"x": 1}, (1.5, 2), ("1", object())])
def test_malformed_coordinates_raise_input_error(catalog_store, model, bad):
    from planner import Planner

    p = _planner_cache.get("p") or _planner_cache.setdefault(
        "p", Planner(str(catalog_store), model, "jackal", landmarks=None))
    with pytest.raises(InputError):
        p.query(bad, (10, 10))
    if bad != (1.5, 2):  # fractional coordinates are fine in the map CRS
        with pytest.raises(InputError):
            p.query((10, 10), bad, crs="map")


_planner_cache: dict = {}


def test_malformed_coordinates_in_a_pairs_file_and_lonlat_range(tmp_path, catalog_store):
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("sx,sy,gx,gy\n20,30,380,340\n1,two,3,4\n")
    one_clear_line(cli("query", str(catalog_store), "--pairs", str(pairs)), "pairs.csv:3")
    pairs.write_text("a,b\n1,2\n")
    one_clear_line(cli("query", str(catalog_store), "--pairs", str(pairs)), "sx,sy,gx,gy")
    one_clear_line(cli("query", str(catalog_store), "--start", "200,95", "--goal", "1,1",
                       "--crs", "lonlat"), "not a lon,lat pair")
    one_clear_line(cli("query", str(catalog_store), "--start", "nan,1", "--goal", "1,1"),
                   "non-finite")


# -- security: hostile requests on the bus -------------------------------------------------------

@pytest.fixture(scope="module")
def service(tmp_path_factory, catalog_store):
    from hophy_store.bus_config import BusConfig, free_tcp_endpoint
    from hophy_store.service import StoreService

    path = tmp_path_factory.mktemp("svc") / "gardiner.duckdb"
    shutil.copy(catalog_store, path)
    ep = free_tcp_endpoint()
    with StoreService(path, BusConfig(mode="router", listen=(ep,)), sql_timeout_s=5.0) as svc:
        yield svc, BusConfig(mode="client", connect=(ep,))


def _raw_get(cfg, key: str, payload: bytes, timeout_s: float = 10.0) -> list:
    """Send raw bytes (no HOPHY client checks) and return (ok, bytes) replies."""
    import zenoh

    out = []
    with zenoh.open(cfg.to_zenoh()) as session:
        import time

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not out:
            for reply in session.get(key, payload=payload, timeout=timeout_s):
                if reply.ok is not None:
                    out.append((True, reply.ok.payload.to_bytes()))
                else:
                    out.append((False, reply.err.payload.to_bytes()))
            if not out:
                time.sleep(0.05)
    return out


def test_raw_bytes_and_wrong_frames_on_the_update_and_sql_keys(service):
    from hophy_store.bus import FrameKind, Keys, decode_frame, encode_frame

    svc, cfg = service
    keys = Keys("gardiner")
    seq0 = svc.seq
    good_update = json.dumps({"op": "rain", "level": "light"}).encode()
    hostile = [
        (keys.update, b"DROP TABLE gsnodes"),                                  # not a frame
        (keys.update, encode_frame(FrameKind.SQL_REQUEST, 0, good_update)),    # wrong kind
        (keys.update, encode_frame(FrameKind.UPDATE_REQUEST, 0, good_update)[:-3]),  # truncated
        (keys.update, encode_frame(FrameKind.UPDATE_REQUEST, 0, good_update)[:-1] + b"X"),  # crc
        (keys.update, encode_frame(FrameKind.UPDATE_REQUEST, 0, b"x" * (3 * 1024 * 1024))),
        (keys.sql, encode_frame(FrameKind.UPDATE_REQUEST, 0, b'{"sql": "SELECT 1"}')),
        (keys.sql, encode_frame(FrameKind.SQL_REQUEST, 0, b"x" * (200 * 1024))),
        (keys.changelog, encode_frame(FrameKind.SQL_REQUEST, 0, b"")),
    ]
    for key, payload in hostile:
        replies = _raw_get(cfg, key, payload)
        assert len(replies) == 1 and replies[0][0] is False, (key, payload[:40], replies)
        err = json.loads(decode_frame(replies[0][1], expect=FrameKind.ERROR).payload)
        assert err["error"] in ("FrameError", "InputError"), err
    assert svc.seq == seq0
    # and the service still answers a typed request
    ok = _raw_get(cfg, keys.update, encode_frame(FrameKind.UPDATE_REQUEST, 7, good_update))
    assert ok[0][0] is True
    assert json.loads(decode_frame(ok[0][1], expect=FrameKind.UPDATE_REPLY).payload)["seq"] == seq0 + 1


@pytest.mark.parametrize("query, error", [
    ("SELECT * FROM query('DELETE FROM gsnodes')", "SELECT"),
    ("SELECT * FROM query('INSERT INTO agents SELECT * FROM agents')", "SELECT"),
    ("SELECT * FROM glob('/etc/*')", "disabled by configuration"),
    ("SELECT * FROM read_blob('/etc/passwd')", "disabled by configuration"),
    ("SELECT * FROM duckdb_secrets()", "disabled by configuration"),
    ("SELECT repeat('x', 20000000) AS s FROM range(5)", "over the limit|memory budget"),
    ("SELECT count(*) FROM range(100000000000)", "time limit"),
    ("WITH x AS (SELECT 1) DELETE FROM gsnodes", "only SELECT"),
    ("SET enable_external_access = true", "only SELECT"),
    ("SELECT 1 /* ; */ ; DELETE FROM gsnodes", "one statement"),
])
def test_sql_endpoint_refuses_disguised_writes_file_access_and_resource_bombs(service, query,
                                                                               error):
    from hophy_store.bus import BusClient, RemoteError

    svc, cfg = service
    before = svc.store.counts()
    with BusClient(cfg, "gardiner", timeout_s=30) as c:
        with pytest.raises(RemoteError, match=error):
            c.sql(json.dumps({"sql": query, "timeout_s": 2.0}).encode())
        ok = json.loads(c.sql(json.dumps({"sql": "SELECT count(*) AS n FROM gsnodes"}).encode()))
    assert ok["rows"][0][0] == before["gsnodes"] and svc.store.counts() == before


def test_sql_injection_through_operator_parameters_is_data_not_sql(tmp_path, catalog_store):
    """Names and keys with quotes and semicolons are looked up (and refused) or stored
    verbatim, never pasted into SQL."""
    from hophy_store.store import open_store
    from hophy_store.updates import Rain, Relabel, SetAgentFeasibility, Updater

    store = tmp_path / "g.duckdb"
    shutil.copy(catalog_store, store)
    evil_key = "zone='x'; DROP TABLE gsnodes; --"
    with open_store(store, write=True) as s:
        up = Updater(s)
        counts = s.counts()
        with pytest.raises(NotFoundError, match="not in this store"):
            up.apply(SetAgentFeasibility("jackal'; DELETE FROM agents; --", False, nodes=[1]))
        with pytest.raises(NotFoundError, match="no hyperedge"):
            up.apply(Rain("light", within=("landcover=forest' OR '1'='1",)))
        with pytest.raises(InputError):
            up.apply(Relabel("forest'); DROP TABLE layers; --", nodes=[1]))
        with pytest.raises(InputError):
            up.apply(Rain("light'; --"))
        assert s.counts() == counts and s.seq() == 0
        # a user hyperedge whose key holds SQL is just a string: stored and usable as is
        hid = up.define_hyperedge("region", evil_key, [1, 2, 3])
        cs = up.apply(Rain("medium", within=(evil_key,)))
        assert np.unique(cs.nodes.ids["node_id"]).tolist() == [1, 2, 3]
        got = s.sql("SELECT key FROM hyperedges WHERE hyperedge_id = ?", [hid]).to_pylist()
        assert got == [{"key": evil_key}]
        assert s.counts()["gsnodes"] == counts["gsnodes"]


# -- security: authentication through the real service ------------------------------------------

def _refused(cfg, calls) -> int:
    """A client without valid credentials is either not connected at all (its client-mode
    session fails to open) or finds no service: never an answer.  Returns calls refused."""
    from hophy_store.bus import BusClient, BusError

    client = BusClient(cfg, "gardiner", timeout_s=0.5)
    try:
        client.open()
    except BusError:
        return len(calls)  # not connected at all
    try:
        for call in calls:
            with pytest.raises(BusError):
                call(client)
    finally:
        client.close()
    return len(calls)


def test_service_with_usrpwd_keeps_out_peers_without_credentials(tmp_path, catalog_store, model):
    """`hophy serve --config` with user/password: an agent and a client with credentials work;
    peers with no or wrong credentials receive no change set and cannot update or read."""
    import time

    import zenoh

    from agents.process import AgentProcess
    from hophy_store.bus import Keys
    from hophy_store.bus_config import BusConfig, free_tcp_endpoint, usrpwd_config_json5

    store = tmp_path / "g.duckdb"
    shutil.copy(catalog_store, store)
    users = tmp_path / "users.txt"
    users.write_text("hophy-service:s3rvice\nplanner:pl4nner\n")
    (tmp_path / "svc.json5").write_text(usrpwd_config_json5("hophy-service", "s3rvice", str(users)))
    (tmp_path / "good.json5").write_text(usrpwd_config_json5("planner", "pl4nner"))
    (tmp_path / "wrong.json5").write_text(usrpwd_config_json5("planner", "guess"))
    ep = free_tcp_endpoint()
    serve = subprocess.Popen([sys.executable, "-m", "hophy.cli", "serve", str(store), "--listen",
                              ep, "--config", str(tmp_path / "svc.json5"), "--json"], cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    good = BusConfig(mode="client", connect=(ep,), config_file=str(tmp_path / "good.json5"))
    wrong = BusConfig(mode="client", connect=(ep,), config_file=str(tmp_path / "wrong.json5"),
                      connect_timeout_s=0.5)
    anon = BusConfig(mode="client", connect=(ep,), connect_timeout_s=0.5)
    seen: list[int] = []
    try:
        assert json.loads(serve.stdout.readline())["ready"]
        with AgentProcess(good, "gardiner", "jackal", cost_model=model, start_timeout_s=30) as ag:
            intruders = []
            for cfg in (wrong, anon):
                try:
                    intruders.append(zenoh.open(cfg.to_zenoh()))
                except zenoh.ZError:
                    pass  # refused outright: even better
            subs = [s.declare_subscriber(Keys("gardiner").changes,
                                         lambda smp: seen.append(1)) for s in intruders]
            try:
                calls = [lambda c: c.update(json.dumps({"op": "rain", "level": "medium"}).encode()),
                         lambda c: c.sql(b'{"sql": "SELECT * FROM agents"}'),
                         lambda c: c.snapshot(), lambda c: c.changelog(0)]
                for cfg in (wrong, anon):
                    assert _refused(cfg, calls) == len(calls)
                r = hophy("update", str(store), "rain", "--level", "light", "--connect", ep,
                          "--config", str(tmp_path / "good.json5"), "--json")
                assert r.returncode == 0, r.stderr
                assert json.loads(r.stdout)["seq"] == 1
                assert ag.wait_for_seq(1, 20)
                r = cli("update", str(store), "rain", "--level", "medium", "--connect", ep,
                        "--timeout", "2")
                one_clear_line(r, "credentials")
                time.sleep(0.5)
            finally:
                for sub in subs:
                    sub.undeclare()
                for s in intruders:
                    s.close()
        assert seen == [], "a peer without credentials received change sets"
    finally:
        serve.terminate()
        try:
            serve.wait(timeout=20)
        except subprocess.TimeoutExpired:
            serve.kill()
            serve.wait(timeout=10)
        serve.stdout.close()
        serve.stderr.close()
    from hophy_store.store import open_store

    with open_store(store) as s:
        assert s.seq() == 1  # only the authenticated update
