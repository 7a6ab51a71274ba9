"""The safe state: a critical service that fails stops the motors, the daemon says
``degraded`` (status, systemd STATUS=) and stops feeding the watchdog; READY=1 waits for every
critical service. Real NOTIFY_SOCKET datagram sockets, the simulated MCU link with real bytes."""

from __future__ import annotations

import asyncio
import socket
import time

import pytest

from amrd.bus import Bus
from amrd.clock import Clock
from amrd.config import config_from_dict
from amrd.daemon import Daemon
from amrd.messages.types import McuFeedback, VelocityCommand
from amrd.sim.world import SimWorld

from conftest import wait_until

# the speed the i2c_writer turns into 30 % duty cycle on both wheels (eq. 5.9 inverted)
V_30_PCT_MPS = (30.0 - 9.855) / 37.299


class Received:
    """Datagrams read on the loop as they arrive (a unix datagram queue holds only about 10)."""

    def __init__(self, sock):
        self.sock = sock
        self.got = []

    def read(self):
        while True:
            try:
                self.got.append((time.monotonic(), self.sock.recv(4096).decode()))
            except BlockingIOError:
                return


@pytest.fixture
async def notify_socket(tmp_path, monkeypatch):
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.setblocking(False)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    rx = Received(s)
    loop = asyncio.get_running_loop()
    loop.add_reader(s.fileno(), rx.read)
    try:
        yield rx
    finally:
        loop.remove_reader(s.fileno())
        s.close()


def drain(rx):
    rx.read()
    out, rx.got = rx.got, []
    return out


def supervisor(**extra):
    return {"max_restarts": 0, "backoff_initial_s": 0.05, "health_period_s": 0.05, **extra}


async def test_a_failed_critical_service_degrades_the_daemon_and_stops_the_watchdog(notify_socket, endpoint, monkeypatch):
    monkeypatch.setenv("WATCHDOG_USEC", "100000")  # ping every 50 ms
    cfg = config_from_dict({"services": ["crashy"], "bus": {"listen": [endpoint]},
                            "supervisor": supervisor(critical={"crashy": True})})
    d = Daemon(cfg, extras={"crashy": {"crash_after_s": 0.4}})
    try:
        await asyncio.wait_for(d.start(), 10)
        await wait_until(lambda: d.state == "degraded" and d.motor_stop, 10, "the safe state")
        t_degraded = time.monotonic()
        # the pings come from the watchdog's task, which the safe state ends: once it is done
        # none can follow, and the STATUS line has come (datagrams are read as they arrive)
        await wait_until(lambda: d._watchdog_task is not None and d._watchdog_task.done()
                         and any(m.startswith("STATUS=degraded") for _, m in notify_socket.got), 10,
                         lambda: f"the watchdog task to end and STATUS=degraded ({[m for _, m in notify_socket.got][-5:]})")
        msgs = drain(notify_socket)
        with Bus.client(endpoint) as client:
            reply = await client.query("status", {}, timeout=3.0)
    finally:
        await asyncio.wait_for(d.stop(), 10)
    texts = [m for _, m in msgs]
    assert any(m.startswith("READY=1") for m in texts)  # crashy ran at start: READY was right then
    degraded = [m for m in texts if m.startswith("STATUS=degraded: critical crashy failed")]
    assert degraded, texts
    pings_after = [t for t, m in msgs if m == "WATCHDOG=1" and t > t_degraded + 0.06]
    assert texts.count("WATCHDOG=1") >= 3 and pings_after == []
    assert reply["state"] == "degraded" and "crashy" in reply["daemon"]["counters"]["degraded_reason"]


async def test_a_failed_noncritical_service_leaves_the_daemon_running(notify_socket, endpoint, monkeypatch):
    monkeypatch.setenv("WATCHDOG_USEC", "100000")
    cfg = config_from_dict({"services": ["crashy"], "bus": {"listen": [endpoint]}, "supervisor": supervisor()})
    d = Daemon(cfg, extras={"crashy": {"crash_after_s": 0.1}})
    try:
        await asyncio.wait_for(d.start(), 10)
        await wait_until(lambda: d.health()["crashy"]["state"] == "failed", 10, "crashy failed")
        t_failed = time.monotonic()
        # the watchdog still fed after the failure: pings keep coming (the positive signal)
        await wait_until(lambda: sum(1 for t, m in notify_socket.got if m == "WATCHDOG=1" and t > t_failed) >= 3, 10,
                         lambda: f"3 pings after the failure ({[m for _, m in notify_socket.got][-5:]})")
        msgs = drain(notify_socket)
        assert d.state == "running" and d.failed_critical == []
    finally:
        await asyncio.wait_for(d.stop(), 10)
    assert [m for _, m in msgs][-1] == "WATCHDOG=1" or any(m == "WATCHDOG=1" for _, m in msgs[-3:])


async def test_ready_waits_for_every_critical_service(notify_socket, endpoint):
    for critical, expect_ready in ((True, False), (False, True)):
        cfg = config_from_dict({"services": ["crashy"], "bus": {"listen": [endpoint]},
                                "supervisor": {"max_restarts": 100, "backoff_initial_s": 0.05, "backoff_max_s": 0.05,
                                               "critical": {"crashy": critical}}})
        d = Daemon(cfg, extras={"crashy": {"crash_in": "start"}})
        try:
            await asyncio.wait_for(d.start(), 10)
            await wait_until(lambda: d.runners["crashy"].restarts >= 2, 20,
                             lambda: f"several failed starts (restarts {d.runners['crashy'].restarts})")
            msgs = [m for _, m in drain(notify_socket)]
        finally:
            await asyncio.wait_for(d.stop(), 10)
        assert any(m.startswith("READY=1") for m in msgs) is expect_ready, (critical, msgs)
        if critical:
            assert any("READY waits for critical crashy" in m for m in msgs), msgs


async def test_a_critical_failure_stops_wheels_that_are_still_commanded(endpoint):
    """The motor path is alive and commands keep coming; a critical service fails: the i2c
    writer is stopped by the safe state (zero duty cycles), so the true robot stops."""
    config = config_from_dict({
        "services": ["sim_world", "uart_reader", "i2c_writer", "crashy"],
        "bus": {"listen": [endpoint]},
        "mcu": {"control_mode": "computer", "i2c": {"backend": "sim"}},
        "sim": {"physics": {"wheel_speed_noise_pct": 0.0}},
        "supervisor": supervisor(critical={"crashy": True}),
    })
    clock = Clock()
    world = SimWorld(config, clock)
    daemon = Daemon(config, clock=clock, extras={**world.prepare(config), "crashy": {"crash_after_s": 1.5}})
    try:
        await daemon.start()
        feedback = daemon.bus.subscribe("mcu/feedback", McuFeedback, maxsize=64)
        await asyncio.wait_for(feedback.get(), 10.0)
        feedback.close()
        moving_seen = False
        t_end = clock.now() + 6.0
        t_safe = None
        while clock.now() < t_end:
            # the motor stage's input, on the daemon's own session (30 % on both wheels)
            daemon.bus.publish("cmd/vel/safe", VelocityCommand(stamp=clock.now(), v_mps=V_30_PCT_MPS, omega_radps=0.0))
            moving_seen |= world.state.v > 0.3
            if t_safe is None and daemon.state == "degraded":
                t_safe = clock.now()
            await clock.sleep(0.05)
        assert moving_seen, "the commands drove the robot before the failure"
        assert t_safe is not None and daemon.motor_stop.startswith("i2c_writer stopped")
        assert world.motor_command() == (0.0, 0.0) and abs(world.state.v) < 1e-3  # stopped, commands or not
        assert daemon.health()["i2c_writer"]["state"] == "stopped"
    finally:
        await daemon.stop()
        world.close()


async def test_a_critical_failure_latches_the_arbiters_stop_and_keeps_it_latched(endpoint):
    cfg = config_from_dict({"services": ["arbiter", "crashy"], "bus": {"listen": [endpoint]},
                            "supervisor": supervisor(critical={"crashy": True})})
    d = Daemon(cfg, extras={"crashy": {"crash_after_s": 0.3}})
    try:
        await asyncio.wait_for(d.start(), 20)
        arbiter = d.service("arbiter")
        assert arbiter.stop_latched is False
        await wait_until(lambda: d.motor_stop, 10, "the safe state")
        assert d.motor_stop == "arbiter stop engaged" and arbiter.stop_latched
        assert "critical service crashy failed" in arbiter.stop_reason
        assert d.health()["arbiter"]["state"] in ("running", "degraded")  # it holds the stop; nothing is torn down
        with Bus.client(endpoint) as client:  # an operator releases it: the daemon engages it again
            reply = await client.query("cmd/stop", {"op": "release"}, timeout=3.0)
            assert reply["ok"] and reply["stop_latched"] is False
            await wait_until(lambda: arbiter.stop_latched, 3, "the stop engaged again")
    finally:
        await asyncio.wait_for(d.stop(), 10)
