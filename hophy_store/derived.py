"""Derived data kept beside a store file, in ``<store>.alt/``, and the store's layer cache.

Everything in that folder can be rebuilt from the store (``hophy prepare``) and is ignored
when it no longer matches it.  The planner package keeps its per-agent landmark tables and
cost banks there; this module owns the folder's name and the one per-store file set, the
**layer cache**: the cell layers a snapshot reads (``valid``, elevation, land cover, grade,
roughness, label, GSNode id), one ``.npy`` per column, memory-mapped on load.  Reading those
columns from DuckDB is most of a planner's start on a large map (8.6 M cells: about 1 s of
SQL and Arrow conversion); a mapped file costs page faults only for the cells touched, and
every process on the machine shares its pages.

The cache records the store's build time, grid shape and the seq of the last change that
wrote the ``layers`` table (a relabel); any difference, an older format or a missing file
means it is not used, and the store is read instead.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import duckdb

    from .grid import Grid

__all__ = ["LAYER_COLUMNS", "LAYER_CACHE_FORMAT", "LayerCache", "WRITABLE_COLUMNS", "cache_stamp",
           "derived_dir", "layer_cache_stamp", "layers_seq", "load_layer_cache",
           "read_layer_cache", "save_layer_cache"]

#: Format of the layer cache files (bump when a column or its dtype changes).
LAYER_CACHE_FORMAT = 1

#: Column -> dtype of the cached layers, as a snapshot holds them (invalid cells: NaN floats).
LAYER_COLUMNS: dict[str, np.dtype] = {
    "valid": np.dtype(np.bool_), "elevation_m": np.dtype(np.float32),
    "landcover": np.dtype(np.uint8), "grade_pct": np.dtype(np.float32),
    "roughness": np.dtype(np.float32), "label": np.dtype(np.uint8),
    "gsnode_id": np.dtype(np.int32),
}


#: Columns mapped copy-on-write (writable in the process, the file untouched): the labels a
#: planner updates in place on a relabel, and ``valid``; the others are mapped read-only.  A
#: snapshot decoded from the bus has the same writable and read-only arrays, so the kernels
#: see one argument type whichever way a planner got its snapshot.
WRITABLE_COLUMNS = frozenset({"landcover", "label", "valid"})


def derived_dir(store_path: str | os.PathLike) -> Path:
    """The folder of derived data beside a store: ``<store>.alt``."""
    p = Path(store_path)
    return p.with_name(p.name + ".alt")


def _paths(store_path: str | os.PathLike) -> tuple[dict[str, Path], Path]:
    d = derived_dir(store_path)
    return {c: d / f"layers.{c}.npy" for c in LAYER_COLUMNS}, d / "layers.json"


def layers_seq(con: "duckdb.DuckDBPyConnection") -> int:
    """Seq of the last committed change that wrote cell layers (a relabel), 0 if none."""
    rows = con.execute("SELECT coalesce(max(seq), 0) FROM changelog WHERE kind = 'relabel'"
                       ).fetchall()
    return int(rows[0][0])


def cache_stamp(built_at: str, grid: "Grid", seq: int) -> dict[str, object]:
    """The stamp a layer cache saved for this store state (build, grid, layers seq) carries."""
    return {"format": LAYER_CACHE_FORMAT, "built_at": built_at,
            "shape": [int(grid.height), int(grid.width)], "layers_seq": int(seq)}


def save_layer_cache(store_path: str | os.PathLike, columns: dict[str, np.ndarray],
                     built_at: str, grid: "Grid", seq: int) -> Path:
    """Write the cached layers atomically (each column under a temporary name, then renamed;
    the metadata last, so a half-written cache is never used).  ``columns`` holds every
    :data:`LAYER_COLUMNS` entry, flat or ``grid.shape``; ``seq`` is :func:`layers_seq` of the
    state they were read in."""
    cols, meta_p = _paths(store_path)
    meta_p.parent.mkdir(parents=True, exist_ok=True)
    meta_p.unlink(missing_ok=True)
    for name, dtype in LAYER_COLUMNS.items():
        arr = np.ascontiguousarray(columns[name], dtype=dtype).reshape(-1)
        if arr.size != grid.n_cells:
            raise ValueError(f"layer {name} has {arr.size} cells, the grid {grid.n_cells}")
        tmp = cols[name].with_name(cols[name].name + f".tmp-{os.getpid()}")
        with open(tmp, "wb") as f:
            np.save(f, arr)
        os.replace(tmp, cols[name])
    tmp = meta_p.with_name(meta_p.name + f".tmp-{os.getpid()}")
    tmp.write_text(json.dumps(cache_stamp(built_at, grid, seq), indent=1))
    os.replace(tmp, meta_p)
    return meta_p


def load_layer_cache(store_path: str | os.PathLike, built_at: str, grid: "Grid", seq: int
                     ) -> dict[str, np.ndarray] | None:
    """The cached layers (flat, memory-mapped: :data:`WRITABLE_COLUMNS` copy-on-write, so
    writes stay in the process, the others read-only) if they were saved for this store's
    build, grid and layers seq, else None."""
    got = read_layer_cache(store_path)
    if got is None or got.stamp != cache_stamp(built_at, grid, seq):
        return None
    return got.columns


@dataclass(frozen=True, eq=False)
class LayerCache:
    """A store's layer cache as found beside it: its stamp (format, build time, grid shape,
    layers seq) and the columns, memory-mapped as :func:`load_layer_cache` maps them."""

    stamp: dict[str, object]
    columns: dict[str, np.ndarray]


def layer_cache_stamp(store_path: str | os.PathLike) -> dict[str, object] | None:
    """The stamp of the layer cache beside ``store_path`` (None: none there, or unreadable)."""
    _, meta_p = _paths(store_path)
    try:
        meta = json.loads(meta_p.read_text())
    except (OSError, ValueError):
        return None
    return meta if isinstance(meta, dict) else None


def read_layer_cache(store_path: str | os.PathLike) -> LayerCache | None:
    """The layer cache beside ``store_path`` whatever store state it was saved for (compare
    its ``stamp`` with the state wanted), or None when missing, of another format or torn.
    A process that cannot open the store (another holds it for writing) reads it this way."""
    stamp = layer_cache_stamp(store_path)
    if stamp is None or stamp.get("format") != LAYER_CACHE_FORMAT:
        return None
    try:
        h, w = (int(x) for x in stamp["shape"])
    except (KeyError, TypeError, ValueError):
        return None
    cols, _ = _paths(store_path)
    out: dict[str, np.ndarray] = {}
    try:
        for name, dtype in LAYER_COLUMNS.items():
            arr = np.load(cols[name], mmap_mode="c" if name in WRITABLE_COLUMNS else "r")
            if arr.dtype != dtype or arr.shape != (h * w,):
                return None
            out[name] = arr
    except (OSError, ValueError):
        return None
    if layer_cache_stamp(store_path) != stamp:  # rewritten while it was being mapped
        return None
    return LayerCache(stamp, out)
