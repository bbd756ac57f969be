"""``hophy demo``: the main job on the shipped data."""

from __future__ import annotations

from pathlib import Path

import click

from .common import emit, log


@click.command()
@click.option("--map", "map_name", default="gardiner", show_default=True,
              help="Shipped map to run on (see `hophy maps`).")
@click.option("--out", "out_dir", default="hophy-demo", show_default=True,
              type=click.Path(file_okay=False), help="Folder for the store and outputs.")
@click.option("--pairs", "n_pairs", default=24, show_default=True, help="Queries per context.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def demo(map_name: str, out_dir: str, n_pairs: int, as_json: bool) -> None:
    """The main job on the shipped data: build, query vs the oracle, rain, block, replan."""
    from hophy_store.maps import map_spec

    from hophy.demo import run_demo

    map_spec(map_name)  # an unknown name fails before any work
    summary = run_demo(map_name, Path(out_dir), n_pairs=n_pairs, log=log(as_json))
    emit(summary, as_json, lambda o: (
        f"demo on {o['map']} done in {o['total_s']:.1f} s: {o['build']['gsnodes']} GSNodes, "
        f"{o['build']['coarse_regions']} coarse regions; HOPHY "
        f"{o['queries']['dry']['speedup']}x faster than pixel A* at equal cost "
        f"(max dcost {o['queries']['dry']['max_dcost_pct']} %); outputs in {out_dir}/"))


