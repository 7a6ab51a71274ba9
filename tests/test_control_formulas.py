"""Seed §5.6 formulas against hand-computed values from the seed's numbers (r = 0.08 m,
d = 0.39 m, Kv = 0.3, Kw = 0.55, m = 37.299, q = 9.855, DC valid 15..50 %)."""

import itertools
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from amrd.config import AmrdConfig
from amrd.control import (
    ControlError,
    body_speeds,
    control_command,
    duty_cycles,
    heading_error,
    seed_heading_error,
    wheel_speed_from_duty_cycle,
    wheel_speeds,
)
from amrd.geometry import wrap_angle

R, D, M, Q, DCMIN, DCMAX = 0.08, 0.39, 37.299, 9.855, 15.0, 50.0
PI = math.pi


def test_config_defaults_are_the_seeds_numbers():
    c = AmrdConfig()
    assert (c.robot.wheel_radius_m, c.robot.axle_length_m) == (R, D)
    assert (c.controller.kv, c.controller.kw) == (0.3, 0.55)
    dc = c.robot.duty_cycle
    assert (dc.m, dc.q, dc.dc_min_pct, dc.dc_max_pct) == (M, Q, DCMIN, DCMAX)


def test_eq_3_2_and_3_4_wheel_and_turn_rate_limits():
    # eq. 3.2: omega_wheel_max = 1.1 / 0.08 = 13.75 rad/s
    assert wheel_speeds(1.1, 0.0, R, D) == pytest.approx((13.75, 13.75))
    # eq. 3.4: wheels at +-13.75 rad/s -> omega_max = 0.08 * 2 * 13.75 / 0.39 = 5.64 rad/s
    v, w = body_speeds(13.75, -13.75, R, D)
    assert v == 0.0 and w == pytest.approx(5.641, abs=1e-3)
    assert wheel_speeds(0.0, w, R, D) == pytest.approx((13.75, -13.75))


def test_eq_5_8_inverse_kinematics_round_trip():
    for v, w in [(0.5, 0.0), (0.2, 1.0), (0.0, -2.0), (0.3, -0.7)]:
        wr, wl = wheel_speeds(v, w, R, D)
        assert wr == pytest.approx((v + w * D / 2) / R) and wl == pytest.approx((v - w * D / 2) / R)
        assert body_speeds(wr, wl, R, D) == pytest.approx((v, w))
    # 0.2 m/s with 1 rad/s: (0.2 +- 0.195) / 0.08
    assert wheel_speeds(0.2, 1.0, R, D) == pytest.approx((4.9375, 0.0625))


def test_eq_5_10_duty_cycle_for_half_a_metre_per_second():
    # v = 0.5 m/s straight: omega_wheel = 6.25 rad/s, DC = 37.299 * 0.08 * 6.25 + 9.855 = 28.5045 %
    wr, wl = wheel_speeds(0.5, 0.0, R, D)
    assert (wr, wl) == pytest.approx((6.25, 6.25))
    assert duty_cycles(wr, wl, R, M, Q, DCMIN, DCMAX) == pytest.approx((28.5045, 28.5045))
    # reverse: the same magnitude with the sign of the wheel's direction
    assert duty_cycles(-6.25, 6.25, R, M, Q, DCMIN, DCMAX) == pytest.approx((-28.5045, 28.5045))


def test_duty_cycle_dead_band_and_stop():
    # 0.04 m/s rim speed: 37.299 * 0.04 + 9.855 = 11.35 % < 15 % -> raised to dc_min, direction kept
    assert duty_cycles(0.5, -0.5, R, M, Q, DCMIN, DCMAX) == pytest.approx((15.0, -15.0))
    assert duty_cycles(0.5, 0.5, R, M, Q, DCMIN, DCMAX) == pytest.approx((15.0, 15.0))
    # nothing asked: stopped, not q (9.855 % would hum without moving)
    assert duty_cycles(0.0, 0.0, R, M, Q, DCMIN, DCMAX) == (0.0, 0.0)
    assert duty_cycles(1e-4, 0.0, R, M, Q, DCMIN, DCMAX) == (0.0, 0.0)


def test_duty_cycle_above_dc_max_scales_both_wheels_keeping_the_ratio():
    # v = 1.1 m/s would need 37.299 * 1.1 + 9.855 = 50.88 % > 50 %
    assert duty_cycles(13.75, 13.75, R, M, Q, DCMIN, DCMAX) == pytest.approx((50.0, 50.0))
    w_top = (50.0 - Q) / (M * R)  # 13.4528 rad/s
    dcr, dcl = duty_cycles(20.0, 10.0, R, M, Q, DCMIN, DCMAX)
    assert dcr == pytest.approx(50.0)
    assert dcl == pytest.approx(M * R * w_top / 2 + Q)  # 29.93 %: the left wheel still runs at half the right's speed
    assert dcl == pytest.approx(29.93, abs=0.01)


W_DEAD = (DCMIN - Q) / (M * R)  # 1.7243 rad/s = 0.138 m/s: the slowest wheel speed that moves


def _rim(dc):
    return wheel_speed_from_duty_cycle(dc, R, M, Q, DCMIN) * R


def test_duty_cycle_below_the_dead_band_scales_both_wheels_up_keeping_the_arc():
    v_dead = (DCMIN - Q) / M  # 0.138 m/s
    # (0.08, 0.05) m/s rim speeds: both under 0.138 m/s. Scaled up together until the faster one is
    # at dc_min, the slower one is at 0.625 * 0.138 = 0.086 m/s, more than half-way out of the dead
    # band: both go up once more until it moves, (0.221, 0.138) m/s, the ratio (the arc) kept
    dcr, dcl = duty_cycles(0.08 / R, 0.05 / R, R, M, Q, DCMIN, DCMAX)
    assert dcl == pytest.approx(DCMIN)
    assert _rim(dcr) == pytest.approx(v_dead / 0.625) and _rim(dcr) == pytest.approx(0.2207, abs=1e-4)
    assert _rim(dcl) / _rim(dcr) == pytest.approx(0.625)
    # (0.08, 0.03): the slower one lands at 0.052 m/s, under half-way: it stops, the robot pivots
    assert duty_cycles(0.08 / R, 0.03 / R, R, M, Q, DCMIN, DCMAX) == (pytest.approx(DCMIN), 0.0)
    assert duty_cycles(0.03 / R, 0.08 / R, R, M, Q, DCMIN, DCMAX) == (0.0, pytest.approx(DCMIN))
    # directions survive the scaling: opposite wheels stay opposite, ratio kept
    dcr, dcl = duty_cycles(-0.06 / R, 0.04 / R, R, M, Q, DCMIN, DCMAX)
    assert dcl == pytest.approx(DCMIN) and dcr < -DCMIN and _rim(dcl) / _rim(dcr) == pytest.approx(-2.0 / 3.0)
    # the faster wheel above the dead band: the same rule for the slower one
    assert duty_cycles(0.3 / R, 0.05 / R, R, M, Q, DCMIN, DCMAX) == (pytest.approx(M * 0.3 + Q), 0.0)
    dcr, dcl = duty_cycles(0.3 / R, 0.1 / R, R, M, Q, DCMIN, DCMAX)
    assert dcl == pytest.approx(DCMIN) and _rim(dcr) == pytest.approx(3 * v_dead)
    # ... unless keeping the arc would pass dc_max: then the slower wheel is only rounded
    top = (DCMAX - Q) / M  # 1.076 m/s
    assert duty_cycles(0.9 * top / R, 0.1 / R, R, M, Q, DCMIN, DCMAX) == pytest.approx((M * 0.9 * top + Q, DCMIN))


def test_keeping_the_arc_never_passes_the_commanded_speed_limit():
    # a sharp turn at speed: (0.45, 0.08) m/s rim speeds. Keeping the arc would lift the slower
    # wheel to 0.138 m/s and the faster one to 0.78 m/s, past the 0.5 m/s limit: with the limit
    # given, the faster wheel keeps its own speed and the slower one is rounded (to dc_min here)
    free = duty_cycles(0.45 / R, 0.08 / R, R, M, Q, DCMIN, DCMAX)
    assert _rim(free[0]) == pytest.approx(0.45 * (DCMIN - Q) / M / 0.08)
    limited = duty_cycles(0.45 / R, 0.08 / R, R, M, Q, DCMIN, DCMAX, speed_limit_mps=0.5)
    assert limited == (pytest.approx(M * 0.45 + Q), pytest.approx(DCMIN))
    # a slow request is still sped up to keep its arc: 0.221 m/s is inside the limit
    dcr, dcl = duty_cycles(0.08 / R, 0.05 / R, R, M, Q, DCMIN, DCMAX, speed_limit_mps=0.5)
    assert _rim(dcr) == pytest.approx(0.2207, abs=1e-4) and dcl == pytest.approx(DCMIN)
    for bad in (0.0, -1.0, float("nan"), "fast"):
        with pytest.raises(ControlError, match="speed_limit_mps"):
            duty_cycles(0.08 / R, 0.05 / R, R, M, Q, DCMIN, DCMAX, speed_limit_mps=bad)
        with pytest.raises(ControlError, match="speed_limit_mps"):  # refused for a stop too
            duty_cycles(0.0, 0.0, R, M, Q, DCMIN, DCMAX, speed_limit_mps=bad)


@given(st.floats(-0.5, 0.5), st.floats(-1.5, 1.5))
def test_every_command_within_the_limits_stays_within_the_speed_limit(v, w):
    limit = 0.5
    wr, wl = wheel_speeds(v, w, R, D)
    dcr, dcl = duty_cycles(wr, wl, R, M, Q, DCMIN, DCMAX, speed_limit_mps=limit)
    for req, dc in ((wr, dcr), (wl, dcl)):
        # no wheel faster than it was asked for, unless it was the dead band that lifted it
        rim = _rim(dc) if dc else 0.0
        assert rim <= max(abs(req) * R, (DCMIN - Q) / M, limit) + 1e-9


def test_slow_request_still_turns_towards_the_target():
    # the robot heads 20 deg off a target 0.25 m away (the carrot at T = 0.25): v = 0.075 m/s,
    # omega = 0.19 rad/s, both wheels under the dead band. Raising each wheel to dc_min on its own
    # drove straight (no correction until ~33 deg); scaled together the robot turns the right way.
    v, w = control_command((0.0, 0.0, 0.0), (0.25 * math.cos(0.35), 0.25 * math.sin(0.35)), 0.3, 0.55, 0.5, 1.5)
    wr, wl = wheel_speeds(v, w, R, D)
    assert max(abs(wr), abs(wl)) * R < 0.138
    dcr, dcl = duty_cycles(wr, wl, R, M, Q, DCMIN, DCMAX)
    vr = wheel_speed_from_duty_cycle(dcr, R, M, Q, DCMIN)
    vl = wheel_speed_from_duty_cycle(dcl, R, M, Q, DCMIN)
    _v, turn = body_speeds(vr, vl, R, D)
    assert turn > 0.0  # left, towards the target
    assert _v > 0.0


@given(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0))
def test_duty_cycles_below_dc_max_put_the_faster_wheel_at_or_above_dc_min_with_its_direction(wr, wl):
    dcr, dcl = duty_cycles(wr, wl, R, M, Q, DCMIN, DCMAX)
    if max(abs(wr), abs(wl)) * R < 1e-3:
        assert (dcr, dcl) == (0.0, 0.0)
        return
    fast_req, fast_dc = (wr, dcr) if abs(wr) >= abs(wl) else (wl, dcl)
    assert abs(fast_dc) >= DCMIN - 1e-9 and math.copysign(1.0, fast_dc) == math.copysign(1.0, fast_req)
    for req, dc in ((wr, dcr), (wl, dcl)):
        assert dc == 0.0 or DCMIN - 1e-9 <= abs(dc) <= DCMAX + 1e-9
        assert dc == 0.0 or math.copysign(1.0, dc) == math.copysign(1.0, req)


def test_inverse_duty_cycle_model_with_dead_band():
    assert wheel_speed_from_duty_cycle(28.5045, R, M, Q, DCMIN) == pytest.approx(6.25)
    assert wheel_speed_from_duty_cycle(-28.5045, R, M, Q, DCMIN) == pytest.approx(-6.25)
    assert wheel_speed_from_duty_cycle(14.9, R, M, Q, DCMIN) == 0.0
    assert wheel_speed_from_duty_cycle(0.0, R, M, Q, DCMIN) == 0.0
    # dc_min itself moves at (15 - 9.855) / (37.299 * 0.08) = 1.724 rad/s = 0.138 m/s
    assert wheel_speed_from_duty_cycle(15.0, R, M, Q, DCMIN) * R == pytest.approx(0.1379, abs=1e-4)
    for w in (2.0, 5.0, 9.0, -4.0):
        dcr, _ = duty_cycles(w, w, R, M, Q, DCMIN, DCMAX)
        assert wheel_speed_from_duty_cycle(dcr, R, M, Q, DCMIN) == pytest.approx(w)


def test_eq_5_4_to_5_6_controller_by_hand():
    kv, kw = 0.3, 0.55
    # straight ahead 1 m: v = 0.3 * 1, omega = 0
    assert control_command((0, 0, 0), (1, 0), kv, kw, 0.5, 1.5) == pytest.approx((0.3, 0.0))
    # to the left: theta_e = pi/2, omega = 0.55 * pi/2 = 0.8639 rad/s
    assert control_command((0, 0, 0), (0, 1), kv, kw, 0.5, 1.5) == pytest.approx((0.3, 0.55 * PI / 2))
    # 3-4-5 triangle from a pose facing +y: d = 5, theta_n = atan2(4, 3) = 0.9273, theta_e = -0.6435
    v, w = control_command((1, 1, PI / 2), (4, 5), kv, kw, 10.0, 10.0)
    assert v == pytest.approx(1.5) and w == pytest.approx(0.55 * (math.atan2(4, 3) - PI / 2))
    # at the target: nothing to do
    assert control_command((2, 3, 1.0), (2, 3), kv, kw, 0.5, 1.5) == (0.0, 0.0)


def test_speed_limits_scale_v_and_omega_together():
    # 10 m ahead: v = 3 m/s > 0.5 -> 0.5; omega 0
    assert control_command((0, 0, 0), (10, 0), 0.3, 0.55, 0.5, 1.5) == pytest.approx((0.5, 0.0))
    # behind, 1 m: theta_e ~ pi, omega = 1.728 > 1.5: both scaled by 1.5 / 1.728, curvature kept
    v, w = control_command((0, 0, 0), (-1, 1e-9), 0.3, 0.55, 0.5, 1.5)
    assert w == pytest.approx(1.5)
    assert v / w == pytest.approx(0.3 / (0.55 * PI), rel=1e-6)
    assert v >= 0.0


ANGLES = [-5 * PI / 6, -2 * PI / 3, -PI / 3, -PI / 6, 0.0, PI / 6, PI / 3, 2 * PI / 3, 5 * PI / 6, PI]


def test_heading_error_every_quadrant_pair_turns_the_short_way():
    quadrant_pairs = set()
    for tr, tn in itertools.product(ANGLES, ANGLES):
        e = heading_error(tr, tn)
        assert -PI < e <= PI
        assert math.isclose(math.cos(e), math.cos(tn - tr), abs_tol=1e-12)
        assert math.isclose(math.sin(e), math.sin(tn - tr), abs_tol=1e-12)
        # the short way: never more than half a turn
        assert abs(e) <= PI
        quadrant_pairs.add((min(3, int((tr + PI) // (PI / 2))), min(3, int((tn + PI) // (PI / 2)))))
    assert len(quadrant_pairs) == 16  # every pair of quadrants was exercised


def test_seed_special_case_agrees_with_the_wrap_on_wrapped_inputs():
    """The seed's fix equals wrap(theta_n - theta_r) for every wrapped pair except the exact
    half-turn tie (both turn directions are equally short there)."""
    agree = differ_tie = 0
    grid = [k * PI / 12 for k in range(-11, 13)]  # (-pi, pi]
    for tr, tn in itertools.product(grid, grid):
        seed = seed_heading_error(tr, tn)
        ours = heading_error(tr, tn)
        if math.isclose(abs(tn - tr), PI, abs_tol=1e-12):
            assert abs(seed) == pytest.approx(PI) and abs(ours) == pytest.approx(PI)
            differ_tie += seed != pytest.approx(ours)
            continue
        assert seed == pytest.approx(ours, abs=1e-12), (tr, tn)
        agree += 1
    assert agree > 500
    # without the fix (plain difference) the robot turns the long way in many of these cases
    long_way = sum(abs(tn - tr) > PI for tr, tn in itertools.product(grid, grid))
    assert long_way > 100


def test_seed_special_case_fails_for_unwrapped_heading_but_the_wrap_does_not():
    tr_wrapped, tn = -3.0, 2.5
    tr_unwrapped = tr_wrapped - 2 * PI  # an odometry heading that went once round clockwise
    assert heading_error(tr_unwrapped, tn) == pytest.approx(heading_error(tr_wrapped, tn))
    assert abs(seed_heading_error(tr_unwrapped, tn)) > PI  # long way round


def test_controller_turns_the_short_way_from_every_heading():
    """First command's omega has the sign of the wrapped error for targets all around."""
    for k in range(24):
        th = -PI + (k + 0.5) * 2 * PI / 24
        for a in ANGLES:
            tx, ty = math.cos(a), math.sin(a)
            _, w = control_command((0.0, 0.0, th), (tx, ty), 0.3, 0.55, 0.5, 1.5)
            e = wrap_angle(a - th)
            if abs(abs(e) - PI) > 1e-9:
                assert math.copysign(1, w) == math.copysign(1, e) or e == 0.0


def test_closed_loop_reaches_the_point_with_the_seeds_gains():
    """Unicycle integration (the seed's Simulink assumption: constant speed per sample)."""
    x, y, th = 0.0, 0.0, PI  # facing away
    target = (2.0, 1.0)
    dt = 0.05
    for _ in range(2000):
        v, w = control_command((x, y, th), target, 0.3, 0.55, 0.5, 1.5)
        wr, wl = wheel_speeds(v, w, R, D)
        dcr, dcl = duty_cycles(wr, wl, R, M, Q, DCMIN, DCMAX)
        wr = wheel_speed_from_duty_cycle(dcr, R, M, Q, DCMIN)
        wl = wheel_speed_from_duty_cycle(dcl, R, M, Q, DCMIN)
        v, w = body_speeds(wr, wl, R, D)
        x += v * math.cos(th) * dt
        y += v * math.sin(th) * dt
        th = wrap_angle(th + w * dt)
        if math.hypot(target[0] - x, target[1] - y) < 0.15:
            break
    assert math.hypot(target[0] - x, target[1] - y) < 0.15


@pytest.mark.parametrize("call", [
    lambda: control_command((0, 0, float("nan")), (1, 0), 0.3, 0.55, 0.5, 1.5),
    lambda: control_command((0, 0), (1, 0), 0.3, 0.55, 0.5, 1.5),
    lambda: control_command((0, 0, 0), (1, 0), -0.3, 0.55, 0.5, 1.5),
    lambda: control_command((0, 0, 0), (1, 0), 0.3, 0.55, 0.0, 1.5),
    lambda: wheel_speeds(float("inf"), 0, R, D),
    lambda: wheel_speeds(0.1, 0, 0.0, D),
    lambda: duty_cycles(1.0, 1.0, R, M, Q, 50.0, 15.0),
    lambda: duty_cycles("x", 1.0, R, M, Q, DCMIN, DCMAX),
    lambda: wheel_speed_from_duty_cycle(float("nan"), R, M, Q, DCMIN),
    lambda: wheel_speed_from_duty_cycle(20.0, R, -1.0, Q, DCMIN),
])
def test_bad_inputs_raise_control_error_naming_the_value(call):
    with pytest.raises(ControlError) as exc:
        call()
    assert any(w in str(exc.value) for w in ("must be", "need"))


def test_keyboard_velocity_is_what_the_mcu_keyboard_duty_cycles_drive():
    from amrd.control import duty_cycles, keyboard_duty_cycles, keyboard_keys, keyboard_velocity, wheel_speeds
    c = AmrdConfig()
    r, dc, fw = c.robot, c.robot.duty_cycle, c.mcu.firmware
    assert keyboard_keys(0.25, -0.8) == (1, -1) and keyboard_keys(0.0, 1e-9) == (0, 0) and keyboard_keys(-0.1, 0.0) == (-1, 0)
    for keys in itertools.product((-1, 0, 1), repeat=2):
        v, w = keyboard_velocity(*keys, r, fw)
        want = keyboard_duty_cycles(*keys, fw.keyboard_linear_dc_pct, fw.keyboard_angular_dc_pct)
        # back through the forward model: the same duty cycles (a wheel in the dead band stands still)
        got = duty_cycles(*wheel_speeds(v, w, r.wheel_radius_m, r.axle_length_m), r.wheel_radius_m, dc.m, dc.q, dc.dc_min_pct, 100.0)
        for g, d in zip(got, want, strict=True):
            assert g == pytest.approx(d if abs(d) >= dc.dc_min_pct else 0.0, abs=1e-9), (keys, got, want)
    # the seed platform's forward key: (25 % - q) / m, well above the arbiter's 0.25 m/s
    assert keyboard_velocity(1, 0, r, fw)[0] == pytest.approx((25.0 - dc.q) / dc.m)
