"""The ``lidar`` service over a real zenoh session on loopback: the driver on the emulator's pty
publishes ``scan`` to a remote subscriber; health shows the device, the counters, an unplugged
device and a device that stays in Error. Stopping the service (cancel run, then stop(), as the
supervisor does) fits well within the supervisor's stop timeout, also when the cancellation lands
in the same loop step in which a read of the scan stream completes (the race that made Python
3.11's wait_for swallow it, and the daemon wait its 3 s stop timeout)."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time

import numpy as np
import pytest
import structlog

from amrd.bus import Bus
from amrd.clock import Clock
from amrd.config import config_from_dict
from amrd.drivers.rplidar import RPLidarDriver
from amrd.drivers.serial import SerialClosed, open_serial
from amrd.messages import LaserScan
from amrd.protocol import rplidar as P
from amrd.service import HealthCounters, ServiceContext
from amrd.services.lidar import LidarService

from conftest import LoopLag, wait_until
from test_rplidar_support import (
    fast_lidar_config,
    fast_sim_config,
    noise_sigma_m,
    room_source,
    running_emulator,
)


def _config(endpoint: str, port: str, **lidar):
    lc = fast_lidar_config(port, **lidar).model_dump()
    return config_from_dict({"services": ["lidar"], "bus": {"listen": [endpoint], "multicast_scouting": False}, "lidar": lc})


@contextlib.asynccontextmanager
async def lidar_service(config, bus, clock):
    ctx = ServiceContext("lidar", config, bus, clock, structlog.get_logger("test"), HealthCounters())
    svc = LidarService(ctx)
    await svc.start()
    task = asyncio.get_running_loop().create_task(svc.run())
    try:
        yield svc
    finally:
        task.cancel()
        await asyncio.wait({task}, timeout=3)
        await svc.stop()


async def test_lidar_service_publishes_scans_to_a_remote_subscriber_and_reports_health(endpoint):
    clock = Clock()
    async with running_emulator() as emu:
        config = _config(endpoint, emu.path)
        bus = Bus(config)
        client = None
        try:
            client = Bus.client(endpoint)
            sub = client.subscribe("scan", LaserScan, maxsize=10)
            async with lidar_service(config, bus, clock) as svc:
                scans = []
                # a revolution's time is measured on this loop's clock, where the emulator's writes
                # and the driver's reads may each be late by the loop's lateness: the bound grows by it
                async with LoopLag() as lag:
                    while len(scans) < 4:  # the first after connecting and spinning up; a wall bound for a stall
                        scans.append(await sub.get(timeout=20))
                tol = 0.01 + 2 * lag.quantile(1.0)
                for s in scans[1:]:
                    truth = room_source()(s.angle.astype(np.float64), 0.0)
                    sigma = noise_sigma_m(truth, fast_sim_config())
                    assert np.mean(np.abs(s.range - truth) <= 4 * sigma + 0.01) > 0.995
                    assert s.frame_id == "laser"
                    assert abs(s.scan_time - 1 / 15) < tol, f"scan time {s.scan_time:.4f} s, bound {tol:.4f} s, {emu.stats}"
                    assert -math.pi <= s.angle.min() and s.angle.max() <= math.pi
                # every published scan syncs health; the rate gauge is smoothed over host arrival
                # stamps, so a revolution the loaded machine delivered late moves it: wait for it
                # to settle, bounded in revolutions (a few seconds of scanning), not in seconds
                c = svc.health.counters
                revs0 = c["revolutions"]
                await wait_until(lambda: c["state"] == "scanning" and abs(c["rate_hz"] - 15.0) < 3.0
                                 or c["revolutions"] > revs0 + SETTLE_REVOLUTIONS, 60,
                                 lambda: f"the rate gauge to settle (counters {dict(c)})")
                assert (c["model"], c["firmware"], c["mode"], c["state"]) == ("A3M1", "1.29", "Sensitivity", "scanning")
                assert c["revolutions"] >= 4 and c["points"] > 3000 and c["bad_packets"] == 0
                assert abs(c["rate_hz"] - 15.0) < 3.0, f"rate gauge unsettled after {c['revolutions'] - revs0} revolutions: {dict(c)}"
                assert svc.health.degraded_reason == ""
                # pull the device: health degrades, then recovers when it is back
                emu.unplug()
                await wait_until(lambda: svc.health.degraded_reason.startswith("lidar disconnected"), 20,
                                 lambda: f"degraded health (reason {svc.health.degraded_reason!r}, counters {dict(c)})")
                emu.replug()
                await wait_until(lambda: svc.health.degraded_reason == "" and svc.health.counters["reconnects"] == 1, 30,
                                 lambda: f"recovery (reason {svc.health.degraded_reason!r}, counters {dict(c)})")
                assert svc.health.counters["link_losses"] >= 1
            await _device_stopped(emu)  # stopping the service stopped the device
        finally:
            if client is not None:
                client.close()
            bus.close()


async def test_a_lidar_that_falls_silent_degrades_the_service_and_comes_back(endpoint):
    """The port stays open but no byte arrives (a broken TX line, a hung sensor): no scan is
    published, so the stages downstream stop on their own timeouts; the service says why and
    takes the device back once it talks again, without a restart."""
    async with running_emulator() as emu:
        config = _config(endpoint, emu.path)
        bus = Bus(config)
        try:
            scans = bus.subscribe("scan", LaserScan, maxsize=100)
            async with lidar_service(config, bus, Clock()) as svc:
                await wait_until(lambda: scans.received >= 2, 8, "scans")
                write, dropped = emu.pty.write, []
                emu.pty.write = lambda data: dropped.append(len(data)) or len(data)  # the bytes never arrive
                try:
                    # the read times out after lidar.read_timeout_s: a link loss (the port is open, so
                    # nothing else can end the session), then reconnect attempts unanswered too; the
                    # reason names the state and the last error (which of them depends on the timing)
                    await wait_until(lambda: svc.driver.status.link_losses >= 1
                                     and svc.health.degraded_reason.startswith(("lidar disconnected", "lidar connecting")),
                                     config.lidar.read_timeout_s + 10, "degraded health")
                    n = scans.received
                    await asyncio.sleep(0.5)
                    assert scans.received == n  # silent device, no scan
                finally:
                    emu.pty.write = write
                await wait_until(lambda: svc.health.degraded_reason == "" and scans.received >= n + 2, 20, "recovery")
                assert svc.health.counters["link_losses"] >= 1 and sum(dropped) > 0
        finally:
            bus.close()


async def test_lidar_service_degrades_with_a_clear_reason_when_the_device_stays_in_error(endpoint):
    async with running_emulator() as emu:
        emu.set_health(P.HealthStatus.ERROR, 0x8003, clears_on_reset=False)
        config = _config(endpoint, emu.path, health_error_resets=1, health_retry_s=30.0)
        bus = Bus(config)
        try:
            async with lidar_service(config, bus, Clock()) as svc:
                await wait_until(lambda: svc.health.degraded_reason != "", 20,
                                 lambda: f"degraded health (counters {svc.health.counters}, emulator {emu.stats})")
                assert "device unhealthy" in svc.health.degraded_reason and "0x8003" in svc.health.degraded_reason
                assert svc.health.counters["state"] == "health_error" and svc.health.counters["health"] == "Error"
                assert svc.health.last_error == svc.health.degraded_reason
                assert emu.stats.resets == 1 and emu.stats.scans_started == 0
        finally:
            bus.close()


# The requirement: a service's stop fits within the supervisor's stop_timeout_s (a swallowed
# cancellation made the daemon wait all of it). Normally it takes milliseconds; half the
# supervisor's budget keeps a loaded machine's scheduling delays far from failing it.
STOP_LIMIT_S = 0.5 * config_from_dict({}).supervisor.stop_timeout_s
SETTLE_REVOLUTIONS = 60  # about 4 s of scanning at 15 Hz


async def _device_stopped(emu, timeout_s: float = 20.0) -> None:
    """Until the emulator has read what the driver sent on its way out (STOP, motor PWM 0): the
    pty hands the bytes over when the emulator's loop gets to them, later on a loaded machine."""
    await wait_until(lambda: emu.motor_pwm == 0 and not emu.scanning, timeout_s,
                     lambda: f"the device stopped (motor_pwm {emu.motor_pwm}, scanning {emu.scanning}, "
                             f"requests {emu.stats.requests})")


class _RecordingBus:
    """The one bus call the lidar service makes; no zenoh needed to time its stop."""

    def __init__(self) -> None:
        self.scans = 0

    def publish(self, topic: str, msg) -> None:
        assert topic == "scan"
        self.scans += 1


class CancelWhenDataIsReady:
    """A real serial port whose ``read`` hands back a future; once ``arm(task)`` was called, the
    next read completes and ``task`` is cancelled in the same callback, before the reader could
    resume. ``asyncio.wait_for`` of Python 3.11 then returned the data and dropped the
    cancellation (CPython gh-86296): a scan stream completes a read every few ms, so a daemon
    stop hit this window now and then."""

    def __init__(self, port) -> None:
        self._port = port
        self._target: asyncio.Task | None = None
        self.fired = False

    def __getattr__(self, name):  # name, write, drain, reset_input, close, is_open
        return getattr(self._port, name)

    def arm(self, task: asyncio.Task) -> None:
        self._target = task

    def read(self, max_bytes: int = 4096) -> asyncio.Future:
        loop = asyncio.get_running_loop()
        fut = loop.create_future()

        async def pump() -> None:
            try:
                data = await self._port.read(max_bytes)
            except asyncio.CancelledError:  # the reader gave up (``fut`` cancelled)
                return
            except (SerialClosed, OSError) as exc:  # the device went away: hand it to the reader
                if not fut.done():
                    fut.set_exception(exc)
                return
            if fut.done():
                return
            fut.set_result(data)
            if self._target is not None:
                target, self._target = self._target, None
                target.cancel()
                self.fired = True

        pump_task = loop.create_task(pump())
        fut.add_done_callback(lambda f: pump_task.cancel() if f.cancelled() else None)
        return fut


async def _stop_like_the_supervisor(svc: LidarService, task: asyncio.Task) -> float:
    """Cancel run(), wait for it, then stop(); the wall time of the whole stop."""
    t0 = time.monotonic()
    task.cancel()
    done, _ = await asyncio.wait({task}, timeout=3.0)
    assert done, f"run() still running {time.monotonic() - t0:.2f} s after its cancellation"
    assert task.cancelled(), f"run() ended with {task.exception()!r} instead of the cancellation"
    await asyncio.wait_for(svc.stop(), timeout=3.0)
    return time.monotonic() - t0


def _bare_service(config, bus, clock, **extras) -> LidarService:
    ctx = ServiceContext("lidar", config, bus, clock, structlog.get_logger("test"), HealthCounters(), extras)
    return LidarService(ctx)


async def test_stopping_the_lidar_service_fits_well_within_the_supervisors_stop_timeout():
    bus = _RecordingBus()
    async with running_emulator() as emu:
        config = config_from_dict({"services": ["lidar"], "lidar": fast_lidar_config(emu.path).model_dump()})
        for delay in (0.0, 0.05, 0.37, 0.8):  # connecting, querying the device, scanning
            svc = _bare_service(config, bus, Clock())
            await svc.start()
            task = asyncio.get_running_loop().create_task(svc.run())
            await asyncio.sleep(delay)
            took = await _stop_like_the_supervisor(svc, task)
            assert took < STOP_LIMIT_S, f"stop after {delay} s of running took {took:.3f} s"
            assert svc.driver.status.state == "closed"
        assert bus.scans > 0
        await _device_stopped(emu)  # what the last session sent on its way out


async def test_a_cancellation_landing_with_a_completed_read_still_stops_the_service_at_once():
    bus = _RecordingBus()
    clock = Clock()
    async with running_emulator() as emu:
        cfg = fast_lidar_config(emu.path)
        ports: list[CancelWhenDataIsReady] = []

        async def open_racy(path: str, baudrate: int):
            ports.append(CancelWhenDataIsReady(await open_serial(path, baudrate)))
            return ports[-1]

        config = config_from_dict({"services": ["lidar"], "lidar": cfg.model_dump()})
        driver = RPLidarDriver(cfg, clock, open_port=open_racy)
        svc = _bare_service(config, bus, clock, lidar_driver=driver)
        await svc.start()
        task = asyncio.get_running_loop().create_task(svc.run())
        await wait_until(lambda: bus.scans >= 2, 5, "scans")
        t0 = time.monotonic()
        ports[-1].arm(task)
        await wait_until(lambda: ports[-1].fired, 2, "a completed read")
        done, _ = await asyncio.wait({task}, timeout=STOP_LIMIT_S)
        assert done and task.cancelled(), "run() went on scanning after a cancellation that came with data"
        await asyncio.wait_for(svc.stop(), timeout=3.0)
        took = time.monotonic() - t0
        assert took < STOP_LIMIT_S, f"stop took {took:.3f} s"
        assert driver.status.state == "closed" and not ports[-1].is_open
        await _device_stopped(emu)


def test_lidar_driver_is_chosen_by_config():
    """``lidar.driver`` names the implementation of the LidarDriver interface (python-can style):
    a registered name or 'package.module:Class'; anything else is refused with the key path."""
    from amrd.config import ConfigError
    from amrd.drivers.lidar import LidarDriver, driver_class, open_lidar

    cfg = config_from_dict({})
    assert cfg.lidar.driver == "rplidar"
    driver = open_lidar(cfg.lidar, Clock())
    assert isinstance(driver, RPLidarDriver) and isinstance(driver, LidarDriver)
    assert driver_class("amrd.drivers.rplidar:RPLidarDriver") is RPLidarDriver
    with pytest.raises(ConfigError, match="lidar.driver.*unknown driver 'velodyne'"):
        config_from_dict({"lidar": {"driver": "velodyne"}})
    with pytest.raises(ValueError, match="cannot import amrd.no_such_module"):
        driver_class("amrd.no_such_module:Driver")
    with pytest.raises(ValueError, match="is not a LidarDriver subclass"):
        driver_class("amrd.clock:Clock")
