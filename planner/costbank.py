"""Pre-scored directed costs beside the store: the cost bank.

Scoring a tile with the cost model is what makes the first queries after a start, or after
rain begins, slow.  The bank scores the whole grid once per agent and weather level — dry,
and a light and a medium rain over the whole map — when the store is prepared, and keeps each
level's cell-major costs (``(H*W, 8)`` float32: the moves out of each cell, all the
bidirectional search reads) beside the store (``<store>.alt/``, with the landmark tables):
96 bytes per cell.  Planners memory-map them:

- a planner's costs start as the dry level's layouts mapped copy-on-write (processes on one
  machine share the pages none of them wrote): no tile is scored and nothing is copied before
  the first query; after a whole-map rain or its clearing the planner switches to that
  level's costs the same way (:meth:`CostBank.start_costs`), so neither the first
  whole-grid query nor the first one after such a change copies the grid's costs;
- a tile whose inputs change (rain, its end, a blockage, a closure) is looked up by the digest
  of its *surface* inputs — friction and land cover on the tile and its one-cell halo — in
  every level; a hit is a copy;
- a tile that matches no level as a whole (the edge of an area of rain) is composed move by
  move: a move's cost reads only the surface of its two cells, so a move whose two cells both
  have a level's surface takes that level's banked cost, and only the moves that straddle the
  edge are scored (:func:`compose_tile`; the bank keeps the land cover it was scored on and
  the friction class of each cell for this).  Only tiles whose land cover changed (a relabel)
  are scored whole.

Blocked cells never enter the bank: the cost model reads the ``blocked`` layer only as "a move
onto a blocked cell is infeasible" (:class:`planner.costs.CellInputs`), so a banked tile is
made current by setting the moves onto its blocked neighbours to ``+inf``
(:func:`block_moves_onto`).  The bank is keyed by the store's build, the grid, the cost
model's fingerprint for the agent (:func:`planner.landmarks.build_stamp`), the tile size and
the format version; a bank that does not match is not used (queries stay exact, they just
score tiles again).

A bank may hold the dry level alone for a while: ``hophy build`` writes it before the store
is query-ready and adds the rain levels after (:func:`build_cost_bank` with ``levels``; the
metadata lists the levels written, :attr:`CostBank.levels`).  Until a planner takes them
(:meth:`CostBank.reopened`, at its next change) it scores a rain's tiles.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from hophy_store.arrays import csr, csr_ptr
from hophy_store.mapped import advise
from hophy_store.errors import InputError
from hophy_store.grid import DIRS
from hophy_store.weather import WEATHER_CODE, WEATHER_LEVELS, friction_factor

from .costs import CellInputs, CostModel
from .landmarks import tables_dir

if TYPE_CHECKING:
    from hophy_store.agentspec import AgentSpec
    from hophy_store.snapshot import Snapshot

__all__ = ["BANK_VERSION", "CostBank", "LEVELS", "bank_paths", "banked_levels",
           "block_moves_onto", "node_tile_index", "node_tiles_path",
           "build_cost_bank", "compose_tile", "costs_path", "level_inputs", "surface_key",
           "tile_surface_keys"]

_log = logging.getLogger(__name__)

BANK_VERSION = 5
#: The weather levels a bank holds: each is that weather over the whole map.
LEVELS: tuple[str, ...] = tuple(WEATHER_LEVELS)
KEY_BYTES = 16
#: float32 (levels, classes + 1): the friction a level gives a cell of each friction class
#: (class 0, cells outside every GSNode, keeps 1.0), as :func:`level_inputs` writes it.
LEVEL_FRICTION = np.stack([friction_factor(np.arange(9), WEATHER_CODE[lv]) for lv in LEVELS]
                          ).astype(np.float32)
#: Compose a tile from the levels only when at most this share of its cells needs scoring.
COMPOSE_MAX_SCORED = 0.5


def bank_paths(store_path: str | os.PathLike, agent: str) -> tuple[Path, dict[str, Path]]:
    """(metadata, level -> tile keys file) of ``agent``'s bank (:func:`costs_path` names
    each level's costs)."""
    d = tables_dir(store_path)
    return d / f"{agent}.costs.json", {lv: d / f"{agent}.costs.{lv}.keys.npy" for lv in LEVELS}


def surface_path(store_path: str | os.PathLike, agent: str) -> Path:
    """``(2, H, W)`` uint8: the land cover the bank was scored on, and each cell's friction
    class (the land cover of its GSNode; 0 outside every GSNode)."""
    return tables_dir(store_path) / f"{agent}.costs.surface.npy"


def node_tiles_path(store_path: str | os.PathLike, agent: str) -> Path:
    """int64 ``(2, P)``: the (node, flat tile) pairs of :func:`node_tile_index` on the bank's
    tile size, sorted by node (the index a planner's first node-wide change needs)."""
    return tables_dir(store_path) / f"{agent}.costs.node_tiles.npy"


def node_tile_index(node_of_cell: np.ndarray, tile: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR (ptr, flat tile ids) per node: the tiles whose cells or one-cell halo hold a cell
    of the node, i.e. the tiles whose directed costs read that node's cells."""
    h, w = node_of_cell.shape
    ntx = (w + tile - 1) // tile
    owners, tiles = [], []
    for r0 in range(0, h, tile):
        for c0 in range(0, w, tile):
            sub = node_of_cell[max(r0 - 1, 0):min(r0 + tile + 1, h),
                               max(c0 - 1, 0):min(c0 + tile + 1, w)]
            # runs along rows first: the node raster is piecewise constant
            heads = np.ones(sub.shape, dtype=bool)
            heads[:, 1:] = sub[:, 1:] != sub[:, :-1]
            u = np.unique(sub[heads])
            u = u[u >= 0]
            owners.append(u.astype(np.int64))
            tiles.append(np.full(u.size, (r0 // tile) * ntx + c0 // tile, dtype=np.int64))
    owner = np.concatenate(owners)
    tile_ids = np.concatenate(tiles)
    n = int(node_of_cell.max()) + 1 if node_of_cell.size else 0
    ptr, order = csr(owner, n)
    return ptr, tile_ids[order]


def _read_node_tiles(path: Path, n_nodes: int, n_tiles: int
                     ) -> tuple[np.ndarray, np.ndarray] | None:
    """The banked node -> tiles CSR, or None when the file is missing (a bank written before
    it was kept) or does not fit this grid."""
    try:
        pairs = np.load(path)
    except (OSError, ValueError):
        return None
    if pairs.ndim != 2 or pairs.shape[0] != 2 or pairs.dtype != np.int64:
        return None
    owner, tiles = pairs
    if owner.size and (owner.min() < 0 or owner.max() >= n_nodes or tiles.min() < 0
                       or tiles.max() >= n_tiles or (np.diff(owner) < 0).any()):
        return None
    return csr_ptr(owner, n_nodes), np.ascontiguousarray(tiles)


def costs_path(store_path: str | os.PathLike, agent: str, level: str) -> Path:
    """A level's cell-major ``(H*W, 8)`` costs: the moves out of each cell."""
    return tables_dir(store_path) / f"{agent}.costs.{level}.out_cm.npy"


def _older_files(store_path: str | os.PathLike, agent: str, level: str) -> list[Path]:
    """A level's files from older formats: its ``(8, H*W)`` costs, its incoming moves."""
    d = tables_dir(store_path)
    return [d / f"{agent}.costs.{level}.npy", d / f"{agent}.costs.{level}.in_cm.npy"]


def surface_key(friction: np.ndarray, landcover: np.ndarray, tile: int, ty: int, tx: int
                ) -> bytes:
    """Digest of the surface inputs a tile's costs read: friction and land cover on the tile
    and its one-cell halo (the cost model's other inputs never change in a store)."""
    h, w = friction.shape
    r0, c0 = ty * tile, tx * tile
    sl = (slice(max(r0 - 1, 0), min(r0 + tile + 1, h)),
          slice(max(c0 - 1, 0), min(c0 + tile + 1, w)))
    d = hashlib.blake2b(digest_size=KEY_BYTES)
    d.update(np.ascontiguousarray(friction[sl], dtype=np.float32).tobytes())
    d.update(np.ascontiguousarray(landcover[sl], dtype=np.uint8).tobytes())
    return d.digest()


def tile_surface_keys(friction: np.ndarray, landcover: np.ndarray, tile: int) -> np.ndarray:
    """uint8 ``(nty, ntx, 16)``: :func:`surface_key` of every tile."""
    h, w = friction.shape
    nty, ntx = (h + tile - 1) // tile, (w + tile - 1) // tile
    out = np.zeros((nty, ntx, KEY_BYTES), dtype=np.uint8)
    for ty in range(nty):
        for tx in range(ntx):
            out[ty, tx] = np.frombuffer(surface_key(friction, landcover, tile, ty, tx), np.uint8)
    return out


def block_moves_onto(view: np.ndarray, blocked: np.ndarray, r0: int, c0: int) -> int:
    """Set to ``+inf`` the moves of the ``(8, th, tw)`` cost ``view`` (cells from ``(r0, c0)``)
    that end on a ``blocked`` cell (bool (H, W)); returns how many cells of the view have a
    blocked neighbour."""
    h, w = blocked.shape
    th, tw = view.shape[1], view.shape[2]
    r1, c1 = r0 + th, c0 + tw
    halo = blocked[max(r0 - 1, 0):min(r1 + 1, h), max(c0 - 1, 0):min(c1 + 1, w)]
    if not halo.any():
        return 0
    pad = np.zeros((th + 2, tw + 2), dtype=bool)  # rows r0-1..r1, cols c0-1..c1
    pr0, pc0 = max(r0 - 1, 0) - (r0 - 1), max(c0 - 1, 0) - (c0 - 1)
    pad[pr0:pr0 + halo.shape[0], pc0:pc0 + halo.shape[1]] = halo
    hit = np.zeros((th, tw), dtype=bool)
    for k, (dr, dc) in enumerate(DIRS):
        onto = pad[1 + dr:1 + dr + th, 1 + dc:1 + dc + tw]
        view[k][onto] = np.inf
        hit |= onto
    return int(hit.sum())


def friction_class(snap: "Snapshot") -> np.ndarray:
    """uint8 (H, W): the land cover of each cell's GSNode (0 outside every GSNode), the class
    whose friction factor a whole-map weather level gives the cell."""
    h = snap.hierarchy
    out = np.zeros(h.node_of_cell.shape, dtype=np.uint8)
    ok = h.node_of_cell >= 0
    out[ok] = h.node_landcover[h.node_of_cell[ok]]
    return out


def compose_tile(bank: "CostBank", friction: np.ndarray, landcover: np.ndarray,
                 ty: int, tx: int, view: np.ndarray) -> np.ndarray:
    """Write into ``view`` (the tile's ``(8, th, tw)`` costs) each move's banked cost from a
    level that scored both its cells' current surface, dry first; returns the uint8
    ``(th, tw)`` move bits of the moves no level holds (bit ``k`` of a cell: its move ``k``,
    +inf in ``view`` until scored).  Blocked cells are not written in (see
    :func:`block_moves_onto`)."""
    from .kernels.layers import compose_moves

    h, w = bank.shape
    t = bank.tile
    th, tw = view.shape[1], view.shape[2]
    r0, c0 = ty * t, tx * t
    unheld = np.zeros((th, tw), dtype=np.uint8)
    compose_moves(tuple(bank.outs[lv] for lv in bank.levels), friction.reshape(-1),
                  landcover.reshape(-1), bank.surface[0].reshape(-1),
                  bank.surface[1].reshape(-1), bank.level_frictions(), h, w, r0, r0 + th, c0,
                  c0 + tw, view, unheld)
    return unheld


def compose_boxes(bank: "CostBank", friction: np.ndarray, landcover: np.ndarray,
                  boxes: np.ndarray, live: np.ndarray, unheld: np.ndarray,
                  held: Sequence[str | None] | None = None) -> None:
    """:func:`compose_tile` for many tiles at once, on both cores: ``boxes`` ``(n, 4)`` int64
    rows ``r0, r1, c0, c1``, written into ``live`` (the whole grid's ``(8, H, W)`` costs) in
    place; ``unheld[i]`` (``(n, tile, tile)`` uint8, zeros) gets, for each cell of box
    ``i``, bit ``k`` set when no level holds its move ``k``.  ``held[i]``: the level box
    ``i`` of ``live`` holds as is now (None: none, or unknown); the moves that keep it are
    not written again."""
    from .kernels.layers import compose_many

    h, w = bank.shape
    idx = np.full(len(boxes), -1, dtype=np.int64)
    for i, lv in enumerate(held or ()):
        if lv in bank.levels:
            idx[i] = bank.levels.index(lv)
    compose_many(tuple(bank.outs[lv] for lv in bank.levels), friction.reshape(-1),
                 landcover.reshape(-1), bank.surface[0].reshape(-1),
                 bank.surface[1].reshape(-1), bank.level_frictions(), h, w, boxes, live,
                 unheld, idx)


def level_inputs(snap: "Snapshot", inputs: CellInputs, level: str) -> CellInputs:
    """``inputs`` with ``level`` weather over the whole map and nothing blocked: the friction
    a ``Rain(level)`` over every GSNode gives (``Clear`` for dry), cell by cell as
    :func:`planner.planner.cell_inputs` lays it out."""
    if level not in WEATHER_CODE:
        raise InputError(f"unknown weather level {level!r}; choose one of {list(WEATHER_CODE)}")
    friction = LEVEL_FRICTION[LEVELS.index(level)][friction_class(snap)]
    return replace(inputs, friction=friction, blocked=np.zeros(inputs.grid.shape, dtype=bool))


def _meta(stamp: dict, tile: int, levels: tuple[str, ...] = LEVELS) -> dict:
    """What a bank is valid for: the planner's stamp (map, the store's build time, grid shape,
    the cost model's fingerprint for the agent), the tile size, the format; and the levels it
    holds."""
    return {"version": BANK_VERSION, "stamp": json.loads(json.dumps(stamp)), "tile": int(tile),
            "levels": list(levels)}


def _check_levels(levels: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """``levels`` in :data:`LEVELS` order, or an InputError naming the unknown ones."""
    bad = [lv for lv in levels if lv not in LEVELS]
    if bad or not levels:
        raise InputError(f"a cost bank holds some of the levels {list(LEVELS)}, got "
                         f"{list(levels)}")
    return tuple(lv for lv in LEVELS if lv in levels)


def _read_meta(store_path: str | os.PathLike, agent: str) -> object:
    """``agent``'s bank metadata as written (None when missing or not JSON)."""
    try:
        return json.loads(bank_paths(store_path, agent)[0].read_text())
    except (OSError, ValueError):
        return None


def _levels_in(meta: object, stamp: dict, tile: int) -> tuple[str, ...]:
    """The levels metadata ``meta`` names when it was written for ``stamp`` and ``tile``
    and holds the dry level (empty otherwise)."""
    if not isinstance(meta, dict) or not isinstance(meta.get("levels"), list):
        return ()
    levels = tuple(lv for lv in LEVELS if lv in meta["levels"])
    if meta != _meta(stamp, tile, levels) or "dry" not in levels:
        return ()
    return levels


def banked_levels(store_path: str | os.PathLike, agent: str, stamp: dict,
                  tile: int) -> tuple[str, ...]:
    """The levels ``agent``'s bank beside ``store_path`` holds when it was made for
    ``stamp`` and ``tile`` (empty when there is no such bank)."""
    return _levels_in(_read_meta(store_path, agent), stamp, tile)


def build_cost_bank(store_path: str | os.PathLike, snap: "Snapshot", inputs: CellInputs,
                    model: CostModel, agent: "AgentSpec", tile: int, stamp: dict,
                    progress: bool = False, levels: tuple[str, ...] = LEVELS) -> float:
    """Score the whole grid for each of ``levels`` and write ``agent``'s bank beside the
    store (temporary names, then renames, the metadata last).  With ``"dry"`` among them the
    bank is written afresh; without, the levels are added to the bank already there (which
    planners keep using meanwhile; an InputError if there is none for this build):
    ``hophy build`` writes the dry level before the store is query-ready and the rain levels
    after.  Returns the seconds spent."""
    t0 = time.perf_counter()
    levels = _check_levels(levels)
    meta_path, key_paths = bank_paths(store_path, agent.name)
    meta_path.parent.mkdir(parents=True, exist_ok=True)
    shape = inputs.grid.shape
    if "dry" in levels:
        kept: tuple[str, ...] = ()
        meta_path.unlink(missing_ok=True)  # a half-written bank is never used
        surface = np.stack([np.asarray(inputs.landcover, dtype=np.uint8),
                            friction_class(snap)])
        tmp = surface_path(store_path, agent.name).with_suffix(".tmp.npy")
        np.save(tmp, surface)
        os.replace(tmp, surface_path(store_path, agent.name))
        ptr, tiles = node_tile_index(snap.hierarchy.node_of_cell, tile)
        owner = np.repeat(np.arange(ptr.size - 1, dtype=np.int64), np.diff(ptr))
        tmp = node_tiles_path(store_path, agent.name).with_suffix(".tmp.npy")
        np.save(tmp, np.stack([owner, tiles]))
        os.replace(tmp, node_tiles_path(store_path, agent.name))
    else:
        kept = banked_levels(store_path, agent.name, stamp, tile)
        if not kept:
            raise InputError(f"no cost bank of {agent.name} for this build of the store "
                             f"beside {store_path} to add {list(levels)} to: write it whole "
                             f"(`hophy prepare {store_path}`)")
    todo = levels
    if progress:
        from tqdm import tqdm

        todo = tqdm(levels, desc=f"cost bank {agent.name}", unit="level")
    writes: list[_CostsWrite] = []
    for level in todo:
        lv = level_inputs(snap, inputs, level)
        costs = np.ascontiguousarray(model.directed_costs(lv, agent, None).reshape(8, -1))
        keys = tile_surface_keys(lv.friction, lv.landcover, tile)
        tmp = key_paths[level].with_suffix(".tmp.npy")
        np.save(tmp, keys)
        os.replace(tmp, key_paths[level])
        writes.append(_CostsWrite(costs_path(store_path, agent.name, level), costs, shape))
        del costs
    for write in writes:  # each level on disk, under its name, before the metadata
        write.wait()
    for level in levels:
        for old in _older_files(store_path, agent.name, level):
            old.unlink(missing_ok=True)
    tmp = meta_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(_meta(stamp, tile, _check_levels(kept + levels))))
    os.replace(tmp, meta_path)
    return time.perf_counter() - t0


class _CostsWrite:
    """One level's costs written as its cell-major layout under a temporary name, then
    flushed to disk and renamed on a thread of its own, so the next level is scored while
    the disk takes this one (on zion-xl a level is 1.1 GB: about 1.5 s of writing each).
    :meth:`wait` returns once the file is on disk under ``path`` (or raises what failed)."""

    def __init__(self, path: Path, costs: np.ndarray, shape: tuple[int, int]) -> None:
        from .kernels.bidir import fill_outgoing

        h, w = shape
        self._tmp = path.with_suffix(".tmp.npy")
        self._path = path
        self._error: BaseException | None = None
        out_cm = np.lib.format.open_memmap(self._tmp, mode="w+", dtype=np.float32,
                                           shape=(h * w, 8))
        fill_outgoing(costs, h, w, out_cm)
        del out_cm  # unmapped; the pages it wrote stay dirty in the page cache until the fsync
        self._thread = threading.Thread(target=self._finish, name="cost-bank-write",
                                        daemon=True)
        self._thread.start()

    def _finish(self) -> None:
        try:
            fd = os.open(self._tmp, os.O_RDONLY)
            try:
                os.fsync(fd)  # unlike a map's flush, this lets the interpreter lock go
            finally:
                os.close(fd)
            os.replace(self._tmp, self._path)
        except BaseException as exc:  # re-raised by wait()
            self._error = exc

    def wait(self) -> None:
        self._thread.join()
        if self._error is not None:
            raise self._error


class CostBank:
    """One agent's bank, memory-mapped: per level the outgoing cell-major layout (read-only,
    what tiles are copied from) and the tile surface keys.  :meth:`open` returns None where no
    usable bank exists.  :attr:`levels` are the levels it holds: the dry one always, the rain
    levels once written (:meth:`complete`; a planner looks again at its next change,
    :meth:`reopened`)."""

    def __init__(self, outs: dict[str, np.ndarray], keys: dict[str, np.ndarray],
                 tile: int, shape: tuple[int, int],
                 files: dict[str, Path], surface: np.ndarray) -> None:
        self.levels = tuple(lv for lv in LEVELS if lv in outs)
        self.outs = outs  # level -> (H*W, 8) float32 moves out of each cell
        self.keys = keys
        self.surface = surface  # (2, H, W) uint8: scored land cover, friction class
        self.tile = tile
        self.shape = shape
        self.files = files  # level -> its out_cm file
        self.node_tiles_file: Path | None = None  # see node_tiles()
        self._maps: list[np.memmap] = []  # the memory maps under ``outs``

    def node_tiles(self, n_nodes: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The node -> tiles CSR kept with the bank (:func:`node_tile_index` on its tile
        size) for a hierarchy of ``n_nodes`` nodes; None when the bank has none or it does
        not fit."""
        if self.node_tiles_file is None:
            return None
        h, w = self.shape
        n_tiles = ((h + self.tile - 1) // self.tile) * ((w + self.tile - 1) // self.tile)
        return _read_node_tiles(self.node_tiles_file, n_nodes, n_tiles)

    def release_pages(self) -> None:
        """Drop this process's mappings of the pages tiles were copied from (they stay in the
        page cache, so the next copy costs a minor fault): a planner's resident memory then
        holds its own costs, not the levels it copied them out of."""
        for m in self._maps:
            advise(m, "MADV_DONTNEED")

    @classmethod
    def open(cls, store_path: str | os.PathLike | None, agent: str, stamp: dict,
             shape: tuple[int, int], tile: int) -> "CostBank | None":
        """The bank of ``agent`` beside ``store_path`` when it was made for ``stamp`` (this
        build of the store, this cost model) and tile size; None otherwise (no store path,
        never prepared, or stale)."""
        if store_path is None:
            return None
        _, key_paths = bank_paths(store_path, agent)
        meta = _read_meta(store_path, agent)
        if meta is None:
            return None
        levels = _levels_in(meta, stamp, tile)
        if not levels:
            why = (f"format {meta.get('version')}, this HOPHY reads {BANK_VERSION}"
                   if isinstance(meta, dict) and meta.get("version") != BANK_VERSION
                   else "another build of the store, cost model or tile size")
            _log.warning("the cost bank of %s beside %s is for %s: not used (first queries "
                         "and weather changes score costs); run `hophy prepare %s` to write "
                         "it again", agent, store_path, why, store_path)
            return None
        files = {lv: costs_path(store_path, agent, lv) for lv in levels}
        n = shape[0] * shape[1]
        try:
            maps = {lv: np.load(files[lv], mmap_mode="r") for lv in levels}
            outs = {lv: np.asarray(m) for lv, m in maps.items()}  # plain arrays over the maps
            keys = {lv: np.load(key_paths[lv]) for lv in levels}
            surface = np.load(surface_path(store_path, agent))
        except (OSError, ValueError):
            return None
        if any(a.shape != (n, 8) or a.dtype != np.float32 for a in outs.values()):
            return None
        if surface.shape != (2, *shape) or surface.dtype != np.uint8:
            return None
        bank = cls(outs, keys, tile, shape, files, surface)
        bank._maps = list(maps.values())
        bank.node_tiles_file = node_tiles_path(store_path, agent)
        return bank

    @property
    def complete(self) -> bool:
        """Whether the bank holds every level of :data:`LEVELS`."""
        return self.levels == LEVELS

    def reopened(self, store_path: str | os.PathLike, agent: str, stamp: dict
                 ) -> "CostBank | None":
        """The bank as it is now beside the store when it holds more levels than this one
        (written since this was opened), else None."""
        if len(banked_levels(store_path, agent, stamp, self.tile)) <= len(self.levels):
            return None
        return CostBank.open(store_path, agent, stamp, self.shape, self.tile)

    def level_frictions(self) -> np.ndarray:
        """:data:`LEVEL_FRICTION`'s rows of the levels the bank holds, in their order."""
        return LEVEL_FRICTION[[LEVELS.index(lv) for lv in self.levels]]

    def start_costs(self, level: str = "dry") -> np.ndarray | None:
        """A level's ``out_cm`` as a private copy-on-write array (None if the file went
        away)."""
        return self._level_map(level, "c")

    def level_costs(self, level: str) -> np.ndarray | None:
        """A level's ``out_cm`` read-only memory map (to copy tiles out of; None if the file
        went away)."""
        return self._level_map(level, "r")

    def _level_map(self, level: str, mode: str) -> np.ndarray | None:
        n = self.shape[0] * self.shape[1]
        if level not in self.files:
            return None
        try:
            a = np.load(self.files[level], mmap_mode=mode)
        except (OSError, ValueError):
            return None
        if a.shape != (n, 8) or a.dtype != np.float32:
            return None
        return np.asarray(a) if mode == "c" else a

    def level_of(self, ty: int, tx: int, key: bytes) -> str | None:
        """The first level whose tile ``(ty, tx)`` has surface ``key``; None when none has."""
        want = np.frombuffer(key, dtype=np.uint8)
        for lv in self.levels:
            if np.array_equal(self.keys[lv][ty, tx], want):
                return lv
        return None

    def tile_costs(self, level: str, ty: int, tx: int) -> np.ndarray:
        """The ``(8, th, tw)`` banked costs of tile ``(ty, tx)`` at ``level`` (a view of the
        level's outgoing layout)."""
        h, w = self.shape
        t = self.tile
        r0, c0 = ty * t, tx * t
        cells = self.outs[level].reshape(h, w, 8)[r0:min(r0 + t, h), c0:min(c0 + t, w)]
        return cells.transpose(2, 0, 1)
