"""Every path-planning method by name, and how each answers a query.

The registry :data:`METHODS` is the one list of method names: the ``hophy query --method``
choices, the ``method`` field of agent-process queries, the benchmark harness and the
mission benchmark's baseline matrices all read it.

- ``hophy``: the hierarchical planner, ``Planner.query(method="hophy")`` (status EXACT);
- ``astar``: the full-grid pixel A* oracle, ``Planner.query(method="astar")`` (EXACT);
- ``clear``, ``prm``, ``rrtstar``, ``rrtconnect``: the baselines of :mod:`planner.baselines`,
  planners of their own over the same directed costs (status FEASIBLE: a path, not
  certified optimal).

A :class:`MethodRunner` answers queries for one planner with any of them, building each
baseline once (on first use, or :meth:`MethodRunner.prepare`) and keeping it; a baseline
re-prepares itself when the planner's context changed (a change set applied).  Two runners,
or two planners, share nothing.

>>> from planner.methods import MethodRunner, query_with        # doctest: +SKIP
>>> runner = MethodRunner(planner)                              # doctest: +SKIP
>>> runner.query("prm", (10, 12), (300, 280)).status            # doctest: +SKIP
<Status.FEASIBLE: 'FEASIBLE'>
>>> query_with(planner, "astar", (10, 12), (300, 280), heuristic="octile").status  # doctest: +SKIP
<Status.EXACT: 'EXACT'>
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Mapping

from hophy_store.errors import InputError

from .baselines import (BaselinePlanner, ClearPlanner, FreeCells, PRMPlanner,
                        RRTConnectPlanner, RRTStarPlanner)

if TYPE_CHECKING:
    from .path import Path
    from .planner import Planner


@dataclass(frozen=True)
class Method:
    """One registered method: its ``name`` (what callers pass), a display ``label``, a
    one-line ``description``, and how it answers: ``baseline`` is the
    :class:`~planner.baselines.BaselinePlanner` class that plans for it, or None when
    ``Planner.query(method=name)`` does (the certified methods)."""

    name: str
    label: str
    description: str
    baseline: type[BaselinePlanner] | None = None

    @property
    def certified(self) -> bool:
        """True when its paths are certified optimal (status EXACT), False for FEASIBLE."""
        return self.baseline is None

    @property
    def is_baseline(self) -> bool:
        return self.baseline is not None


def _registry(*methods: Method) -> Mapping[str, Method]:
    for m in methods:
        if m.baseline is not None and m.baseline.method != m.name:
            raise AssertionError(f"{m.baseline.__name__} plans as {m.baseline.method!r}, "
                                 f"registered as {m.name!r}")
    return MappingProxyType({m.name: m for m in methods})


#: name -> :class:`Method`, in display order (iterating gives the names).
METHODS: Mapping[str, Method] = _registry(
    Method("hophy", "HOPHY", "hierarchical planner, certified equal to full-grid pixel A*"),
    Method("astar", "A*", "full-grid pixel A* (the oracle)"),
    Method("clear", "CLEAR", "flat semantic-geometric region graph, straight segments",
           ClearPlanner),
    Method("prm", "PRM+A*", "probabilistic roadmap, then pixel A* in a corridor around it",
           PRMPlanner),
    Method("rrtstar", "RRT*", "RRT*, best of three seeded attempts", RRTStarPlanner),
    Method("rrtconnect", "RRT-Connect", "RRT-Connect, best of three seeded attempts",
           RRTConnectPlanner),
)
#: The names of the baselines (methods answered by a ``BaselinePlanner``).
BASELINES: tuple[str, ...] = tuple(n for n, m in METHODS.items() if m.is_baseline)


def get_method(name: str) -> Method:
    """The registered method called ``name``; ``InputError`` naming the choices otherwise."""
    m = METHODS.get(name) if isinstance(name, str) else None
    if m is None:
        raise InputError(f"unknown method {name!r}; choose one of {list(METHODS)}")
    return m


class MethodRunner:
    """Answers path queries for one ``planner`` with any registered method.

    Each baseline is constructed on first use and kept, so its prepared structure (CLEAR's
    region graph, PRM's roadmap) serves every later query; its free cells are computed once
    per context for all of them.  ``configs`` maps a baseline name to its config
    (``ClearConfig``, ``PRMConfig``, ``RRTConfig``; default: the method's own defaults).
    """

    def __init__(self, planner: "Planner", configs: Mapping[str, Any] | None = None) -> None:
        self.planner = planner
        self.configs = dict(configs or {})
        for name in self.configs:
            if not get_method(name).is_baseline:
                raise InputError(f"method {name!r} takes no config here (not a baseline)")
        self.free = FreeCells(planner)
        self._baselines: dict[str, BaselinePlanner] = {}

    def baseline(self, method: str) -> BaselinePlanner:
        """This runner's planner for baseline ``method`` (made on first call)."""
        m = get_method(method)
        if m.baseline is None:
            raise InputError(f"method {method!r} is not a baseline; choose one of "
                             f"{list(BASELINES)}")
        b = self._baselines.get(m.name)
        if b is None:
            b = m.baseline(self.planner, self.configs.get(m.name), free=self.free)
            self._baselines[m.name] = b
        return b

    def prepare(self, method: str) -> float:
        """Get ``method`` ready for queries on the planner's current context (a baseline
        builds or re-prepares its structure); returns the seconds spent (0 for hophy and
        astar, which are always ready)."""
        m = get_method(method)
        return 0.0 if m.baseline is None else self.baseline(m.name).prepare()

    def query(self, method: str, start: Any, goal: Any, *, crs: str = "cell",
              time_limit_s: float | None = None, heuristic: str = "auto", seed: int = 0
              ) -> "Path":
        """Plan from ``start`` to ``goal`` with ``method`` (points as for ``Planner.query``).

        ``time_limit_s`` and ``heuristic`` apply to hophy and astar (see ``Planner.query``);
        ``seed`` to the sampling baselines (deterministic for a seed).  Raises
        ``InputError`` for an unknown method or malformed input."""
        m = get_method(method)
        if m.baseline is None:
            return self.planner.query(start, goal, crs=crs, method=m.name,
                                      time_limit_s=time_limit_s, heuristic=heuristic)
        return self.baseline(m.name).query(start, goal, crs=crs, seed=seed)

    def clear(self, method: str | None = None) -> None:
        """Drop what the baseline ``method`` prepared (all of them, and the shared free
        cells, when ``method`` is None)."""
        if method is None:
            for b in self._baselines.values():
                b.clear()
            self.free.clear()
            return
        b = self._baselines.get(get_method(method).name)
        if b is not None:
            b.clear()

    def __repr__(self) -> str:
        return (f"<MethodRunner for {self.planner.agent.name!r}: baselines "
                f"{sorted(self._baselines)}>")


def query_with(planner: "Planner | MethodRunner", method: str, start: Any, goal: Any,
               **kw: Any) -> "Path":
    """Answer one query with ``method``; keyword arguments as for :meth:`MethodRunner.query`.

    ``planner`` is a ``Planner`` or a :class:`MethodRunner`.  Given a bare planner, a
    baseline is built for this one query; keep a ``MethodRunner`` to reuse it."""
    runner = planner if isinstance(planner, MethodRunner) else MethodRunner(planner)
    return runner.query(method, start, goal, **kw)


__all__ = ["Method", "METHODS", "BASELINES", "get_method", "MethodRunner", "query_with"]
