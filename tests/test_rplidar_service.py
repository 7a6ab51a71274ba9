"""The ``lidar`` service over a real zenoh session on loopback: the driver on the emulator's pty
publishes ``scan`` to a remote subscriber; health shows the device, the counters, an unplugged
device and a device that stays in Error."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time

import numpy as np
import structlog

from amrd.bus import Bus
from amrd.clock import Clock
from amrd.config import config_from_dict
from amrd.messages import LaserScan
from amrd.protocol import rplidar as P
from amrd.service import HealthCounters, ServiceContext
from amrd.services.lidar import LidarService

from test_rplidar_support import fast_lidar_config, fast_sim_config, noise_sigma_m, room_source, running_emulator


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


async def _until(pred, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        await asyncio.sleep(0.02)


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
                end = time.monotonic() + 8
                while len(scans) < 4 and time.monotonic() < end:
                    scans.append(await sub.get(timeout=5))
                assert len(scans) == 4
                for s in scans[1:]:
                    truth = room_source()(s.angle.astype(np.float64), 0.0)
                    sigma = noise_sigma_m(truth, fast_sim_config())
                    assert np.mean(np.abs(s.range - truth) <= 4 * sigma + 0.01) > 0.995
                    assert s.frame_id == "laser" and abs(s.scan_time - 1 / 15) < 0.01
                    assert -math.pi <= s.angle.min() and s.angle.max() <= math.pi
                await asyncio.sleep(0.6)  # the health watcher has synced at least once
                c = svc.health.counters
                assert (c["model"], c["firmware"], c["mode"], c["state"]) == ("A3M1", "1.29", "Sensitivity", "scanning")
                assert c["revolutions"] >= 4 and c["points"] > 3000 and c["bad_packets"] == 0
                assert abs(c["rate_hz"] - 15.0) < 3.0  # a smoothed gauge; one stalled revolution moves it
                assert svc.health.degraded_reason == ""
                # pull the device: health degrades, then recovers when it is back
                emu.unplug()
                await _until(lambda: svc.health.degraded_reason.startswith("lidar disconnected"), 3, "degraded health")
                emu.replug()
                await _until(lambda: svc.health.degraded_reason == "" and svc.health.counters["reconnects"] == 1, 6, "recovery")
                assert svc.health.counters["link_losses"] >= 1
            await asyncio.sleep(0.1)  # the emulator reads what the service sent on its way out
            assert emu.motor_pwm == 0 and not emu.scanning  # stopping the service stopped the device
        finally:
            if client is not None:
                client.close()
            bus.close()


async def test_lidar_service_degrades_with_a_clear_reason_when_the_device_stays_in_error(endpoint):
    async with running_emulator() as emu:
        emu.set_health(P.HealthStatus.ERROR, 0x8003, clears_on_reset=False)
        config = _config(endpoint, emu.path, health_error_resets=1, health_retry_s=30.0)
        bus = Bus(config)
        try:
            async with lidar_service(config, bus, Clock()) as svc:
                await _until(lambda: svc.health.degraded_reason != "", 5, "degraded health")
                assert "device unhealthy" in svc.health.degraded_reason and "0x8003" in svc.health.degraded_reason
                assert svc.health.counters["state"] == "health_error" and svc.health.counters["health"] == "Error"
                assert svc.health.last_error == svc.health.degraded_reason
                assert emu.stats.resets == 1 and emu.stats.scans_started == 0
        finally:
            bus.close()
