"""Everything a planner needs to start, consistent at one changelog seq.

A ``Snapshot`` is read from a store (``from_store``) or decoded from bytes sent over the bus
(``from_bytes``); planners never need the DuckDB file.  Encoding is one Arrow IPC stream per
table, framed in a small container so the bytes can be memory-mapped or sent as one payload.

A process on the store's machine can take the cell layers (most of the bytes: about 73 per
cell) from the store's layer cache instead (:mod:`hophy_store.derived`): encoded with
``layers_stamp``, a snapshot leaves them out and names the cache state they must come from,
and ``from_bytes(..., layers=...)`` maps them from that cache, whose pages every process on
the machine shares.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa

from .agentspec import AgentSpec
from .container import ContainerFormat, decode_container, encode_container
from .derived import LayerCache
from .errors import InputError
from .grid import Grid
from .hierarchy import BuildParams, Hierarchy
from .terrain import Terrain

if TYPE_CHECKING:
    from .store import Store

#: The snapshot payload: named tables (cells, nodes, edges, coarse, cedges, blocked).
SNAPSHOT_FORMAT = ContainerFormat(magic=b"HOPHYSNP", version=1, what="snapshot", named=True,
                                  version_words="snapshot version")


@dataclass(frozen=True, eq=False)
class NodeState:
    """Per-GSNode context state (arrays indexed by node id)."""

    friction_factor: np.ndarray  # float64 (N,)
    feasible: np.ndarray  # bool (N,)
    blocked_cells: np.ndarray  # int32 (N,)
    agent_mask: np.ndarray  # uint64 (N,)
    weather: list[str]

    def copy(self) -> "NodeState":
        return NodeState(self.friction_factor.copy(), self.feasible.copy(),
                         self.blocked_cells.copy(), self.agent_mask.copy(), list(self.weather))


@dataclass(frozen=True, eq=False)
class Snapshot:
    """Terrain, hierarchy, context state, agents and blocked cells at changelog ``seq``."""

    map_name: str
    seq: int
    terrain: Terrain
    hierarchy: Hierarchy
    state: NodeState
    blocked_cell_ids: np.ndarray  # int64 sorted flat cell ids
    agents: tuple[AgentSpec, ...]

    @property
    def grid(self) -> Grid:
        return self.terrain.grid

    def agent(self, name: str) -> AgentSpec:
        from .errors import NotFoundError

        for a in self.agents:
            if a.name == name:
                return a
        raise NotFoundError(f"agent {name!r} is not in map {self.map_name!r}; known agents: "
                            f"{[a.name for a in self.agents]}")

    def agent_bit(self, name: str) -> int:
        for i, a in enumerate(self.agents):
            if a.name == name:
                return i
        self.agent(name)
        raise AssertionError("unreachable")

    # -- encoding --------------------------------------------------------------------------
    def to_bytes(self, *, layers_stamp: dict[str, object] | None = None) -> bytes:
        """Encode as a framed set of Arrow IPC streams.  With ``layers_stamp`` (the stamp of
        the layer cache that holds this snapshot's cell layers) the layers are left out, and
        the receiver maps them from that cache (:meth:`from_bytes`)."""
        g = self.grid
        h = self.hierarchy
        t = self.terrain
        meta = {
            "map_name": self.map_name, "seq": self.seq,
            "grid": {"height": g.height, "width": g.width, "transform": list(g.transform),
                     "crs": g.crs, "cell_size_m": g.cell_size_m},
            "params": {"a_fine": h.params.a_fine, "alpha_f": h.params.alpha_f,
                       "alpha_c": h.params.alpha_c, "a_min": h.params.a_min,
                       "preset": h.params.preset},
            "build_seconds": h.build_seconds,
            "source": t.source,
            "agents": [a.to_row() for a in self.agents],
        }
        tables = {}
        if layers_stamp is not None:
            meta["layers_from_cache"] = layers_stamp
        else:
            tables["cells"] = pa.table({
                "elevation_m": t.elevation_m.ravel(), "landcover": t.landcover.ravel(),
                "grade_pct": t.grade_pct.ravel(), "roughness": t.roughness.ravel(),
                "valid": t.valid.ravel(), "label": h.label.ravel(),
                "node": h.node_of_cell.ravel()})
        tables.update({
            "nodes": pa.table({
                "coarse": h.node_coarse, "label": h.node_label, "landcover": h.node_landcover,
                "grade_bin": h.node_grade_bin, "area": h.node_area, "elev": h.node_mean_elev,
                "cr": h.node_centroid_rc[:, 0], "cc": h.node_centroid_rc[:, 1],
                "b0": h.node_bbox[:, 0], "b1": h.node_bbox[:, 1], "b2": h.node_bbox[:, 2],
                "b3": h.node_bbox[:, 3],
                "friction": self.state.friction_factor, "feasible": self.state.feasible,
                "blocked": self.state.blocked_cells, "agent_mask": self.state.agent_mask,
                "weather": self.state.weather}),
            "edges": pa.table({"src": h.edge_src, "dst": h.edge_dst, "b": h.edge_boundary}),
            "coarse": pa.table({
                "label": h.coarse_label, "area": h.coarse_area, "n": h.coarse_n_nodes,
                "cr": h.coarse_centroid_rc[:, 0], "cc": h.coarse_centroid_rc[:, 1]}),
            "cedges": pa.table({"src": h.coarse_edge_src, "dst": h.coarse_edge_dst,
                                "b": h.coarse_edge_boundary}),
            "blocked": pa.table({"cell": self.blocked_cell_ids.astype(np.int64)}),
        })
        return encode_container(SNAPSHOT_FORMAT, meta, tables)

    @classmethod
    def from_bytes(cls, data: bytes, *, layers: LayerCache | None = None) -> "Snapshot":
        """Decode bytes written by :meth:`to_bytes`; raises ``InputError`` when malformed, or
        when they leave the cell layers to a layer cache and ``layers`` is not that cache
        (another build, relabel or grid)."""
        meta, tabs = decode_container(SNAPSHOT_FORMAT, data)
        assert isinstance(tabs, dict)
        return _assemble(meta, tabs, _cell_columns(meta, tabs, layers))


def _np(tab: pa.Table, col: str, dtype: type) -> np.ndarray:
    """A column as an array over the payload's buffer (read-only)."""
    return tab[col].to_numpy().astype(dtype, copy=False)


def _owned(tab: pa.Table, col: str, dtype: type) -> np.ndarray:
    """A column as a writable array of its own: the label arrays a planner updates in place
    when it applies a relabel (:func:`hophy_store.changes.apply_to_labels`)."""
    return np.array(tab[col].to_numpy(), dtype=dtype)


def _cell_columns(meta: dict, tabs: dict[str, pa.Table], layers: LayerCache | None
                  ) -> dict[str, np.ndarray]:
    """The cell layers, flat, by snapshot column name: from the payload's ``cells`` table, or
    mapped from ``layers`` when the payload leaves them to that layer cache."""
    want = meta.get("layers_from_cache")
    if want is None:
        c = tabs["cells"]
        return {"elevation_m": _np(c, "elevation_m", np.float32),
                "landcover": _owned(c, "landcover", np.uint8),
                "grade_pct": _np(c, "grade_pct", np.float32),
                "roughness": _np(c, "roughness", np.float32),
                "valid": c["valid"].to_numpy(zero_copy_only=False).astype(bool),
                "label": _owned(c, "label", np.uint8), "node": _np(c, "node", np.int32)}
    if layers is None or layers.stamp != want:
        got = "no layer cache" if layers is None else f"a layer cache stamped {layers.stamp}"
        raise InputError(f"this snapshot leaves its cell layers to the store's layer cache "
                         f"stamped {want}, and was given {got}: ask for the whole snapshot, "
                         f"or run `hophy prepare` on the store")
    cols = layers.columns
    return {"elevation_m": cols["elevation_m"], "landcover": cols["landcover"],
            "grade_pct": cols["grade_pct"], "roughness": cols["roughness"],
            "valid": cols["valid"], "label": cols["label"], "node": cols["gsnode_id"]}


def _assemble(meta: dict, tabs: dict[str, pa.Table], cells: dict[str, np.ndarray]) -> Snapshot:
    gm = meta["grid"]
    grid = Grid(int(gm["height"]), int(gm["width"]), tuple(gm["transform"]), gm["crs"],
                float(gm["cell_size_m"]))
    shape = grid.shape
    for name, arr in cells.items():
        if arr.shape != (grid.n_cells,):
            raise InputError(f"snapshot cell layer {name} has {arr.shape[0]} cells, its grid "
                             f"{grid.n_cells}")
    terrain = Terrain(grid=grid,
                      elevation_m=cells["elevation_m"].reshape(shape),
                      landcover=cells["landcover"].reshape(shape),
                      grade_pct=cells["grade_pct"].reshape(shape),
                      roughness=cells["roughness"].reshape(shape),
                      valid=cells["valid"].reshape(shape),
                      source=meta.get("source", {}))
    n = tabs["nodes"]
    cc = tabs["coarse"]
    p = meta["params"]
    h = Hierarchy(
        params=BuildParams(p["a_fine"], p["alpha_f"], p["alpha_c"], p["a_min"], preset=p["preset"]),
        label=cells["label"].reshape(shape),
        node_of_cell=cells["node"].reshape(shape),
        node_coarse=_np(n, "coarse", np.int32), node_label=_owned(n, "label", np.uint8),
        node_landcover=_owned(n, "landcover", np.uint8), node_grade_bin=_owned(n, "grade_bin", np.uint8),
        node_area=_np(n, "area", np.int32), node_mean_elev=_np(n, "elev", np.float32),
        node_centroid_rc=np.stack([_np(n, "cr", np.float64), _np(n, "cc", np.float64)], 1),
        node_bbox=np.stack([_np(n, k, np.int32) for k in ("b0", "b1", "b2", "b3")], 1),
        node_geometry=[],
        edge_src=_np(tabs["edges"], "src", np.int32), edge_dst=_np(tabs["edges"], "dst", np.int32),
        edge_boundary=_np(tabs["edges"], "b", np.int32),
        coarse_label=_np(cc, "label", np.uint8), coarse_area=_np(cc, "area", np.int32),
        coarse_n_nodes=_np(cc, "n", np.int32),
        coarse_centroid_rc=np.stack([_np(cc, "cr", np.float64), _np(cc, "cc", np.float64)], 1),
        coarse_edge_src=_np(tabs["cedges"], "src", np.int32),
        coarse_edge_dst=_np(tabs["cedges"], "dst", np.int32),
        coarse_edge_boundary=_np(tabs["cedges"], "b", np.int32),
        build_seconds=float(meta.get("build_seconds", 0.0)),
    )
    state = NodeState(friction_factor=_np(n, "friction", np.float64),
                      feasible=n["feasible"].to_numpy(zero_copy_only=False).astype(bool),
                      blocked_cells=_np(n, "blocked", np.int32),
                      agent_mask=_np(n, "agent_mask", np.uint64),
                      weather=n["weather"].to_pylist())
    agents = tuple(AgentSpec.from_row(r) for r in meta["agents"])
    return Snapshot(map_name=meta["map_name"], seq=int(meta["seq"]), terrain=terrain,
                    hierarchy=h, state=state,
                    blocked_cell_ids=_np(tabs["blocked"], "cell", np.int64), agents=agents)


def from_store(store: "Store") -> Snapshot:
    """Read a consistent snapshot from an open store (one read transaction, with the store
    lock held: ``store.read()``)."""
    with store.read() as con:
        con.execute("BEGIN TRANSACTION")
        try:
            seq = store.seq()
            terrain = store.load_terrain()
            h = store.load_hierarchy()
            st = store.node_state()
            state = NodeState(
                friction_factor=st["friction_factor"].to_numpy().astype(np.float64),
                feasible=st["feasible"].to_numpy(zero_copy_only=False).astype(bool),
                blocked_cells=st["blocked_cells"].to_numpy().astype(np.int32),
                agent_mask=st["agent_mask"].to_numpy().astype(np.uint64),
                weather=st["weather"].to_pylist())
            blocked = store.blocked_cell_ids()
            agents = tuple(store.agents())
        finally:
            con.execute("COMMIT")
    return Snapshot(map_name=store.map_name, seq=seq, terrain=terrain, hierarchy=h, state=state,
                    blocked_cell_ids=blocked, agents=agents)
