"""The MCU program (outlier rejection, enable bits, keyboard, control modes) and the tuning ramp."""

import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from amrd.config import config_from_dict
from amrd.control import controller
from amrd.geometry import wrap_angle
from amrd.protocol.fixedpoint import I2C_SEED
from amrd.protocol.i2c_messages import DataAddress, I2CCodec
from amrd.protocol.mcu_logic import McuLogic, McuParams, accept_angle_exact, accept_angle_seed, accept_linear
from amrd.protocol.ramp import RampError, tuning_ramp

PI = math.pi
C = I2CCodec("seed")


# McuParams from the config with some fields changed, by their names in the config sections
_PARAM_PATHS = {
    "angle_rule": "mcu.outlier.angle_rule", "linear_threshold_m": "mcu.outlier.linear_threshold_m",
    "angular_threshold_rad": "mcu.outlier.angular_threshold_rad", "encoding": "mcu.i2c.encoding",
    "control_mode": "mcu.control_mode", "dc_min_pct": "robot.duty_cycle.dc_min_pct",
    "dc_max_pct": "robot.duty_cycle.dc_max_pct",
}


def mcu_params(**fields) -> McuParams:
    """McuParams with ``fields`` changed; a name not in ``_PARAM_PATHS`` is a firmware field."""
    tree: dict = {}
    for name, value in fields.items():
        *sections, key = _PARAM_PATHS.get(name, f"mcu.firmware.{name}").split(".")
        node = tree
        for sec in sections:
            node = node.setdefault(sec, {})
        node[key] = value
    return McuParams.from_config(config_from_dict(tree))


def send_pose(mcu, pose, now=0.0, codec=C):
    for d in codec.localization(*pose):
        mcu.on_i2c(d, now)


# --- outlier rejection --------------------------------------------------------------------------


def test_linear_rejection_eq_3_7():
    assert accept_linear(0.49, 0.0, 0.5)
    assert not accept_linear(0.5, 0.0, 0.5)  # strict, as eq. 3.7
    assert accept_linear(-0.2, 0.2, 0.5)  # across zero the difference is the sum of magnitudes
    assert not accept_linear(-0.3, 0.3, 0.5)


def test_unit_delay_starts_at_zero_so_a_far_first_pose_sticks_without_the_ramp():
    mcu = McuLogic(McuParams())
    for _ in range(20):
        send_pose(mcu, (3.0, -2.0, 2.5))
    assert mcu.loc == [0.0, 0.0, 0.0]
    assert mcu.counters.rejected == {"x": 20, "y": 20, "theta": 20}


def test_angle_wrap_across_pi_is_accepted_both_rules():
    for rule in (accept_angle_exact, accept_angle_seed):
        assert rule(-3.10, 3.10, 1.5)  # 0.083 rad across +-pi
        assert rule(3.0, -3.0, 1.5)
        assert not rule(-1.0, 1.0, 1.5)  # 2 rad across zero
        assert rule(-0.7, 0.7, 1.5)


def test_seed_rule_equals_the_exact_difference_inside_the_range():
    """For T < pi and values in [-pi, pi] eq. 3.8/3.9 accept exactly what |wrap(a-b)| < T accepts;
    checked on a dense grid (this is what the seed's Simulink scheme computes)."""
    rng = random.Random(5)
    for _ in range(20000):
        a, b = rng.uniform(-PI, PI), rng.uniform(-PI, PI)
        t = rng.choice([0.3, 1.0, 1.5, 2.5])
        d = abs(math.remainder(a - b, 2 * PI))
        if abs(d - t) < 1e-9:
            continue  # exactly on the threshold, floating-point order decides
        assert accept_angle_seed(a, b, t) == accept_angle_exact(a, b, t), (a, b, t)


@pytest.mark.parametrize(
    "new, held",
    [
        (3.1416, 3.10),  # the wide 0.0001 encoding of pi rounds above pi
        (-3.1416, -3.10),
        (3.1416, -3.1416),
        (3.20, -3.05),  # an unwrapped heading sent by a client that does not wrap
    ],
)
def test_seed_rule_and_exact_wrap_disagree_just_outside_pi(new, held):
    assert accept_angle_exact(new, held, 1.5)
    assert not accept_angle_seed(new, held, 1.5)


def test_heading_sticks_near_pi_with_the_seed_rule_and_wide_encoding():
    """With the 0.0001 encoding a robot facing +-pi sends 3.1416: the seed rule rejects it forever,
    the exact rule follows (stored wrapped)."""
    wide = I2CCodec("wide")
    for rule, expect_follow in (("seed", False), ("exact", True)):
        mcu = McuLogic(mcu_params(angle_rule=rule, encoding="wide"))
        for th in (1.0, 2.0, 3.0):
            send_pose(mcu, (0.0, 0.0, th), codec=wide)
        # a sender that rounds pi naively (our codec's localization() does not, see below)
        mcu.on_i2c(wide.encode_float(DataAddress.LOC_THETA, math.pi), 0.0)
        if expect_follow:
            assert mcu.loc[2] == pytest.approx(-math.pi + (3.1416 - math.pi), abs=1e-9)
        else:
            assert mcu.loc[2] == pytest.approx(3.0)
            assert mcu.counters.rejected["theta"] == 1


def test_the_codec_keeps_headings_near_pi_inside_the_seed_range():
    wide = I2CCodec("wide")
    assert wide.heading_for_wire(math.pi) == pytest.approx(3.1415)
    assert wide.heading_for_wire(-math.pi) == pytest.approx(3.1415)  # wrapped to +pi first
    assert wide.heading_for_wire(-3.14159) == pytest.approx(-3.1415)
    assert wide.heading_for_wire(3.0) == 3.0
    assert C.heading_for_wire(math.pi) == math.pi  # 3.14 is inside already
    # so a seed-rule MCU follows the robot across +-pi with the wide encoding
    mcu = McuLogic(mcu_params(angle_rule="seed", encoding="wide"))
    for th in (1.0, 2.0, 3.0, math.pi, -3.1, -3.0):
        for d in wide.localization(0.0, 0.0, th):
            mcu.on_i2c(d, 0.0)
        assert mcu.loc[2] == pytest.approx(wide.floats.quantize(wide.heading_for_wire(th)))
    assert mcu.counters.rejected["theta"] == 0


def test_outlier_thresholds_are_configurable():
    mcu = McuLogic(mcu_params(linear_threshold_m=0.2, angular_threshold_rad=0.3))
    send_pose(mcu, (0.19, 0.25, 0.29))
    assert mcu.loc == pytest.approx([0.19, 0.0, 0.29])


def test_garbage_writes_are_dropped_and_counted():
    mcu = McuLogic(McuParams())
    send_pose(mcu, (0.3, 0.3, 0.3))
    for bad in (b"\x01\x07\x00\x10", b"\x04\x01\x00\x00", b"\x01\x01\x00", b""):
        mcu.on_i2c(bad, 0.0)
    assert mcu.loc == pytest.approx([0.3, 0.3, 0.3])
    assert mcu.counters.decode_errors == 4
    assert mcu.feedback_values(15) == {"b1": 1, "b2": 0, "b3": 0}  # last 3 value bytes as they arrived


# --- enable bits and keyboard ------------------------------------------------------------------


def test_enable_bits_keep_old_value_on_anything_but_0_1():
    mcu = McuLogic(McuParams())
    mcu.on_i2c(b"\x0b\x01\x01\x00", 0.0)
    assert (mcu.lrb, mcu.prb) == (1, 1)
    mcu.on_i2c(b"\x0b\x02\x00\x00", 0.0)  # LRB byte corrupted, PRB byte legal
    assert (mcu.lrb, mcu.prb) == (1, 0)
    mcu.on_i2c(b"\x0b\xff\x80\x00", 0.0)
    assert (mcu.lrb, mcu.prb) == (1, 0)
    assert mcu.counters.invalid_enable == 2
    assert mcu.feedback_values(11) == {"lrb": True, "prb": False}


def keyboard(mcu, linear, angular, now, times=2):
    """As the i2c_writer sends a keyboard command: ``times`` writes back to back."""
    for _ in range(times):
        mcu.on_i2c(C.encode_keyboard(linear, angular), now)


def test_keyboard_command_moves_for_one_second_at_predefined_duty_cycles():
    p = mcu_params(keyboard_linear_dc_pct=25.0, keyboard_angular_dc_pct=20.0, keyboard_duration_s=1.0)
    mcu = McuLogic(p)
    keyboard(mcu, 1, 0, 10.0)
    assert mcu.step(10.5) == (25.0, 25.0)
    assert mcu.feedback_values(10) == {"keyboard_enable": True, "forward": True, "reverse": False, "left": False, "right": False}
    assert mcu.step(11.01) == (0.0, 0.0)
    assert mcu.feedback_values(10)["keyboard_enable"] is False
    keyboard(mcu, 0, 1, 12.0)  # counter-clockwise: right wheel forward
    assert mcu.step(12.1) == (20.0, -20.0)
    keyboard(mcu, -1, -1, 12.2)  # a new command restarts the second
    assert mcu.step(13.1) == (-45.0, -5.0)
    assert mcu.feedback_values(14) == {"motor_enable": True, "dir_right": False, "dir_left": False}
    mcu.on_i2c(C.encode_keyboard(0, 0), 13.15)  # zero stops at once
    assert mcu.step(13.16) == (0.0, 0.0)
    mcu.on_i2c(b"\x0a\x02\x00\x00", 13.2)  # illegal command ignored
    assert mcu.counters.invalid_keyboard == 1 and mcu.step(13.3) == (0.0, 0.0)


# --- control modes ---------------------------------------------------------------------------------


def test_computer_mode_applies_received_duty_cycles_with_a_watchdog():
    mcu = McuLogic(mcu_params(control_mode="computer", command_timeout_s=0.5))
    assert mcu.step(0.0) == (0.0, 0.0)
    for _ in range(2):  # a step larger than dc_jump_threshold_pct needs a confirming write
        for d in C.duty_cycles(30.0, -22.5):
            mcu.on_i2c(d, 1.0)
    assert mcu.step(1.2) == (30.0, -22.5)
    assert mcu.feedback_values(13) == {"dc_right": 30, "dc_left": 22, "motor_enable": True}
    assert mcu.feedback_values(16) == {"value": 30.0} and mcu.feedback_values(17) == {"value": -22.5}
    mcu.on_i2c(C.encode_float(DataAddress.DC_RIGHT, 120.0), 1.3)  # beyond 100 %: ignored
    assert mcu.counters.invalid_duty_cycle == 1
    assert mcu.step(1.4) == (30.0, -22.5)
    assert mcu.step(1.6) == (0.0, 0.0)  # no DC for 0.6 s: motors stop
    assert mcu.motor_enable is False


def test_mcu_mode_runs_the_daemon_controller_when_lrb_and_prb():
    p = mcu_params(control_mode="mcu")
    mcu = McuLogic(p)
    send_pose(mcu, (0.4, 0.2, 0.3))
    for d in C.path_point(1.5, 1.0):
        mcu.on_i2c(d, 0.0)
    assert mcu.step(0.1) == (0.0, 0.0)  # LRB/PRB still 0
    mcu.on_i2c(C.encode_enable(1, 1), 0.1)
    assert mcu.step(0.1) == (0.0, 0.0)  # raised only by a repeated enable write
    mcu.on_i2c(C.encode_enable(1, 1), 0.1)
    got = mcu.step(0.2)
    v, w = controller.control_command((0.4, 0.2, 0.3), (1.5, 1.0), p.controller.kv, p.controller.kw, p.controller.max_linear_speed_mps, p.controller.max_angular_speed_radps)
    wr, wl = controller.wheel_speeds(v, w, p.robot.wheel_radius_m, p.robot.axle_length_m)
    want = controller.duty_cycles(wr, wl, p.robot.wheel_radius_m, p.robot.duty_cycle.m, p.robot.duty_cycle.q, p.robot.duty_cycle.dc_min_pct, p.robot.duty_cycle.dc_max_pct)
    assert got == pytest.approx(tuple(want))
    assert got != (0.0, 0.0)
    mcu.on_i2c(C.encode_enable(1, 0), 0.3)  # PRB dropped at the end of the path
    assert mcu.step(0.4) == (0.0, 0.0)


def test_params_validation():
    with pytest.raises(ValueError, match="angle_rule"):
        mcu_params(angle_rule="fuzzy")
    with pytest.raises(ValueError, match="control_mode"):
        mcu_params(control_mode="remote")
    with pytest.raises(ValueError, match="linear_threshold_m"):
        mcu_params(linear_threshold_m=0.0)
    with pytest.raises(ValueError, match="unknown UART message id"):
        McuLogic(McuParams()).feedback_values(4)



# --- defences against corrupted I2C bytes ------------------------------------------------------------


def duty(mcu, dcr, dcl, now, times=1):
    for _ in range(times):
        for d in C.duty_cycles(dcr, dcl):
            mcu.on_i2c(d, now)


def test_one_bit_turns_the_enable_write_into_a_keyboard_write_and_that_alone_does_not_move():
    enable = C.encode_enable(1, 1)
    flipped = bytes([enable[0] ^ 0x01]) + enable[1:]
    assert flipped == C.encode_keyboard(1, 1)  # the failure seen in the e2e run
    mcu = McuLogic(McuParams())
    mcu.on_i2c(flipped, 5.0)
    assert mcu.step(5.01) == (0.0, 0.0) and not mcu.keyboard_active()
    assert mcu.counters.keyboard_unconfirmed == 1
    # the seed's behaviour, with the confirmation switched off: a second of "forward and left"
    seed = McuLogic(mcu_params(keyboard_confirm=False))
    seed.on_i2c(flipped, 5.0)
    assert seed.step(5.01) == (45.0, 5.0) and seed.keyboard_active()


def test_a_keyboard_command_needs_two_consecutive_equal_writes_within_the_window():
    p = mcu_params(keyboard_confirm_window_s=0.25)
    mcu = McuLogic(p)
    mcu.on_i2c(C.encode_keyboard(1, 0), 1.0)
    mcu.on_i2c(C.encode_keyboard(0, 1), 1.0)  # a different command does not confirm the first
    assert mcu.step(1.01) == (0.0, 0.0)
    mcu.on_i2c(C.encode_keyboard(0, 1), 1.5)  # equal, but 0.5 s later: too late
    assert mcu.step(1.51) == (0.0, 0.0)
    mcu.on_i2c(b"\x0a\x01\x07\x00", 1.6)  # an illegal write between breaks the pair
    mcu.on_i2c(C.encode_keyboard(0, 1), 1.6)
    assert mcu.step(1.61) == (0.0, 0.0) and mcu.counters.invalid_keyboard == 1
    mcu.on_i2c(C.encode_keyboard(0, 1), 1.7)  # the pair (1.6, 1.7)
    assert mcu.step(1.71) == (20.0, -20.0)
    assert mcu.counters.keyboard_unconfirmed == 4
    mcu.on_i2c(C.encode_keyboard(0, 1), 1.8)  # a held key repeats: each repeat extends the second
    assert mcu.step(2.75) == (20.0, -20.0) and mcu.step(2.81) == (0.0, 0.0)
    keyboard(mcu, 1, 0, 3.0)
    mcu.on_i2c(C.encode_keyboard(0, 0), 3.1)  # a single stop acts at once
    assert mcu.step(3.11) == (0.0, 0.0) and mcu.keyboard == (0, 0)


def test_keyboard_motion_yields_to_computer_mode_driving_but_a_stop_is_always_obeyed():
    mcu = McuLogic(mcu_params(control_mode="computer", command_timeout_s=0.5))
    duty(mcu, 30.0, 30.0, 1.0, times=2)
    assert mcu.step(1.0) == (30.0, 30.0) and mcu.autonomous_engaged(1.0)
    keyboard(mcu, 1, 1, 1.1)  # even confirmed, it does not take the wheels from the controller
    assert mcu.step(1.1) == (30.0, 30.0) and not mcu.keyboard_active()
    assert mcu.counters.keyboard_overridden == 1
    duty(mcu, 25.0, 25.0, 1.2)
    mcu.on_i2c(C.encode_keyboard(0, 0), 1.2)  # a stop is taken at once
    assert mcu.keyboard == (0, 0)
    # navigation idle (the controller sends zero duty cycles): teleoperation works
    duty(mcu, 0.0, 0.0, 2.0, times=2)
    assert mcu.step(2.0) == (0.0, 0.0) and not mcu.autonomous_engaged(2.0)
    keyboard(mcu, 1, 0, 2.1)
    assert mcu.step(2.1) == (25.0, 25.0)
    # after the watchdog stopped a silent computer, too
    mcu2 = McuLogic(mcu_params(control_mode="computer", command_timeout_s=0.5))
    duty(mcu2, 30.0, 30.0, 1.0, times=2)
    assert mcu2.step(1.6) == (0.0, 0.0) and not mcu2.autonomous_engaged(1.6)
    keyboard(mcu2, -1, 0, 1.7)
    assert mcu2.step(1.7) == (-25.0, -25.0)
    # switched off: keyboard overrides the controller, as on the seed's MCU
    mcu3 = McuLogic(mcu_params(control_mode="computer", keyboard_yields_to_autonomous=False))
    duty(mcu3, 30.0, 30.0, 1.0, times=2)
    keyboard(mcu3, 1, 0, 1.1)
    assert mcu3.step(1.1) == (25.0, 25.0)


def test_keyboard_motion_yields_to_the_mcu_controller_while_lrb_and_prb():
    mcu = McuLogic(mcu_params(control_mode="mcu"))
    for _ in range(2):
        mcu.on_i2c(C.encode_enable(1, 1), 0.0)
    assert mcu.autonomous_engaged(0.0)
    keyboard(mcu, 1, 1, 0.1)
    assert not mcu.keyboard_active(0.1) and mcu.counters.keyboard_overridden == 1
    mcu.on_i2c(C.encode_enable(1, 0), 0.2)  # PRB dropped (end of the path): teleoperation works
    keyboard(mcu, 1, 1, 0.3)
    assert mcu.step(0.3) == (45.0, 5.0)


def test_in_mcu_mode_enable_bits_rise_only_on_a_repeated_write_and_clear_at_once():
    mcu = McuLogic(mcu_params(control_mode="mcu"))
    keyboard_write = C.encode_keyboard(1, 1)
    flipped = bytes([keyboard_write[0] ^ 0x01]) + keyboard_write[1:]
    assert flipped == C.encode_enable(1, 1)  # a key press that turned into "drive autonomously"
    mcu.on_i2c(flipped, 1.0)
    assert (mcu.lrb, mcu.prb) == (0, 0) and mcu.counters.enable_unconfirmed == 2
    mcu.on_i2c(C.encode_enable(1, 0), 1.1)
    mcu.on_i2c(C.encode_enable(1, 0), 1.1)
    assert (mcu.lrb, mcu.prb) == (1, 0)
    mcu.on_i2c(C.encode_enable(1, 1), 1.2)  # the previous write differs: PRB stays down
    assert (mcu.lrb, mcu.prb) == (1, 0)
    mcu.on_i2c(C.encode_enable(1, 1), 1.2)
    assert (mcu.lrb, mcu.prb) == (1, 1)
    mcu.on_i2c(C.encode_enable(1, 0), 1.3)  # clearing a bit is taken at once
    assert (mcu.lrb, mcu.prb) == (1, 0)
    seed = McuLogic(mcu_params(control_mode="mcu", enable_confirm=False))
    seed.on_i2c(flipped, 1.0)
    assert (seed.lrb, seed.prb) == (1, 1)
    # computer mode: the bits only report state, the seed's behaviour is kept
    comp = McuLogic(mcu_params(control_mode="computer"))
    comp.on_i2c(C.encode_enable(1, 1), 1.0)
    assert (comp.lrb, comp.prb) == (1, 1)


def test_a_duty_cycle_outlier_is_held_until_the_next_write_confirms_it():
    # (range check off: the outlier filter alone)
    mcu = McuLogic(mcu_params(control_mode="computer", dc_jump_threshold_pct=10.0, dc_confirm_tolerance_pct=3.0, dc_range_check=False))
    duty(mcu, 30.0, 30.0, 0.0)  # a first step from 0 is held ...
    assert mcu.step(0.0) == (0.0, 0.0) and mcu.counters.dc_held == 2
    duty(mcu, 31.0, 30.5, 0.05)  # ... and confirmed by the next, nearly equal, write
    assert mcu.step(0.05) == (31.0, 30.5) and mcu.counters.dc_confirmed == 2
    duty(mcu, 35.0, 24.0, 0.1)  # small changes apply at once
    assert mcu.step(0.1) == (35.0, 24.0)
    # bit 6 of the integer byte flipped: 35 -> 99; it never reaches the motor
    bad = bytearray(C.encode_float(DataAddress.DC_RIGHT, 35.0))
    bad[2] ^= 0x40
    assert C.decode(bytes(bad)).value == 99.0
    mcu.on_i2c(bytes(bad), 0.15)
    mcu.on_i2c(C.encode_float(DataAddress.DC_LEFT, 24.0), 0.15)
    assert mcu.step(0.15) == (35.0, 24.0)
    assert mcu.feedback_values(16) == {"value": 99.0}  # the debug echo still shows what arrived
    duty(mcu, 34.0, 24.0, 0.2)  # the true value follows; the outlier is forgotten
    assert mcu.step(0.2) == (34.0, 24.0)
    # the wheel addresses swapped (0x10 <-> 0x11 is one bit) while turning in place
    duty(mcu, 30.0, -30.0, 0.25, times=2)
    assert mcu.step(0.25) == (30.0, -30.0)
    mcu.on_i2c(C.encode_float(DataAddress.DC_LEFT, 30.0), 0.3)
    mcu.on_i2c(C.encode_float(DataAddress.DC_LEFT, -30.0), 0.3)
    assert mcu.step(0.3) == (30.0, -30.0)
    # a localization write that landed on 0x11 (0x01 -> 0x11 is one bit): x = 2.5 m as 2.5 %
    mcu.on_i2c(bytes([0x11]) + C.encode_float(DataAddress.LOC_X, 2.5)[1:], 0.35)
    assert mcu.step(0.35) == (30.0, -30.0)
    # switched off: the seed's behaviour, the outlier drives the wheel until the next write
    seed = McuLogic(mcu_params(control_mode="computer", dc_outlier_rejection=False, dc_range_check=False))
    duty(seed, 35.0, 24.0, 0.0)
    seed.on_i2c(bytes(bad), 0.05)
    assert seed.step(0.05) == (99.0, 24.0)


def test_duty_cycles_the_daemon_never_sends_are_dropped():
    p = mcu_params(control_mode="computer", dc_min_pct=15.0, dc_max_pct=50.0)
    mcu = McuLogic(p)
    duty(mcu, 15.0, -50.0, 0.0, times=2)  # the range's ends are legal
    assert mcu.step(0.0) == (15.0, -50.0)
    for bad in (14.99, 50.01, -7.0, 88.0):
        duty(mcu, bad, bad, 0.05, times=2)  # even repeated
    assert mcu.step(0.05) == (15.0, -50.0) and mcu.counters.invalid_duty_cycle == 16
    duty(mcu, 0.0, 0.0, 0.1)  # zero is a stop: legal, and applied at once
    assert mcu.step(0.1) == (0.0, 0.0)
    off = McuLogic(mcu_params(control_mode="computer", dc_range_check=False))
    duty(off, 7.0, 7.0, 0.0)
    assert off.step(0.0) == (7.0, 7.0)


def test_a_single_zero_stops_its_wheel_at_once():
    mcu = McuLogic(mcu_params(control_mode="computer"))
    duty(mcu, 30.0, 30.0, 0.0, times=2)
    # the stop's first right-wheel write was lost: the second one alone stops the wheel
    mcu.on_i2c(C.encode_float(DataAddress.DC_LEFT, 0.0), 0.05)
    mcu.on_i2c(C.encode_float(DataAddress.DC_RIGHT, 0.0), 0.05)
    mcu.on_i2c(C.encode_float(DataAddress.DC_LEFT, 0.0), 0.05)
    assert mcu.step(0.05) == (0.0, 0.0)


def test_only_applied_duty_cycles_feed_the_watchdog():
    mcu = McuLogic(mcu_params(control_mode="computer", command_timeout_s=0.5))
    duty(mcu, 20.0, 20.0, 0.0, times=2)
    assert mcu.step(0.0) == (20.0, 20.0)
    t = 0.0
    for k in range(12):  # a stream of unconfirmed outliers (alternating far values) only
        t += 0.05
        v = 48.0 if k % 2 else -40.0
        duty(mcu, v, v, t)
        mcu.step(t)
    assert mcu.counters.invalid_duty_cycle == 0 and mcu.counters.dc_held == 2 + 24
    assert mcu.step(0.51) == (0.0, 0.0) and mcu.counters.dc_watchdog_stops == 1
    assert mcu.dc_applied == [0.0, 0.0]  # it starts again from standstill
    duty(mcu, 20.0, 20.0, 0.7, times=2)
    assert mcu.step(0.7) == (20.0, 20.0)


def test_defence_parameters_come_from_the_config_and_are_validated():
    cfg = config_from_dict({"mcu": {"firmware": {"keyboard_confirm": False, "dc_jump_threshold_pct": 25.0,
                                                "dc_outlier_rejection": False, "keyboard_yields_to_autonomous": False,
                                                "dc_range_check": False}}})
    p = McuParams.from_config(cfg)
    assert (p.mcu.firmware.keyboard_confirm, p.mcu.firmware.dc_jump_threshold_pct, p.mcu.firmware.dc_outlier_rejection, p.mcu.firmware.keyboard_yields_to_autonomous, p.mcu.firmware.dc_range_check) == (False, 25.0, False, False, False)
    d = McuParams.from_config(config_from_dict({}))
    assert d.mcu.firmware.keyboard_confirm and d.mcu.firmware.dc_outlier_rejection and d.mcu.firmware.keyboard_yields_to_autonomous and d.mcu.firmware.dc_range_check  # on by default
    for name in ("dc_jump_threshold_pct", "dc_confirm_tolerance_pct", "keyboard_confirm_window_s"):
        with pytest.raises(ValueError, match=name):
            mcu_params(**{name: -1.0})

# --- tuning ramp ---------------------------------------------------------------------------------


def run_ramp_through_mcu(target, start=(0.0, 0.0, 0.0), params=None, margin=0.9):
    params = params if params is not None else McuParams()
    mcu = McuLogic(params)
    mcu.loc = list(start)
    steps = tuning_ramp(target, params.mcu.outlier.linear_threshold_m, params.mcu.outlier.angular_threshold_rad, margin, start=start, resolution=I2C_SEED.resolution)
    for p in steps:
        send_pose(mcu, p)
    return mcu, steps


@pytest.mark.parametrize(
    "target",
    [
        (3.0, -2.0, 2.5),
        (-7.3, 12.81, -3.14),  # negative values, theta near -pi
        (0.2, -0.1, 3.14),  # theta near +pi
        (-100.0, 0.0, -1.2),
        (0.0, 0.0, 0.0),
    ],
)
@pytest.mark.parametrize("rule", ["exact", "seed"])
def test_ramp_locks_the_mcu_filter(target, rule):
    mcu, steps = run_ramp_through_mcu(target, params=mcu_params(angle_rule=rule))
    assert mcu.loc == pytest.approx([I2C_SEED.quantize(v) for v in target], abs=1e-9)
    assert sum(mcu.counters.rejected.values()) == 0
    assert len(steps) == (0 if target == (0, 0, 0) else len(steps))


def test_ramp_steps_stay_just_under_the_threshold():
    steps = tuning_ramp((5.0, -5.0, 3.0), 0.5, 1.5, 0.9)
    prev = (0.0, 0.0, 0.0)
    for p in steps:
        assert abs(p[0] - prev[0]) <= 0.45 and abs(p[1] - prev[1]) <= 0.45
        assert abs(math.remainder(p[2] - prev[2], 2 * PI)) <= 1.35
        prev = p
    assert len(steps) == math.ceil(5.0 / (0.45 - 0.01))
    assert steps[-1] == (5.0, -5.0, 3.0)


def test_ramp_crosses_pi_the_short_way():
    steps = tuning_ramp((0.0, 0.0, -3.0), 0.5, 1.5, 0.9, start=(0.0, 0.0, 3.0))
    assert len(steps) == 1  # 0.28 rad across +-pi, not 6 rad through zero
    mcu, _ = run_ramp_through_mcu((0.0, 0.0, -3.0), start=(0.0, 0.0, 3.0))
    assert mcu.loc[2] == pytest.approx(-3.0)


def test_ramp_from_a_held_value_relocks():
    mcu, _ = run_ramp_through_mcu((1.0, 2.0, -2.0), start=(4.0, -3.0, 2.0))
    assert mcu.loc == pytest.approx([1.0, 2.0, -2.0])


def test_ramp_refuses_impossible_parameters():
    with pytest.raises(RampError, match="margin"):
        tuning_ramp((1, 1, 1), 0.5, 1.5, 1.0)
    with pytest.raises(RampError, match="resolution"):
        tuning_ramp((1, 1, 1), 0.01, 1.5, 0.9, resolution=0.01)
    with pytest.raises(RampError, match="finite"):
        tuning_ramp((math.nan, 1, 1), 0.5, 1.5, 0.9)


@settings(max_examples=120, deadline=None)
@given(
    st.tuples(st.floats(-40, 40), st.floats(-40, 40), st.floats(-PI, PI)),
    st.tuples(st.floats(-40, 40), st.floats(-40, 40), st.floats(-PI, PI)),
    st.sampled_from(["exact", "seed"]),
    st.floats(0.3, 0.95),
)
def test_ramp_property_any_start_any_target(target, start, rule, margin):
    start_q = tuple(I2C_SEED.quantize(v) for v in start)
    mcu, _ = run_ramp_through_mcu(target, start=start_q, params=mcu_params(angle_rule=rule), margin=margin)
    want = [I2C_SEED.quantize(target[0]), I2C_SEED.quantize(target[1]), I2C_SEED.quantize(wrap_angle(target[2]))]  # -pi is sent as +pi
    assert mcu.loc[0] == pytest.approx(want[0], abs=1e-9)
    assert mcu.loc[1] == pytest.approx(want[1], abs=1e-9)
    assert abs(math.remainder(mcu.loc[2] - want[2], 2 * PI)) < 1e-9
    assert sum(mcu.counters.rejected.values()) == 0
