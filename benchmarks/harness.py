"""The evaluation harness: every table and figure of the paper's §V from one command.

Experiments (each prints a table, writes ``<out>/<name>.json`` and PNG figures):

- ``paths``: success, Δcost % and Δlength % against the plain pixel A* oracle, query ms
  (mean ± std / median / p95) for HOPHY, A*, CLEAR, PRM+A*, RRT*, RRT-Connect on seeded
  distance-stratified pairs; figure: query time vs path length.
- ``replan``: light rain, medium rain, blocked: update ms and query ms for A*, CLEAR, PRM+A*,
  HOPHY on a copy of the store (store update -> ``planner.apply`` -> method refresh -> replan);
  figure: speed vs quality.
- ``init``: initialization time per method and map, and init ÷ mean HOPHY query.
- ``ablation``: coarse-region routing on/off (GSNode search ms), indexed dispatch vs full scan
  (store update ms).
- ``scaling``: update time vs affected GSNodes 16 … 4096 (log-log slope, R²), via
  ``bench_updates``.

    python benchmarks/harness.py all --maps gardiner zion --pairs 30 --out results/
    hophy bench all --maps gardiner zion --pairs 30 --out results/

Informational, not gated.  All methods are scored on the same directed costs (the HOPHY
planner's cost array).  ``--scale`` (0, 1] shrinks repetitions and sweep sizes for CI.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from planner.methods import BASELINES, METHODS, MethodRunner
from planner.path import Status

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

DEFAULT_MAPS = ("gardiner", "zion", "rainier", "zion-fine")
#: Every registered method (``planner.methods.METHODS``), in its order.
PATH_METHODS = tuple(METHODS)
REPLAN_METHODS = ("astar", "clear", "prm", "hophy")
LABELS = {name: m.label for name, m in METHODS.items()}
#: Per-method query options: the oracle is the paper's plain pixel A* (octile bound only,
#: no landmark tables).
QUERY_OPTIONS: dict[str, dict[str, Any]] = {"astar": {"heuristic": "octile"}}
EXPERIMENTS = ("paths", "replan", "init", "ablation", "scaling")


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def stats(x: list[float]) -> dict[str, float]:
    """mean, std, median, p95, min, max of ``x`` (empty dict for no values)."""
    a = np.asarray([v for v in x if v is not None and np.isfinite(v)], dtype=np.float64)
    if a.size == 0:
        return {}
    return {"n": int(a.size), "mean": float(a.mean()), "std": float(a.std()),
            "median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "min": float(a.min()), "max": float(a.max())}


def _pct(a: float, b: float) -> float | None:
    return None if a is None or b is None or b <= 0 else 100.0 * (a - b) / b


# ----------------------------------------------------------------------------- map context


@dataclass
class MapBench:
    """One map's store, HOPHY planner (ALT tables loaded), pairs and measured set-up times;
    ``runner`` answers every method on that planner (keeping the baselines it built)."""

    name: str
    store: Path
    planner: Any
    pairs: np.ndarray
    times_s: dict[str, float] = field(default_factory=dict)
    runner: Any = None

    def __post_init__(self) -> None:
        if self.runner is None:
            self.runner = MethodRunner(self.planner)


def open_map(name: str, cache: Path, n_pairs: int, seed: int, agent: str, out: Path
             ) -> MapBench:
    """Build (once) the store and landmark tables, load the planner, draw and save pairs."""
    from agents.costmodel import MLPCostModel
    from bench_paths import _ensure_store
    from planner import Planner
    from planner.pairs import save_pairs, stratified_pairs

    store = _ensure_store(name, cache, 16)
    t = time.perf_counter()
    planner = Planner(store, MLPCostModel(), agent)
    load_s = time.perf_counter() - t
    if planner.landmarks is None and planner.config.landmarks:
        # tables missing or made for another store/cost model: rebuild them (timed in init)
        from planner.prepare import prepare_landmarks

        log(f"[{name}] landmark tables do not match the store: rebuilding")
        prepare_landmarks(str(store), MLPCostModel(), [agent], planner.config.landmarks,
                          progress=False)
        t = time.perf_counter()
        planner = Planner(store, MLPCostModel(), agent)
        load_s = time.perf_counter() - t
        if planner.landmarks is None:
            raise RuntimeError(f"landmark tables for {name} still do not load after a rebuild")
    t = time.perf_counter()
    planner.costs.ensure_all()
    costs_s = time.perf_counter() - t
    ok = planner.inputs.valid & np.isin(planner.inputs.landcover, planner.agent.allowed_codes)
    ok &= ~planner.inputs.blocked
    pairs = stratified_pairs(ok, n_pairs, seed)
    save_pairs(out / f"pairs_{name}.json", pairs, {"map": name, "seed": seed, "agent": agent})
    return MapBench(name, Path(store), planner, pairs,
                    {"planner_load_s": load_s, "cost_map_s": costs_s})


def run_method(runner: MethodRunner, method: str, s: tuple[int, int], g: tuple[int, int],
               seed: int = 0) -> Any:
    """One query with a registered method (the oracle: plain pixel A*, see QUERY_OPTIONS);
    a ``planner.Path``."""
    return runner.query(method, s, g, seed=seed, **QUERY_OPTIONS.get(method, {}))


def _warm(runner: MethodRunner, pairs: np.ndarray, methods: tuple[str, ...]) -> None:
    """Compile (from the numba cache) and build structures outside the timings."""
    s, g = tuple(int(x) for x in pairs[0, :2]), tuple(int(x) for x in pairs[0, 2:])
    for m in methods:
        runner.prepare(m)
        run_method(runner, m, s, g)


def _has_path(status: str) -> bool:
    """EXACT or FEASIBLE (a status as the rows store it)."""
    return Status(status).feasible


# ----------------------------------------------------------------------------- paths


def exp_paths(mb: MapBench, methods: tuple[str, ...] = PATH_METHODS, seed: int = 0) -> dict:
    """Table II: every method on every pair, against the plain A* oracle."""
    _warm(mb.runner, mb.pairs, methods)
    rows = []
    for i, (sr, sc, gr, gc) in enumerate(mb.pairs):
        s, g = (int(sr), int(sc)), (int(gr), int(gc))
        row: dict[str, Any] = {"pair": i, "start": s, "goal": g}
        for m in ("astar",) + tuple(x for x in methods if x != "astar"):
            p = run_method(mb.runner, m, s, g, seed=seed + i)
            row[m] = {"status": p.status.value, "cost": p.cost if p.feasible else None,
                      "length_m": p.length_m if p.feasible else None, "ms": p.query_ms}
        rows.append(row)
        if (i + 1) % 10 == 0:
            log(f"[{mb.name}] paths {i + 1}/{len(mb.pairs)}")
    return {"map": mb.name, "cells": mb.planner.grid.n_cells, "pairs": len(rows),
            "methods": summarize(rows, methods), "rows": rows}


def summarize(rows: list[dict], methods: tuple[str, ...], ref: str = "astar") -> dict:
    """Per method: success %, Δcost %, Δlength % (vs ``ref``), query ms, HOPHY speed-up."""
    have = [r for r in rows if _has_path(r[ref]["status"])]
    out: dict[str, Any] = {}
    for m in methods:
        ok = [r for r in have if _has_path(r[m]["status"])]
        ms = [r[m]["ms"] for r in have]
        out[m] = {
            "success": len(ok), "with_path": len(have),
            "success_pct": 100.0 * len(ok) / max(len(have), 1),
            "dcost_pct": stats([_pct(r[m]["cost"], r[ref]["cost"]) for r in ok]),
            "dlength_pct": stats([_pct(r[m]["length_m"], r[ref]["length_m"]) for r in ok]),
            "ms": stats(ms),
        }
    if "hophy" in out:
        h = out["hophy"]["ms"].get("median")
        for m in methods:
            med = out[m]["ms"].get("median")
            out[m]["hophy_speedup"] = (med / h) if (h and med) else None
    return out


def print_paths(res: dict) -> None:
    print(f"\npath planning on {res['map']} ({res['cells']} cells, {res['pairs']} pairs)")
    hdr = (f"{'method':<12} {'success':>9} {'dcost% med/mean/max':>22} {'dlen% med/mean':>16} "
           f"{'ms mean±std':>18} {'ms median':>10} {'HOPHY x':>8}")
    print(hdr)
    print("-" * len(hdr))
    for m, r in res["methods"].items():
        d, dl, q = r["dcost_pct"], r["dlength_pct"], r["ms"]
        sp = r.get("hophy_speedup")
        print(f"{LABELS[m]:<12} {r['success']:>4}/{r['with_path']:<4} "
              f"{_f(d, 'median')}/{_f(d, 'mean')}/{_f(d, 'max')}".ljust(46) +
              f"{_f(dl, 'median')}/{_f(dl, 'mean')}".rjust(16) +
              f"{q.get('mean', 0):>10.1f}±{q.get('std', 0):<7.1f} {q.get('median', 0):>10.1f} "
              f"{(f'{sp:.1f}' if sp else '-'):>8}")


def _f(d: dict, k: str) -> str:
    return f"{d[k]:.2f}" if k in d else "-"


def fig_time_vs_length(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for m in res["methods"]:
        xs, ys = [], []
        for r in res["rows"]:
            if _has_path(r["astar"]["status"]):
                xs.append(r["astar"]["length_m"] / 1000.0)
                ys.append(max(r[m]["ms"], 1e-3))
        ax.scatter(xs, ys, s=10, label=LABELS[m], alpha=0.75)
    ax.set_yscale("log")
    ax.set_xlabel("optimal path length (km)")
    ax.set_ylabel("query time (ms)")
    ax.set_title(f"query time vs path length: {res['map']}")
    ax.legend(fontsize=7, ncol=3)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ----------------------------------------------------------------------------- replanning


def copy_store(store: Path, folder: Path) -> Path:
    """A writable copy of the store; its landmark tables are linked, not copied."""
    from planner.landmarks import tables_dir

    dst = folder / store.name
    shutil.copy(store, dst)
    src_alt = tables_dir(store)
    if src_alt.exists():
        os.symlink(src_alt.resolve(), tables_dir(dst), target_is_directory=True)
    return dst


def add_store_pair_args(ap: argparse.ArgumentParser, reps: int, reps_help: str) -> None:
    """The options of a benchmark over a built store's seeded pairs: ``--store``,
    ``--agent``, ``--seeds``, ``--pairs``, ``--reps`` (default ``reps``) and ``--out``."""
    ap.add_argument("--store", required=True, help="a store built by `hophy build`")
    ap.add_argument("--agent", default="jackal")
    ap.add_argument("--seeds", default="0", help="comma-separated pair seeds")
    ap.add_argument("--pairs", type=int, default=21, help="pairs per seed")
    ap.add_argument("--reps", type=int, default=reps, help=reps_help)
    ap.add_argument("--out", type=Path, help="write the figures as JSON here")


def checked_seeds(ap: argparse.ArgumentParser, a: argparse.Namespace) -> list[int]:
    """The seeds of :func:`add_store_pair_args`' options, or the parser's error saying what
    is wrong with them (or that there is no store)."""
    try:
        seeds = [int(x) for x in a.seeds.split(",") if x.strip()]
    except ValueError:
        ap.error(f"--seeds must be comma-separated integers, got {a.seeds!r}")
    if not seeds or a.pairs < 1 or a.reps < 1:
        ap.error("need at least one seed, one pair and one timed round")
    if not Path(a.store).is_file():
        ap.error(f"no store at {a.store}: build one with `hophy build --map ... --store ...`")
    return seeds


def alternating(pairs: np.ndarray, reps: int, sides: dict,
                 keep_first: bool = False) -> dict[str, list]:
    """Run each side's function on every pair, the order swapped pair by pair; the first
    round warms up and is not kept (unless ``keep_first``: the first queries are what is
    measured).  Each function returns ``(ms, cost)``."""
    names = list(sides)
    ms: dict[str, list] = {k: [] for k in names}
    for rep in range(reps + 1):
        for i, (sr, sc, gr, gc) in enumerate(pairs):
            s, g = (int(sr), int(sc)), (int(gr), int(gc))
            order = names if (i + rep) % 2 == 0 else names[::-1]
            cost = {}
            for k in order:
                t, cost[k] = sides[k](s, g)
                if rep or keep_first:
                    ms[k].append(t)
            a, b = (cost[k] for k in names)
            if not (a == b or abs(a - b) <= 1e-9 * max(abs(b), 1.0)):
                raise RuntimeError(f"pair {s} -> {g}: {names[0]} cost {a} != {names[1]} {b}")
    return ms


def write_figures(out: Path | None, payload: Any) -> None:
    """Write a benchmark's figures as JSON to ``out`` (nothing when None)."""
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(payload, indent=1))


def scenarios(grid: Any) -> list[tuple[str, Any]]:
    """(name, operator) of Table III: light rain, medium rain (whole map), blocked (a box of
    a fifth of the map's extent around its centre, on the dry map)."""
    from shapely.geometry import box

    from hophy_store.updates import Block, Rain

    x0, y0, x1, y1 = grid.bounds()
    cx, cy, dx, dy = (x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) / 10, (y1 - y0) / 10
    return [("light rain", Rain("light")), ("medium rain", Rain("medium")),
            ("blocked", Block(box(cx - dx, cy - dy, cx + dx, cy + dy)))]


def exp_replan(mb: MapBench, n_pairs: int, seed: int = 0,
               methods: tuple[str, ...] = REPLAN_METHODS) -> dict:
    """Table III: per scenario, update ms (store + planner + method refresh) and query ms."""
    from agents.costmodel import MLPCostModel
    from hophy_store.store import open_store
    from hophy_store.updates import Clear, Updater
    from planner import Planner

    # spread over the distance strata (pairs come stratum by stratum)
    pick = np.unique(np.linspace(0, len(mb.pairs) - 1, n_pairs).round().astype(np.int64))
    pairs = mb.pairs[pick]
    tmp = Path(tempfile.mkdtemp(prefix="hophy-replan-"))
    out: list[dict] = []
    try:
        copy = copy_store(mb.store, tmp)
        with open_store(copy, write=True) as st:
            up = Updater(st)
            planner = Planner(st, MLPCostModel(), mb.planner.agent.name)
            # the ALT tables live beside the original store: share the loaded ones
            planner.landmarks = mb.planner.landmarks
            planner.costs.ensure_all()
            runner = MethodRunner(planner)
            _warm(runner, pairs, methods)
            for name, op in scenarios(planner.grid):
                if name == "blocked":
                    planner.apply(up.apply(Clear("rain")))
                t = time.perf_counter()
                cs = up.apply(op)
                store_ms = 1000 * (time.perf_counter() - t)
                t = time.perf_counter()
                planner.apply(cs)
                apply_ms = 1000 * (time.perf_counter() - t)
                upd = {"store_ms": store_ms, "planner_apply_ms": apply_ms}
                rows: list[dict] = [{"pair": i, "start": tuple(map(int, p[:2])),
                                     "goal": tuple(map(int, p[2:]))} for i, p in enumerate(pairs)]
                # HOPHY first: its lazily recomputed cost tiles count in its query time
                order = ["hophy"] + [m for m in ("astar", "clear", "prm") if m in methods]
                for m in order:
                    if m == "astar":
                        t = time.perf_counter()
                        planner.costs.invalidate_all()
                        planner.costs.ensure_all()
                        upd["cost_map_ms"] = 1000 * (time.perf_counter() - t)
                    elif m in BASELINES:
                        # the baseline re-prepares for the new context (re-scores its edges)
                        upd[f"{m}_reweight_ms"] = 1000 * runner.prepare(m)
                    for r in rows:
                        p = run_method(runner, m, r["start"], r["goal"], seed=seed + r["pair"])
                        r[m] = {"status": p.status.value, "cost": p.cost if p.feasible else None,
                                "length_m": p.length_m if p.feasible else None,
                                "ms": p.query_ms}
                base = upd["store_ms"] + upd["planner_apply_ms"]
                update_ms = {"hophy": base, "astar": base + upd.get("cost_map_ms", 0.0)}
                for m in ("clear", "prm"):
                    update_ms[m] = update_ms["astar"] + upd.get(f"{m}_reweight_ms", 0.0)
                summ = summarize(rows, tuple(order))
                for m in order:
                    summ[m]["update_ms"] = update_ms[m]
                out.append({"scenario": name, "changed_rows": len(cs.nodes) + len(cs.cells),
                            "timings_ms": upd, "methods": summ, "rows": rows})
                log(f"[{mb.name}] replan {name} done")
            planner.apply(up.apply(Clear()))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"map": mb.name, "pairs": len(pairs), "scenarios": out}


def print_replan(res: dict) -> None:
    print(f"\nreplanning on {res['map']} ({res['pairs']} pairs; update = store + planner.apply "
          f"+ the method's own refresh)")
    hdr = (f"{'scenario':<12} {'method':<8} {'update ms':>10} {'query ms med':>12} "
           f"{'mean±std':>16} {'success':>8} {'dcost% med/mean':>16}")
    print(hdr)
    print("-" * len(hdr))
    for sc in res["scenarios"]:
        for m, r in sc["methods"].items():
            q, d = r["ms"], r["dcost_pct"]
            print(f"{sc['scenario']:<12} {LABELS[m]:<8} {r['update_ms']:>10.1f} "
                  f"{q.get('median', 0):>12.1f} {q.get('mean', 0):>9.1f}±{q.get('std', 0):<6.1f} "
                  f"{r['success']:>3}/{r['with_path']:<4} {_f(d, 'median'):>7}/{_f(d, 'mean')}")


def fig_speed_quality(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    markers = {"light rain": "o", "medium rain": "s", "blocked": "^"}
    colors = {m: f"C{i}" for i, m in enumerate(PATH_METHODS)}
    for sc in res["scenarios"]:
        for m, r in sc["methods"].items():
            t = r["update_ms"] + r["ms"].get("mean", 0.0)
            d = r["dcost_pct"].get("mean")
            if d is None:
                continue
            ax.scatter([t], [d], marker=markers[sc["scenario"]], color=colors[m], s=40)
    for m in res["scenarios"][0]["methods"] if res["scenarios"] else ():
        ax.scatter([], [], color=colors[m], label=LABELS[m])
    for s, mk in markers.items():
        ax.scatter([], [], marker=mk, color="gray", label=s)
    ax.set_xscale("log")
    ax.set_xlabel("update + mean query time (ms)")
    ax.set_ylabel("mean Δcost vs A* (%)")
    ax.set_title(f"replanning speed vs quality: {res['map']}")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ----------------------------------------------------------------------------- initialization


def exp_init(mb: MapBench, hophy_query_ms: float | None = None) -> dict:
    """Table I: seconds to get each method ready on the map, and ÷ mean HOPHY query."""
    from hophy_store.store import open_store
    from planner.landmarks import tables_dir

    planner = mb.planner
    with open_store(mb.store) as st:
        build_s = float(st.map_info.build_seconds)
    meta = tables_dir(mb.store) / f"{planner.agent.name}.json"
    alt_s = float(json.loads(meta.read_text()).get("build_s", 0.0)) if meta.exists() else 0.0
    t = time.perf_counter()
    planner.costs.invalidate_all()
    planner.costs.ensure_all()
    cost_s = time.perf_counter() - t
    # fresh structures, built as the runner builds them (its free cells: once per context)
    clear_s = METHODS["clear"].baseline(planner, free=mb.runner.free).prepare()
    prm_s = METHODS["prm"].baseline(planner, free=mb.runner.free).prepare()
    mb.runner.prepare("rrtstar")
    if hophy_query_ms is None:
        qs = [planner.query(tuple(map(int, p[:2])), tuple(map(int, p[2:]))).query_ms
              for p in mb.pairs[: min(len(mb.pairs), 10)]]
        hophy_query_ms = float(np.mean(qs))
    hophy_s = build_s + alt_s + mb.times_s["planner_load_s"]
    init = {
        "hophy": {"total_s": hophy_s, "store_build_s": build_s, "landmarks_s": alt_s,
                  "planner_load_s": mb.times_s["planner_load_s"]},
        "astar": {"total_s": cost_s, "cost_map_s": cost_s},
        "clear": {"total_s": cost_s + clear_s, "cost_map_s": cost_s, "structure_s": clear_s},
        "prm": {"total_s": cost_s + prm_s, "cost_map_s": cost_s, "structure_s": prm_s},
        "rrtstar": {"total_s": cost_s, "cost_map_s": cost_s},
        "rrtconnect": {"total_s": cost_s, "cost_map_s": cost_s},
    }
    for v in init.values():
        v["per_hophy_query"] = 1000.0 * v["total_s"] / hophy_query_ms if hophy_query_ms else None
    return {"map": mb.name, "cells": planner.grid.n_cells, "hophy_query_ms_mean": hophy_query_ms,
            "methods": init}


def print_init(res: dict) -> None:
    q = res["hophy_query_ms_mean"]
    print(f"\ninitialization on {res['map']} (mean HOPHY query {q:.2f} ms)")
    print(f"{'method':<12} {'init s':>9} {'÷ HOPHY query':>14}  parts")
    for m, r in res["methods"].items():
        parts = ", ".join(f"{k}={v:.2f}" for k, v in r.items()
                          if k not in ("total_s", "per_hophy_query"))
        print(f"{LABELS[m]:<12} {r['total_s']:>9.2f} {r['per_hophy_query']:>14.0f}  {parts}")


# ----------------------------------------------------------------------------- ablations


def exp_ablation(mb: MapBench, repeat: int = 5) -> dict:
    """Coarse routing on/off (GSNode search and query ms) and indexed vs scan dispatch."""
    from dataclasses import replace as dc_replace

    from agents.costmodel import MLPCostModel
    from planner import Planner

    base = mb.planner
    flat = Planner(mb.store, MLPCostModel(), base.agent.name,
                   dc_replace(base.config, coarse_routing=False))
    flat.costs = base.costs  # same costs; only the abstract search differs
    node = base.snapshot.hierarchy.node_of_cell
    routing: dict[str, dict[str, list[float]]] = {}
    for label, pl, coarse in (("coarse on", base, True), ("coarse off", flat, False)):
        search, query = [], []
        for p in mb.pairs:
            s, g = tuple(map(int, p[:2])), tuple(map(int, p[2:]))
            t = time.perf_counter()
            pl.abstract.route(int(node[s]), int(node[g]), coarse=coarse,
                              widen_steps=pl.config.region_widen_steps)
            search.append(1000 * (time.perf_counter() - t))
            query.append(pl.query(s, g).query_ms)
        routing[label] = {"gsnode_search_ms": stats(search), "query_ms": stats(query)}
    dispatch = _dispatch_ablation(mb.store, repeat)
    return {"map": mb.name, "routing": routing, "dispatch": dispatch}


def _dispatch_ablation(store: Path, repeat: int) -> list[dict]:
    """Store update ms of the same operators with indexed SQL dispatch and a full scan."""
    from shapely.geometry import box

    from hophy_store.store import open_store
    from hophy_store.updates import Block, Clear, Rain, Updater

    tmp = Path(tempfile.mkdtemp(prefix="hophy-dispatch-"))
    rows = []
    try:
        copy = tmp / store.name
        shutil.copy(store, copy)
        with open_store(copy, write=True) as st:
            x0, y0, x1, y1 = st.grid.bounds()
            quarter = box(x0, y0, (x0 + x1) / 2, (y0 + y1) / 2)
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            dx, dy = (x1 - x0) / 10, (y1 - y0) / 10
            ops = [("light rain, whole map", Rain("light"), Clear("rain")),
                   ("light rain, quarter", Rain("light", quarter), Clear("rain")),
                   ("block, centre box", Block(box(cx - dx, cy - dy, cx + dx, cy + dy)),
                    Clear("block"))]
            for dispatch in ("indexed", "scan"):
                up = Updater(st, dispatch=dispatch)
                for label, op, undo in ops:
                    up.apply(op)
                    up.apply(undo)  # warm-up (creates the area hyperedges)
                    ms = []
                    for _ in range(repeat):
                        t = time.perf_counter()
                        cs = up.apply(op)
                        ms.append(1000 * (time.perf_counter() - t))
                        up.apply(undo)
                    rows.append({"operator": label, "dispatch": dispatch,
                                 "nodes": int(len(np.unique(cs.nodes.ids["node_id"]))),
                                 "update_ms": float(np.median(ms))})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return rows


def print_ablation(res: dict) -> None:
    print(f"\nablations on {res['map']}")
    for label, r in res["routing"].items():
        s, q = r["gsnode_search_ms"], r["query_ms"]
        print(f"  {label:<11} GSNode search ms median {s['median']:.3f} mean {s['mean']:.3f}   "
              f"query ms median {q['median']:.2f} mean {q['mean']:.2f}")
    by = {(r["operator"], r["dispatch"]): r for r in res["dispatch"]}
    for op in dict.fromkeys(r["operator"] for r in res["dispatch"]):
        a, b = by[(op, "indexed")], by[(op, "scan")]
        print(f"  {op:<24} nodes {a['nodes']:>6}  indexed {a['update_ms']:7.1f} ms  "
              f"scan {b['update_ms']:7.1f} ms  ({b['update_ms'] / a['update_ms']:.2f}x)")


# ----------------------------------------------------------------------------- scaling


def exp_scaling(cache: Path, scale: float, sweep_map: str = "zion") -> dict:
    """Update time vs affected GSNodes (16 … 4096·scale), with log-log fits (bench_updates)."""
    import bench_updates as BU

    repeat = max(3, round(7 * scale))
    max_size = max(64, int(4096 * scale))
    src = BU.build_store(sweep_map, "wharton", cache)
    tmp = Path(tempfile.mkdtemp(prefix="hophy-scaling-"))
    try:
        work = tmp / src.name
        shutil.copy(src, work)
        rows, _, cls = BU.bench_sweep(work, max_size, repeat, "indexed",
                                      ("cost", "feasibility", "relabel"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    fits = {k: BU.loglog([r for r in rows if r["kind"] == k])
            for k in ("cost", "feasibility", "relabel")}
    return {"map": sweep_map, "preset": "wharton", "landcover": cls, "repeat": repeat,
            "rows": rows, "fits": fits}


def print_scaling(res: dict) -> None:
    print(f"\nupdate time vs affected GSNodes on {res['map']} ({res['preset']} preset)")
    sizes = sorted({r["size"] for r in res["rows"]})
    by = {(r["kind"], r["size"]): r["update_ms"] for r in res["rows"]}
    print(f"{'size':>6} {'cost ms':>9} {'feas ms':>9} {'relabel ms':>10}")
    for n in sizes:
        print(f"{n:>6} {by[('cost', n)]:>9.1f} {by[('feasibility', n)]:>9.1f} "
              f"{by[('relabel', n)]:>10.1f}")
    for k, f in res["fits"].items():
        print(f"log-log fit {k:<12} slope {f['slope']:.3f}  R² {f['r2']:.4f}")


def fig_scaling(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.6, 4.0))
    for k in ("cost", "feasibility", "relabel"):
        rs = sorted((r for r in res["rows"] if r["kind"] == k), key=lambda r: r["size"])
        f = res["fits"][k]
        ax.plot([r["size"] for r in rs], [r["update_ms"] for r in rs], "o-",
                label=f"{k} (slope {f['slope']:.2f}, R² {f['r2']:.3f})")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("affected GSNodes")
    ax.set_ylabel("update time (ms)")
    ax.set_title(f"update scaling: {res['map']}")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ----------------------------------------------------------------------------- driver


@dataclass(frozen=True)
class RunOptions:
    """What to run and where: ``pairs`` per map (replanning uses a third, at least 3),
    ``scale`` (0, 1] for repetitions and sweep sizes."""

    maps: tuple[str, ...] = ("gardiner", "zion")
    pairs: int = 90
    seed: int = 0
    agent: str = "jackal"
    out: Path = ROOT / "results"
    cache: Path | None = None
    scale: float = 1.0
    replan_pairs: int | None = None

    def __post_init__(self) -> None:
        from hophy_store.errors import InputError

        if self.pairs < 1:
            raise InputError(f"pairs must be >= 1, got {self.pairs}")
        if not 0.0 < self.scale <= 1.0:
            raise InputError(f"scale must be in (0, 1], got {self.scale}")

    @property
    def store_cache(self) -> Path:
        return self.cache or (self.out / "stores")


def _write(out: Path, name: str, payload: Any, opts: RunOptions) -> Path:
    meta = {"date": time.strftime("%Y-%m-%d %H:%M:%S"), "command": " ".join(sys.argv),
            "machine": _machine(), "pairs": opts.pairs, "seed": opts.seed, "agent": opts.agent,
            "scale": opts.scale}
    path = out / f"{name}.json"
    path.write_text(json.dumps({"meta": meta, "results": payload}, indent=1,
                               default=_json_default))
    return path


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _machine() -> dict[str, Any]:
    import platform

    return {"cpu_count": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "processor": platform.processor()}


def run(experiments: tuple[str, ...], opts: RunOptions,
        echo: Callable[[str], None] = print) -> dict[str, Any]:
    """Run ``experiments`` (names from EXPERIMENTS) on ``opts.maps``; returns all results and
    writes ``<out>/<experiment>.json`` plus the figures."""
    from hophy_store.errors import InputError

    bad = [e for e in experiments if e not in EXPERIMENTS]
    if bad:
        raise InputError(f"unknown experiment(s) {bad}; choose from {list(EXPERIMENTS)}")
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    opts.store_cache.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {e: [] for e in experiments}
    t_all = time.perf_counter()
    per_map = [e for e in experiments if e != "scaling"]
    for name in opts.maps if per_map else ():
        t_map = time.perf_counter()
        mb = open_map(name, opts.store_cache, opts.pairs, opts.seed, opts.agent, out)
        hophy_mean = None
        if "paths" in experiments:
            r = exp_paths(mb, seed=opts.seed)
            hophy_mean = r["methods"]["hophy"]["ms"].get("mean")
            results["paths"].append(r)
            print_paths(r)
            fig_time_vs_length(r, out / f"paths_time_vs_length_{name}.png")
        if "init" in experiments:
            r = exp_init(mb, hophy_mean)
            results["init"].append(r)
            print_init(r)
        if "ablation" in experiments:
            r = exp_ablation(mb, repeat=max(3, round(5 * opts.scale)))
            results["ablation"].append(r)
            print_ablation(r)
        if "replan" in experiments:
            n = opts.replan_pairs or max(3, opts.pairs // 3)
            r = exp_replan(mb, min(n, len(mb.pairs)), opts.seed)
            results["replan"].append(r)
            print_replan(r)
            fig_speed_quality(r, out / f"replan_speed_quality_{name}.png")
        log(f"[{name}] done in {time.perf_counter() - t_map:.1f} s")
        del mb
    if "scaling" in experiments:
        r = exp_scaling(opts.store_cache, opts.scale)
        results["scaling"] = r
        print_scaling(r)
        fig_scaling(r, out / "scaling.png")
    for e in experiments:
        _write(out, e, results[e], opts)
    echo(f"\nwrote {', '.join(f'{e}.json' for e in experiments)} and figures to {out} "
         f"in {time.perf_counter() - t_all:.1f} s")
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("experiment", choices=EXPERIMENTS + ("all",))
    ap.add_argument("--maps", nargs="+", default=["gardiner", "zion"])
    ap.add_argument("--pairs", type=int, default=90)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--agent", default="jackal")
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--out", type=Path, default=ROOT / "results")
    ap.add_argument("--cache", type=Path, help="folder for built stores (default OUT/stores)")
    a = ap.parse_args(argv)
    exps = EXPERIMENTS if a.experiment == "all" else (a.experiment,)
    run(exps, RunOptions(tuple(a.maps), a.pairs, a.seed, a.agent, a.out, a.cache, a.scale))
    return 0


if __name__ == "__main__":
    sys.exit(main())


# -- shared by the bus benchmarks (bench_replan, bench_contexts) ---------------------------------

def area_lonlat(grid: Any, box: tuple[float, float, float, float]) -> dict:
    """A lon/lat GeoJSON polygon over the fraction box (x0, y0, x1, y1) of the map's extent."""
    from rasterio.warp import transform

    gx0, gy0, gx1, gy1 = grid.bounds()
    fx0, fy0, fx1, fy1 = box
    xs = [gx0 + fx0 * (gx1 - gx0), gx0 + fx1 * (gx1 - gx0)]
    ys = [gy0 + fy0 * (gy1 - gy0), gy0 + fy1 * (gy1 - gy0)]
    lon, lat = transform(grid.crs, "EPSG:4326", [xs[0], xs[1], xs[1], xs[0]],
                         [ys[0], ys[0], ys[1], ys[1]])
    ring = [[float(a), float(b)] for a, b in zip(lon, lat)]
    return {"type": "Polygon", "coordinates": [ring + [ring[0]]]}


def read_json_line(proc: subprocess.Popen, timeout_s: float, *, poll_s: float = 0.2) -> dict:
    """The next stdout line of a ``--json`` child (its ready line), decoded; RuntimeError if
    it exits first or writes nothing within ``timeout_s``."""
    import selectors

    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            if sel.select(timeout=poll_s):
                line = proc.stdout.readline()
                if line:
                    return json.loads(line)
            if proc.poll() is not None:
                raise RuntimeError(f"process exited with {proc.returncode}")
    finally:
        sel.close()
    raise RuntimeError(f"no line within {timeout_s} s")


def stop_process(proc: subprocess.Popen) -> None:
    """Terminate a child if it still runs (kill it after 20 s) and close its pipes."""
    if proc.poll() is None:
        proc.terminate()
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)
    for f in (proc.stdout, proc.stderr):
        if f is not None:
            f.close()
