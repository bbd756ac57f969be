"""The abstract levels of the planner: GSNode graph and coarse bridge graph with cost-model
edge weights, the agent/context filter, and the route that shapes the raster corridor."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hophy_store.agentspec import AgentSpec
from hophy_store.arrays import sorted_distinct
from hophy_store.hyperedges import steep_nodes
from hophy_store.snapshot import Snapshot

from .costs import CellInputs, CostModel
from .kernels.graph import csr_astar, node_representatives, to_csr
from .noderates import SAMPLES_PER_NODE, NodeRates

__all__ = ["AbstractGraph", "AbstractRoute", "SAMPLES_PER_NODE", "SOFT_PENALTY"]

#: Weight multiplier on edges into nodes the filter excludes, when no feasible route exists.
SOFT_PENALTY = 10.0


@dataclass(frozen=True)
class AbstractRoute:
    nodes: np.ndarray  # GSNode ids, start node first
    regions: np.ndarray  # coarse ids of the coarse route (empty if not used)
    widenings: int


class AbstractGraph:
    """GSNode and coarse CSR graphs weighted by the cost model, filtered for one agent.

    Context changes reach it through :meth:`mark_changed` (rates) and :meth:`refresh` (the
    filter); both are cheap and lazy: rates whose context was never seen are estimated, and
    weights, filter and components rebuilt, on the next route (or read of ``allowed``)."""

    def __init__(self, snap: Snapshot, agent: AgentSpec, agent_bit: int | None,
                 model: CostModel, inputs: CellInputs, *,
                 sync_inputs: Callable[[], None] | None = None) -> None:
        h = snap.hierarchy
        self.h = h
        self.snap = snap
        self.agent = agent
        self.agent_bit = agent_bit
        self.cell_size_m = snap.grid.cell_size_m
        width = snap.grid.width
        flat_nodes = h.node_of_cell.ravel()
        self.rep_cell = node_representatives(flat_nodes, h.node_centroid_rc, width)
        self._steep = steep_nodes(h.node_grade_bin, agent)
        self.rates = NodeRates(h.node_of_cell, h.n_nodes, model, agent, inputs,
                               sync_inputs=sync_inputs)
        self.rate = self.rates.rate  # updated in place
        self._stale = np.zeros(h.n_nodes, dtype=bool)  # rates to estimate before the next use
        self.rates.compute(np.arange(h.n_nodes), snap.state.friction_factor)
        self._static_graphs()
        self._allowed: np.ndarray | None = None
        self._weights_dirty = True
        self._filter_dirty = True
        self.ensure_current()

    # -- context changes ----------------------------------------------------------------------
    def mark_changed(self, friction_nodes: np.ndarray, cells: np.ndarray, *,
                     relabel: bool = False) -> np.ndarray:
        """Note a context change: the friction factor of ``friction_nodes`` and the blocked
        state or land cover of ``cells`` (flat ids) changed (the inputs already hold the new
        values).  Rates whose context was seen before are set from the cache now; the others
        are estimated on the next use.  Returns the sorted nodes whose rates may change."""
        if relabel:
            self.rates.clear_cache()
        nodes = sorted_distinct(np.concatenate([self.rates.affected_by_nodes(friction_nodes),
                                                self.rates.affected_by_cells(cells)]))
        if nodes.size == 0:
            return nodes
        hit, miss = self.rates.lookup(nodes, self.snap.state.friction_factor)
        self._stale[hit] = False
        self._stale[miss] = True
        self._weights_dirty = True
        return nodes

    def refresh(self) -> None:
        """Note that feasibility or agent bits may have changed: the filter is recomputed on
        its next use."""
        self._filter_dirty = True

    def ensure_current(self) -> None:
        """Estimate pending rates, then rebuild what depends on them or on the filter."""
        if self._stale.any():
            stale = np.flatnonzero(self._stale)
            self.rates.compute(stale, self.snap.state.friction_factor)
            self._stale[stale] = False
            self._weights_dirty = True
        if self._weights_dirty:
            self._reweight()
        if self._filter_dirty or self._weights_dirty:
            allowed = self.filter()
            if self._allowed is None or not np.array_equal(allowed, self._allowed):
                self._allowed = allowed
                self._components()
            self._soft_weights()
        self._weights_dirty = self._filter_dirty = False

    @property
    def allowed(self) -> np.ndarray:
        """Bool (N,): nodes the abstract search may use now (see :meth:`filter`)."""
        self.ensure_current()
        assert self._allowed is not None
        return self._allowed

    @property
    def pending(self) -> int:
        """How many node rates wait to be estimated."""
        return int(self._stale.sum())

    # -- weights -----------------------------------------------------------------------------
    def filter(self) -> np.ndarray:
        """Nodes the abstract search may use: in the agent's hyperedge, feasible now, and not
        steeper everywhere than the agent's grade limit (the pixel search may still cross
        those along the slope; the corridor just does not aim through them)."""
        st = self.snap.state
        ok = st.feasible & np.isfinite(self.rate) & ~self._steep
        if self.agent_bit is not None:
            bit = np.uint64(1) << np.uint64(self.agent_bit)
            ok &= (st.agent_mask & bit) != 0
        return ok

    def _static_graphs(self) -> None:
        """The CSR structure and centroid distances of both graphs (weights come later)."""
        h = self.h
        cr = h.node_centroid_rc
        d = np.maximum(np.hypot(*(cr[h.edge_src] - cr[h.edge_dst]).T) * self.cell_size_m,
                       self.cell_size_m)
        indptr, indices, _, order = to_csr(h.n_nodes, h.edge_src, h.edge_dst, d)
        self._node_csr_static = (indptr, indices, order)
        self._edge_src_o = h.edge_src[order].astype(np.int64)
        self._edge_dst_o = h.edge_dst[order].astype(np.int64)
        self._edge_d_o = d[order]
        ccr = h.coarse_centroid_rc
        cd = np.maximum(np.hypot(*(ccr[h.coarse_edge_src] - ccr[h.coarse_edge_dst]).T)
                        * self.cell_size_m, self.cell_size_m)
        cindptr, cindices, _, corder = to_csr(h.n_coarse, h.coarse_edge_src, h.coarse_edge_dst,
                                              cd)
        self._coarse_csr_static = (cindptr, cindices, corder)
        self._cedge_src_o = h.coarse_edge_src[corder].astype(np.int64)
        self._cedge_dst_o = h.coarse_edge_dst[corder].astype(np.int64)
        self._cedge_d_o = cd[corder]
        self._area = h.node_area.astype(np.float64)
        self._carea = np.maximum(np.bincount(h.node_coarse, weights=self._area,
                                             minlength=h.n_coarse), 1.0)

    def _reweight(self) -> None:
        """Edge weights from the current rates: mean rate of the two ends times the centroid
        distance; unreachable nodes (inf rate) weigh ten times the largest finite rate."""
        h = self.h
        finite = np.isfinite(self.rate)
        fallback = float(self.rate[finite].max()) if finite.any() else 1.0
        rate = np.where(finite, self.rate, fallback * 10)
        self.min_rate = float(rate.min()) if rate.size else 1.0
        w = 0.5 * (rate[self._edge_src_o] + rate[self._edge_dst_o]) * self._edge_d_o
        indptr, indices, order = self._node_csr_static
        self.node_csr = (indptr, indices, w, order)
        # coarse: area-weighted mean rate per region
        crate = np.bincount(h.node_coarse, weights=self._area * rate,
                            minlength=h.n_coarse) / self._carea
        cw = 0.5 * (crate[self._cedge_src_o] + crate[self._cedge_dst_o]) * self._cedge_d_o
        cindptr, cindices, corder = self._coarse_csr_static
        self.coarse_csr = (cindptr, cindices, cw, corder)
        self.coarse_min_rate = float(crate.min()) if crate.size else 1.0

    def _components(self) -> None:
        """Connected components of the graph induced by the allowed nodes (-1: not allowed)."""
        from scipy.sparse import csr_matrix
        from scipy.sparse.csgraph import connected_components

        h = self.h
        allowed = self._allowed
        keep = allowed[h.edge_src] & allowed[h.edge_dst]
        g = csr_matrix((np.ones(int(keep.sum()), dtype=np.int8),
                        (h.edge_src[keep], h.edge_dst[keep])), shape=(h.n_nodes, h.n_nodes))
        _, comp = connected_components(g, directed=False)
        self.component = np.where(allowed, comp, -1)

    def _soft_weights(self) -> None:
        """The soft graph: excluded nodes stay usable at a penalty, so a route always exists
        where the GSNode graph connects the endpoints."""
        _, indices, w, _ = self.node_csr
        penalty = np.where(self._allowed[indices], 1.0, SOFT_PENALTY)
        self.soft_weights = w * penalty

    def _reach(self, node: int) -> set[int]:
        """Components of the allowed graph that ``node`` touches (itself or a neighbour)."""
        indptr, indices, _, _ = self.node_csr
        comps = {int(c) for c in self.component[indices[indptr[node]:indptr[node + 1]]] if c >= 0}
        if self.component[node] >= 0:
            comps.add(int(self.component[node]))
        return comps

    # -- routing -----------------------------------------------------------------------------
    def _node_search(self, allowed: np.ndarray, ns: int, ng: int,
                     weights: np.ndarray | None = None) -> np.ndarray:
        indptr, indices, w, _ = self.node_csr
        cr = self.h.node_centroid_rc
        hh = np.hypot(*(cr - cr[ng]).T) * self.cell_size_m * self.min_rate
        _, path = csr_astar(indptr, indices, w if weights is None else weights, allowed, hh,
                            np.array([ns]), np.array([ng]))
        return path

    def _coarse_search(self, allowed_regions: np.ndarray, cs: int, cg: int) -> np.ndarray:
        indptr, indices, w, _ = self.coarse_csr
        cr = self.h.coarse_centroid_rc
        hh = np.hypot(*(cr - cr[cg]).T) * self.cell_size_m * self.coarse_min_rate
        _, path = csr_astar(indptr, indices, w, allowed_regions, hh, np.array([cs]),
                            np.array([cg]))
        return path

    def _ring(self, regions: np.ndarray) -> np.ndarray:
        indptr, indices, _, _ = self.coarse_csr
        sel = np.zeros(self.h.n_coarse, dtype=bool)
        sel[regions] = True
        nb = [indices[indptr[r]:indptr[r + 1]] for r in np.flatnonzero(sel)]
        if nb:
            sel[np.concatenate(nb)] = True
        return np.flatnonzero(sel)

    def route(self, ns: int, ng: int, *, coarse: bool = True, widen_steps: int = 1
              ) -> AbstractRoute:
        """GSNode route from ``ns`` to ``ng`` (paper Alg. 2).

        Feasible nodes only (the endpoints always count): first inside the coarse route's
        regions, widened by ``widen_steps`` rings of neighbouring regions, then anywhere.  When
        the feasible nodes do not connect the endpoints (checked in O(degree) from the
        precomputed components), excluded nodes are used at a penalty; an empty route means
        the GSNode graph does not connect them at all (the pixel search then decides)."""
        h = self.h
        self.ensure_current()
        if ns == ng:
            return AbstractRoute(np.array([ns]), np.array([h.node_coarse[ns]]), 0)
        widenings = 0
        regions = np.zeros(0, dtype=np.int64)
        if self._reach(ns) & self._reach(ng):
            allowed = self.allowed.copy()
            allowed[[ns, ng]] = True
            cs, cg = int(h.node_coarse[ns]), int(h.node_coarse[ng])
            if coarse:
                region_ok = np.zeros(h.n_coarse, dtype=bool)
                region_ok[h.node_coarse[allowed]] = True
                regions = np.array([cs]) if cs == cg else self._coarse_search(region_ok, cs, cg)
                corridor = regions
                for _ in range(widen_steps + 1):
                    if corridor.size == 0:
                        break
                    in_corr = np.zeros(h.n_coarse, dtype=bool)
                    in_corr[corridor] = True
                    path = self._node_search(allowed & in_corr[h.node_coarse], ns, ng)
                    if path.size:
                        return AbstractRoute(path, regions, widenings)
                    corridor = self._ring(corridor)
                    widenings += 1
            path = self._node_search(allowed, ns, ng)
            if path.size:
                return AbstractRoute(path, regions, widenings)
        path = self._node_search(np.ones(h.n_nodes, dtype=bool), ns, ng, self.soft_weights)
        return AbstractRoute(path, regions, widenings + 1)

    def waypoints(self, nodes: np.ndarray, s_rc: tuple[int, int], g_rc: tuple[int, int]
                  ) -> np.ndarray:
        """Polyline (n, 2) of (row, col): start, a cell inside each inner route node, goal."""
        width = self.snap.grid.width
        inner = self.rep_cell[nodes[1:-1]] if len(nodes) > 2 else np.zeros(0, dtype=np.int64)
        pts = [np.array([s_rc])]
        if inner.size:
            pts.append(np.stack([inner // width, inner % width], axis=1))
        pts.append(np.array([g_rc]))
        return np.concatenate(pts).astype(np.int64)
