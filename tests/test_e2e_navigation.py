"""The navigator in the simulated world, with the real emulated LiDAR and the costmap service: a
way closed by boxes that are not on the robot's map ends ``failed`` with the reason ``blocked``,
the robot stopped short of the box and nothing touched; a goal cancelled while blocked ends
``cancelled``."""

import asyncio
import math

import pytest

from amrd.config import config_from_dict, load_config
from amrd.messages.types import NavStatus
from amrd.paths import resolve_data_path
from amrd.simulation import drive_to_goal, result_json, sim_daemon

from conftest import free_tcp_port

START = (0.5, 0.3, 0.0)
GOAL = (3.4, 0.3)
#: the seed room's two ways round the central obstacle (x 1.5..2.7, y 0.9..2.2), both closed
BOTTOM_BOX = {"type": "box", "x": 2.1, "y": 0.2, "length": 0.4, "width": 1.4}   # y -0.5 .. 0.9
TOP_BOX = {"type": "box", "x": 2.1, "y": 2.85, "length": 0.4, "width": 1.3}     # y 2.2 .. 3.5


def closed_room_config():
    d = load_config(resolve_data_path("etc/sim.yaml")).model_dump(mode="python")
    d["bus"]["listen"] = [f"tcp/127.0.0.1:{free_tcp_port()}"]
    d["sim"]["start"] = {"x_m": START[0], "y_m": START[1], "theta_rad": START[2]}
    d["amcl"]["initial_pose"].update(x_m=START[0], y_m=START[1], theta_rad=START[2])
    d["sim"]["obstacles"] = [BOTTOM_BOX, TOP_BOX]
    d["navigator"].update(replan_after_s=1.0, retry_period_s=0.5, blocked_timeout_s=4.0)
    return config_from_dict(d, source="closed room")


@pytest.mark.slow
@pytest.mark.timeout(240)
async def test_a_closed_way_fails_blocked_with_the_robot_stopped_and_cancel_while_blocked():
    config = closed_room_config()
    async with sim_daemon(config) as run:
        res = await drive_to_goal(run, GOAL, timeout_s=90.0, localize_timeout_s=30.0)
        doc = result_json(res, run, GOAL)
        assert res.outcome == "failed" and res.reason == "blocked", (res.outcome, res.reason, res.detail)
        states = [s.state for s in res.statuses]
        assert states[0] == "accepted" and "blocked" in states and states[-1] == "failed"
        assert doc["outcome"] == "failed" and doc["reason"] == "blocked" and doc["reached"] is False
        assert doc["collisions"] == 0 and doc["contacts_total"] == 0
        # stopped, short of the box (its near face at x 1.9; the footprint's front is 0.38 m ahead)
        st = run.world.state
        assert st.x + config.robot.footprint.front_m < BOTTOM_BOX["x"] - BOTTOM_BOX["length"] / 2
        x0 = st.x
        await run.clock.sleep(1.0)
        assert abs(run.world.state.x - x0) < 0.01 and abs(run.world.state.v) < 0.01
        # a second goal on the closed way: blocked, then cancelled while blocked
        sub = run.bus.subscribe("nav/status", NavStatus, maxsize=64)
        try:
            r = await run.bus.query("goal", {"op": "set", "x": GOAL[0], "y": GOAL[1]}, timeout=20)
            assert r["ok"] and r["state"] in ("blocked", "driving"), r
            async with asyncio.timeout(30):
                while True:
                    s = await sub.get()
                    if s.goal_id == r["goal_id"] and s.state == "blocked":
                        break
            c = await run.bus.query("goal", {"op": "cancel"}, timeout=5)
            assert c["cancelled"] and c["goal_id"] == r["goal_id"]
            async with asyncio.timeout(10):
                while True:
                    s = await sub.get()
                    if s.goal_id == r["goal_id"] and s.final:
                        break
            assert s.state == "cancelled" and s.previous in ("blocked", "replanning")
        finally:
            sub.close()
        assert run.world.summary()["collisions"] == 0
        assert math.isfinite(doc["min_clearance_obstacles_m"]) and doc["min_clearance_obstacles_m"] > 0.1

