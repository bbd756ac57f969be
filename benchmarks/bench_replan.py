"""Replanning through the bus: a store service and two agent processes following it.

    python benchmarks/bench_replan.py [--maps gardiner zion zion-fine] [--repeat 5]
                                      [--landmarks 0] [--store-dir DIR] [--out replan.json]
    python benchmarks/bench_replan.py --in-process --maps zion-fine [--pairs 10] [--repeat 3] [--refresh]

Gated goals (issue 5): store-side light rain on gardiner <= 15 ms; visible in two planners
<= 25 ms.  For each map the store is built once (cached in ``--store-dir``), served in this
process (:class:`StoreService`, router session) and followed by two ``hophy agent`` processes
(jackal and warthog, client sessions).  Per scenario — light rain and medium rain over the
whole map, light rain over a central area (40 % of the extent) and a small one (10 %), a
central blockage — and per repeat:

- ``sql_commit_ms``: ``Updater.apply`` in the service (support SQL, state write, changelog,
  commit) — the store-side figure the goal is about; ``publish_ms``: encoding the change set
  and publishing it;
- ``store_ms``: ``StoreService.apply`` wall time (worker hand-off, SQL, commit, publish);
- ``visible_ms``: publish -> both agents' status reports the new seq (their ``Planner.apply``
  included), measured on this process's clock from the status arrivals; ``agent_apply_ms``
  the slower agent's own decode + ``Planner.apply`` time (from its status);
- ``update_query_ms``: start of the update -> a query answered by an agent at the new seq
  (the query round trip included), and ``query_ms`` the agent's own planning time.

``--in-process`` measures what ``hophy bench all`` calls replanning, without the bus: store
update + ``Planner.apply`` + queries on stratified pairs (light and medium rain over the whole
map, light rain over the central 40 % of each side, a central blockage), for a context the
planner never saw (cold) and for one seen before (warm); goal (issue 5): mean update + query on zion-fine
<= 80 ms.  The agent uses the landmark tables beside the store when they match.

The state is cleared after each repeat (not timed), and each timed update starts ``--rest``
seconds (1 s) after that undo was visible in both agents: an agent reports a new seq before
it restores tiles, so an update sent at once would share the cores with two restores.  Medians over repeats; the first repeat is
a warm-up and dropped.  ``--landmarks N`` prepares ALT tables so agents use them (``--tables``).

``--queries N`` then asks each agent ``N`` queries over the bus (seeded stratified pairs on
the cells its vehicle may enter, 20 per context) while the scenarios' changes are applied in
turn, and reports the resident memory of this process (the service) and of each agent
(RSS, PSS, anonymous, peak) after them: what a service and two agents of two types hold
together on one machine (goal on zion-xl, issue 18: <= 16 GB).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from typing import Any

from bench_contexts import process_memory_mb, resident_by_mapping, stats
from harness import area_lonlat, read_json_line, stop_process

ROOT = Path(__file__).resolve().parents[1]
GOALS = {"store_ms_light_rain_gardiner": 15.0, "visible_ms_light_rain_gardiner": 25.0}
AGENTS = (("jackal", "bench-jackal"), ("warthog", "bench-warthog"))


SCENARIOS = ("light rain", "medium rain", "light rain (area)", "light rain (small)", "blockage")


def scenarios(grid) -> dict[str, tuple[dict, dict]]:
    """name -> (update request, the request that undoes it)."""
    centre = area_lonlat(grid, (0.4, 0.4, 0.6, 0.6))
    return {
        "light rain": ({"op": "rain", "level": "light"}, {"op": "clear", "what": "rain"}),
        "medium rain": ({"op": "rain", "level": "medium"}, {"op": "clear", "what": "rain"}),
        "light rain (area)": ({"op": "rain", "level": "light", "area": area_lonlat(grid, (0.3, 0.3, 0.7, 0.7))},
                              {"op": "clear", "what": "rain"}),
        "light rain (small)": ({"op": "rain", "level": "light", "area": area_lonlat(grid, (0.45, 0.45, 0.55, 0.55))},
                               {"op": "clear", "what": "rain"}),
        "blockage": ({"op": "block", "area": centre}, {"op": "clear", "what": "block"}),
    }


def ensure_store(name: str, store_dir: Path, landmarks: int) -> Path:
    from agents.vehicles import load_catalog
    from hophy_store.pipeline import build

    path = store_dir / f"{name}.duckdb"
    if not path.exists():
        print(f"building {name} ...", file=sys.stderr)
        build(path, map_name=name, agents=list(load_catalog().values()))
    if landmarks:
        from agents.costmodel import MLPCostModel
        from planner.prepare import prepare_landmarks

        prepare_landmarks(str(path), MLPCostModel(), [a for a, _ in AGENTS], landmarks,
                          progress=False)
    return path


def spawn_agent(ep: str, map_name: str, agent: str, name: str, tables: Path | None,
                extra: list[str] | None = None) -> subprocess.Popen:
    """A ``hophy agent`` process following the service at ``ep``; ``extra``: more of its
    options (``--context-landmarks N``)."""
    args = [sys.executable, "-m", "hophy.cli", "agent", "--connect", ep, "--map", map_name,
            "--agent", agent, "--name", name, "--status-interval", "5", "--json",
            *(extra or [])]
    if tables is not None:
        args += ["--tables", str(tables)]
    return subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)


def _pair(shape: tuple[int, int]) -> tuple[tuple[int, int], tuple[int, int]]:
    h, w = shape
    return (h // 4, w // 4), (3 * h // 4, 3 * w // 4)


def agent_pairs(store: Path, n: int, seed: int = 0) -> dict[str, list[list[int]]]:
    """Per agent type, ``n`` seeded stratified pairs on the cells its vehicle may enter."""
    import numpy as np

    from hophy_store.store import open_store
    from planner.pairs import stratified_pairs

    with open_store(store) as s:
        terrain = s.load_terrain()
        specs = {a: s.agent(a) for a, _ in AGENTS}
    out = {}
    for a, spec in specs.items():
        ok = terrain.valid & np.isin(terrain.landcover, spec.allowed_codes)
        out[a] = stratified_pairs(ok, n, seed).tolist()
    return out


def queries_each(client: Any, watch: Any, svc: Any, pairs: dict[str, list[list[int]]],
                 script: list[tuple[dict, dict]], n: int) -> dict[str, dict]:
    """Ask each agent ``n`` queries, moving to the next context of ``script`` (an update
    request and its undo, sent through the service) after each round of pairs; per agent
    the client-side times (ms) and the answers' statuses."""
    from hophy_store.service import parse_update_request

    names = [nm for _, nm in AGENTS]
    ms: dict[str, list[float]] = {a: [] for a, _ in AGENTS}
    status: dict[str, dict[str, int]] = {a: {} for a, _ in AGENTS}
    k = 0
    while min(len(v) for v in ms.values()) < n:
        req, undo = script[k % len(script)]
        k += 1
        seq = svc.apply(parse_update_request(req)).seq
        watch.wait_for(names, seq, timeout_s=300)
        rounds = max(len(p) for p in pairs.values())
        for i in range(rounds):
            for (a, nm) in AGENTS:
                if len(ms[a]) >= n or i >= len(pairs[a]):
                    continue
                sr, sc, gr, gc = pairs[a][i]
                t = time.perf_counter()
                got = client.query(nm, (sr, sc), (gr, gc), with_path=False, wait_s=300,
                                   min_seq=seq)
                ms[a].append(1000 * (time.perf_counter() - t))
                st = got["path"]["status"]
                status[a][st] = status[a].get(st, 0) + 1
        watch.wait_for(names, svc.apply(parse_update_request(undo)).seq, timeout_s=300)
    return {a: {"queries": len(ms[a]), "ms": stats(ms[a]), "statuses": status[a],
                "contexts": k} for a, _ in AGENTS}


def bench_map(name: str, store: Path, repeat: int, tables: Path | None,
              only: list[str] | None = None, queries: int = 0, rest_s: float = 1.0,
              agent_args: list[str] | None = None) -> dict:
    from agents.process import AgentClient, StatusWatcher
    from hophy_store.bus_config import BusConfig, free_tcp_endpoint
    from hophy_store.service import StoreService, parse_update_request
    from hophy_store.store import open_store

    with open_store(store) as s:
        grid = s.grid
    ep = free_tcp_endpoint()
    cfg = BusConfig(mode="client", connect=(ep,))
    names = [n for _, n in AGENTS]
    pairs = agent_pairs(store, 20) if queries else {}
    procs: list[subprocess.Popen] = []
    rows = []
    after: dict[str, Any] = {}
    with StoreService(store, BusConfig(mode="router", listen=(ep,))) as svc:
        try:
            t0 = time.perf_counter()
            procs = [spawn_agent(ep, name, a, n, tables, agent_args) for a, n in AGENTS]
            ready = [read_json_line(p, 600, poll_s=0.5) for p in procs]
            start_s = time.perf_counter() - t0
            with StatusWatcher(cfg, name) as watch, AgentClient(cfg, name, timeout_s=120) as client:
                start, goal = _pair(grid.shape)
                dry = client.query(names[0], start, goal, min_seq=svc.seq, with_path=False)
                for scen, (req, undo) in scenarios(grid).items():
                    if only and scen not in only:
                        continue
                    samples = []
                    for i in range(repeat + 1):
                        time.sleep(rest_s)  # the agents' tile restores after the undo end
                        op = parse_update_request(req)
                        t_start = time.perf_counter()
                        cs = svc.apply(op)
                        t_pub = time.perf_counter()
                        seen = watch.wait_for(names, cs.seq, timeout_s=120)
                        t_vis = max(seen.values())
                        r = client.query(names[0], start, goal, min_seq=cs.seq, with_path=False)
                        t_q = time.perf_counter()
                        timing = dict(svc.last_update_timing)
                        agent_ms = [watch.latest[n]["last_update_ms"] for n in names]
                        if i:
                            samples.append({
                                "sql_commit_ms": timing["apply_ms"],
                                "publish_ms": timing["encode_ms"] + timing["publish_ms"],
                                "agent_apply_ms": max(agent_ms),
                                "store_ms": 1000 * (t_pub - t_start),
                                "visible_ms": 1000 * (t_vis - t_pub),
                                "update_query_ms": 1000 * (t_q - t_start),
                                "query_ms": r["path"]["query_ms"],
                                "cost": r["path"]["cost"], "nodes": len(cs.nodes),
                                "cells": len(cs.cells)})
                        cs_undo = svc.apply(parse_update_request(undo))
                        watch.wait_for(names, cs_undo.seq, timeout_s=120)
                    row = {"map": name, "scenario": scen, "repeats": len(samples)}
                    for k in ("sql_commit_ms", "publish_ms", "store_ms", "visible_ms",
                              "agent_apply_ms", "update_query_ms", "query_ms"):
                        row[k] = round(statistics.median(s[k] for s in samples), 3)
                    row["node_rows"] = samples[0]["nodes"]
                    row["cell_rows"] = samples[0]["cells"]
                    row["dry_cost"] = dry["path"]["cost"]
                    row["cost"] = samples[0]["cost"]
                    rows.append(row)
                    print(_line(row), file=sys.stderr)
                if queries:
                    script = [v for k, v in scenarios(grid).items() if not only or k in only]
                    after = queries_each(client, watch, svc, pairs, script, queries)
                    for (a, _), p in zip(AGENTS, procs):
                        after[a]["memory"] = process_memory_mb(p.pid)
                        after[a]["resident_by_mapping"] = resident_by_mapping(p.pid)
                    after["service"] = {"memory": process_memory_mb(os.getpid())}
                    after["total_rss_mb"] = sum(v["memory"].get("rss_mb", 0.0)
                                                for v in after.values())
                    print(_memory_line(name, after), file=sys.stderr)
        finally:
            for p in procs:
                stop_process(p)
    return {"map": name, "grid": list(grid.shape), "agents_start_s": round(start_s, 2),
            "landmarks": [bool(r.get("landmarks")) for r in ready], "rows": rows,
            "after_queries": after}


def _memory_line(name: str, after: dict) -> str:
    parts = []
    for who, v in after.items():
        if not isinstance(v, dict):
            continue
        m = v["memory"]
        q = f"{v['queries']} queries, median {v['ms']['median']:.1f} ms, " if "queries" in v else ""
        parts.append(f"{who}: {q}RSS {m.get('rss_mb', 0):.0f} MB (PSS {m.get('pss_mb', 0):.0f}, "
                     f"anonymous {m.get('anon_mb', 0):.0f}, peak {m.get('peak_rss_mb', 0):.0f})")
    return f"{name} after the queries: " + "; ".join(parts) + \
        f"; total RSS {after['total_rss_mb']:.0f} MB"


def bench_in_process(name: str, store: Path, repeat: int, n_pairs: int,
                     refresh: bool = False) -> dict:
    """Update + query in one process, as ``hophy bench all`` replans: store update
    (``Updater.apply``), ``Planner.apply``, then ``n_pairs`` stratified queries.  Per scenario
    the first application is "cold" (a context the planner never saw: its rates and cost
    tiles are computed by the queries) and the next ``repeat`` are "warm" (the same context
    again, undone in between).  With ``refresh`` the planner rebuilds its landmark tables on
    the new costs after the cold application (``Planner.refresh_landmarks``, timed), so the
    warm applications find that context's tables already made."""
    import numpy as np
    from shapely.geometry import box

    from agents.costmodel import MLPCostModel
    from hophy_store.store import open_store
    from hophy_store.updates import Block, Clear, Rain, Updater
    from planner import Planner
    from planner.pairs import stratified_pairs

    if str(Path(__file__).resolve().parent) not in sys.path:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
    from harness import copy_store  # the writable store copy of the paper harness

    tmp = Path(tempfile.mkdtemp(prefix="hophy-replan-ip-"))
    rows = []
    try:
        copy = copy_store(store, tmp)
        with open_store(copy, write=True) as st:
            up = Updater(st)
            planner = Planner(st, MLPCostModel(), AGENTS[0][0])
            planner.costs.ensure_all()
            ok = planner.inputs.valid & np.isin(planner.inputs.landcover,
                                                planner.agent.allowed_codes)
            pairs = stratified_pairs(ok, n_pairs, 0)
            for p in pairs:  # warm: dry queries, as after a planner's start
                planner.query(tuple(p[:2]), tuple(p[2:]))
            x0, y0, x1, y1 = st.grid.bounds()
            cx, cy, dx, dy = (x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) / 10, (y1 - y0) / 10
            w40, h40 = 0.2 * (x1 - x0), 0.2 * (y1 - y0)  # 40 % of each side, centred
            scen = [("light rain", Rain("light"), Clear("rain")),
                    ("medium rain", Rain("medium"), Clear("rain")),
                    ("area rain", Rain("light", area=box(cx - w40, cy - h40, cx + w40, cy + h40)),
                     Clear("rain")),
                    ("blocked", Block(box(cx - dx, cy - dy, cx + dx, cy + dy)), Clear("block"))]
            for label, op, undo in scen:
                for i in range(repeat + 1):
                    t0 = time.perf_counter()
                    cs = up.apply(op)
                    t1 = time.perf_counter()
                    planner.apply(cs)
                    t2 = time.perf_counter()
                    q = [planner.query(tuple(p[:2]), tuple(p[2:])).query_ms for p in pairs]
                    rows.append({"map": name, "scenario": label, "cold": i == 0,
                                 "store_ms": 1000 * (t1 - t0), "apply_ms": 1000 * (t2 - t1),
                                 "first_query_ms": q[0], "mean_query_ms": float(np.mean(q)),
                                 "median_query_ms": float(np.median(q))})
                    if refresh and i == 0 and planner.landmarks is not None:
                        t3 = time.perf_counter()
                        planner.refresh_landmarks(wait=True)
                        rows[-1]["refresh_s"] = time.perf_counter() - t3
                    planner.apply(up.apply(undo))
    finally:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    out = []
    for label in dict.fromkeys(r["scenario"] for r in rows):
        for cold in (True, False):
            sel = [r for r in rows if r["scenario"] == label and r["cold"] == cold]
            if not sel:
                continue
            row = {"map": name, "scenario": label, "cold": cold, "repeats": len(sel),
                   "pairs": n_pairs}
            for k in ("store_ms", "apply_ms", "first_query_ms", "mean_query_ms",
                      "median_query_ms"):
                row[k] = round(statistics.median(r[k] for r in sel), 2)
            if any("refresh_s" in r for r in sel):
                row["refresh_s"] = round(max(r.get("refresh_s", 0.0) for r in sel), 2)
            row["update_ms"] = round(row["store_ms"] + row["apply_ms"], 2)
            row["update_plus_mean_query_ms"] = round(row["update_ms"] + row["mean_query_ms"], 2)
            out.append(row)
    return {"map": name, "rows": out}


IP_HEADER = (f"{'map':<10} {'scenario':<12} {'ctx':<5} {'store ms':>9} {'apply ms':>9}"
             f" {'update ms':>10} {'1st query':>10} {'mean query':>11} {'upd+mean q':>11}"
             f" {'refresh s':>9}")


def _ip_line(r: dict) -> str:
    return (f"{r['map']:<10} {r['scenario']:<12} {'cold' if r['cold'] else 'warm':<5}"
            f" {r['store_ms']:>9.1f} {r['apply_ms']:>9.1f} {r['update_ms']:>10.1f}"
            f" {r['first_query_ms']:>10.1f} {r['mean_query_ms']:>11.1f}"
            f" {r['update_plus_mean_query_ms']:>11.1f}"
            f" {r['refresh_s'] if 'refresh_s' in r else float('nan'):>9.1f}")


HEADER = (f"{'map':<10} {'scenario':<19} {'sql+commit':>10} {'publish':>8} {'store ms':>9}"
          f" {'visible ms':>10} {'agent apply':>11} {'query ms':>9} {'upd+query':>10} {'nodes':>6}")


def _line(r: dict) -> str:
    return (f"{r['map']:<10} {r['scenario']:<19} {r['sql_commit_ms']:>10.2f}"
            f" {r['publish_ms']:>8.2f} {r['store_ms']:>9.2f} {r['visible_ms']:>10.2f}"
            f" {r['agent_apply_ms']:>11.1f} {r['query_ms']:>9.1f} {r['update_query_ms']:>10.1f}"
            f" {r['node_rows']:>6}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", nargs="+", default=["gardiner"])
    ap.add_argument("--repeat", type=int, default=5, help="timed repeats per scenario")
    ap.add_argument("--landmarks", type=int, default=0,
                    help="prepare N ALT landmarks per agent and let agents use them")
    ap.add_argument("--scenarios", nargs="+", choices=list(SCENARIOS),
                    help="run only these scenarios (default: all)")
    ap.add_argument("--store-dir", type=Path, help="cache built stores here (default: temp)")
    ap.add_argument("--out", type=Path, help="write results as JSON here")
    ap.add_argument("--queries", type=int, default=0, metavar="N",
                    help="then ask each agent N queries across the scenarios' contexts and "
                         "report the service's and agents' resident memory")
    ap.add_argument("--rest", type=float, default=1.0, metavar="S",
                    help="seconds between an undo visible in both agents and the next timed "
                         "update (the agents restore tiles after reporting a seq; 0: at once)")
    ap.add_argument("--context-landmarks", type=int, default=None, metavar="N",
                    help="the agents' --context-landmarks (default: theirs, 8 where they "
                         "take at most 300 MB; 0: none)")
    ap.add_argument("--in-process", action="store_true",
                    help="update + query in one process (no bus), cold and warm contexts")
    ap.add_argument("--pairs", type=int, default=10, help="queries per update (--in-process)")
    ap.add_argument("--refresh", action="store_true",
                    help="--in-process: rebuild the landmark tables after each cold update "
                         "(timed), so warm updates reuse that context's tables")
    args = ap.parse_args(argv)
    from hophy_store.malloc import tune_malloc

    tune_malloc()  # the service runs in this process: set up as `hophy serve` sets itself
    if args.in_process:
        return _main_in_process(args)
    store_dir = args.store_dir or Path(tempfile.mkdtemp(prefix="hophy-replan-"))
    store_dir.mkdir(parents=True, exist_ok=True)
    results = []
    print(HEADER, file=sys.stderr)
    for name in args.maps:
        store = ensure_store(name, store_dir, args.landmarks)
        results.append(bench_map(name, store, args.repeat, store if args.landmarks else None,
                                 args.scenarios, args.queries, args.rest,
                                 [] if args.context_landmarks is None
                                 else ["--context-landmarks", str(args.context_landmarks)]))
    gates = {}
    for m in results:
        if m["map"] == "gardiner":
            light = next((r for r in m["rows"] if r["scenario"] == "light rain"), None)
            if light is not None:
                gates = {"store_ms_light_rain_gardiner": light["sql_commit_ms"],
                         "visible_ms_light_rain_gardiner": light["visible_ms"]}
    out = {"benchmark": "replan", "goals": GOALS, "measured": gates,
           "met": {k: gates[k] <= v for k, v in GOALS.items() if k in gates},
           "maps": results, "repeat": args.repeat, "landmarks": args.landmarks,
           "context_landmarks": args.context_landmarks,
           "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                       "load": os.getloadavg()}}
    print("\n".join([HEADER] + [_line(r) for m in results for r in m["rows"]]))
    for m in results:
        if m.get("after_queries"):
            print(_memory_line(m["map"], m["after_queries"]))
    print(json.dumps({"measured": gates, "met": out["met"]}))
    if args.out:
        args.out.write_text(json.dumps(out, indent=2))
    return 0


def _main_in_process(args: argparse.Namespace) -> int:
    store_dir = args.store_dir or Path(tempfile.mkdtemp(prefix="hophy-replan-"))
    store_dir.mkdir(parents=True, exist_ok=True)
    results = []
    print(IP_HEADER, file=sys.stderr)
    for name in args.maps:
        store = ensure_store(name, store_dir, args.landmarks)
        res = bench_in_process(name, store, args.repeat, args.pairs, args.refresh)
        for r in res["rows"]:
            print(_ip_line(r), file=sys.stderr)
        results.append(res)
    print("\n".join([IP_HEADER] + [_ip_line(r) for m in results for r in m["rows"]]))
    out = {"benchmark": "replan-in-process", "maps": results, "repeat": args.repeat,
           "pairs": args.pairs, "machine": {"python": platform.python_version(),
                                            "cpus": os.cpu_count(), "load": os.getloadavg()}}
    if args.out:
        args.out.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
