"""The in-memory HOPHY planner (paper Alg. 2) and the full-grid oracle.

The planner knows nothing of other methods: the baselines (``planner.baselines``) are planners
of their own built over a ``Planner``'s costs, and ``planner.methods`` maps every method name
to how it answers.

query: locate the endpoints' GSNodes and Coarse Regions -> hyperedge filter for the agent and
context -> coarse route on the bridge graph -> GSNode route inside that corridor of regions
(widened to neighbours if it fails) -> raster corridor around the GSNode route -> exact
directed pixel A* inside it, widened until the whole grid when the corridor holds no path.
"""

from __future__ import annotations

import hashlib
import logging
import mmap
import os
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from hophy_store.agentspec import AgentSpec
from hophy_store.arrays import drop_repeats
from hophy_store.changes import cell_runs, strictly_increasing
from hophy_store.errors import InputError, NotFoundError
from hophy_store.grid import Grid, step_dirs
from hophy_store.mapped import cached_share, read_in
from hophy_store.snapshot import Snapshot

if TYPE_CHECKING:
    from hophy_store.changes import ChangeSet

from .abstract import AbstractGraph
from .bidirectional import (ACTIVE_LANDMARKS, BidirectionalSearch, bidirectional_astar,
                            cell_major_layouts)
from .closures import closed_nodes, impassable_layer, rewrite_closed_cells
from .coords import parse_point
from .cuts import Cut, blockage_cut
from .costbank import LEVEL_FRICTION, LEVELS, CostBank, build_cost_bank, level_inputs
from .costcache import TILE, TiledCosts
from .kernels import warm_in_background
from .costs import CellInputs, CostModel
from .forked import FORK_AVAILABLE, ForkedLandmarks
from .friction import FrictionLayer
from .kernels.corridor import polyline_corridor
from .landmarks import DEFAULT_RAIN_LANDMARKS, build_stamp, page_in, page_out
from .path import Path, Status
from .search import (DEFAULT_LANDMARKS, Landmarks, astar, check_active_landmarks,
                     incoming_layout, yield_to_queries)

#: What ``Planner.query`` answers with: hophy, the hierarchical planner; astar, the full-grid
#: oracle.  Every method name (these and the baselines) is registered in ``planner.methods``.
_QUERY_METHODS = ("hophy", "astar")

_log = logging.getLogger(__name__)

#: Context landmarks :meth:`Planner.add_context_landmarks` computes when not told how many
#: (and ``PlannerConfig.context_landmarks``'s default where they fit): 8 settle every context of
#: the zion-fine benchmark to a median 0.9-1.4 times the warm dry one, where 4 leave
#: medium rain at about twice it.
DEFAULT_CONTEXT_LANDMARKS = 8

#: The most memory a default context set may take (4 bytes per cell per landmark): the 8
#: landmarks fit zion-fine's 8.6 M cells (275 MB), not zion-xl's 34 M (1.1 GB).
CONTEXT_SET_BUDGET_BYTES = 300 * 2**20
#: The most memory a full set of context tables may take for a planner to rebuild them
#: by default after its context landmarks (``PlannerConfig.refresh_landmarks`` None):
#: zion-fine's 32 landmarks take 1.02 GiB, zion-xl's 4.1 GiB.
CONTEXT_TABLES_BUDGET_BYTES = 5 * 2**28
#: As-built tables at least this large, switched to after a rain while the page cache does
#: not hold them whole, are faulted in before they are searched with
#: (`Planner._use_tables_paged`).
PAGE_IN_MIN_BYTES = 64 * 2**20


def default_context_landmarks(n_cells: int) -> int:
    """How many context landmarks a planner on ``n_cells`` cells computes when
    ``PlannerConfig.context_landmarks`` is None: ``DEFAULT_CONTEXT_LANDMARKS`` where they take
    at most ``CONTEXT_SET_BUDGET_BYTES``, else none.  Not fewer: 4 settle medium rain on
    zion-fine to about twice the warm median only, and on zion-xl a service and two agents
    computing 2 each held 16.3 GB after 100 queries, against 14.9 GB without, with light rain
    visible in both agents after 52 ms against 23 ms."""
    fits = 4 * DEFAULT_CONTEXT_LANDMARKS * max(1, int(n_cells)) <= CONTEXT_SET_BUDGET_BYTES
    return DEFAULT_CONTEXT_LANDMARKS if fits else 0


def _let_go(held: list[Landmarks]) -> None:
    """Drop the references in ``held`` (the caller's last ones to tables no longer searched
    with) in a short-lived thread, so that freeing them (1.1 GB of context tables on
    zion-fine: about 250 ms) is not part of the change being applied.  Tables in a shared
    mapping (:mod:`planner.forked`) leave this process's page tables a slice at a time
    first: a shared mapping keeps its contents for whoever still reads it, and unmapping
    1.1 GB at once held up other threads' page faults for 60 ms, slices for 12 ms.  It runs
    in the idle scheduling class: at normal priority it slowed the queries right after a
    clear on zion-fine from a median of 13-15 ms to 22-25 ms."""

    def run() -> None:
        yield_to_queries()  # idle time only: the queries after the change keep the cores
        for mm in {id(m): m for lm in held for m in _shared_maps(lm)}.values():
            step = 32 * 2**20
            for off in range(0, len(mm), step):
                try:
                    mm.madvise(mmap.MADV_DONTNEED, off, min(step, len(mm) - off))
                except (OSError, ValueError, AttributeError):
                    break
        held.clear()

    threading.Thread(target=run, name="hophy-let-go", daemon=True).start()


def _shared_maps(lm: Landmarks) -> list[mmap.mmap]:
    """The mmap objects the tables' arrays are views of (none for arrays of their own)."""
    out = []
    for arr in (lm.fwd_cells, lm.rev_cells):
        b = arr
        while b is not None and not isinstance(b, mmap.mmap):
            b = b.base if isinstance(b, np.ndarray) else getattr(b, "obj", None)
        if b is not None:
            out.append(b)
    return out


#: Context landmarks and context tables of at least this many landmarks are computed, and
#: put in use, in two parts, each searched with as soon as it is done.  On zion-fine's
#: medium rain, 12 of the 24 tables beside the 8 context landmarks bring the p95 of 21
#: pairs from 244 ms (with the as-built tables) to 93 ms, all 24 to 72 ms; after its
#: blockage wall, 4 of the 8 context landmarks bring it from 544 to 201 ms, all 8 to 172.
CONTEXT_SPLIT = 8


def context_table_parts(cells: np.ndarray,
                        shape: tuple[int, int] | None = None) -> list[np.ndarray]:
    """The landmark cells of context tables by the part they are computed in: halves of
    alternate cells, or one part.  With the grid's ``shape``, alternate in the order of the
    cells' bearing from the grid's centre, so that each half goes around the map (the
    as-built border ring lists its points side by side: taken in that order, one half
    would hold the top and right sides, the other the bottom and left)."""
    cells = np.asarray(cells, dtype=np.int64)
    if cells.size < CONTEXT_SPLIT:
        return [cells]
    if shape is not None:
        h, w = shape
        rr, cc = np.divmod(cells, w)
        cells = cells[np.argsort(np.arctan2(rr - (h - 1) / 2, cc - (w - 1) / 2), kind="stable")]
    return [cells[0::2], cells[1::2]]


def context_set_counts(n: int) -> list[int]:
    """How many context landmarks are in use after each part: half, then all (border
    placement puts the same first ones whatever the count), or all at once."""
    return [n // 2, n] if n >= CONTEXT_SPLIT else [n]


def default_context_tables(n_cells: int, n_landmarks: int) -> bool:
    """Whether a planner on ``n_cells`` cells with ``n_landmarks`` as-built landmarks rebuilds
    every table on a context's costs by default (``PlannerConfig.refresh_landmarks`` None):
    where they take at most ``CONTEXT_TABLES_BUDGET_BYTES``.  They replace the as-built
    tables while in use (those are paged out), so the process holds about as much as before."""
    return 4 * int(n_landmarks) * max(1, int(n_cells)) <= CONTEXT_TABLES_BUDGET_BYTES


@dataclass(frozen=True)
class PlannerConfig:
    """Planner knobs; defaults follow the paper where it gives one."""

    corridor_radius: int = 192  # cells around the GSNode route
    widen_factor: float = 2.0  # corridor radius growth per retry
    coarse_routing: bool = True  # route over Coarse Regions before the GSNode search
    radius_per_extent: float = 0.6  # corridor radius at least this fraction of the trip extent
    max_widenings: int = 0  # corridor retries before the whole grid
    region_widen_steps: int = 1  # neighbour rings added to the region corridor on failure
    landmarks: int = DEFAULT_LANDMARKS  # ALT landmarks, half border, half interior (0: none)
    time_limit_s: float | None = None  # per query; TIMEOUT status when exceeded
    # rebuild every table on a context's own costs after a change that raises costs, so that
    # long queries get bounds as tight as on a dry map.  None (default): once its context
    # landmarks are in, in a forked child like them (`context_in_child`), where the tables
    # take at most CONTEXT_TABLES_BUDGET_BYTES (zion-fine: yes; zion-xl: no); in use for
    # that context and while later changes only raise costs, not kept after it.  True: at
    # once, in a thread, from a copy of the costs, instead of context landmarks, and kept
    # per context (`context_tables`).  False: never.
    refresh_landmarks: bool | None = None
    # after a change that raises costs, this many landmarks are computed on the new costs in
    # the background and searched with beside the as-built tables, so a blockage's detours
    # and rain's dearer moves are bounded too: on zion-fine 8 settle each context in 6-11 s,
    # for 4 bytes per cell per landmark kept (None: `default_context_landmarks`, 8 where
    # they take at most CONTEXT_SET_BUDGET_BYTES, else none; 0: none; context tables follow
    # them by default, see `refresh_landmarks`)
    context_landmarks: int | None = None
    # compute them in a forked child process (Linux), which reads a snapshot of the costs
    # and leaves only the tables behind in this process; False (or no fork): in a thread
    # here, whose reads of the cost bank's pages stay resident in this process
    context_in_child: bool = True
    # seconds a context must last, no change applied, before its context landmarks start:
    # changes in quick succession (a blockage and its undo) start none, and the first
    # queries after a change have the cores to themselves
    context_delay_s: float = 1.0
    grid_search_fraction: float = 0.5  # corridor bbox share of the grid above which to search it all
    # the same with landmark tables: ALT focuses the search as tightly as a certified corridor
    # (equal expansions on every benchmark pair), so once the tiles are scored the mask only costs
    grid_search_fraction_alt: float = 0.0
    context_tables: int = 2  # refreshed landmark table sets kept per context (LRU; 0: none)
    restore_tiles: int = 64  # at most this many dropped cost tiles are restored eagerly
    # whole-grid queries with landmark tables search from both ends at once, the backward
    # side on a second thread (exact; about 34 bytes per cell more memory; only when the
    # process may use two cores or more)
    bidirectional: bool = True
    # landmarks that bound the cells of one search: those that bound its start-goal distance
    # best (exact with any number; all of them: at least `landmarks`)
    active_landmarks: int = ACTIVE_LANDMARKS
    # start from, and copy tiles out of, the pre-scored costs beside the store when they were
    # made for this cost model and agent (planner.costbank; `hophy build` writes them)
    cost_bank: bool = True
    # whole-grid searches with as-built tables also bound cells through the row or column
    # the blocked cells block most (planner.cuts), so a detour around a blockage is
    # bounded from the change on
    cuts: bool = True

    def __post_init__(self) -> None:
        if self.corridor_radius < 1:
            raise InputError(f"corridor_radius must be >= 1 cell, got {self.corridor_radius}")
        if self.widen_factor <= 1.0:
            raise InputError(f"widen_factor must be > 1, got {self.widen_factor}")
        if self.landmarks < 0:
            raise InputError(f"landmarks must be >= 0, got {self.landmarks}")
        check_active_landmarks(self.active_landmarks)
        if self.restore_tiles < 0:
            raise InputError(f"restore_tiles must be >= 0, got {self.restore_tiles}")
        if self.context_tables < 0:
            raise InputError(f"context_tables must be >= 0, got {self.context_tables}")
        if not self.context_delay_s >= 0.0:
            raise InputError(f"context_delay_s must be >= 0 seconds, got {self.context_delay_s}")
        if self.context_landmarks is not None and self.context_landmarks < 0:
            raise InputError(f"context_landmarks must be >= 0 (or None: by the grid's size), "
                             f"got {self.context_landmarks}")
        if not 0.0 < self.grid_search_fraction:
            raise InputError(f"grid_search_fraction must be > 0 (above 1: never), "
                             f"got {self.grid_search_fraction}")
        if not 0.0 <= self.grid_search_fraction_alt:
            raise InputError(f"grid_search_fraction_alt must be >= 0 (above 1: never), "
                             f"got {self.grid_search_fraction_alt}")
        if self.time_limit_s is not None and self.time_limit_s <= 0:
            raise InputError(f"time_limit_s must be positive, got {self.time_limit_s}")


def cell_inputs(snap: Snapshot, agent: str | AgentSpec | None = None) -> CellInputs:
    """Per-cell cost-model inputs for the snapshot's context state, for ``agent`` (a name in
    the snapshot or a spec): its ``blocked`` layer holds the blocked cells and the cells of
    the GSNodes closed for that agent (see :mod:`planner.closures`).  Without an agent, only
    the blocked cells."""
    t = snap.terrain
    node = snap.hierarchy.node_of_cell
    ff = snap.state.friction_factor.astype(np.float32)
    friction = np.ones(t.grid.shape, dtype=np.float32)
    ok = node >= 0
    friction[ok] = ff[node[ok]]
    closed = np.zeros(snap.hierarchy.n_nodes, dtype=bool)
    if agent is not None:
        spec, bit = _agent_of(snap, agent)
        closed = closed_nodes(snap, spec, bit)
    return CellInputs(grid=t.grid, elevation_m=t.elevation_m, landcover=t.landcover,
                      roughness=t.roughness, valid=t.valid, friction=friction,
                      blocked=impassable_layer(snap, closed))


def _agent_of(snap: Snapshot, agent: str | AgentSpec) -> tuple[AgentSpec, int | None]:
    """(spec, agent_mask bit or None when the snapshot does not know the agent)."""
    if isinstance(agent, AgentSpec):
        names = [a.name for a in snap.agents]
        return agent, (snap.agent_bit(agent.name) if agent.name in names else None)
    return snap.agent(agent), snap.agent_bit(agent)


class Planner:
    """Answers path queries for one agent on one map.

    ``source`` is a ``Snapshot``, an open ``Store`` or a store path.  ``cost_model`` implements
    ``planner.costs.CostModel``.  ``agent`` is a name in the map's ``agents`` table or a spec.
    ``landmarks``, ``cost_bank`` and ``rain_landmarks`` ("auto": found beside the store file)
    are the prepared structures; ``rain_landmarks`` may also be a function returning the
    rain tables found now, by level, which the planner calls at its start and again at a
    whole-map rain while a level is missing (tables written after it started).
    """

    def __init__(self, source: Any, cost_model: CostModel, agent: str | AgentSpec,
                 config: PlannerConfig | None = None, *,
                 landmarks: Landmarks | str | None = "auto",
                 cost_bank: CostBank | str | None = "auto",
                 rain_landmarks: dict[str, Landmarks] | Callable[[], dict[str, Landmarks]]
                 | str | None = "auto") -> None:
        self.config = config or PlannerConfig()
        warm_in_background()  # numba's set-up overlaps reading the store
        self.snapshot, self.store_path, self._built_at, self._relabelled = _as_snapshot(source)
        self.model = cost_model
        snap = self.snapshot
        self.agent, self.agent_bit = _agent_of(snap, agent)
        self.grid: Grid = snap.grid
        self._inputs = cell_inputs(snap, self.agent)
        h = snap.hierarchy
        self._friction = FrictionLayer(self._inputs.friction, h.node_of_cell, h.node_bbox)
        self._landcover_as_scored: bool | None = None  # against the bank's; None: not known
        self._closed = closed_nodes(snap, self.agent, self.agent_bit)  # GSNodes closed for it
        from_store = isinstance(landmarks, str)
        if from_store:
            if landmarks != "auto":
                raise InputError(f"landmarks must be 'auto', None or a Landmarks object, "
                                 f"got {landmarks!r}")
            landmarks = self._load_landmarks() if self.config.landmarks else None
        # as-built tables on a whole-map rain, by level (``hophy prepare --rain-tables``),
        # and where to look again for levels written later (see `_pick_up_rain_tables`)
        self._rain_tables: dict[str, Landmarks] = {}
        self._rain_loader: Callable[[], dict[str, Landmarks]] | None = None
        if landmarks is not None and rain_landmarks is not None:
            if isinstance(rain_landmarks, str):
                if rain_landmarks != "auto":
                    raise InputError(f"rain_landmarks must be 'auto', None, a dict of "
                                     f"Landmarks by level or a function returning one, got "
                                     f"{rain_landmarks!r}")
                if from_store:  # the dry tables came from the store: so may these
                    from .landmarks import rain_tables_loader

                    self._rain_loader = rain_tables_loader(self.store_path, self.agent.name,
                                                           self._stamp())
            elif callable(rain_landmarks):
                self._rain_loader = rain_landmarks
            else:
                self._rain_tables = self._checked_rain_tables(rain_landmarks, landmarks)
            if self._rain_loader is not None:
                self._rain_tables = self._checked_rain_tables(self._rain_loader(), landmarks)
        self._bidir: BidirectionalSearch | None = None
        if landmarks is not None and self.config.bidirectional and _usable_cores() >= 2:
            # whole-grid queries will run: its workspace is written meanwhile, on its thread
            self._bidir = BidirectionalSearch(self.grid.n_cells, self.config.active_landmarks)
        if isinstance(cost_bank, str):
            if cost_bank != "auto":
                raise InputError(f"cost_bank must be 'auto', None or a CostBank, got {cost_bank!r}")
            cost_bank = (CostBank.open(self.store_path, self.agent.name, self._stamp(),
                                       self.grid.shape, TILE) if self.config.cost_bank else None)
        self.costs = TiledCosts(self._inputs, cost_model, self.agent, bank=cost_bank,
                                sync_inputs=self._friction.sync,
                                surface_level=self._whole_map_level)
        self.lower_bound = tuple(float(x) for x in cost_model.lower_bound(self.agent))
        self._abstract: AbstractGraph | None = None  # built on first use (see `abstract`)
        self.landmarks = landmarks
        self._base_landmarks = landmarks  # as-built tables: admissible in every context
        if self._rain_tables:
            self._use_tables(self._as_built_tables())  # a store in rain starts with its level
        self._lowered = 0  # count of applied changes that may have lowered some cost
        self._refresh_thread: threading.Thread | None = None
        self._refresh_copied = threading.Event()  # set once a refresh has its copy of the costs
        self._refresh_copied.set()
        self._lm_lock = threading.Lock()  # installs of refreshed tables vs. cost decreases
        # context digest -> tables refreshed on exactly that context's costs (LRU)
        self._context_tables: OrderedDict[bytes, Landmarks] = OrderedDict()
        # a few landmarks on the current context's costs, searched with beside the tables in
        # use (None: none); kept per context like refreshed tables
        self._context_set: Landmarks | None = None
        self._context_sets: OrderedDict[bytes, Landmarks] = OrderedDict()
        # a change raised costs: the next whole-grid search starts the context landmarks
        # (once its layouts are current, so applying the change scores and fills nothing)
        self._context_pending = False
        self._pending_landmarks = 0  # how many context landmarks the pending work computes
        self._changes_begun = self._changes_done = 0  # applies started and finished
        self._context_cancel = threading.Event()  # set: a context child is killed
        self._context_changed = threading.Event()  # set: a change began since the last start
        self._context_error = ""
        self._context_child: ForkedLandmarks | None = None  # the last child started
        self._context_held: list[np.ndarray] = []  # the costs the next child would fork on
        # context landmarks and tables put in use since the last change began, in order
        self._stages: list[tuple[str, int, float]] = []
        self._changed_at = time.perf_counter()
        self._mask = np.zeros(self.grid.n_cells, dtype=bool)
        self._mask_bbox = None
        self._cut = blockage_cut(snap.blocked_cell_ids, self.grid.shape)
        self.applied = 0
        self._use_landmarks = True
        self.queries = 0

    # -- cost inputs ---------------------------------------------------------------------------
    @property
    def inputs(self) -> CellInputs:
        """The per-cell cost-model inputs of the current context (the friction layer written
        first if a change left it behind: :mod:`planner.friction`)."""
        self._friction.sync()
        return self._inputs

    def _whole_map_level(self) -> str | None:
        """The bank level whose surface every cell has now, decided from the GSNodes' friction
        factors (a cell's friction is its node's) and the land cover the bank scored: what
        ``TiledCosts.whole_map_level`` reads from the cells, without the friction layer."""
        bank = self.costs.bank
        if bank is None:
            return None
        if self._landcover_as_scored is None:
            self._landcover_as_scored = bool(np.array_equal(self._inputs.landcover,
                                                            bank.surface[0]))
        if not self._landcover_as_scored:
            return None
        live, level_f = self._node_friction_by_level()
        for i, level in enumerate(LEVELS):
            if bool((live == level_f[i]).all()):
                return level
        return None

    # -- landmarks -----------------------------------------------------------------------------
    @property
    def abstract(self) -> AbstractGraph:
        """The GSNode and coarse graphs the corridor search routes over, built on first use:
        a whole-grid query (landmark tables in use) never needs them."""
        if self._abstract is None:
            self._abstract = AbstractGraph(self.snapshot, self.agent, self.agent_bit,
                                           self.model, self.inputs,
                                           sync_inputs=self._friction.sync)
        return self._abstract

    def _stamp(self) -> dict[str, object]:
        return build_stamp(self.snapshot.map_name, self._built_at, self.grid.shape,
                           self.model.fingerprint(self.agent))

    def _load_landmarks(self) -> Landmarks | None:
        if self.store_path is None or self._relabelled:
            return None  # tables from as-built costs may overestimate after a relabel
        from .landmarks import load_landmarks

        return load_landmarks(self.store_path, self.agent.name, self._stamp())

    def _checked_rain_tables(self, given: dict[str, Landmarks], dry: Landmarks
                             ) -> dict[str, Landmarks]:
        if self._relabelled:
            return {}
        out = {}
        for level, lm in dict(given).items():
            if level not in LEVELS[1:]:
                raise InputError(f"rain_landmarks are keyed by {list(LEVELS[1:])}, got "
                                 f"{level!r}")
            if not isinstance(lm, Landmarks) or lm.shape != dry.shape:
                raise InputError(f"rain_landmarks[{level!r}] must be Landmarks for a "
                                 f"{dry.shape} grid")
            out[level] = lm
        return out

    @property
    def landmark_level(self) -> str | None:
        """Which landmark tables bound the whole-grid searches now: ``"dry"``, ``"light"`` or
        ``"medium"`` (as-built tables of that weather over the whole map), ``"context"``
        (tables refreshed on a context's own costs), or None (octile bounds only)."""
        return self._level_of(self.landmarks)

    def _level_of(self, lm: Landmarks | None) -> str | None:
        """:attr:`landmark_level` of the tables ``lm``."""
        if lm is None:
            return None
        if lm is self._base_landmarks:
            return "dry"
        for level, tables in self._rain_tables.items():
            if lm is tables:
                return level
        return "context"

    def wettest_bounded_level(self) -> str:
        """The wettest weather level whose whole-map as-built costs no move of the current
        context undercuts: every GSNode's friction is at most that level's for its land
        cover (rain only lowers friction, and a move's cost only rises as friction falls;
        blockages and closures only raise costs).  Tables built on that level's costs are
        then admissible lower bounds here."""
        live, level_f = self._node_friction_by_level()
        for i in range(len(LEVELS) - 1, 0, -1):
            if bool((live <= level_f[i]).all()):
                return LEVELS[i]
        return LEVELS[0]

    def _node_friction_by_level(self) -> tuple[np.ndarray, np.ndarray]:
        """Each GSNode's current friction factor, as the cost inputs hold it (float32), and
        ``(levels, nodes)``: the factor each whole-map weather level gives it."""
        live = self.snapshot.state.friction_factor.astype(np.float32)
        return live, LEVEL_FRICTION[:, self.snapshot.hierarchy.node_landcover]

    def _exact_as_built(self) -> Landmarks | None:
        """The as-built tables that bound the context when they were computed on exactly the
        current costs (their level's weather on every GSNode, nothing blocked or closed),
        else None; None too while context tables are in use.  They may still be being paged
        in (:meth:`_use_tables_paged`)."""
        if not self._is_as_built(self.landmarks):
            return None
        lm = self._as_built_tables()
        level = self._level_of(lm)
        if level not in LEVELS:
            return None
        live, level_f = self._node_friction_by_level()
        if not (live == level_f[LEVELS.index(level)]).all() or self._inputs.blocked.any():
            return None
        return lm

    def _tables_exact(self) -> bool:
        """True when the as-built tables in use were computed on exactly the current costs
        and are as many as the dry ones: a refresh or the context tables would compute them
        again.  Rain tables of fewer landmarks are exact but not all the context tables
        would be: those still follow, and take their columns as they are."""
        lm = self._exact_as_built()
        base = self._base_landmarks
        return lm is not None and (base is None or lm.n_landmarks >= base.n_landmarks)

    def _pick_up_rain_tables(self) -> None:
        """Load the rain tables written since this planner started (``hophy build`` writes
        them once the store is query-ready) when the context is a whole-map rain that a level
        not yet loaded could bound: the loader's few file checks."""
        if (self._rain_loader is None or self._relabelled or self._base_landmarks is None
                or len(self._rain_tables) == len(LEVELS) - 1
                or self.wettest_bounded_level() == LEVELS[0]):
            return
        found = self._checked_rain_tables(self._rain_loader(), self._base_landmarks)
        with self._lm_lock:
            for level, lm in found.items():
                self._rain_tables.setdefault(level, lm)

    def _as_built_tables(self) -> Landmarks | None:
        """The as-built tables that bound the current context most tightly: the rain tables
        of :meth:`wettest_bounded_level` when kept (else of a drier level), else the dry
        ones."""
        if not self._rain_tables:
            return self._base_landmarks
        i = LEVELS.index(self.wettest_bounded_level())
        for level in LEVELS[i:0:-1]:
            if level in self._rain_tables:
                return self._rain_tables[level]
        return self._base_landmarks

    def _is_as_built(self, lm: Landmarks | None) -> bool:
        return lm is self._base_landmarks or any(lm is t for t in self._rain_tables.values())

    def _use_tables(self, lm: Landmarks | None) -> None:
        """Search with ``lm`` from now on; memory-mapped as-built tables left are paged out of
        this process (they stay in the page cache), the new ones read ahead."""
        old = self.landmarks
        if lm is old:
            return
        if lm is not None:
            page_in(lm)
        self.landmarks = lm
        if old is not None and self._is_as_built(old):
            page_out(old)
        elif old is not None:
            held = [old]
            del old  # the thread's reference is the last of this process's
            _let_go(held)

    def _use_tables_paged(self, lm: Landmarks | None) -> None:
        """:meth:`_use_tables` for as-built tables that bound the context at least as
        tightly as those in use, which stay admissible (costs only rose).  Tables of at
        least ``PAGE_IN_MIN_BYTES`` memory-mapped from files the page cache does not hold
        whole are first read into it by a thread (:func:`hophy_store.mapped.read_in`) and
        searched with once in, unless a change began meanwhile: searched with at once, their
        first queries after a rain would each wait for the disk."""
        if lm is None or lm is self.landmarks:
            return
        tabs = (lm.fwd_cells, lm.rev_cells)
        if sum(t.nbytes for t in tabs) < PAGE_IN_MIN_BYTES or \
                min(cached_share(t) for t in tabs) >= 0.99:
            with self._lm_lock:
                self._use_tables(lm)
            return
        begun = self._changes_begun

        def run() -> None:
            for t in tabs:
                read_in(t)
            with self._lm_lock:
                if self._changes_begun == begun and self._is_as_built(self.landmarks):
                    self._use_tables(lm)

        threading.Thread(target=run, name="tables-page-in", daemon=True).start()

    def build_landmarks(self, n: int | None = None, *, progress: bool = False,
                        save: bool = False) -> Landmarks:
        """Compute ALT landmark tables on the as-built (dry, unblocked) costs of the whole grid.

        Rain and blockage only raise costs, so the tables stay admissible in every context
        this planner can reach except after a relabel (which drops them).  ``save`` writes them
        beside the store for later planners."""
        if self._relabelled:
            raise InputError("this store has committed relabels: landmark tables from its "
                             "as-built costs could overestimate; rebuild the store to use them")
        dry = self._dry_inputs()
        count = n or self.config.landmarks or DEFAULT_LANDMARKS
        if dry is self.inputs:  # the live costs are already the layout a search reads
            out_cm = self.costs.search_costs()
            lm = Landmarks.from_layouts((out_cm, incoming_layout(out_cm, self.grid.shape)),
                                        self.grid.shape, n=count, progress=progress)
        else:
            costs = self.model.directed_costs(dry, self.agent).reshape(8, -1)
            lm = Landmarks.build(costs, self.grid.shape, n=count, progress=progress)
        self.landmarks = self._base_landmarks = lm
        if save:
            if self.store_path is None:
                raise InputError("save=True needs a planner built from a store file")
            from .landmarks import save_landmarks

            save_landmarks(self.store_path, self.agent.name, lm, self._stamp())
        return lm

    def build_rain_landmarks(self, levels: tuple[str, ...] = ("light", "medium"),
                             n: int = DEFAULT_RAIN_LANDMARKS, *, progress: bool = False,
                             save: bool = False) -> dict[str, Landmarks]:
        """Compute ``n`` landmark tables on the as-built costs under each of ``levels`` of
        rain over the whole map, at the first ``n`` of the dry tables' landmark cells (placed
        anew without them).  The planner searches with the wettest set that bounds its
        context (:meth:`landmark_level`): after a whole-map rain its bounds are then about as
        tight as dry ones on a dry map from the first query.  With fewer landmarks than the
        dry tables, the context tables a rain starts (:attr:`rebuilds_context_tables`) still
        follow and take these columns as they are.  The costs are the cost bank's level when
        there is one (else scored here).  ``save`` writes them beside the store
        (``<agent>.<level>.*``)."""
        if self._relabelled:
            raise InputError("this store has committed relabels: landmark tables from its "
                             "as-built costs could overestimate; rebuild the store to use them")
        if save and self.store_path is None:
            raise InputError("save=True needs a planner built from a store file")
        bad = [lv for lv in levels if lv not in LEVELS[1:]]
        if bad:
            raise InputError(f"rain tables are made for {list(LEVELS[1:])}, got {bad}")
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise InputError(f"rain tables need a landmark count >= 1, got {n!r}")
        base = self._base_landmarks
        cells = base.cells[:n] if base is not None and n <= base.n_landmarks else None
        out: dict[str, Landmarks] = {}
        for level in levels:
            lm = Landmarks.from_layouts(self._level_layouts(level), self.grid.shape, int(n),
                                        cells=cells, threads=_usable_cores(),
                                        progress=progress, meta={"level": level})
            if save:
                from .landmarks import save_landmarks

                save_landmarks(self.store_path, self.agent.name, lm, self._stamp(), level)
            out[level] = lm
        with self._lm_lock:
            self._rain_tables.update(out)
            if self._is_as_built(self.landmarks) or self.landmarks is None:
                self._use_tables(self._as_built_tables())
        return out

    def _level_layouts(self, level: str) -> tuple[np.ndarray, np.ndarray]:
        """The as-built costs under ``level`` over the whole map, as the two cell-major
        layouts a one-to-all search reads: the bank's level when kept, else scored."""
        bank = self.costs.bank
        out_cm = bank.level_costs(level) if bank is not None else None
        if out_cm is None:
            costs = self.model.directed_costs(level_inputs(self.snapshot, self.inputs, level),
                                              self.agent)
            return cell_major_layouts(costs, self.grid.shape)
        out_cm = np.asarray(out_cm)  # the read-only map of the bank's file
        return out_cm, incoming_layout(out_cm, self.grid.shape)

    def build_cost_bank(self, *, progress: bool = False,
                        levels: tuple[str, ...] = LEVELS) -> float:
        """Score the whole grid dry, in light and in medium rain (or ``levels``: without the
        dry one, added to the bank there) for this agent and write the cost bank beside the
        store (:mod:`planner.costbank`); later planners on the store start from it, and
        planners already running take levels added later at their next change.  Returns the
        seconds spent."""
        if self.store_path is None:
            raise InputError("a cost bank is written beside a store: make the planner from a "
                             "store file")
        return build_cost_bank(self.store_path, self.snapshot, self.inputs, self.model,
                               self.agent, TILE, self._stamp(), progress=progress,
                               levels=levels)

    def _pick_up_bank_levels(self) -> None:
        """Take the cost bank's levels written since this planner opened it (``hophy build``
        writes the rain levels once the store is query-ready): one small file read while the
        bank lacks a level."""
        bank = self.costs.bank
        if bank is None or bank.complete or self.store_path is None:
            return
        fuller = bank.reopened(self.store_path, self.agent.name, self._stamp())
        if fuller is not None:
            self.costs.adopt_bank(fuller)

    @property
    def context_set(self) -> Landmarks | None:
        """The landmarks computed on the current context's costs that bound the whole-grid
        searches beside :attr:`landmarks` (:meth:`add_context_landmarks`), or None."""
        return self._context_set

    @property
    def landmark_contexts(self) -> int:
        """How many contexts have refreshed tables kept (see ``PlannerConfig.context_tables``)."""
        return len(self._context_tables)

    def refresh_landmarks(self, n: int | None = None, *, wait: bool = False) -> bool:
        """Rebuild the landmark tables on the *current* costs in a background thread, so that
        queries after rain or a blockage get bounds as tight as on a dry map.  The rebuild runs
        on every usable core at the lowest CPU priority: queries keep the cores, the rebuild
        takes the idle time.

        Queries keep using the current tables meanwhile.  The new tables are installed only if
        no change that could lower a cost (clearing rain, unblocking, a relabel) was applied
        while they were built; such a change also drops installed context tables back to the
        as-built ones.  Returns False when a refresh is already running.  ``wait`` joins it.
        Context landmarks being computed (:meth:`add_context_landmarks`) are finished first."""
        running = self._refresh_thread
        if running is not None and running.is_alive():
            if running.name == _CONTEXT_THREAD:
                running.join()
            else:
                if wait:
                    running.join()
                return False
        self.costs.ensure_all()  # every tile ready: queries read the costs, none writes them
        live = self.costs.costs
        copied = threading.Event()  # the next change waits for the copy (see `apply`)
        started_at = self._lowered
        context = self._context_key()
        base = self._base_landmarks
        count = n or (base.n_landmarks if base is not None
                      else self.config.landmarks or DEFAULT_LANDMARKS)
        # the as-built tables' landmark cells: placing them again costs more than a second
        # of array work that would hold the interpreter beside the queries
        cells = base.cells if base is not None and count == base.n_landmarks else None

        def work() -> None:
            yield_to_queries()
            try:  # a consistent copy, in the live array's own cell-major order (a straight
                costs = live.T.copy().T  # copy, not a transpose): its pages fault in here
            finally:
                copied.set()
            lm = Landmarks.build(costs, self.grid.shape, n=count, cells=cells,
                                 threads=_usable_cores(), progress=False, background=True)
            with self._lm_lock:
                if self._relabelled:
                    return
                self._remember_context_tables(context, lm)
                if self._lowered == started_at:
                    self.landmarks = lm
                    self._context_set = None  # the rebuilt tables bound at least as well

        self._refresh_copied = copied
        self._refresh_thread = threading.Thread(target=work, name="landmark-refresh",
                                                daemon=True)
        self._refresh_thread.start()
        if wait:
            self._refresh_thread.join()
        return True

    def add_context_landmarks(self, n: int | None = None, *, wait: bool = False) -> bool:
        """Compute ``n`` landmarks (:attr:`context_landmark_count`, else
        ``DEFAULT_CONTEXT_LANDMARKS``) on the *current* costs in the background and search
        with them beside the tables in use (the active landmarks of a query are chosen from
        both): after a blockage or rain the as-built tables bound the new costs loosely, and
        a few landmarks on them bound the detours and the dearer moves.  Cheap where a full
        rebuild (:meth:`refresh_landmarks`) is not: ``n`` Dijkstras each way, at the lowest
        CPU priority, in a forked child process (``PlannerConfig.context_in_child``, Linux;
        else a thread), and 4 bytes per cell per landmark kept.  Installed only if no change
        that could lower a cost was applied meanwhile; such a change drops them.  Returns
        False when a refresh is already running (or a change is being applied); ``wait``
        joins it.  By default a change that raises costs starts this by itself at the next
        whole-grid search, once that search has made the costs current."""
        if self._refresh_thread is not None and self._refresh_thread.is_alive():
            if wait:
                self._refresh_thread.join()
            return False
        if n is None:
            n = self.context_landmark_count or DEFAULT_CONTEXT_LANDMARKS
        if n < 1:
            raise InputError(f"need at least one context landmark, got n={n}")
        begun = self._changes_begun
        out_cm = self.costs.search_costs()  # every tile ready
        if not self._start_context_landmarks(out_cm, n, begun, delay_s=0.0):
            return False
        if wait:
            self._refresh_thread.join()
        return True

    @property
    def context_stages(self) -> tuple[tuple[str, int, float], ...]:
        """What background work put in use since the last change began, in order:
        ``("landmarks" | "tables", landmarks in the set, seconds after the change)``, a set
        of context landmarks or context tables per part (:func:`context_set_counts`,
        :func:`context_table_parts`); empty until the first is in."""
        return tuple(self._stages)

    @property
    def context_landmark_count(self) -> int:
        """How many context landmarks a change that raises costs starts
        (``PlannerConfig.context_landmarks``, else :func:`default_context_landmarks` of this
        grid; 0: none)."""
        n = self.config.context_landmarks
        return default_context_landmarks(self.grid.n_cells) if n is None else n

    @property
    def rebuilds_context_tables(self) -> bool:
        """Whether a change that raises costs, once its context landmarks are in, rebuilds
        the tables on the new costs in a forked child (``PlannerConfig.refresh_landmarks``
        None and :func:`default_context_tables`; needs fork and ``context_in_child``), at
        the as-built cells the context landmarks do not cover: searched with, beside those,
        instead of the as-built tables for that context and while later changes only raise
        costs."""
        base = self._base_landmarks
        if (self.config.refresh_landmarks is not None or base is None
                or not (self.config.context_in_child and FORK_AVAILABLE)):
            return False
        return default_context_tables(self.grid.n_cells, base.n_landmarks)

    @property
    def background_running(self) -> bool:
        """Whether background bounds (context landmarks, context tables, a refresh) are
        being computed now."""
        t = self._refresh_thread
        return t is not None and t.is_alive()

    @property
    def context_error(self) -> str:
        """Why the last context landmarks computed in a child process were not had (it
        failed, was killed, timed out, or was cancelled), or ''."""
        return self._context_error

    def _start_context_landmarks(self, out_cm: np.ndarray,
                                 count: int, begun: int, delay_s: float | None = None,
                                 tables: bool = False) -> bool:
        """Start the background work of :meth:`add_context_landmarks` on the costs
        ``search_costs()`` returned after ``begun`` changes had begun; False (nothing
        started) when a change began since, so that the costs may not be this context's.
        The work waits ``delay_s`` (``PlannerConfig.context_delay_s``) first and ends, having
        done nothing, when a change begins meanwhile (that change decides what comes next).

        The searches toward a cell read the incoming moves, made of the costs once for the
        context, before its first set (:func:`planner.search.incoming_layout`, 32 bytes per
        cell, let go of with the costs).  In a child process
        (:class:`planner.forked.ForkedLandmarks`) the Dijkstras read both as they are at the
        fork; in a thread the searches from a cell read the live costs, with no copy, and
        those toward a cell the incoming moves, which cost at most what they cost once the
        searches are done.
        Either way changes applied meanwhile do not wait, and the result stays sound while
        they only raise costs.  In a child, the distances are those of costs at most the
        final ones, so they bound them.  In a thread, each move the Dijkstras read costs at
        most what it costs once they are done, and every move is read after its start cell's
        distance is final, so each distance ``D`` they return satisfies
        ``D(y) <= D(x) + c(x, y)`` on the costs at the end, the triangle inequality the
        bounds need.  The set is kept, and searched with, for the context at the end; it is
        dropped when a change that may lower a cost, or a relabel, was applied meanwhile or
        is being applied."""
        with self._lm_lock:  # no change begins while this is held
            if self._changes_begun != begun or self._changes_begun != self._changes_done:
                return False  # the next whole-grid search tries again
            self._context_pending = False
            started_at = self._lowered
            # made here, so that every change that begins after the check above sets them
            cancel = self._context_cancel = threading.Event()
            changed = self._context_changed = threading.Event()
            # the costs, and their incoming moves once made, let go of by the first change
            # (`apply`) or once the last child has them: a change that switches the costs to
            # another level's files must not find these kept alive (and resident) meanwhile
            held = self._context_held = [out_cm]
            # without landmarks of its own to compute, a context whose set was kept (it came
            # back) lends the tables that set's columns
            reuse = (self._context_sets.get(self._context_key())
                     if not count and self._context_sets else None)
            # rain tables of fewer landmarks than the context tables, on exactly these costs
            seed = self._exact_as_built() if tables else None
        del out_cm
        shape = self.grid.shape
        in_child = self.config.context_in_child and FORK_AVAILABLE
        base = self._base_landmarks
        rebuild = tables and in_child and base is not None
        delay_s = self.config.context_delay_s if delay_s is None else delay_s

        def layouts() -> tuple[np.ndarray, np.ndarray] | None:
            """The costs and their incoming moves (made on the first call), or None when a
            change began."""
            with self._lm_lock:  # `apply` empties `held` under it
                if not held or changed.is_set():
                    return None
                if len(held) == 2:
                    return held[0], held[1]
                out_cm = held[0]
            # on this thread only: numba's thread pool may not be shared with the queries'
            # (0.07-0.65 s on zion-fine in fresh processes, once per context)
            incoming = incoming_layout(out_cm, shape, parallel=False)
            with self._lm_lock:
                if not held or changed.is_set():
                    return None
                held.append(incoming)
                return out_cm, incoming

        def compute(n: int, placement: str, cells: np.ndarray | None, what: str,
                    last: bool, head: Landmarks | None = None) -> Landmarks | None:
            lay = layouts()
            if lay is None:
                return None
            meta = {"context": "current"}
            if not in_child:
                yield_to_queries()
                try:
                    return Landmarks.from_layouts(lay, shape, n=n, placement=placement,
                                                  cells=cells, threads=_usable_cores(),
                                                  progress=False, background=True, meta=meta,
                                                  head=head)
                finally:
                    if last:
                        held.clear()
            try:  # fork at normal priority (it holds the interpreter), then idle
                child = self._context_child = ForkedLandmarks(
                    lay, shape, n, placement=placement, cells=cells,
                    threads=_usable_cores(), meta=meta, head=head)
            finally:
                del lay
                if last:
                    held.clear()
            yield_to_queries()
            lm = child.result(cancel=cancel, timeout_s=CONTEXT_CHILD_TIMEOUT_S)
            if lm is None:
                self._context_error = f"{what}: {child.error}"
                if child.error != "cancelled":
                    _log.warning("%s were not computed: %s", what, child.error)
            return lm

        def install(lm: Landmarks | None, put: Callable[[Landmarks], None]) -> bool:
            """Put ``lm`` in use with ``put``, unless it is None or a change since the start
            means it may not bound the costs (True when it did)."""
            if lm is None:
                return False
            with self._lm_lock:  # no change can begin while this is held
                if (self._relabelled or self._lowered != started_at
                        or self._changes_begun != self._changes_done):
                    return False
                self._context_error = ""
                put(lm)
                return True

        def put_set(lm: Landmarks) -> None:
            self._remember_context_tables(self._context_key(), lm, self._context_sets,
                                          CONTEXT_SETS_KEPT)
            self._context_set = lm
            self._staged("landmarks", lm)

        def work() -> None:
            exact = reuse  # context landmarks on exactly these costs, whose columns the
            try:           # tables need not compute again
                if delay_s > 0 and (changed.wait(delay_s) or cancel.is_set()):
                    return  # the context did not last
                if count:
                    counts = context_set_counts(count)
                    lm = None
                    for i, n in enumerate(counts):  # each part in use as soon as done
                        lm = compute(n, "border", None, "context landmarks",
                                     i == len(counts) - 1 and not rebuild, head=lm)
                        if not install(lm, put_set):
                            return
                    exact = lm
                if rebuild:  # every table on the context's costs, at the as-built cells
                    # but those of the context landmarks: searched beside them, the two sets
                    # bound exactly as the whole set would (the same distances, quantized per
                    # block and landmark alike), for a third fewer searches on zion-fine
                    cells = base.cells
                    for have in (exact, seed):  # their columns are not searched again
                        if have is not None:
                            cells = cells[~np.isin(cells, have.cells)]
                    if cells.size == 0:
                        return

                    def put_tables(lm: Landmarks) -> None:
                        self._use_tables(lm)  # the tables searched before are let go of
                        self._context_set = exact  # None: the tables bound at least as well
                        self._staged("tables", lm)

                    parts = context_table_parts(cells, shape)
                    tables = seed  # the rain tables' columns come first, as they are
                    for i, part in enumerate(parts):  # each part in use as soon as done
                        tables = compute(part.size, "border", part, "context tables",
                                         i == len(parts) - 1, head=tables)
                        if not install(tables, put_tables):
                            return
            finally:
                held.clear()

        self._refresh_thread = threading.Thread(target=work, name=_CONTEXT_THREAD, daemon=True)
        self._refresh_thread.start()
        return True

    def _staged(self, kind: str, lm: Landmarks) -> None:
        """Record that ``lm`` (context ``kind``) came into use (caller holds ``_lm_lock``)."""
        self._stages.append((kind, lm.n_landmarks, time.perf_counter() - self._changed_at))

    def _context_key(self) -> bytes:
        """Digest of the context state the costs depend on (friction per GSNode, blocked
        cells); equal digests mean equal costs while no relabel was applied."""
        snap = self.snapshot
        d = hashlib.blake2b(digest_size=16)
        d.update(np.ascontiguousarray(snap.state.friction_factor, dtype=np.float32).tobytes())
        d.update(np.packbits(self._closed).tobytes())
        ids = np.asarray(snap.blocked_cell_ids, dtype=np.int64)
        if not strictly_increasing(ids):
            ids = np.unique(ids)
        for part in cell_runs(ids):  # a blockage is a few runs per raster row
            d.update(part.tobytes())
        return d.digest()

    def _remember_context_tables(self, context: bytes, lm: Landmarks,
                                 kept: OrderedDict[bytes, Landmarks] | None = None,
                                 limit: int | None = None) -> None:
        """Keep refreshed tables (or a context set, in ``kept``) for their context, the
        ``limit`` (``PlannerConfig.context_tables``) most recent ones (caller holds
        ``_lm_lock``)."""
        kept = self._context_tables if kept is None else kept
        limit = self.config.context_tables if limit is None else min(
            limit, self.config.context_tables)
        if limit <= 0:
            return
        kept[context] = lm
        kept.move_to_end(context)
        while len(kept) > limit:
            kept.popitem(last=False)

    def _dry_inputs(self) -> CellInputs:
        """The cost inputs of the as-built context (the current ones when they are that)."""
        inp = self.inputs
        if (inp.friction == 1.0).all() and not inp.blocked.any():
            return inp
        return replace(inp, friction=np.ones_like(inp.friction),
                       blocked=np.zeros_like(inp.blocked))

    # -- change sets ----------------------------------------------------------------------------
    @property
    def seq(self) -> int:
        """Changelog seq of the state this planner answers for."""
        return self.snapshot.seq

    def apply(self, cs: "ChangeSet", *, restore_tiles: bool = True) -> dict[str, int]:
        """Apply a committed change set (the next seq) and invalidate exactly what it touches:
        the cost tiles around changed cells, the rates of GSNodes whose sampled moves read a
        changed cell (from a per-context cache, else estimated on the next query), the
        abstract filter; landmark tables only after a relabel (which may lower costs).  The
        work is proportional to the change set: no whole-grid temporaries."""
        snap = self.snapshot
        self._refresh_copied.wait()  # a background refresh copies the costs before they change
        if cs.seq != snap.seq + 1:
            raise InputError(f"change set {cs.seq} does not follow this planner's seq {snap.seq}; "
                             "apply change sets in order or resync from a snapshot")
        with self._lm_lock:  # context landmarks being computed see that a change is under way
            self._changes_begun += 1
            self._changed_at = time.perf_counter()
            self._stages = []
            self._context_changed.set()  # context landmarks not yet started: this context ended
            self._context_held.clear()  # its costs: not kept alive for a child to come
        try:
            return self._apply(cs, restore_tiles)
        finally:
            with self._lm_lock:
                self._changes_done += 1

    def _apply(self, cs: "ChangeSet", restore_tiles: bool) -> dict[str, int]:
        from hophy_store.changes import apply_to_labels

        self._pick_up_bank_levels()
        snap = self.snapshot
        bits = {a.name: i for i, a in enumerate(snap.agents)}
        state, blocked = cs.apply_to_state(snap.state, snap.blocked_cell_ids, agent_bits=bits)
        h = snap.hierarchy
        relabel = bool(cs.nodes.where_any(("landcover", "label", "grade_bin")).any())
        if relabel:
            apply_to_labels(cs, h.node_landcover, h.node_label, h.node_grade_bin,
                            snap.terrain.landcover, h.label)
            self._landcover_as_scored = None
        self.snapshot = replace(snap, seq=cs.seq, state=state, blocked_cell_ids=blocked)
        if cs.cells.part("blocked")[0].size:
            self._cut = blockage_cut(blocked, self.grid.shape)
        if self._abstract is not None:
            self._abstract.snap = self.snapshot
        fnodes = cs.nodes.ids["node_id"][cs.nodes.where("friction_factor")].astype(np.int64)
        self._friction.defer(fnodes, state.friction_factor)  # cells written when next read
        cells = self._write_cells(cs)
        reopened = False
        if relabel or self._agent_rows(cs).any():
            reopened, closure_cells = self._write_closures()
            if closure_cells.size:
                cells = np.union1d(cells, closure_cells)
        dropped = (self.costs.invalidate_nodes(h.node_of_cell, fnodes)
                   + self.costs.invalidate_cells(cells))
        if dropped and restore_tiles:
            self.restore_tiles()
        rate_nodes = np.zeros(0, dtype=np.int64)
        if self._abstract is not None:  # one built later starts from the current state
            rate_nodes = self._abstract.mark_changed(fnodes, cells, relabel=relabel)
            self._abstract.refresh()
        n_cells = _changed_cell_count(h, fnodes, cells)
        if relabel:
            self.landmarks = None  # relabels can lower costs below the tables' context
            self._base_landmarks = None
            self._rain_tables.clear()
            self._relabelled = True
            self._context_tables.clear()
            self._context_sets.clear()
            self._context_set = None
        seen = seen_set = None
        if (self._context_tables or self._context_sets) and not self._relabelled:
            key = self._context_key()
            seen, seen_set = self._context_tables.get(key), self._context_sets.get(key)
        lowers = relabel or reopened or _may_lower_costs(cs)
        self._context_pending = False
        self._pick_up_rain_tables()
        if lowers:
            self._context_cancel.set()  # a set being computed would be discarded: stop it
            with self._lm_lock:
                self._lowered += 1
                # context tables, or wetter rain tables, may overestimate now
                self._use_tables(self._as_built_tables())
                self._context_set = None
        elif self._rain_tables and self._is_as_built(self.landmarks):
            # rain over the whole map: that level's tables bound it (once in memory)
            self._use_tables_paged(self._as_built_tables())
        if seen is not None:
            with self._lm_lock:  # tables refreshed on exactly these costs before
                self._use_tables(seen)
                self._context_set = None
        elif seen_set is not None:
            with self._lm_lock:  # context landmarks of exactly these costs, computed before
                self._context_set = seen_set
            if self.rebuilds_context_tables:  # the context tables were not kept: again
                self._context_pending, self._pending_landmarks = True, 0
        elif (not lowers and self.landmarks is not None and n_cells
              and not self._tables_exact()):
            if self.config.refresh_landmarks is True:
                self.refresh_landmarks()
            elif self.context_landmark_count or self.rebuilds_context_tables:
                self._context_pending = True
                self._pending_landmarks = self.context_landmark_count
        self.applied += 1
        return {"seq": cs.seq, "cells": n_cells, "tiles_dropped": dropped,
                "nodes_reweighted": int(rate_nodes.size)}

    def restore_tiles(self) -> int:
        """Bring back, as copies, the dropped cost tiles of contexts seen before, when few
        tiles are not ready (``PlannerConfig.restore_tiles``): after a local change the next
        queries may then search the whole grid instead of corridors.  ``apply`` does it unless
        told not to (an agent process first reports the new seq, then restores).  Returns
        how many tiles came back.  With a cost bank every dropped tile that a banked level
        (or a context seen before) holds comes back, however many (when most are one level
        as is, after a whole-map rain or its clearing, the costs switch to that level's
        files instead of copying it into them), so the next queries search the whole grid
        at once; only tiles no level holds (the edge of an area of rain, a relabel) wait to
        be scored by the queries that need them."""
        self._refresh_copied.wait()
        if self.costs.bank is not None:
            return self.costs.restore_seen(self.costs.ready.size)
        return self.costs.restore_seen(self.config.restore_tiles)

    def _agent_rows(self, cs: "ChangeSet") -> np.ndarray:
        """Bool mask of ``cs``'s node rows that change this agent's feasibility bit."""
        from hophy_store.changes import AGENT_PREFIX

        return cs.nodes.where(AGENT_PREFIX + self.agent.name)

    def _write_closures(self) -> tuple[bool, np.ndarray]:
        """Recompute which GSNodes are closed for this agent and rewrite the blocked layer on
        the cells of those whose state changed.  Returns (whether a node was reopened, the
        sorted cells whose layer value changed)."""
        closed = closed_nodes(self.snapshot, self.agent, self.agent_bit)
        changed = np.flatnonzero(closed != self._closed)
        reopened = bool((self._closed[changed] & ~closed[changed]).any())
        self._closed = closed
        cells = rewrite_closed_cells(self.snapshot, changed, closed,
                                     self._inputs.blocked.reshape(-1))
        return reopened, cells

    def _write_cells(self, cs: "ChangeSet") -> np.ndarray:
        """Apply blocked-cell rows to the blocked layer (an unblocked cell of a GSNode closed
        for this agent stays impassable); returns the sorted flat ids of cells whose own
        inputs changed (blocked or relabelled)."""
        c = cs.cells
        ids = c.part("blocked")[0].astype(np.int64, copy=False)
        if ids.size:
            layer = self._inputs.blocked.reshape(-1)
            c.assign_cells("blocked", layer)
            if self._closed.any():
                node = self.snapshot.hierarchy.node_of_cell.reshape(-1)[ids]
                layer[ids] |= (node >= 0) & self._closed[np.maximum(node, 0)]
        relabelled = c.part("landcover")[0].astype(np.int64, copy=False)
        if relabelled.size == 0 and strictly_increasing(ids):
            return ids  # canonical rows of one attribute: sorted and distinct already
        cells = np.concatenate([ids, relabelled])
        cells.sort(kind="stable")  # two sorted runs: a linear merge
        return drop_repeats(cells)

    # -- queries -------------------------------------------------------------------------------
    def query(self, start: Any, goal: Any, *, crs: str = "cell", method: str = "hophy",
              time_limit_s: float | None = None, heuristic: str = "auto") -> Path:
        """Plan from ``start`` to ``goal``; the answer is certified optimal (status EXACT).

        Points are ``(row, col)`` for ``crs="cell"``, ``(x, y)`` in the store CRS for ``"map"``,
        ``(lon, lat)`` for ``"lonlat"`` (tuples, arrays or ``"x,y"`` strings).  Expected
        outcomes (no path, invalid endpoint, timeout) are a ``status``; malformed input raises
        ``InputError``.  ``method`` is ``"hophy"`` (the hierarchical planner) or ``"astar"``
        (the full-grid oracle); other methods answer through ``planner.methods``.
        ``heuristic="octile"`` ignores the landmark tables (the paper's plain pixel A*
        oracle); ``"auto"`` uses them when loaded.  Both are exact.
        """
        t0 = time.perf_counter()
        if method not in _QUERY_METHODS:
            raise InputError(f"unknown method {method!r} for Planner.query; choose one of "
                             f"{list(_QUERY_METHODS)} (every registered method: "
                             "planner.methods.METHODS)")
        if heuristic not in ("auto", "octile"):
            raise InputError(f"heuristic must be 'auto' or 'octile', got {heuristic!r}")
        self._use_landmarks = heuristic == "auto"
        limit = time_limit_s if time_limit_s is not None else self.config.time_limit_s
        s_rc = parse_point(start, crs, self.grid, what="start")
        g_rc = parse_point(goal, crs, self.grid, what="goal")
        bad = self.check_endpoint(s_rc, "start") or self.check_endpoint(g_rc, "goal")
        if bad is not None:
            return replace(bad, query_ms=_ms(t0), method=method, agent=self.agent.name)
        if method == "astar":
            res, stats = self._oracle(s_rc, g_rc, limit, t0)
        else:
            res, stats = self._hophy(s_rc, g_rc, limit, t0)
        self.queries += 1
        return self._finish(res, stats, method, t0)

    def check_endpoint(self, rc: tuple[int, int], what: str = "goal") -> Path | None:
        """None when this agent may start or end at cell ``rc`` (row, col) in the current
        context, else a ``Path`` with status INVALID_START or INVALID_GOAL (``what``) and a
        message naming the reason: outside the map, no data, a class the agent may not
        enter, blocked, or a GSNode closed for the agent."""
        status = Status.INVALID_START if what == "start" else Status.INVALID_GOAL
        r, c = rc
        if not self.grid.contains(r, c):
            return Path(status=status, message=f"{what} cell {rc} is outside the map "
                        f"({self.grid.height} rows x {self.grid.width} cols)")
        if not self._inputs.valid[r, c]:
            return Path(status=status, message=f"{what} cell {rc} has no data (invalid cell)")
        lc = int(self._inputs.landcover[r, c])
        if lc not in self.agent.allowed_codes:
            from hophy_store.terrain import HOPHY_CLASSES

            return Path(status=status, message=f"{what} cell {rc} is {HOPHY_CLASSES[lc - 1]}, "
                        f"which agent {self.agent.name!r} cannot enter")
        if self._inputs.blocked[r, c]:
            node = int(self.snapshot.hierarchy.node_of_cell[r, c])
            if node >= 0 and self._closed[node]:
                return Path(status=status, message=(
                    f"{what} cell {rc} lies in GSNode {node}, which is closed for agent "
                    f"{self.agent.name!r} (reopen it with SetAgentFeasibility(feasible=True) "
                    "or `hophy update STORE agent --feasible`)"))
            return Path(status=status, message=f"{what} cell {rc} is blocked")
        return None

    def _set_mask(self, bbox, sub: np.ndarray) -> np.ndarray:
        """Write the corridor into the reusable full-grid mask (clearing only the last bbox)."""
        grid2d = self._mask.reshape(self.grid.shape)
        if self._mask_bbox is not None:
            a0, b0, a1, b1 = self._mask_bbox
            grid2d[a0:a1, b0:b1] = False
        r0, c0, r1, c1 = bbox
        grid2d[r0:r1, c0:c1] = sub
        self._mask_bbox = bbox
        return self._mask

    def _search(self, s_rc: tuple[int, int], g_rc: tuple[int, int], mask: np.ndarray | None,
                limit: float | None, t0: float, bbox=None):
        if mask is None:
            self.costs.ensure_all()
        else:
            self.costs.ensure_box(bbox)
        remaining = None if limit is None else max(1e-4, limit - (time.perf_counter() - t0))
        return astar(self.costs.costs, self.grid.shape, s_rc, g_rc,
                     cell_size_m=self.grid.cell_size_m, lower_bound=self.lower_bound,
                     mask=mask, landmarks=self.landmarks if self._use_landmarks else None,
                     active_landmarks=self.config.active_landmarks, time_limit_s=remaining)

    def _search_bidirectional(self, s_rc, g_rc, limit: float | None, t0: float):
        """Whole-grid bidirectional ALT, or None when it does not apply (configured off, no
        tables in use, a single usable core, or another thread is using this planner's
        workspace)."""
        landmarks = self.landmarks  # one set for the whole search, whatever installs next
        extra = self._context_set
        if not (self.config.bidirectional and self._use_landmarks and landmarks is not None
                and _usable_cores() >= 2):
            return None
        if self._bidir is None:
            self._bidir = BidirectionalSearch(self.grid.n_cells, self.config.active_landmarks)
        if not self._bidir.lock.acquire(blocking=False):
            return None
        try:
            begun = self._changes_begun
            out_cm = self.costs.search_costs()
            if self._context_pending and not self.background_running:
                self._start_context_landmarks(out_cm, self._pending_landmarks,
                                              begun, tables=self.rebuilds_context_tables)
            remaining = None if limit is None else max(1e-4, limit - (time.perf_counter() - t0))
            return bidirectional_astar(out_cm, self.grid.shape, s_rc, g_rc,
                                       cell_size_m=self.grid.cell_size_m,
                                       lower_bound=self.lower_bound, landmarks=landmarks,
                                       extra_landmarks=extra,
                                       time_limit_s=remaining, search=self._bidir,
                                       locked=True, cut=self.cut_for(landmarks))
        finally:
            self._bidir.lock.release()

    @property
    def cut(self) -> Cut | None:
        """The row or column the blocked cells block most, when they block enough of one
        for whole-grid searches to bound cells through it (:func:`planner.cuts.blockage_cut`),
        else None."""
        return self._cut

    def cut_for(self, landmarks: Landmarks | None) -> Cut | None:
        """The cut a whole-grid search with ``landmarks`` uses: :attr:`cut` while those are
        as-built tables (tables on the context's own costs know the blockage already)."""
        if not self.config.cuts or not self._is_as_built(landmarks):
            return None
        return self._cut

    def close(self) -> None:
        """Stop the bidirectional search's worker thread (a running landmark refresh, a daemon
        thread, is left to finish or to end with the process).  The planner stays usable; the
        worker restarts on the next whole-grid query.  Context landmarks being computed in a
        child process are stopped."""
        self._context_cancel.set()
        if self._bidir is not None:
            self._bidir.close()

    def _oracle(self, s_rc, g_rc, limit, t0):
        res = self._search(s_rc, g_rc, None, limit, t0)
        return res, {"corridor_cells": self.grid.n_cells, "widenings": 0}

    def _radius(self, extent: int) -> int:
        # landmark bounds are a fixed fraction below the truth, so a corridor can only be
        # certified when its radius grows with the trip: scale it with the trip's extent
        return max(self.config.corridor_radius, int(self.config.radius_per_extent * extent))

    def _covers_grid(self, bbox: tuple[int, int, int, int]) -> bool:
        """True when a whole-grid search is cheaper than a corridor of this bbox: every cost
        tile is already scored (a cold or freshly invalidated planner scores only the
        corridor's tiles instead) and the corridor would cover so much of the grid that
        building and checking the mask costs more than it saves.  With landmark tables in use
        the share is ``grid_search_fraction_alt`` (0: always, once the tiles are scored)."""
        if not self.costs.ready.all():
            return False
        alt = self._use_landmarks and self.landmarks is not None
        frac = self.config.grid_search_fraction_alt if alt else self.config.grid_search_fraction
        r0, c0, r1, c1 = bbox
        return (r1 - r0) * (c1 - c0) >= frac * self.grid.n_cells

    def _endpoint_bbox(self, s_rc, g_rc) -> tuple[int, int, int, int]:
        """The smallest bbox any corridor between the endpoints can have."""
        h, w = self.grid.shape
        extent = max(abs(s_rc[0] - g_rc[0]), abs(s_rc[1] - g_rc[1]))
        r = self._radius(extent)
        return (max(0, min(s_rc[0], g_rc[0]) - r), max(0, min(s_rc[1], g_rc[1]) - r),
                min(h, max(s_rc[0], g_rc[0]) + r + 1), min(w, max(s_rc[1], g_rc[1]) + r + 1))

    def _hophy(self, s_rc, g_rc, limit, t0):
        stats: dict[str, Any] = {"strategy": "corridor", "landmarks": self.landmark_level}
        if self._covers_grid(self._endpoint_bbox(s_rc, g_rc)):
            return self._grid_search(s_rc, g_rc, limit, t0, stats, 0, self.grid.n_cells, 0)
        snap = self.snapshot
        node = snap.hierarchy.node_of_cell
        ns, ng = int(node[s_rc]), int(node[g_rc])
        route = self.abstract.route(ns, ng, coarse=self.config.coarse_routing,
                                    widen_steps=self.config.region_widen_steps)
        stats.update(gsnode_route=int(len(route.nodes)), coarse_route=int(len(route.regions)),
                     abstract_widenings=route.widenings)
        waypoints = self.abstract.waypoints(route.nodes, s_rc, g_rc)
        extent = int(np.abs(waypoints - waypoints[0]).max()) if len(waypoints) else 0
        radius = self._radius(extent)
        widenings = 0
        expansions = 0
        while radius < max(self.grid.shape) and widenings <= self.config.max_widenings:
            bbox, sub = polyline_corridor(waypoints, radius, self.grid.shape)
            if self._covers_grid(bbox):
                break
            res = self._search(s_rc, g_rc, self._set_mask(bbox, sub), limit, t0, bbox=bbox)
            expansions += res.expansions
            certified = (res.status in (Status.EXACT, Status.NO_PATH)
                         and res.exit_bound >= res.cost)
            if certified or res.status == Status.TIMEOUT:
                # certified: no path leaving the corridor can be cheaper (or, with no path
                # inside and no move out of the reached set, none exists at all)
                stats.update(corridor_cells=int(np.count_nonzero(sub)), certified=certified,
                             widenings=widenings, corridor_radius=radius,
                             expansions_total=expansions)
                return res, stats
            stats["exit_bound"] = res.exit_bound
            radius = int(radius * self.config.widen_factor)
            widenings += 1
        return self._grid_search(s_rc, g_rc, limit, t0, stats, widenings, radius, expansions)

    def _grid_search(self, s_rc, g_rc, limit, t0, stats: dict[str, Any], widenings: int,
                     radius: int, expansions: int):
        """The whole-grid search, exact by itself (the corridor would cover the map, or it
        could not be certified): from both ends at once when configured and tables are in
        use, otherwise forward A*."""
        res = self._search_bidirectional(s_rc, g_rc, limit, t0)
        if res is None:
            res = self._search(s_rc, g_rc, None, limit, t0)
            stats["search"] = "forward"
        else:
            stats["search"] = "bidirectional"
        stats.update(strategy="corridor, then grid" if widenings else "grid",
                     corridor_cells=self.grid.n_cells, certified=res.status == Status.EXACT,
                     widenings=widenings, corridor_radius=radius,
                     expansions_total=expansions + res.expansions)
        return res, stats

    def _finish(self, res, stats: dict[str, Any], method: str, t0: float) -> Path:
        status = Status(res.status)
        if status is not Status.EXACT:
            msg = {Status.NO_PATH: "no path exists between start and goal for this agent and "
                                   "context",
                   Status.TIMEOUT: "the time limit ran out before a path was found"
                   }.get(status, "")
            return Path(status=status, query_ms=_ms(t0), expansions=int(res.expansions),
                        method=method, agent=self.agent.name, message=msg, stats=stats)
        cells = np.asarray(res.cells, dtype=np.int64).reshape(-1, 2)
        figures = self.path_figures(cells)
        xs, ys = self.grid.cell_to_map(cells[:, 0], cells[:, 1])
        xy = np.stack([xs, ys], axis=1)
        return Path(status=Status.EXACT, cost=figures["cost"], length_m=figures["length_m"],
                    time_s=figures["time_s"], energy=figures["energy"], risk=figures["risk"],
                    cells=cells, xy=xy, crs=self.grid.crs, query_ms=_ms(t0),
                    expansions=int(res.expansions), method=method, agent=self.agent.name,
                    stats={**stats, "search_cost": float(res.cost)})

    def path_figures(self, cells: np.ndarray) -> dict[str, float]:
        """Cost, length, time, energy and risk summed over the moves of a cell path."""
        if len(cells) < 2:
            return {"cost": 0.0, "length_m": 0.0, "time_s": 0.0, "energy": 0.0, "risk": 0.0}
        d = np.diff(cells, axis=0)
        if np.abs(d).max() > 1 or (np.abs(d).sum(axis=1) == 0).any():
            raise InputError("path has a step that is not an 8-neighbour move")
        dirs = step_dirs(d)
        r, c = cells[:-1, 0], cells[:-1, 1]
        flat = r * self.grid.width + c
        cost = self.costs.costs[dirs, flat].astype(np.float64)
        self._friction.sync_near(r, c)  # the moves read their cells' 3 x 3 neighbourhoods
        terms = self.model.move_terms(self._inputs, self.agent, r, c, dirs)
        return {"cost": float(cost.sum()), "length_m": float(np.sum(terms.length_m)),
                "time_s": float(np.sum(terms.time_s)), "energy": float(np.sum(terms.energy)),
                "risk": float(np.sum(terms.risk))}



def _changed_cell_count(h: Any, friction_nodes: np.ndarray, cells: np.ndarray) -> int:
    """Cells whose cost inputs changed: those of the friction nodes plus the other cells."""
    inside = np.isin(h.node_of_cell.reshape(-1)[cells], friction_nodes)
    return int(h.node_area[friction_nodes].sum()) + int((~inside).sum())


def _may_lower_costs(cs: "ChangeSet") -> bool:
    """True when a change set raises a friction factor, unblocks a cell or reopens a node: a
    cost may then fall below what tables built on the previous state assumed."""
    _, f_old, f_new = cs.nodes.part("friction_factor")
    _, b_old, b_new = cs.cells.part("blocked")
    return bool((f_new > f_old).any() or (b_new < b_old).any())


#: Context landmark sets kept for contexts that may come back (the most recent ones).
CONTEXT_SETS_KEPT = 1

#: Seconds a child computing context landmarks may take before it is killed (no set then).
CONTEXT_CHILD_TIMEOUT_S = 600.0

#: The name of the thread that computes context landmarks.
_CONTEXT_THREAD = "context-landmarks"


def _usable_cores() -> int:
    """Cores this process may run on (the two sides of a bidirectional search need two)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _ms(t0: float) -> float:
    return 1000.0 * (time.perf_counter() - t0)


def _as_snapshot(source: Any) -> tuple[Snapshot, str | None, str | None, bool]:
    """(snapshot, store path, the store's build time, whether any relabel was committed);
    path and time are None for a bare snapshot."""
    from hophy_store.snapshot import from_store
    from hophy_store.store import Store, open_store

    def of_store(st: Store) -> tuple[Snapshot, str | None, str | None, bool]:
        n = st.sql("SELECT count(*) AS n FROM changelog WHERE kind = 'relabel'").to_pylist()[0]["n"]
        return from_store(st), str(st.path), st.map_info.built_at, bool(n)

    if isinstance(source, Snapshot):
        return source, None, None, False
    if isinstance(source, Store):
        return of_store(source)
    if isinstance(source, (str, os.PathLike)):
        with open_store(source) as s:
            return of_store(s)
    raise InputError(f"Planner needs a Snapshot, a Store or a store path, got {type(source).__name__}")


__all__ = ["Planner", "PlannerConfig", "cell_inputs", "NotFoundError"]
