"""Benchmark directed traversal-cost evaluation (informational; goal: whole zion-fine <= 5 s).

Map: the shipped ``zion-fine`` terrain (Zion SRTM + NLCD on 13 m cells, ~3300 x 2600), dry,
Jackal.  ``--scale s`` crops the map to its top-left ``s`` fraction of rows and columns (CI).
Measured (median of ``--repeats``; wall and process CPU time, load average recorded):

- compiled (numba kernels, ``MLPCostModel.directed_costs``): whole grid (all threads and one
  thread), a centred window of 10 % of the cells, and ``cell_costs`` on that window's cells;
- torch (features and rules in numpy, the MLP in torch float32, 2 threads): the same window,
  and the whole grid unless ``--skip-torch-full``.

The compiled and torch answers are compared (feasibility identical, max relative difference).

    python benchmarks/bench_costs.py --out bench_costs.json
    python benchmarks/bench_costs.py --scale 0.2 --repeats 1 --out ci.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np

from hophy_store.maps import load_map
from planner.costs import CellInputs

from agents.costmodel import MLPCostModel, find_weights, load_weights
from agents.vehicles import get_agent, rain_friction_factor


def _inputs(scale: float) -> CellInputs:
    t = load_map("zion-fine")
    h, w = t.grid.shape
    hh, ww = max(8, int(h * scale)), max(8, int(w * scale))
    from dataclasses import replace

    grid = replace(t.grid, height=hh, width=ww)
    sl = (slice(0, hh), slice(0, ww))
    return CellInputs(
        grid=grid,
        elevation_m=np.ascontiguousarray(t.elevation_m[sl]),
        landcover=np.ascontiguousarray(t.landcover[sl]),
        roughness=np.ascontiguousarray(np.nan_to_num(t.roughness[sl])),
        valid=np.ascontiguousarray(t.valid[sl]),
        friction=rain_friction_factor(t.landcover[sl], "dry"),
        blocked=np.zeros((hh, ww), bool),
    )


def _timed(fn, repeats: int) -> tuple[dict[str, float], object]:
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return {"wall_s": statistics.median(walls), "cpu_s": statistics.median(cpus)}, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--agent", default="jackal")
    ap.add_argument("--skip-torch-full", action="store_true")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()

    import torch

    torch.set_num_threads(2)
    from agents.train import torch_directed_costs

    agent = get_agent(args.agent)
    inp = _inputs(args.scale)
    h, w = inp.grid.shape
    side = np.sqrt(0.1)
    wh, ww = int(h * side), int(w * side)
    win = ((h - wh) // 2, (w - ww) // 2, (h - wh) // 2 + wh, (w - ww) // 2 + ww)
    win_cells = (np.arange(win[0], win[2])[:, None] * w + np.arange(win[1], win[3])[None, :]).ravel()
    model = MLPCostModel()
    weights = load_weights(find_weights(agent))
    model.directed_costs(inp, agent, (0, 0, 8, 8))  # compile / load the numba cache
    model.cell_costs(inp, agent, win_cells[:10])

    rows = []

    def record(name: str, n_moves: int, t: dict[str, float]) -> None:
        rows.append({"what": name, "transitions": n_moves, **t,
                     "transitions_per_s": n_moves / t["wall_s"]})

    t, full = _timed(lambda: model.directed_costs(inp, agent), args.repeats)
    record("compiled, whole grid", 8 * h * w, t)
    import numba

    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    t, _ = _timed(lambda: model.directed_costs(inp, agent), 1)
    record("compiled, whole grid, 1 thread", 8 * h * w, t)
    numba.set_num_threads(threads)
    t, wc = _timed(lambda: model.directed_costs(inp, agent, win), args.repeats)
    record("compiled, 10 % window", 8 * wh * ww, t)
    t, cc = _timed(lambda: model.cell_costs(inp, agent, win_cells), args.repeats)
    record("compiled, 10 % as cell set", 8 * win_cells.size, t)
    assert np.array_equal(wc, full[:, win[0]:win[2], win[1]:win[3]])
    assert np.array_equal(cc, wc.reshape(8, -1))

    t, tw = _timed(lambda: torch_directed_costs(inp, agent, weights, win, dtype="float32"), 1)
    record("torch float32, 10 % window", 8 * wh * ww, t)
    agree = {"same_feasibility": bool(np.array_equal(np.isfinite(tw), np.isfinite(wc)))}
    f = np.isfinite(tw) & np.isfinite(wc)
    agree["max_rel_diff"] = float((np.abs(tw[f].astype(np.float64) - wc[f]) / wc[f]).max())
    if not args.skip_torch_full:
        t, _ = _timed(lambda: torch_directed_costs(inp, agent, weights, None, dtype="float32"), 1)
        record("torch float32, whole grid", 8 * h * w, t)

    load = os.getloadavg()
    result = {
        "map": "zion-fine", "scale": args.scale, "grid": [h, w], "agent": agent.name,
        "feasible_fraction": float(np.isfinite(full).mean()),
        "threads_numba": threads,
        "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
        "load_average_1_5_15": load, "compiled_vs_torch_window": agree, "rows": rows,
        "goal": "whole grid <= 5 s wall on 2 cores",
    }
    print(f"zion-fine x{args.scale}: {h} x {w} cells, {agent.name}, "
          f"{result['feasible_fraction']:.1%} feasible moves, load {load[0]:.1f}")
    print(f"{'what':30s} {'transitions':>12s} {'wall s':>8s} {'cpu s':>8s} {'M trans/s':>10s}")
    for r in rows:
        print(f"{r['what']:30s} {r['transitions']:12d} {r['wall_s']:8.3f} {r['cpu_s']:8.3f} "
              f"{r['transitions_per_s'] / 1e6:10.2f}")
    print(f"compiled vs torch (window): {agree}")
    if args.out:
        args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
