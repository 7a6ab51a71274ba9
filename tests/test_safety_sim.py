"""The motor path in the simulated world, with the robot's own services and the real emulated
LiDAR: a teleoperator's keyboard from a remote client goes arbiter -> collision monitor ->
i2c_writer -> MCU, and the robot does not drive into the obstacle in front of it."""

import asyncio
import math

from amrd.bus import Bus
from amrd.clock import Clock
from amrd.config import config_from_dict
from amrd.daemon import Daemon
from amrd.messages.types import CollisionState, KeyboardCommand
from amrd.sim.world import SimWorld

# the seed room's central obstacle spans y >= 0.9 at x in [1.5, 2.7]: facing it from below
START = (2.1, 0.0, math.pi / 2)
OBSTACLE_Y_M = 0.9


def teleop_robot(endpoint):
    config = config_from_dict({
        "services": ["sim_world", "lidar", "arbiter", "collision_monitor", "uart_reader", "i2c_writer"],
        "bus": {"listen": [endpoint], "multicast_scouting": False},
        "mcu": {"control_mode": "computer", "i2c": {"backend": "sim"}},
        "sim": {"start": {"x_m": START[0], "y_m": START[1], "theta_rad": START[2]}, "lidar": {"scan_rate_hz": 15.0}},
    })
    clock = Clock()
    world = SimWorld(config, clock)
    return config, clock, world, Daemon(config, clock=clock, extras=world.prepare(config))


async def test_teleop_cannot_drive_into_an_obstacle(endpoint):
    config, clock, world, daemon = teleop_robot(endpoint)
    front = config.robot.footprint.front_m
    try:
        await daemon.start()
        client = Bus.client(endpoint)
        try:
            states = client.subscribe("collision_monitor/state", CollisionState, maxsize=256)
            # the LiDAR is up: the monitor is no longer blind
            async with asyncio.timeout(20):
                while True:
                    s = await states.get(timeout=10)
                    if s.zone != "blind":
                        break
            # hold the forward key (the operator drives straight at the obstacle) for 6 s
            t_end = clock.now() + 6.0
            moved = False
            while clock.now() < t_end:
                client.publish("cmd/keyboard", KeyboardCommand(stamp=0.0, linear=1, angular=0))
                moved = moved or world.state.v > 0.1
                await asyncio.sleep(0.1)
            assert moved  # teleop drove the robot
            gap = OBSTACLE_Y_M - (world.state.y + front)
            assert abs(world.state.v) < 0.02  # stopped in front of it
            assert 0.05 < gap < config.collision_monitor.stop_ahead_m + 0.1, gap
            assert world.physics.collision_events == 0
            seen = []
            while states.pending():
                seen.append(await states.get(timeout=1))
            assert any(s.state == "stopped" and s.zone in ("stop", "approach") for s in seen + [states.latest()])
            assert daemon.service("collision_monitor").health.counters["stops"] >= 1
        finally:
            client.close()
    finally:
        await daemon.stop()
        world.close()
