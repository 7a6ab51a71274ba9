"""Bounded resources on real loopback sessions: per-topic payload limits checked before decoding,
a transport cap that zenoh enforces before reassembly, query request limits, and the opt-in
per-client rate limit (zenoh downsampling, per remote session)."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import zenoh

from amrd.bus import Bus
from amrd.config import config_from_dict
from amrd.messages.types import KeyboardCommand

from conftest import free_tcp_port, until_matched, wait_until


def daemon_bus(port, **limits):
    return Bus(config_from_dict({"services": [], "bus": {"listen": [f"tcp/127.0.0.1:{port}"], "limits": limits}}))


async def test_payloads_over_their_topic_limit_are_dropped_before_decoding():
    port = free_tcp_port()
    with daemon_bus(port, max_message_bytes=2048, topic_max_bytes={"cmd/**": 256, "map": 100_000}) as robot:
        keyboard = robot.subscribe("cmd/keyboard", KeyboardCommand)
        raw_map = robot.subscribe("map", None, maxsize=8)
        everything = robot.subscribe("**", None, maxsize=64)
        async def echo(request):
            return {"ok": True, "n": len(request)}
        robot.declare_queryable("goal", echo)
        assert robot.max_bytes_for("cmd/keyboard") == 256 and robot.max_bytes_for("scan") == 2048
        with Bus.client(f"tcp/127.0.0.1:{port}") as client:
            for topic in ("cmd/keyboard", "map", "scan"):
                await until_matched(client, topic)
            client.publish_bytes("cmd/keyboard", b"\x00" * 10_000)        # over 256: counted, not decoded
            client.publish("cmd/keyboard", KeyboardCommand(stamp=1.0, linear=1, angular=0))
            # within the map's limit; the map blocks on a congested link (bus.qos): with zenoh's
            # default drop a loaded machine starving its sending thread lost it for good (3 of 6
            # runs beside a CPU hog at load 7-18)
            client.publish_bytes("map", b"m" * 50_000)
            # (sent once the 50 kB map is in: zenoh may drop a fragmented message still in flight
            # when the link refuses an oversized one behind it; 1 in 6 runs lost the 50 kB map)
            await wait_until(lambda: raw_map.received, 30.0, lambda: f"the 50 kB map (map: {raw_map.stats()})")
            # over the default; before the 300 kB map: a message behind one the transport refuses
            # may go with it (beside a CPU hog this scan never came, 1 in 4 runs); a scan drops on
            # a congested link (bus.qos), and this one must arrive to be refused: put blocking
            client._session.put(client.key("scan"), b"s" * 5_000, congestion_control=zenoh.CongestionControl.BLOCK)
            # the machine may be loaded: wait for what must arrive (milliseconds, normally)
            await wait_until(lambda: keyboard.received and robot.topic_stats().get("scan", {}).get("decode_errors"), 30.0,
                             lambda: f"the keyboard command and the scan's refusal (keyboard: {keyboard.stats()}, "
                                     f"scan: {robot.topic_stats().get('scan')})")
            client.publish_bytes("map", b"M" * 300_000)                  # over the map's limit and the transport cap
            await asyncio.sleep(0.3)
            reply = await client.query("goal", {"x": "y" * 100_000}, timeout=10.0)
            small = await client.query("goal", {"op": "status"}, timeout=10.0)
        assert keyboard.received == 1 and keyboard.errors == 1 and "exceeds the 256-byte limit" in keyboard.last_error
        # the 300 kB map is never delivered: zenoh's transport cap drops it, or (it does not always
        # before the transport's first fragments are in) the topic limit counts it
        assert raw_map.received == 1 and raw_map.errors <= 1 and len(raw_map.latest()) == 50_000
        stats = robot.topic_stats()
        assert stats["scan"]["decode_errors"] == 1 and stats["scan"]["received"] == 0
        assert everything.received == 2  # the keyboard command and the 50 kB map; the rest refused
        assert reply["ok"] is False and "exceeds the 65536-byte limit" in reply["error"]
        assert small == {"ok": True, "n": 1}


async def test_an_opt_in_rate_limit_holds_each_client_separately():
    port = free_tcp_port()
    with daemon_bus(port, remote_rate_hz={"cmd/**": 20.0}) as robot:
        got: dict[int, int] = {}
        sub = robot.subscribe("cmd/keyboard", KeyboardCommand, maxsize=10_000)
        with Bus.client(f"tcp/127.0.0.1:{port}") as a, Bus.client(f"tcp/127.0.0.1:{port}") as b:
            await until_matched(a, "cmd/keyboard")
            await until_matched(b, "cmd/keyboard")
            # at least 1 s and at least 300 rounds (a loaded machine runs fewer rounds a second):
            # each client sends far faster than its 20 per second
            t0 = time.monotonic()
            rounds = 0
            while rounds < 300 or time.monotonic() < t0 + 1.0:
                a.publish("cmd/keyboard", KeyboardCommand(stamp=1.0, linear=1, angular=0))
                b.publish("cmd/keyboard", KeyboardCommand(stamp=2.0, linear=1, angular=0))
                robot.publish("cmd/keyboard", KeyboardCommand(stamp=3.0, linear=1, angular=0))  # the daemon's own
                rounds += 1
                await asyncio.sleep(0.003)
            sent_s = time.monotonic() - t0
            await asyncio.sleep(0.3)
        while sub.pending():
            m = await sub.get(timeout=1.0)
            got[int(m.stamp)] = got.get(int(m.stamp), 0) + 1
        most = 20.0 * sent_s + 6  # the limit over the sending time, and a few of the settle's edges
        assert 10 <= got[1] <= most and 10 <= got[2] <= most, (got, rounds, sent_s)  # each client at about 20 per second
        assert got[3] == rounds, (got, rounds, sent_s)                               # local publishers are not limited


LARGE_SENDER = textwrap.dedent('''
    import sys, time
    from amrd.bus import Bus
    with Bus.client(sys.argv[1]) as bus:
        probe = bus._session.declare_publisher(bus.key("map"))  # a put before the daemon's subscriber is known is lost
        t_end = time.monotonic() + 30
        while not probe.matching_status.matching:
            assert time.monotonic() < t_end, "the daemon's subscriber of map never known"
            time.sleep(0.01)
        probe.undeclare()
        for _ in range(3):
            bus.publish_bytes("map", b"m" * 1_000_000)   # far over zenoh's 3 kB shared-memory threshold
            time.sleep(0.1)
        time.sleep(0.5)
''')


def _shared_memory_mappings() -> list[str]:
    return [line.split()[-1] for line in Path("/proc/self/maps").read_text().splitlines() if line.rstrip().endswith(".zenoh")]


async def test_a_local_clients_large_messages_do_not_pin_its_shared_memory_in_the_daemon():
    # zenoh maps a sending local session's 16 MB pool and keeps it after that session is gone
    # (zenoh#2787): with shared memory off the message comes over the socket and nothing is kept
    port = free_tcp_port()
    with daemon_bus(port, topic_max_bytes={"map": 2_000_000}) as robot:
        raw_map = robot.subscribe("map", None, maxsize=8)
        r = await asyncio.to_thread(subprocess.run, [sys.executable, "-c", LARGE_SENDER, f"tcp/127.0.0.1:{port}"],
                                    capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        async with asyncio.timeout(30):
            while raw_map.received < 1:
                await asyncio.sleep(0.05)
        assert len(raw_map.latest()) == 1_000_000
        assert _shared_memory_mappings() == []
