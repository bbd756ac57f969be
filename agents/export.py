"""8-band directed-cost GeoTIFF export (the ground truth every planner is checked against).

Band k (1-based band k + 1) holds the cost of moving from each cell to its neighbour in
direction k: N, NE, E, SE, S, SW, W, NW; +inf where the move is infeasible or leaves the map.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rasterio
from rasterio.transform import Affine

from hophy_store.agentspec import AgentSpec
from hophy_store.errors import InputError
from hophy_store.grid import DIR_NAMES
from planner.costs import CellInputs, CostModel

__all__ = ["export_costs", "read_costs"]


def export_costs(inputs: CellInputs, agent: AgentSpec, model: CostModel, path: str | Path) -> Path:
    """Write ``model``'s directed costs for ``agent`` over the whole grid to ``path``
    (float32 GeoTIFF, 8 bands, deflate, tiled, on the inputs' grid and CRS); returns the path."""
    p = Path(path)
    if p.suffix.lower() not in (".tif", ".tiff"):
        raise InputError(f"cost export {p} must be a .tif/.tiff file")
    if not p.parent.is_dir():
        raise InputError(f"directory {p.parent} for the cost export does not exist; create it first")
    costs = model.directed_costs(inputs, agent)
    grid = inputs.grid
    if costs.shape != (8, *grid.shape):
        raise InputError(f"cost model returned shape {costs.shape}, expected {(8, *grid.shape)}")
    profile = {
        "driver": "GTiff",
        "width": grid.width,
        "height": grid.height,
        "count": 8,
        "dtype": "float32",
        "crs": grid.crs,
        "transform": Affine(*grid.transform),
        "compress": "deflate",
        "predictor": 3,
        "tiled": True,
        "blockxsize": 256,
        "blockysize": 256,
        "BIGTIFF": "IF_SAFER",
    }
    tmp = p.with_name(p.name + ".part")
    try:
        with rasterio.open(tmp, "w", **profile) as dst:
            dst.write(costs.astype(np.float32, copy=False))
            for k, name in enumerate(DIR_NAMES, start=1):
                dst.set_band_description(k, f"cost_{name}")
            dst.update_tags(agent=agent.name, units="objective w = 8 cost + 4 risk + 0.02 time_s + 1 step",
                            band_order=",".join(DIR_NAMES), infeasible="+inf")
        tmp.replace(p)
    except rasterio.errors.RasterioError as exc:
        tmp.unlink(missing_ok=True)
        raise InputError(f"cannot write cost export {p}: {exc}") from None
    return p


def read_costs(path: str | Path) -> np.ndarray:
    """Read an export back as ``(8, h, w)`` float32."""
    try:
        with rasterio.open(path) as src:
            if src.count != 8:
                raise InputError(f"{path} has {src.count} bands; a cost export has 8")
            return src.read().astype(np.float32, copy=False)
    except rasterio.errors.RasterioIOError as exc:
        raise InputError(f"cannot read cost export {path}: {exc}") from None
