"""Typed hyperedges over GSNodes, computed from node attributes and agent specs.

A hyperedge is a set of GSNodes that share a context (a land-cover class, a grade bin, an
agent's feasible terrain, a weather cell, a blockage); it needs no spatial connectivity.
The store keeps them as ``hyperedges`` rows plus ``memberships(hyperedge_id, node_id)``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .agentspec import AgentSpec
from .hierarchy import Hierarchy
from .terrain import GRADE_BIN_EDGES_PCT, HOPHY_CLASSES

#: Lower edge of each grade bin in percent (bin 3 starts above 35 %).
GRADE_BIN_LOWER_PCT: tuple[float, ...] = (0.0,) + GRADE_BIN_EDGES_PCT
GRADE_BIN_NAMES: tuple[str, ...] = ("0-10%", "10-20%", "20-35%", ">35%")


@dataclass(frozen=True, eq=False)
class HyperedgeSet:
    """Hyperedges as parallel arrays plus a flat membership list."""

    ids: np.ndarray  # int32 (K,)
    types: list[str]
    keys: list[str]
    params: list[str]  # JSON
    member_hyperedge: np.ndarray  # int32 (M,)
    member_node: np.ndarray  # int32 (M,)


def agent_feasible_nodes(h: Hierarchy, agent: AgentSpec) -> np.ndarray:
    """Bool (N,): the as-built agent hyperedge, the nodes whose land-cover class the agent may
    enter.

    This is the agent's feasible set before any update: ``SetAgentFeasibility`` closes nodes
    of it and reopens them, never past it.  Grade is not part of it: the grade limit applies
    per move (a contour move on a steep slope may be feasible), in the cost model, which also
    forbids every move into a class the agent may not enter.
    """
    allowed = np.zeros(len(HOPHY_CLASSES) + 1, dtype=bool)
    allowed[list(agent.allowed_codes)] = True
    return allowed[h.node_landcover]


def steep_nodes(node_grade_bin: np.ndarray, agent: AgentSpec) -> np.ndarray:
    """Bool (N,): nodes whose grade bin starts at or above the agent's grade limit (every
    cell steeper than the limit; only moves across the slope can be feasible there)."""
    lower = np.asarray(GRADE_BIN_LOWER_PCT)[np.asarray(node_grade_bin, dtype=np.int64)]
    return lower >= agent.max_grade_pct


def agent_mask(h: Hierarchy, agents: Sequence[AgentSpec]) -> np.ndarray:
    """uint64 (N,) bitmask: bit i set when the node is feasible for ``agents[i]``."""
    if len(agents) > 64:
        raise ValueError(f"at most 64 agents per store, got {len(agents)}")
    mask = np.zeros(h.n_nodes, dtype=np.uint64)
    for bit, agent in enumerate(agents):
        mask[agent_feasible_nodes(h, agent)] |= np.uint64(1) << np.uint64(bit)
    return mask


def build_hyperedges(h: Hierarchy, agents: Sequence[AgentSpec]) -> HyperedgeSet:
    """Terrain hyperedges (one per land-cover class and grade bin present) and one per agent."""
    types: list[str] = []
    keys: list[str] = []
    params: list[str] = []
    members: list[np.ndarray] = []

    def add(type_: str, key: str, p: dict, nodes: np.ndarray) -> None:
        types.append(type_)
        keys.append(key)
        params.append(json.dumps(p, sort_keys=True))
        members.append(np.flatnonzero(nodes).astype(np.int32))

    for code, name in enumerate(HOPHY_CLASSES, start=1):
        sel = h.node_landcover == code
        if sel.any():
            add("terrain", f"landcover={name}", {"landcover": code, "name": name}, sel)
    for b, name in enumerate(GRADE_BIN_NAMES):
        sel = h.node_grade_bin == b
        if sel.any():
            add("terrain", f"grade_bin={b}", {"grade_bin": b, "range": name}, sel)
    for agent in agents:
        add("agent", f"agent={agent.name}", {"agent": agent.name,
            "max_grade_pct": agent.max_grade_pct,
            "allowed_classes": list(agent.allowed_classes)}, agent_feasible_nodes(h, agent))

    ids = np.arange(len(types), dtype=np.int32)
    sizes = np.array([len(m) for m in members], dtype=np.int64)
    return HyperedgeSet(
        ids=ids,
        types=types,
        keys=keys,
        params=params,
        member_hyperedge=np.repeat(ids, sizes).astype(np.int32),
        member_node=(np.concatenate(members) if members else np.zeros(0, np.int32)).astype(np.int32),
    )
