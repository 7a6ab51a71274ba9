"""Recovery behaviours (amrd.navigation.recovery) judged with the collision monitor's own zones:
a turn in place that the turning footprint can make is chosen over backing up; backing up when
the turn would sweep into something; nothing when front and rear are both taken."""

import asyncio
import math

import numpy as np
import pytest

from amrd.config import config_from_dict, load_config
from amrd.config.collision_monitor import CollisionMonitorConfig
from amrd.messages.types import LaserScan, Path, VelocityCommand
from amrd.navigation.recovery import BackUp, Spin, choose_recovery, path_heading
from amrd.paths import resolve_data_path
from amrd.safety.zones import footprint_rect
from amrd.services.arbiter import ArbiterService
from amrd.simulation import drive_to_goal, sim_daemon

from conftest import free_tcp_port
from test_mapserver_service import running
from test_planning_nav_stack import _hold, nav_stack

FP = footprint_rect(0.38, 0.15, 0.23)  # the seed robot
ZONES = CollisionMonitorConfig()
KW = {"spin_speed_radps": 0.8, "heading_tolerance_rad": 0.2, "backup_distance_m": 0.25, "backup_speed_mps": 0.15}


def wall_x(x, y0=-1.5, y1=1.5):
    y = np.arange(y0, y1, 0.01)
    return np.column_stack((np.full_like(y, x), y))


def wall_y(y, x0=-1.5, x1=1.5):
    x = np.arange(x0, x1, 0.01)
    return np.column_stack((x, np.full_like(x, y)))


def test_facing_a_wall_the_robot_turns_toward_the_path_behind_it():
    pts = wall_x(0.48)  # 0.10 m ahead of the front; the turning corners reach 0.445 m
    b, why = choose_recovery((0.0, 0.0, 0.0), math.radians(150), pts, FP, ZONES, **KW)
    assert isinstance(b, Spin) and why == "" and b.velocity() == (0.0, 0.8)  # the short way: left
    b, _ = choose_recovery((0.0, 0.0, 0.0), math.radians(-150), pts, FP, ZONES, **KW)
    assert isinstance(b, Spin) and b.velocity() == (0.0, -0.8)


def test_the_spin_ends_at_the_heading_and_a_late_pose_past_it_ends_it_too():
    s = Spin((0.0, 0.0, 0.0), 1.0, 1.0, 0.8, 0.2)
    assert not s.done((0.0, 0.0, 0.5))
    assert s.done((0.0, 0.0, 0.85))
    s = Spin((0.0, 0.0, 0.0), 1.0, 1.0, 0.8, 0.2)
    assert s.done((0.0, 0.0, 1.4))  # overshot between two poses


def test_in_a_narrow_place_the_robot_backs_up_instead_of_turning():
    pts = np.vstack([wall_x(0.48), wall_y(0.33, -0.1, 0.45), wall_y(-0.33, -0.1, 0.45)])  # walls ahead and on both sides
    b, why = choose_recovery((1.0, 2.0, 0.5), 0.5 + math.pi, pts, FP, ZONES, **KW)
    assert isinstance(b, BackUp) and why == "" and b.velocity() == (-0.15, 0.0)
    assert not b.done((1.0 - 0.2 * math.cos(0.5), 2.0 - 0.2 * math.sin(0.5), 0.5))
    assert b.done((1.0 - 0.26 * math.cos(0.5), 2.0 - 0.26 * math.sin(0.5), 0.5))
    # on the path's heading already (the forward arcs were held anyway): back up, no turn
    b, _ = choose_recovery((0.0, 0.0, 0.0), 0.1, wall_x(0.48), FP, ZONES, **KW)
    assert isinstance(b, BackUp)


def test_front_and_rear_taken_no_recovery_and_the_reasons_named():
    pts = np.vstack([wall_x(0.48), wall_x(-0.25), wall_y(0.33, -0.3, 0.45), wall_y(-0.33, -0.3, 0.45)])
    b, why = choose_recovery((0.0, 0.0, 0.0), math.pi, pts, FP, ZONES, **KW)
    assert b is None
    assert "spin" in why and "backup" in why and "stop zone" in why, why
    # moving away from what is ahead is never refused because of it
    b, _ = choose_recovery((0.0, 0.0, 0.0), None, np.vstack([wall_x(0.40), wall_x(0.39)]), FP, ZONES, **KW)
    assert isinstance(b, BackUp)


def test_path_heading_looks_past_the_points_the_robot_stands_on():
    path = np.array([[0.0, 0.0], [0.1, 0.0], [0.1, 1.0], [0.1, 2.0]])
    assert math.isclose(path_heading((0.0, 0.0), path, 0.25), math.atan2(1.0, 0.1))
    assert path_heading((0.0, 0.0), np.array([[0.0, 0.0]]), 0.25) is None
    assert path_heading((0.0, 0.0), np.zeros((0, 2)), 0.25) is None


# --- the navigator's recovery over zenoh (the planning stack of test_planning_nav_stack) -------

#: the seed room's left and bottom walls near the start (0, 0): interior x >= -0.5, y >= -0.5
ROOM_CORNER = np.vstack([wall_x(-0.5, -0.5, 1.5), wall_y(-0.5, -0.5, 1.5)])


def _arcs(cmd) -> bool:
    """What the stand-in monitor stops while it holds: the controller's arcs into the wall ahead,
    not the navigator's recovery (judged with the monitor's own zones before each command), so
    the turn does not wait on the test to notice it began."""
    return not cmd.reason.startswith("recovery")


def _arcs_facing_the_left_wall(robot):
    """``_arcs`` while the robot faces the left wall 0.12 m ahead (within 45 deg of -x): the
    monitor's own geometry, so that nothing hangs on when the test notices the turn; facing up
    the room they pass. The stand-in robot drives on what this remote client receives: the
    daemon's messages to other sessions go in batches (``bus.remote_batch_period_s``, 50 ms: 0.2 s
    of this 4x clock), so the controller's last arc, sent before the path was withdrawn, stays the
    newest command here for up to a batch period after ``recovering`` (a flush topic) arrived, and
    it stays held, as the real monitor holds it. (The daemon's own stages get every message at
    once: there the controller sends no arc after the withdrawal, and the arbiter refuses any of
    the withdrawn path, as this test checks.)"""
    return lambda cmd: _arcs(cmd) and abs(math.remainder(robot["t"] - math.pi, 2 * math.pi)) < math.radians(45)


async def _scan(s, world_pts, stop):
    """A LaserScan of the fixed ``world_pts`` (map frame) from the robot's pose, 10 Hz."""
    m = s.config.robot.laser
    while not stop.get("done"):
        x, y, t = s.robot["x"], s.robot["y"], s.robot["t"]
        lx, ly = x + m.x_m * math.cos(t), y + m.x_m * math.sin(t)
        dx, dy = world_pts[:, 0] - lx, world_pts[:, 1] - ly
        ang = np.arctan2(dy, dx) - t - m.theta_rad
        ang = np.arctan2(np.sin(ang), np.cos(ang))
        order = np.argsort(ang)
        n = len(order)
        s.client.publish("scan", LaserScan(stamp=s.clock.now(), angle=ang[order].astype(np.float32),
                                           range=np.hypot(dx, dy)[order].astype(np.float32), quality=np.full(n, 188, np.uint8),
                                           time_offset=np.zeros(n, np.float32), range_min=0.05, scan_time=0.0))
        await s.clock.sleep(0.1)


async def test_held_facing_a_wall_the_navigator_turns_toward_the_path_and_then_arrives():
    # (scan age limit at its most: at 4x the default 0.3 s is 75 ms of wall time, a loaded machine's hiccup)
    async with nav_stack({"navigator": {"held_stop_blocked_s": 1.0, "blocked_timeout_s": 30.0},
                          "collision_monitor": {"max_scan_age_s": 2.0}}) as s, \
            running(ArbiterService, s.config, s.bus, s.clock):
        s.robot["t"] = math.pi  # arrived at (0, 0) facing the left wall, 0.12 m from the front
        await asyncio.sleep(0.3)
        cmds = s.client.subscribe("cmd/vel/nav", VelocityCommand, maxsize=64)
        spins: list = []
        # the chain as the daemon's own services see it (session-local: delivered at each put)
        chain = {t: s.bus.subscribe(t, VelocityCommand if t.startswith("cmd") else Path, maxsize=4096)
                 for t in ("path", "cmd/vel/nav", "cmd/vel/arbitrated")}
        seen: dict[str, list] = {t: [] for t in chain}

        async def keep_recovery_commands():
            async for c in cmds:
                if c.reason.startswith("recovery"):
                    spins.append(c)

        async def keep(topic):
            async for m in chain[topic]:
                seen[topic].append(m)

        stop = {"on": True, "goal_id": 0}
        tasks = [asyncio.ensure_future(_scan(s, ROOM_CORNER, stop)),
                 asyncio.ensure_future(_hold(s, stop, _arcs_facing_the_left_wall(s.robot))),
                 asyncio.ensure_future(keep_recovery_commands()), *(asyncio.ensure_future(keep(t)) for t in chain)]
        try:
            r = await s.goal(0.6, 1.0)  # behind the robot
            gid = stop["goal_id"] = r["goal_id"]
            rec = await s.until(gid, ("recovering",), timeout=20)
            assert rec.reason == "spin" and "held by the collision monitor" in rec.detail, rec
            end = await s.until(gid, ("succeeded", "failed"), timeout=60)
            assert end.state == "succeeded", (end, s.states(gid))
            states = s.states(gid)
            assert states[:6] == ["accepted", "planning", "driving", "recovering", "replanning", "driving"], \
                [(st.state, st.reason, st.detail) for st in s.statuses if st.goal_id == gid]
            assert "blocked" not in states
            moving = [c for c in spins if c.enabled]
            assert moving and all(c.v_mps == 0.0 and c.omega_radps < 0 and c.goal_id == gid for c in moving)
            # (clockwise, the short way: the path leaves up the room's left side, +y, a quarter turn from facing -x)
            assert not spins[-1].enabled  # the recovery ends with a stop
            h = s.navigator.health.counters
            assert h["recoveries"] == 1 and h["held_events"] == 0
            # between the withdrawal that began the turn and the next path, no arc of the
            # withdrawn path: the controller sends none (it takes the withdrawal at its next
            # cycle), and none leaves the arbiter
            withdrawal = next(p for p in seen["path"] if p.goal_id == gid and len(p.points) == 0)
            replanned = next(p.stamp for p in seen["path"] if p.goal_id == gid and p.stamp > withdrawal.stamp and len(p.points))

            def arcs(topic):
                return [c for c in seen[topic] if withdrawal.stamp <= c.stamp < replanned and c.enabled
                        and not c.reason.startswith("recovery")]
            assert not arcs("cmd/vel/nav"), arcs("cmd/vel/nav")[:3]
            assert not arcs("cmd/vel/arbitrated"), arcs("cmd/vel/arbitrated")[:3]
            assert any(c.reason.startswith("recovery") and c.enabled for c in seen["cmd/vel/arbitrated"])
        finally:
            stop["done"] = True
            for t in tasks:
                t.cancel()
            for sub in chain.values():
                sub.close()


async def test_front_and_rear_taken_the_hold_goes_blocked_and_fails_as_before():
    boxed = np.vstack([ROOM_CORNER, wall_x(0.25, -0.4, 0.4), wall_y(0.33, -0.5, 0.3), wall_y(-0.33, -0.5, 0.3)])
    async with nav_stack({"navigator": {"held_stop_blocked_s": 1.0, "replan_after_s": 0.5, "blocked_timeout_s": 4.0},
                          "collision_monitor": {"max_scan_age_s": 2.0}}) as s:
        s.robot["t"] = math.pi
        await asyncio.sleep(0.3)
        stop = {"on": True, "goal_id": 0}
        tasks = [asyncio.ensure_future(_scan(s, boxed, stop)), asyncio.ensure_future(_hold(s, stop))]
        try:
            r = await s.goal(3.8, 2.8)
            gid = stop["goal_id"] = r["goal_id"]
            end = await s.until(gid, ("succeeded", "failed"), timeout=30)
            assert end.state == "failed" and end.reason == "blocked" and "collision monitor" in end.detail, end
            assert "recovering" not in s.states(gid)
            h = s.navigator.health.counters
            assert h["recoveries"] == 0 and h["recoveries_refused"] >= 1 and h["held_events"] >= 1
            async with asyncio.timeout(2):  # the controller's stop follows the withdrawn path within a cycle
                while not s.stopped():
                    await asyncio.sleep(0.02)
        finally:
            stop["done"] = True
            for t in tasks:
                t.cancel()


# --- the whole daemon in the simulated world: the real collision monitor has the last word ------


@pytest.mark.slow
@pytest.mark.timeout(180)
async def test_in_the_sim_a_robot_facing_a_wall_recovers_and_reaches_the_goal_behind_it():
    start = (0.0, 0.0, math.pi)  # the seed room's left wall 0.12 m ahead of the front
    d = load_config(resolve_data_path("etc/sim.yaml")).model_dump(mode="python")
    d["bus"]["listen"] = [f"tcp/127.0.0.1:{free_tcp_port()}"]
    d["sim"]["start"] = {"x_m": start[0], "y_m": start[1], "theta_rad": start[2]}
    d["amcl"]["initial_pose"].update(x_m=start[0], y_m=start[1], theta_rad=start[2])
    config = config_from_dict(d, source="facing the wall")
    async with sim_daemon(config) as run:
        res = await drive_to_goal(run, (1.0, 0.0), timeout_s=60.0, localize_timeout_s=30.0)
        states = [s.state for s in res.statuses]
        assert res.outcome == "succeeded", (res.outcome, res.reason, res.detail, states)
        # (a blocked on the obstacle layer at the start is the layer's first view of the wall next
        # to the robot, waited out; the hold is the monitor's)
        i = states.index("recovering")
        assert states[i - 1] == "driving" and states[i + 1:i + 3] == ["replanning", "driving"], states
        assert any(s.state == "recovering" and s.reason == "spin" for s in res.statuses)
        assert run.world.summary()["contacts_total"] == 0


@pytest.mark.slow
@pytest.mark.timeout(180)
async def test_in_the_sim_a_goal_just_clear_of_a_wall_straight_ahead_is_reached_not_held():
    """The planner accepts a goal 0.45 m from the seed room's left wall (its inflation is the
    footprint's radius, 0.444 m); approached head-on, the front is 0.07 m from the wall at the goal
    and 0.22 m at the goal tolerance. The stop zone's reach follows the speed (at the dead band's
    0.138 m/s: 0.16 m), so the robot creeps in and arrives without a hold or a recovery."""
    start = (1.2, 0.0, math.pi)
    d = load_config(resolve_data_path("etc/sim.yaml")).model_dump(mode="python")
    d["bus"]["listen"] = [f"tcp/127.0.0.1:{free_tcp_port()}"]
    d["sim"]["start"] = {"x_m": start[0], "y_m": start[1], "theta_rad": start[2]}
    d["amcl"]["initial_pose"].update(x_m=start[0], y_m=start[1], theta_rad=start[2])
    config = config_from_dict(d, source="a goal near the wall")
    goal = (-0.5 + 0.45, 0.0)
    async with sim_daemon(config) as run:
        res = await drive_to_goal(run, goal, timeout_s=60.0, localize_timeout_s=30.0)
        states = [s.state for s in res.statuses]
        assert res.outcome == "succeeded", (res.outcome, res.reason, res.detail, states)
        # (a blocked on the obstacle layer at the start, its first view of the wall by the goal, is
        # waited out; what must not happen is the monitor's hold and a recovery from it)
        held = [s for s in res.statuses if s.state == "recovering" or (s.state == "blocked" and s.reason == "held")]
        assert not held, [(s.state, s.reason, s.detail) for s in res.statuses]
        truth = run.world.state
        assert math.hypot(truth.x - goal[0], truth.y - goal[1]) < config.tracker.goal_tolerance_m + 0.05
        assert run.world.summary()["collisions"] == 0


@pytest.mark.parametrize("whole_turn_checked", [True, False])
async def test_a_turn_that_closes_in_on_something_as_it_goes_backs_up_instead(whole_turn_checked):
    """A post just off the front edge: the turn's first sweep moves away from it, the far front
    corner reaches it after about 0.8 rad. Judged over the whole turn (the default) the spin is not
    started and the robot backs up at once; with that check off (clearance 0) the monitor stops
    the spin short and the recovery goes on to back up."""
    post = np.array([[-0.403, 0.149], [-0.405, 0.156], [-0.401, 0.142]])
    nav = {"held_stop_blocked_s": 1.0, "blocked_timeout_s": 30.0}
    if not whole_turn_checked:
        nav["recovery_spin_clearance_m"] = 0.0
    async with nav_stack({"navigator": nav, "collision_monitor": {"max_scan_age_s": 2.0}}) as s:
        s.robot["t"] = math.pi
        await asyncio.sleep(0.3)
        stop = {"on": True, "goal_id": 0}
        tasks = [asyncio.ensure_future(_scan(s, np.vstack([ROOM_CORNER, post]), stop)),
                 asyncio.ensure_future(_hold(s, stop, _arcs))]
        try:
            r = await s.goal(0.6, 1.0)
            gid = stop["goal_id"] = r["goal_id"]
            await s.until(gid, ("recovering",), timeout=20)
            stop["on"] = False
            back = await s.until(gid, ("recovering",), timeout=20, pred=lambda st: st.reason == "backup")
            if whole_turn_checked:
                assert back.previous == "driving", back
                assert "spin" not in [st.reason for st in s.statuses if st.goal_id == gid and st.state == "recovering"]
            else:
                assert back.previous == "recovering" and "spin stopped short" in back.detail, back
            end = await s.until(gid, ("succeeded", "failed"), timeout=60)
            assert end.state == "succeeded", (end, s.states(gid))
        finally:
            stop["done"] = True
            for t in tasks:
                t.cancel()


def test_a_turn_that_would_pass_closer_than_the_clearance_is_refused_before_it_starts():
    # a post 0.47 m from the centre, up-left behind: the monitor's reach of a left turn does not
    # get there (its first 0.2 m of corner travel), the front-left corner does after ~90 deg, 0.025 m
    # off it; turning right no corner comes near it
    post = np.repeat(np.array([[0.47 * math.cos(math.radians(120)), 0.47 * math.sin(math.radians(120))]]), 3, axis=0)
    b, why = choose_recovery((0.0, 0.0, 0.0), math.pi - 0.01, post, FP, ZONES, **KW)
    assert isinstance(b, Spin) and b.velocity() == (0.0, 0.8)  # the monitor's reach alone: left, the short way
    b, why = choose_recovery((0.0, 0.0, 0.0), math.pi - 0.01, post, FP, ZONES, spin_clearance_m=0.04, **KW)
    assert isinstance(b, Spin) and b.velocity() == (0.0, -0.8), why
    # both ways taken (a second post mirrored): no turn; with backing up not allowed, nothing
    both = np.vstack([post, post * np.array([1.0, -1.0])])
    b, why = choose_recovery((0.0, 0.0, 0.0), math.pi - 0.01, both, FP, ZONES, spin_clearance_m=0.04, allow_backup=False, **KW)
    assert b is None and "passes 0.0" in why and "clearance 0.04" in why, why
    b, _ = choose_recovery((0.0, 0.0, 0.0), math.pi - 0.01, both, FP, ZONES, spin_clearance_m=0.04, **KW)
    assert isinstance(b, BackUp)
