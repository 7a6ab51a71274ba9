"""Test helper shared by the sim and end-to-end tests (imported by rootdir-relative name, as
pytest's rootdir importing puts tests/ on sys.path)."""

from __future__ import annotations

import asyncio
import contextlib

from amrd.clock import Clock
from amrd.drivers.rplidar import RPLidarDriver
from amrd.sim.world import SimWorld


async def driver_scans_of_world(cfg, count: int, timeout_s: float, clock: Clock | None = None):
    """Run the world's LiDAR emulator on its pty and the real RPLIDAR driver on it until ``count``
    scans arrived; returns ``(world, scans)``. The world is closed (its grid and state stay)."""
    clock = clock or Clock()
    world = SimWorld(cfg, clock)
    world.prepare(cfg)
    emu = asyncio.ensure_future(world.lidar.run())
    driver = RPLidarDriver(cfg.lidar, clock)
    scans = []
    try:
        async def take():
            async for scan in driver.scans():
                scans.append(scan)
                if len(scans) == count:
                    return

        await asyncio.wait_for(take(), timeout_s)
    finally:
        await driver.close()
        emu.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await emu
        world.close()
    return world, scans
