"""MCU link: I2C writer (seed Table 3.1, §3.4), UART reader (Table 3.2), MCU-side thresholds (§3.3)."""

from __future__ import annotations

from typing import Annotated, Literal

from .base import Field, Section


class I2CConfig(Section):
    backend: Literal["smbus2", "sim"] = Field("smbus2", description="real /dev/i2c-N via smbus2, or the simulated bus")
    bus: int = Field(1, ge=0, description="I2C bus number (/dev/i2c-<bus>)")
    address: int = Field(0x08, ge=0x03, le=0x77, description="7-bit target address of the MCU")
    encoding: Literal["seed", "wide"] = Field("seed", description="seed: sign/int8/hundredths; wide: the seed's extra-byte proposal (+-9999.99, 0.0001)")


class UartConfig(Section):
    port: str = Field("/dev/ttyTHS1", description="serial device of the MCU feedback (a pty path in simulation)")
    baudrate: int = Field(115200, gt=0, description="UART baud rate")
    start_sequence: list[Annotated[int, Field(ge=0, le=255)]] = Field(default_factory=lambda: [0xAA, 0x55], min_length=1, max_length=8, description="frame start bytes (Table 3.2 'starting sequence')")
    checksum: bool = Field(False, description="append/require an XOR checksum byte (the seed's frames have none)")
    reconnect_min_s: float = Field(0.1, gt=0, description="first wait before reopening a port that went away (s); doubles up to reconnect_max_s")
    reconnect_max_s: float = Field(2.0, gt=0, description="longest wait between reopen attempts (s)")


class OutlierConfig(Section):
    linear_threshold_m: float = Field(0.5, gt=0, description="MCU rejects x/y jumps larger than this (m), eq. 3.6")
    angular_threshold_rad: float = Field(1.5, gt=0, description="MCU rejects theta jumps larger than this (rad), eq. 3.6")
    angle_rule: Literal["exact", "seed"] = Field("exact", description="exact wrapped difference, or the seed's sign-change rule (eq. 3.9)")


class I2CWriterConfig(Section):
    localization_rate_hz: float = Field(20.0, gt=0, description="rate of localization messages (Hz)")
    ack_timeout_s: float = Field(0.15, gt=0, description="resend if the UART echo has not matched after this (s)")
    max_retries: int = Field(50, ge=1, description="give up (and report) after this many resends of one value")
    ramp_margin: float = Field(0.9, gt=0, lt=1, description="tuning-ramp step as a fraction of the rejection threshold")
    ramp_repeats: int = Field(2, ge=1, description="each ramp step is written this many times, so one lost write does not break the chain")
    lock_tolerance_m: float = Field(0.05, gt=0, description="the MCU's echoed x/y must be this close to the sent pose to count as locked (m)")
    lock_tolerance_rad: float = Field(0.05, gt=0, description="the MCU's echoed theta must be this close to the sent pose to count as locked (rad)")
    lock_timeout_s: float = Field(1.0, gt=0, description="re-run the tuning ramp when the echoed localization has not matched for this long (s)")
    echo_window_s: float = Field(5.0, gt=0, description="an echoed localization matching any pose sent within this window counts as locked (covers the MCU lag) (s)")
    target_timeout_s: float = Field(2.0, gt=0, le=5.0, description="PRB drops when no tracker target arrived for this long (s)")
    stale_pose_s: float = Field(1.0, gt=0, le=5.0, description="LRB drops when the newest pose is older than this, so the MCU never steers on a frozen pose (s)")
    command_timeout_s: float = Field(0.3, gt=0, le=2, description="computer mode: no cmd/vel/safe for this long -> zero duty cycles; mcu mode: PRB drops (s)")
    stop_timeout_s: float = Field(1.0, gt=0, description="on stop, resend zero duty cycles and cleared enables for at most this long until echoed (s)")
    stop_repeats: int = Field(2, ge=1, le=8, description="zero duty cycles (a stop) are written this many times back to back, so the MCU's outlier filter (mcu.firmware.dc_outlier_rejection) applies a stop at once")
    enable_repeats: int = Field(2, ge=1, le=8, description="each enable write is sent this many times back to back (in mcu mode the MCU raises LRB/PRB only on a repeat: mcu.firmware.enable_confirm)")
    keyboard_repeats: int = Field(2, ge=1, le=8, description="each keyboard command is written this many times back to back (the MCU acts on a command only when repeated: mcu.firmware.keyboard_confirm)")


class FirmwareConfig(Section):
    """Behaviour of the MCU program itself (amrd.protocol.mcu_logic is its reference model)."""

    keyboard_linear_dc_pct: float = Field(25.0, ge=0, le=100, description="duty cycle of a keyboard forward/reverse command (%), both wheels (seed §5.6: DC tests by keyboard)")
    keyboard_angular_dc_pct: float = Field(20.0, ge=0, le=100, description="duty cycle of a keyboard turn command (%), opposite on the two wheels")
    keyboard_duration_s: float = Field(1.0, gt=0, description="motion time of one keyboard command (s), seed §3.1.1")
    command_timeout_s: float = Field(0.5, gt=0, le=2.0, description="computer mode: the MCU stops the motors when no duty cycle was applied for this long (s), its DC watchdog")
    # defences against corrupted I2C bytes (the seed's frames carry no checksum); see amrd.protocol.mcu_logic
    keyboard_confirm: bool = Field(True, description="a non-zero keyboard command acts only when the previous keyboard write was the same command (the daemon sends each twice); (0, 0) acts at once")
    keyboard_confirm_window_s: float = Field(0.25, gt=0, description="the two writes of a confirmed keyboard command (or enable write) are at most this far apart (s)")
    keyboard_yields_to_autonomous: bool = Field(True, description="ignore non-zero keyboard commands while the autonomous mode drives (computer: fresh non-zero duty cycles; mcu: LRB = PRB = 1)")
    dc_outlier_rejection: bool = Field(True, description="hold a duty cycle that jumps more than dc_jump_threshold_pct from the applied one until the next write confirms it")
    dc_jump_threshold_pct: float = Field(10.0, gt=0, le=200, description="largest duty-cycle change applied without confirmation (percentage points)")
    dc_confirm_tolerance_pct: float = Field(3.0, gt=0, le=200, description="the confirming write is within this of the held duty cycle (percentage points)")
    enable_confirm: bool = Field(True, description="mcu mode: LRB/PRB are raised only by an enable write that repeats the previous one (within keyboard_confirm_window_s); cleared at once")
    dc_range_check: bool = Field(True, description="drop a duty cycle the daemon's model never sends: not 0 and outside [robot.duty_cycle.dc_min_pct, dc_max_pct]")


class McuConfig(Section):
    control_mode: Literal["computer", "mcu"] = Field("computer", description="computer: the daemon sends duty cycles (seed's final set-up); mcu: it sends pose, target and enable bits")
    i2c: I2CConfig = Field(default_factory=I2CConfig)
    uart: UartConfig = Field(default_factory=UartConfig)
    outlier: OutlierConfig = Field(default_factory=OutlierConfig)
    writer: I2CWriterConfig = Field(default_factory=I2CWriterConfig)
    firmware: FirmwareConfig = Field(default_factory=FirmwareConfig)
