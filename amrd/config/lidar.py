"""LiDAR settings: the driver (``amrd.drivers.lidar``) and the RPLIDAR A3's (rplidar-protocol.md §1, §12)."""

from __future__ import annotations

from typing import Literal

from pydantic import field_validator

from .base import Field, Section


class LidarConfig(Section):
    driver: str = Field("rplidar", min_length=1, description="LiDAR driver: a name of amrd.drivers.lidar.LIDAR_DRIVERS (rplidar) or 'package.module:Class'")
    port: str = Field("/dev/ttyUSB0", description="serial device of the LiDAR (a pty path in simulation)")
    baudrate: int = Field(256000, gt=0, description="A3: 256000 baud, 8N1")
    scan_mode: str = Field("Sensitivity", description="scan mode name as the device enumerates it (Standard, Express, Boost, Sensitivity, Stability) or 'typical'")
    motor_pwm: int = Field(660, ge=0, le=1023, description="SET_MOTOR_PWM value (0..1023)")
    min_range_m: float = Field(0.2, ge=0, description="drop points nearer than this (m)")
    max_range_m: float = Field(25.0, gt=0, description="drop points farther than this (m)")
    min_points_per_scan: int = Field(50, ge=1, description="revolutions with fewer valid points are dropped")
    reconnect_initial_s: float = Field(0.5, gt=0, description="first reconnect delay after the device vanished (s)")
    reconnect_max_s: float = Field(5.0, gt=0, description="reconnect delay cap (s)")
    health_error_resets: int = Field(2, ge=0, description="RESETs tried when the device reports Error before giving up")
    reset_settle_s: float = Field(1.0, gt=0, description="wait after RESET for the banner to pass (s)")
    read_timeout_s: float = Field(2.0, gt=0, le=10.0, description="no scan bytes for this long means the link is lost (s)")
    health_retry_s: float = Field(30.0, gt=0, description="after giving up on a device in Error, wait this long before trying again (s)")
    command_timeout_s: float = Field(1.0, gt=0, description="answer timeout of a single request (SDK: 0.5-2 s) (s)")
    stop_settle_s: float = Field(0.05, gt=0, description="wait after STOP before flushing the scan bytes still in flight (s)")
    info_retries: int = Field(3, ge=1, description="GET_INFO attempts when opening the device (it may still be booting)")
    frame_id: Literal["laser"] = "laser"

    @field_validator("driver")
    @classmethod
    def _known_driver(cls, v: str) -> str:
        # the import happens when the service starts; here only the form is checked
        from ..drivers.lidar import LIDAR_DRIVERS

        if v not in LIDAR_DRIVERS and v.count(":") != 1:
            raise ValueError(f"unknown driver {v!r}; expected one of {sorted(LIDAR_DRIVERS)} or 'package.module:Class'")
        return v
