"""The SQL endpoint's memory budget: a crafted SELECT cannot grow the service.

A real ``hophy serve --sql-memory-mb 256`` answers SELECTs that would build gigabytes (long
strings, a string aggregate, a huge list, one 3 GB value) while updates keep arriving from
another client.  Each bomb is refused with a clear error; the service's own peak memory
hardly moves; the SQL worker's resident size never passes its idle size plus the budget; updates go on meanwhile (SQL runs off the
store's worker thread); and a normal SELECT right after sees the latest seq.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from helpers import read_json_line, stop_process

from hophy_store.bus import BusClient, RemoteError
from hophy_store.bus_config import BusConfig, free_tcp_endpoint

ROOT = Path(__file__).resolve().parents[1]
BUDGET_MB = 256

BOMBS = [
    "SELECT repeat('x', 20000000) AS s FROM range(200)",                 # 4 GB of strings
    "SELECT length(string_agg(repeat('x', 1000000), '')) FROM range(5000)",  # a 5 GB aggregate
    "SELECT list(range) AS l FROM range(1000000000)",                    # an 8 GB list
    "SELECT repeat('x', 3000000000) AS s",                               # one 3 GB value
    "SELECT repeat('x', 20000000) AS s FROM range(5)",                   # 100 MB: the old bomb
]


def _status_mb(pid: int, field: str) -> int:
    text = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(rf"{field}:\s+(\d+)", text).group(1)) // 1024


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


class _Sampler(threading.Thread):
    """Every 20 ms: the peak resident size (VmHWM, MiB) of each SQL worker the service runs."""

    def __init__(self, pid: int) -> None:
        super().__init__(daemon=True)
        self.pid = pid
        self.peak: dict[int, int] = {}
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.wait(0.02):
            for child in _children(self.pid):
                try:
                    self.peak[child] = max(self.peak.get(child, 0), _status_mb(child, "VmHWM"))
                except (OSError, AttributeError):
                    pass


def test_sql_bombs_stay_within_the_memory_budget_while_updates_continue(store_path):
    ep = free_tcp_endpoint()
    proc = subprocess.Popen([sys.executable, "-m", "hophy.cli", "serve", str(store_path),
                             "--listen", ep, "--sql-memory-mb", str(BUDGET_MB),
                             "--sql-timeout", "20", "--json"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    cfg = BusConfig(mode="client", connect=(ep,))
    stop = threading.Event()
    updates: list[tuple[float, float]] = []
    update_errors: list[str] = []

    def keep_updating() -> None:
        with BusClient(cfg, "gardiner", timeout_s=20) as c:
            level = ("light", "medium")
            i = 0
            while not stop.is_set():
                t0 = time.monotonic()
                try:
                    c.update(json.dumps({"op": "rain", "level": level[i % 2]}).encode())
                except RemoteError as exc:
                    update_errors.append(str(exc))
                updates.append((t0, time.monotonic() - t0))
                i += 1
                stop.wait(0.25)

    try:
        ready = read_json_line(proc, 60)
        pid = ready["pid"]
        with BusClient(cfg, "gardiner", timeout_s=60) as c:
            warm = json.loads(c.sql(json.dumps({"sql": "SELECT count(*) AS n FROM gsnodes"}).encode()))
            assert warm["rows"][0][0] > 0
            service_before = _status_mb(pid, "VmHWM")
            (worker,) = _children(pid)
            worker_idle = _status_mb(worker, "VmRSS")
            sampler = _Sampler(pid)
            sampler.start()
            updater = threading.Thread(target=keep_updating, daemon=True)
            updater.start()
            refused = {}
            windows = []
            for q in BOMBS:
                t0 = time.monotonic()
                with pytest.raises(RemoteError) as info:
                    c.sql(json.dumps({"sql": q}).encode())
                windows.append((t0, time.monotonic()))
                msg = str(info.value)
                assert "memory budget of 256 MiB" in msg or "over the limit" in msg, msg
                refused[q] = msg.split(": ", 1)[-1][:120]
            stop.set()
            updater.join(30)
            sampler.stop.set()
            sampler.join()
            assert len(_children(pid)) <= 1  # one SQL worker at a time
            worker_peak = max(sampler.peak.values())
            service_after = _status_mb(pid, "VmHWM")
            after = json.loads(c.sql(json.dumps({"sql": "SELECT max(seq) AS s FROM changelog"}).encode()))
    finally:
        stop.set()
        rc = stop_process(proc)
    assert rc == 0
    assert not update_errors, update_errors
    # updates went on during the bombs (SQL runs off the store's worker thread) and stayed fast
    during = [d for t, d in updates if any(a <= t <= b for a, b in windows)]
    assert len(during) >= 3 and max(during) < 2.0, during
    assert after["rows"][0][0] == len(updates)  # a normal SELECT sees the latest seq
    # without the budget these bombs take gigabytes; the worker stays within its idle size
    # plus the budget, and the service itself does not grow
    assert worker_peak <= worker_idle + BUDGET_MB + 32, (worker_idle, sampler.peak)
    assert service_after - service_before < 100, (service_before, service_after)
    print("SQLBUDGET " + json.dumps({"budget_mb": BUDGET_MB, "worker_idle_rss_mb": worker_idle,
                                     "worker_peak_rss_mb": worker_peak,
                                     "service_peak_before_mb": service_before,
                                     "service_peak_after_mb": service_after,
                                     "updates_during_bombs": len(during),
                                     "update_max_s_during_bombs": round(max(during), 3),
                                     "refused": refused}))


def test_sql_past_the_pending_limit_is_refused_as_busy_never_dropped(store_path):
    """With room for 2 SQL requests, 8 clients each sending a slow SELECT at once: every
    request is answered or refused at once with a "busy" error naming the key, none is lost,
    and the service answers normally afterwards."""
    from hophy_store.service import StoreService

    ep = free_tcp_endpoint()
    slow = json.dumps({"sql": "SELECT count(*) AS n FROM range(400000000)"}).encode()
    results: list[str] = []
    lock = threading.Lock()
    with StoreService(store_path, BusConfig(mode="router", listen=(ep,)),
                      sql_max_pending=2) as svc:
        cfg = BusConfig(mode="client", connect=(ep,))
        with BusClient(cfg, "gardiner", timeout_s=30) as c:  # start the worker first
            c.sql(json.dumps({"sql": "SELECT 1 AS one"}).encode())
        start = threading.Barrier(8)

        def one() -> None:
            with BusClient(cfg, "gardiner", timeout_s=60) as c:
                start.wait()
                try:
                    out = json.loads(c.sql(slow))
                    got = f"rows {out['rows']}"
                except RemoteError as exc:
                    got = str(exc)
            with lock:
                results.append(got)

        threads = [threading.Thread(target=one) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        with BusClient(cfg, "gardiner", timeout_s=30) as c:
            after = json.loads(c.sql(json.dumps({"sql": "SELECT 2 AS two"}).encode()))
        assert svc.seq == 0
    assert len(results) == 8
    answered = [r for r in results if r.startswith("rows")]
    busy = [r for r in results if "BusyError" in r and "hophy/gardiner/sql is busy" in r]
    assert answered and busy and len(answered) + len(busy) == 8, results
    assert all(r == "rows [[400000000]]" for r in answered)
    assert after["rows"] == [[2]]
