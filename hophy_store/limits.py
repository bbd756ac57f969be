"""How large a grid one machine can hold, from measured bytes per cell.

Every figure below is the peak resident memory of one process, measured with
``python benchmarks/bench_scale.py`` (each stage in a fresh child; ``VmHWM`` / ``VmRSS`` from
``/proc``) and written as ``fixed + per_cell × cells``: ``fixed`` is what the process holds
before it touches the grid (imports, DuckDB, numba), ``per_cell`` the slope between the maps
measured.  A grid is accepted when both

- the **build** (its largest stage, one at a time: ingest + hierarchy + store write, one
  agent's cost bank, one agent's landmark tables), and
- **serving** (one store service and :data:`SERVED_AGENTS` agent processes of one agent
  type, each holding a planner that has answered queries: their anonymous memory each, the
  pages of the tables and bank they map once)

fit in :func:`memory_budget_bytes`.  :func:`check_grid` refuses a bigger one before any pixel
is warped, naming the memory it would need and a cell size that fits.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

from .errors import InputError

__all__ = ["StageMemory", "STAGES", "SERVED_AGENTS", "MACHINE_BYTES", "USABLE_FRACTION",
           "ENV_MEMORY_GB", "memory_budget_bytes", "grid_memory", "max_grid_cells",
           "fitting_cell_size", "check_grid", "SNAPSHOT_PAYLOAD", "largest_snapshot_bytes"]

_MB = 1 << 20
_GB = 1 << 30


@dataclass(frozen=True)
class StageMemory:
    """Peak resident bytes of one process: ``fixed + per_cell × cells``."""

    fixed: float
    per_cell: float

    def bytes(self, cells: int) -> float:
        return self.fixed + self.per_cell * cells


#: Measured peaks (see the module docstring): least-squares lines through zion (1.46 M cells),
#: zion-fine (8.58 M) and zion-xl (34.3 M), from
#: ``python benchmarks/bench_scale.py --maps gardiner,zion,zion-fine,zion-xl --store-dir <dir>``
#: (2026-12-24, load about 1.5; the table is in BENCHMARKS.md, "Scale").  Peak MB measured at
#: zion / zion-fine / zion-xl in the comments.
STAGES: dict[str, StageMemory] = {
    # load_map + build_hierarchy + create_store, peak after the write: 465 / 881 / 2,276
    "store": StageMemory(fixed=396 * _MB, per_cell=57.5),
    # prepare_cost_bank, one agent: 500 / 1,516 / 5,251
    "cost_bank": StageMemory(fixed=282 * _MB, per_cell=151.8),
    # prepare_landmarks, one agent, 32 landmarks: 623 / 2,388 / 8,669
    "landmark_tables": StageMemory(fixed=276 * _MB, per_cell=256.5),
    # a store service with its SQL worker, peak through a follower's snapshot request (the
    # snapshot built, encoded and sent): 368 / 1,354 / 4,232
    "service": StageMemory(fixed=269 * _MB, per_cell=121.7),
    # one agent process after 100 queries over the bus across five contexts (rain over the
    # whole map and over part of it, a blockage, each undone), its anonymous memory: the line
    # through the larger agent of each map in ``bench_replan.py --queries 100`` (jackal and
    # warthog), zion-fine's 552 MB (2026-12-24, with context tables) and zion-xl's 1,739 MB
    # (2026-12-24, with context landmarks off, as they and context tables are by default on
    # a grid that large);
    # session 11's code held 1,264 / 4,072 MB (114.4 bytes per cell + 328 MB) ...
    "planner_anon": StageMemory(fixed=157 * _MB, per_cell=48.3),
    # ... and its file-backed resident pages (the memory-mapped landmark tables and banked
    # layouts; processes mapping the same files share them): 443 / 1,810 / 6,629.  Measured
    # when the bank held an incoming layout too (837 MB of zion-xl's 6,629 were its pages;
    # the bank keeps the outgoing costs only since format 5), so this line overestimates
    "planner_mapped": StageMemory(fixed=181 * _MB, per_cell=197.1),
}
_BUILD_STAGES = ("store", "cost_bank", "landmark_tables")

#: Bytes of one snapshot payload (the JSON + Arrow-IPC container a follower loads), measured
#: as the reply size of a service's snapshot key by ``bench_scale.py``'s service stage:
#: gardiner 3,345,274 B (145,699 cells), zion 27,613,619 B (1,458,207 cells).
SNAPSHOT_PAYLOAD: StageMemory = StageMemory(fixed=0.65 * _MB, per_cell=18.5)

#: Agent processes a served map must leave room for, beside its store service.  They are
#: taken to be of one agent type, so they share the pages of its mapped tables and bank
#: (two agents of two types map two sets: add one ``planner_mapped`` per extra type).
SERVED_AGENTS: int = 2
#: The reference machine's memory (``MemTotal`` of the 24 GB machine the figures were measured
#: on: 24,105 MiB).
MACHINE_BYTES: int = 24_105 * _MB
#: The share of the machine HOPHY's processes may take; the rest is left to the OS, the page
#: cache that backs the memory-mapped tables and bank, and the machine's other work.
USABLE_FRACTION: float = 0.8
#: Environment variable giving this machine's memory in GiB (default: :data:`MACHINE_BYTES`).
ENV_MEMORY_GB: str = "HOPHY_MEMORY_GIB"


def memory_budget_bytes() -> int:
    """Bytes HOPHY may plan for: :data:`USABLE_FRACTION` of the machine's memory
    (``$HOPHY_MEMORY_GIB`` GiB if set, else :data:`MACHINE_BYTES`)."""
    env = os.environ.get(ENV_MEMORY_GB)
    machine = float(MACHINE_BYTES)
    if env:
        try:
            machine = float(env) * _GB
        except ValueError:
            machine = float("nan")
        if not (machine > 0 and math.isfinite(machine)):
            raise InputError(f"{ENV_MEMORY_GB}={env!r} must be the machine's memory in GiB, "
                             "e.g. 24")
    return int(machine * USABLE_FRACTION)


def grid_memory(cells: int) -> dict[str, float]:
    """Estimated peak bytes of a grid of ``cells``: ``build`` (its largest stage), ``serve``
    (service + :data:`SERVED_AGENTS` agents) and each stage."""
    out = {name: m.bytes(cells) for name, m in STAGES.items()}
    out["build"] = max(out[s] for s in _BUILD_STAGES)
    out["planner"] = out["planner_anon"] + out["planner_mapped"]
    out["serve"] = out["service"] + SERVED_AGENTS * out["planner_anon"] + out["planner_mapped"]
    return out


def max_grid_cells(budget_bytes: int | None = None) -> int:
    """The largest grid whose build and serving both fit in ``budget_bytes`` (default
    :func:`memory_budget_bytes`)."""
    budget = memory_budget_bytes() if budget_bytes is None else budget_bytes
    serve = [STAGES["service"], STAGES["planner_mapped"]] + [STAGES["planner_anon"]] * SERVED_AGENTS
    serve_fixed = sum(m.fixed for m in serve)
    serve_cell = sum(m.per_cell for m in serve)
    limits = [(budget - serve_fixed) / serve_cell]
    limits += [(budget - STAGES[s].fixed) / STAGES[s].per_cell for s in _BUILD_STAGES]
    return max(0, int(min(limits)))


def fitting_cell_size(height: int, width: int, cell_size_m: float,
                      max_cells: int | None = None) -> float:
    """The smallest cell size (m, rounded up to 0.1 m) at which the footprint of a
    ``height`` × ``width`` grid of ``cell_size_m`` cells needs at most ``max_cells`` cells
    (default :func:`max_grid_cells`), one cell of alignment slack per side included."""
    limit = max_grid_cells() if max_cells is None else max_cells
    w_m, h_m = width * cell_size_m, height * cell_size_m
    cs = math.ceil(cell_size_m * math.sqrt(height * width / max(limit, 1)) * 10) / 10
    while (math.ceil(w_m / cs) + 1) * (math.ceil(h_m / cs) + 1) > limit:
        cs = round(cs + 0.1, 1)
    return cs


def check_grid(height: int, width: int, cell_size_m: float) -> None:
    """Refuse a ``height`` × ``width`` target grid the budget cannot hold (InputError naming
    the memory it would need, the limit, and a cell size that fits)."""
    cells = height * width
    limit = max_grid_cells()
    if cells <= limit:
        return
    need = grid_memory(cells)
    budget = memory_budget_bytes()
    if os.environ.get(ENV_MEMORY_GB):
        machine = f"{ENV_MEMORY_GB}={os.environ[ENV_MEMORY_GB]} GiB"
    else:
        machine = (f"the {MACHINE_BYTES / _GB:.1f} GiB reference machine; on a larger one set "
                   f"{ENV_MEMORY_GB} to its memory in GiB")
    raise InputError(
        f"the target grid would be {height} x {width} = {cells:,} cells ({cell_size_m:g} m), "
        f"over the limit of {limit:,} cells for this machine: it would need about "
        f"{need['build'] / _GB:.1f} GiB to build and {need['serve'] / _GB:.1f} GiB to serve "
        f"(a store service and {SERVED_AGENTS} agents), against a budget of "
        f"{budget / _GB:.1f} GiB ({USABLE_FRACTION:.0%} of {machine}); use a cell "
        f"size of at least {fitting_cell_size(height, width, cell_size_m, limit):g} m "
        f"(cell_size_m / --cell-size) or a bbox_lonlat covering at most {limit:,} cells"
    )


def largest_snapshot_bytes(margin: float = 1.25) -> int:
    """A snapshot payload of the largest grid :func:`max_grid_cells` accepts, times
    ``margin`` (the bus's default frame ceiling must carry it)."""
    return int(margin * SNAPSHOT_PAYLOAD.bytes(max_grid_cells()))
