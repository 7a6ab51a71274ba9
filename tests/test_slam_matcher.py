"""The matcher on synthetic worlds: known offsets, a drive through the seed room without
odometry, turning in place at increasing rates, degenerate scans, the saved map."""

import math
import os

import numpy as np
import pytest

from amrd.config.slam import SlamConfig
from amrd.geometry import compose, wrap_angle
from amrd.maps import load_map, save_map
from amrd.sim.raycast import RayCaster
from amrd.slam import LOST, ScanMatcher

from conftest import SIM_OBSTACLE_THRESHOLD

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SEED_ROOM = os.path.join(REPO, "etc", "maps", "seed_room.yaml")
BEARINGS = np.linspace(-math.pi, math.pi, 1000, endpoint=False)  # ~ the A3 in Sensitivity mode at 15 Hz


@pytest.fixture(scope="module")
def room():
    return RayCaster(load_map(SEED_ROOM).grid, occupied_threshold=SIM_OBSTACLE_THRESHOLD)


def a3_scan(caster, pose, rng, bearings=BEARINGS):
    """A3-like scan: range noise growing with range (sigma 5 mm + 0.5 %), 2 % dropouts,
    no returns beyond 25 m; valid points only, as the driver publishes them."""
    r = caster.scan(pose, bearings, 25.0)
    r = r + rng.normal(0.0, 0.005 + 0.005 * np.where(np.isfinite(r), r, 0.0))
    keep = np.isfinite(r) & (rng.uniform(size=r.shape) > 0.02)
    return r[keep], bearings[keep]


def params(**kw):
    return SlamConfig().replaced(**{"size_cells": 512, **kw})


@pytest.mark.parametrize("resolution_m", [0.05, 0.025])  # the default, and a finer map
def test_recovers_a_known_offset_from_one_scan_pair(room, resolution_m):
    # the seed room's walls lie on cell lines of a 0.05 m map centred on the start: matched
    # against cell centres the optimum would sit 1.6 cm off; the sub-cell surface removes that
    rng = np.random.default_rng(11)
    worst_t = worst_r = 0.0
    for _ in range(12):
        off = (rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2))
        m = ScanMatcher(params(size_cells=int(round(25.6 / resolution_m)), resolution_m=resolution_m,
                               motion_prediction=False))
        m.process(0.0, *a3_scan(room, (0.0, 0.0, 0.0), rng))
        res = m.process(0.1, *a3_scan(room, off, rng))
        assert res.status != LOST
        worst_t = max(worst_t, math.hypot(res.pose[0] - off[0], res.pose[1] - off[1]))
        worst_r = max(worst_r, abs(wrap_angle(res.pose[2] - off[2])))
    print(f"offset recovery at {resolution_m} m: worst {worst_t * 100:.2f} cm, {math.degrees(worst_r):.3f} deg")
    assert worst_t < 0.01 and math.degrees(worst_r) < 0.5


def scripted_path(v=0.4, w=1.2, rate_hz=15.0):
    """A loop around the seed room's central obstacle: straight legs, turns in place at corners."""
    legs = [(0.0, 0.0), (3.8, 0.0), (3.8, 2.9), (0.6, 2.9), (0.6, 0.4)]
    poses = [(0.0, 0.0, 0.0)]
    dt = 1.0 / rate_hz
    x, y, th = poses[0]
    for (x1, y1) in legs[1:]:
        goal_th = math.atan2(y1 - y, x1 - x)
        while abs(wrap_angle(goal_th - th)) > 1e-9:
            d = wrap_angle(goal_th - th)
            th = wrap_angle(th + max(-w * dt, min(w * dt, d)))
            poses.append((x, y, th))
        dist = math.hypot(x1 - x, y1 - y)
        n = int(math.ceil(dist / (v * dt)))
        x0, y0 = x, y
        for k in range(1, n + 1):
            x, y = x0 + (x1 - x0) * k / n, y0 + (y1 - y0) * k / n
            poses.append((x, y, th))
    return poses


@pytest.mark.parametrize("local_map_length_m", [0.0, 4.0])  # against the whole map, against the latest 2-4 m
def test_drive_through_the_seed_room_without_odometry_ends_within_2_percent(room, tmp_path, local_map_length_m):
    rng = np.random.default_rng(5)
    truth = scripted_path()
    m = ScanMatcher(params(local_map_length_m=local_map_length_m))
    m.warm_up()
    travelled = 0.0
    worst = 0.0
    for i, p in enumerate(truth):
        res = m.process(i / 15.0, *a3_scan(room, p, rng))
        assert res.status != LOST, f"lost at scan {i}"
        worst = max(worst, math.hypot(res.pose[0] - p[0], res.pose[1] - p[1]))
        if i:
            travelled += math.hypot(p[0] - truth[i - 1][0], p[1] - truth[i - 1][1])
    end = math.hypot(res.pose[0] - truth[-1][0], res.pose[1] - truth[-1][1])
    print(f"drive: {len(truth)} scans, {travelled:.2f} m, end error {end * 100:.2f} cm "
          f"({100 * end / travelled:.2f} %), worst {worst * 100:.2f} cm, heading {math.degrees(wrap_angle(res.pose[2] - truth[-1][2])):.2f} deg")
    assert end < 0.02 * travelled
    assert abs(wrap_angle(res.pose[2] - truth[-1][2])) < math.radians(2.0)

    # the map of the drive, saved in ROS map_server format, reloads with the walls in place
    yaml_path = save_map(m.map.to_occupancy_grid(), str(tmp_path / "room"))
    loaded = load_map(yaml_path).grid
    assert loaded.resolution == pytest.approx(0.05)
    occ = np.argwhere(loaded.data == 100)
    assert len(occ) > 200
    xs, ys = loaded.cell_to_world(occ[:, 0], occ[:, 1])
    true = room.grid
    tr, tc = true.world_to_cell(xs, ys)
    inside = true.in_bounds(tr, tc)
    # every mapped wall cell lies on (or next to) a true wall: dilate the truth by one cell
    t_occ = true.data >= 50
    dil = t_occ.copy()
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            dil |= np.roll(np.roll(t_occ, dr, 0), dc, 1)
    on_wall = dil[tr[inside], tc[inside]]
    assert inside.all() and on_wall.mean() > 0.97
    r0, c0 = loaded.world_to_cell(0.0, 0.0)
    assert loaded.data[r0, c0] == 0  # the start is free
    ro, co = loaded.world_to_cell(2.1, 1.55)
    assert loaded.data[ro, co] != 0  # the central obstacle is not free


def turn_in_place(room, rate, rng, revolutions=1.25, rate_hz=15.0):
    """Stand still 10 scans, then turn at ``rate`` from one scan to the next (an abrupt start).
    Returns the worst heading error (rad), the worst position error (m), whether a scan was lost."""
    m = ScanMatcher(params())
    th = 0.0
    t = 0.0
    worst_th = worst_xy = 0.0
    lost = False
    n_turn = int(revolutions * 2 * math.pi / (rate / rate_hz))
    for k in range(10 + n_turn):
        if k >= 10:
            th = wrap_angle(th + rate / rate_hz)
        res = m.process(t, *a3_scan(room, (0.0, 0.0, th), rng))
        t += 1.0 / rate_hz
        worst_th = max(worst_th, abs(wrap_angle(res.pose[2] - th)))
        worst_xy = max(worst_xy, math.hypot(res.pose[0], res.pose[1]))
        lost |= res.status == LOST
    return worst_th, worst_xy, lost


def test_turning_in_place_holds_at_least_1_5_rad_s_at_15_hz(room):
    rng = np.random.default_rng(2)
    held = []
    lost_at = None
    for rate in (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 10.0, 12.0, 15.0):
        worst_th, worst_xy, lost = turn_in_place(room, rate, rng)
        ok = worst_th < math.radians(2.0) and worst_xy < 0.05 and not lost
        print(f"turn {rate:4.1f} rad/s ({math.degrees(rate / 15):.1f} deg/scan): worst heading error "
              f"{math.degrees(worst_th):.2f} deg, position {worst_xy * 100:.1f} cm, lost {lost} -> {'holds' if ok else 'LOSES TRACK'}")
        if ok and lost_at is None:
            held.append(rate)
        elif not ok and lost_at is None:
            lost_at = rate
    print(f"turning in place at 15 Hz: holds up to {max(held) if held else 0:.1f} rad/s; loses track at "
          f"{lost_at if lost_at is not None else '> 15'} rad/s")
    assert held and max(held) >= 1.5


def corridor_scan(pose, bearings, half_width=1.0):
    """Two infinite parallel walls y = +-half_width (world), seen from ``pose``."""
    x, y, th = pose
    a = bearings + th
    s = np.sin(a)
    with np.errstate(divide="ignore"):
        r = np.where(s > 1e-9, (half_width - y) / s, np.where(s < -1e-9, (-half_width - y) / s, np.inf))
    r[r > 25.0] = np.inf
    keep = np.isfinite(r)
    return r[keep], bearings[keep]


def test_a_non_finite_pose_is_never_returned_on_degenerate_scans():
    m = ScanMatcher(params())
    bear = np.linspace(-math.pi, math.pi, 720, endpoint=False)
    t = 0.0
    results = []
    # a corridor: translation along it is not observable
    for k in range(30):
        results.append(m.process(t, *corridor_scan((0.05 * k, 0.0, 0.0), bear)))
        t += 0.1
    assert abs(results[-1].pose[1]) < 0.05 and abs(results[-1].pose[2]) < 0.02  # what is observable holds
    cov = results[-1].covariance
    print(f"corridor: pose {np.round(results[-1].pose, 3)}, condition {results[-1].condition:.3f}, "
          f"variances {np.diag(cov)}")
    assert cov[0, 0] > 3 * cov[1, 1]  # the covariance says which direction is weakly known
    # empty scans, a scan of one range everywhere (a round room: rotation unobservable),
    # NaN and inf ranges, a single point, ranges below the minimum
    weird = [
        (np.array([]), np.array([])),
        (np.full(720, 2.0), bear),
        (np.full(720, np.nan), bear),
        (np.full(720, np.inf), bear),
        (np.array([1.0]), np.array([0.3])),
        (np.full(720, 0.05), bear),
    ]
    for rng_, ang in weird * 3:
        res = m.process(t, rng_, ang)
        t += 0.1
        results.append(res)
    fresh = ScanMatcher(params())
    for rng_, ang in weird:
        results.append(fresh.process(t, rng_, ang))
        t += 0.1
    for r in results:
        assert all(math.isfinite(v) for v in r.pose), r
        assert np.all(np.isfinite(r.covariance)), r
    assert m.lost_scans > 0 and fresh.lost_scans > 0  # empty and all-invalid scans are reported as lost


def test_bad_input_names_the_problem():
    m = ScanMatcher(params())
    with pytest.raises(ValueError, match="ranges but"):
        m.process(0.0, np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match="stamp"):
        m.process(float("nan"), np.ones(3), np.ones(3))
    m.process(1.0, np.ones(3), np.zeros(3))
    with pytest.raises(ValueError, match="earlier"):
        m.process(0.5, np.ones(3), np.zeros(3))
    with pytest.raises(ValueError, match="iterations_per_level"):
        SlamConfig(levels=2, iterations_per_level=[5, 5, 5])
    with pytest.raises(ValueError, match="laser_pose"):
        ScanMatcher(params(), laser_pose=(0.0, float("nan"), 0.0))


def test_odometry_prior_is_used_and_bad_odometry_is_ignored(room):
    rng = np.random.default_rng(9)
    m = ScanMatcher(params())
    odom = (10.0, -3.0, 1.0)  # any fixed frame: only the increments count
    m.process(0.0, *a3_scan(room, (0.0, 0.0, 0.0), rng), odom=odom)
    # a jump the constant-velocity model cannot predict (0.5 rad in one scan), told by odometry
    truth = (0.05, 0.0, 0.5)
    res = m.process(0.1, *a3_scan(room, truth, rng), odom=compose(odom, truth))
    assert res.status != LOST and not res.recovery_tried
    assert abs(wrap_angle(res.pose[2] - 0.5)) < math.radians(0.5)
    # unusable odometry: the scan is matched with the motion model instead, never a NaN pose
    res = m.process(0.2, *a3_scan(room, truth, rng), odom=(float("nan"), 0.0, 0.0))
    assert all(math.isfinite(v) for v in res.pose) and abs(wrap_angle(res.pose[2] - 0.5)) < math.radians(1.0)


def test_recovery_after_an_unpredicted_jump(room):
    """No odometry, a 0.45 rad + 0.3 m jump between two scans (a dropped batch of scans):
    Gauss-Newton alone leaves its basin; the correlative search brings it back."""
    rng = np.random.default_rng(4)
    m = ScanMatcher(params())
    for k in range(5):
        m.process(0.1 * k, *a3_scan(room, (0.0, 0.0, 0.0), rng))
    truth = (0.3, 0.1, 0.45)
    res = m.process(0.5, *a3_scan(room, truth, rng))
    assert res.status != LOST
    assert math.hypot(res.pose[0] - truth[0], res.pose[1] - truth[1]) < 0.03
    assert abs(wrap_angle(res.pose[2] - truth[2])) < math.radians(1.0)


def test_a_match_farther_than_the_robot_can_move_is_kept_and_reported_as_a_recovery(room):
    """At rest, a scan 0.4 m on 0.1 s later: Gauss-Newton follows it (the room's walls are clear),
    but no motion of the robot explains it (bound: max_correction_m 0.3 + 0.3 m/s x 0.1 s +
    1 m/s^2 x 0.1^2 / 2 = 0.335 m). The pose is the match's, reported as a recovery with a
    covariance that covers the correction (a back end takes the step as unknown); 0.3 m is
    tracking."""
    from amrd.slam.matcher import RECOVERED, TRACKING

    for dx, status, jumps in ((0.3, TRACKING, 0), (0.4, RECOVERED, 1)):
        rng = np.random.default_rng(4)
        m = ScanMatcher(params())
        for k in range(5):
            m.process(0.1 * k, *a3_scan(room, (1.0, 1.0, 0.0), rng))
        assert m._correction_bound(0.1) == pytest.approx(0.335)
        res = m.process(0.5, *a3_scan(room, (1.0 + dx, 1.0, 0.0), rng))
        assert (res.status, m.jumps, res.recovery_tried) == (status, jumps, False)
        assert math.hypot(res.pose[0] - dx, res.pose[1]) < 0.02  # the match, either way
        assert (res.covariance[0, 0] > 0.8 * dx * dx) == (status == RECOVERED)


def test_corridor_step_stays_at_the_prediction_along_the_unconstrained_direction():
    """In a corridor the Gauss-Newton step is solved in the constrained subspace: the pose along
    the corridor stays where the prediction put it, across it the walls pull it into place."""
    from amrd.slam import kernels

    bear = np.linspace(-math.pi, math.pi, 720, endpoint=False)
    m = ScanMatcher(params(motion_prediction=False))
    m.process(0.0, *corridor_scan((0.0, 0.0, 0.0), bear))
    pts = np.ascontiguousarray(m._pts)
    n = m.process(0.1, *corridor_scan((0.0, 0.0, 0.0), bear)).n_points
    start = np.array([0.137, 0.04, 0.01])  # off along the corridor, across it and in heading
    pose = np.zeros(3)
    stats = np.zeros(kernels.ST_LEN)
    it = np.array([5, 5, 10], dtype=np.int64)
    g = m.map
    kernels.match_levels(g.values, g.hit_means, g.origin[0], g.origin[1], g.finest.resolution, pts, n, start, 4.0, 4.0, it, 2,
                         3.0, 0.2, 0.01, 0.01, 0.0, 0.1, pose, stats)
    h = stats[:9].reshape(3, 3)[:2, :2]
    ev = np.linalg.eigvalsh(h)
    ratio = ev[0] / ev[1]
    assert ratio < 0.3  # weak along the corridor (only the quantised wall cells and the far ends hold x)
    kernels.match_levels(g.values, g.hit_means, g.origin[0], g.origin[1], g.finest.resolution, pts, n, start, 4.0, 4.0, it, 2,
                         3.0, 0.2, 0.01, 0.01, 2 * ratio, 0.1, pose, stats)
    held = abs(pose[0] - start[0])
    assert held < 0.005  # (the weak eigenvector is a little off x: the quantised walls)
    assert abs(pose[1]) < 0.5 * start[1] and abs(pose[2]) < math.radians(0.5)  # pulled towards the walls
    # with the subspace step switched off the step follows the weak information along the corridor
    # (here the quantised wall cells of the same scan, which lead back to x = 0; in a real corridor
    # the drift of the map): the test shows which of the two the kernel does, not which is better
    kernels.match_levels(g.values, g.hit_means, g.origin[0], g.origin[1], g.finest.resolution, pts, n, start, 4.0, 4.0, it, 2,
                         3.0, 0.2, 0.01, 0.01, 0.0, 0.1, pose, stats)
    slid = abs(pose[0] - start[0])
    print(f"corridor: along-corridor move {held * 100:.2f} cm with the subspace step, {slid * 100:.2f} cm without")
    assert slid > 3 * held and slid > 0.01


def test_velocity_model_is_a_differential_drive_with_bounded_speed():
    """The constant-velocity model takes no sideways velocity and never more than the limits,
    so one wrong match cannot launch the next predictions."""
    p = params(max_speed_mps=1.0, max_turn_radps=2.0)
    m = ScanMatcher(p)
    assert m._measured_velocity((0.5, 0.5, 0.0), 0.1) == pytest.approx((1.0, 0.0, 0.0))  # 5 m/s clamped, no vy
    assert m._measured_velocity((0.0, 0.0, 1.0), 0.1)[2] == pytest.approx(2.0)
    vx, vy, w = m._measured_velocity((0.05 * math.cos(0.05), 0.05 * math.sin(0.05), 0.1), 0.1)
    assert (vx, vy, w) == pytest.approx((0.5, 0.0, 1.0))  # an arc: speed along the chord
    free = ScanMatcher(params(nonholonomic_prediction=False, max_speed_mps=10.0))
    assert free._measured_velocity((0.1, 0.2, 0.0), 0.1) == pytest.approx((1.0, 2.0, 0.0))


def test_lost_for_long_resumes_mapping_instead_of_staying_lost(room):
    """A lost matcher does not map, so a robot that left the mapped area while lost would stay
    lost for good; after lost_remap_s it maps again from its best estimate and then tracks."""
    rng = np.random.default_rng(3)
    bear = np.linspace(-math.pi, math.pi, 720, endpoint=False)
    m = ScanMatcher(params(lost_remap_s=1.0))
    for k in range(3):
        m.process(0.1 * k, *a3_scan(room, (0.0, 0.0, 0.0), rng))
    other = (np.full(720, 4.0) + 0.3 * np.cos(5 * bear), bear)  # nothing like the room
    statuses = [m.process(0.3 + 0.1 * k, *other) for k in range(20)]
    first_ok = next(i for i, r in enumerate(statuses) if r.status != LOST)
    assert statuses[0].status == LOST and 8 <= first_ok <= 11  # ~1 s of lost scans, then mapping again
    assert statuses[first_ok].map_updated and m.remaps == 1
    assert all(r.status != LOST for r in statuses[first_ok:])
    never = ScanMatcher(params(lost_remap_s=0.0))
    for k in range(3):
        never.process(0.1 * k, *a3_scan(room, (0.0, 0.0, 0.0), rng))
    assert all(never.process(0.3 + 0.1 * k, *other).status == LOST for k in range(20))




def test_match_support_sorts_endpoints_by_what_the_map_can_say():
    """On walls, contradicted (in mapped free space, or behind a known wall the beam would have
    crossed) and unseen (no ray has been there)."""
    from amrd.slam import kernels

    value = np.zeros((100, 100), dtype=np.float32)
    marks = np.zeros((100, 100), dtype=np.int32)
    marks[40:60, 10:50] = 1  # observed free floor, x 0.5 .. 2.5 m, y 2 .. 3 m (0.05 m cells)
    value[40:60, 50] = 0.9  # a wall at x = 2.5 m
    marks[40:60, 50] = 1
    pts = np.array([[2.0, 0.0],  # on the wall (laser at x = 0.5 m, y = 2.5 m)
                    [1.0, 0.0],  # in the observed free floor: contradicted
                    [3.5, 0.0],  # 1 m behind the wall, its beam crosses it: contradicted
                    [0.0, 1.5],  # off to the side, nothing observed: unseen
                    [9.0, 0.0]])  # outside the grid: unseen
    out = np.zeros(3)
    kernels.match_support(value, marks, 0.0, 0.0, 0.05, pts, len(pts), 0.5, 2.5, 0.0, 0.0, 0.0, out)
    assert out.tolist() == [1.0, 2.0, 2.0]


def test_a_recovery_is_the_motion_found_so_the_next_scan_is_predicted(room):
    """No odometry, scans 0.5 s apart (a decimated log): from rest the robot turns in place at
    2 rad/s (1 rad a scan, beyond Gauss-Newton's basin and the pre-search's window). The recovery
    search finds it; the motion it found becomes the velocity (bounded by the robot's angular
    acceleration over the time), so the next scans are predicted and tracked: one recovery,
    not one every scan (as when a recovery was taken as no motion: six of six). Then it stops,
    and the turn rate that led into the stop is not predicted again."""
    from amrd.slam.matcher import RECOVERED, TRACKING

    rng = np.random.default_rng(5)
    m = ScanMatcher(params())
    th, t = 0.0, 0.0
    for _ in range(4):
        m.process(t, *a3_scan(room, (0.0, 0.0, th), rng))
        t += 0.5
    turning = []
    for _ in range(6):
        th = wrap_angle(th + 1.0)
        res = m.process(t, *a3_scan(room, (0.0, 0.0, th), rng))
        turning.append(res.status)
        t += 0.5
        assert res.ok and abs(wrap_angle(res.pose[2] - th)) < math.radians(1.0)
    stopped = []
    for _ in range(5):
        res = m.process(t, *a3_scan(room, (0.0, 0.0, th), rng))
        stopped.append(res.status)
        t += 0.5
        assert res.ok and abs(wrap_angle(res.pose[2] - th)) < math.radians(1.0)
    print(f"turning: {turning}; stopped: {stopped}, turn rate {m.velocity[2]:.2f} rad/s")
    assert turning.count(RECOVERED) == 1 and turning[0] == RECOVERED
    assert stopped[-1] == TRACKING and abs(m.velocity[2]) < 0.2


def test_the_velocity_changes_no_faster_than_the_robot_accelerates():
    """A match that implies a speed the robot cannot reach from its estimate in the time (a
    slide along a corridor, onto space mapped before) becomes velocity only up to it."""
    m = ScanMatcher(params(max_accel_mps2=1.0, max_angular_accel_radps2=5.0))
    m.velocity = (0.7, 0.0, 0.1)
    assert m._reachable((-0.5, 0.3, -2.0), 0.2) == pytest.approx((0.5, 0.2, -0.9))
    assert m._reachable((0.75, 0.0, 0.3), 0.2) == pytest.approx((0.75, 0.0, 0.3))  # within reach: as measured
    free = ScanMatcher(params(max_accel_mps2=0.0, max_angular_accel_radps2=0.0))
    free.velocity = (0.7, 0.0, 0.1)
    assert free._reachable((-0.5, 0.3, -2.0), 0.2) == pytest.approx((-0.5, 0.3, -2.0))


def test_a_step_across_a_gap_in_the_log_counts_for_one_period_in_the_per_scan_model():
    """Scans about 0.5 s apart, then one 3 s after the last (scans not recorded: ACES scan 2945,
    an 83 deg turn in the gap): repeated by the per-scan model as it was, that turn would be
    predicted again at the next scan; it counts for its share of one period."""
    m = ScanMatcher(params())
    m.per_scan_prediction = True
    m._times.extend([0.5] * 10)
    m._step, m._step_s = (0.0, 0.0, -1.45), 3.0
    pred, _v = m._predict(0.5, None)
    assert pred[2] == pytest.approx(-1.45 * 0.5 / 3.0)
    m._step_s = 0.6  # a scan a little late is one scan
    pred, _v = m._predict(0.5, None)
    assert pred[2] == pytest.approx(-1.45)
