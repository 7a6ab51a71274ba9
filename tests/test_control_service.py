"""controller service over a real zenoh loopback session: (v, omega) on cmd/vel/nav from the seed's formulas,
the safety stop (stale pose, covariance) and recovery, reached / aborted, mcu mode, stop(), and a
closed loop driving a simulated unicycle along a planned path to the goal."""

import asyncio
import contextlib
import math
import os

import numpy as np
import pytest

from amrd.clock import Clock
from amrd.control import control_command, duty_cycles, wheel_speed_from_duty_cycle, wheel_speeds
from amrd.maps import load_map
from amrd.messages.types import Path, Pose, TrackerTarget, TrackingStatus, VelocityCommand, WheelCommand
from amrd.planning import GridPlanner
from amrd.services.controller import ControllerService

from conftest import until_matched
from test_mapserver_service import buses, running


def step_robot(state: dict, cmd: VelocityCommand | None, config, dt: float) -> None:
    """Advance the true robot ``state`` (x, y, t) by ``dt`` on the velocity command: to duty cycles
    as the i2c_writer converts it, back to wheel speeds through the inverted duty-cycle model,
    then the unicycle."""
    if cmd is None or not cmd.enabled:
        return
    robot = config.robot
    dcm = robot.duty_cycle
    wr, wl = wheel_speeds(cmd.v_mps, cmd.omega_radps, robot.wheel_radius_m, robot.axle_length_m)
    dcr, dcl = duty_cycles(wr, wl, robot.wheel_radius_m, dcm.m, dcm.q, dcm.dc_min_pct, dcm.dc_max_pct,
                           speed_limit_mps=config.controller.max_linear_speed_mps)
    wr = wheel_speed_from_duty_cycle(dcr, robot.wheel_radius_m, dcm.m, dcm.q, dcm.dc_min_pct)
    wl = wheel_speed_from_duty_cycle(dcl, robot.wheel_radius_m, dcm.m, dcm.q, dcm.dc_min_pct)
    v = robot.wheel_radius_m * (wr + wl) / 2
    w = robot.wheel_radius_m * (wr - wl) / robot.axle_length_m
    state["x"] += v * math.cos(state["t"]) * dt
    state["y"] += v * math.sin(state["t"]) * dt
    state["t"] += w * dt

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class PoseFeed:
    """Publishes the robot's pose at 20 Hz (sim time) until paused; the covariance is settable."""

    def __init__(self, client, clock, xyt=(0.0, 0.0, 0.0)):
        self.client, self.clock = client, clock
        self.xyt = list(xyt)
        self.paused = False
        self.cov = np.diag([0.01, 0.01, 0.01])
        self.task = None

    async def run(self):
        while True:
            if not self.paused:
                now = self.clock.now()
                x, y, t = self.xyt
                self.client.publish("pose", Pose(stamp=now, frame_id="map", x=x, y=y, theta=t))
                self.client.publish("amcl/pose", Pose(stamp=now, frame_id="map", x=x, y=y, theta=t, covariance=self.cov))
            await self.clock.sleep(0.05)

    def __enter__(self):
        self.task = asyncio.ensure_future(self.run())
        return self

    def __exit__(self, *exc):
        self.task.cancel()


async def wait_msg(sub, pred, timeout=5.0, what="message"):
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while True:
        remaining = deadline - loop.time()
        if remaining <= 0:
            raise AssertionError(f"timed out waiting for {what}")
        try:
            m = await sub.get(timeout=remaining)
        except TimeoutError:
            raise AssertionError(f"timed out waiting for {what}") from None
        if pred(m):
            return m


def straight_path(clock, goal_id=1):
    pts = np.column_stack([np.linspace(0.0, 3.0, 13), np.full(13, 1.0)])
    return Path(stamp=clock.now(), frame_id="map", points=pts, goal_id=goal_id)


async def test_computer_mode_commands_safety_and_end_states():
    clock = Clock()
    async with buses() as (config, bus, client):
        wheels = client.subscribe("cmd/vel/nav", VelocityCommand, maxsize=64)
        targets = client.subscribe("tracker/target", TrackerTarget, maxsize=64)
        status = client.subscribe("controller/status", TrackingStatus, maxsize=64)
        async with running(ControllerService, config, bus, clock) as ctl:
            # idle: the motors are held at zero
            m = await wait_msg(wheels, lambda m: True, what="idle zero command")
            assert (m.v_mps, m.omega_radps, m.enabled, m.source) == (0.0, 0.0, False, "nav") and "no active goal" in m.reason
            with PoseFeed(client, clock, (0.0, 0.8, 0.3)) as feed:
                await until_matched(client, "path")
                client.publish("path", straight_path(clock))
                st = await wait_msg(status, lambda s: s.state == "active" and s.goal_id == 1, what="active")
                t = await wait_msg(targets, lambda t: t.goal_id == 1, what="a target")
                assert t.index == 1 and not t.final and (t.x, t.y) == pytest.approx((0.25, 1.0))
                m = await wait_msg(wheels, lambda m: m.enabled, what="a drive command")
                c = config.controller
                v, w = control_command((0.0, 0.8, 0.3), (0.25, 1.0), c.kv, c.kw, c.max_linear_speed_mps, c.max_angular_speed_radps)
                assert (m.v_mps, m.omega_radps, m.goal_id) == (pytest.approx(v), pytest.approx(w), 1)
                # the pose stops arriving (a lost publisher): zero duty cycles within stale_pose_s + a cycle
                feed.paused = True
                t0 = clock.now()
                m = await wait_msg(wheels, lambda m: not m.enabled, what="stale stop")
                assert "stale" in m.reason and (m.v_mps, m.omega_radps) == (0.0, 0.0)
                assert clock.now() - t0 <= config.controller.stale_pose_s + 3.0 / config.controller.rate_hz + 0.1
                assert "stale" in ctl.health.degraded_reason
                st = await wait_msg(status, lambda s: "holding" in s.reason, what="holding status")
                assert st.state == "active"
                # trusted again: driving resumes by itself
                feed.paused = False
                await wait_msg(wheels, lambda m: m.enabled, what="resume after stale")
                assert ctl.health.degraded_reason == ""
                # localization too uncertain
                feed.cov = np.diag([0.8, 0.8, 0.01])
                m = await wait_msg(wheels, lambda m: not m.enabled, what="covariance stop")
                assert "position std" in m.reason
                feed.cov = np.diag([0.01, 0.01, 1.0])
                m = await wait_msg(wheels, lambda m: not m.enabled and "heading std" in m.reason, what="heading stop")
                feed.cov = np.diag([0.01, 0.01, 0.01])
                await wait_msg(wheels, lambda m: m.enabled, what="resume after covariance")
                # at the final point: reached, zero, PRB -> 0
                for x in np.arange(0.0, 3.01, 0.1):  # the seed's tracker passes the points in order
                    feed.xyt = [float(x), 1.0, 0.0]
                    await asyncio.sleep(0.06)
                st = await wait_msg(status, lambda s: s.state == "reached", what="reached")
                assert st.goal_id == 1 and st.distance_left_m == 0.0
                m = await wait_msg(wheels, lambda m: not m.enabled, what="stop at goal")
                t = targets.latest()
                assert t.final
                # a second goal, then its cancellation (empty path): aborted and stopped
                feed.xyt = [0.0, 1.0, 0.0]
                client.publish("path", straight_path(clock, goal_id=2))
                await wait_msg(status, lambda s: s.state == "active" and s.goal_id == 2, what="goal 2 active")
                client.publish("path", Path(stamp=clock.now(), frame_id="map", points=np.zeros((0, 2)), goal_id=2))
                st = await wait_msg(status, lambda s: s.state == "aborted", what="aborted")
                assert st.goal_id == 2 and "cancelled" in st.reason
                # an old goal's path arriving late (older stamp) is ignored
                late = straight_path(clock, goal_id=1)
                late.stamp -= 5.0
                client.publish("path", late)
                await asyncio.sleep(0.3)
                assert ctl.state == "aborted" and ctl.goal_id == 2
                # a new goal (numbered 1 again, as from a restarted planner), then the controller
                # stops: it publishes zero duty cycles
                client.publish("path", straight_path(clock, goal_id=1))
                await wait_msg(status, lambda s: s.state == "active" and s.goal_id == 1, what="the new goal 1 active")
                await wait_msg(wheels, lambda m: m.enabled, what="the new goal driving")
        m = await wait_msg(wheels, lambda m: m.reason == "controller stopped", what="stop() command")
        assert (m.v_mps, m.omega_radps, m.enabled) == (0.0, 0.0, False)
        st = await wait_msg(status, lambda s: s.goal_id == 1 and s.state == "aborted", what="aborted by stop")
        assert st.reason == "controller stopped"
        for s in (wheels, targets, status):
            s.close()


async def test_goal_fails_when_the_pose_stays_untrusted():
    clock = Clock(scale=4.0)
    async with buses({"controller": {"abort_after_untrusted_s": 1.0}}) as (config, bus, client):
        status = client.subscribe("controller/status", TrackingStatus, maxsize=64)
        async with running(ControllerService, config, bus, clock):
            with PoseFeed(client, clock, (0.0, 1.0, 0.0)) as feed:
                await until_matched(client, "path")
                client.publish("path", straight_path(clock))
                await wait_msg(status, lambda s: s.state == "active", what="active")
                feed.paused = True
                st = await wait_msg(status, lambda s: s.state == "failed", what="failed")
                assert "untrusted" in st.reason and "stale" in st.reason
        status.close()


async def test_mcu_mode_publishes_targets_and_the_mcus_command_and_stops_with_a_final_target():
    clock = Clock()
    async with buses({"mcu": {"control_mode": "mcu"}}) as (config, bus, client):
        wheels = client.subscribe("cmd/wheels", WheelCommand, maxsize=64)
        nav = client.subscribe("cmd/vel/nav", VelocityCommand, maxsize=64)
        targets = client.subscribe("tracker/target", TrackerTarget, maxsize=64)
        async with running(ControllerService, config, bus, clock):
            with PoseFeed(client, clock, (0.0, 1.0, 0.0)) as feed:
                await until_matched(client, "path")
                client.publish("path", straight_path(clock))
                t = await wait_msg(targets, lambda t: t.goal_id == 1 and not t.final, what="a target")
                assert (t.x, t.y) == pytest.approx((0.25, 1.0))
                # the command the MCU computes from the same target, for the collision monitor
                m = await wait_msg(nav, lambda m: m.enabled, what="the MCU's command")
                c = config.controller
                v, w = control_command((0.0, 1.0, 0.0), (m_t := (targets.latest().x, targets.latest().y)), c.kv, c.kw,
                                       c.max_linear_speed_mps, c.max_angular_speed_radps)
                assert m_t[1] == pytest.approx(1.0) and m.v_mps == pytest.approx(v, abs=0.05) and abs(m.omega_radps) < 1e-9
                feed.paused = True
                t = await wait_msg(targets, lambda t: t.final, what="stop target")
                assert (t.x, t.y) == pytest.approx((0.0, 1.0))  # the robot's own position: PRB -> 0
                m = await wait_msg(nav, lambda m: not m.enabled, what="the stop")
                assert "stale" in m.reason
        await asyncio.sleep(0.2)
        assert wheels.latest() is None  # never a duty cycle from the controller
        for s in (wheels, nav, targets):
            s.close()


async def test_closed_loop_drives_a_simulated_robot_to_the_goal():
    """Planner path on the seed room with a goal heading, the controller at 20 Hz, a unicycle driven by the inverted
    duty-cycle model (the sim's physics in miniature), 8x faster than real time."""
    clock = Clock(scale=8.0)
    room = load_map(os.path.join(REPO, "etc", "maps", "seed_room.yaml"))
    async with buses({"tracker": {"mode": "lookahead"}}) as (config, bus, client):
        planner = GridPlanner.from_config(room.grid, config.planner, config.robot)
        res = planner.plan((0.0, 0.0), (3.8, 2.8))
        wheels = client.subscribe("cmd/vel/nav", VelocityCommand, maxsize=1)
        status = client.subscribe("controller/status", TrackingStatus, maxsize=64)
        state = {"x": 0.0, "y": 0.0, "t": 0.0, "min_clear": math.inf}

        async def robot():
            dt = 0.02
            while True:
                step_robot(state, wheels.latest(), config, dt)
                # clearance from the central obstacle x [1.5, 2.7], y [0.9, 2.2]
                x, y = state["x"], state["y"]
                state["min_clear"] = min(state["min_clear"], math.hypot(max(1.5 - x, 0, x - 2.7), max(0.9 - y, 0, y - 2.2)))
                now = clock.now()
                client.publish("pose", Pose(stamp=now, frame_id="map", x=x, y=y, theta=state["t"]))
                await clock.sleep(dt)

        async with running(ControllerService, config, bus, clock):
            sim = asyncio.ensure_future(robot())
            try:
                await until_matched(client, "path")
                client.publish("path", Path(stamp=clock.now(), frame_id="map", points=res.points, goal_id=7, goal_theta=-2.0))
                st = await wait_msg(status, lambda s: s.state in ("reached", "failed", "aborted"), timeout=40, what="the end")
            finally:
                sim.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await sim
        assert st.state == "reached" and st.goal_id == 7
        assert math.hypot(state["x"] - 3.8, state["y"] - 2.8) < config.tracker.goal_tolerance_m + 0.05
        assert state["min_clear"] > 0.15  # the reference point kept well clear of the obstacle
        # with a goal heading it turned in place at the end, the short way
        assert abs(math.remainder(state["t"] - (-2.0), 2 * math.pi)) <= config.tracker.heading_tolerance_rad + 0.05
        wheels.close()
        status.close()


async def test_rpp_law_drives_at_its_speed_and_slows_near_an_obstacle_of_the_layer():
    """controller.law: rpp over zenoh: cmd/vel/nav at the regulated speed, slower once
    costmap/obstacles holds an obstacle near the robot."""
    from amrd.messages.types import OccupancyGridMsg

    clock = Clock()
    async with buses({"controller": {"law": "rpp"}, "tracker": {"threshold_m": 0.35}}) as (config, bus, client):
        nav = client.subscribe("cmd/vel/nav", VelocityCommand, maxsize=64)
        r = config.controller.rpp
        free = min(r.desired_linear_speed_mps, 0.35 / r.min_lookahead_time_s)
        async with running(ControllerService, config, bus, clock) as ctl:
            assert ctl.health.counters["law"] == "rpp"
            with PoseFeed(client, clock, (0.0, 1.0, 0.0)):
                await until_matched(client, "path")
                client.publish("path", straight_path(clock))
                m = await wait_msg(nav, lambda m: m.enabled, what="rpp drive")
                assert m.v_mps == pytest.approx(free) and abs(m.omega_radps) < 1e-9
                # a box 0.3 m beside the robot in the obstacle layer (map frame, 5 cm cells)
                data = np.zeros((40, 40), dtype=np.int8)
                data[25, 20] = 100  # cell centre (0.025 + 0.0, 1.275): 0.275 m from the robot
                for _ in range(3):
                    client.publish("costmap/obstacles", OccupancyGridMsg(stamp=clock.now(), resolution=0.05, origin_x=-1.0,
                                                                          origin_y=0.0, data=data, name="obstacles"))
                    await asyncio.sleep(0.1)
                m = await wait_msg(nav, lambda m: m.enabled and m.v_mps < free - 0.05, what="slower near the obstacle")
                d = math.hypot(-1.0 + 20.5 * 0.05, 25.5 * 0.05 - 1.0)
                assert m.v_mps == pytest.approx(max(free * d / r.cost_scaling_dist_m, r.min_speed_mps), abs=0.02)
        nav.close()
