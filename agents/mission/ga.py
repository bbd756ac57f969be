"""Elitist genetic algorithm for the heterogeneous min-max multiple TSP (numba, ``cache=True``).

Problem arrays (built by :func:`agents.mission.plan.problem_arrays`), ``A`` agents, ``N`` tasks:

- ``travel`` (A, N + 1, N) float64: ``travel[a, 0, j]`` from agent ``a``'s depot to task ``j``,
  ``travel[a, 1 + i, j]`` from task ``i`` to task ``j`` (seconds; ``+inf`` = no path);
- ``ret`` (A, N): back from task ``j`` to the depot (all zeros: no return leg);
- ``service`` (N,): seconds spent at each task;
- ``feasible`` (A, N) bool: agent ``a`` may take task ``j``.

An agent's completion time is its travel plus service along its ordered tasks (0 for an agent
with none); the objective is the makespan ``max_a T_a``, ties broken by the sum of the ``T_a``.

Chromosome: an agent per task (always a feasible one) and a task order; agent ``a`` visits its
tasks in that order.  Per generation: the elite (``ceil(elite * pop)``, at least one) survives;
the rest are children of binary-tournament parents, crossed with probability ``crossover``
(uniform on agents, order crossover OX on the order) and mutated with probability ``mutation``
(one of: move a task to another feasible agent, swap two tasks in the order, reverse a stretch
of the order).  ``local_search`` improves each run's final best by first-improvement moves
(relocate a task to any position of any feasible agent, swap two tasks between agents,
reverse a stretch of one route) until none improves the (makespan, sum) pair.  With
``greedy_seed`` one initial individual per run is built by cheapest insertion (tasks in a random
order per run) rather than at random.  With
``ls_every = k`` the generation's best is also improved every ``k`` iterations (a memetic
step: the improved individual stays in the population and breeds).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from hophy_store.errors import InputError

__all__ = ["GAConfig", "GAResult", "solve_ga", "evaluate", "routes_of", "improve"]

_EPS = 1e-9


@dataclass(frozen=True)
class GAConfig:
    """GA settings; defaults are the paper's (population 50, 100 iterations, elite 0.01,
    crossover 0.5, mutation 0.1, 10 seeded runs)."""

    population: int = 50
    iterations: int = 100
    elite: float = 0.01
    crossover: float = 0.5
    mutation: float = 0.1
    runs: int = 10
    seed: int = 0
    local_search: bool = True
    #: also improve the best individual by local search every this many iterations (0: only
    #: each run's final best); the improved individual replaces it in the population
    ls_every: int = 10
    #: one individual of each run's initial population is built by greedy insertion (tasks
    #: in a random order per run) instead of at random
    greedy_seed: bool = True
    #: rounds of iterated local search on each run's final best (ruin and recreate of
    #: ``ils_size`` neighbouring tasks, then descent); 0: one descent only
    ils_rounds: int = 300
    ils_size: int = 5

    def __post_init__(self) -> None:
        if self.ils_rounds < 0 or self.ils_size < 1:
            raise InputError(f"ils_rounds must be >= 0 and ils_size >= 1, got "
                             f"{self.ils_rounds}, {self.ils_size}")
        if self.population < 2:
            raise InputError(f"population must be >= 2, got {self.population}")
        if self.ls_every < 0:
            raise InputError(f"ls_every must be >= 0, got {self.ls_every}")
        if self.iterations < 0 or self.runs < 1:
            raise InputError(f"iterations must be >= 0 and runs >= 1, got {self.iterations}, "
                             f"{self.runs}")
        for name in ("elite", "crossover", "mutation"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise InputError(f"{name} must be a probability in [0, 1], got {v}")

    @property
    def n_elite(self) -> int:
        return max(1, min(self.population - 1, math.ceil(self.elite * self.population)))


@dataclass(frozen=True, eq=False)
class GAResult:
    """Best solution over all runs: ``assign[j]`` agent of task ``j``, ``routes[a]`` the
    ordered task indices of agent ``a``; ``run_makespans_s`` the best of each run."""

    assign: np.ndarray
    routes: list[np.ndarray]
    makespan_s: float
    agent_time_s: np.ndarray
    run_makespans_s: np.ndarray
    seconds: float
    history_s: np.ndarray = field(repr=False)  # best makespan per iteration of the best run


# ----------------------------------------------------------------------------- evaluation


@njit(cache=True)
def _agent_times(assign, order, travel, ret, service, n_agents):
    t = np.zeros(n_agents)
    last = np.full(n_agents, -1, dtype=np.int64)
    for p in range(order.shape[0]):
        j = order[p]
        a = assign[j]
        t[a] += travel[a, last[a] + 1, j] + service[j]
        last[a] = j
    for a in range(n_agents):
        if last[a] >= 0:
            t[a] += ret[a, last[a]]
    return t


@njit(cache=True)
def _score(t):
    return t.max(), t.sum()


@njit(cache=True)
def _better(m1, s1, m2, s2):
    """(m1, s1) strictly better than (m2, s2), lexicographically with a tolerance."""
    tm = _EPS * max(1.0, abs(m2)) if m2 < np.inf else 0.0
    if m1 < m2 - tm:
        return True
    if m1 <= m2 + tm:
        ts = _EPS * max(1.0, abs(s2)) if s2 < np.inf else 0.0
        return s1 < s2 - ts
    return False


@njit(cache=True)
def _route_time(a, route, n, travel, ret, service):
    if n == 0:
        return 0.0
    t = travel[a, 0, route[0]] + service[route[0]]
    for i in range(1, n):
        t += travel[a, route[i - 1] + 1, route[i]] + service[route[i]]
    return t + ret[a, route[n - 1]]


# ----------------------------------------------------------------------------- local search


@njit(cache=True)
def _to_routes(assign, order, n_agents):
    n = order.shape[0]
    routes = np.empty((n_agents, n), dtype=np.int64)
    lens = np.zeros(n_agents, dtype=np.int64)
    for p in range(n):
        j = order[p]
        a = assign[j]
        routes[a, lens[a]] = j
        lens[a] += 1
    return routes, lens


@njit(cache=True)
def _from_routes(routes, lens, n_tasks):
    assign = np.empty(n_tasks, dtype=np.int64)
    order = np.empty(n_tasks, dtype=np.int64)
    p = 0
    for a in range(routes.shape[0]):
        for i in range(lens[a]):
            assign[routes[a, i]] = a
            order[p] = routes[a, i]
            p += 1
    return assign, order


@njit(cache=True)
def _max_except(t, a, b):
    m = 0.0
    for k in range(t.shape[0]):
        if k != a and k != b and t[k] > m:
            m = t[k]
    return m


@njit(cache=True)
def _try_relocate(routes, lens, t, travel, ret, service, feasible):
    A = routes.shape[0]
    cur_m, cur_s = _score(t)
    buf_a = np.empty(routes.shape[1], dtype=np.int64)
    buf_b = np.empty(routes.shape[1], dtype=np.int64)
    for a in range(A):
        for p in range(lens[a]):
            j = routes[a, p]
            # route a without j
            na = 0
            for i in range(lens[a]):
                if i != p:
                    buf_a[na] = routes[a, i]
                    na += 1
            ta = _route_time(a, buf_a, na, travel, ret, service)
            for b in range(A):
                if not feasible[b, j]:
                    continue
                if b == a:
                    nb_max = na
                else:
                    nb_max = lens[b]
                for q in range(nb_max + 1):
                    if b == a and q == p:
                        continue
                    src = buf_a if b == a else routes[b]
                    nb = 0
                    for i in range(nb_max + 1):
                        if i == q:
                            buf_b[nb] = j
                            nb += 1
                        if i < nb_max:
                            buf_b[nb] = src[i]
                            nb += 1
                    tb = _route_time(b, buf_b, nb, travel, ret, service)
                    if b == a:
                        other = _max_except(t, a, a)
                        m = max(other, tb)
                        s = cur_s - t[a] + tb
                    else:
                        other = _max_except(t, a, b)
                        m = max(other, max(ta, tb))
                        s = cur_s - t[a] - t[b] + ta + tb
                    if _better(m, s, cur_m, cur_s):
                        if b == a:
                            for i in range(nb):
                                routes[a, i] = buf_b[i]
                            t[a] = tb
                        else:
                            for i in range(na):
                                routes[a, i] = buf_a[i]
                            lens[a] = na
                            for i in range(nb):
                                routes[b, i] = buf_b[i]
                            lens[b] = nb
                            t[a] = ta
                            t[b] = tb
                        return True
    return False


@njit(cache=True)
def _try_swap(routes, lens, t, travel, ret, service, feasible):
    A = routes.shape[0]
    cur_m, cur_s = _score(t)
    for a in range(A):
        for b in range(a + 1, A):
            for p in range(lens[a]):
                for q in range(lens[b]):
                    j = routes[a, p]
                    k = routes[b, q]
                    if not (feasible[b, j] and feasible[a, k]):
                        continue
                    routes[a, p] = k
                    routes[b, q] = j
                    ta = _route_time(a, routes[a], lens[a], travel, ret, service)
                    tb = _route_time(b, routes[b], lens[b], travel, ret, service)
                    m = max(_max_except(t, a, b), max(ta, tb))
                    s = cur_s - t[a] - t[b] + ta + tb
                    if _better(m, s, cur_m, cur_s):
                        t[a] = ta
                        t[b] = tb
                        return True
                    routes[a, p] = j
                    routes[b, q] = k
    return False


@njit(cache=True)
def _try_reverse(routes, lens, t, travel, ret, service):
    A = routes.shape[0]
    cur_m, cur_s = _score(t)
    for a in range(A):
        n = lens[a]
        for i in range(n - 1):
            for k in range(i + 1, n):
                routes[a, i:k + 1] = routes[a, i:k + 1][::-1].copy()
                ta = _route_time(a, routes[a], n, travel, ret, service)
                m = max(_max_except(t, a, a), ta)
                s = cur_s - t[a] + ta
                if _better(m, s, cur_m, cur_s):
                    t[a] = ta
                    return True
                routes[a, i:k + 1] = routes[a, i:k + 1][::-1].copy()
    return False


@njit(cache=True)
def _descend(routes, lens, t, travel, ret, service, feasible):
    """First-improvement descent on routes in place until no move improves."""
    for _ in range(100000):
        if _try_relocate(routes, lens, t, travel, ret, service, feasible):
            continue
        if _try_swap(routes, lens, t, travel, ret, service, feasible):
            continue
        if _try_reverse(routes, lens, t, travel, ret, service):
            continue
        break


@njit(cache=True)
def _routes_and_times(assign, order, travel, ret, service):
    """Per-agent routes (padded rows), their lengths and completion times."""
    A = travel.shape[0]
    routes, lens = _to_routes(assign, order, A)
    t = np.zeros(A)
    for a in range(A):
        t[a] = _route_time(a, routes[a], lens[a], travel, ret, service)
    return routes, lens, t


@njit(cache=True)
def _local_search(assign, order, travel, ret, service, feasible):
    routes, lens, t = _routes_and_times(assign, order, travel, ret, service)
    _descend(routes, lens, t, travel, ret, service, feasible)
    return _from_routes(routes, lens, order.shape[0])


@njit(cache=True)
def _insert_best(routes, lens, t, j, travel, ret, service, feasible, buf, best_buf):
    """Insert task ``j`` where the (makespan, sum) pair grows least (in place)."""
    A = routes.shape[0]
    bm = np.inf
    bs = np.inf
    ba = -1
    bt = 0.0
    total = t.sum()
    for a in range(A):
        if not feasible[a, j]:
            continue
        n = lens[a]
        other = _max_except(t, a, a)
        for q in range(n + 1):
            k = 0
            for i in range(n + 1):
                if i == q:
                    buf[k] = j
                    k += 1
                if i < n:
                    buf[k] = routes[a, i]
                    k += 1
            ta = _route_time(a, buf, n + 1, travel, ret, service)
            m = max(other, ta)
            s = total - t[a] + ta
            if ba < 0 or _better(m, s, bm, bs):
                bm, bs, ba, bt = m, s, a, ta
                best_buf[:n + 1] = buf[:n + 1]
    routes[ba, :lens[ba] + 1] = best_buf[:lens[ba] + 1]
    lens[ba] += 1
    t[ba] = bt


@njit(cache=True)
def _ruin_recreate(routes, lens, t, k, travel, ret, service, feasible):
    """Remove ``k`` tasks (a random one and its nearest by travel time, so a neighbourhood
    is rebuilt) and reinsert them one by one at their cheapest position."""
    A = routes.shape[0]
    N = service.shape[0]
    seed_task = np.random.randint(N)
    near = np.empty(N)
    for j in range(N):
        near[j] = travel[0, 1 + seed_task, j] + travel[0, 1 + j, seed_task]
    near[seed_task] = -1.0
    picked = np.argsort(near)[:k]
    gone = np.zeros(N, dtype=np.bool_)
    for j in picked:
        gone[j] = True
    for a in range(A):
        n = 0
        for i in range(lens[a]):
            if not gone[routes[a, i]]:
                routes[a, n] = routes[a, i]
                n += 1
        lens[a] = n
        t[a] = _route_time(a, routes[a], n, travel, ret, service)
    buf = np.empty(N, dtype=np.int64)
    best_buf = np.empty(N, dtype=np.int64)
    for j in np.random.permutation(picked):
        _insert_best(routes, lens, t, j, travel, ret, service, feasible, buf, best_buf)


@njit(cache=True)
def _ils(assign, order, travel, ret, service, feasible, rounds, k):
    """Iterated local search: ``rounds`` of ruin-and-recreate of ``k`` neighbouring tasks
    followed by descent, accepting a result that is not worse; returns the best seen."""
    N = service.shape[0]
    routes, lens, t = _routes_and_times(assign, order, travel, ret, service)
    _descend(routes, lens, t, travel, ret, service, feasible)
    best_r = routes.copy()
    best_l = lens.copy()
    bm, bs = _score(t)
    cur_r = routes.copy()
    cur_l = lens.copy()
    cur_t = t.copy()
    kk = min(k, N)
    for _ in range(rounds):
        routes[:] = cur_r
        lens[:] = cur_l
        t[:] = cur_t
        _ruin_recreate(routes, lens, t, kk, travel, ret, service, feasible)
        _descend(routes, lens, t, travel, ret, service, feasible)
        m, s = _score(t)
        cm, cs = _score(cur_t)
        if not _better(cm, cs, m, s):
            cur_r[:] = routes
            cur_l[:] = lens
            cur_t[:] = t
            if _better(m, s, bm, bs):
                best_r[:] = routes
                best_l[:] = lens
                bm, bs = m, s
    return _from_routes(best_r, best_l, N)


# ----------------------------------------------------------------------------- greedy seed


@njit(cache=True)
def _greedy_insertion(travel, ret, service, feasible, order_in):
    """Insert tasks (in ``order_in``) one by one where the (makespan, sum) pair grows least."""
    A = travel.shape[0]
    N = service.shape[0]
    routes = np.empty((A, N), dtype=np.int64)
    lens = np.zeros(A, dtype=np.int64)
    t = np.zeros(A)
    buf = np.empty(N, dtype=np.int64)
    best_buf = np.empty(N, dtype=np.int64)
    for p in range(N):
        _insert_best(routes, lens, t, order_in[p], travel, ret, service, feasible, buf, best_buf)
    return _from_routes(routes, lens, N)


# ----------------------------------------------------------------------------- GA


@njit(cache=True)
def _random_feasible(feasible, j):
    A = feasible.shape[0]
    n = 0
    for a in range(A):
        if feasible[a, j]:
            n += 1
    pick = np.random.randint(n)
    for a in range(A):
        if feasible[a, j]:
            if pick == 0:
                return a
            pick -= 1
    return -1


@njit(cache=True)
def _ox(p1, p2):
    n = p1.shape[0]
    child = np.full(n, -1, dtype=np.int64)
    if n < 2:
        return p1.copy()
    i = np.random.randint(n)
    k = np.random.randint(n)
    if i > k:
        i, k = k, i
    used = np.zeros(n, dtype=np.bool_)
    for p in range(i, k + 1):
        child[p] = p1[p]
        used[p1[p]] = True
    pos = (k + 1) % n
    for q in range(n):
        g = p2[(k + 1 + q) % n]
        if not used[g]:
            child[pos] = g
            used[g] = True
            pos = (pos + 1) % n
    return child


@njit(cache=True)
def _mutate(assign, order, feasible):
    n = order.shape[0]
    op = np.random.randint(3)
    if op == 0:
        j = np.random.randint(n)
        assign[j] = _random_feasible(feasible, j)
    elif n >= 2:
        i = np.random.randint(n)
        k = np.random.randint(n)
        if i > k:
            i, k = k, i
        if op == 1:
            order[i], order[k] = order[k], order[i]
        else:
            order[i:k + 1] = order[i:k + 1][::-1].copy()


@njit(cache=True)
def _tournament(ms, ss):
    a = np.random.randint(ms.shape[0])
    b = np.random.randint(ms.shape[0])
    return a if _better(ms[a], ss[a], ms[b], ss[b]) or a == b else b


@njit(cache=True)
def _ga_run(travel, ret, service, feasible, pop, iters, n_elite, p_cx, p_mut, seed, ls,
            ls_every, seeded, ils_rounds, ils_size):
    np.random.seed(seed)
    A = travel.shape[0]
    N = service.shape[0]
    assigns = np.empty((pop, N), dtype=np.int64)
    orders = np.empty((pop, N), dtype=np.int64)
    ms = np.empty(pop)
    ss = np.empty(pop)
    for i in range(pop):
        for j in range(N):
            assigns[i, j] = _random_feasible(feasible, j)
        orders[i] = np.random.permutation(N)
        if i == 0 and seeded:
            assigns[0], orders[0] = _greedy_insertion(travel, ret, service, feasible, orders[0])
        ms[i], ss[i] = _score(_agent_times(assigns[i], orders[i], travel, ret, service, A))
    history = np.empty(iters + 1)
    new_a = np.empty_like(assigns)
    new_o = np.empty_like(orders)
    new_m = np.empty(pop)
    new_s = np.empty(pop)
    for it in range(iters + 1):
        # rank: elite first (selection of the n_elite best by the lexicographic order)
        idx = np.arange(pop)
        for e in range(n_elite):
            best = e
            for k in range(e + 1, pop):
                if _better(ms[idx[k]], ss[idx[k]], ms[idx[best]], ss[idx[best]]):
                    best = k
            idx[e], idx[best] = idx[best], idx[e]
        if ls and ls_every > 0 and it > 0 and it % ls_every == 0:
            b = idx[0]
            assigns[b], orders[b] = _local_search(assigns[b], orders[b], travel, ret, service,
                                                  feasible)
            ms[b], ss[b] = _score(_agent_times(assigns[b], orders[b], travel, ret, service, A))
        history[it] = ms[idx[0]]
        if it == iters:
            break
        for e in range(n_elite):
            new_a[e] = assigns[idx[e]]
            new_o[e] = orders[idx[e]]
            new_m[e] = ms[idx[e]]
            new_s[e] = ss[idx[e]]
        for c in range(n_elite, pop):
            p1 = _tournament(ms, ss)
            p2 = _tournament(ms, ss)
            if np.random.random() < p_cx:
                for j in range(N):
                    new_a[c, j] = assigns[p1, j] if np.random.random() < 0.5 else assigns[p2, j]
                new_o[c] = _ox(orders[p1], orders[p2])
            else:
                new_a[c] = assigns[p1]
                new_o[c] = orders[p1]
            if np.random.random() < p_mut:
                _mutate(new_a[c], new_o[c], feasible)
            new_m[c], new_s[c] = _score(_agent_times(new_a[c], new_o[c], travel, ret, service, A))
        assigns, new_a = new_a, assigns
        orders, new_o = new_o, orders
        ms, new_m = new_m, ms
        ss, new_s = new_s, ss
    b = idx[0]
    best_a = assigns[b].copy()
    best_o = orders[b].copy()
    if ls:
        if ils_rounds > 0:
            best_a, best_o = _ils(best_a, best_o, travel, ret, service, feasible, ils_rounds,
                                  ils_size)
        else:
            best_a, best_o = _local_search(best_a, best_o, travel, ret, service, feasible)
    return best_a, best_o, history


# ----------------------------------------------------------------------------- public API


def _check_problem(travel: np.ndarray, ret: np.ndarray, service: np.ndarray,
                   feasible: np.ndarray) -> None:
    A, n1, N = travel.shape
    if n1 != N + 1 or ret.shape != (A, N) or service.shape != (N,) or feasible.shape != (A, N):
        raise InputError(f"problem arrays disagree: travel {travel.shape}, ret {ret.shape}, "
                         f"service {service.shape}, feasible {feasible.shape}")
    if N == 0 or A == 0:
        raise InputError("a mission needs at least one agent and one task")
    orphan = np.flatnonzero(~feasible.any(axis=0))
    if orphan.size:
        raise InputError(f"tasks {orphan.tolist()} cannot be reached by any agent; move them or "
                         "add an agent type that can reach them")


def evaluate(assign: np.ndarray, order: np.ndarray, travel: np.ndarray, ret: np.ndarray,
             service: np.ndarray) -> np.ndarray:
    """Completion time (s) of each agent for a chromosome (``assign``, ``order``)."""
    return _agent_times(np.asarray(assign, np.int64), np.asarray(order, np.int64),
                        travel, ret, service, travel.shape[0])


def routes_of(assign: np.ndarray, order: np.ndarray, n_agents: int) -> list[np.ndarray]:
    """Ordered task indices per agent."""
    routes, lens = _to_routes(np.asarray(assign, np.int64), np.asarray(order, np.int64), n_agents)
    return [routes[a, :lens[a]].copy() for a in range(n_agents)]


def improve(assign: np.ndarray, order: np.ndarray, travel: np.ndarray, ret: np.ndarray,
            service: np.ndarray, feasible: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The GA's local search from one chromosome: ``(assign, order)`` at a local optimum of
    the (makespan, sum) pair (relocate, swap between agents, reverse a stretch)."""
    travel = np.ascontiguousarray(travel, dtype=np.float64)
    ret = np.ascontiguousarray(ret, dtype=np.float64)
    service = np.ascontiguousarray(service, dtype=np.float64)
    feasible = np.ascontiguousarray(feasible, dtype=np.bool_)
    _check_problem(travel, ret, service, feasible)
    return _local_search(np.asarray(assign, np.int64).copy(), np.asarray(order, np.int64).copy(),
                         travel, ret, service, feasible)


def solve_ga(travel: np.ndarray, ret: np.ndarray, service: np.ndarray, feasible: np.ndarray,
             config: GAConfig | None = None) -> GAResult:
    """Run ``config.runs`` seeded GA runs (seeds ``seed .. seed + runs - 1``) and keep the
    best.  Infeasible assignments are never produced.  Raises ``InputError`` for a task no
    agent can take or inconsistent arrays."""
    cfg = config or GAConfig()
    travel = np.ascontiguousarray(travel, dtype=np.float64)
    ret = np.ascontiguousarray(ret, dtype=np.float64)
    service = np.ascontiguousarray(service, dtype=np.float64)
    feasible = np.ascontiguousarray(feasible, dtype=np.bool_)
    _check_problem(travel, ret, service, feasible)
    t0 = time.perf_counter()
    A = travel.shape[0]
    best = None
    per_run = []
    for r in range(cfg.runs):
        a, o, hist = _ga_run(travel, ret, service, feasible, cfg.population, cfg.iterations,
                             cfg.n_elite, cfg.crossover, cfg.mutation, cfg.seed + r,
                             cfg.local_search, cfg.ls_every, cfg.greedy_seed, cfg.ils_rounds,
                             cfg.ils_size)
        t = _agent_times(a, o, travel, ret, service, A)
        m, s = float(t.max()), float(t.sum())
        per_run.append(m)
        if best is None or _better(m, s, best[0], best[1]):
            best = (m, s, a, o, t, hist)
    m, _, a, o, t, hist = best
    return GAResult(assign=a, routes=routes_of(a, o, A), makespan_s=m, agent_time_s=t,
                    run_makespans_s=np.asarray(per_run), seconds=time.perf_counter() - t0,
                    history_s=hist)
