"""Map server, planner, tracker and controller (seed chapter 5)."""

from __future__ import annotations

from typing import Literal

from .base import Field, Section


class MapServerConfig(Section):
    map_file: str = Field("etc/maps/seed_room.yaml", description="ROS map_server YAML to load at start (relative: to the working directory, else to the repository)")
    publish_period_s: float = Field(5.0, gt=0, description="republish the map this often so late joiners get it (s)")


class PlannerConfig(Section):
    inflation: Literal["round", "seed_square"] = Field("round", description="round: by the robot radius from a distance transform; seed_square: B cells in a square (§5.1)")
    boundary_cells: int = Field(5, ge=0, description="seed_square boundary increase B (cells)")
    inflation_radius_m: float | None = Field(None, description="round inflation radius (m); None: robot.footprint.effective_radius_m")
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


class ControllerConfig(Section):
    kv: float = Field(0.3, gt=0, description="linear gain Kv (1/s), Table 5.1")
    kw: float = Field(0.55, gt=0, description="angular gain Komega (1/s), Table 5.1")
    rate_hz: float = Field(20.0, gt=0, description="control loop rate (Hz)")
    max_linear_speed_mps: float = Field(0.5, gt=0, le=3.0, description="commanded linear speed limit (m/s); at most robot.max_linear_speed_mps")
    max_angular_speed_radps: float = Field(1.5, gt=0, le=10.0, description="commanded turn-rate limit (rad/s); at most robot.max_angular_speed_radps")
    stale_pose_s: float = Field(0.3, gt=0, le=1.0, description="a pose older than this stops the motors (s); at most 1 s (0.5 m blind at the default limit)")
    max_position_std_m: float = Field(0.5, gt=0, le=1.0, description="localization std dev above which the motors stop (m)")
    max_heading_std_rad: float = Field(0.5, gt=0, le=1.0, description="localization heading std dev above which the motors stop (rad)")
    abort_after_untrusted_s: float = Field(30.0, gt=0, description="a goal fails when the pose stays untrusted this long (s)")
    status_rate_hz: float = Field(5.0, gt=0, description="rate of nav/status publications while nothing changes (Hz)")
