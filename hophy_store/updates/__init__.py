"""Contextual update operators Ω = (τ, {e_i}, φ_V, φ_E), applied to the store as change sets.

τ is the operator's ``kind`` (cost | feasibility | relabel); the support U(Ω) = ∩ e_i is
selected by SQL over ``memberships`` and the indexed single-valued columns (land cover, grade
bin, the agent bitmask); φ_V / φ_E are computed in memory on the support rows and their
incident directed edges (an in-memory CSR mirror of ``gsnode_edges``).  ``Updater.apply``
then writes, in one DuckDB transaction (``Store.write()``), the state, the ``changelog`` row
and the change rows: an outbox, all or nothing.

Operators: :class:`Rain`, :class:`Block`, :class:`Clear`, :class:`SetAgentFeasibility`,
:class:`Relabel`, :class:`Inverse`, or your own: subclass :class:`Operator` and implement
``plan(ctx)`` on an :class:`UpdateContext`, returning :class:`ChangeRows`
(``docs/updates.md``, "Writing your own operator").

Decisions: a no-op update still takes a seq (an empty change set), so the changelog records
every accepted operator and subscribers see contiguous numbers.  Weather and blockage
hyperedges are created once per area (keyed by a digest of its cells) and kept as history;
they are not state, so inverses do not remove them.  Edge feasibility is always
``feasible[src] and feasible[dst]``.  ``Block`` only closes nodes, ``Clear`` only opens them.
One ``Updater`` per store file is the only writer of context state (its mirror assumes so).

Modules: :mod:`.areas` (areas and their cells), :mod:`.operators` (the operators),
:mod:`.context` (what an operator plans with), :mod:`.rows` (what it returns),
:mod:`.mirror` (the updater's in-memory copy of the store), :mod:`.writer` (the SQL of one
update), :mod:`.updater` (the updater, reading change sets back).
"""

from __future__ import annotations

from .areas import LONLAT, Area
from .context import FILTER_KINDS, STATE_COLUMNS, UpdateContext
from .mirror import Mirror
from .operators import Block, Clear, Inverse, Operator, Rain, Relabel, SetAgentFeasibility
from .rows import ChangeRows, changed_cells, changed_nodes
from .updater import Updater, changes_since, define_hyperedge

__all__ = ["Area", "Operator", "Rain", "Block", "Clear", "SetAgentFeasibility", "Relabel",
           "Inverse", "Updater", "define_hyperedge", "changes_since", "UpdateContext",
           "ChangeRows", "changed_nodes", "changed_cells", "Mirror", "STATE_COLUMNS",
           "FILTER_KINDS", "LONLAT"]
