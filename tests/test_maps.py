"""The shipped maps: table, checksums, and each map loaded against independent references."""

from __future__ import annotations

import hashlib
import re
import time

import numpy as np
import pytest
import rasterio
from rasterio.warp import transform as transform_points
from scipy.ndimage import map_coordinates

from hophy_store.errors import InputError, NotFoundError
from hophy_store.hierarchy import PRESETS
from hophy_store.legends import load_legend
from hophy_store.maps import MapSpec, data_dir, list_maps, load_map, map_spec
from hophy_store.terrain import CLASS_CODE

EXPECTED = {
    "gardiner": "wharton",
    "zion": "humphrey",
    "zion-fine": "rainier",
    "zion-xl": "rainier",
    "rainier": "rainier",
}


@pytest.fixture(scope="module")
def maps_loaded() -> dict:
    """Each small map loaded once, with its load time (s)."""
    out = {}
    for name in ("gardiner", "zion", "rainier"):
        t0 = time.perf_counter()
        out[name] = (load_map(name), time.perf_counter() - t0)
    return out


def nlcd_to_hophy(codes: np.ndarray) -> np.ndarray:
    """An independent NLCD -> HOPHY mapping written out here (not read from the CSV)."""
    groups = {
        "water_snow": (11, 12), "developed": (21, 22, 23, 24), "barren": (31,),
        "forest": (41, 42, 43), "shrub": (51, 52), "herbaceous": (71, 72, 73, 74),
        "cropland": (81, 82), "wetland": (90, 95),
    }
    lut = np.zeros(256, dtype=np.uint8)
    for name, codes_in in groups.items():
        lut[list(codes_in)] = CLASS_CODE[name]
    return lut[codes]


def cell_centres_in(t, crs) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = np.nonzero(t.valid)
    xs, ys = t.grid.cell_to_map(rows, cols)
    lon, lat = transform_points(rasterio.crs.CRS.from_user_input(t.grid.crs), crs, xs, ys)
    return np.asarray(lon), np.asarray(lat)


# --------------------------------------------------------------------------- the table


def test_table_lists_the_shipped_maps():
    specs = {s.name: s for s in list_maps()}
    assert set(specs) == set(EXPECTED)
    for name, preset in EXPECTED.items():
        spec = map_spec(name)
        assert isinstance(spec, MapSpec) and spec.preset == preset and preset in PRESETS
        assert spec.dem_path.is_file() and spec.landcover_path and spec.landcover_path.is_file()
        load_legend(spec.legend)
    assert map_spec("rainier").default_class == "forest"


def test_unknown_map_lists_names():
    with pytest.raises(NotFoundError) as exc:
        map_spec("wharton")
    assert "gardiner" in str(exc.value) and "zion-fine" in str(exc.value)


def test_data_dir_env(tmp_path, monkeypatch):
    monkeypatch.setenv("HOPHY_DATA", str(tmp_path))
    with pytest.raises(InputError, match="HOPHY_DATA"):
        data_dir()
    (tmp_path / "maps.toml").write_text(
        '[maps.flat]\ndescription = "x"\ndem = "d.tif"\npreset = "wharton"\n'
        'default_class = "herbaceous"\n'
    )
    assert data_dir() == tmp_path
    assert map_spec("flat").landcover_path is None
    (tmp_path / "maps.toml").write_text('[maps.bad]\ndescription = "x"\ndem = "d.tif"\npreset = "x"\n')
    with pytest.raises(InputError, match="preset"):
        map_spec("bad")


def test_shipped_files_match_sources_checksums():
    root = data_dir()
    text = (root / "SOURCES.md").read_text()
    rows = re.findall(r"^\| `([^`]+)`[^\n]*?`([0-9a-f]{64})` \|$", text, flags=re.M)
    assert len(rows) >= 13
    for name, digest in rows:
        (path,) = list((root / "raw").glob(f"*/{name}"))
        assert hashlib.sha256(path.read_bytes()).hexdigest() == digest, name


# --------------------------------------------------------------------------- each map


def test_gardiner(maps_loaded):
    t, _ = maps_loaded["gardiner"]
    assert t.grid.crs == "EPSG:32612" and t.grid.cell_size_m == 10.0
    assert t.grid.shape == (367, 397)
    assert 0.97 < t.valid.mean() < 1.0
    # Independent nearest-neighbour sampling of the raw NLCD at every valid cell centre.
    spec = map_spec("gardiner")
    with rasterio.open(spec.landcover_path) as ds:
        codes, inv = ds.read(1), ~ds.transform
    lon, lat = cell_centres_in(t, "EPSG:4269")
    col = np.floor(inv.a * lon + inv.b * lat + inv.c).astype(int)
    row = np.floor(inv.d * lon + inv.e * lat + inv.f).astype(int)
    ref = nlcd_to_hophy(codes[row, col])
    agree = (ref == t.landcover[t.valid]).mean()
    assert agree > 0.995
    counts = np.bincount(t.landcover[t.valid], minlength=9)
    assert counts.argmax() == CLASS_CODE["herbaceous"]
    assert 0.09 < counts[CLASS_CODE["developed"]] / t.valid.sum() < 0.11
    g = t.grade_pct[t.valid]
    assert g.min() >= 0 and 10 < np.median(g) < 25 and np.percentile(g, 99) < 100


def test_zion(maps_loaded):
    t, _ = maps_loaded["zion"]
    assert t.grid.shape == (1359, 1073) and abs(t.grid.cell_size_m - 31.527) < 1e-3
    assert 0.98 < t.valid.mean() < 0.99
    spec = map_spec("zion")
    with rasterio.open(spec.landcover_path) as ds:
        raw = ds.read(1)
    # The NLCD grid is used as is: classes equal the raw file's, cell for cell.
    ref = nlcd_to_hophy(raw)
    np.testing.assert_array_equal(t.landcover[t.valid], ref[t.valid])
    raw_counts = np.bincount(ref[raw != 255], minlength=9)
    got = np.bincount(t.landcover[t.valid], minlength=9)
    assert np.all(got <= raw_counts) and np.all(got >= 0.95 * raw_counts)
    # Elevation against an independent bilinear sample of SRTM at the cell centres.
    with rasterio.open(spec.dem_path) as ds:
        z, inv = ds.read(1).astype(np.float64), ~ds.transform
    lon, lat = cell_centres_in(t, "EPSG:4326")
    c = inv.a * lon + inv.b * lat + inv.c - 0.5
    r = inv.d * lon + inv.e * lat + inv.f - 0.5
    zref = map_coordinates(z, [r, c], order=1, mode="nearest")
    diff = np.abs(t.elevation_m[t.valid] - zref)
    assert np.median(diff) < 0.5 and np.percentile(diff, 99) < 5.0
    g = t.grade_pct[t.valid]
    assert 15 < np.median(g) < 30 and g.max() < 500


def test_rainier(maps_loaded):
    t, _ = maps_loaded["rainier"]
    spec = map_spec("rainier")
    assert t.grid.shape == (824, 884) and t.grid.crs == "EPSG:26911" and t.valid.all()
    with rasterio.open(spec.dem_path) as a, rasterio.open(spec.landcover_path) as b:
        z, mask = a.read(1), b.read(1)
    np.testing.assert_array_equal(t.elevation_m, z)  # the DEM's own grid: no resampling
    assert (t.landcover == CLASS_CODE["water_snow"]).sum() == (mask == 1).sum() == 103_036
    assert (t.landcover == CLASS_CODE["forest"]).sum() == (mask == 0).sum()
    g = t.grade_pct
    assert 30 < np.median(g) < 60 and g.max() < 600
    assert t.source["map"] == "rainier" and t.source["default_class"] == "forest"


def test_small_maps_load_fast(maps_loaded):
    for name, (_, seconds) in maps_loaded.items():
        assert seconds < 10.0, (name, seconds)


def test_zion_fine_matches_zion(maps_loaded):
    t0 = time.perf_counter()
    fine = load_map("zion-fine")
    seconds = time.perf_counter() - t0
    coarse, _ = maps_loaded["zion"]
    assert fine.grid.cell_size_m == 13.0 and fine.grid.crs == coarse.grid.crs
    assert abs(fine.grid.height - 3297) <= 1 and abs(fine.grid.width - 2603) <= 1
    assert 8_400_000 < fine.grid.n_cells < 8_700_000
    assert 0.98 < fine.valid.mean() < 0.99
    a = np.bincount(fine.landcover[fine.valid], minlength=9) / fine.valid.sum()
    b = np.bincount(coarse.landcover[coarse.valid], minlength=9) / coarse.valid.sum()
    np.testing.assert_allclose(a, b, atol=0.005)
    assert seconds < 15.0, seconds
