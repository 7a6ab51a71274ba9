"""The embedded simulated world (sim config only)."""

from __future__ import annotations

from .base import Field, Section


class SimPose(Section):
    x_m: float = 0.0
    y_m: float = 0.0
    theta_rad: float = 0.0


class SimLidarConfig(Section):
    scan_rate_hz: float = Field(15.0, ge=5, le=20, description="rotation rate (Hz); A3: 10-20, 15 typical")
    sample_rate_hz: float = Field(16000.0, gt=0, description="samples per second (A3: 16 k)")
    range_min_m: float = Field(0.2, ge=0, description="nearest return (m)")
    range_max_m: float = Field(25.0, gt=0, description="farthest return (m)")
    noise_pct_near: float = Field(1.0, ge=0, description="range noise std dev up to 3 m (% of range)")
    noise_pct_mid: float = Field(2.0, ge=0, description="range noise std dev 3-5 m (% of range)")
    noise_pct_far: float = Field(2.5, ge=0, description="range noise std dev beyond 5 m (% of range)")
    dropout_prob: float = Field(0.02, ge=0, le=1, description="probability a sample returns nothing")
    blind_sector_center_rad: float = Field(3.14159, description="centre of the blind sector in the laser frame (rad); the seed's body hides the rear")
    blind_sector_width_rad: float = Field(0.0, ge=0, le=6.2832, description="width of the blind sector (rad); 0 disables")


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
    slip_pct: float = Field(0.0, ge=0, description="systematic wheel slip (%)")


class SimConfig(Section):
    map_file: str = Field("etc/maps/seed_room.yaml", description="true world map (the robot's map may differ)")
    start: SimPose = Field(default_factory=SimPose)
    seed: int = Field(1, description="random seed of every noise source")
    time_scale: float = Field(1.0, gt=0, le=20, description="sim seconds per wall second")
    publish_truth_hz: float = Field(20.0, gt=0, description="rate of sim/truth (Hz)")
    lidar: SimLidarConfig = Field(default_factory=SimLidarConfig)
    mcu: SimMcuConfig = Field(default_factory=SimMcuConfig)
    physics: SimPhysicsConfig = Field(default_factory=SimPhysicsConfig)
