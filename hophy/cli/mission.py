"""``hophy mission`` and ``hophy bench mission``: thin wrappers over :mod:`agents.mission`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click

from hophy_store.errors import InputError

from .common import emit, json_default

__all__ = ["mission", "bench_mission"]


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
    from agents.mission.run import run_mission

    out = run_mission(store, team, tasks=tasks_file, n_random=n_random, seed=seed,
                      service_s=service_s, return_to_depot=return_to_depot, depots=depots,
                      runs=runs, local_search=not no_local_search, coarsen=coarsen, nearest=nearest,
                      progress=not as_json,
                      out_dir=out_dir)
    emit(out, as_json, _mission_text)


def _load_bench_module() -> Any:
    import importlib.util

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_mission.py"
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
    Path(out_path).write_text(json.dumps(report, indent=1, default=json_default))
    click.echo(mod.table(report))
    click.echo(f"wrote {out_path}", err=True)
