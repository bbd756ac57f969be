"""Warm whole-grid queries in one process: the A/B figure for a change to the search kernels.

    python benchmarks/bench_warm.py --store results/stores/zion-fine.duckdb [--rounds 4]
        [--pairs 21] [--active 8] [--out results/warm.json]

A planner on the store (its landmark tables and cost bank, as an agent holds them) asks the
seeded pairs of ``bench_contexts.pairs_in_largest_scc`` (a third each short, medium, long)
``--rounds`` times; the first round warms up and is not counted.  Prints each round's median,
p95 and worst query ms and writes the counted rounds' median and p95 as JSON.  Run it once per
commit being compared, on an otherwise idle machine: the best case (every tile ready, the
pairs seen), not the moments after a start or a change (``bench_contexts.py``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def run(store: str, agent: str, n_pairs: int, rounds: int, active: int) -> dict:
    from agents.costmodel import MLPCostModel
    from bench_contexts import pairs_in_largest_scc, stats
    from planner import Planner, PlannerConfig

    model = MLPCostModel()
    planner = Planner(store, model, agent, config=PlannerConfig(active_landmarks=active))
    probe = Planner(store, model, agent, landmarks=None)
    pairs, _, _ = pairs_in_largest_scc(probe, n_pairs, 0)
    del probe
    counted: list[float] = []
    per_round = []
    for rnd in range(rounds):
        ms = [planner.query((int(sr), int(sc)), (int(gr), int(gc))).query_ms
              for sr, sc, gr, gc in pairs]
        per_round.append(stats(ms))
        if rnd:
            counted += ms
        print(f"round {rnd}{' (warm-up)' if rnd == 0 else ''}: median {np.median(ms):.1f}  "
              f"p95 {np.percentile(ms, 95):.1f}  max {max(ms):.1f} ms", file=sys.stderr)
    return {"store": store, "agent": agent, "pairs": n_pairs, "active_landmarks": active,
            "rounds": per_round, "ms": stats(counted)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True, help="a store built by `hophy build`")
    ap.add_argument("--agent", default="jackal")
    ap.add_argument("--pairs", type=int, default=21)
    ap.add_argument("--rounds", type=int, default=4, help="the first one warms up")
    ap.add_argument("--active", type=int, default=8, help="PlannerConfig.active_landmarks")
    ap.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = ap.parse_args(argv)
    if args.rounds < 2:
        ap.error("--rounds must be at least 2 (the first warms up)")
    res = run(args.store, args.agent, args.pairs, args.rounds, args.active)
    print(f"median {res['ms']['median']:.1f} ms  p95 {res['ms']['p95']:.1f} ms  "
          f"max {res['ms']['max']:.1f} ms", file=sys.stderr)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
