"""The MCU program as a pure state machine (seed §3.1-3.4, §5.5-5.6): the reference model for the
firmware and what the MCU emulator runs.

Inputs are raw I2C writes (``on_i2c``) and the time (``step``); outputs are the signed duty cycles
of the two motors (``motor_command``) and the values of every UART feedback frame
(``feedback_values``).

What it does, and where it departs from a literal reading of the seed:

* Float reconstruction is ``sign * (integer + hundredths/100)`` (see ``fixedpoint``). A write
  whose bytes are not a legal encoding (sign byte not +-1, integer byte > 127, hundredths > 99,
  unknown data address, wrong length) is dropped and counted; the seed's MCU would have
  reconstructed garbage from it, which its outlier rejection then had to catch.
* Localization outlier rejection (§3.3, eq. 3.6-3.9): a held value per coordinate, initialised
  at zero like the seed's unit delay z^-1, updated only when the new value is close enough:
  ``|x(k) - x(k-1)| < T_x`` (same for y); for theta either the exact wrapped difference
  ``|wrap(theta(k) - theta(k-1))| < T_theta`` (``angle_rule="exact"``, the new value is stored
  wrapped to (-pi, pi]) or the seed's rule (``"seed"``): eq. 3.8 ``|theta(k) - theta(k-1)| < T``,
  OR, when the two values have opposite signs, eq. 3.9 ``|theta(k)| + |theta(k-1)| - 2 pi + T > 0``,
  AND the new value inside [-pi, pi]. For values inside [-pi, pi] and T < pi the two rules accept
  exactly the same inputs (for opposite signs the wrapped difference is
  min(|a|+|b|, 2 pi - |a| - |b|)); they disagree on values just outside the range, which the wide
  0.0001 encoding produces for theta near +-pi (pi -> 3.1416): the seed rule rejects them and
  the MCU's heading sticks while the robot faces +-pi; the exact rule wraps and accepts them.
* Enable bits (§3.1.2): each of LRB and PRB is updated only by a byte of 0 or 1; anything else
  keeps the old value.
* Keyboard (§3.1.1, §5.6): linear and angular commands -1/0/1 (anything else is ignored); a
  non-zero command drives for ``keyboard_duration_s`` at predefined duty cycles (the seed fitted
  its DC model from such 1 s keyboard runs), (0, 0) stops at once. Keyboard motion overrides
  the autonomous modes while it lasts.
* Control modes: "computer" applies the received DCr/DCl (|DC| <= 100 %, else the write is
  ignored), and stops the motors when none arrived for ``command_timeout_s`` (a watchdog the
  seed did not have: a dead computer must not leave the wheels spinning); "mcu" runs the
  daemon's own controller (``amrd.control.controller``: eq. 5.4-5.6, 5.8, 5.10) on the held
  pose and the received path point while LRB and PRB are both 1, and stops otherwise.

Defences against a corrupted I2C byte (the seed's frames have no checksum, and the default stays
wire-compatible with it; each defence has a switch in ``mcu.firmware``, all on by default):

* A single bit flip turns the enable write [0x0B, 1, 1] into the keyboard write [0x0A, 1, 1]:
  "forward and left for a second". ``keyboard_confirm``: a non-zero keyboard command takes
  effect only when the same command arrived in the previous keyboard write too, at most
  ``keyboard_confirm_window_s`` earlier (the daemon sends every keyboard command twice back to
  back; a keyboard sender that repeats while a key is held confirms itself). A stop (0, 0)
  acts at once: a flipped byte that stops the robot is harmless.
* ``keyboard_yields_to_autonomous``: a non-zero keyboard command is ignored while the autonomous
  mode drives -- in "computer" mode while a fresh applied duty cycle is non-zero, in "mcu" mode
  while LRB = PRB = 1. A stop (0, 0) is always obeyed. Teleoperation works whenever navigation
  is idle (the daemon then sends zero duty cycles, or clears PRB).
* ``dc_outlier_rejection`` (the spirit of §3.3's localization filter, for the duty cycles): a
  received DC further than ``dc_jump_threshold_pct`` from the one applied to that wheel is held,
  not applied, until the next write to that wheel confirms it (within
  ``dc_confirm_tolerance_pct`` of the held value); the daemon writes DCs at the control rate,
  so a true step costs one control period. A zero is applied at once (stopping a wheel is the
  safe side; a held stop whose twin write was lost would keep the wheel turning until the
  watchdog). A flipped bit in the integer byte (+-16, 32, 64 %),
  a swapped wheel address (0x10 <-> 0x11 while turning) or a localization write that landed on
  0x11 thus never reaches the motors; what gets through is bounded by the threshold, for one
  or two control periods. Only applied DCs feed the watchdog (``command_timeout_s``).
* ``enable_confirm`` ("mcu" mode, where LRB = PRB = 1 starts the MCU's controller): an enable
  bit is raised only when the previous enable write was the same, within
  ``keyboard_confirm_window_s``; clearing acts at once. The daemon writes enables twice.
* ``dc_range_check``: the daemon's duty-cycle model (eq. 5.10 with its valid range) only ever
  sends 0 or a magnitude in [``dc_min_pct``, ``dc_max_pct``]; anything else is a corrupted
  write, dropped and counted (``invalid_duty_cycle``) like a DC beyond 100 %. Fuzzing found
  that without it two consecutive corrupted writes to one wheel that happen to agree (values
  up to 99 %) pass the confirmation.

Pure: no I/O, no asyncio.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from ..config.mcu import McuConfig
from ..config.nav import ControllerConfig
from ..config.robot import RobotConfig
from ..control.controller import control_command, duty_cycles, keyboard_duty_cycles, wheel_speeds
from ..geometry import wrap_angle
from .fixedpoint import UART_SEED
from .i2c_messages import DataAddress, EnableMessage, FloatMessage, I2CCodec, I2CDecodeError, KeyboardMessage
from .uart_frames import FRAME_SPECS

if TYPE_CHECKING:  # pragma: no cover
    from ..config import AmrdConfig

PI = math.pi
TWO_PI = 2.0 * math.pi


# --- outlier rejection (pure functions, also used by the tests and the ramp) -------------------
def accept_linear(new: float, held: float, threshold: float) -> bool:
    """Eq. 3.7."""
    return abs(new - held) < threshold


def accept_angle_exact(new: float, held: float, threshold: float) -> bool:
    """The exact wrapped difference; ``new`` may be slightly outside [-pi, pi]."""
    return abs(wrap_angle(new - held)) < threshold


def accept_angle_seed(new: float, held: float, threshold: float) -> bool:
    """The seed's sign-change rule (eq. 3.8 OR eq. 3.9 on a sign change) AND the range check."""
    if not (-PI <= new <= PI):
        return False
    ok = abs(new - held) < threshold  # eq. 3.8
    if new * held < 0.0:  # opposite signs: crossing zero or jumping across +-pi
        ok = ok or (abs(new) + abs(held) - TWO_PI + threshold > 0.0)  # eq. 3.9
    return ok


@dataclass(frozen=True)
class McuParams:
    """The MCU program's parameters: the config sections it reads (each parameter is declared
    once there, with its default, unit and limits): ``mcu`` (control mode, outlier thresholds,
    I2C encoding, the firmware's defences and keyboard), ``robot`` (wheels, duty-cycle model) and
    ``controller`` (the daemon's gains and limits, run on the MCU in "mcu" mode)."""

    mcu: McuConfig = field(default_factory=McuConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)

    @classmethod
    def from_config(cls, config: AmrdConfig) -> McuParams:
        return cls(mcu=config.mcu, robot=config.robot, controller=config.controller)


@dataclass
class McuCounters:
    writes: int = 0
    decode_errors: int = 0
    rejected: dict[str, int] = field(default_factory=lambda: {"x": 0, "y": 0, "theta": 0})
    accepted: dict[str, int] = field(default_factory=lambda: {"x": 0, "y": 0, "theta": 0})
    invalid_enable: int = 0
    invalid_keyboard: int = 0
    invalid_duty_cycle: int = 0
    keyboard_unconfirmed: int = 0  # non-zero keyboard commands not (yet) repeated: not acted on
    keyboard_overridden: int = 0  # non-zero keyboard commands ignored while autonomous mode drives
    dc_held: int = 0  # duty cycles held as outliers (a jump larger than dc_jump_threshold_pct)
    dc_confirmed: int = 0  # held duty cycles that the next write confirmed
    dc_watchdog_stops: int = 0  # times the motors stopped because no duty cycle was applied in time
    enable_unconfirmed: int = 0  # enable bits not raised: the write was not a repeat ("mcu" mode)


class McuLogic:
    """One MCU: feed it I2C writes with ``on_i2c``, advance it with ``step``."""

    def __init__(self, params: McuParams) -> None:
        self.p = params
        self.codec = I2CCodec(params.mcu.i2c.encoding)
        self.counters = McuCounters()
        # unit delays initialised at zero, as on the seed's MCU
        self.loc = [0.0, 0.0, 0.0]
        self.path = [0.0, 0.0]
        self.lrb = 0
        self.prb = 0
        self.dc_received = [0.0, 0.0]  # DCr, DCl as last received (messages 16, 17)
        self.dc_applied = [0.0, 0.0]  # DCr, DCl accepted by the outlier filter (drive the motors)
        self._dc_held: list[float | None] = [None, None]  # an outlier waiting for its confirmation
        self._dc_time = [-math.inf, -math.inf]  # when each wheel's DC was last applied
        self._dc_stopped_by_watchdog = True
        self.keyboard = (0, 0)
        self._keyboard_until = -math.inf
        self._keyboard_last: tuple[tuple[int, int], float] | None = None  # previous keyboard write
        self._enable_last: tuple[tuple[int, int], float] | None = None  # previous enable write
        self.last_i2c_bytes = (0, 0, 0)
        self.wheel_omega = (0.0, 0.0)  # measured wheel speeds (message 12), from the motors' encoders
        self.motor_enable = False
        self.dc_out = (0.0, 0.0)  # signed duty cycles applied to the motors
        self._now = 0.0
        self._accept_theta = accept_angle_exact if params.mcu.outlier.angle_rule == "exact" else accept_angle_seed

    # --- inputs -----------------------------------------------------------------------------
    def on_i2c(self, data: bytes, now: float) -> None:
        """Process one I2C write as received (data address first)."""
        self._now = now
        self.counters.writes += 1
        raw = bytes(data[1:4])
        if len(raw) == 3:
            self.last_i2c_bytes = (raw[0], raw[1], raw[2])
        try:
            msg = self.codec.decode(data)
        except I2CDecodeError:
            self.counters.decode_errors += 1
            return
        if isinstance(msg, FloatMessage):
            self._on_float(msg.address, msg.value, now)
        elif isinstance(msg, EnableMessage):
            self._on_enable(msg, now)
        elif isinstance(msg, KeyboardMessage):
            self._on_keyboard(msg, now)

    def _on_float(self, addr: DataAddress, v: float, now: float) -> None:
        p = self.p
        if addr in (DataAddress.LOC_X, DataAddress.LOC_Y):
            i, key = (0, "x") if addr is DataAddress.LOC_X else (1, "y")
            if accept_linear(v, self.loc[i], p.mcu.outlier.linear_threshold_m):
                self.loc[i] = v
                self.counters.accepted[key] += 1
            else:
                self.counters.rejected[key] += 1
        elif addr is DataAddress.LOC_THETA:
            if self._accept_theta(v, self.loc[2], p.mcu.outlier.angular_threshold_rad):
                self.loc[2] = wrap_angle(v) if p.mcu.outlier.angle_rule == "exact" else v
                self.counters.accepted["theta"] += 1
            else:
                self.counters.rejected["theta"] += 1
        elif addr is DataAddress.PATH_X:
            self.path[0] = v
        elif addr is DataAddress.PATH_Y:
            self.path[1] = v
        else:  # duty cycles
            if abs(v) > 100.0 or (p.mcu.firmware.dc_range_check and v != 0.0 and not p.robot.duty_cycle.dc_min_pct <= abs(v) <= p.robot.duty_cycle.dc_max_pct):
                self.counters.invalid_duty_cycle += 1
                return
            i = 0 if addr is DataAddress.DC_RIGHT else 1
            self.dc_received[i] = v
            self._on_duty_cycle(i, v, now)

    def _on_duty_cycle(self, i: int, v: float, now: float) -> None:
        p = self.p
        # a zero (stop this wheel) is applied at once: holding it would keep the wheel turning,
        # until the watchdog, when the stop's other write was the corrupted one
        if p.mcu.firmware.dc_outlier_rejection and v != 0.0 and abs(v - self.dc_applied[i]) > p.mcu.firmware.dc_jump_threshold_pct:
            held = self._dc_held[i]
            if held is None or abs(v - held) > p.mcu.firmware.dc_confirm_tolerance_pct:
                self._dc_held[i] = v  # an outlier until the next write says the same
                self.counters.dc_held += 1
                return
            self.counters.dc_confirmed += 1
        self._dc_held[i] = None
        self.dc_applied[i] = v
        self._dc_time[i] = now

    def _on_enable(self, msg: EnableMessage, now: float) -> None:
        p = self.p
        previous, self._enable_last = self._enable_last, ((msg.lrb, msg.prb), now)
        # "mcu" mode: LRB = PRB = 1 starts the MCU's own controller, and one flipped bit turns the
        # keyboard write [0x0A, 1, 1] into [0x0B, 1, 1]; a bit is raised only when the previous
        # enable write said the same (the daemon sends each twice), cleared at once
        confirmed = not (p.mcu.firmware.enable_confirm and p.mcu.control_mode == "mcu") or (
            previous is not None and previous[0] == (msg.lrb, msg.prb) and now - previous[1] <= p.mcu.firmware.keyboard_confirm_window_s
        )
        ok = True
        for name, v in (("lrb", msg.lrb), ("prb", msg.prb)):
            if v not in (0, 1):
                ok = False  # keeps the old value (seed §3.1.2)
            elif v == 0 or confirmed or getattr(self, name) == 1:
                setattr(self, name, v)
            else:
                self.counters.enable_unconfirmed += 1
        if not ok:
            self.counters.invalid_enable += 1

    def _on_keyboard(self, msg: KeyboardMessage, now: float) -> None:
        p = self.p
        previous, self._keyboard_last = self._keyboard_last, None
        if msg.linear not in (-1, 0, 1) or msg.angular not in (-1, 0, 1):
            self.counters.invalid_keyboard += 1
            return  # also breaks a pair: the two writes of a command must be consecutive
        cmd = (msg.linear, msg.angular)
        self._keyboard_last = (cmd, now)
        if cmd == (0, 0):  # stopping is always safe: at once, unconfirmed, in every mode
            self.keyboard = cmd
            self._keyboard_until = -math.inf
            return
        if p.mcu.firmware.keyboard_confirm and not (
            previous is not None and previous[0] == cmd and now - previous[1] <= p.mcu.firmware.keyboard_confirm_window_s
        ):
            self.counters.keyboard_unconfirmed += 1
            return
        if p.mcu.firmware.keyboard_yields_to_autonomous and self.autonomous_engaged(now):
            self.counters.keyboard_overridden += 1
            return
        self.keyboard = cmd
        self._keyboard_until = now + p.mcu.firmware.keyboard_duration_s

    def _dc_fresh(self, now: float) -> bool:
        return all(now - t <= self.p.mcu.firmware.command_timeout_s for t in self._dc_time)

    def autonomous_engaged(self, now: float | None = None) -> bool:
        """The computer (or the MCU's own controller) is driving: in "computer" mode fresh applied
        duty cycles that are not both zero, in "mcu" mode LRB = PRB = 1."""
        t = self._now if now is None else now
        if self.p.mcu.control_mode == "computer":
            return self._dc_fresh(t) and (self.dc_applied[0] != 0.0 or self.dc_applied[1] != 0.0)
        return self.lrb == 1 and self.prb == 1

    def set_wheel_feedback(self, omega_right: float, omega_left: float) -> None:
        self.wheel_omega = (float(omega_right), float(omega_left))

    # --- the control cycle --------------------------------------------------------------------
    def keyboard_active(self, now: float | None = None) -> bool:
        t = self._now if now is None else now
        return t < self._keyboard_until

    def step(self, now: float) -> tuple[float, float]:
        """One MCU cycle at time ``now``: returns the signed (DCr, DCl) applied to the motors."""
        self._now = now
        p = self.p
        dc: tuple[float, float] = (0.0, 0.0)
        enable = False
        if self.keyboard_active(now):
            lin, ang = self.keyboard
            dc = keyboard_duty_cycles(lin, ang, p.mcu.firmware.keyboard_linear_dc_pct, p.mcu.firmware.keyboard_angular_dc_pct)
            enable = True
        elif p.mcu.control_mode == "computer":
            if self._dc_fresh(now):
                dc = (self.dc_applied[0], self.dc_applied[1])
                enable = True
                self._dc_stopped_by_watchdog = False
            elif not self._dc_stopped_by_watchdog:
                # the computer went silent: stop, and start again from zero, so the first duty
                # cycles after the silence pass the outlier filter as a confirmed step
                self._dc_stopped_by_watchdog = True
                self.counters.dc_watchdog_stops += 1
                self.dc_applied = [0.0, 0.0]
                self._dc_held = [None, None]
        elif self.lrb == 1 and self.prb == 1:
            v, w = control_command(
                (self.loc[0], self.loc[1], self.loc[2]), (self.path[0], self.path[1]),
                p.controller.kv, p.controller.kw, p.controller.max_linear_speed_mps, p.controller.max_angular_speed_radps,
            )
            wr, wl = wheel_speeds(v, w, p.robot.wheel_radius_m, p.robot.axle_length_m)
            dcm = p.robot.duty_cycle
            dcr, dcl = duty_cycles(wr, wl, p.robot.wheel_radius_m, dcm.m, dcm.q, dcm.dc_min_pct, dcm.dc_max_pct,
                                   speed_limit_mps=p.controller.max_linear_speed_mps)
            dc = (float(dcr), float(dcl))
            enable = True
        self.motor_enable = enable
        self.dc_out = dc if enable else (0.0, 0.0)
        return self.dc_out

    def motor_command(self) -> tuple[float, float]:
        """Signed (DCr, DCl) in percent from the last ``step``; 0 when the motors are disabled."""
        return self.dc_out

    def motor_command_until(self) -> float:
        """The clock time up to which ``motor_command`` holds without a new write: the keyboard's
        end while it drives, the DC watchdog's deadline (``command_timeout_s`` after the older of
        the two applied duty cycles) in "computer" mode, else never (inf). The MCU is a processor
        of its own: its watchdog stops the motors then even when nothing reaches it (a stalled
        computer), which a world integrating such a gap must honour."""
        if self.dc_out == (0.0, 0.0):
            return math.inf
        if self.keyboard_active():
            return self._keyboard_until
        if self.p.mcu.control_mode == "computer":
            return min(self._dc_time) + self.p.mcu.firmware.command_timeout_s
        return math.inf

    # --- UART feedback -------------------------------------------------------------------------
    def feedback_values(self, msg_id: int) -> dict[str, Any]:
        """The values of UART frame ``msg_id`` (Table 3.2) from the current state."""
        lim = UART_SEED.max_value

        def clamp(v: float) -> float:  # the debug channel saturates rather than failing
            return max(-lim, min(lim, v))

        if msg_id in (1, 2, 3):
            return {"value": self.loc[msg_id - 1]}
        if msg_id in (5, 6):
            return {"value": self.path[msg_id - 5]}
        if msg_id == 10:
            active = self.keyboard_active()
            lin, ang = self.keyboard if active else (0, 0)
            return {"keyboard_enable": active, "forward": lin == 1, "reverse": lin == -1, "left": ang == 1, "right": ang == -1}
        if msg_id == 11:
            return {"lrb": bool(self.lrb), "prb": bool(self.prb)}
        if msg_id == 12:
            return {"omega_right": clamp(self.wheel_omega[0]), "omega_left": clamp(self.wheel_omega[1])}
        if msg_id == 13:
            return {
                "dc_right": min(255, int(round(abs(self.dc_out[0])))),
                "dc_left": min(255, int(round(abs(self.dc_out[1])))),
                "motor_enable": self.motor_enable,
            }
        if msg_id == 14:
            return {"motor_enable": self.motor_enable, "dir_right": self.dc_out[0] >= 0.0, "dir_left": self.dc_out[1] >= 0.0}
        if msg_id == 15:
            b1, b2, b3 = self.last_i2c_bytes
            return {"b1": b1, "b2": b2, "b3": b3}
        if msg_id in (16, 17):
            return {"value": self.dc_received[msg_id - 16]}
        raise ValueError(f"unknown UART message id {msg_id!r}; one of {sorted(FRAME_SPECS)}")
