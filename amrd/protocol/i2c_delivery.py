"""Delivery of the computer's I2C writes to the MCU, checked on its UART echo (seed §3.3-3.4):
pure state and predicates, no I/O, used by the ``i2c_writer`` service.

* ``AckedValue``: one value (path point, enable bits, keyboard command) resent every timeout
  until the echo equals it, at most ``max_retries`` times, re-armed when the MCU's copy changes.
* ``uart_echo_of``: the value the MCU echoes for a value sent (I2C rounding, then UART rounding).
* ``drive_echo_matches``: whether a ``drive`` echo shows a keyboard command.
* ``echo_matches_recent``: the localization lock -- an echo matching any pose sent within the
  echo window (the MCU may lag seconds behind).
* ``jump_too_large``: a pose the MCU's outlier filter would reject after the last one sent (the
  writer then ramps to it, ``amrd.protocol.ramp``).
* ``LocalizationLock``: the localization stream as a state machine (waiting_pose -> ramping ->
  streaming, back to ramping on a jump or a lost lock), telling the writer which pose to send.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from ..geometry import wrap_angle
from .fixedpoint import UART_SEED
from .ramp import tuning_ramp

Pose2 = tuple[float, float, float]


class AckedValue:
    """One value that must reach the MCU: sent, then resent every ``timeout`` until the echo
    equals it, at most ``max_retries`` resends; then given up (counted, health degraded) until a
    new value, or until a mismatching echo arrives after a pause as long as the round."""

    def __init__(self, name: str, timeout: float, max_retries: int, counters: Callable[[str], None], rearm: bool = True) -> None:
        self.name = name
        self.rearm = rearm  # an echo that stops matching after the ack sends the value again
        self.timeout = timeout
        self.max_retries = max_retries
        self._count = counters
        self.desired: Any = None
        self.state = "idle"  # idle, pending, acked, given_up
        self.retries = 0
        self.last_sent: float | None = None
        self.first_sent: float | None = None

    def set(self, value: Any, force: bool = False) -> bool:
        """A new value to deliver; ``force`` restarts delivery of an equal value (keyboard)."""
        if value == self.desired and not force and self.state != "idle":
            return False
        self.desired = value
        self.state = "pending"
        self.retries = 0
        self.last_sent = self.first_sent = None
        return True

    def due(self, now: float) -> bool:
        return self.state == "pending" and (self.last_sent is None or now - self.last_sent >= self.timeout)

    def mark_sent(self, now: float) -> None:
        if self.last_sent is None:
            self.first_sent = now
            self._count("sent")
        else:
            self.retries += 1
            self._count("resent")
        self.last_sent = now
        if self.retries >= self.max_retries:
            self.state = "given_up"
            self._count("given_up")

    def echo(self, matches: bool, now: float, need_send: bool = False) -> None:
        """Call on every echo; ``need_send``: only an echo after our first write counts."""
        if self.state in ("pending", "given_up") and matches and (not need_send or self.first_sent is not None):
            self.state = "acked"
            self._count("acked")
        elif not matches and self.rearm and (
            self.state == "acked"
            # the MCU's copy changed after it had the right value (a corrupted write landed on
            # this data address): deliver it again
            or (self.state == "given_up" and self.last_sent is not None and now - self.last_sent >= self.max_retries * self.timeout)
            # given up, but the MCU is talking again (e.g. the UART came back): try another
            # round after a pause as long as the round itself
        ):
            self.state = "pending"
            self.retries = 0
            self.last_sent = None
            self._count("rearmed")


def uart_echo_of(codec_quantize: Callable[[float], float], v: float) -> float:
    """The value the MCU echoes for ``v`` sent over I2C (I2C rounding, then UART rounding)."""
    return UART_SEED.quantize(codec_quantize(v))


def drive_echo_matches(values: dict[str, Any], cmd: tuple[int, int]) -> bool:
    """Whether the MCU's ``drive`` echo (keyboard_enable, forward, reverse, left, right) shows
    the keyboard command ``cmd`` = (linear, angular), each in {-1, 0, 1}."""
    lin, ang = cmd
    want = {
        "keyboard_enable": lin != 0 or ang != 0,
        "forward": lin == 1,
        "reverse": lin == -1,
        "left": ang == 1,
        "right": ang == -1,
    }
    return all(bool(values.get(k)) == v for k, v in want.items())


def echo_matches_recent(echo: Pose2, sent: Sequence[tuple[float, Pose2]], now: float, window_s: float,
                        tolerance_m: float, tolerance_rad: float) -> bool:
    """Whether the echoed pose matches a pose sent (``sent``: (time, pose), oldest first) within
    the last ``window_s``, to the tolerances."""
    for t, p in reversed(sent):
        if now - t > window_s:
            break
        if abs(echo[0] - p[0]) <= tolerance_m and abs(echo[1] - p[1]) <= tolerance_m and abs(wrap_angle(echo[2] - p[2])) <= tolerance_rad:
            return True
    return False


def jump_too_large(last_sent: Pose2, pose: Pose2, linear_threshold_m: float, angular_threshold_rad: float,
                   margin: float) -> bool:
    """Whether ``pose`` is too far from the last pose sent for the MCU's outlier filter (eq.
    3.7-3.9, with the writer's ramp margin): the writer must ramp to it."""
    lx, ly, lt = last_sent
    return (
        abs(pose[0] - lx) >= margin * linear_threshold_m
        or abs(pose[1] - ly) >= margin * linear_threshold_m
        or abs(wrap_angle(pose[2] - lt)) >= margin * angular_threshold_rad
    )


class LocalizationLock:
    """The MCU's localization kept locked on the robot's pose (§3.3). ``step(pose, now, echo)``
    gives the pose to write next and what happened (``events``): from ``waiting_pose`` a tuning
    ramp from the MCU's echoed value (zero at power-up) to the pose (``ramping``, each step
    ``repeats`` times), then the pose itself at every step (``streaming``); a pose jump too large
    for the MCU's outlier filter, or no echo matching a recent pose for ``lock_timeout_s``, ramps
    again. ``sent(pose, now)`` records what was written; ``on_echo(echo, now)`` every echo."""

    def __init__(self, linear_threshold_m: float, angular_threshold_rad: float, margin: float, resolution: float,
                 repeats: int, echo_window_s: float, tolerance_m: float, tolerance_rad: float, lock_timeout_s: float) -> None:
        self.linear_threshold_m, self.angular_threshold_rad, self.margin = linear_threshold_m, angular_threshold_rad, margin
        self.resolution, self.repeats = resolution, repeats
        self.echo_window_s, self.tolerance_m, self.tolerance_rad = echo_window_s, tolerance_m, tolerance_rad
        self.lock_timeout_s = lock_timeout_s
        self.state = "waiting_pose"  # waiting_pose, ramping, streaming
        self.ramp: list[Pose2] = []
        self.history: list[tuple[float, Pose2]] = []  # (time, pose) written, oldest first
        self.last_sent: Pose2 | None = None
        self.last_match = 0.0

    def _start_ramp(self, target: Pose2, start: Pose2, now: float) -> None:
        steps = tuning_ramp(target, self.linear_threshold_m, self.angular_threshold_rad, self.margin, start=start,
                            resolution=self.resolution)
        self.ramp = [p for p in steps for _ in range(self.repeats)]
        self.state = "ramping"
        self.history.append((now, start))

    def on_echo(self, echo: Pose2, now: float) -> bool:
        """An echo of the MCU's pose; True (and the lock refreshed) when it matches a recent write."""
        if echo_matches_recent(echo, self.history, now, self.echo_window_s, self.tolerance_m, self.tolerance_rad):
            self.last_match = now
            return True
        return False

    def sent(self, pose: Pose2, now: float) -> None:
        self.last_sent = pose
        self.history.append((now, pose))
        horizon = now - self.echo_window_s - 1.0
        if self.history and self.history[0][0] < horizon:
            self.history = [(t, p) for t, p in self.history if t >= horizon]

    def step(self, pose: Pose2, now: float, echo: Pose2 | None) -> tuple[Pose2, list[str]]:
        """(the pose to write now, events): ``ramp`` (a ramp started), ``ramp_step`` (the pose is a
        ramp step), ``locked`` (the ramp is done), ``lock_lost`` (no matching echo for
        ``lock_timeout_s``: a ramp from the echo starts with the next step)."""
        events: list[str] = []
        if self.state == "waiting_pose":
            self._start_ramp(pose, echo if echo is not None else (0.0, 0.0, 0.0), now)
            events.append("ramp")
        if self.state == "ramping":
            if self.ramp:
                return self.ramp.pop(0), events + ["ramp_step"]
            self.state = "streaming"
            self.last_match = now
            events.append("locked")
        if self.last_sent is not None and jump_too_large(self.last_sent, pose, self.linear_threshold_m,
                                                         self.angular_threshold_rad, self.margin):
            self._start_ramp(pose, self.last_sent, now)
            events.append("ramp")
            if self.ramp:
                return self.ramp.pop(0), events + ["ramp_step"]
        if echo is not None and now - self.last_match > self.lock_timeout_s:
            self._start_ramp(pose, echo, now)
            events += ["lock_lost", "ramp"]
        return pose, events
