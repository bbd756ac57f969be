"""Build a store from a shipped map, plan a path, make it rain, plan again.

    python examples/quickstart.py [OUT_DIR]
"""

import sys
import tempfile
from pathlib import Path

import hophy_store
from agents.costmodel import MLPCostModel
from agents.vehicles import load_catalog
from hophy_store.updates import Rain, Updater
from planner import Planner


def main(out_dir: Path) -> None:
    store = out_dir / "gardiner.duckdb"
    report = hophy_store.build(store, map_name="gardiner", agents=list(load_catalog().values()),
                               overwrite=True)
    print(f"built {report.summary['gsnodes']} GSNodes in {report.build_s:.1f} s")

    with hophy_store.open(store) as st:
        planner = Planner(st, MLPCostModel(), "jackal")
    start, goal = (30, 20), (340, 380)  # (row, col) cells
    dry = planner.query(start, goal)
    oracle = planner.query(start, goal, method="astar", heuristic="octile")
    print(f"dry: {dry.status}, cost {dry.cost:.2f} (pixel A*: {oracle.cost:.2f}), "
          f"{dry.length_m:.0f} m, {dry.time_s / 60:.0f} min, {dry.query_ms:.1f} ms")

    with hophy_store.open(store, write=True) as st:
        change = Updater(st).apply(Rain("medium"))
    print(f"rain: change set {change.seq} touched {change.summary()['nodes']} GSNodes")
    info = planner.apply(change)
    wet = planner.query(start, goal)
    print(f"wet: cost {wet.cost:.2f} (+{100 * (wet.cost / dry.cost - 1):.1f} %), "
          f"{info['tiles_dropped']} cost tiles recomputed lazily")
    assert wet.cost >= dry.cost and abs(dry.cost - oracle.cost) <= 1e-6 * oracle.cost


if __name__ == "__main__":
    if len(sys.argv) > 1:
        main(Path(sys.argv[1]))
    else:
        with tempfile.TemporaryDirectory() as tmp:
            main(Path(tmp))
