"""HOPHY: hierarchical off-road path and mission planning over real terrain.

The small entry point: build a store from a shipped map, plan on it, change it::

    import hophy

    hophy.build("g.duckdb", map_name="gardiner")         # shipped agents + landmark tables
    planner = hophy.planner("g.duckdb", "jackal")         # the shipped cost model
    path = planner.query(hophy.Cell(row=30, col=20), hophy.Cell(row=340, col=380))
    change = hophy.update("g.duckdb", hophy.Rain("light"))  # one transaction, one change set
    planner.apply(change)                                  # invalidates only what it touches

Everything here is a thin layer over the three packages (``hophy_store`` → the store and its
updates, ``planner`` → the planners, ``agents`` → vehicles, cost model and missions); use them
directly for more control.  Names are imported on first use, so ``import hophy`` (and the
``hophy`` command line) stays quick.
"""

from __future__ import annotations

import importlib
import os
from typing import TYPE_CHECKING, Any, Sequence

if TYPE_CHECKING:
    from hophy_store.changes import ChangeSet
    from hophy_store.pipeline import BuildReport
    from hophy_store.updates import Operator
    from planner import Planner

__all__ = ["build", "planner", "update", "Build", "Cell", "Status", "Path", "Rain", "Block",
           "Clear", "SetAgentFeasibility", "Relabel", "Area", "InputError", "HophyError"]

#: Public name -> (module, attribute), imported on first use.
_LAZY: dict[str, tuple[str, str]] = {
    "Cell": ("planner.coords", "Cell"),
    "Status": ("planner.path", "Status"),
    "Path": ("planner.path", "Path"),
    "Rain": ("hophy_store.updates", "Rain"),
    "Block": ("hophy_store.updates", "Block"),
    "Clear": ("hophy_store.updates", "Clear"),
    "SetAgentFeasibility": ("hophy_store.updates", "SetAgentFeasibility"),
    "Relabel": ("hophy_store.updates", "Relabel"),
    "Area": ("hophy_store.updates", "Area"),
    "InputError": ("hophy_store.errors", "InputError"),
    "HophyError": ("hophy_store.errors", "HophyError"),
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        module, attr = _LAZY[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'hophy' has no attribute {name!r}")


class Build:
    """What :func:`build` made: the store's ``report`` (a ``hophy_store.BuildReport``) and
    the seconds each agent's landmark tables (``landmarks_s``), cost bank (``cost_bank_s``)
    and rain tables (``rain_landmarks_s``) took."""

    def __init__(self, report: "BuildReport", landmarks_s: dict[str, float],
                 cost_bank_s: dict[str, float] | None = None,
                 rain_landmarks_s: dict[str, float] | None = None) -> None:
        self.report = report
        self.landmarks_s = landmarks_s
        self.cost_bank_s = cost_bank_s or {}
        self.rain_landmarks_s = rain_landmarks_s or {}

    @property
    def store(self) -> os.PathLike:
        return self.report.store

    def to_dict(self) -> dict[str, Any]:
        return {**self.report.to_dict(), "landmarks": self.landmarks_s,
                "cost_bank": self.cost_bank_s, "rain_landmarks": self.rain_landmarks_s}

    def __repr__(self) -> str:
        return f"<hophy.Build {self.report.store} ({self.report.map_name})>"


def build(store: str | os.PathLike, map_name: str, *, landmarks: int | None = None,
          rain_tables: int | None = None, overwrite: bool = False,
          progress: bool = False) -> Build:
    """Build a query-ready store from the shipped map ``map_name``, as ``hophy build`` does:
    the hierarchy and the store with the shipped agents, then per agent on the shipped cost
    model its cost bank (pre-scored dry / light / medium costs) and ``landmarks`` landmark
    tables (default 32; 0 for none: queries then use the octile bound), and ``rain_tables``
    more on a light and on a medium rain over the whole map (``--rain-tables``; None: 16
    where they fit, :func:`planner.landmarks.default_rain_landmarks`; 0: none).
    ``hophy_store.build`` makes the store alone."""
    import hophy_store
    from agents.costmodel import MLPCostModel
    from planner.prepare import cost_bank_seconds, prepare_store
    from planner.search import DEFAULT_LANDMARKS

    report = hophy_store.build(store, map_name=map_name, overwrite=overwrite, progress=progress)
    n = DEFAULT_LANDMARKS if landmarks is None else landmarks
    prep = prepare_store(store, MLPCostModel(), None, landmarks=n, rain_tables=rain_tables,
                         progress=progress)
    return Build(report, prep["landmarks"], cost_bank_seconds(prep),
                 prep["rain_landmarks"]["s"])


def planner(store: Any, agent: str, cost_model: Any = None, **options: Any) -> "Planner":
    """A :class:`planner.Planner` for ``agent`` on ``store`` (a store path, an open ``Store``
    or a snapshot), with the shipped traversal-cost MLP unless ``cost_model`` is given.
    ``options`` go to ``Planner`` (``config=PlannerConfig(...)``, ``landmarks=...``).  The
    planner holds its own copy of the terrain: the store may be closed afterwards."""
    from planner import Planner

    if cost_model is None:
        from agents.costmodel import MLPCostModel

        cost_model = MLPCostModel()
    return Planner(os.fspath(store) if isinstance(store, os.PathLike) else store, cost_model,
                   agent, **options)


def update(store: str | os.PathLike, *operators: "Operator") -> "ChangeSet | list[ChangeSet]":
    """Apply update ``operators`` (``Rain``, ``Block``, ``Clear``, ``SetAgentFeasibility``,
    ``Relabel``, …) to the store file, each in one transaction, and return the committed
    change set (a list for several).  Pass it to ``Planner.apply``.  To change a store that a
    ``hophy serve`` process owns, send the request over the bus instead (``hophy update
    --connect``; ``hophy_store.service.apply_request``)."""
    from hophy_store.errors import InputError
    from hophy_store.store import open_store
    from hophy_store.updates import Updater

    if not operators:
        raise InputError("update needs at least one operator, e.g. hophy.update(path, "
                         "hophy.Rain('light'))")
    with open_store(store, write=True) as s:
        updater = Updater(s)
        changes: Sequence[ChangeSet] = [updater.apply(op) for op in operators]
    return changes[0] if len(changes) == 1 else list(changes)
