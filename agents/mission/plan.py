"""Mission planning for a heterogeneous team: matrices -> allocation -> routes.

:func:`allocate` is the one call: it builds the ordered travel matrices of every agent type
(:mod:`agents.mission.matrix`), solves the heterogeneous min-max mTSP with the GA
(:mod:`agents.mission.ga`), and stitches each agent's route from the matrix routes.

Completion time of an agent: travel along its ordered tasks plus ``service_s`` at each; by
default there is no return leg (as in the paper: the mission ends when the last task is
served); ``return_to_depot=True`` adds the leg from the last task back to the depot.  A task
is feasible for an agent only when its type has a path from the agent's depot to it (and
back, with a return leg); the GA never assigns an infeasible task.

:func:`replan_remaining` is the hook for executing agents: after a change set, replan the rest
of a route only when the change touches the GSNodes ahead.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from hophy_store.errors import InputError

from .ga import GAConfig, GAResult, evaluate, improve, solve_ga
from .matrix import TravelMatrices, refine_pairs, travel_matrices

__all__ = ["MissionAgent", "MissionPlan", "allocate", "problem_arrays", "mission_matrices",
           "makespan_from_matrices", "random_tasks", "parse_team", "replan_remaining",
           "replan_route", "task_waypoints"]


@dataclass(frozen=True)
class MissionAgent:
    """One robot: a name, an agent type (a name in the store's ``agents`` table) and a start
    depot cell ``(row, col)``."""

    name: str
    agent_type: str
    depot_rc: tuple[int, int]


@dataclass(frozen=True, eq=False)
class MissionPlan:
    """An allocation and its routes.

    ``routes[a]`` ordered task indices of agent ``a``; ``assign[j]`` the agent of task ``j``;
    ``agent_time_s[a]`` its completion time; ``agent_energy[a]`` its travel energy (J);
    ``paths[a]`` its full route cells ``(n, 2)`` from depot through its tasks.
    """

    agents: list[MissionAgent]
    tasks_rc: np.ndarray
    service_s: np.ndarray
    return_to_depot: bool
    matrices: dict[str, TravelMatrices]
    assign: np.ndarray
    routes: list[np.ndarray]
    agent_time_s: np.ndarray
    agent_energy: np.ndarray
    agent_length_m: np.ndarray
    makespan_s: float
    paths: list[np.ndarray] = field(repr=False)
    ga: GAResult | None = None
    matrix_s: float = 0.0
    optimise_s: float = 0.0
    infeasible: list[dict[str, Any]] = field(default_factory=list)
    #: rounds of "make the used legs exact, re-optimise" after approximate matrices
    exact_rounds: int = 0

    @property
    def total_energy(self) -> float:
        return float(np.sum(self.agent_energy))

    def summary(self) -> dict[str, Any]:
        """JSON-ready figures (no cell paths)."""
        return {
            "agents": [{"name": ag.name, "type": ag.agent_type, "depot_rc": list(ag.depot_rc),
                        "tasks": self.routes[a].astype(int).tolist(),
                        "time_s": float(self.agent_time_s[a]),
                        "energy": float(self.agent_energy[a]),
                        "length_m": float(self.agent_length_m[a]),
                        "route_cells": int(len(self.paths[a]))}
                       for a, ag in enumerate(self.agents)],
            "n_tasks": int(len(self.tasks_rc)),
            "allocation": self.assign.astype(int).tolist(),
            "makespan_s": float(self.makespan_s),
            "total_energy": self.total_energy,
            "return_to_depot": bool(self.return_to_depot),
            "matrix_s": round(self.matrix_s, 3),
            "optimise_s": round(self.optimise_s, 3),
            "exact_rounds": int(self.exact_rounds),
            "ga_run_makespans_s": ([] if self.ga is None else
                                   [float(x) for x in self.ga.run_makespans_s]),
            "infeasible_pairs": self.infeasible,
        }


# ----------------------------------------------------------------------------- inputs


def parse_team(text: str) -> list[tuple[str, int]]:
    """``"jackal:3,warthog:2"`` -> ``[("jackal", 3), ("warthog", 2)]`` (count defaults to 1)."""
    out: list[tuple[str, int]] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        name, _, count = part.partition(":")
        try:
            n = int(count) if count else 1
        except ValueError:
            raise InputError(f"team entry {part!r} must be NAME or NAME:COUNT") from None
        if n < 1 or not name:
            raise InputError(f"team entry {part!r} needs a name and a count >= 1")
        out.append((name, n))
    if not out:
        raise InputError(f"team {text!r} names no agent; write e.g. jackal:3,warthog:2")
    return out


def common_feasible_cells(planners: Mapping[str, Any]) -> np.ndarray:
    """Bool (H, W): valid, unblocked cells every agent type may stand on."""
    ok = None
    for p in planners.values():
        m = (p.inputs.valid & ~p.inputs.blocked
             & np.isin(p.inputs.landcover, p.agent.allowed_codes))
        ok = m if ok is None else ok & m
    return ok


def mutually_reachable(planners: Mapping[str, Any], seed_rc: tuple[int, int]) -> np.ndarray:
    """Bool (H, W): cells every agent type can reach from ``seed_rc`` and come back from
    (the intersection over types of the strongly connected part holding the seed), on the
    planners' current costs."""
    from planner.kernels.matrix import reachable

    out = None
    for p in planners.values():
        p.costs.ensure_all()
        h, w = p.grid.shape
        s = int(seed_rc[0]) * w + int(seed_rc[1])
        both = (reachable(p.costs.costs, h, w, s, False)
                & reachable(p.costs.costs, h, w, s, True)).reshape(h, w)
        out = both if out is None else out & both
    return out


def random_tasks(planners: Mapping[str, Any], n: int, seed: int) -> np.ndarray:
    """``n`` distinct seeded random cells ``(row, col)`` that every agent type can travel
    between both ways: inside the largest region of cells every type may stand on, and
    mutually reachable for every type (so every ordered pair has a path for every type)."""
    from scipy import ndimage

    ok = common_feasible_cells(planners)
    lab, k = ndimage.label(ok, structure=np.ones((3, 3), dtype=bool))
    if k == 0:
        raise InputError("no cell is feasible for every agent type on this map")
    sizes = np.bincount(lab.ravel())[1:]
    region = lab == 1 + int(np.argmax(sizes))
    w = next(iter(planners.values())).grid.width
    # seed the reachability at the region cell nearest its centroid
    rr, cc = np.nonzero(region)
    i = int(np.argmin((rr - rr.mean()) ** 2 + (cc - cc.mean()) ** 2))
    cells = np.flatnonzero((region & mutually_reachable(planners, (int(rr[i]), int(cc[i]))))
                           .ravel())
    if cells.size < n:
        raise InputError(f"asked for {n} random tasks, only {cells.size} cells are mutually "
                         "reachable for every agent type")
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.choice(cells, size=n, replace=False))
    return np.stack(np.divmod(pick, w), axis=1).astype(np.int64)


# ----------------------------------------------------------------------------- matrices


def mission_matrices(planners: Mapping[str, Any], agents: Sequence[MissionAgent],
                     tasks_rc: np.ndarray, *, threads: int = 2, coarsen: int = 1,
                     nearest: int = 0, progress: bool = False) -> dict[str, TravelMatrices]:
    """Travel matrices per agent type over the points (depots in agent order, then tasks).

    Per type, rows are its agents' depots and every task; columns every task and its
    agents' depots.  ``coarsen`` and ``nearest`` as in
    :func:`agents.mission.matrix.travel_matrices` (1 and 0: every entry exact).
    ``progress`` shows one tqdm bar (stderr) over all searches.
    """
    tasks_rc = np.asarray(tasks_rc, dtype=np.int64).reshape(-1, 2)
    A = len(agents)
    points = np.concatenate([np.array([ag.depot_rc for ag in agents], dtype=np.int64)
                             .reshape(-1, 2), tasks_rc])
    task_idx = np.arange(A, A + len(tasks_rc))
    types = sorted({ag.agent_type for ag in agents})
    missing = [t for t in types if t not in planners]
    if missing:
        raise InputError(f"no planner for agent types {missing}")
    jobs = {}
    for t in types:
        dep = np.array([i for i, ag in enumerate(agents) if ag.agent_type == t], dtype=np.int64)
        src = np.concatenate([dep, task_idx])
        jobs[t] = (src, np.concatenate([task_idx, dep]))
    bar = None
    if progress:
        from tqdm import tqdm

        total = sum(len(np.unique(_flat(points[s], planners[t].grid.width)))
                    for t, (s, _) in jobs.items())
        bar = tqdm(total=total, desc="travel matrices", unit="search")
    try:
        return {t: travel_matrices(planners[t], points, src, tgt, n_depots=A, threads=threads,
                                   coarsen=coarsen, nearest=nearest,
                                   progress=None if bar is None else bar.update)
                for t, (src, tgt) in jobs.items()}
    finally:
        if bar is not None:
            bar.close()


def _flat(rc: np.ndarray, w: int) -> np.ndarray:
    return rc[:, 0] * w + rc[:, 1]


def problem_arrays(matrices: Mapping[str, TravelMatrices], agents: Sequence[MissionAgent],
                   service_s: np.ndarray, *, return_to_depot: bool = False,
                   what: str = "time_s") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(travel, ret, service, feasible)`` for :func:`agents.mission.ga.solve_ga` from the
    matrices (``what`` = ``"time_s"``, or ``"cost"`` / ``"energy"`` to optimise those)."""
    A = len(agents)
    N = int(np.asarray(service_s).shape[0])
    travel = np.empty((A, N + 1, N))
    ret = np.zeros((A, N))
    for a, ag in enumerate(agents):
        M = getattr(matrices[ag.agent_type], what)
        travel[a, 0] = M[a, A:]
        travel[a, 1:] = M[A:, A:]
        if return_to_depot:
            ret[a] = M[A:, a]
    if np.isnan(travel).any() or np.isnan(ret).any():
        raise InputError("the matrices lack entries this team needs; rebuild them for the same "
                         "agents and tasks")
    feasible = np.isfinite(travel[:, 0, :]) & np.isfinite(ret)
    return travel, ret, np.asarray(service_s, dtype=np.float64), feasible


def makespan_from_matrices(matrices: Mapping[str, TravelMatrices],
                           agents: Sequence[MissionAgent], routes: Sequence[np.ndarray],
                           service_s: np.ndarray, *, return_to_depot: bool = False
                           ) -> tuple[float, np.ndarray]:
    """Recompute ``(makespan_s, agent_time_s)`` of ordered routes from the matrices alone."""
    A = len(agents)
    times = np.zeros(A)
    for a, (ag, r) in enumerate(zip(agents, routes)):
        T = matrices[ag.agent_type].time_s
        prev = a
        for j in r:
            times[a] += T[prev, A + int(j)] + float(service_s[int(j)])
            prev = A + int(j)
        if return_to_depot and len(r):
            times[a] += T[prev, a]
    return float(times.max()) if A else 0.0, times


def task_waypoints(plan: "MissionPlan", a: int) -> np.ndarray:
    """Indices into ``plan.paths[a]`` of agent ``a``'s task cells, in visiting order (the
    ``waypoints`` to keep when its route is replanned)."""
    m = plan.matrices[plan.agents[a].agent_type]
    idx, pos = [], 0
    for i, j in _legs(a, plan.routes[a], len(plan.agents), plan.return_to_depot):
        pos += max(len(m.route(i, j)) - 1, 0)
        if j >= len(plan.agents):
            idx.append(pos)
    return np.asarray(idx, dtype=np.int64)


def _legs(a: int, route: np.ndarray, n_agents: int, return_to_depot: bool
          ) -> list[tuple[int, int]]:
    """Point pairs (matrix indices) of agent ``a``'s legs along its ordered tasks."""
    stops = [a] + [n_agents + int(j) for j in route]
    if return_to_depot and len(route):
        stops.append(a)
    return list(zip(stops[:-1], stops[1:]))


def _stitch(m: TravelMatrices, legs: list[tuple[int, int]]) -> np.ndarray:
    parts = []
    for n, (i, j) in enumerate(legs):
        cells = m.route(i, j)
        parts.append(cells if n == 0 else cells[1:])
    return np.concatenate(parts) if parts else np.zeros((0, 2), dtype=np.int64)


# ----------------------------------------------------------------------------- allocate


#: most rounds of "make the plan's legs exact, re-optimise locally" after approximate matrices
MAX_EXACT_ROUNDS = 25


def allocate(planners: Mapping[str, Any], agents: Sequence[MissionAgent], tasks_rc: np.ndarray,
             *, service_s: float | np.ndarray = 0.0, return_to_depot: bool = False,
             config: GAConfig | None = None, threads: int = 2, coarsen: int = 1,
             nearest: int = 0, progress: bool = False,
             matrices: Mapping[str, TravelMatrices] | None = None) -> MissionPlan:
    """Plan a mission: matrices (unless given), GA allocation, stitched routes.

    ``planners`` maps agent type -> :class:`planner.Planner` for that type; ``tasks_rc`` is
    ``(N, 2)`` cells; ``service_s`` a scalar or one value per task.  ``coarsen`` > 1 (a
    coarser search grid) or ``nearest`` = K > 0 (exact entries to each point's K nearest
    targets, chains of them beyond) build cheaper matrices whose other entries are real
    routes at or above the optimum.  Then, whenever the plan uses an inexact leg, those legs
    are made exact (:func:`agents.mission.matrix.refine_pairs`) and the plan re-optimised
    by local search on the updated matrices, until every leg it uses is exact: the plan's
    routes, times and makespan are always those of cost-optimal legs (``matrix_s`` includes
    the refinement).  Raises ``InputError`` for an empty team, a task no agent can reach or
    cells off the map.
    """
    agents = list(agents)
    if not agents:
        raise InputError("a mission needs at least one agent")
    tasks_rc = np.asarray(tasks_rc, dtype=np.int64).reshape(-1, 2)
    N = len(tasks_rc)
    if N == 0:
        raise InputError("a mission needs at least one task")
    service = np.broadcast_to(np.asarray(service_s, dtype=np.float64), (N,)).copy()
    if (service < 0).any() or not np.isfinite(service).all():
        raise InputError("service times must be finite and >= 0 seconds")
    t0 = time.perf_counter()
    if matrices is None:
        matrices = mission_matrices(planners, agents, tasks_rc, threads=threads,
                                    coarsen=coarsen, nearest=nearest, progress=progress)
    matrices = dict(matrices)
    t1 = time.perf_counter()
    arrays = problem_arrays(matrices, agents, service, return_to_depot=return_to_depot)
    _check_servable(planners, agents, tasks_rc, arrays[3])
    ga = solve_ga(*arrays, config)
    t2 = time.perf_counter()
    A = len(agents)
    assign, order = ga.assign, np.concatenate(ga.routes).astype(np.int64)
    rounds, ls_s = 0, 0.0
    while True:
        routes = _routes(assign, order, A)
        todo = _inexact_legs(matrices, agents, routes, return_to_depot)
        if not todo:
            break
        if rounds >= MAX_EXACT_ROUNDS:
            raise InputError(f"the plan still used inexact legs after {rounds} rounds; use "
                             "exact matrices (coarsen=1, nearest=0)")
        for t, pairs in todo.items():
            matrices[t] = refine_pairs(planners[t], matrices[t], pairs, threads=threads)
        rounds += 1
        ts = time.perf_counter()
        arrays = problem_arrays(matrices, agents, service, return_to_depot=return_to_depot)
        assign, order = improve(assign, order, *arrays)
        ls_s += time.perf_counter() - ts
    routes = _routes(assign, order, A)
    agent_time = evaluate(assign, order, *arrays[:3])
    makespan = float(agent_time.max())
    t3 = time.perf_counter()
    legs_of = [_legs(a, r, A, return_to_depot) for a, r in enumerate(routes)]
    paths, energy, length = [], np.zeros(A), np.zeros(A)
    for a, (ag, r) in enumerate(zip(agents, routes)):
        m = matrices[ag.agent_type]
        legs = legs_of[a]
        energy[a] = sum(m.energy[i, j] for i, j in legs)
        length[a] = sum(m.length_m[i, j] for i, j in legs)
        paths.append(_stitch(m, legs) if legs else np.array([ag.depot_rc], dtype=np.int64))
    infeasible = [{"agent_type": t, "from": int(i), "to": int(j)}
                  for t, m in matrices.items() for i, j in m.infeasible_pairs()]
    return MissionPlan(agents=agents, tasks_rc=tasks_rc, service_s=service,
                       return_to_depot=return_to_depot, matrices=matrices,
                       assign=assign, routes=routes, agent_time_s=agent_time,
                       agent_energy=energy, agent_length_m=length, makespan_s=makespan,
                       paths=paths, ga=ga, matrix_s=(t1 - t0) + (t3 - t2) - ls_s,
                       optimise_s=(t2 - t1) + ls_s, infeasible=infeasible,
                       exact_rounds=rounds)


def _check_servable(planners: Mapping[str, Any], agents: Sequence[MissionAgent],
                    tasks_rc: np.ndarray, feasible: np.ndarray) -> None:
    """Raise ``InputError`` naming, for each task no agent can serve, why each agent type
    cannot (the endpoint's status message, or no path from its depots)."""
    orphans = np.flatnonzero(~feasible.any(axis=0))
    if orphans.size == 0:
        return
    lines = []
    for j in orphans.tolist():
        rc = (int(tasks_rc[j, 0]), int(tasks_rc[j, 1]))
        why = []
        for t in sorted({ag.agent_type for ag in agents}):
            bad = planners[t].check_endpoint(rc, "goal")
            why.append(f"{t}: {bad.message}" if bad is not None
                       else f"{t}: no path from its depots")
        lines.append(f"task {j} at cell {rc} cannot be served ({'; '.join(why)})")
    raise InputError("; ".join(lines) + "; move those tasks or add an agent type that can "
                     "reach them")


def _routes(assign: np.ndarray, order: np.ndarray, n_agents: int) -> list[np.ndarray]:
    from .ga import routes_of

    return routes_of(assign, order, n_agents)


def _inexact_legs(matrices: Mapping[str, TravelMatrices], agents: Sequence[MissionAgent],
                  routes: Sequence[np.ndarray], return_to_depot: bool
                  ) -> dict[str, list[tuple[int, int]]]:
    """Per agent type, the legs of the plan whose matrix entry is not exact."""
    out: dict[str, list[tuple[int, int]]] = {}
    for a, (ag, r) in enumerate(zip(agents, routes)):
        m = matrices[ag.agent_type]
        for i, j in _legs(a, r, len(agents), return_to_depot):
            if not m.is_exact(i, j):
                out.setdefault(ag.agent_type, []).append((i, j))
    return out


# ----------------------------------------------------------------------------- replanning


def replan_remaining(planner: Any, route_cells: np.ndarray, position_index: int,
                     change_set: Any, *, waypoints: Sequence[int] = ()) -> np.ndarray | None:
    """Replan the rest of a route after ``change_set``, or return None if it does not touch
    the GSNodes ahead.

    ``route_cells`` is ``(n, 2)``; the agent stands at ``route_cells[position_index]``.
    ``waypoints`` are indices into ``route_cells`` after the position that must still be
    visited (task cells of a multi-task route); the route's last cell is always kept.  The
    planner is brought to the change set's seq first (applied if it is the next one).
    Returns the new cells from the position to the end, or an empty ``(0, 2)`` array when
    no path exists any more.  Raises ``InputError`` for a position off the route or a change
    set the planner cannot apply in order.
    """
    cells = np.asarray(route_cells, dtype=np.int64).reshape(-1, 2)
    if not 0 <= position_index < len(cells):
        raise InputError(f"position_index {position_index} is outside the route of "
                         f"{len(cells)} cells")
    if planner.seq < change_set.seq:
        planner.apply(change_set)  # raises InputError when not the next seq
    ahead = cells[position_index:]
    node_of_cell = planner.snapshot.hierarchy.node_of_cell
    nodes = np.unique(node_of_cell[ahead[:, 0], ahead[:, 1]])
    if not np.isin(nodes, change_set.affected_nodes()).any():
        return None
    return replan_route(planner, cells, position_index, waypoints)[0]


def replan_route(planner: Any, route_cells: np.ndarray, position_index: int,
                 waypoints: Sequence[int] = ()) -> tuple[np.ndarray, np.ndarray]:
    """Plan again from ``route_cells[position_index]`` through the waypoints still ahead
    (indices into ``route_cells``, e.g. task cells) to the route's last cell, on the
    planner's current state.

    Returns ``(cells, waypoints)``: the new cells from the position to the end and the
    indices of the kept waypoints in them (the last cell included only if it was a
    waypoint); ``cells`` is empty ``(0, 2)`` when some leg has no path any more.  Raises
    ``InputError`` for a position off the route.
    """
    cells = np.asarray(route_cells, dtype=np.int64).reshape(-1, 2)
    if not 0 <= position_index < len(cells):
        raise InputError(f"position_index {position_index} is outside the route of "
                         f"{len(cells)} cells")
    last = len(cells) - 1
    wanted = {int(i) for i in waypoints if position_index < int(i) <= last}
    keep = sorted(wanted | {last})
    here = tuple(int(x) for x in cells[position_index])
    parts: list[np.ndarray] = [np.array([here], dtype=np.int64)]
    n_cells = 1
    new_wp: list[int] = []
    for i in keep:
        goal = tuple(int(x) for x in cells[i])
        if goal != here:
            path = planner.query(here, goal)
            if not path.feasible:
                return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.int64)
            parts.append(path.cells[1:])
            n_cells += len(path.cells) - 1
            here = goal
        if i in wanted:
            new_wp.append(n_cells - 1)
    return np.concatenate(parts), np.asarray(new_wp, dtype=np.int64)
