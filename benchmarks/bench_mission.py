"""Mission benchmark: a heterogeneous team (agents alternate jackal, warthog), seeded random
tasks and depots, 10 GA runs (paper settings) on HOPHY's travel matrices, against the
pixel-A* oracle matrices (per-pair full-grid queries, ``method="astar"``, no landmarks).

Per map and case: matrix time (all types), GA time (with and without local search), makespan;
``--baseline prm`` (cases up to ``--baseline-max-tasks``): the same GA on travel times from the
baseline's per-pair queries, and that allocation re-timed on the exact matrices;
oracle: per-pair query time on ``--oracle-pairs`` sampled ordered pairs per type (0: every
pair, which is what the oracle-matrix makespan needs), the largest relative difference of
those entries against HOPHY's, and the extrapolated time of the full oracle matrix.  When the
oracle covers every pair, the GA runs on the oracle matrices too and its makespan is compared.

    python benchmarks/bench_mission.py --maps zion zion-fine --cases 2x20 5x50 --out results/mission.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TYPES = ("jackal", "warthog")


def parse_cases(text: str | list[str]) -> list[tuple[int, int]]:
    """``"2x20,5x50"`` -> ``[(2, 20), (5, 50)]``."""
    parts = text.split(",") if isinstance(text, str) else list(text)
    out = []
    for p in parts:
        a, _, n = p.strip().partition("x")
        out.append((int(a), int(n)))
    return out


def _store(name: str, cache: Path) -> Path:
    from agents.vehicles import load_catalog
    from hophy_store.pipeline import build

    cache.mkdir(parents=True, exist_ok=True)
    path = cache / f"{name}.duckdb"
    if not path.exists():
        print(f"[{name}] building store …", file=sys.stderr, flush=True)
        build(path, map_name=name, agents=list(load_catalog().values()), overwrite=True)
    return path


def _team(n_agents: int, depots: np.ndarray) -> list[Any]:
    from agents.mission import MissionAgent

    return [MissionAgent(f"{TYPES[i % 2]}{i + 1}", TYPES[i % 2], tuple(int(v) for v in depots[i]))
            for i in range(n_agents)]


def _oracle(planners: dict, mats: dict, pairs_per_type: int, seed: int) -> dict[str, Any]:
    """Per-pair full-grid A* on sampled computed pairs; returns timings and differences."""
    rng = np.random.default_rng(seed)
    out: dict[str, Any] = {"pairs": 0, "query_s": 0.0, "max_rel_diff_cost": 0.0,
                           "max_rel_diff_time": 0.0, "all_pairs": pairs_per_type == 0}
    full = {t: np.full_like(m.time_s, np.nan) for t, m in mats.items()}
    n_total = 0
    for t, m in mats.items():
        ij = np.argwhere(np.isfinite(m.cost) & ~np.eye(m.n_points, dtype=bool))
        n_total += len(ij)
        if pairs_per_type and len(ij) > pairs_per_type:
            ij = ij[rng.choice(len(ij), pairs_per_type, replace=False)]
        p = planners[t]
        pts = m.points_rc
        for i, j in ij:
            t0 = time.perf_counter()
            q = p.query(tuple(pts[i]), tuple(pts[j]), method="astar")
            out["query_s"] += time.perf_counter() - t0
            out["pairs"] += 1
            full[t][i, j] = q.time_s if q.feasible else np.inf
            if q.feasible:
                out["max_rel_diff_cost"] = max(out["max_rel_diff_cost"],
                                               abs(q.cost - m.cost[i, j]) / q.cost)
                out["max_rel_diff_time"] = max(out["max_rel_diff_time"],
                                               abs(q.time_s - m.time_s[i, j]) / max(q.time_s, 1e-9))
        np.fill_diagonal(full[t], 0.0)
    out["pairs_total"] = n_total
    out["query_ms_mean"] = 1000 * out["query_s"] / max(out["pairs"], 1)
    out["full_matrix_s_estimate"] = out["query_s"] / max(out["pairs"], 1) * n_total
    out["time_matrices"] = full
    return out


def _coarse_row(used: dict, agents: list, tasks: np.ndarray, plan: Any, k: int, runs: int,
                seed: int) -> dict[str, Any]:
    """The same case with ``coarsen=k`` matrices, its plan re-timed on the exact matrices."""
    from agents.mission import GAConfig, allocate, makespan_from_matrices

    for p in used.values():
        p.costs.invalidate_all()
    fast = allocate(used, agents, tasks, config=GAConfig(runs=runs, seed=seed), coarsen=k)
    on_exact, _ = makespan_from_matrices(plan.matrices, agents, fast.routes, plan.service_s)
    excess = []
    for t, m in fast.matrices.items():
        e = plan.matrices[t].cost
        ok = np.isfinite(e) & (e > 0)
        excess.append((m.cost[ok] - e[ok]) / e[ok])
    ex = np.concatenate(excess)
    return {"coarsen": k, "matrix_s": fast.matrix_s, "ga_s": fast.optimise_s,
            "total_s": fast.matrix_s + fast.optimise_s, "makespan_s": fast.makespan_s,
            "makespan_on_exact_s": on_exact,
            "makespan_rel_vs_exact": (fast.makespan_s - plan.makespan_s) / plan.makespan_s,
            "cost_excess_mean": float(ex.mean()), "cost_excess_max": float(ex.max())}


def _nearest_row(used: dict, agents: list, tasks: np.ndarray, plan: Any, k: int, runs: int,
                 seed: int) -> dict[str, Any]:
    """The same case with ``nearest=k`` matrices (exact legs at the end), against the plan on
    exact matrices with the same seeds."""
    from agents.mission import GAConfig, allocate, makespan_from_matrices

    for p in used.values():
        p.costs.invalidate_all()
    cpu0 = time.process_time()
    fast = allocate(used, agents, tasks, config=GAConfig(runs=runs, seed=seed), nearest=k)
    cpu = time.process_time() - cpu0
    on_exact, _ = makespan_from_matrices(plan.matrices, agents, fast.routes, plan.service_s)
    return {"nearest": k, "matrix_s": fast.matrix_s, "ga_s": fast.optimise_s,
            "total_s": fast.matrix_s + fast.optimise_s, "cpu_s": cpu,
            "makespan_s": fast.makespan_s, "makespan_on_exact_s": on_exact,
            "exact_rounds": fast.exact_rounds,
            "makespan_rel_vs_exact": (fast.makespan_s - plan.makespan_s) / plan.makespan_s}


def _baseline_row(used: dict, agents: list, plan: Any, method: str, runs: int,
                  seed: int, runners: dict | None = None) -> dict[str, Any]:
    """Travel-time matrices from per-pair queries of a baseline planner (``method``), the GA
    on them, and that allocation re-timed on the exact matrices (the routes the agents would
    drive if they then planned each leg exactly).  ``runners`` (agent type ->
    ``MethodRunner`` of that type's planner) keep the baseline's structure between cases."""
    from dataclasses import replace

    from agents.mission import GAConfig, makespan_from_matrices
    from agents.mission.ga import solve_ga
    from agents.mission.plan import problem_arrays
    from hophy_store.errors import InputError

    runners = _runners(used, runners)
    t0 = time.perf_counter()
    mats, failed, pairs = {}, 0, 0
    for t, m in plan.matrices.items():
        T = np.full_like(m.time_s, np.nan)
        np.fill_diagonal(T, 0.0)
        for i, j in np.argwhere(~np.isnan(m.time_s) & ~np.eye(m.n_points, dtype=bool)):
            q = runners[t].query(method, tuple(m.points_rc[i]), tuple(m.points_rc[j]),
                                 seed=seed)
            T[i, j] = q.time_s if q.feasible else np.inf
            failed += not q.feasible and np.isfinite(m.time_s[i, j])
            pairs += 1
        mats[t] = replace(m, time_s=T)
    out: dict[str, Any] = {"method": method, "matrix_s": time.perf_counter() - t0,
                           "pairs": pairs, "failed_pairs": int(failed)}
    try:
        sol = solve_ga(*problem_arrays(mats, agents, plan.service_s), GAConfig(runs=runs, seed=seed))
    except InputError as exc:  # a task the baseline cannot reach for any agent
        out["error"] = str(exc)
        return out
    on_exact, _ = makespan_from_matrices(plan.matrices, agents, sol.routes, plan.service_s)
    out.update(ga_s=sol.seconds, makespan_own_s=sol.makespan_s, makespan_on_exact_s=on_exact,
               makespan_rel_vs_hophy=(on_exact - plan.makespan_s) / plan.makespan_s)
    return out


def _runners(planners: dict, runners: dict | None) -> dict:
    """A ``MethodRunner`` per agent type for these planners (reusing ``runners``' ones made
    for the same planner objects)."""
    from planner.methods import MethodRunner

    have = runners if runners is not None else {}
    for t, p in planners.items():
        if t not in have or have[t].planner is not p:
            have[t] = MethodRunner(p)
    return have


def run_case(name: str, planners: dict, n_agents: int, n_tasks: int, runs: int,
             oracle_pairs: int, seed: int, coarsen: tuple[int, ...] = (),
             nearest: tuple[int, ...] = (), baseline: str | None = None,
             baseline_max_tasks: int = 20, runners: dict | None = None) -> dict[str, Any]:
    """One case; ``runners`` (agent type -> ``MethodRunner``, filled as needed) keep the
    baseline's structures between cases on the same planners."""
    from dataclasses import replace

    from agents.mission import GAConfig, allocate, random_tasks
    from agents.mission.ga import solve_ga
    from agents.mission.plan import problem_arrays

    tasks = random_tasks(planners, n_tasks, seed)
    depots = random_tasks(planners, n_agents, seed + 7919)
    agents = _team(n_agents, depots)
    used = {a.agent_type: planners[a.agent_type] for a in agents}
    for p in used.values():
        p.costs.invalidate_all()  # choosing tasks computed them: the matrices pay for them
    cpu0 = time.process_time()
    plan = allocate(used, agents, tasks, config=GAConfig(runs=runs, seed=seed), progress=True)
    cpu = time.process_time() - cpu0
    arrays = problem_arrays(plan.matrices, agents, plan.service_s)
    ga_plain = solve_ga(*arrays, GAConfig(runs=runs, seed=seed, local_search=False))
    row: dict[str, Any] = {
        "map": name, "agents": n_agents, "tasks": n_tasks, "runs": runs,
        "matrix_s": plan.matrix_s, "ga_s": plan.optimise_s, "total_s": plan.matrix_s + plan.optimise_s,
        "cpu_s": cpu, "searches": int(sum(len(np.unique(m.points_rc[np.isfinite(m.cost).any(axis=1)], axis=0))
                                          for m in plan.matrices.values())),
        "expansions": int(sum(m.expansions for m in plan.matrices.values())),
        "makespan_s": plan.makespan_s,
        "makespan_runs_s": [float(x) for x in plan.ga.run_makespans_s],
        "makespan_ga_only_s": ga_plain.makespan_s, "ga_only_s": ga_plain.seconds,
        "infeasible_pairs": len(plan.infeasible),
    }
    row["coarse"] = [_coarse_row(used, agents, tasks, plan, k, runs, seed) for k in coarsen]
    row["nearest"] = [_nearest_row(used, agents, tasks, plan, k, runs, seed) for k in nearest]
    if baseline and n_tasks <= baseline_max_tasks:
        row["baseline"] = _baseline_row(used, agents, plan, baseline, runs, seed, runners)
    orc = _oracle(used, plan.matrices, oracle_pairs, seed)
    tm = orc.pop("time_matrices")
    row["oracle"] = orc
    if orc["all_pairs"]:
        mats = {t: replace(m, time_s=tm[t]) for t, m in plan.matrices.items()}
        o = solve_ga(*problem_arrays(mats, agents, plan.service_s), GAConfig(runs=runs, seed=seed))
        row["oracle_makespan_s"] = o.makespan_s
        row["makespan_rel_diff"] = abs(plan.makespan_s - o.makespan_s) / o.makespan_s
    return row


def run(maps: list[str], cases: list[tuple[int, int]], runs: int = 10, oracle_pairs: int = 60,
        cache: Path = ROOT / "results" / "stores", seed: int = 0,
        coarsen: tuple[int, ...] = (2,), nearest: tuple[int, ...] = (10,),
        baseline: str | None = None, baseline_max_tasks: int = 20) -> dict[str, Any]:
    """The whole benchmark; returns the JSON report."""
    import os

    from agents.costmodel import MLPCostModel
    from planner import Planner

    rows = []
    for name in maps:
        store = _store(name, Path(cache))
        model = MLPCostModel()
        planners = {t: Planner(store, model, t, landmarks=None) for t in TYPES}
        runners: dict = {}  # made on the first baseline case, kept for the map's cases
        grid = planners["jackal"].grid
        for n_agents, n_tasks in cases:
            print(f"[{name}] {n_agents} agents / {n_tasks} tasks …", file=sys.stderr, flush=True)
            r = run_case(name, planners, n_agents, n_tasks, runs, oracle_pairs, seed, coarsen,
                         nearest, baseline, baseline_max_tasks, runners)
            r["cells"] = grid.n_cells
            rows.append(r)
    return {"rows": rows, "seed": seed, "oracle_pairs": oracle_pairs,
            "load_avg": os.getloadavg(), "cpus": os.cpu_count()}


def table(report: dict[str, Any]) -> str:
    head = (f"{'map':<10} {'cells':>8} {'A/N':>6} {'matrix s':>9} {'GA s':>6} {'total s':>8} "
            f"{'makespan s':>11} {'GA-only s':>10} {'oracle pairs':>13} {'ms/pair':>8} "
            f"{'oracle full s':>14} {'max dcost':>10} {'oracle mk s':>11}")
    lines = [head, "-" * len(head)]
    for r in report["rows"]:
        o = r["oracle"]
        lines.append(
            f"{r['map']:<10} {r['cells']:>8} {r['agents']:>2}/{r['tasks']:<3} {r['matrix_s']:>9.2f} "
            f"{r['ga_s']:>6.2f} {r['total_s']:>8.2f} {r['makespan_s']:>11.1f} "
            f"{r['makespan_ga_only_s']:>10.1f} {o['pairs']:>6}/{o['pairs_total']:<6} "
            f"{o['query_ms_mean']:>8.1f} {o['full_matrix_s_estimate']:>14.0f} "
            f"{o['max_rel_diff_cost']:>10.1e} "
            f"{r.get('oracle_makespan_s', float('nan')):>11.1f}")
    for r in report["rows"]:
        for c in r.get("coarse", []):
            lines.append(
                f"  {r['map']} {r['agents']}/{r['tasks']} coarsen={c['coarsen']}: matrix "
                f"{c['matrix_s']:.2f} s + GA {c['ga_s']:.2f} s = {c['total_s']:.2f} s, makespan "
                f"{c['makespan_s']:.1f} s ({100 * c['makespan_rel_vs_exact']:+.2f} % vs exact "
                f"matrices; its order on exact routes {c['makespan_on_exact_s']:.1f} s), route "
                f"cost excess mean {100 * c['cost_excess_mean']:.2f} % max "
                f"{100 * c['cost_excess_max']:.1f} %")
    for r in report["rows"]:
        for c in r.get("nearest", []):
            lines.append(
                f"  {r['map']} {r['agents']}/{r['tasks']} nearest={c['nearest']}: matrix "
                f"{c['matrix_s']:.2f} s + GA {c['ga_s']:.2f} s = {c['total_s']:.2f} s (CPU "
                f"{c['cpu_s']:.1f} s), makespan {c['makespan_s']:.1f} s "
                f"({100 * c['makespan_rel_vs_exact']:+.2f} % vs exact matrices, "
                f"{c['exact_rounds']} exact-leg rounds)")
    for r in report["rows"]:
        b = r.get("baseline")
        if not b:
            continue
        head = (f"  {r['map']} {r['agents']}/{r['tasks']} {b['method']} matrices: "
                f"{b['matrix_s']:.1f} s for {b['pairs']} pairs, {b['failed_pairs']} without a path")
        if "error" in b:
            lines.append(f"{head}; no allocation: {b['error']}")
        else:
            lines.append(f"{head}; makespan on its own times {b['makespan_own_s']:.1f} s, its "
                         f"allocation driven on exact legs {b['makespan_on_exact_s']:.1f} s "
                         f"({100 * b['makespan_rel_vs_hophy']:+.2f} % vs HOPHY's plan)")
    return "\n".join(lines)


def _baseline_names() -> list[str]:
    from planner.methods import BASELINES

    return list(BASELINES)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", nargs="+", default=["zion", "zion-fine"])
    ap.add_argument("--cases", nargs="+", default=["2x20", "5x50"])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--oracle-pairs", type=int, default=60)
    ap.add_argument("--cache", type=Path, default=ROOT / "results" / "stores")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--coarsen", type=int, nargs="*", default=[2],
                    help="also run the case with these coarse-matrix factors")
    ap.add_argument("--nearest", type=int, nargs="*", default=[10],
                    help="also run the case with matrices exact to each point's K nearest")
    ap.add_argument("--baseline", choices=_baseline_names(), default=None,
                    help="also plan on travel times from this baseline's per-pair queries")
    ap.add_argument("--baseline-max-tasks", type=int, default=20,
                    help="run the baseline only on cases with at most this many tasks "
                         "(it queries every ordered pair)")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "mission.json")
    a = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    rep = run(a.maps, parse_cases(a.cases), a.runs, a.oracle_pairs, a.cache, a.seed,
              tuple(a.coarsen), tuple(a.nearest), a.baseline, a.baseline_max_tasks)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(rep, indent=1, default=float))
    print(table(rep))
    print(f"wrote {a.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
