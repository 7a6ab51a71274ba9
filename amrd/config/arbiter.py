"""The command arbiter: who may move the robot, in which order (docs/architecture.md, the command chain)."""

from __future__ import annotations

from .base import Field, Section


class ArbiterConfig(Section):
    rate_hz: float = Field(10.0, gt=0, le=200, description="keep-alive: cmd/vel/arbitrated is republished when nothing was sent for 1/rate_hz (Hz)")
    nav_timeout_s: float = Field(0.6, gt=0, le=5, description="a nav command older than this is a stop (the controller sends at controller.rate_hz, idle stops every 0.5 s) (s)")
    teleop_timeout_s: float = Field(0.5, gt=0, le=5, description="dead man: teleop holds the robot this long after its last message, then yields to nav (s)")
    teleop_linear_mps: float = Field(0.25, gt=0, le=1.1, description="linear speed of a cmd/keyboard forward/reverse key (m/s)")
    teleop_angular_radps: float = Field(0.8, gt=0, le=5.64, description="turn rate of a cmd/keyboard left/right key (rad/s)")
    max_input_rate_hz: float = Field(50.0, gt=0, le=1000, description="each input topic is taken at most this often; faster messages are dropped and counted (Hz)")
    accept_wheel_commands: bool = Field(False, description="accept duty cycles on cmd/wheels from outside the daemon (mapped back to v, omega and treated as teleop)")
