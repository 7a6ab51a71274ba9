"""The simulated robot's physics against the differential-drive kinematics (seed eq. 5.7-5.10)."""

import math

import numpy as np
import pytest

from amrd.config import config_from_dict
from amrd.maps.grid import OccupancyGrid
from amrd.sim.physics import (
    PhysicsParams,
    RobotPhysics,
    _footprint_contact_kernel,
    body_velocity,
    integrate_arc,
)

from conftest import SIM_OBSTACLE_THRESHOLD

R, D, M, Q = 0.08, 0.39, 37.299, 9.855
TAU = 0.1


def dc_for(v_wheel: float) -> float:
    """Seed eq. 5.10: the duty cycle that drives a wheel's rim at v_wheel (m/s)."""
    return math.copysign(M * abs(v_wheel) + Q, v_wheel)


def open_room(size_m: float = 20.0, res: float = 0.05) -> OccupancyGrid:
    n = round(size_m / res)
    data = np.zeros((n, n), dtype=np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = 100
    return OccupancyGrid(data, res, (-size_m / 2, -size_m / 2, 0.0))


def params(**physics) -> PhysicsParams:
    """The body of the shipped config, without noise or slip, with a TAU motor lag and the
    ``sim.physics`` changes given."""
    base = {"motor_time_constant_s": TAU, "wheel_speed_noise_pct": 0.0, "slip_pct": 0.0, **physics}
    return PhysicsParams.from_config(config_from_dict({"sim": {"physics": base}}))


def ramp_distance(v: float, t: float) -> float:
    """Distance covered from rest by a first-order lag to speed v after t seconds."""
    return v * (t - TAU * (1.0 - math.exp(-t / TAU)))


def test_params_from_config_are_the_seed_platform():
    cfg = config_from_dict({"sim": {}})
    p = PhysicsParams.from_config(cfg)
    assert (p.wheel_radius_m, p.axle_length_m, p.dc_m, p.dc_q, p.dc_min_pct) == (0.08, 0.39, 37.299, 9.855, 15.0)
    assert p.max_wheel_speed_radps == pytest.approx(13.75)  # 1.1 m/s / 0.08 m, seed eq. 3.2
    assert p.max_step_s == pytest.approx(1 / 200)
    assert (p.footprint_front_m, p.footprint_rear_m, p.footprint_half_width_m) == (0.38, 0.15, 0.23)


def test_straight_line_matches_the_lagged_kinematics():
    ph = RobotPhysics(open_room(), params(), (1.0, -2.0, 0.5), obstacle_threshold=SIM_OBSTACLE_THRESHOLD)
    v = 0.5
    for _ in range(300):  # 3 s in 10 ms calls, each sub-stepped to 5 ms
        ph.step(dc_for(v), dc_for(v), 0.01)
    d = ramp_distance(v, 3.0)
    assert ph.state.x == pytest.approx(1.0 + d * math.cos(0.5), abs=1e-9)
    assert ph.state.y == pytest.approx(-2.0 + d * math.sin(0.5), abs=1e-9)
    assert ph.state.theta == pytest.approx(0.5, abs=1e-12)
    assert ph.state.omega_right == pytest.approx(v / R, rel=1e-9)
    assert ph.state.v == pytest.approx(v, rel=1e-9) and abs(ph.state.omega) < 1e-12
    assert ph.distance_m == pytest.approx(d, rel=1e-9)
    assert ph.collisions == 0


def test_turn_in_place_matches_the_kinematics():
    ph = RobotPhysics(open_room(), params(), (0.0, 0.0, 3.0), obstacle_threshold=SIM_OBSTACLE_THRESHOLD)
    vw = 0.3
    for _ in range(200):
        ph.step(dc_for(vw), dc_for(-vw), 0.01)
    w = 2 * vw / D  # eq. 5.8 inverted: omega = (v_r - v_l) / d
    expected = 3.0 + ramp_distance(w, 2.0)
    assert ph.state.theta == pytest.approx(math.remainder(expected, 2 * math.pi), abs=1e-9)
    assert abs(ph.state.x) < 1e-12 and abs(ph.state.y) < 1e-12
    assert ph.state.omega == pytest.approx(w, rel=1e-6)  # the lag has all but settled


def test_arc_at_steady_state_is_the_exact_circle_and_does_not_depend_on_the_step():
    vr, vl = 0.6, 0.4
    v, w = (vr + vl) / 2, (vr - vl) / D
    radius = v / w
    poses = []
    for dt, n in ((2.0, 1), (0.001, 2000)):
        ph = RobotPhysics(open_room(), params(rate_hz=0.1), (0.0, 0.0, 0.0), obstacle_threshold=SIM_OBSTACLE_THRESHOLD)
        ph.state.omega_right, ph.state.omega_left = vr / R, vl / R  # already at steady state
        for _ in range(n):
            ph.step(dc_for(vr), dc_for(vl), dt)
        poses.append(ph.state.pose)
    # the circle through the start, centre (0, radius): after 2 s the heading is w * 2
    th = w * 2.0
    exact = (radius * math.sin(th), radius * (1 - math.cos(th)), th)
    for p in poses:
        assert p == pytest.approx(exact, abs=1e-9)


def test_integrate_arc_small_and_large_turns():
    # straight line limit
    assert integrate_arc(1, 2, 0.0, 1.0, 0.0, 2.0) == pytest.approx((3, 2, 0))
    assert integrate_arc(0, 0, 0.0, 1.0, 1e-9, 1.0) == pytest.approx((1, 5e-10, 1e-9), abs=1e-12)
    # a half circle of radius 1 ends at (0, 2) facing back
    x, y, th = integrate_arc(0, 0, 0.0, math.pi, math.pi, 1.0)
    assert (x, y) == pytest.approx((0, 2), abs=1e-12) and abs(abs(th) - math.pi) < 1e-12
    assert body_velocity(10.0, 10.0, R, D) == pytest.approx((0.8, 0.0))
    assert body_velocity(5.0, -5.0, R, D) == pytest.approx((0.0, 0.8 / D))


@pytest.mark.parametrize("dc", [0.0, 5.0, 14.9, -14.9, 9.855])
def test_no_motion_inside_the_dead_band(dc):
    ph = RobotPhysics(open_room(), params(), (0.0, 0.0, 0.0), obstacle_threshold=SIM_OBSTACLE_THRESHOLD)
    ph.step(dc, dc, 2.0)
    ph.step(dc, -dc, 2.0)
    assert ph.state.pose == (0.0, 0.0, 0.0)
    assert ph.distance_m == 0.0


def test_dead_band_edge_and_reverse():
    ph = RobotPhysics(open_room(), params(), (0.0, 0.0, 0.0), obstacle_threshold=SIM_OBSTACLE_THRESHOLD)
    assert ph.steady_wheel_speed(15.0) == pytest.approx((15.0 - Q) / (M * R), rel=1e-9)
    assert ph.steady_wheel_speed(-20.0) == pytest.approx(-(20.0 - Q) / (M * R), rel=1e-9)
    ph.step(-20.0, -20.0, 3.0)
    v = (20.0 - Q) / M
    assert ph.state.x == pytest.approx(-ramp_distance(v, 3.0), abs=1e-9)


def test_speed_limit_clamps_the_wheels():
    ph = RobotPhysics(open_room(), params(), (0.0, 0.0, 0.0), obstacle_threshold=SIM_OBSTACLE_THRESHOLD)
    assert ph.steady_wheel_speed(100.0) == pytest.approx(13.75)
    assert ph.steady_wheel_speed(-100.0) == pytest.approx(-13.75)
    ph.step(100.0, -100.0, 2.0)
    assert ph.state.omega == pytest.approx(2 * 1.1 / D, rel=1e-6)  # 5.64 rad/s, seed eq. 3.4


def test_first_order_lag():
    ph = RobotPhysics(open_room(), params(), (0.0, 0.0, 0.0), obstacle_threshold=SIM_OBSTACLE_THRESHOLD)
    target = (30.0 - Q) / (M * R)
    ph.step(30.0, 30.0, TAU)
    assert ph.state.omega_right == pytest.approx(target * (1 - math.exp(-1)), rel=1e-9)
    ph.step(30.0, 30.0, 4 * TAU)
    assert ph.state.omega_right == pytest.approx(target * (1 - math.exp(-5)), rel=1e-9)
    ph.step(0.0, 0.0, TAU)  # braking decays the same way
    assert ph.state.omega_right == pytest.approx(target * (1 - math.exp(-5)) * math.exp(-1), rel=1e-9)


def test_slip_shortens_the_distance_and_noise_is_seeded():
    base = RobotPhysics(open_room(), params(), (0.0, 0.0, 0.0), obstacle_threshold=SIM_OBSTACLE_THRESHOLD)
    slip = RobotPhysics(open_room(), params(slip_pct=10.0), (0.0, 0.0, 0.0), obstacle_threshold=SIM_OBSTACLE_THRESHOLD)
    for ph in (base, slip):
        ph.step(30.0, 30.0, 3.0)
    assert slip.state.x == pytest.approx(0.9 * base.state.x, rel=1e-9)

    def run(seed):
        ph = RobotPhysics(open_room(), params(wheel_speed_noise_pct=5.0), (0.0, 0.0, 0.0), seed=seed, obstacle_threshold=SIM_OBSTACLE_THRESHOLD)
        speeds = []
        for _ in range(2000):  # 10 s, 5.4 m: stays inside the room
            ph.step(30.0, 30.0, 0.005)
            speeds.append(ph.state.v)
        return ph.state.pose, np.array(speeds)

    (p1, s1), (p2, _), (p3, _) = run(3), run(3), run(4)
    assert p1 == p2 and p1 != p3
    v = (30.0 - Q) / M
    ratio = s1[400:] / v  # after the lag; body speed noise = mean of the two wheels' noise
    assert abs(ratio.mean() - 1.0) < 0.03
    assert 0.5 * 0.05 / math.sqrt(2) < ratio.std() < 2.0 * 0.05 / math.sqrt(2)
    assert base.state.y == 0.0 and p1[1] != 0.0  # uneven wheel noise makes it drift sideways


def test_collision_stops_the_robot_and_is_reported():
    grid = open_room(10.0)
    # a wall across the room at x = 2.0 .. 2.2
    c0 = round((2.0 + 5.0) / 0.05)
    grid.data[:, c0:c0 + 4] = 100
    ph = RobotPhysics(grid, params(), (0.0, 0.0, 0.0), obstacle_threshold=SIM_OBSTACLE_THRESHOLD)
    assert ph.contact(margin_m=5.0).clearance_m == pytest.approx(2.0 - 0.38, abs=1e-9)
    hit_any = False
    for _ in range(600):
        hit_any |= ph.step(40.0, 40.0, 0.01)
    assert hit_any
    assert ph.collision_events == 1 and ph.collisions > 100 and ph.in_collision
    ev = ph.last_collision
    assert ev.obstacle_cells > 0 and ev.outside_cells == 0
    front = ph.state.x + 0.38
    v_max_step = 1.1 * 0.005
    assert 2.0 - v_max_step <= front <= 2.0  # stopped just short of the wall, not inside it
    assert ph.state.omega_right == 0.0 and ph.state.v == 0.0  # stalled
    assert not ph.contact().collides
    # backing off is allowed and ends the contact
    ph.step(-30.0, -30.0, 1.0)
    assert ph.state.x < 2.0 - 0.38 - 0.1 and not ph.in_collision and ph.collision_events == 1
    # turning in place next to a wall is checked too (the rear corners swing)
    ph2 = RobotPhysics(grid, params(), (2.0 - 0.40, 0.0, 0.0), obstacle_threshold=SIM_OBSTACLE_THRESHOLD)
    ph2.step(30.0, -30.0, 2.0)
    assert ph2.collision_events == 1 and not ph2.contact().collides


def test_leaving_the_map_is_a_collision():
    data = np.zeros((40, 40), dtype=np.int8)  # 2 m x 2 m, no walls
    ph = RobotPhysics(OccupancyGrid(data, 0.05, (-1.0, -1.0, 0.0)), params(), (0.0, 0.0, 0.0), obstacle_threshold=SIM_OBSTACLE_THRESHOLD)
    ph.step(40.0, 40.0, 3.0)
    assert ph.collision_events == 1 and ph.last_collision.outside_cells > 0
    assert ph.state.x + 0.38 <= 1.0


def test_bad_inputs_are_refused_with_a_clear_error():
    grid = open_room(4.0)
    with pytest.raises(ValueError, match="obstacle cell"):
        RobotPhysics(grid, params(), (1.9, 0.0, 0.0), obstacle_threshold=SIM_OBSTACLE_THRESHOLD)  # the front is in the wall
    ph = RobotPhysics(grid, params(), (0.0, 0.0, 0.0), obstacle_threshold=SIM_OBSTACLE_THRESHOLD)
    with pytest.raises(ValueError, match="duty cycles must be finite"):
        ph.step(float("nan"), 0.0, 0.01)
    with pytest.raises(ValueError, match="dt must be"):
        ph.step(0.0, 0.0, -0.01)
    with pytest.raises(ValueError, match="teleport pose must be finite"):
        ph.teleport((0.0, float("inf"), 0.0))
    with pytest.raises(ValueError, match="axis-aligned"):
        RobotPhysics(OccupancyGrid(grid.data, 0.05, (0.0, 0.0, 0.1)), params(), obstacle_threshold=SIM_OBSTACLE_THRESHOLD)


def _brute_force_contact(occ, ox, oy, res, pose, front, rear, hw, margin, spacing=0.003):
    """Sample the rectangle densely; exact point-to-square distances."""
    x, y, th = pose
    us = np.arange(-rear, front + spacing / 2, spacing)
    vs = np.arange(-hw, hw + spacing / 2, spacing)
    U, V = np.meshgrid(us, vs)
    px = x + np.cos(th) * U - np.sin(th) * V
    py = y + np.sin(th) * U + np.cos(th) * V
    rows, cols = np.nonzero(occ)
    inside = False
    best = margin
    for r, c in zip(rows, cols):
        x0, y0 = ox + c * res, oy + r * res
        ex = np.maximum(np.maximum(x0 - px, 0), px - (x0 + res))
        ey = np.maximum(np.maximum(y0 - py, 0), py - (y0 + res))
        d = np.hypot(ex, ey)
        inside |= bool(((px > x0) & (px < x0 + res) & (py > y0) & (py < y0 + res)).any())
        best = min(best, float(d.min()))
    return inside, best


def test_footprint_contact_kernel_against_brute_force():
    rng = np.random.default_rng(5)
    res = 0.05
    occ = (rng.random((40, 40)) < 0.015).astype(np.uint8)
    ox, oy = -1.0, -1.0
    for _ in range(30):
        pose = (rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(-math.pi, math.pi))
        n_obs, n_out, clear = _footprint_contact_kernel(occ, ox, oy, res, *pose, 0.38, 0.15, 0.23, 0.4)
        assert n_out == 0
        inside, best = _brute_force_contact(occ, ox, oy, res, pose, 0.38, 0.15, 0.23, 0.4)
        if inside:
            assert n_obs > 0 and clear == 0.0
        if n_obs == 0:
            assert not inside
            assert clear == pytest.approx(best, abs=0.0035)
        else:
            assert best < 0.0035  # the sampling can only miss a sliver of overlap
