"""Per-cell directed costs for one agent and context, computed lazily by tiles.

The planner asks for the cells a search may touch; only the tiles covering them are scored by
the cost model.  A change set invalidates exactly the tiles whose cells (or whose neighbours'
cells, since a move's cost depends on both ends) changed: by GSNode through a node -> tiles
index for node-wide changes (rain), by cell for cell changes (blockage), never through a
whole-grid mask.

Scored tiles are remembered by the context they were scored in: a digest of the changeable
inputs they read (friction, blockage, land cover on the tile and its one-cell halo).  A tile
about to be re-scored is first looked up by its current digest, so a context seen before
(rain that stops, a blockage that is cleared, the same rain level again) costs a copy instead
of a cost-model evaluation.  The remembered tiles live in an LRU under a byte budget.

The costs live in one array, cell-major: ``out_cm[u, k]`` is the cost of the move from cell
``u`` in direction ``k`` (:attr:`TiledCosts.costs` is its ``(8, H*W)`` transposed view, what
the forward searches index as ``costs[k, u]``).  It is all the searches read: the backward
side of the bidirectional search reads a move into a cell from the row of the cell it starts
in, so nothing beside the costs is refreshed when they change.

With a :class:`~planner.costbank.CostBank` (pre-scored dry, light-rain and medium-rain costs
beside the store) the costs start as the bank's dry level mapped copy-on-write (processes on
one machine share the pages they do not write), with every tile ready,
and a tile whose surface inputs match a banked level takes the bank's values instead of
being scored (the level's file pages mapped over the live costs where a run of such tiles
holds whole pages, :func:`fill_tiles`, copied elsewhere); its blocked cells are then written
in as ``+inf`` moves onto them.  A tile that no
level holds as a whole (the edge of an area of rain) is composed from the levels move by move,
and only its cells with a move across the edge are scored.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hophy_store.agentspec import AgentSpec
from hophy_store.arrays import csr_gather
from hophy_store.mapped import FilePages

from .costbank import (COMPOSE_MAX_SCORED, KEY_BYTES, LEVELS, CostBank,
                       block_moves_onto, compose_boxes, compose_tile, node_tile_index,
                       surface_key)
from .costs import CellInputs, CostModel
from .kernels.layers import mark_tiles_near, surface_is_level, unheld_moves, window_is_level

TILE = 128
#: Switch the live layouts to a banked level when that copies at least this share of the
#: grid's tiles fewer than copying the level into them (:meth:`TiledCosts._switch_level`).
SWITCH_SHARE = 0.25
#: Most file mappings (:func:`fill_tiles`) made into one live layout; past it
#: level tiles are copied (each mapping counts against the process's ``vm.max_map_count``,
#: 65,530 by default).
MAP_BUDGET = 16384
#: Default memory for tiles of other contexts (about two contexts of an 8.6 M-cell map).
STASH_BYTES = 512 << 20


class TiledCosts:
    """The whole grid's directed float32 costs, whose tiles are filled on demand.

    ``costs`` is the ``(8, H*W)`` view of the outgoing cell-major layout (``costs[k, u]``:
    the move from ``u`` in direction ``k``).  The array under it is replaced when the
    layouts switch to a banked level's, so read ``costs`` again after a change instead of
    keeping it.

    ``sync_inputs`` is called before the inputs' friction layer is read (a planner writes
    it only when read: :mod:`planner.friction`); ``surface_level`` tells, without reading
    the cells, the bank level every cell's surface is now (``None``: no level), in place of
    :meth:`whole_map_level`'s pass over the grid."""

    def __init__(self, inputs: CellInputs, model: CostModel, agent: AgentSpec,
                 tile: int = TILE, stash_bytes: int = STASH_BYTES,
                 bank: CostBank | None = None, *,
                 sync_inputs: Callable[[], None] | None = None,
                 surface_level: Callable[[], str | None] | None = None) -> None:
        self.model = model
        self.agent = agent
        self.tile = tile
        self.inputs = inputs
        self._sync = sync_inputs or _nothing
        self._surface_level = surface_level
        h, w = inputs.grid.shape
        self.shape = (h, w)
        self.bank = bank if bank is not None and bank.tile == tile else None
        out_cm = self.bank.start_costs() if self.bank is not None else None
        if out_cm is None:  # no bank, or its files went away since it was opened
            self.bank = None
            out_cm = np.full((h * w, 8), np.inf, dtype=np.float32)
        self._hold(out_cm)
        self.nty = (h + tile - 1) // tile
        self.ntx = (w + tile - 1) // tile
        self.ready = np.zeros((self.nty, self.ntx), dtype=bool)
        self.tiles_computed = 0
        self.tiles_reused = 0  # tiles brought back for a context seen before
        self.tiles_banked = 0  # tiles copied from the cost bank
        self.tiles_composed = 0  # tiles composed from several bank levels move by move
        self.cells_scored = 0  # cells of composed tiles with a move scored
        self.moves_scored = 0  # moves scored for composed tiles (those no level holds)
        #: (flat cells, directions) of composed tiles' moves still to score
        self._unscored: list[tuple[np.ndarray, np.ndarray]] = []
        self.layouts_banked = 0  # times the live layouts switched to a bank level's files
        self._node_tiles: tuple[np.ndarray, np.ndarray] | None = None
        # digest of the inputs each tile's current cost values were scored from (None: none)
        self._keys: list[list[bytes | None]] = [[None] * self.ntx for _ in range(self.nty)]
        self._clear_digests: dict[tuple[int, ...], bytes] = {}  # halo shape -> its digest
        self._stash: OrderedDict[tuple[int, int, bytes], np.ndarray | ScoredCells] = \
            OrderedDict()
        self._stash_nbytes = 0
        # composed tiles: (their inputs' key, the tile-local rows and columns scored)
        self._composed: dict[tuple[int, int], tuple[bytes, np.ndarray, np.ndarray]] = {}
        self.stash_bytes = int(stash_bytes)
        # index into LEVELS of the bank level a tile's values are, as is (no blocked cell
        # written in); -1 for scored, restored or overlaid tiles
        self._source = np.full((self.nty, self.ntx), -1, dtype=np.int8)
        if self.bank is not None:
            self._start_from_bank()

    def _hold(self, out_cm: np.ndarray) -> None:
        """Make ``out_cm`` (``(H*W, 8)``) the live costs."""
        h, w = self.shape
        self._out_cm = out_cm
        self._maps_left = MAP_BUDGET  # file mappings this layout may still take
        self.costs = out_cm.T
        self._view = out_cm.reshape(h, w, 8).transpose(2, 0, 1)

    def _start_from_bank(self) -> None:
        """Mark ready every tile whose surface inputs are the bank's dry level (the layouts
        start as its pages), writing in its blocked cells; then every other tile a level
        holds, or that can be composed from the levels."""
        dry = self.bank.keys["dry"]
        t = self.tile
        # a store in its as-built surface (no rain, the land cover the bank scored): every
        # tile's surface digest is the dry level's, so only the blocked cells are hashed
        as_built = bool((self._current().friction == 1.0).all()) and \
            np.array_equal(self.inputs.landcover, self.bank.surface[0])
        for ty in range(self.nty):
            for tx in range(self.ntx):
                key = (dry[ty, tx].tobytes() + self._blocked_digest(ty, tx) if as_built
                       else self._inputs_key(ty, tx))
                if np.array_equal(dry[ty, tx], np.frombuffer(key[:KEY_BYTES], np.uint8)):
                    overlaid = block_moves_onto(self._tile_view(ty, tx), self.inputs.blocked,
                                                ty * t, tx * t)
                    self._keys[ty][tx] = key
                    self.ready[ty, tx] = True
                    self._source[ty, tx] = 0 if overlaid == 0 else -1
                    self.tiles_banked += 1
        for ty, tx in np.argwhere(~self.ready):  # another level, or composed from levels
            self._reuse(int(ty), int(tx))
        self._score_composed()
        self.bank.release_pages()

    def _inputs_key(self, ty: int, tx: int) -> bytes:
        """Digest of the changeable inputs a tile's costs read (the tile and its halo): the
        surface digest (:func:`~planner.costbank.surface_key`: friction, land cover), then
        the blocked cells'."""
        inp = self._current()
        return (surface_key(inp.friction, inp.landcover, self.tile, ty, tx)
                + self._blocked_digest(ty, tx))

    def _keys_of(self, tiles: np.ndarray) -> dict[tuple[int, int], bytes]:
        """:meth:`_inputs_key` of each tile of ``tiles`` (``(n, 2)`` rows ``ty, tx``).  With a
        bank, a tile whose surface is a level's as it was banked takes that level's banked
        digest, the surface compared cell by cell (:func:`~planner.kernels.layers.
        window_is_level`, no copy and no hashing: most tiles a rain over an area drops are
        one level or another as is); the others are hashed."""
        if self.bank is None:
            return {(int(ty), int(tx)): self._inputs_key(int(ty), int(tx)) for ty, tx in tiles}
        inp = self._current()
        fric = np.ascontiguousarray(inp.friction, dtype=np.float32)
        lc = np.ascontiguousarray(inp.landcover, dtype=np.uint8)
        scored_lc, fclass = self.bank.surface
        h, w = self.shape
        t = self.tile
        keys: dict[tuple[int, int], bytes] = {}
        for ty, tx in tiles:
            ty, tx = int(ty), int(tx)
            r0, c0 = ty * t, tx * t
            box = (max(r0 - 1, 0), min(r0 + t + 1, h), max(c0 - 1, 0), min(c0 + t + 1, w))
            for level, level_fric in zip(self.bank.levels, self.bank.level_frictions()):
                if window_is_level(fric, lc, scored_lc, fclass, level_fric, *box):
                    keys[ty, tx] = (self.bank.keys[level][ty, tx].tobytes()
                                    + self._blocked_digest(ty, tx))
                    break
            else:
                keys[ty, tx] = self._inputs_key(ty, tx)
        return keys

    def _current(self) -> CellInputs:
        """The inputs, their friction layer written (``sync_inputs``)."""
        self._sync()
        return self.inputs

    def _blocked_digest(self, ty: int, tx: int) -> bytes:
        """Digest of the blocked layer on a tile and its halo (a halo with no blocked cell
        takes the digest of its shape's all-clear bytes, hashed once per shape)."""
        t = self.tile
        h, w = self.shape
        r0, c0 = ty * t, tx * t
        sl = (slice(max(r0 - 1, 0), min(r0 + t + 1, h)), slice(max(c0 - 1, 0), min(c0 + t + 1, w)))
        halo = self.inputs.blocked[sl]
        if not halo.any():
            got = self._clear_digests.get(halo.shape)
            if got is None:
                got = self._clear_digests[halo.shape] = hashlib.blake2b(
                    np.zeros(halo.shape, dtype=np.bool_).tobytes(), digest_size=16).digest()
            return got
        return hashlib.blake2b(np.ascontiguousarray(halo).tobytes(), digest_size=16).digest()

    def _tile_view(self, ty: int, tx: int) -> np.ndarray:
        """The ``(8, th, tw)`` live costs of tile ``(ty, tx)`` (a view)."""
        return self._view[(slice(None), *_tile_slices(ty, tx, self.tile, *self.shape))]

    def _reuse(self, ty: int, tx: int, key: bytes | None = None) -> bytes | None:
        """Make a not-ready tile ready without scoring it when its inputs' context was seen
        (its own values still match, or a remembered copy does); otherwise remember the
        values it holds and return the digest the fresh scores will have.  ``key``: the
        tile's :meth:`_inputs_key` when the caller has it."""
        key = self._inputs_key(ty, tx) if key is None else key
        old = self._keys[ty][tx]
        if old == key:  # the change was undone before the tile was needed again
            self.ready[ty, tx] = True
            self.tiles_reused += 1
            return None
        view = self._tile_view(ty, tx)
        banked_old = self.bank is not None and old is not None and \
            self.bank.level_of(ty, tx, old[:KEY_BYTES]) is not None
        if old is not None and self.stash_bytes > 0 and not banked_old:
            self._remember(ty, tx, old, view)
        hit = self._stash.pop((ty, tx, key), None)
        if hit is None:
            level = None if self.bank is None else self.bank.level_of(ty, tx, key[:KEY_BYTES])
            if level is None:
                return None if self._compose(ty, tx, key) else key
            view[:] = self.bank.tile_costs(level, ty, tx)
            overlaid = block_moves_onto(view, self.inputs.blocked, ty * self.tile, tx * self.tile)
            self._now_holds(ty, tx, key, LEVELS.index(level) if overlaid == 0 else -1)
            self.tiles_banked += 1
            return None
        self._stash_nbytes -= hit.nbytes
        if isinstance(hit, ScoredCells):
            if not self._recompose([(ty, tx, key, hit)]):
                return None if self._compose(ty, tx, key) else key
            return None
        view[:] = hit
        self._now_holds(ty, tx, key)
        self.tiles_reused += 1
        return None

    def _held_level(self, ty: int, tx: int) -> str | None:
        """The bank level tile ``(ty, tx)``'s values are as is (ready or not: what it last
        held), or None."""
        s = int(self._source[ty, tx])
        return LEVELS[s] if s >= 0 else None

    def _now_holds(self, ty: int, tx: int, key: bytes, source: int = -1) -> None:
        """Record that tile ``(ty, tx)`` now holds fresh values for inputs ``key``: ready,
        and ``source`` the bank level it is as is (-1: none)."""
        self._source[ty, tx] = source
        self._keys[ty][tx] = key
        self.ready[ty, tx] = True
        self._composed.pop((ty, tx), None)

    def _compose(self, ty: int, tx: int, key: bytes) -> bool:
        """Make a tile no level holds as a whole ready from the levels move by move, scoring
        only the cells with a move between surfaces of two levels (the edge of an area of
        rain); False, leaving the tile as it was, when most cells would need scoring."""
        if self.bank is None:
            return False
        view = self._tile_view(ty, tx)
        fresh = np.empty_like(view)
        inp = self._current()
        unheld = compose_tile(self.bank, inp.friction, inp.landcover, ty, tx, fresh)
        if np.count_nonzero(unheld) > COMPOSE_MAX_SCORED * unheld.size:
            return False
        view[:] = fresh
        r0, c0 = ty * self.tile, tx * self.tile
        box = np.array([[r0, r0 + view.shape[1], c0, c0 + view.shape[2]]], dtype=np.int64)
        _, rows, cols, _, flat, dirs = unheld_moves(unheld[None], box, self.shape[1])
        self._hold_composed(ty, tx, key, rows, cols, flat, dirs)  # one box: all of them
        return True

    def _hold_composed(self, ty: int, tx: int, key: bytes, rows: np.ndarray,
                       cols: np.ndarray, flat: np.ndarray, dirs: np.ndarray) -> None:
        """Finish a tile just composed in place for inputs ``key``: its blocked moves
        written in, the moves no level holds (grid cells ``flat``, directions ``dirs``)
        queued for :meth:`_score_composed`, the tile-local ``rows, cols`` of their cells
        kept, and the tile ready (:func:`~planner.kernels.layers.unheld_moves`)."""
        block_moves_onto(self._tile_view(ty, tx), self.inputs.blocked, ty * self.tile,
                         tx * self.tile)
        if flat.size:  # scored with the other composed tiles' moves, in one call
            self._unscored.append((flat, dirs))
            self.moves_scored += int(flat.size)
        self._now_holds(ty, tx, key)
        self._composed[ty, tx] = (key, rows, cols)
        self.tiles_composed += 1
        self.cells_scored += int(rows.size)

    def _score_composed(self) -> None:
        """Score the moves composed tiles left for scoring, those no level holds (every
        caller of :meth:`_reuse` runs this before a search can read the tiles)."""
        if not self._unscored:
            return
        cells = np.concatenate([c for c, _ in self._unscored])
        dirs = np.concatenate([d for _, d in self._unscored])
        self._unscored.clear()
        self.costs[dirs, cells] = self.model.move_costs(self._current(), self.agent, cells, dirs)

    def _recompose_remembered(self, keys: dict[tuple[int, int], bytes]) -> int:
        """Bring back at once every not-ready tile of ``keys`` remembered by its scored cells
        (what :meth:`_reuse` does for one, what they hold now remembered the same way);
        returns how many came back (:meth:`_recompose`)."""
        todo = []
        for (ty, tx), key in keys.items():
            hit = self._stash.get((ty, tx, key))
            if not self.ready[ty, tx] and self._keys[ty][tx] != key and \
                    isinstance(hit, ScoredCells):
                todo.append((ty, tx, key, hit))
        for ty, tx, key, hit in todo:
            del self._stash[ty, tx, key]
            self._stash_nbytes -= hit.nbytes
        for ty, tx, _, _ in todo:
            old = self._keys[ty][tx]
            if old is not None and self.stash_bytes > 0 and \
                    self.bank.level_of(ty, tx, old[:KEY_BYTES]) is None:
                self._remember(ty, tx, old, self._tile_view(ty, tx))
        return self._recompose(todo) if todo else 0

    def _compose_first(self, keys: dict[tuple[int, int], bytes]) -> set[tuple[int, int]]:
        """Compose at once, on both cores (:func:`~planner.costbank.compose_boxes`), the
        not-ready tiles of ``keys`` that :meth:`_reuse` would compose one by one: no level
        holds them as a whole, they hold other values and nothing is remembered for their
        inputs (the edge of an area of rain seen for the first time).  Their values are
        remembered first, as :meth:`_reuse` does.  A tile that would leave most cells to
        score is left not ready, its values spent, to be scored when a search needs it.
        Returns the tiles tried."""
        if self.bank is None:
            return set()
        todo = []
        for (ty, tx), key in keys.items():
            old = self._keys[ty][tx]
            if self.ready[ty, tx] or old == key or (ty, tx, key) in self._stash \
                    or self.bank.level_of(ty, tx, key[:KEY_BYTES]) is not None:
                continue
            if old is not None and self.stash_bytes > 0 and \
                    self.bank.level_of(ty, tx, old[:KEY_BYTES]) is None:
                self._remember(ty, tx, old, self._tile_view(ty, tx))
            todo.append((ty, tx, key))
        if len(todo) < 2:
            return set()  # one tile: `_reuse` composes it without touching what it holds
        t = self.tile
        h, w = self.shape
        boxes = np.array([(ty * t, min(ty * t + t, h), tx * t, min(tx * t + t, w))
                          for ty, tx, _ in todo], dtype=np.int64)
        unheld = np.zeros((len(todo), t, t), dtype=np.uint8)
        inp = self._current()
        compose_boxes(self.bank, inp.friction, inp.landcover, boxes, self._view, unheld,
                      [self._held_level(ty, tx) for ty, tx, _ in todo])
        cs, rows, cols, ms, flat, dirs = unheld_moves(unheld, boxes, w)
        for i, (ty, tx, key) in enumerate(todo):
            r0, r1, c0, c1 = boxes[i]
            if cs[i + 1] - cs[i] > COMPOSE_MAX_SCORED * (r1 - r0) * (c1 - c0):
                self._keys[ty][tx] = None  # neither the old values nor the new
                self._source[ty, tx] = -1
                continue
            self._hold_composed(ty, tx, key, rows[cs[i]:cs[i + 1]], cols[cs[i]:cs[i + 1]],
                                flat[ms[i]:ms[i + 1]], dirs[ms[i]:ms[i + 1]])
        return {(ty, tx) for ty, tx, _ in todo}

    def _recompose(self, todo: list[tuple[int, int, bytes, "ScoredCells"]]) -> int:
        """Compose the tiles of ``todo`` (``(ty, tx, key, remembered)``) from the bank's levels
        in place, all at once on both cores (:func:`~planner.costbank.compose_boxes`), and
        write back their remembered scored cells.  A tile whose levels leave other cells to
        score than it remembers stays not ready, its values spent (composed or scored afresh
        by :meth:`_reuse`).  Returns how many came back."""
        t = self.tile
        h, w = self.shape
        boxes = np.array([(ty * t, min(ty * t + t, h), tx * t, min(tx * t + t, w))
                          for ty, tx, _, _ in todo], dtype=np.int64)
        unheld = np.zeros((len(todo), t, t), dtype=np.uint8)
        inp = self._current()
        compose_boxes(self.bank, inp.friction, inp.landcover, boxes, self._view, unheld,
                      [self._held_level(ty, tx) for ty, tx, _, _ in todo])
        cs, rows, cols = unheld_moves(unheld, boxes, w)[:3]
        back = 0
        for i, (ty, tx, key, hit) in enumerate(todo):
            r0, r1, c0, c1 = boxes[i]
            rr, cc = rows[cs[i]:cs[i + 1]], cols[cs[i]:cs[i + 1]]
            if not (np.array_equal(rr, hit.rows) and np.array_equal(cc, hit.cols)):
                self._keys[ty][tx] = None  # neither the old values nor the new
                self._source[ty, tx] = -1
                continue
            view = self._tile_view(ty, tx)
            block_moves_onto(view, self.inputs.blocked, int(r0), int(c0))
            view[:, hit.rows, hit.cols] = hit.costs
            self._now_holds(ty, tx, key)
            self._composed[ty, tx] = (key, hit.rows, hit.cols)
            self.tiles_reused += 1
            back += 1
        return back

    def _remember(self, ty: int, tx: int, key: bytes, values: np.ndarray) -> None:
        """Keep the values a tile held for inputs ``key`` (least recently kept dropped past
        ``stash_bytes``): a composed tile by its scored cells only, the rest as a copy."""
        entry = (ty, tx, key)
        if entry in self._stash:
            self._stash.move_to_end(entry)
            return
        comp = self._composed.get((ty, tx))
        if comp is not None and comp[0] == key and self.bank is not None:
            item: np.ndarray | ScoredCells = ScoredCells(comp[1], comp[2],
                                                          values[:, comp[1], comp[2]].copy())
        else:
            item = values.copy()
        self._stash[entry] = item
        self._stash_nbytes += item.nbytes
        while self._stash_nbytes > self.stash_bytes and self._stash:
            _, dropped = self._stash.popitem(last=False)
            self._stash_nbytes -= dropped.nbytes

    def _compute(self, ty: int, tx: int, key: bytes) -> None:
        t = self.tile
        r0, c0 = ty * t, tx * t
        r1, c1 = min(r0 + t, self.shape[0]), min(c0 + t, self.shape[1])
        self._view[:, r0:r1, c0:c1] = self.model.directed_costs(
            self._current(), self.agent, (r0, c0, r1, c1))
        self._now_holds(ty, tx, key)
        self.tiles_computed += 1

    def ensure_tiles(self, need: np.ndarray) -> int:
        """Make the tiles flagged in ``need`` (bool (nty, ntx)) ready: brought back when their
        inputs' context was seen before, scored otherwise.  Returns how many were not ready."""
        todo = np.argwhere(need & ~self.ready)
        keys: dict[tuple[int, int], bytes] = {}
        for ty, tx in todo:
            key = self._reuse(int(ty), int(tx))
            if key is not None:
                keys[int(ty), int(tx)] = key
        self._score_composed()
        if len(keys) > 16:
            # many tiles: score their bounding rows in strips (fewer calls, parallel kernel)
            rows = np.array(sorted(keys), dtype=np.int64).reshape(-1, 2)
            for ty in np.unique(rows[:, 0]):
                txs = rows[rows[:, 0] == ty, 1]
                self._compute_strip(int(ty), int(txs.min()), int(txs.max()) + 1, keys)
        else:
            for (ty, tx), key in keys.items():
                self._compute(ty, tx, key)
        return len(todo)

    def restore_seen(self, limit: int) -> int:
        """Bring back, without scoring, the not-ready tiles whose inputs' context was seen
        before, when at most ``limit`` tiles are not ready (a local change such as a
        blockage undone and applied again), and those a bank level holds (counted in
        ``tiles_banked``; most tiles one level as is: :meth:`_switch_level`); returns how
        many came back from contexts seen before."""
        todo = np.argwhere(~self.ready)
        if len(todo) == 0 or len(todo) > limit:
            return 0
        before = self.tiles_reused
        # only a change to many tiles can switch; a few are hashed sooner than the grid read
        level = self.whole_map_level() if len(todo) > SWITCH_SHARE * self.ready.size else None
        if level is None:
            keys = self._keys_of(todo)
        else:  # every tile's surface is the level's as banked: no tile needs hashing
            banked = self.bank.keys[level]
            keys = {(int(ty), int(tx)): banked[ty, tx].tobytes() + self._blocked_digest(ty, tx)
                    for ty, tx in todo}
        self._switch_level(keys, level)
        self._fill_banked(keys)
        self._recompose_remembered(keys)
        tried = self._compose_first(keys)
        for (ty, tx), key in keys.items():
            if not self.ready[ty, tx] and (ty, tx) not in tried:
                self._reuse(ty, tx, key)
        self._score_composed()
        if self.bank is not None:
            self.bank.release_pages()
        return self.tiles_reused - before

    def _fill_banked(self, keys: dict[tuple[int, int], bytes]) -> int:
        """Make ready, from the bank, the not-ready tiles of ``keys`` (their
        :meth:`_inputs_key`) that a level holds as a whole and that neither still hold
        their values nor have a remembered copy: what :meth:`_reuse` does tile by tile, but
        each level's tiles filled at once (:func:`fill_tiles`: whole pages mapped from the
        level's file rather than copied into private memory).  Returns how many."""
        if self.bank is None:
            return 0
        by_level: dict[int, list[tuple[int, int, bytes]]] = {}
        for (ty, tx), key in keys.items():
            old = self._keys[ty][tx]
            if self.ready[ty, tx] or old == key or (ty, tx, key) in self._stash:
                continue
            level = self.bank.level_of(ty, tx, key[:KEY_BYTES])
            if level is None:
                continue
            if old is not None and self.stash_bytes > 0 and \
                    self.bank.level_of(ty, tx, old[:KEY_BYTES]) is None:
                self._remember(ty, tx, old, self._tile_view(ty, tx))
            by_level.setdefault(LEVELS.index(level), []).append((ty, tx, key))
        t = self.tile
        for i, todo in by_level.items():
            tiles = np.zeros_like(self.ready)
            for ty, tx, _ in todo:
                tiles[ty, tx] = True
            self._map_level(self._out_cm, self.bank.outs[LEVELS[i]], tiles)
            for ty, tx, key in todo:
                overlaid = block_moves_onto(self._tile_view(ty, tx), self.inputs.blocked,
                                            ty * t, tx * t)
                self._now_holds(ty, tx, key, i if overlaid == 0 else -1)
                self.tiles_banked += 1
        return sum(len(v) for v in by_level.values())

    def whole_map_level(self) -> str | None:
        """The bank level whose surface every cell has now (one weather over the whole map,
        the land cover the bank scored) when the bank holds it, or None.  One pass over the
        grid, stopping at the first cell that differs."""
        if self.bank is None:
            return None
        if self._surface_level is not None:
            level = self._surface_level()
            return level if level in self.bank.levels else None
        scored_lc, fclass = (a.reshape(-1) for a in self.bank.surface)
        fric = np.ascontiguousarray(self._current().friction, dtype=np.float32).reshape(-1)
        lc = np.ascontiguousarray(self.inputs.landcover, dtype=np.uint8).reshape(-1)
        for level, level_fric in zip(self.bank.levels, self.bank.level_frictions()):
            if surface_is_level(fric, lc, scored_lc, fclass, level_fric):
                return level
        return None

    def adopt_bank(self, bank: CostBank) -> None:
        """Copy tiles out of ``bank`` from now on: the same bank opened again once it holds
        more levels (:meth:`planner.costbank.CostBank.reopened`; its dry level, which the live
        costs started from, is the same file)."""
        if self.bank is not None and bank.tile == self.tile and bank.shape == self.shape:
            self.bank = bank

    def _switch_level(self, keys: dict[tuple[int, int], bytes], level: str | None = None
                      ) -> bool:
        """When a change makes most tiles one bank level as is (a whole-map rain, its
        clearing), switch the live layouts to that level's files (copy-on-write) instead of
        copying the level into every such tile: the not-ready tiles (``keys``: their
        :meth:`_inputs_key`) that are the level become ready as they are, every other ready
        tile's values are copied across, and the rest stay for :meth:`_reuse`.  Worth it when
        it copies ``SWITCH_SHARE`` of the grid's tiles fewer; returns whether it switched.
        ``level``: the level every tile's surface is known to be (:meth:`whole_map_level`)."""
        if self.bank is None or not keys:
            return False
        levels = ({tk: level for tk in keys} if level is not None else
                  {tk: self.bank.level_of(*tk, key[:KEY_BYTES]) for tk, key in keys.items()})
        tally = np.bincount([LEVELS.index(lv) for lv in levels.values() if lv is not None],
                            minlength=len(LEVELS))
        best = int(np.argmax(tally))
        keep = self.ready & (self._source != best)  # ready tiles copied across
        for (ty, tx), key in keys.items():  # a change undone: the values there still hold
            if self._keys[ty][tx] == key and self._source[ty, tx] != best:
                keep[ty, tx] = True
        if tally[best] - int(keep.sum()) <= SWITCH_SHARE * self.ready.size:
            return False
        remember = []  # what _reuse would have remembered, read before the layouts go
        for (ty, tx), key in keys.items():
            prev = self._keys[ty][tx]  # a level as is (source >= 0) is banked: not kept
            if prev is not None and prev != key and self.stash_bytes > 0 and \
                    self._source[ty, tx] < 0 and \
                    self.bank.level_of(ty, tx, prev[:KEY_BYTES]) is None:
                remember.append((ty, tx, prev, self._tile_view(ty, tx)))  # keeps the old array
        if not self._adopt_level(best, keep):
            return False
        for entry in remember:
            self._remember(*entry)
        t = self.tile
        for (ty, tx), key in keys.items():
            if keep[ty, tx]:  # copied across
                self.ready[ty, tx] = True
                self.tiles_reused += 1
                continue
            if levels[ty, tx] != LEVELS[best]:
                self._keys[ty][tx] = None  # its old values are gone with the old layouts
                continue
            overlaid = block_moves_onto(self._tile_view(ty, tx), self.inputs.blocked,
                                        ty * t, tx * t)
            self._now_holds(ty, tx, key, best if overlaid == 0 else -1)
            self.tiles_banked += 1
        return True

    def _adopt_level(self, best: int, keep: np.ndarray) -> bool:
        """Make level ``LEVELS[best]``'s banked costs (copy-on-write) the live ones, with
        the live values of the tiles flagged in ``keep`` carried across (those that are
        another level as is mapped from that level's file, :func:`fill_tiles`; the others
        copied).  False (nothing changed) if the level's files went away."""
        new_cm = self.bank.start_costs(LEVELS[best])
        if new_cm is None:
            return False
        h, w = self.shape
        banked = {i: self.bank.level_costs(level) for i, level in enumerate(LEVELS)
                  if i != best and (keep & (self._source == i)).any()}
        banked = {i: src for i, src in banked.items() if src is not None}
        rest = keep & ~np.isin(self._source, list(banked))  # copied from the live values
        live = self._out_cm.reshape(h, w, 8)
        new = new_cm.reshape(h, w, 8)
        for ty, tx in np.argwhere(rest):
            sl = _tile_slices(int(ty), int(tx), self.tile, h, w)
            new[sl] = live[sl]
        self._hold(new_cm)
        for i, src in banked.items():  # other levels' tiles: their files' pages
            self._map_level(self._out_cm, src, keep & (self._source == i))
        self.layouts_banked += 1
        return True

    def _compute_strip(self, ty: int, tx0: int, tx1: int,
                       keys: dict[tuple[int, int], bytes]) -> None:
        t = self.tile
        r0, c0 = ty * t, tx0 * t
        r1, c1 = min(r0 + t, self.shape[0]), min(tx1 * t, self.shape[1])
        # ready tiles inside the strip are re-scored to the values they already hold
        self._view[:, r0:r1, c0:c1] = self.model.directed_costs(
            self._current(), self.agent, (r0, c0, r1, c1))
        self._source[ty, tx0:tx1] = -1
        for tx in range(tx0, tx1):
            if (ty, tx) in keys:
                self._keys[ty][tx] = keys[ty, tx]
                self.tiles_computed += 1
            elif not self.ready[ty, tx]:
                self._keys[ty][tx] = self._inputs_key(ty, tx)
                self.tiles_computed += 1
        self.ready[ty, tx0:tx1] = True

    def ensure_box(self, bbox: tuple[int, int, int, int]) -> int:
        """Make costs ready for every cell of ``bbox`` = (r0, c0, r1, c1)."""
        r0, c0, r1, c1 = bbox
        t = self.tile
        need = np.zeros_like(self.ready)
        need[r0 // t:(r1 - 1) // t + 1, c0 // t:(c1 - 1) // t + 1] = True
        return self.ensure_tiles(need)

    def ensure_all(self) -> int:
        """Make every cell's costs ready (one whole-grid evaluation when none was ever
        scored)."""
        if self.bank is None and not self.ready.any() and \
                all(k is None for row in self._keys for k in row):
            self._view[:] = self.model.directed_costs(self._current(), self.agent, None)
            self._keys = [[self._inputs_key(ty, tx) for tx in range(self.ntx)]
                          for ty in range(self.nty)]
            self.ready[:] = True
            self.tiles_computed += self.ready.size
            return int(self.ready.size)
        return self.ensure_tiles(np.ones_like(self.ready))

    def search_costs(self) -> np.ndarray:
        """The whole grid's cell-major ``out_cm`` (``(H*W, 8)``, see
        :func:`planner.bidirectional.cell_major_costs`), every tile made ready first: what a
        whole-grid search reads.  Read it again after a change instead of keeping it (a switch
        to a banked level replaces the array)."""
        self.ensure_all()
        return self._out_cm

    def _map_level(self, dst: np.ndarray, src: np.ndarray, tiles: np.ndarray) -> None:
        """:func:`fill_tiles` into the live costs, within their mapping budget."""
        self._maps_left -= fill_tiles(dst, src, tiles, self.tile, self.shape,
                                      max(self._maps_left, 0))

    def tiles_of(self, mask: np.ndarray) -> np.ndarray:
        h, w = self.shape
        t = self.tile
        pad = np.zeros((self.nty * t, self.ntx * t), dtype=bool)
        pad[:h, :w] = mask
        return pad.reshape(self.nty, t, self.ntx, t).any(axis=(1, 3))

    def invalidate_nodes(self, node_of_cell: np.ndarray, nodes: np.ndarray) -> int:
        """Drop the tiles whose costs read a cell of ``nodes`` (a cell of the node in the tile
        or in its one-cell halo); returns how many ready tiles were dropped.  The node ->
        tiles index comes from the bank when it keeps one, else it is built on first use
        (one pass over the grid: about 0.1 s on 34 M cells)."""
        nodes = np.asarray(nodes, dtype=np.int64)
        if nodes.size == 0:
            return 0
        if self._node_tiles is None:
            n = int(node_of_cell.max()) + 1 if node_of_cell.size else 0
            banked = self.bank.node_tiles(n) if self.bank is not None else None
            self._node_tiles = (banked if banked is not None
                                else node_tile_index(node_of_cell, self.tile))
        hit = csr_gather(*self._node_tiles, nodes)
        return self._drop(hit) if hit.size else 0

    def invalidate_cells(self, cells: np.ndarray) -> int:
        """Drop the tiles within one cell of ``cells`` (flat ids); returns how many ready
        tiles were dropped."""
        cells = np.asarray(cells, dtype=np.int64)
        if cells.size == 0:
            return 0
        hit = np.zeros(self.ready.size, dtype=bool)
        mark_tiles_near(cells, self.shape[0], self.shape[1], self.tile, self.ntx, hit)
        return self._drop_marked(hit)

    def _drop(self, flat_tiles: np.ndarray) -> int:
        """Mark the tiles (flat ids, repeats allowed) not ready; how many were ready."""
        hit = np.zeros(self.ready.size, dtype=bool)
        hit[flat_tiles] = True
        return self._drop_marked(hit)

    def _drop_marked(self, hit: np.ndarray) -> int:
        ready = self.ready.reshape(-1)
        was = int((ready & hit).sum())
        ready &= ~hit
        return was

    def invalidate_all(self) -> None:
        """Forget every score, remembered contexts included (the next use re-scores)."""
        self.ready[:] = False
        self._source[:] = -1
        self._keys = [[None] * self.ntx for _ in range(self.nty)]
        self._stash.clear()
        self._stash_nbytes = 0
        self._composed.clear()


@dataclass(frozen=True, eq=False)
class ScoredCells:
    """A composed tile as remembered: the bank's levels give every move but those of its
    scored cells (tile-local ``rows``, ``cols``), whose ``(8, n)`` costs are kept: on zion-xl's
    tiles at the edge of an area of rain, 32 KB on average against 512 KB for a copy."""

    rows: np.ndarray
    cols: np.ndarray
    costs: np.ndarray

    @property
    def nbytes(self) -> int:
        return int(self.rows.nbytes + self.cols.nbytes + self.costs.nbytes)


def _nothing() -> None:
    return None


def _tile_slices(ty: int, tx: int, tile: int, h: int, w: int) -> tuple[slice, slice]:
    """Row and column slices of tile ``(ty, tx)`` on an ``(h, w)`` grid."""
    return (slice(ty * tile, min((ty + 1) * tile, h)), slice(tx * tile, min((tx + 1) * tile, w)))


def fill_tiles(dst: np.ndarray, src: np.ndarray, tiles: np.ndarray, tile: int,
               shape: tuple[int, int], max_maps: int | None = None) -> int:
    """Copy the cells of the tiles flagged in ``tiles`` (bool ``(nty, ntx)``) from ``src``
    into ``dst`` (both cell-major ``(H*W, 8)``), one range of cells per run of flagged tiles
    on each row of cells (a whole band of rows when a tile row is flagged across), mapping
    ``src``'s file pages in place where whole pages allow (:class:`~hophy_store.mapped.
    FilePages`; at most ``max_maps`` mappings).  Returns the mappings made."""
    h, w = shape
    ranges: list[tuple[int, int]] = []
    for ty in np.flatnonzero(tiles.any(axis=1)):
        r0, r1 = int(ty) * tile, min((int(ty) + 1) * tile, h)
        row = tiles[ty]
        if row.all():
            ranges.append((r0 * w, r1 * w))
            continue
        edge = np.diff(np.concatenate([[0], row.astype(np.int8), [0]]))
        for a, b in zip(np.flatnonzero(edge == 1), np.flatnonzero(edge == -1)):
            c0, c1 = int(a) * tile, min(int(b) * tile, w)
            ranges.extend((r * w + c0, r * w + c1) for r in range(r0, r1))
    merged: list[list[int]] = []
    for lo, hi in ranges:  # consecutive bands of whole rows are one range
        if merged and merged[-1][1] == lo:
            merged[-1][1] = hi
        else:
            merged.append([lo, hi])
    with FilePages(src) as pages:
        pages.fill_ranges(dst, merged, max_maps)
    return pages.maps
