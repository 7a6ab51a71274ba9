"""Bus over real zenoh sessions on loopback (a peer 'daemon' session and a client session)."""

from __future__ import annotations

import asyncio
import os
import threading
import time

import msgpack
import numpy as np
import pytest

from amrd.bus import Bus, BusClosed, BusError, BusTimeout, EndpointInUse, NotConnected
from amrd.config import AmrdConfig, BusConfig
from amrd.messages import LaserScan, Message, Pose, Refusal

from conftest import until_matched, wait_until

# the bound on one delivery over loopback (milliseconds normally): a loaded CI machine is slow,
# never this slow
DELIVERY_S = 10.0


def scan(n: int = 1600, stamp: float = 1.0) -> LaserScan:
    a = np.linspace(-np.pi, np.pi, n, endpoint=False, dtype=np.float32)
    return LaserScan(stamp=stamp, angle=a, range=np.full(n, 2.0, np.float32), quality=np.full(n, 47, np.uint8),
                     time_offset=np.linspace(0, 0.066, n, dtype=np.float32))


@pytest.fixture
async def pair(endpoint):
    daemon = Bus(AmrdConfig(services=[], bus=BusConfig(listen=[endpoint])))
    try:
        client = Bus.client(endpoint)
        try:
            yield daemon, client
        finally:
            client.close()
    finally:
        daemon.close()


async def settle(client, topic: str, *, query: bool = False) -> None:
    """Until the client's session knows the daemon's subscriber (``query``: queryable) of
    ``topic``: a put or query sent before then is lost."""
    await until_matched(client, topic, query=query)


async def test_publish_subscribe_roundtrip_and_latest(pair):
    daemon, client = pair
    sub = daemon.subscribe("scan", LaserScan, maxsize=4)
    assert sub.latest() is None
    await settle(client, "scan")
    sent = scan(stamp=42.0)
    client.publish("scan", sent)
    got = await sub.get(timeout=DELIVERY_S)
    assert got.stamp == 42.0 and np.array_equal(got.range, sent.range) and got.angle.dtype == np.float32
    assert sub.latest() is got
    assert daemon.key("scan") == "amr/amr1/scan" and sub.key == "amr/amr1/scan"


async def test_local_only_takes_this_sessions_puts_and_remote_only_the_others(pair):
    """The motor path's internal stages subscribe local-only: a remote client's put on them is
    never delivered (zenoh's allowed_origin), while the daemon's own puts are."""
    daemon, client = pair
    local = daemon.subscribe("cmd/vel/safe", Pose, maxsize=8, local_only=True)
    remote = daemon.subscribe("cmd/vel/safe", Pose, maxsize=8, remote_only=True)
    both = daemon.subscribe("cmd/vel/safe", Pose, maxsize=8)
    # one key: the session that receives a remote put hands it to each of its subscribers of the
    # key that the put's origin allows, so one subscriber known to the client is all of them
    await settle(client, "cmd/vel/safe")
    client.publish("cmd/vel/safe", Pose(stamp=1.0, frame_id="map", x=1.0, y=0.0, theta=0.0))
    daemon.publish("cmd/vel/safe", Pose(stamp=2.0, frame_id="map", x=2.0, y=0.0, theta=0.0))
    # a remote marker behind the first remote put: once the marker is in, that put has been
    # handed to every subscriber it was going to reach (one link delivers in order), and the
    # daemon's own put was handed out before publish() returned
    client.publish("cmd/vel/safe", Pose(stamp=3.0, frame_id="map", x=3.0, y=0.0, theta=0.0))
    await wait_until(lambda: both.received == 3 and remote.received == 2, DELIVERY_S,
                     lambda: f"both/remote/local received {both.received}/{remote.received}/{local.received}")

    async def stamps(sub):
        return [(await sub.get(timeout=1.0)).stamp for _ in range(sub.pending())]

    assert await stamps(local) == [2.0]
    assert await stamps(remote) == [1.0, 3.0]
    assert (local.stats()["origin"], remote.stats()["origin"], both.stats()["origin"]) == ("local", "remote", "any")
    with pytest.raises(ValueError, match="exclude"):
        daemon.subscribe("cmd/vel/safe", Pose, local_only=True, remote_only=True)


async def test_bounded_queue_drops_oldest_and_counts(pair):
    daemon, client = pair
    sub = daemon.subscribe("pose", Pose, maxsize=3)
    await settle(client, "pose")
    for i in range(10):
        client.publish("pose", Pose(stamp=float(i), frame_id="map", x=float(i), y=0.0, theta=0.0))
    await wait_until(lambda: sub.received == 10, DELIVERY_S)
    assert sub.drops == 7 and sub.pending() == 3
    assert [(await sub.get(timeout=1)).x for _ in range(3)] == [7.0, 8.0, 9.0]  # the newest survive
    assert sub.latest().x == 9.0
    assert daemon.topic_stats()["pose"]["drops"] == 7
    with pytest.raises(asyncio.TimeoutError, match="no message on 'pose' within 0.05 s"):
        await sub.get(timeout=0.05)


async def test_malformed_payloads_are_counted_never_raised(pair):
    daemon, client = pair
    sub = daemon.subscribe("scan", LaserScan, maxsize=8)
    await settle(client, "scan")
    bad = [os.urandom(64), b"", msgpack.packb({"_s": "amrd/Pose", "_v": 1}),  # wrong schema
           msgpack.packb([1, 2, 3]), Pose(stamp=0, frame_id="map", x=1, y=2, theta=3).encode()]
    for payload in bad:
        client.publish_bytes("scan", payload)
    client.publish("scan", scan(stamp=7.0))
    got = await sub.get(timeout=DELIVERY_S)
    assert got.stamp == 7.0
    assert sub.errors == len(bad) and sub.received == 1
    st = daemon.topic_stats()["scan"]
    assert st["decode_errors"] == len(bad) and "wrong schema" in st["last_error"]


async def test_wildcard_subscription_reports_topics_and_any_schema(pair):
    daemon, client = pair
    sub = daemon.subscribe("health/*", Message, maxsize=8)
    await settle(client, "health/a")
    client.publish("health/a", Pose(stamp=0, frame_id="map", x=1, y=0, theta=0))
    client.publish("other", Pose(stamp=0, frame_id="map", x=2, y=0, theta=0))
    client.publish("health/b", scan(8))
    items = [await sub.get_item(timeout=DELIVERY_S) for _ in range(2)]
    assert [(t, type(m).__name__) for t, m in items] == [("health/a", "Pose"), ("health/b", "LaserScan")]


async def test_async_iteration_ends_on_close(pair):
    daemon, client = pair
    sub = daemon.subscribe("pose", Pose, maxsize=8)
    await settle(client, "pose")
    for i in range(3):
        client.publish("pose", Pose(stamp=0, frame_id="map", x=float(i), y=0, theta=0))
    await wait_until(lambda: sub.received == 3, DELIVERY_S)
    got = []

    async def consume():
        async for m in sub:
            got.append(m.x)
            if len(got) == 3:
                sub.close()

    await asyncio.wait_for(consume(), DELIVERY_S)
    assert got == [0.0, 1.0, 2.0]
    with pytest.raises(BusClosed):
        await sub.get(timeout=0.1)
    assert sub not in daemon.subscriptions()


async def test_queryable_roundtrip_errors_and_malformed_requests(pair):
    daemon, client = pair

    async def goal(req):
        if req.get("op") != "set":
            return {"ok": False, "error": f"unknown op {req.get('op')!r}"}
        return {"x": req["x"] * 2}

    async def broken(req):
        raise RuntimeError("kaput")

    daemon.declare_queryable("goal", goal)
    daemon.declare_queryable("broken", broken)
    await settle(client, "goal", query=True)
    await settle(client, "broken", query=True)
    assert await client.query("goal", {"op": "set", "x": 1.5}) == {"ok": True, "x": 3.0}
    # a refusal, plain or typed, goes on the wire as the typed Refusal
    jump = await client.query("goal", {"op": "jump"})
    assert jump["ok"] is False and Refusal.from_wire(jump) == Refusal(error="unknown op 'jump'")
    reply = await client.query("broken", {})
    assert reply["ok"] is False and Refusal.from_wire(reply) == Refusal(error="broken: internal error: RuntimeError: kaput",
                                                                        reason="internal_error")
    # malformed requests (raw bytes through zenoh directly) get an ok:false reply, not a crash
    for payload, why in ((b"\xc1\xc1garbage", "not msgpack"), (msgpack.packb([1, 2]), "must be a msgpack map")):
        # a blocking get: off the loop, since the queryable's handler runs on this loop
        replies = await asyncio.to_thread(lambda: list(client._session.get(client.key("goal"), payload=payload, timeout=2.0)))
        assert len(replies) == 1
        r = msgpack.unpackb(replies[0].ok.payload.to_bytes())
        assert r["ok"] is False and why in r["error"]
    assert daemon.queryables()[0].bad_requests == 2
    with pytest.raises(TypeError, match="must be an async function"):
        daemon.declare_queryable("sync", lambda req: {})


async def test_query_without_responder_and_timeout(pair):
    daemon, client = pair
    with pytest.raises(BusError, match="nobody serves 'goal'"):
        await client.query("goal", {"op": "cancel"}, timeout=1.0)

    release = asyncio.Event()
    answered = []

    async def slow(req):  # answers only once the query has given up on it
        await release.wait()
        answered.append(True)
        return {}

    daemon.declare_queryable("slow", slow)
    await settle(client, "slow", query=True)
    t0 = time.monotonic()
    try:
        async with asyncio.timeout(60):  # a query that waited for its handler would wait for ever
            with pytest.raises(BusTimeout, match="no reply to 'slow' within 0.3 s"):
                await client.query("slow", {}, timeout=0.3)
    finally:
        release.set()
    took = time.monotonic() - t0
    assert took >= 0.29 and not answered, (took, answered)  # given up at its timeout (ms timers), not by a reply


async def test_publishers_are_declared_once_per_topic(pair):
    daemon, client = pair
    for _ in range(5):
        client.publish("pose", Pose(stamp=0, frame_id="map", x=0, y=0, theta=0))
    assert list(client._publishers) == ["pose"]
    with pytest.raises(ValueError, match="wildcard"):
        client.publish_bytes("health/*", b"x")
    with pytest.raises(TypeError, match="expected a Message"):
        client.publish("pose", {"x": 1})
    with pytest.raises(ValueError, match="bad topic"):
        client.key("/abs")


async def test_second_listener_on_same_port_names_the_endpoint(endpoint):
    first = Bus(AmrdConfig(services=[], bus=BusConfig(listen=[endpoint])))
    try:
        with pytest.raises(EndpointInUse, match=f"cannot listen on {endpoint}: address already in use"):
            Bus(AmrdConfig(services=[], bus=BusConfig(listen=[endpoint])))
    finally:
        first.close()


async def test_client_cannot_reach_a_missing_daemon(endpoint):
    """It fails at once: no scouting wait (zenoh's is 3 s), no connect retries. The first session
    a process opens also starts zenoh's runtime (a second on a loaded machine), so the second
    attempt is the one timed: normally milliseconds."""
    with pytest.raises(NotConnected, match=f"cannot reach {endpoint}"):
        Bus.client(endpoint)
    t0 = time.monotonic()
    with pytest.raises(NotConnected, match=f"cannot reach {endpoint}"):
        Bus.client(endpoint)
    took = time.monotonic() - t0
    assert took < 2.0, f"a refused connection took {took:.2f} s to report"


async def test_closed_bus_refuses_use(endpoint):
    b = Bus(AmrdConfig(services=[], bus=BusConfig(listen=[endpoint])))
    b.close()
    b.close()  # idempotent
    with pytest.raises(BusClosed):
        b.publish("pose", Pose(stamp=0, frame_id="map", x=0, y=0, theta=0))


async def test_per_topic_stats_are_bounded(pair, monkeypatch):
    import amrd.bus as bus_mod

    monkeypatch.setattr(bus_mod, "MAX_TRACKED_TOPICS", 3)
    daemon, client = pair
    sub = daemon.subscribe("fuzz/*", Pose, maxsize=64)
    await settle(client, "fuzz/t0")
    for i in range(6):
        client.publish_bytes(f"fuzz/t{i}", b"\xc1")
    await wait_until(lambda: sub.errors == 6, DELIVERY_S)
    stats = daemon.topic_stats()
    assert len(stats) == 4 and stats[bus_mod.OTHER_TOPICS]["decode_errors"] == 3


async def test_query_all_collects_every_replier(pair):
    daemon, client = pair

    def answer(name):
        async def handler(req):
            return {"name": name}
        return handler

    for name in ("a", "b", "c"):
        daemon.declare_queryable(f"svc/{name}/info", answer(name))
    for name in ("a", "b", "c"):  # each its own declaration: the first known says nothing of the others
        await settle(client, f"svc/{name}/info", query=True)
    replies = await client.query_all("svc/*/info", {}, timeout=2)
    assert sorted((t, r["name"]) for t, r in replies) == [("svc/a/info", "a"), ("svc/b/info", "b"), ("svc/c/info", "c")]


async def test_scope_undeclares_what_a_service_declared_and_keeps_counters(pair):
    daemon, client = pair
    scope = daemon.scoped("svc")
    sub = scope.subscribe("pose", Pose, maxsize=4)

    async def handler(req):
        return {}

    scope.declare_queryable("svc/q", handler)
    await settle(client, "pose")
    client.publish_bytes("pose", b"\xc1")
    client.publish("pose", Pose(stamp=0, frame_id="map", x=0, y=0, theta=0))
    await wait_until(lambda: sub.received == 1 and sub.errors == 1, DELIVERY_S)
    assert scope.counters() == {"bus.pose.received": 1, "bus.pose.drops": 0, "bus.pose.decode_errors": 1, "bus.pose.lost": 0}
    assert scope.closed is False and scope.prefix == "amr/amr1"  # unscoped attributes are the bus's
    scope.close()
    assert daemon.subscriptions() == [] and daemon.queryables() == []
    with pytest.raises(BusError, match="nobody serves 'svc/q'"):
        await client.query("svc/q", {}, timeout=1)
    scope.subscribe("pose", Pose)  # a restarted service declares again; totals carry over
    assert scope.counters()["bus.pose.decode_errors"] == 1


async def test_a_burst_wakes_a_waiting_reader_once_and_a_cancelled_reader_loses_nothing(pair):
    """The zenoh thread schedules at most one loop callback per waiting reader, however many
    samples arrive before the loop runs it (a stalled loop cannot pile up callbacks), and a
    reader cancelled while waiting leaves the next message in the queue."""
    daemon, client = pair
    sub = daemon.subscribe("pose", Pose, maxsize=100)
    await settle(client, "pose")
    releases = []
    release = sub._release
    sub._release = lambda w: (releases.append(w), release(w))  # what call_soon_threadsafe runs
    reader = asyncio.ensure_future(sub.get(timeout=DELIVERY_S))
    await asyncio.sleep(0)
    assert isinstance(sub._waiter, asyncio.Future)
    payload = Pose(stamp=0.0, frame_id="map", x=1.0, y=0.0, theta=0.0).encode()

    class Payload:
        def __len__(self) -> int:
            return len(payload)

        def to_bytes(self) -> bytes:
            return payload

    class Sample:  # the part of zenoh's Sample the callback reads
        key_expr = sub.key
        source_info = None

    Sample.payload = Payload()
    burst = threading.Thread(target=lambda: [sub._on_sample(Sample) for _ in range(20)])
    burst.start()
    burst.join()
    assert (await asyncio.wait_for(reader, DELIVERY_S)).x == 1.0
    assert len(releases) == 1 and sub.pending() == 19
    for _ in range(19):
        await sub.get(timeout=1)
    waiting = asyncio.ensure_future(sub.get())
    await asyncio.sleep(0)
    waiting.cancel()
    with pytest.raises(asyncio.CancelledError):
        await waiting
    sub._on_sample(Sample)  # arrives after the cancellation: queued for the next reader
    assert sub.pending() == 1 and (await sub.get(timeout=1)).x == 1.0


async def test_no_message_lost_when_timeouts_race_deliveries(pair):
    """Readers time out every few milliseconds while a publisher thread sends: each message is
    delivered exactly once and in order (a timeout racing a delivery leaves the message queued)."""
    daemon, client = pair
    sub = daemon.subscribe("pose", Pose, maxsize=1000)
    await settle(client, "pose")
    n = 300

    def send() -> None:
        for i in range(n):
            client.publish("pose", Pose(stamp=float(i), frame_id="map", x=float(i), y=0.0, theta=0.0))
            if i % 7 == 0:
                time.sleep(0.001)
            if i % 25 == 0:  # longer than any reader timeout: some timeouts surely fire
                time.sleep(0.006)

    sender = threading.Thread(target=send)
    got: list[float] = []
    timeouts = 0
    t_end = time.monotonic() + 20
    sender.start()
    try:
        while len(got) < n and time.monotonic() < t_end:
            try:
                got.append((await sub.get(timeout=0.0005 * (1 + len(got) % 4))).x)
            except TimeoutError:
                timeouts += 1
    finally:
        sender.join(10)
    assert got == [float(i) for i in range(n)]
    assert sub.drops == 0 and sub.pending() == 0 and sub.received == n
    assert timeouts > 0  # the race was exercised


async def test_drop_oldest_while_a_reader_waits_and_close_wakes_it(pair):
    daemon, client = pair
    sub = daemon.subscribe("pose", Pose, maxsize=2)
    await settle(client, "pose")
    reader = asyncio.ensure_future(sub.get(timeout=DELIVERY_S))
    await asyncio.sleep(0)
    assert sub._waiter is not None  # the reader waits on the queue's waiter
    client.publish("pose", Pose(stamp=0.0, frame_id="map", x=1.0, y=0.0, theta=0.0))
    assert (await asyncio.wait_for(reader, DELIVERY_S)).x == 1.0
    for i in range(5):  # nobody reading: the two newest stay
        client.publish("pose", Pose(stamp=0.0, frame_id="map", x=float(10 + i), y=0.0, theta=0.0))
    await wait_until(lambda: sub.received == 6, DELIVERY_S)
    assert sub.drops == 3 and [(await sub.get(timeout=1)).x for _ in range(2)] == [13.0, 14.0]
    second = asyncio.ensure_future(sub.get())
    await asyncio.sleep(0)
    with pytest.raises(BusError, match="already has a reader waiting"):
        await sub.get(timeout=1)
    sub.close()
    with pytest.raises(BusClosed):
        await asyncio.wait_for(second, DELIVERY_S)


async def test_the_daemons_messages_to_other_sessions_go_out_together_and_whole(pair):
    """Its own subscribers get each message at once; another session gets the same messages, in
    order, byte for byte, held until the batch period ends; a scan sends at once with what is
    held; a topic no other session subscribes is not held at all."""
    daemon, client = pair
    remote = client.subscribe("**", None, maxsize=100)
    await until_matched(daemon, "pose")  # the other session's subscriber (the only one yet)
    local = daemon.subscribe("**", None, maxsize=100)
    poses = [Pose(stamp=float(i), frame_id="map", x=1.0, y=2.0, theta=0.1) for i in range(4)]
    for i, p in enumerate(poses):
        daemon.publish("pose" if i % 2 else "odom", p)
    async with asyncio.timeout(5):
        got_local = [await local.get_item() for _ in poses]  # before the batch went out: none held here
    batch = daemon.stats()["remote_batch"]
    assert batch["period_s"] == pytest.approx(0.05) and batch["sent"] == 0, batch
    async with asyncio.timeout(10):
        got_remote = [await remote.get_item() for _ in poses]
    assert got_remote == got_local == [("pose" if i % 2 else "odom", p.encode()) for i, p in enumerate(poses)]
    batch = daemon.stats()["remote_batch"]
    assert (batch["sent"], batch["batches"]) == (4, 1), batch
    daemon.publish("odom", poses[0])
    daemon.publish("scan", scan(64))  # a flush topic: both go now, not after the period
    assert daemon.stats()["remote_batch"]["sent"] == 6
    async with asyncio.timeout(10):
        assert [(await remote.get_item())[0] for _ in range(2)] == ["odom", "scan"]
    remote.close()
    own = daemon.subscribe("nobody_else", None, maxsize=10)
    daemon.publish_bytes("nobody_else", b"x")
    async with asyncio.timeout(5):
        assert await own.get() == b"x"
    assert daemon.stats()["remote_batch"]["sent"] == 6  # nothing held for a topic only this session subscribes


async def test_a_batch_period_of_zero_sends_each_message_at_once(endpoint):
    daemon = Bus(AmrdConfig(services=[], bus=BusConfig(listen=[endpoint], remote_batch_period_s=0)))
    try:
        assert daemon.stats()["remote_batch"]["period_s"] == 0
        client = Bus.client(endpoint)
        try:
            sub = client.subscribe("pose", Pose, maxsize=10)
            await until_matched(daemon, "pose")
            daemon.publish("pose", Pose(stamp=3.0, frame_id="map", x=1.0, y=2.0, theta=0.1))
            assert daemon.stats()["remote_batch"]["sent"] == 1  # handed to zenoh in the publish, not held
            assert (await sub.get(timeout=10)).stamp == 3.0
            assert client.stats()["remote_batch"] is None  # a client sends each at once
        finally:
            client.close()
    finally:
        daemon.close()
