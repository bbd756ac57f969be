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

import itertools
import json
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from helpers import (
    fresh_answers,
    query_pairs,
    read_json_line,
    read_line,
    same_answers,
    stop_process,
    update_script,
)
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
        self.router_ep = (f"tcp/{net.addr('relay')}:{ROUTER_PORT}" if "relay" in net.names
                          else None)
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

    def start_agents(self, *extra: str, per_agent: dict[str, tuple[str, ...]] | None = None,
                     connect: tuple[str, ...] | None = None,
                     only: tuple[str, ...] | None = None) -> list[dict]:
        procs = []
        for i, (host, vehicle) in enumerate(AGENTS):
            if only is not None and host not in only:
                continue
            eps = connect if connect is not None else (self.agent_endpoint(i),)
            argv = ["agent"]
            for ep in eps:
                argv += ["--connect", ep]
            p = self.net.hophy(host, *argv, "--map", MAP,
                               "--agent", vehicle, "--name", host, "--no-tables",
                               "--status-interval", "0.5", *extra,
                               *(per_agent or {}).get(host, ()), "--json")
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
               connect: tuple[str, ...] | None = None, settle_s: float = 120.0,
               retry_s: float = 0.0, config: str | None = None,
               agents: tuple[str, ...] | None = None) -> subprocess.Popen:
        path = tmp / f"script-{len(script)}-{time.monotonic_ns()}.json"
        path.write_text(json.dumps(script))
        argv: list[str] = []
        for ep in connect or (self.service_local,):
            argv += ["--connect", ep]
        if config:
            argv += ["--config", config]
        return self.net.python(host, CLIENTS, *argv,
                               "--map", MAP, "stream", "--script", str(path), "--rate", str(rate),
                               "--agents", ",".join(agents or [h for h, _ in AGENTS]),
                               "--pairs", json.dumps(pairs), "--settle", str(settle_s),
                               "--retry-s", str(retry_s))


class Lines(threading.Thread):
    """Read a child's JSON lines as they come (so its pipe never fills), with the time each
    arrived; :meth:`wait` for one that matches."""

    def __init__(self, proc: subprocess.Popen) -> None:
        super().__init__(daemon=True)
        self.proc = proc
        self.lines: list[tuple[float, dict]] = []
        self._cond = threading.Condition()
        self.start()

    def run(self) -> None:
        assert self.proc.stdout is not None
        for raw in self.proc.stdout:
            try:
                obj = json.loads(raw)
            except ValueError:
                continue
            with self._cond:
                self.lines.append((time.time(), obj))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def wait(self, match, timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for _t, obj in self.lines:
                    if match(obj):
                        return obj
                remaining = deadline - time.monotonic()
                if remaining <= 0 or (not self.is_alive() and self.proc.poll() is not None):
                    err = self.proc.stderr.read() if self.proc.poll() is not None else ""
                    raise AssertionError(f"no matching line within {timeout_s} s; "
                                         f"last: {self.lines[-3:]}; stderr: {err[-2000:]}")
                self._cond.wait(min(remaining, 0.5))

    def committed(self) -> int:
        """The last seq the stream reported committed."""
        with self._cond:
            seqs = [o["seq"] for _t, o in self.lines if o.get("event") == "committed"]
        return max(seqs, default=0)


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
        net.run("a1", [sys.executable, "-c", ("import socket; socket.create_connection("
                                              f"('{net.addr('svc')}', {SERVICE_PORT}), timeout=2)")])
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


# -- quick: TLS with user/password between hosts ----------------------------------------------------

def _certificates(d: Path, router_ip: str) -> dict[str, Path]:
    """A CA, and certificates it signs for the router (valid for ``router_ip``), the service
    and an agent; made with the openssl command line."""
    def openssl(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=60)

    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=hophy test CA",
            "-keyout", str(d / "ca.key"), "-out", str(d / "ca.crt"),
            "-addext", "basicConstraints=critical,CA:TRUE",
            "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    out = {"ca": d / "ca.crt"}
    for name in ("router", "service", "agent"):
        ext = d / f"{name}.ext"
        ext.write_text(f"subjectAltName=IP:{router_ip}\nbasicConstraints=CA:FALSE\n"
                       "keyUsage=digitalSignature,keyEncipherment\n"
                       "extendedKeyUsage=serverAuth,clientAuth\n")
        openssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", f"/CN={name}",
                "-keyout", str(d / f"{name}.key"), "-out", str(d / f"{name}.csr"))
        openssl("x509", "-req", "-in", str(d / f"{name}.csr"), "-CA", str(d / "ca.crt"),
                "-CAkey", str(d / "ca.key"), "-CAcreateserial", "-days", "2",
                "-out", str(d / f"{name}.crt"), "-extfile", str(ext))
        out[name] = d / f"{name}.crt"
        out[f"{name}_key"] = d / f"{name}.key"
    return out


def _zenoh_file(path: Path, *, tls: dict, usrpwd: dict | None) -> str:
    conf: dict = {"transport": {"link": {"tls": {k: str(v) if isinstance(v, Path) else v
                                                 for k, v in tls.items()}}}}
    if usrpwd is not None:
        conf["transport"]["auth"] = {"usrpwd": usrpwd}
    path.write_text(json.dumps(conf, indent=2))
    return str(path)


def test_tls_with_credentials_between_hosts_keeps_out_hosts_without_them(net, store_path, model,
                                                                         gardiner_terrain,
                                                                         tmp_path):
    """The router listens only on TLS (mutual, certificates made here) with user/password.
    The service and the agent on a1, with the CA, their certificates and credentials, work
    over it (and so does a session on a2 given the agent's); sessions on a2 without the CA, without credentials, or with a wrong password
    receive no change set and get no snapshot, changelog, SQL or update while updates flow,
    and `hophy update` there fails saying to check the credentials."""
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is not installed")
    relay_ip = net.addr("relay")
    certs = _certificates(tmp_path, relay_ip)
    users = tmp_path / "users.txt"
    users.write_text("service:s3rvice-pw\nagent:ag3nt-pw\n")
    ca = certs["ca"]

    def client_tls(name: str) -> dict:
        return {"root_ca_certificate": ca, "connect_certificate": certs[name],
                "connect_private_key": certs[f"{name}_key"], "enable_mtls": True}

    router_cfg = _zenoh_file(tmp_path / "router.json5", tls={
        "root_ca_certificate": ca, "listen_certificate": certs["router"],
        "listen_private_key": certs["router_key"], "enable_mtls": True},
        usrpwd={"dictionary_file": str(users)})
    service_cfg = _zenoh_file(tmp_path / "service.json5", tls=client_tls("service"),
                              usrpwd={"user": "service", "password": "s3rvice-pw"})
    agent_cfg = _zenoh_file(tmp_path / "agent.json5", tls=client_tls("agent"),
                            usrpwd={"user": "agent", "password": "ag3nt-pw"})
    denied = {
        "no CA, no certificate": _zenoh_file(tmp_path / "bare.json5", tls={}, usrpwd=None),
        "certificate, no credentials": _zenoh_file(tmp_path / "nocred.json5",
                                                   tls=client_tls("agent"), usrpwd=None),
        "wrong password": _zenoh_file(tmp_path / "wrong.json5", tls=client_tls("agent"),
                                      usrpwd={"user": "agent", "password": "guess"}),
    }
    tls_ep = f"tls/{relay_ip}:7448"
    bus = Bus(net, store_path, delay_ms=0)
    p = net.hophy("relay", "router", "--listen", "tls/0.0.0.0:7448", "--config", router_cfg, "--json")
    assert read_json_line(p, 30)["ready"]
    assert bus.start_service("--config", service_cfg, connect=(tls_ep,))["seq"] == 0
    ready = bus.start_agents(connect=(tls_ep,), only=("a1",), per_agent={"a1": ("--config", agent_cfg)})
    assert ready[0]["seq"] == 0
    # the same probe with the agent's CA, certificate and credentials is served (and its
    # update is seq 1): what the refusals below lack is exactly those
    control = Lines(net.python("a2", CLIENTS, "--connect", tls_ep, "--config", agent_cfg,
                               "--mode", "peer", "--timeout", "10", "denied", "--listen-s", "2"))
    allowed = control.wait(lambda o: o.get("event") == "done", 120)
    assert allowed["samples"] > 0 and set(allowed["requests"].values()) == {"answered"}, allowed
    pairs = query_pairs(gardiner_terrain.grid.shape)
    n = 31
    stream = Lines(bus.stream(update_script(gardiner_terrain.grid, n - 1), tmp_path, rate=5,
                              pairs=pairs, host="a1", connect=(tls_ep,), config=agent_cfg,
                              agents=("a1",)))
    stream.wait(lambda o: o.get("event") == "committed", 60)
    probes = {why: Lines(net.python("a2", CLIENTS, "--connect", tls_ep, "--config", cfg,
                                    "--mode", "peer", "--timeout", "2", "denied", "--listen-s", "3"))
              for why, cfg in denied.items()}
    cli = subprocess.run(["ip", "netns", "exec", net.ns("a2"), sys.executable, "-m", "hophy.cli",
                          "update", MAP, "rain", "--level", "light", "--connect", tls_ep,
                          "--map", MAP, "--config", denied["wrong password"], "--timeout", "5"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120, check=False)
    outcomes = {why: pr.wait(lambda o: o.get("event") == "done", 120) for why, pr in probes.items()}
    done = stream.wait(lambda o: o.get("event") == "done", 180)
    assert not done["errors"], done["errors"]
    assert cli.returncode != 0 and "credentials" in cli.stderr, cli.stderr
    for why, got in outcomes.items():
        assert got["samples"] == 0, (why, got)
        assert set(got["requests"]) == {"snapshot", "changelog", "sql", "update"}, (why, got)
        assert all(v.startswith("BusTimeoutError") for v in got["requests"].values()), (why, got)
    st = done["latest"]["a1"]
    assert (st["seq"], st["applied"], st["in_order"]) == (n, n, True), st
    _stop_service(bus)
    with_file = fresh_answers(store_path, "jackal", model, pairs)
    same_answers([(a, c) for a, c, _ in done["answers"]["a1"]], with_file)
    from hophy_store.store import open_store

    with open_store(store_path) as s:  # only the authenticated sessions' updates were applied
        assert s.seq() == n
    _figures("tls", refused={why: got["requests"]["update"][:60] for why, got in outcomes.items()},
             visible_a1=_percentiles(list(done["visible"].values())))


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


# -- slow: a partition of one agent host -----------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("catch_up", ["changelog", "snapshot"])
def test_partitioned_agent_host_catches_up_and_the_rest_carries_on(catch_up, net, store_path,
                                                                   model, gardiner_terrain,
                                                                   tmp_path):
    """a2's link is cut for 20 s in the middle of 150 updates at 5 per second, then healed.
    While cut, its own status (read on its host) stops moving and says the service has been
    silent for seconds while the service is well ahead; once healed it catches up from the
    changelog, or (the service keeping only 20 change sets per reply) from a snapshot, and
    applies the rest in order.  The service and a1 carry on as before; both agents answer
    like a planner opened on the file."""
    _need_nft()
    n, cut_s = 150, 20.0
    bus = Bus(net, store_path, delay_ms=20)
    bus.start_router()
    bus.start_links()
    bus.start_service(*(("--changelog-max", "20") if catch_up == "snapshot" else ()))
    local = "tcp/127.0.0.1:7450"
    bus.start_agents(per_agent={"a2": ("--mode", "peer", "--listen", local)})
    watch = Lines(net.python("a2", CLIENTS, "--connect", local, "watch"))
    watch.wait(lambda o: o.get("event") == "status" and o.get("agent") == "a2", 30)
    pairs = query_pairs(gardiner_terrain.grid.shape)
    stream = Lines(bus.stream(update_script(gardiner_terrain.grid, n), tmp_path, rate=5,
                              pairs=pairs, settle_s=180))
    stream.wait(lambda o: o.get("event") == "committed" and o["seq"] >= 25, 60)
    t_cut = time.time()
    net.cut("a2")
    time.sleep(cut_s)
    t_heal = time.time()
    head_at_heal = stream.committed()
    net.heal("a2")
    done = stream.wait(lambda o: o.get("event") == "done", 300)
    assert not done["errors"], done["errors"]
    a1, a2 = done["latest"]["a1"], done["latest"]["a2"]
    assert (a1["seq"], a1["applied"], a1["snapshots"], a1["gaps"], a1["in_order"]) == (
        n, n, 1, 0, True), a1
    assert a2["seq"] == n and a2["in_order"], a2
    if catch_up == "changelog":
        assert a2["snapshots"] == 1 and a2["changelog_fetches"] >= 1 and a2["applied"] == n, a2
    else:
        assert a2["snapshots"] >= 2 and a2["reset_seq"] > 25, a2
    # while cut: a2's own status, read on its host, is frozen and says the service is silent
    cut_view = [o for t, o in watch.lines if o.get("event") == "status" and o.get("agent") == "a2"
                and t_cut + 6 <= o["received"] <= t_heal]
    assert cut_view, "no status from a2 on its own host during the cut"
    frozen = {o["seq"] for o in cut_view}
    assert max(frozen) <= 40 and max(o["silent_s"] or 0 for o in cut_view) >= 5, cut_view[-1]
    assert head_at_heal >= max(frozen) + 60  # the service went on: a2 was that far behind
    # the service committed at its pace through the cut
    commits = [t for t, o in stream.lines if o.get("event") == "committed" and t_cut <= t <= t_heal]
    assert len(commits) >= 0.8 * 5 * cut_s and max(b - a for a, b in itertools.pairwise(commits)) < 1.0
    # a1 saw the updates made during the cut as fast as before it
    seq_cut = {s for s, ts in done["sent"].items() if t_cut <= ts <= t_heal}
    a1_during = [v for s, v in done["visible_each"]["a1"].items() if s in seq_cut]
    a1_before = [v for s, v in done["visible_each"]["a1"].items() if done["sent"][s] < t_cut]
    assert _percentiles(a1_during)["p95_ms"] < 1000, _percentiles(a1_during)
    after = [t for t, o in watch.lines if o.get("event") == "status" and o.get("agent") == "a2"
             and o["received"] > t_heal and o["seq"] >= head_at_heal]
    _stop_service(bus)
    _check_answers(done, store_path, model, pairs, n)
    _figures(f"partition-{catch_up}", cut_s=cut_s, a2_behind_by=head_at_heal - max(frozen),
             a2_caught_up_s=round(min(after) - t_heal, 2) if after else None,
             a2_max_silent_s=max(o["silent_s"] or 0 for o in cut_view),
             a2={k: a2[k] for k in ("snapshots", "changelog_fetches", "gaps", "reset_seq")},
             a1_visible_before=_percentiles(a1_before), a1_visible_during=_percentiles(a1_during))


# -- slow: the service host dies, on the same address and on a second one -------------------------

@pytest.mark.slow
def test_service_killed_and_restarted_on_the_same_and_a_second_address(store_path, model,
                                                                       gardiner_terrain,
                                                                       tmp_path):
    """Agents know two service addresses.  The service is SIGKILLed mid-stream and restarted
    on the same address, then SIGKILLed again and restarted on a second host.  The stream
    resends what failed: the file holds every acknowledged update (a contiguous changelog),
    and both agents end at its head, in order, answering like a planner opened on it."""
    with Hosts(["svc", "svc2", "a1", "a2", "ops"]) as net:
        bus = Bus(net, store_path, delay_ms=0)
        eps = tuple(f"tcp/{net.addr(h)}:{SERVICE_PORT}" for h in ("svc", "svc2"))

        def serve(host: str) -> subprocess.Popen:
            p = net.hophy(host, "serve", str(store_path), "--listen", f"tcp/0.0.0.0:{SERVICE_PORT}",
                          "--json")
            read_json_line(p, 60)
            return p

        svc = serve("svc")
        bus.start_agents(connect=eps)
        pairs = query_pairs(gardiner_terrain.grid.shape)
        n = 120
        stream = Lines(bus.stream(update_script(gardiner_terrain.grid, n), tmp_path, rate=5,
                                  pairs=pairs, host="ops", connect=eps, settle_s=180,
                                  retry_s=90))
        outages = []
        for at, where in ((40, "svc"), (80, "svc2")):
            stream.wait(lambda o, at=at: o.get("event") == "committed" and o["seq"] >= at, 120)
            t0 = time.time()
            svc.send_signal(signal.SIGKILL)
            assert svc.wait(20) == -signal.SIGKILL
            time.sleep(2.0)
            svc = serve(where)
            outages.append((where, t0, time.time()))
        done = stream.wait(lambda o: o.get("event") == "done", 400)
        assert not done["errors"], done["errors"]
        acked = sorted(int(s) for s in done["sent"])
        assert stop_process(svc) == 0
        from hophy_store.store import open_store

        with open_store(store_path) as s:
            log = [r["seq"] for r in s.sql("SELECT seq FROM changelog ORDER BY seq").to_pylist()]
        head = log[-1]
        # contiguous from the build's row 0: nothing committed went missing
        assert log == list(range(head + 1)), log
        assert set(acked) <= set(log) and len(acked) == n
        for host, _ in AGENTS:
            st = done["latest"][host]
            assert st["seq"] == head and st["in_order"], st
        _check_answers(done, store_path, model, pairs, head)
        recover = []
        for where, t0, t1 in outages:
            nxt = min((ts for s, ts in done["replied"].items() if ts > t1), default=None)
            recover.append({"restarted_on": where, "restart_s": round(t1 - t0, 2),
                            "first_ack_after_restart_s": round(nxt - t1, 2) if nxt else None})
        _figures("service-restart", acknowledged=len(acked), head=head, retries=done["retries"],
                 outages=recover,
                 agents={h: {k: done["latest"][h][k] for k in ("snapshots", "changelog_fetches",
                                                               "gaps")} for h, _ in AGENTS})


# -- slow: sustained load ---------------------------------------------------------------------------

LOAD_SQL = ("SELECT weather, count(*) AS n, avg(friction_factor) AS f, sum(blocked_cells) AS b "
            "FROM gsnodes GROUP BY weather ORDER BY weather")


@pytest.mark.slow
def test_sixteen_query_clients_on_an_agent_and_eight_sql_clients_while_updates_flow(
        net, store_path, model, gardiner_terrain, tmp_path):
    """From another host, through the router: 16 concurrent query clients on agent a1 for
    60 s, then 8 concurrent SQL clients on the service for 30 s, while 2 updates per second
    flow the whole time.  Every query and SELECT is answered (zero errors), the agents apply
    every update in order, and throughput and p50/p99 are reported."""
    bus = Bus(net, store_path, delay_ms=0)
    bus.start_router()
    bus.start_links()
    bus.start_service()
    bus.start_agents()
    h, w = gardiner_terrain.grid.shape
    pairs = query_pairs((h, w)) + [((h // 3, w // 3), (h // 3 + 40, w // 3 + 60)),
                                   ((h - 12, w // 3), (10, w // 2))]
    n = 2 * 100
    stream = Lines(bus.stream(update_script(gardiner_terrain.grid, n), tmp_path, rate=2,
                              pairs=pairs, settle_s=120))
    stream.wait(lambda o: o.get("event") == "committed", 60)
    q = Lines(net.python("a2", CLIENTS, "--connect", bus.router_ep, "--timeout", "30",
                         "queries", "--agent", "a1", "--pairs", json.dumps(pairs),
                         "--clients", "16", "--seconds", "60"))
    queries = q.wait(lambda o: o.get("event") == "done", 180)
    sq = Lines(net.python("a2", CLIENTS, "--connect", bus.router_ep, "--timeout", "30",
                          "sql", "--query", LOAD_SQL, "--clients", "8", "--seconds", "30"))
    sql = sq.wait(lambda o: o.get("event") == "done", 120)
    done = stream.wait(lambda o: o.get("event") == "done", 300)
    assert queries["errors"] == 0 and queries["ok"] > 0, queries["error_samples"]
    assert sql["errors"] == 0 and sql["ok"] > 0, sql["error_samples"]
    assert not done["errors"], done["errors"]
    for host, _ in AGENTS:
        st = done["latest"][host]
        assert (st["seq"], st["applied"], st["in_order"]) == (n, n, True), st
    _stop_service(bus)
    _check_answers(done, store_path, model, pairs, n)
    _figures("load", queries={k: queries[k] for k in ("clients", "seconds", "ok", "errors", "per_s",
                                                     "latency_ms", "statuses")},
             sql={k: sql[k] for k in ("clients", "seconds", "ok", "errors", "per_s", "latency_ms")},
             updates=n, update_rate_per_s=2)
