"""Benchmark the exact pixel search kernels on a real DEM (informational).

Grid: the Zion SRTM DEM upsampled with ``cv2.resize`` (bicubic) to ``scale * (2600, 3300)``
cells of 12.5 m, with a directed grade cost (uphill dearer than downhill, steep moves
infeasible; see :func:`grade_costs`).  Measured, medians over ``--repeats``:

- full-grid A*, octile heuristic: corner to corner and ~1000-cell queries;
- ALT with 16 border landmarks: build time and table memory, the same queries;
- corridor-masked queries (radius 192 cells around the optimal route, ``cv2.polylines``);
- ALT with stale tables (built before costs rose 10 % on half the map).

Every answer is checked against the octile answer (same cost to 1e-9).

    python benchmarks/bench_search.py --out bench_search.json            # full size
    python benchmarks/bench_search.py --scale 0.1 --repeats 2 --out ci.json  # CI size
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import rasterio

from hophy_store.grid import DIR_LEN, DIRS
from planner.bidirectional import BidirectionalSearch, bidirectional_astar, cell_major_costs
from planner.kernels.corridor import full_mask, polyline_corridor
from planner.search import Landmarks, astar, dijkstra, valid_cells

DEM = Path(__file__).resolve().parents[1] / "data" / "raw" / "zion" / "srtm.tif"
CELL_M = 12.5
BASE_SHAPE = (2600, 3300)
#: cost per cell of length on flat ground; the heuristic's lower bound
FLAT = 0.35
MAX_GRADE = 0.8


def load_dem(shape: tuple[int, int], path: Path = DEM) -> np.ndarray:
    """The DEM resampled to ``shape`` (float32 metres)."""
    with rasterio.open(path) as ds:
        z = ds.read(1).astype(np.float32)
        nodata = ds.nodata
    if nodata is not None:
        z[z == nodata] = np.nan
    z = np.where(np.isnan(z), np.nanmedian(z), z)
    return cv2.resize(z, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def grade_costs(z: np.ndarray, cell_m: float = CELL_M) -> np.ndarray:
    """Directed costs ``(8, H, W)`` float32 from elevation: per cell of move length
    ``0.35 + 5 * uphill grade + 2.4 * max(0, downhill grade - 0.1) + 0.8 * |grade|``,
    ``+inf`` for grades above 80 % or leaving the map."""
    h, w = z.shape
    out = np.full((8, h, w), np.inf, dtype=np.float32)
    for k, (dr, dc) in enumerate(DIRS):
        rs = slice(max(0, -dr), h - max(0, dr))
        cs = slice(max(0, -dc), w - max(0, dc))
        rt = slice(max(0, dr), h - max(0, -dr))
        ct = slice(max(0, dc), w - max(0, -dc))
        length = DIR_LEN[k]
        s = (z[rt, ct] - z[rs, cs]) / np.float32(length * cell_m)
        per = FLAT + 5.0 * np.maximum(s, 0) + 2.4 * np.maximum(-s - 0.1, 0) + 0.8 * np.abs(s)
        cost = (per * length).astype(np.float32)
        cost[np.abs(s) > MAX_GRADE] = np.inf
        out[k, rs, cs] = cost
    return out


def main_component(costs: np.ndarray, shape: tuple[int, int], valid: np.ndarray) -> np.ndarray:
    """Valid cells that reach, and are reached from, the valid cell nearest the centre."""
    centre = nearest_valid(valid, shape[0] // 2, shape[1] // 2)
    there = np.isfinite(dijkstra(costs, shape, centre))
    back = np.isfinite(dijkstra(costs, shape, centre, reverse=True))
    return valid & there & back


def nearest_valid(valid: np.ndarray, r: int, c: int) -> tuple[int, int]:
    vr, vc = np.nonzero(valid)
    i = int(np.argmin((vr - r) ** 2 + (vc - c) ** 2))
    return int(vr[i]), int(vc[i])


def pick_pairs(valid: np.ndarray, dist_cells: float, n: int, rng: np.random.Generator) -> list:
    h, w = valid.shape
    pairs = []
    while len(pairs) < n:
        r, c = int(rng.integers(0, h)), int(rng.integers(0, w))
        a = rng.uniform(0, 2 * np.pi)
        r2, c2 = int(round(r + dist_cells * np.sin(a))), int(round(c + dist_cells * np.cos(a)))
        if 0 <= r2 < h and 0 <= c2 < w and valid[r, c] and valid[r2, c2]:
            pairs.append(((r, c), (r2, c2)))
    return pairs


_CPU_MS: list[float] = []


def timed(fn, repeats: int):
    """(result of the last run, median wall ms); the median CPU ms goes to ``_CPU_MS``
    (the process's own CPU time: on a shared, loaded machine wall time overstates cost)."""
    times, cpu = [], []
    res = None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        res = fn()
        times.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    _CPU_MS.append(statistics.median(cpu))
    return res, statistics.median(times)


def run(scale: float, repeats: int, n_pairs: int, n_landmarks: int, seed: int) -> dict:
    shape = (max(16, int(BASE_SHAPE[0] * scale)), max(16, int(BASE_SHAPE[1] * scale)))
    t0 = time.perf_counter()
    cell_m = CELL_M * BASE_SHAPE[0] / shape[0]  # same terrain at every scale
    costs = grade_costs(load_dem(shape), cell_m)
    cost_s = time.perf_counter() - t0
    fin = costs[np.isfinite(costs)]
    axial = costs[[0, 2, 4, 6]]
    info = {
        "shape": shape, "cells": shape[0] * shape[1], "cell_m": cell_m,
        "cost_build_s": round(cost_s, 2),
        "median_axial_cost": float(np.median(axial[np.isfinite(axial)])),
        "infeasible_pct": float(100 * (1 - fin.size / costs.size)),
    }
    lb = dict(cell_size_m=cell_m, lower_bound=(0.0, FLAT / cell_m))
    h, w = shape
    valid = main_component(costs, shape, valid_cells(costs, shape))
    corners = [
        (nearest_valid(valid, 0, 0), nearest_valid(valid, h - 1, w - 1)),
        (nearest_valid(valid, 0, w - 1), nearest_valid(valid, h - 1, 0)),
    ]
    rng = np.random.default_rng(seed)
    short = pick_pairs(valid, min(1000.0, 0.35 * min(shape)), n_pairs, rng)
    # warm the kernels (compiled or loaded from cache)
    astar(costs, shape, short[0][0], short[0][1], **lb)
    rows: list[dict] = []

    def bench(name: str, pairs: list, reps: int, exact: dict | None = None, fn=None,
              **kw) -> dict:
        ms, exps, out = [], [], {}
        _CPU_MS.clear()
        for p in pairs:
            if fn is None:
                res, t = timed(lambda p=p: astar(costs_now[0], shape, p[0], p[1], **lb, **kw),
                               reps)
            else:
                res, t = timed(lambda p=p: fn(p), reps)
            assert res.status == "EXACT", (name, p, res.status)
            if exact is not None:
                ref = exact[p]
                assert abs(res.cost - ref) <= 1e-9 * ref, (name, p, res.cost, ref)
            ms.append(t)
            exps.append(res.expansions)
            out[p] = res
        row = {"query": name, "n": len(pairs), "median_ms": statistics.median(ms),
               "median_cpu_ms": statistics.median(_CPU_MS), "max_ms": max(ms),
               "median_expansions": int(statistics.median(exps))}
        rows.append(row)
        print(f"  {name:44s} {row['median_ms']:9.1f} ms  {row['median_cpu_ms']:9.1f} cpu ms  "
              f"{row['median_expansions']:>9d} exp", flush=True)
        return out

    costs_now = [costs]
    print(f"grid {shape} ({info['cells'] / 1e6:.1f} M cells), median axial cost "
          f"{info['median_axial_cost']:.3f}, {info['infeasible_pct']:.1f} % infeasible moves")
    oct_c = bench("octile, corner to corner", corners, repeats)
    oct_s = bench("octile, ~1000-cell", short, repeats)
    exact = {p: r.cost for p, r in {**oct_c, **oct_s}.items()}

    t0, c0 = time.perf_counter(), time.process_time()
    lm = Landmarks.build(costs, shape, n_landmarks, placement="border", threads=2,
                         progress=False)
    alt_build_s = time.perf_counter() - t0
    alt_build_cpu_s = time.process_time() - c0
    print(f"  ALT {n_landmarks} border landmarks: build {alt_build_s:.1f} s, "
          f"({alt_build_cpu_s:.1f} CPU s over 2 threads), {lm.nbytes / 2**20:.0f} MiB tables", flush=True)
    bench(f"ALT-{n_landmarks}, corner to corner", corners, repeats, exact, landmarks=lm)
    bench(f"ALT-{n_landmarks}, ~1000-cell", short, repeats, exact, landmarks=lm)
    out_cm = cell_major_costs(costs, shape)
    both = BidirectionalSearch(h * w)

    def bidir(p):
        return bidirectional_astar(out_cm, shape, p[0], p[1], landmarks=lm, search=both,
                                   **lb)

    bidir(short[0])  # start its worker thread and scan the tables once, outside the timings
    bench(f"bidirectional ALT-{n_landmarks}, corner to corner", corners, repeats, exact, bidir)
    bench(f"bidirectional ALT-{n_landmarks}, ~1000-cell", short, repeats, exact, bidir)
    both.close()

    # corridors: radius 192 around the optimal route of each query
    radius = max(4, int(192 * min(1.0, scale * 2)))
    masks = {}
    mask_ms = []
    _CPU_MS.clear()
    for p, r in {**oct_c, **oct_s}.items():
        (bbox, sub), t = timed(lambda r=r: polyline_corridor(r.cells, radius, shape), repeats)
        mask_ms.append(t)
        masks[p] = full_mask(bbox, sub, shape)
    rows.append({"query": f"corridor mask r={radius} (cv2.polylines)", "n": len(masks),
                 "median_ms": statistics.median(mask_ms), "max_ms": max(mask_ms),
                 "median_cpu_ms": statistics.median(_CPU_MS),
                 "median_expansions": 0})
    print(f"  {'corridor mask r=%d (cv2.polylines)' % radius:44s} "
          f"{statistics.median(mask_ms):9.1f} ms", flush=True)
    corridor_cells = int(statistics.median([m.sum() for m in masks.values()]))
    for name, pairs in (("corner to corner", corners), ("~1000-cell", short)):
        for use_lm in (None, lm):
            tag = f"ALT-{n_landmarks}" if use_lm is not None else "octile"
            ms, exps = [], []
            _CPU_MS.clear()
            for p in pairs:
                res, t = timed(lambda p=p: astar(costs, shape, p[0], p[1], **lb, mask=masks[p],
                                                 landmarks=use_lm), repeats)
                assert res.status == "EXACT" and abs(res.cost - exact[p]) <= 1e-9 * exact[p]
                ms.append(t)
                exps.append(res.expansions)
            row = {"query": f"{tag} in corridor, {name}", "n": len(pairs),
                   "median_ms": statistics.median(ms), "max_ms": max(ms),
                   "median_cpu_ms": statistics.median(_CPU_MS),
                   "median_expansions": int(statistics.median(exps))}
            rows.append(row)
            print(f"  {row['query']:44s} {row['median_ms']:9.1f} ms  {row['median_cpu_ms']:9.1f} cpu ms  "
                  f"{row['median_expansions']:>9d} exp", flush=True)

    # stale tables: costs rise 10 % on the western half; tables stay admissible
    raised = costs.copy()
    raised[:, :, : w // 2] *= np.float32(1.1)
    costs_now[0] = raised
    stale_exact = {}
    for p in corners + short:
        stale_exact[p] = astar(raised, shape, p[0], p[1], **lb).cost
    bench(f"ALT-{n_landmarks} stale (+10 % west), corner", corners, repeats, stale_exact, landmarks=lm)
    bench(f"ALT-{n_landmarks} stale (+10 % west), ~1000", short, repeats, stale_exact, landmarks=lm)

    return {
        "benchmark": "search", "python": sys.version.split()[0], "machine": platform.machine(),
        "scale": scale, "repeats": repeats, "seed": seed, "grid": info,
        "load_average_at_end": list(os.getloadavg()),
        "alt": {"landmarks": n_landmarks, "build_s": round(alt_build_s, 2),
                "build_cpu_s": round(alt_build_cpu_s, 2),
                "tables_mib": round(lm.nbytes / 2**20, 1)},
        "corridor": {"radius_cells": radius, "median_cells": corridor_cells},
        "rows": rows,
    }


def print_table(result: dict) -> None:
    print()
    print(f"{'query':48s} {'n':>3s} {'median ms':>10s} {'cpu ms':>9s} {'max ms':>9s} {'expansions':>11s}")
    for r in result["rows"]:
        print(f"{r['query']:48s} {r['n']:3d} {r['median_ms']:10.1f} {r['median_cpu_ms']:9.1f} "
              f"{r['max_ms']:9.1f} {r['median_expansions']:11d}")
    a = result["alt"]
    print(f"ALT build: {a['landmarks']} landmarks, {a['build_s']} s ({a['build_cpu_s']} CPU s), "
          f"{a['tables_mib']} MiB; load average {result['load_average_at_end']}; "
          f"corridor median {result['corridor']['median_cells']} cells")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scale", type=float, default=1.0, help="grid size factor (1.0 = 2600 x 3300)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--pairs", type=int, default=10, help="number of ~1000-cell queries")
    ap.add_argument("--landmarks", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    args = ap.parse_args(argv)
    result = run(args.scale, args.repeats, args.pairs, args.landmarks, args.seed)
    print_table(result)
    if args.out is not None:
        args.out.write_text(json.dumps(result, indent=2))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
