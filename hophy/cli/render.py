"""``hophy render``: a map picture (PNG) of a store — a thin wrapper over :mod:`agents.render`."""

from __future__ import annotations

from pathlib import Path

import click

from hophy_store.errors import InputError

from agents.render import LAYERS, MAX_DISPLAY_CELLS

from .common import emit


@click.command()
@click.argument("store", type=click.Path(dir_okay=False))
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False),
              help="Output PNG file.")
@click.option("--layer", default="landcover", show_default=True,
              help=f"What to colour: {' | '.join(LAYERS)}.")
@click.option("--paths", "paths_file", type=click.Path(dir_okay=False),
              help="GeoJSON FeatureCollection of LineStrings in lon/lat (hophy query --geojson, "
                   "hophy demo's routes.geojson): one colour per properties.context or .method.")
@click.option("--changes", "seq", type=int,
              help="Highlight the GSNodes (and cells) change set SEQ touched.")
@click.option("--title", help="Figure title (default: map, layer and change set).")
@click.option("--max-cells", default=MAX_DISPLAY_CELLS, show_default=True, type=click.IntRange(min=50),
              help="Longest displayed side in cells; larger maps are downsampled for display.")
@click.option("--palette", is_flag=True, help="Write a 256-colour PNG (several times smaller).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def render(store: str, out_path: str, layer: str, paths_file: str | None, seq: int | None,
           title: str | None, max_cells: int, palette: bool, as_json: bool) -> None:
    """Draw a map picture: hillshaded land cover, grade, GSNodes or Coarse Regions, with
    routes and the GSNodes a change set touched."""
    from hophy_store.store import open_store

    from agents.render import change_highlight, load_routes, map_layers, render_map

    if layer not in LAYERS:  # fail before loading anything
        raise InputError(f"unknown layer {layer!r}; choose one of {', '.join(LAYERS)}")
    if paths_file is not None and not Path(paths_file).is_file():
        raise InputError(f"paths file {paths_file} does not exist; write one with "
                         "`hophy query S ... --geojson FILE`")
    with open_store(store) as s:
        highlight = change_highlight(s, seq) if seq is not None else None
        layers = map_layers(s)
    routes = load_routes(paths_file, layers.grid) if paths_file else ()
    report = render_map(layers, out_path, layer=layer, routes=routes, highlight=highlight,
                        title=title, max_display_cells=max_cells, palette=palette)
    emit(report.to_dict(), as_json, lambda o: (
        f"wrote {o['out']} ({o['width_px']} x {o['height_px']} px, layer {o['layer']}, "
        f"{o['routes']} routes{', ' + '; '.join(o['notes']) if o['notes'] else ''}) "
        f"in {o['seconds']:.1f} s"))
