"""One call from rasters (or a shipped map name) to a store file."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from .agentspec import AgentSpec, shipped_agents
from .construct import build_hierarchy
from .errors import StoreError
from .hierarchy import BuildParams, Hierarchy
from .maps import load_map, map_spec
from .store import _check_target, create_store
from .terrain import Terrain


@dataclass(frozen=True)
class BuildReport:
    """What a build produced and how long each stage took."""

    store: Path
    map_name: str
    summary: dict[str, int]
    ingest_s: float
    build_s: float
    write_s: float

    def to_dict(self) -> dict[str, Any]:
        return {"store": str(self.store), "map": self.map_name, **self.summary,
                "ingest_s": round(self.ingest_s, 3), "build_s": round(self.build_s, 3),
                "write_s": round(self.write_s, 3)}


def build(store: str | os.PathLike, *, map_name: str | None = None,
          terrain: Terrain | None = None, params: BuildParams | None = None,
          agents: Sequence[AgentSpec] | None = None, overwrite: bool = False,
          progress: bool = False, log: Callable[[str], None] | None = None) -> BuildReport:
    """Build a store from a shipped map (``map_name``) or a loaded ``Terrain``.

    ``params`` default to the map's preset (shipped maps) or the paper's preset for the grid
    size.  ``agents`` default to the shipped catalog (:func:`~hophy_store.agentspec.shipped_agents`);
    pass ``agents=()`` for a store with no agents.  The store is written atomically: on any
    error nothing is left at ``store``.
    """
    say = log or (lambda _msg: None)
    store = Path(store)
    _check_target(store, overwrite)  # fail before the expensive part
    if agents is None:
        agents = list(shipped_agents().values())
    t0 = time.perf_counter()
    if terrain is None:
        if map_name is None:
            raise StoreError("build needs a map name or a Terrain")
        spec = map_spec(map_name)
        say(f"ingest {map_name} …")
        terrain = load_map(map_name)
        if params is None:
            params = BuildParams.from_preset(spec.preset)
    name = map_name or Path(store).stem
    if params is None:
        params = BuildParams.for_size(int(terrain.valid.sum()))
    t1 = time.perf_counter()
    say(f"build hierarchy on {terrain.grid.height} x {terrain.grid.width} cells "
        f"(A_fine={params.a_fine}, alpha_f={params.alpha_f}, alpha_c={params.alpha_c}, "
        f"A_min={params.a_min}) …")
    hierarchy: Hierarchy = build_hierarchy(terrain, params, progress=progress)
    t2 = time.perf_counter()
    say(f"write {store} …")
    create_store(store, terrain, hierarchy, agents, map_name=name, overwrite=overwrite)
    t3 = time.perf_counter()
    return BuildReport(store=store, map_name=name, summary=hierarchy.summary(),
                       ingest_s=t1 - t0, build_s=t2 - t1, write_s=t3 - t2)
