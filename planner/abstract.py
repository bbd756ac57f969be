"""The abstract levels of the planner: GSNode graph and coarse bridge graph with cost-model
edge weights, the agent/context filter, and the route that shapes the raster corridor."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hophy_store.agentspec import AgentSpec
from hophy_store.snapshot import Snapshot

from .costs import CellInputs, CostModel
from .kernels.graph import csr_astar, node_representatives, sample_cells_per_node, to_csr

#: Cells sampled per GSNode to estimate its cost per metre.
SAMPLES_PER_NODE = 12
#: Weight multiplier on edges into nodes the filter excludes, when no feasible route exists.
SOFT_PENALTY = 10.0


@dataclass(frozen=True)
class AbstractRoute:
    nodes: np.ndarray  # GSNode ids, start node first
    regions: np.ndarray  # coarse ids of the coarse route (empty if not used)
    widenings: int


class AbstractGraph:
    """GSNode and coarse CSR graphs weighted by the cost model, filtered for one agent."""

    def __init__(self, snap: Snapshot, agent: AgentSpec, agent_bit: int | None,
                 model: CostModel, inputs: CellInputs) -> None:
        h = snap.hierarchy
        self.h = h
        self.snap = snap
        self.agent = agent
        self.agent_bit = agent_bit
        self.cell_size_m = snap.grid.cell_size_m
        width = snap.grid.width
        flat_nodes = h.node_of_cell.ravel()
        self._samples: np.ndarray | None = None
        self.rep_cell = node_representatives(flat_nodes, h.node_centroid_rc, width)
        self.rate = self._node_rates(model, inputs, flat_nodes)
        self._build_graphs()
        self.refresh()

    # -- weights -----------------------------------------------------------------------------
    def _node_rates(self, model: CostModel, inputs: CellInputs, flat_nodes: np.ndarray,
                    nodes: np.ndarray | None = None) -> np.ndarray:
        """Median directed cost per metre over sampled cells of each node (inf if none finite);
        for ``nodes`` only when given (the same seeded samples as the full estimate)."""
        h = self.h
        if self._samples is None:
            self._samples = sample_cells_per_node(flat_nodes, h.n_nodes, SAMPLES_PER_NODE, 12345)
        samples = self._samples if nodes is None else self._samples[nodes]
        n_out = samples.shape[0]
        flat = samples.ravel()
        ok = flat >= 0
        costs = np.full((8, flat.size), np.inf, dtype=np.float64)
        if ok.any():
            costs[:, ok] = model.cell_costs(inputs, self.agent, flat[ok])
        from hophy_store.grid import DIR_LEN

        per_m = costs / (DIR_LEN[:, None] * self.cell_size_m)
        per_m = per_m.reshape(8, n_out, SAMPLES_PER_NODE).transpose(1, 0, 2).reshape(n_out, -1)
        finite = np.isfinite(per_m)
        per_m[~finite] = np.nan
        rate = np.full(n_out, np.inf)
        some = finite.any(axis=1)  # all-NaN rows would warn: their rate stays inf
        if some.any():
            rate[some] = np.nanmedian(per_m[some], axis=1)
        lb_move, lb_m = model.lower_bound(self.agent)
        floor = lb_m + lb_move / (np.sqrt(2.0) * self.cell_size_m)
        rate = np.where(np.isfinite(rate), np.maximum(rate, floor), np.inf)
        return rate

    def filter(self) -> np.ndarray:
        """Nodes the abstract search may use: in the agent's hyperedge and feasible now."""
        st = self.snap.state
        ok = st.feasible.copy() & np.isfinite(self.rate)
        if self.agent_bit is not None:
            bit = np.uint64(1) << np.uint64(self.agent_bit)
            ok &= (st.agent_mask & bit) != 0
        return ok

    def update_rates(self, model: CostModel, inputs: CellInputs, nodes: np.ndarray) -> None:
        """Re-estimate the cost per metre of ``nodes`` after a context change and re-weight
        the graphs (the weights only guide the corridor; exactness never depends on them)."""
        if len(nodes) == 0:
            return
        fresh = self._node_rates(model, inputs, self.h.node_of_cell.ravel(), nodes=nodes)
        self.rate[nodes] = fresh
        self._build_graphs()

    def _build_graphs(self) -> None:
        h = self.h
        cr = h.node_centroid_rc
        d = np.hypot(*(cr[h.edge_src] - cr[h.edge_dst]).T) * self.cell_size_m
        d = np.maximum(d, self.cell_size_m)
        rate = np.where(np.isfinite(self.rate), self.rate, np.nan)
        fallback = np.nanmax(rate) if np.isfinite(rate).any() else 1.0
        rate = np.where(np.isfinite(rate), rate, fallback * 10)
        w = 0.5 * (rate[h.edge_src] + rate[h.edge_dst]) * d
        self.min_rate = float(np.nanmin(rate)) if rate.size else 1.0
        self.node_csr = to_csr(h.n_nodes, h.edge_src, h.edge_dst, w)
        # coarse: area-weighted mean rate per region, centroid distance
        area = h.node_area.astype(np.float64)
        csum = np.bincount(h.node_coarse, weights=area * rate, minlength=h.n_coarse)
        carea = np.bincount(h.node_coarse, weights=area, minlength=h.n_coarse)
        crate = csum / np.maximum(carea, 1.0)
        ccr = h.coarse_centroid_rc
        cd = np.hypot(*(ccr[h.coarse_edge_src] - ccr[h.coarse_edge_dst]).T) * self.cell_size_m
        cw = 0.5 * (crate[h.coarse_edge_src] + crate[h.coarse_edge_dst]) * np.maximum(
            cd, self.cell_size_m)
        self.coarse_csr = to_csr(h.n_coarse, h.coarse_edge_src, h.coarse_edge_dst, cw)
        self.coarse_min_rate = float(crate.min()) if crate.size else 1.0

    def refresh(self) -> None:
        """Recompute the filter after a context change (weights stay: they guide only)."""
        self.allowed = self.filter()
        self._components()

    def _components(self) -> None:
        """Connected components of the graph induced by the allowed nodes (-1: not allowed)."""
        from scipy.sparse import csr_matrix
        from scipy.sparse.csgraph import connected_components

        h = self.h
        keep = self.allowed[h.edge_src] & self.allowed[h.edge_dst]
        g = csr_matrix((np.ones(int(keep.sum()), dtype=np.int8),
                        (h.edge_src[keep], h.edge_dst[keep])), shape=(h.n_nodes, h.n_nodes))
        _, comp = connected_components(g, directed=False)
        self.component = np.where(self.allowed, comp, -1)
        # the soft graph: excluded nodes stay usable at a penalty, so a route always exists
        # where the GSNode graph connects the endpoints
        indptr, indices, w, order = self.node_csr
        penalty = np.where(self.allowed[indices], 1.0, SOFT_PENALTY)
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
