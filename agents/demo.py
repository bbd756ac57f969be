"""The main job on the shipped data: build, query against the oracle, rain, block, replan."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np


def _box_around(grid, r: int, c: int, half: int):
    from shapely.geometry import box

    r0, r1 = max(r - half, 0), min(r + half, grid.height - 1)
    c0, c1 = max(c - half, 0), min(c + half, grid.width - 1)
    x0, y0 = grid.cell_to_map(np.array([r1]), np.array([c0]))
    x1, y1 = grid.cell_to_map(np.array([r0]), np.array([c1]))
    return box(float(x0[0]), float(y0[0]), float(x1[0]), float(y1[0]))


def run_demo(map_name: str, out_dir: Path, *, n_pairs: int = 24, seed: int = 0,
             log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the demo on one shipped map and write ``summary.json`` and ``routes.geojson``."""
    from hophy_store.pipeline import build
    from hophy_store.store import open_store
    from hophy_store.updates import Block, Rain, Updater
    from planner import Planner
    from planner.pairs import stratified_pairs

    from .cli import _prepare
    from .costmodel import MLPCostModel
    from .vehicles import load_catalog

    out_dir.mkdir(parents=True, exist_ok=True)
    store = out_dir / f"{map_name}.duckdb"
    t0 = time.perf_counter()
    rep = build(store, map_name=map_name, agents=list(load_catalog().values()), overwrite=True,
                log=log)
    log(f"landmark tables for each agent …")
    lm_s = _prepare(str(store), None, 16, progress=False)
    model = MLPCostModel()
    hophy = Planner(store, model, "jackal")
    ok = hophy.inputs.valid & np.isin(hophy.inputs.landcover, hophy.agent.allowed_codes)
    pairs = [((int(a), int(b)), (int(c), int(d)))
             for a, b, c, d in stratified_pairs(ok, n_pairs, seed)]
    hophy.query(*pairs[0])
    hophy.query(*pairs[0], method="astar", heuristic="octile")

    def batch(label: str) -> dict[str, Any]:
        rows = []
        for s, g in pairs:
            o = hophy.query(s, g, method="astar", heuristic="octile")
            q = hophy.query(s, g)
            rows.append((o, q))
        both = [(o, q) for o, q in rows if o.feasible and q.feasible]
        d = [100 * (q.cost - o.cost) / o.cost for o, q in both]
        om = float(np.median([o.query_ms for o, _ in rows]))
        hm = float(np.median([q.query_ms for _, q in rows]))
        res = {"context": label, "pairs": len(rows), "with_path": len(both),
               "oracle_median_ms": round(om, 2), "hophy_median_ms": round(hm, 2),
               "speedup": round(om / max(hm, 1e-9), 1),
               "max_dcost_pct": round(max(d), 6) if d else None,
               "mean_cost": round(float(np.mean([q.cost for _, q in both])), 3) if both else None}
        log(f"  {label:<12} {len(both)}/{len(rows)} paths, oracle {om:.1f} ms, HOPHY {hm:.1f} ms "
            f"({res['speedup']}x), max dcost {res['max_dcost_pct']} %")
        return {**res, "paths": [q for _, q in rows]}

    log(f"queries on {map_name} (HOPHY vs full-grid pixel A*):")
    dry = batch("dry")
    with open_store(store, write=True) as st:
        up = Updater(st)
        cs_rain = up.apply(Rain("light"))
        hophy.apply(cs_rain)
        rain = batch("light rain")
        s, g = pairs[len(pairs) // 2]
        before = hophy.query(s, g)
        mid = before.cells[len(before.cells) // 2]
        cs_block = up.apply(Block(area=_box_around(hophy.grid, int(mid[0]), int(mid[1]), 4)))
        hophy.apply(cs_block)
        after = hophy.query(s, g)
    blocked = hophy.inputs.blocked
    avoided = bool(after.feasible and not blocked[after.cells[:, 0], after.cells[:, 1]].any())
    log(f"  blockage on a route: {cs_block.summary()['nodes']} GSNodes changed, replanned path "
        f"cost {before.cost:.1f} -> {after.cost:.1f}, avoids the block: {avoided}")
    features = [p.to_geojson() for p in dry["paths"] if p.feasible]
    for f_, ctx in ((before.to_geojson(), "before block"), (after.to_geojson(), "after block")):
        f_["properties"]["context"] = ctx
        features.append(f_)
    (out_dir / "routes.geojson").write_text(json.dumps({"type": "FeatureCollection",
                                                       "features": features}))
    summary = {
        "map": map_name, "store": str(store), "build": rep.to_dict(), "landmarks_s": lm_s,
        "queries": {k: {kk: vv for kk, vv in v.items() if kk != "paths"}
                    for k, v in (("dry", dry), ("light_rain", rain))},
        "rain_change_set": cs_rain.summary(), "block_change_set": cs_block.summary(),
        "replan": {"cost_before": before.cost, "cost_after": after.cost,
                   "avoids_block": avoided},
        "total_s": round(time.perf_counter() - t0, 2),
        "outputs": {"summary": str(out_dir / "summary.json"),
                    "routes": str(out_dir / "routes.geojson")},
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    return summary
