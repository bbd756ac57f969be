"""``hophy query`` and ``hophy costs``: paths and the directed costs they are scored on."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import click

from .common import emit, json_default


# -- query -------------------------------------------------------------------------------------

class MethodChoice(click.Choice):
    """``click.Choice`` over the registered method names (``planner.methods.METHODS``; with
    ``baselines_only``, the baselines), read on first use so that starting the CLI does not
    import the planner."""

    def __init__(self, *, baselines_only: bool = False) -> None:
        self.baselines_only = baselines_only
        self.case_sensitive = True

    @property
    def choices(self) -> tuple[str, ...]:  # type: ignore[override]
        from planner.methods import BASELINES, METHODS

        return BASELINES if self.baselines_only else tuple(METHODS)


def _cli_point(text: str, crs: str, what: str) -> tuple[float, float]:
    """CLI points are X,Y; with --crs cell, X is the column and Y the row."""
    from planner.coords import _pair

    x, y = _pair(text, what)
    return (y, x) if crs == "cell" else (x, y)


def _read_pairs(path: str, crs: str) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    import csv

    from hophy_store.errors import InputError

    p = Path(path)
    if not p.is_file():
        raise InputError(f"pairs file {path} does not exist")
    with p.open(newline="") as f:
        reader = csv.DictReader(f)
        need = {"sx", "sy", "gx", "gy"}
        if not reader.fieldnames or not need <= set(reader.fieldnames):
            raise InputError(f"pairs file {path} needs the header sx,sy,gx,gy "
                             f"(got {reader.fieldnames})")
        out = []
        for i, row in enumerate(reader, start=2):
            try:
                sx, sy, gx, gy = (float(row[k]) for k in ("sx", "sy", "gx", "gy"))
            except (TypeError, ValueError):
                raise InputError(f"{path}:{i}: sx,sy,gx,gy must be numbers, got {row}") from None
            if crs == "cell":
                out.append(((sy, sx), (gy, gx)))
            else:
                out.append(((sx, sy), (gx, gy)))
    return out


@click.command()
@click.argument("store", type=click.Path(dir_okay=False))
@click.option("--start", help="Start X,Y (with --crs cell: column,row).")
@click.option("--goal", help="Goal X,Y (with --crs cell: column,row).")
@click.option("--pairs", "pairs_file", type=click.Path(dir_okay=False),
              help="CSV with header sx,sy,gx,gy: many queries in one process, one JSON line each.")
@click.option("--crs", type=click.Choice(["cell", "map", "lonlat"]), default="cell",
              show_default=True, help="Coordinate system of the points.")
@click.option("--agent", default="jackal", show_default=True, help="Agent name in the store.")
@click.option("--method", type=MethodChoice(), default="hophy", show_default=True,
              help="hophy (hierarchical, EXACT), astar (full-grid oracle, EXACT) or a baseline "
                   "(FEASIBLE: a path, not certified optimal).")
@click.option("--time-limit", "time_limit_s", type=float, help="Seconds per query (TIMEOUT status).")
@click.option("--geojson", "geojson_out", type=click.Path(dir_okay=False),
              help="Write the path(s) as a GeoJSON FeatureCollection.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object per query.")
@click.option("--connect", "connect", multiple=True,
              help="Ask the running agent process --agent through the service at this endpoint.")
def query(store: str, start: str | None, goal: str | None, pairs_file: str | None, crs: str,
          agent: str, method: str, time_limit_s: float | None, geojson_out: str | None,
          as_json: bool, connect: tuple[str, ...]) -> None:
    """Plan a path (or many with --pairs) and print cost, length, time and energy."""
    from planner import Planner
    from planner.methods import MethodRunner

    from agents.costmodel import MLPCostModel

    if pairs_file is None and (start is None or goal is None):
        raise click.UsageError("give --start and --goal, or --pairs FILE.csv")
    if pairs_file is not None and (start is not None or goal is not None):
        raise click.UsageError("give either --start/--goal or --pairs, not both")
    pairs = (_read_pairs(pairs_file, crs) if pairs_file else
             [(_cli_point(start, crs, "start"), _cli_point(goal, crs, "goal"))])
    if connect:
        from .bus import query_remote

        if geojson_out:
            raise click.UsageError("--geojson needs the store file; drop --connect to use it")
        for d in query_remote(connect, store, pairs, crs=crs, agent=agent, method=method,
                              time_limit_s=time_limit_s):
            click.echo(json.dumps(d, default=json_default) if as_json or pairs_file
                       else _path_text(d))
        return
    runner = MethodRunner(Planner(store, MLPCostModel(), agent))
    features = []
    for s, g in pairs:
        path = runner.query(method, s, g, crs=crs, time_limit_s=time_limit_s)
        features.append(path.to_geojson())
        d = path.to_dict(with_path=True)
        if as_json or pairs_file:
            click.echo(json.dumps(d, default=json_default))
        else:
            click.echo(_path_text(d))
    if geojson_out:
        Path(geojson_out).write_text(json.dumps({"type": "FeatureCollection",
                                                 "features": features}))


def _path_text(d: dict[str, Any]) -> str:
    if not d["feasible"]:
        return f"{d['status']}: {d.get('message', '')} ({d['query_ms']:.1f} ms)"
    return (f"{d['status']} {d['method']} path for {d['agent']}: cost {d['cost']:.3f}, "
            f"{d['length_m']:.0f} m, {d['time_s']:.0f} s, energy {d['energy']:.0f} J, "
            f"{len(d['path_cells'])} cells, {d['query_ms']:.1f} ms, "
            f"{d['expansions']} expansions")


# -- costs / training --------------------------------------------------------------------------

@click.command()
@click.argument("store", type=click.Path(dir_okay=False))
@click.option("--agent", default="jackal", show_default=True, help="Agent name in the store.")
@click.option("--weather", type=click.Choice(["current", "dry", "light", "medium"]),
              default="current", show_default=True,
              help="current: the store's context state; dry/light/medium: that rain everywhere. "
                   "Blocked cells and GSNodes closed for the agent are +inf to enter either way.")
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False),
              help="Output GeoTIFF (8 bands N, NE, E, SE, S, SW, W, NW; +inf infeasible).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def costs(store: str, agent: str, weather: str, out_path: str, as_json: bool) -> None:
    """Export the directed transition costs of an agent as an 8-band GeoTIFF."""
    from dataclasses import replace

    import numpy as np

    from hophy_store.snapshot import from_store
    from hophy_store.store import open_store
    from planner.planner import cell_inputs

    from agents.costmodel import MLPCostModel
    from agents.export import export_costs
    from agents.vehicles import rain_friction_factor

    with open_store(store) as s:
        spec = s.agent(agent)
        snap = from_store(s)
    inputs = cell_inputs(snap, spec)  # blocked cells and GSNodes closed for the agent: +inf
    if weather != "current":
        friction = rain_friction_factor(snap.terrain.landcover, weather)
        inputs = replace(inputs, friction=np.ascontiguousarray(friction, dtype=np.float32))
    t = time.perf_counter()
    export_costs(inputs, spec, MLPCostModel(), out_path)
    out = {"out": out_path, "agent": agent, "weather": weather, "bands": 8,
           "height": snap.grid.height, "width": snap.grid.width,
           "seconds": round(time.perf_counter() - t, 3)}
    emit(out, as_json, lambda o: f"wrote {o['out']} ({o['height']} x {o['width']} cells, 8 bands, "
                                  f"agent {o['agent']}, weather {o['weather']})")


