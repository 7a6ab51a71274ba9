"""The blocked wait's "same obstacle" rule on hand-made layer points, and the points
``path_blockers`` names."""

import math

import numpy as np

from amrd.navigation.blockers import BlockerClock, RecedingEdge, moved_off, near_edge
from amrd.planning.obstacles import path_blocked, path_blockers


def disc(cx, cy, r=0.25, step=0.05):
    xs, ys = np.meshgrid(np.arange(cx - r, cx + r + 1e-9, step), np.arange(cy - r, cy + r + 1e-9, step))
    keep = np.hypot(xs - cx, ys - cy) <= r
    return np.column_stack([xs[keep], ys[keep]])


def test_moved_off_tells_a_moved_person_from_one_standing_or_a_jittering_edge():
    person = disc(1.0, 0.0)
    assert not moved_off(person, person, 0.15)
    assert not moved_off(person, person + [0.05, 0.0], 0.15)     # one cell of jitter
    assert not moved_off(person, disc(1.0, 0.3), 0.15)           # half a body on: still overlapping
    assert moved_off(person, disc(1.0, 0.75), 0.15)              # walked on past its own width
    assert moved_off(person, disc(2.0, 0.0), 0.15)               # another one, elsewhere on the path
    wall_edge = np.column_stack([np.full(10, 1.5), np.linspace(-0.25, 0.2, 10)])
    assert not moved_off(wall_edge, wall_edge[::3], 0.15)        # only part of the edge marked again
    assert not moved_off(np.zeros((0, 2)), person, 0.15) and not moved_off(person, np.zeros((0, 2)), 0.15)


def test_blocker_clock_restarts_only_for_another_obstacle():
    c = BlockerClock(0.15)
    assert not c.running and c.elapsed(5.0) == 0.0 and not c.observe(5.0, disc(1.0, 0.0))
    c.start(10.0, disc(1.0, 0.0))
    c.start(11.0, disc(3.0, 0.0))                                # already running: kept
    assert c.since == 10.0
    assert not c.observe(12.0, disc(1.02, 0.0)) and c.elapsed(14.0) == 4.0
    assert c.observe(15.0, disc(1.0, 1.0)) and c.since == 15.0 and c.restarts == 1
    assert not c.observe(16.0, disc(1.0, 1.0)) and c.elapsed(18.0) == 3.0
    c.stop()
    assert not c.running
    c.start(20.0, np.zeros((0, 2)))                              # nothing seen on the path ahead yet
    assert not c.observe(21.0, disc(1.0, 0.0)) and c.since == 20.0  # the first seen becomes the reference
    assert c.observe(22.0, disc(2.0, 0.0)) and c.since == 22.0


def test_path_blockers_names_the_points_in_the_way_and_agrees_with_path_blocked():
    path = np.column_stack([np.linspace(0, 3, 31), np.zeros(31)])
    fp = dict(footprint=(0.38, 0.15, 0.23), margin_m=0.05, lookahead_m=1.5, robot_xy=(0.0, 0.0))
    beside = np.array([[1.0, 0.6], [1.2, -0.7]])                  # off the footprint's sweep
    far = np.array([[2.5, 0.0]])                                  # beyond the look-ahead
    person = disc(1.0, 0.1, r=0.2)
    hit, pts = path_blockers(path, 0, np.vstack([beside, far, person]), **fp)
    assert hit == path_blocked(path, 0, np.vstack([beside, far, person]), **fp) and hit is not None
    assert 0 < len(pts) <= len(person)
    assert np.all(np.abs(pts[:, 1]) <= 0.23 + 0.05 + 1e-9) and np.all(pts[:, 0] < 2.0)
    hit, pts = path_blockers(path, 0, np.vstack([beside, far]), **fp)
    assert hit is None and pts.shape == (0, 2)


def test_receding_edge_follows_someone_walking_away_and_starts_over_on_another():
    pts = np.array([[2.0, 0.3], [1.6, -0.1], [1.9, 0.0]])
    assert np.allclose(near_edge((1.0, 0.0), 0.0, pts), [1.6, -0.1])       # the nearest along the path
    assert np.allclose(near_edge((1.0, 0.0), math.pi, pts), [2.0, 0.3])    # facing the other way
    e = RecedingEdge(window_s=1.0)
    speeds = [e.observe(0.2 * k, np.array([1.0 + 0.16 * k, 0.02 * (-1) ** k]), 0.0) for k in range(8)]
    assert all(v is None for v in speeds[:5])                               # not watched a whole window yet
    assert all(abs(v - 0.8) < 0.05 for v in speeds[5:]), speeds            # walking away at 0.8 m/s
    assert e.observe(1.6, np.array([1.3, 0.0]), 0.0) is None                # 0.8 m nearer in 0.2 s: someone else
    e.clear()
    coming = [e.observe(0.2 * k, np.array([3.0 - 0.1 * k, 0.0]), 0.0) for k in range(7)]
    assert coming[-1] is not None and coming[-1] < 0                        # coming at the robot
