"""The moments users meet the planner in: a cold process, the first queries after a start, and
each context right after its change, for a context the planner has never seen.

Measured on one map and agent (default zion-fine, jackal), each part in a fresh process:

- **cold**: a new process imports HOPHY, opens the store, makes a planner and answers one
  corner-to-corner query (imports timed apart); ``hophy query`` for the same pair (wall
  time of the whole command); an agent process, from its start to its first answer over
  the bus.
- **contexts**: one process makes a planner and, with no warm-up, asks the same seeded pairs
  (a third each short, medium, long, in the largest strongly connected component) in the
  dry state, then right after each change is applied: light rain, clear, medium rain,
  clear, medium rain over the west half, clear, a blockage wall across the middle, clear.
  Every change is new to that planner.  Every answer is checked against the plain octile
  full-grid oracle on the same costs (run after, untimed), and the oracle's own times are
  the baseline of the ratio.
- **warm**: the same process after every tile is scored, dry again, the pairs asked twice
  (the best case: a context it has seen, every cost ready).
- **settled** (by default, ``--context-landmarks N`` or ``--refresh``): after a change that
  raises costs the planner computes N landmarks on the new costs in the background
  (``PlannerConfig.context_landmarks``, 8 by default, none on large grids; the agent
  gets ``--context-landmarks N`` too) or rebuilds every table (``refresh_landmarks=True``).
  Right after the change the pairs are asked while that runs; then the benchmark waits for it and asks them again, with
  the seconds from the change to the new bounds being in use (the clears, and a context
  whose as-built tables are exact for it, compute nothing).

Prints a table and writes JSON with medians, p95, worst cases, the ratio to the oracle and
the memory (resident, peak, bytes per cell of each structure)::

    python benchmarks/bench_contexts.py --map zion-fine --pairs 21 --out results/contexts.json
    hophy bench contexts --map gardiner --pairs 21
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np


ROOT = Path(__file__).resolve().parents[1]
#: The issue's goals, quoted beside the figures (ms unless named otherwise).
GOALS = {"cold_first_answer_s": 1.5, "cli_query_wall_s": 3.0, "agent_first_answer_s": 3.0,
         "every_query_ms": 150.0, "warm_median_ms": 10.0, "warm_p95_ms": 60.0,
         "context_median_ms": 15.0, "context_p95_ms": 80.0}


# -- shared helpers ------------------------------------------------------------------------------

def stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms, dtype=np.float64)
    if a.size == 0:
        return {}
    return {"n": int(a.size), "median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max()), "mean": float(a.mean())}


def rss_mb() -> dict[str, float]:
    """Resident and peak resident memory of this process (MB), from /proc."""
    out = {}
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(("VmRSS:", "VmHWM:")):
                out["rss_mb" if line.startswith("VmRSS") else "peak_rss_mb"] = \
                    int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return out


def ensure_store(map_name: str, store_dir: Path, landmarks: int) -> Path:
    """The benchmark store (built once with the default `hophy build` steps)."""
    path = store_dir / f"{map_name}.duckdb"
    if not path.exists():
        store_dir.mkdir(parents=True, exist_ok=True)
        print(f"[{map_name}] building the store (hophy build) …", file=sys.stderr, flush=True)
        subprocess.run([sys.executable, "-m", "hophy.cli", "build", "--map", map_name,
                        "--store", str(path), "--landmarks", str(landmarks), "--quiet"],
                       check=True, cwd=ROOT)
    return path


def context_script(grid: Any) -> list[tuple[str, dict]]:
    """(name, update request) in the order they are applied."""
    from harness import area_lonlat  # imports the planner: not at module level (cold timing)

    wall = area_lonlat(grid, (0.2, 0.49, 0.8, 0.51))  # a band across the middle, open at both ends
    return [("light rain", {"op": "rain", "level": "light"}),
            ("clear (light)", {"op": "clear", "what": "rain"}),
            ("medium rain", {"op": "rain", "level": "medium"}),
            ("clear (medium)", {"op": "clear", "what": "rain"}),
            ("medium rain, west half", {"op": "rain", "level": "medium",
                                        "area": area_lonlat(grid, (0.0, 0.0, 0.5, 1.0))}),
            ("clear (west half)", {"op": "clear", "what": "rain"}),
            ("blockage wall", {"op": "block", "area": wall}),
            ("clear (blockage)", {"op": "clear", "what": "block"})]


def pairs_in_largest_scc(planner: Any, n: int, seed: int) -> tuple[np.ndarray, tuple, tuple]:
    """``n`` stratified pairs inside the strongly connected component of the map's most
    central usable cell (on the planner's current costs), and the component's two cells
    nearest opposite corners (the corner-to-corner pair)."""
    from planner.kernels.matrix import reachable
    from planner.pairs import stratified_pairs

    planner.costs.ensure_all()
    h, w = planner.grid.shape
    ok = planner.inputs.valid & ~planner.inputs.blocked
    rr, cc = np.nonzero(ok)
    i = int(np.argmin((rr - h / 2) ** 2 + (cc - w / 2) ** 2))
    s = int(rr[i]) * w + int(cc[i])
    costs = planner.costs.costs
    scc = (reachable(costs, h, w, s, False) & reachable(costs, h, w, s, True)).reshape(h, w)
    pairs = stratified_pairs(scc, n, seed)
    rr, cc = np.nonzero(scc)
    a, b = int(np.argmin(rr + cc)), int(np.argmax(rr + cc))
    return pairs, (int(rr[a]), int(cc[a])), (int(rr[b]), int(cc[b]))


def _finite(x: float | None) -> bool:
    return x is not None and bool(np.isfinite(x))


def _same_cost(a: float | None, b: float | None) -> bool:
    """Equal optimal costs (summation order aside); no path on both sides counts as equal."""
    if not (_finite(a) and _finite(b)):
        return _finite(a) == _finite(b)
    return abs(a - b) <= 1e-9 * max(b, 1.0)


# -- child processes -----------------------------------------------------------------------------

def child_cold(store: str, agent: str, start: list[int], goal: list[int]) -> dict:
    """A new process: imports, store + planner, one query (the caller spawned us)."""
    t0 = time.perf_counter()
    from agents.costmodel import MLPCostModel
    from planner import Planner
    t1 = time.perf_counter()
    planner = Planner(store, MLPCostModel(), agent)
    t2 = time.perf_counter()
    r = planner.query(tuple(start), tuple(goal))
    t3 = time.perf_counter()
    return {"imports_s": t1 - t0, "planner_s": t2 - t1, "query_s": t3 - t2,
            "first_answer_s": t3 - t1, "status": str(r.status), "cost": r.cost,
            "strategy": r.stats.get("strategy"), **rss_mb()}


def child_contexts(store: str, agent: str, n_pairs: int, seed: int,
                   active_landmarks: int | None = None, refresh: bool | None = None,
                   context_landmarks: int | None = None, timeline: float = 0.0) -> dict:
    """One process: the pairs from start, after each change, then warm; with the oracle.
    ``timeline`` (seconds, 0: off): while a change's background work runs, the pairs are
    asked over and over, one every ``timeline`` seconds, each answer kept with its time
    since the change and the tables it was searched with.
    ``active_landmarks`` and ``context_landmarks``: the planner's ``PlannerConfig`` values
    (its defaults when None); ``refresh``: ``PlannerConfig.refresh_landmarks`` (None: context
    tables where they fit; True: every table rebuilt in a thread at each change; False: none).  Background work started by a change is waited for after the pairs, and the
    pairs are asked again once its bounds are in use (``settled``)."""
    from agents.costmodel import MLPCostModel
    from hophy_store.service import parse_update_request
    from hophy_store.store import open_store
    from hophy_store.updates import Updater
    from planner import Planner

    from planner import PlannerConfig

    model = MLPCostModel()
    options: dict[str, Any] = {"refresh_landmarks": refresh}
    if active_landmarks is not None:
        options["active_landmarks"] = active_landmarks
    if context_landmarks is not None:
        options["context_landmarks"] = context_landmarks
    config = PlannerConfig(**options)
    t = time.perf_counter()
    planner = Planner(store, model, agent, config=config)
    start_s = time.perf_counter() - t
    # the pairs come from a second planner, so the measured one starts cold
    probe = Planner(store, model, agent, landmarks=None)
    pairs, _, _ = pairs_in_largest_scc(probe, n_pairs, seed)
    oracle = probe  # octile full-grid A*, on its own copy of the same costs

    def tables_in_use() -> str | None:
        """The tables searched with: their level ("context" with its landmark count, as
        context tables come in parts) and the context landmarks beside them."""
        ctx, tabs = planner.context_set, planner.landmarks
        level = planner.landmark_level
        if level == "context" and tabs is not None:
            level = f"context{tabs.n_landmarks}"
        return level if ctx is None else f"{level}+{ctx.n_landmarks}"

    def ask(label: str, after_queries: Any = None) -> dict:
        rows = []
        for sr, sc, gr, gc in pairs:
            s, g = (int(sr), int(sc)), (int(gr), int(gc))
            r = planner.query(s, g)
            rows.append({"ms": r.query_ms, "status": str(r.status), "cost": r.cost,
                         "strategy": r.stats.get("strategy"), "tables": tables_in_use()})
        in_use = tables_in_use()
        if after_queries is not None:
            after_queries()  # before the oracle's untimed queries share the machine
        for row, (sr, sc, gr, gc) in zip(rows, pairs):
            o = oracle.query((int(sr), int(sc)), (int(gr), int(gc)), method="astar",
                             heuristic="octile")
            row["oracle_ms"] = o.query_ms
            row["oracle_cost"] = o.cost
            row["oracle_status"] = str(o.status)
        exact = all(r["status"] == r["oracle_status"] and _same_cost(r["cost"], r["oracle_cost"])
                    for r in rows)
        have = [r for r in rows if _finite(r["oracle_cost"]) and _finite(r["cost"])]
        ratio = [r["oracle_ms"] / max(r["ms"], 1e-6) for r in have]
        out = {"context": label, "ms": stats([r["ms"] for r in rows]),
               "first_ms": rows[0]["ms"], "oracle_ms": stats([r["oracle_ms"] for r in rows]),
               "ratio_median": float(np.median(ratio)) if ratio else None,
               "exact": bool(exact), "with_path": len(have), "rows": rows,
               "landmarks": in_use, **rss_mb()}
        print(f"  {label:<24} median {out['ms']['median']:8.1f}  p95 {out['ms']['p95']:8.1f}  "
              f"max {out['ms']['max']:8.1f} ms  exact={exact}  tables={out['landmarks']}",
              file=sys.stderr, flush=True)
        return out

    results = [ask("dry, from start")]
    with open_store(store, write=True) as st:
        up = Updater(st)
        for label, request in context_script(planner.grid):
            cs = up.apply(parse_update_request(request))
            t = time.perf_counter()
            planner.apply(cs)
            apply_ms = 1000 * (time.perf_counter() - t)
            oracle.apply(cs)
            settle: dict[str, float] = {}
            line: list[dict] = []

            def wait_for_background() -> None:
                """Background bounds started by the change or by the queries after it (the
                first whole-grid search starts context landmarks): wait, and time them."""
                worker = planner._refresh_thread
                if worker is not None and worker.is_alive():
                    tick = time.perf_counter()
                    while timeline and worker.is_alive():
                        for i, (sr, sc, gr, gc) in enumerate(pairs):
                            r = planner.query((int(sr), int(sc)), (int(gr), int(gc)))
                            line.append({"t_s": time.perf_counter() - t, "ms": r.query_ms,
                                         "pair": i, "cost": r.cost, "tables": tables_in_use()})
                            tick += timeline  # paced like an agent replanning, so the work
                            worker.join(max(0.0, tick - time.perf_counter()))  # gets cores
                            if not worker.is_alive():
                                break
                    worker.join()
                    settle["s"] = time.perf_counter() - t

            res = ask(label, wait_for_background)
            res["apply_ms"] = apply_ms
            res["stages"] = [list(x) for x in planner.context_stages]
            if line:
                res["timeline"] = timeline_phases(line)
                res["timeline_exact"] = all(
                    _same_cost(x["cost"], res["rows"][x["pair"]]["cost"]) for x in line)
            if settle:
                res["settle_s"] = settle["s"]
                settled = ask(f"{label}, settled")
                res["settled_ms"] = settled["ms"]
                res["settled_landmarks"] = settled["landmarks"]
                res["settled_exact"] = settled["exact"]
            results.append(res)
    planner.costs.ensure_all()  # the best case: every tile scored, a context seen
    ask("warm dry (pre-scored)")
    warm = ask("warm dry (pre-scored), again")
    warm["context"] = "warm dry"
    results.append(warm)
    return {"planner_start_s": start_s, "contexts": results, "memory": memory(planner, store),
            **rss_mb()}


def timeline_phases(line: list[dict]) -> list[dict]:
    """The answers asked while background work ran, grouped by the tables they were searched
    with, in the order those came into use: when each phase began, its count and times."""
    phases: list[dict] = []
    for x in line:
        if not phases or phases[-1]["tables"] != x["tables"]:
            phases.append({"tables": x["tables"], "from_s": x["t_s"], "ms": []})
        phases[-1]["ms"].append(x["ms"])
    return [{"tables": ph["tables"], "from_s": ph["from_s"], **stats(ph["ms"])}
            for ph in phases]


def memory(planner: Any, store: str) -> dict:
    """Bytes per cell of each structure the planner holds or reads."""
    n = planner.grid.n_cells
    out: dict[str, float] = {"cells": n}
    out["store_file_b_per_cell"] = os.path.getsize(store) / n
    from planner.landmarks import tables_dir

    d = tables_dir(store)
    if d.is_dir():
        out["tables_on_disk_b_per_cell"] = sum(p.stat().st_size for p in d.iterdir()) / n
    # the costs are the one layout the searches read
    out["costs_b_per_cell"] = planner.costs.costs.nbytes / n
    ws = getattr(planner, "_bidir", None)
    if ws is not None:  # per side: lists of one array each
        arrays = [a for v in vars(ws).values() for a in (v if isinstance(v, list) else [v])
                  if isinstance(a, np.ndarray)]
        out["bidir_workspace_b_per_cell"] = sum(a.nbytes for a in arrays) / n
    return out


def process_memory_mb(pid: int) -> dict[str, float]:
    """Resident memory of process ``pid`` (MB): RSS, PSS (shared file pages split among the
    processes mapping them), anonymous, file-backed and shared-memory resident (context
    landmarks a child process computed live in shared memory), and the peak RSS."""
    out: dict[str, float] = {}
    keys = {"Rss:": "rss_mb", "Pss:": "pss_mb", "Anonymous:": "anon_mb"}
    status = {"VmHWM:": "peak_rss_mb", "RssFile:": "file_mb", "RssShmem:": "shmem_mb"}
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            k = line.split()[0] if line.strip() else ""
            if k in keys:
                out[keys[k]] = int(line.split()[1]) / 1024.0
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            k = line.split()[0] if line.strip() else ""
            if k in status:
                out[status[k]] = int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return out


def resident_by_mapping(pid: int, top: int = 12) -> list[dict[str, Any]]:
    """The ``top`` largest resident mappings of process ``pid`` (from ``/proc/PID/smaps``):
    each file's name, or ``[anon <size>]`` for an anonymous mapping (a numpy array of that
    many MB), with its size, resident and anonymous MB.  Mappings of one name are summed."""
    rows: dict[str, list[float]] = {}
    name = ""
    try:
        text = Path(f"/proc/{pid}/smaps").read_text()
    except OSError:
        return []
    size = 0.0
    for line in text.splitlines():
        head = line.split()
        if not head:
            continue
        if "-" in head[0] and not head[0].endswith(":"):  # a mapping's first line
            lo, hi = (int(x, 16) for x in head[0].split("-"))
            size = (hi - lo) / 2**20
            name = Path(head[5]).name if len(head) > 5 else f"[anon {size:.0f} MB]"
            rows.setdefault(name, [0.0, 0.0, 0.0])[0] += size
        elif head[0] == "Rss:":
            rows[name][1] += int(head[1]) / 1024.0
        elif head[0] == "Anonymous:":
            rows[name][2] += int(head[1]) / 1024.0
    ranked = sorted(rows.items(), key=lambda kv: -kv[1][1])[:top]
    return [{"mapping": k, "size_mb": round(v[0], 1), "rss_mb": round(v[1], 1),
             "anon_mb": round(v[2], 1)} for k, v in ranked]


def child_agent(store: str, agent: str, start: list[int], goal: list[int],
                pairs: list[list[int]] | None = None, script: list | None = None,
                queries: int = 100, context_landmarks: int | None = None,
                refresh: bool | None = None) -> dict:
    """A store service, then an agent process timed from its start to its first answer; then
    ``queries`` queries over the bus across the first contexts of the script (each change sent
    through the service, the pairs asked once the agent has applied it), and the agent's
    resident memory after them.  ``context_landmarks``: ``hophy agent --context-landmarks``
    (its default when None); ``refresh`` False: ``--no-refresh-landmarks``."""
    from agents.process import AgentClient
    from hophy_store.bus_config import BusConfig, free_tcp_endpoint
    from hophy_store.service import StoreService, parse_update_request

    from harness import read_json_line, stop_process

    ep = free_tcp_endpoint()
    svc = StoreService(store, BusConfig(mode="router", listen=(ep,)), heartbeat_s=0.5)
    svc.open()
    t0 = time.perf_counter()
    extra = [] if context_landmarks is None else ["--context-landmarks", str(context_landmarks)]
    if refresh is not None:
        extra.append("--refresh-landmarks" if refresh else "--no-refresh-landmarks")
    proc = subprocess.Popen([sys.executable, "-m", "hophy.cli", "agent", "--connect", ep,
                             "--map", svc.map_name, "--agent", agent, "--json", *extra], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        ready = read_json_line(proc, 120)
        ready_s = time.perf_counter() - t0
        with AgentClient(BusConfig(mode="client", connect=(ep,)), svc.map_name,
                         timeout_s=120) as c:
            r = c.query(agent, tuple(start), tuple(goal), with_path=False, wait_s=120)
        first_s = time.perf_counter() - t0
        with AgentClient(BusConfig(mode="client", connect=(ep,)), svc.map_name,
                         timeout_s=120) as c:
            t = time.perf_counter()
            c.query(agent, tuple(start), tuple(goal), with_path=False)
            second_ms = 1000 * (time.perf_counter() - t)
            after = _queries_across_contexts(c, svc, agent, pairs or [], script or [],
                                             queries, parse_update_request)
            after.update(process_memory_mb(proc.pid))
            settled = _settled_agent(c, BusConfig(mode="client", connect=(ep,)), svc.map_name,
                                     agent, pairs or [], proc.pid)
    finally:
        stop_process(proc)
        svc.close()
    return {"ready_s": ready_s, "first_answer_s": first_s, "second_query_ms": second_ms,
            "status": r["path"]["status"], "seq": ready.get("seq"), "after_queries": after,
            "settled": settled}


def _settled_agent(client: Any, cfg: Any, map_name: str, agent: str,
                   pairs: list[list[int]], pid: int, timeout_s: float = 120.0) -> dict:
    """After the queries across contexts: wait until the agent reports context landmarks in
    use for the last context (its status), ask the pairs once more, and measure its memory
    with the set in use.  Empty when it reports none within ``timeout_s`` (configured off,
    or tables exact for the context)."""
    from agents.process import StatusWatcher

    t = time.perf_counter()
    with StatusWatcher(cfg, map_name) as w:
        while time.perf_counter() - t < timeout_s:
            w.wait_for([agent], 1, timeout_s=30)
            status = w.latest.get(agent, {})
            if (status.get("context_landmarks") or status.get("landmark_level") == "context") \
                    and not status.get("background"):
                break
            time.sleep(0.3)
        else:
            return {}
    waited = time.perf_counter() - t
    ms = []
    for sr, sc, gr, gc in pairs:
        t0 = time.perf_counter()
        client.query(agent, (int(sr), int(sc)), (int(gr), int(gc)), with_path=False, wait_s=120)
        ms.append(1000 * (time.perf_counter() - t0))
    return {"waited_s": waited, "context_landmarks": status["context_landmarks"],
            "landmark_level": status.get("landmark_level"),
            "stages": status.get("context_stages", []),
            "ms": stats(ms), **process_memory_mb(pid)}


def _queries_across_contexts(client: Any, svc: Any, agent: str, pairs: list[list[int]],
                             script: list, n: int, parse: Any) -> dict:
    """Ask ``n`` queries of the agent, moving to the ``script``'s next context (sent through
    the service) every ``len(pairs)`` queries; returns their count, times (ms, client side)
    and contexts."""
    if not pairs or not script or n <= 0:
        return {"queries": 0}
    ms, used = [], []
    i = 0
    while i < n:
        label, request = script[len(used) % len(script)]
        seq = svc.apply(parse(request)).seq
        used.append(label)
        for sr, sc, gr, gc in pairs:
            if i >= n:
                break
            t = time.perf_counter()
            got = client.query(agent, (int(sr), int(sc)), (int(gr), int(gc)), with_path=False,
                               wait_s=120, min_seq=seq)
            ms.append(1000 * (time.perf_counter() - t))
            if got["path"]["status"] not in ("EXACT", "NO_PATH"):
                raise RuntimeError(f"agent answered {got['path']['status']} in {label}")
            i += 1
    return {"queries": len(ms), "ms": stats(ms), "contexts": used}


def _work_copy(store: Path, work: Path) -> Path:
    """A copy of the store file that updates may change, beside the same tables and bank (a
    symlink to the store's ``.alt`` folder)."""
    import shutil

    shutil.copy(store, work)
    alt = Path(str(store) + ".alt")
    work_alt = Path(str(work) + ".alt")
    if alt.is_dir() and not work_alt.exists():
        work_alt.symlink_to(alt.resolve(), target_is_directory=True)
    return work


def _spawn_child(kind: str, payload: dict) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", kind, json.dumps(payload)],
                         cwd=ROOT, capture_output=True, text=True)
    sys.stderr.write(out.stderr)
    if out.returncode != 0:
        raise RuntimeError(f"{kind} child failed ({out.returncode})")
    return json.loads(out.stdout.strip().splitlines()[-1])


# -- the run -------------------------------------------------------------------------------------

def run(map_name: str, agent: str, n_pairs: int, seed: int, store_dir: Path,
        landmarks: int, skip_agent: bool = False, active_landmarks: int | None = None,
        refresh: bool | None = None, context_landmarks: int | None = None,
        timeline: float = 0.0) -> dict:
    from agents.costmodel import MLPCostModel
    from planner import Planner

    store = ensure_store(map_name, store_dir, landmarks)
    probe = Planner(str(store), MLPCostModel(), agent, landmarks=None)
    pairs, corner_a, corner_b = pairs_in_largest_scc(probe, 20, seed)
    script = context_script(probe.grid)
    del probe
    pair = {"store": str(store), "agent": agent, "start": list(corner_a), "goal": list(corner_b)}
    print(f"[{map_name}] cold process, corner to corner {corner_a} -> {corner_b}",
          file=sys.stderr, flush=True)
    cold = _spawn_child("cold", pair)
    t = time.perf_counter()
    q = subprocess.run([sys.executable, "-m", "hophy.cli", "query", str(store), "--agent", agent,
                        "--start", f"{corner_a[1]},{corner_a[0]}",
                        "--goal", f"{corner_b[1]},{corner_b[0]}", "--json"],
                       cwd=ROOT, capture_output=True, text=True)
    cli_wall = time.perf_counter() - t
    cli = json.loads(q.stdout.strip().splitlines()[-1]) if q.returncode == 0 else {}
    agent_res = None
    if not skip_agent:
        print(f"[{map_name}] agent process: first answer, then 100 queries across contexts",
              file=sys.stderr, flush=True)
        agent_store = _work_copy(store, store_dir / f"{map_name}.agent.duckdb")
        try:
            agent_res = _spawn_child("agent", {**pair, "store": str(agent_store),
                                               "pairs": pairs.tolist(), "script": script,
                                               "context_landmarks": context_landmarks,
                                               "refresh": refresh})
        finally:
            agent_store.unlink(missing_ok=True)
            Path(str(agent_store) + ".wal").unlink(missing_ok=True)
    work = _work_copy(store, store_dir / f"{map_name}.contexts.duckdb")
    print(f"[{map_name}] contexts, {n_pairs} pairs after each change", file=sys.stderr,
          flush=True)
    try:
        ctx = _spawn_child("contexts", {"store": str(work), "agent": agent, "n_pairs": n_pairs,
                                        "seed": seed, "active_landmarks": active_landmarks,
                                        "refresh": refresh,
                                        "context_landmarks": context_landmarks,
                                        "timeline": timeline})
    finally:
        work.unlink(missing_ok=True)
        Path(str(work) + ".wal").unlink(missing_ok=True)
    return {"map": map_name, "agent": agent, "pairs": n_pairs, "seed": seed,
            "corner_pair": [list(corner_a), list(corner_b)], "cold": cold,
            "cli_query": {"wall_s": cli_wall, "query_ms": cli.get("query_ms"),
                          "status": cli.get("status")},
            "agent_process": agent_res, **ctx}


def table(r: dict) -> str:
    lines = [f"{r['map']} / {r['agent']}: {r['pairs']} pairs",
             f"  cold process: imports {r['cold']['imports_s']:.2f} s, then planner "
             f"{r['cold']['planner_s']:.2f} s + corner-to-corner query {r['cold']['query_s']:.2f} s "
             f"= {r['cold']['first_answer_s']:.2f} s (goal <= {GOALS['cold_first_answer_s']} s)",
             f"  hophy query, one pair: {r['cli_query']['wall_s']:.2f} s wall "
             f"(goal <= {GOALS['cli_query_wall_s']} s)"]
    if r.get("agent_process"):
        a = r["agent_process"]
        lines.append(f"  agent process: ready {a['ready_s']:.2f} s, first answer "
                     f"{a['first_answer_s']:.2f} s after its start, second query "
                     f"{a['second_query_ms']:.1f} ms (goal <= {GOALS['agent_first_answer_s']} s)")
        q = a.get("after_queries") or {}
        if q.get("queries"):
            lines.append(f"  agent after {q['queries']} queries across {len(q['contexts'])} "
                         f"contexts: median {q['ms']['median']:.1f} ms, p95 {q['ms']['p95']:.1f} "
                         f"ms (over the bus); resident {q.get('rss_mb', 0):.0f} MB, PSS "
                         f"{q.get('pss_mb', 0):.0f} MB, anonymous {q.get('anon_mb', 0):.0f} MB, "
                         f"shared memory {q.get('shmem_mb', 0):.0f} MB, peak "
                         f"{q.get('peak_rss_mb', 0):.0f} MB (goal <= 2700 MB)")
        st = a.get("settled") or {}
        if st:
            parts = ([f"{st.get('landmark_level')} tables"]
                     if st.get("landmark_level") == "context" else [])
            if st["context_landmarks"]:
                parts.append(f"{st['context_landmarks']} context landmarks")
            bounds = " and ".join(parts) or f"{st.get('landmark_level')} tables"
            lines.append(f"  agent with {bounds} in use "
                         f"({st['waited_s']:.1f} s later), the pairs again: median "
                         f"{st['ms']['median']:.1f} ms, p95 {st['ms']['p95']:.1f} ms; resident "
                         f"{st.get('rss_mb', 0):.0f} MB, anonymous {st.get('anon_mb', 0):.0f} "
                         f"MB, shared memory {st.get('shmem_mb', 0):.0f} MB (goal <= 2700 MB)")
    lines.append(f"  {'context':<26} {'median':>8} {'p95':>8} {'max':>8} {'first':>8} "
                 f"{'oracle med':>10} {'x oracle':>8} {'apply':>8}  exact  tables")
    for c in r["contexts"]:
        lines.append(f"  {c['context']:<26} {c['ms']['median']:8.1f} {c['ms']['p95']:8.1f} "
                     f"{c['ms']['max']:8.1f} {c['first_ms']:8.1f} {c['oracle_ms']['median']:10.1f} "
                     f"{(c['ratio_median'] or 0):8.1f} {c.get('apply_ms', 0):8.1f}  {c['exact']}"
                     f"  {c.get('landmarks')}")
    settled = [c for c in r["contexts"] if "settle_s" in c]
    if settled:
        lines.append(f"  {'settled (background bounds)':<26} {'median':>8} {'p95':>8} "
                     f"{'max':>8} {'after s':>8}")
        for c in settled:
            lines.append(f"  {c['context']:<26} {c['settled_ms']['median']:8.1f} "
                         f"{c['settled_ms']['p95']:8.1f} {c['settled_ms']['max']:8.1f} "
                         f"{c['settle_s']:8.1f}  {c.get('settled_landmarks')}")
            if c.get("stages"):
                lines.append("  " + " " * 26 + " in use: " + ", ".join(
                    f"{n} context {kind} after {s:.1f} s" for kind, n, s in c["stages"]))
    timed = [c for c in r["contexts"] if c.get("timeline")]
    if timed:
        lines.append(f"  {'while background work ran':<26} {'median':>8} {'p95':>8} "
                     f"{'max':>8} {'from s':>8} {'n':>5}  tables (exact)")
        for c in timed:
            for ph in c["timeline"]:
                lines.append(f"  {c['context']:<26} {ph['median']:8.1f} {ph['p95']:8.1f} "
                             f"{ph['max']:8.1f} {ph['from_s']:8.1f} {ph['n']:5d}  "
                             f"{ph['tables']} ({c['timeline_exact']})")
    m = r["memory"]
    lines.append("  memory: " + ", ".join(f"{k} {v:.1f}" for k, v in m.items() if k != "cells")
                 + f"; resident {r.get('rss_mb', 0):.0f} MB (peak {r.get('peak_rss_mb', 0):.0f} MB)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--child", nargs=2, metavar=("KIND", "JSON"), help=argparse.SUPPRESS)
    ap.add_argument("--map", default="zion-fine", help="shipped map (default: zion-fine)")
    ap.add_argument("--agent", default="jackal", help="agent type (default: jackal)")
    ap.add_argument("--pairs", type=int, default=21, help="query pairs per context (default: 21)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the pairs (default: 0)")
    ap.add_argument("--landmarks", type=int, default=32,
                    help="landmark tables of a store this builds (default: 32)")
    ap.add_argument("--active-landmarks", type=int, default=None, metavar="K",
                    help="landmarks that bound each query's cells in the contexts part "
                         "(default: the planner's, PlannerConfig.active_landmarks)")
    ap.add_argument("--no-agent", action="store_true", help="skip the agent-process part")
    ap.add_argument("--context-landmarks", type=int, default=None, metavar="N",
                    help="landmarks computed on each context's costs in the background "
                         "(PlannerConfig.context_landmarks; default: the planner's, 8 where "
                         "they take at most 300 MB; 0: none)")
    ap.add_argument("--refresh", action="store_true",
                    help="rebuild every landmark table on each context's costs at each change, "
                         "in a thread (PlannerConfig.refresh_landmarks=True), and ask the "
                         "pairs again once they are in use")
    ap.add_argument("--no-context-tables", action="store_true",
                    help="no context tables after the context landmarks "
                         "(PlannerConfig.refresh_landmarks=False; default: where they fit)")
    ap.add_argument("--timeline", type=float, default=0.0, metavar="S",
                    help="while each change's background work runs, ask the pairs over and "
                         "over, one every S seconds, and report the answers by the tables "
                         "they used (the queries share the cores with that work, so it "
                         "settles later; default 0: off)")
    ap.add_argument("--store-dir", default=str(ROOT / "results" / "stores"),
                    help="where the store is built or found (default: results/stores)")
    ap.add_argument("--out", default=str(ROOT / "results" / "contexts.json"),
                    help="JSON output (default: results/contexts.json)")
    a = ap.parse_args(argv)
    if a.child:
        kind, payload = a.child
        p = json.loads(payload)
        fn = {"cold": child_cold, "contexts": child_contexts, "agent": child_agent}[kind]
        print(json.dumps(fn(**p), default=float))
        return 0
    store_dir = Path(a.store_dir).resolve()  # children run in the repository root
    store_dir.mkdir(parents=True, exist_ok=True)
    if a.active_landmarks is not None and a.active_landmarks < 1:
        ap.error(f"--active-landmarks must be >= 1, got {a.active_landmarks}")
    res = run(a.map, a.agent, a.pairs, a.seed, store_dir, a.landmarks, skip_agent=a.no_agent,
              active_landmarks=a.active_landmarks,
              refresh=True if a.refresh else False if a.no_context_tables else None,
              context_landmarks=a.context_landmarks, timeline=a.timeline)
    res["meta"] = {"date": time.strftime("%Y-%m-%d %H:%M"), "load_avg_1min": os.getloadavg()[0],
                   "command": " ".join(sys.argv), "goals": GOALS}
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1, default=float))
    print(table(res))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
