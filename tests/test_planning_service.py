"""planner service (the ``plan`` server) over a real zenoh loopback session with the map_server:
paths on the static map, every refusal reason, request validation, the obstacle layer (its
unmapped obstacles only), a new map."""

import asyncio
import math
import os

import numpy as np
import pytest

from amrd.clock import Clock
from amrd.maps import OccupancyGrid, save_map
from amrd.maps.convert import grid_to_msg
from amrd.services.map_server import MapServerService
from amrd.services.planner import PlannerService

from conftest import wait_until
from test_mapserver_service import buses, running

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


async def wait_planner(client, timeout=20.0):
    """Until the planner has a map (a plan query stops answering no_map / map_loading)."""
    deadline = asyncio.get_running_loop().time() + timeout
    while True:
        r = await client.query("plan", {"start": [0.0, 0.0], "goal": [0.5, 0.0]}, timeout=10)
        if r.get("reason") not in ("no_map", "map_loading"):
            return r
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError(f"the planner got no map: {r}")
        await asyncio.sleep(0.05)


def layer_with_box(clock, x0, y0, x1, y1, res=0.05):
    """An obstacle layer (map frame, 4 x 4 m about the room's centre, unknown except the box)."""
    data = np.full((80, 80), -1, dtype=np.int8)
    grid = OccupancyGrid(data, res, (0.0, 0.0, 0.0))
    xs, ys = grid.cell_to_world(np.arange(80)[:, None] * np.ones((1, 80)), np.ones((80, 1)) * np.arange(80)[None, :])
    data[:] = np.where((xs >= x0) & (xs <= x1) & (ys >= y0) & (ys <= y1), 100, 0)
    return grid_to_msg(OccupancyGrid(data, res, (0.0, 0.0, 0.0)), clock.now(), "obstacles")


async def test_plans_refusals_and_request_validation():
    clock = Clock()
    async with buses() as (config, bus, client):
        async with running(MapServerService, config, bus, clock), running(PlannerService, config, bus, clock) as planner:
            await wait_planner(client)
            r = await client.query("plan", {"start": [0.0, 0.0], "goal": [3.8, 2.8]}, timeout=10)
            assert r["ok"] and r["used_obstacles"] is False, r
            pts = np.asarray(r["points"])
            assert tuple(pts[0]) == (0.0, 0.0) and tuple(pts[-1]) == pytest.approx((3.8, 2.8))
            assert np.hypot(*np.diff(pts, axis=0).T).max() <= config.planner.path_spacing_m + 1e-9
            assert r["path_length_m"] > math.hypot(3.8, 2.8) and r["map"] == "seed_room" and r["map_key"]
            cases = [
                ({"start": [0.0, 0.0], "goal": [40.0, 2.0]}, "outside_map", "outside the map"),
                ({"start": [0.0, 0.0], "goal": [2.1, 1.55]}, "goal_blocked", "inside an obstacle"),
                ({"start": [0.0, 0.0], "goal": [1.35, 1.55]}, "goal_blocked", "inflation"),
                ({"start": [0.0, 0.0], "goal": [-1.0, 3.5]}, "goal_blocked", "unknown space"),
                ({"start": [40.0, 0.0], "goal": [1.0, 1.0]}, "start_outside_map", "outside the map"),
                ({"start": [0.0, 0.0], "goal": [float("nan"), 1.0]}, "not_a_number", "finite"),
                ({"start": [0.0, 0.0], "goal": ["one", 1.0]}, "bad_request", "goal.0"),
                ({"start": [0.0, 0.0], "goal": [True, 1.0]}, "bad_request", "goal.0"),
                ({"start": [0.0, 0.0], "goal": [1.0]}, "bad_request", "goal"),
                ({"goal": [1.0, 1.0]}, "bad_request", "start"),
                ({"start": [0.0, 0.0], "goal": [1.0, 1.0], "use_obstacles": "yes"}, "bad_request", "use_obstacles"),
                ({"start": [0.0, 0.0], "goal": [1.0, 1.0], "colour": 1}, "bad_request", "colour"),
            ]
            refused0 = planner.health.counters["refused"]
            (plan_q,) = [q for q in bus.queryables() if q.topic == "plan"]
            for req, reason, words in cases:
                r = await client.query("plan", req, timeout=5)
                assert r["ok"] is False and r["reason"] == reason and words in r["error"], (req, r)
            # the last 7 are malformed: the bus answers them (PlanRequest) before the planner runs
            assert planner.health.counters["refused"] == refused0 + len(cases) - 7
            assert plan_q.bad_requests == 7


async def test_a_map_being_taken_in_is_refused_as_map_loading_not_no_map(monkeypatch):
    # a 2048^2 floor takes the planner seconds to take in: "not yet", with what is loading
    import threading

    import amrd.services.planner as planner_mod

    release = threading.Event()
    real = planner_mod.make_planner

    def slow_make_planner(*args, **kwargs):
        assert release.wait(30.0), "the test never let the map build finish"
        return real(*args, **kwargs)

    monkeypatch.setattr(planner_mod, "make_planner", slow_make_planner)
    clock = Clock()
    async with buses() as (config, bus, client):
        async with running(MapServerService, config, bus, clock), running(PlannerService, config, bus, clock) as planner:
            req = {"start": [0.0, 0.0], "goal": [3.8, 2.8]}
            try:
                asks = 0
                try:
                    # the map server's first publication (or the planner's query) is what ends
                    # the wait: generous for a loaded machine, and the count says how it went
                    async with asyncio.timeout(60.0):
                        while (r := await client.query("plan", req, timeout=10))["reason"] == "no_map":
                            asks += 1
                            await asyncio.sleep(0.05)
                except TimeoutError:
                    raise AssertionError(f"no map reached the planner in 60 s ({asks} plan queries answered "
                                         f"no_map; planner health {planner.health.counters})") from None
                assert r["ok"] is False and r["reason"] == "map_loading", r
                assert "map loading" in r["error"] and "seed_room" in r["error"], r
                assert planner.health.counters["state"] == "map_loading"
            finally:
                release.set()
            r = await wait_planner(client)
            assert r["ok"], r
            assert planner.health.counters["state"] == "ready"


async def hand_over_layer(client, planner, msg):
    """Publish ``msg`` on costmap/obstacles until the planner holds it: a publication before the
    planner's subscription reached the client's session is lost, so the test waits on the
    delivery, not on a time."""
    def delivered():
        client.publish("costmap/obstacles", msg)
        held = planner.obstacle_sub.latest()
        return held is not None and held.stamp == msg.stamp

    await wait_until(delivered, 30, lambda: f"the planner to hold the layer stamped {msg.stamp:.3f} "
                     f"(holds {getattr(planner.obstacle_sub.latest(), 'stamp', None)})", poll_s=0.1)


async def test_obstacle_layer_changes_the_path_only_with_use_obstacles():
    clock = Clock()
    # a layer is planned on while younger than max_obstacle_age_s: 5 s, so that a loaded machine's
    # slow delivery does not age it (the stale layer below is 10 s old)
    async with buses({"planner": {"max_obstacle_age_s": 5.0}}) as (config, bus, client):
        async with running(MapServerService, config, bus, clock), running(PlannerService, config, bus, clock) as planner:
            await wait_planner(client)
            req = {"start": [0.0, 0.0], "goal": [3.8, 2.8], "use_obstacles": True}
            static = await client.query("plan", req, timeout=10)
            assert static["ok"] and static["used_obstacles"] is False  # no layer yet: the static map
            # the static path passes left of the central obstacle (x ~ 1.0): a box there
            left = layer_with_box(clock, 0.6, 1.0, 1.45, 1.6)
            await hand_over_layer(client, planner, left)
            r = await client.query("plan", req, timeout=10)
            assert r["ok"] and r["used_obstacles"] is True, r
            pts = np.asarray(r["points"])
            # round the other (right) side: every point between y 1.0 and 1.6 is right of the obstacle
            band = pts[(pts[:, 1] > 1.0) & (pts[:, 1] < 1.6)]
            assert len(band) and band[:, 0].min() > 2.7, pts
            plain = await client.query("plan", dict(req, use_obstacles=False), timeout=10)
            assert np.allclose(np.asarray(plain["points"]), np.asarray(static["points"]))
            # the layer sees the walls too (shifted by the pose error): they are the map's, not new
            walls = layer_with_box(clock, 1.45, 0.85, 2.75, 2.25)  # the central obstacle itself, 5 cm larger
            await hand_over_layer(client, planner, walls)
            r = await client.query("plan", req, timeout=10)
            assert r["ok"] and np.allclose(np.asarray(r["points"]), np.asarray(static["points"]))
            # a stale layer is not planned on
            old = layer_with_box(clock, 0.6, 1.0, 1.45, 1.6)
            old.stamp = clock.now() - 10.0
            await hand_over_layer(client, planner, old)
            r = await client.query("plan", req, timeout=10)
            assert r["ok"] and r["used_obstacles"] is False and r["obstacle_age_s"] > 5
            assert planner.health.counters["obstacle_plans"] == 2


async def test_no_path_then_a_new_map(tmp_path):
    data = np.zeros((60, 80), dtype=np.int8)
    data[20:40, 50] = data[20:40, 70] = 100  # a closed box x [5.0, 7.0], y [2.0, 4.0]
    data[20, 50:71] = data[39, 50:71] = 100
    boxed = save_map(OccupancyGrid(data, 0.1, (0.0, 0.0, 0.0)), tmp_path / "boxed")
    opened = data.copy()
    opened[24:36, 50] = 0  # a 1.2 m door in the left wall (wider than twice the inflation radius)
    save_map(OccupancyGrid(opened, 0.1, (0.0, 0.0, 0.0)), tmp_path / "door")
    clock = Clock()
    async with buses({"map_server": {"map_file": boxed}, "slam": {"map_dir": str(tmp_path)}}) as (config, bus, client):
        async with running(MapServerService, config, bus, clock), running(PlannerService, config, bus, clock) as planner:
            await wait_planner(client)
            req = {"start": [1.0, 3.0], "goal": [6.0, 3.0]}
            r = await client.query("plan", req, timeout=10)
            assert r["ok"] is False and r["reason"] == "no_path" and "no collision-free path" in r["error"]
            key = None
            assert (await client.query("map/load", {"name": "door"}, timeout=10))["ok"]
            for _ in range(200):
                r = await client.query("plan", req, timeout=10)
                if r["ok"]:
                    break
                await asyncio.sleep(0.05)
            assert r["ok"] and r["map"] == "door", r
            key = r["map_key"]
            assert planner.health.counters["map_builds"] == 2
            assert (await client.query("map/load", {"name": "boxed"}, timeout=10))["ok"]
            for _ in range(200):
                r = await client.query("plan", req, timeout=10)
                if not r["ok"]:
                    break
                await asyncio.sleep(0.05)
            assert r["reason"] == "no_path" and key is not None


async def test_goal_in_the_inflation_snapped_when_configured():
    clock = Clock()
    async with buses({"planner": {"goal_snap_radius_m": 0.5}}) as (config, bus, client):
        async with running(MapServerService, config, bus, clock), running(PlannerService, config, bus, clock):
            await wait_planner(client)
            r = await client.query("plan", {"start": [0.0, 0.0], "goal": [1.35, 1.55]}, timeout=10)
            assert r["ok"] and r["goal_snapped"] is True, r
            gx, gy = r["goal"]
            assert math.hypot(gx - 1.35, gy - 1.55) <= 0.5
            assert gx <= 1.5 - config.robot.footprint.effective_radius_m + 0.05  # out of the obstacle's inflation
            # inside the obstacle itself, farther than 0.5 m from any free cell: still refused
            r = await client.query("plan", {"start": [0.0, 0.0], "goal": [2.1, 1.55]}, timeout=10)
            assert r["ok"] is False and r["reason"] == "goal_blocked" and "no free cell within 0.50 m" in r["error"]
