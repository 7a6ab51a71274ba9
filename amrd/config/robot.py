"""The robot itself: geometry, kinematics limits, the duty-cycle model, the laser mount.
Defaults are the seed's platform (eq. 3.1-3.4, 5.7-5.10, §5.1, §6.1)."""

from __future__ import annotations

import math

from .base import Field, Section


class LaserMount(Section):
    x_m: float = Field(0.10, description="laser position in base_link, forward (m)")
    y_m: float = Field(0.0, description="laser position in base_link, left (m)")
    theta_rad: float = Field(0.0, ge=-3.1416, le=3.1416, description="laser yaw in base_link (rad)")


class DutyCycleModel(Section):
    """Seed eq. 5.9-5.10: DC = m * r * omega_wheel + q, valid for |DC| in [dc_min, dc_max]."""

    m: float = Field(37.299, gt=0, description="slope of DC (%) against wheel linear speed (%/(m/s))")
    q: float = Field(9.855, ge=0, description="offset of DC (%) at zero speed (%)")
    dc_min_pct: float = Field(15.0, ge=0, le=100, description="smallest duty cycle that moves the robot (%)")
    dc_max_pct: float = Field(50.0, gt=0, le=100, description="largest duty cycle the model was fitted to (%)")


class Footprint(Section):
    half_width_m: float = Field(0.23, gt=0, description="base_link to the side of the body (m)")
    front_m: float = Field(0.38, gt=0, description="base_link to the front of the body (m)")
    rear_m: float = Field(0.15, gt=0, description="base_link to the rear of the body (m)")
    radius_m: float | None = Field(None, gt=0, description="radius of the round inflation (m); None: the footprint's circumscribed radius about base_link (the robot turns in place about it)")

    @property
    def effective_radius_m(self) -> float:
        """The round-inflation radius: ``radius_m`` or the circumscribed radius of the rectangle.
        A smaller radius (e.g. the half-width) lets a front corner (0.44 m out with the seed's
        0.38 m x 0.23 m) sweep into an obstacle while the robot turns in place."""
        if self.radius_m is not None:
            return self.radius_m
        return max(math.hypot(self.front_m, self.half_width_m), math.hypot(self.rear_m, self.half_width_m))


class RobotConfig(Section):
    wheel_radius_m: float = Field(0.08, gt=0, description="wheel radius r (m)")
    axle_length_m: float = Field(0.39, gt=0, description="distance between the wheels d (m)")
    max_linear_speed_mps: float = Field(1.1, gt=0, le=3.0, description="top linear speed (m/s), seed eq. 3.2")
    max_angular_speed_radps: float = Field(5.64, gt=0, le=20.0, description="top turn rate (rad/s), seed eq. 3.4")
    duty_cycle: DutyCycleModel = Field(default_factory=DutyCycleModel)
    footprint: Footprint = Field(default_factory=Footprint)
    laser: LaserMount = Field(default_factory=LaserMount)
