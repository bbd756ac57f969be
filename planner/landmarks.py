"""Per-agent landmark (ALT) tables kept beside a store file, memory-mapped on load.

Tables are derived data: ``<store>.alt/<agent>.fwd.npy``, ``.rev.npy``, ``.quant.npy`` and
``.json`` (uint16 entries quantized per block of cells, see :class:`planner.search.Landmarks`).
They are computed once per agent on the store's as-built (dry, unblocked) costs; rain and
blockage only raise costs, so the bounds stay admissible after those updates.  Optional
*rain tables* (``<agent>.light.*``, ``<agent>.medium.*``, ``hophy prepare --rain-tables``) are
computed the same way on the as-built costs under a light or a medium rain over the whole
map; they bound every context in which no cell is drier than that level (the planner picks
the wettest such set, :meth:`planner.Planner.landmark_level`).  Memory-mapping lets every
planner process on a machine share one copy in the page cache and start instantly.  A table
set whose metadata does not match the store (rebuilt map, other grid) is ignored.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Callable

import numpy as np

from hophy_store.mapped import advise
from hophy_store.derived import derived_dir
from hophy_store.errors import InputError
from hophy_store.weather import WEATHER_LEVELS

from .kernels.search import tables_by_block
from .search import Landmarks, table_shape

_log = logging.getLogger(__name__)

#: 3: uint16 tables quantized per block of cells and laid out by block (each block's entries
#: of one landmark together), ``<agent>.quant.npy`` beside them (2 held one row of all
#: landmarks per cell, rewritten when loaded; 1 float32 tables, not used: ``hophy prepare``
#: writes them again).
FORMAT = 3
#: The format of tables one row of all landmarks per cell: rewritten in :data:`FORMAT` when
#: loaded.
ROWS_FORMAT = 2
#: Landmarks per rain level of the rain tables ``hophy build`` writes by default, at the
#: first of the dry tables' cells.  On zion-fine's medium rain over the whole map, 16 took
#: the bidirectional search's expansions for the benchmark's 21 pairs from 8.8 M (with the
#: dry tables) to 2.6 M, and 32 to 2.1 M, at half the disk and build time.
DEFAULT_RAIN_LANDMARKS = 16
#: Disk per agent the default rain tables (both levels) may take: zion-fine's 1.1 GB fit,
#: zion-xl's 4.4 GB (and the 2 minutes per agent to compute them) do not.
RAIN_TABLES_BUDGET_BYTES = 5 * 2**28


def default_rain_landmarks(n_cells: int, n_landmarks: int) -> int:
    """How many rain landmarks per level ``hophy build`` computes on a grid of ``n_cells``
    beside ``n_landmarks`` dry ones: :data:`DEFAULT_RAIN_LANDMARKS` (at most the dry count)
    where both levels take at most :data:`RAIN_TABLES_BUDGET_BYTES`, else none."""
    n = min(DEFAULT_RAIN_LANDMARKS, max(0, int(n_landmarks)))
    return n if 2 * 4 * n * max(1, int(n_cells)) <= RAIN_TABLES_BUDGET_BYTES else 0


def build_stamp(map_name: str, built_at: str | None, shape: tuple[int, int],
                cost_model_fingerprint: str) -> dict[str, object]:
    """What the tables and the cost bank beside a store were made for: the map, the store's
    build time, the grid shape and the cost model's fingerprint for the agent."""
    return {"map": map_name, "built_at": built_at, "shape": [int(shape[0]), int(shape[1])],
            "cost_model": cost_model_fingerprint}


#: The folder beside a store that holds the tables (the store's derived-data folder).
tables_dir = derived_dir


def _paths(store_path: str | os.PathLike, agent: str, level: str = "dry"
           ) -> tuple[Path, Path, Path, Path]:
    d = tables_dir(store_path)
    stem = agent if level == "dry" else f"{agent}.{level}"
    return (d / f"{stem}.fwd.npy", d / f"{stem}.rev.npy", d / f"{stem}.quant.npy",
            d / f"{stem}.json")


def save_landmarks(store_path: str | os.PathLike, agent: str, lm: Landmarks,
                   stamp: dict[str, object], level: str = "dry") -> Path:
    """Write the tables atomically (temporary names, then rename; metadata last).  ``level``
    names the weather over the whole map whose as-built costs they were computed on
    (``<agent>.<level>.*`` beside the store; the dry tables are ``<agent>.*``)."""
    fwd_p, rev_p, quant_p, meta_p = _paths(store_path, agent, level)
    fwd_p.parent.mkdir(parents=True, exist_ok=True)
    meta_p.unlink(missing_ok=True)  # half-written tables are never used
    for arr, dst in ((lm.fwd_cells, fwd_p), (lm.rev_cells, rev_p), (lm.quant, quant_p)):
        tmp = dst.with_name(dst.name + f".tmp-{os.getpid()}")
        with open(tmp, "wb") as f:
            np.save(f, arr)
        os.replace(tmp, dst)
    meta = {"format": FORMAT, "agent": agent, "shape": list(lm.shape),
            "cells": lm.cells.astype(int).tolist(), "build_s": lm.build_s,
            "finite_max": lm.finite_max(), "quantum_max": lm.quantum_max(), "level": level,
            **stamp}
    tmp = meta_p.with_name(meta_p.name + f".tmp-{os.getpid()}")
    tmp.write_text(json.dumps(meta, indent=1))
    os.replace(tmp, meta_p)
    return meta_p


def _read_ahead(m: np.ndarray) -> None:
    """Ask the kernel to read the mapped file in the background, so that the first queries
    do not stall on page faults in tables they happen to touch first (the call itself does
    not wait)."""
    advise(m, "MADV_WILLNEED")


def page_in(lm: Landmarks) -> None:
    """Read memory-mapped tables ahead (tables about to be searched with)."""
    for tab in (lm.fwd_cells, lm.rev_cells):
        _read_ahead(tab)


def page_out(lm: Landmarks) -> None:
    """Drop this process's mappings of memory-mapped tables no longer searched with (their
    pages stay in the page cache; tables in memory are left alone)."""
    for tab in (lm.fwd_cells, lm.rev_cells):
        advise(tab, "MADV_DONTNEED")


def load_landmarks(store_path: str | os.PathLike, agent: str, stamp: dict[str, object],
                   level: str = "dry", *, read_ahead: bool = True) -> Landmarks | None:
    """Memory-mapped tables for ``agent`` (on ``level``'s costs) if present and made for this
    store, else None.  ``read_ahead`` asks the kernel to read them in the background."""
    fwd_p, rev_p, quant_p, meta_p = _paths(store_path, agent, level)
    if not all(p.is_file() for p in (meta_p, fwd_p, rev_p, quant_p)):
        return None
    try:
        meta = json.loads(meta_p.read_text())
    except (OSError, ValueError):
        return None
    if meta.get("level", "dry") != level or any(meta.get(k) != v for k, v in stamp.items()):
        return None
    if meta.get("format") == ROWS_FORMAT:
        meta = _upgrade_rows(meta, meta_p, fwd_p, rev_p)
    if meta is None or meta.get("format") != FORMAT:
        return None
    try:
        maps = [np.load(fwd_p, mmap_mode="c"), np.load(rev_p, mmap_mode="c")]
        if read_ahead:
            for m in maps:
                _read_ahead(m)
        fwd, rev = (np.asarray(m) for m in maps)
        extra = {"source": str(meta_p), "finite_max": repr(float(meta["finite_max"])),
                 "quantum_max": repr(float(meta["quantum_max"]))}
        return Landmarks(tuple(meta["shape"]), np.asarray(meta["cells"], dtype=np.int64), fwd,
                         rev, np.load(quant_p), float(meta.get("build_s", 0.0)), extra)
    except (OSError, ValueError, KeyError, TypeError, InputError):
        return None


def _upgrade_rows(meta: dict, meta_p: Path, fwd_p: Path, rev_p: Path) -> dict | None:
    """Rewrite tables of :data:`ROWS_FORMAT` (one row of all landmarks per cell) laid out by
    block, in place (the same entries and quantization; seconds where computing them again
    takes minutes), and return their new metadata; None, with a warning naming the fix,
    when the files cannot be rewritten.  Each file is replaced whole, and one already laid
    out by block is left as it is, so processes that load the tables at once, or a rewrite
    cut short, leave them whole."""
    t0 = time.perf_counter()
    try:
        shape = (int(meta["shape"][0]), int(meta["shape"][1]))
        n_cols = len(meta["cells"])
        for src in (fwd_p, rev_p):
            rows = np.load(src, mmap_mode="r")
            if rows.shape == table_shape(shape, n_cols):
                continue  # rewritten already (by another process, or before an interruption)
            if rows.ndim != 2 or rows.shape[0] != shape[0] * shape[1]:
                raise ValueError(f"{src.name} holds {rows.shape}, not a row per cell")
            tmp = src.with_name(src.name + f".tmp-{os.getpid()}")
            out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint16,
                                            shape=table_shape(shape, rows.shape[1]))
            tables_by_block(rows, shape[1], out)
            out.flush()
            del out, rows
            os.replace(tmp, src)
        meta = {**meta, "format": FORMAT}
        tmp = meta_p.with_name(meta_p.name + f".tmp-{os.getpid()}")
        tmp.write_text(json.dumps(meta, indent=1))
        os.replace(tmp, meta_p)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        _log.warning("landmark tables %s are of format %d and could not be rewritten in "
                     "format %d (%s); they are not used: run `hophy prepare` on the store",
                     meta_p, ROWS_FORMAT, FORMAT, exc)
        return None
    _log.info("landmark tables %s rewritten from format %d to %d in %.1f s", meta_p,
              ROWS_FORMAT, FORMAT, time.perf_counter() - t0)
    return meta


def load_rain_landmarks(store_path: str | os.PathLike, agent: str,
                        stamp: dict[str, object]) -> dict[str, Landmarks]:
    """The rain tables for ``agent`` beside ``store_path`` made for this store, by level
    (empty when none were prepared); mapped without read-ahead until searched with
    (:func:`page_in`)."""
    out = {}
    for level in WEATHER_LEVELS[1:]:
        lm = load_landmarks(store_path, agent, stamp, level, read_ahead=False)
        if lm is not None:
            out[level] = lm
    return out


def rain_tables_loader(store_path: str | os.PathLike, agent: str, stamp: dict[str, object]
                       ) -> Callable[[], dict[str, Landmarks]]:
    """A function returning ``agent``'s rain tables beside ``store_path`` by level
    (:func:`load_rain_landmarks`), for a planner to call at its start and again later:
    levels found are kept, levels missing are looked for again at each call (``hophy
    build`` writes the rain tables after the store is query-ready)."""
    found: dict[str, Landmarks] = {}

    def load() -> dict[str, Landmarks]:
        if len(found) < len(WEATHER_LEVELS) - 1:
            for level, lm in load_rain_landmarks(store_path, agent, stamp).items():
                found.setdefault(level, lm)
        return dict(found)

    return load
