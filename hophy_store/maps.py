"""Named maps shipped with HOPHY (``data/maps.toml``): look them up and load them as Terrain.

The data folder is ``$HOPHY_DATA`` if set, else the data shipped with the package
(``hophy_store.data``, found through importlib.resources): see :mod:`hophy_store.data`.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path

from . import data as _data
from .errors import InputError, NotFoundError
from .hierarchy import PRESETS
from .terrain import HOPHY_CLASSES, Terrain

__all__ = ["MapSpec", "data_dir", "list_maps", "map_spec", "load_map", "MAPS_FILE"]

MAPS_FILE: str = "maps.toml"
_GRID_FROM = ("auto", "dem", "landcover")
_KEYS = {
    "description",
    "dem",
    "landcover",
    "legend",
    "grid_from",
    "cell_size_m",
    "crs",
    "preset",
    "default_class",
    "bbox_lonlat",
}


def data_dir() -> Path:
    """The HOPHY data folder (:func:`hophy_store.data.data_dir`), checked to hold ``maps.toml``.

    Raises InputError if ``$HOPHY_DATA`` is set but holds no ``maps.toml``, or if the shipped
    data lacks it (a broken install).
    """
    root = _data.data_dir()
    if (root / MAPS_FILE).is_file():
        return root
    env = os.environ.get(_data.ENV_VAR)
    if env:
        raise InputError(
            f"{_data.ENV_VAR}={env} holds no {MAPS_FILE}; point it at a HOPHY data folder "
            "(a copy of the shipped one: maps.toml, raw/, cost_model/), or unset it"
        )
    raise InputError(
        f"HOPHY data directory not found (looked for {root / MAPS_FILE}): the installed package "
        f"lacks its shipped data; reinstall hophy, or set {_data.ENV_VAR} to a HOPHY data folder"
    )


@dataclass(frozen=True)
class MapSpec:
    """One named map: input rasters (absolute paths) and how to put them on a grid.

    ``cell_size_m`` None = the reference grid's own; ``crs`` ``"auto"`` or a projected CRS;
    ``preset`` one of :data:`hophy_store.hierarchy.PRESETS`; ``default_class`` a HOPHY class
    name or None.
    """

    name: str
    description: str
    dem_path: Path
    landcover_path: Path | None
    legend: str
    grid_from: str = "auto"
    cell_size_m: float | None = None
    crs: str = "auto"
    preset: str = "wharton"
    default_class: str | None = None
    bbox_lonlat: tuple[float, float, float, float] | None = None

    def __post_init__(self) -> None:
        where = f"map {self.name!r}"
        if self.grid_from not in _GRID_FROM:
            raise InputError(f"{where}: grid_from must be one of {_GRID_FROM}: {self.grid_from!r}")
        cs = self.cell_size_m
        if cs is not None and not (isinstance(cs, (int, float)) and math.isfinite(cs) and cs > 0):
            raise InputError(f"{where}: cell_size_m must be a positive number, got {cs!r}")
        if self.preset not in PRESETS:
            raise InputError(f"{where}: preset must be one of {sorted(PRESETS)}: {self.preset!r}")
        if self.default_class is not None and self.default_class not in HOPHY_CLASSES:
            raise InputError(
                f"{where}: default_class must be one of {list(HOPHY_CLASSES)}: "
                f"{self.default_class!r}"
            )
        if self.landcover_path is None and self.default_class is None:
            raise InputError(f"{where}: a DEM-only map needs default_class")
        if self.bbox_lonlat is not None and len(self.bbox_lonlat) != 4:
            raise InputError(f"{where}: bbox_lonlat needs [west, south, east, north]")


def _read_table(root: Path) -> dict[str, dict]:
    path = root / MAPS_FILE
    try:
        table = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"cannot read {path}: {exc}") from exc
    maps = table.get("maps")
    if not isinstance(maps, dict):
        raise InputError(f"{path} needs [maps.<name>] tables")
    return maps


def _spec_from_entry(name: str, entry: dict, root: Path) -> MapSpec:
    unknown = set(entry) - _KEYS
    if unknown:
        raise InputError(f"map {name!r} in {root / MAPS_FILE}: unknown keys {sorted(unknown)}")
    for key in ("dem", "legend", "description"):
        if key not in entry and not (key == "legend" and "landcover" not in entry):
            raise InputError(f"map {name!r} in {root / MAPS_FILE} needs {key!r}")
    lc = entry.get("landcover")
    bbox = entry.get("bbox_lonlat")
    cs = entry.get("cell_size_m")
    return MapSpec(
        name=name,
        description=str(entry["description"]),
        dem_path=(root / entry["dem"]).resolve(),
        landcover_path=(root / lc).resolve() if lc else None,
        legend=str(entry.get("legend", "hophy8")),
        grid_from=str(entry.get("grid_from", "auto")),
        cell_size_m=float(cs) if isinstance(cs, (int, float)) else cs,
        crs=str(entry.get("crs", "auto")),
        preset=str(entry.get("preset", "wharton")),
        default_class=entry.get("default_class"),
        bbox_lonlat=tuple(float(v) for v in bbox) if bbox else None,  # type: ignore[arg-type]
    )


def list_maps() -> list[MapSpec]:
    """Every shipped map, in the order of ``maps.toml``."""
    root = data_dir()
    return [_spec_from_entry(n, e, root) for n, e in _read_table(root).items()]


def map_spec(name: str) -> MapSpec:
    """The named map; NotFoundError listing the known names otherwise."""
    root = data_dir()
    table = _read_table(root)
    if name not in table:
        raise NotFoundError(f"unknown map {name!r}; shipped maps are {sorted(table)}")
    return _spec_from_entry(name, table[name], root)


def load_map(name: str) -> Terrain:
    """Load a shipped map as Terrain (see :func:`hophy_store.ingest.load_terrain`)."""
    from .ingest import load_terrain  # rasterio only when a map is actually loaded

    spec = map_spec(name)
    lc_legend = spec.legend if not spec.legend.endswith(".csv") else str(data_dir() / spec.legend)
    terrain = load_terrain(
        spec.dem_path,
        spec.landcover_path,
        legend=lc_legend,
        default_class=spec.default_class,
        crs=None if spec.crs == "auto" else spec.crs,
        cell_size_m=spec.cell_size_m,
        grid_from=spec.grid_from,  # type: ignore[arg-type]
        bbox_lonlat=spec.bbox_lonlat,
    )
    terrain.source["map"] = spec.name
    terrain.source["preset"] = spec.preset
    return terrain
