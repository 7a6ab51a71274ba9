"""Map server, planner, tracker and controller (seed chapter 5)."""

from __future__ import annotations

from typing import Literal

from .base import Field, Section


class MapServerConfig(Section):
    map_file: str = Field("etc/maps/seed_room.yaml", description="ROS map_server YAML to load at start (relative: to the working directory, else to the repository)")
    publish_period_s: float = Field(5.0, gt=0, description="republish the map this often so late joiners get it (s)")


class PlannerConfig(Section):
    plugin: Literal["grid"] = Field("grid", description="global planner (amrd.planning.PLANNERS): grid = inflation + grid search + smoothing on the map's cells")
    inflation: Literal["round", "seed_square"] = Field("round", description="round: by the robot radius from a distance transform; seed_square: B cells in a square (§5.1)")
    boundary_cells: int = Field(5, ge=0, description="seed_square boundary increase B (cells)")
    inflation_radius_m: float | None = Field(None, ge=0, description="round inflation radius (m); None: robot.footprint.effective_radius_m")
    free_threshold_byte: int = Field(250, ge=0, le=255, description="PGM byte at or above which a cell is free for planning (seed: 250, p = 0.98)")
    unknown_is_free: bool = Field(False, description="treat unknown cells as traversable")
    neighbours: Literal["8", "rays"] = Field("8", description="8-connected A*, or the seed's radial ray neighbours")
    algorithm: Literal["jps", "astar"] = Field("jps", description="8-connected search: jump point search (exact, fast) or plain A* (same cost, slower)")
    heuristic: Literal["euclidean", "octile"] = Field("euclidean", description="A* heuristic: the seed's Euclidean (eq. 2.12) or octile (tighter on 8-connected grids); both admissible and consistent, so both exact")
    clearance_margin_m: float = Field(0.15, ge=0, description="preferred extra clearance: plan on the inflation grown by this first, on the bare inflation where it closes the way (m)")
    clearance_max_detour: float = Field(0.25, ge=0, description="take the roomy path only when it is at most this fraction longer than the shortest one")
    smooth: bool = Field(True, description="shorten the grid path by line-of-sight shortcuts on the inflated map")
    ray_length_cells: int = Field(10, ge=1, description="ray neighbours: maximum ray length (cells)")
    ray_count: int = Field(16, ge=4, description="ray neighbours: rays per expansion")
    goal_snap_radius_m: float = Field(0.0, ge=0, description="snap a goal inside an obstacle's inflation to the nearest free cell within this radius (0: refuse)")
    path_spacing_m: float = Field(0.25, gt=0, description="spacing of published path points (m)")
    obstacle_occupied_pct: int = Field(65, ge=1, le=100, description="an obstacle-layer cell at or above this occupancy is an obstacle when planning with the layer (%)")
    mapped_obstacle_tolerance_m: float = Field(0.15, ge=0, description="an obstacle-layer cell this close to a mapped obstacle is that obstacle seen through the pose error, not a new one (m)")
    max_obstacle_age_s: float = Field(1.0, gt=0, description="an obstacle layer older than this is not planned on (s)")


class TrackerConfig(Section):
    threshold_m: float = Field(0.25, gt=0, description="reach threshold T (m); the seed tested 0.15, 0.25, 0.35, 0.45")
    mode: Literal["seed", "lookahead"] = Field("seed", description="seed: first point not within T; lookahead: a carrot at lookahead_m along the path")
    lookahead_m: float = Field(0.5, gt=0, description="carrot distance for the lookahead mode (m)")
    goal_tolerance_m: float = Field(0.15, gt=0, description="distance to the final point that counts as arrived (m)")
    heading_tolerance_rad: float = Field(0.15, gt=0, description="with a goal theta: turn in place at the final point until the heading is within this (rad); computer mode only")


class RppConfig(Section):
    """Nav2's regulated pure pursuit (``controller.law: rpp``), its parameters by the same names."""

    lookahead_m: float | None = Field(None, gt=0, le=3.0, description="look-ahead distance L (m); None: tracker.threshold_m, the final test's T")
    desired_linear_speed_mps: float = Field(0.5, gt=0, le=3.0, description="cruising speed before regulation (m/s, Nav2 desired_linear_vel); the controller's max_linear_speed_mps still bounds it")
    min_radius_m: float = Field(0.9, gt=0, description="curvature regulation: a turn radius below this scales the speed by radius / min_radius_m (Nav2 regulated_linear_scaling_min_radius)")
    min_speed_mps: float = Field(0.15, ge=0, description="the regulations never go below this (Nav2 regulated_linear_scaling_min_speed; the duty-cycle dead band starts at 0.138 m/s)")
    cost_scaling_dist_m: float = Field(0.6, gt=0, description="obstacle regulation: an obstacle of costmap/obstacles closer than this scales the speed by gain * d / cost_scaling_dist_m (m)")
    cost_scaling_gain: float = Field(1.0, gt=0, le=1.0, description="obstacle regulation gain (Nav2 cost_scaling_gain)")
    approach_scaling_dist_m: float = Field(0.6, gt=0, description="approach: within this of the path's end the speed scales with the distance left (m)")
    min_approach_speed_mps: float = Field(0.15, gt=0, description="approach: never slower than this (m/s; Nav2 min_approach_linear_velocity): above the duty-cycle dead band (0.138 m/s), which would speed a slower request up to it anyway")
    rotate_to_heading: bool = Field(True, description="turn in place to a carrot more than rotate_min_angle_rad off the heading")
    rotate_min_angle_rad: float = Field(0.785, gt=0, le=3.1416, description="turn in place beyond this heading error to the carrot (rad)")
    rotate_speed_radps: float = Field(1.0, gt=0, description="turn rate in place (rad/s); the controller's max_angular_speed_radps still bounds it")
    min_lookahead_time_s: float = Field(0.5, gt=0, le=5.0, description="the speed is at most lookahead / this: the carrot stays this far ahead in time, more than the robot's lag (Nav2 lookahead_time) (s)")
    obstacle_threshold: int = Field(65, ge=1, le=100, description="a cell of costmap/obstacles at or above this occupancy (%) is an obstacle for the regulation")
    max_costmap_age_s: float = Field(2.0, gt=0, description="an obstacle layer older than this is not used (the regulation then assumes none; the collision monitor still acts) (s)")


class ControllerConfig(Section):
    law: Literal["seed_p", "rpp"] = Field("seed_p", description="control law: seed_p, the seed's P-controller (§5.6, the final test's); rpp, Nav2's regulated pure pursuit")
    rpp: RppConfig = Field(default_factory=RppConfig)
    kv: float = Field(0.3, gt=0, description="linear gain Kv (1/s), Table 5.1")
    kw: float = Field(0.55, gt=0, description="angular gain Komega (1/s), Table 5.1")
    rate_hz: float = Field(20.0, gt=0, description="control loop rate (Hz)")
    max_linear_speed_mps: float = Field(0.5, gt=0, le=3.0, description="commanded linear speed limit (m/s); at most robot.max_linear_speed_mps")
    max_angular_speed_radps: float = Field(1.5, gt=0, le=10.0, description="commanded turn-rate limit (rad/s); at most robot.max_angular_speed_radps")
    stale_pose_s: float = Field(0.3, gt=0, le=1.0, description="a pose older than this stops the motors (s); at most 1 s (0.5 m blind at the default limit)")
    max_position_std_m: float = Field(0.5, gt=0, le=1.0, description="localization std dev above which the motors stop (m)")
    max_heading_std_rad: float = Field(0.5, gt=0, le=1.0, description="localization heading std dev above which the motors stop (rad)")
    abort_after_untrusted_s: float = Field(30.0, gt=0, description="a goal fails when the pose stays untrusted this long (s)")
    status_rate_hz: float = Field(5.0, gt=0, description="rate of controller/status publications while nothing changes (Hz)")
