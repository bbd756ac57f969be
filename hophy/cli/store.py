"""``hophy build``, ``prepare``, ``info``, ``migrate``, ``sql`` and ``maps``: the store file."""

from __future__ import annotations

import time
from typing import Any

import click

from .common import emit, log


@click.command()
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
@click.option("--cost-bank/--no-cost-bank", default=True, show_default=True,
              help="Pre-score each agent's costs dry, in light and in medium rain beside the store "
                   "(96 B per cell per agent on disk), so first queries and weather "
                   "changes score nothing.  The rain levels are written once the store is "
                   "query-ready.")
@click.option("--rain-tables", "rain_tables", type=click.IntRange(min=0), default=None,
              help="Landmarks per level of the tables on a light and on a medium rain over "
                   "the whole map, 4 B per cell each: the first queries after a whole-map "
                   "rain then search about as little as dry ones.  0: none.  [default: 16, "
                   "at most --landmarks, on grids where both levels take at most 1.25 GiB; "
                   "else none]")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@click.option("--quiet", is_flag=True, help="No progress output.")
def build(map_name: str | None, dem: str | None, landcover: str | None, legend: str,
          default_class: str | None, cell_size: float | None, crs: str | None,
          grid_from: str, bbox: str | None, preset: str | None, a_fine: int | None, alpha_f: int | None, alpha_c: int | None,
          a_min: int | None, name: str | None, store_path: str, overwrite: bool,
          n_landmarks: int, cost_bank: bool, rain_tables: int | None, as_json: bool,
          quiet: bool) -> None:
    """Build a store from a shipped map or a DEM + land-cover pair.

    Then, per agent, the cost bank's dry level and the landmark tables (the store is
    query-ready from here: `query_ready_s` in --json), the bank's rain levels and the rain
    tables."""
    from hophy_store.hierarchy import BuildParams
    from hophy_store.ingest import load_terrain
    from hophy_store.maps import map_spec
    from hophy_store.pipeline import build as build_store

    from agents.vehicles import load_catalog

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
                         log=log(quiet or as_json))
    from agents.costmodel import MLPCostModel
    from planner.prepare import prepare_store

    t1 = time.perf_counter()
    prep = prepare_store(store_path, MLPCostModel(), None, landmarks=n_landmarks,
                         cost_bank=cost_bank, rain_tables=rain_tables,
                         progress=not (quiet or as_json))
    out = {**report.to_dict(), **prep, "total_s": round(time.perf_counter() - t0, 3),
           "query_ready_s": round(t1 - t0 + prep["query_ready"]["s"], 3)}
    emit(out, as_json, lambda o: (
        f"built {o['store']} ({o['map']}): {o['gsnodes']} GSNodes, {o['coarse_regions']} coarse "
        f"regions, {o['gsnode_edges']} directed edges in {o['total_s']:.1f} s"
        + f" (query-ready after {o['query_ready_s']:.1f} s"
        + ("; then the cost bank's rain levels" if o["rain_cost_bank"] else "")
        + (f"; then rain tables of {o['rain_landmarks']['n']} landmarks per level"
           if o["rain_landmarks"]["n"] else "") + ")"))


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


@click.command()
@click.argument("store", type=click.Path(dir_okay=False))
@click.option("--agent", "agents", multiple=True, help="Agent(s) to prepare (default: all).")
@click.option("--landmarks", "n_landmarks", default=32, show_default=True,
              help="Landmarks per agent.")
@click.option("--cost-bank/--no-cost-bank", default=True, show_default=True,
              help="Also write the pre-scored dry / light / medium costs (see hophy build).")
@click.option("--rain-tables", "rain_tables", type=click.IntRange(min=0), default=None,
              help="Landmarks per level of the rain tables (see hophy build; 0: none).  "
                   "[default: as hophy build]")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def prepare(store: str, agents: tuple[str, ...], n_landmarks: int, cost_bank: bool,
            rain_tables: int | None, as_json: bool) -> None:
    """Compute the per-agent cost bank and landmark tables that make exact queries fast
    (and the store's layer cache when it is missing or stale)."""
    if n_landmarks < 1:
        raise click.BadParameter("need at least 1 landmark", param_hint="--landmarks")
    from agents.costmodel import MLPCostModel
    from planner.prepare import cost_bank_seconds, prepare_store

    prep = prepare_store(store, MLPCostModel(), list(agents) or None, landmarks=n_landmarks,
                         cost_bank=cost_bank, rain_tables=rain_tables, progress=not as_json)
    out = {"store": store, "landmarks": n_landmarks, "seconds": prep["landmarks"],
           "rain_landmarks": prep["rain_landmarks"]["n"],
           "rain_tables_s": prep["rain_landmarks"]["s"],
           "cost_bank_s": cost_bank_seconds(prep)}
    emit(out, as_json, lambda o: "\n".join(
        f"{a}: landmark tables {t:.1f} s"
        + (f", rain tables ({o['rain_landmarks']} per level) {o['rain_tables_s'][a]:.1f} s"
           if a in o["rain_tables_s"] else "")
        + (f", cost bank {o['cost_bank_s'][a]:.1f} s" if a in o["cost_bank_s"] else "")
        for a, t in o["seconds"].items()))


@click.command()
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

    emit(out, as_json, text)


@click.command()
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
    emit(out, as_json, lambda o: (f"{o['store']}: schema {o['from']} -> {o['to']}"
                                   if o["from"] != o["to"] else
                                   f"{o['store']}: already at schema {o['to']}"))


@click.command()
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
        from .bus import sql_remote

        out = sql_remote(connect, store, query, max_rows=max_rows, timeout_s=timeout_s)
        emit(out, as_json, lambda o: _table_text(o["columns"], o["rows"]))
        return
    with open_store(store) as s:
        tab = s.sql(query, max_rows=max_rows, timeout_s=timeout_s)
    rows = [list(r.values()) for r in tab.to_pylist()]
    out = {"columns": tab.column_names, "rows": rows}
    emit(out, as_json, lambda o: _table_text(o["columns"], o["rows"]))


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


@click.command("maps")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def maps_cmd(as_json: bool) -> None:
    """List the maps shipped with HOPHY."""
    from hophy_store.maps import list_maps

    specs = list_maps()
    out = {"maps": [{"name": m.name, "description": m.description, "preset": m.preset}
                    for m in specs]}
    emit(out, as_json, lambda o: "\n".join(
        f"{m['name']:<12} {m['preset']:<9} {m['description']}" for m in o["maps"]))


