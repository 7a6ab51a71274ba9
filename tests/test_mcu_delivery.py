"""The I2C delivery logic alone (``amrd.protocol.i2c_delivery``): resend until echoed, the
echoes of sent values, the localization lock and the jump that needs a ramp."""

import collections
import math

from amrd.protocol.fixedpoint import I2C_SEED, UART_SEED
from amrd.protocol.i2c_delivery import (
    AckedValue,
    LocalizationLock,
    drive_echo_matches,
    echo_matches_recent,
    jump_too_large,
    uart_echo_of,
)
from amrd.protocol.ramp import tuning_ramp

# --- the resend-until-echo state machine alone ----------------------------------------------------


def test_acked_value_resend_ack_rearm_and_give_up():
    counts = collections.Counter()
    a = AckedValue("path", timeout=0.1, max_retries=3, counters=lambda k: counts.update([k]))
    assert a.set((1.0, 2.0)) and a.due(0.0)
    a.mark_sent(0.0)
    assert not a.due(0.05) and a.due(0.1)
    a.mark_sent(0.1)
    a.echo(False, 0.12)
    assert a.state == "pending"
    a.echo(True, 0.15)
    assert a.state == "acked" and counts == {"sent": 1, "resent": 1, "acked": 1}
    assert not a.set((1.0, 2.0))  # the same value again is not re-sent
    a.echo(False, 0.18)  # the MCU's copy changed afterwards (a corrupted write on this address)
    assert a.state == "pending" and counts["rearmed"] == 1 and a.due(0.2)
    for t in (0.2, 0.3, 0.4, 0.5):
        a.mark_sent(t)
    assert a.state == "given_up" and counts["given_up"] == 1 and not a.due(1.0)
    a.echo(False, 0.6)  # too soon after giving up: stays given up
    assert a.state == "given_up"
    a.echo(False, 0.81)  # a round's length later the MCU still disagrees: one more round
    assert a.state == "pending" and counts["rearmed"] == 2
    a.mark_sent(0.81)
    a.echo(True, 0.9)
    assert a.state == "acked"
    k = AckedValue("keyboard", 0.1, 3, lambda key: counts.update([key]), rearm=False)
    k.set((1, 0), force=True)
    k.echo(True, 0.0, need_send=True)
    assert k.state == "pending"  # an echo from before our write does not count
    k.mark_sent(0.0)
    k.echo(True, 0.05, need_send=True)
    k.echo(False, 1.2)  # the motion ended after its second: no resend
    assert k.state == "acked"
    assert k.set((1, 0), force=True) and k.state == "pending"  # a new key press is a new command


def test_uart_echo_is_the_uart_rounding_of_the_i2c_rounding():
    for v in (0.0, 1.234, -2.0049, 3.14159, -127.5):
        assert uart_echo_of(I2C_SEED.quantize, v) == UART_SEED.quantize(I2C_SEED.quantize(v))


def test_drive_echo_shows_exactly_the_keyboard_command():
    echo = {"keyboard_enable": 1, "forward": 1, "reverse": 0, "left": 0, "right": 1}
    assert drive_echo_matches(echo, (1, -1))
    assert not drive_echo_matches(echo, (1, 0)) and not drive_echo_matches(echo, (0, 0))
    assert drive_echo_matches({"keyboard_enable": 0}, (0, 0))  # missing keys read as off


def test_lock_matches_a_pose_sent_within_the_window_only():
    sent = [(0.0, (1.0, 2.0, 3.1)), (1.0, (1.5, 2.0, -3.1)), (2.0, (2.0, 2.0, 0.0))]
    kw = {"window_s": 1.5, "tolerance_m": 0.02, "tolerance_rad": 0.03}
    assert echo_matches_recent((1.51, 2.0, 3.16), sent, 2.0, **kw)  # -3.1 and 3.16 are 0.023 apart across pi
    assert not echo_matches_recent((1.0, 2.0, 3.1), sent, 2.0, **kw)  # sent 2 s ago: outside the window
    assert echo_matches_recent((1.0, 2.0, 3.1), sent, 1.0, **kw)
    assert not echo_matches_recent((2.05, 2.0, 0.0), sent, 2.0, **kw)
    assert not echo_matches_recent((2.0, 2.0, 0.0), [], 2.0, **kw)


def test_jump_too_large_for_the_outlier_filter_with_the_margin():
    last = (1.0, 1.0, math.pi - 0.1)
    assert not jump_too_large(last, (1.4, 0.6, math.pi - 0.1), 0.5, 1.5, 0.9)
    assert jump_too_large(last, (1.46, 1.0, math.pi - 0.1), 0.5, 1.5, 0.9)  # 0.46 >= 0.9 x 0.5
    assert not jump_too_large(last, (1.0, 1.0, -math.pi + 0.1), 0.5, 1.5, 0.9)  # 0.2 rad across pi
    assert jump_too_large(last, (1.0, 1.0, 1.6), 0.5, 1.5, 0.9)


def _lock(**kw):
    args = {"linear_threshold_m": 0.5, "angular_threshold_rad": 1.5, "margin": 0.9, "resolution": 0.01, "repeats": 2,
            "echo_window_s": 1.0, "tolerance_m": 0.02, "tolerance_rad": 0.03, "lock_timeout_s": 2.0}
    return LocalizationLock(**{**args, **kw})


def _drain_ramp(lock, pose, now):
    steps = []
    while True:
        to_send, events = lock.step(pose, now, None)
        lock.sent(to_send, now)
        if "ramp_step" not in events:
            return steps, to_send, events
        steps.append(to_send)


def test_lock_ramps_from_the_mcu_value_then_streams():
    lock = _lock()
    target = (2.0, 0.0, 0.0)
    first, events = lock.step(target, 0.0, None)  # no echo yet: the MCU holds zero (power-up)
    assert events == ["ramp", "ramp_step"] and lock.state == "ramping"
    lock.sent(first, 0.0)
    want = tuning_ramp(target, 0.5, 1.5, 0.9, start=(0.0, 0.0, 0.0), resolution=0.01)
    steps, last, events = _drain_ramp(lock, target, 0.1)
    assert [first, *steps] == [p for p in want for _ in range(2)]  # each step twice
    assert events == ["locked"] and last == target and lock.state == "streaming"
    assert lock.step((2.1, 0.0, 0.0), 0.2, None) == ((2.1, 0.0, 0.0), [])  # a small step streams as is


def test_lock_ramps_again_on_a_jump_and_on_a_lost_echo():
    lock = _lock(repeats=1)
    _drain_ramp(lock, (0.3, 0.0, 0.0), 0.0)
    assert lock.state == "streaming"
    to_send, events = lock.step((3.0, 0.0, 0.0), 0.5, None)  # a relocalization: too far for the filter
    assert events == ["ramp", "ramp_step"] and to_send != (3.0, 0.0, 0.0)
    _drain_ramp(lock, (3.0, 0.0, 0.0), 0.6)
    lock.sent((3.0, 0.0, 0.0), 1.0)
    assert lock.on_echo((3.0, 0.01, 0.0), 1.5)  # within the window and the tolerance: locked
    assert lock.step((3.0, 0.0, 0.0), 3.0, (3.0, 0.01, 0.0))[1] == []  # 1.5 s since the match
    assert not lock.on_echo((1.0, 0.0, 0.0), 3.6)  # the MCU holds something else
    to_send, events = lock.step((3.0, 0.0, 0.0), 3.6, (1.0, 0.0, 0.0))  # 2.1 s without a match
    assert events == ["lock_lost", "ramp"] and to_send == (3.0, 0.0, 0.0) and lock.state == "ramping"
    assert lock.ramp[0] != (3.0, 0.0, 0.0)  # the next writes walk the filter from the echoed value
