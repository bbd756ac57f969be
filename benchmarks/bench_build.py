"""Hierarchy build benchmark: cells, GSNodes, regions, edges, build time, peak memory per map.

    python benchmarks/bench_build.py --maps zion,zion-fine --repeat 3 --out build.json

Each map is built ``--repeat`` times (after one warm-up build that also compiles the numba
kernels) in a fresh subprocess, so the reported peak RSS is that of one map's load + builds.
Maps come from ``hophy_store.maps.load_map`` when that module exists; otherwise from the raw
rasters in ``--raw`` (zion: NLCD 8-class + SRTM resampled onto the NLCD grid; ``zion-fine``:
the same at 2.45x finer cells, ~8.7 M cells).  Parameters: ``--preset`` or the paper's preset
by map size.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

DEFAULT_RAW = Path(os.environ.get("HOPHY_RAW_DATA", "/work/shared/data/raw"))

#: Fallback maps: (nlcd8 path, dem path, cell refinement factor over the NLCD grid).
_FALLBACK = {
    "zion": ("zion/nlcd.tif", "zion/srtm.tif", 1.0),
    "zion-fine": ("zion/nlcd.tif", "zion/srtm.tif", 2.45),
}
#: spDataLarge's 8-class NLCD (1 water, 2 developed, 3 barren, 4 forest, 5 shrub,
#: 6 herbaceous, 7 cultivated, 8 wetlands) -> HOPHY class codes.
_NLCD8_TO_HOPHY = np.array([0, 8, 7, 6, 1, 2, 3, 5, 4] + [0] * 247, dtype=np.uint8)


def load_terrain(name: str, raw: Path):
    """The map ``name`` as a Terrain (``load_map`` if available, else the raw fallback)."""
    try:
        from hophy_store.maps import load_map  # type: ignore[import-not-found]
    except ImportError:
        load_map = None
    if load_map is not None:
        return load_map(name)
    if name not in _FALLBACK:
        raise SystemExit(f"map {name!r} needs hophy_store.maps; fallback maps: {sorted(_FALLBACK)}")
    lc_rel, dem_rel, factor = _FALLBACK[name]
    return terrain_from_rasters(raw / lc_rel, raw / dem_rel, factor)


def terrain_from_rasters(lc_path: Path, dem_path: Path, factor: float = 1.0):
    """A crude Terrain on the land-cover grid (cells ``factor`` times finer): land cover by
    nearest neighbour, elevation bilinear, grade from central differences."""
    import rasterio
    from affine import Affine
    from rasterio.warp import Resampling, reproject

    from hophy_store.grid import Grid
    from hophy_store.terrain import Terrain

    with rasterio.open(lc_path) as src:
        lc_src = src.read(1)
        tr = src.transform
        crs = src.crs
        h = int(round(src.height * factor))
        w = int(round(src.width * factor))
        dst_tr = tr * Affine.scale(src.width / w, src.height / h)
        lc = np.zeros((h, w), dtype=np.uint8)
        reproject(lc_src, lc, src_transform=tr, src_crs=crs, src_nodata=src.nodata,
                  dst_transform=dst_tr, dst_crs=crs, dst_nodata=0,
                  resampling=Resampling.nearest)
    with rasterio.open(dem_path) as src:
        dem = np.full((h, w), np.nan, dtype=np.float32)
        reproject(src.read(1).astype(np.float32), dem, src_transform=src.transform,
                  src_crs=src.crs, src_nodata=src.nodata, dst_transform=dst_tr, dst_crs=crs,
                  dst_nodata=np.nan, resampling=Resampling.bilinear)
    cell = float(abs(dst_tr.a))
    landcover = _NLCD8_TO_HOPHY[lc]
    gy, gx = np.gradient(dem.astype(np.float64), cell)
    grade = (100.0 * np.hypot(gx, gy)).astype(np.float32)
    valid = (landcover > 0) & np.isfinite(dem) & np.isfinite(grade)
    dem[~valid] = np.nan
    grade[~valid] = np.nan
    rough = np.where(valid, 0.0, np.nan).astype(np.float32)
    landcover[~valid] = 0
    grid = Grid(h, w, tuple(dst_tr)[:6], crs.to_string(), cell)
    return Terrain(grid, dem, landcover, grade, rough, valid,
                   {"landcover": str(lc_path), "dem": str(dem_path)})


def run_one(name: str, raw: Path, repeat: int, preset: str | None) -> dict:
    """Load one map and build it ``repeat`` times (plus a warm-up); this process's numbers."""
    from hophy_store.build import build_hierarchy
    from hophy_store.hierarchy import BuildParams

    terrain = load_terrain(name, raw)
    params = (BuildParams.from_preset(preset) if preset
              else BuildParams.for_size(terrain.grid.n_cells))
    build_hierarchy(terrain, params)  # warm-up: numba kernels, caches
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        hier = build_hierarchy(terrain, params)
        times.append(time.perf_counter() - t0)
    s = hier.summary()
    return {
        "map": name,
        "cells": int(terrain.grid.n_cells),
        "valid_cells": int(terrain.valid.sum()),
        "preset": params.preset,
        "params": [params.a_fine, params.alpha_f, params.alpha_c, params.a_min],
        "gsnodes": s["gsnodes"],
        "regions": s["coarse_regions"],
        "edges": s["gsnode_edges"],
        "coarse_edges": s["coarse_edges"],
        "build_s_median": statistics.median(times),
        "build_s": times,
        # ru_maxrss is in KiB on Linux
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--maps", default="zion,zion-fine", help="comma-separated map names")
    ap.add_argument("--repeat", type=int, default=3, help="timed builds per map (median)")
    ap.add_argument("--preset", default=None, help="wharton|humphrey|rainier (default: by size)")
    ap.add_argument("--raw", type=Path, default=DEFAULT_RAW, help="raw raster folder")
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)  # child-process mode
    args = ap.parse_args(argv)

    if args.one:
        print(json.dumps(run_one(args.one, args.raw, args.repeat, args.preset)))
        return 0

    rows = []
    for name in [m.strip() for m in args.maps.split(",") if m.strip()]:
        cmd = [sys.executable, __file__, "--one", name, "--repeat", str(args.repeat),
               "--raw", str(args.raw)] + (["--preset", args.preset] if args.preset else [])
        res = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if res.returncode != 0:
            print(res.stderr, file=sys.stderr)
            return res.returncode
        rows.append(json.loads(res.stdout.strip().splitlines()[-1]))

    hdr = f"{'map':<11}{'cells':>11}{'preset':>10}{'GSNodes':>9}{'regions':>9}{'edges':>9}" \
          f"{'build s':>9}{'peak MB':>9}"
    print(hdr)
    for r in rows:
        print(f"{r['map']:<11}{r['cells']:>11}{r['preset']:>10}{r['gsnodes']:>9}{r['regions']:>9}"
              f"{r['edges']:>9}{r['build_s_median']:>9.2f}{r['peak_rss_mb']:>9.0f}")
    if args.out:
        args.out.write_text(json.dumps({"benchmark": "build", "results": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
