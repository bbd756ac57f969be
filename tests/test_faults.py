"""Faults: processes killed at the worst moments, services restarted under running agents,
long update streams followed by several agents.

Real store files, real processes (SIGKILL, not a polite stop), real Zenoh on loopback with
scouting off.  The kill points are exact: a child process kills itself inside the update
transaction (after every row is written, before COMMIT) or between the commit and the
publication of a change set.  A random-timing version kills a real ``hophy serve``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from hophy_store.bus import BusClient, BusError, RemoteError
from hophy_store.bus_config import BusConfig, free_tcp_endpoint
from hophy_store.store import open_store
from helpers import (fresh_answers as _fresh, planner_answers as _answers,
                     query_pairs as _pairs, read_line, same_answers as _same,
                     stop_process, update_script as _script)

ROOT = Path(__file__).resolve().parents[1]
MAP = "gardiner"


# -- fixtures and helpers -------------------------------------------------------------------------

def _clean_history(history: list[tuple[str, int]], final: int) -> None:
    """Each apply is the seq right after the last apply or reset: none lost, none twice."""
    assert history and history[0][0] == "reset"
    last = None
    for what, seq in history:
        if what == "apply":
            assert seq == last + 1, history
        last = seq
    assert last == final, history[-5:]


#: A store service that SIGKILLs itself when asked to publish change set ``die_at``: the change
#: set is committed, never published.  ``die_at`` 0: a plain service.
_SERVICE = textwrap.dedent("""
    import os, signal, sys
    from hophy_store.bus import BusServer
    from hophy_store.bus_config import BusConfig
    from hophy_store.service import StoreService

    store, endpoint, die_at = sys.argv[1], sys.argv[2], int(sys.argv[3])
    publish = BusServer.publish_change

    def publish_or_die(self, seq, payload):
        if seq == die_at:
            os.kill(os.getpid(), signal.SIGKILL)
        publish(self, seq, payload)

    BusServer.publish_change = publish_or_die
    svc = StoreService(store, BusConfig(mode="router", listen=(endpoint,)), heartbeat_s=0.2)
    svc.serve_forever(ready=lambda: print(svc.seq, flush=True))
""")


def _service(store: Path, ep: str, die_at: int = 0) -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen([sys.executable, "-c", _SERVICE, str(store), ep, str(die_at)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        return proc, int(read_line(proc, 60))
    except BaseException:
        stop_process(proc, kill=True)
        raise


def _spawn_agent(ep: str, agent: str, name: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "hophy.cli", "agent", "--connect", ep,
                             "--map", MAP, "--agent", agent, "--name", name,
                             "--status-interval", "0.3", "--json"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _state(store: Path) -> dict:
    with open_store(store) as s:
        return {"seq": s.seq(),
                "nodes": s.sql("SELECT node_id, friction_factor, weather, feasible, blocked_cells"
                               " FROM gsnodes ORDER BY node_id").to_pydict(),
                "blocked": s.blocked_cell_ids().tolist(),
                "changes": s.sql("SELECT seq, count(DISTINCT node_id) AS n FROM change_nodes"
                                 " GROUP BY seq ORDER BY seq").to_pydict(),
                "log": s.sql("SELECT seq, operator, n_nodes FROM changelog ORDER BY seq"
                             ).to_pydict()}


# -- the transaction is whole or absent -----------------------------------------------------------

_KILL_IN_TXN = textwrap.dedent("""
    import os, signal, sys
    from hophy_store.service import parse_update_request
    from hophy_store.store import open_store
    from hophy_store.updates import Updater

    def die(con, change_set):  # every row of the update is written; COMMIT has not run
        print(change_set.seq, flush=True)
        os.kill(os.getpid(), signal.SIGKILL)

    with open_store(sys.argv[1], write=True) as s:
        Updater(s, before_commit=die).apply(parse_update_request(sys.argv[2]))
""")


def test_kill_inside_the_update_transaction_leaves_no_trace(store_path, gardiner_terrain):
    from hophy_store.service import parse_update_request
    from hophy_store.updates import Updater

    first = _script(gardiner_terrain.grid, 2)
    with open_store(store_path, write=True) as s:
        Updater(s).apply(parse_update_request(first[0]))
    before = _state(store_path)
    r = subprocess.run([sys.executable, "-c", _KILL_IN_TXN, str(store_path),
                        json.dumps(first[1])], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == -signal.SIGKILL and r.stdout.strip() == "2", (r.returncode, r.stderr)
    assert _state(store_path) == before  # absent: no state, no changelog row, no change rows
    # the file is whole: the same update applies cleanly, taking the same seq
    with open_store(store_path, write=True) as s:
        cs = Updater(s).apply(parse_update_request(first[1]))
    assert cs.seq == 2 and _state(store_path)["seq"] == 2


# -- the service dies between commit and publish; agents converge after its restart --------------

def test_service_killed_after_commit_agents_converge_after_restart(store_path, model,
                                                                   gardiner_terrain):
    """Service A commits change set 3 and dies before publishing it.  An in-process agent
    keeps running through the outage; an agent process is SIGKILLed while the service is
    down and started again.  After the restart both get seq 3 (from the heartbeat gap and the
    changelog, or the snapshot) and then 4, 5 live, and answer like a fresh planner."""
    from agents.process import AgentProcess, StatusWatcher

    grid = gardiner_terrain.grid
    script = _script(grid, 5)
    pairs = _pairs(grid.shape)
    ep = free_tcp_endpoint()
    cfg = BusConfig(mode="client", connect=(ep,))
    svc, seq0 = _service(store_path, ep, die_at=3)
    procs = [svc]
    try:
        assert seq0 == 0
        bravo = _spawn_agent(ep, "warthog", "bravo")
        procs.append(bravo)
        with AgentProcess(cfg, MAP, "jackal", cost_model=model, name="alpha") as alpha, \
                BusClient(cfg, MAP, timeout_s=20) as client:
            assert json.loads(read_line(bravo, 90))["ready"]
            for req in script[:2]:
                client.update(json.dumps(req).encode())
            assert alpha.wait_for_seq(2, 20)
            with pytest.raises((RemoteError, BusError)):  # the service dies on this one
                client.update(json.dumps(script[2]).encode())
            assert svc.wait(timeout=20) == -signal.SIGKILL
            stop_process(bravo, kill=True)  # an agent process dies too while the service is down
            assert alpha.seq == 2  # change set 3 was committed but never published
            svc, seq_after = _service(store_path, ep)
            procs.append(svc)
            assert seq_after == 3  # committed before the crash: kept
            assert alpha.wait_for_seq(3, 30), alpha.stats()
            bravo = _spawn_agent(ep, "warthog", "bravo")
            procs.append(bravo)
            assert json.loads(read_line(bravo, 90))["seq"] >= 3
            with StatusWatcher(cfg, MAP) as watch:
                for req in script[3:]:
                    client.update(json.dumps(req).encode())
                assert alpha.wait_for_seq(5, 30)
                watch.wait_for(["bravo"], 5, timeout_s=30)
            _clean_history(alpha.history, 5)
            st = alpha.stats()
            assert st["duplicates"] == 0 and st["snapshots"] + st["changelog_fetches"] >= 2
            got_alpha = _answers(alpha.planner, pairs)
            from agents.process import AgentClient

            with AgentClient(cfg, MAP, timeout_s=30) as ac:
                got_bravo = [(r["path"]["status"], r["path"]["cost"]) for r in
                             (ac.query("bravo", s, g, min_seq=5, with_path=False)
                              for s, g in pairs)]
    finally:
        for p in procs:
            stop_process(p, kill=True)
    _same(got_alpha, _fresh(store_path, "jackal", model, pairs))
    _same(got_bravo, _fresh(store_path, "warthog", model, pairs))


@pytest.mark.slow
def test_hophy_serve_sigkilled_at_random_moments_during_updates(store_path, gardiner_terrain):
    """A real `hophy serve` killed 50-250 ms after a whole-map update is sent, five times: each update is
    committed whole (changelog row, change rows and state) or not at all, and the next
    service carries on from the last committed seq."""
    from hophy_store.service import parse_update_request
    from hophy_store.updates import Updater

    ep = free_tcp_endpoint()
    cfg = BusConfig(mode="client", connect=(ep,))
    last = ""
    levels = ["light", "medium", "light", "medium", "light"]
    rng = np.random.default_rng(0)
    committed = 0
    for level in levels:
        proc = subprocess.Popen([sys.executable, "-m", "hophy.cli", "serve", str(store_path),
                                 "--listen", ep, "--json"], cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        try:
            assert json.loads(read_line(proc, 60))["seq"] == committed
            with BusClient(cfg, MAP, timeout_s=5) as client:
                import threading

                t = threading.Thread(target=lambda: _swallow(client, level), daemon=True)
                t.start()
                time.sleep(float(rng.uniform(0.05, 0.25)))
                os.kill(proc.pid, signal.SIGKILL)
                t.join(timeout=10)
        finally:
            stop_process(proc, kill=True)
        st = _state(store_path)
        assert st["seq"] in (committed, committed + 1)
        log = dict(zip(st["log"]["seq"], st["log"]["n_nodes"]))
        changes = dict(zip(st["changes"]["seq"], st["changes"]["n"]))
        # change rows exist exactly for the logged updates, as many nodes as the log says
        assert changes == {s: n for s, n in log.items() if s > 0 and n > 0}
        if st["seq"] == committed + 1:
            committed += 1
            last = level
        if committed:
            # whole: every GSNode carries the weather of the last committed rain
            assert set(st["nodes"]["weather"]) == {last}
    assert committed >= 1, "no update committed in five tries: kill later"
    with open_store(store_path, write=True) as s:  # the next writer continues the sequence
        Updater(s).apply(parse_update_request({"op": "clear"}))
    assert _state(store_path)["seq"] == committed + 1


def _swallow(client: BusClient, level: str) -> None:
    try:
        client.update(json.dumps({"op": "rain", "level": level}).encode())
    except (RemoteError, BusError):
        pass


# -- long update streams followed by three agents -------------------------------------------------

def _stream(store_path: Path, model, grid, n: int) -> None:
    from agents.process import AgentProcess
    from hophy_store.service import StoreService, parse_update_request

    ep = free_tcp_endpoint()
    script = [parse_update_request(r) for r in _script(grid, n)]
    seen: dict[str, list[int]] = {"a": [], "b": [], "c": []}
    with StoreService(store_path, BusConfig(mode="router", listen=(ep,)), heartbeat_s=0.2) as svc:
        cfg = BusConfig(mode="client", connect=(ep,))
        agents = [AgentProcess(cfg, MAP, vehicle, cost_model=model, name=name)
                  for name, vehicle in (("a", "jackal"), ("b", "warthog"), ("c", "jackal"))]
        try:
            for ag in agents:
                ag.start()
                ag.on_change.append(lambda cs, k=ag.name: seen[k].append(cs.seq))
            for op in script:
                svc.apply(op)
            assert svc.seq == n
            for ag in agents:
                assert ag.wait_for_seq(n, 120), ag.stats()
            for ag in agents:
                _clean_history(ag.history, n)
                st = ag.stats()
                assert (st["applied"], st["snapshots"], st["duplicates"]) == (n, 1, 0), st
                assert seen[ag.name] == list(range(1, n + 1))
            pairs = _pairs(grid.shape)[:1]
            got = {ag.name: _answers(ag.planner, pairs) for ag in agents}
        finally:
            for ag in agents:
                ag.close()
    _same(got["a"], _fresh(store_path, "jackal", model, pairs))
    _same(got["c"], got["a"])
    _same(got["b"], _fresh(store_path, "warthog", model, pairs))


def test_100_updates_three_agents_none_lost_reordered_or_duplicated(store_path, model,
                                                                    gardiner_terrain):
    _stream(store_path, model, gardiner_terrain.grid, 100)


@pytest.mark.slow
def test_1000_updates_three_agents_none_lost_reordered_or_duplicated(store_path, model,
                                                                     gardiner_terrain):
    _stream(store_path, model, gardiner_terrain.grid, 1000)
