"""The bus's congestion control per topic (``bus.qos``) on real loopback sessions: a link made to
congest for real (the receiving session's zenoh thread held in a callback, so it stops reading
its socket and the sender's queue fills), then what must arrive arrives and what was dropped is
counted by the receiver."""

from __future__ import annotations

import asyncio
import threading

import pytest
import zenoh

from amrd.bus import Bus
from amrd.config import AmrdConfig, BusConfig, ConfigError, config_from_dict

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
