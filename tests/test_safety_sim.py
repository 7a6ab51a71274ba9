"""The motor path in the simulated world, with the robot's own services and the real emulated
LiDAR: a teleoperator's commands from a remote client go arbiter -> collision monitor ->
i2c_writer -> MCU; the robot does not drive into the obstacle in front of it, and stops short of
one that appears ahead while it drives at its top speed."""

import asyncio
import math

import numpy as np
import pytest

from amrd.bus import Bus
from amrd.clock import Clock
from amrd.config import config_from_dict
from amrd.messages.types import CollisionState, KeyboardCommand, VelocityCommand
from amrd.simulation import sim_daemon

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
    return config


async def test_teleop_cannot_drive_into_an_obstacle(endpoint):
    config = teleop_robot(endpoint)
    front = config.robot.footprint.front_m
    async with sim_daemon(config, clock=Clock()) as run:
        clock, world, daemon = run.clock, run.world, run.daemon
        client = Bus.client(endpoint)
        try:
            states = client.subscribe("collision_monitor/state", CollisionState, maxsize=256)
            # the LiDAR is up: the monitor is no longer blind
            async with asyncio.timeout(20):
                while True:
                    s = await states.get(timeout=10)
                    if s.zone != "blind":
                        break
            # hold the forward key (the operator drives straight at the obstacle) for 8 s: the
            # slow-down and approach scaling make the last stretch a creep
            t_end = clock.now() + 8.0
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


async def _drive_at_the_box(endpoint, appear_after_s, v_max, front, box_near_x):
    """One drive at the box; returns what it measured, with how long this process stalled."""
    config = config_from_dict({
        "services": ["sim_world", "lidar", "arbiter", "collision_monitor", "uart_reader", "i2c_writer"],
        "bus": {"listen": [endpoint], "multicast_scouting": False},
        "mcu": {"control_mode": "computer", "i2c": {"backend": "sim"}},
        "controller": {"max_linear_speed_mps": v_max},
        "sim": {"start": {"x_m": 0.0, "y_m": 0.0, "theta_rad": 0.0}, "lidar": {"scan_rate_hz": 15.0},
                "obstacles": [{"type": "box", "x": box_near_x + 0.15, "y": 0.0, "length": 0.3, "width": 0.6, "theta": 0.0,
                               "appear_s": appear_after_s}]},
    })
    assert config.robot.footprint.front_m == front
    # half real time: the world, the LiDAR emulator and the daemon share this process, and a stall
    # of its loop on a loaded machine stops the collision monitor too (the MCU's watchdog is all
    # that stops the motors then)
    async with sim_daemon(config, clock=Clock(0.5)) as run:
        clock, world = run.clock, run.world
        client = Bus.client(endpoint)
        try:
            states = client.subscribe("collision_monitor/state", CollisionState, maxsize=256)
            async with asyncio.timeout(40):
                while (await states.get(timeout=20)).zone == "blind":
                    pass
            world.start_scenario()
            t0 = clock.now()
            track = []  # (time since the scenario started, x, v) of the true robot
            # until the robot is at rest after the box appeared: a stalled machine (the MCU's
            # watchdog stopping the motors in each stall) can leave it still on its way at +4 s
            while (clock.now() - t0 < appear_after_s + 4.0
                   or (clock.now() - t0 < appear_after_s + 15.0 and abs(world.state.v) > 0.01)):
                client.publish("cmd/vel/teleop", VelocityCommand(stamp=0.0, v_mps=1.0, omega_radps=0.0, source="teleop"))
                track.append((clock.now() - t0, world.state.x, world.state.v))
                await clock.sleep(0.05)
            t, x, v = (np.array(c) for c in zip(*track))
            # the longest this process did not run while the robot moved after the box appeared
            # (the test's own loop shares it with the world and the daemon)
            moving = (t[1:] >= appear_after_s - 0.5) & (np.abs(v[:-1]) > 0.02)
            stall = float(np.max(np.diff(t)[moving], initial=0.0))
            return {"gap_at_appearance": box_near_x - (float(np.interp(appear_after_s, t, x)) + front),
                    "top_speed": float(np.interp(appear_after_s, t, v)), "gap": box_near_x - (world.state.x + front),
                    "v_end": float(world.state.v), "collisions": world.physics.collision_events, "stall_s": stall,
                    "watchdog_gaps": world.watchdog_gaps, "max_scan_age_s": config.collision_monitor.max_scan_age_s,
                    "watchdog_s": config.mcu.firmware.command_timeout_s}
        finally:
            client.close()


async def test_an_obstacle_appearing_1_m_ahead_at_top_speed_is_stopped_for_at_least_0_15_m_short(endpoint):
    """Issue 12's stopping distance: teleop at the speed limit straight down the seed room
    (y = 0 is free from x = -0.5 to 4.5 m), a box appears 1.0 m ahead of the robot's front: the
    robot stops at least 0.15 m short of it, without touching it.

    A loaded machine can stall this process for seconds, daemon and world alike: no stage of
    the computer can stop the motors then, only the MCU's own watchdog (the world honours it). A
    drive during which the process stalled for longer than the monitor's blind limit while the
    robot moved measured the machine, not the monitor: it must still end stopped without a
    collision, having driven blind no longer than the watchdog, and the drive is made again."""
    appear_after_s = 2.5
    v_max = 0.5
    front = 0.38
    # where the front will be after appear_after_s at v_max (minus the motor lag's run-up) + 1.0 m
    box_near_x = 0.0 + front + v_max * (appear_after_s - 0.25) + 1.0
    runs = []
    for _attempt in range(3):
        r = await _drive_at_the_box(endpoint, appear_after_s, v_max, front, box_near_x)
        runs.append(r)
        print(f"at appearance: {r['gap_at_appearance']:.2f} m ahead at {r['top_speed']:.2f} m/s; stopped {r['gap']:.2f} m short; "
              f"longest stall {r['stall_s']:.2f} s, watchdog stops {r['watchdog_gaps']}")
        assert abs(r["v_end"]) < 0.02 and r["collisions"] == 0, runs
        if r["stall_s"] <= r["max_scan_age_s"] and r["watchdog_gaps"] == 0:
            break
        # a stalled drive: blind for the stall, but the watchdog bounds the blind travel
        assert r["gap"] >= 0.15 - r["watchdog_s"] * v_max, runs
    else:
        pytest.fail(f"the process stalled in every drive (longer than the monitor's blind limit): {runs}")
    assert r["top_speed"] == pytest.approx(v_max, abs=0.05), runs  # the arbiter held 1.0 m/s to the limit
    assert 0.9 <= r["gap_at_appearance"] <= 1.1, runs
    assert r["gap"] >= 0.15, runs


async def test_the_monitor_is_blind_through_a_lidar_stall_and_sees_again_at_the_first_fresh_scan(endpoint):
    """A LiDAR link that stalls for longer than lidar.read_timeout_s (the driver takes it for
    lost and opens it again) makes the monitor blind, a stop, and it sees again at the first
    fresh revolution after the link is back, not minutes later (the blind monitor of the
    hospital runs: not reproduced by a stalled link, nor by this process stalled 3 s, which the
    driver rides through the same way)."""
    from conftest import wait_until

    config = teleop_robot(endpoint)
    async with sim_daemon(config, clock=Clock()) as run:
        mon, lidar, emu = run.daemon.service("collision_monitor"), run.daemon.service("lidar"), run.world.lidar
        counters = mon.health.counters
        st = lidar.driver.status

        def what():
            return (f"monitor zone {counters.get('zone')!r} ({mon.health.degraded_reason}); driver {st.state}, "
                    f"{st.revolutions} revolutions, {st.link_losses} link losses; emulator {emu.stats}")

        await wait_until(lambda: counters.get("zone") not in (None, "blind"), 30, what)
        emu.stall_link(True)
        await wait_until(lambda: counters.get("zone") == "blind", 10, what)
        await wait_until(lambda: st.link_losses >= 1, 10 * config.lidar.read_timeout_s, what)
        emu.stall_link(False)
        revs = st.revolutions
        await wait_until(lambda: st.revolutions > revs, 30, what)  # the link is back: scans again
        # seeing again within a second of scans (a loaded machine may make one late scan blind
        # for a moment later on: the first sight is what counts)
        await wait_until(lambda: counters.get("zone") != "blind" or st.revolutions > revs + 15, 30, what)
        assert counters.get("zone") != "blind", f"still blind {st.revolutions - revs} revolutions after the link came back: {what()}"
