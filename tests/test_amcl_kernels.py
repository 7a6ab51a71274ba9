"""AMCL numerics: distance field, motion model, measurement kernel, KLD resampling, clusters."""

from __future__ import annotations

import math
import statistics
from pathlib import Path

import numpy as np
import pytest

from amrd.amcl import (
    Amcl,
    AmclError,
    LikelihoodField,
    ParticleFilter,
    beam_endpoints,
    distance_field,
    motion_noise,
    odometry_increment,
)
from amrd.amcl import kernels as K
from amrd.amcl.field import LUT_SIZE, log_pz, log_pz_of_u
from amrd.amcl.filter import excess_noise_factor, odom_step_covariance
from amrd.amcl.reference import (
    kld_count_np,
    log_likelihood_np,
    sample_motion_np,
    systematic_resample_np,
    weigh_np,
)
from amrd.config.amcl import AmclConfig
from amrd.geometry import wrap_angle
from amrd.maps import load_map
from amrd.maps.grid import OccupancyGrid

from conftest import SIM_OBSTACLE_THRESHOLD

MAPS = Path(__file__).resolve().parents[1] / "etc" / "maps"


@pytest.fixture(scope="module")
def hospital_grid() -> OccupancyGrid:
    return load_map(MAPS / "hospital_floor.yaml").grid


def brute_distance(occ: np.ndarray) -> np.ndarray:
    r, c = np.nonzero(occ)
    rr, cc = np.mgrid[0:occ.shape[0], 0:occ.shape[1]]
    return np.sqrt(((rr[..., None] - r) ** 2 + (cc[..., None] - c) ** 2).min(-1))


def room_grid(res=0.05) -> OccupancyGrid:
    data = np.zeros((60, 80), dtype=np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = 100
    data[20:35, 30:50] = 100
    data[45:50, 5:10] = -1
    return OccupancyGrid(data, res, (-1.0, -0.5, 0.0))


# --- distance field -----------------------------------------------------------------------------
@pytest.mark.parametrize("shape,density", [((37, 53), 0.02), ((64, 20), 0.2), ((1, 30), 0.1), ((25, 25), 0.0005)])
def test_distance_field_is_the_exact_euclidean_transform(shape, density):
    rng = np.random.default_rng(sum(shape))
    occ = rng.random(shape) < density
    occ.flat[rng.integers(occ.size)] = True
    d = distance_field(occ, 1.0)
    np.testing.assert_allclose(d, brute_distance(occ), atol=1e-4)
    # saturated version at 0.05 m cells
    ds = distance_field(occ, 0.05, max_dist=0.3)
    np.testing.assert_allclose(ds, np.minimum(brute_distance(occ) * 0.05, 0.3), atol=1e-6)


def test_distance_field_without_obstacles_saturates_and_bad_input_is_refused():
    d = distance_field(np.zeros((5, 7), bool), 0.1, max_dist=2.0)
    assert np.all(d == pytest.approx(2.0))
    assert np.all(np.isinf(distance_field(np.zeros((5, 7), bool), 0.1)))  # unsaturated: nothing is near
    with pytest.raises(ValueError, match="non-empty 2-D"):
        distance_field(np.zeros((0, 3), bool), 0.1)
    with pytest.raises(ValueError, match="non-empty 2-D"):
        distance_field(np.zeros(5, bool), 0.1)


def test_surface_field_is_symmetric_about_the_wall_boundary():
    occ = np.zeros((9, 20), bool)
    occ[:, 10:] = True  # wall surface between columns 9 and 10
    d = distance_field(occ, 1.0, max_dist=5.0, surface=True)
    row = d[4]
    # column 9 (free, touching) and column 10 (wall, touching) are both half a cell from the surface
    assert row[9] == pytest.approx(0.5) and row[10] == pytest.approx(0.5)
    for k in range(1, 5):
        assert row[9 - k] == pytest.approx(0.5 + k) and row[10 + k] == pytest.approx(0.5 + k)


def test_likelihood_field_tables_and_free_cells():
    g = room_grid()
    c = AmclConfig(laser_sigma_hit_m=0.1, laser_likelihood_max_dist_m=0.5)
    f = LikelihoodField(g, c)
    assert f.log_pz.dtype == np.float32 and f.log_pz.shape == g.shape
    np.testing.assert_allclose(f.log_pz, log_pz(f.distance, c), rtol=1e-5, atol=1e-5)
    assert f.log_pz_outside == pytest.approx(float(log_pz(0.5, c)))
    assert f.log_pz_outside == pytest.approx(float(log_pz(3.0, c)))  # saturated
    assert f.log_pz.max() <= math.log(c.laser_z_hit + c.laser_z_rand / c.laser_max_range_m) + 1e-6
    assert f.n_free == int(np.sum(g.data == 0))
    assert f.is_free(0.0, 0.0) and not f.is_free(-0.98, 0.0) and not f.is_free(100.0, 0.0)
    with pytest.raises(ValueError, match="laser_z_hit"):
        AmclConfig(laser_z_hit=1.5)
    with pytest.raises(ValueError, match="laser_sigma_hit_m"):
        AmclConfig(laser_sigma_hit_m=0.0)
    with pytest.raises(ValueError, match="laser_z_hit"):
        AmclConfig(laser_z_hit=0.0, laser_z_rand=0.0)


def test_hospital_field_precompute_is_exact_near_the_walls(hospital_grid):
    f = LikelihoodField(hospital_grid)
    occ = hospital_grid.data >= 65
    # a window: brute force against the nearest occupied cell centre, minus half a cell
    win = (slice(1000, 1040), slice(1000, 1040))
    pad = 45  # 2 m saturation + margin, in cells
    big = (slice(1000 - pad, 1040 + pad), slice(1000 - pad, 1040 + pad))
    bd = brute_distance(occ[big])[pad:-pad, pad:-pad] * 0.05
    outside = ~occ[win]
    want = np.minimum(np.maximum(bd - 0.025, 0.0), 2.0)
    np.testing.assert_allclose(f.distance[win][outside], want[outside], atol=1e-5)


# --- motion model -------------------------------------------------------------------------------
def test_odometry_increment_and_noise():
    r1, t, r2 = odometry_increment((1.0, 2.0, 0.5), (1.0 + math.cos(0.7), 2.0 + math.sin(0.7), 1.0))
    assert (r1, t, r2) == pytest.approx((0.2, 1.0, 0.3))
    assert odometry_increment((0, 0, 0), (0, 0, 0.4)) == pytest.approx((0.0, 0.0, 0.4))  # pure rotation
    r1, t, r2 = odometry_increment((0, 0, 0), (-0.5, 0, 0))  # backwards
    assert abs(abs(r1) - math.pi) < 1e-12 and t == pytest.approx(0.5)
    # backwards driving is not a half-turn for the noise
    assert motion_noise(math.pi, 0.5, -math.pi, (0.2, 0.2, 0.2, 0.2)) == pytest.approx(motion_noise(0.0, 0.5, 0.0, (0.2, 0.2, 0.2, 0.2)))
    assert motion_noise(0, 0, 0, (1, 1, 1, 1)) == (0.0, 0.0, 0.0)


def test_a_held_robots_millimetre_jitter_does_not_spread_the_heading():
    # a held robot's scan-matcher odometry moves by millimetres in any direction: that direction
    # is not a turn (at a 1 mm threshold a 3 mm sideways step was rot1 = pi/2, heading noise 1 rad)
    alphas = (0.2, 0.2, 0.2, 0.2)
    for dx, dy in [(0.0005, 0.003), (0.0005, -0.004), (0.002, 0.006), (-0.003, 0.002), (0.0099, 0.0)]:
        r1, t, r2 = odometry_increment((5.0, 2.0, 0.8), (5.0 + dx * math.cos(0.8) - dy * math.sin(0.8),
                                                         2.0 + dx * math.sin(0.8) + dy * math.cos(0.8), 0.8))
        assert t == pytest.approx(math.hypot(dx, dy))
        assert r1 == (0.0 if dx >= 0 else pytest.approx(math.pi)) and wrap_angle(r1 + r2) == pytest.approx(0.0, abs=1e-12)
        sd = motion_noise(r1, t, r2, alphas)
        assert max(sd[0], sd[2]) < 0.005, (dx, dy, sd)  # was up to 0.7 rad
    # a creep backward stays backward (rot1 pi), forward stays forward
    r1, t, r2 = odometry_increment((0.0, 0.0, 0.0), (-0.005, 0.001, 0.01))
    assert r1 == pytest.approx(math.pi) and wrap_angle(r1 + r2) == pytest.approx(0.01)
    # from 1 cm on the step's own direction counts (a robot driving sideways on a slope would)
    r1, _, _ = odometry_increment((0.0, 0.0, 0.0), (0.0, 0.02, 0.0))
    assert r1 == pytest.approx(math.pi / 2)


def test_motion_kernel_matches_numpy_and_its_spread_matches_the_model():
    rng = np.random.default_rng(4)
    n = 20000
    poses = np.zeros((n, 3))
    poses[:, 2] = 0.3
    rot1, trans, rot2 = 0.1, 0.5, -0.05
    sd = motion_noise(rot1, trans, rot2, (0.1, 0.05, 0.1, 0.02))
    noise = rng.standard_normal((n, 3))
    want = sample_motion_np(poses, rot1, trans, rot2, sd, noise)
    got = poses.copy()
    K.sample_motion(got, n, rot1, trans, rot2, sd[0], sd[1], sd[2], noise, 0.0, 0.0, 0.0, np.zeros((0, 2)))
    np.testing.assert_allclose(got, want, atol=1e-12)
    d = np.hypot(got[:, 0], got[:, 1])
    assert np.mean(d) == pytest.approx(trans, abs=3 * sd[1] / math.sqrt(n) + 1e-4)
    assert np.std(d) == pytest.approx(sd[1], rel=0.03)
    heading = got[:, 2] - 0.3
    assert np.mean(heading) == pytest.approx(rot1 + rot2, abs=1e-3)
    assert np.var(heading) == pytest.approx(sd[0] ** 2 + sd[2] ** 2, rel=0.05)


def test_the_odometrys_own_step_covariance_adds_only_what_the_model_lacks():
    """A step's odometry covariance (the robot's frame) beyond the alphas' noise spreads the
    particles along that direction, in each particle's own frame; where the alphas' noise already
    covers it nothing is added (the kernel is then the plain model, the same numbers)."""
    alphas = (0.2, 0.2, 0.2, 0.2)
    rot1, trans, rot2 = 0.0, 0.033, 0.0
    sd = motion_noise(rot1, trans, rot2, alphas)
    along, across = sd[1] ** 2, (trans * sd[0]) ** 2
    # within the model: nothing
    assert excess_noise_factor(np.diag([0.5 * along, 0.5 * across]), rot1, trans, sd) == (0.0, 0.0, 0.0)
    # a corridor along the heading: 5 cm of odometry std along, 2 mm across
    q = np.diag([0.05 ** 2, 0.002 ** 2])
    l00, l10, l11 = excess_noise_factor(q, rot1, trans, sd)
    assert l00 ** 2 == pytest.approx(0.05 ** 2 - along) and l10 == pytest.approx(0.0, abs=1e-12)
    assert l11 ** 2 == pytest.approx(0.002 ** 2 - across)
    # any direction: the factor's square is the positive part of the difference
    rng = np.random.default_rng(3)
    for _ in range(50):
        a = rng.normal(0, 0.03, (2, 2))
        q = a @ a.T
        r1 = rng.uniform(-math.pi, math.pi)
        sdr = motion_noise(r1, 0.05, -r1, alphas)
        l00, l10, l11 = excess_noise_factor(q, r1, 0.05, sdr)
        low = np.array([[l00, 0.0], [l10, l11]])
        c, s_ = math.cos(r1), math.sin(r1)
        u = np.array([[c, -s_], [s_, c]])
        model = u @ np.diag([sdr[1] ** 2, (0.05 * sdr[0]) ** 2]) @ u.T
        w, v = np.linalg.eigh(q - model)
        np.testing.assert_allclose(low @ low.T, (v * np.maximum(w, 0.0)) @ v.T, atol=1e-12)
    # the kernel against numpy, and the spread it gives: particles heading 0.3 rad
    n = 40000
    poses = np.zeros((n, 3))
    poses[:, 2] = 0.3
    noise = rng.standard_normal((n, 3))
    noise_xy = rng.standard_normal((n, 2))
    chol = np.array([[0.05, 0.0], [0.01, 0.02]])
    want = sample_motion_np(poses, rot1, trans, rot2, sd, noise, chol, noise_xy)
    got = poses.copy()
    K.sample_motion(got, n, rot1, trans, rot2, sd[0], sd[1], sd[2], noise, chol[0, 0], chol[1, 0], chol[1, 1], noise_xy)
    np.testing.assert_allclose(got, want, atol=1e-12)
    c, s_ = math.cos(0.3), math.sin(0.3)
    local = np.column_stack([c * got[:, 0] + s_ * got[:, 1], -s_ * got[:, 0] + c * got[:, 1]])
    cov = np.cov(local.T)
    np.testing.assert_allclose(cov, chol @ chol.T + np.diag([along, across]), rtol=0.05, atol=2e-6)


def test_a_steps_covariance_is_the_difference_of_the_accumulated_ones():
    """The odometry's accumulated covariance carried along a step plus the step's own is the
    next pose's; the step's is recovered in the frame of its start, a restart counts as none."""
    p0, p1 = (2.0, 1.0, 0.7), (2.0 + 0.5 * math.cos(0.7), 1.0 + 0.5 * math.sin(0.7), 0.75)
    c0 = np.array([[0.04, 0.01, 0.002], [0.01, 0.03, -0.001], [0.002, -0.001, 0.0004]])
    step_local = np.diag([0.01, 0.0004])
    c, s_ = math.cos(0.7), math.sin(0.7)
    u = np.array([[c, -s_], [s_, c]])
    jac = np.array([[1.0, 0.0, p0[1] - p1[1]], [0.0, 1.0, p1[0] - p0[0]], [0.0, 0.0, 1.0]])
    c1 = jac @ c0 @ jac.T
    c1[:2, :2] += u @ step_local @ u.T
    np.testing.assert_allclose(odom_step_covariance(p0, c0, p1, c1), step_local, atol=1e-12)
    assert odom_step_covariance(p0, c0, p1, np.full((3, 3), np.nan)) is None


# --- measurement -----------------------------------------------------------------------------------
def test_beam_endpoints_choose_valid_beams_evenly_with_the_mount():
    b = np.linspace(-math.pi, math.pi, 400, endpoint=False)
    r = np.full(400, 2.0)
    r[::7] = np.inf
    r[1::11] = 30.0  # beyond laser_max_range
    r[2::13] = 0.05  # below range_min
    ex, ey = beam_endpoints(r, b, range_min=0.2, range_max=25.0, max_beams=60, mount=(0.1, 0.05, math.pi / 2))
    assert ex.shape == (60,)
    np.testing.assert_allclose(np.hypot(ex - 0.1, ey - 0.05), 2.0)
    ang = np.unwrap(np.arctan2(ey - 0.05, ex - 0.1) - math.pi / 2)
    assert np.all(np.diff(ang) > 0) and np.max(np.diff(ang)) < 3 * (2 * math.pi / 60)
    ex, ey = beam_endpoints(np.full(5, np.inf), b[:5], range_min=0.2, range_max=25.0, max_beams=60, mount=(0, 0, 0))
    assert ex.size == 0
    with pytest.raises(AmclError, match="ranges but"):
        beam_endpoints(np.ones(3), np.ones(4), range_min=0.2, range_max=25.0, max_beams=60, mount=(0, 0, 0))


def test_weigh_kernel_matches_numpy_reference_on_a_rotated_map():
    data = room_grid().data
    g = OccupancyGrid(data, 0.05, (0.3, -0.2, 0.4))  # non-zero origin yaw
    f = LikelihoodField(g)
    rng = np.random.default_rng(1)
    n = 3000
    poses = np.column_stack([rng.uniform(-1, 4, n), rng.uniform(-1, 4, n), rng.uniform(-np.pi, np.pi, n)])
    weights = rng.random(n)
    weights /= weights.sum()
    ex, ey = rng.uniform(-3, 3, 45), rng.uniform(-3, 3, 45)
    want_w, want_lt, want_sq = weigh_np(poses, weights, ex, ey, f, -13.8)
    w = weights.copy()
    lt, sq, beta = K.weigh_particles(poses, w, n, ex, ey, 45, f.log_pz, f.free, f.origin_x, f.origin_y,
                                     f.cos_yaw, f.sin_yaw, f.inv_res, f.log_pz_outside, -13.8, 0.0, np.empty((n, 2)),
                                     *_plain(f))
    np.testing.assert_allclose(w, want_w, rtol=1e-6, atol=1e-15)
    assert lt == pytest.approx(want_lt, rel=1e-9) and sq == pytest.approx(want_sq, rel=1e-6) and beta == 1.0
    assert 1.0 / sq < 30  # random poses and a real map: very few survive untempered
    # tempering: keep at least 300 effective particles with the largest exponent that does
    w = weights.copy()
    lt2, sq2, beta = K.weigh_particles(poses, w, n, ex, ey, 45, f.log_pz, f.free, f.origin_x, f.origin_y,
                                       f.cos_yaw, f.sin_yaw, f.inv_res, f.log_pz_outside, -13.8, 300.0, np.empty((n, 2)),
                                       *_plain(f))
    assert lt2 == pytest.approx(want_lt, rel=1e-9)  # the recovery statistic stays untempered
    assert 0.0 < beta < 1.0 and 1.0 / sq2 >= 300
    ll = log_likelihood_np(poses, ex, ey, f, -13.8)
    lw = np.log(weights) + beta * ll
    want = np.exp(lw - lw.max())
    np.testing.assert_allclose(w, want / want.sum(), rtol=1e-6, atol=1e-15)
    lw_more = np.log(weights) + 1.05 * beta * ll  # a slightly larger exponent would keep too few
    e = np.exp(lw_more - lw_more.max())
    e /= e.sum()
    assert 1.0 / np.sum(e * e) < 300 * 1.02


def _plain(f):
    """The weighing kernel's tables for beams with their own hit sigma, with none such beam."""
    return f.distance, f.max_dist, f.log_pz_u, np.empty(0)


def test_beams_with_their_own_sigma_match_the_mixture_on_the_distance_field():
    g = OccupancyGrid(room_grid().data, 0.05, (0.3, -0.2, 0.4))  # non-zero origin yaw
    c = AmclConfig(laser_sigma_hit_range_pct=2.5)
    f = LikelihoodField(g, c)
    rng = np.random.default_rng(3)
    n, nb = 2000, 45
    poses = np.column_stack([rng.uniform(-1, 4, n), rng.uniform(-1, 4, n), rng.uniform(-np.pi, np.pi, n)])
    ex, ey = rng.uniform(-3, 3, nb), rng.uniform(-3, 3, nb)
    sigma = rng.uniform(c.laser_sigma_hit_m, 3.0 * c.laser_sigma_hit_m, nb)
    scale = LUT_SIZE / f.max_dist * c.laser_sigma_hit_m / sigma
    scratch = np.empty((n, 2))
    K.weigh_particles(poses, np.full(n, 1.0 / n), n, ex, ey, nb, f.log_pz, f.free, f.origin_x, f.origin_y,
                      f.cos_yaw, f.sin_yaw, f.inv_res, f.log_pz_outside, -13.8, 0.0, scratch,
                      f.distance, f.max_dist, f.log_pz_u, scale)
    want = log_likelihood_np(poses, ex, ey, f, -13.8, sigma)
    # the table's rounding: half a step of u at the mixture's steepest, a beam
    u = np.linspace(0.0, f.max_dist / c.laser_sigma_hit_m, 100_001)
    slope = float(np.max(np.abs(np.diff(log_pz_of_u(u, c)) / np.diff(u))))
    step = f.max_dist / c.laser_sigma_hit_m / LUT_SIZE
    np.testing.assert_allclose(scratch[:, 0], want, atol=nb * 0.5 * step * slope)
    assert np.max(np.abs(scratch[:, 0] - want)) > 0.0  # the ranged path ran, not the per-cell table
    # every beam at sigma_hit: the per-cell table's figures
    plain = np.empty((n, 2))
    K.weigh_particles(poses, np.full(n, 1.0 / n), n, ex, ey, nb, f.log_pz, f.free, f.origin_x, f.origin_y,
                      f.cos_yaw, f.sin_yaw, f.inv_res, f.log_pz_outside, -13.8, 0.0, plain, *_plain(f))
    K.weigh_particles(poses, np.full(n, 1.0 / n), n, ex, ey, nb, f.log_pz, f.free, f.origin_x, f.origin_y,
                      f.cos_yaw, f.sin_yaw, f.inv_res, f.log_pz_outside, -13.8, 0.0, scratch,
                      f.distance, f.max_dist, f.log_pz_u, np.full(nb, LUT_SIZE / f.max_dist))
    np.testing.assert_allclose(scratch[:, 0], plain[:, 0], atol=nb * 0.5 * step * slope)


def test_a_beams_own_sigma_is_its_range_noise_along_the_surfaces_normal():
    # a corridor 20 m long and 3 m wide (walls one cell thick), its east end closed
    data = np.zeros((60, 400), dtype=np.int8)
    data[0, :] = data[-1, :] = data[:, -1] = 100
    g = OccupancyGrid(data, 0.05, (0.0, 0.0, 0.0))
    c = AmclConfig(laser_sigma_hit_range_pct=2.5)
    f = LikelihoodField(g, c)
    pose = (1.0, 1.5, 0.0)
    head_on = 19.95 - 1.0  # the end wall's surface, straight ahead
    b = math.asin(1.45 / 10.0)  # the north wall's surface 1.45 m away, met 10 m out at 8 deg
    ex = np.array([head_on, 10.0 * math.cos(b), 5.0])
    ey = np.array([0.0, 10.0 * math.sin(b), 0.0])  # the last one ends in the open corridor
    sigma = LUT_SIZE / f.max_dist * c.laser_sigma_hit_m / f.beam_scales(pose, ex, ey)
    assert sigma[0] == pytest.approx(math.hypot(0.2, 0.025 * head_on), rel=0.03)
    assert sigma[1] == pytest.approx(math.hypot(0.2, 0.025 * 10.0 * math.sin(b)), abs=0.01)
    assert sigma[1] < 0.21  # a grazing beam moves along the wall: its range noise hardly counts
    assert sigma[2] == pytest.approx(math.hypot(0.2, 0.025 * 5.0), rel=1e-6)  # no surface there: all of it
    # turned a quarter turn, the same endpoints in the map are found at their own ranges
    turned = (1.0, 1.5, math.pi / 2)
    assert np.allclose(f.beam_scales(turned, ey, -ex), f.beam_scales(pose, ex, ey))
    assert LikelihoodField(g, AmclConfig()).beam_scales(pose, ex, ey).size == 0  # 0 %: the per-cell table
    with pytest.raises(ValueError, match="laser_sigma_hit_range_pct"):
        AmclConfig(laser_sigma_hit_range_pct=-1.0)


def test_a_corridors_far_end_says_less_where_along_it_the_robot_is_its_walls_as_much_across():
    from amrd.sim.raycast import RayCaster

    data = np.zeros((60, 420), dtype=np.int8)  # 20 m x 3 m, its east end closed 15 m ahead by a 1 m wall
    data[0, :] = data[-1, :] = data[:, 399:] = 100
    g = OccupancyGrid(data, 0.05, (0.0, 0.0, 0.0))
    truth = (5.0, 1.5, 0.0)
    b = np.linspace(-math.pi, math.pi, 720, endpoint=False)
    r = RayCaster(g, occupied_threshold=SIM_OBSTACLE_THRESHOLD).scan(truth, b)
    ex, ey = beam_endpoints(r, b, range_min=0.2, range_max=25.0, max_beams=60, mount=(0, 0, 0))

    def loss(pct, shift):
        c = AmclConfig(laser_sigma_hit_range_pct=pct)
        pf = ParticleFilter(LikelihoodField(g, c), c, seed=1)
        scale = pf.field.beam_scales(truth, ex, ey)
        moved = (truth[0] + shift[0], truth[1] + shift[1], truth[2])
        return pf.pose_log_likelihood(truth, ex, ey, scale) - pf.pose_log_likelihood(moved, ex, ey, scale)

    along, across = (0.2, 0.0), (0.0, 0.2)
    assert loss(0.0, along) > 0.3 and loss(0.0, across) > 10 * loss(0.0, along)
    # the beams on the end wall meet it head-on at 15 m: 0.37 m of range noise against sigma_hit 0.2
    assert loss(2.5, along) < 0.5 * loss(0.0, along)
    # the side walls' beams meet them at a slant or close by: their noise hardly counts
    assert loss(2.5, across) > 0.9 * loss(0.0, across)


def test_likelihood_peaks_at_the_true_pose_and_penalises_walls():
    g = room_grid()
    f = LikelihoodField(g)
    from amrd.sim.raycast import RayCaster

    truth = (0.0, 1.6, 0.3)
    b = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    r = RayCaster(g, occupied_threshold=SIM_OBSTACLE_THRESHOLD).scan(truth, b)
    ex, ey = beam_endpoints(r, b, range_min=0.1, range_max=25.0, max_beams=60, mount=(0, 0, 0))
    offsets = np.array([[0, 0, 0], [0.1, 0, 0], [-0.1, 0, 0], [0, 0.1, 0], [0, -0.1, 0], [0, 0, 0.05], [0, 0, -0.05]])
    ll = log_likelihood_np(np.asarray(truth) + offsets, ex, ey, f, -13.8)
    assert np.argmax(ll) == 0
    inside_wall = log_likelihood_np(np.array([[1.0, 0.9, 0.0]]), ex, ey, f, -13.8)  # in the block
    assert inside_wall[0] < ll.min() - 10


def test_weigh_degenerate_inputs_never_give_nan():
    f = LikelihoodField(room_grid())
    n = 50
    poses = np.zeros((n, 3))
    # all weights zero: restart uniform instead of 0/0
    w = np.zeros(n)
    lt, sq, _ = K.weigh_particles(poses, w, n, np.ones(3), np.ones(3), 3, f.log_pz, f.free, f.origin_x, f.origin_y,
                                  f.cos_yaw, f.sin_yaw, f.inv_res, f.log_pz_outside, -13.8, 10.0, np.empty((n, 2)),
                                  *_plain(f))
    assert lt == -np.inf and np.allclose(w, 1 / n) and sq == pytest.approx(1 / n)
    # every particle far off the map: equal (tiny) likelihoods, finite result
    poses[:, 0] = 1e6
    w = np.full(n, 1 / n)
    lt, sq, _ = K.weigh_particles(poses, w, n, np.ones(3), np.ones(3), 3, f.log_pz, f.free, f.origin_x, f.origin_y,
                                  f.cos_yaw, f.sin_yaw, f.inv_res, f.log_pz_outside, -13.8, 10.0, np.empty((n, 2)),
                                  *_plain(f))
    assert math.isfinite(lt) and np.allclose(w, 1 / n)


# --- resampling ---------------------------------------------------------------------------------
def _resample(poses, weights, n_min, n_max, *, p_random=0.0, seed=0, field=None, kld_err=0.01):
    rng = np.random.default_rng(seed)
    f = field or LikelihoodField(room_grid())
    buf = np.empty((n_max, 3))
    out = np.empty((n_max, 3))
    keys = np.full(1 << int(math.ceil(math.log2(2 * n_max)) + 1), -1, dtype=np.int64)
    z = statistics.NormalDist().inv_cdf(0.99)
    m = K.kld_resample(poses, weights, poses.shape[0], n_min, n_max, rng.random(), rng.random(), p_random,
                       rng.random(n_max), rng.integers(0, f.n_free, n_max), rng.random((n_max, 3)), f.free_idx,
                       f.grid.width, f.grid.resolution, f.origin_x, f.origin_y, f.cos_yaw, f.sin_yaw,
                       False, np.zeros((poses.shape[0], 3)), np.zeros((n_max, 3)),
                       2.0, 36 / (2 * math.pi), 36, kld_err, z, keys, buf, out)
    return out[:m].copy(), buf


def test_systematic_resampling_is_low_variance_and_linear():
    rng = np.random.default_rng(3)
    n = 1000
    weights = rng.random(n) ** 4
    weights /= weights.sum()
    poses = np.column_stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)])  # x = index
    _, buf = _resample(poses, weights, 10, 5000)
    counts = np.bincount(buf[:, 0].astype(int), minlength=n)
    expected = 5000 * weights
    assert np.all(np.abs(counts - expected) < 1.0 + 1e-9)  # every count is floor or ceil of N w
    # the numpy reference draws the same multiset
    idx = systematic_resample_np(weights, 5000, 0.5)
    assert np.all(np.abs(np.bincount(idx, minlength=n) - expected) < 1.0 + 1e-9)


def test_kld_count_stays_within_bounds_and_grows_with_spread():
    n = 4000
    rng = np.random.default_rng(5)
    w = np.full(n, 1.0 / n)
    tight = np.column_stack([rng.normal(0.2, 0.01, n), rng.normal(0.2, 0.01, n), rng.normal(0.08, 0.01, n)])
    out, _ = _resample(tight, w, 300, 3000)
    assert len(out) == 300  # one bin: the lower bound
    wide = np.column_stack([rng.uniform(-20, 20, n), rng.uniform(-20, 20, n), rng.uniform(-np.pi, np.pi, n)])
    out, _ = _resample(wide, w, 300, 3000)
    assert len(out) == 3000  # thousands of bins: the upper bound
    mid = np.column_stack([rng.uniform(0, 2, n), rng.uniform(0, 2, n), rng.uniform(-0.5, 0.5, n)])
    out, buf = _resample(mid, w, 10, 100000, kld_err=0.05)
    z = statistics.NormalDist().inv_cdf(0.99)
    assert len(out) == kld_count_np(buf[:100000], 0.5, 2 * math.pi / 36, 10, 100000, 0.05, z)
    assert 10 < len(out) < 100000
    ks = [K.kld_limit(k, 0.01, z) for k in range(1, 200)]
    assert ks[0] == 0 and all(b > a for a, b in zip(ks[1:], ks[2:]))
    assert K.kld_limit(2, 0.01, 3.0) == math.ceil(50 * (1 - 2 / 9 + math.sqrt(2 / 9) * 3.0) ** 3)


def test_random_injection_draws_from_free_space():
    f = LikelihoodField(room_grid())
    n = 2000
    poses = np.tile([0.5, 0.5, 0.0], (n, 1))
    w = np.full(n, 1.0 / n)
    out, _ = _resample(poses, w, 100, n, p_random=0.5, field=f)
    moved = np.any(out != [0.5, 0.5, 0.0], axis=1)
    assert 0.35 < moved.mean() < 0.65
    assert all(f.is_free(x, y) for x, y, _ in out[moved])
    assert np.all(np.abs(out[:, 2]) <= math.pi)


# --- clusters -----------------------------------------------------------------------------------
def _estimate(poses, weights):
    n = poses.shape[0]
    size = 1 << int(math.ceil(math.log2(2 * n)) + 1)
    mean, cov, rough = np.zeros(3), np.zeros((3, 3)), np.zeros((n, 3))
    ncl, wt = K.cluster_estimate(poses, weights, n, 2.0, 36 / (2 * math.pi), 36, np.full(size, -1, dtype=np.int64),
                                 np.zeros(size, dtype=np.int64), np.zeros((n, 3), dtype=np.int64),
                                 np.zeros(n, dtype=np.int64), mean, cov, 0.2, rough)
    return mean, cov, ncl, wt, rough


def test_cluster_estimate_picks_the_heaviest_cluster_with_its_covariance():
    rng = np.random.default_rng(7)
    a = np.column_stack([rng.normal(1.0, 0.05, 600), rng.normal(1.0, 0.08, 600), rng.normal(math.pi - 0.02, 0.05, 600)])
    b = np.column_stack([rng.normal(8.0, 0.05, 400), rng.normal(3.0, 0.05, 400), rng.normal(0.0, 0.05, 400)])
    poses = np.vstack([a, b])
    w = np.concatenate([np.full(600, 0.4 / 600), np.full(400, 0.6 / 400)])
    mean, cov, ncl, wt, rough = _estimate(poses, w)
    assert ncl == 2 and wt == pytest.approx(0.6)
    assert mean[:2] == pytest.approx(b[:, :2].mean(0), abs=1e-9)
    np.testing.assert_allclose(cov[:2, :2], np.cov(b[:, :2].T, bias=True), rtol=1e-6, atol=1e-12)
    assert np.all(rough[600:, :2] > 0) and np.all(rough[600:, :2] < 0.05)
    # the other cluster straddles +-pi: its heading mean must be near pi, not near 0
    w2 = np.concatenate([np.full(600, 0.9 / 600), np.full(400, 0.1 / 400)])
    mean, cov, ncl, wt, _ = _estimate(poses, w2)
    assert abs(abs(mean[2]) - (math.pi - 0.02)) < 0.02
    assert math.sqrt(cov[2, 2]) == pytest.approx(0.05, rel=0.15)
    assert np.allclose(cov, cov.T)


def test_cluster_mean_cov_is_the_estimates_statistics_for_any_cluster():
    rng = np.random.default_rng(9)
    a = np.column_stack([rng.normal(1.0, 0.05, 500), rng.normal(1.0, 0.08, 500), rng.normal(math.pi - 0.02, 0.05, 500)])
    b = np.column_stack([rng.normal(8.0, 0.05, 300), rng.normal(3.0, 0.05, 300), rng.normal(0.3, 0.05, 300)])
    poses = np.vstack([a, b])
    poses[:, 2] = np.mod(poses[:, 2] + np.pi, 2 * np.pi) - np.pi
    w = rng.random(800)
    w[500:] *= 2.0  # b is the heavier cluster
    w /= w.sum()
    n = poses.shape[0]
    size = 1 << int(math.ceil(math.log2(2 * n)) + 1)
    label = np.zeros(n, dtype=np.int64)
    mean, cov = np.zeros(3), np.zeros((3, 3))
    ncl, wt = K.cluster_estimate(poses, w, n, 2.0, 36 / (2 * math.pi), 36, np.full(size, -1, dtype=np.int64),
                                 np.zeros(size, dtype=np.int64), np.zeros((n, 3), dtype=np.int64), label, mean, cov,
                                 0.2, np.zeros((n, 3)))
    assert ncl == 2 and len(set(label[:500])) == 1 and len(set(label[500:])) == 1
    # the heaviest cluster: the very numbers the estimate wrote
    m2, c2 = np.zeros(3), np.zeros((3, 3))
    assert K.cluster_mean_cov(poses, w, n, label, label[500], m2, c2) == wt
    assert m2.tobytes() == mean.tobytes() and c2.tobytes() == cov.tobytes()
    # the other one (straddling +-pi): its weighted mean and covariance, the heading on the circle
    assert K.cluster_mean_cov(poses, w, n, label, label[0], m2, c2) == pytest.approx(w[:500].sum(), rel=1e-12)
    wn = w[:500] / w[:500].sum()
    th = math.atan2(wn @ np.sin(a[:, 2]), wn @ np.cos(a[:, 2]))
    assert abs(abs(th) - (math.pi - 0.02)) < 0.02
    np.testing.assert_allclose(m2, [wn @ a[:, 0], wn @ a[:, 1], th], rtol=0, atol=1e-12)
    d = a - m2
    d[:, 2] = np.mod(d[:, 2] + np.pi, 2 * np.pi) - np.pi
    np.testing.assert_allclose(c2, (d * wn[:, None]).T @ d, rtol=1e-9, atol=1e-15)
    # weights that sum to zero: the particles count equally, and the weight said is 0
    assert K.cluster_mean_cov(poses, np.zeros(n), n, label, label[0], m2, c2) == 0.0
    np.testing.assert_allclose(m2[:2], a[:, :2].mean(0), rtol=0, atol=1e-12)


def test_cluster_estimate_handles_many_bins():
    rng = np.random.default_rng(8)
    n = 30000
    poses = np.column_stack([rng.uniform(0, 300, n), rng.uniform(0, 300, n), rng.uniform(-np.pi, np.pi, n)])
    w = np.full(n, 1.0 / n)
    mean, cov, ncl, wt, _ = _estimate(poses, w)
    assert ncl > 1000 and np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))


# --- the filter object ----------------------------------------------------------------------------
def test_particle_filter_initialisation_and_validation():
    f = LikelihoodField(room_grid())
    cfg = AmclConfig(min_particles=50, max_particles=400, global_localization_particles_per_m2=200,
                     global_localization_max_particles=100000)
    pf = ParticleFilter(f, cfg, seed=1)
    pf.set_gaussian((1.0, 1.0, 3.1), np.diag([0.01, 0.04, 0.0]))
    p, w = pf.particles()
    assert p.shape == (400, 3) and w.sum() == pytest.approx(1.0)
    assert np.std(p[:, 0]) == pytest.approx(0.1, rel=0.15) and np.std(p[:, 1]) == pytest.approx(0.2, rel=0.15)
    assert np.all(np.abs(p[:, 2] - 3.1) < 1e-9)  # zero heading variance is allowed
    pf.set_uniform()  # 200 per m^2 of free space, a dense set larger than max_particles
    p, _ = pf.particles()
    assert p.shape[0] == pf.global_particle_count() == round(200 * f.n_free * 0.05 ** 2) > 400
    assert pf.dense and pf.capacity >= p.shape[0] and all(f.is_free(x, y) for x, y, _ in p)
    with pytest.raises(AmclError, match="dense"):
        pf.estimate()
    pf.weights[: pf.n] = 1.0 / pf.n
    assert 50 <= pf.resample(0.0) <= 400 and not pf.dense and pf.capacity == 400  # memory released
    for bad, msg in [(np.eye(2), "3x3"), (np.diag([1, 1, -1.0]), "positive"), (np.array([[1, 2, 0], [0, 1, 0], [0, 0, 1.0]]), "symmetric"),
                     (np.diag([1, np.nan, 1]), "finite")]:
        with pytest.raises(AmclError, match=msg):
            pf.set_gaussian((0, 0, 0), bad)


def test_config_refuses_inconsistent_bounds():
    from amrd.config import ConfigError, config_from_dict

    with pytest.raises(ConfigError, match="min_particles .500. must not exceed max_particles .100."):
        config_from_dict({"amcl": {"min_particles": 500, "max_particles": 100}})
    with pytest.raises(ConfigError, match="laser_min_range_m"):
        config_from_dict({"amcl": {"laser_min_range_m": 30.0}})
    with pytest.raises(ConfigError, match="kld_z"):
        config_from_dict({"amcl": {"kld_z": 0.3}})


def test_degenerate_scans_never_produce_nan():
    g = room_grid()
    amcl = Amcl(AmclConfig(min_particles=50, max_particles=300, seed=1), (0.1, 0.0, 0.0), seed=1)
    with pytest.raises(AmclError, match="no map"):
        amcl.update((0, 0, 0), np.ones(3), np.zeros(3))
    amcl.set_map(g)
    b = np.linspace(-math.pi, math.pi, 360, endpoint=False).astype(np.float32)
    for k, ranges in enumerate([np.empty(0, np.float32), np.full(360, 25.0, np.float32), np.full(360, np.inf, np.float32),
                                np.full(360, np.nan, np.float32), np.full(360, 0.01, np.float32)]):
        res = amcl.update((0.02 * (k + 1), 0.0, 0.0), ranges, b[: ranges.size])
        assert res is not None and res.beams == 0
        assert np.all(np.isfinite(res.pose)) and np.all(np.isfinite(res.covariance)) and math.isfinite(res.n_eff)
    with pytest.raises(AmclError, match="odometry pose"):
        amcl.update((0.0, float("nan"), 0.0), np.ones(3), np.zeros(3))
