"""Bus clients that tests run inside namespace hosts (``python tests/hostclients.py CMD``).

Each command prints JSON lines on stdout (the last one is its result) and uses only the
library's public clients (:class:`~hophy_store.bus.BusClient`,
:class:`~agents.process.AgentClient`, :class:`~agents.process.StatusWatcher`):

- ``stream``  — send update requests at a fixed rate, watch the agents' status, report per
  seq when it was sent, committed and visible in every agent, then query the agents;
- ``watch``   — print every agent status as it arrives;
- ``queries`` — N concurrent query clients on one agent for D seconds;
- ``sql``     — N concurrent SQL clients on the service for D seconds;
- ``denied``  — what a session without the right CA, certificate or credentials receives.

Times are wall-clock (``time.time()``): every host here shares the machine's clock, so a
time stamped by an agent and one stamped by this process compare directly.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents.process import AgentClient, StatusWatcher
from hophy_store.bus import BusClient, RemoteError
from hophy_store.bus_config import BusConfig, BusError


def _config(a: argparse.Namespace) -> BusConfig:
    return BusConfig(mode=a.mode, connect=tuple(a.connect), config_file=a.config,
                     connect_timeout_s=10.0)


def _out(obj: dict) -> None:
    print(json.dumps(obj), flush=True)


def _percentiles(xs: list[float]) -> dict[str, float | None]:
    if not xs:
        return {"p50": None, "p95": None, "p99": None, "max": None}
    s = sorted(xs)

    def q(f: float) -> float:
        return s[min(len(s) - 1, round(f * (len(s) - 1)))]
    return {"p50": q(0.5), "p95": q(0.95), "p99": q(0.99), "max": s[-1]}


def cmd_stream(a: argparse.Namespace) -> None:
    script = json.loads(Path(a.script).read_text())
    pairs = json.loads(a.pairs) if a.pairs else []
    agents = a.agents.split(",")
    cfg = _config(a)
    sent: dict[int, float] = {}
    replied: dict[int, float] = {}
    errors: list[str] = []
    retries = 0
    with StatusWatcher(cfg, a.map) as watch, BusClient(cfg, a.map, timeout_s=a.timeout) as client:
        if agents:
            watch.wait_for(agents, 0, timeout_s=60)
        t0 = time.time()
        for i, req in enumerate(script):
            due = t0 + i / a.rate
            pause = due - time.time()
            if pause > 0:
                time.sleep(pause)
            ts = time.time()
            while True:
                try:
                    reply = json.loads(client.update(json.dumps(req).encode()))
                    break
                except (BusError, RemoteError) as exc:
                    _out({"event": "error", "i": i, "error": str(exc)})
                    if time.time() - ts > a.retry_s:
                        errors.append(f"update {i}: {type(exc).__name__}: {exc}")
                        reply = None
                        break
                    retries += 1
                    time.sleep(0.3)
            if reply is None:
                continue
            seq = int(reply["seq"])
            sent[seq], replied[seq] = ts, time.time()
            _out({"event": "committed", "seq": seq, "t": ts})
        last = max(sent) if sent else 0
        # visible: the first status of each agent at or past the seq (stamped by the agent)
        try:
            watch.wait_for(agents, last, timeout_s=a.settle)
        except TimeoutError as exc:
            errors.append(str(exc))
        latest = dict(watch.latest)
        answers: dict[str, list] = {}
        with AgentClient(cfg, a.map, timeout_s=a.timeout) as ac:
            for agent in agents:
                got = []
                for s, g in pairs:
                    try:
                        r = ac.query(agent, s, g, min_seq=last, wait_s=min(60.0, a.settle),
                                     with_path=False)
                        got.append([r["path"]["status"], r["path"]["cost"], r["seq"]])
                    except (BusError, RemoteError) as exc:
                        errors.append(f"query {agent}: {exc}")
                answers[agent] = got
    _out({"event": "done", "sent": sent, "replied": replied, "errors": errors,
          "retries": retries, "latest": latest, "answers": answers,
          "visible": _visible(watch, agents, sent),
          "visible_each": {ag: _visible(watch, [ag], sent) for ag in agents}})


def _visible(watch: StatusWatcher, agents: list[str], sent: dict[int, float]) -> dict:
    """seq -> seconds from its send to the moment every agent had applied it (the agents'
    status ``time`` stamps; the first status at or past the seq)."""
    first: dict[str, list[tuple[int, float]]] = {a: [] for a in agents}
    for st in list(watch.history):
        if st.get("agent") in first and st.get("seq") is not None:
            first[st["agent"]].append((int(st["seq"]), float(st["time"])))
    out = {}
    for seq, ts in sent.items():
        ts_all = []
        for agent in agents:
            times = [t for s, t in first[agent] if s >= seq]
            if not times:
                break
            ts_all.append(min(times))
        else:
            out[seq] = max(ts_all) - ts
    return out


def cmd_watch(a: argparse.Namespace) -> None:
    cfg = _config(a)
    with StatusWatcher(cfg, a.map) as watch:
        seen = 0
        _out({"event": "watching"})
        while True:
            time.sleep(0.2)
            new = watch.history[seen:]
            seen += len(new)
            for st in new:
                _out({"event": "status", "received": time.time(), **st})


def _load(n: int, seconds: float, make, call) -> dict:
    lat: list[float] = []
    errors: list[str] = []
    lock = threading.Lock()
    stop_at = time.monotonic() + seconds
    start = threading.Barrier(n + 1)

    def worker(k: int) -> None:
        with make() as c:
            start.wait()
            i = 0
            while time.monotonic() < stop_at:
                t0 = time.perf_counter()
                try:
                    call(c, k, i)
                except (BusError, RemoteError) as exc:
                    with lock:
                        errors.append(f"{type(exc).__name__}: {exc}")
                else:
                    with lock:
                        lat.append(1000 * (time.perf_counter() - t0))
                i += 1

    threads = [threading.Thread(target=worker, args=(k,), daemon=True) for k in range(n)]
    for t in threads:
        t.start()
    start.wait()
    t0 = time.monotonic()
    for t in threads:
        t.join()
    elapsed = time.monotonic() - t0
    return {"clients": n, "seconds": elapsed, "ok": len(lat), "errors": len(errors),
            "error_samples": errors[:5], "per_s": len(lat) / elapsed if elapsed else 0.0,
            "latency_ms": _percentiles(lat)}


def cmd_queries(a: argparse.Namespace) -> None:
    cfg = _config(a)
    pairs = json.loads(a.pairs)

    statuses: dict[str, int] = {}

    def call(c: AgentClient, k: int, i: int) -> None:
        s, g = pairs[(k + i) % len(pairs)]
        r = c.query(a.agent, s, g, with_path=False)
        # any answer counts (a blockage may cover an endpoint: INVALID_GOAL is an answer)
        status = r["path"]["status"]
        statuses[status] = statuses.get(status, 0) + 1

    result = _load(a.clients, a.seconds, lambda: AgentClient(cfg, a.map, timeout_s=a.timeout),
                   call)
    _out({"event": "done", **result, "statuses": statuses})


def cmd_sql(a: argparse.Namespace) -> None:
    cfg = _config(a)
    body = json.dumps({"sql": a.query}).encode()

    def call(c: BusClient, _k: int, _i: int) -> None:
        out = json.loads(c.sql(body))
        if not out["rows"]:
            raise RemoteError("empty SQL answer")

    _out({"event": "done", **_load(a.clients, a.seconds,
                                   lambda: BusClient(cfg, a.map, timeout_s=a.timeout), call)})


def cmd_denied(a: argparse.Namespace) -> None:
    """What a session without the right CA, certificate or credentials gets: it listens to
    every HOPHY key and asks for a snapshot, the changelog, SQL and an update."""
    cfg = _config(a)
    got: list[str] = []
    outcome: dict[str, str] = {}
    try:
        session = cfg.open_session()
    except BusError as exc:
        _out({"event": "done", "session": f"refused: {exc}", "samples": 0, "requests": {}})
        return
    try:
        sub = session.declare_subscriber("hophy/**", lambda s: got.append(str(s.key_expr)))
        with BusClient(cfg, a.map, timeout_s=a.timeout) as client:
            calls = {"snapshot": client.snapshot, "changelog": lambda: client.changelog(0),
                     "sql": lambda: client.sql(json.dumps({"sql": "SELECT 1"}).encode()),
                     "update": lambda: client.update(json.dumps(
                         {"op": "rain", "level": "light"}).encode())}
            for name, call in calls.items():
                try:
                    call()
                    outcome[name] = "answered"
                except (BusError, RemoteError) as exc:
                    outcome[name] = f"{type(exc).__name__}: {str(exc)[:160]}"
        time.sleep(a.listen_s)
        sub.undeclare()
    finally:
        session.close()
    _out({"event": "done", "session": "opened", "samples": len(got), "keys": sorted(set(got)),
          "requests": outcome})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", action="append", required=True)
    ap.add_argument("--config")
    ap.add_argument("--map", default="gardiner")
    ap.add_argument("--timeout", type=float, default=30.0)
    ap.add_argument("--mode", choices=["client", "peer"], default="client")
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("stream")
    s.add_argument("--script", required=True)
    s.add_argument("--rate", type=float, default=5.0)
    s.add_argument("--agents", required=True)
    s.add_argument("--pairs", default="")
    s.add_argument("--settle", type=float, default=120.0)
    s.add_argument("--retry-s", type=float, default=0.0,
                   help="keep resending a failed update this long (a service restarting)")
    sub.add_parser("watch")
    q = sub.add_parser("queries")
    q.add_argument("--agent", required=True)
    q.add_argument("--pairs", required=True)
    q.add_argument("--clients", type=int, default=16)
    q.add_argument("--seconds", type=float, default=60.0)
    sq = sub.add_parser("sql")
    sq.add_argument("--query", required=True)
    sq.add_argument("--clients", type=int, default=8)
    sq.add_argument("--seconds", type=float, default=60.0)
    d = sub.add_parser("denied")
    d.add_argument("--listen-s", type=float, default=3.0)
    a = ap.parse_args()
    {"stream": cmd_stream, "watch": cmd_watch, "queries": cmd_queries, "sql": cmd_sql,
     "denied": cmd_denied}[a.cmd](a)


if __name__ == "__main__":
    main()
