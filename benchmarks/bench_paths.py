"""Path-planning benchmark: HOPHY against the full-grid pixel A* oracle on the same costs.

For each map: distance-stratified start-goal pairs (seeded, saved), then per pair
- the oracle: plain exact full-grid A* with the octile-style lower bound (as in the paper),
- full-grid A* with the landmark (ALT) bound (exact; a second reference),
- HOPHY (coarse route -> GSNode corridor -> certified raster corridor -> exact pixel A*).
Reports success, delta cost / length against the oracle, query times and speed-up ratios.

    python benchmarks/bench_paths.py --maps gardiner zion --pairs 90 --out results/paths.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _ensure_store(name: str, cache: Path, landmarks: int) -> Path:
    from agents.costmodel import MLPCostModel
    from agents.vehicles import load_catalog
    from hophy_store.pipeline import build
    from planner.landmarks import tables_dir
    from planner.prepare import prepare_landmarks

    path = cache / f"{name}.duckdb"
    if not path.exists():
        print(f"[{name}] building store …", file=sys.stderr, flush=True)
        build(path, map_name=name, agents=list(load_catalog().values()), overwrite=True)
    if landmarks and not (tables_dir(path) / "jackal.json").exists():
        print(f"[{name}] landmark tables …", file=sys.stderr, flush=True)
        t = time.perf_counter()
        prepare_landmarks(str(path), MLPCostModel(), ["jackal"], landmarks, progress=True)
        print(f"[{name}] landmarks in {time.perf_counter() - t:.1f} s", file=sys.stderr)
    return path


def _stats(x: list[float]) -> dict[str, float]:
    a = np.asarray(x, dtype=np.float64)
    if a.size == 0:
        return {}
    return {"mean": float(a.mean()), "std": float(a.std()), "median": float(np.median(a)),
            "p95": float(np.percentile(a, 95)), "max": float(a.max()), "min": float(a.min())}


def run_map(name: str, n_pairs: int, seed: int, cache: Path, agent: str, landmarks: int,
            out_dir: Path) -> dict:
    from agents.costmodel import MLPCostModel
    from planner import Planner
    from planner.pairs import save_pairs, stratified_pairs

    store = _ensure_store(name, cache, landmarks)
    model = MLPCostModel()
    t = time.perf_counter()
    hophy = Planner(store, model, agent)
    init_s = time.perf_counter() - t
    oracle = Planner(store, model, agent, landmarks=None)
    oracle.costs = hophy.costs  # one cost array for both: same directed costs by construction
    ok = hophy.inputs.valid & np.isin(hophy.inputs.landcover, hophy.agent.allowed_codes)
    pairs = stratified_pairs(ok, n_pairs, seed)
    save_pairs(out_dir / f"pairs_{name}.json", pairs, {"map": name, "seed": seed, "agent": agent})
    t = time.perf_counter()
    hophy.costs.ensure_all()
    costs_s = time.perf_counter() - t
    # warm the kernels (compiled from cache) outside the timings
    s0, g0 = tuple(pairs[0, :2]), tuple(pairs[0, 2:])
    hophy.query(s0, g0)
    oracle.query(s0, g0, method="astar")
    rows = []
    for i, (sr, sc, gr, gc) in enumerate(pairs):
        s, g = (int(sr), int(sc)), (int(gr), int(gc))
        # alternate the order: whichever runs second on a pair finds its cells in cache
        if i % 2 == 0:
            o = oracle.query(s, g, method="astar")
            a = hophy.query(s, g, method="astar")
            q = hophy.query(s, g)
        else:
            q = hophy.query(s, g)
            a = hophy.query(s, g, method="astar")
            o = oracle.query(s, g, method="astar")
        rows.append({
            "pair": i, "start": s, "goal": g, "exists": o.feasible,
            "oracle_ms": o.query_ms, "alt_ms": a.query_ms, "hophy_ms": q.query_ms,
            "oracle_cost": o.cost if o.feasible else None,
            "alt_cost": a.cost if a.feasible else None,
            "hophy_cost": q.cost if q.feasible else None,
            "oracle_len": o.length_m, "hophy_len": q.length_m,
            "oracle_exp": o.expansions, "alt_exp": a.expansions, "hophy_exp": q.expansions,
            "hophy_status": q.status, "certified": bool(q.stats.get("certified", False)),
            "corridor_cells": q.stats.get("corridor_cells"),
            "strategy": q.stats.get("strategy"),
        })
        if (i + 1) % 10 == 0:
            print(f"[{name}] {i + 1}/{len(pairs)} pairs", file=sys.stderr, flush=True)
    have = [r for r in rows if r["exists"]]
    ok_rows = [r for r in have if r["hophy_status"] == "EXACT"]
    dcost = [100 * (r["hophy_cost"] - r["oracle_cost"]) / r["oracle_cost"] for r in ok_rows]
    dlen = [100 * (r["hophy_len"] - r["oracle_len"]) / r["oracle_len"]
            for r in ok_rows if r["oracle_len"] > 0]
    om = [r["oracle_ms"] for r in have]
    hm = [r["hophy_ms"] for r in have]
    am = [r["alt_ms"] for r in have]
    speed = [r["oracle_ms"] / max(r["hophy_ms"], 1e-6) for r in have]
    return {
        "map": name, "cells": hophy.grid.n_cells, "pairs": len(rows), "with_path": len(have),
        "agent": agent, "seed": seed, "landmarks": hophy.landmarks.n_landmarks if hophy.landmarks else 0,
        "planner_init_s": init_s, "costs_whole_grid_s": costs_s,
        "success_pct": 100.0 * len(ok_rows) / max(len(have), 1),
        "dcost_pct": _stats(dcost), "dlength_pct": _stats(dlen),
        "oracle_ms": _stats(om), "alt_ms": _stats(am), "hophy_ms": _stats(hm),
        "speedup_median_of_ratios": float(np.median(speed)) if speed else None,
        "speedup_ratio_of_medians": float(np.median(om) / np.median(hm)) if hm else None,
        "certified_in_corridor": int(sum(1 for r in ok_rows if r["certified"] and
                                         (r["corridor_cells"] or 0) < hophy.grid.n_cells)),
        "strategies": {k: int(sum(1 for r in ok_rows if r["strategy"] == k))
                       for k in ("corridor", "grid", "corridor, then grid")},
        "rows": rows,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--maps", nargs="+", default=["gardiner", "zion"])
    ap.add_argument("--pairs", type=int, default=90)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--agent", default="jackal")
    ap.add_argument("--landmarks", type=int, default=32)
    ap.add_argument("--cache", default=str(ROOT / "results" / "stores"),
                    help="folder for the stores built for the benchmark")
    ap.add_argument("--out", default=str(ROOT / "results" / "paths.json"))
    a = ap.parse_args(argv)
    cache = Path(a.cache)
    cache.mkdir(parents=True, exist_ok=True)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    results = [run_map(m, a.pairs, a.seed, cache, a.agent, a.landmarks, out.parent) for m in a.maps]
    hdr = (f"{'map':<10} {'cells':>9} {'pairs':>5} {'succ%':>6} {'dcost% med/mean/max':>22} "
           f"{'oracle ms med':>13} {'ALT ms med':>10} {'HOPHY ms med/p95':>17} {'speedup':>8}")
    print(hdr)
    print("-" * len(hdr))
    for r in results:
        d = r["dcost_pct"]
        print(f"{r['map']:<10} {r['cells']:>9} {r['with_path']:>5} {r['success_pct']:>6.1f} "
              f"{d.get('median', 0):>7.3f}/{d.get('mean', 0):.3f}/{d.get('max', 0):.3f}"
              f"{r['oracle_ms']['median']:>13.1f} {r['alt_ms']['median']:>10.1f} "
              f"{r['hophy_ms']['median']:>8.1f}/{r['hophy_ms']['p95']:<8.1f}"
              f"{r['speedup_median_of_ratios']:>7.1f}x")
    for r in results:
        st = r["strategies"]
        print(f"{r['map']}: {st['corridor']} certified in a corridor, {st['grid']} searched the "
              f"whole grid at once, {st['corridor, then grid']} widened to it; planner start "
              f"{r['planner_init_s']:.2f} s")
    meta = {"date": time.strftime("%Y-%m-%d %H:%M"), "load_avg_1min": os.getloadavg()[0],
            "command": " ".join(sys.argv)}
    out.write_text(json.dumps({"meta": meta, "maps": results}, indent=1, default=float))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
