"""Path tracker (seed §5.4): first point not within T, stop at the final point, look-ahead mode."""

import math

import numpy as np
import pytest

from amrd.config.nav import TrackerConfig
from amrd.control import PathTracker, TrackerError, control_command


def tracker(threshold_m, **changes) -> PathTracker:
    """A tracker of the ``tracker`` section with T = ``threshold_m`` and ``changes`` (validated)."""
    return PathTracker(TrackerConfig().replaced(threshold_m=threshold_m, **changes))


def straight(n=11, step=0.25):
    return np.column_stack([np.arange(n) * step, np.zeros(n)])


@pytest.mark.parametrize("T", [0.15, 0.25, 0.35, 0.45])
def test_seed_rule_target_is_first_point_not_within_T(T):
    tr = tracker(T, goal_tolerance_m=0.1)
    pts = straight()
    tr.set_path(pts)
    for x in np.linspace(0.0, 2.4, 49):
        out = tr.update(float(x), 0.02)
        within = [i for i in range(len(pts)) if math.hypot(pts[i, 0] - x, pts[i, 1] - 0.02) < T]
        # every point before the target was within T at some time; the target itself is not now
        assert math.hypot(out.target[0] - x, out.target[1] - 0.02) >= T or out.final
        assert out.index >= (max(within) + 1 if within and max(within) < len(pts) - 1 else out.index)
        assert out.target == (pts[out.index, 0], pts[out.index, 1])
        assert not out.reached
    assert tr.index == len(pts) - 1


def test_final_point_stops_and_latches_reached():
    tr = tracker(0.25, goal_tolerance_m=0.15)
    tr.set_path(straight(5))  # end at (1.0, 0)
    for x in np.arange(0.0, 0.81, 0.05):
        assert not tr.update(float(x), 0.0).reached
    out = tr.update(0.9, 0.0)  # 0.1 from the end, the end is the target
    assert out.final and out.reached and out.distance_left_m == 0.0
    assert not tr.active
    # drifting away after arrival does not restart the path (PRB stays 0)
    assert tr.update(0.5, 0.0).reached


def test_passing_near_the_end_early_does_not_stop():
    # a U-shaped path whose end is close to an early point
    pts = np.array([[0, 0], [1, 0], [2, 0], [2, 1], [1, 1], [0.05, 0.1]])
    tr = tracker(0.25, goal_tolerance_m=0.2)
    tr.set_path(pts)
    out = tr.update(0.0, 0.0)
    assert not out.reached and out.index == 1


def test_seed_rule_is_sequential_a_skipped_point_is_still_the_target():
    # the seed's rule literally: a point the robot never came within T of stays the target
    tr = tracker(0.25)
    tr.set_path(straight())
    tr.update(0.0, 0.0)
    assert tr.update(0.9, 0.0).index == 1


def test_the_robot_is_never_steered_at_points_already_passed():
    tr = tracker(0.25)
    tr.set_path(straight())
    for x in np.arange(0.0, 1.01, 0.05):
        tr.update(float(x), 0.0)
    i = tr.index
    assert i == 5
    out = tr.update(0.0, 0.0)  # the pose jumps back: the index does not go back
    assert out.index == i


def test_distance_left_along_the_path():
    tr = tracker(0.2)
    tr.set_path(np.array([[0, 0], [1, 0], [1, 1]]))
    out = tr.update(0.0, 0.0)
    assert out.index == 1 and out.distance_left_m == pytest.approx(2.0)


def test_lookahead_carrot_slides_along_the_path():
    tr = tracker(0.25, mode="lookahead", lookahead_m=0.5, goal_tolerance_m=0.1)
    tr.set_path(np.array([[0, 0], [2, 0], [2, 2]]))
    out = tr.update(0.3, 0.1)
    assert out.target == pytest.approx((0.8, 0.0))
    out = tr.update(1.8, -0.05)
    assert out.target == pytest.approx((2.0, 0.3))  # around the corner
    assert out.distance_left_m == pytest.approx(0.05 + 0.2 + 2.0)
    out = tr.update(2.0, 1.7)
    assert out.final and out.target == pytest.approx((2.0, 2.0)) and not out.reached
    assert tr.update(2.0, 1.95).reached


def test_lookahead_progress_is_monotone_on_a_path_crossing_itself():
    # a loop: the robot at the crossing must keep the later part, not jump back to the start
    pts = np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, -1]])
    tr = tracker(0.25, mode="lookahead", lookahead_m=0.3)
    tr.set_path(pts)
    for x, y in [(0.5, 0), (1.5, 0), (2, 0.5), (1.5, 1), (1, 0.5)]:
        tr.update(x, y)
    out = tr.update(1.0, 0.0)  # at the crossing point of segments 0 and 3
    assert out.target == pytest.approx((1.0, -0.3))


def test_lookahead_gives_smoother_steering_than_the_seed_rule():
    """Drive a unicycle along an L path with both modes; the look-ahead omega changes less."""
    pts = np.array([[0, 0], [1.0, 0], [2.0, 0], [2.0, 1.0], [2.0, 2.0]])
    roughness = {}
    for mode in ("seed", "lookahead"):
        tr = tracker(0.25, mode=mode, lookahead_m=0.4, goal_tolerance_m=0.1)
        tr.set_path(pts)
        x = y = th = 0.0
        ws = []
        for _ in range(3000):
            out = tr.update(x, y)
            if out.reached:
                break
            v, w = control_command((x, y, th), out.target, 0.3, 0.55, 0.5, 1.5)
            v = max(v, 0.15)  # the dc_min floor keeps the robot moving
            ws.append(w)
            x += v * math.cos(th) * 0.05
            y += v * math.sin(th) * 0.05
            th += w * 0.05
        assert out.reached, mode
        roughness[mode] = float(np.max(np.abs(np.diff(ws))))
    assert roughness["lookahead"] < roughness["seed"]


def test_bad_paths_and_poses():
    tr = tracker(0.2)
    assert tr.update(0.0, 0.0) is None
    with pytest.raises(TrackerError, match="shape"):
        tr.set_path(np.zeros((3, 3)))
    with pytest.raises(TrackerError, match="finite"):
        tr.set_path(np.array([[0.0, np.nan]]))
    tr.set_path(straight(3))
    with pytest.raises(TrackerError, match="finite"):
        tr.update(float("nan"), 0.0)
