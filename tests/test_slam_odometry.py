"""WheelOdometry: the MCU's wheel speeds integrated into the pose the live matcher predicts from."""

import math

import pytest

from amrd.slam.odometry import OdometryError, WheelOdometry

R, D = 0.08, 0.39


def wheels(v, w):
    return (v + 0.5 * D * w) / R, (v - 0.5 * D * w) / R


def test_an_arc_is_integrated_exactly_and_interpolated_between_samples():
    odo = WheelOdometry(R, D)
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
    odo = WheelOdometry(R, D, max_gap_s=0.5)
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
        WheelOdometry(0.0, D)
