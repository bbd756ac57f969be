"""Exact heterogeneous min-max mTSP for tiny instances (the GA's test oracle).

Two dynamic programmes over task subsets, with the problem arrays of :mod:`agents.mission.ga`:

1. per agent, Held-Karp: ``f_a(S)`` = least completion time of agent ``a`` visiting exactly
   the tasks in ``S`` (any order, from its depot, with the return leg if ``ret`` has one);
2. over agents: ``F_k(S) = min over T ⊆ S of max(F_{k-1}(S \\ T), f_k(T))`` (3^N subsets
   pairs per agent).

Ties in the makespan are broken by the sum of completion times, as in the GA.  Cost grows as
``A * 3**N + A * 2**N * N**2``: fine up to about 12 tasks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hophy_store.errors import InputError

__all__ = ["ExactResult", "solve_exact", "MAX_EXACT_TASKS"]

MAX_EXACT_TASKS = 12


@dataclass(frozen=True, eq=False)
class ExactResult:
    """Optimal makespan, the agents' completion times and their ordered tasks."""

    makespan_s: float
    agent_time_s: np.ndarray
    routes: list[np.ndarray]


def _better(m1: float, s1: float, m2: float, s2: float) -> bool:
    """(m1, s1) lexicographically better than (m2, s2), with the GA's relative tolerance."""
    tm = 1e-9 * max(1.0, abs(m2)) if np.isfinite(m2) else 0.0
    if m1 < m2 - tm:
        return True
    return bool(m1 <= m2 + tm and s1 < s2)


def _held_karp(a: int, travel: np.ndarray, ret: np.ndarray, service: np.ndarray,
               feasible: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(best[S], last_table)``: agent ``a``'s least time over subset ``S`` and the DP table
    ``g[S, j]`` (ending at ``j``) for reconstructing the order."""
    N = service.shape[0]
    full = 1 << N
    g = np.full((full, N), np.inf)
    for j in range(N):
        if feasible[a, j]:
            g[1 << j, j] = travel[a, 0, j] + service[j]
    for S in range(1, full):
        row = g[S]
        if not np.isfinite(row).any():
            continue
        for j in np.flatnonzero(np.isfinite(row)):
            for k in range(N):
                if S & (1 << k) or not feasible[a, k]:
                    continue
                v = row[j] + travel[a, j + 1, k] + service[k]
                if v < g[S | (1 << k), k]:
                    g[S | (1 << k), k] = v
    best = np.full(full, np.inf)
    best[0] = 0.0
    for S in range(1, full):
        best[S] = np.min(g[S] + ret[a])
    return best, g


def _order(S: int, a: int, g: np.ndarray, travel: np.ndarray, ret: np.ndarray,
           service: np.ndarray) -> np.ndarray:
    if S == 0:
        return np.zeros(0, dtype=np.int64)
    j = int(np.argmin(g[S] + ret[a]))
    seq = [j]
    while S != (1 << j):
        prev = S & ~(1 << j)
        cand = g[prev] + travel[a, 1:, j] + service[j]
        i = int(np.argmin(np.where(np.isfinite(g[prev]), cand, np.inf)))
        S, j = prev, i
        seq.append(j)
    return np.array(seq[::-1], dtype=np.int64)


def solve_exact(travel: np.ndarray, ret: np.ndarray, service: np.ndarray,
                feasible: np.ndarray) -> ExactResult:
    """Optimal (makespan, sum) solution; raises ``InputError`` above ``MAX_EXACT_TASKS`` tasks
    or when no feasible allocation exists."""
    A, _, N = travel.shape
    if N > MAX_EXACT_TASKS:
        raise InputError(f"the exact solver handles at most {MAX_EXACT_TASKS} tasks, got {N}; "
                         "use solve_ga")
    feasible = np.asarray(feasible, dtype=bool)
    tables = [_held_karp(a, travel, ret, service, feasible) for a in range(A)]
    full = 1 << N
    # F[S] = (makespan, sum) of the best split of S among agents 0..k
    Fm = tables[0][0].copy()
    Fs = tables[0][0].copy()
    choice = [np.arange(full)]  # choice[k][S]: subset given to agent k
    for k in range(1, A):
        fk = tables[k][0]
        Gm = np.full(full, np.inf)
        Gs = np.full(full, np.inf)
        ch = np.zeros(full, dtype=np.int64)
        for S in range(full):
            T = S
            while True:
                rest = S & ~T
                m = max(Fm[rest], fk[T])
                s = Fs[rest] + fk[T]
                if _better(m, s, Gm[S], Gs[S]):
                    Gm[S], Gs[S], ch[S] = m, s, T
                if T == 0:
                    break
                T = (T - 1) & S
        Fm, Fs = Gm, Gs
        choice.append(ch)
    S = full - 1
    if not np.isfinite(Fm[S]):
        raise InputError("no feasible allocation: some task cannot be reached by any agent")
    subsets = [0] * A
    for k in range(A - 1, 0, -1):
        subsets[k] = int(choice[k][S])
        S &= ~subsets[k]
    subsets[0] = S
    routes = [_order(subsets[a], a, tables[a][1], travel, ret, service) for a in range(A)]
    times = np.array([tables[a][0][subsets[a]] for a in range(A)])
    return ExactResult(makespan_s=float(times.max()), agent_time_s=times, routes=routes)
