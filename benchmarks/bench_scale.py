"""Scaling with the grid: build time, peak memory, bytes per cell on disk and query time
against cell count, over the shipped maps (default gardiner, zion, zion-fine, zion-xl).

    python benchmarks/bench_scale.py --maps gardiner,zion,zion-fine,zion-xl \\
        --store-dir /work/xlstores --out results/scale.json
    hophy bench scale --maps gardiner,zion --store-dir results/stores

Per map, each stage runs in a fresh child process, so each peak is that stage's own:

- **store**: ingest (``load_map``), the hierarchy (``build_hierarchy``) and the store write
  (``create_store``), with the shipped agents — what ``hophy_store.build`` does, with the
  peak resident memory read after each step (so the hierarchy's peak includes the ingest's);
- **bank**: the agent's cost bank (``prepare_cost_bank``);
- **tables**: its landmark tables (``prepare_landmarks``);
- **service**: a store service on the store, its resident memory (with its SQL worker) after
  it opens and after one follower's snapshot request;
- **query**: one planner (as an agent process holds it), its resident memory after start,
  then seeded pairs in the largest strongly connected component (``pairs_in_largest_scc``)
  asked once to warm up and once timed; every cost is checked against the plain octile
  full-grid A* oracle on the same costs.

Disk: the store file and, beside it in ``<store>.alt/``, the agent's landmark tables
(``<agent>.fwd/rev/quant``) and cost bank (``<agent>.costs.*``), in bytes per cell.

A store already in ``--store-dir`` (with the agent's bank and tables) is reused and its build
stages are not re-run; their figures are then read from the ``<store>.scale.json`` the build
that made it left, and the table marks them ``reused``.  Each child is watched: above
``--mem-cap-gb`` resident it is stopped, and the stage is reported as failed.

Slopes are least squares on log-log (``log y = a + b log cells``), over the maps that have the
figure.  Prints a table, writes JSON and a log-log figure (PNG, matplotlib).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
DEFAULT_MAPS = ("gardiner", "zion", "zion-fine", "zion-xl")
STAGES = ("store", "bank", "tables", "query", "service")
#: Maps at least this large get slopes of their own (below it the fixed costs dominate).
LARGE = 1_000_000


# -- memory of a process -----------------------------------------------------------------------

def _status_mb(pid: int | str, key: str) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def peak_mb() -> float:
    """This process's peak resident memory so far (MB, VmHWM)."""
    return _status_mb("self", "VmHWM") or 0.0


def rss_mb() -> float:
    """This process's resident memory now (MB, VmRSS)."""
    return _status_mb("self", "VmRSS") or 0.0


# -- children ----------------------------------------------------------------------------------

def child_store(map_name: str, store: str) -> dict:
    """Ingest, hierarchy and store write of ``map_name`` (as ``hophy_store.build``), with the
    peak after each step."""
    from hophy_store.agentspec import shipped_agents
    from hophy_store.construct import build_hierarchy
    from hophy_store.hierarchy import BuildParams
    from hophy_store.maps import load_map, map_spec
    from hophy_store.store import create_store

    base = peak_mb()
    t0 = time.perf_counter()
    terrain = load_map(map_name)
    t1 = time.perf_counter()
    p_ingest = peak_mb()
    hier = build_hierarchy(terrain, BuildParams.from_preset(map_spec(map_name).preset))
    t2 = time.perf_counter()
    p_hier = peak_mb()
    create_store(store, terrain, hier, list(shipped_agents().values()), map_name=map_name,
                 overwrite=True)
    t3 = time.perf_counter()
    return {"cells": int(terrain.grid.n_cells), "shape": list(terrain.grid.shape),
            "valid_cells": int(terrain.valid.sum()), **hier.summary(),
            "import_peak_mb": base, "ingest_s": t1 - t0, "ingest_peak_mb": p_ingest,
            "hierarchy_s": t2 - t1, "hierarchy_peak_mb": p_hier,
            "write_s": t3 - t2, "write_peak_mb": peak_mb()}


def child_bank(store: str, agent: str) -> dict:
    """The agent's cost bank."""
    from agents.costmodel import MLPCostModel
    from planner.prepare import prepare_cost_bank

    t = time.perf_counter()
    prepare_cost_bank(store, MLPCostModel(), [agent])
    return {"bank_s": time.perf_counter() - t, "bank_peak_mb": peak_mb()}


def child_tables(store: str, agent: str, landmarks: int) -> dict:
    """The agent's landmark tables (on the bank's dry costs)."""
    from agents.costmodel import MLPCostModel
    from planner.prepare import prepare_landmarks

    t = time.perf_counter()
    prepare_landmarks(store, MLPCostModel(), [agent], landmarks)
    return {"tables_s": time.perf_counter() - t, "tables_peak_mb": peak_mb()}


def child_query(store: str, agent: str, pairs: int, seed: int, repeat: int = 2) -> dict:
    """One planner: start, resident memory, the pairs warm and timed, the oracle's costs."""
    sys.path.insert(0, str(HERE))
    from agents.costmodel import MLPCostModel
    from bench_contexts import _same_cost, pairs_in_largest_scc, process_memory_mb
    from planner import Planner

    t = time.perf_counter()
    planner = Planner(store, MLPCostModel(), agent)
    start_s = time.perf_counter() - t
    planner_rss = rss_mb()
    todo, _, _ = pairs_in_largest_scc(planner, pairs, seed)
    cells = [((int(a), int(b)), (int(c), int(d))) for a, b, c, d in todo]
    for s, g in cells:  # warm-up: kernels loaded, pages read
        planner.query(s, g)
    rows = []
    for s, g in cells:  # each pair's best of `repeat` (the machine may be shared)
        best = min((planner.query(s, g) for _ in range(repeat)), key=lambda r: r.query_ms)
        rows.append({"ms": best.query_ms, "cost": best.cost, "status": str(best.status)})
    queried_rss = rss_mb()
    split = process_memory_mb(os.getpid())
    for row, (s, g) in zip(rows, cells):
        o = planner.query(s, g, method="astar", heuristic="octile")
        row["oracle_ms"], row["oracle_cost"] = o.query_ms, o.cost
        row["oracle_status"] = str(o.status)
    exact = all(r["status"] == r["oracle_status"] and _same_cost(r["cost"], r["oracle_cost"])
                for r in rows)
    ms = np.array([r["ms"] for r in rows])
    oms = np.array([r["oracle_ms"] for r in rows])
    return {"planner_start_s": start_s, "planner_rss_mb": planner_rss,
            "queried_rss_mb": queried_rss, "query_peak_mb": peak_mb(),
            "queried_anon_mb": split.get("anon_mb"), "queried_file_mb": split.get("file_mb"),
            "query_ms_median": float(np.median(ms)), "query_ms_p95": float(np.percentile(ms, 95)),
            "oracle_ms_median": float(np.median(oms)), "pairs": len(rows), "exact": bool(exact),
            "mismatches": sum(1 for r in rows if not _same_cost(r["cost"], r["oracle_cost"])),
            "rows": rows}


def child_service(store: str) -> dict:
    """A store service on ``store`` (router mode, a free local endpoint): its resident memory
    with its SQL worker after it opens, then after a follower's snapshot request (fetched by a
    separate client process, as an agent joining does)."""
    from hophy_store.bus_config import BusConfig, free_tcp_endpoint
    from hophy_store.service import StoreService

    ep = free_tcp_endpoint()
    svc = StoreService(store, BusConfig(mode="router", listen=(ep,)), heartbeat_s=0.5)
    t = time.perf_counter()
    svc.open()
    open_s = time.perf_counter() - t
    worker = getattr(getattr(svc, "_sql_worker", None), "_proc", None)

    def tree_mb() -> float:
        own = rss_mb()
        return own + ((_status_mb(worker.pid, "VmRSS") or 0.0) if worker is not None else 0.0)

    opened = tree_mb()
    code = ("import json,sys;from hophy_store.bus import BusClient;"
            "from hophy_store.bus_config import BusConfig;"
            "c=BusClient(BusConfig(mode='client',connect=(sys.argv[1],)),sys.argv[2],"
            "timeout_s=600,max_reply_bytes=1<<33);c.open();seq,p=c.snapshot(timeout_s=600);"
            "print(json.dumps({'snapshot_bytes':len(p)}));c.close()")
    t = time.perf_counter()
    res = subprocess.run([sys.executable, "-c", code, ep, svc.map_name], capture_output=True,
                         text=True, check=False, cwd=ROOT)
    snap_s = time.perf_counter() - t
    out: dict[str, Any] = {"service_open_s": open_s, "service_rss_mb": opened,
                           "snapshot_s": snap_s, "service_rss_after_snapshot_mb": tree_mb(),
                           "service_peak_mb": peak_mb()}
    if res.returncode == 0:
        out.update(json.loads(res.stdout.strip().splitlines()[-1]))
    else:
        out["snapshot_failed"] = " | ".join((res.stderr or "").strip().splitlines()[-2:])
    svc.close()
    return out


CHILDREN: dict[str, Callable[..., dict]] = {"store": child_store, "bank": child_bank,
                                            "tables": child_tables, "query": child_query,
                                            "service": child_service}


def run_child(kind: str, args: dict, cap_mb: float, poll_s: float = 0.25) -> dict:
    """Run one stage in a child process, stopping it above ``cap_mb`` resident.  Returns the
    child's JSON plus ``watched_peak_mb`` (the largest resident size seen from outside) and
    ``wall_s``; on failure ``{"failed": why, ...}``."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", kind, json.dumps(args)]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT)
    seen, over = 0.0, False
    while proc.poll() is None:
        rss = _status_mb(proc.pid, "VmRSS") or 0.0
        seen = max(seen, rss)
        if rss > cap_mb:
            over = True
            proc.kill()
            break
        time.sleep(poll_s)
    out, err = proc.communicate()
    wall = time.perf_counter() - t0
    info = {"watched_peak_mb": seen, "wall_s": wall}
    if over:
        return {"failed": f"stopped at {seen:.0f} MB resident, over the {cap_mb:.0f} MB cap",
                **info}
    if proc.returncode != 0:
        tail = (err or "").strip().splitlines()[-3:]
        return {"failed": f"exit {proc.returncode}: " + " | ".join(tail), **info}
    return {**json.loads(out.strip().splitlines()[-1]), **info}


# -- disk --------------------------------------------------------------------------------------

def disk_bytes(store: Path, agent: str) -> dict[str, int]:
    """Bytes on disk of the store file and of the agent's (dry) landmark tables and cost bank
    beside it."""
    from planner.landmarks import tables_dir

    d = tables_dir(store)
    files = list(d.iterdir()) if d.is_dir() else []
    tables = [p for p in files if p.name.split(".")[0] == agent
              and p.name.split(".")[1] in ("fwd", "rev", "quant", "json")]
    bank = [p for p in files if p.name.startswith(f"{agent}.costs.")]
    return {"store_file": store.stat().st_size,
            "landmark_tables": sum(p.stat().st_size for p in tables),
            "cost_bank": sum(p.stat().st_size for p in bank),
            # everything beside the store: every agent's tables and bank, and any other
            # derived files (not fitted: it depends on how many agents were prepared)
            "derived_folder_total": sum(p.stat().st_size for p in files if p.is_file())}


def has_prepared(store: Path, agent: str) -> bool:
    from planner.costbank import bank_paths
    from planner.landmarks import tables_dir

    return (store.exists() and bank_paths(store, agent)[0].exists()
            and (tables_dir(store) / f"{agent}.json").exists())


# -- one map -----------------------------------------------------------------------------------

def bench_map(name: str, store_dir: Path, agent: str, landmarks: int, pairs: int, seed: int,
              cap_mb: float, step: Callable[[str], None]) -> dict:
    """Every stage of one map (build stages skipped for a reused store)."""
    store = store_dir / f"{name}.duckdb"
    record = store.with_name(store.name + ".scale.json")
    row: dict[str, Any] = {"map": name, "store": str(store)}
    if has_prepared(store, agent):
        row["reused"] = True
        earlier = json.loads(record.read_text()) if record.exists() else {}
        row["build"] = earlier.get("build", {})
        row["build_from"] = str(record) if earlier else None
    else:
        row["reused"] = False
        build: dict[str, Any] = {}
        for kind, args in (("store", {"map_name": name, "store": str(store)}),
                           ("bank", {"store": str(store), "agent": agent}),
                           ("tables", {"store": str(store), "agent": agent,
                                       "landmarks": landmarks})):
            step(f"{name}: {kind}")
            res = run_child(kind, args, cap_mb)
            build[kind] = res
            if "failed" in res:
                row["build"] = build
                row["failed"] = f"{kind}: {res['failed']}"
                return row
        row["build"] = build
        record.write_text(json.dumps({"map": name, "agent": agent, "landmarks": landmarks,
                                      "build": build, "load_avg_1min": os.getloadavg()[0],
                                      "date": time.strftime("%Y-%m-%d %H:%M:%S")}, indent=1))
    from hophy_store.store import open_store

    with open_store(store) as s:
        h, w = s.grid.shape
    row["cells"] = h * w
    row["shape"] = [h, w]
    row["disk_bytes"] = disk_bytes(store, agent)
    row["disk_b_per_cell"] = {k: v / row["cells"] for k, v in row["disk_bytes"].items()}
    step(f"{name}: query")
    row["query"] = run_child("query", {"store": str(store), "agent": agent, "pairs": pairs,
                                       "seed": seed}, cap_mb)
    if "failed" in row["query"]:
        row["failed"] = f"query: {row['query']['failed']}"
    step(f"{name}: service")
    row["service"] = run_child("service", {"store": str(store)}, cap_mb)
    if "failed" in row["service"]:
        row["failed"] = f"service: {row['service']['failed']}"
    row["load_avg_1min"] = os.getloadavg()[0]
    return row


# -- figures of merit, slopes, output ---------------------------------------------------------

def series(row: dict) -> dict[str, float | None]:
    """The figures plotted and fitted against cells, from one map's row."""
    b = row.get("build", {})
    st, bk, tb = b.get("store", {}), b.get("bank", {}), b.get("tables", {})
    q = row.get("query", {})
    peaks = [x for x in (st.get("write_peak_mb"), bk.get("bank_peak_mb"),
                         tb.get("tables_peak_mb")) if x is not None]
    build_s = [st.get("ingest_s"), st.get("hierarchy_s"), st.get("write_s"), bk.get("bank_s"),
               tb.get("tables_s")]
    return {
        "ingest_s": st.get("ingest_s"),
        "hierarchy_s": st.get("hierarchy_s"),
        "store_s": (st["ingest_s"] + st["hierarchy_s"] + st["write_s"]) if st.get("write_s")
        is not None else None,
        "bank_s": bk.get("bank_s"),
        "tables_s": tb.get("tables_s"),
        "build_s": sum(build_s) if all(x is not None for x in build_s) else None,
        "ingest_peak_mb": st.get("ingest_peak_mb"),
        "hierarchy_peak_mb": st.get("hierarchy_peak_mb"),
        "bank_peak_mb": bk.get("bank_peak_mb"),
        "tables_peak_mb": tb.get("tables_peak_mb"),
        "build_peak_mb": max(peaks) if len(peaks) == 3 else None,
        "planner_rss_mb": q.get("planner_rss_mb"),
        "queried_rss_mb": q.get("queried_rss_mb"),
        "queried_anon_mb": q.get("queried_anon_mb"),
        "queried_file_mb": q.get("queried_file_mb"),
        "query_peak_mb": q.get("query_peak_mb"),
        "query_ms_median": q.get("query_ms_median"),
        "query_ms_p95": q.get("query_ms_p95"),
        "oracle_ms_median": q.get("oracle_ms_median"),
        "service_rss_mb": row.get("service", {}).get("service_rss_after_snapshot_mb"),
        "service_peak_mb": row.get("service", {}).get("service_peak_mb"),
    }


def loglog_slope(x: list[float], y: list[float]) -> float | None:
    """Least-squares slope of log y on log x (None with fewer than two positive points)."""
    pts = [(math.log(a), math.log(b)) for a, b in zip(x, y) if a and b and a > 0 and b > 0]
    if len(pts) < 2:
        return None
    lx, ly = np.array(pts).T
    return float(np.polyfit(lx, ly, 1)[0])


def slopes(rows: list[dict], min_cells: int = 0) -> dict[str, float | None]:
    """Log-log slope of every figure against cells, over the maps of at least ``min_cells``."""
    ok = [r for r in rows if "cells" in r and r["cells"] >= min_cells]
    out = {}
    keys = list(series(ok[0]).keys()) if ok else []
    for k in keys + [f"disk_{d}" for d in ("store_file", "landmark_tables", "cost_bank")]:
        xs, ys = [], []
        for r in ok:
            v = (r["disk_bytes"].get(k[5:]) if k.startswith("disk_") else series(r).get(k))
            if v is not None:
                xs.append(float(r["cells"]))
                ys.append(float(v))
        out[k] = loglog_slope(xs, ys)
    return out


def table(rows: list[dict], fit: dict[str, float | None]) -> str:
    """The printed table: per map the build seconds per stage, the build's peak (its largest
    stage), a queried planner's anonymous and file-backed resident MB, the service's peak,
    bytes per cell on disk, query median / p95 and the oracle's median (ms)."""
    def f(v: Any, fmt: str) -> str:
        return "–" if v is None else format(v, fmt)

    head = (f"{'map':<10}{'cells':>11}{'src':>8}{'store s':>9}{'bank s':>8}{'tables s':>9}"
            f"{'peak MB':>9}{'anon MB':>8}{'file MB':>8}{'svc MB':>8}{'B/c store':>10}{'B/c tab':>8}{'B/c bank':>9}"
            f"{'q med ms':>9}{'q p95 ms':>9}{'oracle':>8}{'exact':>6}")
    lines = [head]
    for r in rows:
        if "cells" not in r:
            lines.append(f"{r['map']:<10} failed: {r.get('failed')}")
            continue
        s = series(r)
        d = r["disk_b_per_cell"]
        q = r.get("query", {})
        lines.append(
            f"{r['map']:<10}{r['cells']:>11,}{'reused' if r['reused'] else 'built':>8}"
            f"{f(s['store_s'], '.1f'):>9}{f(s['bank_s'], '.1f'):>8}{f(s['tables_s'], '.1f'):>9}"
            f"{f(s['build_peak_mb'], '.0f'):>9}{f(s['queried_anon_mb'], '.0f'):>8}"
            f"{f(s['queried_file_mb'], '.0f'):>8}{f(s['service_peak_mb'], '.0f'):>8}"
            f"{d['store_file']:>10.1f}{d['landmark_tables']:>8.1f}{d['cost_bank']:>9.1f}"
            f"{f(s['query_ms_median'], '.1f'):>9}{f(s['query_ms_p95'], '.1f'):>9}"
            f"{f(s['oracle_ms_median'], '.0f'):>8}{str(q.get('exact', '–')):>6}")
        if r.get("failed"):
            lines.append(f"{'':<10} failed: {r['failed']}")
    for label, f_ in (("all maps", fit), (f"maps of >= {LARGE:,} cells", slopes(rows, LARGE))):
        lines.append(f"log-log slopes against cells, {label}: " + ", ".join(
            f"{k} {v:.2f}" for k, v in f_.items() if v is not None))
    reused = [r["map"] for r in rows if r.get("reused")]
    if reused:
        lines.append("reused stores (build figures from their earlier build record): "
                     + ", ".join(reused))
    return "\n".join(lines)


def figure(rows: list[dict], path: Path) -> None:
    """Log-log panels of time, memory and query time against cells (matplotlib, PNG); each
    legend gives the slope over the maps of at least ``LARGE`` cells."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if "cells" in r]
    panels = (("build time (s)", ("store_s", "bank_s", "tables_s")),
              ("peak resident (MB)", ("hierarchy_peak_mb", "bank_peak_mb", "tables_peak_mb",
                                      "queried_anon_mb", "queried_file_mb", "service_peak_mb")),
              ("query (ms)", ("query_ms_median", "query_ms_p95", "oracle_ms_median")))
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    for ax, (title, keys) in zip(axes, panels):
        for k in keys:
            pts = [(r["cells"], series(r)[k]) for r in ok if series(r).get(k)]
            if pts:
                x, y = zip(*pts)
                big = [(a, b) for a, b in pts if a >= LARGE]  # the slope where cells dominate
                slope = loglog_slope([a for a, _ in big], [b for _, b in big]) or 0.0
                ax.plot(x, y, "o-", label=f"{k} (slope {slope:.2f})")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("cells")
        ax.set_title(title)
        ax.legend(fontsize=7)
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--maps", default=",".join(DEFAULT_MAPS), help="comma-separated shipped maps")
    ap.add_argument("--store-dir", type=Path, default=ROOT / "results" / "stores",
                    help="folder of the stores (reused when there, with the agent's bank and tables)")
    ap.add_argument("--agent", default="jackal")
    ap.add_argument("--landmarks", type=int, default=32, help="landmark tables per agent")
    ap.add_argument("--pairs", type=int, default=21, help="seeded query pairs per map")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--mem-cap-gb", type=float, default=12.0,
                    help="stop a stage whose process grows past this resident size")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "scale.json")
    ap.add_argument("--figure", type=Path, default=None, help="PNG (default: OUT with .png)")
    ap.add_argument("--from-json", type=Path, default=None,
                    help="print the table and draw the figure of an earlier run's JSON")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.from_json:
        rows = json.loads(args.from_json.read_text())["results"]
        print(table(rows, slopes(rows)))
        fig_path = args.figure or args.from_json.with_suffix(".png")
        figure(rows, fig_path)
        print(f"wrote {fig_path}")
        return 0

    if args.child:
        kind, payload = args.child
        print(json.dumps(CHILDREN[kind](**json.loads(payload))))
        return 0

    from tqdm import tqdm

    names = [m.strip() for m in args.maps.split(",") if m.strip()]
    if not names:
        ap.error("give at least one map with --maps")
    args.store_dir.mkdir(parents=True, exist_ok=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    bar = tqdm(total=len(names) * len(STAGES), desc="scale", unit="stage")
    try:
        for name in names:
            done = bar.n

            def step(what: str) -> None:
                bar.set_description(what)
                bar.update(1)

            rows.append(bench_map(name, args.store_dir, args.agent, args.landmarks, args.pairs,
                                  args.seed, args.mem_cap_gb * 1024, step))
            bar.update(done + len(STAGES) - bar.n)
    finally:
        bar.close()
    fit = slopes(rows)
    print(table(rows, fit))
    payload = {"slopes_large": slopes(rows, LARGE), "benchmark": "scale", "agent": args.agent, "landmarks": args.landmarks,
               "pairs": args.pairs, "seed": args.seed, "mem_cap_gb": args.mem_cap_gb,
               "load_avg_1min": os.getloadavg()[0], "cpus": os.cpu_count(),
               "date": time.strftime("%Y-%m-%d %H:%M:%S"), "results": rows, "slopes": fit}
    args.out.write_text(json.dumps(payload, indent=1, default=str))
    fig_path = args.figure or args.out.with_suffix(".png")
    figure(rows, fig_path)
    print(f"wrote {args.out} and {fig_path}")
    return 0 if all("failed" not in r for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
