"""The parts of a warm whole-grid query, each measured in one process on the same pairs.

    python benchmarks/bench_query_parts.py --store results/stores/zion-fine.duckdb
        [--seeds 0,1,2] [--pairs 21] [--reps 3] [--out results/query-parts.json]

A planner on the store (its tables and cost bank, as an agent holds them) answers the seeded
pairs of ``bench_contexts.pairs_in_largest_scc`` (a third each short, medium, long) once to
warm up, then ``--reps`` more times; each figure alternates its two sides pair by pair, so
that drifting load on a shared machine hits both alike:

- **workspace pages**: the bidirectional search with its labels and parents on transparent
  huge pages (the default, ``BidirectionalSearch(huge_pages=True)``) against 4 kB pages;
  median and p95 ms of each, and the median of the per-pair time ratios;
- **query against kernel**: ``Planner.query`` (endpoint checks, the search, the path's
  figures) against ``bidirectional_astar`` alone on the planner's costs and tables; the
  median per-pair overhead in ms, and ``Planner.path_figures`` alone on the answers' paths.

Every pair's cost is checked to be the same on both sides.  The best case (every tile ready,
the pairs seen), not the moments after a start or a change (``bench_contexts.py``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def run(store: str, agent: str, seeds: list[int], n_pairs: int, reps: int) -> dict:
    from agents.costmodel import MLPCostModel
    from bench_contexts import pairs_in_largest_scc
    from harness import alternating, stats
    from planner import Planner
    from planner.bidirectional import BidirectionalSearch, bidirectional_astar

    planner = Planner(store, MLPCostModel(), agent)
    if planner.landmarks is None:
        raise SystemExit(f"{store} has no landmark tables for {agent}: run `hophy prepare`")
    shape = planner.grid.shape
    pairs = np.concatenate([pairs_in_largest_scc(planner, n_pairs, s)[0] for s in seeds])
    out_cm = planner.costs.search_costs()
    kw = {"cell_size_m": planner.grid.cell_size_m, "lower_bound": planner.lower_bound,
          "landmarks": planner.landmarks}
    spaces = {name: BidirectionalSearch(shape[0] * shape[1], planner.config.active_landmarks,
                                        huge_pages=huge)
              for name, huge in (("2 MB pages", True), ("4 kB pages", False))}

    def kernel(ws: BidirectionalSearch):
        def go(s, g):
            r = bidirectional_astar(out_cm, shape, s, g, search=ws, **kw)
            return r.ms, r.cost
        return go

    pages = alternating(pairs, reps, {k: kernel(ws) for k, ws in spaces.items()})
    ratio = np.array(pages["2 MB pages"]) / np.array(pages["4 kB pages"])
    for ws in spaces.values():
        ws.close()

    def query(s, g):
        p = planner.query(s, g)
        return p.query_ms, p.cost

    def search(s, g):
        r = bidirectional_astar(planner.costs.search_costs(), shape, s, g,
                                search=planner._bidir, **kw)
        return r.ms, r.cost

    whole = alternating(pairs, reps, {"Planner.query": query, "search alone": search})
    figures = []
    for sr, sc, gr, gc in pairs:
        cells = planner.query((int(sr), int(sc)), (int(gr), int(gc))).cells
        for _ in range(reps):
            t = time.perf_counter()
            planner.path_figures(cells)
            figures.append(1e3 * (time.perf_counter() - t))
    planner.close()
    return {"store": store, "agent": agent, "seeds": seeds, "pairs": int(len(pairs)),
            "reps": reps,
            "pages": {k: stats(v) for k, v in pages.items()},
            "pages_ratio_median": float(np.median(ratio)),
            "query": {k: stats(v) for k, v in whole.items()},
            "query_overhead_ms_median": float(np.median(np.array(whole["Planner.query"])
                                                        - np.array(whole["search alone"]))),
            "path_figures_ms": stats(figures)}


def print_table(r: dict) -> None:
    print(f"{r['store']} / {r['agent']}: {r['pairs']} pairs x {r['reps']}")
    print(f"  {'part':<28} {'median ms':>10} {'p95 ms':>10}")
    for group in ("pages", "query"):
        for k, v in r[group].items():
            print(f"  {k:<28} {v['median']:>10.2f} {v['p95']:>10.2f}")
    print(f"  {'path_figures':<28} {r['path_figures_ms']['median']:>10.2f} "
          f"{r['path_figures_ms']['p95']:>10.2f}")
    print(f"  2 MB / 4 kB pages, median per-pair ratio {r['pages_ratio_median']:.3f}; "
          f"Planner.query - search, median {r['query_overhead_ms_median']:.2f} ms")


def main(argv: list[str] | None = None) -> int:
    from harness import add_store_pair_args, checked_seeds, write_figures

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_store_pair_args(ap, 3, "timed rounds after the warm-up")
    a = ap.parse_args(argv)
    res = run(a.store, a.agent, checked_seeds(ap, a), a.pairs, a.reps)
    print_table(res)
    write_figures(a.out, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
