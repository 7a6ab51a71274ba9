"""The seed-§6.3 figures against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from amrd.experiment import metrics as m


# ---- paths -----------------------------------------------------------------------------------
def test_path_length_hand_computed():
    assert m.path_length([[0, 0], [3, 4], [3, 5]]) == pytest.approx(6.0)
    assert m.path_length([[1, 1]]) == 0.0


def test_point_to_polyline_uses_segments_not_vertices():
    poly = [[0, 0], [2, 0], [2, 2]]
    d = m.point_to_polyline_distances([[1, 1], [3, 1], [-1, 0], [3, 3], [1, 0]], poly)
    np.testing.assert_allclose(d, [1.0, 1.0, 1.0, math.sqrt(2), 0.0])
    # a point on the path between two vertices 0.25 m apart: 0 here, 0.125 by closest vertex
    assert m.point_to_polyline_distances([[0.125, 0.0]], [[0, 0], [0.25, 0]])[0] == pytest.approx(0.0)
    # single-point polyline, and duplicated vertices
    assert m.point_to_polyline_distances([[3, 4]], [[0, 0]])[0] == pytest.approx(5.0)
    assert m.point_to_polyline_distances([[1, 1]], [[0, 0], [0, 0], [2, 0]])[0] == pytest.approx(1.0)


def test_resample_polyline_spacing_and_ends():
    r = m.resample_polyline([[0, 0], [1, 0], [1, 0.5]], 0.5)
    np.testing.assert_allclose(r, [[0, 0], [0.5, 0], [1, 0], [1, 0.5]])
    r = m.resample_polyline([[0, 0], [0.7, 0]], 0.5)
    np.testing.assert_allclose(r, [[0, 0], [0.5, 0], [0.7, 0]])
    np.testing.assert_allclose(m.resample_polyline([[2, 2], [2, 2]], 0.1), [[2, 2]])


def test_path_rmse_parallel_offset_and_ramp():
    a = np.column_stack([np.linspace(0, 1, 7), np.full(7, 0.1)])
    b = [[0, 0], [1, 0]]
    assert m.path_rmse(a, b) == pytest.approx(0.1)
    # A: x = 0, y from 0 to 1; B: the origin. Resampled every 0.05 m: y_k = 0.05 k, k = 0..20
    # RMSE = sqrt(0.05^2 * sum k^2 / 21) = sqrt(0.0025 * 2870 / 21)
    got = m.path_rmse([[0, 0], [0, 1]], [[0, 0]], spacing_m=0.05)
    assert got == pytest.approx(math.sqrt(0.0025 * 2870 / 21))


def test_path_rmse_is_a_mean_over_length_not_time():
    # the robot stands 100 samples at the far (1 m off) end: time-weighted it would be ~1
    a = np.array([[0, 0], [1, 0]] + [[1, 1]] * 100, dtype=float)
    b = [[0, 0], [1, 0]]
    moving_only = m.path_rmse([[0, 0], [1, 0], [1, 1]], b)
    assert m.path_rmse(a, b) == pytest.approx(moving_only)


def test_keypoint_errors_reproduce_the_seed_procedure():
    ideal = [[0, 0], [1, 0], [2, 0]]
    measured = [[0, 0.1], [0.5, 0.2], [1.0, 0.2], [2.0, -0.1]]
    amcl = [[0, 0.0], [1.0, 0.3], [2.1, 0.0]]
    k = m.keypoint_errors(ideal, measured, amcl)
    np.testing.assert_allclose(k.measured_ideal, [0.1, 0.2, 0.1])
    np.testing.assert_allclose(k.amcl_ideal, [0.0, 0.3, 0.1])
    np.testing.assert_allclose(k.measured_amcl, [0.1, 0.1, math.hypot(0.1, 0.1)])
    np.testing.assert_array_equal(k.amcl_index, [0, 1, 2])
    assert k.rmse()["measured_ideal"] == pytest.approx(math.sqrt((0.01 + 0.04 + 0.01) / 3))


def test_path_inputs_are_checked():
    with pytest.raises(m.MetricsError, match="points: expected an N x 2"):
        m.path_length([1, 2, 3])
    with pytest.raises(m.MetricsError, match="polyline: contains NaN"):
        m.point_to_polyline_distances([[0, 0]], [[0, 0], [np.nan, 1]])
    with pytest.raises(m.MetricsError, match="spacing_m"):
        m.resample_polyline([[0, 0], [1, 0]], 0.0)


# ---- time and localization -------------------------------------------------------------------
def test_travel_time_first_to_last_non_zero_duty_cycle():
    t = [0, 1, 2, 3, 4, 5, 6]
    r = [0, 0, 20, 25, -18, 0, 0]
    l = [0, 0, 20, 0, 18, 0, 0]
    assert m.travel_time(t, r, l) == pytest.approx(2.0)
    # a disabled command (safety stop) does not count as motion
    assert m.travel_time(t, r, l, enabled=[1, 1, 1, 1, 0, 1, 1]) == pytest.approx(1.0)
    assert math.isnan(m.travel_time(t, [0] * 7, [0] * 7))
    with pytest.raises(m.MetricsError, match="dc_right/dc_left"):
        m.travel_time(t, r, l[:3])
    with pytest.raises(m.MetricsError, match="non-decreasing"):
        m.travel_time([0, 2, 1], [1, 1, 1], [1, 1, 1])


def test_localization_error_at_matching_stamps():
    t_truth = [0.0, 2.0]
    truth = [[0, 0], [2, 0]]
    err = m.localization_errors([1.0, 2.0, 3.0], [[1, 1], [2, 0.5], [5, 5]], t_truth, truth)
    np.testing.assert_allclose(err[:2], [1.0, 0.5])
    assert math.isnan(err[2])  # outside the truth's span: not extrapolated
    assert m.mean_localization_error([1.0, 2.0, 3.0], [[1, 1], [2, 0.5], [5, 5]], t_truth, truth) == pytest.approx(0.75)


# ---- covariance ellipses ---------------------------------------------------------------------
def test_covariance_ellipse_axes_and_angle():
    e = m.covariance_ellipses(np.diag([4.0, 1.0, 0.3]))[0]
    assert e[0] == pytest.approx(math.sqrt(5.991464547 * 4))
    assert e[1] == pytest.approx(math.sqrt(5.991464547))
    assert math.sin(e[2]) == pytest.approx(0.0, abs=1e-12)
    a = math.radians(30)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    e = m.covariance_ellipses(rot @ np.diag([4.0, 1.0]) @ rot.T)[0]
    assert math.tan(e[2]) == pytest.approx(math.tan(a))
    with pytest.raises(m.MetricsError, match="not symmetric"):
        m.covariance_ellipses([[1.0, 0.5], [0.0, 1.0]])
    with pytest.raises(m.MetricsError, match="positive semi-definite"):
        m.covariance_ellipses(np.diag([1.0, -1.0]))


def test_inside_ellipses_chi_square_boundary_and_degenerate():
    cov = np.stack([np.eye(2)] * 2)
    # Mahalanobis^2: 5 <= 5.991 inside; 6.25 outside
    np.testing.assert_array_equal(m.inside_ellipses([[2, 1], [2, 1.5]], cov), [True, False])
    deg = np.stack([np.diag([1.0, 0.0])] * 2)
    np.testing.assert_array_equal(m.inside_ellipses([[1, 0], [0, 0.1]], deg), [True, False])


def test_share_of_truth_inside_ellipses():
    t_truth = [0.0, 10.0]
    truth = [[0, 0], [10, 0]]
    t = [1.0, 2.0, 3.0, 4.0]
    est = [[1, 0.5], [2, 3.0], [3, 0], [4, -2.0]]
    cov = np.stack([np.eye(3)] * 4)
    # errors 0.5, 3.0, 0.0, 2.0 -> Mahalanobis^2 0.25, 9, 0, 4 -> 3 of 4 inside
    assert m.share_inside_ellipses(t, est, cov, t_truth, truth) == pytest.approx(0.75)


# ---- mapping ---------------------------------------------------------------------------------
def _room(h=20, w=30, block=True):
    g = np.full((h, w), -1, dtype=np.int8)
    g[2:-2, 2:-2] = 100
    g[4:-4, 4:-4] = 0
    if block:
        g[8:13, 12:17] = 100  # a solid 5 x 5 block: only its 16 boundary cells are visible
    return g


def test_visible_occupied_excludes_the_inside_of_solid_blocks():
    g = np.zeros((9, 9), dtype=np.int8)
    g[2:7, 2:7] = 100
    vis = m.visible_occupied(g >= 65, g == 0)
    assert vis.sum() == 16 and not vis[4, 4]


def test_map_match_identity_shift_and_trivial_maps():
    g = _room()
    res = 0.05
    true_origin = (-0.5, -0.3, 0.0)
    # built map in the start-pose frame: start = (-0.5, -0.3, 0), built origin at (0, 0)
    same = m.map_match(g, res, true_origin, g, res, (0.0, 0.0, 0.0), start_pose=(-0.5, -0.3, 0.0))
    assert same.recall == pytest.approx(1.0) and same.precision == pytest.approx(1.0)
    # misaligned by 3 cells diagonally: most wall cells miss
    off = m.map_match(g, res, true_origin, g, res, (3 * res, 3 * res, 0.0), start_pose=(-0.5, -0.3, 0.0))
    assert off.recall < 0.3 and off.precision < 0.3
    # a 1-cell misalignment is within the tolerance
    one = m.map_match(g, res, true_origin, g, res, (res, 0.0, 0.0), start_pose=(-0.5, -0.3, 0.0))
    assert one.recall == pytest.approx(1.0)
    empty = m.map_match(g, res, true_origin, np.zeros_like(g), res, (0, 0, 0), start_pose=(-0.5, -0.3, 0.0))
    assert empty.recall == 0.0 and empty.built_cells == 0
    full = m.map_match(g, res, true_origin, np.full_like(g, 100), res, (0, 0, 0), start_pose=(-0.5, -0.3, 0.0))
    assert full.recall == pytest.approx(1.0) and full.precision < 0.7


def test_map_match_rotated_start_pose():
    # start pose rotated by +90 deg: built-frame point p is R p in the true frame. With true
    # origin (0, 0, 0), resolution 1 and built origin (0, -W), built[r, c] = true[c, W-1-r].
    g = _room(block=False)
    h, w = g.shape
    rr, cc = np.meshgrid(np.arange(w), np.arange(h), indexing="ij")
    built = g[cc, w - 1 - rr]
    got = m.map_match(g, 1.0, (0, 0, 0), built, 1.0, (0.0, -float(w), 0.0), start_pose=(0.0, 0.0, math.pi / 2))
    assert got.recall == pytest.approx(1.0) and got.precision == pytest.approx(1.0)
    wrong = m.map_match(g, 1.0, (0, 0, 0), built, 1.0, (0.0, -float(w), 0.0), start_pose=(0.0, 0.0, 0.0))
    assert wrong.recall < 0.5


def test_map_match_checks_inputs():
    with pytest.raises(m.MetricsError, match="built_data"):
        m.map_match(_room(), 0.05, (0, 0, 0), np.zeros(5), 0.05, (0, 0, 0))
    with pytest.raises(m.MetricsError, match="built_resolution"):
        m.map_match(_room(), 0.05, (0, 0, 0), _room(), -1.0, (0, 0, 0))
