"""The arbiter and the collision monitor over real zenoh sessions (a daemon-side peer and a remote
client): priorities, the latched stop, the dead man, speed limits, the input rate limit, remote
puts on internal topics not delivered, cmd/wheels refused unless configured; the monitor's zones
and blind stop on hand-made scans."""

import asyncio

import numpy as np
import pytest

from amrd.clock import Clock
from amrd.control import keyboard_velocity
from amrd.control.controller import dead_band_speed_mps
from amrd.messages.types import (
    ArbiterState,
    CollisionState,
    KeyboardCommand,
    LaserScan,
    Path,
    VelocityCommand,
    WheelCommand,
)
from amrd.safety import stop_reach_m
from amrd.services.arbiter import ArbiterService
from amrd.services.collision_monitor import CollisionMonitorService

from conftest import LoopLag, until_matched, wait_until
from test_control_service import wait_msg
from test_mapserver_service import buses, running


def nav(clock, v=0.2, w=0.1, enabled=True, reason=""):
    return VelocityCommand(stamp=clock.now(), v_mps=v, omega_radps=w, source="nav", goal_id=3, enabled=enabled, reason=reason)


async def feed(bus, clock, make, period=0.05):
    while True:
        bus.publish(*make())
        await clock.sleep(period)


async def test_arbiter_priorities_dead_man_limits_and_the_latched_stop():
    clock = Clock()
    async with buses({"arbiter": {"teleop_timeout_s": 0.4}}) as (config, bus, client):
        out = bus.subscribe("cmd/vel/arbitrated", VelocityCommand, maxsize=256)
        state = client.subscribe("arbiter/state", ArbiterState, maxsize=64)
        async with running(ArbiterService, config, bus, clock) as arb:
            # nothing yet: a stop
            m = await wait_msg(out, lambda m: True, what="first output")
            assert not m.enabled and "no command" in m.reason
            # a remote put on the internal cmd/vel/nav is never delivered
            await asyncio.sleep(0.2)
            for _ in range(5):
                client.publish("cmd/vel/nav", nav(clock, v=0.45, w=0.0))
            await asyncio.sleep(0.3)
            assert arb.health.counters["nav_in"] == 0 and arb._nav is None
            assert not out.latest().enabled
            # nav from the daemon's own session drives
            task = asyncio.ensure_future(feed(bus, clock, lambda: ("cmd/vel/nav", nav(clock))))
            try:
                m = await wait_msg(out, lambda m: m.enabled and m.source == "nav", what="nav passes")
                assert (m.v_mps, m.omega_radps, m.goal_id) == (pytest.approx(0.2), pytest.approx(0.1), 3)
                await wait_msg(state, lambda s: s.source == "nav", what="state nav")
                # teleop (a keyboard key from a remote client) takes over, within the speed limits
                client.publish("cmd/keyboard", KeyboardCommand(stamp=0.0, linear=1, angular=-1))
                m = await wait_msg(out, lambda m: m.source == "teleop", what="teleop wins")
                a = config.arbiter
                assert (m.v_mps, m.omega_radps) == (pytest.approx(a.teleop_linear_mps), pytest.approx(-a.teleop_angular_radps))
                await wait_msg(state, lambda s: s.source == "teleop", what="state teleop")
                # dead man: teleop silent -> nav again after teleop_timeout_s, counted from the
                # key's arrival (the first teleop output's stamp: the test's own clock reading
                # after the state message came late on a loaded machine), within what the
                # machine's load made the arbiter's loop late
                async with LoopLag() as lag:
                    back = await wait_msg(out, lambda m: m.source == "nav", what="back to nav")
                held = back.stamp - m.stamp
                assert a.teleop_timeout_s - 0.05 <= held <= a.teleop_timeout_s + 0.3 + lag.quantile(1.0), (held, lag.quantile(1.0))
                # the controller's speed limit applies to teleop too, keeping the arc
                client.publish("cmd/vel/teleop", VelocityCommand(stamp=0.0, v_mps=2.0, omega_radps=1.0, source="teleop"))
                m = await wait_msg(out, lambda m: m.source == "teleop", what="limited teleop")
                c = config.controller
                assert m.v_mps == pytest.approx(c.max_linear_speed_mps) and m.omega_radps / m.v_mps == pytest.approx(0.5)
                # the latched stop beats everything, until released
                reply = await client.query("cmd/stop", {"op": "engage", "reason": "operator pressed stop"})
                assert reply["ok"] and reply["stop_latched"]
                m = await wait_msg(out, lambda m: m.source == "stop", what="stop")
                assert not m.enabled and "operator pressed stop" in m.reason
                client.publish("cmd/keyboard", KeyboardCommand(stamp=0.0, linear=1, angular=0))
                await asyncio.sleep(0.3)
                assert out.latest().source == "stop" and not out.latest().enabled
                assert "stop latched" in arb.health.degraded_reason
                st = await client.query("cmd/stop", {"op": "status"})
                assert st["stop_latched"] and st["reason"] == "operator pressed stop"
                assert (await client.query("cmd/stop", {"op": "bogus"}))["ok"] is False
                await client.query("cmd/stop", {"op": "release"})
                await wait_msg(out, lambda m: m.source == "nav" and m.enabled, what="nav after release")
                assert arb.health.degraded_reason == ""
                # the controller falls silent: a stop within nav_timeout_s
                task.cancel()
                t0 = clock.now()
                m = await wait_msg(out, lambda m: not m.enabled, what="silent nav stops")
                assert clock.now() - t0 <= a.nav_timeout_s + 0.2
            finally:
                task.cancel()
        # stop() leaves a stop behind
        m = await wait_msg(out, lambda m: m.reason == "arbiter stopped", what="stop()")
        assert not m.enabled
        out.close()
        state.close()


async def test_arbiter_rate_limits_a_keyboard_flood_and_refuses_cmd_wheels_unless_configured():
    clock = Clock()
    async with buses() as (config, bus, client):
        async with running(ArbiterService, config, bus, clock) as arb:
            assert arb.wheels_sub is None  # not even subscribed by default
            out = bus.subscribe("cmd/vel/arbitrated", VelocityCommand, maxsize=4096)
            await until_matched(client, "cmd/keyboard")
            n0 = arb.health.counters["published"]
            t0 = clock.now()
            for i in range(3000):  # a flood, as fast as the client can publish
                client.publish("cmd/keyboard", KeyboardCommand(stamp=0.0, linear=1, angular=(i % 3) - 1))
            client.publish("cmd/keyboard", KeyboardCommand(stamp=0.0, linear=0, angular=0))  # the release
            # the newest message wins: the release key is not lost behind the flood (it arrives
            # after the flood, however long a loaded machine takes to hand the flood on)
            await wait_until(lambda: arb._teleop is not None and arb._teleop.v_mps == 0.0 and arb._teleop.omega_radps == 0.0,
                             30, lambda: f"the release key (teleop {arb._teleop}, counters {arb.health.counters})")
            span = clock.now() - t0
            published = arb.health.counters["published"] - n0
            assert arb.health.counters["keyboard_in"] <= config.arbiter.max_input_rate_hz * span + 5
            assert published <= (config.arbiter.max_input_rate_hz + config.arbiter.rate_hz) * span + 10
            client.publish("cmd/wheels", WheelCommand(stamp=0.0, dc_right=40.0, dc_left=40.0))
            await asyncio.sleep(0.3)
            assert arb.health.counters["wheels_in"] == 0
            out.close()
    async with buses({"arbiter": {"accept_wheel_commands": True}}) as (config, bus, client):
        async with running(ArbiterService, config, bus, clock) as arb:
            out = bus.subscribe("cmd/vel/arbitrated", VelocityCommand, maxsize=64)
            await asyncio.sleep(0.3)
            # the daemon's own cmd/wheels (what the i2c_writer wrote) is not taken as a command
            bus.publish("cmd/wheels", WheelCommand(stamp=clock.now(), dc_right=30.0, dc_left=30.0))
            await asyncio.sleep(0.3)
            assert arb.health.counters["wheels_in"] == 0
            client.publish("cmd/wheels", WheelCommand(stamp=0.0, dc_right=20.0, dc_left=20.0))
            m = await wait_msg(out, lambda m: m.source == "wheels", what="wheels as teleop")
            dc = config.robot.duty_cycle
            assert m.v_mps == pytest.approx((20.0 - dc.q) / dc.m) and m.omega_radps == pytest.approx(0.0, abs=1e-12)
            # 50 % (about 1.08 m/s) is held to the controller's speed limit
            client.publish("cmd/wheels", WheelCommand(stamp=0.0, dc_right=50.0, dc_left=50.0))
            m = await wait_msg(out, lambda m: m.source == "wheels" and m.v_mps > 0.3, what="fast wheels")
            assert m.v_mps == pytest.approx(config.controller.max_linear_speed_mps)
            out.close()


async def test_no_arc_of_a_withdrawn_path_leaves_the_arbiter():
    """A nav command belongs to the path it follows (``path_stamp``). Once the navigator withdraws
    that path (the empty path a recovery or a hold starts with), the arbiter's held arc of it stops
    at once, not at the controller's next command, nor is it re-sent as the keep-alive; an arc of
    it still in flight from the controller is refused; the navigator's recovery turn (the
    withdrawal's plan) passes, and so do the commands of the next path."""
    clock = Clock()
    async with buses() as (config, bus, client):
        out = bus.subscribe("cmd/vel/arbitrated", VelocityCommand, maxsize=1024)
        async with running(ArbiterService, config, bus, clock) as arb:

            def path(n_points=2):
                return Path(stamp=clock.now(), frame_id="map", points=np.array([[0.0, 0.0], [2.0, 0.0]][:n_points]).reshape(-1, 2),
                            goal_id=3)

            def cmd(plan, v=0.3, w=0.1, reason=""):
                return VelocityCommand(stamp=clock.now(), v_mps=v, omega_radps=w, source="nav", goal_id=3, reason=reason,
                                       path_stamp=plan.stamp)

            first = path()
            bus.publish("path", first)
            bus.publish("cmd/vel/nav", cmd(first))
            await wait_msg(out, lambda m: m.enabled and m.v_mps > 0, what="the path's arc")
            while out.pending():  # (the arc's keep-alives so far; no task runs between this and the withdrawal)
                await out.get(timeout=1.0)
            withdrawal = path(0)
            bus.publish("path", withdrawal)
            after: list[VelocityCommand] = []
            # with no nav command since: the held arc is a stop within a tick, and stays one (its
            # keep-alive at arbiter.rate_hz would have re-sent the arc until nav_timeout_s)
            async with asyncio.timeout(5):
                while clock.now() - withdrawal.stamp < 0.8 * config.arbiter.nav_timeout_s:
                    after.append(await out.get(timeout=1.0))
            assert after and not after[0].enabled and after[0].reason == "path withdrawn or replaced", after[:3]
            assert after[0].stamp - withdrawal.stamp < 0.1
            # the controller's arcs of the withdrawn path, sent before it saw the withdrawal
            for _ in range(3):
                bus.publish("cmd/vel/nav", cmd(first))
                await clock.sleep(2.0 / config.arbiter.max_input_rate_hz)
            await wait_until(lambda: arb.health.counters["withdrawn"] >= 3, 5, lambda: f"counters {arb.health.counters}")
            # the navigator's turn belongs to the withdrawal: it passes; an old arc after it does not replace it
            bus.publish("cmd/vel/nav", cmd(withdrawal, v=0.0, w=-0.8, reason="recovery: spin"))
            turn = await wait_msg(out, lambda m: m.enabled, what="the recovery's turn")
            assert (turn.v_mps, turn.omega_radps, turn.reason) == (0.0, pytest.approx(-0.8), "recovery: spin")
            bus.publish("cmd/vel/nav", cmd(first))
            await wait_until(lambda: arb.health.counters["withdrawn"] >= 4, 5, lambda: f"counters {arb.health.counters}")
            # the next path's commands drive
            second = path()
            bus.publish("path", second)
            bus.publish("cmd/vel/nav", cmd(second, v=0.25, w=0.0))
            m = await wait_msg(out, lambda m: m.enabled and m.v_mps > 0, what="the next path's arc")
            assert m.path_stamp == second.stamp
            while out.pending():
                after.append(await out.get(timeout=1.0))
            arcs = [c for c in after if c.enabled and c.v_mps != 0.0 and c.path_stamp < second.stamp]
            assert not arcs, f"arcs of the withdrawn path reached cmd/vel/arbitrated: {arcs[:3]}"
            assert arb.health.counters["refused"] == 0  # a withdrawn path's command is no error
        out.close()


def scan_of(points_base: np.ndarray, stamp: float, mount=(0.10, 0.0)) -> LaserScan:
    """A LaserScan (laser frame) whose points are ``points_base`` (base_link) plus far walls."""
    ring = np.column_stack([4.0 * np.cos(np.linspace(-np.pi, np.pi, 360, endpoint=False)),
                            4.0 * np.sin(np.linspace(-np.pi, np.pi, 360, endpoint=False))])
    pts = np.vstack([ring, points_base.reshape(-1, 2)]) - np.array(mount)
    ang, rng = np.arctan2(pts[:, 1], pts[:, 0]), np.hypot(pts[:, 0], pts[:, 1])
    order = np.argsort(ang)
    n = len(pts)
    return LaserScan(stamp=stamp, angle=ang[order].astype(np.float32), range=rng[order].astype(np.float32),
                     quality=np.full(n, 188, np.uint8), time_offset=np.zeros(n, np.float32), scan_time=1 / 15)


async def test_collision_monitor_zones_and_blind_stop_on_hand_made_scans():
    clock = Clock()
    async with buses() as (config, bus, client):
        safe = bus.subscribe("cmd/vel/safe", VelocityCommand, maxsize=256)
        state = client.subscribe("collision_monitor/state", CollisionState, maxsize=256)
        fp, cm = config.robot.footprint, config.collision_monitor
        obstacle = {"pts": np.zeros((0, 2))}
        async with running(CollisionMonitorService, config, bus, clock) as mon:
            scans = asyncio.ensure_future(feed(client, clock, lambda: ("scan", scan_of(obstacle["pts"], clock.now() - 1 / 15)), 1 / 15))
            cmds = asyncio.ensure_future(feed(bus, clock, lambda: ("cmd/vel/arbitrated", nav(clock, v=0.3, w=0.0)), 0.05))
            try:
                # clear: the command passes unchanged
                m = await wait_msg(safe, lambda m: m.enabled, what="clear passes")
                assert (m.v_mps, m.omega_radps, m.source, m.goal_id) == (pytest.approx(0.3), 0.0, "nav", 3)
                await wait_msg(state, lambda s: s.state == "clear", what="state clear")
                # a box appears in the stop zone: the next scan zeroes the held command
                obstacle["pts"] = np.column_stack([np.full(9, fp.front_m + cm.stop_ahead_m / 2), np.linspace(-0.1, 0.1, 9)])
                m = await wait_msg(safe, lambda m: not m.enabled, what="stop")
                assert "stop zone" in m.reason and (m.v_mps, m.omega_radps) == (0.0, 0.0)
                s = await wait_msg(state, lambda s: s.state == "stopped", what="state stopped")
                assert s.zone == "stop" and s.closest_distance_m == pytest.approx(cm.stop_ahead_m / 2, abs=0.01)
                assert s.closest_x_m == pytest.approx(fp.front_m + cm.stop_ahead_m / 2, abs=0.01)
                assert mon.health.counters["state"] == "stopped" and mon.health.counters["zone"] == "stop"
                # further away, in the slow-down zone: scaled (approach may scale more)
                obstacle["pts"] = np.column_stack([np.full(9, fp.front_m + cm.stop_ahead_m + 0.1), np.linspace(-0.1, 0.1, 9)])
                m = await wait_msg(safe, lambda m: m.enabled, what="slowing")
                assert 0.0 < m.v_mps <= 0.3 * cm.slowdown_ratio + 1e-9
                s = await wait_msg(state, lambda s: s.state == "slowing", what="state slowing")
                assert s.zone in ("slowdown", "approach") and 0 < s.scale <= cm.slowdown_ratio
                # gone: clear again
                obstacle["pts"] = np.zeros((0, 2))
                m = await wait_msg(safe, lambda m: m.enabled and m.v_mps == pytest.approx(0.3), what="clear again")
                # the LiDAR falls silent: blind -> stop within max_scan_age_s and a check period
                scans.cancel()
                t0 = clock.now()
                m = await wait_msg(safe, lambda m: not m.enabled, what="blind stop")
                assert "blind" in m.reason and clock.now() - t0 <= cm.max_scan_age_s + 2 / cm.check_rate_hz + 0.1
                s = await wait_msg(state, lambda s: s.zone == "blind", what="state blind")
                assert s.state == "stopped" and "blind" in mon.health.degraded_reason
                # a remote put on cmd/vel/arbitrated is never judged
                cmds.cancel()
                await asyncio.sleep(0.5)
                judged = mon._cmd_at
                client.publish("cmd/vel/arbitrated", nav(clock, v=0.5))
                await asyncio.sleep(0.3)
                assert mon._cmd_at == judged
            finally:
                scans.cancel()
                cmds.cancel()
        safe.close()
        state.close()


async def test_mcu_mode_teleop_is_judged_at_the_speed_the_mcu_drives():
    """In mcu mode teleop reaches the MCU as keyboard keys and the MCU drives its own duty
    cycles (about 0.41 m/s, not the arbiter's 0.25 m/s): that is the speed judged."""
    clock = Clock()
    cm_cfg = {"time_before_collision_s": 2.0}
    async with buses({"mcu": {"control_mode": "mcu"}, "collision_monitor": cm_cfg}) as (config, bus, client):
        v_mcu, _ = keyboard_velocity(1, 0, config.robot, config.mcu.firmware)
        assert v_mcu == pytest.approx(0.406, abs=0.005) and config.arbiter.teleop_linear_mps == 0.25
        # a wall 0.55 m ahead: beyond the slow-down zone; 2.2 s away at 0.25 m/s, 1.35 s at the MCU's speed
        gap = 0.55
        assert gap > config.collision_monitor.slowdown_ahead_m
        wall = np.column_stack([np.full(9, config.robot.footprint.front_m + gap), np.linspace(-0.2, 0.2, 9)])
        safe = bus.subscribe("cmd/vel/safe", VelocityCommand, maxsize=256)
        cmd = {"source": "nav"}
        async with running(CollisionMonitorService, config, bus, clock):
            scans = asyncio.ensure_future(feed(client, clock, lambda: ("scan", scan_of(wall, clock.now() - 1 / 15)), 1 / 15))
            cmds = asyncio.ensure_future(feed(bus, clock, lambda: ("cmd/vel/arbitrated", VelocityCommand(
                stamp=clock.now(), v_mps=0.25, omega_radps=0.0, source=cmd["source"], enabled=True)), 0.05))
            try:
                # the MCU's own controller drives the command as given: 0.25 m/s is clear
                m = await wait_msg(safe, lambda m: m.source == "nav" and m.enabled, what="nav passes")
                assert m.v_mps == pytest.approx(0.25)
                # teleop: the keyboard drives 0.41 m/s, the wall is then under time_before_collision_s,
                # and a keyboard speed cannot be scaled: stop
                cmd["source"] = "teleop"
                m = await wait_msg(safe, lambda m: m.source == "teleop", what="teleop judged")
                assert not m.enabled and "keyboard speed" in m.reason and "collision in" in m.reason, m
                # turning in place on the keyboard (1.39 rad/s) sweeps nothing near: passes
                cmd["source"], cmd_w = "teleop", 0.8
                cmds.cancel()
                cmds = asyncio.ensure_future(feed(bus, clock, lambda: ("cmd/vel/arbitrated", VelocityCommand(
                    stamp=clock.now(), v_mps=0.0, omega_radps=cmd_w, source="teleop", enabled=True)), 0.05))
                m = await wait_msg(safe, lambda m: m.source == "teleop" and m.enabled, what="turn passes")
                assert m.omega_radps == pytest.approx(cmd_w)
            finally:
                scans.cancel()
                cmds.cancel()
        safe.close()


async def test_a_late_scan_gives_the_robot_more_room_for_latency_window_s():
    """A stall of the process (the crossing scenario at load 8-10: 0.35 s with nothing running,
    the robot driving on at its last command) shows as a scan that reaches the monitor late. A
    machine that stalled may stall again: for latency_window_s the lateness beyond
    reaction_latency_s is added to the reaction time, so a box the stop zone did not reach at
    the command's speed stops the robot, until the window has passed with scans on time."""
    clock = Clock()
    # reaction_latency_s 2 s: what a loaded test machine adds to the scans' delivery does not
    # count here (a stall of the machine would renew the window); the test's 2.3 s late scan does
    async with buses({"collision_monitor": {"latency_window_s": 1.5, "reaction_latency_s": 2.0}}) as (config, bus, client):
        safe = bus.subscribe("cmd/vel/safe", VelocityCommand, maxsize=4096)
        state = client.subscribe("collision_monitor/state", CollisionState, maxsize=4096)
        cm, period, v = config.collision_monitor, 1 / 15, 0.3
        reach = stop_reach_m(v, cm, dead_band_speed_mps(config.robot))
        late = min(cm.max_scan_age_s, 2.3 - cm.reaction_latency_s)
        assert stop_reach_m(v, cm, dead_band_speed_mps(config.robot), late) > reach + 0.06
        # a box just beyond the stop zone's reach on time (0.03 m), well inside it when 0.3 s late
        box = np.column_stack([np.full(9, config.robot.footprint.front_m + reach + 0.03), np.linspace(-0.1, 0.1, 9)])
        lag = {"s": 0.0}
        async with running(CollisionMonitorService, config, bus, clock) as mon:
            scans = asyncio.ensure_future(feed(client, clock, lambda: ("scan", scan_of(box, clock.now() - period - lag["s"])), period))
            cmds = asyncio.ensure_future(feed(bus, clock, lambda: ("cmd/vel/arbitrated", nav(clock, v=v, w=0.0)), 0.05))
            try:
                await wait_msg(safe, lambda m: m.enabled, timeout=20.0, what="the command passes (slowed) on time")
                assert mon._late_s == 0.0
                # one scan 2.3 s late (a stall), then on time again
                lag["s"] = 2.3
                await wait_msg(state, lambda s: s.zone == "blind" and "old" in s.reason, timeout=20.0, what="the late scan is blind")
                lag["s"] = 0.0
                s = await wait_msg(state, lambda s: s.zone == "stop", timeout=20.0,
                                   what=f"stopped by the box with the late chain's room (late_s {mon._late_s})")
                assert "late" in s.reason and mon._late_s == pytest.approx(late, abs=0.05), (s.reason, mon._late_s)
                # scans on time for the window: the room goes back to the physics' own
                t_stop = clock.now()
                await wait_msg(state, lambda s: s.zone != "stop", timeout=30.0,
                               what=f"the stop ends once the window has passed (late_s {mon._late_s})")
                assert mon._late_s < 0.05 and clock.now() - t_stop >= 1.0, (mon._late_s, clock.now() - t_stop)
                await wait_msg(safe, lambda m: m.enabled and m.stamp > t_stop, timeout=20.0, what="the command passes again")
            finally:
                scans.cancel()
                cmds.cancel()
        safe.close()
        state.close()
