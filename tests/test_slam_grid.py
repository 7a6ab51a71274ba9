"""Log-odds grid pieces: bilinear value and gradient (seed eq. 2.2-2.7), hector's update rule,
the multi-resolution stack."""

import math

import numpy as np
import pytest

from amrd.slam import kernels
from amrd.slam.grid import LogOddsGrid, MultiResolutionMap, logodds


def test_bilinear_value_is_exact_at_cell_centres_and_linear_between():
    g = LogOddsGrid(8, 0.1, (0.0, 0.0))
    rng = np.random.default_rng(0)
    g.value[:] = rng.uniform(0, 1, g.value.shape).astype(np.float32)
    # centre of cell (row 3, col 2) is at x = 0.25, y = 0.35
    out = g.interpolate(np.array([0.25]), np.array([0.35]))
    assert out[0, 0] == pytest.approx(g.value[3, 2], abs=1e-6)
    # halfway between the centres of (3, 2) and (3, 3): the mean
    out = g.interpolate(np.array([0.30]), np.array([0.35]))
    assert out[0, 0] == pytest.approx(0.5 * (g.value[3, 2] + g.value[3, 3]), abs=1e-6)
    # the middle of four centres: the mean of the four
    out = g.interpolate(np.array([0.30]), np.array([0.40]))
    assert out[0, 0] == pytest.approx(g.value[3:5, 2:4].mean(), abs=1e-6)


def test_gradient_matches_finite_differences():
    g = LogOddsGrid(16, 0.05, (-0.4, -0.4))
    yy, xx = np.mgrid[0:16, 0:16]
    g.value[:] = (0.5 + 0.4 * np.sin(0.7 * xx) * np.cos(0.4 * yy)).astype(np.float32)
    rng = np.random.default_rng(1)
    x = rng.uniform(-0.3, 0.3, 50)
    y = rng.uniform(-0.3, 0.3, 50)
    h = 1e-5
    out = g.interpolate(x, y)
    fx = (g.interpolate(x + h, y)[:, 0] - g.interpolate(x - h, y)[:, 0]) / (2 * h)
    fy = (g.interpolate(x, y + h)[:, 0] - g.interpolate(x, y - h)[:, 0]) / (2 * h)
    # away from cell-centre lines the bilinear patch is smooth: the analytic gradient matches
    np.testing.assert_allclose(out[:, 1], fx, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(out[:, 2], fy, rtol=1e-3, atol=1e-3)


def test_interpolation_outside_the_map_is_nan_not_garbage():
    g = LogOddsGrid(8, 0.1, (0.0, 0.0))
    out = g.interpolate(np.array([-1.0, 0.02, 5.0]), np.array([0.3, 0.3, 0.3]))
    assert np.isnan(out[0]).all() and np.isnan(out[1]).all() and np.isnan(out[2]).all()


def test_update_factors_free_along_the_ray_occupied_at_the_end():
    m = MultiResolutionMap(64, 0.1, 1, p_free=0.4, p_occupied=0.9, logodds_limit=10.0)
    g = m.finest
    pts = np.array([[1.05, 0.05]])  # one endpoint 1 m ahead, in cell (row 32, col 42)
    m.update(np.zeros(3), (0.0, 0.0), pts, 1)
    assert g.logodds[32, 42] == pytest.approx(logodds(0.9), rel=1e-5)
    for c in range(32, 42):  # the cells the ray crossed, from the origin cell on
        assert g.logodds[32, c] == pytest.approx(logodds(0.4), rel=1e-5)
        assert g.value[32, c] == 0.0  # believed free: hector matches against 0
    assert g.value[32, 42] == pytest.approx(0.9, rel=1e-5)
    assert g.marks[31, 40] == 0 and g.logodds[31, 40] == 0.0  # untouched cells stay unknown
    m.update(np.zeros(3), (0.0, 0.0), pts, 1)
    assert g.logodds[32, 42] == pytest.approx(2 * logodds(0.9), rel=1e-5)


def test_a_cell_is_updated_once_per_scan_and_occupied_wins():
    m = MultiResolutionMap(64, 0.1, 1, p_free=0.4, p_occupied=0.9, logodds_limit=10.0)
    g = m.finest
    # many rays through the same cells, and one ray ends in a cell another ray crosses
    pts = np.array([[1.05, 0.05]] * 10 + [[0.55, 0.05], [1.55, 0.05]])
    m.update(np.zeros(3), (0.0, 0.0), pts, pts.shape[0])
    assert g.logodds[32, 33] == pytest.approx(logodds(0.4), rel=1e-5)  # once, not 12 times
    assert g.logodds[32, 37] == pytest.approx(logodds(0.9), rel=1e-5)  # endpoint beats a crossing ray
    assert g.logodds[32, 42] == pytest.approx(logodds(0.9), rel=1e-5)


def test_logodds_are_clamped():
    m = MultiResolutionMap(64, 0.1, 1, p_free=0.4, p_occupied=0.9, logodds_limit=5.0)
    pts = np.array([[1.05, 0.05]])
    for _ in range(15):  # 15 x 0.405 > 5
        m.update(np.zeros(3), (0.0, 0.0), pts, 1)
    assert m.finest.logodds[32, 42] == pytest.approx(5.0)
    assert m.finest.logodds[32, 35] == pytest.approx(-5.0)


def test_levels_halve_resolution_share_the_origin_and_update_together():
    m = MultiResolutionMap(256, 0.05, 3, p_free=0.4, p_occupied=0.9, logodds_limit=10.0, center=(1.0, 2.0))
    assert [g.size for g in m.levels] == [256, 128, 64]
    assert [g.resolution for g in m.levels] == pytest.approx([0.05, 0.1, 0.2])
    assert all(g.origin == m.levels[0].origin for g in m.levels)
    assert m.levels[0].origin == pytest.approx((1.0 - 6.4, 2.0 - 6.4))
    pts = np.array([[2.0, 0.0]])
    m.update(np.array([1.0, 2.0, 0.0]), (0.0, 0.0), pts, 1)
    for g in m.levels:
        v = g.interpolate(np.array([3.0 + 0.25 * g.resolution]), np.array([2.0 + 0.25 * g.resolution]))
        assert v[0, 0] > 0.3, g.resolution  # the same wall on every level
    with pytest.raises(ValueError, match="divisible"):
        MultiResolutionMap(100, 0.05, 4, p_free=0.4, p_occupied=0.9, logodds_limit=10.0)
    with pytest.raises(ValueError, match="p_free"):
        MultiResolutionMap(64, 0.05, 1, p_free=0.6, p_occupied=0.9, logodds_limit=10.0)


def test_occupancy_grid_export_crops_and_marks_unknown():
    m = MultiResolutionMap(128, 0.05, 1, p_free=0.4, p_occupied=0.9, logodds_limit=10.0)
    a = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    pts = np.stack([1.0 * np.cos(a), 1.0 * np.sin(a)], axis=1)
    m.update(np.zeros(3), (0.0, 0.0), pts, pts.shape[0])
    og = m.to_occupancy_grid()
    assert og.width < 128 and og.height < 128  # cropped to the known box plus a margin
    assert (og.data == -1).any() and (og.data >= 65).any() and ((og.data >= 0) & (og.data < 50)).any()
    r, c = og.world_to_cell(0.0, 0.0)
    assert 0 <= og.data[r, c] < 50  # the robot's cell is free
    r, c = og.world_to_cell(1.0, 0.01)
    assert og.data[r, c] >= 65 or og.data[r, c - 1] >= 65


def test_scan_to_points_filters_transforms_and_deskews():
    out = np.zeros((6, 2))
    r = np.array([0.1, 1.0, np.nan, 30.0, 2.0, 2.0005])
    a = np.array([0.0, 0.0, 0.0, 0.0, math.pi / 2, math.pi / 2])
    t = np.zeros(6)
    # laser 0.1 m ahead of base_link, turned 90 deg; min 0.2 m, max 25 m, spacing 1 cm
    trig = np.full((6, 3), np.nan)
    n = kernels.scan_to_points(r, a, trig, t, 0.2, 25.0, 0.01, 0.1, 0.0, math.pi / 2, 0.0, 0.0, 0.0, out)
    assert n == 2  # too near, NaN, too far and the 0.5 mm neighbour are gone
    np.testing.assert_allclose(out[0], [0.1, 1.0], atol=1e-12)
    np.testing.assert_allclose(out[1], [-1.9, 0.0], atol=1e-12)
    # the beam cache: cos / sin are kept per beam and recomputed where the angle changed
    np.testing.assert_allclose(trig[4], [math.pi / 2, math.cos(math.pi / 2), 1.0])
    a2 = a.copy()
    a2[1] = math.pi  # beam 1 now points backwards: (-1, 0) in the laser frame
    n = kernels.scan_to_points(r, a2, trig, t, 0.2, 25.0, 0.01, 0.1, 0.0, math.pi / 2, 0.0, 0.0, 0.0, out)
    assert n == 2
    np.testing.assert_allclose(out[0], [0.1, -1.0], atol=1e-12)
    np.testing.assert_allclose(trig[1], [math.pi, -1.0, math.sin(math.pi)])
    # de-skew: a point seen 0.1 s after the stamp while the base turned at 1 rad/s is rotated
    # by 0.1 rad into the stamp's frame (and shifted by the translation, 0.05 m at 0.5 m/s)
    n = kernels.scan_to_points(np.array([2.0]), np.array([0.0]), np.full((1, 3), np.nan), np.array([0.1]), 0.2, 25.0,
                               0.0, 0.0, 0.0, 0.0, 0.5, 0.0, 1.0, out)
    assert n == 1
    np.testing.assert_allclose(out[0], [0.05 + 2.0 * math.cos(0.1), 2.0 * math.sin(0.1)], atol=1e-12)


def test_surface_peaks_where_the_hits_fell_not_on_the_cell_centre():
    # a wall at x = 1.0 m, exactly on a cell line of a 0.05 m level (origin -3.2 m), hit from
    # the robot at the origin with +-2 mm noise: plain interpolation peaks on the centre of the
    # cells the hits fell in (up to half a cell off), the surface on the wall itself
    m = MultiResolutionMap(128, 0.05, 1, p_free=0.4, p_occupied=0.9, logodds_limit=10.0)
    rng = np.random.default_rng(3)
    y = np.linspace(-0.5, 0.5, 200)
    for _ in range(5):
        pts = np.ascontiguousarray(np.column_stack([1.0 + rng.uniform(0.0005, 0.002, y.size), y]))
        m.update(np.zeros(3), (0.0, 0.0), pts, pts.shape[0])
    g = m.finest
    xs = np.linspace(0.9, 1.1, 801)
    ys = np.full_like(xs, 0.1)
    plain = g.interpolate(xs, ys)[:, 0]
    surface = g.interpolate_at_surface(xs, ys)[:, 0]
    assert abs(xs[np.argmax(plain)] - 1.025) < 0.002  # the centre of the cell [1.0, 1.05)
    peak = xs[np.argmax(surface)]
    assert abs(peak - 1.001) < 0.003, peak
    assert surface.max() == pytest.approx(plain.max(), abs=1e-3)  # the same peak, moved to the wall
    mean = g.hit_mean[int((0.1 + 3.2) / 0.05), int((1.0 + 3.2) / 0.05)]
    assert mean[2] > 0 and mean[0] == pytest.approx(-0.5 + 0.0012 / 0.05, abs=0.01)


@pytest.mark.parametrize("surface", [False, True])
def test_matcher_pass_sums_exactly_what_the_point_by_point_interpolation_gives(surface):
    """``kernels._sums`` (the staged Gauss-Newton pass) against ``kernels.interpolate`` (plain /
    at the surface) per endpoint, summed in endpoint order: bit-identical, including
    endpoints outside the map and endpoints in unknown space."""
    m = MultiResolutionMap(128, 0.05, 1, p_free=0.4, p_occupied=0.9, logodds_limit=10.0)
    rng = np.random.default_rng(5)
    a = np.linspace(-math.pi, math.pi, 300, endpoint=False)
    r = 1.5 + 0.4 * np.cos(3 * a)
    for _ in range(4):
        pts = np.ascontiguousarray(np.column_stack([r * np.cos(a), r * np.sin(a)]) + rng.normal(0, 0.004, (a.size, 2)))
        m.update(np.zeros(3), (0.0, 0.0), pts, pts.shape[0])
    g = m.finest
    q = np.column_stack([r * np.cos(a), r * np.sin(a)]) + rng.normal(0, 0.01, (a.size, 2))
    q[:7] *= 3.0  # beyond the 6.4 m map, and into unknown cells
    x, y, th = 0.013, -0.021, 0.017
    n = q.shape[0]
    work = np.zeros((kernels._W_ROWS, n))
    work[kernels._W_PX], work[kernels._W_PY] = q[:, 0], q[:, 1]
    acc = np.zeros(kernels.ST_LEN)
    kernels._sums(g.value, g.hit_mean, surface, g.origin[0], g.origin[1], 1.0 / g.resolution, n, x, y, th, acc,
                  work, np.zeros(n, dtype=np.bool_))
    # reference: the same cell coordinates, the per-point kernels, sums in Python in the same order
    c, s, inv_res = math.cos(th), math.sin(th), 1.0 / g.resolution
    gx = (x + c * q[:, 0] - s * q[:, 1] - g.origin[0]) * inv_res
    gy = (y + s * q[:, 0] + c * q[:, 1] - g.origin[1]) * inv_res
    out = np.empty((n, 3))
    kernels.interpolate(g.value, g.hit_mean, surface, gx, gy, out)
    h = np.zeros(6)
    b = np.zeros(3)
    score = resid = 0.0
    inside = 0
    for i in range(n):
        mi, dmx, dmy = out[i]
        if math.isnan(mi):
            continue
        inside += 1
        score += mi
        res = 1.0 - mi
        resid += res * res
        qx, qy = q[i]
        dth = (dmx * (-s * qx - c * qy) + dmy * (c * qx - s * qy)) * inv_res
        for k, v in enumerate((dmx * dmx, dmx * dmy, dmx * dth, dmy * dmy, dmy * dth, dth * dth)):
            h[k] += v
        b += (dmx * res, dmy * res, dth * res)
    assert 0 < inside < n - 3  # some endpoints fell outside the map
    assert acc[kernels.ST_INSIDE] == inside
    assert acc[[0, 1, 2, 4, 5, 8]].tolist() == h.tolist()
    assert acc[kernels.ST_SIZE:kernels.ST_SIZE + 3].tolist() == b.tolist()
    assert acc[kernels.ST_SCORE] == score and acc[kernels.ST_RESID] == resid
