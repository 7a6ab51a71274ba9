"""The world's emulated LiDAR read by the real RPLIDAR driver: the scans it assembles match the
ray cast from the robot's true laser pose, within the A3 noise model."""

import asyncio
import contextlib
import math

import numpy as np
from world_lidar_support import driver_scans_of_world

from amrd.clock import Clock
from amrd.config import config_from_dict
from amrd.drivers.rplidar import RPLidarDriver
from amrd.geometry import compose
from amrd.sim.raycast import RayCaster
from amrd.sim.world import SimWorld

from conftest import SIM_OBSTACLE_THRESHOLD, LoopLag


async def test_driver_scans_of_the_world_match_the_true_ranges():
    cfg = config_from_dict({"sim": {"start": {"x_m": 0.3, "y_m": 0.4, "theta_rad": 0.7},
                                    "lidar": {"dropout_prob": 0.0}}})
    world, scans = await driver_scans_of_world(cfg, 3, 20.0)
    scan = scans[-1]
    assert scan.frame_id == "laser" and len(scan.angle) > 500  # Sensitivity mode at 15 Hz: ~1060 points
    truth = RayCaster(world.grid, occupied_threshold=SIM_OBSTACLE_THRESHOLD).scan(compose(world.state.pose, (0.10, 0.0, 0.0)), scan.angle.astype(np.float64), 25.0)
    rel = (scan.range - truth) / truth
    # A3 model: 1 % std up to 3 m, 2 % to 5 m; the room is at most ~5.4 m across
    assert abs(float(np.median(rel))) < 0.005
    # robust spread: a point at a range discontinuity (an edge seen at a slightly other
    # angle) has a large error that says nothing about the noise model
    assert float(np.percentile(np.abs(rel), 68)) < 0.025
    assert float(np.mean(np.abs(rel) < 0.06)) > 0.97
    # the scan covers the whole circle, counter-clockwise in the laser frame
    assert scan.angle.min() < -math.pi + 0.05 and scan.angle.max() > math.pi - 0.05


class SpinInPlace:
    """Test double of the MCU's motor interface only: opposite duty cycles on the wheels."""

    def __init__(self, dc):
        self.dc = (dc, -dc)

    def motor_command(self):
        return self.dc

    def set_wheel_feedback(self, wr, wl):
        pass


async def test_point_times_of_the_driver_match_the_world_while_turning():
    """Turning at 2.7 rad/s a revolution sweeps 10 degrees of heading: each point must match the
    ray cast from the true laser pose at ITS time (scan.stamp + time_offset), not the stamp's."""
    cfg = config_from_dict({"sim": {"start": {"x_m": 0.3, "y_m": 0.4, "theta_rad": 0.7},
                                    "lidar": {"dropout_prob": 0.0, "noise_pct_near": 0.0, "noise_pct_mid": 0.0,
                                              "noise_pct_far": 0.0}}})
    clock = Clock()
    world = SimWorld(cfg, clock)
    world.prepare(cfg)
    mcu, world.mcu = world.mcu, SpinInPlace(30.0)

    async def physics():
        while True:
            world.advance_to(clock.now())
            await asyncio.sleep(0.005)

    tasks = [asyncio.ensure_future(world.lidar.run()), asyncio.ensure_future(physics())]
    driver = RPLidarDriver(cfg.lidar, clock)
    scans = []
    try:
        async def collect():
            async for scan in driver.scans():
                if abs(world.state.omega) > 2.0:  # past the motor lag
                    scans.append(scan)
                if len(scans) == 2:
                    return

        async with LoopLag() as lag:
            await asyncio.wait_for(collect(), 20.0)
    finally:
        await driver.close()
        for t in tasks:
            t.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await t
        world.mcu = mcu
        world.close()
    scan = scans[-1]
    mount = (0.10, 0.0, 0.0)

    def errors(shift, every=1):
        e = []
        for a, r, to in list(zip(scan.angle, scan.range, scan.time_offset))[::every]:
            pose = compose(world.pose_at(scan.stamp + float(to) + shift), mount)
            e.append(abs(float(r) - world.raycaster.scan(pose, np.array([float(a)]), 25.0)[0]))
        return np.array(e)

    # the time base the ranges fit best: 0 on a quiet machine; a loaded one delays the
    # emulator's writes and the driver's reads (two hops on this loop), which the driver cannot
    # tell from a late sample
    shifts = np.arange(-0.03, 0.0301, 0.002)
    fit = [float(np.median(errors(s, every=4))) for s in shifts]
    best = float(shifts[int(np.argmin(fit))])
    allowed = 0.002 + 2 * lag.quantile(0.5)
    assert abs(best) <= allowed + 1e-9, (best, allowed, fit)
    at_point_time = errors(best)
    assert float(np.median(at_point_time)) < 0.01  # mm quantization and edges only
    # a 30 ms error in the time base would show: the error grows when the times are shifted
    assert float(np.median(errors(best + 0.03))) > 3 * float(np.median(at_point_time))
    assert float(np.median(errors(best - 0.03))) > 3 * float(np.median(at_point_time))
