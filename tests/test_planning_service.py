"""planner service over a real zenoh loopback session (with the map_server): goals accepted from
the current pose, every refusal reason, cancel, status, replanning on a new map."""

import asyncio
import math
import os

import numpy as np
import pytest

from amrd.clock import Clock
from amrd.maps import OccupancyGrid, save_map
from amrd.messages.types import Path, Pose
from amrd.services.map_server import MapServerService
from amrd.services.planner import PlannerService

from test_mapserver_service import buses, running

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def pose(clock, x, y, th=0.0, age=0.0):
    return Pose(stamp=clock.now() - age, frame_id="map", x=x, y=y, theta=th)


async def wait_ready(client, what, pred, timeout=10.0):
    deadline = asyncio.get_running_loop().time() + timeout
    while True:
        reply = await client.query("goal", {"op": "status"}, timeout=5)
        if pred(reply):
            return reply
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError(f"timed out waiting for {what}: {reply}")
        await asyncio.sleep(0.05)


async def next_path(sub, goal_id, timeout=5.0):
    while True:
        p = await sub.get(timeout=timeout)
        if p.goal_id == goal_id:
            return p


async def test_goals_refusals_cancel_and_status():
    clock = Clock()
    async with buses({"planner": {"path_republish_s": 0.2}}) as (config, bus, client):
        async with running(MapServerService, config, bus, clock), running(PlannerService, config, bus, clock) as planner:
            await wait_ready(client, "the map", lambda r: r["has_map"])
            path_sub = client.subscribe("path", Path, maxsize=16)
            # no pose yet
            r = await client.query("goal", {"op": "set", "x": 3.8, "y": 2.8}, timeout=5)
            assert r == {"ok": False, "reason": "no_pose", "error": r["error"]} and "no pose" in r["error"]
            # a stale pose
            client.publish("pose", pose(clock, 0.0, 0.0, age=10.0))
            await wait_ready(client, "the pose", lambda r: r["has_pose"])
            r = await client.query("goal", {"op": "set", "x": 3.8, "y": 2.8}, timeout=5)
            assert r["reason"] == "stale_pose" and "old" in r["error"]
            client.publish("pose", pose(clock, 0.0, 0.0))
            await asyncio.sleep(0.2)
            # accepted: path from the current pose around the obstacle
            r = await client.query("goal", {"op": "set", "x": 3.8, "y": 2.8, "theta": 0.5}, timeout=10)
            assert r["ok"] and r["goal_id"] == 1, r
            assert r["path_length_m"] > math.hypot(3.8, 2.8) and r["planning_time_s"] < 2.0
            p = await next_path(path_sub, 1)
            assert p.frame_id == "map" and p.goal_theta == 0.5
            assert tuple(p.points[0]) == (0.0, 0.0) and tuple(p.points[-1]) == pytest.approx((3.8, 2.8))
            assert np.hypot(*np.diff(p.points, axis=0).T).max() <= config.planner.path_spacing_m + 1e-9
            # refusals, each with its reason; the active goal stays as it was
            cases = [
                ({"op": "set", "x": 40.0, "y": 2.0}, "outside_map", "outside the map"),
                ({"op": "set", "x": 2.1, "y": 1.55}, "goal_blocked", "inside an obstacle"),
                ({"op": "set", "x": 1.35, "y": 1.55}, "goal_blocked", "inflation"),
                ({"op": "set", "x": -1.0, "y": 3.5}, "goal_blocked", "unknown space"),
                ({"op": "set", "x": float("nan"), "y": 1.0}, "not_a_number", "finite"),
                ({"op": "set", "x": 1.0, "y": 1.0, "theta": float("inf")}, "not_a_number", "theta"),
                ({"op": "set", "x": "one", "y": 1.0}, "bad_request", "numbers x and y"),
                ({"op": "set", "x": True, "y": 1.0}, "bad_request", "numbers x and y"),
                ({"op": "set", "y": 1.0}, "bad_request", "numbers x and y"),
                ({"op": "fly"}, "bad_request", "op must be"),
                ({}, "bad_request", "op must be"),
            ]
            for req, reason, words in cases:
                r = await client.query("goal", req, timeout=5)
                assert r["ok"] is False and r["reason"] == reason and words in r["error"], (req, r)
            st = await client.query("goal", {"op": "status"}, timeout=5)
            assert st["state"] == "active" and st["goal_id"] == 1 and st["goal"] == [3.8, 2.8, 0.5]
            assert planner.health.counters["refused"] == 2 + len(cases) - 2  # no_pose, stale_pose; bad ops are not goals
            # the active path is republished for late joiners (same stamp)
            again = await next_path(path_sub, 1)
            assert again.stamp == p.stamp
            # a new goal plans from where the robot is NOW
            client.publish("pose", pose(clock, 1.0, -0.5, 1.0))
            await asyncio.sleep(0.2)
            r = await client.query("goal", {"op": "set", "x": 0.5, "y": 3.0}, timeout=10)
            assert r["ok"] and r["goal_id"] == 2
            p2 = await next_path(path_sub, 2)
            assert tuple(p2.points[0]) == (1.0, -0.5)
            # cancel: an empty path for goal 2, then idle
            r = await client.query("goal", {"op": "cancel"}, timeout=5)
            assert r == {"ok": True, "cancelled": True, "goal_id": 2}
            empty = await next_path(path_sub, 2)
            while len(empty.points):
                empty = await next_path(path_sub, 2)
            st = await client.query("goal", {"op": "status"}, timeout=5)
            assert st["state"] == "idle" and st["goal_id"] is None
            r = await client.query("goal", {"op": "cancel"}, timeout=5)
            assert r["ok"] and r["cancelled"] is False
            path_sub.close()


async def test_no_path_refusal_and_replan_on_a_new_map(tmp_path):
    data = np.zeros((60, 80), dtype=np.int8)
    data[20:40, 50] = data[20:40, 70] = 100  # a closed box x [5.0, 7.0], y [2.0, 4.0]
    data[20, 50:71] = data[39, 50:71] = 100
    boxed = save_map(OccupancyGrid(data, 0.1, (0.0, 0.0, 0.0)), tmp_path / "boxed")
    opened = data.copy()
    opened[24:36, 50] = 0  # a 1.2 m door in the left wall (wider than twice the inflation radius)
    door = save_map(OccupancyGrid(opened, 0.1, (0.0, 0.0, 0.0)), tmp_path / "door")
    clock = Clock()
    async with buses({"map_server": {"map_file": boxed}, "slam": {"map_dir": str(tmp_path)}}) as (config, bus, client):
        async with running(MapServerService, config, bus, clock), running(PlannerService, config, bus, clock) as planner:
            await wait_ready(client, "the map", lambda r: r["has_map"])
            client.publish("pose", pose(clock, 1.0, 3.0))
            await wait_ready(client, "the pose", lambda r: r["has_pose"])
            r = await client.query("goal", {"op": "set", "x": 6.0, "y": 3.0}, timeout=10)
            assert r["ok"] is False and r["reason"] == "no_path" and "no collision-free path" in r["error"]
            # the door opens: the map server loads the new map, the planner rebuilds; the goal is reachable
            path_sub = client.subscribe("path", Path, maxsize=16)
            r = await client.query("map/load", {"name": "door"}, timeout=10)
            assert r["ok"]
            await wait_ready(client, "the new map", lambda r: r["map"] == "door")
            client.publish("pose", pose(clock, 1.0, 3.0))
            await asyncio.sleep(0.1)
            r = await client.query("goal", {"op": "set", "x": 6.0, "y": 3.0}, timeout=10)
            assert r["ok"], r
            # back to the closed box while the goal is active: replanning fails, the path is dropped
            await next_path(path_sub, r["goal_id"])
            r2 = await client.query("map/load", {"name": "boxed"}, timeout=10)
            assert r2["ok"]
            empty = await next_path(path_sub, r["goal_id"])
            while len(empty.points):
                empty = await next_path(path_sub, r["goal_id"])
            st = await wait_ready(client, "idle after the failed replan", lambda s: s["state"] == "idle")
            assert st["map"] == "boxed"
            assert planner.health.counters["map_builds"] >= 3
            path_sub.close()


async def test_goal_in_the_inflation_snapped_when_configured():
    clock = Clock()
    async with buses({"planner": {"goal_snap_radius_m": 0.5}}) as (config, bus, client):
        async with running(MapServerService, config, bus, clock), running(PlannerService, config, bus, clock):
            await wait_ready(client, "the map", lambda r: r["has_map"])
            client.publish("pose", pose(clock, 0.0, 0.0))
            await wait_ready(client, "the pose", lambda r: r["has_pose"])
            r = await client.query("goal", {"op": "set", "x": 1.35, "y": 1.55}, timeout=10)
            assert r["ok"] and r["goal_snapped"] is True, r
            gx, gy = r["goal"]
            assert math.hypot(gx - 1.35, gy - 1.55) <= 0.5
            assert gx <= 1.5 - config.robot.footprint.effective_radius_m + 0.05  # out of the obstacle's inflation
            # inside the obstacle itself, farther than 0.5 m from any free cell: still refused
            r = await client.query("goal", {"op": "set", "x": 2.1, "y": 1.55}, timeout=10)
            assert r["ok"] is False and r["reason"] == "goal_blocked" and "no free cell within 0.50 m" in r["error"]
