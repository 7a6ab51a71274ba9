"""The embedded simulated world (sim config only)."""

from __future__ import annotations

from .base import Field, Section


class SimPose(Section):
    x_m: float = 0.0
    y_m: float = 0.0
    theta_rad: float = 0.0


class SimLidarConfig(Section):
    """The emulated RPLIDAR A3 (``amrd.sim.lidar_emulator``). The device reports and runs the five
    A3 scan modes of rplidar-protocol.md §12 (Boost/Sensitivity 63 us = 15.9 kS/s, Stability
    100 us, Express 126 us, Standard 252 us); the sensor model below applies to all of them."""

    scan_rate_hz: float = Field(15.0, ge=5, le=20, description="rotation rate (Hz); A3: 10-20, 15 typical")
    sample_rate_hz: float = Field(16000.0, gt=0, description="nominal A3 sample rate (datasheet, samples/s), for rate figures; the emulator samples at the period of the active mode (§12)")
    range_min_m: float = Field(0.2, ge=0, description="nearest return (m)")
    range_max_m: float = Field(25.0, gt=0, description="farthest return (m)")
    noise_pct_near: float = Field(1.0, ge=0, description="range noise std dev up to 3 m (% of range)")
    noise_pct_mid: float = Field(2.0, ge=0, description="range noise std dev 3-5 m (% of range)")
    noise_pct_far: float = Field(2.5, ge=0, description="range noise std dev beyond 5 m (% of range)")
    dropout_prob: float = Field(0.02, ge=0, le=1, description="probability a sample returns nothing")
    blind_sector_center_rad: float = Field(3.14159, description="centre of the blind sector in the laser frame (rad); the seed's body hides the rear")
    blind_sector_width_rad: float = Field(0.0, ge=0, le=6.2832, description="width of the blind sector (rad); 0 disables")
    baudrate: int = Field(256000, gt=0, description="link rate the output is paced to (8N1: 10 bits per byte)")
    motor_spin_up_s: float = Field(0.5, ge=0, description="time from SET_MOTOR_PWM > 0 to stable rotation; no scan data before")
    reset_boot_s: float = Field(0.67, ge=0, description="RESET/power-up to the start-up banner (a real unit: 0.671 s); requests are ignored meanwhile")
    max_lag_s: float = Field(0.25, gt=0, description="if the emulator process falls further behind than this it skips ahead (counted) instead of bursting")
    byte_error_prob: float = Field(0.0, ge=0, le=1, description="probability each byte the device sends arrives corrupted (a noisy link)")


class SimMcuConfig(Section):
    i2c_corruption_prob: float = Field(0.0, ge=0, le=1, description="probability each I2C byte is corrupted")
    i2c_drop_prob: float = Field(0.0, ge=0, le=1, description="probability a whole I2C write is lost")
    i2c_latency_s: float = Field(0.0, ge=0, description="delivery latency of I2C writes (s)")
    uart_corruption_prob: float = Field(0.0, ge=0, le=1, description="probability each UART byte is corrupted")
    cycle_lag_s: float = Field(0.0, ge=0, description="MCU processing lag (s): the seed's MCU fell seconds behind under load")
    feedback_rate_hz: float = Field(50.0, gt=0, description="UART feedback frames per second per message id")


class SimPhysicsConfig(Section):
    rate_hz: float = Field(200.0, gt=0, description="physics integration rate (Hz)")
    motor_time_constant_s: float = Field(0.1, gt=0, description="first-order lag of wheel speed (s)")
    wheel_speed_noise_pct: float = Field(1.0, ge=0, description="multiplicative wheel speed noise std dev (%)")
    slip_pct: float = Field(0.0, ge=0, lt=100, description="systematic wheel slip (%): ground speed = rim speed * (1 - slip)")
    wheel_noise_correlation_s: float = Field(0.5, gt=0, description="correlation time of the wheel speed noise (s): an Ornstein-Uhlenbeck process, independent of rate_hz")
    obstacle_threshold: int = Field(50, ge=1, le=100, description="true-map cells with occupancy >= this block the footprint and the laser")
    clearance_margin_m: float = Field(0.5, gt=0, description="clearance to obstacles is measured up to this distance (m), for evaluation")


class SimConfig(Section):
    map_file: str = Field("etc/maps/seed_room.yaml", description="true world map (the robot's map may differ)")
    start: SimPose = Field(default_factory=SimPose)
    seed: int = Field(1, description="random seed of every noise source")
    time_scale: float = Field(1.0, gt=0, le=20, description="sim seconds per wall second")
    publish_truth_hz: float = Field(20.0, gt=0, description="rate of sim/truth (Hz)")
    truth_history_s: float = Field(3600.0, gt=0, description="ground truth kept for evaluation (s of sim time, at the physics rate)")
    pty_dir: str = Field("", description="directory for the emulators' stable pty links (lidar, mcu-uart); empty: a private temporary directory")
    lidar: SimLidarConfig = Field(default_factory=SimLidarConfig)
    mcu: SimMcuConfig = Field(default_factory=SimMcuConfig)
    physics: SimPhysicsConfig = Field(default_factory=SimPhysicsConfig)
