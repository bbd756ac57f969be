"""The HOPHY bus over real Zenoh sessions on 127.0.0.1 (free ports, multicast and gossip off).

Follower tests run followers in separate processes (spawned, so no Zenoh runtime is forked).
The service side is an in-memory sequenced log standing in for the store: each change set folds
into a SHA-256 chain, the snapshot *is* the chain value at the head, so a follower that applied
every change set exactly once and in order ends with the service's value — an independent check
of loss, duplication, reordering and payload corruption.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import struct
import threading
import time
import zlib

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from hophy_store.bus import (
    HEADER_BYTES,
    BusClient,
    BusConfig,
    BusFollower,
    BusRouter,
    BusServer,
    BusTimeoutError,
    FollowerError,
    FrameError,
    FrameKind,
    Keys,
    RemoteError,
    decode_batch,
    decode_frame,
    encode_batch,
    encode_frame,
    free_tcp_endpoint,
)
from hophy_store.bus_config import BusError, usrpwd_config_json5
from hophy_store.errors import InputError, NotFoundError

MAP = "testmap"
SPAWN = multiprocessing.get_context("spawn")
PROC_TIMEOUT_S = 30.0


# --------------------------------------------------------------------------------------------
# A sequenced log standing in for the store service
# --------------------------------------------------------------------------------------------


def chain(prev: bytes, seq: int, payload: bytes) -> bytes:
    """One step of the state chain: what applying change ``seq`` does to the state."""
    return hashlib.sha256(prev + seq.to_bytes(8, "little") + payload).digest()


def payload_for(seq: int, size: int | None = None) -> bytes:
    """A deterministic payload of a size that varies with seq."""
    n = size if size is not None else 16 + (seq * 37) % 480
    return (seq.to_bytes(8, "little") * (n // 8 + 1))[:n]


class LogStore:
    """Change sets kept in memory; the changelog keeps only the last ``retain`` entries."""

    def __init__(self, retain: int | None = None) -> None:
        self.entries: dict[int, bytes] = {}
        self.head = 0
        self.state = b"\0" * 32
        self.retain = retain
        self.calls: list[str] = []

    def append(self, payload: bytes) -> int:
        self.head += 1
        self.entries[self.head] = payload
        self.state = chain(self.state, self.head, payload)
        if self.retain is not None:
            self.entries.pop(self.head - self.retain, None)
        return self.head

    def changelog(self, since: int) -> list[tuple[int, bytes]]:
        self.calls.append(f"changelog {since}")
        oldest = min(self.entries, default=self.head + 1)
        if since + 1 < oldest:
            raise NotFoundError(f"changelog starts at {oldest}, cannot serve since {since}")
        return [(s, self.entries[s]) for s in range(since + 1, self.head + 1)]

    def snapshot(self, _request: bytes = b"") -> tuple[int, bytes]:
        self.calls.append("snapshot")
        return self.head, self.state


def serve(config: BusConfig, store: LogStore, **kw) -> BusServer:
    return BusServer(
        config, MAP, head_seq=store.head, changelog=store.changelog, snapshot=store.snapshot, **kw
    )


def publish(server: BusServer, store: LogStore, n: int, size: int | None = None) -> None:
    """Commit and publish ``n`` change sets on the server's worker, like the store service."""

    def commit_and_publish() -> None:
        seq = store.append(payload_for(store.head + 1, size))
        server.publish_change(seq, store.entries.get(seq, payload_for(seq, size)))

    for _ in range(n):
        server.call(commit_and_publish)


# --------------------------------------------------------------------------------------------
# A follower in another process
# --------------------------------------------------------------------------------------------


def follower_process(
    config: BusConfig, target_seq: int, drop: frozenset[int], out: multiprocessing.Queue, tag: str,
    start_timeout_s: float,
) -> None:
    """Follow until ``target_seq``; report every reset/apply, the final state and counters."""
    events: list[tuple[str, int]] = []
    state = [b""]

    def reset(seq: int, payload: bytes) -> None:
        events.append(("reset", seq))
        state[0] = payload

    def apply(seq: int, payload: bytes) -> None:
        events.append(("apply", seq))
        state[0] = chain(state[0], seq, payload)

    result: dict = {"tag": tag}
    try:
        with BusFollower(
            config, MAP, apply, reset, drop_filter=lambda s: s in drop,
            request_timeout_s=3.0, start_timeout_s=start_timeout_s, retry_interval_s=0.2,
        ) as follower:
            out.put({"tag": tag, "ready": True})
            result["reached"] = follower.wait_for_seq(target_seq, timeout_s=20.0)
            result["stats"] = vars(follower.stats())
    except Exception as exc:  # reported to the parent, which asserts on it
        result["error"] = f"{type(exc).__name__}: {exc}"
        out.put({"tag": tag, "ready": False})
    result["events"] = events
    result["state"] = state[0].hex()
    out.put(result)


def start_followers(
    config: BusConfig, target_seq: int, drops: list[frozenset[int]], start_timeout_s: float = 5.0
):
    out = SPAWN.Queue()
    procs = [
        SPAWN.Process(
            target=follower_process,
            args=(config, target_seq, d, out, f"f{i}", start_timeout_s),
            daemon=True,
        )
        for i, d in enumerate(drops)
    ]
    for p in procs:
        p.start()
    return procs, out


def wait_ready(out, n: int) -> None:
    seen = 0
    deadline = time.monotonic() + PROC_TIMEOUT_S
    while seen < n:
        msg = out.get(timeout=max(0.1, deadline - time.monotonic()))
        assert msg.get("ready"), f"a follower failed to start: {msg}"
        seen += 1


def collect(procs, out) -> dict[str, dict]:
    results: dict[str, dict] = {}
    deadline = time.monotonic() + PROC_TIMEOUT_S
    try:
        while len(results) < len(procs):
            msg = out.get(timeout=max(0.1, deadline - time.monotonic()))
            if "events" in msg:
                results[msg["tag"]] = msg
        for p in procs:
            p.join(timeout=max(0.1, deadline - time.monotonic()))
            assert p.exitcode == 0, f"follower process exited with {p.exitcode} (hung or crashed)"
    finally:
        for p in procs:
            if p.is_alive():
                p.kill()
                p.join(5)
    return results


def assert_in_order_exactly_once(result: dict, target_seq: int, state_hex: str) -> list[int]:
    """Every event after a reset is the next seq; the final state is the service's."""
    assert "error" not in result, result["error"]
    assert result["reached"], f"follower did not reach {target_seq}: {result['events'][-5:]}"
    applied: list[int] = []
    current = None
    for kind, seq in result["events"]:
        if kind == "reset":
            assert current is None or seq >= current, f"reset back to {seq} after {current}"
            current = seq
        else:
            assert seq == current + 1, f"applied {seq} after {current}"
            current = seq
            applied.append(seq)
    assert current == target_seq
    assert len(applied) == len(set(applied)), "a change set was applied twice"
    assert result["state"] == state_hex, "final state differs from the service's"
    return applied


# --------------------------------------------------------------------------------------------
# Keys and config
# --------------------------------------------------------------------------------------------


def test_keys_are_under_the_map_prefix() -> None:
    k = Keys("gardiner")
    assert (k.changes, k.changelog, k.snapshot, k.update, k.sql) == (
        "hophy/gardiner/changes", "hophy/gardiner/changelog", "hophy/gardiner/snapshot",
        "hophy/gardiner/update", "hophy/gardiner/sql",
    )
    assert k.agent_status("husky_1") == "hophy/gardiner/agents/husky_1/status"
    assert k.agent_query("husky_1") == "hophy/gardiner/agents/husky_1/query"
    assert zenoh.KeyExpr(k.all_agent_status).includes(k.agent_status("a-2"))


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "x$y", "a b", "é", "x" * 65, "a?b", "a#b"])
def test_bad_map_and_agent_names_are_refused(bad: str) -> None:
    with pytest.raises(InputError, match="not valid on the bus"):
        Keys(bad)
    with pytest.raises(InputError, match="not valid on the bus"):
        Keys("ok").agent_status(bad)


def test_config_to_zenoh_applies_fields_over_the_file(tmp_path) -> None:
    path = tmp_path / "z.json5"
    path.write_text('{\n  // a JSON5 comment\n  mode: "client",\n  scouting: { multicast: { enabled: true } },\n}\n')
    ep = free_tcp_endpoint()
    assert ep.startswith("tcp/127.0.0.1:") and 0 < int(ep.rsplit(":", 1)[1]) < 65536
    conf = BusConfig(mode="peer", listen=[ep], config_file=str(path)).to_zenoh()
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("listen/endpoints")) == [ep]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"mode": "broker"}, "mode must be one of"),
        ({"listen": ("127.0.0.1:7447",)}, "not a Zenoh endpoint"),
        ({"connect": "tcp/127.0.0.1:7447"}, "tuple of endpoints"),
        ({"config_file": "/nonexistent/zenoh.json5"}, "does not exist"),
        ({"connect_timeout_s": 0}, "must be positive"),
    ],
)
def test_bad_config_is_refused(kwargs, match) -> None:
    with pytest.raises(InputError, match=match):
        BusConfig(**kwargs)


# --------------------------------------------------------------------------------------------
# Framing
# --------------------------------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(
    kind=st.sampled_from(list(FrameKind)),
    seq=st.integers(0, 2**64 - 1),
    payload=st.binary(max_size=2048),
)
def test_frame_roundtrip(kind, seq, payload) -> None:
    data = encode_frame(kind, seq, payload)
    assert len(data) == HEADER_BYTES + len(payload)
    assert decode_frame(data) == (kind, seq, payload)


@settings(max_examples=300, deadline=None)
@given(payload=st.binary(min_size=0, max_size=300), pos=st.integers(0, 10_000), delta=st.integers(1, 255))
def test_any_single_byte_corruption_is_refused(payload, pos, delta) -> None:
    data = bytearray(encode_frame(FrameKind.CHANGE, 42, payload))
    i = pos % len(data)
    data[i] = (data[i] + delta) % 256
    with pytest.raises(FrameError):
        decode_frame(bytes(data))


def _with_header(**fields) -> bytes:
    """A frame with chosen header fields and a correct checksum."""
    f = {"magic": b"HPHY", "version": 1, "kind": 1, "flags": 0, "seq": 7, "payload": b"abc"}
    f.update(fields)
    size = f.pop("size", len(f["payload"]))
    head = struct.pack("<4sBBHQQ", f["magic"], f["version"], f["kind"], f["flags"], f["seq"], size)
    crc = zlib.crc32(f["payload"], zlib.crc32(head))
    return head + struct.pack("<I", crc) + f["payload"]


@pytest.mark.parametrize(
    "data, match",
    [
        (b"", "truncated"),
        (b"HPHY\x01", "truncated"),
        (_with_header(magic=b"XXXX"), "not a HOPHY frame"),
        (_with_header(version=2), "version 2 is not supported"),
        (_with_header(kind=250), "unknown frame kind"),
        (_with_header(flags=1), "reserved"),
        (_with_header(size=10), "truncated"),
        (_with_header() + b"x", "trailing bytes"),
        (_with_header(size=2**40), "over the limit"),
        (encode_frame(FrameKind.CHANGE, 1, b"abc")[:-1] + b"x", "checksum mismatch"),
    ],
)
def test_malformed_frames_are_refused(data: bytes, match: str) -> None:
    with pytest.raises(FrameError, match=match):
        decode_frame(data)
    assert issubclass(FrameError, ValueError)


def test_size_limit_and_expected_kind() -> None:
    with pytest.raises(FrameError, match="exceeds the limit of 10 bytes"):
        encode_frame(FrameKind.CHANGE, 1, b"x" * 11, max_payload_bytes=10)
    big = encode_frame(FrameKind.CHANGE, 1, b"x" * 11)
    with pytest.raises(FrameError, match="over the limit of 10"):
        decode_frame(big, max_payload_bytes=10)
    with pytest.raises(FrameError, match="expected a UPDATE_REQUEST frame, got CHANGE"):
        decode_frame(big, expect=FrameKind.UPDATE_REQUEST)
    with pytest.raises(FrameError, match="seq must be"):
        encode_frame(FrameKind.CHANGE, -1, b"")
    with pytest.raises(FrameError, match="bytes-like"):
        encode_frame(FrameKind.CHANGE, 1, "text")  # type: ignore[arg-type]


def test_batch_roundtrip_and_refusal() -> None:
    entries = [(s, payload_for(s)) for s in range(5, 12)]
    assert decode_batch(encode_batch(entries)) == entries
    assert decode_batch(b"") == []
    with pytest.raises(FrameError, match="only CHANGE frames"):
        decode_batch(encode_batch(entries[:2]) + encode_frame(FrameKind.HEARTBEAT, 3))
    with pytest.raises(FrameError, match="truncated"):
        decode_batch(encode_batch(entries)[:-3])


# --------------------------------------------------------------------------------------------
# Server and client in one process
# --------------------------------------------------------------------------------------------


def test_exact_message_count_in_order() -> None:
    ep = free_tcp_endpoint()
    store = LogStore()
    received: list[int] = []
    with serve(BusConfig(listen=(ep,)), store, heartbeat_s=0) as server:
        with zenoh.open(BusConfig(connect=(ep,)).to_zenoh()) as session:
            sub = session.declare_subscriber(
                Keys(MAP).changes, lambda s: received.append(decode_frame(s.payload.to_bytes()).seq)
            )
            try:
                # The subscription is known to the server once a query through it was served.
                with BusClient(BusConfig(connect=(ep,)), MAP, timeout_s=5) as client:
                    assert client.snapshot() == (0, b"\0" * 32)
                publish(server, store, 200)
                deadline = time.monotonic() + 5
                while len(received) < 200 and time.monotonic() < deadline:
                    time.sleep(0.01)
                time.sleep(0.2)  # anything extra would arrive now
            finally:
                sub.undeclare()
    assert received == list(range(1, 201))


def test_requests_errors_and_serialised_handlers() -> None:
    ep = free_tcp_endpoint()
    store = LogStore()
    active = [0]
    peak = [0]
    threads: set[int] = set()

    def update(req: bytes) -> bytes:
        threads.add(threading.get_ident())
        active[0] += 1
        peak[0] = max(peak[0], active[0])
        time.sleep(0.002)
        active[0] -= 1
        if req == b"raise":
            raise InputError("operator 'raise' is not known")
        return b"done:" + req

    with serve(BusConfig(listen=(ep,)), store, update=update, sql=lambda q: q.upper(),
               max_request_bytes=1024) as server:
        publish(server, store, 5)
        worker = server.call(threading.get_ident)
        with BusClient(BusConfig(connect=(ep,)), MAP, timeout_s=5) as client:
            errors: list[BaseException] = []

            def hammer(i: int) -> None:
                try:
                    for j in range(10):
                        assert client.update(f"{i}-{j}".encode()) == f"done:{i}-{j}".encode()
                except BaseException as exc:  # surfaced below
                    errors.append(exc)

            ts = [threading.Thread(target=hammer, args=(i,)) for i in range(4)]
            for t in ts:
                t.start()
            for t in ts:
                t.join(20)
            assert not errors
            assert threads == {worker} and peak[0] == 1

            with pytest.raises(RemoteError, match="InputError: operator 'raise' is not known"):
                client.update(b"raise")
            with pytest.raises(RemoteError, match="over the limit of 1024"):
                client.update(b"x" * 2000)
            # a frame of the wrong kind on the update key
            with pytest.raises(RemoteError, match="expected a UPDATE_REQUEST frame, got SQL_REQUEST"):
                client.request(Keys(MAP).update, FrameKind.SQL_REQUEST, FrameKind.UPDATE_REPLY, b"q")
            assert client.sql(b"select 1") == b"SELECT 1"
            assert client.snapshot() == (5, store.state)
            assert client.changelog(2) == [(s, store.entries[s]) for s in (3, 4, 5)]
            # raw garbage from a non-HOPHY peer gets an error reply, not a crash
            with zenoh.open(BusConfig(connect=(ep,)).to_zenoh()) as raw:
                replies = list(raw.get(Keys(MAP).update, payload=b"garbage", timeout=5))
            assert len(replies) == 1 and replies[0].err is not None
            err = json.loads(decode_frame(replies[0].err.payload.to_bytes()).payload)
            assert err["error"] == "FrameError"
            assert client.update(b"still-alive") == b"done:still-alive"


def test_publish_requires_contiguous_seq() -> None:
    with BusServer(BusConfig(listen=(free_tcp_endpoint(),)), MAP, head_seq=10, heartbeat_s=0) as server:
        server.publish_change(11, b"a")
        for bad in (11, 13, 0):
            with pytest.raises(InputError, match="contiguous"):
                server.publish_change(bad, b"b")
        assert server.head_seq == 11


def test_changelog_handler_must_return_increasing_seqs() -> None:
    ep = free_tcp_endpoint()
    with BusServer(BusConfig(listen=(ep,)), MAP, changelog=lambda since: [(since + 2, b""), (since + 1, b"")],
                   heartbeat_s=0):
        with BusClient(BusConfig(connect=(ep,)), MAP, timeout_s=5) as client:
            with pytest.raises(RemoteError, match="must be increasing"):
                client.changelog(3)


def test_no_service_is_a_clear_timeout() -> None:
    ep = free_tcp_endpoint()
    t0 = time.monotonic()
    with BusClient(BusConfig(connect=(ep,)), MAP, timeout_s=0.5) as client:
        with pytest.raises(BusTimeoutError, match=r"no HOPHY service answered on hophy/testmap/update .*"
                           + ep.replace(".", r"\.") + r".*hophy serve"):
            client.update(b"x")
    assert time.monotonic() - t0 < 3.0
    with pytest.raises(BusTimeoutError, match="hophy serve"):
        with BusFollower(BusConfig(connect=(ep,)), MAP, lambda s, p: None, lambda s, p: None,
                         start_timeout_s=0.5):
            pass


def test_follower_stops_when_apply_raises() -> None:
    ep = free_tcp_endpoint()
    store = LogStore()

    def apply(seq: int, _p: bytes) -> None:
        if seq == 3:
            raise ValueError("cannot apply 3")

    with serve(BusConfig(listen=(ep,)), store, heartbeat_s=0) as server:
        with BusFollower(BusConfig(connect=(ep,)), MAP, apply, lambda s, p: None) as follower:
            publish(server, store, 5)
            with pytest.raises(FollowerError, match="cannot apply 3"):
                follower.wait_for_seq(5, timeout_s=5)
            assert follower.applied_seq == 2


# --------------------------------------------------------------------------------------------
# Followers in other processes
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "drop",
    [frozenset({35, 36, 50}), frozenset({60})],  # {60}: the last change, only a heartbeat reveals it
    ids=["gaps-in-the-stream", "lost-tail"],
)
def test_late_follower_catches_up_and_gaps_are_filled_from_the_changelog(drop) -> None:
    ep = free_tcp_endpoint()
    store = LogStore()
    with serve(BusConfig(listen=(ep,)), store, heartbeat_s=0.2) as server:
        publish(server, store, 30)  # before the follower exists
        procs, out = start_followers(BusConfig(connect=(ep,)), 60, [drop])
        wait_ready(out, 1)
        publish(server, store, 30)
        result = collect(procs, out)["f0"]
    applied = assert_in_order_exactly_once(result, 60, store.state.hex())
    assert result["events"][0] == ("reset", 30)
    assert applied == list(range(31, 61))
    stats = result["stats"]
    assert stats["dropped"] == len(drop) and stats["snapshots"] == 1
    assert stats["changelog_fetches"] >= 1 and stats["changelog_entries"] >= len(drop)
    if drop == {60}:
        assert stats["changelog_fetches"] == 1 and stats["heartbeats"] >= 1


def test_unfillable_gap_falls_back_to_a_snapshot() -> None:
    ep = free_tcp_endpoint()
    store = LogStore(retain=5)  # the changelog cannot reach back past 5 entries
    drop = frozenset(range(41, 51))
    with serve(BusConfig(listen=(ep,)), store, heartbeat_s=0.2) as server:
        publish(server, store, 30)
        procs, out = start_followers(BusConfig(connect=(ep,)), 70, [drop])
        wait_ready(out, 1)
        publish(server, store, 40)
        result = collect(procs, out)["f0"]
    assert_in_order_exactly_once(result, 70, store.state.hex())
    resets = [seq for kind, seq in result["events"] if kind == "reset"]
    # the second snapshot is taken once the gap is seen: on change 51, or earlier when a
    # heartbeat inside the dropped run reveals it (a slow publisher lets one slip in)
    assert resets[0] == 30 and len(resets) == 2 and resets[1] > 40
    assert result["stats"]["snapshots"] == 2


def test_thousand_messages_three_followers_none_lost_duplicated_or_reordered() -> None:
    ep = free_tcp_endpoint()
    store = LogStore()
    n = 1000
    with serve(BusConfig(listen=(ep,)), store, heartbeat_s=0.5) as server:
        publish(server, store, 10)
        procs, out = start_followers(BusConfig(connect=(ep,)), n + 10, [frozenset()] * 3)
        wait_ready(out, 3)
        publish(server, store, n)
        results = collect(procs, out)
    assert sorted(results) == ["f0", "f1", "f2"]
    for r in results.values():
        applied = assert_in_order_exactly_once(r, n + 10, store.state.hex())
        assert r["events"][0] == ("reset", 10) and applied == list(range(11, n + 11))
        assert r["stats"]["snapshots"] == 1 and r["stats"]["dropped"] == 0
        # Nothing was lost in transport: no changelog was needed.
        assert r["stats"]["changelog_fetches"] == 0 and r["stats"]["duplicates"] == 0


# --------------------------------------------------------------------------------------------
# Authentication and routers
# --------------------------------------------------------------------------------------------


def test_usrpwd_auth_keeps_out_peers_without_credentials(tmp_path) -> None:
    users = tmp_path / "users.txt"
    users.write_text("hophy-service:s3rvice\nplanner:pl4nner\n")
    server_conf = tmp_path / "server.json5"
    server_conf.write_text(usrpwd_config_json5("hophy-service", "s3rvice", str(users)))
    good_conf = tmp_path / "good.json5"
    good_conf.write_text(usrpwd_config_json5("planner", "pl4nner"))
    wrong_conf = tmp_path / "wrong.json5"
    wrong_conf.write_text(usrpwd_config_json5("planner", "guess"))

    ep = free_tcp_endpoint()
    store = LogStore()
    updates: list[bytes] = []

    def update(req: bytes) -> bytes:
        updates.append(req)
        return b"ok"

    good = BusConfig(connect=(ep,), config_file=str(good_conf))
    wrong = BusConfig(connect=(ep,), config_file=str(wrong_conf))
    anonymous = BusConfig(connect=(ep,))
    with serve(BusConfig(listen=(ep,), config_file=str(server_conf)), store, update=update,
               heartbeat_s=0.2) as server:
        procs, out = start_followers(good, 20, [frozenset()])
        bad_procs, bad_out = start_followers(wrong, 20, [frozenset()], start_timeout_s=1.0)
        wait_ready(out, 1)
        seen_by_intruders: list[bytes] = []
        with zenoh.open(wrong.to_zenoh()) as s1, zenoh.open(anonymous.to_zenoh()) as s2:
            subs = [s.declare_subscriber(Keys(MAP).changes, lambda smp: seen_by_intruders.append(b""))
                    for s in (s1, s2)]
            try:
                publish(server, store, 20)
                for conf in (wrong, anonymous):
                    with BusClient(conf, MAP, timeout_s=0.5) as intruder:
                        with pytest.raises(BusTimeoutError):
                            intruder.update(b"intrusion")
                        with pytest.raises(BusTimeoutError):
                            intruder.snapshot()
                with BusClient(good, MAP, timeout_s=5) as client:
                    assert client.update(b"legit") == b"ok"
                time.sleep(0.3)
            finally:
                for sub in subs:
                    sub.undeclare()
        result = collect(procs, out)["f0"]
        bad = collect(bad_procs, bad_out)["f0"]
    assert_in_order_exactly_once(result, 20, store.state.hex())
    assert seen_by_intruders == [] and updates == [b"legit"]
    assert "BusTimeoutError" in bad["error"] and bad["events"] == []


@pytest.mark.parametrize("topology", ["clients-via-one-router", "peers-via-two-routers"])
def test_routers_relay_changes_and_queries(topology: str) -> None:
    ep_a, ep_b = free_tcp_endpoint(), free_tcp_endpoint()
    store = LogStore()
    if topology == "clients-via-one-router":
        routers = [BusRouter(BusConfig(listen=(ep_a,)))]
        service = BusConfig(mode="client", connect=(ep_a,))
        remote = BusConfig(mode="client", connect=(ep_a,))
    else:  # one router per "site", linked; the processes are peers of their local router
        routers = [BusRouter(BusConfig(listen=(ep_a,))), BusRouter(BusConfig(listen=(ep_b,), connect=(ep_a,)))]
        service = BusConfig(mode="peer", connect=(ep_a,))
        remote = BusConfig(mode="peer", connect=(ep_b,))
    try:
        for r in routers:
            r.open()
        with serve(service, store, update=lambda q: b"via-router:" + q, heartbeat_s=0.2) as server:
            publish(server, store, 10)
            procs, out = start_followers(remote, 40, [frozenset({25})])
            wait_ready(out, 1)
            publish(server, store, 30)
            with BusClient(remote, MAP, timeout_s=5) as client:
                assert client.update(b"x") == b"via-router:x"
            result = collect(procs, out)["f0"]
    finally:
        for r in reversed(routers):
            r.close()
    applied = assert_in_order_exactly_once(result, 40, store.state.hex())
    assert 25 in applied and result["stats"]["dropped"] == 1


def test_client_whose_first_endpoint_is_dead_opens_on_the_second():
    """A service that came back on its second address: a client listing both still opens
    (Zenoh's client alone keeps retrying the first endpoint until the connect timeout)."""
    dead, live = free_tcp_endpoint(), free_tcp_endpoint()
    with BusServer(BusConfig(mode="router", listen=(live,)), "moved", head_seq=0,
                   snapshot=lambda _req: (0, b"state")):
        t0 = time.monotonic()
        with BusClient(BusConfig(mode="client", connect=(dead, live)), "moved", timeout_s=5) as c:
            assert c.snapshot() == (0, b"state")
        assert time.monotonic() - t0 < 5.0
        with pytest.raises(BusError, match="cannot open a Zenoh session"):
            BusClient(BusConfig(mode="client", connect=(dead, free_tcp_endpoint())), "moved",
                      timeout_s=2).open()
