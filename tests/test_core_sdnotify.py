"""systemd notify protocol against real AF_UNIX datagram sockets made by the test."""

from __future__ import annotations

import asyncio
import os
import socket
import time

import pytest

from amrd.config import AmrdConfig, BusConfig
from amrd.daemon import Daemon
from amrd.sdnotify import SdNotifier


@pytest.fixture
def notify_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.setblocking(False)
    try:
        yield path, s
    finally:
        s.close()


def drain(sock: socket.socket) -> list[tuple[float, str]]:
    out = []
    while True:
        try:
            out.append((time.monotonic(), sock.recv(4096).decode()))
        except BlockingIOError:
            return out


async def collect(sock: socket.socket, seconds: float) -> list[tuple[float, str]]:
    """Receive datagrams on the loop for ``seconds`` (timestamped at arrival)."""
    loop = asyncio.get_running_loop()
    got: list[tuple[float, str]] = []
    loop.add_reader(sock.fileno(), lambda: got.extend(drain(sock)))
    try:
        await asyncio.sleep(seconds)
    finally:
        loop.remove_reader(sock.fileno())
    got.extend(drain(sock))
    return got


def test_messages_and_fields(notify_socket):
    path, sock = notify_socket
    n = SdNotifier({"NOTIFY_SOCKET": path})
    assert n.enabled and n.watchdog_interval_s is None
    assert n.ready(status="running 3/3 services")
    assert n.status("line\nbreak")
    assert n.stopping()
    assert [m for _, m in drain(sock)] == ["READY=1\nSTATUS=running 3/3 services", "STATUS=line break", "STOPPING=1"]
    n.close()


def test_abstract_socket_name():
    name = f"amrd-test-{os.getpid()}-{time.monotonic_ns()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    try:
        n = SdNotifier({"NOTIFY_SOCKET": "@" + name})
        assert n.ready()
        assert s.recv(100) == b"READY=1"
        n.close()
    finally:
        s.close()


def test_disabled_and_unreachable_never_raise(tmp_path):
    assert not SdNotifier({}).ready()
    assert not SdNotifier({"NOTIFY_SOCKET": "relative/path"}).enabled
    assert not SdNotifier({"NOTIFY_SOCKET": str(tmp_path / "x.sock")}, enabled=True).ready()  # nobody listens: no exception
    assert SdNotifier({"NOTIFY_SOCKET": str(tmp_path / "x.sock")}, enabled=False).enabled is False


def test_watchdog_interval_rules():
    assert SdNotifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "10000000"}).watchdog_interval_s == 5.0
    assert SdNotifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "4000000", "WATCHDOG_PID": str(os.getpid())}).watchdog_interval_s == 2.0
    assert SdNotifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "4000000", "WATCHDOG_PID": "1"}).watchdog_interval_s is None
    assert SdNotifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "soon"}).watchdog_interval_s is None
    assert SdNotifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "4000000"}, watchdog=False).watchdog_interval_s is None


async def test_watchdog_pings_from_the_loop_and_stop_when_it_blocks(notify_socket):
    path, sock = notify_socket
    n = SdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "100000"})  # ping every 50 ms
    task = asyncio.create_task(n.run_watchdog())
    try:
        before = await collect(sock, 0.5)
        t_block = time.monotonic()
        time.sleep(0.6)  # the event loop is blocked: no pings may be sent now
        t_unblock = time.monotonic()
        after = await collect(sock, 0.3)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        n.close()
    assert {m for _, m in before + after} == {"WATCHDOG=1"}
    assert 5 <= len(before) <= 12, len(before)  # about 10 at 50 ms
    # The blocked stretch: datagrams sent during it would be queued in the socket and arrive
    # (be drained) at once after it; the arrival times show none were sent while blocked.
    queued_while_blocked = [t for t, _ in after if t - t_unblock < 0.01]
    assert len(queued_while_blocked) <= 1, after  # at most the ping sent as the loop resumes
    assert len(after) >= 3  # pinging again at the normal rate once the loop runs
    assert t_unblock - t_block >= 0.6


async def test_daemon_sends_ready_after_services_and_stopping(notify_socket, endpoint, monkeypatch):
    path, sock = notify_socket
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "200000")
    d = Daemon(AmrdConfig(services=["crashy"], bus=BusConfig(listen=[endpoint])),
               extras={"crashy": {"crash_after_s": "never"}})
    try:
        await asyncio.wait_for(d.start(), 10)
        assert d.health()["crashy"]["state"] == "running"
        msgs = [m for _, m in await collect(sock, 0.35)]
    finally:
        await asyncio.wait_for(d.stop(), 10)
    msgs += [m for _, m in drain(sock)]
    ready = [i for i, m in enumerate(msgs) if m.startswith("READY=1")]
    assert len(ready) == 1 and "STATUS=running 1/1 services" in msgs[ready[0]]
    assert any(m.startswith("STATUS=starting crashy") for m in msgs[:ready[0]])
    assert msgs.count("WATCHDOG=1") >= 2
    assert msgs[-1].startswith("STOPPING=1")


async def test_status_line_follows_service_states(notify_socket, endpoint, monkeypatch):
    from amrd.config import SupervisorConfig

    path, sock = notify_socket
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    cfg = AmrdConfig(services=["crashy"], bus=BusConfig(listen=[endpoint]),
                     supervisor=SupervisorConfig(max_restarts=0, health_period_s=0.05))
    d = Daemon(cfg, extras={"crashy": {"crash_after_s": 0.1}})
    try:
        await asyncio.wait_for(d.start(), 10)
        msgs = [m for _, m in await collect(sock, 0.6)]
    finally:
        await asyncio.wait_for(d.stop(), 10)
    assert "STATUS=running 0/1 services; crashy failed" in msgs, msgs
