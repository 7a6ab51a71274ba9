"""The motor path of the simulated robot, with the robot's own services: a WheelCommand on
cmd/wheels -> i2c_writer -> simulated I2C bus -> MCU emulator -> duty cycles -> physics. The
true robot moves as the duty-cycle model says, and stops when the commands stop (the MCU's
command timeout). The UART feedback reaches uart_reader on the emulator's pty."""

import asyncio
import math

import pytest

from amrd.clock import Clock
from amrd.config import config_from_dict
from amrd.daemon import Daemon
from amrd.messages.types import McuFeedback, WheelCommand
from amrd.sim.world import SimWorld


def mcu_chain(endpoint):
    """The simulated hardware with only the MCU link's services: sim_world, uart_reader, i2c_writer."""
    config = config_from_dict({
        "services": ["sim_world", "uart_reader", "i2c_writer"],
        "bus": {"listen": [endpoint], "multicast_scouting": False},
        "mcu": {"control_mode": "computer", "i2c": {"backend": "sim"}},
        "sim": {"physics": {"wheel_speed_noise_pct": 0.0}},
    })
    clock = Clock()
    world = SimWorld(config, clock)
    return config, clock, world, Daemon(config, clock=clock, extras=world.prepare(config))


async def test_wheel_commands_move_the_true_robot_through_the_mcu_link(endpoint):
    config, clock, world, daemon = mcu_chain(endpoint)
    dc = 30.0
    v_expected = (dc - config.robot.duty_cycle.q) / config.robot.duty_cycle.m  # eq. 5.9 inverted: 0.54 m/s
    try:
        await daemon.start()
        feedback = daemon.bus.subscribe("mcu/feedback/**", McuFeedback, maxsize=64)
        await asyncio.wait_for(feedback.get(), 10.0)  # the MCU's UART stream reaches uart_reader
        x0 = world.state.x
        t_end = clock.now() + 1.5
        while clock.now() < t_end:
            daemon.bus.publish("cmd/wheels", WheelCommand(stamp=clock.now(), dc_right=dc, dc_left=dc))
            await clock.sleep(0.05)
        assert world.motor_command() == pytest.approx((dc, dc))
        assert world.state.v == pytest.approx(v_expected, rel=0.05)
        assert world.state.omega == pytest.approx(0.0, abs=1e-9)
        moved = world.state.x - x0
        # 1.5 s at 0.54 m/s less the lag and the link's delay
        assert 0.5 < moved < 1.5 * v_expected
        assert abs(world.state.y) < 1e-9 and world.state.theta == pytest.approx(0.0, abs=1e-9)
        # no more commands: the MCU's command timeout stops the motors
        timeout = config.mcu.firmware.command_timeout_s
        await clock.sleep(timeout + 1.0)
        assert world.motor_command() == (0.0, 0.0)
        assert world.state.v == pytest.approx(0.0, abs=1e-3)
        # a turn in place: opposite duty cycles
        x1, th0 = world.state.x, world.state.theta
        t_end = clock.now() + 1.0
        while clock.now() < t_end:
            daemon.bus.publish("cmd/wheels", WheelCommand(stamp=clock.now(), dc_right=dc, dc_left=-dc))
            await clock.sleep(0.05)
        assert world.state.omega == pytest.approx(2 * v_expected / config.robot.axle_length_m, rel=0.05)
        assert math.hypot(world.state.x - x1, world.state.y) < 1e-3  # turning in place: the wheels run exactly opposite
        assert world.state.theta - th0 > 0.5
        assert world.physics.collision_events == 0
        feedback.close()
    finally:
        await daemon.stop()
        world.close()
    # stop() of i2c_writer left the motors at zero duty cycles
    assert world.mcu.motor_command() == (0.0, 0.0)


async def test_a_keyboard_command_drives_the_true_robot_for_one_second(endpoint):
    """Teleoperation (`amrctl teleop`) goes through the I2C path: one forward command is one
    second of motion at the firmware's keyboard duty cycle (seed §3.1.1), then the robot stops."""
    from amrd.messages.types import KeyboardCommand

    config, clock, world, daemon = mcu_chain(endpoint)
    fw, dcm = config.mcu.firmware, config.robot.duty_cycle
    v = (fw.keyboard_linear_dc_pct - dcm.q) / dcm.m  # 0.41 m/s at 25 %
    try:
        await daemon.start()
        feedback = daemon.bus.subscribe("mcu/feedback/**", McuFeedback, maxsize=64)
        await asyncio.wait_for(feedback.get(), 10.0)
        feedback.close()
        daemon.bus.publish("cmd/keyboard", KeyboardCommand(stamp=clock.now(), linear=1, angular=0))
        t_end = clock.now() + 5.0
        while world.state.v < 0.5 * v and clock.now() < t_end:
            await clock.sleep(0.02)
        assert world.motor_command() == pytest.approx((fw.keyboard_linear_dc_pct, fw.keyboard_linear_dc_pct))
        await clock.sleep(fw.keyboard_duration_s + 1.0)
        assert world.motor_command() == (0.0, 0.0) and abs(world.state.v) < 1e-3
        # one second at v plus the lag's run-out (the lag costs and returns tau * v)
        assert world.state.x == pytest.approx(v * fw.keyboard_duration_s, rel=0.15)
        assert abs(world.state.y) < 1e-6 and world.physics.collision_events == 0
    finally:
        await daemon.stop()
        world.close()
