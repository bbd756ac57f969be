"""Hosts made of Linux network namespaces, for tests of the bus across real links.

:class:`Hosts` creates one namespace per host, joined by veth pairs to a Linux bridge that
lives in a namespace of its own, with addresses that exist only inside them (nothing is added
to the caller's namespace).  On a host's link it can add

- random loss with nftables (``numgen random mod 100 < p drop``, both directions of ``eth0``),
- a rate limit with a ``tbf`` qdisc on ``eth0``,
- a cut (every packet on ``eth0`` dropped) and its repair,

and run a delaying TCP relay (this file run as a program, ``relay``) that holds every chunk
it forwards for a fixed time in each direction: the kernel here has no ``netem``.  The
``probes`` and ``probe`` programs measure what a link really does (round-trip time through a
relay, UDP loss, TCP throughput) so a test can check the shaping before trusting a figure
measured through it.

Every process a test starts through :meth:`Hosts.spawn` is killed, by its pid, on close, and
every namespace is deleted (which deletes its links), also after a failure.  Names carry the
test process's pid and a random tag, so parallel runs do not collide, and a run that was
killed outright is cleaned up by the next (:meth:`Hosts.remove_stale`).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import secrets
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

__all__ = ["Hosts", "can_make_hosts", "nft_available"]

ROOT = Path(__file__).resolve().parents[1]
_SUBNET = "10.231.0"


def _ip(*args: str, check: bool = True, tool: str = "ip") -> subprocess.CompletedProcess:
    r = subprocess.run([tool, *args], capture_output=True, text=True, timeout=30, check=False)
    if check and r.returncode != 0:
        raise RuntimeError(f"`{tool} {' '.join(args)}` failed: {r.stderr.strip()}")
    return r


def can_make_hosts() -> str | None:
    """None when this process may create network namespaces, veth pairs and bridges; else
    the reason it may not (for ``pytest.skip``)."""
    if os.geteuid() != 0:
        return "making network namespaces needs root (CAP_SYS_ADMIN and CAP_NET_ADMIN)"
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    name = f"hxprobe{os.getpid()}{secrets.token_hex(2)}"
    r = _ip("netns", "add", name, check=False)
    if r.returncode != 0:
        return f"`ip netns add` is not allowed here: {r.stderr.strip()}"
    try:
        r = _ip("-n", name, "link", "add", "b0", "type", "bridge", check=False)
        if r.returncode != 0:
            return f"cannot create a bridge in a namespace: {r.stderr.strip()}"
        r = _ip("-n", name, "link", "add", "v0", "type", "veth", "peer", "name", "v1", check=False)
        if r.returncode != 0:
            return f"cannot create a veth pair in a namespace: {r.stderr.strip()}"
    finally:
        _ip("netns", "del", name, check=False)
    return None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def nft_available() -> str | None:
    """None when ``nft`` is installed; else the reason (random loss needs it)."""
    return None if shutil.which("nft") else "nftables (`nft`) is not installed: apt-get install nftables"


class Hosts:
    """Hosts ``names`` as network namespaces on one bridge; ``with Hosts([...]) as net:``.

    Host ``i`` (in the order given) has address ``10.231.0.(i + 2)/24`` on its ``eth0`` and
    ``127.0.0.1`` on its own loopback.
    """

    def __init__(self, names: Sequence[str]) -> None:
        self.names = list(names)
        self.tag = f"hx{os.getpid()}-{secrets.token_hex(2)}"
        self._switch = f"{self.tag}-sw"
        self._procs: list[subprocess.Popen] = []
        self._made: list[str] = []
        self._shaping: dict[str, dict[str, object]] = {n: {} for n in self.names}

    # -- set-up and teardown -------------------------------------------------------------------
    def __enter__(self) -> Hosts:
        try:
            self._make()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def ns(self, host: str) -> str:
        """The namespace name of ``host``."""
        if host not in self.names:
            raise KeyError(f"no host {host!r}; hosts: {self.names}")
        return f"{self.tag}-{host}"

    def addr(self, host: str) -> str:
        """``host``'s address on the bridge (reachable only from the other hosts)."""
        return f"{_SUBNET}.{self.names.index(host) + 2}"

    @staticmethod
    def remove_stale() -> list[str]:
        """Delete the namespaces of a harness whose process died without tearing down (a
        SIGKILLed test run): their names carry its pid.  Returns the names removed."""
        gone = []
        for line in _ip("netns", "list", check=False).stdout.splitlines():
            name = line.split()[0] if line.strip() else ""
            m = re.match(r"^hx(\d+)-[0-9a-f]{4}-", name)
            if not m or _alive(int(m.group(1))):
                continue
            for pid in _ip("netns", "pids", name, check=False).stdout.split():
                try:
                    os.kill(int(pid), 9)
                except (ProcessLookupError, ValueError):
                    pass
            _ip("netns", "del", name, check=False)
            gone.append(name)
        return gone

    def _make(self) -> None:
        self.remove_stale()
        _ip("netns", "add", self._switch)
        self._made.append(self._switch)
        _ip("-n", self._switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", self._switch, "link", "set", "br0", "up")
        for i, host in enumerate(self.names):
            ns = self.ns(host)
            _ip("netns", "add", ns)
            self._made.append(ns)
            port = f"p{i}"
            _ip("-n", self._switch, "link", "add", port, "type", "veth", "peer", "name", "eth0",
                "netns", ns)
            _ip("-n", self._switch, "link", "set", port, "master", "br0")
            _ip("-n", self._switch, "link", "set", port, "up")
            _ip("-n", ns, "addr", "add", f"{self.addr(host)}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", ns, "link", "set", "lo", "up")

    def close(self) -> None:
        """Kill every process started here (by pid), delete every namespace.  Idempotent."""
        for proc in self._procs:
            if proc.poll() is None:
                proc.kill()
        for proc in self._procs:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                pass
            for f in (proc.stdout, proc.stderr, proc.stdin):
                if f is not None:
                    f.close()
        self._procs.clear()
        for ns in reversed(self._made):
            # anything still running in it was started by this object's children
            r = _ip("netns", "pids", ns, check=False)
            for pid in r.stdout.split():
                try:
                    os.kill(int(pid), 9)
                except (ProcessLookupError, ValueError):
                    pass
            _ip("netns", "del", ns, check=False)
        self._made.clear()

    # -- processes -----------------------------------------------------------------------------
    def spawn(self, host: str, argv: Sequence[str], *, stdin: bool = False,
              env: dict[str, str] | None = None) -> subprocess.Popen:
        """Start ``argv`` in ``host``'s namespace (cwd: the repository), stdout and stderr
        piped as text; killed on :meth:`close`."""
        proc = subprocess.Popen(["ip", "netns", "exec", self.ns(host), *argv], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
                                text=True, env=env)
        self._procs.append(proc)
        return proc

    def hophy(self, host: str, *args: str, env: dict[str, str] | None = None) -> subprocess.Popen:
        """``hophy ARGS`` in ``host``'s namespace."""
        return self.spawn(host, [sys.executable, "-m", "hophy.cli", *args], env=env)

    def python(self, host: str, module_path: Path | str, *args: str) -> subprocess.Popen:
        """``python FILE ARGS`` in ``host``'s namespace."""
        return self.spawn(host, [sys.executable, str(module_path), *args])

    def run(self, host: str, argv: Sequence[str], timeout_s: float = 60) -> subprocess.CompletedProcess:
        """Run ``argv`` in ``host``'s namespace to completion (raises on a non-zero exit)."""
        r = subprocess.run(["ip", "netns", "exec", self.ns(host), *argv], cwd=ROOT,
                           capture_output=True, text=True, timeout=timeout_s, check=False)
        if r.returncode != 0:
            raise RuntimeError(f"{' '.join(argv)} in {host} exited {r.returncode}: "
                               f"{r.stderr.strip()}")
        return r

    # -- shaping -------------------------------------------------------------------------------
    def _nft(self, host: str, script: str) -> None:
        r = subprocess.run(["ip", "netns", "exec", self.ns(host), "nft", "-f", "-"], input=script,
                           capture_output=True, text=True, timeout=30, check=False)
        if r.returncode != 0:
            raise RuntimeError(f"nft in {host} refused:\n{script}\n{r.stderr.strip()}")

    def _nft_table(self, host: str, table: str, rule: str | None) -> None:
        """(Re)create ``inet table`` on ``host`` with ``rule`` on eth0's input and output
        (no rule: the table is removed)."""
        parts = [f"table inet {table} {{}}", f"delete table inet {table}"]
        if rule is not None:
            parts.append(
                f"table inet {table} {{\n"
                f"  chain cin {{ type filter hook input priority 0; policy accept;\n"
                f"    iifname \"eth0\" {rule}\n  }}\n"
                f"  chain cout {{ type filter hook output priority 0; policy accept;\n"
                f"    oifname \"eth0\" {rule}\n  }}\n}}")
        self._nft(host, "\n".join(parts) + "\n")

    def set_loss(self, host: str, percent: int) -> None:
        """Drop ``percent`` % of the packets in each direction of ``host``'s link, at random
        (0: no loss)."""
        if not 0 <= percent < 100:
            raise ValueError(f"loss must be 0..99 %, got {percent}")
        if percent == 0 and not self._shaping[host].get("loss_pct"):
            self._shaping[host]["loss_pct"] = 0  # no loss was set: no table to remove (nor nft)
            return
        self._nft_table(host, "hxloss", f"numgen random mod 100 < {percent} drop"
                        if percent else None)
        self._shaping[host]["loss_pct"] = percent

    def cut(self, host: str) -> None:
        """Drop every packet on ``host``'s link (a partition), until :meth:`heal`."""
        self._nft_table(host, "hxcut", "drop")
        self._shaping[host]["cut"] = True

    def heal(self, host: str) -> None:
        """Undo :meth:`cut`."""
        self._nft_table(host, "hxcut", None)
        self._shaping[host]["cut"] = False

    def set_rate(self, host: str, mbit: float | None) -> None:
        """Limit ``host``'s outgoing rate to ``mbit`` Mbit/s with a ``tbf`` qdisc (None: off)."""
        if mbit is None:
            _ip("-n", self.ns(host), "qdisc", "del", "dev", "eth0", "root", check=False, tool="tc")
        else:
            _ip("-n", self.ns(host), "qdisc", "replace", "dev", "eth0", "root", "tbf", "rate",
                f"{mbit}mbit", "burst", "32kbit", "latency", "400ms", tool="tc")
        self._shaping[host]["rate_mbit"] = mbit

    def shaping(self, host: str) -> dict[str, object]:
        """What was applied to ``host``'s link (loss, rate, cut)."""
        return dict(self._shaping[host])

    def relay(self, host: str, routes: Sequence[tuple[int, str, int]], delay_ms: float) -> subprocess.Popen:
        """Run a delaying TCP relay on ``host``: for each ``(listen_port, target_host,
        target_port)`` it accepts on all of ``host``'s addresses and forwards to the target,
        holding every chunk ``delay_ms`` in each direction.  Returns once it listens."""
        args = ["relay", "--delay-ms", str(delay_ms)]
        for lport, thost, tport in routes:
            args += ["--route", f"{lport}:{thost}:{tport}"]
        proc = self.python(host, __file__, *args)
        _wait_ready(proc, 20)
        return proc

    def probes(self, host: str, *, tcp_echo: int, udp_echo: int, tcp_sink: int) -> subprocess.Popen:
        """Run the measuring servers on ``host`` (TCP echo, UDP echo, TCP sink)."""
        proc = self.python(host, __file__, "probes", "--tcp-echo", str(tcp_echo),
                           "--udp-echo", str(udp_echo), "--tcp-sink", str(tcp_sink))
        _wait_ready(proc, 20)
        return proc

    def probe(self, host: str, what: str, target: str, port: int, **kw: object) -> dict:
        """Measure from ``host``: ``rtt`` (TCP echo round trips), ``loss`` (UDP datagrams
        echoed back) or ``rate`` (TCP bulk send).  Returns the probe's JSON result."""
        args = ["probe", what, target, str(port)]
        for k, v in kw.items():
            args += [f"--{k.replace('_', '-')}", str(v)]
        r = self.run(host, [sys.executable, __file__, *args], timeout_s=120)
        return json.loads(r.stdout.strip().splitlines()[-1])


def _wait_ready(proc: subprocess.Popen, timeout_s: float) -> None:
    sys.path.insert(0, str(Path(__file__).parent))
    from helpers import read_line

    line = read_line(proc, timeout_s)
    if not line.startswith("ready"):
        raise RuntimeError(f"expected 'ready', got {line!r}")


# -- the programs run inside the namespaces -------------------------------------------------------

async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay_s: float) -> None:
    """Forward reader -> writer, each chunk ``delay_s`` after it arrived, in order."""
    q: asyncio.Queue = asyncio.Queue()

    async def take() -> None:
        try:
            while True:
                data = await reader.read(65536)
                q.put_nowait((time.monotonic() + delay_s, data))
                if not data:
                    return
        except (ConnectionError, OSError):
            q.put_nowait((time.monotonic(), b""))

    taker = asyncio.create_task(take())
    try:
        while True:
            due, data = await q.get()
            wait = due - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
            if not data:
                break
            writer.write(data)
            await writer.drain()
    except (ConnectionError, OSError):
        pass
    finally:
        taker.cancel()
        try:
            writer.close()
        except (ConnectionError, OSError):
            pass


async def _relay_main(routes: list[tuple[int, str, int]], delay_s: float) -> None:
    async def handler_for(thost: str, tport: int):
        async def handle(cr: asyncio.StreamReader, cw: asyncio.StreamWriter) -> None:
            try:
                ur, uw = await asyncio.open_connection(thost, tport)
            except OSError:
                cw.close()
                return
            for w in (cw, uw):
                s = w.get_extra_info("socket")
                if s is not None:
                    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            await asyncio.gather(_pipe(cr, uw, delay_s), _pipe(ur, cw, delay_s))
        return handle

    servers = []
    for lport, thost, tport in routes:
        servers.append(await asyncio.start_server(await handler_for(thost, tport), "0.0.0.0", lport))
    print("ready", flush=True)
    await asyncio.gather(*(s.serve_forever() for s in servers))


def _probes_main(tcp_echo: int, udp_echo: int, tcp_sink: int) -> None:
    def serve_tcp(port: int, echo: bool) -> None:
        srv = socket.create_server(("0.0.0.0", port), reuse_port=False)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        while True:
            conn, _ = srv.accept()

            def one(c: socket.socket) -> None:
                with c:
                    c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    total = 0
                    while True:
                        data = c.recv(65536)
                        if not data:
                            break
                        total += len(data)
                        if echo:
                            c.sendall(data)
                    if not echo:  # the sink says how much arrived
                        c.sendall(total.to_bytes(8, "little"))
            threading.Thread(target=one, args=(conn,), daemon=True).start()

    def serve_udp(port: int) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("0.0.0.0", port))
        while True:
            data, peer = s.recvfrom(2048)
            s.sendto(data, peer)

    for target, args in ((serve_tcp, (tcp_echo, True)), (serve_tcp, (tcp_sink, False)),
                         (serve_udp, (udp_echo,))):
        threading.Thread(target=target, args=args, daemon=True).start()
    time.sleep(0.3)
    print("ready", flush=True)
    threading.Event().wait()


def _probe_rtt(target: str, port: int, count: int) -> dict:
    with socket.create_connection((target, port), timeout=30) as s:
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        rtts = []
        for _ in range(count):
            t0 = time.perf_counter()
            s.sendall(b"x" * 64)
            got = 0
            while got < 64:
                got += len(s.recv(64 - got))
            rtts.append(1000 * (time.perf_counter() - t0))
    rtts.sort()
    return {"rtt_ms_min": rtts[0], "rtt_ms_median": rtts[len(rtts) // 2], "count": count}


def _probe_loss(target: str, port: int, count: int) -> dict:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    s.settimeout(1.0)
    got: set[int] = set()
    done = threading.Event()

    def receive() -> None:
        while not done.is_set():
            try:
                data, _ = s.recvfrom(2048)
            except TimeoutError:
                continue
            got.add(int.from_bytes(data[:4], "little"))

    reader = threading.Thread(target=receive, daemon=True)
    reader.start()
    for i in range(count):
        try:
            s.sendto(i.to_bytes(4, "little") + b"p" * 60, (target, port))
        except PermissionError:  # dropped on the way out (nftables answers EPERM locally)
            pass
        if i % 20 == 19:
            time.sleep(0.005)  # stay far below any rate limit
    time.sleep(1.5)
    done.set()
    reader.join()
    survived = len(got) / count
    return {"sent": count, "echoed": len(got), "round_trip_survival": survived,
            "one_way_loss_estimate": 1.0 - survived ** 0.5}


def _probe_rate(target: str, port: int, seconds: float) -> dict:
    chunk = b"r" * 65536
    sent = 0
    with socket.create_connection((target, port), timeout=30) as s:
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            s.sendall(chunk)
            sent += len(chunk)
        s.shutdown(socket.SHUT_WR)
        ack = b""
        while len(ack) < 8:
            more = s.recv(8 - len(ack))
            if not more:
                break
            ack += more
        elapsed = time.perf_counter() - t0  # until the sink has received everything
    received = int.from_bytes(ack, "little")
    return {"bytes": received, "seconds": elapsed, "mbit_s": 8 * received / elapsed / 1e6}


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="link programs for namespace hosts")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("relay")
    r.add_argument("--delay-ms", type=float, required=True)
    r.add_argument("--route", action="append", required=True, help="LPORT:HOST:PORT")
    p = sub.add_parser("probes")
    p.add_argument("--tcp-echo", type=int, required=True)
    p.add_argument("--udp-echo", type=int, required=True)
    p.add_argument("--tcp-sink", type=int, required=True)
    q = sub.add_parser("probe")
    q.add_argument("what", choices=["rtt", "loss", "rate"])
    q.add_argument("target")
    q.add_argument("port", type=int)
    q.add_argument("--count", type=int, default=20)
    q.add_argument("--seconds", type=float, default=1.5)
    a = ap.parse_args(argv)
    if a.cmd == "relay":
        routes = []
        for spec in a.route:
            lport, thost, tport = spec.split(":")
            routes.append((int(lport), thost, int(tport)))
        asyncio.run(_relay_main(routes, a.delay_ms / 1000.0))
    elif a.cmd == "probes":
        _probes_main(a.tcp_echo, a.udp_echo, a.tcp_sink)
    else:
        fn = {"rtt": lambda: _probe_rtt(a.target, a.port, a.count),
              "loss": lambda: _probe_loss(a.target, a.port, a.count),
              "rate": lambda: _probe_rate(a.target, a.port, a.seconds)}[a.what]
        print(json.dumps(fn()), flush=True)


if __name__ == "__main__":
    main()
