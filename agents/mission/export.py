"""Mission outputs: GeoJSON routes, Nav2 GPS waypoint files, a PNG of the plan, the matrices.

Files written by :func:`write_outputs` into one folder:

- ``routes.geojson``: a FeatureCollection in lon/lat: one LineString per agent (its full route)
  and one Point per task (``task`` index, ``agent``, ``order``) and per depot;
- ``waypoints_<agent>.yaml``: Nav2 GPS waypoint follower format, a top-level ``waypoints``
  list of ``{latitude, longitude, yaw}`` (degrees, degrees, radians ENU), points along the
  route every ``spacing_m`` metres plus every task;
- ``plan.png``: hillshaded elevation, routes per agent, tasks numbered, depots as squares;
- ``matrices.npz``: ``types`` (T,), per type ``time_s``, ``energy``, ``cost``, ``length_m``
  stacked ``(T, P, P)``, ``points_rc`` (P, 2), ``points_lonlat`` (P, 2), ``n_depots``,
  ``agent_names``, ``agent_types``, ``service_s`` (N,), ``return_to_depot``,
  ``allocation`` (N,), ``routes`` (A, N) padded with -1.  Points are the depots (one per
  agent, agent order) then the tasks; ``+inf`` = no path, ``NaN`` = not computed;
- ``plan.json``: :meth:`MissionPlan.summary` plus the file names.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from hophy_store.grid import to_lonlat

from .plan import MissionPlan

__all__ = ["write_outputs", "routes_geojson", "nav2_waypoints_yaml", "save_matrices",
           "load_matrices", "render_plan", "cells_lonlat"]


def cells_lonlat(grid: Any, cells: np.ndarray) -> np.ndarray:
    """``(n, 2)`` lon/lat of cell centres."""
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    xs, ys = grid.cell_to_map(cells[:, 0], cells[:, 1])
    return to_lonlat(grid.crs, np.stack([xs, ys], axis=1))


def routes_geojson(plan: MissionPlan, grid: Any) -> dict[str, Any]:
    """FeatureCollection (lon/lat) of the agents' routes, tasks and depots."""
    feats = []
    for a, ag in enumerate(plan.agents):
        ll = cells_lonlat(grid, plan.paths[a])
        feats.append({"type": "Feature",
                      "geometry": {"type": "LineString",
                                   "coordinates": np.round(ll, 8).tolist()},
                      "properties": {"kind": "route", "agent": ag.name, "type": ag.agent_type,
                                     "tasks": plan.routes[a].astype(int).tolist(),
                                     "time_s": float(plan.agent_time_s[a]),
                                     "energy": float(plan.agent_energy[a]),
                                     "length_m": float(plan.agent_length_m[a])}})
        dll = cells_lonlat(grid, np.array([ag.depot_rc]))[0]
        feats.append({"type": "Feature",
                      "geometry": {"type": "Point", "coordinates": np.round(dll, 8).tolist()},
                      "properties": {"kind": "depot", "agent": ag.name}})
    tll = cells_lonlat(grid, plan.tasks_rc)
    for j in range(len(plan.tasks_rc)):
        a = int(plan.assign[j])
        order = int(np.flatnonzero(plan.routes[a] == j)[0])
        feats.append({"type": "Feature",
                      "geometry": {"type": "Point", "coordinates": np.round(tll[j], 8).tolist()},
                      "properties": {"kind": "task", "task": j, "agent": plan.agents[a].name,
                                     "order": order, "service_s": float(plan.service_s[j])}})
    return {"type": "FeatureCollection", "features": feats}


def _waypoint_indices(cells: np.ndarray, cell_size_m: float, spacing_m: float,
                      must: set[int]) -> list[int]:
    """Indices along a cell path every ``spacing_m`` metres, plus ``must`` and the last."""
    if len(cells) == 0:
        return []
    step = np.linalg.norm(np.diff(cells, axis=0), axis=1) * cell_size_m
    along = np.concatenate([[0.0], np.cumsum(step)])
    keep = set(must) | {len(cells) - 1}
    nxt = spacing_m
    for i, d in enumerate(along):
        if d >= nxt:
            keep.add(i)
            nxt = d + spacing_m
    keep.discard(0)  # the robot starts there
    return sorted(keep) if keep else [len(cells) - 1]


def nav2_waypoints_yaml(plan: MissionPlan, grid: Any, a: int, *, spacing_m: float = 50.0) -> str:
    """Agent ``a``'s route in the Nav2 GPS waypoint follower YAML format."""
    cells = plan.paths[a]
    task_at = _task_positions(plan, a)
    idx = _waypoint_indices(cells, grid.cell_size_m, spacing_m, set(task_at.values()))
    ll = cells_lonlat(grid, cells[idx]) if idx else np.zeros((0, 2))
    xs, ys = grid.cell_to_map(cells[idx, 0], cells[idx, 1]) if idx else ([], [])
    lines = [f"# HOPHY mission route of agent {plan.agents[a].name} "
             f"({plan.agents[a].agent_type}): {len(idx)} waypoints, tasks "
             f"{plan.routes[a].astype(int).tolist()}", "waypoints:"]
    for k in range(len(idx)):
        if k + 1 < len(idx):
            yaw = math.atan2(ys[k + 1] - ys[k], xs[k + 1] - xs[k])  # ENU: 0 = east, CCW
        else:
            yaw = math.atan2(ys[k] - ys[k - 1], xs[k] - xs[k - 1]) if k > 0 else 0.0
        lines += [f"  - latitude: {ll[k, 1]:.9f}", f"    longitude: {ll[k, 0]:.9f}",
                  f"    yaw: {yaw:.6f}"]
    if not idx:
        lines[-1] = "waypoints: []"
    return "\n".join(lines) + "\n"


def _task_positions(plan: MissionPlan, a: int) -> dict[int, int]:
    """Task index -> index of its cell in ``plan.paths[a]`` (first visit in order)."""
    cells = plan.paths[a]
    out: dict[int, int] = {}
    start = 0
    for j in plan.routes[a]:
        target = plan.tasks_rc[int(j)]
        hit = np.flatnonzero((cells[start:, 0] == target[0]) & (cells[start:, 1] == target[1]))
        if hit.size:
            start = start + int(hit[0])
            out[int(j)] = start
    return out


def save_matrices(plan: MissionPlan, grid: Any, path: str | Path) -> None:
    """Write the matrices the allocation was optimised over (see the module docstring)."""
    types = sorted(plan.matrices)
    first = plan.matrices[types[0]]
    A, N = len(plan.agents), len(plan.tasks_rc)
    routes = np.full((A, N), -1, dtype=np.int64)
    for a, r in enumerate(plan.routes):
        routes[a, :len(r)] = r
    np.savez(path, format=np.array(1), types=np.array(types),
             time_s=np.stack([plan.matrices[t].time_s for t in types]),
             energy=np.stack([plan.matrices[t].energy for t in types]),
             cost=np.stack([plan.matrices[t].cost for t in types]),
             length_m=np.stack([plan.matrices[t].length_m for t in types]),
             points_rc=first.points_rc, points_lonlat=cells_lonlat(grid, first.points_rc),
             n_depots=np.array(first.n_depots),
             agent_names=np.array([ag.name for ag in plan.agents]),
             agent_types=np.array([ag.agent_type for ag in plan.agents]),
             service_s=plan.service_s, return_to_depot=np.array(plan.return_to_depot),
             allocation=plan.assign.astype(np.int64), routes=routes)


def load_matrices(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays written by :func:`save_matrices`."""
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def render_plan(plan: MissionPlan, inputs: Any, path: str | Path, *, title: str = "") -> None:
    """PNG of the plan over hillshaded elevation (matplotlib, no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..render import hillshade

    elev = inputs.elevation_m
    H, W = elev.shape
    stride = max(1, int(math.ceil(max(H, W) / 1600)))
    sub = elev[::stride, ::stride]
    fig, ax = plt.subplots(figsize=(10, 10 * H / max(W, 1)), dpi=120)
    ax.imshow(sub, cmap="gist_earth", extent=(0, W, H, 0), interpolation="nearest")
    ax.imshow(hillshade(sub, inputs.grid.cell_size_m * stride), cmap="gray", alpha=0.45,
              extent=(0, W, H, 0), interpolation="bilinear")
    colours = plt.get_cmap("tab10")
    for a, ag in enumerate(plan.agents):
        c = colours(a % 10)
        p = plan.paths[a]
        ax.plot(p[:, 1], p[:, 0], "-", color=c, lw=1.6,
                label=f"{ag.name} ({ag.agent_type}): {plan.agent_time_s[a]:.0f} s")
        ax.plot(ag.depot_rc[1], ag.depot_rc[0], "s", color=c, ms=9, mec="k")
        for k, j in enumerate(plan.routes[a]):
            r, col = plan.tasks_rc[int(j)]
            ax.plot(col, r, "o", color=c, ms=6, mec="k")
            ax.annotate(str(int(j)), (col, r), textcoords="offset points", xytext=(4, 4),
                        fontsize=7)
    ax.set_xlim(0, W)
    ax.set_ylim(H, 0)
    ax.set_title(title or f"mission: {len(plan.tasks_rc)} tasks, makespan "
                 f"{plan.makespan_s:.0f} s")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_xlabel("column")
    ax.set_ylabel("row")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_outputs(plan: MissionPlan, planner: Any, out_dir: str | Path, *,
                  spacing_m: float = 50.0, extra: dict[str, Any] | None = None) -> dict[str, str]:
    """Write every output file into ``out_dir`` (created); returns name -> path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    grid = planner.grid
    files: dict[str, str] = {}
    p = out / "routes.geojson"
    p.write_text(json.dumps(routes_geojson(plan, grid)))
    files["routes"] = str(p)
    for a, ag in enumerate(plan.agents):
        p = out / f"waypoints_{ag.name}.yaml"
        p.write_text(nav2_waypoints_yaml(plan, grid, a, spacing_m=spacing_m))
        files[f"waypoints_{ag.name}"] = str(p)
    p = out / "matrices.npz"
    save_matrices(plan, grid, p)
    files["matrices"] = str(p)
    p = out / "plan.png"
    render_plan(plan, planner.inputs, p)
    files["png"] = str(p)
    p = out / "plan.json"
    p.write_text(json.dumps({**plan.summary(), **(extra or {}), "files": files}, indent=1))
    files["plan"] = str(p)
    return files
