"""Queries right after a blockage the tables do not know, with and without the planner's cut.

    python benchmarks/bench_cuts.py --store results/stores/zion-fine.duckdb
        [--context "blockage wall"] [--seeds 0] [--pairs 21] [--reps 2]
        [--out results/cuts.json]

For each context (by default ``bench_contexts.py``'s blockage: a wall across the middle of
the map, open at both ends) the store is copied (its derived folder linked) and the copy
gets that change.  Two planners on the copy, alike but for ``PlannerConfig.cuts``, follow
it; neither computes context landmarks or tables (those come seconds later, and
``bench_contexts.py`` measures them), so both search with the as-built tables, as every
planner does right after a change it has never seen.  Then:

- **right after**: each planner answers the seeded pairs of
  ``bench_contexts.pairs_in_largest_scc`` once, with no warm-up, the two alternating pair by
  pair (``Planner.query``, what a user meets);
- **search**: ``bidirectional_astar`` on the same costs and tables, with the planner's cut
  and without, ``--reps`` rounds after a warm-up round, alternating pair by pair, with the
  cells each expanded.

Every pair's cost is checked to be the same on both sides and equal to the plain octile
full-grid oracle's.  Prints a table and writes JSON (median, p95, worst, the median of the
per-pair time ratios).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


#: The contexts measured by default (names of ``bench_contexts.context_script``).
CONTEXTS = ("blockage wall",)


def run(store: str, agent: str, seeds: list[int], n_pairs: int, reps: int,
        context: str = "blockage wall") -> dict:
    from agents.costmodel import MLPCostModel
    from bench_contexts import context_script, pairs_in_largest_scc
    from harness import alternating
    from harness import copy_store, stats
    from hophy_store.service import parse_update_request
    from hophy_store.store import open_store
    from hophy_store.updates import Updater
    from planner import Planner, PlannerConfig
    from planner.bidirectional import bidirectional_astar

    model = MLPCostModel()
    with tempfile.TemporaryDirectory(prefix="hophy-cuts-") as tmp:
        copy = str(copy_store(Path(store), Path(tmp)))
        quiet = {"context_landmarks": 0, "refresh_landmarks": False}
        planners = {"cut": Planner(copy, model, agent, config=PlannerConfig(**quiet)),
                    "no cut": Planner(copy, model, agent,
                                      config=PlannerConfig(cuts=False, **quiet))}
        oracle = Planner(copy, model, agent, landmarks=None)
        if planners["cut"].landmarks is None:
            raise SystemExit(f"{store} has no landmark tables for {agent}: run `hophy prepare`")
        pairs = np.concatenate([pairs_in_largest_scc(oracle, n_pairs, s)[0] for s in seeds])
        script = dict(context_script(oracle.grid))
        if context not in script:
            raise SystemExit(f"no context {context!r}: choose from {', '.join(script)}")
        request = script[context]
        with open_store(copy, write=True) as st:
            cs = Updater(st).apply(parse_update_request(request))
        t = time.perf_counter()
        for p in (*planners.values(), oracle):
            p.apply(cs)
        apply_ms = 1e3 * (time.perf_counter() - t)
        cut = planners["cut"].cut_for(planners["cut"].landmarks)

        def query(p):
            def go(s, g):
                r = p.query(s, g)
                return r.query_ms, r.cost
            return go

        after = alternating(pairs, 0, {k: query(p) for k, p in planners.items()}, keep_first=True)
        want = [oracle.query((int(a), int(b)), (int(c), int(d)), method="astar",
                             heuristic="octile").cost for a, b, c, d in pairs]
        got = [planners["cut"].query((int(a), int(b)), (int(c), int(d))).cost
               for a, b, c, d in pairs]
        for (a, b, c, d), x, y in zip(pairs, got, want):
            if not (x == y or abs(x - y) <= 1e-9 * max(abs(y), 1.0)):
                raise RuntimeError(f"pair {(a, b)} -> {(c, d)}: cost {x} != oracle {y}")
        p = planners["cut"]
        out_cm = p.costs.search_costs()
        kw = {"cell_size_m": p.grid.cell_size_m, "lower_bound": p.lower_bound,
              "landmarks": p.landmarks, "search": p._bidir}
        cells: dict[str, list[int]] = {"cut": [], "no cut": []}

        def search(c, name):
            def go(s, g):
                r = bidirectional_astar(out_cm, p.grid.shape, s, g, cut=c, **kw)
                cells[name].append(r.expansions)
                return r.ms, r.cost
            return go

        kernel = alternating(pairs, reps, {"cut": search(cut, "cut"),
                                            "no cut": search(None, "no cut")})
        for q in (*planners.values(), oracle):
            q.close()
    n = len(pairs)
    exp = {k: v[n:] for k, v in cells.items()}  # the warm-up round aside

    def ratio(d: dict) -> float:
        a, b = np.array(d["cut"], dtype=float), np.array(d["no cut"], dtype=float)
        ok = b > 0  # a pair proved unreachable at once expands nothing on either side
        return float(np.median(a[ok] / b[ok])) if ok.any() else float("nan")

    return {"store": store, "agent": agent, "context": context, "seeds": seeds,
            "pairs": int(n), "reps": reps,
            "cut": {"axis": cut.axis, "pos": cut.pos} if cut else None,
            "apply_ms_three_planners": apply_ms,
            "right_after": {k: stats(v) for k, v in after.items()},
            "right_after_ratio_median": ratio(after),
            "search": {k: stats(v) for k, v in kernel.items()},
            "search_ratio_median": ratio(kernel),
            "expanded": {k: stats(v) for k, v in exp.items()},
            "expanded_ratio_median": ratio(exp), "exact": True,
            "rows": [{"pair": [int(x) for x in pr], "cost": c,
                      "right_after_ms": {k: after[k][i] for k in after},
                      "cells": {k: exp[k][i::n] for k in exp}}
                     for i, (pr, c) in enumerate(zip(pairs, want))]}


def print_table(r: dict) -> None:
    print(f"{r['store']} / {r['agent']}: {r['pairs']} pairs right after {r['context']!r} "
          f"(cut {r['cut']})")
    print(f"  {'part':<30} {'median':>10} {'p95':>10} {'max':>10}")
    for group, unit in (("right_after", "ms"), ("search", "ms"), ("expanded", "cells")):
        for k, v in r[group].items():
            print(f"  {group.replace('_', ' ') + ', ' + k + ' (' + unit + ')':<30} "
                  f"{v['median']:>10.1f} {v['p95']:>10.1f} {v['max']:>10.1f}")
    print(f"  cut / no cut, median per-pair ratio: right after {r['right_after_ratio_median']:.3f}, "
          f"search {r['search_ratio_median']:.3f}, cells {r['expanded_ratio_median']:.3f}; "
          f"every answer equal to the octile oracle's")


def main(argv: list[str] | None = None) -> int:
    from harness import add_store_pair_args, checked_seeds, write_figures

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_store_pair_args(ap, 2, "timed search rounds after a warm-up")
    ap.add_argument("--context", action="append", metavar="NAME",
                    help="a context of bench_contexts.py to measure, once per context "
                         f"(default: {' and '.join(repr(c) for c in CONTEXTS)})")
    a = ap.parse_args(argv)
    seeds = checked_seeds(ap, a)
    results = []
    for context in a.context or CONTEXTS:
        res = run(a.store, a.agent, seeds, a.pairs, a.reps, context)
        print_table(res)
        results.append(res)
    write_figures(a.out, {"contexts": results})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
