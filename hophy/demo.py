"""The main job on the shipped data.

Build the store; answer a batch of queries with HOPHY and with full-grid pixel A*; plan a
small heterogeneous mission; start the store service and two agent processes that follow it
over Zenoh; apply light rain and a blockage through the service and let the agents replan;
write a summary, GeoJSON routes and pictures.  Child processes are stopped on exit and on
Ctrl-C.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any, Callable

import numpy as np

from hophy_store.errors import HophyError
from hophy_store.grid import to_lonlat


class DemoError(HophyError, RuntimeError):
    """A demo step failed (a child process did not start, an agent did not follow)."""


def _box_lonlat(grid, r: int, c: int, half: int) -> dict[str, Any]:
    """A GeoJSON polygon (lon/lat) around cell (r, c)."""
    r0, r1 = max(r - half, 0), min(r + half + 1, grid.height)
    c0, c1 = max(c - half, 0), min(c + half + 1, grid.width)
    a, b, cc, d, e, f = grid.transform
    xs = [a * c0 + cc, a * c1 + cc, a * c1 + cc, a * c0 + cc]
    ys = [e * r0 + f, e * r0 + f, e * r1 + f, e * r1 + f]
    ring = to_lonlat(grid.crs, np.stack([xs, ys], axis=1)).tolist()
    return {"type": "Polygon", "coordinates": [ring + [ring[0]]]}


class _Child:
    """A ``hophy`` subprocess that prints one JSON line when it is ready."""

    def __init__(self, args: list[str], log_path: Path, timeout_s: float = 60.0) -> None:
        self.args = args
        self.log = open(log_path, "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "hophy.cli", *args],
                                     stdout=subprocess.PIPE, stderr=self.log, text=True,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:  # an interrupt while it starts must not leave it running
            self.ready = self._wait_ready(timeout_s)
        except BaseException:
            self.stop()
            raise
        if self.ready is None:
            self.stop()
            raise DemoError(f"`hophy {' '.join(args)}` did not start (see {log_path})")

    def _wait_ready(self, timeout_s: float) -> dict[str, Any] | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if line.strip().startswith("{"):
                return json.loads(line)
            if self.proc.poll() is not None:
                return None
        return None

    def stop(self, timeout_s: float = 10.0) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self.log.close()


def _batch(planner, pairs, label: str, log: Callable[[str], None]) -> dict[str, Any]:
    """HOPHY and the plain pixel A* oracle on the same pairs and costs."""
    rows = [(planner.query(s, g, method="astar", heuristic="octile"), planner.query(s, g))
            for s, g in pairs]
    both = [(o, q) for o, q in rows if o.feasible and q.feasible]
    d = [100 * (q.cost - o.cost) / o.cost for o, q in both]
    om = float(np.median([o.query_ms for o, _ in rows]))
    hm = float(np.median([q.query_ms for _, q in rows]))
    res = {"context": label, "pairs": len(rows), "with_path": len(both),
           "oracle_median_ms": round(om, 2), "hophy_median_ms": round(hm, 2),
           "speedup": round(om / max(hm, 1e-9), 1),
           "max_dcost_pct": round(max(d), 6) if d else None}
    log(f"  {label:<18} {len(both)}/{len(rows)} paths, pixel A* {om:.1f} ms, HOPHY {hm:.1f} ms "
        f"({res['speedup']}x), max dcost {res['max_dcost_pct']} %")
    return {**res, "rows": rows}


def run_demo(map_name: str, out_dir: Path, *, n_pairs: int = 24, seed: int = 0,
             log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the demo on one shipped map; returns the summary also written to ``summary.json``."""
    from hophy_store.bus_config import BusConfig, free_tcp_endpoint
    from hophy_store.pipeline import build
    from planner import Planner
    from planner.pairs import stratified_pairs

    from agents.costmodel import MLPCostModel
    from agents.mission.run import run_mission
    from agents.process import AgentClient, StatusWatcher
    from agents.vehicles import load_catalog
    from hophy_store.bus import BusClient
    from hophy_store.service import parse_update_request
    from planner.prepare import prepare_store

    out_dir.mkdir(parents=True, exist_ok=True)
    store = out_dir / f"{map_name}.duckdb"
    t0 = time.perf_counter()
    rep = build(store, map_name=map_name, agents=list(load_catalog().values()), overwrite=True,
                log=log)
    log("cost bank and landmark tables for each agent …")
    prep = prepare_store(store, MLPCostModel(), None, landmarks=16)
    lm_s = prep["landmarks"]
    model = MLPCostModel()
    planner = Planner(store, model, "jackal")
    ok = planner.inputs.valid & np.isin(planner.inputs.landcover, planner.agent.allowed_codes)
    pairs = [((int(a), int(b)), (int(c), int(d)))
             for a, b, c, d in stratified_pairs(ok, n_pairs, seed)]
    planner.query(*pairs[0])  # compile / load kernels outside the timings
    planner.query(*pairs[0], method="astar", heuristic="octile")
    log(f"queries on {map_name} (HOPHY vs full-grid pixel A*, same costs):")
    dry = _batch(planner, pairs, "dry", log)

    log("mission: 1 jackal + 1 warthog, 8 random tasks …")
    mission = run_mission(str(store), "jackal:1,warthog:1", tasks=None, n_random=8, seed=seed,
                          service_s=60.0, return_to_depot=False, runs=3,
                          out_dir=str(out_dir / "mission"))
    log(f"  makespan {mission['makespan_s']:.0f} s (matrices {mission['matrix_s']:.2f} s, "
        f"GA {mission['optimise_s']:.2f} s) -> {out_dir / 'mission'}")

    endpoint = free_tcp_endpoint()
    cfg = BusConfig(mode="client", connect=(endpoint,))
    s, g = pairs[len(pairs) // 2]
    live: dict[str, Any] = {}
    log(f"store service on {endpoint} with two agent processes …")
    with ExitStack() as stack:
        service = _Child(["serve", str(store), "--listen", endpoint, "--json"],
                         out_dir / "serve.log")
        stack.callback(service.stop)
        for name in ("jackal", "warthog"):
            child = _Child(["agent", "--connect", endpoint, "--map", map_name, "--agent", name,
                            "--tables", str(store), "--json"], out_dir / f"agent-{name}.log")
            stack.callback(child.stop)
        watcher = stack.enter_context(StatusWatcher(cfg, map_name))
        client = stack.enter_context(AgentClient(cfg, map_name))
        updates = stack.enter_context(BusClient(cfg, map_name))  # one session for every update
        current = {a: client.query(a, s, g)["path"] for a in ("jackal", "warthog")}
        live["dry"] = {"cost": {a: current[a]["cost"] for a in current}}
        for label in ("light rain", "blockage"):
            if label == "light rain":
                request: dict[str, Any] = {"op": "rain", "level": "light"}
            else:  # block the middle of jackal's current route
                before = current["jackal"]
                mid = before["path_cells"][len(before["path_cells"]) // 2]
                request = {"op": "block", "area": _box_lonlat(planner.grid, mid[0], mid[1], 5)}
            parse_update_request(request)  # refuse bad input before the bus
            t = time.perf_counter()
            summary = json.loads(updates.update(json.dumps(request).encode()))
            reply_ms = 1000 * (time.perf_counter() - t)
            seen = watcher.wait_for(["jackal", "warthog"], summary["seq"], timeout_s=60)
            visible_ms = 1000 * (max(seen.values()) - t)
            after = {a: client.query(a, s, g)["path"] for a in ("jackal", "warthog")}
            live[label] = {"change_set": summary, "update_reply_ms": round(reply_ms, 1),
                           "visible_in_both_agents_ms": round(visible_ms, 1),
                           "cost": {a: after[a]["cost"] for a in after}}
            log(f"  {label:<12} seq {summary['seq']}: {summary['nodes']} GSNodes changed; "
                f"committed in {summary['elapsed_ms']:.0f} ms (the store transaction), reply "
                f"after {reply_ms:.0f} ms (request sent -> service replied), both agents "
                f"reported applying it {visible_ms:.0f} ms after the request was sent (each "
                f"agent's status report after it applied the change set); jackal cost "
                f"{current['jackal']['cost']:.1f} -> {after['jackal']['cost']:.1f}, warthog "
                f"{current['warthog']['cost']:.1f} -> {after['warthog']['cost']:.1f}")
            current = after
        last = current
    # the service has released the file: check the agents' answers against a fresh planner
    fresh = Planner(store, model, "jackal")
    check = fresh.query(s, g)
    blocked = fresh.inputs.blocked
    cells = np.asarray(last["jackal"]["path_cells"])
    avoided = bool(not blocked[cells[:, 0], cells[:, 1]].any())
    agrees = bool(abs(check.cost - last["jackal"]["cost"]) <= 1e-9 * check.cost)
    log(f"  jackal's replanned route avoids the block: {avoided}; equals a fresh planner: {agrees}")
    log("queries after rain and the blockage:")
    wet = _batch(fresh, pairs, "rain + blockage", log)
    pictures = _pictures(store, out_dir, dry["rows"], before, last["jackal"], fresh)
    summary = {
        "map": map_name, "store": str(store), "build": rep.to_dict(), "landmarks_s": lm_s,
        "queries": {k: {kk: vv for kk, vv in v.items() if kk != "rows"}
                    for k, v in (("dry", dry), ("rain_and_block", wet))},
        "mission": {k: mission[k] for k in ("makespan_s", "matrix_s", "optimise_s", "agents")},
        "service": live,
        "replan": {"avoids_block": avoided, "agent_equals_fresh_planner": agrees},
        "pictures": pictures,
        "total_s": round(time.perf_counter() - t0, 2),
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    return summary


def _pictures(store: Path, out_dir: Path, dry_rows, before: dict, after: dict, planner
              ) -> list[str]:
    """routes.geojson and two PNGs: the dry routes, and the blockage with the replan."""
    from hophy_store.store import open_store

    from agents.render import change_highlight, map_layers, render_map, routes_from_geojson

    features = []
    for o, q in dry_rows[:6]:
        for p in (o, q):
            if p.feasible:
                features.append(p.to_geojson())
    (out_dir / "routes.geojson").write_text(json.dumps({"type": "FeatureCollection",
                                                       "features": features}))

    def feature(d: dict, context: str) -> dict:
        cells = np.asarray(d["path_cells"])
        xs, ys = planner.grid.cell_to_map(cells[:, 0], cells[:, 1])
        lonlat = to_lonlat(planner.grid.crs, np.stack([xs, ys], axis=1))
        return {"type": "Feature", "geometry": {"type": "LineString",
                                                "coordinates": lonlat.tolist()},
                "properties": {"context": context, "method": "hophy", "cost": d["cost"],
                               "length_m": d["length_m"]}}

    replan = {"type": "FeatureCollection",
              "features": [feature(before, "before block"), feature(after, "after block")]}
    out = []
    with open_store(store) as st:
        layers = map_layers(st)
        grid = layers.grid
        p1 = out_dir / "routes.png"
        render_map(layers, p1, routes=routes_from_geojson(json.loads(
            (out_dir / "routes.geojson").read_text()), grid),
            title=f"{st.map_name}: HOPHY and pixel A* routes (dry)")
        out.append(str(p1))
        seq = st.seq()
        p2 = out_dir / "blockage.png"
        render_map(layers, p2, layer="gsnodes", routes=routes_from_geojson(replan, grid),
                   highlight=change_highlight(st, seq),
                   title=f"{st.map_name}: blockage (seq {seq}) and the agent's replanned route")
        out.append(str(p2))
    return out
