"""Hierarchy build benchmark: cells, GSNodes, regions, edges, build time, peak memory per map.

    python benchmarks/bench_build.py --maps gardiner,zion,rainier,zion-fine --out build.json

Maps are the shipped ones (``hophy_store.maps.load_map``).  Each map is built ``--repeat``
times after one warm-up build (numba kernels load from cache or compile) in a fresh
subprocess, so the peak RSS reported is that of one map's load plus its builds; the load alone
is reported too.  Parameters: ``--preset``, or the map's own preset.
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

def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def run_one(name: str, repeat: int, preset: str | None) -> dict:
    """Load one map and build it ``repeat`` times (plus a warm-up); this process's numbers."""
    from hophy_store.construct import build_hierarchy
    from hophy_store.hierarchy import BuildParams
    from hophy_store.maps import load_map

    terrain = load_map(name)
    load_rss = _rss_mb()
    preset = preset or terrain.source.get("preset") or None
    params = (BuildParams.from_preset(preset) if preset
              else BuildParams.for_size(terrain.grid.n_cells))
    build_hierarchy(terrain, params)  # warm-up: numba kernels, caches
    times, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        hier = build_hierarchy(terrain, params)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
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
        # CPU seconds of this process: robust to other load on a shared machine
        "build_cpu_s_median": statistics.median(cpu),
        "load_avg_1min": os.getloadavg()[0],
        "load_rss_mb": load_rss,
        "peak_rss_mb": _rss_mb(),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--maps", default="gardiner,zion,rainier,zion-fine",
                    help="comma-separated map names")
    ap.add_argument("--repeat", type=int, default=3, help="timed builds per map (median)")
    ap.add_argument("--preset", default=None, help="wharton|humphrey|rainier (default: the map's)")
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)  # child-process mode
    args = ap.parse_args(argv)

    if args.one:
        print(json.dumps(run_one(args.one, args.repeat, args.preset)))
        return 0

    rows = []
    for name in [m.strip() for m in args.maps.split(",") if m.strip()]:
        cmd = [sys.executable, __file__, "--one", name, "--repeat", str(args.repeat)]
        cmd += ["--preset", args.preset] if args.preset else []
        res = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if res.returncode != 0:
            print(res.stderr, file=sys.stderr)
            return res.returncode
        rows.append(json.loads(res.stdout.strip().splitlines()[-1]))

    print(f"{'map':<11}{'cells':>10}{'preset':>10}{'GSNodes':>9}{'regions':>9}{'edges':>9}"
          f"{'build s':>9}{'cpu s':>7}{'load MB':>9}{'peak MB':>9}")
    for r in rows:
        print(f"{r['map']:<11}{r['cells']:>10}{r['preset']:>10}{r['gsnodes']:>9}{r['regions']:>9}"
              f"{r['edges']:>9}{r['build_s_median']:>9.2f}{r['build_cpu_s_median']:>7.2f}"
              f"{r['load_rss_mb']:>9.0f}"
              f"{r['peak_rss_mb']:>9.0f}")
    if args.out:
        args.out.write_text(json.dumps({"benchmark": "build", "results": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
