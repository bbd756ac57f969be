"""Warm whole-grid queries in one process: the A/B figure for a change to the search kernels.

    python benchmarks/bench_warm.py --store results/stores/zion-fine.duckdb [--rounds 3]
        [--seeds 0,1,2] [--pairs 21] [--active 8] [--out results/warm.json]
        [--against results/warm-before.json]

A planner on the store (its landmark tables and cost bank, as an agent holds them) asks the
seeded pairs of ``bench_contexts.pairs_in_largest_scc`` (a third each short, medium, long)
``--rounds`` times; the first round warms up and is not counted.  Each pair is timed twice per
round: the search alone (``bidirectional_astar`` on the planner's costs and tables) and
``Planner.query``.  Prints each round's median, p95 and worst query ms, and writes the counted
figures, pair by pair, as JSON.

To compare two commits, run this script on each (the code before from a ``git worktree``:
``PYTHONPATH=<tree> python benchmarks/bench_warm.py ...``), alternating, on an otherwise idle
machine, and pass the other side's JSON as ``--against``: the median per-pair time ratio and
the ratio of the summed times are printed and written, and every pair's cost must equal the
other side's.  The best case (every tile ready, the pairs seen), not the moments after a start
or a change (``bench_contexts.py``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def run(store: str, agent: str, seeds: list[int], n_pairs: int, rounds: int,
        active: int) -> dict:
    from agents.costmodel import MLPCostModel
    from bench_contexts import pairs_in_largest_scc, stats
    from planner import Planner, PlannerConfig
    from planner.bidirectional import bidirectional_astar

    model = MLPCostModel()
    planner = Planner(store, model, agent, config=PlannerConfig(active_landmarks=active))
    probe = Planner(store, model, agent, landmarks=None)
    pairs = np.concatenate([pairs_in_largest_scc(probe, n_pairs, s)[0] for s in seeds])
    del probe
    shape = planner.grid.shape
    kw = {"cell_size_m": planner.grid.cell_size_m, "lower_bound": planner.lower_bound,
          "landmarks": planner.landmarks}
    search_ms: list[float] = []
    query_ms: list[float] = []
    costs: list[float] = []
    per_round = []
    for rnd in range(rounds):
        ms = []
        for sr, sc, gr, gc in pairs:
            s, g = (int(sr), int(sc)), (int(gr), int(gc))
            r = bidirectional_astar(planner.costs.search_costs(), shape, s, g,
                                    search=planner._bidir, **kw)
            q = planner.query(s, g)
            if not (q.cost == r.cost or abs(q.cost - r.cost) <= 1e-9 * max(abs(r.cost), 1.0)):
                raise RuntimeError(f"pair {s} -> {g}: Planner.query cost {q.cost} != the "
                                   f"search's {r.cost}")
            ms.append(q.query_ms)
            if rnd:
                search_ms.append(r.ms)
                query_ms.append(q.query_ms)
                costs.append(float(q.cost))
        per_round.append(stats(ms))
        print(f"round {rnd}{' (warm-up)' if rnd == 0 else ''}: query median "
              f"{np.median(ms):.1f}  p95 {np.percentile(ms, 95):.1f}  max {max(ms):.1f} ms",
              file=sys.stderr)
    planner.close()
    return {"store": store, "agent": agent, "seeds": seeds, "pairs": int(len(pairs)),
            "active_landmarks": active, "rounds": per_round, "ms": stats(query_ms),
            "search_ms": stats(search_ms), "per_pair": {"search_ms": search_ms,
                                                        "query_ms": query_ms, "cost": costs}}


def compare(res: dict, other: dict) -> dict:
    """This run against another one on the same pairs: median per-pair ratios and the ratio
    of summed times (below 1: this run is faster); raises when a pair's cost differs."""
    a, b = res["per_pair"], other["per_pair"]
    if len(a["cost"]) != len(b["cost"]):
        raise SystemExit(f"--against has {len(b['cost'])} timed pairs, this run "
                         f"{len(a['cost'])}: use the same --seeds, --pairs and --rounds")
    for i, (x, y) in enumerate(zip(a["cost"], b["cost"])):
        if not (x == y or abs(x - y) <= 1e-9 * max(abs(y), 1.0)):
            raise SystemExit(f"pair {i}: cost {x} here, {y} in --against")
    out = {}
    for key in ("search_ms", "query_ms"):
        mine, theirs = np.array(a[key]), np.array(b[key])
        out[key] = {"median_ratio": float(np.median(mine / np.maximum(theirs, 1e-9))),
                    "sum_ratio": float(mine.sum() / max(theirs.sum(), 1e-9))}
    return out


def main(argv: list[str] | None = None) -> int:
    from harness import checked_seeds

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True, help="a store built by `hophy build`")
    ap.add_argument("--agent", default="jackal")
    ap.add_argument("--seeds", default="0", help="comma-separated pair seeds (default: 0)")
    ap.add_argument("--pairs", type=int, default=21, help="pairs per seed (default: 21)")
    ap.add_argument("--rounds", type=int, default=3, help="the first one warms up (default: 3)")
    ap.add_argument("--active", type=int, default=8, help="PlannerConfig.active_landmarks")
    ap.add_argument("--out", type=Path, help="write the figures as JSON here")
    ap.add_argument("--against", type=Path,
                    help="another run's JSON on the same pairs: print the time ratios")
    args = ap.parse_args(argv)
    if args.rounds < 2:
        ap.error("--rounds must be at least 2 (the first warms up)")
    args.reps = args.rounds - 1
    seeds = checked_seeds(ap, args)
    other = None
    if args.against is not None:
        try:
            other = json.loads(args.against.read_text())
        except (OSError, ValueError) as exc:
            ap.error(f"cannot read --against {args.against}: {exc}")
    res = run(args.store, args.agent, seeds, args.pairs, args.rounds, args.active)
    for key in ("search_ms", "ms"):
        f = res[key]
        print(f"{'search alone' if key == 'search_ms' else 'Planner.query':>14}: median "
              f"{f['median']:.2f}  p95 {f['p95']:.2f}  max {f['max']:.1f} ms", file=sys.stderr)
    if other is not None:
        res["against"] = {"file": str(args.against), **compare(res, other)}
        for key, r in res["against"].items():
            if key != "file":
                print(f"{key} against {args.against.name}: median per-pair ratio "
                      f"{r['median_ratio']:.3f}, summed {r['sum_ratio']:.3f}", file=sys.stderr)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
