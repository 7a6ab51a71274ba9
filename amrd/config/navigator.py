"""The navigator: one owner of a goal's lifecycle, blocked paths and replanning."""

from __future__ import annotations

from .base import Field, Section


class NavigatorConfig(Section):
    rate_hz: float = Field(10.0, gt=0, description="rate of the lifecycle loop: progress, the path-ahead check, the tracking state (Hz)")
    feedback_rate_hz: float = Field(2.0, gt=0, description="rate of nav/feedback while a goal is active (Hz)")
    path_republish_s: float = Field(1.0, gt=0, description="republish the active path this often so a restarted controller gets it (s)")
    max_pose_age_s: float = Field(2.0, gt=0, le=10.0, description="a goal is refused, and no replan starts, when the newest pose is older than this (s)")
    plan_timeout_s: float = Field(10.0, gt=0, description="longest wait for the planner's reply to one plan query (s)")
    plan_with_obstacles: bool = Field(True, description="plan on the static map plus the obstacle layer (the layer's unmapped obstacles only); false: the static map alone")
    blocked_lookahead_m: float = Field(1.5, gt=0, description="check this much of the path ahead of the robot against the obstacle layer (m)")
    blocked_margin_m: float = Field(0.05, ge=0, le=1.0, description="the path ahead is blocked where the robot's footprint (robot.footprint), grown by this, would hold an unmapped obstacle (m)")
    follow_min_speed_mps: float = Field(0.3, ge=0, le=2.0, description="what blocks the path ahead, its near edge walking away along the path at least this fast over follow_window_s (someone walking ahead the way the robot goes, faster than the robot's approach), does not block it while the robot could drive follow_window_s at controller.max_linear_speed_mps and be still short of collision_monitor.slowdown_ahead_m from them (1.0 m on the seed platform): the robot follows, the collision monitor keeping the distance; 0: everything in the look-ahead blocks (m/s)")
    follow_window_s: float = Field(1.0, gt=0, le=10.0, description="how long the near edge of what blocks the path is followed before its speed away along the path counts (follow_min_speed_mps) (s)")
    replan_after_s: float = Field(3.0, ge=0, description="an obstacle that blocks the path this long is planned around; one that leaves sooner is waited for (s)")
    resume_after_clear_s: float = Field(0.5, ge=0, description="the path ahead must stay clear this long before a blocked robot drives on (s)")
    held_stop_blocked_s: float = Field(2.0, gt=0, le=60, description="the collision monitor stopping this goal's commands (its stop zone or approach, collision_monitor/state) this long makes the goal blocked: wait replan_after_s, replan from where the robot is, fail 'blocked' when held for blocked_timeout_s without leaving the place (blocked_lookahead_m) (s)")
    retry_period_s: float = Field(2.0, gt=0, description="with no path round the obstacle: plan again this often (s)")
    goal_check_wait_s: float = Field(5.0, ge=0, le=60, description="the controller reached the goal on a pose the navigator does not trust (older than controller.stale_pose_s, position std dev above amcl.localized_max_std_xy_m, heading std dev above controller.max_heading_std_rad): the robot waits at the goal this long for the pose to be trusted (AMCL updates a not-localized robot at a standstill), then the goal fails 'not_localized', never 'succeeded' on a pose nobody trusts (s)")
    progress_timeout_s: float = Field(20.0, gt=0, le=300, description="driving with the distance left shrinking by less than progress_min_m for this long fails the goal 'no_progress' (Nav2's progress checker) (s)")
    progress_min_m: float = Field(0.1, gt=0, description="the progress that counts for progress_timeout_s (m)")
    safety_hold_timeout_s: float = Field(60.0, gt=0, le=600, description="driving, the robot held for its own safety without getting progress_min_m nearer -- the pose untrusted by the controller's rule (stale, or too uncertain) or the collision monitor blind (its scan stale) -- this long in all fails the goal with the hold's reason ('pose_stale', 'not_localized', 'monitor_blind': the one that held it longest), not 'no_progress': that time is not counted by progress_timeout_s (a starved machine whose poses or scans keep arriving late) (s)")
    safety_hold_log_period_s: float = Field(10.0, gt=0, le=3600, description="the safety hold's first change is logged at once, later ones at most once this often: a change, or a summary of the changes counted meanwhile (health safety_hold_changes counts them all) (s)")
    blocker_moved_m: float = Field(0.15, gt=0, le=1.0, description="the obstacle-layer points blocking the path ahead, none of them within this of those that blocked it when a wait began, are another obstacle (a person walked on, the next one crosses): the no-way wait (blocked_timeout_s) restarts; a box, its flickering edge or someone standing still keep a point within it and their wait runs on. Three layer cells (0.05 m): a static edge marked again lands within a cell of where it was, plus the pose's jitter between two scans (<= 0.05 m); a person at 0.5 m/s is 0.15 m on in 0.3 s (m)")
    blocked_max_wait_s: float = Field(120.0, gt=0, le=600, description="blocked at one place (not blocked_lookahead_m away from where the first wait there began) this long in all, whichever obstacles blocked it in turn (each waited for: blocker_moved_m): fail the goal 'blocked', so a crowd that never thins does not hold it for ever (s)")
    blocked_timeout_s: float = Field(30.0, gt=0, le=60, description="with no path round the same obstacle (blocker_moved_m): fail the goal with reason 'blocked' after this long (s)")
    recovery_max_attempts: int = Field(3, ge=0, le=20, description="recoveries (turn in place to the path, else back up) tried when the collision monitor holds the goal, before the held goal goes 'blocked'; counted until the robot leaves the place (blocked_lookahead_m); 0: none")
    recovery_spin_speed_radps: float = Field(0.8, gt=0, le=3.0, description="recovery: turn rate in place toward the path's heading (rad/s)")
    recovery_heading_tolerance_rad: float = Field(0.2, gt=0, le=1.5, description="recovery: a turn in place ends this close to the path's heading; a robot already this close backs up instead (rad)")
    recovery_backup_distance_m: float = Field(0.25, gt=0, le=1.0, description="recovery: how far to back up when the turn is not free (m)")
    recovery_backup_speed_mps: float = Field(0.15, gt=0, le=0.5, description="recovery: backing-up speed (m/s)")
    recovery_spin_after_held_s: float = Field(0.5, gt=0, le=60, description="recovery: a hold this long starts the turn in place toward the path when the robot faces away from it by more than recovery_heading_tolerance_rad (the controller would have to turn there anyway); backing up waits for held_stop_blocked_s, so that someone crossing can pass first (s)")
    recovery_spin_clearance_m: float = Field(0.04, ge=0, le=0.5, description="recovery: a turn in place is only started when the footprint keeps this far from the scan points it closes in on over the whole turn, not only the monitor's reach (which would stop it half-way): the stop zone's side margin (0.03 m) plus twice the range noise at 0.5 m (1 % of range) (m)")
    recovery_timeout_s: float = Field(10.0, gt=0, le=60, description="recovery: one behaviour that has not finished in this long ends (s)")
