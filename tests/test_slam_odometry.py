"""WheelOdometry: the MCU's wheel speeds integrated into the pose the live matcher predicts from; OdometryTrust: where the odometry holds a weak match direction (a corridor)."""

import math

import numpy as np
import pytest

from amrd.config.slam import SlamConfig
from amrd.geometry import between, compose
from amrd.maps.grid import OccupancyGrid
from amrd.sim.raycast import RayCaster
from amrd.slam import ScanMatcher
from amrd.slam.odometry import OdometryError, OdometryTrust, WheelOdometry

from conftest import SIM_OBSTACLE_THRESHOLD

SLAM = SlamConfig()  # the odometry's parameters are the slam section's

R, D = 0.08, 0.39


def wheels(v, w):
    return (v + 0.5 * D * w) / R, (v - 0.5 * D * w) / R


def test_an_arc_is_integrated_exactly_and_interpolated_between_samples():
    odo = WheelOdometry(R, D, max_gap_s=SLAM.odometry_max_gap_s, max_extrapolation_s=SLAM.odometry_max_extrapolation_s)
    v, w = 0.5, 0.8  # an arc of radius 0.625 m
    for k in range(101):  # 2 s at 50 Hz
        odo.add(10.0 + k / 50, *wheels(v, w))
    for t in (11.0, 11.37, 12.0, 12.05):
        seg, (x, y, th) = odo.pose_at(10.0 + t - 10.0)
        dt = t - 10.0
        assert seg == 0
        assert x == pytest.approx(v / w * math.sin(w * dt), abs=1e-9)
        assert y == pytest.approx(v / w * (1.0 - math.cos(w * dt)), abs=1e-9)
        assert th == pytest.approx(w * dt, abs=1e-12)
    assert odo.pose_at(12.2) is None  # past the last sample by more than max_extrapolation_s
    assert odo.pose_at(5.0) is None  # before the history


def test_a_gap_starts_a_new_segment_and_bad_samples_are_refused():
    odo = WheelOdometry(R, D, max_gap_s=0.5, max_extrapolation_s=SLAM.odometry_max_extrapolation_s)
    odo.add(1.0, *wheels(0.2, 0.0))
    odo.add(1.02, *wheels(0.2, 0.0))
    odo.add(1.01, *wheels(9.0, 0.0))  # older than the last: ignored, counted
    assert odo.out_of_order == 1
    odo.add(2.0, *wheels(0.2, 0.0))  # a 1 s hole: the motion across it is unknown
    assert odo.gaps == 1 and odo.pose_at(2.0) == (1, (0.0, 0.0, 0.0))
    for bad in ((3.0, float("nan"), 0.0), (3.0, None, 0.0), (float("inf"), 1.0, 1.0), (3.0, True, 0.0)):
        with pytest.raises(OdometryError, match="finite numbers"):
            odo.add(*bad)
    with pytest.raises(ValueError, match="wheel radius"):
        WheelOdometry(0.0, D, max_gap_s=SLAM.odometry_max_gap_s, max_extrapolation_s=SLAM.odometry_max_extrapolation_s)


# ---------------------------------------------------------------- odometry against the match

def test_odometry_trust_learns_how_good_the_odometry_is_from_well_conditioned_matches():
    """Over baselines of half a metre of well-conditioned matches: a 2 % scale error is learned as
    such, whatever the match's own millimetre jitter; a poor odometry (a step's increment 25 % long
    and 10 % sideways, persisting) leaves the threshold low; a weakly conditioned match breaks the
    baseline and teaches nothing; a turn in place carries no length."""
    rng = np.random.default_rng(2)
    cond = SLAM.odometry_learn_condition
    good, poor = OdometryTrust(0.0025, learn_condition=cond), OdometryTrust(0.0025, learn_condition=cond)
    floor, ceiling = 0.02, 0.3
    assert good.degenerate_condition((0.05, 0.0, 0.0), floor, ceiling) == floor  # nothing learned yet: the match's own
    for k in range(200):
        step = (0.05, 0.0, 0.0)
        # 2 % scale error; the match jitters by 3 mm a scan against its map (its increments: differences)
        jitter = rng.normal(0, 3e-3, (2, 2))
        good.update((0.051, 0.0, 0.0), (0.05 + jitter[0, 0] - jitter[1, 0], jitter[0, 1] - jitter[1, 1], 0.0), 0.6)
        poor.update((0.0625, 0.005, 0.0), step, 0.6)
        if k % 5 == 4:
            good.update((0.0, 0.0, 0.3), (0.0, 0.001, 0.3), 0.9)  # a turn in place: no length, its jitter only
    assert good.samples >= 8 and poor.samples >= 10
    taught = good.samples
    good.update((0.051, 0.0, 0.0), (0.3, 0.0, 0.0), 0.1)  # a weakly conditioned match teaches nothing
    for _ in range(9):  # 0.46 m: under the 0.5 m baseline counted from the weak match on
        good.update((0.051, 0.0, 0.0), (0.05, 0.0, 0.0), 0.6)
    assert good.samples == taught  # the baseline started again after it
    good.update((0.051, 0.0, 0.0), (0.05, 0.0, 0.0), 0.6)
    assert good.samples == taught + 1
    assert 0.01 < math.sqrt(good.var_per_m2) < 0.03 and 0.08 < math.sqrt(poor.var_per_m2) < 0.2
    assert good.degenerate_condition((0.05, 0.0, 0.0), floor, ceiling) == ceiling
    assert poor.degenerate_condition((0.05, 0.0, 0.0), floor, ceiling) < 0.2
    # a longer step has a larger odometry variance: the match holds more of it
    assert poor.degenerate_condition((0.2, 0.0, 0.0), floor, ceiling) == floor
    with pytest.raises(ValueError, match="match_sigma_m"):
        OdometryTrust(0.0, learn_condition=SLAM.odometry_learn_condition)


def _corridor_world(length_m):
    """A 6 m x 6 m room (its corners constrain every direction), then a plain 2 m wide corridor
    with a door recess every 10 m."""
    res = 0.05
    data = np.full((int(8.0 / res), int((length_m + 8.0) / res)), 100, np.int8)
    data[int(1.0 / res):int(7.0 / res), int(1.0 / res):int(7.0 / res)] = 0
    data[int(3.0 / res):int(5.0 / res), int(7.0 / res):int((7.0 + length_m) / res)] = 0
    for x in np.arange(12.0, 5.0 + length_m, 10.0):
        data[int(5.0 / res):int(5.3 / res), int(x / res):int((x + 1.0) / res)] = 0
    return OccupancyGrid(data, res, (0.0, 0.0, 0.0))


def test_with_good_odometry_the_match_does_not_slide_along_a_corridor():
    """A turn in a room (the odometry's error learned there), then down a corridor at 0.5 m/s, its
    end out of the laser's 12 m, with
    odometry of 2 % scale error: the match alone slides along the corridor far beyond the
    odometry's own error; with the odometry holding the corridor's weak direction it ends within
    the odometry's error, and better."""
    caster = RayCaster(_corridor_world(30.0), occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    bear = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    rng = np.random.default_rng(1)
    truth = [(2.0, 4.0, math.remainder(2.0 * math.pi * k / 60, math.tau)) for k in range(60)]
    while truth[-1][0] < 30.0:
        truth.append((truth[-1][0] + 0.05, 4.0, 0.0))
    odom = [truth[0]]
    for a, b in zip(truth[:-1], truth[1:]):
        d = between(a, b)
        odom.append(compose(odom[-1], (1.02 * d[0], d[1], d[2])))
    scans = []
    for p in truth:
        r = caster.scan(p, bear, 12.0) + rng.normal(0.0, 0.005, bear.shape)  # the corridor's end out of range
        ok = np.isfinite(r)
        scans.append((r[ok], bear[ok]))
    odom_error = math.hypot(odom[-1][0] - truth[-1][0], odom[-1][1] - truth[-1][1])
    final = {}
    enter = next(k for k, p in enumerate(truth) if p[0] > 7.0)  # into the corridor
    for sigma in (0.0, SlamConfig().odometry_match_sigma_m):
        m = ScanMatcher(SlamConfig().replaced(size_cells=1024, odometry_match_sigma_m=sigma), initial_pose=truth[0])
        for k, (r, a) in enumerate(scans):
            pose = m.process(0.1 * k, r, a, odom=odom[k]).pose
            if k == enter:
                at_entry, cov_entry = pose, m.odom_covariance
        final[sigma] = math.hypot(pose[0] - truth[-1][0], pose[1] - truth[-1][1])
        assert m.lost_scans == 0
    slid, held = final[0.0], final[SlamConfig().odometry_match_sigma_m]
    # the held stretch's covariance: along the corridor it grows as the odometry's error can
    # (2 % of 23 m), across it stays the match's
    grown = m.odom_covariance - cov_entry
    travel_error = abs((pose[0] - at_entry[0]) - (truth[-1][0] - truth[enter][0]))
    along, across = math.sqrt(grown[0, 0]), math.sqrt(max(grown[1, 1], 0.0))
    print(f"corridor, 2 % odometry: odometry alone {odom_error:.2f} m, match without the odometry's hold {slid:.2f} m, "
          f"with it {held:.2f} m; in the corridor the travel's error {travel_error:.3f} m, the odometry covariance's "
          f"std along {along:.3f} m, across {across:.4f} m")
    assert slid > 2.0 * odom_error  # the slide is real
    assert held < 0.5 * odom_error
    assert travel_error < along < 0.1 * (truth[-1][0] - truth[enter][0])
    assert across < 0.1 * along
