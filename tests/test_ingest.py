"""Ingest: analytic DEMs written to GeoTIFF, legends, and every bad input's error."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import rasterio
import scipy.ndimage as ndi
from affine import Affine

from hophy_store.errors import InputError, NotFoundError, RasterError
from hophy_store.ingest import (
    grade_pct_horn,
    load_terrain,
    roughness_plane_rms,
    utm_epsg,
)
from hophy_store.legends import apply_legend, list_legends, load_legend
from hophy_store.maps import data_dir
from hophy_store.terrain import CLASS_CODE, HOPHY_CLASSES

UTM12 = "EPSG:32612"
X0, Y0 = 320_000.0, 4_130_000.0  # inside UTM 12N (southern Utah)


def from_origin(west: float, north: float, xsize: float, ysize: float) -> Affine:
    """North-up transform (rasterio's helper multiplies Affines and warns on affine 3)."""
    return Affine(xsize, 0.0, west, 0.0, -ysize, north)


def write_tif(path: Path, data: np.ndarray, *, crs=UTM12, transform=None, nodata=None) -> Path:
    """A one-band GeoTIFF; ``crs=None`` writes none."""
    transform = transform or from_origin(X0, Y0, 10.0, 10.0)
    profile = dict(
        driver="GTiff", height=data.shape[0], width=data.shape[1], count=1,
        dtype=data.dtype, transform=transform, nodata=nodata,
    )
    if crs is not None:
        profile["crs"] = crs
    with rasterio.open(path, "w", **profile) as ds:
        ds.write(data, 1)
    return path


def plane(h: int, w: int, cell: float, gx: float, gy: float) -> np.ndarray:
    """z = 1500 + gx * east + gy * north (metres), north-up rows."""
    r, c = np.mgrid[0:h, 0:w].astype(np.float64)
    return (1500.0 + gx * (c * cell) + gy * (-r * cell)).astype(np.float32)


# --------------------------------------------------------------------------- grade / roughness


def test_plane_grade_exact_everywhere_including_borders(tmp_path):
    dem = write_tif(tmp_path / "plane.tif", plane(40, 50, 10.0, 0.12, -0.05))
    t = load_terrain(dem, default_class="herbaceous", grid_from="dem")
    assert t.grid.shape == (40, 50) and t.grid.crs == UTM12 and t.grid.cell_size_m == 10.0
    assert t.valid.all()
    np.testing.assert_allclose(t.grade_pct, 100 * np.hypot(0.12, 0.05), rtol=1e-4)
    assert float(np.nanmax(t.roughness)) < 1e-3
    assert (t.landcover == CLASS_CODE["herbaceous"]).all()
    assert t.source["resampling"] == "elevation: none; land cover: none"


def test_plane_grade_with_nodata_holes(tmp_path):
    z = plane(30, 30, 10.0, 0.2, 0.1)
    z[10:13, 5:9] = -9999.0
    z[0, :] = np.nan  # undeclared NaN is no data too
    dem = write_tif(tmp_path / "holes.tif", z, nodata=-9999.0)
    t = load_terrain(dem, default_class="forest", grid_from="dem")
    assert not t.valid[10:13, 5:9].any() and not t.valid[0].any()
    assert t.valid.sum() == 30 * 30 - 12 - 30
    assert np.isnan(t.grade_pct[~t.valid]).all() and (t.landcover[~t.valid] == 0).all()
    np.testing.assert_allclose(t.grade_pct[t.valid], 100 * np.hypot(0.2, 0.1), rtol=1e-4)
    assert t.source["dem_nonfinite_as_nodata"] == "30"


def test_cone_grade_matches_analytic(tmp_path):
    n, cell, s = 81, 5.0, 0.3
    r, c = np.mgrid[0:n, 0:n].astype(np.float64)
    dist = np.hypot(r - 40, c - 40) * cell
    dem = write_tif(tmp_path / "cone.tif", (2000.0 - s * dist).astype(np.float32),
                    transform=from_origin(X0, Y0, cell, cell))
    t = load_terrain(dem, default_class="barren", grid_from="dem")
    away = dist > 5 * cell
    err = np.abs(t.grade_pct[away] - 100 * s)
    assert err.max() < 0.6 and np.median(err) < 0.1


def test_grade_anisotropic_pixels_and_sobel_reference():
    rng = np.random.default_rng(0)
    z = ndi.gaussian_filter(rng.normal(0, 30, (60, 70)), 3) + 800
    dx, dy = 10.0, 20.0
    g = grade_pct_horn(z, dx, dy)
    # Independent reference in the interior: Horn = Sobel / 8 per axis.
    ref = 100 * np.hypot(ndi.sobel(z, axis=1) / (8 * dx), ndi.sobel(z, axis=0) / (8 * dy))
    np.testing.assert_allclose(g[1:-1, 1:-1], ref[1:-1, 1:-1], rtol=1e-5, atol=1e-5)
    zp = plane(20, 20, 1.0, 0.0, 0.0).astype(np.float64)
    zp += 0.3 * np.arange(20)[None, :] * dx  # rises 0.3 m per metre eastward
    np.testing.assert_allclose(grade_pct_horn(zp, dx, dy), 30.0, rtol=1e-6)


def test_roughness_matches_brute_force_plane_fit():
    rng = np.random.default_rng(1)
    z = rng.normal(1200, 3.0, (25, 25))
    rough = roughness_plane_rms(z)
    yy, xx = np.mgrid[-1:2, -1:2]
    a = np.column_stack([np.ones(9), xx.ravel(), yy.ravel()])
    for r, c in [(1, 1), (5, 7), (12, 12), (23, 20)]:
        win = z[r - 1 : r + 2, c - 1 : c + 2].ravel()
        coef, *_ = np.linalg.lstsq(a, win, rcond=None)
        expect = np.sqrt(np.mean((win - a @ coef) ** 2))
        assert rough[r, c] == pytest.approx(expect, rel=1e-5)


# --------------------------------------------------------------------------- grids and CRS


@pytest.mark.parametrize(
    "lon, lat, epsg",
    [(-113.0, 37.3, 32612), (-121.7, 46.85, 32610), (151.2, -33.9, 32756), (180.0, 0.0, 32660),
     (-180.0, -1.0, 32701), (0.0, 51.5, 32631)],
)
def test_utm_epsg(lon, lat, epsg):
    assert utm_epsg(lon, lat) == epsg


def test_geographic_dem_goes_to_utm_with_given_cell(tmp_path):
    # A lon/lat grid over southern Utah; its centre lies in UTM zone 12.
    z = np.full((120, 150), 1700.0, dtype=np.float32)
    dem = write_tif(tmp_path / "ll.tif", z, crs="EPSG:4326",
                    transform=from_origin(-113.2, 37.3, 0.0003, 0.0003))
    t = load_terrain(dem, default_class="shrub", cell_size_m=25.0)
    assert t.grid.crs == "EPSG:32612" and t.grid.cell_size_m == 25.0
    assert 0.9 < t.valid.mean() <= 1.0
    np.testing.assert_allclose(t.elevation_m[t.valid], 1700.0)
    width_m = 150 * 0.0003 * 111_195 * np.cos(np.radians(37.28))
    # The UTM box of the (slightly rotated) footprint is a little wider than its east-west side.
    assert width_m - 25.0 <= t.grid.width * 25.0 <= 1.05 * width_m


def test_landcover_codes_outside_become_invalid(tmp_path):
    dem = write_tif(tmp_path / "d.tif", plane(40, 40, 10.0, 0.05, 0.0))
    codes = np.full((40, 20), 42, dtype=np.uint8)  # covers the west half only
    lc = write_tif(tmp_path / "lc.tif", codes, nodata=255)
    t = load_terrain(dem, lc, grid_from="dem")
    assert t.valid[:, :20].all() and not t.valid[:, 20:].any()
    assert (t.landcover[:, :20] == CLASS_CODE["forest"]).all()
    assert np.isnan(t.elevation_m[:, 20:]).all()


def test_bbox_cuts_a_shipped_map():
    raw = data_dir() / "raw" / "zion"
    bbox = (-113.10, 37.20, -113.00, 37.30)
    t = load_terrain(raw / "srtm.tif", raw / "nlcd2011.tif", grid_from="landcover",
                     bbox_lonlat=bbox)
    assert 300 < t.grid.height < 400 and 250 < t.grid.width < 330
    assert t.valid.mean() > 0.99


def test_provenance_records_inputs(tmp_path):
    dem = write_tif(tmp_path / "p.tif", plane(20, 20, 10.0, 0.1, 0.1))
    lc = write_tif(tmp_path / "plc.tif", np.full((20, 20), 52, dtype=np.uint8))
    t = load_terrain(dem, lc, legend="nlcd", grid_from="dem")
    s = t.source
    assert s["dem_file"] == "p.tif" and s["landcover_file"] == "plc.tif"
    assert s["dem_sha256"] == hashlib.sha256(dem.read_bytes()).hexdigest()
    assert s["landcover_sha256"] == hashlib.sha256(lc.read_bytes()).hexdigest()
    assert s["legend"] == "nlcd" and s["crs"] == UTM12
    assert "Horn" in s["grade_method"] and "plane" in s["roughness_method"]


# --------------------------------------------------------------------------- legends


def test_builtin_legends_load_and_map_to_hophy_classes():
    assert {"nlcd", "nalcms", "worldcover", "nlcd8", "hophy8", "rgi_glacier"} <= set(list_legends())
    for name in list_legends():
        leg = load_legend(name)
        assert leg.codes.size == len(leg.names) == leg.hophy.size
        assert set(leg.mapping().values()) <= set(HOPHY_CLASSES) | {"none", "default"}
    assert load_legend("nalcms").codes.tolist() == list(range(1, 20))
    hophy8 = load_legend("hophy8")
    assert [hophy8.mapping()[i] for i in range(1, 9)] == list(HOPHY_CLASSES)


def test_nlcd8_and_nlcd_agree_on_zion():
    """The upstream 8-class file and the full NLCD file give the same HOPHY classes."""
    raw = data_dir() / "raw" / "zion"
    with rasterio.open(raw / "nlcd2011.tif") as a, rasterio.open(raw / "nlcd.tif") as b:
        full, gen, nod = a.read(1), b.read(1), a.nodata
    np.testing.assert_array_equal(
        apply_legend(full, "nlcd", nod), apply_legend(gen, "nlcd8", b.nodata)
    )


def test_legend_values_and_default():
    codes = np.array([[10, 20, 30], [80, 95, 0]], dtype=np.uint8)
    out = apply_legend(codes, "worldcover")
    names = [["forest", "shrub", "herbaceous"], ["water_snow", "wetland", None]]
    expect = np.array([[CLASS_CODE.get(n, 0) if n else 0 for n in row] for row in names])
    np.testing.assert_array_equal(out, expect)
    mask = np.array([0, 1, 1, 0], dtype=np.uint8)
    np.testing.assert_array_equal(
        apply_legend(mask, "rgi_glacier", default_class="forest"), [1, 8, 8, 1]
    )
    with pytest.raises(InputError, match="default_class"):
        apply_legend(mask, "rgi_glacier")


def test_unknown_codes_listed_with_counts():
    codes = np.array([11, 11, 13, 13, 13, 99, 255], dtype=np.uint8)
    with pytest.raises(RasterError) as exc:
        apply_legend(codes, "nlcd", 255, source="x.tif")
    msg = str(exc.value)
    assert "x.tif" in msg and "13 (3 px)" in msg and "99 (1 px)" in msg and "11 (" not in msg
    assert "legend CSV" in msg


def test_custom_legend_csv(tmp_path):
    csv = tmp_path / "mine.csv"
    csv.write_text("# my classes\nsource_code,source_name,hophy_class\n"
                   "5,pines,forest\n6,rock,barren\n7,lake,none\n")
    out = apply_legend(np.array([5, 6, 7]), csv)
    assert out.tolist() == [1, 6, 0]
    dem = write_tif(tmp_path / "d.tif", plane(16, 16, 10.0, 0.0, 0.0))
    lc = write_tif(tmp_path / "lc.tif", np.full((16, 16), 6, dtype=np.uint8))
    t = load_terrain(dem, lc, legend=csv, grid_from="dem")
    assert (t.landcover == CLASS_CODE["barren"]).all()
    assert t.source["legend"] == str(csv)


def test_bad_legend_files(tmp_path):
    with pytest.raises(NotFoundError, match="nlcd"):
        load_legend("no_such_legend")
    bad = tmp_path / "bad.csv"
    bad.write_text("source_code,source_name,hophy_class\n1,x,lava\n")
    with pytest.raises(InputError, match="lava"):
        load_legend(bad)
    bad.write_text("code,name\n1,x\n")
    with pytest.raises(InputError, match="header"):
        load_legend(bad)


# --------------------------------------------------------------------------- bad input


@pytest.fixture()
def good_dem(tmp_path) -> Path:
    return write_tif(tmp_path / "good.tif", plane(30, 30, 10.0, 0.1, 0.0))


def test_missing_file(tmp_path, good_dem):
    with pytest.raises(RasterError, match="not found.*nope.tif"):
        load_terrain(tmp_path / "nope.tif", default_class="forest")
    with pytest.raises(RasterError, match="not found"):
        load_terrain(good_dem, tmp_path / "nolc.tif")


def test_not_a_tiff(tmp_path):
    p = tmp_path / "notes.tif"
    p.write_text("this is not a raster\n")
    with pytest.raises(RasterError, match="cannot read DEM .*notes.tif"):
        load_terrain(p, default_class="forest")


def test_truncated_tiff(tmp_path):
    rng = np.random.default_rng(2)
    full = write_tif(tmp_path / "full.tif", rng.normal(1000, 50, (200, 200)).astype(np.float32))
    cut = tmp_path / "cut.tif"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    with pytest.raises(RasterError, match="cut.tif"):
        load_terrain(cut, default_class="forest")


def test_no_crs(tmp_path):
    p = write_tif(tmp_path / "nocrs.tif", plane(20, 20, 10.0, 0.1, 0.0), crs=None)
    with pytest.raises(RasterError, match="no CRS.*gdal_edit"):
        load_terrain(p, default_class="forest")


def test_disjoint_rasters(tmp_path, good_dem):
    far = write_tif(tmp_path / "far.tif", np.full((30, 30), 42, dtype=np.uint8),
                    transform=from_origin(X0 + 50_000, Y0, 10.0, 10.0))
    with pytest.raises(RasterError, match="do not overlap"):
        load_terrain(good_dem, far)


def test_small_overlap(tmp_path, good_dem):
    # 300 m square DEM; land cover shifted 270 m east and 270 m south: 1 % overlap.
    lc = write_tif(tmp_path / "edge.tif", np.full((30, 30), 42, dtype=np.uint8),
                   transform=from_origin(X0 + 270, Y0 - 270, 10.0, 10.0))
    with pytest.raises(RasterError, match=r"overlap on only .*need 25%"):
        load_terrain(good_dem, lc)


def test_all_nodata_dem(tmp_path):
    p = write_tif(tmp_path / "empty.tif", np.full((20, 20), -9999.0, dtype=np.float32),
                  nodata=-9999.0)
    with pytest.raises(RasterError, match="no valid elevation"):
        load_terrain(p, default_class="forest")


def test_all_nonfinite_dem(tmp_path):
    z = np.full((20, 20), np.nan, dtype=np.float32)
    z[::2] = np.inf
    p = write_tif(tmp_path / "nan.tif", z)
    with pytest.raises(RasterError, match="non-finite"):
        load_terrain(p, default_class="forest")


def test_undeclared_nodata_value(tmp_path):
    z = plane(20, 20, 10.0, 0.1, 0.0)
    z[3, 3] = -32768.0
    p = write_tif(tmp_path / "void.tif", z)
    with pytest.raises(RasterError, match="declare it"):
        load_terrain(p, default_class="forest")


def test_all_nodata_landcover(tmp_path, good_dem):
    lc = write_tif(tmp_path / "lc0.tif", np.full((30, 30), 255, dtype=np.uint8), nodata=255)
    with pytest.raises(RasterError, match="all nodata"):
        load_terrain(good_dem, lc, grid_from="dem")


def test_landcover_nodata_where_dem_is(tmp_path):
    z = plane(30, 30, 10.0, 0.1, 0.0)
    z[:, 15:] = -9999.0
    dem = write_tif(tmp_path / "half.tif", z, nodata=-9999.0)
    codes = np.full((30, 30), 255, dtype=np.uint8)
    codes[:, 15:] = 42
    lc = write_tif(tmp_path / "otherhalf.tif", codes, nodata=255)
    with pytest.raises(RasterError, match="no cell .* has both"):
        load_terrain(dem, lc, grid_from="dem")


def test_unknown_codes_in_file(tmp_path, good_dem):
    codes = np.full((30, 30), 42, dtype=np.uint8)
    codes[:3, :3] = 13
    codes[5, 5] = 200
    lc = write_tif(tmp_path / "odd.tif", codes, nodata=255)
    with pytest.raises(RasterError, match=r"odd.tif.*13 \(9 px\), 200 \(1 px\)"):
        load_terrain(good_dem, lc, grid_from="dem")


def test_grid_too_small(tmp_path):
    p = write_tif(tmp_path / "tiny.tif", plane(6, 40, 10.0, 0.1, 0.0))
    with pytest.raises(RasterError, match="too small"):
        load_terrain(p, default_class="forest", grid_from="dem")


def test_bad_parameters(tmp_path, good_dem):
    with pytest.raises(InputError, match="default_class"):
        load_terrain(good_dem)
    with pytest.raises(InputError, match="unknown land-cover class"):
        load_terrain(good_dem, default_class="lava")
    with pytest.raises(InputError, match="not a projected CRS"):
        load_terrain(good_dem, default_class="forest", crs="EPSG:4326")
    with pytest.raises(InputError, match="cell_size_m"):
        load_terrain(good_dem, default_class="forest", cell_size_m=-5.0)
    with pytest.raises(InputError, match="grid_from"):
        load_terrain(good_dem, default_class="forest", grid_from="median")  # type: ignore[arg-type]
    with pytest.raises(RasterError, match="bbox"):
        load_terrain(good_dem, default_class="forest", bbox_lonlat=(10.0, 10.0, 10.1, 10.1))
