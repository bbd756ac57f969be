"""Bus latency between two processes on this machine: one-way and request-reply.

    python benchmarks/bench_bus.py [--scale 1.0] [--out bench_bus.json]

Informational (not gated).  The parent process runs a :class:`BusServer`; a spawned child runs
a :class:`BusFollower` and a :class:`BusClient`.  For each payload size (200 B, 100 KB, 1 MB,
10 MB) it measures

- one-way: ``publish_change`` in the parent to the follower's ``apply`` in the child (framing,
  CRC, Zenoh, the follower's ordering thread), from a CLOCK_MONOTONIC stamp inside the payload
  (one clock for every process on Linux); messages are paced, one in flight;
- request-reply: ``BusClient.snapshot()`` round trip measured in the child;

and, as the baseline in the same run, the same two paths on raw Zenoh (``put`` / ``get`` of
unframed bytes on a second pair of sessions).  Medians (and p90) in milliseconds; the first
few samples per size are warm-up and dropped.  ``--scale`` multiplies the sample counts.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import platform
import statistics
import struct
import sys
import time

import zenoh

from hophy_store.bus import BusClient, BusConfig, BusFollower, BusServer, free_tcp_endpoint

MAP = "bench"
RAW_KEY = "bench/raw/oneway"
RAW_QUERY_KEY = "bench/raw/query"
SIZES = [("200 B", 200), ("100 KB", 100_000), ("1 MB", 1_000_000), ("10 MB", 10_000_000)]
BASE_REPS = {200: 300, 100_000: 200, 1_000_000: 60, 10_000_000: 20}
WARMUP = 3
STAMP = struct.Struct("<Q")


def _stamped(body: bytearray) -> bytearray:
    """Write the send time into the first 8 bytes, as late as possible before sending."""
    STAMP.pack_into(body, 0, time.monotonic_ns())
    return body


def _latency_ns(payload: bytes) -> int:
    return time.monotonic_ns() - STAMP.unpack_from(payload, 0)[0]


def child_main(bus_ep: str, raw_ep: str, conn) -> None:
    """The remote side: follower + raw subscriber for one-way, client + raw get for request-reply."""
    send = conn.send
    follower = BusFollower(
        BusConfig(connect=(bus_ep,)), MAP,
        apply=lambda seq, p: send(("bus", _latency_ns(p))),
        reset=lambda seq, p: None,
        request_timeout_s=30.0,
    )
    with follower, BusClient(BusConfig(connect=(bus_ep,)), MAP, timeout_s=30.0) as client, \
            zenoh.open(BusConfig(connect=(raw_ep,)).to_zenoh()) as raw:
        sub = raw.declare_subscriber(RAW_KEY, lambda s: send(("raw", _latency_ns(s.payload.to_bytes()))))
        try:
            send(("ready", 0))
            while True:
                cmd = conn.recv()
                if cmd[0] == "stop":
                    break
                _, size, reps = cmd
                send(("rr", _request_reply(client, raw, size, reps)))
        finally:
            sub.undeclare()


def _request_reply(client: BusClient, raw: zenoh.Session, size: int, reps: int) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {"bus": [], "raw": []}
    for _ in range(reps):
        t0 = time.perf_counter()
        _seq, payload = client.snapshot()
        out["bus"].append((time.perf_counter() - t0) * 1e3)
        assert len(payload) == size
        t0 = time.perf_counter()
        replies = list(raw.get(RAW_QUERY_KEY, timeout=30.0))
        data = replies[0].ok.payload.to_bytes()
        out["raw"].append((time.perf_counter() - t0) * 1e3)
        assert len(data) == size
    return out


def _summary(samples_ms: list[float]) -> dict[str, float]:
    kept = samples_ms[WARMUP:] if len(samples_ms) > WARMUP + 2 else samples_ms
    kept_sorted = sorted(kept)
    return {
        "median_ms": statistics.median(kept_sorted),
        "p90_ms": kept_sorted[min(len(kept_sorted) - 1, int(0.9 * len(kept_sorted)))],
        "n": len(kept_sorted),
    }


def _recv(conn, expect: str, timeout_s: float = 60.0):
    if not conn.poll(timeout_s):
        raise TimeoutError(f"benchmark child sent nothing for {timeout_s} s (waiting for {expect})")
    tag, value = conn.recv()
    if tag != expect:
        raise RuntimeError(f"benchmark child sent {tag!r}, expected {expect!r}")
    return value


def run(scale: float) -> dict:
    bus_ep, raw_ep = free_tcp_endpoint(), free_tcp_endpoint()
    current = {"payload": b""}
    seq = [0]
    ctx = multiprocessing.get_context("spawn")
    parent_conn, child_conn = ctx.Pipe()
    results: dict = {"sizes": []}
    server = BusServer(
        BusConfig(listen=(bus_ep,)), MAP,
        snapshot=lambda: (seq[0], current["payload"]), heartbeat_s=0,
    )
    with server, zenoh.open(BusConfig(listen=(raw_ep,)).to_zenoh()) as raw:
        raw_pub = raw.declare_publisher(
            RAW_KEY, reliability=zenoh.Reliability.RELIABLE, congestion_control=zenoh.CongestionControl.BLOCK
        )
        raw_q = raw.declare_queryable(RAW_QUERY_KEY, lambda q: q.reply(RAW_QUERY_KEY, current["payload"]))
        child = ctx.Process(target=child_main, args=(bus_ep, raw_ep, child_conn), daemon=True)
        child.start()
        try:
            _recv(parent_conn, "ready")
            time.sleep(0.2)  # let the raw subscription reach the parent
            for label, size in SIZES:
                reps = max(WARMUP + 5, int(BASE_REPS[size] * scale))
                row = {"label": label, "bytes": size, "reps": reps}
                bus_ms, raw_ms = [], []
                body = bytearray(size)
                for _ in range(reps):
                    seq[0] += 1
                    server.publish_change(seq[0], _stamped(body))
                    bus_ms.append(_recv(parent_conn, "bus") / 1e6)
                    raw_pub.put(_stamped(body))
                    raw_ms.append(_recv(parent_conn, "raw") / 1e6)
                row["oneway_bus"] = _summary(bus_ms)
                row["oneway_raw"] = _summary(raw_ms)
                current["payload"] = bytes(size)
                parent_conn.send(("rr", size, reps))
                rr = _recv(parent_conn, "rr", timeout_s=300.0)
                row["reqrep_bus"] = _summary(rr["bus"])
                row["reqrep_raw"] = _summary(rr["raw"])
                results["sizes"].append(row)
                print(f"  {label}: done", file=sys.stderr, flush=True)
            parent_conn.send(("stop",))
            child.join(30)
        finally:
            if child.is_alive():
                child.kill()
                child.join(5)
            raw_q.undeclare()
            raw_pub.undeclare()
    results["machine"] = {"python": platform.python_version(), "cpus": multiprocessing.cpu_count()}
    results["scale"] = scale
    return results


def print_table(results: dict) -> None:
    head = f"{'payload':>8} | {'one-way bus':>11} {'raw':>8} | {'req-reply bus':>13} {'raw':>8} | n"
    print("median latency, ms (two processes, 127.0.0.1)")
    print(head)
    print("-" * len(head))
    for r in results["sizes"]:
        print(
            f"{r['label']:>8} | {r['oneway_bus']['median_ms']:11.3f} {r['oneway_raw']['median_ms']:8.3f} | "
            f"{r['reqrep_bus']['median_ms']:13.3f} {r['reqrep_raw']['median_ms']:8.3f} | {r['oneway_bus']['n']}"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=float, default=1.0, help="multiply sample counts (CI: 0.1)")
    parser.add_argument("--out", help="write the JSON results to this file too")
    args = parser.parse_args(argv)
    results = run(args.scale)
    print_table(results)
    text = json.dumps(results, indent=2)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
