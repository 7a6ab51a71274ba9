"""The collision monitor's geometry on hand-made scans: footprint, stop and slow-down zones shaped
by the command, approach (time to collision along the commanded arc), min_points."""

import math

import numpy as np
import pytest

from amrd.config import AmrdConfig
from amrd.safety import (
    ZoneError,
    arc_poses,
    footprint_rect,
    judge,
    scan_to_base,
    time_to_collision,
    zone_rect,
)

CFG = AmrdConfig()
FP = footprint_rect(CFG.robot.footprint.front_m, CFG.robot.footprint.rear_m, CFG.robot.footprint.half_width_m)
Z = CFG.collision_monitor


def wall_x(x: float, y0: float = -0.5, y1: float = 0.5, n: int = 21) -> np.ndarray:
    """Points of a wall across the robot's way at x (base_link)."""
    return np.column_stack([np.full(n, x), np.linspace(y0, y1, n)])


def test_footprint_is_the_seed_rectangle_and_zones_follow_the_motion():
    assert (FP.x_min, FP.x_max, FP.y_min, FP.y_max) == (-0.15, 0.38, -0.23, 0.23)
    fwd = zone_rect(FP, 0.3, 0.2, 0.05)
    back = zone_rect(FP, -0.3, 0.2, 0.05)
    turn = zone_rect(FP, 0.0, 0.2, 0.05)
    assert (fwd.x_min, fwd.x_max, fwd.y_max) == pytest.approx((-0.15, 0.58, 0.28))
    assert (back.x_min, back.x_max) == pytest.approx((-0.35, 0.38))
    assert (turn.x_min, turn.x_max, turn.y_min) == pytest.approx((-0.20, 0.43, -0.28))
    pts = np.array([[0.5, 0.0], [0.0, 0.0], [0.0, 0.3], [1.0, 1.0]])
    assert FP.contains(pts).tolist() == [False, True, False, False]
    assert FP.distance(pts) == pytest.approx([0.12, 0.0, 0.07, math.hypot(0.62, 0.77)])
    with pytest.raises(ZoneError, match="front_m"):
        footprint_rect(-1.0, 0.1, 0.1)


def test_scan_points_go_to_base_link_through_the_laser_mount():
    pts = scan_to_base(np.array([0.0, math.pi / 2, 0.1]), np.array([1.0, 2.0, 30.0]), 0.1, 0.0, 0.0, 0.2, 25.0)
    assert pts == pytest.approx(np.array([[1.1, 0.0], [0.1, 2.0]]))  # the 30 m reading is beyond range_max
    turned = scan_to_base(np.array([0.0]), np.array([1.0]), 0.0, 0.05, math.pi)
    assert turned == pytest.approx(np.array([[-1.0, 0.05]]))


def test_empty_scan_and_standing_still_are_clear():
    assert judge(np.zeros((0, 2)), FP, 0.3, 0.0, Z).state == "clear"
    # an obstacle touching the robot does not stop a robot that is not asked to move
    j = judge(wall_x(0.40), FP, 0.0, 0.0, Z)
    assert (j.state, j.scale) == ("clear", 1.0) and j.closest_distance_m == pytest.approx(0.02)


def test_stop_zone_ahead_stops_forward_but_not_reversing_away():
    pts = wall_x(FP.x_max + Z.stop_ahead_m - 0.05)
    j = judge(pts, FP, 0.5, 0.0, Z)  # the controller's top speed: the full reach
    assert (j.state, j.zone, j.scale) == ("stopped", "stop", 0.0) and "stop zone" in j.reason
    assert j.closest_xy[0] == pytest.approx(FP.x_max + Z.stop_ahead_m - 0.05)
    away = judge(pts, FP, -0.3, 0.0, Z)
    assert away.state == "clear" and away.scale == 1.0
    # behind the robot when reversing: stops
    assert judge(wall_x(FP.x_min - 0.05), FP, -0.2, 0.0, Z).zone == "stop"


def test_min_points_ignores_a_lone_reading():
    one = np.array([[FP.x_max + 0.05, 0.0]])
    assert Z.min_points >= 2 and judge(one, FP, 0.3, 0.0, Z).state == "clear"
    assert judge(np.repeat(one, Z.min_points, axis=0), FP, 0.3, 0.0, Z).state == "stopped"


def test_slowdown_zone_scales_by_the_ratio():
    pts = wall_x(FP.x_max + Z.stop_ahead_m + 0.1)
    assert FP.x_max + Z.stop_ahead_m + 0.1 < FP.x_max + Z.slowdown_ahead_m
    no_approach = Z.replaced(approach=False)
    j = judge(pts, FP, 0.05, 0.0, no_approach)
    assert (j.state, j.zone, j.scale) == ("slowing", "slowdown", Z.slowdown_ratio)
    # a wall beside the way, outside the side margin, does not slow a robot driving past it
    side = np.column_stack([np.linspace(-0.5, 1.5, 41), np.full(41, FP.y_max + Z.slowdown_side_m + 0.05)])
    assert judge(side, FP, 0.3, 0.0, Z).state == "clear"


def test_a_slow_down_never_scales_under_the_duty_cycle_dead_band():
    """The wheels cannot run slower than the dead band (the duty-cycle conversion speeds such a
    command up to it), so a scale that would put the faster wheel under it is floored there."""
    from amrd.control.controller import dead_band_speed_mps

    floor, half = dead_band_speed_mps(CFG.robot), 0.5 * CFG.robot.axle_length_m
    assert floor == pytest.approx(0.138, abs=0.001)
    pts = wall_x(FP.x_max + Z.stop_ahead_m + 0.1)
    no_approach = Z.replaced(approach=False)

    def slowed(v, w=0.0):
        return judge(pts, FP, v, w, no_approach, floor_speed_mps=floor, half_axle_m=half)

    fast = slowed(0.4)  # 0.2 m/s scaled: above the dead band, the ratio as it is
    assert (fast.state, fast.zone, fast.scale) == ("slowing", "slowdown", Z.slowdown_ratio) and "dead band" not in fast.reason
    mid = slowed(0.2)  # 0.1 m/s would be sped up to 0.138 by the wheels: say so
    assert (mid.state, mid.zone) == ("slowing", "slowdown") and mid.scale == pytest.approx(floor / 0.2)
    assert "dead band" in mid.reason and 0.2 * mid.scale == pytest.approx(floor)
    arc = slowed(0.2, 0.15)  # the faster wheel counts: 0.2 + 0.15 x 0.195 m/s
    assert arc.zone == "slowdown" and arc.scale == pytest.approx(floor / (0.2 + 0.15 * half))
    creep = slowed(0.1)  # already under it: not slowed (nor sped up), but in the zone
    assert (creep.state, creep.zone, creep.scale) == ("slowing", "slowdown", 1.0)
    assert judge(pts, FP, 0.2, 0.0, no_approach).scale == Z.slowdown_ratio  # no floor given: the plain ratio
    # the approach's scale is floored the same way: the slowest motion, later than at full speed
    far = wall_x(FP.x_max + 0.6)
    ap = judge(far, FP, 0.7, 0.0, Z, floor_speed_mps=floor, half_axle_m=half)
    assert (ap.state, ap.zone) == ("slowing", "approach") and 0.7 * ap.scale >= floor - 1e-9


def test_approach_scales_so_the_collision_is_no_sooner_than_time_before_collision():
    gap = 0.8  # beyond the slow-down zone
    pts = wall_x(FP.x_max + gap)
    v = 1.0
    ttc = time_to_collision(pts, FP, v, 0.0, Z.time_before_collision_s, Z.simulation_time_step_s, Z.min_points)
    assert gap / v - 1e-9 <= ttc <= gap / v + Z.simulation_time_step_s + 1e-9  # the first step inside
    j = judge(pts, FP, v, 0.0, Z)
    assert (j.state, j.zone) == ("slowing", "approach") and j.scale == pytest.approx(ttc / Z.time_before_collision_s)
    # slower: the collision is further away in time than the threshold -> clear
    assert judge(pts, FP, 0.5, 0.0, Z).state == "clear"
    # so fast that it would hit within stop_time_to_collision_s -> stop
    fast = judge(pts, FP, gap / (0.5 * Z.stop_time_to_collision_s), 0.0, Z)
    assert (fast.state, fast.zone) == ("stopped", "approach")


def test_approach_follows_the_arc_and_the_corners_of_a_turn_in_place():
    # an obstacle left ahead that the straight line misses, but a left arc reaches
    pts = np.repeat(np.array([[0.9, 0.55]]), 3, axis=0)
    assert time_to_collision(pts, FP, 0.5, 0.0, 3.0, 0.05, 2) == math.inf
    assert time_to_collision(pts, FP, 0.5, 0.6, 3.0, 0.05, 2) < 3.0
    assert time_to_collision(pts, FP, 0.5, -0.6, 3.0, 0.05, 2) == math.inf
    # turning in place: a point inside the swept circle (radius 0.446 m) is hit, one outside never
    inside = np.repeat(np.array([[0.2, 0.36]]), 2, axis=0)
    outside = np.repeat(np.array([[0.0, 0.47]]), 2, axis=0)
    assert time_to_collision(inside, FP, 0.0, 1.0, 2.0, 0.02, 2) < 1.0
    assert time_to_collision(outside, FP, 0.0, 1.0, 10.0, 0.02, 2) == math.inf
    # the turning footprint's front corner sweeps it: the turn is stopped; turning the other way
    # the corners swing away from it
    j = judge(inside, FP, 0.0, 1.0, Z)
    assert (j.state, j.zone) == ("stopped", "stop")
    assert judge(inside, FP, 0.0, -1.0, Z).state == "clear"


def test_arc_poses_are_exact_circles():
    p = arc_poses(0.5, 0.5, np.array([math.pi, 2 * math.pi]))  # a quarter and half a circle of radius 1
    assert p[0] == pytest.approx([1.0, 1.0, math.pi / 2], abs=1e-12)
    assert p[1] == pytest.approx([0.0, 2.0, math.pi], abs=1e-12)
    s = arc_poses(0.5, 0.0, np.array([2.0]))
    assert s[0] == pytest.approx([1.0, 0.0, 0.0])


def test_the_zone_is_the_commanded_sweep_so_a_robot_near_a_wall_can_turn_or_back_away():
    # a wall 0.11 m ahead of the front, inside the stop zone of a forward command
    wall = wall_x(FP.x_max + 0.11)
    assert judge(wall, FP, 0.1, 0.0, Z).zone == "stop"
    # a forward arc still sweeps the front into it
    assert judge(wall, FP, 0.1, -0.8, Z).zone == "stop"
    # turning in place: the corners (0.444 m out) never reach it -> allowed (slowed at most)
    for w in (0.8, -0.8):
        j = judge(wall, FP, 0.0, w, Z)
        assert j.scale > 0.0 and j.zone != "stop", j
    # backing away from it: clear
    assert judge(wall, FP, -0.1, 0.0, Z).state == "clear"
    # a wall beside, 0.08 m off the left side: turning towards it swings the front corner in,
    # turning away swings the front corner off (the rear corner, 0.275 m out, stays clear)
    side = np.column_stack([np.linspace(-0.6, 0.9, 61), np.full(61, FP.y_max + 0.08)])
    assert judge(side, FP, 0.0, 0.8, Z).zone == "stop"
    assert judge(side, FP, 0.0, -0.8, Z).zone != "stop"
    # 0.02 m off the side the rear corner swings into it either way: no turn at all
    tight = np.column_stack([np.linspace(-0.6, 0.9, 61), np.full(61, FP.y_max + 0.02)])
    assert judge(tight, FP, 0.0, -0.8, Z).zone == "stop" and judge(tight, FP, 0.0, 0.8, Z).zone == "stop"


def test_an_obstacle_the_command_moves_away_from_is_not_in_its_zone():
    # touching the front (1 cm inside the footprint, e.g. a person stepped into the robot):
    # forward is stopped, backing off is allowed
    touching = wall_x(FP.x_max - 0.01, -0.1, 0.1)
    assert judge(touching, FP, 0.1, 0.0, Z).zone == "stop"
    assert judge(touching, FP, -0.1, 0.0, Z).state == "clear"
    # just behind the rear: driving forward leaves it, reversing is stopped
    behind = wall_x(FP.x_min - 0.02)
    assert judge(behind, FP, 0.3, 0.0, Z).state == "clear"
    assert judge(behind, FP, -0.1, 0.0, Z).zone == "stop"


def test_straight_zone_is_the_extended_footprint():
    # straight ahead the sweep holds what Nav2's polygon (zone_rect) holds, ahead of the robot
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-0.5, 1.2, 4000), rng.uniform(-0.6, 0.6, 4000)])
    from amrd.safety import in_swept_zone
    for ahead, side in ((Z.stop_ahead_m, Z.stop_side_m), (Z.slowdown_ahead_m, Z.slowdown_side_m)):
        rect = zone_rect(FP, 0.2, ahead, side)
        swept = in_swept_zone(pts, FP, 0.2, 0.0, ahead, side)
        ahead_of_front = pts[:, 0] > FP.x_max + 1e-3
        # ahead of the front: the same points, up to the sweep's rounded outer corners
        in_rect = rect.contains(pts) & ahead_of_front
        assert np.all(in_rect[swept & ahead_of_front])
        corner = (pts[:, 0] > FP.x_max + ahead - side) & (np.abs(pts[:, 1]) > FP.y_max)
        m = ahead_of_front & ~corner
        assert np.array_equal(swept[m], in_rect[m])


def test_the_stop_reach_grows_with_the_commanded_speed_from_the_dead_band_up():
    from amrd.control.controller import dead_band_speed_mps
    from amrd.safety import stop_reach_m

    floor = dead_band_speed_mps(CFG.robot)
    assert floor == pytest.approx(0.138, abs=1e-3)
    # a request under the dead band drives at it: judged at it
    assert stop_reach_m(0.05, Z, floor) == pytest.approx(Z.stop_ahead_min_m + floor * Z.reaction_time_s)
    assert stop_reach_m(0.0, Z, floor) == pytest.approx(Z.stop_ahead_min_m)
    # at the controller's top speed (0.5 m/s) and beyond: the full zone
    assert stop_reach_m(0.5, Z, floor) == pytest.approx(Z.stop_ahead_m)
    assert stop_reach_m(1.1, Z, floor) == Z.stop_ahead_m
    # a wall 0.2 m ahead of the front: a robot creeping at the dead band's speed (to a goal 0.44 m
    # from the wall) gets on, one at cruising speed is stopped
    wall = wall_x(FP.x_max + 0.20)
    assert judge(wall, FP, 0.05, 0.0, Z, floor_speed_mps=floor).zone != "stop"
    assert judge(wall, FP, 0.4, 0.0, Z, floor_speed_mps=floor).zone == "stop"


def _disc(cx: float, cy: float, r: float = 0.25, n: int = 40) -> np.ndarray:
    """The half of a disc (a person) that faces the robot's origin, as scan points."""
    a0 = math.atan2(-cy, -cx)
    a = a0 + np.linspace(-math.pi / 2, math.pi / 2, n)
    return np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])


from amrd.safety import fastest_point_speed, stop_reach_m  # noqa: E402


def _closing():
    from amrd.safety import ClosingPoints

    return ClosingPoints(FP, Z)


@pytest.mark.parametrize("speed", [0.5, 0.8, 1.2])
@pytest.mark.parametrize("side", ["left", "front_left", "back"])
def test_a_person_walking_at_the_robot_is_judged_where_it_will_be(speed, side):
    """A person at 0.5-1.2 m/s walking at the side, ahead-left or the back of a robot that creeps
    forward (0.1 m/s) or turns: the zones of a few centimetres do not hold them yet, the closing
    points do, for every motion toward them; the same person standing is not closing in."""
    # where the person's centre is at the last scan: as far from the footprint as it walks in
    # 0.85 of the reaction time (it touches the robot before the wheels could stop), and its heading
    gap = 0.85 * speed * Z.reaction_time_s
    end, heading = {"left": ((0.1, 0.23 + 0.25 + gap), -math.pi / 2),
                    "front_left": ((0.38 + (0.25 + gap) / math.sqrt(2), 0.23 + (0.25 + gap) / math.sqrt(2)), -3 * math.pi / 4),
                    "back": ((-0.15 - 0.25 - gap, 0.0), 0.0)}[side]
    dt, v_robot = 1.0 / 15.0, 0.1
    start = (end[0] - 3 * dt * speed * math.cos(heading) + 3 * dt * v_robot, end[1] - 3 * dt * speed * math.sin(heading))
    cp = _closing()
    still = _closing()
    pred = np.zeros((0, 2))
    for k in range(4):
        t = k * dt
        # the robot drives forward at v_robot: base_link points of a person walking in the world
        robot_x = v_robot * t
        cx = start[0] + speed * t * math.cos(heading) - robot_x
        cy = start[1] + speed * t * math.sin(heading)
        pts = _disc(cx, cy)
        pred = cp.update(t, pts, (robot_x, 0.0, 0.0))
        still.update(t, _disc(start[0] - robot_x, start[1]), (robot_x, 0.0, 0.0))
    # still outside the side / rear margins now
    assert FP.distance(pts).min() > Z.stop_side_m
    assert len(pred) >= Z.min_points and cp.speed_mps == pytest.approx(speed, rel=0.35)
    assert still.closing == 0
    toward = {"left": (0.0, 0.8), "front_left": (0.1, 0.0), "back": (-0.1, 0.0)}[side]
    if gap > stop_reach_m(fastest_point_speed(FP, *toward), Z):
        assert judge(pts, FP, *toward, Z).zone != "stop"               # the present scan alone
    j = judge(pts, FP, *toward, Z, closing=pred)
    assert (j.state, j.zone) == ("stopped", "stop") and "closing in" in j.reason
    # a motion that does not close in on where they will be is not stopped by them (driving on
    # past the one beside: it walks into a robot that does not move toward it)
    away = {"left": (0.1, 0.0), "front_left": (-0.1, 0.0), "back": (0.1, 0.0)}[side]
    assert judge(pts, FP, *away, Z, closing=pred).zone != "stop"


def test_walls_and_a_person_walking_past_are_not_closing_in_and_noise_is_not_motion():
    rng = np.random.default_rng(5)
    cp = _closing()
    dt, v_robot = 1.0 / 15.0, 0.3
    for k in range(8):
        t = k * dt
        robot_x = v_robot * t
        # a corridor wall 0.15 m off the left side and a wall ahead, seen with 1 % range noise,
        # and a person walking parallel to the robot 0.3 m off its right side
        wall = np.column_stack([np.linspace(-1.0, 2.0, 300) - robot_x, np.full(300, 0.23 + 0.15)])
        ahead = np.column_stack([np.full(100, 2.0 - robot_x), np.linspace(-1.0, 1.0, 100)])
        pts = np.concatenate((wall, ahead, _disc(0.5 + 0.9 * t - robot_x, -0.23 - 0.3 - 0.25)))
        r = np.hypot(pts[:, 0], pts[:, 1])
        pts = pts * (1.0 + 0.01 * rng.standard_normal(len(pts)))[:, None] * (r > 0)[:, None]
        pred = cp.update(t, pts, (robot_x, 0.0, 0.0))
        assert len(pred) < Z.min_points, (k, pred)
    # the odometry frame restarting (time going back) forgets the history
    assert len(cp.update(0.0, pts, (0.0, 0.0, 0.0))) == 0


def test_walls_cut_by_the_followed_range_are_not_objects_that_move():
    """Driving along a corridor and past a wall's corner: a wall longer than an object, seen
    partly inside closing_range_m, must not become a small object whose centroid slides."""
    cp = _closing()
    dt, v_robot = 1.0 / 15.0, 0.3
    for k in range(30):
        t = k * dt
        robot_x = v_robot * t
        # a wall 0.4 m off the left side from x = -3 to 1 (its end comes into and leaves the range)
        # and a wall across ahead at x = 2.5 from y = 0.4 up: the corner, in scan order
        side = np.column_stack([np.linspace(1.0, -3.0, 400) - robot_x, np.full(400, 0.23 + 0.4)])
        ahead = np.column_stack([np.full(200, 2.5 - robot_x), np.linspace(-2.0, 0.63, 200)])
        pts = np.concatenate((ahead, side))
        pred = cp.update(t, pts, (robot_x, 0.0, 0.0))
        assert len(pred) == 0, (k, pred)


def test_a_late_scan_predicts_a_person_further_on_by_its_age():
    """A scan that reached the monitor late (a loaded machine) shows a person where they were:
    by the time the wheels could stop they have walked on for the scan's age plus the reaction
    time, so the prediction reaches that much further (never past touching the footprint)."""
    dt, speed = 1.0 / 15.0, 1.0
    fresh, late = _closing(), _closing()
    y0 = 0.23 + 0.25 + 0.8  # the person's centre, 0.8 m from the robot's left side, walking at it
    for k in range(4):
        person = _disc(0.1, y0 - speed * k * dt)
        p_fresh = fresh.update(k * dt, person, (0.0, 0.0, 0.0))
        p_late = late.update(k * dt, person, (0.0, 0.0, 0.0), age_s=0.2)
    assert len(p_fresh) and len(p_late)
    d_now = float(FP.distance(_disc(0.1, y0 - speed * 3 * dt)).min())
    d_fresh, d_late = float(FP.distance(p_fresh).min()), float(FP.distance(p_late).min())
    assert d_fresh == pytest.approx(d_now - speed * Z.reaction_time_s, abs=0.03)
    assert d_late == pytest.approx(d_now - speed * (Z.reaction_time_s + 0.2), abs=0.03)


def test_a_late_chain_reaches_further():
    """The chain's measured lateness beyond reaction_latency_s (late_s): the robot runs that much
    longer before the wheels stop, so the stop zone reaches further by what it covers then."""
    from amrd.control.controller import dead_band_speed_mps

    floor = dead_band_speed_mps(CFG.robot)
    assert stop_reach_m(0.5, Z, floor, late_s=0.2) == pytest.approx(Z.stop_ahead_m + 0.5 * 0.2)
    assert stop_reach_m(0.05, Z, floor, late_s=0.2) == pytest.approx(Z.stop_ahead_min_m + floor * (Z.reaction_time_s + 0.2))
    assert stop_reach_m(0.0, Z, floor, late_s=0.2) == pytest.approx(Z.stop_ahead_min_m)
    assert stop_reach_m(0.3, Z, floor, late_s=-1.0) == stop_reach_m(0.3, Z, floor)
    v = 0.3
    wall = wall_x(FP.x_max + stop_reach_m(v, Z, floor) + 0.03)
    assert judge(wall, FP, v, 0.0, Z, floor_speed_mps=floor).zone != "stop"
    j = judge(wall, FP, v, 0.0, Z, floor_speed_mps=floor, late_s=0.2)
    assert j.zone == "stop" and "0.20 s late" in j.reason
