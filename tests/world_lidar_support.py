"""The simulated world's LiDAR emulator on its pty and the real RPLIDAR driver reading it, with
no daemon: for tests of what the driver receives from the world (scan geometry against the true
map, scenario obstacles in the scan, scans for an offline localizer).

Not a second way to run the robot: a test that runs the daemon in the simulated world and
drives it uses ``amrd.simulation.sim_daemon()`` / ``drive_to_goal()``, as ``amrd sim``, the
experiment and the benches do. This one leaves out the bus and every service because what is
under test is the emulator-to-driver byte path alone (imported by rootdir-relative name: pytest
puts tests/ on sys.path)."""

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
