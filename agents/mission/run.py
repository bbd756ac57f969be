"""Plan a mission on a store file in one call: planners for the team's agent types, the
tasks (a GeoJSON file or seeded random cells), the depots, the allocation, the outputs."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from hophy_store.errors import InputError
from hophy_store.geojson import read_geojson_file

__all__ = ["run_mission", "read_tasks_geojson"]


def read_tasks_geojson(path: str, grid: Any) -> tuple[np.ndarray, np.ndarray | None]:
    """Task cells ``(N, 2)`` from a GeoJSON file of Points (lon/lat), and per-task
    ``service_s`` when every feature has that property (else None)."""
    from planner.coords import parse_point

    doc = read_geojson_file(path, "tasks file", "a GeoJSON of Points in lon/lat")
    feats = doc.get("features", [doc]) if isinstance(doc, dict) else []
    cells, service = [], []
    for i, f in enumerate(feats):
        geom = f.get("geometry") or {}
        if geom.get("type") != "Point":
            raise InputError(f"{path}: feature {i} is a {geom.get('type')!r}, tasks must be Points")
        lon, lat = geom.get("coordinates", [None, None])[:2]
        r, c = parse_point((lon, lat), "lonlat", grid, what=f"task {i}")
        if not grid.contains(r, c):
            raise InputError(f"{path}: task {i} at lon/lat ({lon}, {lat}) is outside the map")
        cells.append((r, c))
        service.append((f.get("properties") or {}).get("service_s"))
    if not cells:
        raise InputError(f"{path} holds no Point features")
    svc = None if any(s is None for s in service) else np.asarray(service, dtype=np.float64)
    return np.asarray(cells, dtype=np.int64), svc


def _depots(text: tuple[str, ...], n_agents: int, planners: dict, seed: int) -> list[tuple[int, int]]:
    from planner.coords import _pair

    from .plan import random_tasks

    if not text:
        pts = random_tasks(planners, n_agents, seed + 7919)
        return [tuple(int(v) for v in rc) for rc in pts]
    cells = []
    for t in text:
        x, y = _pair(t, "depot")
        cells.append((int(y), int(x)))  # X,Y = column,row as in `hophy query --crs cell`
    if len(cells) == 1:
        cells = cells * n_agents
    if len(cells) != n_agents:
        raise InputError(f"give one --depot for all agents or one per agent ({n_agents}), "
                         f"got {len(cells)}")
    return cells


def run_mission(store: Any, team: str, *, tasks: str | None, n_random: int | None, seed: int,
                service_s: float, return_to_depot: bool, depots: tuple[str, ...] = (),
                runs: int = 10, local_search: bool = True, threads: int = 2, coarsen: int = 1,
                nearest: int = 0,
                progress: bool = False, out_dir: str | None = None,
                with_paths: bool = False) -> dict[str, Any]:
    """Plan a mission on ``store`` (a store path, or a ``hophy_store.snapshot.Snapshot``) for
    ``team`` (``"jackal:3,warthog:2"``) with the shipped cost model; returns the summary (and
    writes the plan's files under ``out_dir``).  ``with_paths`` adds ``paths_rc``: each
    agent's route cells ``[[row, col], ...]``, in the order of ``agents``, and ``waypoints``:
    the indices of its task cells in that route (what a route executor keeps on a replan).

    Tasks come from ``tasks`` (a GeoJSON file of lon/lat Points, optional ``service_s``
    property) or are ``n_random`` seeded random cells every type can reach; ``depots`` are
    ``"X,Y"`` cells (column,row), one for all or one per agent (default: seeded random)."""
    from planner import Planner

    from ..costmodel import MLPCostModel
    from .ga import GAConfig
    from .plan import MissionAgent, allocate, parse_team, random_tasks

    if (tasks is None) == (n_random is None):
        raise InputError("give either --tasks FILE.geojson or --random N")
    t0 = time.perf_counter()
    members = parse_team(team)
    model = MLPCostModel()
    planners = {name: Planner(store, model, name, landmarks=None) for name, _ in members}
    load_s = time.perf_counter() - t0
    grid = next(iter(planners.values())).grid
    svc: Any = service_s
    if tasks is not None:
        tasks_rc, file_svc = read_tasks_geojson(tasks, grid)
        if file_svc is not None:
            svc = file_svc
    else:
        if n_random < 1:
            raise InputError(f"--random needs at least 1 task, got {n_random}")
        tasks_rc = random_tasks(planners, n_random, seed)
    n_agents = sum(n for _, n in members)
    depot_cells = _depots(depots, n_agents, planners, seed)
    agents, k = [], 0
    for name, n in members:
        for i in range(n):
            agents.append(MissionAgent(f"{name}{i + 1}", name, depot_cells[k]))
            k += 1
    cfg = GAConfig(runs=runs, seed=seed, local_search=local_search)
    plan = allocate(planners, agents, tasks_rc, service_s=svc, return_to_depot=return_to_depot,
                    config=cfg, threads=threads, coarsen=coarsen, nearest=nearest,
                    progress=progress)
    label = store if isinstance(store, str) else getattr(store, "map_name", str(store))
    out = {"store": label, "seed": seed, "coarsen": coarsen, **plan.summary(), "load_s": round(load_s, 3),
           "total_s": round(time.perf_counter() - t0, 3),
           "tasks_rc": plan.tasks_rc.astype(int).tolist()}
    if with_paths:
        from .plan import task_waypoints

        out["paths_rc"] = [p.astype(int).tolist() for p in plan.paths]
        out["waypoints"] = [task_waypoints(plan, a).astype(int).tolist()
                            for a in range(len(plan.agents))]
    if out_dir:
        from .export import write_outputs

        out["files"] = write_outputs(plan, planners[agents[0].agent_type], out_dir,
                                     extra={"store": label, "seed": seed})
    return out
