"""The bus between hosts: network namespaces joined through a bridge, real links with delay,
loss and rate limits, partitions, a service that dies and moves, TLS, and sustained load.

Topology (``tests/hostnet.py`` makes it)::

    svc ──► relay (hophy router) ◄── a1, a2      (agents on their own hosts)

The service listens only on its own host's loopback and dials the router; the agents dial
the router through a delaying TCP relay on the router host, across their own links, where
loss and rate limits apply.  Everything runs as real processes (``hophy serve``, ``hophy
router``, ``hophy agent``, ``hophy update``, and the bus clients of ``tests/hostclients.py``)
inside the namespaces.  The answers are checked against a planner opened on the service's
store file after the stream.  Figures are printed as ``HOSTS {...}`` lines (run with ``-s``).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from helpers import (fresh_answers, query_pairs, read_json_line, read_line, same_answers,
                     stop_process, update_script)
from hostnet import Hosts, can_make_hosts, nft_available

ROOT = Path(__file__).resolve().parents[1]
CLIENTS = Path(__file__).resolve().parent / "hostclients.py"
MAP = "gardiner"
ROUTER_PORT = 7447
SERVICE_PORT = 7447
LINK_PORT = 17000   # + agent index: the agent's delayed route to the router
ECHO_PORT = 9001    # probe servers on the router host
UDP_PORT = 9002
SINK_PORT = 9003
PROBE_PORT = 19000  # + agent index: the agent's delayed route to the TCP echo
AGENTS = (("a1", "jackal"), ("a2", "warthog"))
RATE_MBIT = 20

_REASON = can_make_hosts()
pytestmark = [pytest.mark.hosts,
              pytest.mark.skipif(_REASON is not None, reason=f"multi-host tests: {_REASON}")]


def _need_nft() -> None:
    reason = nft_available()
    if reason:
        pytest.skip(reason)


def _figures(name: str, **values: object) -> None:
    print("HOSTS " + json.dumps({"case": name, **values}), flush=True)


class Bus:
    """The four-host topology with its processes; ``Bus(net, store, delay_ms)``."""

    def __init__(self, net: Hosts, store: Path, delay_ms: float) -> None:
        self.net = net
        self.store = store
        self.delay_ms = delay_ms
        self.router_ep = f"tcp/{net.addr('relay')}:{ROUTER_PORT}"
        self.service_local = f"tcp/127.0.0.1:{SERVICE_PORT}"
        self.procs: dict[str, subprocess.Popen] = {}

    def start_router(self, *extra: str) -> None:
        p = self.net.hophy("relay", "router", "--listen", f"tcp/0.0.0.0:{ROUTER_PORT}",
                           *extra, "--json")
        assert read_json_line(p, 30)["ready"]
        self.procs["router"] = p

    def start_links(self) -> None:
        """The probe servers and one delaying relay per agent link, on the router host."""
        self.procs["probes"] = self.net.probes("relay", tcp_echo=ECHO_PORT, udp_echo=UDP_PORT,
                                               tcp_sink=SINK_PORT)
        for i, (host, _vehicle) in enumerate(AGENTS):
            self.procs[f"link-{host}"] = self.net.relay(
                "relay", [(LINK_PORT + i, "127.0.0.1", ROUTER_PORT),
                          (PROBE_PORT + i, "127.0.0.1", ECHO_PORT)], self.delay_ms)

    def start_service(self, *args: str, connect: tuple[str, ...] | None = None) -> dict:
        argv = ["serve", str(self.store), "--listen", self.service_local]
        for ep in (connect if connect is not None else (self.router_ep,)):
            argv += ["--connect", ep]
        p = self.net.hophy("svc", *argv, *args, "--json")
        ready = read_json_line(p, 60)
        self.procs["service"] = p
        return ready

    def agent_endpoint(self, i: int) -> str:
        return f"tcp/{self.net.addr('relay')}:{LINK_PORT + i}"

    def start_agents(self, *extra: str) -> list[dict]:
        procs = []
        for i, (host, vehicle) in enumerate(AGENTS):
            p = self.net.hophy(host, "agent", "--connect", self.agent_endpoint(i), "--map", MAP,
                               "--agent", vehicle, "--name", host, "--no-tables",
                               "--status-interval", "0.5", *extra, "--json")
            self.procs[host] = p
            procs.append(p)
        return [read_json_line(p, 120) for p in procs]

    def shape(self, host: str, i: int, *, loss_pct: int, rate_mbit: float | None) -> dict:
        """Shape ``host``'s link and measure that it is shaped: the rate (before any loss),
        the round trip through its relay, the loss.  Returns the measurements."""
        net, relay = self.net, self.net.addr("relay")
        got: dict[str, object] = {"host": host}
        net.set_loss(host, 0)
        net.set_rate(host, rate_mbit)
        if rate_mbit is not None:
            rate = net.probe(host, "rate", relay, SINK_PORT, seconds=2.0)
            assert 0.6 * rate_mbit <= rate["mbit_s"] <= 1.08 * rate_mbit, rate
            got["rate_mbit_s"] = round(rate["mbit_s"], 2)
        rtt = net.probe(host, "rtt", relay, PROBE_PORT + i, count=10)
        assert 2 * self.delay_ms - 2 <= rtt["rtt_ms_min"] <= 2 * self.delay_ms + 30, rtt
        got["rtt_ms"] = round(rtt["rtt_ms_median"], 1)
        if loss_pct:
            net.set_loss(host, loss_pct)
            loss = net.probe(host, "loss", relay, UDP_PORT, count=2000)
            assert abs(loss["one_way_loss_estimate"] - loss_pct / 100) <= 0.035, loss
            got["loss_one_way"] = round(loss["one_way_loss_estimate"], 4)
        return got

    def stream(self, script: list[dict], tmp: Path, *, rate: float, pairs, host: str = "svc",
               connect: str | None = None, settle_s: float = 120.0) -> subprocess.Popen:
        path = tmp / f"script-{len(script)}-{time.monotonic_ns()}.json"
        path.write_text(json.dumps(script))
        return self.net.python(host, CLIENTS, "--connect", connect or self.service_local,
                               "--map", MAP, "stream", "--script", str(path), "--rate", str(rate),
                               "--agents", ",".join(h for h, _ in AGENTS),
                               "--pairs", json.dumps(pairs), "--settle", str(settle_s))


def _result(proc: subprocess.Popen, timeout_s: float) -> dict:
    """The last JSON line (``event: done``) of a client program."""
    deadline = time.monotonic() + timeout_s
    while True:
        line = json.loads(read_line(proc, max(1.0, deadline - time.monotonic())))
        if line.get("event") == "done":
            return line


def _percentiles(values: list[float]) -> dict[str, float]:
    s = sorted(values)
    return {"p50_ms": round(1000 * s[len(s) // 2], 1),
            "p95_ms": round(1000 * s[min(len(s) - 1, int(0.95 * (len(s) - 1) + 0.5))], 1),
            "max_ms": round(1000 * s[-1], 1), "n": len(s)}


def _check_agents_applied_all(done: dict, final: int) -> None:
    """Every agent: one snapshot at seq 0, then every change set up to ``final`` applied
    (the follower applies only ``applied + 1``: so each once, in order)."""
    assert not done["errors"], (done["errors"], done["latest"])
    for host, _ in AGENTS:
        st = done["latest"][host]
        assert (st["seq"], st["applied"], st["snapshots"], st["reset_seq"], st["in_order"]) == (
            final, final, 1, 0, True), st


def _check_answers(done: dict, store: Path, model, pairs, final: int) -> None:
    for host, vehicle in AGENTS:
        got = [(s, c) for s, c, seq in done["answers"][host]]
        assert all(seq == final for _s, _c, seq in done["answers"][host])
        same_answers(got, fresh_answers(store, vehicle, model, pairs))


@pytest.fixture()
def net():
    with Hosts(["svc", "relay", "a1", "a2"]) as hosts:
        yield hosts


def _stop_service(bus: Bus) -> None:
    assert stop_process(bus.procs.pop("service")) == 0


# -- quick: the topology over one shaped profile -------------------------------------------------

def test_agents_on_other_hosts_follow_through_the_router_over_shaped_links(
        net, store_path, model, gardiner_terrain, tmp_path):
    """Service, router and two agents on four hosts; the agents reach the service only
    through the router (the service listens on its own loopback), over links measured to
    carry 80 ms each way and 20 Mbit/s (and 5 % loss where nftables exists).  A CLI update
    from an agent host and 10 streamed updates: every agent applies 1…11 once, in order, and
    answers like a planner opened on the file afterwards."""
    loss = 5 if nft_available() is None else 0
    bus = Bus(net, store_path, delay_ms=80)
    bus.start_router()
    bus.start_links()
    assert bus.start_service()["seq"] == 0
    ready = bus.start_agents()
    assert [r["seq"] for r in ready] == [0, 0]
    links = [bus.shape(h, i, loss_pct=loss, rate_mbit=RATE_MBIT) for i, (h, _) in enumerate(AGENTS)]
    # the service's own endpoint exists only on its host: an agent host cannot reach it
    with pytest.raises(RuntimeError):
        net.run("a1", [sys.executable, "-c", "import socket; socket.create_connection("
                       f"('{net.addr('svc')}', {SERVICE_PORT}), timeout=2)"])
    area = tmp_path / "area.geojson"
    script = update_script(gardiner_terrain.grid, 11)
    area.write_text(json.dumps(script[0]["area"]))
    cli = net.run("a2", [sys.executable, "-m", "hophy.cli", "update", MAP, "rain", "--level",
                         script[0]["level"], "--area", str(area), "--connect", bus.router_ep,
                         "--json"], timeout_s=120)
    assert json.loads(cli.stdout)["seq"] == 1
    pairs = query_pairs(gardiner_terrain.grid.shape)
    done = _result(bus.stream(script[1:], tmp_path, rate=5, pairs=pairs), 180)
    _check_agents_applied_all(done, 11)
    vis = [done["visible"][str(s)] for s in range(2, 12)]
    _stop_service(bus)
    _check_answers(done, store_path, model, pairs, 11)
    _figures("topology", links=links, visible=_percentiles(vis))


# -- slow: 200 updates per link profile ----------------------------------------------------------

PROFILES = {"80ms-5pct": (80, 5), "80ms-20pct": (80, 20)}


@pytest.mark.slow
@pytest.mark.parametrize("profile", list(PROFILES))
def test_200_updates_over_lossy_delayed_links(profile, net, store_path, model, gardiner_terrain,
                                              tmp_path):
    """200 updates (rain, blockages, clears) at 5 per second to two agents whose links are
    shaped (80 ms each way, 20 Mbit/s, 5 % or 20 % loss each way), each shaping measured
    first: every agent applies 1…200 exactly once and in order, and answers like a planner
    opened on the file; the visible-in-both latency's p50 and p95 are reported."""
    _need_nft()
    delay, loss = PROFILES[profile]
    bus = Bus(net, store_path, delay_ms=delay)
    bus.start_router()
    bus.start_links()
    bus.start_service()
    bus.start_agents()
    links = [bus.shape(h, i, loss_pct=loss, rate_mbit=RATE_MBIT) for i, (h, _) in enumerate(AGENTS)]
    pairs = query_pairs(gardiner_terrain.grid.shape)
    script = update_script(gardiner_terrain.grid, 200)
    t0 = time.monotonic()
    done = _result(bus.stream(script, tmp_path, rate=5, pairs=pairs, settle_s=180), 600)
    elapsed = time.monotonic() - t0
    _check_agents_applied_all(done, 200)
    vis = [done["visible"][str(s)] for s in range(1, 201)]
    _stop_service(bus)
    _check_answers(done, store_path, model, pairs, 200)
    st = {h: {k: done["latest"][h][k] for k in ("gaps", "changelog_fetches", "duplicates")}
          for h, _ in AGENTS}
    _figures(f"stream-{profile}", links=links, visible=_percentiles(vis), followers=st,
             stream_s=round(elapsed, 1))
