"""The built hierarchy as typed arrays: GSNodes, Coarse Regions and their graphs."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from .errors import InputError

#: Paper parameter sets (A_fine, alpha_f, alpha_c, A_min).
PRESETS: dict[str, tuple[int, int, int, int]] = {
    "wharton": (0, 0, 4, 100),
    "humphrey": (4, 2, 16, 500),
    "rainier": (4, 4, 16, 1000),
}


@dataclass(frozen=True)
class BuildParams:
    """Hierarchy construction parameters (paper §III).

    - ``a_fine``: fine segments smaller than this many cells merge into a neighbour
    - ``alpha_f`` / ``alpha_c``: MorphSimplify scales (structuring element size in cells;
      0 = no simplification) for fine segments and coarse polygons
    - ``a_min``: coarse polygons smaller than this many cells merge into a neighbour
    """

    a_fine: int = 0
    alpha_f: int = 0
    alpha_c: int = 4
    a_min: int = 100
    preset: str = "wharton"

    def __post_init__(self) -> None:
        for f in ("a_fine", "alpha_f", "alpha_c", "a_min"):
            v = getattr(self, f)
            if not isinstance(v, (int, np.integer)) or v < 0:
                raise InputError(f"build parameter {f} must be a non-negative integer, got {v!r}")

    @classmethod
    def from_preset(cls, name: str) -> "BuildParams":
        key = name.lower()
        if key not in PRESETS:
            raise InputError(f"unknown parameter preset {name!r}; choose one of {sorted(PRESETS)}")
        a_fine, alpha_f, alpha_c, a_min = PRESETS[key]
        return cls(a_fine, alpha_f, alpha_c, a_min, preset=key)

    @classmethod
    def for_size(cls, n_cells: int) -> "BuildParams":
        """The paper's preset by map size: small maps Wharton, mid Humphrey, large Rainier."""
        if n_cells <= 500_000:
            return cls.from_preset("wharton")
        if n_cells <= 4_000_000:
            return cls.from_preset("humphrey")
        return cls.from_preset("rainier")


@dataclass(frozen=True, eq=False)
class Hierarchy:
    """GSNodes, Coarse Regions and their directed adjacency, as arrays.

    Node ids are ``0..n_nodes-1`` and index the ``node_*`` arrays; coarse ids ``0..n_coarse-1``
    index ``coarse_*``.  Edge arrays list both directions, sorted by (src, dst).
    ``boundary_cells`` of an edge is the number of 8-adjacent cell pairs (u in src, v in dst).
    """

    params: BuildParams
    label: np.ndarray  # uint8 (H, W) joint label, 0 invalid
    node_of_cell: np.ndarray  # int32 (H, W), -1 invalid
    node_coarse: np.ndarray  # int32 (N,)
    node_label: np.ndarray  # uint8 (N,)
    node_landcover: np.ndarray  # uint8 (N,)
    node_grade_bin: np.ndarray  # uint8 (N,) 0..3
    node_area: np.ndarray  # int32 (N,) cells
    node_mean_elev: np.ndarray  # float32 (N,) m
    node_centroid_rc: np.ndarray  # float64 (N, 2) (row, col) in cell units, cell centres at +0.5
    node_bbox: np.ndarray  # int32 (N, 4) r0, c0, r1, c1 (r1, c1 exclusive)
    node_geometry: list  # list[bytes] WKB polygon/multipolygon in the store CRS
    edge_src: np.ndarray  # int32 (E,)
    edge_dst: np.ndarray  # int32 (E,)
    edge_boundary: np.ndarray  # int32 (E,)
    coarse_label: np.ndarray  # uint8 (C,) joint label of the coarse polygon (majority)
    coarse_area: np.ndarray  # int32 (C,) cells
    coarse_n_nodes: np.ndarray  # int32 (C,)
    coarse_centroid_rc: np.ndarray  # float64 (C, 2)
    coarse_edge_src: np.ndarray  # int32 (CE,)
    coarse_edge_dst: np.ndarray  # int32 (CE,)
    coarse_edge_boundary: np.ndarray  # int32 (CE,) sum of node-edge boundaries
    build_seconds: float = 0.0

    @property
    def n_nodes(self) -> int:
        return int(self.node_coarse.shape[0])

    @property
    def n_coarse(self) -> int:
        return int(self.coarse_area.shape[0])

    @property
    def n_edges(self) -> int:
        return int(self.edge_src.shape[0])

    def summary(self) -> dict[str, int]:
        return {
            "gsnodes": self.n_nodes,
            "coarse_regions": self.n_coarse,
            "gsnode_edges": self.n_edges,
            "coarse_edges": int(self.coarse_edge_src.shape[0]),
        }

    def array_fields(self) -> list[str]:
        return [f.name for f in fields(self) if isinstance(getattr(self, f.name), np.ndarray)]
