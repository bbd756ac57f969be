"""Landmark placements compared on the same map, costs and pairs: cells expanded and time.

For each ``--placements`` (``border``: :func:`planner.search.border_landmark_cells`,
``mixed``: :func:`planner.search.landmark_cells`), ``--landmarks`` tables are built on the
agent's dry costs of the store; then each seeded pair set (``--seeds``, ``--pairs`` stratified
pairs each, in the largest strongly connected component as ``bench_contexts.py`` draws them)
is searched with the bidirectional search, every placement's tables on every pair in turn,
the order alternating per pair so that drifting load hits each alike.  Reported per set and
placement: cells expanded in all and at the 95th percentile, median and p95 ms, and the ratio
to the first placement.  Every answer is checked against the others' (the same cost), and the
pairs of the first set against the plain octile full-grid A* oracle.

The store is built (``hophy build --landmarks 0``, :func:`bench_contexts.ensure_store`) when
missing.

    python benchmarks/bench_placement.py --map zion-fine --store-dir <dir> --out results/placement.json
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import sys
import time
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))


def run(store: Path, agent: str, placements: list[str], n: int, seeds: list[int],
        n_pairs: int) -> dict:
    from agents.costmodel import MLPCostModel
    from bench_contexts import _same_cost, pairs_in_largest_scc
    from harness import stats
    from planner import Planner
    from planner.bidirectional import BidirectionalSearch, bidirectional_astar
    from planner.search import Landmarks, incoming_layout, place_landmarks

    model = MLPCostModel()
    planner = Planner(str(store), model, agent, landmarks=None)
    shape = planner.grid.shape
    out_cm = planner.costs.search_costs()
    layouts = (out_cm, incoming_layout(out_cm, shape))
    tables: dict[str, Landmarks] = {}
    build_s: dict[str, float] = {}
    for name in placements:
        t = time.perf_counter()
        cells = place_landmarks(layouts, shape, n, name)
        tables[name] = Landmarks.from_layouts(layouts, shape, cells=cells, threads=2,
                                              progress=False)
        build_s[name] = round(time.perf_counter() - t, 2)
        print(f"  {name}: {n} tables in {build_s[name]} s", file=sys.stderr, flush=True)
    ws = BidirectionalSearch(shape[0] * shape[1], planner.config.active_landmarks)
    kw = {"cell_size_m": planner.grid.cell_size_m, "lower_bound": planner.lower_bound,
          "search": ws}
    sets = []
    exact = True
    for si, seed in enumerate(seeds):
        pairs, _, _ = pairs_in_largest_scc(planner, n_pairs, seed)
        rows: dict[str, dict[str, list[float]]] = {p: {"exp": [], "ms": [], "cost": []}
                                                   for p in placements}
        for i, (a, b, c, d) in enumerate(pairs):
            s, g = (int(a), int(b)), (int(c), int(d))
            order = placements if i % 2 == 0 else placements[::-1]
            for name in order:
                r = bidirectional_astar(out_cm, shape, s, g, landmarks=tables[name], **kw)
                rows[name]["exp"].append(r.expansions)
                rows[name]["ms"].append(r.ms)
                rows[name]["cost"].append(r.cost)
            costs = [rows[p]["cost"][-1] for p in placements]
            if not all(_same_cost(x, costs[0]) for x in costs):
                exact = False
            if si == 0:
                o = planner.query(s, g, method="astar", heuristic="octile")
                if not _same_cost(o.cost, costs[0]):
                    exact = False
        per = {}
        for name in placements:
            x = rows[name]
            ms = stats(x["ms"])
            per[name] = {"expansions": int(sum(x["exp"])),
                         "p95_expansions": stats(x["exp"])["p95"],
                         "median_ms": ms["median"], "p95_ms": ms["p95"], "max_ms": ms["max"]}
        ref = per[placements[0]]
        for name in placements:
            per[name]["expansions_ratio"] = per[name]["expansions"] / max(ref["expansions"], 1)
            per[name]["p95_expansions_ratio"] = (per[name]["p95_expansions"]
                                                 / max(ref["p95_expansions"], 1))
        sets.append({"seed": seed, "placements": per})
        print(f"  seed {seed}: " + " | ".join(
            f"{p} {per[p]['expansions'] / 1e6:.2f} M ({per[p]['expansions_ratio']:.2f}), "
            f"p95 {per[p]['p95_expansions'] / 1e3:.0f} k, {per[p]['median_ms']:.1f} / "
            f"{per[p]['p95_ms']:.1f} ms" for p in placements), file=sys.stderr, flush=True)
    ws.close()
    planner.close()
    return {"store": str(store), "agent": agent, "landmarks": n, "placements": placements,
            "pairs": n_pairs, "build_s": build_s, "sets": sets, "exact": exact}


def print_table(res: dict) -> None:
    ps = res["placements"]
    head = " | ".join(f"{p}: cells (ratio), p95 cells, median / p95 ms" for p in ps)
    print(f"| seed | {head} |")
    print("|---|" + "---|" * len(ps))
    for s in res["sets"]:
        cells = []
        for p in ps:
            x = s["placements"][p]
            cells.append(f"{x['expansions'] / 1e6:.2f} M ({x['expansions_ratio']:.2f}), "
                         f"{x['p95_expansions'] / 1e3:.0f} k, "
                         f"{x['median_ms']:.1f} / {x['p95_ms']:.1f}")
        print(f"| {s['seed']} | " + " | ".join(cells) + " |")
    print(f"exact: {res['exact']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", default="zion-fine", help="shipped map (default: zion-fine)")
    ap.add_argument("--agent", default="jackal", help="agent type (default: jackal)")
    ap.add_argument("--landmarks", type=int, default=32, help="tables per placement (default: 32)")
    ap.add_argument("--placements", default="mixed,border",
                    help="comma-separated placements, the first the reference (default: mixed,border)")
    ap.add_argument("--seeds", default="0,1,2,3,4,5,6", help="pair-set seeds (default: 0..6)")
    ap.add_argument("--pairs", type=int, default=21, help="pairs per set (default: 21)")
    ap.add_argument("--store-dir", default=str(ROOT / "results" / "stores"),
                    help="where the map's store is, or is built")
    ap.add_argument("--out", default=str(ROOT / "results" / "placement.json"),
                    help="JSON output (default: results/placement.json)")
    a = ap.parse_args(argv)
    placements = [p.strip() for p in a.placements.split(",") if p.strip()]
    bad = [p for p in placements if p not in ("border", "mixed")]
    if bad or not placements:
        ap.error(f"placements must be 'border' or 'mixed', got {a.placements!r}")
    try:
        seeds = [int(x) for x in a.seeds.split(",")]
    except ValueError:
        ap.error(f"seeds must be comma-separated integers, got {a.seeds!r}")
    from bench_contexts import ensure_store

    store = ensure_store(a.map, Path(a.store_dir), 0)
    res = run(store, a.agent, placements, a.landmarks, seeds, a.pairs)
    res["meta"] = {"date": _dt.datetime.now().strftime("%Y-%m-%d %H:%M"),
                   "load_avg_1min": os.getloadavg()[0], "command": " ".join(sys.argv),
                   "map": a.map}
    print_table(res)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    print(f"wrote {out}")
    return 0 if res["exact"] else 1


if __name__ == "__main__":
    sys.exit(main())
