"""The embedded simulated world (sim config only)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import ConfigDict, field_validator, model_validator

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
    clearance_margin_m: float = Field(2.0, gt=0, description="the footprint's clearance to the true map is measured up to this distance (m), for evaluation: min_clearance_static_m reads this value when nothing came nearer (2 m: more than half a 2.6 m hospital corridor, so a drive down its middle reads its true clearance, not the cap)")
    contact_fault_speed_mps: float = Field(0.05, gt=0, description="a contact with a scenario obstacle counts against the robot when the robot moved toward it faster than this (m/s); slower (a person walking into a stopped robot) it is counted separately")


class _ObstacleBase(Section):
    """Common to every obstacle of the true world (map frame, metres, radians, sim seconds from
    the start of the simulation). Never on the robot's map: only the LiDAR and the physics see it."""

    model_config = ConfigDict(allow_inf_nan=False)

    appear_s: float = Field(0.0, ge=0, description="sim time it appears at (s from the start)")
    vanish_s: float | None = Field(None, gt=0, description="sim time it disappears at (s from the start); None: never")

    @model_validator(mode="after")
    def _appear_before_vanish(self):
        if self.vanish_s is not None and self.vanish_s <= self.appear_s:
            raise ValueError(f"vanish_s ({self.vanish_s}) must be after appear_s ({self.appear_s})")
        return self


class BoxObstacle(_ObstacleBase):
    """A box centred at (x, y): ``length`` along its heading ``theta``, ``width`` across it."""

    type: Literal["box"]
    x: float
    y: float
    length: float = Field(gt=0, le=50, description="extent along theta (m)")
    width: float = Field(gt=0, le=50, description="extent across theta (m)")
    theta: float = Field(0.0, description="heading of the length axis (rad, CCW from the map's x axis)")


class DiscObstacle(_ObstacleBase):
    """A round obstacle (a bin, a pillar that is not on the map) centred at (x, y)."""

    type: Literal["disc"]
    x: float
    y: float
    radius: float = Field(gt=0, le=25, description="radius (m)")


class PersonObstacle(_ObstacleBase):
    """A person: a disc walking through ``waypoints`` at ``speed_mps`` (standing at the first one
    until ``start_s``), once (then standing at the last) or in a loop (back to the first)."""

    type: Literal["person"]
    radius: float = Field(0.25, ge=0.2, le=0.3, description="radius of the body seen at laser height (m)")
    speed_mps: float = Field(1.2, gt=0, le=3.0, description="walking speed (m/s)")
    waypoints: list[tuple[float, float]] = Field(min_length=1, description="[[x, y], ...] in the map frame (m)")
    loop: bool = Field(False, description="walk back to the first waypoint and round again, forever")
    start_s: float = Field(0.0, ge=0, description="sim time the walk starts at (s from the start)")

    @field_validator("waypoints", mode="before")
    @classmethod
    def _pairs(cls, v):
        # YAML gives lists; strict mode wants tuples: accept [x, y] pairs and say what is wrong otherwise
        if isinstance(v, list):
            return [tuple(p) if isinstance(p, list) else p for p in v]
        return v


Obstacle = Annotated[BoxObstacle | DiscObstacle | PersonObstacle, Field(discriminator="type")]


class Scenario(Section):
    """A scenario file (``amrd sim --scenario FILE``): things in the true world that are not on the
    robot's map."""

    obstacles: list[Obstacle] = Field(default_factory=list)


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
    obstacles: list[Obstacle] = Field(default_factory=list, description="boxes, discs and people in the true world only (the scenario schema; `amrd sim --scenario FILE` adds a file's)")
