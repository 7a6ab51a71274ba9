"""The navigation stack of chapter 5 together over zenoh, with the navigator owning the goal:
map_server -> planner (plan) <- navigator (goal, lifecycle) -> path -> controller -> cmd/vel/nav ->
(duty cycles as the i2c_writer converts them) -> a simulated unicycle (inverted duty-cycle model) -> pose -> ...; the obstacle layer
(``costmap/obstacles``) is hand-made by the test. Every lifecycle transition: success, a second
goal, preemption, cancel, an obstacle waited for, one planned around, no way round (``blocked``),
cancel while blocked, a new map, the pose lost."""

import asyncio
import contextlib
import math
from dataclasses import dataclass, field

import numpy as np
import pytest
import structlog

from amrd.clock import Clock
from amrd.maps import OccupancyGrid, load_map, save_map
from amrd.maps.convert import grid_to_msg
from amrd.messages.types import CollisionState, NavFeedback, NavStatus, Pose, VelocityCommand
from amrd.services.controller import ControllerService
from amrd.services.map_server import MapServerService
from amrd.services.navigator import NavigatorService
from amrd.services.planner import PlannerService

from conftest import wait_until
from test_control_service import step_robot
from test_mapserver_service import SEED_ROOM, buses, running

#: the left passage of the seed room (left wall x -0.6 .. central obstacle x 1.5), where the
#: static path from (0, 0) to (3.8, 2.8) goes; and the right one (x 2.7 .. right wall x 4.6)
LEFT_PASSAGE = (-0.6, 1.3, 1.5, 1.6)
RIGHT_PASSAGE = (2.7, 1.3, 4.6, 1.6)
ON_THE_LEFT_PATH = (0.45, 1.2, 0.95, 1.5)  # a person-sized thing on the static path


def layer(clock, boxes, res=0.05):
    """An obstacle layer over the room (map frame): 0 free, 100 inside each box."""
    h, w = 110, 130
    grid = OccupancyGrid(np.zeros((h, w), dtype=np.int8), res, (-1.0, -1.0, 0.0))
    xs, ys = grid.cell_to_world(np.arange(h)[:, None] * np.ones((1, w)), np.ones((h, 1)) * np.arange(w)[None, :])
    for x0, y0, x1, y1 in boxes:
        grid.data[(xs >= x0) & (xs <= x1) & (ys >= y0) & (ys <= y1)] = 100
    return grid_to_msg(grid, clock.now(), "obstacles")


@dataclass
class Stack:
    config: object
    clock: Clock
    client: object
    robot: dict
    navigator: NavigatorService
    statuses: list = field(default_factory=list)
    feedback: list = field(default_factory=list)
    boxes: list = field(default_factory=list)
    wheels: object = None
    bus: object = None  # the daemon's session (the services' own, local topics)

    def states(self, goal_id):
        return [s.state for s in self.statuses if s.goal_id == goal_id]

    async def until(self, goal_id, states, timeout=60.0, pred=None):
        """The first status of ``goal_id`` in ``states`` (seen so far or to come)."""
        async with asyncio.timeout(timeout):
            while True:
                for s in self.statuses:
                    if s.goal_id == goal_id and s.state in states and (pred is None or pred(s)):
                        return s
                await asyncio.sleep(0.02)

    async def until_robot(self, pred, timeout=60.0):
        async with asyncio.timeout(timeout):
            while not pred(self.robot):
                await asyncio.sleep(0.02)

    async def until_both_ways_are_closed(self, timeout: float = 30.0) -> None:
        """Until the navigator holds a layer published after the boxes were last changed and the
        planner, planning on its layer, finds no way to the goal: delivery, not a time, since a
        loaded machine hands messages on late."""
        since = self.clock.now()
        replies: list = []

        def held() -> bool:
            m = self.navigator.obstacle_sub.latest()
            return m is not None and m.stamp >= since

        await wait_until(held, timeout, lambda: f"the navigator to hold a layer stamped after {since:.2f} "
                         f"(holds {getattr(self.navigator.obstacle_sub.latest(), 'stamp', None)})")
        try:
            async with asyncio.timeout(timeout):
                while not replies or replies[-1]["ok"]:
                    replies.append(await self.client.query("plan", {"start": [self.robot["x"], self.robot["y"]], "goal": [3.8, 2.8],
                                                                    "use_obstacles": True}, timeout=5))
                    await asyncio.sleep(0.05)
        except TimeoutError:
            raise AssertionError(f"the planner still finds a way after {len(replies)} plans: {replies[-1:]}") from None

    async def goal(self, x, y, **kw):
        return await self.client.query("goal", {"op": "set", "x": x, "y": y, **kw}, timeout=20)

    def stopped(self):
        w = self.wheels.latest()
        return w is None or not w.enabled or (w.v_mps == 0.0 and w.omega_radps == 0.0)

    async def until_stopped(self, timeout: float = 2.0) -> bool:
        """The wheels' stop follows a goal's end by a controller cycle and two bus hops (the path
        is withdrawn, then the controller stops): wait for it, within ``timeout`` wall seconds."""
        async with asyncio.timeout(timeout):
            while not self.stopped():
                await asyncio.sleep(0.02)
        return True


@contextlib.asynccontextmanager
async def nav_stack(extra=None, scale=4.0):
    clock = Clock(scale=scale)
    cfg = {"tracker": {"mode": "lookahead"},
           "navigator": {"replan_after_s": 1.0, "retry_period_s": 0.5, "blocked_timeout_s": 2.0, "resume_after_clear_s": 0.3}}
    for k, v in (extra or {}).items():
        cfg.setdefault(k, {}).update(v)
    async with buses(cfg) as (config, bus, client):
        wheels = client.subscribe("cmd/vel/nav", VelocityCommand, maxsize=1)
        status_sub = client.subscribe("nav/status", NavStatus, maxsize=256)
        feedback_sub = client.subscribe("nav/feedback", NavFeedback, maxsize=256)
        robot = {"x": 0.0, "y": 0.0, "t": 0.0, "pose": True, "path": []}
        boxes: list = []

        async def simulate():
            dt = 0.02
            while True:
                cmd = wheels.latest()
                held = robot.get("held")  # the stand-in monitor's judgement of a command, each step
                if not robot.get("frozen") and not (held is not None and cmd is not None and held(cmd)):
                    step_robot(robot, cmd, config, dt)
                robot["path"].append((robot["x"], robot["y"]))
                if robot["pose"]:
                    sd = robot.get("std", 0.0)  # the localization's position std dev the pose claims
                    ox, oy = robot.get("off", (0.0, 0.0))  # the localization's error
                    # lag: how late the localization's poses come (a starved machine: stamped by their scan)
                    client.publish("pose", Pose(stamp=clock.now() - robot.get("lag", 0.0), frame_id="map", x=robot["x"] + ox, y=robot["y"] + oy,
                                                theta=robot["t"], covariance=np.diag([sd * sd, sd * sd, 0.0])))
                await clock.sleep(dt)

        async def obstacles():
            while True:
                if "silent" not in boxes:  # the test stops the layer
                    client.publish("costmap/obstacles", layer(clock, list(boxes)))
                await clock.sleep(0.2)

        tasks = [asyncio.ensure_future(simulate()), asyncio.ensure_future(obstacles())]
        stack = None

        async def keep_statuses():
            async for st in status_sub:
                stack.statuses.append(st)

        async def keep_feedback():
            async for fb in feedback_sub:
                stack.feedback.append(fb)

        try:
            async with running(MapServerService, config, bus, clock), running(PlannerService, config, bus, clock), \
                    running(NavigatorService, config, bus, clock) as nav, running(ControllerService, config, bus, clock):
                stack = Stack(config, clock, client, robot, nav, boxes=boxes, wheels=wheels, bus=bus)
                tasks += [asyncio.ensure_future(keep_statuses()), asyncio.ensure_future(keep_feedback())]
                async with asyncio.timeout(30):
                    while True:
                        st = await client.query("goal", {"op": "status"}, timeout=5)
                        r = await client.query("plan", {"start": [0.0, 0.0], "goal": [0.5, 0.0]}, timeout=5)
                        if st["has_map"] and st["has_pose"] and r["ok"]:
                            break
                        await asyncio.sleep(0.05)
                yield stack
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            for sub in (wheels, status_sub, feedback_sub):
                sub.close()


async def test_goal_to_success_feedback_second_goal_preempt_and_cancel():
    async with nav_stack() as s:
        reply = await s.goal(3.8, 2.8)
        assert reply["ok"] and reply["state"] == "driving", reply
        gid = reply["goal_id"]
        end = await s.until(gid, ("succeeded", "failed", "cancelled"))
        assert end.state == "succeeded", end
        assert s.states(gid) == ["accepted", "planning", "driving", "succeeded"]
        assert [x.previous for x in s.statuses if x.goal_id == gid] == ["idle", "accepted", "planning", "driving"]
        assert math.hypot(s.robot["x"] - 3.8, s.robot["y"] - 2.8) < s.config.tracker.goal_tolerance_m + 0.05
        assert end.elapsed_s > 5 and end.replans == 0
        # feedback at a steady rate: elapsed grows, the distance left shrinks to about 0
        fbs = [f for f in s.feedback if f.goal_id == gid]
        assert len(fbs) >= 0.5 * end.elapsed_s * s.config.navigator.feedback_rate_hz, len(fbs)
        assert all(b.elapsed_s >= a.elapsed_s for a, b in zip(fbs, fbs[1:]))
        assert fbs[0].distance_left_m > 5.0 and fbs[-1].distance_left_m < 0.3 and fbs[-1].state == "succeeded"
        st = await s.client.query("goal", {"op": "status"}, timeout=5)
        assert st["state"] == "succeeded" and st["goal_id"] == gid and st["replans"] == 0
        # a second goal plans from where the robot is now; a third preempts it; cancel ends the third
        r2 = await s.goal(0.5, 3.0)
        assert r2["ok"] and r2["goal_id"] == gid + 1
        straight = math.hypot(s.robot["x"] - 0.5, s.robot["y"] - 3.0)
        assert straight - 0.05 <= r2["path_length_m"] <= 1.05 * straight + 0.05
        r3 = await s.goal(3.0, 2.8)
        assert r3["ok"]
        pre = await s.until(r2["goal_id"], ("cancelled",), timeout=5)
        assert pre.reason == "preempted"
        c = await s.client.query("goal", {"op": "cancel"}, timeout=5)
        assert (c["ok"], c["cancelled"], c["goal_id"]) == (True, True, r3["goal_id"]), c
        end3 = await s.until(r3["goal_id"], ("cancelled",), timeout=5)
        assert end3.reason == "cancelled"
        await asyncio.sleep(0.5)
        assert await s.until_stopped()
        assert (await s.client.query("goal", {"op": "cancel"}, timeout=5))["cancelled"] is False
        h = s.navigator.health.counters
        assert h["succeeded"] == 1 and h["cancelled"] == 2 and h["goals"] == 3


async def test_refusals_name_the_reason_and_leave_the_active_goal():
    async with nav_stack() as s:
        r = await s.goal(3.8, 2.8)
        assert r["ok"]
        cases = [
            ({"x": 40.0, "y": 2.0}, "outside_map", "outside the map"),
            ({"x": 2.1, "y": 1.55}, "goal_blocked", "inside an obstacle"),
            ({"x": float("nan"), "y": 1.0}, "not_a_number", "finite"),
            ({"x": 1.0, "y": 1.0, "theta": float("inf")}, "not_a_number", "theta"),
            ({"x": "one", "y": 1.0}, "bad_request", "GoalRequest.x: expected a number"),
            ({"x": True, "y": 1.0}, "bad_request", "GoalRequest.x: expected a number"),
        ]
        for req, reason, words in cases:
            rr = await s.goal(**req)
            assert rr["ok"] is False and rr["reason"] == reason and words in rr["error"], (req, rr)
        for req, words in (({"op": "fly"}, "op must be set, cancel, status"), ({}, "missing field 'op'"),
                           ({"op": "set", "x": 1.0}, "a goal needs numbers x and y"),
                           ({"op": "set", "x": 1.0, "y": 1.0, "speed": 2}, "unknown key(s) ['speed']")):
            rr = await s.client.query("goal", req, timeout=5)
            assert rr["ok"] is False and rr["reason"] == "bad_request" and words in rr["error"], (req, rr)
        # a goal refused by the planner went accepted -> planning -> failed(reason)
        async with asyncio.timeout(30):  # statuses come on their topic, not with the replies
            while len(refused_ids := {x.goal_id for x in s.statuses if x.state == "failed"}) < 2:
                await asyncio.sleep(0.02)
        assert len(refused_ids) == 2, [(x.goal_id, x.state) for x in s.statuses]
        for gid in refused_ids:
            assert s.states(gid) == ["accepted", "planning", "failed"]
        st = await s.client.query("goal", {"op": "status"}, timeout=5)
        assert st["goal_id"] == r["goal_id"] and st["state"] == "driving"
        # no fresh pose: refused before a goal id is spent
        s.robot["pose"] = False
        await asyncio.sleep(s.config.navigator.max_pose_age_s / s.clock.scale + 0.3)
        rr = await s.goal(1.0, 1.0)
        assert rr["reason"] == "stale_pose" and "old" in rr["error"]


async def _on_its_way(s):
    """A goal to (3.8, 2.8), returned once the robot is on its way up the room: the goal's id."""
    r = await s.goal(3.8, 2.8)
    await s.until_robot(lambda rb: rb["y"] > 0.3)
    return r["goal_id"]


async def _blocked_on_the_left_path(s):
    """A goal to (3.8, 2.8) and, once the robot is on its way, a box on its path: (the goal's
    id, its ``blocked`` status)."""
    gid = await _on_its_way(s)
    s.boxes.append(ON_THE_LEFT_PATH)
    return gid, await s.until(gid, ("blocked",), timeout=20)


async def test_an_obstacle_that_leaves_is_waited_for():
    async with nav_stack({"navigator": {"replan_after_s": 30.0}}) as s:
        gid, blocked = await _blocked_on_the_left_path(s)  # someone steps onto the path ahead
        assert blocked.reason == "obstacle" and "ahead on the path" in blocked.detail
        assert await s.until_stopped()
        at = (s.robot["x"], s.robot["y"])
        await asyncio.sleep(1.0)
        assert s.stopped() and math.hypot(s.robot["x"] - at[0], s.robot["y"] - at[1]) < 0.01  # it does not push on
        assert s.robot["y"] < ON_THE_LEFT_PATH[1] - 0.3
        s.boxes.clear()  # ... and steps away
        end = await s.until(gid, ("succeeded", "failed"), timeout=60)
        assert end.state == "succeeded" and end.replans == 0
        assert s.states(gid) == ["accepted", "planning", "driving", "blocked", "driving", "succeeded"]
        st = await s.client.query("goal", {"op": "status"}, timeout=5)
        assert st["blocked_s"] > 1.0 and s.navigator.health.counters["blocked_events"] == 1


async def test_an_obstacle_that_stays_is_planned_around():
    async with nav_stack() as s:
        gid = await _on_its_way(s)
        s.boxes.append(LEFT_PASSAGE)  # a cart closes the left passage
        end = await s.until(gid, ("succeeded", "failed"), timeout=90)
        assert end.state == "succeeded" and end.replans == 1, (end, s.states(gid))
        states = s.states(gid)
        assert states[:4] == ["accepted", "planning", "driving", "blocked"] and "replanning" in states
        i = states.index("replanning")
        assert states[i + 1] == "driving"
        # round the right side of the central obstacle, never into the box
        path = np.asarray(s.robot["path"])
        band = path[(path[:, 1] > 1.3) & (path[:, 1] < 1.6)]
        assert len(band) and band[:, 0].min() > 2.7
        assert s.navigator.health.counters["replans"] == 1


async def test_no_way_round_fails_blocked_with_the_robot_stopped():
    async with nav_stack() as s:
        gid = await _on_its_way(s)
        s.boxes += [LEFT_PASSAGE, RIGHT_PASSAGE]  # both ways closed
        end = await s.until(gid, ("succeeded", "failed"), timeout=60)
        assert end.state == "failed" and end.reason == "blocked" and "no way round" in end.detail, end
        states = s.states(gid)
        assert states[:4] == ["accepted", "planning", "driving", "blocked"] and states.count("replanning") >= 2
        assert all(a != "driving" for a in states[3:])
        at = (s.robot["x"], s.robot["y"])
        await asyncio.sleep(0.5)
        assert await s.until_stopped() and math.hypot(s.robot["x"] - at[0], s.robot["y"] - at[1]) < 0.01
        assert s.robot["y"] < LEFT_PASSAGE[1] - 0.3


async def test_a_goal_sent_while_the_way_is_closed_waits_blocked():
    async with nav_stack({"navigator": {"blocked_timeout_s": 3.0}}) as s:
        s.boxes += [LEFT_PASSAGE, RIGHT_PASSAGE]
        await s.until_both_ways_are_closed()
        r = await s.goal(3.8, 2.8)
        assert r["ok"] and r["state"] == "blocked", r  # a way on the map: taken, and waiting
        gid = r["goal_id"]
        st = await s.until(gid, ("blocked",), timeout=5)
        assert st.reason == "no_path"
        s.boxes.remove(RIGHT_PASSAGE)  # the right way opens before the timeout
        end = await s.until(gid, ("succeeded", "failed"), timeout=90)
        assert end.state == "succeeded", (end, s.states(gid))
        path = np.asarray(s.robot["path"])
        band = path[(path[:, 1] > 1.3) & (path[:, 1] < 1.6)]
        assert len(band) and band[:, 0].min() > 2.7


async def test_cancel_while_blocked():
    async with nav_stack({"navigator": {"blocked_timeout_s": 60.0}}) as s:
        gid = await _on_its_way(s)
        s.boxes += [LEFT_PASSAGE, RIGHT_PASSAGE]
        await s.until(gid, ("blocked",), timeout=20, pred=lambda st: st.reason == "no_path")
        c = await s.client.query("goal", {"op": "cancel"}, timeout=5)
        assert c["cancelled"] and c["goal_id"] == gid
        end = await s.until(gid, ("cancelled",), timeout=5)
        assert end.previous == "blocked"
        s.boxes.clear()  # the way opens: a cancelled goal stays cancelled
        await asyncio.sleep(1.0)
        assert s.states(gid)[-1] == "cancelled" and await s.until_stopped()


async def test_new_map_replans_and_a_map_without_a_way_fails(tmp_path):
    room = load_map(SEED_ROOM).grid
    walled = room.data.copy()
    # close the left passage in the map itself: a wall from the left wall to the central obstacle
    r0, c0 = room.world_to_cell(-0.6, 1.4)
    r1, c1 = room.world_to_cell(1.5, 1.5)
    walled[int(r0):int(r1) + 1, int(c0):int(c1) + 1] = 100
    save_map(OccupancyGrid(walled, room.resolution, room.origin), tmp_path / "left_closed")
    r2, c2 = room.world_to_cell(2.7, 1.4)
    r3, c3 = room.world_to_cell(4.6, 1.5)
    walled[int(r2):int(r3) + 1, int(c2):int(c3) + 1] = 100
    save_map(OccupancyGrid(walled, room.resolution, room.origin), tmp_path / "both_closed")
    async with nav_stack({"slam": {"map_dir": str(tmp_path)}}) as s:
        r = await s.goal(3.8, 2.8)
        gid = r["goal_id"]
        await s.until_robot(lambda rb: rb["y"] > 0.2)
        assert (await s.client.query("map/load", {"name": "left_closed"}, timeout=10))["ok"]
        rp = await s.until(gid, ("replanning",), timeout=20)
        assert rp.reason == "map_changed"
        await s.until(gid, ("driving",), timeout=20, pred=lambda st: st.previous == "replanning")
        assert (await s.client.query("map/load", {"name": "both_closed"}, timeout=10))["ok"]
        end = await s.until(gid, ("failed", "succeeded"), timeout=30)
        assert end.state == "failed" and end.reason == "no_path" and "map changed" in end.detail, end
        await asyncio.sleep(0.5)
        assert await s.until_stopped()


async def test_pose_lost_fails_the_goal():
    async with nav_stack({"controller": {"abort_after_untrusted_s": 1.0}}) as s:
        r = await s.goal(3.8, 2.8)
        gid = r["goal_id"]
        await s.until_robot(lambda rb: rb["y"] > 0.2)
        s.robot["pose"] = False  # localization gone: the controller holds, then gives up
        end = await s.until(gid, ("failed", "succeeded"), timeout=20)
        assert end.state == "failed" and end.reason == "pose_lost" and "untrusted" in end.detail, end
        assert await s.until_stopped()
        # poses that still come, each too old (a starved machine): the same give-up says so
        s.robot["lag"] = 2.0 * s.config.controller.stale_pose_s
        s.robot["pose"] = True
        r = await s.goal(0.5, 2.0)
        assert r["ok"], r
        end = await s.until(r["goal_id"], ("failed", "succeeded"), timeout=20)
        assert end.state == "failed" and end.reason == "pose_stale" and "pose is stale" in end.detail, end


async def test_a_goal_reached_on_an_untrusted_pose_is_not_succeeded():
    """The controller drives on a pose up to controller.max_position_std_m uncertain; arriving
    is a claim about where the robot is, so the navigator asks for AMCL's localized std at the
    goal, waits there goal_check_wait_s for it, and fails 'not_localized' when it stays away."""
    async def waiting_at_the_goal(gid):
        async with asyncio.timeout(30):
            while not (s.navigator.goal.goal_id == gid and s.navigator.goal.reached_at is not None):
                await asyncio.sleep(0.02)

    async with nav_stack({"navigator": {"goal_check_wait_s": 8.0}}) as s:  # 2 s of the test's time
        c, a = s.config.controller, s.config.amcl
        s.robot["std"] = 0.5 * (c.max_position_std_m + a.localized_max_std_xy_m)  # driven on, not localized
        r = await s.goal(1.0, 0.5)
        end = await s.until(r["goal_id"], ("failed", "succeeded"), timeout=30)
        assert end.state == "failed" and end.reason == "not_localized", end
        assert "reached the goal" in end.detail and "position std" in end.detail, end
        assert math.hypot(s.robot["x"] - 1.0, s.robot["y"] - 0.5) < s.config.tracker.goal_tolerance_m + 0.05
        assert await s.until_stopped()
        assert s.navigator.health.counters["succeeded"] == 0
        # localized again while it waits at the goal: succeeded
        r2 = await s.goal(0.4, 0.9)
        assert r2["ok"], r2
        await waiting_at_the_goal(r2["goal_id"])
        s.robot["std"] = 0.5 * a.localized_max_std_xy_m
        end2 = await s.until(r2["goal_id"], ("failed", "succeeded"), timeout=30)
        assert end2.state == "succeeded", end2
        # ... and localized elsewhere (the estimate was off): driven on from where it really is
        s.robot["std"] = 0.5 * (c.max_position_std_m + a.localized_max_std_xy_m)
        r3 = await s.goal(0.4, 1.5)
        assert r3["ok"], r3
        await waiting_at_the_goal(r3["goal_id"])
        s.robot["off"] = (0.0, -0.4)  # AMCL settles 0.4 m from where it had the robot
        s.robot["std"] = 0.5 * a.localized_max_std_xy_m
        end3 = await s.until(r3["goal_id"], ("failed", "succeeded"), timeout=30)
        assert end3.state == "succeeded" and "replanning" in s.states(r3["goal_id"]), (end3, s.states(r3["goal_id"]))
        assert math.hypot(s.robot["x"] - 0.4, s.robot["y"] - 1.9) < s.config.tracker.goal_tolerance_m + 0.05


async def test_client_navigate_feedback_and_amrctl_goal(capsys):
    from amrd.cli.amrctl import build_parser, run_command
    from amrd.client import GoalFailed, GoalRefused, RobotClient

    async with nav_stack() as s:
        endpoint = s.config.bus.listen[0]
        async with RobotClient(endpoint, timeout=5.0) as robot:
            seen = []
            done = await robot.navigate(1.0, 0.5, on_feedback=seen.append, timeout=60)
            assert done.state == "succeeded" and done.elapsed_s > 0
            assert seen and all(f.goal_id == done.goal_id for f in seen)
            with pytest.raises(GoalRefused, match="outside the map"):
                await robot.navigate(40.0, 0.0)
            # the feedback iterator of a goal that gets blocked for good ends with it
            task = asyncio.ensure_future(robot.navigate(3.8, 2.8, timeout=60))
            await s.until_robot(lambda rb: rb["y"] > 0.8)
            s.boxes += [LEFT_PASSAGE, RIGHT_PASSAGE]
            states = [fb.state async for fb in robot.feedback()]
            assert states[-1] == "failed" and "blocked" in states
            with pytest.raises(GoalFailed) as ei:
                await task
            assert ei.value.reason == "blocked" and ei.value.state == "failed" and "no way round" in str(ei.value)
        s.boxes.clear()

        def args(*a):
            return build_parser().parse_args(["--connect", endpoint, "--retries", "0", "--timeout", "5", *a])

        capsys.readouterr()
        assert await run_command(args("goal", "1.0", "0.5", "--progress", "0.5")) == 0
        out = capsys.readouterr().out.splitlines()
        assert out[-1].startswith("goal ") and "succeeded after" in out[-1]
        assert any("driving" in line and "m left" in line for line in out[:-1]), out
        assert await run_command(args("goal", "2.1", "1.55")) == 1
        assert "goal refused: goal (2.100, 1.550) is inside an obstacle" in capsys.readouterr().err
        s.boxes += [LEFT_PASSAGE, RIGHT_PASSAGE]
        assert await run_command(args("goal", "3.8", "2.8")) == 1
        err = capsys.readouterr().err
        assert "failed: blocked" in err, err


async def test_pose_lost_while_blocked_fails_the_goal():
    async with nav_stack({"navigator": {"replan_after_s": 30.0, "blocked_timeout_s": 2.0}}) as s:
        gid, _ = await _blocked_on_the_left_path(s)
        s.robot["pose"] = False  # held, path withdrawn: the navigator itself watches the pose
        end = await s.until(gid, ("failed", "succeeded"), timeout=20)
        assert end.state == "failed" and end.reason == "pose_lost" and "no fresh pose" in end.detail, end
        assert await s.until_stopped()


async def _walker(s, speed_mps: float, y0: float, y_end: float) -> list:
    """A person-sized box on the path up the room's left side (x 0.1-0.5), from y0 at
    ``speed_mps`` (clock time, + up the room) until past y_end; the robot's closest approach to it
    (front of the footprint to the box's near side) is kept in the returned list."""
    gaps: list = []

    async def walk():
        t0 = s.clock.now()
        while True:
            y = y0 + speed_mps * (s.clock.now() - t0)
            if (speed_mps > 0 and y > y_end) or (speed_mps < 0 and y < y_end):
                s.boxes.clear()
                return
            s.boxes[:] = [(0.1, y, 0.5, y + 0.4)]
            gaps.append(y - (s.robot["y"] + s.config.robot.footprint.front_m))
            await s.clock.sleep(0.05)

    gaps.append(asyncio.ensure_future(walk()))
    return gaps


async def test_someone_walking_away_ahead_is_followed_and_someone_coming_is_waited_for():
    """Someone walking ahead the way the robot goes, faster than it drives, is in the look-ahead
    without being in its way: after follow_window_s of watching them recede the robot follows
    (Nav2 keeps driving behind them too); someone walking at the robot is waited for."""
    # at the clock's own pace: the walker is followable (watched for follow_window_s, 1.0 m
    # ahead, in the look-ahead) for 1.4 s, which a loaded machine must not make a moment
    async with nav_stack({"navigator": {"replan_after_s": 30.0}}, scale=1.0) as s:  # waited for, not planned round
        nc = s.config.navigator
        r = await s.goal(0.3, 2.9)
        await s.until_robot(lambda rb: rb["y"] > 0.2)
        # a walker slower than the robot drives: it stays in the look-ahead
        gaps = await _walker(s, 0.35, s.robot["y"] + s.config.robot.footprint.front_m + 0.55, 3.6)
        walk = gaps.pop(0)
        end = await s.until(r["goal_id"], ("succeeded", "failed"), timeout=60)
        walk.cancel()
        states = s.states(r["goal_id"])
        assert end.state == "succeeded", (end, states)
        assert s.navigator.health.counters["follows"] >= 1, states
        # the robot drove on while the walker was in the look-ahead, never into the monitor's
        # slow-down zone of them
        assert min(gaps) > s.config.collision_monitor.slowdown_ahead_m, min(gaps)
    async with nav_stack({"navigator": {"replan_after_s": 30.0}}) as s:
        r = await s.goal(0.3, 2.9)
        await s.until_robot(lambda rb: rb["y"] > 0.2)
        gaps = await _walker(s, -0.5, 2.6, -1.0)  # coming down the room at the robot
        walk = gaps.pop(0)
        st = await s.until(r["goal_id"], ("blocked",), timeout=20)
        assert st.reason == "obstacle"
        await asyncio.sleep(1.5 * nc.follow_window_s / s.clock.scale)
        assert s.states(r["goal_id"])[-1] == "blocked" and s.navigator.health.counters["follows"] == 0
        walk.cancel()


async def test_driving_without_progress_fails_the_goal():
    """Something the navigator does not see holds the robot (here: its wheels do nothing)."""
    async with nav_stack({"navigator": {"progress_timeout_s": 2.0}}) as s:
        s.robot["frozen"] = True
        r = await s.goal(3.8, 2.8)
        end = await s.until(r["goal_id"], ("failed", "succeeded"), timeout=20)
        assert end.state == "failed" and end.reason == "no_progress" and "nearer" in end.detail, end
        assert await s.until_stopped()


async def test_held_on_stale_poses_is_not_no_progress_and_ends_pose_stale():
    """A starved machine: the poses come, but each older than controller.stale_pose_s. The
    controller holds the wheels; the time held for the robot's safety is not driving without
    progress (progress_timeout_s), so the goal ends with the hold's reason after
    safety_hold_timeout_s held in all, and the wheels stay stopped."""
    progress_s, hold_s = 2.0, 6.0
    async with nav_stack({"navigator": {"progress_timeout_s": progress_s, "safety_hold_timeout_s": hold_s},
                          "controller": {"abort_after_untrusted_s": 60.0}}, scale=WAIT_SCALE) as s:
        gid = await _on_its_way(s)
        s.robot["lag"] = 2.0 * s.config.controller.stale_pose_s
        t0 = s.clock.now()
        end = await s.until(gid, ("failed", "succeeded"), timeout=60)
        held = s.clock.now() - t0
        assert end.state == "failed" and end.reason == "pose_stale", (end, s.navigator.goal.safety_held_s)
        assert "held for the robot's safety" in end.detail and "pose is stale" in end.detail, end
        assert hold_s - 0.5 <= held <= hold_s + 4.0, (held, s.navigator.goal.safety_held_s, s.navigator.goal.unheld_s)
        assert await s.until_stopped()


async def test_a_flickering_safety_hold_is_logged_once_then_summarised_with_every_change_counted():
    """Poses late by turns (a machine starved now and then): the hold changes every few ticks.
    Its first change is logged at once, then at most one line a safety_hold_log_period_s (a
    change, or a summary of the changes counted meanwhile); health counts every change, and the
    lines account for each of them."""
    period_s = 2.0
    with structlog.testing.capture_logs() as logs:
        async with nav_stack({"navigator": {"progress_timeout_s": 60.0, "safety_hold_timeout_s": 120.0,
                                            "safety_hold_log_period_s": period_s},
                              "controller": {"abort_after_untrusted_s": 60.0}}, scale=WAIT_SCALE) as s:
            gid = await _on_its_way(s)
            late = 2.0 * s.config.controller.stale_pose_s
            health = s.navigator.health.counters
            t0 = s.clock.now()
            while health["safety_hold_changes"] < 12:  # sim time: as many changes on a loaded machine
                s.robot["lag"] = late if not s.robot.get("lag") else 0.0
                changes = health["safety_hold_changes"]
                await wait_until(lambda c=changes: health["safety_hold_changes"] > c or s.navigator.goal.final, 30,
                                 lambda: f"the hold to change: {_story(s, gid)}, {health}")
                assert not s.navigator.goal.final, _story(s, gid)
                await s.clock.sleep(0.25)
            flickered_s = s.clock.now() - t0
            s.robot["lag"] = 0.0
            await s.client.query("goal", {"op": "cancel"}, timeout=10)
            await s.until(gid, ("cancelled", "failed", "succeeded"), timeout=30)
            total, unlogged = health["safety_hold_changes"], health["safety_hold_changes_unlogged"]
    lines = [e for e in logs if e["event"] in ("safety_hold", "safety_hold_summary") and e.get("goal_id") == gid]
    changes_lines = [e for e in lines if e["event"] == "safety_hold"]
    accounted = (len(changes_lines) + sum(e.get("changes_unlogged", 0) for e in changes_lines)
                 + sum(e["changes"] for e in lines if e["event"] == "safety_hold_summary"))
    print(f"{total} changes of hold in {flickered_s:.1f} s of sim time: {len(lines)} log lines")
    assert accounted + unlogged == total >= 12, (accounted, unlogged, total, lines)
    # the first change at once, then one line a period, the goal's end summarising what was left
    assert changes_lines and changes_lines[0]["was"] == "none", lines
    assert len(lines) <= 2 + flickered_s / period_s, (len(lines), flickered_s, lines)


async def test_stale_poses_that_come_fresh_again_drive_on_to_the_goal():
    """Poses late for longer than progress_timeout_s, then fresh again: the robot was held, not
    without progress; it drives on and arrives."""
    progress_s = 3.0
    async with nav_stack({"navigator": {"progress_timeout_s": progress_s}, "controller": {"abort_after_untrusted_s": 60.0}},
                         scale=WAIT_SCALE) as s:
        gid = await _on_its_way(s)
        s.robot["lag"] = 2.0 * s.config.controller.stale_pose_s

        def held_long() -> bool:
            g = s.navigator.goal
            return g.final or sum(g.safety_held_s.values()) >= progress_s + 1.0
        await wait_until(held_long, 60, lambda: f"the navigator to count {progress_s + 1:g} s held: {_story(s, gid)}")
        assert s.states(gid)[-1] == "driving", _story(s, gid)
        s.robot["lag"] = 0.0
        end = await s.until(gid, ("failed", "succeeded"), timeout=90)
        assert end.state == "succeeded", _story(s, gid)


async def test_a_blind_collision_monitor_is_not_no_progress_and_ends_monitor_blind():
    """The collision monitor blind (its scans stale) stops the goal's commands: held for the
    robot's safety, the goal ends 'monitor_blind', not 'no_progress'."""
    progress_s, hold_s = 3.0, 6.0
    async with nav_stack({"navigator": {"progress_timeout_s": progress_s, "safety_hold_timeout_s": hold_s}},
                         scale=WAIT_SCALE) as s:
        gid = await _on_its_way(s)

        async def blind():
            while True:
                s.robot["frozen"] = True
                s.client.publish("collision_monitor/state", CollisionState(
                    stamp=s.clock.now(), state="stopped", zone="blind", reason="blind: scan is 0.45 s old (limit 0.3 s)",
                    source="nav", goal_id=gid))
                await s.clock.sleep(0.2)

        task = asyncio.ensure_future(blind())
        try:
            t0 = s.clock.now()
            end = await s.until(gid, ("failed", "succeeded"), timeout=60)
        finally:
            task.cancel()
        assert end.state == "failed" and end.reason == "monitor_blind" and "scan is 0.45 s old" in end.detail, end
        assert s.clock.now() - t0 >= hold_s - 0.5, end


async def test_a_goal_reached_while_the_poses_go_stale_ends_pose_stale():
    """Reached on a pose the goal check does not trust yet, then the poses stop coming fresh (a
    starved machine): the goal is not judged on a stale pose; after goal_check_wait_s it ends
    'pose_stale', not 'not_localized' and not 'succeeded'."""
    async with nav_stack({"navigator": {"goal_check_wait_s": 4.0}}, scale=WAIT_SCALE) as s:
        c, a = s.config.controller, s.config.amcl
        s.robot["std"] = 0.5 * (c.max_position_std_m + a.localized_max_std_xy_m)  # driven on, not localized
        r = await s.goal(1.0, 0.5)
        gid = r["goal_id"]
        async with asyncio.timeout(30):
            while not (s.navigator.goal.goal_id == gid and s.navigator.goal.reached_at is not None):
                await asyncio.sleep(0.02)
        s.robot["lag"] = 2.0 * c.stale_pose_s  # every pose late ...
        s.robot["std"] = 0.5 * a.localized_max_std_xy_m  # ... though localized
        end = await s.until(gid, ("failed", "succeeded"), timeout=30)
        assert end.state == "failed" and end.reason == "pose_stale" and "pose is stale" in end.detail, end
        assert await s.until_stopped()


@contextlib.asynccontextmanager
async def _monitor(s, gid):
    """The collision monitor's state as the monitor publishes it (5 Hz), for goal ``gid``: while
    the yielded ``stop["on"]``, the robot does not move and the state says the stop zone holds
    the goal's commands."""
    stop = {"on": False, "goal_id": gid}
    task = asyncio.ensure_future(_hold(s, stop))
    try:
        yield stop
    finally:
        task.cancel()


async def _hold(s, stop, holds=None):
    """The stand-in collision monitor (5 Hz): while ``stop["on"]`` it stops the commands that
    ``holds(command)`` says run into something (every command when ``holds`` is None) and the
    robot does not move on them (judged at each physics step, as the real monitor judges each
    command); the others pass, as the real monitor passes a turn in place that sweeps clear of a
    wall only the forward arcs meet."""
    s.robot["held"] = lambda cmd: stop["on"] and (holds is None or holds(cmd))
    while True:
        w = s.wheels.latest()
        held = stop["on"] and (holds is None or w is None or holds(w))
        s.client.publish("collision_monitor/state", CollisionState(
            stamp=s.clock.now(), state="stopped" if held else "clear", zone="stop" if held else "none",
            closest_distance_m=0.1, reason="5 scan points in the stop zone" if held else "",
            source="nav", goal_id=stop.get("goal_id", 0) if w is None or w.enabled else 0))
        await s.clock.sleep(0.2)


async def test_a_long_monitor_stop_is_blocked_then_replanned_then_failed_blocked():
    async with nav_stack({"navigator": {"held_stop_blocked_s": 1.0, "replan_after_s": 0.5, "blocked_timeout_s": 4.0}}) as s:
        r = await s.goal(3.8, 2.8)
        gid = r["goal_id"]
        async with _monitor(s, gid) as stop:
            await s.until_robot(lambda rb: rb["y"] > 0.3)
            stop["on"] = True  # the monitor stops every command: a wall in the way the layer does not hold
            held = await s.until(gid, ("blocked",), timeout=20)
            assert held.reason == "held" and "stop zone" in held.detail
            assert held.elapsed_s > 0 and s.navigator.health.counters["held_events"] == 1
            end = await s.until(gid, ("succeeded", "failed"), timeout=30)
            assert end.state == "failed" and end.reason == "blocked" and "collision monitor" in end.detail, end
            states = s.states(gid)
            # each hold: blocked, a replan from where the robot is, driving the new path, held again
            assert states[:4] == ["accepted", "planning", "driving", "blocked"]
            assert states.count("replanning") >= 2 and states[4:6] == ["replanning", "driving"], states
            assert await s.until_stopped()


async def test_a_monitor_stop_that_ends_drives_on_to_the_goal():
    async with nav_stack({"navigator": {"held_stop_blocked_s": 1.0, "replan_after_s": 0.5, "blocked_timeout_s": 30.0}}) as s:
        r = await s.goal(3.8, 2.8)
        gid = r["goal_id"]
        async with _monitor(s, gid) as stop:
            await s.until_robot(lambda rb: rb["y"] > 0.3)
            # a stop shorter than held_stop_blocked_s (someone stepping through the stop zone) is waited out
            stop["on"] = True
            await s.clock.sleep(0.5)
            stop["on"] = False
            await s.clock.sleep(1.0)
            assert s.states(gid) == ["accepted", "planning", "driving"]
            stop["on"] = True
            await s.until(gid, ("blocked",), timeout=20)
            stop["on"] = False
            end = await s.until(gid, ("succeeded", "failed"), timeout=90)
            assert end.state == "succeeded" and end.replans >= 1, (end, s.states(gid))
            assert s.states(gid).count("blocked") == 1


async def test_a_way_that_opens_and_closes_again_still_fails_blocked():
    """The edge of an obstacle seen now and then (or someone pacing in the way): each short
    opening must not restart the wait, or the robot creeps on and never fails."""
    async with nav_stack() as s:
        gid = await _on_its_way(s)

        async def flicker():
            while True:
                s.boxes[:] = [LEFT_PASSAGE, RIGHT_PASSAGE]
                await s.clock.sleep(1.5)   # longer than replan_after_s: a replan finds no way
                s.boxes.clear()
                # open until the robot drives on (resume_after_clear_s 0.3 s, plus the scans and
                # the layer's clearing on a loaded machine), then closed again at once
                drove = s.states(gid).count("driving")
                for _ in range(100):
                    if s.states(gid).count("driving") > drove:
                        break
                    await s.clock.sleep(0.05)

        task = asyncio.ensure_future(flicker())
        try:
            end = await s.until(gid, ("succeeded", "failed"), timeout=60)
        finally:
            task.cancel()
        assert end.state == "failed" and end.reason == "blocked", (end, s.states(gid))
        states = s.states(gid)
        assert states.count("driving") >= 2  # the way did open between
        assert s.robot["y"] < LEFT_PASSAGE[1] - 0.3  # never into the closed passage


async def test_a_stale_obstacle_layer_is_not_a_clear_way():
    async with nav_stack({"navigator": {"replan_after_s": 30.0, "blocked_timeout_s": 3.0}}) as s:
        gid, _ = await _blocked_on_the_left_path(s)
        s.boxes.clear()
        s.boxes.append("silent")  # the layer stops coming (layer() is never called with it)
        end = await s.until(gid, ("succeeded", "failed"), timeout=20)
        assert end.state == "failed" and end.reason == "blocked" and "no fresh obstacle layer" in end.detail, end
        assert "driving" not in s.states(gid)[3:]


#: a row of people across the left passage (wall to central obstacle), at two places along it:
#: 0.2 m apart, more than navigator.blocker_moved_m (0.15 m), so one is not the other
BAND_NEAR = (-0.6, 1.0, 1.5, 1.3)
BAND_FAR = (-0.6, 1.5, 1.5, 1.8)
#: the waits in these tests are sim seconds at half the usual time scale, each switch of what
#: blocks the path a third of blocked_timeout_s (or less) from the timeout: the navigator sees the
#: new layer within a few of its 0.1 s cycles, far inside that on a loaded machine
WAIT_SCALE = 2.0


def _shifted(box, dy):
    return (box[0], box[1] + dy, box[2], box[3] + dy)


def _story(s, gid):
    return [(x.state, x.reason, x.detail) for x in s.statuses if x.goal_id == gid]


async def test_the_blocked_wait_restarts_when_another_obstacle_blocks_the_path():
    """People crossing one after another: each time the path is blocked by something at another
    place than what blocked it when the wait began (here a row of people, then another row 0.2 m
    on), so the robot waits for each and arrives, though it waited longer than blocked_timeout_s
    in all."""
    timeout_s = 6.0
    async with nav_stack({"navigator": {"blocked_timeout_s": timeout_s}}, scale=WAIT_SCALE) as s:
        gid = await _on_its_way(s)
        s.boxes[:] = [RIGHT_PASSAGE, BAND_NEAR]
        first = await s.until(gid, ("blocked",), timeout=20, pred=lambda st: st.reason == "no_path")
        for band in (BAND_FAR, BAND_NEAR, BAND_FAR):  # one walks on, the next is in the way
            await s.clock.sleep(timeout_s / 3)
            assert s.states(gid)[-1] != "failed", _story(s, gid)
            s.boxes[:] = [RIGHT_PASSAGE, band]
        await s.clock.sleep(timeout_s / 3)
        s.boxes[:] = [RIGHT_PASSAGE]  # the last one walks on
        end = await s.until(gid, ("succeeded", "failed"), timeout=90)
        g = s.navigator.goal
        assert end.state == "succeeded", (_story(s, gid), g.no_way.restarts)
        assert end.elapsed_s - first.elapsed_s > 4 * timeout_s / 3
        assert g.no_way.restarts >= 2, g.no_way.restarts
        path = np.asarray(s.robot["path"])
        band = path[(path[:, 1] > 1.3) & (path[:, 1] < 1.6)]
        assert len(band) and band[:, 0].max() < 1.5  # up the left side, once it opened


async def test_an_obstacle_that_stays_with_its_marks_jittering_fails_blocked_at_the_timeout():
    """A row that stays, its marks one layer cell (0.05 m) off from layer to layer (the pose's
    jitter, an edge marked by one scan and not the next): the same obstacle, so the wait runs on
    and the goal fails at the timeout, the robot stopped short of it."""
    timeout_s = 3.0
    async with nav_stack({"navigator": {"blocked_timeout_s": timeout_s}}, scale=WAIT_SCALE) as s:
        gid = await _on_its_way(s)
        s.boxes[:] = [RIGHT_PASSAGE, BAND_NEAR]

        async def jitter():
            k = 0
            while True:
                await s.clock.sleep(0.4)
                k += 1
                s.boxes[:] = [RIGHT_PASSAGE, _shifted(BAND_NEAR, 0.05 * (k % 2))]

        task = asyncio.ensure_future(jitter())
        try:
            first = await s.until(gid, ("blocked",), timeout=20, pred=lambda st: st.reason == "no_path")
            end = await s.until(gid, ("succeeded", "failed"), timeout=60)
        finally:
            task.cancel()
        assert end.state == "failed" and end.reason == "blocked" and "no way round" in end.detail, end
        waited = end.elapsed_s - first.elapsed_s
        assert timeout_s - 0.2 <= waited <= timeout_s + 3.0, (waited, s.navigator.goal.no_way.restarts)
        assert s.navigator.goal.no_way.restarts == 0
        assert await s.until_stopped() and s.robot["y"] < BAND_NEAR[1] - 0.3


async def test_a_goal_someone_stands_on_is_waited_for():
    """Someone beside the goal (inside its inflation: the planner refuses it with the layer): the
    goal is taken and waits. One who stays: failed blocked at the timeout, not at once; one who
    steps aside for the next one, who then walks off: the wait restarts, the goal is reached."""
    timeout_s = 6.0
    goal = (0.3, 1.2)
    left_of_goal, right_of_goal = (0.05, 1.05, 0.2, 1.35), (0.4, 1.05, 0.55, 1.35)
    async with nav_stack({"navigator": {"blocked_timeout_s": timeout_s}}, scale=WAIT_SCALE) as s:
        s.boxes[:] = [left_of_goal]
        await s.clock.sleep(0.5)
        r = await s.goal(*goal)
        assert r["ok"] and r["state"] == "blocked", r
        gid = r["goal_id"]
        end = await s.until(gid, ("succeeded", "failed"), timeout=30)
        assert end.state == "failed" and end.reason == "blocked" and "inflation" in end.detail, end
        assert end.elapsed_s >= timeout_s - 0.2, end
        assert "driving" not in s.states(gid)
        r = await s.goal(*goal)
        assert r["ok"] and r["state"] == "blocked", r
        gid = r["goal_id"]
        g = s.navigator.goal
        assert g.goal_id == gid and g.no_way.running  # taken blocked: its no-way wait runs from acceptance

        def story() -> str:
            return f"no-way wait {g.no_way.elapsed(s.clock.now()):.2f} s, restarts {g.no_way.restarts}: {_story(s, gid)}"
        # the waits go by the navigator's own no-way clock, not by when the test saw a status (a
        # loaded machine hands statuses on late): the other person steps in a third of the way
        # into the wait, and the first wait's timeout passes after the navigator saw them
        await wait_until(lambda: g.no_way.elapsed(s.clock.now()) >= timeout_s / 3 or g.final, 30, story)
        began = s.clock.now() - g.no_way.elapsed(s.clock.now())
        s.boxes[:] = [right_of_goal]  # the other side of the goal: another person
        await wait_until(lambda: g.no_way.restarts >= 1 or g.final, 30, story)
        assert not g.final, story()
        await wait_until(lambda: s.clock.now() - began > timeout_s + 0.3 or g.final, 30, story)
        assert s.states(gid)[-1] != "failed", story()
        s.boxes.clear()
        end = await s.until(gid, ("succeeded", "failed"), timeout=30)
        assert end.state == "succeeded", _story(s, gid)
        assert end.elapsed_s > timeout_s and s.navigator.goal.no_way.restarts >= 1


async def test_obstacles_that_never_stop_coming_fail_blocked_after_the_longest_wait():
    """Each one is another obstacle (the waits restart), but a crowd that never thins must not
    hold a goal for ever: blocked at one place for blocked_max_wait_s in all -> failed blocked."""
    async with nav_stack({"navigator": {"blocked_timeout_s": 3.0, "blocked_max_wait_s": 6.0}}, scale=WAIT_SCALE) as s:
        gid = await _on_its_way(s)

        async def crowd():
            k = 0
            while True:
                s.boxes[:] = [RIGHT_PASSAGE, (BAND_NEAR, BAND_FAR)[k % 2]]
                k += 1
                await s.clock.sleep(1.0)

        task = asyncio.ensure_future(crowd())
        try:
            first = await s.until(gid, ("blocked",), timeout=20)
            end = await s.until(gid, ("succeeded", "failed"), timeout=60)
        finally:
            task.cancel()
        assert end.state == "failed" and end.reason == "blocked" and "in all" in end.detail, _story(s, gid)
        assert 6.0 - 0.2 <= end.elapsed_s - first.elapsed_s <= 6.0 + 3.0, (end, first)
        assert s.navigator.goal.no_way.restarts >= 1  # each one another obstacle
        assert await s.until_stopped() and s.robot["y"] < BAND_NEAR[1] - 0.3
