"""``hophy mission`` and ``hophy bench mission``: thin wrappers over :mod:`agents.mission`.

``register(group)`` attaches them to ``hophy`` (``bench`` is shared: an existing ``bench``
group gets the ``mission`` subcommand, otherwise one is created).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import click
import numpy as np

from hophy_store.errors import InputError

from .cli_common import emit, json_default

__all__ = ["register", "run_mission", "read_tasks_geojson"]


_emit = emit
_json_default = json_default


def read_tasks_geojson(path: str, grid: Any) -> tuple[np.ndarray, np.ndarray | None]:
    """Task cells ``(N, 2)`` from a GeoJSON file of Points (lon/lat), and per-task
    ``service_s`` when every feature has that property (else None)."""
    from planner.coords import parse_point

    p = Path(path)
    if not p.is_file():
        raise InputError(f"tasks file {path} does not exist; give a GeoJSON of Points in lon/lat")
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"tasks file {path} is not GeoJSON: {exc}") from None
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

    from .mission.plan import random_tasks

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


def run_mission(store: str, team: str, *, tasks: str | None, n_random: int | None, seed: int,
                service_s: float, return_to_depot: bool, depots: tuple[str, ...] = (),
                runs: int = 10, local_search: bool = True, threads: int = 2, coarsen: int = 1,
                nearest: int = 0,
                progress: bool = False, out_dir: str | None = None) -> dict[str, Any]:
    """Plan a mission on ``store``; returns the summary (and writes files under ``out_dir``)."""
    from planner import Planner

    from .costmodel import MLPCostModel
    from .mission import GAConfig, MissionAgent, allocate
    from .mission.plan import parse_team, random_tasks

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
    out = {"store": store, "seed": seed, "coarsen": coarsen, **plan.summary(), "load_s": round(load_s, 3),
           "total_s": round(time.perf_counter() - t0, 3),
           "tasks_rc": plan.tasks_rc.astype(int).tolist()}
    if out_dir:
        from .mission.export import write_outputs

        out["files"] = write_outputs(plan, planners[agents[0].agent_type], out_dir,
                                     extra={"store": store, "seed": seed})
    return out


def _mission_text(o: dict[str, Any]) -> str:
    lines = [f"mission on {o['store']}: {o['n_tasks']} tasks, makespan {o['makespan_s']:.1f} s, "
             f"energy {o['total_energy']:.0f} J (matrices {o['matrix_s']:.2f} s, "
             f"optimisation {o['optimise_s']:.2f} s)"]
    for a in o["agents"]:
        lines.append(f"  {a['name']:<10} {a['type']:<8} {a['time_s']:9.1f} s  "
                     f"{a['length_m']:8.0f} m  tasks {a['tasks']}")
    if o["infeasible_pairs"]:
        lines.append(f"  {len(o['infeasible_pairs'])} ordered pairs have no path for some type")
    if "files" in o:
        lines.append(f"  outputs: {', '.join(sorted(o['files'].values()))}")
    return "\n".join(lines)


@click.command()
@click.argument("store", type=click.Path(dir_okay=False, exists=True))
@click.option("--agents", "team", required=True,
              help="Team as TYPE:COUNT,... (agent names in the store), e.g. jackal:3,warthog:2.")
@click.option("--tasks", "tasks_file", type=click.Path(dir_okay=False),
              help="GeoJSON of task Points in lon/lat (optional property service_s).")
@click.option("--random", "n_random", type=int, help="N seeded random tasks feasible for every type.")
@click.option("--seed", default=0, show_default=True, help="Seed for random tasks, depots and the GA.")
@click.option("--service-s", default=0.0, show_default=True, help="Seconds spent at each task.")
@click.option("--depot", "depots", multiple=True,
              help="Depot cell X,Y (column,row): once for all agents or once per agent "
                   "(default: seeded random cells).")
@click.option("--return", "return_to_depot", is_flag=True,
              help="Agents return to their depot (default: the mission ends at the last task).")
@click.option("--runs", default=10, show_default=True, help="Seeded GA runs (best is kept).")
@click.option("--no-local-search", is_flag=True, help="GA only, without the local-search step.")
@click.option("--nearest", default=0, show_default=True,
              help="exact searches only to each point's K nearest targets (0: all); the plan's "
                   "legs are made exact afterwards")
@click.option("--coarsen", default=1, show_default=True,
              help="1: exact cost-optimal matrices; K>1: faster matrices on a K-times coarser "
                   "search grid (near-optimal routes, see docs/mission.md).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False),
              help="Write routes.geojson, waypoints_<agent>.yaml, plan.png, matrices.npz, plan.json.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def mission(store: str, team: str, tasks_file: str | None, n_random: int | None, seed: int,
            service_s: float, depots: tuple[str, ...], return_to_depot: bool, runs: int,
            no_local_search: bool, nearest: int, coarsen: int, out_dir: str | None,
            as_json: bool) -> None:
    """Allocate tasks to a heterogeneous team and plan its routes (min-max makespan)."""
    if (tasks_file is None) == (n_random is None):
        raise click.UsageError("give either --tasks FILE.geojson or --random N")
    out = run_mission(store, team, tasks=tasks_file, n_random=n_random, seed=seed,
                      service_s=service_s, return_to_depot=return_to_depot, depots=depots,
                      runs=runs, local_search=not no_local_search, coarsen=coarsen, nearest=nearest,
                      progress=not as_json,
                      out_dir=out_dir)
    _emit(out, as_json, _mission_text)


@click.group("bench")
def bench() -> None:
    """Benchmarks on the shipped maps (table + JSON)."""


def _load_bench_module() -> Any:
    import importlib.util

    path = Path(__file__).resolve().parent.parent / "benchmarks" / "bench_mission.py"
    if not path.is_file():
        raise InputError(f"benchmark script {path} not found; run from a HOPHY source checkout")
    spec = importlib.util.spec_from_file_location("bench_mission", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _ints(text: str, what: str) -> tuple[int, ...]:
    try:
        return tuple(int(k) for k in text.split(",") if k.strip())
    except ValueError:
        raise InputError(f"{what} takes comma-separated integers, got {text!r}") from None


@click.command("mission")
@click.option("--maps", "maps_", default="zion,zion-fine", show_default=True,
              help="Comma-separated shipped maps.")
@click.option("--cases", default="2x20,5x50", show_default=True,
              help="Comma-separated AGENTSxTASKS cases (agents alternate jackal, warthog).")
@click.option("--runs", default=10, show_default=True, help="GA runs per case.")
@click.option("--oracle-pairs", default=60, show_default=True,
              help="Per-pair pixel-A* oracle queries per case and type (0: all pairs).")
@click.option("--cache", default="results/stores", show_default=True,
              type=click.Path(file_okay=False), help="Folder for the benchmark stores.")
@click.option("--out", "out_path", default="results/mission.json", show_default=True,
              type=click.Path(dir_okay=False), help="JSON report.")
@click.option("--seed", default=0, show_default=True)
@click.option("--coarsen", default="2", show_default=True,
              help="Comma-separated coarse-matrix factors to run as well ('' for none).")
@click.option("--nearest", default="10", show_default=True,
              help="Comma-separated K: also run with matrices exact to each point's K nearest "
                   "('' for none).")
@click.option("--baseline", type=click.Choice(["prm", "clear", "rrtstar", "rrtconnect"]),
              default=None, help="Also plan on a baseline planner's per-pair travel times.")
@click.option("--baseline-max-tasks", default=20, show_default=True,
              help="Run the baseline only on cases with at most this many tasks.")
def bench_mission(maps_: str, cases: str, runs: int, oracle_pairs: int, cache: str,
                  out_path: str, seed: int, coarsen: str, nearest: str, baseline: str | None,
                  baseline_max_tasks: int) -> None:
    """Mission benchmark: matrices + GA time and makespan, HOPHY vs pixel-A* oracle."""
    mod = _load_bench_module()
    report = mod.run(maps=[m for m in maps_.split(",") if m], cases=mod.parse_cases(cases),
                     runs=runs, oracle_pairs=oracle_pairs, cache=Path(cache), seed=seed,
                     coarsen=_ints(coarsen, "--coarsen"), nearest=_ints(nearest, "--nearest"),
                     baseline=baseline, baseline_max_tasks=baseline_max_tasks)
    Path(out_path).parent.mkdir(parents=True, exist_ok=True)
    Path(out_path).write_text(json.dumps(report, indent=1, default=_json_default))
    click.echo(mod.table(report))
    click.echo(f"wrote {out_path}", err=True)


def register(group: click.Group) -> None:
    """Attach ``mission`` and ``bench mission`` to the ``hophy`` group."""
    group.add_command(mission)
    existing = group.commands.get("bench")
    target = existing if isinstance(existing, click.Group) else bench
    target.add_command(bench_mission)
    if target is bench:
        group.add_command(bench)
