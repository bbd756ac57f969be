"""The interface every baseline planner implements (after OMPL's planners).

A baseline is built over one :class:`planner.Planner`, which provides the directed costs, the
grid, endpoint checks (:meth:`Planner.check_endpoint`) and path figures
(:meth:`Planner.path_figures`); the baseline holds its own state:

- :meth:`~BaselinePlanner.prepare` builds what the method needs before its queries (CLEAR's
  region graph, PRM's roadmap, the free cells RRTs sample) on the planner's current costs.
  When the planner's context has changed since (a change set applied: its cost stamp
  ``(planner.seq, planner.applied)`` moved), it re-prepares: CLEAR and PRM re-score the
  edges of the structure they built (seeds and samples stay), the RRTs re-read the free cells;
- :meth:`~BaselinePlanner.query` answers one query (preparing first when needed);
- :meth:`~BaselinePlanner.clear` drops what ``prepare`` built (the next one builds anew).

Found paths are status FEASIBLE (valid, scored on the planner's costs, not certified
optimal); NO_PATH says the method found none (a path may still exist).
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import TYPE_CHECKING, Any, ClassVar

from . import common as C

if TYPE_CHECKING:
    from ..path import Path
    from ..planner import Planner


class BaselinePlanner:
    """A baseline over ``planner``'s costs; ``config`` is the method's config dataclass
    (``None``: its defaults).  ``free`` shares a :class:`~.common.FreeCells` with other
    baselines of the same planner."""

    #: The method name its paths carry (``Path.method``); the registry in
    #: :mod:`planner.methods` lists every method under it.
    method: ClassVar[str] = ""
    #: The config dataclass and its default instance.
    config_type: ClassVar[type] = type(None)

    def __init__(self, planner: "Planner", config: Any = None, *,
                 free: C.FreeCells | None = None) -> None:
        if config is None:
            config = self.default_config()
        elif not isinstance(config, self.config_type):
            from hophy_store.errors import InputError

            raise InputError(f"{self.method} takes a {self.config_type.__name__}, got "
                             f"{type(config).__name__}")
        self.planner = planner
        self.config = config
        self._own_free = free is None
        self.free = C.FreeCells(planner) if free is None else free
        self._stamp: tuple[int, int] | None = None

    @classmethod
    def default_config(cls) -> Any:
        return cls.config_type()

    # -- the interface ---------------------------------------------------------------------------
    @property
    def prepared(self) -> bool:
        """True when ``prepare`` has built the structure (it may be stale, see ``current``)."""
        return self._stamp is not None

    @property
    def current(self) -> bool:
        """True when the structure is built for the planner's current context."""
        return self._stamp is not None and self._stamp == C.cost_stamp(self.planner)

    def prepare(self) -> float:
        """Build the structure on the planner's current costs, or re-prepare it after the
        planner's context changed; nothing when it is current.  Returns the seconds spent."""
        if self.current:
            return 0.0
        t0 = time.perf_counter()
        stamp = C.cost_stamp(self.planner)
        if self._stamp is None:
            self._build()
        else:
            self._refresh()
        self._stamp = stamp
        return time.perf_counter() - t0

    def clear(self) -> None:
        """Drop what ``prepare`` built; the next ``prepare`` or ``query`` builds it anew."""
        self._drop()
        if self._own_free:
            self.free.clear()
        self._stamp = None

    def query(self, start: Any, goal: Any, *, crs: str = "cell", seed: int = 0) -> "Path":
        """Plan from ``start`` to ``goal`` (``(row, col)`` cells for ``crs="cell"``; ``"map"``
        and ``"lonlat"`` as for ``Planner.query``).

        Returns a ``planner.Path``: FEASIBLE with the cell path and its figures (cost = the
        sum of the planner's directed move costs along it), NO_PATH when the method found
        none, INVALID_START / INVALID_GOAL for unusable endpoints.  Preparing first, when
        the structure is missing or stale, is reported as ``stats["prepare_ms"]`` and not
        counted in ``query_ms``.  Sampling methods are deterministic for a ``seed``.  Raises
        ``InputError`` for malformed endpoints.
        """
        prep_s = self.prepare()
        t0 = time.perf_counter()
        s, g, bad = C.check_endpoints(self.planner, start, goal, self.method, crs)
        if bad is not None:
            return replace(bad, query_ms=C.ms_since(t0))
        if s == g:
            path = C.path_from_cells(self.planner, [s], self.method, t0, {})
        else:
            path = self._plan(s, g, t0, seed)
        if prep_s:
            path.stats["prepare_ms"] = 1000.0 * prep_s
        return path

    # -- what each method implements --------------------------------------------------------------
    def _build(self) -> None:
        """Build the structure on the current costs."""
        raise NotImplementedError

    def _refresh(self) -> None:
        """Bring a built structure to the current costs (default: build it anew)."""
        self._drop()
        self._build()

    def _drop(self) -> None:
        """Release the structure."""

    def _plan(self, s: tuple[int, int], g: tuple[int, int], t0: float, seed: int) -> "Path":
        """Plan between two distinct usable cells; ``t0`` starts the query clock."""
        raise NotImplementedError

    def __repr__(self) -> str:
        state = "current" if self.current else ("stale" if self.prepared else "not prepared")
        return f"<{type(self).__name__} {self.method!r} for {self.planner.agent.name!r}: {state}>"
