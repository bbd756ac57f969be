"""The update operators Ω = (τ, {e_i}, φ_V, φ_E): :class:`Rain`, :class:`Block`,
:class:`Clear`, :class:`SetAgentFeasibility`, :class:`Relabel`, :class:`Inverse`, and their
base :class:`Operator`.

τ is an operator's ``kind``; the support U(Ω) = ∩ e_i is what ``ctx.support`` selects;
φ_V / φ_E are computed in :meth:`Operator.plan` on the support rows, their cells and their
incident directed edges.  Every built-in operator that selects nodes accepts ``within``:
extra hyperedge keys (``"landcover=forest"``, ``"grade_bin=1"``, ``"agent=jackal"`` or any
``hyperedges.key``) intersected into its support.  ``Block`` only closes nodes, ``Clear``
only opens them; edge feasibility is always ``feasible[src] and feasible[dst]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Iterable

import numpy as np

from ..changes import AGENT_PREFIX, ChangeSet, ChangeTable, cell_changes
from ..errors import InputError
from ..terrain import CLASS_CODE, HOPHY_CLASSES, STEEP_LABEL
from ..weather import WEATHER_CODE, check_level, friction_factor
from .areas import Area, parse_area
from .context import UpdateContext
from .rows import ChangeRows, changed_cells, changed_nodes

__all__ = ["Operator", "Rain", "Block", "Clear", "SetAgentFeasibility", "Relabel", "Inverse"]


def _parse_nodes(nodes: Any) -> tuple[int, ...] | None:
    if nodes is None:
        return None
    arr = np.asarray(nodes)
    if arr.ndim != 1 or (arr.size and not np.issubdtype(arr.dtype, np.integer)):
        raise InputError(f"nodes must be a 1-D sequence of GSNode ids (integers), got {arr!r:.80}")
    if arr.size and arr.min() < 0:
        raise InputError(f"GSNode ids must be >= 0, got {int(arr.min())}")
    return tuple(int(v) for v in np.unique(arr))


def _parse_within(within: Iterable[str]) -> tuple[str, ...]:
    if isinstance(within, str):
        within = (within,)
    out = tuple(within)
    for key in out:
        if not isinstance(key, str) or "=" not in key:
            raise InputError(f"within keys look like 'landcover=forest', 'grade_bin=1' or "
                             f"'agent=jackal', got {key!r}")
    return out


class Operator:
    """Base of the update operators; subclass it to write your own.

    An operator says what it is and plans its rows; the :class:`~hophy_store.updates.Updater`
    does the rest in one transaction (canonical order, the state, the change rows and the
    changelog row, the mirror, the change set it returns):

    - ``operator`` (class attribute): its name in the changelog, e.g. ``"rain"``;
    - ``kind``: τ, one of ``"feasibility"``, ``"cost"``, ``"relabel"``
      (:meth:`Updater.apply_many` applies them in that order);
    - :meth:`params`: its parameters, JSON-able (stored with the change set);
    - :meth:`plan`: the change rows, from an :class:`~hophy_store.updates.UpdateContext`.

    The built-in operators are frozen dataclasses that check their parameters when made.
    """

    operator: ClassVar[str] = ""

    @property
    def kind(self) -> str:
        raise NotImplementedError

    def params(self) -> dict[str, Any]:
        raise NotImplementedError

    def plan(self, ctx: UpdateContext) -> ChangeRows:
        """The rows this operator changes, each with its current (old) and new value.

        Called inside the update's transaction; select the support with ``ctx.support``
        and read the rest from ``ctx.mirror``.  Only rows whose value changes belong in
        the result (:func:`~hophy_store.updates.changed_nodes`)."""
        raise NotImplementedError(f"{type(self).__name__} must implement plan(ctx)")


def _common_params(area: Area | None, within: tuple[str, ...]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if area is not None:
        out["area"] = area.to_params()
    if within:
        out["within"] = list(within)
    return out


@dataclass(frozen=True)
class Rain(Operator):
    """Rain of ``level`` ("light" | "medium") over ``area`` (None: the whole map).

    Support: the weather hyperedge of the GSNodes touching the area ∩ each land-cover class;
    each node's friction factor becomes ``1 - reduction[class][level]`` (``weather.py``).
    """

    level: str
    area: Any = None
    within: tuple[str, ...] = ()
    operator: ClassVar[str] = "rain"

    def __post_init__(self) -> None:
        check_level(self.level)
        object.__setattr__(self, "area", parse_area(self.area))
        object.__setattr__(self, "within", _parse_within(self.within))

    @property
    def kind(self) -> str:
        return "cost"

    def params(self) -> dict[str, Any]:
        return {"level": self.level, **_common_params(self.area, self.within)}

    def plan(self, ctx: UpdateContext) -> ChangeRows:
        filters = ctx.within_filters(self.within)
        if self.area is None:
            ctx.whole_map_hyperedge("weather")  # ∩ all nodes is the identity: not a filter
        else:
            filters.append(("hyperedge", ctx.area_hyperedge("weather", ctx.area_cells(self.area))))
        rows = ctx.support(("landcover", "friction_factor", "weather"), filters)
        code = WEATHER_CODE[self.level]
        ids = rows["node_id"]
        new_f = friction_factor(rows["landcover"], code)
        return ChangeRows(nodes=[
            changed_nodes(ids, "friction_factor", rows["friction_factor"], new_f),
            changed_nodes(ids, "weather", rows["weather"], np.full(ids.shape, code))])


@dataclass(frozen=True)
class Block(Operator):
    """Block the valid cells of ``area``; GSNodes with ≥ ``min_cells`` blocked cells and a
    blocked fraction ≥ ``min_fraction`` become infeasible, with their incident directed edges."""

    area: Any
    min_cells: int = 4
    min_fraction: float = 0.08
    operator: ClassVar[str] = "block"

    def __post_init__(self) -> None:
        if self.area is None:
            raise InputError("Block needs an area (a polygon or GeoJSON); to block a whole map "
                             "there is nothing left to plan on")
        object.__setattr__(self, "area", parse_area(self.area))
        _check_thresholds(self.min_cells, self.min_fraction)

    @property
    def kind(self) -> str:
        return "feasibility"

    def params(self) -> dict[str, Any]:
        return {"min_cells": int(self.min_cells), "min_fraction": float(self.min_fraction),
                **_common_params(self.area, ())}

    def plan(self, ctx: UpdateContext) -> ChangeRows:
        m = ctx.mirror
        cells = ctx.area_cells(self.area)
        he = ctx.area_hyperedge("blockage", cells)
        new_cells = cells[~m.cell_blocked[cells]]
        rows = ctx.support(("area_cells", "blocked_cells", "feasible"), [("hyperedge", he)])
        ids = rows["node_id"]
        add = _count_per_node(m.node_of_cell[new_cells], ids)
        count = rows["blocked_cells"] + add
        closed = _meets(count, rows["area_cells"], self.min_cells, self.min_fraction)
        feas = rows["feasible"] & ~closed
        return ChangeRows(nodes=[changed_nodes(ids, "blocked_cells", rows["blocked_cells"], count),
                                 changed_nodes(ids, "feasible", rows["feasible"], feas)],
                          edges=[ctx.edge_rows(ids, feas)],
                          cells=[cell_changes(new_cells, "blocked", np.zeros(new_cells.size),
                                              np.ones(new_cells.size))])


def _check_thresholds(min_cells: int, min_fraction: float) -> None:
    if isinstance(min_cells, bool) or not isinstance(min_cells, (int, np.integer)) or min_cells < 1:
        raise InputError(f"min_cells must be an integer >= 1, got {min_cells!r} (paper: 4)")
    if not isinstance(min_fraction, (int, float)) or not (0.0 < float(min_fraction) <= 1.0):
        raise InputError(f"min_fraction must be in (0, 1], got {min_fraction!r} (paper: 0.08)")


def _meets(count: np.ndarray, area: np.ndarray, min_cells: int, min_fraction: float) -> np.ndarray:
    return (count >= min_cells) & (count >= min_fraction * area)


def _count_per_node(node_of_cells: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """How many of ``node_of_cells`` (node ids, -1: none) fall on each node of ``ids``
    (sorted)."""
    out = np.zeros(ids.shape, dtype=np.int64)
    if node_of_cells.size and ids.size and node_of_cells.min() >= 0:
        counts = np.bincount(node_of_cells, minlength=int(ids.max()) + 1)
        return counts[ids].astype(np.int64)
    if node_of_cells.size:
        u, c = np.unique(node_of_cells, return_counts=True)
        pos = np.searchsorted(ids, u)
        ok = (pos < ids.size) & (ids[np.minimum(pos, ids.size - 1)] == u) if ids.size else pos < 0
        out[pos[ok]] = c[ok]
    return out


_CLEAR_WHAT = ("all", "rain", "block")


@dataclass(frozen=True)
class Clear(Operator):
    """Back to the dry (``what="rain"``), unblocked (``"block"``) or both (``"all"``) state in
    ``area`` (None: everywhere).  Nodes whose blocked cells drop below the thresholds (or to
    zero) become feasible again; a clear never closes a node."""

    what: str = "all"
    area: Any = None
    min_cells: int = 4
    min_fraction: float = 0.08
    operator: ClassVar[str] = "clear"

    def __post_init__(self) -> None:
        if self.what not in _CLEAR_WHAT:
            raise InputError(f"Clear(what={self.what!r}): choose one of {list(_CLEAR_WHAT)}")
        object.__setattr__(self, "area", parse_area(self.area))
        _check_thresholds(self.min_cells, self.min_fraction)

    @property
    def kind(self) -> str:
        # feasibility applies before cost: a clear of both is a feasibility change first
        return "cost" if self.what == "rain" else "feasibility"

    def params(self) -> dict[str, Any]:
        return {"what": self.what, "min_cells": int(self.min_cells),
                "min_fraction": float(self.min_fraction), **_common_params(self.area, ())}

    def plan(self, ctx: UpdateContext) -> ChangeRows:
        out = ChangeRows()
        touched = None if self.area is None else ctx.mirror.touched_nodes(ctx.area_cells(self.area))
        if self.what in ("all", "block"):
            self._clear_block(ctx, touched, out)
        if self.what in ("all", "rain"):
            filters: list[tuple] = [("wet", None)]
            if touched is not None:
                filters.append(("nodes", touched))
            rows = ctx.support(("friction_factor", "weather"), filters)
            ids = rows["node_id"]
            out.nodes += [changed_nodes(ids, "friction_factor", rows["friction_factor"],
                                        np.ones(ids.shape)),
                          changed_nodes(ids, "weather", rows["weather"], np.zeros(ids.shape))]
        return out

    def _clear_block(self, ctx: UpdateContext, touched: np.ndarray | None,
                     out: ChangeRows) -> None:
        m = ctx.mirror
        blocked = np.flatnonzero(m.cell_blocked)
        if self.area is not None:
            blocked = blocked[ctx.area_mask(self.area).reshape(-1)[blocked]]
        out.cells.append(cell_changes(blocked, "blocked", np.ones(blocked.size),
                                      np.zeros(blocked.size)))
        if touched is None:
            rows = ctx.support(("area_cells", "blocked_cells", "feasible"), [("dirty", None)])
        else:
            rows = ctx.support(("area_cells", "blocked_cells", "feasible"),
                               [("nodes", m.touched_nodes(blocked))])
        ids = rows["node_id"]
        count = rows["blocked_cells"] - _count_per_node(m.node_of_cell[blocked], ids)
        if touched is None:
            feas = np.ones(ids.shape, dtype=bool)
        else:
            feas = rows["feasible"] | ~_meets(count, rows["area_cells"], self.min_cells,
                                              self.min_fraction)
        out.nodes += [changed_nodes(ids, "blocked_cells", rows["blocked_cells"], count),
                      changed_nodes(ids, "feasible", rows["feasible"], feas)]
        out.edges.append(ctx.edge_rows(ids, feas, everywhere=touched is None))


@dataclass(frozen=True)
class SetAgentFeasibility(Operator):
    """Close (``feasible=False``) or reopen (``True``) GSNodes for one agent: the given
    ``nodes``, the nodes touching ``area``, or — with neither — every node in ``within``.

    The agent's bit in ``agent_mask`` and its agent hyperedge follow.  Every search for that
    agent then treats the cells of a closed node as impassable; other agents are unaffected.
    Reopening restores the as-built set and never goes past it: a node of a class the agent
    may not enter (water for a wheeled agent) stays out.  The change set's
    ``params["agent_cells"]`` counts the cells that became impassable or passable.
    """

    agent: str
    feasible: bool
    nodes: Any = None
    area: Any = None
    within: tuple[str, ...] = ()
    operator: ClassVar[str] = "agent"

    def __post_init__(self) -> None:
        if not isinstance(self.agent, str) or not self.agent:
            raise InputError(f"agent must be an agent name, got {self.agent!r}")
        if not isinstance(self.feasible, (bool, np.bool_)):
            raise InputError(f"feasible must be True or False, got {self.feasible!r}")
        _init_selection(self)
        if self.nodes is None and self.area is None and not self.within:
            raise InputError("SetAgentFeasibility needs nodes=…, area=… or within=(…) to say "
                             "where the agent's feasibility changes")

    @property
    def kind(self) -> str:
        return "feasibility"

    def params(self) -> dict[str, Any]:
        return {"agent": self.agent, "feasible": bool(self.feasible),
                **_selection_params(self)}

    def plan(self, ctx: UpdateContext) -> ChangeRows:
        bit = ctx.mirror.agent_bit(self.agent)
        spec = ctx.mirror.agent_spec(self.agent)
        rows = ctx.support(("agent_mask", "landcover"), ctx.selection_filters(self))
        ids = rows["node_id"]
        old = ((rows["agent_mask"] >> np.uint64(bit)) & np.uint64(1)).astype(np.float64)
        if self.feasible:  # reopen, never past the as-built set (a class the agent may enter)
            new = np.isin(rows["landcover"], spec.allowed_codes).astype(np.float64)
        else:
            new = np.zeros(ids.shape)
        return ChangeRows(nodes=[changed_nodes(ids, AGENT_PREFIX + self.agent, old, new)],
                     agent_bits={self.agent: bit})


@dataclass(frozen=True)
class Relabel(Operator):
    """Give the GSNodes in the selection (``nodes``, touching ``area``, ∩ ``within``) the land
    cover ``landcover`` (a class name or code).

    The node's label follows (``3(l-1) + b + 1``, 25 stays for > 35 % grade; the grade bin is
    the terrain's and does not change), so do all its valid cells' land cover and label in
    ``layers``, its land-cover hyperedge membership, its agents' feasibility bits (recomputed
    from the agent specs) and, under rain, its friction factor.
    """

    landcover: str | int
    nodes: Any = None
    area: Any = None
    within: tuple[str, ...] = ()
    operator: ClassVar[str] = "relabel"

    def __post_init__(self) -> None:
        code = self.landcover
        if isinstance(code, str):
            if code not in CLASS_CODE:
                raise InputError(f"land cover {code!r} is not a HOPHY class; use one of "
                                 f"{list(HOPHY_CLASSES)}")
            code = CLASS_CODE[code]
        if isinstance(code, bool) or not isinstance(code, (int, np.integer)) or not (
                1 <= int(code) <= len(HOPHY_CLASSES)):
            raise InputError(f"land cover code must be 1..{len(HOPHY_CLASSES)}, got {code!r}")
        object.__setattr__(self, "landcover", HOPHY_CLASSES[int(code) - 1])
        _init_selection(self)
        if self.nodes is None and self.area is None and not self.within:
            raise InputError("Relabel needs nodes=…, area=… or within=(…) to say what to relabel")

    @property
    def kind(self) -> str:
        return "relabel"

    def params(self) -> dict[str, Any]:
        return {"landcover": self.landcover, **_selection_params(self)}

    def plan(self, ctx: UpdateContext) -> ChangeRows:
        m = ctx.mirror
        code = CLASS_CODE[str(self.landcover)]
        rows = ctx.support(("landcover", "label", "grade_bin", "weather", "friction_factor",
                            "agent_mask"), ctx.selection_filters(self))
        ids = rows["node_id"]
        gb = rows["grade_bin"].astype(np.int64)
        new_label = _joint(code, gb)
        new_f = np.where(rows["weather"] > 0, friction_factor(code, rows["weather"]),
                         rows["friction_factor"])
        out = ChangeRows(nodes=[
            changed_nodes(ids, "landcover", rows["landcover"], np.full(ids.shape, code)),
            changed_nodes(ids, "label", rows["label"], new_label),
            changed_nodes(ids, "friction_factor", rows["friction_factor"], new_f)])
        for name, bit, spec in m.agents:
            # the new class decides, except that a node closed for the agent stays closed
            old = ((rows["agent_mask"] >> np.uint64(bit)) & np.uint64(1)).astype(np.float64)
            was_open_class = np.isin(rows["landcover"], spec.allowed_codes)
            closed = was_open_class & (old == 0)
            new = np.full(ids.shape, float(code in spec.allowed_codes))
            new[closed] = 0.0
            out.nodes.append(changed_nodes(ids, AGENT_PREFIX + name, old, new))
            out.agent_bits[name] = bit
        cells = m.cells_of(ids)
        cells = cells[m.cell_valid[cells]]
        out.cells += [
            changed_cells(cells, "landcover", m.cell_landcover[cells], np.full(cells.shape, code)),
            changed_cells(cells, "label", m.cell_label[cells],
                          _joint(code, m.cell_grade_bin[cells].astype(np.int64)))]
        return out


def _joint(code: int, gb: np.ndarray) -> np.ndarray:
    return np.where(gb == 3, STEEP_LABEL, 3 * (code - 1) + gb + 1).astype(np.float64)


def _init_selection(op: Any) -> None:
    object.__setattr__(op, "nodes", _parse_nodes(op.nodes))
    object.__setattr__(op, "area", parse_area(op.area))
    object.__setattr__(op, "within", _parse_within(op.within))


def _selection_params(op: Any) -> dict[str, Any]:
    out = _common_params(op.area, op.within)
    if op.nodes is not None:
        out["nodes"] = list(op.nodes)
    return out


@dataclass(frozen=True, eq=False)
class Inverse(Operator):
    """Undo a committed change set: every row goes back to its old value.

    The current store values must equal the change set's new values (apply inverses newest
    first), else ``InputError``.
    """

    change_set: ChangeSet
    operator: ClassVar[str] = "inverse"

    def __post_init__(self) -> None:
        if not isinstance(self.change_set, ChangeSet):
            raise InputError(f"Inverse needs a ChangeSet, got {type(self.change_set).__name__}")

    @property
    def kind(self) -> str:
        return self.change_set.kind

    def params(self) -> dict[str, Any]:
        return {"inverse_of": int(self.change_set.seq), "operator": self.change_set.operator}

    def plan(self, ctx: UpdateContext) -> ChangeRows:
        inv = self.change_set.inverse()
        bits = {k: int(v) for k, v in self.change_set.params.get("agent_bits", {}).items()}
        for name in {a[len(AGENT_PREFIX):] for a in inv.nodes.attribute
                     if a.startswith(AGENT_PREFIX)}:
            bits.setdefault(name, ctx.mirror.agent_bit(name))
        cur = ctx.current_node_values(inv.nodes, bits)
        _require_equal(cur, inv.nodes.old, inv.nodes, self.change_set.seq, "node")
        cur_e = ctx.mirror.edge_values(inv.edges)
        _require_equal(cur_e, inv.edges.old, inv.edges, self.change_set.seq, "edge")
        cur_c = ctx.mirror.cell_values(inv.cells)
        _require_equal(cur_c, inv.cells.old, inv.cells, self.change_set.seq, "cell")
        return ChangeRows(nodes=[inv.nodes], edges=[inv.edges], cells=[inv.cells],
                          agent_bits=bits)


def _require_equal(cur: np.ndarray, expect: np.ndarray, t: ChangeTable, seq: int, what: str) -> None:
    bad = np.flatnonzero(cur != expect)
    if bad.size:
        i = int(bad[0])
        ident = {k: int(v[i]) for k, v in t.ids.items()}
        raise InputError(f"cannot invert change set {seq}: {what} {ident} {t.attribute[i]} is "
                         f"{cur[i]:g}, not the change's new value {expect[i]:g}; invert later "
                         "change sets first (newest first)")
