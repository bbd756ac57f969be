"""The ``hophy`` command line.  Each command is a thin wrapper over a library function."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any, Callable

import click

from hophy_store.errors import HophyError

from .cli_common import emit, json_default


_emit = emit
_json_default = json_default


class _Group(click.Group):
    """Turns HOPHY's own errors into one clear line and exit code 2, not a traceback."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except HophyError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(2)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option("0.1.0", prog_name="hophy")
def main() -> None:
    """HOPHY: hierarchical off-road path and mission planning over real terrain."""


def _log(quiet: bool) -> Callable[[str], None]:
    return (lambda _m: None) if quiet else (lambda m: click.echo(m, err=True))


# -- build / info / sql -----------------------------------------------------------------------

@main.command()
@click.option("--map", "map_name", help="A shipped map (see `hophy maps`).")
@click.option("--dem", type=click.Path(dir_okay=False), help="DEM GeoTIFF.")
@click.option("--landcover", type=click.Path(dir_okay=False), help="Land-cover GeoTIFF.")
@click.option("--legend", default="nlcd", show_default=True,
              help="Land-cover legend: nlcd, nalcms, worldcover, nlcd8, hophy8 or a CSV path.")
@click.option("--default-class", help="HOPHY class for a DEM without land cover (e.g. herbaceous).")
@click.option("--cell-size", type=float, help="Target cell size in metres (default: the DEM's).")
@click.option("--crs", help="Target metric CRS, e.g. EPSG:32612 (default: UTM zone of the centre).")
@click.option("--grid-from", type=click.Choice(["auto", "dem", "landcover"]), default="auto",
              show_default=True, help="Reuse this raster's grid exactly (auto: the overlap, "
              "on the DEM's cell size).")
@click.option("--bbox", help="Crop to W,S,E,N in lon/lat degrees.")
@click.option("--preset", type=click.Choice(["wharton", "humphrey", "rainier"]),
              help="Paper parameter preset (default: by map or grid size).")
@click.option("--a-fine", type=int, help="A_fine: minimum fine segment area (cells).")
@click.option("--alpha-f", type=int, help="alpha_f: fine MorphSimplify scale (cells).")
@click.option("--alpha-c", type=int, help="alpha_c: coarse MorphSimplify scale (cells).")
@click.option("--a-min", type=int, help="A_min: minimum coarse region area (cells).")
@click.option("--name", help="Map name stored in the file (default: --map or the store's stem).")
@click.option("--store", "store_path", required=True, type=click.Path(dir_okay=False),
              help="Output store file (.duckdb).")
@click.option("--overwrite", is_flag=True, help="Replace an existing store file.")
@click.option("--landmarks", "n_landmarks", default=32, show_default=True,
              help="ALT landmark tables per agent (0: none; queries then use a weaker bound).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@click.option("--quiet", is_flag=True, help="No progress output.")
def build(map_name: str | None, dem: str | None, landcover: str | None, legend: str,
          default_class: str | None, cell_size: float | None, crs: str | None,
          grid_from: str, bbox: str | None, preset: str | None, a_fine: int | None, alpha_f: int | None, alpha_c: int | None,
          a_min: int | None, name: str | None, store_path: str, overwrite: bool,
          n_landmarks: int, as_json: bool, quiet: bool) -> None:
    """Build a store from a shipped map or a DEM + land-cover pair."""
    from hophy_store.hierarchy import BuildParams
    from hophy_store.ingest import load_terrain
    from hophy_store.maps import map_spec
    from hophy_store.pipeline import build as build_store

    from .vehicles import load_catalog

    if (map_name is None) == (dem is None):
        raise click.UsageError("give either --map NAME or --dem FILE (with --landcover FILE "
                               "or --default-class CLASS)")
    base: BuildParams | None = None
    if preset:
        base = BuildParams.from_preset(preset)
    elif map_name:
        base = BuildParams.from_preset(map_spec(map_name).preset)
    overrides = {k: v for k, v in (("a_fine", a_fine), ("alpha_f", alpha_f),
                                   ("alpha_c", alpha_c), ("a_min", a_min)) if v is not None}
    terrain = None
    if dem is not None:
        terrain = load_terrain(dem, landcover, legend=legend, crs=crs, cell_size_m=cell_size,
                               default_class=default_class, grid_from=grid_from,
                               bbox_lonlat=_bbox(bbox))
        if base is None:
            base = BuildParams.for_size(int(terrain.valid.sum()))
    if overrides:
        b = base or BuildParams()
        base = BuildParams(**{"a_fine": b.a_fine, "alpha_f": b.alpha_f, "alpha_c": b.alpha_c,
                              "a_min": b.a_min, **overrides}, preset="custom")
    t0 = time.perf_counter()
    report = build_store(store_path, map_name=name or map_name, terrain=terrain, params=base,
                         agents=list(load_catalog().values()), overwrite=overwrite,
                         progress=not (quiet or as_json),
                         log=_log(quiet or as_json))
    prep = _prepare(store_path, None, n_landmarks, progress=not (quiet or as_json))
    out = {**report.to_dict(), "landmarks": prep, "total_s": round(time.perf_counter() - t0, 3)}
    _emit(out, as_json, lambda o: (
        f"built {o['store']} ({o['map']}): {o['gsnodes']} GSNodes, {o['coarse_regions']} coarse "
        f"regions, {o['gsnode_edges']} directed edges in {o['total_s']:.1f} s"))


def _bbox(text: str | None) -> tuple[float, float, float, float] | None:
    if text is None:
        return None
    parts = text.split(",")
    try:
        w, s_, e, n = (float(p) for p in parts)
    except ValueError:
        raise click.BadParameter(f"{text!r} must be four numbers W,S,E,N (lon/lat degrees)",
                                 param_hint="--bbox") from None
    return (w, s_, e, n)


def _prepare(store: str, agents: list[str] | None, n: int, *, progress: bool
             ) -> dict[str, float]:
    """Compute and save landmark tables per agent; returns seconds per agent."""
    from hophy_store.store import open_store
    from planner import Planner

    from .costmodel import MLPCostModel

    if n <= 0:
        return {}
    with open_store(store) as s:
        names = agents or [a.name for a in s.agents()]
        model = MLPCostModel()
        out = {}
        for name in names:
            t = time.perf_counter()
            planner = Planner(s, model, name, landmarks=None)
            planner.build_landmarks(n, progress=progress, save=True)
            out[name] = round(time.perf_counter() - t, 2)
    return out


@main.command()
@click.argument("store", type=click.Path(dir_okay=False))
@click.option("--agent", "agents", multiple=True, help="Agent(s) to prepare (default: all).")
@click.option("--landmarks", "n_landmarks", default=32, show_default=True,
              help="Landmarks per agent.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def prepare(store: str, agents: tuple[str, ...], n_landmarks: int, as_json: bool) -> None:
    """Compute the per-agent landmark tables that make exact queries fast."""
    if n_landmarks < 1:
        raise click.BadParameter("need at least 1 landmark", param_hint="--landmarks")
    out = {"store": store, "landmarks": n_landmarks,
           "seconds": _prepare(store, list(agents) or None, n_landmarks, progress=not as_json)}
    _emit(out, as_json, lambda o: "\n".join(f"{a}: {t:.1f} s" for a, t in o["seconds"].items()))


@main.command()
@click.argument("store", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def info(store: str, as_json: bool) -> None:
    """Grid, CRS, build parameters and table counts of a store."""
    from hophy_store.store import open_store

    with open_store(store) as s:
        out = s.info()

    def text(o: dict[str, Any]) -> str:
        c = o["counts"]
        return "\n".join([
            f"store        {o['store']}",
            f"map          {o['map']}",
            f"grid         {o['height']} x {o['width']} cells of {o['cell_size_m']:.2f} m "
            f"({o['valid_cells']} valid)",
            f"crs          {o['crs']}",
            f"params       A_fine={o['params']['a_fine']} alpha_f={o['params']['alpha_f']} "
            f"alpha_c={o['params']['alpha_c']} A_min={o['params']['a_min']} ({o['params']['preset']})",
            f"gsnodes      {c['gsnodes']}",
            f"regions      {c['coarse_regions']}",
            f"edges        {c['gsnode_edges']} (GSNode), {c['coarse_edges']} (coarse)",
            f"hyperedges   {c['hyperedges']} ({c['memberships']} memberships)",
            f"agents       {', '.join(o['agents'])}",
            f"seq          {o['seq']}",
        ])

    _emit(out, as_json, text)


@main.command()
@click.argument("store", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def migrate(store: str, as_json: bool) -> None:
    """Upgrade a store written by an older hophy to this schema version, in place (one
    transaction; its changelog, state and landmark tables are kept)."""
    from hophy_store.store import SCHEMA_VERSION, open_store, stored_schema_version

    before = stored_schema_version(store)
    with open_store(store, write=True):
        pass
    out = {"store": store, "from": before, "to": SCHEMA_VERSION}
    _emit(out, as_json, lambda o: (f"{o['store']}: schema {o['from']} -> {o['to']}"
                                   if o["from"] != o["to"] else
                                   f"{o['store']}: already at schema {o['to']}"))


@main.command()
@click.argument("store", type=click.Path(dir_okay=False))
@click.argument("query")
@click.option("--max-rows", default=10_000, show_default=True, help="Refuse larger results.")
@click.option("--timeout", "timeout_s", default=30.0, show_default=True, help="Seconds.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object {columns, rows}.")
@click.option("--connect", "connect", multiple=True,
              help="Run it through the store service at this endpoint (STORE: served store or map).")
def sql(store: str, query: str, max_rows: int, timeout_s: float, as_json: bool,
        connect: tuple[str, ...]) -> None:
    """Run one read-only SELECT on a store and print the rows."""
    from hophy_store.store import open_store

    if connect:
        from .cli_bus import sql_remote

        out = sql_remote(connect, store, query, max_rows=max_rows, timeout_s=timeout_s)
        _emit(out, as_json, lambda o: _table_text(o["columns"], o["rows"]))
        return
    with open_store(store) as s:
        tab = s.sql(query, max_rows=max_rows, timeout_s=timeout_s)
    rows = [list(r.values()) for r in tab.to_pylist()]
    out = {"columns": tab.column_names, "rows": rows}
    _emit(out, as_json, lambda o: _table_text(o["columns"], o["rows"]))


def _table_text(columns: list[str], rows: list[list[Any]]) -> str:
    cells = [[_fmt(v) for v in r] for r in rows]
    widths = [max([len(c)] + [len(r[i]) for r in cells]) for i, c in enumerate(columns)]
    line = "  ".join(c.ljust(w) for c, w in zip(columns, widths))
    body = ["  ".join(v.ljust(w) for v, w in zip(r, widths)) for r in cells]
    return "\n".join([line, "  ".join("-" * w for w in widths), *body,
                      f"({len(rows)} row{'s' if len(rows) != 1 else ''})"])


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (bytes, bytearray)):
        return f"<{len(v)} bytes>"
    return str(v)


@main.command("maps")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def maps_cmd(as_json: bool) -> None:
    """List the maps shipped with HOPHY."""
    from hophy_store.maps import list_maps

    specs = list_maps()
    out = {"maps": [{"name": m.name, "description": m.description, "preset": m.preset}
                    for m in specs]}
    _emit(out, as_json, lambda o: "\n".join(
        f"{m['name']:<12} {m['preset']:<9} {m['description']}" for m in o["maps"]))


# -- query -------------------------------------------------------------------------------------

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


@main.command()
@click.argument("store", type=click.Path(dir_okay=False))
@click.option("--start", help="Start X,Y (with --crs cell: column,row).")
@click.option("--goal", help="Goal X,Y (with --crs cell: column,row).")
@click.option("--pairs", "pairs_file", type=click.Path(dir_okay=False),
              help="CSV with header sx,sy,gx,gy: many queries in one process, one JSON line each.")
@click.option("--crs", type=click.Choice(["cell", "map", "lonlat"]), default="cell",
              show_default=True, help="Coordinate system of the points.")
@click.option("--agent", default="jackal", show_default=True, help="Agent name in the store.")
@click.option("--method", type=click.Choice(["hophy", "astar", "clear", "prm", "rrtstar",
                                             "rrtconnect"]), default="hophy", show_default=True,
              help="hophy (hierarchical), astar (full-grid oracle) or a baseline.")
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

    from .costmodel import MLPCostModel

    if pairs_file is None and (start is None or goal is None):
        raise click.UsageError("give --start and --goal, or --pairs FILE.csv")
    if pairs_file is not None and (start is not None or goal is not None):
        raise click.UsageError("give either --start/--goal or --pairs, not both")
    pairs = (_read_pairs(pairs_file, crs) if pairs_file else
             [(_cli_point(start, crs, "start"), _cli_point(goal, crs, "goal"))])
    if connect:
        from .cli_bus import query_remote

        if geojson_out:
            raise click.UsageError("--geojson needs the store file; drop --connect to use it")
        for d in query_remote(connect, store, pairs, crs=crs, agent=agent, method=method,
                              time_limit_s=time_limit_s):
            click.echo(json.dumps(d, default=_json_default) if as_json or pairs_file
                       else _path_text(d))
        return
    planner = Planner(store, MLPCostModel(), agent)
    features = []
    for s, g in pairs:
        path = planner.query(s, g, crs=crs, method=method, time_limit_s=time_limit_s)
        features.append(path.to_geojson())
        d = path.to_dict(with_path=True)
        if as_json or pairs_file:
            click.echo(json.dumps(d, default=_json_default))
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

@main.command()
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

    from .costmodel import MLPCostModel
    from .export import export_costs
    from .vehicles import rain_friction_factor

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
    _emit(out, as_json, lambda o: f"wrote {o['out']} ({o['height']} x {o['width']} cells, 8 bands, "
                                  f"agent {o['agent']}, weather {o['weather']})")


@main.command("train-cost")
@click.option("--seed", default=0, show_default=True, help="Training seed.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False),
              help="Output folder (default: data/cost_model, the shipped weights).")
@click.option("--agent", "agent_names", multiple=True, help="Agent(s) to train (default: all).")
@click.option("--json", "as_json", is_flag=True, help="Print the training report as JSON.")
def train_cost(seed: int, out_dir: str | None, agent_names: tuple[str, ...], as_json: bool) -> None:
    """Train the traversal-cost MLP (torch, CPU) from the documented vehicle model."""
    try:
        import torch  # noqa: F401
    except ImportError:
        raise click.ClickException("training needs torch: pip install 'hophy[train]' "
                                   "(torch==2.13.0, the CPU build)") from None
    from .train import train_cost_model
    from .vehicles import get_agent

    agents = [get_agent(n) for n in agent_names] or None
    report = train_cost_model(seed=seed, out_dir=out_dir, agents=agents)
    _emit(report, as_json, lambda o: "\n".join(
        f"{name}: {m['n_samples']} samples, {m['epochs']} epochs in {m['train_seconds']:.1f} s, "
        f"held-out MSE {m['final_holdout_mse']:.3g}" for name, m in o["models"].items()))


# -- demo ----------------------------------------------------------------------------------------

@main.command()
@click.option("--map", "map_name", default="gardiner", show_default=True,
              help="Shipped map to run on (see `hophy maps`).")
@click.option("--out", "out_dir", default="hophy-demo", show_default=True,
              type=click.Path(file_okay=False), help="Folder for the store and outputs.")
@click.option("--pairs", "n_pairs", default=24, show_default=True, help="Queries per context.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def demo(map_name: str, out_dir: str, n_pairs: int, as_json: bool) -> None:
    """The main job on the shipped data: build, query vs the oracle, rain, block, replan."""
    from hophy_store.maps import map_spec

    from .demo import run_demo

    map_spec(map_name)  # an unknown name fails before any work
    summary = run_demo(map_name, Path(out_dir), n_pairs=n_pairs, log=_log(as_json))
    _emit(summary, as_json, lambda o: (
        f"demo on {o['map']} done in {o['total_s']:.1f} s: {o['build']['gsnodes']} GSNodes, "
        f"{o['build']['coarse_regions']} coarse regions; HOPHY "
        f"{o['queries']['dry']['speedup']}x faster than pixel A* at equal cost "
        f"(max dcost {o['queries']['dry']['max_dcost_pct']} %); outputs in {out_dir}/"))


def _register_commands() -> None:
    """Attach the command groups that live in their own modules (service and agents, missions,
    rendering, benchmarks)."""
    from . import cli_bench, cli_bus, cli_mission, cli_render  # noqa: F401  (decorators attach)

    cli_bus.register(main)
    cli_mission.register(main)


if __name__ == "__main__":  # pragma: no cover
    # ``python -m agents.cli`` runs this file as a second module; run the canonical group,
    # which the command modules attach to
    from agents.cli import main as _canonical_main

    _canonical_main()
else:
    _register_commands()
