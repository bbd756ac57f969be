"""Per-GSNode cost per metre ("rate"): the abstract graphs' edge weights, and their cache.

A node's rate is the median directed cost per metre over the moves leaving a fixed, seeded
sample of its cells.  Cost models are local: the moves leaving a cell read the cost inputs of
its 3 x 3 neighbourhood only (the same assumption lets the planner invalidate cost tiles by a
one-cell halo).  So a node's rate changes only when, inside its samples' neighbourhoods, a
node's friction factor, a blocked cell or a land cover changes:

- ``affected_by_nodes`` / ``affected_by_cells`` name the nodes whose rates may have changed;
- a rate is cached per (node, context key), the key hashing the friction factors of the
  nodes those neighbourhoods touch, so a context seen before (dry again, the same rain level
  again) is a table lookup; nodes with a blocked cell in a sampled neighbourhood are always
  re-estimated;
- ``estimate`` scores only the sampled moves, on small 3 x 3 patches gathered around the
  samples (never a whole-grid copy of the layers).

Rates guide the corridor only; the pixel search is exact whatever they are.  Every path here
gives the same numbers as a fresh estimate, so a planner that follows change sets keeps the
weights of one built at the same seq.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from hophy_store.agentspec import AgentSpec
from hophy_store.arrays import csr, csr_gather, csr_ptr, drop_repeats, ranges, sorted_distinct
from hophy_store.grid import DIR_LEN, Grid

from .costs import CellInputs, CostModel
from .kernels.graph import sample_cells_per_node

#: Cells sampled per GSNode to estimate its cost per metre.
SAMPLES_PER_NODE = 12
#: Sampling seed (fixed: every planner on a map samples the same cells).
SAMPLE_SEED = 12345
#: Cached (context key, rate) pairs per node: dry, light and medium rain, one more.
CACHE_SLOTS = 4

# 3 x 3 neighbourhood offsets, centre first
_OFF_R = np.array([0, -1, -1, 0, 1, 1, 1, 0, -1], dtype=np.int64)
_OFF_C = np.array([0, 0, 1, 1, 1, 0, -1, -1, -1], dtype=np.int64)


def _mix64(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser on a uint64 array (wrapping arithmetic)."""
    z = x + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def _gather_csr(ptr: np.ndarray, values: np.ndarray, rows: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """(values of the CSR rows ``rows`` concatenated, the row position of each value)."""
    rows = np.asarray(rows, dtype=np.int64)
    which = np.repeat(np.arange(rows.size, dtype=np.int64), ptr[rows + 1] - ptr[rows])
    return csr_gather(ptr, values, rows), which


def median_finite(values: np.ndarray) -> np.ndarray:
    """Row medians of ``values`` (n, k) over the finite entries (NaN where none is finite);
    the same numbers as ``np.nanmedian`` with non-finite entries as NaN, without its masked
    arrays."""
    v = np.where(np.isfinite(values), values, np.inf)
    v.sort(axis=1)
    k = np.isfinite(v).sum(axis=1)
    out = np.full(v.shape[0], np.nan)
    some = k > 0
    rows = np.flatnonzero(some)
    lo = v[rows, (k[some] - 1) // 2]
    hi = v[rows, k[some] // 2]
    out[some] = (lo + hi) / 2.0
    return out


def patch_inputs(inputs: CellInputs, cells: np.ndarray) -> tuple[CellInputs, np.ndarray]:
    """The 3 x 3 neighbourhoods of ``cells`` (flat ids) laid side by side as a (3, 3n) grid,
    and the flat index of each cell's centre in it.  Cells off the map are invalid, so every
    move leaving a centre costs what it costs on the map (for local cost models)."""
    grid = inputs.grid
    h, w = grid.shape
    n = int(cells.size)
    rows, cols = np.divmod(cells.astype(np.int64), w)
    # patch cell (a, 3i + b) is map cell (rows[i] + a - 1, cols[i] + b - 1)
    rr = rows[None, :, None] + np.arange(-1, 2)[:, None, None]
    cc = cols[None, :, None] + np.arange(-1, 2)[None, None, :]
    inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
    idx = (np.clip(rr, 0, h - 1) * w + np.clip(cc, 0, w - 1)).reshape(3, 3 * n)
    inside = inside.reshape(3, 3 * n)
    pgrid = Grid(3, 3 * n, (grid.cell_size_m, 0.0, 0.0, 0.0, -grid.cell_size_m, 0.0), grid.crs,
                 grid.cell_size_m)

    def take(layer: np.ndarray) -> np.ndarray:
        return layer.reshape(-1)[idx]

    valid = take(inputs.valid) & inside
    patch = replace(inputs, grid=pgrid, elevation_m=take(inputs.elevation_m),
                    landcover=take(inputs.landcover), roughness=take(inputs.roughness),
                    valid=valid, friction=take(inputs.friction), blocked=take(inputs.blocked))
    centre = 3 * n + 3 * np.arange(n, dtype=np.int64) + 1
    return patch, centre


class NodeRates:
    """Rates of every GSNode for one agent, with the context index and the (node, key) cache.

    ``rate`` (float64 (N,), +inf where no sampled move is feasible) is updated in place.
    """

    def __init__(self, node_of_cell: np.ndarray, n_nodes: int, model: CostModel,
                 agent: AgentSpec, inputs: CellInputs, *,
                 sync_inputs: Callable[[], None] | None = None) -> None:
        self.model = model
        self.agent = agent
        self.inputs = inputs
        self._sync = sync_inputs  # called before the friction layer is read
        self.n_nodes = int(n_nodes)
        self.shape = inputs.grid.shape
        self.cell_size_m = inputs.grid.cell_size_m
        self._node_flat = node_of_cell.reshape(-1)
        self.samples = sample_cells_per_node(self._node_flat, self.n_nodes, SAMPLES_PER_NODE,
                                             SAMPLE_SEED)
        lb_move, lb_m = model.lower_bound(agent)
        self._floor = lb_m + lb_move / (np.sqrt(2.0) * self.cell_size_m)
        nb = self._neighbourhoods(np.arange(self.n_nodes))
        small = nb.size == 0 or int(nb.max()) < 2**31 - 1
        self._all_neighbourhoods = nb.astype(np.int32) if small else nb
        self._build_context(nb)
        self._build_sample_index()
        self._build_sample_box()
        self._mark: np.ndarray | None = None  # a cell mark, all False between uses
        blocked = self.inputs.blocked.reshape(-1)
        self.blocked_near = (self._blocked_count(np.arange(self.n_nodes)) if blocked.any()
                             else np.zeros(self.n_nodes, dtype=np.int64))
        self._cache_key = np.zeros((self.n_nodes, CACHE_SLOTS), dtype=np.uint64)
        self._cache_rate = np.zeros((self.n_nodes, CACHE_SLOTS), dtype=np.float64)
        self._cache_used = np.zeros((self.n_nodes, CACHE_SLOTS), dtype=bool)
        self._cache_next = np.zeros(self.n_nodes, dtype=np.int64)
        self.rate = np.full(self.n_nodes, np.inf)
        self.hits = 0
        self.misses = 0

    # -- static indexes ------------------------------------------------------------------------
    def _neighbourhoods(self, nodes: np.ndarray) -> np.ndarray:
        """Flat cell ids (n, S * 9) of the samples' 3 x 3 neighbourhoods (-1: padding or off
        the map)."""
        h, w = self.shape
        s = self.samples[nodes]  # (n, S)
        r, c = np.divmod(np.maximum(s, 0), w)
        rr = r[:, :, None] + _OFF_R
        cc = c[:, :, None] + _OFF_C
        ok = (s[:, :, None] >= 0) & (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        return np.where(ok, rr * w + cc, -1).reshape(len(nodes), -1)

    def _build_context(self, nb: np.ndarray) -> None:
        """Per node, the distinct nodes its samples' neighbourhoods ``nb`` touch (CSR), and
        the inverse: per node, the nodes whose rates read its friction."""
        ctx = np.where(nb >= 0, self._node_flat[np.maximum(nb, 0)], -1)
        ctx.sort(axis=1)
        keep = ctx >= 0
        keep[:, 1:] &= ctx[:, 1:] != ctx[:, :-1]
        owner = np.broadcast_to(np.arange(self.n_nodes)[:, None], ctx.shape)[keep]
        members = ctx[keep].astype(np.int64)
        self.ctx_ptr = csr_ptr(owner, self.n_nodes)
        self.ctx_nodes = members
        self.dep_ptr, order = csr(members, self.n_nodes)
        self.dep_nodes = owner.astype(np.int64)[order]

    def _build_sample_index(self) -> None:
        flat = self.samples.reshape(-1)
        owner = np.repeat(np.arange(self.n_nodes, dtype=np.int64), SAMPLES_PER_NODE)
        ok = flat >= 0
        order = np.argsort(flat[ok], kind="stable")
        self._sample_sorted = flat[ok][order]
        self._sample_owner = owner[ok][order]

    def _blocked_count(self, nodes: np.ndarray) -> np.ndarray:
        nb = self._all_neighbourhoods[nodes]
        blocked = self.inputs.blocked.reshape(-1)
        return (blocked[np.maximum(nb, 0)] & (nb >= 0)).sum(axis=1).astype(np.int64)

    # -- which rates a change touches ------------------------------------------------------------
    def affected_by_nodes(self, nodes: np.ndarray) -> np.ndarray:
        """Sorted nodes whose samples' neighbourhoods touch a cell of ``nodes``."""
        return sorted_distinct(csr_gather(self.dep_ptr, self.dep_nodes, nodes))

    def affected_by_cells(self, cells: np.ndarray) -> np.ndarray:
        """Sorted nodes with a sample within one cell of ``cells`` (flat ids); refreshes their
        blocked-neighbourhood counts from the current inputs."""
        if cells.size == 0:
            return np.zeros(0, dtype=np.int64)
        if 9 * cells.size > self._sample_sorted.size:
            owners = self._owners_dense(cells)
        else:
            owners = self._owners_sparse(cells)
        if owners.size:
            self.blocked_near[owners] = self._blocked_count(owners)
        return owners

    def _owners_sparse(self, cells: np.ndarray) -> np.ndarray:
        """Owners of the samples within one cell of a few ``cells`` (binary search)."""
        h, w = self.shape
        r, c = np.divmod(np.asarray(cells, dtype=np.int64), w)
        rr = (r[:, None] + _OFF_R).ravel()
        cc = (c[:, None] + _OFF_C).ravel()
        ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        q = np.sort(rr[ok] * w + cc[ok])
        q = drop_repeats(q)
        pos = np.searchsorted(self._sample_sorted, q)
        pos = np.minimum(pos, max(self._sample_sorted.size - 1, 0))
        hit = self._sample_sorted.size > 0
        found = q[self._sample_sorted[pos] == q] if hit else q[:0]
        lo = np.searchsorted(self._sample_sorted, found, side="left")
        hi = np.searchsorted(self._sample_sorted, found, side="right")
        return sorted_distinct(self._sample_owner[ranges(lo, hi)])

    def _owners_dense(self, cells: np.ndarray) -> np.ndarray:
        """Owners of the samples within one cell of many ``cells``: the neighbourhoods of the
        nodes whose sample box meets the cells' box, tested against a mark of the cells."""
        w = self.shape[1]
        cols = cells % w
        r0, r1 = int(cells.min()) // w, int(cells.max()) // w
        box = self._sample_box
        near = np.flatnonzero((box[:, 0] <= r1) & (box[:, 2] >= r0)
                              & (box[:, 1] <= cols.max()) & (box[:, 3] >= cols.min()))
        if near.size == 0:
            return near.astype(np.int64)
        if self._mark is None:
            self._mark = np.zeros(self.shape[0] * w + 1, dtype=bool)  # [-1]: no cell
        mark = self._mark
        mark[cells] = True
        try:
            return near[mark[self._all_neighbourhoods[near]].any(axis=1)].astype(np.int64)
        finally:
            mark[cells] = False  # all False between calls

    def _build_sample_box(self) -> None:
        """Per node ``(r0, c0, r1, c1)``, inclusive: the box of its samples' neighbourhoods
        (empty, r0 > r1, for a node without samples)."""
        w = self.shape[1]
        s = self.samples
        ok = s >= 0
        r, c = np.divmod(np.maximum(s, 0), w)
        big = np.iinfo(np.int64).max
        self._sample_box = np.stack([np.where(ok, r, big).min(axis=1) - 1,
                                     np.where(ok, c, big).min(axis=1) - 1,
                                     np.where(ok, r, -big).max(axis=1) + 1,
                                     np.where(ok, c, -big).max(axis=1) + 1], axis=1)

    # -- context keys and the cache ----------------------------------------------------------------
    def keys(self, nodes: np.ndarray, friction_factor: np.ndarray) -> np.ndarray:
        """Context keys (uint64) of ``nodes``: a hash of the float32 friction factors of the
        nodes their samples' neighbourhoods touch (what the sampled moves read)."""
        members, which = _gather_csr(self.ctx_ptr, self.ctx_nodes, nodes)
        bits = friction_factor.astype(np.float32)[members].view(np.uint32).astype(np.uint64)
        mixed = _mix64((members.astype(np.uint64) << np.uint64(32)) | bits)
        # a wrapping sum per node (every node's own cells are in its context: no empty row)
        starts = np.flatnonzero(np.r_[True, which[1:] != which[:-1]]) if which.size else which
        out = np.zeros(len(nodes), dtype=np.uint64)
        if which.size:
            out[which[starts]] = np.add.reduceat(mixed, starts)
        return out

    def lookup(self, nodes: np.ndarray, friction_factor: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """Set the cached rates of ``nodes`` whose context was seen before; returns (hit
        nodes, missed nodes).  Nodes with a blocked cell near a sample always miss."""
        nodes = np.asarray(nodes, dtype=np.int64)
        if nodes.size == 0:
            return nodes, nodes
        keys = self.keys(nodes, friction_factor)
        match = self._cache_used[nodes] & (self._cache_key[nodes] == keys[:, None])
        hit = match.any(axis=1) & (self.blocked_near[nodes] == 0)
        slot = match.argmax(axis=1)
        self.rate[nodes[hit]] = self._cache_rate[nodes[hit], slot[hit]]
        self.hits += int(hit.sum())
        self.misses += int((~hit).sum())
        return nodes[hit], nodes[~hit]

    def compute(self, nodes: np.ndarray, friction_factor: np.ndarray) -> None:
        """Estimate the rates of ``nodes`` from the current inputs and cache them."""
        nodes = np.asarray(nodes, dtype=np.int64)
        if nodes.size == 0:
            return
        fresh = self.estimate(nodes)
        self.rate[nodes] = fresh
        store = nodes[self.blocked_near[nodes] == 0]
        if store.size == 0:
            return
        keys = self.keys(store, friction_factor)
        match = self._cache_used[store] & (self._cache_key[store] == keys[:, None])
        known = match.any(axis=1)
        slot = np.where(known, match.argmax(axis=1), self._cache_next[store])
        self._cache_key[store, slot] = keys
        self._cache_rate[store, slot] = self.rate[store]
        self._cache_used[store, slot] = True
        self._cache_next[store[~known]] = (slot[~known] + 1) % CACHE_SLOTS

    def clear_cache(self) -> None:
        """Forget every cached rate (after a relabel: the keys do not cover land cover)."""
        self._cache_used[:] = False

    # -- estimation -------------------------------------------------------------------------------
    def estimate(self, nodes: np.ndarray) -> np.ndarray:
        """Median directed cost per metre over the sampled moves of each of ``nodes`` (+inf if
        none is feasible), at least the model's lower bound per metre."""
        nodes = np.asarray(nodes, dtype=np.int64)
        s = self.samples[nodes].reshape(-1)
        ok = s >= 0
        costs = np.full((8, s.size), np.inf, dtype=np.float32)
        if ok.any():
            where = np.flatnonzero(ok)
            where = where[np.argsort(s[where], kind="stable")]  # row-major: cache-friendly
            if self._sync is not None:
                self._sync()
            patch, centre = patch_inputs(self.inputs, s[where])
            costs[:, where] = self.model.cell_costs(patch, self.agent, centre)
        per_m = costs / (DIR_LEN[:, None] * self.cell_size_m)
        per_m = per_m.reshape(8, nodes.size, SAMPLES_PER_NODE).transpose(1, 0, 2)
        rate = median_finite(per_m.reshape(nodes.size, -1))
        return np.where(np.isfinite(rate), np.maximum(rate, self._floor), np.inf)
