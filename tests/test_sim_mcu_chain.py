"""The motor path of the simulated robot, with the robot's own services: a VelocityCommand on
cmd/vel/safe -> i2c_writer -> simulated I2C bus -> MCU emulator -> duty cycles -> physics. The
true robot moves as the duty-cycle model says, and stops when the commands stop (the MCU's
command timeout). The UART feedback reaches uart_reader on the emulator's pty."""

import asyncio
import math

import pytest

from amrd.config import config_from_dict
from amrd.messages.types import McuFeedback, VelocityCommand, WheelCommand
from amrd.simulation import sim_daemon


def mcu_chain(endpoint, mode="computer"):
    """The simulated hardware with only the MCU link's services: sim_world, uart_reader, i2c_writer."""
    config = config_from_dict({
        "services": ["sim_world", "uart_reader", "i2c_writer"],
        "bus": {"listen": [endpoint], "multicast_scouting": False},
        "mcu": {"control_mode": mode, "i2c": {"backend": "sim"}},
        "sim": {"physics": {"wheel_speed_noise_pct": 0.0}},
    })
    return config


async def test_velocity_commands_move_the_true_robot_through_the_mcu_link(endpoint):
    """cmd/vel/safe (the collision monitor's output, published here on the daemon's own session)
    -> duty cycles -> I2C -> MCU -> physics; cmd/wheels reports what was written."""
    config = mcu_chain(endpoint)
    dc = 30.0
    v_expected = (dc - config.robot.duty_cycle.q) / config.robot.duty_cycle.m  # eq. 5.9 inverted: 0.54 m/s
    w_turn = 2 * v_expected / config.robot.axle_length_m
    async with sim_daemon(config) as run:
        clock, world, daemon = run.clock, run.world, run.daemon
        feedback = daemon.bus.subscribe("mcu/feedback", McuFeedback, maxsize=64)
        written = daemon.bus.subscribe("cmd/wheels", WheelCommand, maxsize=64)
        await asyncio.wait_for(feedback.get(), 10.0)  # the MCU's UART stream reaches uart_reader
        x0 = world.state.x
        t_end = clock.now() + 1.5
        while clock.now() < t_end:
            daemon.bus.publish("cmd/vel/safe", VelocityCommand(stamp=clock.now(), v_mps=v_expected, omega_radps=0.0))
            await clock.sleep(0.05)
        assert world.motor_command() == pytest.approx((dc, dc))
        w = written.latest()
        assert (w.dc_right, w.dc_left, w.enabled) == (pytest.approx(dc), pytest.approx(dc), True)
        assert world.state.v == pytest.approx(v_expected, rel=0.05)
        assert world.state.omega == pytest.approx(0.0, abs=1e-9)
        # the MCU reports the wheel speeds in its feedback round, one message with every frame
        fb = feedback.latest()
        wheel = world.state.v / config.robot.wheel_radius_m
        assert fb.frames["omega_wheels"] == pytest.approx({"omega_right": wheel, "omega_left": wheel}, abs=0.02)
        assert fb.frames["dc_motor"] == {"dc_right": dc, "dc_left": dc, "motor_enable": True}
        moved = world.state.x - x0
        # 1.5 s at 0.54 m/s less the lag and the link's delay
        assert 0.5 < moved < 1.5 * v_expected
        assert abs(world.state.y) < 1e-9 and world.state.theta == pytest.approx(0.0, abs=1e-9)
        # no more commands: the writer's command timeout writes zero duty cycles (before the MCU's own)
        timeout = config.mcu.writer.command_timeout_s
        await clock.sleep(timeout + 0.2)
        assert world.motor_command() == (0.0, 0.0)
        w = written.latest()
        assert (w.dc_right, w.dc_left, w.enabled, w.reason) == (0.0, 0.0, False, "no cmd/vel/safe")
        await clock.sleep(0.8)
        assert world.state.v == pytest.approx(0.0, abs=1e-3)
        # a turn in place: opposite duty cycles
        x1, th0 = world.state.x, world.state.theta
        t_end = clock.now() + 1.0
        while clock.now() < t_end:
            daemon.bus.publish("cmd/vel/safe", VelocityCommand(stamp=clock.now(), v_mps=0.0, omega_radps=w_turn))
            await clock.sleep(0.05)
        assert world.state.omega == pytest.approx(2 * v_expected / config.robot.axle_length_m, rel=0.05)
        assert math.hypot(world.state.x - x1, world.state.y) < 1e-3  # turning in place: the wheels run exactly opposite
        assert world.state.theta - th0 > 0.5
        assert world.physics.collision_events == 0
        feedback.close()
        written.close()
    # stop() of i2c_writer left the motors at zero duty cycles
    assert world.mcu.motor_command() == (0.0, 0.0)


async def test_teleop_in_mcu_mode_goes_out_as_the_mcus_keyboard_command(endpoint):
    """In mcu mode teleop reaches the MCU as its keyboard message (seed §3.1.1): a forward teleop
    command drives at the firmware's keyboard duty cycle, re-sent while held (one keyboard
    command lasts keyboard_duration_s), and the end of teleop sends (0, 0) at once."""
    config = mcu_chain(endpoint, mode="mcu")
    fw, dcm = config.mcu.firmware, config.robot.duty_cycle
    v = (fw.keyboard_linear_dc_pct - dcm.q) / dcm.m  # 0.41 m/s at 25 %
    hold_s = 2.0
    async with sim_daemon(config) as run:
        clock, world, daemon = run.clock, run.world, run.daemon
        feedback = daemon.bus.subscribe("mcu/feedback", McuFeedback, maxsize=64)
        await asyncio.wait_for(feedback.get(), 10.0)
        feedback.close()
        t_end = clock.now() + hold_s
        moving_at = None
        while clock.now() < t_end:
            daemon.bus.publish("cmd/vel/safe", VelocityCommand(stamp=clock.now(), v_mps=0.25, omega_radps=0.0, source="teleop"))
            if moving_at is None and world.state.v > 0.5 * v:
                moving_at = clock.now()
            await clock.sleep(0.05)
        assert moving_at is not None
        # held longer than one keyboard command: still moving at the keyboard duty cycle
        assert world.motor_command() == pytest.approx((fw.keyboard_linear_dc_pct, fw.keyboard_linear_dc_pct))
        # teleop ends with a stop: (0, 0) goes out, the robot stops well before a keyboard second
        daemon.bus.publish("cmd/vel/safe", VelocityCommand(stamp=clock.now(), v_mps=0.0, omega_radps=0.0, source="teleop",
                                                           enabled=False, reason="teleop released"))
        await clock.sleep(0.6)
        assert world.motor_command() == (0.0, 0.0)
        await clock.sleep(0.5)
        assert abs(world.state.v) < 1e-3
        assert world.state.x == pytest.approx(v * (hold_s - (moving_at - (t_end - hold_s))), rel=0.3)
        assert abs(world.state.y) < 1e-6 and world.physics.collision_events == 0
