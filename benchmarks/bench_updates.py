"""Update benchmark: store-side update time (support SQL + state + change rows + commit).

    python benchmarks/bench_updates.py --out updates.json [--scale 0.25] [--store-dir DIR]

1. Light rain on ``gardiner`` (whole map, and a quarter of it): the goal is <= 15 ms.
2. Update time vs affected set size 16 … 4096 GSNodes on ``zion`` (wharton preset, ~63 k
   GSNodes): support = a region hyperedge ∩ a land-cover hyperedge ∩ an agent hyperedge, for a
   cost (Rain), a feasibility (SetAgentFeasibility) and a relabel (Relabel) operator; log-log
   slope and R² of time vs size.
3. Ablation: indexed dispatch (SQL over memberships / indexed columns) vs a full scan of every
   GSNode with the same mutations (cost and feasibility operators).

Informational (not gated).  Each timing is the median over ``--repeat`` applications after one
warm-up (the rain figures over ``--rain-repeat``, 15 by default, against a busy machine's
noise); every forward update is undone (by the opposite level, bit or an Inverse) so each
application changes exactly the support.  ``--scale`` shrinks repetitions and the largest size.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hophy_store.agentspec import AgentSpec
from hophy_store.store import open_store
from hophy_store.terrain import CLASS_CODE
from hophy_store.updates import (Clear, Inverse, Rain, Relabel, SetAgentFeasibility, Updater)

AGENTS = (
    AgentSpec("jackal", max_grade_pct=35.0, target_speed_mps=1.0),
    AgentSpec("husky", vehicle_class="tracked", max_grade_pct=45.0, target_speed_mps=1.5),
)


def build_store(name: str, preset: str, folder: Path) -> Path:
    """Build (once, cached in ``folder``) a store for a shipped map."""
    path = folder / f"{name}-{preset}.duckdb"
    if not path.exists():
        from hophy_store.construct import build_hierarchy
        from hophy_store.hierarchy import BuildParams
        from hophy_store.maps import load_map
        from hophy_store.store import create_store

        terrain = load_map(name)
        h = build_hierarchy(terrain, BuildParams.from_preset(preset))
        create_store(path, terrain, h, AGENTS, map_name=name)
    return path


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return 1000.0 * (time.perf_counter() - t0)


def bench_rain(path: Path, repeat: int) -> list[dict]:
    from shapely.geometry import box

    out = []
    with open_store(path, write=True) as s:
        up = Updater(s)
        x0, y0, x1, y1 = s.grid.bounds()
        quarter = box(x0, y0, (x0 + x1) / 2, (y0 + y1) / 2)
        for label, area in (("whole map", None), ("quarter", quarter)):
            op = Rain("light", area)
            up.apply(op)
            up.apply(Clear("rain"))  # warm-up, creates the weather hyperedge
            ms, inner, nodes = [], [], 0
            for _ in range(repeat):
                t0 = time.perf_counter()
                cs = up.apply(op)
                ms.append(1000.0 * (time.perf_counter() - t0))
                inner.append(cs.elapsed_ms)
                nodes = len(np.unique(cs.nodes.ids["node_id"]))
                up.apply(Clear("rain"))
            out.append({"map": s.map_name, "area": label, "nodes": nodes,
                        "rows": len(cs.nodes), "update_ms": statistics.median(ms),
                        "before_commit_ms": statistics.median(inner), "goal_ms": 15.0})
    return out


def sweep_sizes(max_size: int) -> list[int]:
    sizes = [16]
    while sizes[-1] * 2 <= max_size:
        sizes.append(sizes[-1] * 2)
    return sizes


def pick_class(s) -> tuple[str, np.ndarray, np.ndarray]:
    """The land-cover class with the most jackal-feasible nodes; (name, in-class, out-of-class)."""
    rows = s.con.execute("SELECT node_id, landcover, agent_mask FROM gsnodes ORDER BY node_id"
                         ).fetchnumpy()
    bit = s.agent_bit("jackal")
    ok = ((np.asarray(rows["agent_mask"]).astype(np.uint64) >> np.uint64(bit)) & np.uint64(1)) == 1
    lc = np.asarray(rows["landcover"])
    counts = {name: int(((lc == code) & ok).sum()) for name, code in CLASS_CODE.items()}
    best = max(counts, key=counts.get)
    ids = np.asarray(rows["node_id"])
    return best, ids[(lc == CLASS_CODE[best]) & ok], ids[lc != CLASS_CODE[best]]


def bench_sweep(path: Path, max_size: int, repeat: int, dispatch: str, ops: tuple[str, ...],
                regions: dict[int, str] | None = None) -> tuple[list[dict], dict[int, str], str]:
    rng = np.random.default_rng(7)
    rows = []
    with open_store(path, write=True) as s:
        up = Updater(s, dispatch=dispatch)
        cls, inside, outside = pick_class(s)
        sizes = [n for n in sweep_sizes(max_size) if n <= inside.size]
        if regions is None:
            regions = {}
            for n in sizes:
                key = f"region=bench{n}"
                members = np.concatenate([rng.choice(inside, n, replace=False),
                                          rng.choice(outside, min(n, outside.size), replace=False)])
                up.define_hyperedge("region", key, members, {"bench": n})
                regions[n] = key
        other = "barren" if cls != "barren" else "shrub"
        for n in sizes:
            within = (regions[n], f"landcover={cls}", "agent=jackal")
            for kind in ops:
                ms = []
                for i in range(repeat + 1):
                    if kind == "cost":
                        t = timed(lambda: up.apply(Rain("light", within=within)))
                        up.apply(Rain("medium", within=within))
                    elif kind == "feasibility":
                        t = timed(lambda: up.apply(SetAgentFeasibility("husky", False,
                                                                       within=within)))
                        up.apply(SetAgentFeasibility("husky", True, within=within))
                    else:
                        box_: list = []
                        t = timed(lambda: box_.append(up.apply(Relabel(other, within=within))))
                        up.apply(Inverse(box_[0]))
                    if i:
                        ms.append(t)
                rows.append({"kind": kind, "dispatch": dispatch, "size": n,
                             "update_ms": statistics.median(ms)})
        up.apply(Clear())
    return rows, regions, cls


def loglog(rows: list[dict]) -> dict[str, float]:
    x = np.log([r["size"] for r in rows])
    y = np.log([r["update_ms"] for r in rows])
    slope, icept = np.polyfit(x, y, 1)
    pred = slope * x + icept
    ss_res = float(((y - pred) ** 2).sum())
    ss_tot = float(((y - y.mean()) ** 2).sum())
    return {"slope": float(slope), "r2": 1.0 - ss_res / ss_tot if ss_tot else 1.0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, help="write results as JSON here")
    ap.add_argument("--scale", type=float, default=1.0,
                    help="1.0: sizes up to 4096, 7 repeats; smaller for CI")
    ap.add_argument("--store-dir", type=Path, help="cache built stores here (default: a temp dir)")
    ap.add_argument("--sweep-map", default="zion")
    ap.add_argument("--sweep-preset", default="wharton")
    ap.add_argument("--rain-repeat", type=int, default=15,
                    help="applications per rain median (the gated figure; default 15)")
    args = ap.parse_args(argv)
    if not (0.0 < args.scale <= 1.0):
        ap.error("--scale must be in (0, 1]")
    repeat = max(3, round(7 * args.scale))
    max_size = max(64, int(4096 * args.scale))
    tmp = Path(tempfile.mkdtemp(prefix="hophy-bench-"))
    folder = args.store_dir or tmp
    folder.mkdir(parents=True, exist_ok=True)
    try:
        g = build_store("gardiner", "wharton", folder)
        work = tmp / "gardiner-work.duckdb"
        shutil.copy(g, work)
        rain = bench_rain(work, max(args.rain_repeat, repeat))
        print(f"{'map':10} {'area':10} {'nodes':>6} {'rows':>6} {'update ms':>10} "
              f"{'pre-commit':>10} goal")
        for r in rain:
            print(f"{r['map']:10} {r['area']:10} {r['nodes']:6d} {r['rows']:6d} "
                  f"{r['update_ms']:10.1f} {r['before_commit_ms']:10.1f} <= {r['goal_ms']:g}")
        z = build_store(args.sweep_map, args.sweep_preset, folder)
        zw = tmp / "sweep-work.duckdb"
        shutil.copy(z, zw)
        indexed, regions, cls = bench_sweep(zw, max_size, repeat, "indexed",
                                            ("cost", "feasibility", "relabel"))
        scan, _, _ = bench_sweep(zw, max_size, repeat, "scan", ("cost", "feasibility"), regions)
        fits = {k: loglog([r for r in indexed if r["kind"] == k])
                for k in ("cost", "feasibility", "relabel")}
        print(f"\nupdate time vs affected GSNodes on {args.sweep_map} "
              f"(support = region ∩ landcover={cls} ∩ agent=jackal)")
        print(f"{'size':>6} {'cost ms':>9} {'feas ms':>9} {'relabel ms':>10} "
              f"{'scan cost':>10} {'scan feas':>10} {'speedup':>8}")
        by = {(r["kind"], r["dispatch"], r["size"]): r["update_ms"] for r in indexed + scan}
        sizes = sorted({r["size"] for r in indexed})
        for n in sizes:
            c, f, rl = by[("cost", "indexed", n)], by[("feasibility", "indexed", n)], \
                by[("relabel", "indexed", n)]
            sc, sf = by[("cost", "scan", n)], by[("feasibility", "scan", n)]
            print(f"{n:6d} {c:9.1f} {f:9.1f} {rl:10.1f} {sc:10.1f} {sf:10.1f} "
                  f"{(sc + sf) / (c + f):7.2f}x")
        for k, v in fits.items():
            print(f"log-log fit {k:12}: slope {v['slope']:.3f}, R² {v['r2']:.4f}")
        result = {"rain": rain, "sweep": indexed, "ablation_scan": scan, "fits": fits,
                  "sweep_map": args.sweep_map, "sweep_preset": args.sweep_preset,
                  "landcover": cls, "repeat": repeat, "scale": args.scale,
                  "rain_repeat": max(args.rain_repeat, repeat),
                  "machine": {"cpus": os.cpu_count(), "load": os.getloadavg()}}
        if args.out:
            args.out.write_text(json.dumps(result, indent=2))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
