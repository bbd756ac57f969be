"""What an operator's :meth:`~hophy_store.updates.Operator.plan` returns: the change rows of
one update, before the updater writes them.

Each row is ``(id…, attribute, old, new)`` with float64 values, as in
:mod:`hophy_store.changes`: node attributes ``friction_factor``, ``weather`` (0 dry, 1 light,
2 medium), ``feasible``, ``blocked_cells``, ``agent:<name>`` (0/1), ``landcover``, ``label``,
``grade_bin``; the edge attribute ``feasible``; cell attributes ``blocked``, ``landcover``,
``label``.  The updater puts the rows in canonical order; every (id, attribute) may appear
at most once, and only rows whose value changes belong in a change set
(:func:`changed_nodes` and :func:`changed_cells` drop the others).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..changes import ChangeTable, cell_changes, node_changes

__all__ = ["ChangeRows", "changed_cells", "changed_nodes"]


@dataclass
class ChangeRows:
    """The rows an operator plans: node, directed-edge and cell change tables (any number of
    each, stacked by the updater), and ``agent_bits``: the ``agent_mask`` bit of every agent
    named by an ``agent:<name>`` node row (``ctx.agent_bit(name)``)."""

    nodes: list[ChangeTable] = field(default_factory=list)
    edges: list[ChangeTable] = field(default_factory=list)
    cells: list[ChangeTable] = field(default_factory=list)
    agent_bits: dict[str, int] = field(default_factory=dict)


def changed_nodes(ids: np.ndarray, attribute: str, old: np.ndarray, new: np.ndarray
                  ) -> ChangeTable:
    """Node change rows of ``attribute`` for the ``ids`` whose ``new`` value differs from
    ``old`` (the others are dropped)."""
    old = np.asarray(old, dtype=np.float64)
    new = np.asarray(new, dtype=np.float64)
    sel = old != new
    return node_changes(ids[sel], attribute, old[sel], new[sel])


def changed_cells(ids: np.ndarray, attribute: str, old: np.ndarray, new: np.ndarray
                  ) -> ChangeTable:
    """Cell change rows of ``attribute`` for the cell ``ids`` whose value changes."""
    old = np.asarray(old, dtype=np.float64)
    new = np.asarray(new, dtype=np.float64)
    sel = old != new
    return cell_changes(ids[sel], attribute, old[sel], new[sel])
