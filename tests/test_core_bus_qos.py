"""The bus's congestion control per topic (``bus.qos``) on real loopback sessions: a link made to
congest for real (the receiving session's zenoh thread held in a callback, so it stops reading
its socket and the sender's queue fills), then what must arrive arrives and what was dropped is
counted by the receiver."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest
import zenoh

from amrd.bus import Bus
from amrd.config import AmrdConfig, BusConfig, ConfigError, config_from_dict
from amrd.messages.types import NavStatus

from conftest import until_matched, wait_until

SCAN_BYTES = 60_000  # one zenoh batch (64 kB): a drop after wait_before_drop (1 ms), not fragments
FLOOD = 300          # 18 MB: more than the loopback socket buffers and zenoh's queue hold


class Stall:
    """A raw subscriber on ``session`` whose callback holds that session's receiving thread for
    the link until ``release()`` (or ``hold_s``): the link's sender then finds its queue full."""

    def __init__(self, bus: Bus, topic: str = "stall", hold_s: float = 20.0) -> None:
        self.entered = threading.Event()
        self._release = threading.Event()
        self.timed_out = False
        self.hold_s = hold_s
        # a direct callback runs on the link's own receiving thread (an indirect one, zenoh's
        # default, on a thread of its own fed by a channel: it would hold nothing)
        self._sub = bus._session.declare_subscriber(bus.key(topic), zenoh.handlers.Callback(self._held, indirect=False))

    def _held(self, sample: zenoh.Sample) -> None:
        self.entered.set()
        self.timed_out = not self._release.wait(self.hold_s)

    def release(self) -> None:
        self._release.set()

    def close(self) -> None:
        self._release.set()
        self._sub.undeclare()


def daemon_bus(endpoint: str, **bus) -> Bus:
    return Bus(AmrdConfig(services=[], bus=BusConfig(listen=[endpoint], **bus)))


@pytest.mark.timeout(120)
async def test_a_clients_map_gets_through_a_congested_link_and_the_scans_it_dropped_are_counted(endpoint):
    with daemon_bus(endpoint) as daemon, Bus.client(endpoint) as client:
        stall = Stall(daemon)
        scans = daemon.subscribe("scan", None, maxsize=10 * FLOOD)
        maps = daemon.subscribe("map", None, maxsize=4)
        try:
            for topic in ("stall", "scan", "map"):
                await until_matched(client, topic)
            client.publish_bytes("scan", b"first")  # each source's first message is its count's baseline
            await wait_until(lambda: scans.received, 30.0, "the first scan")
            client.publish_bytes("stall", b"")
            await asyncio.to_thread(stall.entered.wait, 10.0)
            assert stall.entered.is_set()
            for i in range(FLOOD):  # the scans: dropped once the link's queue is full
                client.publish_bytes("scan", i.to_bytes(4, "big") * (SCAN_BYTES // 4))
            # the latched map blocks (bus.qos) until the link has room: released from a thread,
            # since this put waits on the test's own loop
            threading.Timer(1.0, stall.release).start()
            client.publish_bytes("map", b"m" * 50_000)
            await wait_until(lambda: maps.received, 30.0, lambda: f"the 50 kB map (map: {maps.stats()})")
            client.publish_bytes("scan", b"last")  # a gap is seen at the next message that arrives
            await wait_until(lambda: scans.latest() == b"last", 30.0, lambda: f"the last scan ({scans.stats()})")
        finally:
            stall.close()
        stats = daemon.topic_stats()["scan"]
        assert not stall.timed_out
        assert maps.received == 1 and maps.latest() == b"m" * 50_000
        # every scan arrived or is counted lost, and the link really did drop some
        assert stats["received"] + stats["lost"] == FLOOD + 2 and stats["lost"] > 0, stats
        assert scans.stats()["lost"] == stats["lost"]


@pytest.mark.timeout(120)
async def test_the_daemons_map_waits_for_a_congested_client_off_the_event_loop(endpoint):
    """The daemon's latched map to a client whose link is congested: it arrives once the link
    has room, and the put does not hold the daemon's event loop (the sender thread waits)."""
    with daemon_bus(endpoint) as daemon, Bus.client(endpoint) as client:
        stall = Stall(client)
        scans = client.subscribe("scan", None, maxsize=10 * FLOOD)
        maps = client.subscribe("map", None, maxsize=4)
        try:
            for topic in ("stall", "scan", "map"):
                await until_matched(daemon, topic, remote_only=True)
            daemon.publish_bytes("scan", b"first")
            await wait_until(lambda: scans.received, 30.0, "the first scan")
            daemon.publish_bytes("stall", b"")
            await asyncio.to_thread(stall.entered.wait, 10.0)
            assert stall.entered.is_set()
            for i in range(FLOOD):
                daemon.publish_bytes("scan", i.to_bytes(4, "big") * (SCAN_BYTES // 4))
            daemon.publish_bytes("map", b"m" * 50_000)
            daemon.flush_remote()
            # back on the loop while the link is still held: nothing here waited for it
            assert not stall.timed_out and not maps.received
            stall.release()
            await wait_until(lambda: maps.received, 30.0, lambda: f"the 50 kB map (map: {maps.stats()})")
            daemon.publish_bytes("scan", b"last")
            await wait_until(lambda: scans.latest() == b"last", 30.0, lambda: f"the last scan ({scans.stats()})")
        finally:
            stall.close()
        stats = client.topic_stats()["scan"]
        assert maps.latest() == b"m" * 50_000
        assert stats["received"] + stats["lost"] == FLOOD + 2 and stats["lost"] > 0, stats
        assert daemon.stats()["remote_batch"]["bulk_sent"] >= 1


def test_qos_patterns_are_checked_and_a_blocking_client_blocks_every_topic(endpoint):
    with pytest.raises(ConfigError, match="qos"):
        config_from_dict({"bus": {"qos": {"/map": {"congestion": "block"}}}})
    with pytest.raises(ConfigError, match="congestion"):
        config_from_dict({"bus": {"qos": {"map": {"congestion": "sometimes"}}}})
    cfg = config_from_dict({"services": [], "bus": {"listen": ["tcp/127.0.0.1:0"]}})
    assert cfg.bus.qos["map"].congestion == "block" and cfg.bus.qos["scan"].congestion == "drop"
    with daemon_bus(endpoint) as daemon, Bus.client(endpoint, block=True) as replayer:
        assert daemon.qos_for("scan") == (zenoh.CongestionControl.DROP, zenoh.Priority.DATA)
        assert daemon.qos_for("map") == (zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA_LOW)
        assert daemon.qos_for("odom") == (zenoh.CongestionControl.DROP, zenoh.Priority.DATA)
        assert replayer.qos_for("scan") == (zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("period_s", [0.05, 0.0])
async def test_a_goals_feedback_waits_for_a_client_that_stopped_reading_off_the_event_loop(endpoint, period_s):
    """``nav/feedback`` blocks (``bus.qos``): to a client that stopped reading, a flood of them
    all arrive, in order, once the link has room, and not one of the daemon's puts waited for the
    link on its event loop (with the batching off too): a stalled laptop must not stall the
    services that drive the robot."""
    with daemon_bus(endpoint, remote_batch_period_s=period_s) as daemon, Bus.client(endpoint) as client:
        stall = Stall(client)
        feedback = client.subscribe("nav/feedback", None, maxsize=2 * FLOOD)
        try:
            for topic in ("stall", "nav/feedback"):
                await until_matched(daemon, topic, remote_only=True)
            daemon.publish_bytes("stall", b"")
            await asyncio.to_thread(stall.entered.wait, 10.0)
            assert stall.entered.is_set()
            for i in range(FLOOD):
                daemon.publish_bytes("nav/feedback", i.to_bytes(4, "big") * (SCAN_BYTES // 4))
            # back on the loop with the link still held: no put waited for it here
            assert not stall.timed_out and not feedback.received
            assert daemon.stats()["remote_batch"]["bulk_pending"] > 0  # the link really is congested
            stall.release()
            await wait_until(lambda: feedback.received == FLOOD, 60.0, lambda: f"all {FLOOD} feedbacks ({feedback.stats()})")
        finally:
            stall.close()
        got = [int.from_bytes((await feedback.get(timeout=5))[:4], "big") for _ in range(FLOOD)]
        assert got == list(range(FLOOD))
        assert client.topic_stats()["nav/feedback"]["lost"] == 0


@pytest.mark.timeout(120)
async def test_a_client_that_stops_reading_a_blocking_topic_is_let_go_at_the_bound_and_the_others_get_everything(endpoint):
    """bus.qos 'block' (a goal's status) towards a client that stops reading its link (its zenoh
    thread held): the daemon's puts wait for it at most ``bus.block_wait_before_close_s``, then
    zenoh closes that client's link. Meanwhile the daemon's loop never waits, another client
    gets every status, late by about the bound, none lost; the frozen client, reading again,
    reconnects, gets what comes after and counts what it missed as lost."""
    bound = 1.0
    with daemon_bus(endpoint, block_wait_before_close_s=bound) as daemon, Bus.client(endpoint) as frozen, \
            Bus.client(endpoint) as healthy:
        stall = Stall(frozen)
        missed = frozen.subscribe("nav/status", NavStatus, maxsize=100_000)
        got = healthy.subscribe("nav/status", NavStatus, maxsize=100_000)
        arrivals: list[float] = []

        async def keep() -> None:
            async for _ in got:
                arrivals.append(time.monotonic())

        keeper = asyncio.ensure_future(keep())
        try:
            await until_matched(daemon, "stall", remote_only=True)
            await until_matched(daemon, "nav/status", remote_only=True)
            daemon.publish_bytes("stall", b"")
            daemon.flush_remote()
            await asyncio.to_thread(stall.entered.wait, 10.0)
            assert stall.entered.is_set()
            sent, lag = 0, 0.0
            detail = "x" * 30_000  # 18 MB in all: more than the loopback socket buffers and zenoh's queue hold
            t0 = time.monotonic()
            while time.monotonic() - t0 < 3.0 * bound:
                t = time.monotonic()
                daemon.publish("nav/status", NavStatus(stamp=t, goal_id=1, state="driving", previous="planning", detail=detail))
                sent += 1
                await asyncio.sleep(0.005)
                lag = max(lag, time.monotonic() - t)
            await wait_until(lambda: len(arrivals) >= sent, 30.0, lambda: f"{sent} statuses at the healthy client, {len(arrivals)} came")
            stall.release()
            # the frozen client's link was closed: reading again, it reconnects and gets the next ones
            async with asyncio.timeout(30):
                while missed.received == 0 or missed.latest().state != "succeeded":
                    daemon.publish("nav/status", NavStatus(stamp=time.monotonic(), goal_id=1, state="succeeded", previous="driving"))
                    await asyncio.sleep(0.2)
        finally:
            keeper.cancel()
            stall.close()
        gaps = [b - a for a, b in zip(arrivals, arrivals[1:])]
        assert healthy.topic_stats()["nav/status"]["lost"] == 0
        # the healthy client waited for the frozen one about the bound, once, not until the release
        assert 0.7 * bound <= max(gaps) <= bound + 2.0, max(gaps)
        assert lag < 0.5 * bound, f"the daemon's loop waited {lag:.2f} s"
        assert frozen.topic_stats()["nav/status"]["lost"] > 0  # what it missed while it did not read
        assert not stall.timed_out
