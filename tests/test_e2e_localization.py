"""The localization front end on the emulated sensor: real RPLIDAR driver scans of the simulated
world (A3 noise, per-point time offsets) fed to the scan matcher, robot at rest. The virtual
odometry of a robot that does not move must not move: within 3 cm and 1 degree of its start
(the same scans without time offsets, and ray-cast scans with the same noise, are the reference
the matcher reaches).
"""

import asyncio
import math

import numpy as np
import pytest
from world_lidar_support import driver_scans_of_world

from amrd.config import load_config
from amrd.geometry import compose
from amrd.sim.world import resolve_data_path
from amrd.slam.matcher import ScanMatcher


@pytest.fixture(scope="module")
def resting_scans():
    async def collect():
        cfg = load_config(resolve_data_path("etc/sim.yaml"))
        world, scans = await driver_scans_of_world(cfg, 32, 30.0)
        return cfg, world, scans

    return asyncio.run(collect())


def matcher_drift(cfg, scans, use_time_offsets=True):
    m = ScanMatcher(cfg.slam, laser_pose=(cfg.robot.laser.x_m, cfg.robot.laser.y_m, cfg.robot.laser.theta_rad))
    poses = np.array([m.process(s.stamp, s.range, s.angle, s.time_offset if use_time_offsets else None).pose
                      for s in scans[2:]])
    return float(np.hypot(poses[:, 0], poses[:, 1]).max()), float(np.abs(poses[:, 2]).max())


def test_scan_matcher_holds_still_on_emulated_scans_without_time_offsets(resting_scans):
    cfg, _world, scans = resting_scans
    d, a = matcher_drift(cfg, scans, use_time_offsets=False)
    print(f"no time offsets: max drift {d * 100:.1f} cm, {math.degrees(a):.2f} deg")
    assert d < 0.03 and a < math.radians(1.0)


def test_scan_matcher_holds_still_on_emulated_scans_with_time_offsets(resting_scans):
    """The scans as the daemon's scan matcher receives them: time offsets for de-skew."""
    cfg, _world, scans = resting_scans
    d, a = matcher_drift(cfg, scans, use_time_offsets=True)
    print(f"with time offsets: max drift {d * 100:.1f} cm, {math.degrees(a):.2f} deg")
    assert d < 0.03 and a < math.radians(1.0)


def test_scan_matcher_holds_still_on_ray_cast_scans_with_the_same_noise(resting_scans):
    cfg, world, scans = resting_scans
    rng = np.random.default_rng(0)
    laser = compose(world.state.pose, (cfg.robot.laser.x_m, cfg.robot.laser.y_m, cfg.robot.laser.theta_rad))
    synthetic = []
    for s in scans:
        truth = world.raycaster.scan(laser, s.angle.astype(np.float64), 25.0)
        sigma = np.where(truth <= 3.0, 0.01, np.where(truth <= 5.0, 0.02, 0.025)) * truth
        s2 = type(s)(stamp=s.stamp, angle=s.angle, range=(truth + sigma * rng.standard_normal(truth.shape)).astype(np.float32),
                     quality=s.quality, time_offset=s.time_offset)
        synthetic.append(s2)
    d, a = matcher_drift(cfg, synthetic, use_time_offsets=False)
    print(f"ray cast + A3 noise: max drift {d * 100:.1f} cm, {math.degrees(a):.2f} deg")
    assert d < 0.03 and a < math.radians(1.0)
