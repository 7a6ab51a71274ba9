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
    stop_ahead_m: float = Field(0.28, ge=0, le=2, description="stop zone: the most the footprint's sweep reaches in the direction of travel (straight: beyond the front, or the rear when reversing; turning: along the path of the fastest corner) (m); the reach at a speed s is min(stop_ahead_m, stop_ahead_min_m + s * reaction_time_s)")
    stop_ahead_min_m: float = Field(0.12, ge=0, le=2, description="stop zone: the reach at standstill speed, what the robot keeps between itself and what stops it (m); the reach grows with the command's speed (floored at the duty-cycle dead band's) by what the robot travels in reaction_time_s")
    reaction_time_s: float = Field(0.32, gt=0, le=2, description="from the scan that first shows a point to the wheels at rest: a LiDAR revolution (1/15 s), the chain's latency (scan to wheels ~0.13 s under load), the motors' lag (time constant 0.1 s), a margin (s); sizes the stop zone's speed-dependent reach and how far a point closing in is predicted to come")
    reaction_latency_s: float = Field(0.13, ge=0, le=2, description="the part of reaction_time_s that is the chain's latency: how late a scan may reach the monitor (its age on arrival, the revolutions of a burst counted at the LiDAR's pace) before the robot needs more room; the worst lateness over latency_window_s beyond this is added to reaction_time_s (the stop zone's reach, where points closing in will be, the approach's stop), at most max_scan_age_s (s)")
    latency_window_s: float = Field(10.0, gt=0, le=600, description="how long the worst lateness of the scans counts for reaction_latency_s: a machine that stalled in this time may stall again (s)")
    stop_side_m: float = Field(0.03, ge=0, le=1, description="stop zone: margin round the swept footprint (straight: beyond the sides) (m)")
    slowdown_ahead_m: float = Field(0.5, ge=0, le=5, description="slow-down zone: how far the footprint's sweep reaches in the direction of travel, as stop_ahead_m (m)")
    slowdown_side_m: float = Field(0.08, ge=0, le=2, description="slow-down zone: margin round the swept footprint (straight: beyond the sides) (m)")
    slowdown_ratio: float = Field(0.5, gt=0, le=1, description="speed scale inside the slow-down zone")
    approach: bool = Field(True, description="approach mode: time to collision along the commanded arc")
    time_before_collision_s: float = Field(1.0, gt=0, le=10, description="approach: a collision sooner than this along the commanded arc scales the command (s)")
    simulation_time_step_s: float = Field(0.05, gt=0, le=1, description="approach: step of the footprint along the arc (s)")
    stop_time_to_collision_s: float = Field(0.2, ge=0, le=5, description="approach: a collision sooner than this stops (s)")
    closing: bool = Field(True, description="follow scan points that close in on the robot by their own motion (people) and judge the stop and slow-down zones also where they will be after reaction_time_s (amrd.safety.closing)")
    closing_baseline_s: float = Field(0.12, gt=0, le=1, description="closing: compare each scan with the newest one at least this much older (two revolutions at 15 Hz: a person's shift stands out of the range noise) (s)")
    closing_max_baseline_s: float = Field(0.4, gt=0, le=2, description="closing: no scan that old or younger than closing_baseline_s (a gap in the scans): nothing to compare with (s)")
    closing_min_speed_mps: float = Field(0.3, gt=0, le=3, description="closing: a point moving slower than this (in the odometry frame) is not closing in: the range noise and the odometry's error stay under it; a walking person is 0.5-1.5 m/s (m/s)")
    closing_max_speed_mps: float = Field(2.5, gt=0, le=10, description="closing: a point that seems faster than this paired with another object (an occlusion edge), not a person (m/s)")
    closing_min_shift_m: float = Field(0.04, ge=0, le=1, description="closing: a pair shifted less than this is range noise (1 % of range, about 3 sigma of a difference at 1 m) (m)")
    closing_range_m: float = Field(1.5, gt=0, le=10, description="closing: only points this close to the footprint are followed (a person at 1.5 m/s covers less in reaction_time_s) (m)")
    closing_cluster_gap_m: float = Field(0.1, gt=0, le=1, description="closing: consecutive scan points farther apart than this belong to different objects (m)")
    closing_max_size_m: float = Field(1.0, gt=0, le=5, description="closing: an object larger than this (bounding box diagonal) is not followed: a wall, not a person or a cart (m)")
    state_rate_hz: float = Field(5.0, gt=0, le=100, description="collision_monitor/state is published on every change and at this rate (Hz)")
