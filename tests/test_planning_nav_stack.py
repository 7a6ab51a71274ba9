"""The navigation stack of chapter 5 together over zenoh: map_server -> planner (goal query) ->
path -> controller -> cmd/wheels -> a simulated unicycle (inverted duty-cycle model) -> pose ->
controller ... until nav/status says reached; then a second goal from where the robot stopped."""

import asyncio
import contextlib
import math

from amrd.clock import Clock
from amrd.messages.types import NavStatus, Pose, WheelCommand
from amrd.services.controller import ControllerService
from amrd.services.map_server import MapServerService
from amrd.services.planner import PlannerService

from test_control_service import step_robot
from test_mapserver_service import buses, running


async def test_goal_query_to_arrival_through_the_whole_stack():
    clock = Clock(scale=8.0)
    async with buses({"planner": {"path_republish_s": 0.5}, "tracker": {"mode": "lookahead"}}) as (config, bus, client):
        wheels = client.subscribe("cmd/wheels", WheelCommand, maxsize=1)
        status = client.subscribe("nav/status", NavStatus, maxsize=64)
        robot = {"x": 0.0, "y": 0.0, "t": 0.0}

        async def simulate():
            dt = 0.02
            while True:
                step_robot(robot, wheels.latest(), config.robot, dt)
                client.publish("pose", Pose(stamp=clock.now(), frame_id="map", x=robot["x"], y=robot["y"], theta=robot["t"]))
                await clock.sleep(dt)

        async def until_end(goal_id, timeout):
            while True:
                st = await status.get(timeout=timeout)
                if st.goal_id == goal_id and st.state in ("reached", "failed", "aborted"):
                    return st

        sim = asyncio.ensure_future(simulate())
        try:
            async with running(MapServerService, config, bus, clock), running(PlannerService, config, bus, clock), \
                    running(ControllerService, config, bus, clock):
                for _ in range(100):
                    st = await client.query("goal", {"op": "status"}, timeout=5)
                    if st["has_map"] and st["has_pose"]:
                        break
                    await asyncio.sleep(0.05)
                reply = await client.query("goal", {"op": "set", "x": 3.8, "y": 2.8}, timeout=10)
                assert reply["ok"], reply
                end = await until_end(reply["goal_id"], 40)
                assert end.state == "reached", end
                assert math.hypot(robot["x"] - 3.8, robot["y"] - 2.8) < config.tracker.goal_tolerance_m + 0.05
                # the planner learns that the goal is done
                for _ in range(100):
                    st = await client.query("goal", {"op": "status"}, timeout=5)
                    if st["state"] == "idle":
                        break
                    await asyncio.sleep(0.05)
                assert st["state"] == "idle"
                # a second goal plans from where the robot is now, not from the start
                reply2 = await client.query("goal", {"op": "set", "x": 0.5, "y": 3.0}, timeout=10)
                assert reply2["ok"] and reply2["goal_id"] == reply["goal_id"] + 1
                # (the line from the goal reached to (0.5, 3.0) passes above the obstacle: nearly straight)
                straight = math.hypot(robot["x"] - 0.5, robot["y"] - 3.0)
                assert straight - 0.05 <= reply2["path_length_m"] <= 1.05 * straight + 0.05
                r2 = await client.query("goal", {"op": "cancel"}, timeout=5)
                assert r2["cancelled"]
                end = await until_end(reply2["goal_id"], 10)
                assert end.state == "aborted"
        finally:
            sim.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await sim
            wheels.close()
            status.close()
