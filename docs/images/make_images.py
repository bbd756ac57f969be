"""Regenerate the README pictures in this folder from the shipped maps.

    python docs/images/make_images.py [--work DIR]

Builds gardiner and zion stores in DIR (default: a temporary folder), plans a few routes on
gardiner with HOPHY, the full-grid pixel A* oracle, PRM+A* and RRT-Connect, blocks an area on one
route and replans, then renders with ``agents.render``.  Takes about a minute.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def _box(grid, r: int, c: int, half: int):
    from shapely.geometry import box

    x0, y0 = grid.cell_to_map(np.array([r + half]), np.array([c - half]))
    x1, y1 = grid.cell_to_map(np.array([r - half]), np.array([c + half]))
    return box(float(x0[0]), float(y0[0]), float(x1[0]), float(y1[0]))


def _write(path: Path, features: list[dict]) -> None:
    path.write_text(json.dumps({"type": "FeatureCollection", "features": features}))


def main() -> None:
    from agents.costmodel import MLPCostModel
    from agents.render import change_highlight, load_routes, map_layers, render_map
    from agents.vehicles import load_catalog
    from hophy_store.pipeline import build
    from hophy_store.store import open_store
    from hophy_store.updates import Block, Updater
    from planner import Planner
    from planner import baselines

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, help="Folder for the stores (default: temporary).")
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="hophy-images-"))
    work.mkdir(parents=True, exist_ok=True)
    agents = list(load_catalog().values())
    g_store, z_store = work / "gardiner.duckdb", work / "zion.duckdb"
    for name, path in (("gardiner", g_store), ("zion", z_store)):
        if not path.exists():
            build(path, map_name=name, agents=agents)

    # gardiner: the same pairs with every method
    planner = Planner(g_store, MLPCostModel(), "jackal", landmarks=None)
    pairs = [((40, 60), (330, 350)), ((300, 30), (60, 370)), ((180, 10), (200, 390))]
    # drawing order = file order: later methods are drawn narrower on top of earlier ones
    by_method: dict[str, list[dict]] = {m: [] for m in ("rrtconnect", "prm", "astar", "hophy")}
    for s, g in pairs:
        for method in ("astar", "hophy"):
            p = planner.query(s, g, method=method)
            if p.feasible:
                by_method[method].append(p.to_geojson())
        for method in ("prm", "rrtconnect"):
            p = baselines.plan(planner, method, s, g)
            if p.feasible:
                by_method[method].append(p.to_geojson())
    features = [f for fs in by_method.values() for f in fs]
    routes_file = work / "gardiner_routes.geojson"
    _write(routes_file, features)

    # gardiner: block an area in the middle of the first HOPHY route, then replan
    blocked = work / "gardiner_block.duckdb"
    shutil.copy(g_store, blocked)
    s, g = pairs[0]
    before = planner.query(s, g)
    mid = before.cells[len(before.cells) // 2]
    with open_store(blocked, write=True) as st:
        cs = Updater(st).apply(Block(area=_box(planner.grid, int(mid[0]), int(mid[1]), 12)))
        seq = st.seq()
    planner.apply(cs)
    after = planner.query(s, g)
    replan = []
    for p, ctx in ((before, "before block"), (after, "after block")):
        f = p.to_geojson()
        f["properties"]["context"] = ctx
        replan.append(f)
    replan_file = work / "gardiner_replan.geojson"
    _write(replan_file, replan)

    with open_store(g_store) as st:
        g_layers = map_layers(st)
    with open_store(blocked) as st:
        hl = change_highlight(st, seq)
    with open_store(z_store) as st:
        z_layers = map_layers(st)
    jobs = [
        (g_layers, "gardiner_landcover_routes.png", "landcover", routes_file, None,
         "gardiner: land cover over hillshade — three start-goal pairs, four methods"),
        (g_layers, "gardiner_block_replan.png", "gsnodes", replan_file, hl, None),
        (z_layers, "zion_coarse.png", "coarse", None, None, None),
        (z_layers, "zion_gsnodes.png", "gsnodes", None, None, None),
        (g_layers, "gardiner_grade.png", "grade", routes_file, None, None),
    ]
    for layers, name, layer, rfile, highlight, title in jobs:
        routes = load_routes(rfile, layers.grid) if rfile else ()
        rep = render_map(layers, HERE / name, layer=layer, routes=routes, highlight=highlight,
                         title=title, palette=True)
        print(f"{name}: {rep.width_px} x {rep.height_px} px, {(HERE / name).stat().st_size // 1024} KB")


if __name__ == "__main__":
    main()
