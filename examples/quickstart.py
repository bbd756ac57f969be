"""Build a store from a shipped map, plan a path, make it rain, plan again.

    python examples/quickstart.py [OUT_DIR]
"""

import sys
import tempfile
from pathlib import Path

import hophy
from planner.methods import query_with


def main(out_dir: Path) -> None:
    store = out_dir / "gardiner.duckdb"
    built = hophy.build(store, "gardiner", overwrite=True)
    print(f"built {built.report.summary['gsnodes']} GSNodes in {built.report.build_s:.1f} s, "
          f"landmark tables in {sum(built.landmarks_s.values()):.1f} s")

    planner = hophy.planner(store, "jackal")
    start, goal = hophy.Cell(row=30, col=20), hophy.Cell(row=340, col=380)
    dry = planner.query(start, goal)
    oracle = query_with(planner, "astar", start, goal, heuristic="octile")
    print(f"dry: {dry.status}, cost {dry.cost:.2f} (pixel A*: {oracle.cost:.2f}), "
          f"{dry.length_m:.0f} m, {dry.time_s / 60:.0f} min, {dry.query_ms:.1f} ms")

    change = hophy.update(store, hophy.Rain("medium"))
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
