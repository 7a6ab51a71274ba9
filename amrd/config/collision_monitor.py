"""The collision monitor: the last stage before the wheels (Nav2's collision_monitor semantics).

Zones are what the robot's footprint (``robot.footprint``) sweeps along the commanded arc until
its fastest point has travelled ``*_ahead_m - *_side_m``, grown by ``*_side_m`` all round:
straight ahead the footprint extended by ``*_ahead_m`` in the direction of travel and by
``*_side_m`` sideways, turning in place the turning footprint's sweep. Only scan points the
motion brings the footprint nearer to count (``amrd.safety.zones``). Approach: the footprint is moved along the commanded arc in steps of
``simulation_time_step_s`` up to ``time_before_collision_s``; a collision at t < that scales the
command by t / time_before_collision_s (so it would not come sooner than that), and one under
``stop_time_to_collision_s`` stops.
"""

from __future__ import annotations

from .base import Field, Section


class CollisionMonitorConfig(Section):
    max_scan_age_s: float = Field(0.3, gt=0, le=2, description="a scan whose end is older than this makes the monitor blind: stop (s)")
    check_rate_hz: float = Field(20.0, gt=0, le=200, description="the blind check and the re-judging of the held command run at least this often (Hz)")
    min_points: int = Field(2, ge=1, le=50, description="scan points inside a zone needed for it to act (fewer: noise)")
    stop_ahead_m: float = Field(0.28, ge=0, le=2, description="stop zone: how far the footprint's sweep reaches in the direction of travel (straight: beyond the front, or the rear when reversing; turning: along the path of the fastest corner) (m); the robot stops this far short of an obstacle, less what it travels while stopping")
    stop_side_m: float = Field(0.03, ge=0, le=1, description="stop zone: margin round the swept footprint (straight: beyond the sides) (m)")
    slowdown_ahead_m: float = Field(0.5, ge=0, le=5, description="slow-down zone: how far the footprint's sweep reaches in the direction of travel, as stop_ahead_m (m)")
    slowdown_side_m: float = Field(0.08, ge=0, le=2, description="slow-down zone: margin round the swept footprint (straight: beyond the sides) (m)")
    slowdown_ratio: float = Field(0.5, gt=0, le=1, description="speed scale inside the slow-down zone")
    approach: bool = Field(True, description="approach mode: time to collision along the commanded arc")
    time_before_collision_s: float = Field(1.0, gt=0, le=10, description="approach: a collision sooner than this along the commanded arc scales the command (s)")
    simulation_time_step_s: float = Field(0.05, gt=0, le=1, description="approach: step of the footprint along the arc (s)")
    stop_time_to_collision_s: float = Field(0.2, ge=0, le=5, description="approach: a collision sooner than this stops (s)")
    state_rate_hz: float = Field(5.0, gt=0, le=100, description="collision_monitor/state is published on every change and at this rate (Hz)")
